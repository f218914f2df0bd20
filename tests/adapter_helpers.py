"""Helpers shared by the adapter tests (SB3, rsl_rl, TorchRL).

``DictObsVectorEnv`` turns the Box observation of a vector env into this package's Dict layout
``{"state": Box(D), "perception": Box(0, 1, (1, H, W))}`` (the perception channel is a
deterministic function of the state), so the adapters' Dict paths are tested before the
obstacle-avoidance tasks exist.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector.utils import batch_space
from torch import Tensor

import diffaero_envs  # noqa: F401  (registers the ids)

ENV_ID = "DiffAero/PositionControl-v0"
IMAGE = (1, 4, 4)
# Small box, long control period, short time limit: random actions give both terminations
# (leaving the box) and truncations (time limit) within a few steps.
SHORT = {"half_size": 0.6, "dt": 0.1, "max_episode_steps": 8}


def make_vec(num_envs: int = 4, **kwargs: Any):
    """``gym.make_vec`` of PositionControl (``pmc`` unless ``dynamics`` is given)."""
    kwargs.setdefault("dynamics", "pmc")
    return gym.make_vec(
        ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs
    )


def random_actions(num_envs: int, act_dim: int, generator: torch.Generator) -> Tensor:
    """Uniform normalized actions in [-1, 1]."""
    return 2.0 * torch.rand(num_envs, act_dim, generator=generator) - 1.0


def _image(obs: Tensor) -> Tensor:
    n = obs.shape[0]
    base = torch.sigmoid(obs[:, :1]).reshape(n, 1, 1, 1)
    return base.expand(n, *IMAGE).clone()


def to_dict_obs(obs: Tensor) -> dict[str, Tensor]:
    """The Dict observation of a batched Box observation."""
    return {"state": obs, "perception": _image(obs)}


class DictObsVectorEnv:
    """A vector env with ``Dict`` observations over a Box-observation vector env."""

    def __init__(self, env: Any) -> None:
        self.env = env
        box = env.single_observation_space
        self.single_observation_space = spaces.Dict(
            {"state": box, "perception": spaces.Box(0.0, 1.0, IMAGE, dtype=np.float32)}
        )
        self.observation_space = batch_space(self.single_observation_space, env.num_envs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, **kwargs: Any) -> tuple[dict[str, Tensor], dict]:
        obs, info = self.env.reset(**kwargs)
        return to_dict_obs(obs), info

    def step(self, actions: Any) -> tuple[dict[str, Tensor], Tensor, Tensor, Tensor, dict]:
        obs, reward, terminated, truncated, info = self.env.step(actions)
        info = dict(info)
        info["final_obs"] = to_dict_obs(info["final_obs"])
        return to_dict_obs(obs), reward, terminated, truncated, info


MA_ENV_ID = "DiffAero/MultiAgentPositionControl-v0"
# The multi-agent start lattice needs a larger box (collision radius between start cells).
SHORT_MA = {**SHORT, "half_size": 2.0}


def has_multi_agent() -> bool:
    """Whether the multi-agent PositionControl id and ``diffaero_envs.parallel_env`` exist."""
    from diffaero_envs.registration import ENV_TABLE

    return hasattr(diffaero_envs, "parallel_env") and MA_ENV_ID in ENV_TABLE


def make_parallel(num_envs: int = 4, n_agents: int = 3, **kwargs: Any):
    """The batched PettingZoo env of multi-agent PositionControl (``pmc`` by default)."""
    kwargs.setdefault("dynamics", "pmc")
    return diffaero_envs.parallel_env(MA_ENV_ID, n_agents=n_agents, num_envs=num_envs, **kwargs)
