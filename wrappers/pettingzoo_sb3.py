"""PettingZoo -> Stable-Baselines3: parameter-shared multi-agent training, one slot per drone.

Every (world, agent) pair of the batched PettingZoo env (``diffaero_envs.parallel_env(id,
n_agents=A, num_envs=N)``, same-step autoreset) is one slot of an SB3 ``VecEnv`` with
``num_envs = N * A`` slots, world-major (slot ``k`` is world ``k // A``, agent
``possible_agents[k % A]``), so one SB3 policy is shared by all drones, as in PettingZoo's SB3
tutorials but on the env device and without SuperSuit. Per slot: that agent's observation (a
float32 array, or a dict of them), reward and action; ``dones`` is the world's
``terminated | truncated`` (all agents of a world finish together). For a finished slot the info
holds ``"terminal_observation"`` (the agent's pre-reset observation), ``"TimeLimit.truncated"``
(``truncated and not terminated``), ``"episode"`` (``r``: that agent's return, ``l``: length,
``t``: seconds) and ``"is_success"`` (the world's success). Steps run under ``torch.no_grad()``.

Install the library with ``pip install "diffaero-envs[sb3]"``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.wrappers.sb3 import BatchedSlotsVecEnv, float32_space, numpy_row, to_numpy

__all__ = ["PettingZooSb3VecEnv"]

Obs = Tensor | dict[str, Tensor]


def _stack_agents(per_agent: list[Obs]) -> Obs:
    """Per-agent ``[N, ...]`` values -> world-major slots ``[N * A, ...]``."""
    if isinstance(per_agent[0], dict):
        return {k: _stack_agents([o[k] for o in per_agent]) for k in per_agent[0]}
    stacked = torch.stack(per_agent, dim=1)  # [N, A, ...]
    return stacked.reshape(-1, *stacked.shape[2:])


class PettingZooSb3VecEnv(BatchedSlotsVecEnv):
    """An SB3 ``VecEnv`` whose ``N * A`` slots are the drones of a batched PettingZoo env.

    Args:
        env: ``diffaero_envs.parallel_env(id, n_agents=A, num_envs=N, ...)`` (the batched
            extension with same-step autoreset, the default). Every agent must have the same
            observation and action spaces (parameter sharing).

    """

    def __init__(self, env: Any) -> None:
        if getattr(env, "num_envs", None) is None:
            raise ValueError(
                "PettingZooSb3VecEnv needs the batched extension: "
                "diffaero_envs.parallel_env(id, n_agents=A, num_envs=N)"
            )
        self.env = env
        self.agents = list(env.possible_agents)
        self.num_worlds = int(env.num_envs)
        obs_space = env.observation_space(self.agents[0])
        act_space = env.action_space(self.agents[0])
        for agent in self.agents[1:]:
            same_obs = env.observation_space(agent) == obs_space
            if not same_obs or env.action_space(agent) != act_space:
                raise ValueError(f"agent {agent} has other spaces than {self.agents[0]}")
        self.device = torch.device(getattr(env, "device", "cpu"))
        self.render_mode = getattr(env, "render_mode", None)  # read by VecEnv.__init__
        super().__init__(self.num_worlds * len(self.agents), float32_space(obs_space), act_space)
        self._actions: Tensor | None = None
        self._returns = torch.zeros(self.num_envs, device=self.device)
        self._t_start = time.time()
        env.detach()

    def reset(self) -> np.ndarray | dict[str, np.ndarray]:
        """Reset every world; a seed from :meth:`seed` (first slot's) re-seeds the generator."""
        options = self._options[0] or None
        with torch.no_grad():
            obs, _ = self.env.reset(seed=self._seeds[0], options=options)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._returns.zero_()
        return to_numpy(_stack_agents([obs[a] for a in self.agents]))

    def step_async(self, actions: np.ndarray) -> None:
        """Queue actions ``(N * A, act_dim)`` (world-major) for :meth:`step_wait`."""
        a = torch.as_tensor(np.asarray(actions, dtype=np.float32), device=self.device)
        self._actions = a.reshape(self.num_worlds, len(self.agents), *a.shape[1:])

    def step_wait(self) -> tuple[Any, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Step every world; see the module docstring for the returned ``infos``."""
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async(actions)")
        per_agent = {agent: self._actions[:, i] for i, agent in enumerate(self.agents)}
        with torch.no_grad():
            obs, rewards, terminated, truncated, infos = self.env.step(per_agent)
        self._actions = None
        first = self.agents[0]
        info = infos[first]
        reward = _stack_agents([rewards[a] for a in self.agents]).to(torch.float32)
        self._returns += reward
        n_agents = len(self.agents)
        world = torch.stack(
            [
                terminated[first].float(),
                truncated[first].float(),
                info["episode_stats"]["length"].float(),
                info["episode_stats"]["success"].float(),
            ]
        ).repeat_interleave(n_agents, dim=1)  # world values per slot
        packed = torch.cat([reward[None], self._returns[None], world]).cpu().numpy()
        rew, ret, term, trunc, length, success = packed
        term, trunc = term > 0.5, trunc > 0.5
        dones = term | trunc
        self._returns = torch.where(torch.as_tensor(dones, device=self.device), 0.0, self._returns)
        out_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        done_idx = np.flatnonzero(dones)
        if done_idx.size:
            final = to_numpy(_stack_agents([infos[a]["final_obs"] for a in self.agents]))
            elapsed = round(time.time() - self._t_start, 6)
            for k in done_idx:
                out_infos[k] = {
                    "terminal_observation": numpy_row(final, k),
                    "TimeLimit.truncated": bool(trunc[k] and not term[k]),
                    "episode": {"r": float(ret[k]), "l": int(length[k]), "t": elapsed},
                    "is_success": bool(success[k] > 0.5),
                }
        next_obs = to_numpy(_stack_agents([obs[a] for a in self.agents]))
        return next_obs, rew.copy(), dones, out_infos
