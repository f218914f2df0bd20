"""The numpy one-world view returned by ``gym.make`` (CPU, float32, passes ``check_env``)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from diffaero_envs.config import build_config, validate_seed
from diffaero_envs.core.batched_env import BatchedEnv
from diffaero_envs.core.spaces import (
    single_action_space,
    single_observation_space,
    single_state_space,
)
from diffaero_envs.core.vector_env import reject_frameskip
from diffaero_envs.tasks.base import Task

_FORCED = {"num_envs": 1, "device": "cpu", "autoreset": False}


class DiffAeroEnv(gym.Env):
    """One world on the CPU with numpy observations and actions.

    Episodes end with ``terminated`` or ``truncated``; call :meth:`reset` afterwards (no
    autoreset, as ``gym.Env`` expects). ``info`` holds numpy copies of the batched env's keys
    (``diff_reward`` as a float, ``state``, ``success``, ``nonfinite``, ``reward_terms``).

    :attr:`max_episode_steps` is the env's own episode limit; ``gym.make(id,
    max_episode_steps=N)`` sets it, and Gymnasium's ``TimeLimit`` holds the same value, so the
    truncation comes once (:mod:`diffaero_envs.registration`). The env pickles with the
    standard :mod:`pickle` and the copy continues the same trajectory.
    """

    metadata = {"render_modes": []}

    def __init__(
        self, task_cls: type[Task], env_id: str = "", render_mode: str | None = None, **kwargs: Any
    ) -> None:
        reject_frameskip(kwargs)  # TorchRL's GymEnv passes it and then skips frames itself
        for key, value in _FORCED.items():
            if key in kwargs and kwargs[key] != value:
                raise ValueError(
                    f"gym.make gives a one-world CPU view, so {key}={kwargs[key]!r} is not "
                    "allowed; "
                    f"use gym.make_vec(id, num_envs=..., device=...) for batched or GPU envs"
                )
            kwargs[key] = value
        if "seed" in kwargs:  # the one seed rule; numpy ints as Python ints
            kwargs["seed"] = validate_seed(kwargs["seed"])
        modes = list(task_cls.render_modes)
        if render_mode is not None and render_mode not in modes:
            raise ValueError(
                f"render_mode {render_mode!r} is not supported by {env_id or task_cls.__name__}; "
                f"use None{' or one of ' + str(modes) if modes else ''}"
            )
        self.render_mode = render_mode
        config = build_config(task_cls.config_cls, kwargs, env_id)
        self.core = BatchedEnv(task_cls, config)
        self.metadata = {"render_modes": modes, "render_fps": round(1.0 / self.core.dt)}
        self._renderer = None
        if render_mode is not None:
            self._renderer = self.core.task.make_renderer(self.core, render_mode)
        self.action_space = single_action_space(self.core)
        self.observation_space = single_observation_space(self.core)
        self.state_space = single_state_space(self.core)
        self.max_episode_steps = self.core.max_steps
        self._needs_reset = True

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        """Start a new episode; ``seed`` re-seeds both ``np_random`` and the torch generator."""
        seed = validate_seed(seed)  # before Gymnasium's own check (gymnasium.error.Error)
        super().reset(seed=seed)
        if options:
            raise ValueError(
                f"reset options {sorted(options)} are not supported by the one-world view"
            )
        obs, info = self.core.reset(seed=seed)
        self._needs_reset = False
        if self._renderer is not None:
            self._renderer.record()
        return _first(obs), {"state": _np(info["state"][0])}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Step with a normalized action of shape ``(act_dim,)``."""
        if self._needs_reset:
            raise RuntimeError("the episode has ended (or never started); call reset() first")
        batched = action[None] if isinstance(action, (np.ndarray, torch.Tensor)) else [action]
        with torch.no_grad():
            obs, reward, terminated, truncated, info = self.core.step(batched)
        term, trunc = bool(terminated[0]), bool(truncated[0])
        self._needs_reset = term or trunc
        if self._renderer is not None:
            self._renderer.record()
        out_info = {
            "diff_reward": float(info["diff_reward"][0]),
            "state": _np(info["state"][0]),
            "success": bool(info["success"][0]),
            "nonfinite": bool(info["nonfinite"][0]),
            "reward_terms": {k: float(v[0]) for k, v in info["reward_terms"].items()},
        }
        return _first(obs), float(reward[0]), term, trunc, out_info

    def render(self) -> np.ndarray | None:
        """The current frame (``render_mode="rgb_array"``: ``[H, W, 3]`` uint8), else None."""
        return None if self._renderer is None else self._renderer.render()

    def close(self) -> None:
        """Nothing to release."""
        super().close()


def _first(obs: torch.Tensor | dict[str, torch.Tensor]) -> np.ndarray | dict[str, np.ndarray]:
    """The one world's observation as float32 numpy (dict observations stay dicts)."""
    if isinstance(obs, dict):
        return {k: _np(v[0]) for k, v in obs.items()}
    return _np(obs[0])


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy().astype(np.float32, copy=True)
