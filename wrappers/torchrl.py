"""TorchRL adapter: the batched torch env as a native batched ``EnvBase`` (ECOSYSTEM.md section 5).

``batch_size = [num_envs]``, every spec carries the batch dimension, values stay torch tensors on
the env device (no numpy, no Python loop over envs). Keys:

===========================  ======================  ==========================================
key                          shape                   meaning
===========================  ======================  ==========================================
``"observation"``            ``[N, D]``              a ``Box`` observation (a ``Dict`` one gives
                                                     its keys instead, e.g. ``"state"``,
                                                     ``"perception"`` ``[N, 1, H, W]``)
``"privileged_state"``       ``[N, S]``              ``info["state"]``, for asymmetric critics
``"success"``                ``[N, 1]`` bool         the env's success flag of this step
``"action"``                 ``[N, act_dim]``        normalized actions in [-1, 1]
``"reward"``                 ``[N, 1]``              the RL reward (detached)
``"diff_reward"``            ``[N, 1]``              only with ``differentiable=True``: the
                                                     graph-carrying reward ``info["diff_reward"]``
``"done"``, ``"terminated"``,  ``[N, 1]`` bool       ``done = terminated | truncated``
``"truncated"``
===========================  ======================  ==========================================

TorchRL resets finished envs itself (``step_and_maybe_reset``, ``rollout``, collectors pass a
partial ``"_reset"`` mask), so the wrapped env must be built with ``autoreset=False``
(:func:`make_torchrl_env` does it): ``("next", "observation")`` at a done step is then the true
terminal observation and the following root observation is the reset one. ``set_seed(s)`` re-seeds
the env's generator (and resets every env).

Gradients: with ``differentiable=False`` (default) steps run under ``torch.no_grad()``. With
``differentiable=True`` a step keeps the autograd graph when grad mode is on and the actions
require grad, so ``"diff_reward"`` (and the observations, if the env was built with
``obs_with_grad=True``) backpropagate to the policy through ``env.rollout``; call
``env.detach()`` between rollouts.

Multi-agent tasks: :class:`MultiAgentTorchRLEnv` (built by :func:`make_torchrl_marl_env`) lays the
batched PettingZoo env out as TorchRL's PettingZoo wrapper and BenchMARL do: ``group_map =
{"agents": ["drone_0", ...]}``, the group ``"agents"`` (``batch_size [N, A]``) holds observations,
actions, rewards and the per-agent ``done``/``terminated``/``truncated`` that TorchRL's
multi-agent losses and value estimators read (``loss.set_keys(done=("agents", "done"),
terminated=("agents", "terminated"))``); the world's done flags and the global ``"state"`` sit at
the root.

TorchRL's own wrappers work too: ``torchrl.envs.GymEnv("DiffAero/...")`` (the one-world numpy
env; the env refuses ``frameskip`` with the ``TypeError`` TorchRL looks for, so
``GymEnv(..., frame_skip=k)`` repeats actions in TorchRL's wrapper) and ``GymWrapper`` over
``gym.make_vec(id, num_envs=N, autoreset_mode=AutoresetMode.DISABLED)`` (TorchRL's preferred
mode; it resets finished envs with ``reset_mask``). ``GymWrapper`` over the default same-step env
fails inside TorchRL 0.15: its same-step terminal-observation reader cannot take nested info
dicts (``reward_terms``, ``episode_stats``).

Install the library with ``pip install "diffaero-envs[torchrl]"``.
"""

from __future__ import annotations

import contextlib
from typing import Any

import gymnasium as gym
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from torch import Tensor

from diffaero_envs.wrappers._deps import require

_PURPOSE = "diffaero_envs.wrappers.torchrl (TorchRL)"
_envs = require("torchrl.envs", "torchrl", _PURPOSE)
_data = require("torchrl.data", "torchrl", _PURPOSE)
_tensordict = require("tensordict", "torchrl", _PURPOSE)
TensorDict = _tensordict.TensorDict
TensorDictBase = _tensordict.TensorDictBase

__all__ = ["MultiAgentTorchRLEnv", "TorchRLEnv", "make_torchrl_env", "make_torchrl_marl_env"]

_DONE_KEYS = ("done", "terminated", "truncated")


def _box_spec(
    space: spaces.Box, batch: int | tuple[int, ...], device: torch.device, dtype: torch.dtype
) -> Any:
    """A ``Bounded`` spec ``[*batch, *space.shape]`` with the Box's bounds."""
    shape = (*((batch,) if isinstance(batch, int) else batch), *space.shape)
    low = torch.as_tensor(space.low, dtype=dtype, device=device).expand(shape)
    high = torch.as_tensor(space.high, dtype=dtype, device=device).expand(shape)
    return _data.Bounded(low=low, high=high, shape=shape, dtype=dtype, device=device)


