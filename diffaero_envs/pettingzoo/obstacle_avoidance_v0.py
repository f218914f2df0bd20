"""Multi-agent Obstacle Avoidance (``DiffAero/MultiAgentObstacleAvoidance-v0``) as a PettingZoo env.

See :class:`diffaero_envs.tasks.multi_agent_obstacle_avoidance.MultiAgentObstacleAvoidance` for
the task and :class:`diffaero_envs.core.parallel_env.DiffAeroParallelEnv` for the two views.
Observations are ``Dict(state=Box, perception=Box)`` per agent.
"""

from __future__ import annotations

from typing import Any

from pettingzoo import AECEnv
from pettingzoo.utils.conversions import parallel_to_aec

from diffaero_envs.core.parallel_env import DiffAeroParallelEnv
from diffaero_envs.core.parallel_env import parallel_env as _parallel_env

ENV_ID = "DiffAero/MultiAgentObstacleAvoidance-v0"


def parallel_env(
    n_agents: int = 4, num_envs: int | None = None, **kwargs: Any
) -> DiffAeroParallelEnv:
    """The ``ParallelEnv``: one world (``num_envs=None``, numpy) or N worlds (torch)."""
    return _parallel_env(ENV_ID, n_agents=n_agents, num_envs=num_envs, **kwargs)


def env(**kwargs: Any) -> AECEnv:
    """The AEC view of the one-world ``ParallelEnv`` (``parallel_to_aec``)."""
    if kwargs.get("num_envs") is not None:
        raise ValueError("the AEC view has one world; use parallel_env(num_envs=N) for batches")
    return parallel_to_aec(parallel_env(**kwargs))


raw_env = env
