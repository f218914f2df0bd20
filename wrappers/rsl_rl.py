"""rsl_rl adapter: the batched torch env as an rsl-rl-lib 5.x ``VecEnv`` (ECOSYSTEM.md section 4).

Observations are a ``TensorDict`` of groups with ``batch_size=[num_envs]``:

* a ``Box`` observation is the group ``"policy"``; a ``Dict`` observation gives one group per key,
  with ``"state"`` renamed to ``"policy"`` (``group_names`` changes the mapping), so an image key
  such as ``"perception"`` ``[N, 1, H, W]`` is its own group for rsl_rl's ``CNNModel``;
* ``"critic"``: the privileged state ``info["state"]`` ``[N, S]``, for an asymmetric critic.

``step`` returns ``(obs, rewards [N], dones [N] long, extras)`` with same-step autoreset (the
observation of a finished env is the first one of its next episode, as rsl_rl expects) and

* ``extras["time_outs"]``: ``truncated & ~terminated`` (PPO bootstraps the value there);
* ``extras["log"]``: ``return``, ``length`` and ``success`` of the episodes that ended in this
  step, one value per episode (rsl_rl's logger averages them per iteration as
  ``Episode/<key>``); absent when no episode ended.

``episode_length_buf`` is the env's per-env step counter and is settable, as
``OnPolicyRunner.learn(init_at_random_ep_len=True)`` requires. Steps run under ``torch.no_grad()``
and outside rsl_rl's ``torch.inference_mode()``, so the env state never becomes inference tensors
and the env stays usable for gradient-based training afterwards.

Install the library with ``pip install "diffaero-envs[rsl_rl]"``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from typing import Any

import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from torch import Tensor

from diffaero_envs.wrappers._deps import require

_rsl_env = require("rsl_rl.env", "rsl_rl", "diffaero_envs.wrappers.rsl_rl (rsl_rl)")
_tensordict = require("tensordict", "rsl_rl", "diffaero_envs.wrappers.rsl_rl (rsl_rl)")
TensorDict = _tensordict.TensorDict

__all__ = ["RslRlVecEnv", "default_runner_cfg"]

DEFAULT_GROUP_NAMES = {"state": "policy"}


class RslRlVecEnv(_rsl_env.VecEnv):
    """An rsl_rl 5.x ``VecEnv`` over a batched torch vector env with same-step autoreset.

    Args:
        env: a ``gym.make_vec("DiffAero/...", num_envs=N, device=...)`` env.
        group_names: for ``Dict`` observations, observation key -> group name (keys not listed
            keep their name); default ``{"state": "policy"}``.

    The env is reset once here; :meth:`get_observations` returns the latest observations and never
    resets. Attributes: ``num_envs``, ``num_actions``, ``max_episode_length``, ``device``, ``cfg``
    (the env's config as a dict), ``step_dt`` (control period, read by rsl_rl's RND extension),
    ``unwrapped`` (this adapter) and the settable ``episode_length_buf``.

    """

    def __init__(self, env: Any, group_names: Mapping[str, str] | None = None) -> None:
        mode = getattr(env, "metadata", {}).get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"RslRlVecEnv needs a same-step autoreset env (AutoresetMode.SAME_STEP), got "
                f"{mode}; build it without autoreset=False"
            )
        self.env = env
        self.core = env.core
        self.num_envs = int(env.num_envs)
        self.num_actions = spaces.flatdim(env.single_action_space)
        self.max_episode_length = int(env.max_episode_steps)
        self.device = torch.device(env.device)
        config = getattr(self.core, "config", None)
        self.cfg = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else {}
        self.step_dt = float(getattr(self.core, "dt", 0.0))
        self.group_names = dict(DEFAULT_GROUP_NAMES if group_names is None else group_names)
        if hasattr(env, "detach"):
            env.detach()
        with torch.no_grad():
            obs, info = env.reset()
        self._obs = self._pack(obs, info["state"])

    @property
    def unwrapped(self) -> RslRlVecEnv:
        """The adapter itself (rsl_rl extensions read ``env.unwrapped.step_dt``)."""
        return self

    @property
    def episode_length_buf(self) -> Tensor:
        """Steps taken in each env's current episode ``[N]`` (long)."""
        return self.core.step_count

    @episode_length_buf.setter
    def episode_length_buf(self, value: Tensor) -> None:
        self.core.step_count = value

    def get_observations(self) -> TensorDict:
        """The latest observation groups (no reset, no step)."""
        return self._obs

    def step(self, actions: Tensor) -> tuple[TensorDict, Tensor, Tensor, dict[str, Any]]:
        """Step every env with normalized actions ``[N, num_actions]``."""
        # rsl_rl steps inside torch.inference_mode(); stepping outside it (on a normal copy of
        # the actions) keeps the env state free of inference tensors, so the same env can be
        # used for gradient-based training afterwards.
        with torch.inference_mode(False), torch.no_grad():
            obs, reward, terminated, truncated, info = self.env.step(actions.clone())
        done = terminated | truncated
        self._obs = self._pack(obs, info["state"])
        extras: dict[str, Any] = {"time_outs": truncated & ~terminated}
        episode = info["episode"]
        stats = torch.stack(
            [
                episode["return"].to(reward.dtype),
                episode["length"].to(reward.dtype),
                episode["success"].to(reward.dtype),
            ],
            dim=-1,
        )[done]  # host sync: one boolean selection of the finished episodes
        if stats.shape[0] > 0:
            ret, length, success = stats.unbind(-1)
            extras["log"] = {"return": ret, "length": length, "success": success}
        return self._obs, reward, done.long(), extras

    def close(self) -> None:
        """Close the batched env."""
        self.env.close()

    def _pack(self, obs: Tensor | dict[str, Tensor], state: Tensor) -> TensorDict:
        """Observation groups as a ``TensorDict`` with ``batch_size=[num_envs]``."""
        if isinstance(obs, dict):
            groups = {self.group_names.get(k, k): v for k, v in obs.items()}
        else:
            groups = {"policy": obs}
        if "critic" in groups:
            raise ValueError("the group name 'critic' is reserved for the privileged state")
        groups["critic"] = state
        return TensorDict(groups, batch_size=[self.num_envs], device=self.device)


