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
    default). ``info["diff_reward"]`` is the differentiable reward; see :class:`BatchedEnv` and
    DESIGN.md section 4 for every info key. The env's own statistics of finished episodes are
    ``info["episode_stats"]`` (mask ``info["_episode_stats"]``), so Gymnasium's
    ``RecordEpisodeStatistics`` can add its ``info["episode"]``.

    ``autoreset_mode`` (keyword, Gymnasium's :class:`~gymnasium.vector.AutoresetMode` or its
    name) chooses what a step does with a finished env:

    * ``SAME_STEP`` (default; the differentiable contract): the observation returned for a
      finished env is the first observation of its new episode; the terminal one is in
      ``info["final_obs"]`` (with gradient) with mask ``info["_final_obs"]``. For the
      learners, SB3 and rsl_rl adapters.
    * ``NEXT_STEP``: a finished env returns its terminal observation; the next step ignores its
      action and returns the first observation of the new episode with reward 0 and
      ``terminated``/``truncated`` False (``info["reset_mask"]`` marks those rows). The mode of
      Gymnasium's stateful vector wrappers (``NormalizeObservation``, ...).
    * ``DISABLED`` (= ``autoreset=False``): finished envs stay finished until
      ``reset(options={"reset_mask": m})``; for TorchRL, which resets them itself.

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
        autoreset_mode: AutoresetMode | str | None = None,
        **kwargs: Any,
    ) -> None:
        reject_frameskip(kwargs)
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
        mode = resolve_autoreset_mode(autoreset_mode, kwargs.get("autoreset"))
        # the core autoresets in the same step or not at all; NEXT_STEP is built here over the
        # core without autoreset and its masked reset
        kwargs["autoreset"] = mode is AutoresetMode.SAME_STEP
        if "seed" in kwargs:  # the one seed rule; numpy ints as Python ints
            kwargs["seed"] = validate_seed(kwargs["seed"])
        config = build_config(task_cls.config_cls, kwargs, env_id)
        self.core = BatchedEnv(task_cls, config)
        self.num_envs = self.core.num_envs
        self.device = self.core.device
        self.multi_agent = self.core.multi_agent
        self.n_agents = self.core.n_agents
        self.autoreset_mode = mode
        self.metadata = {
            "autoreset_mode": mode,
            "render_modes": modes,
            "render_fps": round(1.0 / self.core.dt),
            "torch": True,
        }
        # NEXT_STEP: the rows that finished in the last step, reset at the next one (None: none)
        self._pending: Tensor | None = None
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
        if spec is not None and isinstance(spec.kwargs.get("autoreset_mode"), AutoresetMode):
            # the mode's name, which the keyword accepts too, so that spec.to_json() works
            kwargs = {**spec.kwargs, "autoreset_mode": spec.kwargs["autoreset_mode"].name}
            spec = dataclasses.replace(spec, kwargs=kwargs)
        self._spec = spec

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Tensor, dict]:
        """Reset all envs (or ``options["reset_mask"]``); ``seed`` re-seeds the generator."""
        validate_seed(seed)  # before Gymnasium's own check, which raises gymnasium.error.Error
        if isinstance(seed, np.integer):
            seed = int(seed)
        super().reset(seed=seed)
        out = self.core.reset(seed=seed, options=options)
        mask = (options or {}).get("reset_mask")
        if mask is None or self._pending is None:
            self._pending = None
        else:  # the core validated the mask; reset rows no longer wait for their reset
            mask = torch.as_tensor(mask, device=self.device, dtype=torch.bool)
            self._pending = self._pending & ~mask
        if self._renderer is not None:
            self._renderer.record()
        return to_numpy_tree(out) if self.to_numpy else out

    def step(self, actions: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, dict]:
        """Step all envs with normalized actions ``[N, act_dim]`` (``[N, A, act_dim]``).

        With ``to_numpy=True`` the values come back as numpy arrays (no graph).
        """
        return self._step(self.core.step, actions)

    def _step(self, core_step: Any, actions: Any) -> tuple[Any, Any, Any, Any, dict]:
        """One step of ``core_step`` in the env's autoreset mode and value type."""
        if self.to_numpy:
            with torch.no_grad():
                out = to_numpy_tree(self._finish_step(core_step(actions)))
        else:
            out = self._finish_step(core_step(actions))
        if self._renderer is not None:
            self._renderer.record()
        return out

    def _finish_step(self, out: tuple[Any, Tensor, Tensor, Tensor, dict]) -> tuple:
        """The core's step as this face returns it (NEXT_STEP: resets the step after a finish)."""
        obs, reward, terminated, truncated, info = out
        if self.autoreset_mode is not AutoresetMode.NEXT_STEP:
            return obs, reward, terminated, truncated, info
        # The returned obs of a finished row is its terminal one, so the same-step keys would
        # only repeat it (and wrappers that transform obs do not transform them).
        for key in ("final_obs", "_final_obs", "final_state", "final_info", "_final_info"):
            info.pop(key, None)
        pending = self._pending
        if pending is not None:
            obs, reward, terminated, truncated = self._start_pending(
                pending, obs, reward, terminated, truncated, info
            )
        done = terminated | truncated
        self._pending = done if bool(done.any()) else None  # host sync: NEXT_STEP only
        return obs, reward, terminated, truncated, info

    def _start_pending(
        self,
        pending: Tensor,
        obs: Any,
        reward: Tensor,
        terminated: Tensor,
        truncated: Tensor,
        info: dict,
    ) -> tuple[Any, Tensor, Tensor, Tensor]:
        """NEXT_STEP: reset the rows that finished last step and report them as first steps.

        The core stepped those rows too (from their terminal state, with the ignored action);
        the masked reset replaces that state, and their step values become the reset's: the
        first observation and state, reward 0, not done.
        """
        first_obs, first_info = self.core.reset(options={"reset_mask": pending})
        keep = ~pending
        obs = _where_rows(pending, first_obs, obs)
        info["state"] = _where_rows(pending, first_info["state"], info["state"])
        reward = _zero_rows(pending, reward)
        for key in ("diff_reward", "team_reward", "team_diff_reward"):
            if key in info:  # masked, not replaced: diff_reward keeps its graph
                info[key] = _zero_rows(pending, info[key])
        for key in ("reward_terms", "diff_reward_terms"):
            info[key] = {k: _zero_rows(pending, v) for k, v in info[key].items()}
        for key in ("success", "nonfinite", "_episode_stats"):
            if key in info:
                info[key] = info[key] & keep
        info["reset_mask"] = pending
        return obs, reward, terminated & keep, truncated & keep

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
        return self._step(self.core.step_physical, actions)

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


