"""Continuous (``pmc``) and discrete (``pmd``) point-mass models (SPEC.md 3.2-3.4).

The action is a desired thrust acceleration (m/s^2) in the action frame (``local`` yaw frame by
default, or ``world``); a first-order lag moves the thrust state ``a`` toward it. The attitude is
not simulated: it is derived after every step, without gradient, from the thrust direction and a
heading vector (SPEC.md 3.4).
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.dynamics.base import GRAVITY, DynamicsConfig, DynamicsModel, ParamSpec
from diffaero_envs.dynamics.stability import INTEGRATOR_ORDER, StiffMode, Values, ode_growth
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


EMA_WHY = "the EMA v̄ ← v̄ + f (v − v̄) converges iff |1 − f| < 1"
HOVER_WHY = f"the vertical bound must exceed g = {GRAVITY} m/s^2, or the drone cannot hover"


def point_mass_specs(randomize_lag: bool) -> dict[str, ParamSpec]:
    """The parameter table of SPEC.md 3.2 (pmd keeps λ fixed at 2.6, SPEC.md 3.3).

    Allowed ranges (SPEC.md 3.7): D >= 0, λ > 0, 0 < f_ema < 2, a_xy > 0, a_z > g; the drag's
    upper limit depends on the integrator and step (:meth:`PointMassBase.stiff_modes`).
    """
    lag_low, lag_high = (2.5, 2.7) if randomize_lag else (2.6, 2.6)
    return {
        "drag": ParamSpec(0.375, 0.30, 0.45, "1/s", "linear drag per unit mass", positive=False),
        "lag_rate": ParamSpec(2.6, lag_low, lag_high, "1/s", "thrust lag rate λ"),
        "ema_factor": ParamSpec(
            0.1, 0.08, 0.12, "", "velocity EMA factor", maximum=2.0, why=EMA_WHY
        ),
        "max_acc_xy": ParamSpec(20.0, 10.0, 20.0, "m/s^2", "horizontal thrust-acceleration bound"),
        "max_acc_z": ParamSpec(
            40.0, 25.0, 40.0, "m/s^2", "vertical thrust-acceleration bound", GRAVITY, why=HOVER_WHY
        ),
    }


class PointMassBase(DynamicsModel):
    """Common part of ``pmc`` and ``pmd``: action frame, bounds, resets, derived attitude."""

    family = "point_mass"
    state_dim = 9
    action_dim = 3
    params_cls = PointMassParams

    def __init__(self, config: DynamicsConfig, randomize_lag: bool) -> None:
        super().__init__(config, point_mass_specs(randomize_lag))
        self.action_frame = config.point_mass.action_frame  # validated by PointMassOptions
        self.align_yaw = config.point_mass.align_yaw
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
        self.order = INTEGRATOR_ORDER[config.integrator]
        self._coefficient_cache: tuple | None = None
        self.check_physics()

    def stiff_modes(self) -> tuple[StiffMode, ...]:
        """Eigenvalues of ``M`` (SPEC.md 3.2): ``0`` (position), ``−D`` and ``−k``.

        ``k h = (1 − e^{−λ dt}) / n_substeps < 1`` is always stable; ``D h`` is bounded.
        """
        integ, dt = self.config.integrator, self.dt

        def drag(values: Values, h: float) -> float:
            return ode_growth(integ, [-values["drag"]], h)

        def lag(values: Values, h: float) -> float:
            return ode_growth(integ, [-(1.0 - math.exp(-values["lag_rate"] * dt)) / dt], h)

        return (
            StiffMode("velocity drag decay (rate D)", ("drag",), drag, "drag", unit="1/s"),
            StiffMode("thrust lag (rate k)", ("lag_rate",), lag, "lag_rate", unit="1/s"),
        )

    def step(
        self,
        state: PointMassState,
        action: Tensor,
        params: PointMassParams,
        heading: Tensor | None = None,
    ) -> PointMassState:
        """Advance one control period with the physical action ``[N, A, 3]`` held constant.

        The ODE is linear with constant input over the step, so the integrator's stages are
        evaluated in closed form (:func:`linear_step_coefficients`): ``x⁺ = T x + b(u)`` per
        sub-step, 9 fused multiply-adds instead of evaluating the stages (RK4: 4 of them).
        """
        u_w = self.command_world(state, action)
        c = self.coefficients(params)
        p, v, a = state.position, state.velocity, state.thrust_acc
        for _ in range(self.n_substeps):
            p_next = torch.addcmul(p + c.p_g, c.p_v, v).addcmul_(c.p_a, a).addcmul_(c.p_u, u_w)
            v_next = torch.addcmul(c.v_g, c.v_v, v).addcmul_(c.v_a, a).addcmul_(c.v_u, u_w)
            a = torch.addcmul(c.a_a * a, c.a_u, u_w)
            p, v = p_next, v_next
        return self.finish(state, p, v, a, u_w, params, heading)

    def coefficients(self, params: PointMassParams) -> LinearStep:
        """The sub-step map of these parameters, cached while the parameter tensors are unchanged.

        Parameters change only at resets (new tensors), so a step without a reset reuses the
        last map; inside ``torch.compile`` it is recomputed (and fused) every step.
        """
        drag, lag = params.drag, params.lag_rate
        g = self.gravity(drag)
        if torch.compiler.is_compiling() or drag.requires_grad or lag.requires_grad:
            return linear_step_coefficients(drag, lag, self.dt, self.h, self.order, g)
        versions = (drag._version, lag._version)
        cached = self._coefficient_cache
        if cached is None or cached[0] is not drag or cached[1] is not lag or cached[2] != versions:
            coef = linear_step_coefficients(drag, lag, self.dt, self.h, self.order, g)
            # holding the keyed tensors keeps their identity from being reused
            self._coefficient_cache = cached = (drag, lag, versions, coef)
        return cached[3]


class DiscretePointMass(PointMassBase):
    """``pmd``: the explicit update of SPEC.md 3.3, drag folded into the stored acceleration."""

    name = "pmd"
    default_alpha = 2.0

    def __init__(self, config: DynamicsConfig) -> None:
        super().__init__(config, randomize_lag=False)
        self.check_physics()

    def stiff_modes(self) -> tuple[StiffMode, ...]:
        """The (v, a) update per axis: ``x' = A x``, ``A = [[1 − hD/2, h(2 − w)/2], [−D, 1 − w]]``.

        Stable iff ``D h < 2 w`` (``w = 1 − e^{−λh}``, SPEC.md 3.7); D = 0 leaves the neutral
        velocity mode (eigenvalue 1, free flight) and the lag mode ``1 − w``.
        """
        return (
            StiffMode(
                "velocity/thrust update (drag folded into the thrust state)",
                ("drag", "lag_rate"),
                pmd_growth,
                "drag",
                unit="1/s",
            ),
        )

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


def pmd_growth(values: Values, h: float) -> float:
    """Spectral radius of the ``pmd`` (v, a) sub-step map (the neutral D = 0 mode left out)."""
    drag, w = values["drag"], 1.0 - math.exp(-values["lag_rate"] * h)
    if drag == 0.0:
        return 1.0 - w
    trace = 2.0 - 0.5 * h * drag - w
    det = 1.0 - w + 0.5 * h * drag
    root = cmath.sqrt(0.25 * trace * trace - det)
    return max(abs(0.5 * trace + root), abs(0.5 * trace - root))


# INTEGRATOR_ORDER (stability.py): for a linear ODE with constant input every explicit
# Runge-Kutta method of s = p <= 4 stages and order p has the truncated exponential as its map.


@dataclass(frozen=True)
class LinearStep:
    """One ``pmc`` sub-step ``x⁺ = T x + b`` of ``x = (p, v, a)``, per env and agent.

    Coefficients are ``[N, A, 1]`` (multiplying a 3-vector), the gravity terms ``[N, A, 3]``:
    ``p⁺ = p + p_v v + p_a a + p_g + p_u u``, ``v⁺ = v_v v + v_a a + v_g + v_u u``,
    ``a⁺ = a_a a + a_u u``.
    """

    p_v: Tensor
    p_a: Tensor
    p_g: Tensor
    p_u: Tensor
    v_v: Tensor
    v_a: Tensor
    v_g: Tensor
    v_u: Tensor
    a_a: Tensor
    a_u: Tensor


def linear_step_coefficients(
    drag: Tensor, lag_rate: Tensor, dt: float, h: float, order: int, gravity: Tensor
) -> LinearStep:
    """The step map of an order-``order`` Runge-Kutta sub-step ``h`` of the ``pmc`` ODE.

    Per axis ``x' = M x + c`` with ``x = (p, v, a)``, ``M = [[0, 1, 0], [0, −D, 1], [0, 0, −k]]``,
    ``c = (0, g, k u)`` and ``k = (1 − e^{−λ dt}) / dt`` (SPEC.md 3.2). With ``A = h M`` the stages
    collapse to ``x⁺ = T x + h S c``, ``S = Σ_{j<p} A^j / (j + 1)!`` (Horner) and ``T = I + A S``;
    both are upper triangular. ``drag`` and ``lag_rate`` are ``[N, A]``, ``gravity`` ``[3]``.
    """
    alpha = (h * drag).unsqueeze(-1)  # h D
    k = ((1.0 - torch.exp(-lag_rate * dt)) / dt).unsqueeze(-1)
    beta = h * k  # h k
    one = torch.ones_like(alpha)
    zero = torch.zeros_like(alpha)
    s12, s13, s22, s23, s33 = zero, zero, one, zero, one  # S = I
    for j in range(order - 1, 0, -1):  # S ← I + A S / (j + 1)
        c = 1.0 / (j + 1)
        s12, s13, s22, s23, s33 = (
            (c * h) * s22,
            (c * h) * s23,
            1.0 - c * alpha * s22,
            c * (h * s33 - alpha * s23),
            1.0 - c * beta * s33,
        )
    hk = h * k

    def soa(x: Tensor) -> Tensor:  # component-major, like the state it is added to
        return x.movedim(-1, 0).contiguous().movedim(0, -1)

    return LinearStep(
        p_v=h * s22,
        p_a=h * s23,
        p_g=soa((h * s12) * gravity),
        p_u=hk * s13,
        v_v=1.0 - alpha * s22,
        v_a=h * s33 - alpha * s23,
        v_g=soa((h * s22) * gravity),
        v_u=hk * s23,
        a_a=1.0 - beta * s33,
        a_u=hk * s33,
    )
