"""A gymnasium wrapper that reports reliability every step and can hand over to a guard's fallback.

Reliability is **higher = more trustworthy**, in ``[0, 1]``; RND uncertainty is **higher =
less known**. :class:`GuardedEnv` scores every observation it returns (one policy pass
through the guard's monitor) and decides there, with the guard's rule, whether the next
action may come from the policy. ``info`` then holds:

- ``"reliability/<tap>"`` and ``"rnd/<tap>"`` (floats) and the nested ``info["reliability"][tap]``,
  ``info["rnd"][tap]`` (the key scheme of :mod:`reliability_wrapper.keys`), for the returned observation;
- ``info["guard"]``: ``{"fallback": bool}`` (True: the guard will not trust the policy in this
  observation), ``"threshold"``, and after a step ``"applied"`` (whether the action just taken
  was replaced by the fallback's) and ``"action"`` (the action the env executed).

With ``apply_fallback=True`` the wrapper replaces the agent's action by the fallback's in every
observation the guard rejected; with ``False`` it only reports. Typical use::

    guard = ReliabilityGuard(monitor, fallback=safe_controller)
    guard.calibrate(trained_observations, accept=0.95)
    env = GuardedEnv(gymnasium.make(...), guard)
    obs, info = env.reset(seed=0)
    obs, r, term, trunc, info = env.step(agent(obs))   # the fallback acted if info["guard"]["applied"]
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import numpy as np
import torch

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover - exercised only without gymnasium
    raise ImportError(
        "reliability_wrapper.integrations.gymnasium needs gymnasium: pip install 'reliability-wrapper[envs]'"
    ) from exc

from ..guard import ReliabilityGuard, _values
from ..keys import RELIABILITY, RND, flat_key

__all__ = ["GuardedEnv"]

GUARD = "guard"


class GuardedEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Report reliability and the guard's decision in ``info``; optionally act with the fallback.

    :param env: a single (not vectorised) gymnasium env whose observations the monitored policy takes.
    :param guard: the :class:`~reliability_wrapper.ReliabilityGuard` (with a threshold) deciding per step.
    :param apply_fallback: replace the agent's action by the fallback's where the guard rejects.
    """

    def __init__(self, env: gym.Env, guard: ReliabilityGuard, apply_fallback: bool = True) -> None:
        if not isinstance(guard, ReliabilityGuard):
            raise TypeError(f"guard must be a ReliabilityGuard, got {type(guard).__name__}")
        if isinstance(env, gym.vector.VectorEnv):
            raise TypeError("GuardedEnv wraps a single env; for batches call the guard on the batch itself")
        shape = getattr(env.observation_space, "shape", None)
        if shape is not None and tuple(shape) != tuple(guard.monitor.obs_shape):
            raise ValueError(f"the env's observations have shape {tuple(shape)}, the guarded policy takes {tuple(guard.monitor.obs_shape)}")
        # gym.make(env.spec) can rebuild the wrapper (check_env does); the guard is shared, not copied
        gym.utils.RecordConstructorArgs.__init__(self, guard=guard, apply_fallback=apply_fallback, _disable_deepcopy=True)
        gym.Wrapper.__init__(self, env)
        self.guard = guard
        self.apply_fallback = bool(apply_fallback)
        self._obs: torch.Tensor | None = None
        self._fallback = False

    def _batch(self, obs: Any) -> torch.Tensor:
        p = next(self.guard.monitor.policy.parameters(), None)
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0)
        return x.to(p.device) if p is not None else x

    def _assess(self, obs: Any, info: dict[str, Any]) -> dict[str, Any]:
        x = self._batch(obs)
        out = self.guard.monitor.score(x)
        self._fallback = bool(self.guard.decide(_values(out, self.guard.tap, self.guard.kind))[0])
        self._obs = x
        info = dict(info)
        for kind, scores in ((RELIABILITY, out.reliability), (RND, out.rnd)):
            floats = {tap: float(v[0]) for tap, v in scores.items()}
            info[kind] = floats
            info.update({flat_key(kind, tap): v for tap, v in floats.items()})
        info[GUARD] = {"fallback": self._fallback, "threshold": self.guard.threshold}
        return info

    def _fallback_action(self) -> Any:
        assert self._obs is not None
        space = self.action_space  # a zero action of the space's shape and dtype (no draw from its RNG)
        like = torch.as_tensor(np.zeros((1, *(space.shape or ())), dtype=space.dtype or np.float32))
        a = self.guard.fallback_actions(self._obs, like.to(self._obs.device))[0].cpu().numpy()
        if isinstance(self.action_space, spaces.Discrete):
            return int(a)
        return a.astype(self.action_space.dtype) if self.action_space.dtype is not None else a

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the env and the guard's hysteresis; score the first observation.

        :return: ``(observation, info)`` with the scores and ``info["guard"]``.
        """
        obs, info = self.env.reset(seed=seed, options=options)
        self.guard.reset()
        return obs, self._assess(obs, info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step with the agent's action, or the fallback's where the guard rejected the current observation.

        :return: the env's step with the next observation's scores and the guard's decision in ``info``.
        """
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        applied = self.apply_fallback and self._fallback
        taken = self._fallback_action() if applied else action
        obs, reward, terminated, truncated, info = self.env.step(taken)
        info = self._assess(obs, info)
        info[GUARD].update({"applied": applied, "action": taken})
        return obs, reward, terminated, truncated, info
