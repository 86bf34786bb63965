"""The point-mass batched env as a stable-baselines3 ``VecEnv`` (imports stable-baselines3)."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode

try:
    from stable_baselines3.common.vec_env import VecEnv
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError("reliability_wrapper.pointmass.sb3 needs stable-baselines3: pip install 'reliability-wrapper[sb3]'") from exc

from .vector import INFO_KEYS, PointMassVecEnv


class PointMassSB3VecEnv(VecEnv):
    """SB3 ``VecEnv`` over :class:`PointMassVecEnv`.

    ``dones = terminated | truncated``; every info has the single env's keys
    (``position``, ``velocity``, ``distance``, ``reached``, ``is_success``, ``outside``)
    and ``TimeLimit.truncated`` (truncated and not terminated), as ``DummyVecEnv`` of
    :class:`~reliability_wrapper.pointmass.PointMassGoalEnv` gives them; on a done copy
    they describe the ending state and ``terminal_observation`` is added; the
    returned observation is the next episode's first. Attributes are shared by all copies: ``get_attr``
    returns the vector env's value once per index, ``set_attr`` and
    ``env_method`` act on the vector env once.

    :param venv: the batched env to adapt.
    """

    def __init__(self, venv: PointMassVecEnv) -> None:
        if venv.autoreset_mode is not AutoresetMode.SAME_STEP:
            raise ValueError(f"the SB3 VecEnv needs a PointMassVecEnv with autoreset_mode SAME_STEP, got {venv.autoreset_mode}")
        self.venv = venv
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    def reset(self) -> np.ndarray:
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        obs, info = self.venv.reset(seed=seeds, options=self._venv_options())
        self.reset_infos = self._per_env(info, np.zeros(self.num_envs, dtype=bool), {})
        self._reset_seeds()
        self._reset_options()
        return obs

    def _venv_options(self) -> dict[str, Any] | None:
        opts = self._options
        if not any(opts):
            return None
        if all(set(o) == {"start"} for o in opts):
            return {"starts": np.stack([np.asarray(o["start"], dtype=np.float64) for o in opts])}
        raise ValueError(f"per-env reset options must each be exactly {{'start': (x, y)}}, got {opts[:2]}...")

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        infos = self._per_env(info, dones, info.get("final_info", {}))
        for i, row in enumerate(infos):  # DummyVecEnv sets it on every step
            row["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        for i in np.flatnonzero(dones):
            infos[i]["terminal_observation"] = info["final_obs"][i]
        return obs, reward.astype(np.float32), dones, infos

    def _per_env(self, info: dict[str, Any], dones: np.ndarray, final: dict[str, Any]) -> list[dict[str, Any]]:
        """One info dict per copy, as ``DummyVecEnv`` of the single env gives (the ending state's on a done copy)."""
        cols = {}
        for key in INFO_KEYS:
            value = info[key]
            if final:
                value = np.where(dones.reshape(-1, *([1] * (value.ndim - 1))), final[key], value)
            cols[key] = value
        return [{k: (v[i].copy() if v.ndim > 1 else v[i].item()) for k, v in cols.items()} for i in range(self.num_envs)]

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self.venv, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list:
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._get_indices(indices))


def make_sb3_vec_env(num_envs: int, seed: int | None = None, **env_kwargs: Any) -> PointMassSB3VecEnv:
    """An SB3 ``VecEnv`` of ``num_envs`` batched copies.

    :param num_envs: number of copies.
    :param seed: if given, copy ``i`` is seeded with ``seed + i`` at the first ``reset()``.
    :param env_kwargs: passed to :class:`PointMassVecEnv` (``quadrant``, ``start``,
        ``terminate_outside``, ``max_steps``).
    :return: the SB3 ``VecEnv``.
    """
    venv = PointMassSB3VecEnv(PointMassVecEnv(num_envs, **env_kwargs))
    if seed is not None:
        venv.seed(seed)
    return venv
