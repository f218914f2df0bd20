"""The batched Gymnasium ``VectorEnv`` over :class:`BatchedEnv` (torch in, torch out)."""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any

import numpy as np
import torch
from gymnasium.envs.registration import EnvSpec
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from torch import Tensor

from diffaero_envs.config import build_config, validate_seed
from diffaero_envs.core.batched_env import BatchedEnv
from diffaero_envs.core.spaces import (
    single_action_space,
    single_observation_space,
    single_state_space,
)
from diffaero_envs.tasks.base import Task


class DiffAeroVectorEnv(VectorEnv):
    """``gym.make_vec(id, num_envs=N, device=...)``: N worlds as torch tensors on one device.

    Values are torch tensors on ``device`` (a documented deviation from Gymnasium's numpy
    default). Same-step autoreset: the observation returned for a finished env is the first
    observation of its new episode; the terminal one is in ``info["final_obs"]`` with mask
    ``info["_final_obs"]``. ``info["diff_reward"]`` is the differentiable reward; see
    :class:`BatchedEnv` and DESIGN.md section 4 for every info key.

    Multi-agent ids (``multi_agent`` is True) keep the agent axis: actions ``[N, A, act_dim]``,
    observations ``[N, A, ...]``, ``reward`` and ``info["diff_reward"]`` per agent ``[N, A]``,
    ``info["team_reward"]`` / ``info["team_diff_reward"]`` ``[N]``; ``single_*_space`` describe one
    world (leading agent axis) and ``state_space`` the global state.

    ``max_episode_steps`` (keyword and attribute) is the env's own episode limit, the spec's
    value by default. The env pickles with the standard :mod:`pickle` and the copy continues
    the same trajectory.
    """

    render_envs = 8  # render() draws the first this-many worlds (one frame each)

    def __init__(
        self,
        task_cls: type[Task],
        env_id: str = "",
        render_mode: str | None = None,
        to_numpy: bool = False,
        **kwargs: Any,
    ) -> None:
        if not isinstance(to_numpy, bool):
            raise TypeError(f"to_numpy must be True or False, got {to_numpy!r}")
        # to_numpy=True: numpy at the boundary for numpy-only libraries (SPEC.md section 8);
        # actions may then be numpy arrays, and every returned value is detached numpy.
        self.to_numpy = to_numpy
        modes = list(task_cls.render_modes)
        if render_mode is not None and render_mode not in modes:
            raise ValueError(
                f"render_mode {render_mode!r} is not supported by {env_id or task_cls.__name__}; "
                f"use None{' or one of ' + str(modes) if modes else ''}"
            )
        kwargs.setdefault("num_envs", 1)
        if "seed" in kwargs:  # the one seed rule; numpy ints as Python ints
            kwargs["seed"] = validate_seed(kwargs["seed"])
        config = build_config(task_cls.config_cls, kwargs, env_id)
        self.core = BatchedEnv(task_cls, config)
        self.num_envs = self.core.num_envs
        self.device = self.core.device
        self.multi_agent = self.core.multi_agent
        self.n_agents = self.core.n_agents
        mode = AutoresetMode.SAME_STEP if config.autoreset else AutoresetMode.DISABLED
        self.autoreset_mode = mode
        self.metadata = {"autoreset_mode": mode, "render_modes": modes, "torch": True}
        self.render_mode = render_mode
        self._renderer = None
        if render_mode is not None:
            self._renderer = self.core.task.make_renderer(self.core, render_mode)
            self._per_env = "env" in inspect.signature(self._renderer.render).parameters
        np_dtype = np.float64 if self.core.dtype == torch.float64 else np.float32
        self.single_action_space = single_action_space(self.core, np_dtype)
        self.single_observation_space = single_observation_space(self.core, np_dtype)
        self.single_state_space = single_state_space(self.core, np_dtype)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.state_space = batch_space(self.single_state_space, self.num_envs)
        self.max_episode_steps = self.core.max_steps
        self._spec: EnvSpec | None = None
        self.closed = False

    @property
    def spec(self) -> EnvSpec | None:
        """The spec ``gym.make_vec`` set, with the env's own ``max_episode_steps``."""
        return self._spec

    @spec.setter
    def spec(self, spec: EnvSpec | None) -> None:
        # make_vec copies the registered default; the keyword or max_time may have changed it
        if spec is not None and spec.max_episode_steps is not None:
            spec = dataclasses.replace(spec, max_episode_steps=self.max_episode_steps)
        self._spec = spec

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Tensor, dict]:
        """Reset all envs (or ``options["reset_mask"]``); ``seed`` re-seeds the generator."""
        validate_seed(seed)  # before Gymnasium's own check, which raises gymnasium.error.Error
        if isinstance(seed, np.integer):
            seed = int(seed)
        super().reset(seed=seed)
        out = self.core.reset(seed=seed, options=options)
        if self._renderer is not None:
            self._renderer.record()
        return to_numpy_tree(out) if self.to_numpy else out

    def step(self, actions: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, dict]:
        """Step all envs with normalized actions ``[N, act_dim]`` (``[N, A, act_dim]``).

        With ``to_numpy=True`` the values come back as numpy arrays (no graph).
        """
        if self.to_numpy:
            with torch.no_grad():
                out = to_numpy_tree(self.core.step(actions))
        else:
            out = self.core.step(actions)
        if self._renderer is not None:
            self._renderer.record()
        return out

    def render(self) -> tuple[np.ndarray, ...] | None:
        """Frames of ``render_mode="rgb_array"``: one ``[H, W, 3]`` uint8 array per world.

        Only the first :attr:`render_envs` worlds are drawn (a renderer without per-world
        frames gives world 0's); ``None`` without a render mode.
        """
        if self._renderer is None:
            return None
        if not self._per_env:
            return (self._renderer.render(),)
        return tuple(
            self._renderer.render(env=i) for i in range(min(self.num_envs, self.render_envs))
        )

    def step_physical(self, actions: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, dict]:
        """Step with physical actions (benchmark parity, SPEC.md section 11)."""
        return self.core.step_physical(actions)

    def detach(self) -> None:
        """Cut the autograd graph of every env."""
        self.core.detach()

    def get_obs(self, with_grad: bool = False) -> Tensor:
        """Current observation of every env."""
        return self.core.get_obs(with_grad)

    def get_state(self, with_grad: bool = False) -> Tensor:
        """Current privileged state of every env ``[N, S]``."""
        return self.core.get_state(with_grad)

    @property
    def dtype(self) -> torch.dtype:
        """The env dtype."""
        return self.core.dtype

    def close_extras(self, **kwargs: Any) -> None:
        """Nothing to release: all state is tensors."""


def to_numpy_tree(tree: Any) -> Any:
    """Tensors of a nested tuple/dict structure as detached numpy arrays (other leaves kept)."""
    if isinstance(tree, Tensor):
        return tree.detach().cpu().numpy()
    if isinstance(tree, dict):
        return {k: to_numpy_tree(v) for k, v in tree.items()}
    if isinstance(tree, tuple):
        return tuple(to_numpy_tree(v) for v in tree)
    return tree
