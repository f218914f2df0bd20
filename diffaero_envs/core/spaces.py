"""Gymnasium spaces of one env (``single_*``) built from a task's bounds."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from diffaero_envs.core.batched_env import BatchedEnv


def single_action_space(env: BatchedEnv, dtype: type = np.float32) -> spaces.Box:
    """``Box(-1, 1, (act_dim,))`` (multi-agent: per agent)."""
    return spaces.Box(-1.0, 1.0, (env.action_dim,), dtype)


def single_observation_space(env: BatchedEnv, dtype: type = np.float32) -> spaces.Space:
    """The observation space of one env (one agent), with the task's finite bounds.

    ``task.observation_bounds()`` returns ``(low, high)`` arrays for a ``Box`` observation, or a
    dict ``name -> (low, high)`` for a ``Dict`` observation (e.g. ``{"state", "perception"}``).
    """
    bounds = env.task.observation_bounds()
    if isinstance(bounds, dict):
        return spaces.Dict(
            {
                k: spaces.Box(lo.astype(dtype), hi.astype(dtype), dtype=dtype)
                for k, (lo, hi) in bounds.items()
            }
        )
    low, high = bounds
    return spaces.Box(low.astype(dtype), high.astype(dtype), dtype=dtype)


def single_state_space(env: BatchedEnv, dtype: type = np.float32) -> spaces.Box:
    """The privileged-state Box of one env."""
    low, high = env.task.state_bounds()
    return spaces.Box(low.astype(dtype), high.astype(dtype), dtype=dtype)