_RUNNER_CFG: dict[str, Any] = {
    "num_steps_per_env": 24,
    "save_interval": 100,
    "obs_groups": {"actor": ["policy"], "critic": ["policy", "critic"]},
    "algorithm": {
        "class_name": "PPO",
        "learning_rate": 1e-3,
        "num_learning_epochs": 5,
        "num_mini_batches": 4,
        "schedule": "adaptive",
        "desired_kl": 0.01,
        "clip_param": 0.2,
        "entropy_coef": 0.01,
        "value_loss_coef": 1.0,
        "gamma": 0.99,
        "lam": 0.95,
        "max_grad_norm": 1.0,
        "rnd_cfg": None,
        "symmetry_cfg": None,
    },
    "actor": {
        "class_name": "MLPModel",
        "hidden_dims": [256, 256, 256],
        "activation": "elu",
        "obs_normalization": True,
        "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 1.0},
    },
    "critic": {
        "class_name": "MLPModel",
        "hidden_dims": [256, 256, 256],
        "activation": "elu",
        "obs_normalization": True,
    },
    "logger": "tensorboard",
    "check_for_nan": True,
}


def default_runner_cfg(**overrides: Any) -> dict[str, Any]:
    """A fresh ``OnPolicyRunner`` train config for rsl-rl-lib 5.x (PPO, MLP actor and critic).

    The actor reads the ``"policy"`` group, the critic ``"policy"`` and the privileged
    ``"critic"`` group. Top-level keys are replaced by ``overrides``; nested dicts
    (``algorithm``, ``actor``, ``critic``, ``obs_groups``) are merged one level deep, e.g.
    ``default_runner_cfg(num_steps_per_env=32, algorithm={"learning_rate": 3e-4})``. A fresh dict
    is returned on every call (rsl_rl pops ``class_name`` keys from the dict it is given).

    Raises:
        KeyError: for a top-level key that the config does not have.

    """
    cfg = copy.deepcopy(_RUNNER_CFG)
    for key, value in overrides.items():
        if key not in cfg and key not in ("run_name", "torch_compile_mode"):
            raise KeyError(f"unknown runner config key {key!r}; keys: {sorted(cfg)}")
        if isinstance(value, Mapping) and isinstance(cfg.get(key), dict):
            cfg[key].update(copy.deepcopy(dict(value)))
        else:
            cfg[key] = copy.deepcopy(value)
    return cfg