def resolve_autoreset_mode(
    autoreset_mode: AutoresetMode | str | None, autoreset: bool | None
) -> AutoresetMode:
    """The :class:`AutoresetMode` of the ``autoreset_mode`` keyword (or its name).

    Without it the config's ``autoreset`` flag decides (True: ``SAME_STEP``, False:
    ``DISABLED``); both given must agree.
    """
    if autoreset_mode is None:
        return AutoresetMode.DISABLED if autoreset is False else AutoresetMode.SAME_STEP
    mode = autoreset_mode
    if isinstance(mode, str):  # "NEXT_STEP", "next_step", "NextStep" (the enum's value)
        key = mode.replace("_", "").lower()
        mode = next((m for m in AutoresetMode if m.name.replace("_", "").lower() == key), mode)
    if not isinstance(mode, AutoresetMode):
        names = ", ".join(f"AutoresetMode.{m.name}" for m in AutoresetMode)
        raise ValueError(f"autoreset_mode must be one of {names} (or its name), got {mode!r}")
    if autoreset is not None and autoreset != (mode is AutoresetMode.SAME_STEP):
        raise ValueError(
            f"autoreset={autoreset} contradicts autoreset_mode={mode}; pass only "
            "autoreset_mode (autoreset=False is AutoresetMode.DISABLED)"
        )
    return mode


def reject_frameskip(kwargs: dict[str, Any]) -> None:
    """Refuse ``frameskip`` with the ``TypeError`` text TorchRL's ``GymEnv`` looks for.

    ``GymEnv`` always passes ``frameskip``; on "unexpected keyword argument 'frameskip'" it
    drops the keyword and repeats the action in its own wrapper (``frame_skip=k`` sums the k
    rewards), which is right here: the env has no frame skip of its own (``dt`` and
    ``n_substeps`` set the control period).
    """
    if "frameskip" in kwargs:
        raise TypeError(
            "DiffAero envs got an unexpected keyword argument 'frameskip': there is no frame "
            "skip (set the control period with dt); TorchRL's GymEnv(frame_skip=k) repeats "
            "actions in its wrapper"
        )


def _rows(mask: Tensor, value: Tensor) -> Tensor:
    """``mask`` ``[N]`` shaped to broadcast over ``value`` ``[N, ...]``."""
    return mask.reshape(mask.shape + (1,) * (value.dim() - 1))


def _where_rows(mask: Tensor, new: Any, old: Any) -> Any:
    """Rows of ``mask`` from ``new``, the others from ``old`` (dict observations per key)."""
    if isinstance(old, dict):
        return {k: _where_rows(mask, new[k], v) for k, v in old.items()}
    return torch.where(_rows(mask, old), new.to(old.dtype), old)


def _zero_rows(mask: Tensor, value: Tensor) -> Tensor:
    """``value`` with the rows of ``mask`` set to 0 (out of place, the graph kept)."""
    return value.masked_fill(_rows(mask, value), 0)


def to_numpy_tree(tree: Any) -> Any:
    """Tensors of a nested tuple/dict structure as detached numpy arrays (other leaves kept)."""
    if isinstance(tree, Tensor):
        return tree.detach().cpu().numpy()
    if isinstance(tree, dict):
        return {k: to_numpy_tree(v) for k, v in tree.items()}
    if isinstance(tree, tuple):
        return tuple(to_numpy_tree(v) for v in tree)
    return tree
