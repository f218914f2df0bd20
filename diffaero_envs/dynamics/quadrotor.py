"""Full rigid-body quadrotor ``quad`` with a body-rate controller (SPEC.md 3.5).

The action is ``[c, ω_des]``: collective thrust in units of g and desired body rates (rad/s).
A feedback-linearising body-rate loop turns it into a wrench; optionally an X mixer splits the
wrench into four rotor thrusts clamped to ``[0, T_max]``, and optionally a first-order motor lag
delays the rotor thrusts (or the wrench without rotor limits). The rigid body is integrated with
RK4 or Euler, re-evaluating the controller at every stage.

Implementation notes (performance): the integrator works on component-major blocks
``[k, N, A]`` (p, q, v, ω, rotor state), every formula is written per component on contiguous
``[N, A]`` slices, constants of the step are computed once per step (:class:`_RigidBodyRHS`),
and the hot path uses no trigonometric function and no 3x3 matrix. With
``J = diag(J_xy, J_xy, J_z)`` the gyroscopic term is
``ω × Jω = ((J_z − J_xy) ω_y ω_z, −(J_z − J_xy) ω_x ω_z, 0)``, and with
``D = diag(D_xy, D_xy, D_z)`` the drag is ``R D Rᵀ v = D_xy v + (D_z − D_xy)(z_B·v) z_B``; both
identities are exact and avoid rotating v into the body frame.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.dynamics.base import GRAVITY, DynamicsConfig, DynamicsModel
from diffaero_envs.dynamics.presets import QuadrotorPreset, get_preset
from diffaero_envs.dynamics.stability import StiffMode, Values, ode_growth
from diffaero_envs.math.rotations import quat_yaw_cos_sin, soa_zeros, stack_last

F_EMA = 0.1  # velocity EMA factor of the quadrotor models (fixed, SPEC.md 3.1)


@dataclass(frozen=True)
class QuadrotorState:
    """State of a quadrotor (``quad`` and ``simple_quad``); every field is ``[N, A, k]``."""

    position: Tensor  # [N, A, 3] m, world
    quat: Tensor  # [N, A, 4] wxyz, body -> world, unit
    velocity: Tensor  # [N, A, 3] m/s, world
    body_rate: Tensor  # [N, A, 3] rad/s, body
    vel_ema: Tensor  # [N, A, 3] m/s, world: exponential moving average of the velocity
    acc_total: Tensor  # [N, A, 3] m/s^2, world: v̇ at the post-step state, held action
    # [N, A, 4] with motor lag: rotor thrusts f_i [N] (rotor limits on) or the lagged wrench
    # (T [N], τ_x, τ_y, τ_z [N m]) (rotor limits off); None without motor lag.
    rotor_state: Tensor | None = None

    def yaw_cos_sin(self) -> tuple[Tensor, Tensor]:
        """``(cos ψ, sin ψ)`` ``[N, A]`` of the local (yaw-only) frame (no gradient)."""
        return quat_yaw_cos_sin(self.quat.detach())


@dataclass(frozen=True)
class QuadrotorParams:
    """Per-env, per-agent parameters of ``quad``, each ``[N, A]`` (SPEC.md 3.5 table)."""

    mass: Tensor  # m [kg]
    arm_length: Tensor  # L_arm [m], centre to rotor
    yaw_torque_coef: Tensor  # c_τ [m], yaw torque per unit rotor thrust
    inertia_xy: Tensor  # J_xy [kg m^2]
    inertia_z: Tensor  # J_z [kg m^2]
    drag_xy: Tensor  # D_xy [N s/m], body x/y linear drag
    drag_z: Tensor  # D_z [N s/m], body z linear drag


def components(x: Tensor) -> tuple[Tensor, ...]:
    """Contiguous ``[...]`` slices of the last axis of ``x`` (a copy only if interleaved)."""
    return x.movedim(-1, 0).contiguous().unbind(0)


def renormalize_quat(q: Tensor) -> Tensor:
    """``q / sg(‖q‖)``: unit quaternion whose gradient treats the norm as a constant."""
    with torch.no_grad():
        w, x, y, z = q.unbind(-1)
        inv = torch.rsqrt(torch.addcmul(torch.addcmul(w * w, x, x), y, y) + z * z)
    return q * inv.unsqueeze(-1)


def identity_quat(shape: tuple[int, ...], like: Tensor) -> Tensor:
    """``(1, 0, 0, 0)`` of logical shape ``[*shape, 4]``, stored component-major."""
    kw = {"device": like.device, "dtype": like.dtype}
    return soa_zeros(shape, 4, **kw) + torch.tensor([1.0, 0.0, 0.0, 0.0], **kw)


class Quadrotor(DynamicsModel):
    """``quad``: rigid body with a body-frame feedback-linearising rate controller.

    Dynamics (SPEC.md 3.5), ``z_B = R(q/‖q‖) e3``::

        ṗ = v
        v̇ = (T/m) z_B + g_vec − (1/m) R D Rᵀ v
        q̇ = ½ q ⊗ (0, ω)
        ω̇ = J⁻¹ (τ − ω × J ω)
        T = c g m̂,   τ = Ĵ K ⊙ (ω_des − ω) + s_x (ω × Ĵ ω),   s_x = 1/max(sg(‖ω × Ĵω‖)/100, 1)

    ``m̂, Ĵ`` (and the mixer's ``ℓ̂, ĉ_τ``) are the preset defaults in effect (after
    ``dynamics_params`` overrides) for ``controller_params="nominal"``, or the env's sampled
    values for ``"true"``. After each step ``q ← q / sg(‖q‖)`` and the gradient decay acts on
    every state tensor.
    """

    name = "quad"
    family = "quadrotor"
    state_dim = 13
    action_dim = 4
    default_alpha = 1.0
    params_cls = QuadrotorParams
    needs_heading = False  # the step takes no heading vector (point masses may)

    def __init__(self, config: DynamicsConfig) -> None:
        self.preset: QuadrotorPreset = get_preset(config.dynamics_preset)
        super().__init__(config, self.preset.params)
        preset = self.preset
        options = config.quad  # validated by QuadrotorOptions; None takes the preset's
        self.controller_params = options.controller_params
        rotor_limits = preset.rotor_limits if options.rotor_limits is None else options.rotor_limits
        self.rotor_limits = bool(rotor_limits)
        tau = options.motor_tau
        if tau is None:
            tau = preset.motor_tau if preset.motor_lag else 0.0
        self.motor_tau = float(tau)
        self.motor_lag = self.motor_tau > 0.0
        self.true_controller = self.controller_params == "true"
        self.rate_gain = preset.rate_gain
        self.max_collective = preset.max_collective
        self.max_body_rate = preset.max_body_rate
        self.rotor_max_thrust = preset.rotor_max_thrust
        # Nominal (controller) values: the parameter table's defaults after overrides.
        spec = self.param_specs
        self.nominal = {name: spec[name].default for name in spec}
        self._scalar_cache: dict[tuple, dict[str, Tensor]] = {}
        self.check_hover()
        self.check_physics()

    # ----------------------------------------------------------------------------------------
    # parameter checks (SPEC.md 3.7), once at construction
    # ----------------------------------------------------------------------------------------

    def check_hover(self) -> None:
        """The heaviest vehicle of the mass range must be able to hover (thrust >= weight)."""
        m_max = self.param_specs["mass"].high
        m_hat = None if self.true_controller else self.nominal["mass"]
        thrust = self.max_collective * GRAVITY * (m_max if m_hat is None else m_hat)
        limit = "the collective bound c_max m̂ g"
        if self.rotor_limits and 4.0 * self.rotor_max_thrust < thrust:
            thrust, limit = 4.0 * self.rotor_max_thrust, "the rotor limits 4 T_max"
        if thrust <= m_max * GRAVITY:
            raise ValueError(
                f"dynamics_params['mass']: a {m_max:g} kg vehicle cannot hover: {limit} = "
                f"{thrust:.4g} N is not above its weight {m_max * GRAVITY:.4g} N; allowed: "
                f"mass < {thrust / GRAVITY:.4g} kg (SPEC.md 3.7)"
            )

    def stiffness_options(self) -> dict[str, float]:
        """The motor time constant (0 without motor lag)."""
        return {"motor_tau": self.motor_tau}

    def stiff_modes(self) -> tuple[StiffMode, ...]:
        """Drag ``−D/m`` per body axis and the linearized body-rate loop per axis (SPEC.md 3.7).

        Rate loop: ``ω̇ = −g ω`` with ``g = K Ĵ/J · r`` (``r = ℓ/ℓ̂`` or ``c_τ/ĉ_τ`` through the
        mixer with rotor limits); with motor lag ``τ`` it becomes ``s² + s/τ + g/τ = 0``, plus
        the thrust lag ``−1/τ``. The gyroscopic term (state-dependent, capped) is left out.
        """
        integ = self.config.integrator

        def drag(axis: str) -> StiffMode:
            name = f"drag_{axis}"

            def growth(values: Values, h: float) -> float:
                return ode_growth(integ, [-values[name] / values["mass"]], h)

            label = f"velocity drag decay (rate {name} / mass)"
            return StiffMode(label, (name, "mass"), growth, name, unit="N s/m")

        modes = [drag("xy"), drag("z")]
        for i, (inertia, lever) in enumerate(
            (
                ("inertia_xy", "arm_length"),
                ("inertia_xy", "arm_length"),
                ("inertia_z", "yaw_torque_coef"),
            )
        ):
            modes.append(self._rate_mode("xyz"[i], self.rate_gain[i], inertia, lever))
        return tuple(modes)

    def _rate_mode(self, axis: str, gain: float, inertia: str, lever: str) -> StiffMode:
        """The body-rate loop of one axis (``lever``: the mixer's arm or yaw coefficient)."""
        integ, nominal = self.config.integrator, self.nominal
        true, limits = self.true_controller, self.rotor_limits

        def growth(values: Values, h: float) -> float:
            j_hat = values[inertia] if true else nominal[inertia]
            ratio = values[lever] / nominal[lever] if limits and not true else 1.0
            g = gain * j_hat / values[inertia] * ratio
            tau = values["motor_tau"]
            if tau <= 0.0:
                return ode_growth(integ, [-g], h)
            root = cmath.sqrt(0.25 / tau**2 - g / tau)
            return ode_growth(integ, [-0.5 / tau + root, -0.5 / tau - root, -1.0 / tau], h)

        lag = self.motor_lag
        label = f"body-rate loop about {axis}" + (" with motor lag" if lag else "")
        blame, unit = ("motor_tau", "s") if lag else (inertia, "kg m^2")
        return StiffMode(label, (inertia, lever, "motor_tau"), growth, blame, "lower", unit)

    # ----------------------------------------------------------------------------------------
    # public interface
    # ----------------------------------------------------------------------------------------

    def action_bounds(self, params: QuadrotorParams) -> tuple[Tensor, Tensor]:
        """Physical bounds ``lo = (0, −r, −r, −r)``, ``hi = (c_max, r, r, r)``, ``[N, A, 4]``."""
        zero = torch.zeros_like(params.mass)
        rate = zero + self.max_body_rate
        return (
            stack_last((zero, -rate, -rate, -rate)),
            stack_last((zero + self.max_collective, rate, rate, rate)),
        )

    def hover_action(self, params: QuadrotorParams) -> Tensor:
        """Nominal hover command ``(1, 0, 0, 0)``, ``[N, A, 4]``.

        c = 1 hovers the nominal vehicle: exact hover for every env when randomization is off
        or ``controller_params="true"`` (with ``"nominal"`` the plant mass is randomized).
        """
        zero = torch.zeros_like(params.mass)
        return stack_last((zero + 1.0, zero, zero, zero))

    def initial_state(self, position: Tensor, params: QuadrotorParams) -> QuadrotorState:
        """Fresh state at rest at ``position`` ``[N, A, 3]``: level, v = ω = 0.

        With motor lag the rotor state starts at hover: ``m̂ g / 4`` per rotor, or the wrench
        ``(m̂ g, 0, 0, 0)`` without rotor limits.
        """
        shape = position.shape[:-1]
        kw = {"device": position.device, "dtype": position.dtype}
        zeros = soa_zeros(shape, 3, **kw)
        rotor = None
        if self.motor_lag:
            m_hat = params.mass if self.true_controller else self.nominal["mass"]
            hover = torch.zeros(shape, **kw) + m_hat * GRAVITY
            if self.rotor_limits:
                quarter = hover * 0.25
                rotor = stack_last((quarter, quarter, quarter, quarter))
            else:
                zero = torch.zeros(shape, **kw)
                rotor = stack_last((hover, zero, zero, zero))
        return QuadrotorState(
            position=stack_last(position.detach().unbind(-1)),  # component-major copy
            quat=identity_quat(shape, position),
            velocity=zeros,
            body_rate=zeros,
            vel_ema=zeros,
            acc_total=zeros,
            rotor_state=rotor,
        )

    def integrate(
        self, state: QuadrotorState, action: Tensor, params: QuadrotorParams
    ) -> tuple[Tensor, ...]:
        """Integrate over the sub-steps: returns ``(p, q, v, ω)`` (+ rotor state), ``[N, A, k]``.

        No quaternion renormalization and no gradient decay (those belong to :meth:`step`);
        this is the pure function that ``torch.autograd.gradcheck`` checks.
        """
        blocks, _ = self._integrate(state, action, params)
        return tuple(b.movedim(0, -1) for b in blocks)

    def step(
        self,
        state: QuadrotorState,
        action: Tensor,
        params: QuadrotorParams,
        heading: Tensor | None = None,
    ) -> QuadrotorState:
        """Advance one control period with the physical action ``[N, A, 4]`` held constant.

        ``heading`` is unused (point masses only).
        """
        (P, Q, V, W, *F), rhs = self._integrate(state, action, params)
        qw, qx, qy, qz = Q.unbind(0)
        with torch.no_grad():  # q <- q / sg(‖q‖)
            inv_norm = torch.rsqrt(torch.addcmul(torch.addcmul(qw * qw, qx, qx), qy, qy) + qz * qz)
        Q = Q * inv_norm
        p, v = self.decay(P.movedim(0, -1)), self.decay(V.movedim(0, -1))
        q, w = self.decay(Q.movedim(0, -1)), self.decay(W.movedim(0, -1))
        rotor = self.decay(F[0].movedim(0, -1)) if self.motor_lag else None
        vel_ema = torch.add(state.vel_ema, v - state.vel_ema, alpha=F_EMA)
        acc_total = rhs.accel(q, v, w, rotor)
        return QuadrotorState(p, q, v, w, vel_ema, acc_total, rotor)

    def _integrate(
        self, state: QuadrotorState, action: Tensor, params: QuadrotorParams
    ) -> tuple[tuple[Tensor, ...], _RigidBodyRHS]:
        """Integrate the component-major blocks ``(P, Q, V, W[, F])``, each ``[k, N, A]``.

        One tensor per field rather than one packed ``[13, N, A]`` buffer: packing saves
        integrator ops but costs copies in ``f`` that outweigh them, and the packed
        buffer would cross the size at which the CPU splits single element-wise ops across
        threads.
        """
        fields = [state.position, state.quat, state.velocity, state.body_rate]
        if self.motor_lag:
            if state.rotor_state is None:
                raise ValueError("motor lag is on, so the state needs a rotor_state [N, A, 4]")
            fields.append(state.rotor_state)
        x = tuple(f.movedim(-1, 0).contiguous() for f in fields)
        rhs = _RigidBodyRHS(self, action, params)
        for _ in range(self.n_substeps):
            x = self.integrate_fn(rhs, x, self.h)
        return x, rhs

    def scalars(self, like: Tensor) -> dict[str, Tensor]:
        """Constants as tensors on ``like``'s device and dtype, cached per device and dtype.

        Ops with a 0-dim tensor operand are cheaper than with a Python float (which is wrapped
        into a new tensor on every call). Nominal controller values are included.
        """
        key = (like.device, like.dtype)
        cached = self._scalar_cache.get(key)
        if cached is None:
            nom = self.nominal
            jxy, jz = nom["inertia_xy"], nom["inertia_z"]
            kx, ky, kz = self.rate_gain
            values = {
                "zero": 0.0,
                "one": 1.0,
                "two": 2.0,
                "neg_half": -0.5,
                "mass": nom["mass"],
                "inertia_xy": jxy,
                "inertia_z": jz,
                "arm": nom["arm_length"] / math.sqrt(2.0),
                "yaw_torque_coef": nom["yaw_torque_coef"],
                "dj": jz - jxy,
                "cap2": (jz - jxy) ** 2 * 1e-4,
            }
            kw = {"device": like.device, "dtype": like.dtype}
            cached = {k: torch.tensor(v, **kw) for k, v in values.items()}
            cached["gravity"] = torch.tensor([0.0, 0.0, -GRAVITY], **kw).view(3, 1, 1)
            cached["rate_gain"] = torch.tensor(self.rate_gain, **kw).view(3, 1, 1)
            cached["kj"] = torch.tensor([jxy * kx, jxy * ky, jz * kz], **kw).view(3, 1, 1)
            self._scalar_cache[key] = cached
        return cached


class _RigidBodyRHS:
    """Right-hand side ``f(x)`` of one control step of :class:`Quadrotor`.

    The constructor computes everything that is constant over the step (the held action, the
    parameters, controller gains); :meth:`__call__` does the per-stage work on the blocks
    ``x = (P, Q, V, W[, F])``, each ``[k, N, A]`` (F: rotor thrusts, or the lagged wrench
    without rotor limits).
    """

    def __init__(self, model: Quadrotor, action: Tensor, params: QuadrotorParams) -> None:
        acts = action.movedim(-1, 0).contiguous()  # [4, N, A]
        c, w_des = acts[0], acts[1:4]
        k = model.scalars(c)
        self.zero, self.one, self.two = k["zero"], k["one"], k["two"]
        self.neg_half, self.gravity = k["neg_half"], k["gravity"]
        self.limits, self.lag = model.rotor_limits, model.motor_lag
        m, jxy, jz = params.mass, params.inertia_xy, params.inertia_z
        if model.true_controller:
            m_hat, dj_hat = m, jz - jxy
            kj = torch.stack((jxy, jxy, jz)) * k["rate_gain"]
            arm_hat, ctau_hat = params.arm_length * (1.0 / math.sqrt(2.0)), params.yaw_torque_coef
            self.cap2 = dj_hat * dj_hat * 1e-4
        else:
            m_hat, dj_hat, kj = k["mass"], k["dj"], k["kj"]
            arm_hat, ctau_hat = k["arm"], k["yaw_torque_coef"]
            self.cap2 = k["cap2"]
        self.dj_hat = dj_hat  # Ĵ_z − Ĵ_xy: ω × Ĵω = dj_hat (ω_y ω_z, −ω_x ω_z, 0)
        self.dj = jz - jxy
        self.inv_m = m.reciprocal()
        self.inv_jxy, self.inv_jz = jxy.reciprocal(), jz.reciprocal()
        # Drag R D Rᵀ v / m = (D_xy v + (D_z − D_xy)(z_B·v) z_B) / m.
        self.ndrag = torch.addcmul(self.zero, params.drag_xy, self.inv_m, value=-1.0)
        self.ndrag_dz = (params.drag_xy - params.drag_z) * self.inv_m
        self.thrust_cmd = c * (m_hat * GRAVITY)  # T = c g m̂ [N]
        if not (self.limits or self.lag):
            # Closed loop: ω̇ = (Ĵ K / J)(ω_des − ω) + gyroscopic remainder.
            gain = kj * torch.stack((self.inv_jxy, self.inv_jxy, self.inv_jz))
            self.lin0, self.nlin = gain * w_des, gain.neg()
            self.gyro_hat = dj_hat * self.inv_jxy
            self.ngyro = torch.addcmul(self.zero, self.dj, self.inv_jxy, value=-1.0)
            self.thrust_acc = self.thrust_cmd * self.inv_m
            return
        self.tau0, self.nkj = kj * w_des, kj.neg()  # Ĵ K (ω_des − ω) = tau0 + nkj ω
        if self.lag:
            self.inv_tau = 1.0 / model.motor_tau
        if self.limits:
            # f_i = ¼ (T + τ_x b_i/ℓ̂ − τ_y a_i/ℓ̂ + τ_z s_i/ĉ_τ), with the ¼ folded in. Written
            # per component rather than as a 4x4 matmul: same speed here, and a matmul would
            # silently drop to TF32 on GPUs where users enable it for their networks.
            self.inv4l, self.inv4c = 0.25 / arm_hat, 0.25 / ctau_hat
            self.thrust4 = self.thrust_cmd * 0.25
            self.arm = params.arm_length * (1.0 / math.sqrt(2.0))
            self.ctau = params.yaw_torque_coef
            self.t_max = model.rotor_max_thrust

    def __call__(self, x: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        """``f(x)``: the time derivative of every block."""
        _, Q, V, W, *F = x
        q, w = Q.unbind(0), W.unbind(0)
        thrust_acc, wdot, fdot = self.actuation(W, w, F)
        qdot = torch.stack(self.kinematics(q, W))
        return (V, qdot, self.lin_acc(q, V, thrust_acc), torch.stack(wdot), *fdot)

    def accel(self, q: Tensor, v: Tensor, w: Tensor, rotor: Tensor | None) -> Tensor:
        """``v̇`` ``[N, A, 3]`` at a (post-step) state with the step's held action."""
        if not (self.limits or self.lag):
            thrust_acc = self.thrust_acc
        elif self.lag:
            F = rotor.movedim(-1, 0)
            thrust_acc = (F.sum(0) if self.limits else F[0]) * self.inv_m
        else:
            thrust_acc = self.rotor_cmd(w.movedim(-1, 0), w.unbind(-1)).sum(0) * self.inv_m
        return self.lin_acc(q.unbind(-1), v.movedim(-1, 0), thrust_acc).movedim(0, -1)

    def lin_acc(self, q: tuple[Tensor, ...], V: Tensor, thrust_acc: Tensor) -> Tensor:
        """``v̇ = (T/m) z_B + g_vec − (1/m) R D Rᵀ v`` (``[3, N, A]``), ``z_B = R(q/‖q‖) e3``."""
        qw, qx, qy, qz = q
        vx, vy, vz = V.unbind(0)
        xx_yy = torch.addcmul(qx * qx, qy, qy)
        s2 = torch.div(self.two, torch.addcmul(torch.addcmul(xx_yy, qw, qw), qz, qz))  # 2/‖q‖²
        zx = torch.addcmul(qx * qz, qw, qy) * s2
        zy = torch.addcmul(qy * qz, qw, qx, value=-1.0) * s2
        zz = torch.addcmul(self.one, xx_yy, s2, value=-1.0)
        zv = torch.addcmul(torch.addcmul(zx * vx, zy, vy), zz, vz)
        a = torch.addcmul(thrust_acc, self.ndrag_dz, zv)  # (T − (D_z − D_xy) z_B·v) / m
        acc = torch.addcmul(self.gravity, a, torch.stack((zx, zy, zz)))
        return torch.addcmul(acc, self.ndrag, V)

    def kinematics(self, q: tuple[Tensor, ...], W: Tensor) -> tuple[Tensor, ...]:
        """``q̇ = ½ q ⊗ (0, ω)`` per component (written with n = −ω/2)."""
        qw, qx, qy, qz = q
        nx, ny, nz = (W * self.neg_half).unbind(0)
        dw = torch.addcmul(torch.addcmul(qx * nx, qy, ny), qz, nz)
        dx = torch.addcmul(torch.addcmul(qz * ny, qw, nx, value=-1.0), qy, nz, value=-1.0)
        dy = torch.addcmul(torch.addcmul(qx * nz, qw, ny, value=-1.0), qz, nx, value=-1.0)
        dz = torch.addcmul(torch.addcmul(qy * nx, qw, nz, value=-1.0), qx, ny, value=-1.0)
        return dw, dx, dy, dz

    def gyro_scale(self, w: tuple[Tensor, ...]) -> Tensor:
        """``s_x = 1 / max(sg(‖ω × Ĵω‖)/100, 1)`` with ``‖ω × Ĵω‖ = |ΔĴ| |ω_z| ‖ω_xy‖``."""
        wx, wy, wz = w
        with torch.no_grad():
            n2 = torch.addcmul(wx * wx, wy, wy) * (wz * wz)
            return torch.rsqrt(n2 * self.cap2).clamp_max(1.0)  # rsqrt(0) = inf -> 1

    def actuation(
        self, W: Tensor, w: tuple[Tensor, ...], F: list[Tensor]
    ) -> tuple[Tensor, tuple[Tensor, ...], tuple[Tensor, ...]]:
        """Thrust acceleration T/m, the ``ω̇`` components and the lag-state derivative."""
        wx, wy, wz = w
        if not (self.limits or self.lag):
            cwz = torch.addcmul(self.ngyro, self.gyro_scale(w), self.gyro_hat) * wz
            lx, ly, lz = torch.addcmul(self.lin0, self.nlin, W).unbind(0)
            wdot = (torch.addcmul(lx, cwz, wy), torch.addcmul(ly, cwz, wx, value=-1.0), lz)
            return self.thrust_acc, wdot, ()
        if self.limits:
            f_cmd = self.rotor_cmd(W, w)
            if not self.lag:
                thrust_acc, wdot = self.body_accel(self.rotor_wrench(f_cmd), w)
                return thrust_acc, wdot, ()
            thrust_acc, wdot = self.body_accel(self.rotor_wrench(F[0]), w)
            cmd = f_cmd
        else:
            thrust_acc, wdot = self.body_accel(F[0].unbind(0), w)
            cmd = torch.stack((self.thrust_cmd, *self.torque_cmd(W, w)))
        return thrust_acc, wdot, ((cmd - F[0]) * self.inv_tau,)

    def torque_cmd(self, W: Tensor, w: tuple[Tensor, ...]) -> tuple[Tensor, Tensor, Tensor]:
        """Controller torque ``τ = Ĵ K ⊙ (ω_des − ω) + s_x (ω × Ĵω)`` per component."""
        wx, wy, wz = w
        sw = self.gyro_scale(w) * self.dj_hat * wz
        lx, ly, lz = torch.addcmul(self.tau0, self.nkj, W).unbind(0)
        return torch.addcmul(lx, sw, wy), torch.addcmul(ly, sw, wx, value=-1.0), lz

    def rotor_cmd(self, W: Tensor, w: tuple[Tensor, ...]) -> Tensor:
        """Mixed, clamped rotor thrusts ``[4, N, A]`` (nominal ℓ̂, ĉ_τ; zero grad if clamped).

        X configuration (SPEC.md 3.5): rotors FL, BL, BR, FR at ``(ℓ a_i, ℓ b_i, 0)``,
        ``ℓ = L_arm/√2``, ``a = (1, −1, −1, 1)``, ``b = (1, 1, −1, −1)``, spin signs
        ``s = (−1, +1, −1, +1)``.
        """
        tx, ty, tz = self.torque_cmd(W, w)
        x4, y4, z4 = tx * self.inv4l, ty * self.inv4l, tz * self.inv4c
        plus, minus = self.thrust4 + x4, self.thrust4 - x4
        yz_p, yz_m = y4 + z4, y4 - z4
        f = torch.stack((plus - yz_p, plus + yz_p, minus + yz_m, minus - yz_m))
        return f.clamp(0.0, self.t_max)

    def rotor_wrench(self, F: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Plant wrench ``(T, τ_x, τ_y, τ_z)`` of rotor thrusts ``[4, N, A]`` (true ℓ, c_τ)."""
        f0, f1, f2, f3 = F.unbind(0)
        s01, s23, s12, s03, s13, s02 = f0 + f1, f2 + f3, f1 + f2, f0 + f3, f1 + f3, f0 + f2
        return s01 + s23, (s01 - s23) * self.arm, (s12 - s03) * self.arm, (s13 - s02) * self.ctau

    def body_accel(
        self, wrench: tuple[Tensor, ...], w: tuple[Tensor, ...]
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        """``T/m`` and ``ω̇ = J⁻¹ (τ − ω × Jω)`` (components) of a plant wrench."""
        thrust, tx, ty, tz = wrench
        wx, wy, wz = w
        djz = self.dj * wz
        wdot_x = torch.addcmul(tx, djz, wy, value=-1.0) * self.inv_jxy
        wdot_y = torch.addcmul(ty, djz, wx) * self.inv_jxy
        return thrust * self.inv_m, (wdot_x, wdot_y, tz * self.inv_jz)
