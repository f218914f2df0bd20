"""The PettingZoo ``ParallelEnv`` over :class:`BatchedEnv` for multi-agent tasks (SPEC.md 8).

``num_envs=None`` gives PettingZoo's own one-world numpy view; an integer ``num_envs`` gives the
batched torch extension. :func:`parallel_env` builds either from a registered id.
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from torch import Tensor

from diffaero_envs.config import build_config, validate_seed
from diffaero_envs.core.batched_env import BatchedEnv
from diffaero_envs.core.spaces import agent_action_space, agent_observation_space
from diffaero_envs.tasks.base import Task

# info keys that describe the whole world; the batched view shares them between agents
_SHARED_INFO = (
    "team_reward",
    "team_diff_reward",
    "state",
    "final_state",
    "_final_obs",
    "success",
    "episode_stats",
    "_episode_stats",
    "reset_mask",
    "nonfinite",
)

# why there is no "human" mode (PettingZoo's render_test asks for it first, so it does not apply)
_NO_HUMAN = (
    "; there is no 'human' mode: the envs are headless (no window, as on training servers), "
    "so show the rgb_array frames yourself (pettingzoo.test.render_test, which asks for "
    "'human' first, does not apply; tests/api/test_pettingzoo.py runs its checks on rgb_array)"
)


class DiffAeroParallelEnv(ParallelEnv):
    """A multi-agent task as a PettingZoo ``ParallelEnv``, one world or a batch of worlds.

    Agents are ``possible_agents = ["drone_0", …, "drone_{n−1}"]``; every dict below is keyed by
    them. ``observation_space(agent)`` / ``action_space(agent)`` describe one agent in one world
    (the same cached object on every call), ``state_space`` the global state of one world
    (``state()``, for centralized critics).

    **One-world view** (``num_envs=None``, the default; PettingZoo's API): numpy float32
    observations ``(D,)`` (or dicts of arrays, e.g. ``{"state", "perception"}``) and states,
    Python ``float`` rewards and ``bool`` terminations / truncations, actions are per-agent
    arrays ``(act_dim,)``. Episodes end for all agents together (termination and truncation
    are per world): finished agents are removed from ``agents``, there is no autoreset, and
    ``step`` after the end raises (call ``reset``). ``max_cycles`` (settable) is the episode
    step limit. ``infos[agent]`` holds ``diff_reward`` and ``team_reward`` (floats),
    ``success``, ``nonfinite`` (bools) and ``reward_terms`` (floats per term). ``reset``
    accepts and ignores ``options`` (PettingZoo's tests pass arbitrary ones). Runs under
    ``torch.no_grad()``.

    **Batched extension** (``num_envs=N``): every value is a torch tensor with a leading env
    axis on the env device: observations ``[N, D]`` per agent (dict observations: a dict of
    such tensors), rewards ``[N]``, terminations /
    truncations ``[N]`` bool (identical for all agents of a world), actions ``[N, act_dim]``
    tensors per agent (they may carry grad). ``agents == possible_agents`` always: finished
    worlds are reset in the same step (same-step autoreset), their terminal observation is in
    ``infos[agent]["final_obs"]`` (mask ``infos[agent]["_final_obs"]``, with gradient). Each
    ``infos[agent]`` also has ``diff_reward`` ``[N]`` (the differentiable reward, graph-connected
    through the shared dynamics) and ``reward_terms``; the world-level ``team_reward``,
    ``team_diff_reward``, ``state``, ``final_state``, ``success``, ``episode_stats`` (mask
    ``_episode_stats``), ``reset_mask`` and ``nonfinite`` are the same objects in every agent's
    info. ``state()`` is ``[N, S]``.
    ``reset(seed, options={"reset_mask": m})`` resets the masked worlds only (other option keys
    are ignored, as in the one-world view). ``render_mode="human"`` is refused: the envs are
    headless, so PettingZoo's ``render_test`` (it asks for ``"human"`` first) does not apply.
    Envs pickle with the standard :mod:`pickle` (an unpickled env continues the same
    trajectory). Call
    :meth:`detach` between differentiable rollouts; see :class:`BatchedEnv` for the full
    gradient contract.

    Args:
        task_cls: a multi-agent task class (``task_cls.multi_agent`` is True).
        env_id: the registered id (for messages and ``metadata``).
        n_agents: drones per world (>= 2).
        num_envs: ``None`` for the one-world numpy view, an int for the batched extension.
        max_cycles: episode step limit (default: the task's time limit).
        render_mode: ``None`` or ``"rgb_array"`` (a chase camera behind agent 0).
        **kwargs: task config options (``dynamics``, ``device``, ``seed``, ...).

    """

    def __init__(
        self,
        task_cls: type[Task],
        env_id: str = "",
        n_agents: int = 4,
        num_envs: int | None = None,
        max_cycles: int | None = None,
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        name = env_id or task_cls.__name__
        if not getattr(task_cls, "multi_agent", False):
            raise ValueError(
                f"{name} is a single-agent task; use gym.make / gym.make_vec for it "
                "(parallel_env is for multi-agent ids)"
            )
        modes = list(task_cls.render_modes)
        if render_mode is not None and render_mode not in modes:
            raise ValueError(
                f"render_mode {render_mode!r} is not supported by {name}; "
                f"use None{' or one of ' + str(modes) if modes else ''}"
                + (_NO_HUMAN if render_mode == "human" else "")
            )
        self.batched = num_envs is not None
        if not self.batched:
            if kwargs.get("autoreset", False):
                raise ValueError(
                    "the one-world view (num_envs=None) has no autoreset; pass num_envs=N "
                    "for the batched extension with same-step autoreset"
                )
            kwargs["autoreset"] = False
        kwargs.update(num_envs=1 if num_envs is None else num_envs, n_agents=n_agents)
        if "seed" in kwargs:  # the one seed rule; numpy ints as Python ints
            kwargs["seed"] = validate_seed(kwargs["seed"])
        if max_cycles is not None:
            kwargs["max_episode_steps"] = max_cycles
        self.core = BatchedEnv(task_cls, build_config(task_cls.config_cls, kwargs, env_id))
        self.render_mode = render_mode
        self._renderer = None
        if render_mode is not None:
            self._renderer = self.core.task.make_renderer(self.core, render_mode)
        self.metadata = {
            "name": getattr(task_cls, "pettingzoo_name", name),
            "render_modes": modes,
            "render_fps": round(1.0 / self.core.dt),
            "is_parallelizable": True,
        }
        self.num_envs = num_envs
        self.possible_agents = [f"drone_{i}" for i in range(self.core.n_agents)]
        self.agents: list[str] = list(self.possible_agents) if self.batched else []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        np_dtype = np.float64 if self.batched and self.core.dtype == torch.float64 else np.float32
        self.observation_spaces = {
            a: agent_observation_space(self.core, np_dtype) for a in self.possible_agents
        }
        self.action_spaces = {
            a: agent_action_space(self.core, np_dtype) for a in self.possible_agents
        }
        low, high = self.core.task.state_bounds()
        self.state_space = spaces.Box(low.astype(np_dtype), high.astype(np_dtype), dtype=np_dtype)
        self._action_shape = (
            (self.core.action_dim,) if not self.batched else (num_envs, self.core.action_dim)
        )
        self._state: Tensor = self.core.get_state()

    # -- spaces and settings ----------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Space:
        """One agent's observation in one world (the same object on every call)."""
        return self.observation_spaces[self._check_agent(agent)]

    def action_space(self, agent: str) -> spaces.Box:
        """One agent's normalized action ``Box(-1, 1, (act_dim,))`` (the same object always)."""
        return self.action_spaces[self._check_agent(agent)]

    @property
    def max_cycles(self) -> int:
        """The episode step limit (all agents truncate when a world reaches it)."""
        return self.core.max_steps

    @max_cycles.setter
    def max_cycles(self, steps: int) -> None:
        config = dataclasses.replace(self.core.config, max_episode_steps=steps)  # validates
        self.core.config = self.core.task.config = config
        self.core.max_steps = self.core.task.max_steps

    @property
    def device(self) -> torch.device:
        """The torch device of the simulation."""
        return self.core.device

    # -- API --------------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, Any], dict[str, dict]]:
        """Start new episodes; ``seed`` re-seeds the env's generator."""
        validate_seed(seed)
        if isinstance(seed, np.integer):
            seed = int(seed)
        if self.batched:  # only reset_mask means something; PettingZoo's tests pass others
            mask = (options or {}).get("reset_mask")
            obs, info = self.core.reset(seed=seed, options={"reset_mask": mask})
        else:  # one world: PettingZoo's tests pass arbitrary options, which mean nothing here
            obs, info = self.core.reset(seed=seed)
        self.agents = list(self.possible_agents)
        self._state = info["state"]
        per_agent = _per_agent(obs) if self.batched else _world_numpy(obs)
        return dict(zip(self.possible_agents, per_agent, strict=True)), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance every world one step with one action per live agent."""
        if not self.agents:
            raise RuntimeError(
                "every agent has finished (the episode ended); call reset() before step()"
            )
        action = self._stack(actions)
        if self.batched:
            out = self.core.step(action)
        else:
            with torch.no_grad():
                out = self.core.step(action)
        self._state = out[4]["state"]
        return self._batched_out(*out) if self.batched else self._world_out(*out)

    def state(self) -> np.ndarray | Tensor:
        """The global state: ``[S]`` numpy (one world) or ``[N, S]`` torch (batched)."""
        return self._state if self.batched else _numpy(self._state[0])

    def detach(self) -> None:
        """Cut the autograd graph of every world (between differentiable rollouts)."""
        self.core.detach()

    def render(self) -> np.ndarray | tuple[np.ndarray, ...] | None:
        """The chase frame ``[H, W, 3]`` uint8 (``render_mode="rgb_array"``), else ``None``.

        The camera follows agent 0; the batched env returns one frame per world.
        """
        if self._renderer is None:
            return None
        if not self.batched:
            return self._renderer.render(env=0)
        return tuple(self._renderer.render(env=i) for i in range(self.num_envs))

    def close(self) -> None:
        """Nothing to release: all state is tensors."""

    # -- conversions ------------------------------------------------------------------------
    def _check_agent(self, agent: Any) -> str:
        if agent not in self._index:
            raise ValueError(f"unknown agent {agent!r}; the agents are {self.possible_agents}")
        return agent

    def _stack(self, actions: Any) -> Tensor | np.ndarray:
        """Per-agent actions -> ``[N, n, act_dim]``, with errors that name the agent."""
        if not isinstance(actions, dict):
            raise TypeError(f"actions must be a dict agent -> action, got {type(actions).__name__}")
        unknown = [a for a in actions if a not in self._index]
        if unknown:
            raise ValueError(
                f"actions for unknown agent(s) {unknown}; the agents are {self.possible_agents}"
            )
        missing = [a for a in self.possible_agents if a not in actions]
        if missing:
            raise ValueError(
                f"actions missing for agent(s) {missing}: every live agent must act each step"
            )
        values = [actions[a] for a in self.possible_agents]
        for agent, value in zip(self.possible_agents, values, strict=True):
            _check_agent_action(agent, value, self._action_shape)
        if all(isinstance(v, Tensor) for v in values):
            stacked = torch.stack(values, dim=-2)
        else:
            stacked = np.stack([np.asarray(v) for v in values], axis=-2)
        return stacked if self.batched else stacked[None]

    def _world_out(self, obs: Tensor, reward: Tensor, term: Tensor, trunc: Tensor, info: dict):
        """The one-world numpy/Python view of a batched step of one world."""
        agents = self.possible_agents
        obs_np, rew = _world_numpy(obs), reward[0].tolist()
        diff, team = info["diff_reward"][0].tolist(), float(info["team_reward"][0])
        terms = {k: v[0].tolist() for k, v in info["reward_terms"].items()}
        success, nonfinite = bool(info["success"][0]), bool(info["nonfinite"][0])
        terminated, truncated = bool(term[0]), bool(trunc[0])
        infos = {
            a: {
                "diff_reward": diff[i],
                "team_reward": team,
                "success": success,
                "nonfinite": nonfinite,
                "reward_terms": {k: v[i] for k, v in terms.items()},
            }
            for i, a in enumerate(agents)
        }
        if terminated or truncated:
            self.agents = []
        return (
            {a: obs_np[i] for i, a in enumerate(agents)},
            {a: rew[i] for i, a in enumerate(agents)},
            dict.fromkeys(agents, terminated),
            dict.fromkeys(agents, truncated),
            infos,
        )

    def _batched_out(self, obs: Tensor, reward: Tensor, term: Tensor, trunc: Tensor, info: dict):
        """Per-agent views of the batched step (tensors with a leading env axis)."""
        agents = self.possible_agents
        shared = {k: info[k] for k in _SHARED_INFO}
        final_obs = _per_agent(info["final_obs"])
        diff = info["diff_reward"].unbind(1)
        terms = {k: v.unbind(1) for k, v in info["reward_terms"].items()}
        infos = {
            a: {
                "final_obs": final_obs[i],
                "diff_reward": diff[i],
                "reward_terms": {k: v[i] for k, v in terms.items()},
                **shared,
            }
            for i, a in enumerate(agents)
        }
        return (
            dict(zip(agents, _per_agent(obs), strict=True)),
            dict(zip(agents, reward.unbind(1), strict=True)),
            dict.fromkeys(agents, term),
            dict.fromkeys(agents, trunc),
            infos,
        )


def _check_agent_action(agent: str, value: Any, shape: tuple[int, ...]) -> None:
    """Shape and dtype of one agent's action, naming the agent (values are checked later)."""
    if isinstance(value, Tensor):
        if value.is_complex() or not value.is_floating_point():
            raise TypeError(f"action of {agent} has dtype {value.dtype}; use a float tensor")
        got = tuple(value.shape)
    else:
        if value is None or isinstance(value, (str, bytes)):
            raise TypeError(f"action of {agent} is {value!r}; pass a float array of {shape}")
        array = np.asarray(value)
        if array.dtype.kind != "f":
            raise TypeError(f"action of {agent} has dtype {array.dtype}; use a float array")
        got = array.shape
    if got != shape:
        raise ValueError(f"action of {agent} has shape {got}, expected {shape}")


def _numpy(x: Tensor) -> np.ndarray:
    return x.detach().cpu().numpy().astype(np.float32, copy=True)


def _per_agent(obs: Tensor | dict[str, Tensor]) -> list[Any]:
    """``[N, n, ...]`` observations (or a dict of them) -> one ``[N, ...]`` entry per agent."""
    if isinstance(obs, dict):
        parts = {k: v.unbind(1) for k, v in obs.items()}
        n = len(next(iter(parts.values())))
        return [{k: v[i] for k, v in parts.items()} for i in range(n)]
    return list(obs.unbind(1))


def _world_numpy(obs: Tensor | dict[str, Tensor]) -> list[Any]:
    """World 0 of ``[1, n, ...]`` observations (or a dict of them) as numpy, per agent."""
    if isinstance(obs, dict):
        arrays = {k: _numpy(v[0]) for k, v in obs.items()}
        n = len(next(iter(arrays.values())))
        return [{k: a[i] for k, a in arrays.items()} for i in range(n)]
    world = _numpy(obs[0])
    return [world[i] for i in range(world.shape[0])]


def parallel_env(
    env_id: str, n_agents: int = 4, num_envs: int | None = None, **kwargs: Any
) -> DiffAeroParallelEnv:
    """The PettingZoo ``ParallelEnv`` of a registered multi-agent id.

    ``num_envs=None`` gives the one-world numpy view (PettingZoo's API), an integer the batched
    torch extension; see :class:`DiffAeroParallelEnv`. Example::

        env = diffaero_envs.parallel_env("DiffAero/MultiAgentPositionControl-v0", n_agents=4)
        obs, infos = env.reset(seed=0)
    """
    from diffaero_envs.registration import ENV_TABLE  # the table imports the tasks

    if env_id not in ENV_TABLE:
        close = difflib.get_close_matches(str(env_id), list(ENV_TABLE), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        multi = [k for k, v in ENV_TABLE.items() if getattr(v, "multi_agent", False)]
        raise ValueError(f"unknown env id {env_id!r}.{hint} Multi-agent ids: {multi}")
    return DiffAeroParallelEnv(
        ENV_TABLE[env_id], env_id=env_id, n_agents=n_agents, num_envs=num_envs, **kwargs
    )
