"""Continuous (``pmc``) and discrete (``pmd``) point-mass models (SPEC.md 3.2-3.4).

The action is a desired thrust acceleration (m/s^2) in the action frame (``local`` yaw frame by
default, or ``world``); a first-order lag moves the thrust state ``a`` toward it. The attitude is
not simulated: it is derived after every step, without gradient, from the thrust direction and a
heading vector (SPEC.md 3.4).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.dynamics.base import GRAVITY, DynamicsConfig, DynamicsModel, ParamSpec
from diffaero_envs.math.rotations import (
    quat_yaw_cos_sin,
    rotate_z_cs,
    soa_zeros,
    stack_last,
)


@dataclass(frozen=True)
class PointMassState:
    """State of a point-mass drone; every field is ``[N, A, k]``."""

    position: Tensor  # [N, A, 3] m, world
    velocity: Tensor  # [N, A, 3] m/s, world
    thrust_acc: Tensor  # [N, A, 3] m/s^2, world: the lagged thrust acceleration a
    vel_ema: Tensor  # [N, A, 3] m/s, world: exponential moving average of the velocity
    acc_total: Tensor  # [N, A, 3] m/s^2, world: v̇ at the post-step state
    command: Tensor  # [N, A, 3] m/s^2, world: thrust command u_w applied in the last step
    quat: Tensor  # [N, A, 4] wxyz, body -> world, derived (no gradient)
    yaw_cs: Tensor  # [N, A, 2] (cos ψ, sin ψ) of the ZYX yaw of quat, derived (no gradient)

    @property
    def body_rate(self) -> None:
        """Point masses simulate no body rates."""
        return None

    def yaw_cos_sin(self) -> tuple[Tensor, Tensor]:
        """``(cos ψ, sin ψ)`` ``[N, A]`` of the local (yaw-only) frame, computed once per step."""
        c, s = self.yaw_cs.unbind(-1)
        return c, s


@dataclass(frozen=True)
class PointMassParams:
    """Per-env, per-agent point-mass parameters, each ``[N, A]``."""

    drag: Tensor  # D [1/s], linear drag per unit mass
    lag_rate: Tensor  # λ [1/s], thrust lag rate
    ema_factor: Tensor  # f_ema [-], velocity EMA factor per step
    max_acc_xy: Tensor  # a_xy [m/s^2], horizontal command bound
    max_acc_z: Tensor  # a_z [m/s^2], vertical command bound


def point_mass_specs(randomize_lag: bool) -> dict[str, ParamSpec]:
    """The parameter table of SPEC.md 3.2 (pmd keeps λ fixed at 2.6, SPEC.md 3.3)."""
    lag_low, lag_high = (2.5, 2.7) if randomize_lag else (2.6, 2.6)
    return {
        "drag": ParamSpec(0.375, 0.30, 0.45, "1/s", "linear drag per unit mass", positive=False),
        "lag_rate": ParamSpec(2.6, lag_low, lag_high, "1/s", "thrust lag rate λ"),
        "ema_factor": ParamSpec(0.1, 0.08, 0.12, "", "velocity EMA factor"),
        "max_acc_xy": ParamSpec(20.0, 10.0, 20.0, "m/s^2", "horizontal thrust-acceleration bound"),
        "max_acc_z": ParamSpec(40.0, 25.0, 40.0, "m/s^2", "vertical thrust-acceleration bound"),
    }


ALIGN_YAW_MODES = ("vel_ema", "velocity", "target")
ACTION_FRAMES = ("local", "world")


class PointMassBase(DynamicsModel):
    """Common part of ``pmc`` and ``pmd``: action frame, bounds, resets, derived attitude."""

    family = "point_mass"
    state_dim = 9
    action_dim = 3
    params_cls = PointMassParams

    def __init__(self, config: DynamicsConfig, randomize_lag: bool) -> None:
        super().__init__(config, point_mass_specs(randomize_lag))
        self.action_frame = config.action_frame or "local"
        self.align_yaw = config.align_yaw or "vel_ema"
        if self.action_frame not in ACTION_FRAMES:
            raise ValueError(
                f"action_frame must be one of {ACTION_FRAMES}, got {self.action_frame!r}"
            )
        if self.align_yaw not in ALIGN_YAW_MODES:
            raise ValueError(f"align_yaw must be one of {ALIGN_YAW_MODES}, got {self.align_yaw!r}")
        self.needs_heading = self.align_yaw == "target"
        self._gravity: dict[tuple[torch.device, torch.dtype], Tensor] = {}

    def action_bounds(self, params: PointMassParams) -> tuple[Tensor, Tensor]:
        """Physical bounds ``lo = (−a_xy, −a_xy, 0)``, ``hi = (a_xy, a_xy, a_z)``, ``[N, A, 3]``."""
        axy, az = params.max_acc_xy, params.max_acc_z
        return stack_last((-axy, -axy, torch.zeros_like(az))), stack_last((axy, axy, az))

    def hover_action(self, params: PointMassParams) -> Tensor:
        """Physical action that holds hover: ``(0, 0, g)`` in either action frame."""
        zero = torch.zeros_like(params.drag)
        return stack_last((zero, zero, zero + GRAVITY))

    def initial_state(self, position: Tensor, params: PointMassParams) -> PointMassState:
        """Fresh hover state at ``position`` ``[N, A, 3]``: v = 0, a = (0, 0, g), q = identity."""
        shape = position.shape[:-1]
        kw = {"device": position.device, "dtype": position.dtype}
        # Distinct tensors per field: aliasing would trip torch.compile's guards.
        hover = self.hover_action(params).to(position.dtype)
        quat = soa_zeros(shape, 4, **kw)
        quat[..., 0] = 1.0
        yaw_cs = soa_zeros(shape, 2, **kw)
        yaw_cs[..., 0] = 1.0
        return PointMassState(
            position=position.detach().clone(),
            velocity=soa_zeros(shape, 3, **kw),
            thrust_acc=hover,
            vel_ema=soa_zeros(shape, 3, **kw),
            acc_total=soa_zeros(shape, 3, **kw),
            command=hover.clone(),
            quat=quat,
            yaw_cs=yaw_cs,
        )

    def command_world(self, state: PointMassState, action: Tensor) -> Tensor:
        """World thrust command ``u_w = Rz_t u`` with the yaw frozen at the start of the step."""
        if self.action_frame == "world":
            return action
        c, s = state.yaw_cos_sin()
        return rotate_z_cs(c, s, action)

    def gravity(self, like: Tensor) -> Tensor:
        """Gravity vector ``(0, 0, −g)`` broadcastable to ``like`` ``[N, A, 3]`` (cached)."""
        key = (like.device, like.dtype)
        g = self._gravity.get(key)
        if g is None:
            g = self._gravity[key] = like.new_tensor([0.0, 0.0, -GRAVITY])
        return g

    def finish(
        self,
        state: PointMassState,
        p: Tensor,
        v: Tensor,
        a: Tensor,
        command: Tensor,
        params: PointMassParams,
        heading: Tensor | None,
    ) -> PointMassState:
        """Gradient decay, total acceleration, velocity EMA and derived attitude.

        ``a_total = a + g − D v`` is read from the *decayed* post-step state (SPEC.md 3.1); for
        ``pmd`` it counts drag twice because drag is folded into ``a`` (parity, SPEC.md 3.3).
        """
        p, v, a = self.decay(p), self.decay(v), self.decay(a)
        acc_total = a + self.gravity(a) - params.drag.unsqueeze(-1) * v
        vel_ema = state.vel_ema + params.ema_factor.unsqueeze(-1) * (v - state.vel_ema)
        if self.align_yaw == "vel_ema":
            heading = vel_ema
        elif self.align_yaw == "velocity":
            heading = v
        elif heading is None:
            raise ValueError("align_yaw='target' needs the target velocity as `heading`")
        quat = point_mass_attitude(a.detach(), heading.detach())
        yaw_cs = stack_last(quat_yaw_cos_sin(quat))
        return PointMassState(p, v, a, vel_ema, acc_total, command, quat, yaw_cs)


class ContinuousPointMass(PointMassBase):
    """``pmc``: ``ṗ = v, v̇ = a + g − D v, ȧ = k (u_w − a)``, ``k = (1 − e^{−λ dt})/dt``."""

    name = "pmc"
    default_alpha = 1.0

    def __init__(self, config: DynamicsConfig) -> None:
        super().__init__(config, randomize_lag=True)

    def step(
        self,
        state: PointMassState,
        action: Tensor,
        params: PointMassParams,
        heading: Tensor | None = None,
    ) -> PointMassState:
        """Advance one control period with the physical action ``[N, A, 3]`` held constant."""
        u_w = self.command_world(state, action)
        drag = params.drag.unsqueeze(-1)
        # k uses the control period dt, not the sub-step (SPEC.md 3.2, "per-step exact" lag).
        k = ((1.0 - torch.exp(-params.lag_rate * self.dt)) / self.dt).unsqueeze(-1)
        g = self.gravity(u_w)

        def f(x: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
            _, v, a = x
            return v, a + g - drag * v, k * (u_w - a)

        x = (state.position, state.velocity, state.thrust_acc)
        for _ in range(self.n_substeps):
            x = self.integrate_fn(f, x, self.h)
        p, v, a = x
        return self.finish(state, p, v, a, u_w, params, heading)


class DiscretePointMass(PointMassBase):
    """``pmd``: the explicit update of SPEC.md 3.3, drag folded into the stored acceleration."""

    name = "pmd"
    default_alpha = 2.0

    def __init__(self, config: DynamicsConfig) -> None:
        super().__init__(config, randomize_lag=False)

    def step(
        self,
        state: PointMassState,
        action: Tensor,
        params: PointMassParams,
        heading: Tensor | None = None,
    ) -> PointMassState:
        """Advance one control period with the physical action ``[N, A, 3]`` held constant."""
        u_w = self.command_world(state, action)
        drag = params.drag.unsqueeze(-1)
        w = (1.0 - torch.exp(-params.lag_rate * self.h)).unsqueeze(-1)
        g = self.gravity(u_w)
        h = self.h
        p, v, a = state.position, state.velocity, state.thrust_acc
        for _ in range(self.n_substeps):
            p_next = p + h * (v + (0.5 * h) * (a + g))
            a_next = a + w * (u_w - a) - drag * v
            v_next = v + h * (0.5 * (a + a_next) + g)
            p, v, a = p_next, v_next, a_next
        return self.finish(state, p, v, a, u_w, params, heading)


def point_mass_attitude(thrust_acc: Tensor, heading: Tensor) -> Tensor:
    """Attitude with body z along the thrust and yaw following ``heading`` (SPEC.md 3.4).

    Both inputs are ``[..., 3]`` (world). Returns a unit quaternion (wxyz, w >= 0):
    ``q = q_yaw(ψ_h) ⊗ q_tilt`` with ``ψ_h = atan2(e_y, e_x)`` and ``q_tilt`` the minimal rotation
    taking e3 to the thrust direction seen in the heading frame. Both factors use the half-angle
    identity ``(cos θ/2, sin θ/2 n) ∝ (1 + cos θ, sin θ n)`` and one normalization of the
    product, instead of trigonometric calls: this gradient-free step is then ~60 cheap ops.
    Both unnormalized factors have ``w >= 0``, so the product does too (no sign flip needed).
    """
    ex, ey, _ = heading.unbind(-1)
    ax, ay, az = thrust_acc.unbind(-1)
    # (cos ψ, sin ψ) of the heading; atan2(0, 0) = 0 gives (1, 0).
    e_sq = ex * ex + ey * ey
    no_heading = e_sq < 1e-30
    e_inv = torch.rsqrt(e_sq.clamp_min(1e-30))
    c = (ex * e_inv).masked_fill(no_heading, 1.0)
    s = (ey * e_inv).masked_fill(no_heading, 0.0)
    # Thrust in the heading frame, a' = RotZ(ψ)ᵀ a; q_tilt ∝ (‖a‖ + a'_z, −a'_y, a'_x, 0).
    a_norm = (ax * ax + ay * ay + az * az).sqrt()
    along = c * ax + s * ay
    across = c * ay - s * ax
    tw = a_norm + az
    flipped = tw <= 1e-7 * a_norm  # thrust straight down: β = π about e1 (SPEC.md 3.4 guard)
    tiny = a_norm < 1e-6  # no thrust: identity tilt
    tw = tw.masked_fill(tiny, 1.0)
    tx = (-across).masked_fill(flipped, 1.0).masked_fill(tiny, 0.0)
    ty = along.masked_fill(flipped | tiny, 0.0)
    # q_yaw ∝ (1 + cos ψ, 0, 0, sin ψ); at ψ = π it is (0, 0, 0, 1).
    yw = 1.0 + c
    yz = s.masked_fill(yw < 1e-9, 1.0)
    # q_yaw ⊗ q_tilt, then one normalization.
    qw, qx, qy, qz = yw * tw, yw * tx - yz * ty, yw * ty + yz * tx, yz * tw
    inv = torch.rsqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    return stack_last((qw * inv, qx * inv, qy * inv, qz * inv))