def _bool_spec(num_envs: int, device: torch.device) -> Any:
    return _data.Categorical(2, shape=(num_envs, 1), dtype=torch.bool, device=device)


class TorchRLEnv(_envs.EnvBase):
    """A native batched TorchRL ``EnvBase`` over a batched torch vector env (see module doc).

    Args:
        env: a ``gym.make_vec("DiffAero/...", num_envs=N, device=..., autoreset=False)`` env.
        differentiable: keep the autograd graph through ``step`` and return ``"diff_reward"``.

    """

    def __init__(self, env: Any, *, differentiable: bool = False) -> None:
        mode = getattr(env, "metadata", {}).get("autoreset_mode")
        if mode != AutoresetMode.DISABLED:
            raise ValueError(
                "TorchRLEnv needs an env without autoreset (AutoresetMode.DISABLED), got "
                f"{mode}: TorchRL resets finished envs itself. Build it with "
                "gym.make_vec(..., autoreset=False) or use make_torchrl_env(...)"
            )
        device = torch.device(env.device)
        super().__init__(device=device, batch_size=torch.Size([env.num_envs]))
        self.env = env
        self.num_envs = int(env.num_envs)
        self.differentiable = bool(differentiable)
        self.max_episode_steps = int(env.max_episode_steps)
        self._dtype = getattr(env, "dtype", torch.float32)
        self._make_specs()

    # -- specs -----------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        n, dev, dt = self.num_envs, self.device, self._dtype
        obs_space = self.env.single_observation_space
        if isinstance(obs_space, spaces.Dict):
            obs = {k: _box_spec(v, n, dev, dt) for k, v in obs_space.spaces.items()}
        else:
            obs = {"observation": _box_spec(obs_space, n, dev, dt)}
        if "privileged_state" in obs or "success" in obs:
            raise ValueError(f"observation keys {sorted(obs)} clash with the adapter's keys")
        obs["privileged_state"] = _box_spec(self.env.single_state_space, n, dev, dt)
        obs["success"] = _bool_spec(n, dev)
        self.observation_spec = _data.Composite(obs, shape=(n,), device=dev)
        act = self.env.single_action_space
        self.action_spec = _box_spec(act, n, dev, dt)
        rewards = {"reward": _data.Unbounded(shape=(n, 1), dtype=dt, device=dev)}
        if self.differentiable:
            rewards["diff_reward"] = _data.Unbounded(shape=(n, 1), dtype=dt, device=dev)
        self.full_reward_spec = _data.Composite(rewards, shape=(n,), device=dev)
        dones = {k: _bool_spec(n, dev) for k in ("done", "terminated", "truncated")}
        self.full_done_spec = _data.Composite(dones, shape=(n,), device=dev)

    def _obs_entries(self, obs: Tensor | dict[str, Tensor], info: dict) -> dict[str, Tensor]:
        entries = dict(obs) if isinstance(obs, dict) else {"observation": obs}
        entries["privileged_state"] = info["state"]
        success = info.get("success")
        if success is None:
            success = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        entries["success"] = success.reshape(self.num_envs, 1)
        return entries

    # -- EnvBase ---------------------------------------------------------------------------------
    def _grad_context(self) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext() if self.differentiable else torch.no_grad()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        with self._grad_context():
            obs, reward, terminated, truncated, info = self.env.step(action)
        n = self.num_envs
        out = self._obs_entries(obs, info)
        out["reward"] = reward.reshape(n, 1)
        if self.differentiable:
            out["diff_reward"] = info["diff_reward"].reshape(n, 1)
        out["terminated"] = terminated.reshape(n, 1)
        out["truncated"] = truncated.reshape(n, 1)
        out["done"] = (terminated | truncated).reshape(n, 1)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        options = None
        if mask is not None:
            options = {"reset_mask": mask.reshape(self.num_envs).to(torch.bool)}
        with torch.no_grad():
            obs, info = self.env.reset(options=options)
        out = self._obs_entries(obs, info)
        false = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        for key in ("done", "terminated", "truncated"):
            out[key] = false.clone()
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            with torch.no_grad():
                self.env.reset(seed=int(seed))

    # -- extras ----------------------------------------------------------------------------------
    def detach(self) -> None:
        """Cut the autograd graph of every env (between differentiable rollouts)."""
        self.env.detach()

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the wrapped env, then TorchRL's side."""
        self.env.close()
        super().close(raise_if_closed=raise_if_closed)


