"""Position Control (SPEC.md 7.2): fly to the origin from a random start and hover there."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.core.config import EnvConfig, check_positive, check_range
from diffaero_envs.math.rotations import (
    quat_body_z,
    quat_to_euler_zyx,
    rotate_z_cs,
    soa_zeros,
)
from diffaero_envs.tasks.base import (
    StepOutcome,
    Task,
    safe_norm,
    smooth_l1_of_norm,
    squared_norm,
    target_velocity,
    weighted_sum,
)


@dataclass(frozen=True)
class PositionControlConfig(EnvConfig):
    """Position Control options; the shared options are documented on :class:`EnvConfig`."""

    half_size: float = 10.0  # L [m]: start box [-L+0.5, L-0.5]^3, terminate beyond |p_k| > L
    max_time: float = 20.0  # episode time limit [s] (600 steps at dt = 1/30)
    v_max_range: tuple[float, float] = (5.0, 10.0)  # per-episode speed cap of target_vel [m/s]
    arrive_radius: float = 0.5  # arrival when ‖p − p*‖ < this [m]
    wait_before_truncate: float = 5.0  # truncate this long after the first arrival [s]

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "half_size")
        if self.half_size <= 0.5:
            raise ValueError(
                f"half_size must be > 0.5 m (starts lie in ±(L − 0.5)), got {self.half_size}"
            )
        check_positive(self, "max_time")
        check_range(self, "v_max_range", 1e-3, 1e3)
        check_positive(self, "arrive_radius")
        check_positive(self, "wait_before_truncate")


@dataclass(frozen=True)
class PositionControlState:
    """Per-episode task state."""

    target: Tensor  # [N, A, 3] m, world
    v_max: Tensor  # [N, A] m/s, speed cap of the target velocity
    arrive_time: Tensor  # [N] s, time of the first arrival (0 = not yet)


# Weights of SPEC.md 7.2: (loss weights, reward weights, reward constant C).
WEIGHTS = {
    "point_mass": (
        {"vel": 1.0, "jerk": 0.01, "pos": 0.1},
        {"vel": 0.5, "jerk": 0.01, "pos": 0.1},
        1.0,
    ),
    "quadrotor": (
        {"vel": 1.0, "jerk": 0.001, "pos": 3.0, "att": 0.1},
        {"vel": 1.0, "jerk": 0.001, "pos": 3.0, "att": 0.1},
        1.0,
    ),
}

VEL_BOUND = 1e3  # finite observation bound for velocities [m/s]


class PositionControl(Task):
    """Single-agent Position Control with any dynamics model (``DiffAero/PositionControl-v0``)."""

    config_cls = PositionControlConfig

    def __init__(self, config: PositionControlConfig, model, device, dtype) -> None:
        super().__init__(config, model, device, dtype)
        self.max_time = config.max_time
        self.point_mass = model.family == "point_mass"
        self.local = config.obs_frame == "local"
        self.loss_weights, self.reward_weights, self.reward_constant = WEIGHTS[model.family]
        base = 9 if (self.point_mass and self.local) else 10
        self.act_dim = model.action_dim
        self.obs_dim = base + (self.act_dim if config.last_action_in_obs else 0)
        self.state_dim = 13

    # -- spaces -----------------------------------------------------------------------------
    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds: target velocity ±v_max, unit vectors/quaternions ±1, velocities ±1e3 m/s."""
        vmax = float(self.config.v_max_range[1])
        middle = 3 if (self.point_mass and self.local) else 4
        high = np.concatenate(
            [np.full(3, vmax), np.ones(middle), np.full(3, VEL_BOUND)]
            + ([np.ones(self.act_dim)] if self.config.last_action_in_obs else [])
        ).astype(np.float32)
        return -high, high

    # -- episodes ---------------------------------------------------------------------------
    def episode_noise(self, generator: torch.Generator, num_envs: int) -> Tensor:
        """Uniform draws ``[4, N, A]``: start position (3) and speed cap (1)."""
        shape = (4, num_envs, self.n_agents)
        return torch.rand(shape, generator=generator, device=self.device, dtype=self.dtype)

    def episodes_from_noise(self, u: Tensor) -> tuple[Tensor, PositionControlState]:
        """Start ``p ~ U[−L+0.5, L−0.5]³``, target at the origin, ``v_max ~ U[range]``."""
        num_envs = u.shape[1]
        kw = {"device": u.device, "dtype": u.dtype}
        span = self.config.half_size - 0.5
        start = (2.0 * span) * u[:3].movedim(0, -1) - span
        lo, hi = self.config.v_max_range
        v_max = lo + (hi - lo) * u[3]
        target = soa_zeros((num_envs, self.n_agents), 3, **kw)
        arrive = torch.zeros(num_envs, **kw)
        return start, PositionControlState(target, v_max, arrive)

    def heading(self, state, task_state: PositionControlState) -> Tensor:
        """Target velocity, for ``align_yaw='target'``."""
        return target_velocity(state.position, task_state.target, task_state.v_max)

    # -- observations -----------------------------------------------------------------------
    def observe(
        self, state, task_state: PositionControlState, last_action: Tensor | None, cache=None
    ) -> Tensor:
        """The observation table of SPEC.md 7.2, ``[N, A, D]``."""
        if cache is None:
            tvel = target_velocity(state.position, task_state.target, task_state.v_max)
        else:
            tvel = cache["target_vel"]
        quat = state.quat
        if self.local:
            c, s = state.yaw_cos_sin()
            tvel, vel = rotate_z_cs(c, -s, tvel), rotate_z_cs(c, -s, state.velocity)
        else:
            vel = state.velocity
        if self.point_mass:  # z_B (world) in the local layout, q (no gradient) in the world one
            middle = quat_body_z(quat.detach()) if self.local else quat.detach()
        else:
            middle = quat
        parts = [tvel, middle, vel]
        if self.config.last_action_in_obs:
            parts.append(last_action)
        return torch.cat(parts, dim=-1)

    def privileged_state(self, state, task_state: PositionControlState) -> Tensor:
        """``[p* − p, q, v, a_total | ω]`` (13); p and q detached (SPEC.md 7.2)."""
        rel = (task_state.target - state.position).detach()
        last = state.acc_total if self.point_mass else state.body_rate
        out = torch.cat([rel, state.quat.detach(), state.velocity, last], dim=-1)
        return out[:, 0]

    # -- rewards and events -----------------------------------------------------------------
    def terms(
        self, state, task_state: PositionControlState, dist: Tensor, tvel: Tensor
    ) -> dict[str, Tensor]:
        """Unweighted loss terms ``[N, A]`` (graph-carrying) of SPEC.md 7.1.

        ``dist`` is ``‖p − p*‖`` (graph-carrying) and ``tvel`` the target velocity (detached).
        """
        ebar = state.vel_ema if self.point_mass else state.velocity
        terms = {"vel": smooth_l1_of_norm(ebar - tvel), "pos": 1.0 - torch.exp(-dist)}
        if self.point_mass:
            terms["jerk"] = squared_norm(state.command - state.thrust_acc.detach())
        else:
            terms["jerk"] = safe_norm(state.body_rate)
            rpy = quat_to_euler_zyx(state.quat)
            roll, pitch, _ = rpy.unbind(-1)
            terms["att"] = roll * roll + pitch * pitch
        return terms

    def evaluate(
        self, prev_state, state, task_state: PositionControlState, step_count: Tensor
    ) -> StepOutcome:
        """Termination (out of the box), truncation (time limit, arrival rule), both rewards."""
        offset = state.position - task_state.target  # graph-carrying, shared by every term
        dist_g = safe_norm(offset)
        dist = dist_g.detach()
        # target_vel = (p* − p) / max(‖p* − p‖ / v_max, 1), detached (SPEC.md 7.1)
        tvel = -offset.detach() / (dist / task_state.v_max).clamp_min(1.0).unsqueeze(-1)
        px, py, pz = state.position.detach().abs().unbind(-1)
        out_of_box = torch.maximum(torch.maximum(px, py), pz) > self.config.half_size  # [N, A]
        terminated = out_of_box.any(-1)
        arrived = (dist < self.config.arrive_radius).all(-1)  # [N]
        now = step_count.to(self.dtype) * self.dt
        first = arrived & (task_state.arrive_time <= 0)
        arrive_time = torch.where(first, now, task_state.arrive_time)
        waited = arrived & (now > arrive_time + self.config.wait_before_truncate)
        timeout = step_count >= self.max_steps
        truncated = (timeout | waited) & ~terminated
        success = arrived & truncated

        terms = self.terms(state, task_state, dist_g, tvel)
        loss = weighted_sum(terms, self.loss_weights)
        detached = {k: v.detach() for k, v in terms.items()}
        reward = self.reward_constant - weighted_sum(detached, self.reward_weights)
        new_task_state = PositionControlState(task_state.target, task_state.v_max, arrive_time)
        return StepOutcome(
            loss,
            reward,
            terms,
            detached,
            terminated,
            truncated,
            success,
            new_task_state,
            cache={"target_vel": tvel},
        )
