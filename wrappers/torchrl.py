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

__all__ = ["TorchRLEnv", "make_torchrl_env"]


def _box_spec(space: spaces.Box, num_envs: int, device: torch.device, dtype: torch.dtype) -> Any:
    """A ``Bounded`` spec ``[num_envs, *space.shape]`` with the Box's bounds."""
    shape = (num_envs, *space.shape)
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
