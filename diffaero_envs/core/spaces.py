"""Gymnasium spaces of one env (``single_*``) and of one agent (``agent_*``) from task bounds.

For single-agent tasks both coincide. For multi-agent tasks an ``agent_*`` space describes one
agent in one world (PettingZoo's per-agent spaces) and a ``single_*`` space one world of the
Gymnasium vector env, with a leading agent axis: action ``(A, act_dim)``, observation
``(A, ...)``.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from diffaero_envs.core.batched_env import BatchedEnv


def agent_action_space(env: BatchedEnv, dtype: type = np.float32) -> spaces.Box:
    """``Box(-1, 1, (act_dim,))``: the normalized action of one agent."""
    return spaces.Box(-1.0, 1.0, (env.action_dim,), dtype)


def agent_observation_space(env: BatchedEnv, dtype: type = np.float32) -> spaces.Space:
    """The observation space of one agent, with the task's finite bounds.

    ``task.observation_bounds()`` returns ``(low, high)`` arrays for a ``Box`` observation, or a
    dict ``name -> (low, high)`` for a ``Dict`` observation (e.g. ``{"state", "perception"}``).
    """
    bounds = env.task.observation_bounds()
    if isinstance(bounds, dict):
        return spaces.Dict({k: _box(lo, hi, dtype) for k, (lo, hi) in bounds.items()})
    return _box(*bounds, dtype)


def single_action_space(env: BatchedEnv, dtype: type = np.float32) -> spaces.Box:
    """One env's action: ``Box(-1, 1, (act_dim,))``, multi-agent ``(A, act_dim)``."""
    shape = (env.n_agents, env.action_dim) if env.multi_agent else (env.action_dim,)
    return spaces.Box(-1.0, 1.0, shape, dtype)


def single_observation_space(env: BatchedEnv, dtype: type = np.float32) -> spaces.Space:
    """One env's observation (multi-agent: the agent space stacked along a leading axis A)."""
    if not env.multi_agent:
        return agent_observation_space(env, dtype)
    bounds = env.task.observation_bounds()
    n = env.n_agents
    if isinstance(bounds, dict):
        return spaces.Dict(
            {k: _box(_tile(lo, n), _tile(hi, n), dtype) for k, (lo, hi) in bounds.items()}
        )
    low, high = bounds
    return _box(_tile(low, n), _tile(high, n), dtype)


def single_state_space(env: BatchedEnv, dtype: type = np.float32) -> spaces.Box:
    """The privileged-state Box of one env (multi-agent: the global state)."""
    low, high = env.task.state_bounds()
    return _box(low, high, dtype)


def _box(low: np.ndarray, high: np.ndarray, dtype: type) -> spaces.Box:
    return spaces.Box(low.astype(dtype), high.astype(dtype), dtype=dtype)


def _tile(x: np.ndarray, n: int) -> np.ndarray:
    return np.broadcast_to(x, (n, *x.shape)).copy()
