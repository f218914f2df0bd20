"""rsl_rl adapter: the batched torch env as an rsl-rl-lib 5.x ``VecEnv`` (ECOSYSTEM.md section 4).

Observations are a ``TensorDict`` of groups with ``batch_size=[num_envs]``:

* a ``Box`` observation is the group ``"policy"``; a ``Dict`` observation gives one group per key,
  with ``"state"`` renamed to ``"policy"`` (``group_names`` changes the mapping), so an image key
  such as ``"perception"`` ``[N, 1, H, W]`` is its own group for rsl_rl's ``CNNModel``;
* ``"critic"``: the privileged state ``info["state"]`` ``[N, S]``, for an asymmetric critic.

``step`` returns ``(obs, rewards [N], dones [N] long, extras)`` with same-step autoreset (the
observation of a finished env is the first one of its next episode, as rsl_rl expects) and

* ``extras["time_outs"]``: ``truncated & ~terminated`` (PPO bootstraps the value there);
* ``extras["log"]``: ``return`` and ``success`` of the episodes that ended in this step, one
  value per episode (rsl_rl's logger averages them per iteration as ``Episode/<key>``); absent
  when no episode ended. The episode length is not in it: rsl_rl counts and prints it itself.

As Isaac Lab's ``RslRlVecEnvWrapper``: ``clip_actions`` clamps the actions to ``±clip_actions``
before stepping (and narrows ``action_space``), ``reset()`` returns ``(observations, extras)``,
``seed(s)`` re-seeds the env, and ``observation_space`` (a ``Dict`` of the groups),
``action_space``, their ``single_*`` forms and ``render_mode`` are there.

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

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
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
        clip_actions: clamp actions to ``[-clip_actions, clip_actions]`` before stepping
            (``None``: no clamp), as Isaac Lab's wrapper.

    The env is reset once here; :meth:`get_observations` returns the latest observations and never
    resets. Attributes: ``num_envs``, ``num_actions``, ``max_episode_length``, ``device``, ``cfg``
    (the env's config as a dict), ``step_dt`` (control period, read by rsl_rl's RND extension),
    ``unwrapped`` (this adapter), the settable ``episode_length_buf``, ``clip_actions``,
    ``render_mode``, ``observation_space``/``single_observation_space`` (``Dict`` of the groups)
    and ``action_space``/``single_action_space`` (narrowed by ``clip_actions``).

    """

    def __init__(
        self,
        env: Any,
        group_names: Mapping[str, str] | None = None,
        clip_actions: float | None = None,
    ) -> None:
        if clip_actions is not None and not (np.isfinite(clip_actions) and clip_actions > 0):
            raise ValueError(f"clip_actions must be a positive number or None, got {clip_actions}")
        mode = getattr(env, "metadata", {}).get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"RslRlVecEnv needs a same-step autoreset env (AutoresetMode.SAME_STEP), got "
                f"{mode}; build it with the default autoreset_mode (not NEXT_STEP, DISABLED or "
                "autoreset=False)"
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
        self.clip_actions = None if clip_actions is None else float(clip_actions)
        self.single_action_space = clipped_box(env.single_action_space, self.clip_actions)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        if hasattr(env, "detach"):
            env.detach()
        self.reset()  # rsl_rl never resets; its runner starts from get_observations()
        self.single_observation_space = self._group_spaces()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)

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

    @property
    def render_mode(self) -> str | None:
        """The wrapped env's render mode."""
        return getattr(self.env, "render_mode", None)

    def get_observations(self) -> TensorDict:
        """The latest observation groups (no reset, no step)."""
        return self._obs

    def reset(self) -> tuple[TensorDict, dict[str, Any]]:
        """Reset every env; returns the observation groups and the env's reset info."""
        return self._reset(None)

    def seed(self, seed: int = -1) -> int:
        """Re-seed the env's generator with ``seed`` (``-1``: a random one) and reset every env.

        The env draws its randomness at resets, so seeding starts fresh episodes; returns the seed.
        """
        if seed == -1:
            seed = int(np.random.SeedSequence().entropy % 2**31)
        self._reset(int(seed))
        return int(seed)

    def _reset(self, seed: int | None) -> tuple[TensorDict, dict[str, Any]]:
        with torch.inference_mode(False), torch.no_grad():
            obs, info = self.env.reset(seed=seed)
        self._obs = self._pack(obs, info["state"])
        return self._obs, info

    def step(self, actions: Tensor) -> tuple[TensorDict, Tensor, Tensor, dict[str, Any]]:
        """Step every env with normalized actions ``[N, num_actions]``."""
        if self.clip_actions is not None:
            actions = actions.clamp(-self.clip_actions, self.clip_actions)
        # rsl_rl steps inside torch.inference_mode(); stepping outside it (on a normal copy of
        # the actions) keeps the env state free of inference tensors, so the same env can be
        # used for gradient-based training afterwards.
        with torch.inference_mode(False), torch.no_grad():
            obs, reward, terminated, truncated, info = self.env.step(actions.clone())
        done = terminated | truncated
        self._obs = self._pack(obs, info["state"])
        extras: dict[str, Any] = {"time_outs": truncated & ~terminated}
        episode = info["episode_stats"]
        # No "length": rsl_rl logs its own "Mean episode length", a second one would repeat it.
        stats = torch.stack(
            [episode["return"].to(reward.dtype), episode["success"].to(reward.dtype)], dim=-1
        )[done]  # host sync: one boolean selection of the finished episodes
        if stats.shape[0] > 0:
            ret, success = stats.unbind(-1)
            extras["log"] = {"return": ret, "success": success}
        return self._obs, reward, done.long(), extras

    def close(self) -> None:
        """Close the batched env."""
        self.env.close()

    def _group_spaces(self) -> spaces.Dict:
        """One world's ``Dict`` space of the observation groups (the env's own spaces)."""
        space = self.env.single_observation_space
        if isinstance(space, spaces.Dict):
            groups = {self.group_names.get(k, k): v for k, v in space.spaces.items()}
        else:
            groups = {"policy": space}
        state = getattr(self.env, "single_state_space", None)
        if state is None:  # an env without a state space: an unbounded Box of the state's shape
            state = spaces.Box(-np.inf, np.inf, tuple(self._obs["critic"].shape[1:]), np.float32)
        groups["critic"] = state
        return spaces.Dict(groups)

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


def clipped_box(space: spaces.Space, clip: float | None) -> spaces.Space:
    """``space`` narrowed to ``[-clip, clip]`` (unchanged for ``clip=None``)."""
    if clip is None:
        return space
    if not isinstance(space, spaces.Box):
        raise TypeError(f"clip_actions needs a Box action space, got {space}")
    low = np.maximum(space.low, -clip).astype(space.dtype)
    high = np.minimum(space.high, clip).astype(space.dtype)
    return spaces.Box(low, high, dtype=space.dtype)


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
