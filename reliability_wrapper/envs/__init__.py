"""The point-mass goal task (paper Sec. 3.1-3.3): one env, a batched env, a state sampler.

Importing this subpackage registers ``reliability_wrapper/PointMassGoal-v0``:
``gymnasium.make(ENV_ID)`` gives :class:`PointMassGoalEnv` and
``gymnasium.make_vec(ENV_ID, num_envs)`` gives :class:`PointMassVecEnv` (the
numpy-batched env; ``vectorization_mode="sync"`` gives gymnasium's own).
Needs gymnasium and numpy; :func:`make_sb3_vec_env` imports stable-baselines3
when called.
"""

from gymnasium.envs.registration import register, registry

from .pointmass import (
    ARENA_HALF,
    FORCES,
    GOAL_RADIUS,
    MAX_STEPS,
    N_ACTIONS,
    OBS_DIM,
    PointMassGoalEnv,
    decode_observation,
    frame_from_state,
    grid_starts,
    observation_from_state,
    ring_starts,
)
from .samplers import ConsistentStateSampler, consistent_frames
from .vector import PointMassBatch, PointMassVecEnv, make_sb3_vec_env

ENV_ID = "reliability_wrapper/PointMassGoal-v0"

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="reliability_wrapper.envs.pointmass:PointMassGoalEnv",
        vector_entry_point="reliability_wrapper.envs.vector:PointMassVecEnv",
    )

__all__ = [
    "ARENA_HALF",
    "ENV_ID",
    "FORCES",
    "GOAL_RADIUS",
    "MAX_STEPS",
    "N_ACTIONS",
    "OBS_DIM",
    "ConsistentStateSampler",
    "PointMassBatch",
    "PointMassGoalEnv",
    "PointMassVecEnv",
    "consistent_frames",
    "decode_observation",
    "frame_from_state",
    "grid_starts",
    "make_sb3_vec_env",
    "observation_from_state",
    "ring_starts",
]
