"""Simplified quadrotor ``simple_quad`` (the paper's eq. (2), SPEC.md 3.6).

The action ``[c, ω_des]`` acts directly: the collective thrust acceleration is ``κ_T c g``
along the body z axis and the body rates follow ``ω_des`` instantly (``rate_tau = 0``) or
through a first-order lag that is solved in closed form. The attitude is advanced on SO(3) by
the quaternion exponential of the integrated rate, so a constant rate is integrated exactly; the
translation (p, v) is integrated with RK4 or Euler, sampling the attitude at the stage times.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.dynamics.base import GRAVITY, DynamicsConfig, DynamicsModel, ParamSpec
from diffaero_envs.dynamics.presets import DEFAULT_PRESET
from diffaero_envs.dynamics.quadrotor import (
    F_EMA,
    QuadrotorState,
    components,
    identity_quat,
    renormalize_quat,
)
from diffaero_envs.dynamics.stability import StiffMode, Values, ode_growth
from diffaero_envs.math.rotations import quat_body_z, quat_exp, quat_mul, soa_zeros, stack_last

# Stage times of each integrator as indices into the attitudes at s = (0, h/2, h).
STAGE_TIMES: dict[str, tuple[int, ...]] = {"rk4": (0, 1, 1, 2), "euler": (0,)}


@dataclass(frozen=True)
class SimpleQuadrotorParams:
    """Per-env, per-agent parameters of ``simple_quad``, each ``[N, A]`` (SPEC.md 3.6)."""

    thrust_gain: Tensor  # κ_T [-], thrust acceleration per commanded c g
    drag: Tensor  # D_s [1/s], isotropic linear drag per unit mass (0 when drag is off)
    rate_tau: Tensor  # τ_ω [s], body-rate lag (0 when the lag is off)


def simple_quadrotor_specs(drag: bool, rate_tau: float) -> dict[str, ParamSpec]:
    """Build the parameter table of SPEC.md 3.6 for the given drag / rate-lag options.

    The rate lag is randomized by ±20 % around ``rate_tau`` (``[0.04, 0.06]`` for 0.05 s).
    Disabled features get a parameter fixed at 0.
    """
    off = ParamSpec(0.0, 0.0, 0.0, positive=False)
    hover = 1.0 / DEFAULT_PRESET.max_collective  # κ_T c_max > 1, or the drone cannot hover
    why = f"below {hover:g} = 1/c_max the largest thrust κ_T c_max g cannot hover"
    return {
        "thrust_gain": ParamSpec(
            1.0, 0.833, 1.25, "", "thrust gain κ_T (mirrors quad m̂/m)", hover, why=why
        ),
        "drag": (
            ParamSpec(0.6, 0.5, 0.7, "1/s", "linear drag per unit mass D_s", positive=False)
            if drag
            else off
        ),
        "rate_tau": (
            ParamSpec(rate_tau, 0.8 * rate_tau, 1.2 * rate_tau, "s", "body-rate lag τ_ω")
            if rate_tau > 0
            else off
        ),
    }


class SimpleQuadrotor(DynamicsModel):
    """``simple_quad``: ``ṗ = v``, ``v̇ = κ_T c g R e3 + g_vec − D_s v``, ``Ṙ = R [ω]_×``.

    Body rates: ``ω = ω_des`` (``rate_tau = 0``, default) or ``ω̇ = (ω_des − ω)/τ_ω`` solved
    exactly over each sub-step. Attitude: ``q_{k+1} = q_k ⊗ Exp(θ(h))`` with
    ``θ(s) = ∫₀ˢ ω``. Translation: RK4/Euler on (p, v) with the attitude at each stage time s
    taken as ``q_k ⊗ Exp(θ(s))``. After each step ``q ← q / sg(‖q‖)`` and the gradient decay
    acts on p, q, v, ω.
    """

    name = "simple_quad"
    family = "quadrotor"
    state_dim = 13
    action_dim = 4
    default_alpha = 1.0
    params_cls = SimpleQuadrotorParams
    needs_heading = False  # the step takes no heading vector (point masses may)

    def __init__(self, config: DynamicsConfig) -> None:
        drag = config.simple_quad.drag  # validated by SimpleQuadrotorOptions
        tau = float(config.simple_quad.rate_tau)
        if config.dynamics_preset != "default":
            raise ValueError(
                f"dynamics_preset={config.dynamics_preset!r} does not apply to "
                "dynamics='simple_quad' (it always uses the default quad action bounds); "
                "use dynamics='quad' for the presets"
            )
        overrides = config.dynamics_params or {}
        for name, enabled, option in (
            ("drag", drag, "simple_quad.drag=True"),
            ("rate_tau", tau > 0, "simple_quad.rate_tau > 0"),
        ):
            if name in overrides and not enabled:
                raise ValueError(
                    f"dynamics_params[{name!r}] needs {option}; the feature is off for this "
                    "simple_quad"
                )
        super().__init__(config, simple_quadrotor_specs(drag, float(tau)))
        self.drag = drag
        self.rate_tau = float(tau)
        self.rate_lag = self.rate_tau > 0.0
        if config.integrator not in STAGE_TIMES:
            raise ValueError(
                f"simple_quad supports integrators {sorted(STAGE_TIMES)}, got {config.integrator!r}"
            )
        self.stage_times = STAGE_TIMES[config.integrator]
        self.max_collective = DEFAULT_PRESET.max_collective
        self.max_body_rate = DEFAULT_PRESET.max_body_rate
        self.nominal_thrust_gain = self.param_specs["thrust_gain"].default
        self.check_physics()

    def stiff_modes(self) -> tuple[StiffMode, ...]:
        """The drag decay ``−D_s`` of the translation (if drag is on); the rate lag is exact."""
        if not self.drag:
            return ()
        integ = self.config.integrator

        def growth(values: Values, h: float) -> float:
            return ode_growth(integ, [-values["drag"]], h)

        return (StiffMode("velocity drag decay (rate D_s)", ("drag",), growth, "drag", unit="1/s"),)

    def action_bounds(self, params: SimpleQuadrotorParams) -> tuple[Tensor, Tensor]:
        """Physical bounds ``lo = (0, −r, −r, −r)``, ``hi = (c_max, r, r, r)``, ``[N, A, 4]``.

        The default quad's: c in [0, 5] g, body rates ±3.14 rad/s.
        """
        zero = torch.zeros_like(params.thrust_gain)
        rate = zero + self.max_body_rate
        return (
            stack_last((zero, -rate, -rate, -rate)),
            stack_last((zero + self.max_collective, rate, rate, rate)),
        )

    def hover_action(self, params: SimpleQuadrotorParams) -> Tensor:
        """Nominal hover command ``(1/κ_T, 0, 0, 0)`` with κ_T the table default, ``[N, A, 4]``.

        Exact hover for every env when randomization is off (then ``c = 1`` unless
        ``thrust_gain`` is overridden).
        """
        zero = torch.zeros_like(params.thrust_gain)
        return stack_last((zero + 1.0 / self.nominal_thrust_gain, zero, zero, zero))

    def initial_state(self, position: Tensor, params: SimpleQuadrotorParams) -> QuadrotorState:
        """Fresh state at rest at ``position`` ``[N, A, 3]``: level, v = ω = 0."""
        shape = position.shape[:-1]
        zeros = soa_zeros(shape, 3, device=position.device, dtype=position.dtype)
        return QuadrotorState(
            position=stack_last(position.detach().unbind(-1)),  # component-major copy
            quat=identity_quat(shape, position),
            velocity=zeros,
            body_rate=zeros,
            vel_ema=zeros,
            acc_total=zeros,
            rotor_state=None,
        )

    def integrate(
        self, state: QuadrotorState, action: Tensor, params: SimpleQuadrotorParams
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Integrate over the sub-steps: returns ``(p, q, v, ω)``, each ``[N, A, k]``.

        No quaternion renormalization and no gradient decay (those belong to :meth:`step`);
        this is the pure function that ``torch.autograd.gradcheck`` checks.
        """
        c, wdx, wdy, wdz = components(action)
        w_des = stack_last((wdx, wdy, wdz))
        thrust = (params.thrust_gain * c * GRAVITY).unsqueeze(-1)  # κ_T c g [m/s^2]
        gravity = thrust.new_tensor([0.0, 0.0, -GRAVITY])
        ndrag = params.drag.unsqueeze(-1) * -1.0 if self.drag else None
        h = self.h
        theta_h, theta_half = w_des * h, w_des * (0.5 * h)  # θ(s) = s ω_des without lag
        if self.rate_lag:
            # ω(s) = ω_des + (ω_k − ω_des) e^{−s/τ},  θ(s) = s ω_des + τ (1 − e^{−s/τ})(ω_k − ω_des)
            tau = params.rate_tau
            decay_h = torch.exp(-h / tau)
            lag_h = (tau * (1.0 - decay_h)).unsqueeze(-1)
            lag_half = (tau * (1.0 - torch.exp(-0.5 * h / tau))).unsqueeze(-1)
            decay_h = decay_h.unsqueeze(-1)
        else:
            # Constant rate: Exp(θ(h)) = Exp(θ(h)/2)² about one axis (one trigonometric Exp).
            exp_half = quat_exp(theta_half)
            exp_h = _square_coaxial(exp_half)

        def drive(q: Tensor) -> Tensor:
            return torch.addcmul(gravity, thrust, quat_body_z(q))  # κ_T c g z_B + g_vec

        p, q, v, w = state.position, state.quat, state.velocity, state.body_rate
        for _ in range(self.n_substeps):
            if self.rate_lag:
                dw = w - w_des
                exp_half = quat_exp(torch.addcmul(theta_half, lag_half, dw))
                exp_h = quat_exp(torch.addcmul(theta_h, lag_h, dw))
                w_next = torch.addcmul(w_des, decay_h, dw)
            else:
                w_next = w_des
            q_next = quat_mul(q, exp_h)
            if len(self.stage_times) > 1:
                drives = (drive(q), drive(quat_mul(q, exp_half)), drive(q_next))
            else:
                drives = (drive(q),)
            p, v = self._translate(p, v, iter([drives[i] for i in self.stage_times]), ndrag)
            q, w = q_next, w_next
        return p, q, v, w

    def _translate(
        self, p: Tensor, v: Tensor, drives: Iterator[Tensor], ndrag: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """One integrator sub-step of ``ṗ = v, v̇ = drive(s) − D_s v``.

        The attitude-dependent drive is an explicit function of the stage time, precomputed
        at s = 0, h/2, h; ``f`` takes them in the integrator's stage order.
        """

        def f(x: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
            _, vel = x
            a = next(drives)
            return vel, a if ndrag is None else torch.addcmul(a, ndrag, vel)

        return self.integrate_fn(f, (p, v), self.h)

    def step(
        self,
        state: QuadrotorState,
        action: Tensor,
        params: SimpleQuadrotorParams,
        heading: Tensor | None = None,
    ) -> QuadrotorState:
        """Advance one control period with the physical action ``[N, A, 4]`` held constant.

        ``heading`` is unused (point masses only).
        """
        p, q, v, w = self.integrate(state, action, params)
        q = renormalize_quat(q)
        p, q, v, w = self.decay(p), self.decay(q), self.decay(v), self.decay(w)
        vel_ema = torch.add(state.vel_ema, v - state.vel_ema, alpha=F_EMA)
        c = components(action)[0]
        thrust = (params.thrust_gain * c * GRAVITY).unsqueeze(-1)
        acc_total = torch.addcmul(q.new_tensor([0.0, 0.0, -GRAVITY]), thrust, quat_body_z(q))
        if self.drag:
            acc_total = torch.addcmul(acc_total, params.drag.unsqueeze(-1), v, value=-1.0)
        return QuadrotorState(p, q, v, w, vel_ema, acc_total, None)


def _square_coaxial(e: Tensor) -> Tensor:
    """``e ⊗ e = (w² − |v|², 2 w v)`` of a unit quaternion (rotation by twice the angle)."""
    w, x, y, z = e.unbind(-1)
    w2 = w + w
    vv = torch.addcmul(torch.addcmul(x * x, y, y), z, z)
    return stack_last((torch.addcmul(-vv, w, w), w2 * x, w2 * y, w2 * z))
