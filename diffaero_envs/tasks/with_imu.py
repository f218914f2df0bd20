"""``imu_in_obs=True`` for any task: a wrapper that steps an IMU and appends its reading.

The env wraps its task in :class:`WithImu` only when ``imu_in_obs`` is set, so a task whose
observation does not read the IMU pays nothing for it (the IMU is then not simulated; SPEC.md
5.6 asks for an IMU in every task, and this is the documented choice that keeps the physics
step at its measured cost). The reading ``[acc (3, m/s²), gyro (3, rad/s)]`` (SPEC.md 5.6) is
appended to the observation (to its ``"state"`` entry for dict observations). Its per-step
noise is drawn from the env's generator in :meth:`prepare_step`, before the (possibly
compiled) step.

The wrapped task state is ``WithImuState(inner, imu)``; attribute reads fall through to the
inner state, so ``env.core.task_state.target`` keeps working.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.dynamics.base import tree_where
from diffaero_envs.sensors.imu import ImuConfig, ImuState, imu_bounds, imu_step, initial_imu_state
from diffaero_envs.tasks.base import StepOutcome, Task


@dataclass(frozen=True)
class WithImuState:
    """The wrapped task's state and the IMU's."""

    inner: Any
    imu: ImuState

    @property
    def completes_rows_after_reset(self) -> bool:
        """The inner task's (the IMU's own rows are complete at reset)."""
        return self.inner.completes_rows_after_reset

    def __getattr__(self, name: str) -> Any:
        # Only called when normal lookup fails: delegate to the wrapped task's state.
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(object.__getattribute__(self, "inner"), name)


def append_state(obs: Tensor | dict[str, Tensor], extra: Tensor) -> Tensor | dict[str, Tensor]:
    """Append ``extra`` ``[N, A, k]`` to a Box observation or to a dict's ``"state"`` entry."""
    if isinstance(obs, dict):
        return {**obs, "state": torch.cat((obs["state"], extra), dim=-1)}
    return torch.cat((obs, extra), dim=-1)


class WithImu(Task):
    """Any task with an IMU reading appended to its observation (``imu_in_obs=True``)."""

    def __init__(self, inner: Task) -> None:
        self.inner = inner
        self.imu_cfg: ImuConfig = inner.config.imu
        for name in ("config", "model", "device", "dtype", "dt", "n_agents", "max_time"):
            setattr(self, name, getattr(inner, name))
        self.multi_agent = getattr(inner, "multi_agent", False)
        self.render_modes = inner.render_modes
        self.obs_dim = inner.obs_dim + 6
        self.state_dim = inner.state_dim
        self.config_cls = inner.config_cls
        self.finite_diff_acc = inner.model.name == "pmd"  # SPEC.md 3.3: pmd's a_total is off
        self.defers_render = inner.defers_render

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    # -- spaces ---------------------------------------------------------------------------
    def observation_bounds(self) -> Any:
        """The inner bounds with the IMU's ±1e3 m/s² and ±1e2 rad/s appended."""
        lo, hi = (np.asarray(b, dtype=np.float32) for b in imu_bounds())
        bounds = self.inner.observation_bounds()
        if isinstance(bounds, dict):
            low, high = bounds["state"]
            return {**bounds, "state": (np.concatenate([low, lo]), np.concatenate([high, hi]))}
        low, high = bounds
        return np.concatenate([low, lo]), np.concatenate([high, hi])

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The inner task's privileged-state bounds."""
        return self.inner.state_bounds()

    # -- episodes -------------------------------------------------------------------------
    def episode_noise(self, generator: torch.Generator, num_envs: int) -> tuple[Any, Tensor]:
        """The inner draws and 3 uniforms per agent for the mounting error."""
        inner = self.inner.episode_noise(generator, num_envs)
        shape = (3, num_envs, self.n_agents)
        return inner, torch.rand(shape, generator=generator, device=self.device, dtype=self.dtype)

    def episodes_from_noise(self, noise: tuple[Any, Tensor]) -> tuple[Tensor, WithImuState]:
        """Inner episodes and a fresh IMU (zero biases, hover reading)."""
        start, inner = self.inner.episodes_from_noise(noise[0])
        imu = initial_imu_state(self.imu_cfg, noise[1], self.config.randomize)
        return start, WithImuState(inner, imu)

    def prepare_step(self, task_state: WithImuState, generator: torch.Generator) -> WithImuState:
        """Draw the IMU's noise of the coming step (and whatever the inner task draws)."""
        inner = self.inner.prepare_step(task_state.inner, generator)
        imu = task_state.imu
        if imu.noise is not None:
            noise = torch.randn(
                imu.noise.shape, generator=generator, device=self.device, dtype=self.dtype
            )
            imu = dataclasses.replace(imu, noise=noise)
        return WithImuState(inner, imu)

    def merge_reset(self, mask: Tensor, new: WithImuState, old: WithImuState) -> WithImuState:
        """The inner task's merge and the IMU's rows of ``mask`` from ``new``."""
        imu = tree_where(mask, new.imu, old.imu)
        return WithImuState(self.inner.merge_reset(mask, new.inner, old.inner), imu)

    def after_reset(
        self, state: Any, task_state: WithImuState, mask: Tensor | None, **kwargs: Any
    ) -> Any:
        """Delegate to the inner task (e.g. rendering the new episodes' first images)."""
        inner = self.inner.after_reset(state, task_state.inner, mask, **kwargs)
        return WithImuState(inner, task_state.imu)

    def render_images(
        self, state: Any, task_state: WithImuState, reset: tuple | None = None
    ) -> tuple[WithImuState, WithImuState | None]:
        """The inner task's deferred images."""
        inner_reset = None if reset is None else (reset[0], reset[1].inner, reset[2])
        post, first = self.inner.render_images(state, task_state.inner, inner_reset)
        post = WithImuState(post, task_state.imu)
        return post, None if reset is None else WithImuState(first, reset[1].imu)

    def heading(self, state: Any, task_state: WithImuState) -> Tensor | None:
        """The inner task's heading."""
        return self.inner.heading(state, task_state.inner)

    # -- observations and events ----------------------------------------------------------
    def observe(
        self, state: Any, task_state: WithImuState, last_action: Tensor | None, cache: Any = None
    ) -> Any:
        """The inner observation with ``[acc, gyro]`` appended."""
        obs = self.inner.observe(state, task_state.inner, last_action, cache=cache)
        return append_state(obs, task_state.imu.reading)

    def privileged_state(self, state: Any, task_state: WithImuState) -> Tensor:
        """The inner task's privileged state."""
        return self.inner.privileged_state(state, task_state.inner)

    def evaluate(
        self,
        prev_state: Any,
        state: Any,
        task_state: WithImuState,
        step_count: Tensor,
        **kwargs: Any,
    ) -> StepOutcome:
        """IMU step (SPEC.md 6, step 4), then the inner task's events and rewards."""
        imu = imu_step(
            self.imu_cfg, task_state.imu, prev_state, state, self.dt, self.finite_diff_acc
        )
        outcome = self.inner.evaluate(prev_state, state, task_state.inner, step_count, **kwargs)
        return dataclasses.replace(outcome, task_state=WithImuState(outcome.task_state, imu))

    def make_renderer(self, core: Any, render_mode: str) -> Any:
        """The inner task's renderer."""
        return self.inner.make_renderer(core, render_mode)
