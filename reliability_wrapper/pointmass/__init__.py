"""Everything specific to the paper's point-mass goal task (Sec. 3.1-3.3 and 6).

Importing this subpackage registers ``reliability_wrapper/PointMassGoal-v0``:
``gymnasium.make(ENV_ID)`` gives :class:`PointMassGoalEnv` and
``gymnasium.make_vec(ENV_ID, num_envs)`` gives :class:`PointMassVecEnv` (the
numpy-batched env; ``vectorization_mode="sync"`` gives gymnasium's own).

- :mod:`.env`: the task (dynamics, reward, observation, ring and grid starts).
- :mod:`.vector`: many copies stepped at once; :mod:`.sb3`: an SB3 ``VecEnv`` over it.
- :mod:`.sampler`: physically consistent irrelevant states for the forget loss.
- :mod:`.rollout`: grid/ring roll-outs and score maps; :mod:`.regions`: arena masks.
- :mod:`.sparse`: the sparse-reward variant (``reliability_wrapper/SparsePointMass-v0``).
- :mod:`.controller`: a hand-written goal-seeking controller; :mod:`.plots`: figures.

Needs gymnasium, numpy and scipy; :mod:`.plots` needs matplotlib, :mod:`.sb3` stable-baselines3.
"""

from gymnasium.envs.registration import register, registry

from .controller import goal_seeking_policy
from .env import (
    ARENA_HALF,
    FORCES,
    GOAL_RADIUS,
    MAX_STEPS,
    N_ACTIONS,
    OBS_DIM,
    RING_INNER,
    RING_OUTER,
    PointMassGoalEnv,
    decode_observation,
    frame_from_state,
    grid_starts,
    is_outside,
    observation_from_state,
    ring_starts,
)
from .regions import inside_arena, on_ring, outside_arena, quadrant_of
from .rollout import RolloutResult, ScoreMap, evaluate_grid, evaluate_ring, rollout, score_map
from .sampler import ConsistentStateSampler, consistent_frames
from .sparse import SparsePointMassEnv, SparsePointMassVecEnv
from .vector import PointMassBatch, PointMassVecEnv

ENV_ID = "reliability_wrapper/PointMassGoal-v0"
SPARSE_ENV_ID = "reliability_wrapper/SparsePointMass-v0"

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="reliability_wrapper.pointmass.env:PointMassGoalEnv",
        vector_entry_point="reliability_wrapper.pointmass.vector:PointMassVecEnv",
    )
if SPARSE_ENV_ID not in registry:
    register(
        id=SPARSE_ENV_ID,
        entry_point="reliability_wrapper.pointmass.sparse:SparsePointMassEnv",
        vector_entry_point="reliability_wrapper.pointmass.sparse:SparsePointMassVecEnv",
    )


def make_sb3_vec_env(num_envs: int, seed: int | None = None, **env_kwargs):  # noqa: ANN201 - SB3 type is lazy
    """An SB3 ``VecEnv`` of ``num_envs`` batched copies (imports stable-baselines3 here).

    See :func:`reliability_wrapper.pointmass.sb3.make_sb3_vec_env`.
    """
    from .sb3 import make_sb3_vec_env as make

    return make(num_envs, seed, **env_kwargs)


__all__ = [
    "ARENA_HALF",
    "ENV_ID",
    "FORCES",
    "GOAL_RADIUS",
    "MAX_STEPS",
    "N_ACTIONS",
    "OBS_DIM",
    "RING_INNER",
    "RING_OUTER",
    "ConsistentStateSampler",
    "PointMassBatch",
    "PointMassGoalEnv",
    "PointMassVecEnv",
    "RolloutResult",
    "SPARSE_ENV_ID",
    "ScoreMap",
    "SparsePointMassEnv",
    "SparsePointMassVecEnv",
    "consistent_frames",
    "decode_observation",
    "evaluate_grid",
    "evaluate_ring",
    "frame_from_state",
    "goal_seeking_policy",
    "grid_starts",
    "inside_arena",
    "is_outside",
    "make_sb3_vec_env",
    "observation_from_state",
    "on_ring",
    "outside_arena",
    "quadrant_of",
    "ring_starts",
    "rollout",
    "score_map",
]