class MultiAgentTorchRLEnv(_envs.EnvBase):
    """A native batched multi-agent ``EnvBase`` over the batched PettingZoo env (VMAS layout).

    ``batch_size = [N]``; the group ``"agents"`` has ``batch_size = [N, A]`` and holds
    ``("agents", "observation")`` ``[N, A, D]`` (a ``Dict`` observation gives its keys instead),
    ``("agents", "action")`` ``[N, A, act_dim]``, ``("agents", "reward")`` ``[N, A, 1]``. At the
    root: ``"state"`` ``[N, S]`` (the global state, for centralized critics), ``"success"``
    ``[N, 1]``, and ``"done"``/``"terminated"``/``"truncated"`` ``[N, 1]`` (the agents of a world
    finish together), repeated per agent as ``("agents", "done")`` etc. ``[N, A, 1]`` for the
    multi-agent losses. :attr:`group_map` is ``{"agents": possible_agents}``. Resets (by the root
    ``"_reset"`` or, without it, any agent's ``("agents", "_reset")``) and seeding behave as in
    :class:`TorchRLEnv`.

    Args:
        env: ``diffaero_envs.parallel_env(id, n_agents=A, num_envs=N, autoreset=False)``.
        differentiable: keep the autograd graph through ``step`` and return
            ``("agents", "diff_reward")``.

    """

    def __init__(self, env: Any, *, differentiable: bool = False) -> None:
        if getattr(env, "num_envs", None) is None:
            raise ValueError(
                "MultiAgentTorchRLEnv needs the batched PettingZoo extension: "
                "diffaero_envs.parallel_env(id, n_agents=A, num_envs=N, autoreset=False)"
            )
        if getattr(getattr(env, "core", None), "config", None) is None or env.core.config.autoreset:
            raise ValueError(
                "MultiAgentTorchRLEnv needs an env without autoreset: TorchRL resets finished "
                "worlds itself. Build it with parallel_env(..., num_envs=N, autoreset=False) or "
                "use make_torchrl_marl_env(...)"
            )
        device = torch.device(env.device)
        super().__init__(device=device, batch_size=torch.Size([env.num_envs]))
        self.env = env
        self.agents = list(env.possible_agents)
        self.num_envs, self.n_agents = int(env.num_envs), len(self.agents)
        self.differentiable = bool(differentiable)
        self.max_episode_steps = int(env.max_cycles)
        self._dtype = env.core.dtype
        self._make_specs()

    @property
    def group_map(self) -> dict[str, list[str]]:
        """The agent groups (TorchRL's and BenchMARL's ``env.group_map``): one, ``"agents"``."""
        return {"agents": list(self.agents)}

    def _make_specs(self) -> None:
        n, a, dev, dt = self.num_envs, self.n_agents, self.device, self._dtype
        space = self.env.observation_space(self.agents[0])

        if isinstance(space, spaces.Dict):
            group = {k: _box_spec(v, (n, a), dev, dt) for k, v in space.spaces.items()}
        else:
            group = {"observation": _box_spec(space, (n, a), dev, dt)}
        self.full_observation_spec = _data.Composite(
            agents=_data.Composite(group, shape=(n, a), device=dev),
            state=_box_spec(self.env.state_space, n, dev, dt),
            success=_bool_spec(n, dev),
            shape=(n,),
            device=dev,
        )
        action = _box_spec(self.env.action_space(self.agents[0]), (n, a), dev, dt)
        self.full_action_spec = _data.Composite(
            agents=_data.Composite(action=action, shape=(n, a), device=dev), shape=(n,), device=dev
        )
        rewards = {"reward": _data.Unbounded(shape=(n, a, 1), dtype=dt, device=dev)}
        if self.differentiable:
            rewards["diff_reward"] = _data.Unbounded(shape=(n, a, 1), dtype=dt, device=dev)
        self.full_reward_spec = _data.Composite(
            agents=_data.Composite(rewards, shape=(n, a), device=dev), shape=(n,), device=dev
        )
        dones = {k: _bool_spec(n, dev) for k in _DONE_KEYS}
        group_dones = {
            k: _data.Categorical(2, shape=(n, a, 1), dtype=torch.bool, device=dev)
            for k in _DONE_KEYS
        }
        self.full_done_spec = _data.Composite(
            dones,
            agents=_data.Composite(group_dones, shape=(n, a), device=dev),
            shape=(n,),
            device=dev,
        )

    def _stack(self, per_agent: dict[str, Any]) -> Any:
        """``{agent: [N, ...]}`` -> ``[N, A, ...]`` (dict observations: per key)."""
        values = [per_agent[a] for a in self.agents]
        if isinstance(values[0], dict):
            return {k: torch.stack([v[k] for v in values], dim=1) for k in values[0]}
        return torch.stack(values, dim=1)

    def _group(self, entries: dict[str, Tensor]) -> TensorDictBase:
        return TensorDict(entries, batch_size=(self.num_envs, self.n_agents), device=self.device)

    def _observation_group(self, obs: dict[str, Any]) -> dict[str, Tensor]:
        stacked = self._stack(obs)
        return dict(stacked) if isinstance(stacked, dict) else {"observation": stacked}

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(("agents", "action"))
        per_agent = {agent: action[:, i] for i, agent in enumerate(self.agents)}
        grad = contextlib.nullcontext() if self.differentiable else torch.no_grad()
        with grad:
            obs, rewards, terminated, truncated, infos = self.env.step(per_agent)
        n, first = self.num_envs, self.agents[0]
        group = self._observation_group(obs)
        group["reward"] = self._stack(rewards).unsqueeze(-1)
        if self.differentiable:
            group["diff_reward"] = self._stack(
                {a: infos[a]["diff_reward"] for a in self.agents}
            ).unsqueeze(-1)
        term, trunc = terminated[first], truncated[first]
        flags = {"terminated": term, "truncated": trunc, "done": term | trunc}
        out = {
            "state": infos[first]["state"],
            "success": infos[first]["success"].reshape(n, 1),
            **{k: v.reshape(n, 1) for k, v in flags.items()},
        }
        group.update(self._agent_flags(flags))
        out["agents"] = self._group(group)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _agent_flags(self, flags: dict[str, Tensor]) -> dict[str, Tensor]:
        """World flags ``[N]`` repeated per agent ``[N, A, 1]`` (a world's agents end together)."""
        n, a = self.num_envs, self.n_agents
        return {k: v.reshape(n, 1, 1).expand(n, a, 1).clone() for k, v in flags.items()}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None
        if tensordict is not None:
            mask = tensordict.get("_reset", None)
            if mask is None and ("agents", "_reset") in tensordict.keys(True):
                # only the per-agent flags: a world restarts when any of its agents asks
                mask = tensordict.get(("agents", "_reset")).reshape(self.num_envs, -1).any(-1)
        options = None
        if mask is not None:
            options = {"reset_mask": mask.reshape(self.num_envs).to(torch.bool)}
        with torch.no_grad():
            obs, _ = self.env.reset(options=options)
        n = self.num_envs
        false = torch.zeros(n, dtype=torch.bool, device=self.device)
        flags = dict.fromkeys(_DONE_KEYS, false)
        group = self._observation_group(obs)
        group.update(self._agent_flags(flags))
        out = {
            "agents": self._group(group),
            "state": self.env.state(),
            "success": false.reshape(n, 1).clone(),
            **{k: v.reshape(n, 1).clone() for k, v in flags.items()},
        }
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            with torch.no_grad():
                self.env.reset(seed=int(seed))

    def detach(self) -> None:
        """Cut the autograd graph of every world (between differentiable rollouts)."""
        self.env.detach()

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the wrapped env, then TorchRL's side."""
        self.env.close()
        super().close(raise_if_closed=raise_if_closed)


