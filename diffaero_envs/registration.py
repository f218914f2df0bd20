"""The one registration table: env id -> task class (DESIGN.md section 2).

Importing :mod:`diffaero_envs` registers every id with Gymnasium, with both an ``entry_point``
(the numpy one-world view for ``gym.make``) and a ``vector_entry_point`` (the batched torch env
for ``gym.make_vec``).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import gymnasium as gym

from diffaero_envs.core.single_env import DiffAeroEnv
from diffaero_envs.core.vector_env import DiffAeroVectorEnv
from diffaero_envs.tasks.base import Task
from diffaero_envs.tasks.multi_agent_obstacle_avoidance import MultiAgentObstacleAvoidance
from diffaero_envs.tasks.obstacle_avoidance import ObstacleAvoidance, ObstacleAvoidanceRoom
from diffaero_envs.tasks.position_control import MultiAgentPositionControl, PositionControl
from diffaero_envs.tasks.racing import Racing
from diffaero_envs.tasks.racing_depth import RacingDepth

ENV_TABLE: dict[str, type[Task]] = {
    "DiffAero/PositionControl-v0": PositionControl,
    "DiffAero/ObstacleAvoidance-v0": ObstacleAvoidance,
    "DiffAero/ObstacleAvoidanceRoom-v0": ObstacleAvoidanceRoom,
    "DiffAero/Racing-v0": Racing,
    "DiffAero/RacingDepth-v0": RacingDepth,
    "DiffAero/MultiAgentPositionControl-v0": MultiAgentPositionControl,
    "DiffAero/MultiAgentObstacleAvoidance-v0": MultiAgentObstacleAvoidance,
}


def make_single(env_id: str, **kwargs: Any) -> DiffAeroEnv:
    """Entry point of ``gym.make(env_id)``: the one-world numpy view (single-agent ids only).

    A multi-agent id has no one-world Gymnasium ``Env`` (a ``gym.Env`` has one scalar reward):
    use ``gym.make_vec`` (batched ``[N, A, ...]`` tensors) or :func:`diffaero_envs.parallel_env`.
    """
    if getattr(ENV_TABLE[env_id], "multi_agent", False):
        raise ValueError(
            f"{env_id} is a multi-agent task and has no one-world gym.make view; use "
            f"gym.make_vec({env_id!r}, num_envs=N, n_agents=...) for batched [N, A, ...] "
            f"tensors, or diffaero_envs.parallel_env({env_id!r}) for the PettingZoo view"
        )
    return DiffAeroEnv(ENV_TABLE[env_id], env_id=env_id, **kwargs)


def make_vector(env_id: str, num_envs: int = 1, **kwargs: Any) -> DiffAeroVectorEnv:
    """Entry point of ``gym.make_vec(env_id, num_envs=N)``: the batched torch env."""
    return DiffAeroVectorEnv(ENV_TABLE[env_id], env_id=env_id, num_envs=num_envs, **kwargs)


def register_all() -> None:
    """Register every id of :data:`ENV_TABLE` with Gymnasium (idempotent)."""
    for env_id in ENV_TABLE:
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point=partial(make_single, env_id),
            vector_entry_point=partial(make_vector, env_id),
            disable_env_checker=False,
        )
