"""The one registration table: env id -> task class (DESIGN.md section 2).

Importing :mod:`diffaero_envs` registers every id with Gymnasium, with both an ``entry_point``
(the numpy one-world view for ``gym.make``) and a ``vector_entry_point`` (the batched torch env
for ``gym.make_vec``), as ``"module:function"`` strings, so ``spec.to_json()`` round-trips.

``max_episode_steps`` has one meaning: the env's own episode limit in steps. Every spec holds the
task's default (``max_time / dt`` at default settings, e.g. 600 for PositionControl), so
``spec.max_episode_steps`` is set and ``TimeAwareObservation(gym.make(id))`` works. The keyword
of ``gym.make`` and ``gym.make_vec`` sets the env's limit; in ``gym.make`` Gymnasium's
``TimeLimit`` gets the same value, so both truncate on the same step (one truncation).
"""

from __future__ import annotations

import sys
import warnings
from types import FrameType
from typing import Any

import gymnasium as gym
from gymnasium.envs import registration as gym_registration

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


def default_max_episode_steps(env_id: str) -> int:
    """The task's episode limit at default settings, ``round(max_time / dt)`` (the spec's)."""
    config = ENV_TABLE[env_id].config_cls()
    if config.max_episode_steps is not None:
        return int(config.max_episode_steps)
    return int(round(config.max_time / config.dt))


def gymnasium_make_frame() -> FrameType | None:
    """The frame of the ``gymnasium.make`` call that is building this env, if any."""
    frame = sys._getframe(1)
    while frame is not None and frame.f_code is not gym_registration.make.__code__:
        frame = frame.f_back
    return frame


def _single_limit(env_id: str, kwargs: dict[str, Any]) -> None:
    """Give the one-world env the limit of the ``TimeLimit`` that ``gymnasium.make`` applies.

    Gymnasium keeps its ``max_episode_steps`` keyword for that wrapper and does not pass it to
    the entry point, so it is read from the ``make`` frame: the keyword sets the env's limit
    (``-1``: no ``TimeLimit``, the env's limit as configured). Without it the wrapper holds
    the spec's default; a ``max_time`` / ``dt`` that asks for a longer episode is cut there,
    and a warning says how to get it.
    """
    frame = gymnasium_make_frame()
    if frame is None:  # called directly: the env's limit as configured
        return
    keyword = frame.f_locals.get("max_episode_steps")
    if keyword is not None:
        if keyword != -1:
            kwargs["max_episode_steps"] = keyword
        return
    if kwargs.get("max_episode_steps") is not None:
        return
    limits = {k: kwargs[k] for k in ("max_time", "dt") if k in kwargs}
    config = ENV_TABLE[env_id].config_cls(**limits)
    steps, default = int(round(config.max_time / config.dt)), default_max_episode_steps(env_id)
    if steps > default:
        warnings.warn(
            f"{env_id}: max_time / dt gives {steps} steps, but gym.make applies "
            f"TimeLimit(spec.max_episode_steps={default}); pass max_episode_steps={steps} "
            "to gym.make for the longer episode",
            stacklevel=4,
        )


def make_single(env_id: str, **kwargs: Any) -> DiffAeroEnv:
    """Entry point of ``gym.make(env_id)``: the one-world numpy view (single-agent ids only).

    A multi-agent id has no one-world Gymnasium ``Env`` (a ``gym.Env`` has one scalar reward):
    use ``gym.make_vec`` (batched ``[N, A, ...]`` tensors) or :func:`diffaero_envs.parallel_env`.
    """
    _single_limit(env_id, kwargs)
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
            entry_point=f"{__name__}:make_single",
            vector_entry_point=f"{__name__}:make_vector",
            max_episode_steps=default_max_episode_steps(env_id),
            disable_env_checker=False,
            # env_id: which task the shared entry points build; max_episode_steps=None keeps
            # gym.make_vec from filling in the spec's value, so max_time / dt still set the limit
            kwargs={"env_id": env_id, "max_episode_steps": None},
        )