def make_torchrl_env(
    env_id: str,
    num_envs: int,
    device: str | torch.device = "cpu",
    *,
    differentiable: bool = False,
    **kwargs: Any,
) -> TorchRLEnv:
    """``gym.make_vec(env_id, num_envs, device=device, autoreset=False, **kwargs)`` as TorchRL env.

    ``kwargs`` are the env's config options (``dynamics``, ``seed``, ``max_episode_steps``, ...).
    """
    if kwargs.get("autoreset", False):
        raise ValueError("TorchRL resets finished envs itself; autoreset must be False")
    kwargs["autoreset"] = False
    env = gym.make_vec(env_id, num_envs=num_envs, device=device, **kwargs)
    return TorchRLEnv(env, differentiable=differentiable)


def make_torchrl_marl_env(
    env_id: str,
    num_envs: int,
    n_agents: int = 4,
    device: str | torch.device = "cpu",
    *,
    differentiable: bool = False,
    **kwargs: Any,
) -> MultiAgentTorchRLEnv:
    """``diffaero_envs.parallel_env(env_id, n_agents, num_envs, autoreset=False)`` for TorchRL.

    ``kwargs`` are the env's config options (``dynamics``, ``seed``, ``max_episode_steps``, ...).
    """
    from diffaero_envs import parallel_env

    if kwargs.get("autoreset", False):
        raise ValueError("TorchRL resets finished worlds itself; autoreset must be False")
    kwargs["autoreset"] = False
    env = parallel_env(env_id, n_agents=n_agents, num_envs=num_envs, device=device, **kwargs)
    return MultiAgentTorchRLEnv(env, differentiable=differentiable)
