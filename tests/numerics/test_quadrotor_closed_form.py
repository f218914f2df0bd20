"""Closed-form oracles of SPEC.md section 12 for ``quad`` and ``simple_quad``.

Randomization off, float64, dt = 1/30, tolerance 1e-9 unless stated.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from diffaero_envs.dynamics import DynamicsConfig, get_preset, make_dynamics
from diffaero_envs.dynamics import presets as P
from diffaero_envs.dynamics.base import GRAVITY
from diffaero_envs.math.rotations import quat_exp, quat_from_euler_zyx, quat_yaw

DT = 1.0 / 30.0
TOL = 1e-9
F64 = torch.float64
NO_DRAG = {"drag_xy": 0.0, "drag_z": 0.0}


def build(name: str = "quad", n: int = 2, a: int = 1, **kw):
    kw.setdefault("randomize", False)
    model = make_dynamics(name, DynamicsConfig(**kw))
    params = model.sample_params(torch.Generator().manual_seed(0), n, a, torch.device("cpu"), F64)
    return model, params


def shape_of(params) -> tuple[int, ...]:
    return tuple(getattr(params, next(iter(params.__dataclass_fields__))).shape)


def start(model, params, z0: float = 0.0, **fields):
    pos = torch.zeros(*shape_of(params), 3, dtype=F64)
    pos[..., 2] = z0
    return dataclasses.replace(model.initial_state(pos, params), **fields)


def action(params, c: float, rate=(0.0, 0.0, 0.0)) -> torch.Tensor:
    return torch.tensor([c, *rate], dtype=F64).expand(*shape_of(params), 4).clone()


def run(model, state, act, params, steps: int):
    for _ in range(steps):
        state = model.step(state, act, params)
    return state


def rk4_factor(x: float) -> float:
    return 1 - x + x**2 / 2 - x**3 / 6 + x**4 / 24


def full(params, value: float) -> torch.Tensor:
    return torch.full(shape_of(params), value, dtype=F64)


QUAD_VARIANTS = [
    {},
    {"dynamics_preset": "crazyflie2"},
    {"quad": {"motor_tau": 0.05}},
    {"dynamics_preset": "crazyflie2", "quad": {"motor_tau": 0.072}},
    {"quad": {"rotor_limits": True}},
    {"quad": {"controller_params": "true"}},
]


# ---------------------------------------------------------------------------------------------
# 1. Free fall
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kw", QUAD_VARIANTS)
@pytest.mark.parametrize("steps", [1, 30])
def test_quad_free_fall_rk4_exact(kw, steps):
    """c = 0, ω = 0, D = 0: RK4 is exact, z = z0 − ½ g t², v_z = −g t."""
    model, params = build(dynamics_params=NO_DRAG, **kw)
    state = start(model, params, z0=10.0)
    if state.rotor_state is not None:  # start the lag states at the (zero) command
        state = dataclasses.replace(state, rotor_state=torch.zeros_like(state.rotor_state))
    state = run(model, state, action(params, 0.0), params, steps)
    t = steps * DT
    assert torch.allclose(
        state.position[..., 2], full(params, 10.0 - 0.5 * GRAVITY * t**2), atol=TOL, rtol=0
    )
    assert torch.allclose(state.velocity[..., 2], full(params, -GRAVITY * t), atol=TOL, rtol=0)
    assert state.position[..., :2].abs().max() == 0
    expected_30 = (-4.905, -9.81)
    if steps == 30:
        assert abs(state.position[0, 0, 2].item() - 10.0 - expected_30[0]) < TOL
        assert abs(state.velocity[0, 0, 2].item() - expected_30[1]) < TOL
    else:
        assert abs(state.position[0, 0, 2].item() - 10.0 + 0.0054500) < TOL


@pytest.mark.parametrize("name", ["quad", "simple_quad"])
def test_free_fall_euler(name):
    """Euler: z = z0 − g dt² N(N−1)/2 (N = 30: −4.7415 m)."""
    kw = {"dynamics_params": NO_DRAG} if name == "quad" else {}
    model, params = build(name, integrator="euler", **kw)
    state = run(model, start(model, params), action(params, 0.0), params, 30)
    expected = -GRAVITY * DT**2 * 30 * 29 / 2
    assert abs(expected + 4.7415) < 1e-9
    assert torch.allclose(state.position[..., 2], full(params, expected), atol=TOL, rtol=0)


@pytest.mark.parametrize("kw", [{}, {"simple_quad": {"rate_tau": 0.05}}, {"n_substeps": 3}])
def test_simple_quad_free_fall_rk4_exact(kw):
    model, params = build("simple_quad", **kw)
    state = run(model, start(model, params, z0=2.0), action(params, 0.0), params, 30)
    assert torch.allclose(state.position[..., 2], full(params, 2.0 - 4.905), atol=TOL, rtol=0)
    assert torch.allclose(state.velocity[..., 2], full(params, -9.81), atol=TOL, rtol=0)


# ---------------------------------------------------------------------------------------------
# 2. Hover equilibrium
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kw", QUAD_VARIANTS + [{"integrator": "euler"}, {"n_substeps": 2}])
def test_quad_hover_equilibrium(kw):
    """c = 1, ω_des = 0 holds the state for 300 steps (|Δ| <= 1e-9)."""
    model, params = build(n=2, a=3, **kw)
    s0 = start(model, params, z0=1.0)
    hover = model.hover_action(params)
    assert torch.equal(hover, action(params, 1.0))
    state = run(model, s0, hover, params, 300)
    for field in ("position", "quat", "velocity", "body_rate", "rotor_state"):
        if getattr(s0, field) is not None:
            assert (getattr(state, field) - getattr(s0, field)).abs().max() <= TOL, field
    assert state.acc_total.abs().max() <= TOL
    assert state.vel_ema.abs().max() <= TOL


@pytest.mark.parametrize(("preset", "normalized"), [("default", -0.6), ("crazyflie2", -0.111111)])
def test_quad_normalized_hover_action(preset, normalized):
    model, params = build(dynamics_preset=preset)
    lo, hi = model.action_bounds(params)
    hover = model.hover_action(params)
    norm = 2 * (hover - lo) / (hi - lo) - 1
    assert torch.allclose(norm[..., 0], full(params, normalized), atol=1e-6)
    assert torch.allclose(norm[..., 1:], torch.zeros_like(norm[..., 1:]), atol=1e-12)
    assert model.rotor_limits == (preset == "crazyflie2")


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"simple_quad": {"drag": True}},
        {"simple_quad": {"rate_tau": 0.05}},
        {"dynamics_params": {"thrust_gain": 0.8}},
    ],
)
def test_simple_quad_hover_equilibrium(kw):
    """c = 1/κ_T holds the state for 300 steps."""
    model, params = build("simple_quad", n=2, a=2, **kw)
    hover = model.hover_action(params)
    kappa = kw.get("dynamics_params", {}).get("thrust_gain", 1.0)
    assert torch.allclose(hover, action(params, 1.0 / kappa), atol=1e-15)
    s0 = start(model, params, z0=1.0)
    state = run(model, s0, hover, params, 300)
    for field in ("position", "quat", "velocity", "body_rate"):
        assert (getattr(state, field) - getattr(s0, field)).abs().max() <= TOL, field
    assert state.rotor_state is None


# ---------------------------------------------------------------------------------------------
# 3. Terminal velocity
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("c", "v_inf"), [(0.0, -16.35), (1.5, 8.175)])
def test_quad_terminal_velocity(c, v_inf):
    """Level, default preset: v_z -> (c − 1) m g / D_z (−16.35 m/s at c = 0, 8.175 at 1.5)."""
    model, params = build()
    assert abs((c - 1) * 1.0 * GRAVITY / 0.6 - v_inf) < 1e-12
    state = run(model, start(model, params), action(params, c), params, 1800)
    assert torch.allclose(state.velocity[..., 2], full(params, v_inf), atol=1e-9, rtol=0)
    assert state.velocity[..., :2].abs().max() == 0
    assert state.acc_total.abs().max() < 1e-9


def test_simple_quad_terminal_velocity():
    model, params = build("simple_quad", simple_quad={"drag": True})
    state = run(model, start(model, params), action(params, 0.0), params, 1800)
    assert torch.allclose(state.velocity[..., 2], full(params, -16.35), atol=1e-9, rtol=0)


# ---------------------------------------------------------------------------------------------
# 4. First-order lags
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_substeps", [1, 2])
def test_quad_motor_lag_wrench(n_substeps):
    """Without rotor limits the wrench lags: T_k = T_c + (T_0 − T_c) φ^k, φ = RK4 poly(h/τ)."""
    tau = 0.05
    model, params = build(quad={"motor_tau": tau}, n_substeps=n_substeps)
    phi = rk4_factor(DT / n_substeps / tau) ** n_substeps
    state = start(model, params)
    assert torch.allclose(
        state.rotor_state, action(params, GRAVITY) * torch.tensor([1.0, 0, 0, 0], dtype=F64)
    )
    t0, tc = GRAVITY, 2.0 * GRAVITY
    for k in range(1, 11):
        state = model.step(state, action(params, 2.0), params)
        assert torch.allclose(
            state.rotor_state[..., 0], full(params, tc + (t0 - tc) * phi**k), atol=TOL, rtol=0
        )
        assert state.rotor_state[..., 1:].abs().max() == 0


def test_quad_motor_lag_rotors():
    """With rotor limits (crazyflie2) each rotor thrust lags with the RK4 factor of h/τ_m."""
    tau = 0.072
    model, params = build(dynamics_preset="crazyflie2", quad={"motor_tau": tau})
    phi = rk4_factor(DT / tau)
    m = get_preset("crazyflie2").default("mass")
    f0, fc = m * GRAVITY / 4, 2.0 * m * GRAVITY / 4
    assert fc < model.rotor_max_thrust
    state = start(model, params)
    assert torch.allclose(state.rotor_state, torch.full_like(state.rotor_state, f0), atol=1e-15)
    for k in range(1, 11):
        state = model.step(state, action(params, 2.0), params)
        expected = torch.full_like(state.rotor_state, fc + (f0 - fc) * phi**k)
        assert torch.allclose(state.rotor_state, expected, atol=1e-12, rtol=0)


@pytest.mark.parametrize("n_substeps", [1, 3])
def test_simple_quad_rate_lag_factor(n_substeps):
    """Closed-form rate lag: ω − ω_des shrinks by exactly e^{−h/τ} per sub-step."""
    tau = 0.05
    model, params = build("simple_quad", simple_quad={"rate_tau": tau}, n_substeps=n_substeps)
    rate = (0.5, -1.0, 2.0)
    w_des = torch.tensor(rate, dtype=F64)
    state = start(model, params)
    for k in range(1, 6):
        state = model.step(state, action(params, 1.0, rate), params)
        expected = w_des * (1 - math.exp(-DT / tau) ** k)
        assert torch.allclose(
            state.body_rate, expected.expand_as(state.body_rate), atol=TOL, rtol=0
        )


# ---------------------------------------------------------------------------------------------
# 5. Rate-controller step
# ---------------------------------------------------------------------------------------------

LEVEL = (0.0, 0.0, 0.0)
TILTED = (0.0, math.radians(30.0), math.radians(90.0))  # roll, pitch 30°, yaw 90°


@pytest.mark.parametrize("rpy", [LEVEL, TILTED])
@pytest.mark.parametrize("randomize", [False, True])
def test_quad_rate_step_default(rpy, randomize):
    """controller_params="true": ω_x = 1 − φ^k, φ = 0.9672161 (K = 1), at any attitude and
    for any randomized vehicle; after 30 steps ω_x = 0.63212055."""
    model, params = build(n=4, quad={"controller_params": "true"}, randomize=randomize)
    q0 = quat_from_euler_zyx(torch.tensor(rpy, dtype=F64)).expand(4, 1, 4).clone()
    state = start(model, params, quat=q0)
    phi = rk4_factor(DT)
    assert abs(phi - 0.9672161) < 1e-7
    act = action(params, 1.0, (1.0, 0.0, 0.0))
    for k in range(1, 31):
        state = model.step(state, act, params)
        assert torch.allclose(state.body_rate[..., 0], full(params, 1 - phi**k), atol=TOL, rtol=0)
    assert state.body_rate[..., 1:].abs().max() <= TOL
    assert abs(state.body_rate[0, 0, 0].item() - 0.63212055) < 1e-8
    assert abs(state.body_rate[0, 0, 0].item() - (1 - math.exp(-1))) < 2e-8


def test_quad_nominal_controller_randomizes_rate_loop():
    """With "nominal" and randomized inertia the closed-loop rate gain is Ĵ K / J, not K."""
    model, params = build(n=64, randomize=True)
    state = model.step(start(model, params), action(params, 1.0, (1.0, 0.0, 0.0)), params)
    gain = get_preset("default").default("inertia_xy") / params.inertia_xy
    assert torch.allclose(state.body_rate[..., 0], 1 - rk4_factor(gain * DT), atol=TOL, rtol=0)
    assert state.body_rate[..., 0].std() > 1e-3


@pytest.mark.parametrize(("axis", "gain"), [(0, 20.0), (1, 20.0), (2, 10.0)])
@pytest.mark.parametrize("rpy", [LEVEL, TILTED])
def test_quad_rate_step_crazyflie(axis, gain, rpy):
    """crazyflie2 (rotor limits on, c = 1): per-step factor poly(K dt), 0.5144033 for K = 20."""
    model, params = build(dynamics_preset="crazyflie2")
    q0 = quat_from_euler_zyx(torch.tensor(rpy, dtype=F64)).expand(2, 1, 4).clone()
    state = start(model, params, quat=q0)
    phi = rk4_factor(gain * DT)
    if gain == 20.0:
        assert abs(phi - 0.5144033) < 1e-7
    rate = [0.0, 0.0, 0.0]
    rate[axis] = 1.0
    for k in range(1, 11):
        state = model.step(state, action(params, 1.0, rate), params)
        assert torch.allclose(
            state.body_rate[..., axis], full(params, 1 - phi**k), atol=1e-9, rtol=0
        )
    others = [i for i in range(3) if i != axis]
    assert state.body_rate[..., others].abs().max() <= 1e-12


def test_rotor_limits_match_unlimited_when_unsaturated():
    """The mixer round trip is exact: unsaturated rotor limits reproduce the plain wrench."""
    kw = {"randomize": True, "n": 8, "a": 2}
    free, params = build(quad={"controller_params": "true"}, **kw)
    limited, _ = build(quad={"rotor_limits": True, "controller_params": "true"}, **kw)
    gen = torch.Generator().manual_seed(1)
    s_free = s_lim = start(free, params)
    for _ in range(20):
        # c in about [0.55, 1.45]: every rotor stays inside [0, T_max = 4.179 N]
        scale = torch.tensor([0.15, 0.5, 0.5, 0.5], dtype=F64)
        act = action(params, 1.0) + scale * torch.randn(8, 2, 4, generator=gen, dtype=F64)
        s_free, s_lim = free.step(s_free, act, params), limited.step(s_lim, act, params)
    for field in ("position", "quat", "velocity", "body_rate", "acc_total"):
        assert torch.allclose(getattr(s_free, field), getattr(s_lim, field), atol=1e-10), field


def test_rotor_thrust_clamp():
    """crazyflie2 at c = 2.25: the command exceeds 4 T_max, so T = 4 T_max (T/W 2.2477)."""
    model, params = build(dynamics_preset="crazyflie2", dynamics_params=NO_DRAG)
    state = model.step(start(model, params), action(params, 2.25), params)
    preset = get_preset("crazyflie2")
    acc = preset.max_total_thrust / preset.default("mass") - GRAVITY
    assert torch.allclose(state.velocity[..., 2], full(params, acc * DT), atol=TOL, rtol=0)
    assert torch.allclose(state.acc_total[..., 2], full(params, acc), atol=TOL, rtol=0)


@pytest.mark.parametrize(
    ("axis", "torque_attr", "inertia"),
    [(0, "max_roll_torque", "inertia_xy"), (2, "max_yaw_torque", "inertia_z")],
)
def test_rotor_limited_max_torque(axis, torque_attr, inertia):
    """A saturated rate command at half thrust yields exactly the preset's max torque."""
    preset = get_preset("crazyflie2")
    model, params = build(dynamics_preset="crazyflie2")
    c = 2 * preset.rotor_max_thrust / (preset.default("mass") * GRAVITY)  # T = 2 T_max
    rate = [0.0, 0.0, 0.0]
    rate[axis] = 1000.0  # far beyond the action bounds, so two rotors saturate for the whole step
    state = model.step(start(model, params), action(params, c, rate), params)
    expected = getattr(preset, torque_attr) * DT / preset.default(inertia)
    assert torch.allclose(state.body_rate[..., axis], full(params, expected), atol=1e-12, rtol=0)


# ---------------------------------------------------------------------------------------------
# 6. simple_quad rotation
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
@pytest.mark.parametrize("n_substeps", [1, 2])
def test_simple_quad_yaw_rate(integrator, n_substeps):
    """r = 1 rad/s for 30 steps: yaw = 1.000000 rad (the exponential map is exact)."""
    model, params = build("simple_quad", integrator=integrator, n_substeps=n_substeps)
    state = run(model, start(model, params), action(params, 1.0, (0.0, 0.0, 1.0)), params, 30)
    assert torch.allclose(quat_yaw(state.quat), full(params, 1.0), atol=TOL, rtol=0)
    assert torch.allclose(state.quat.norm(dim=-1), full(params, 1.0), atol=1e-14)


@pytest.mark.parametrize("n_substeps", [1, 3])
def test_simple_quad_constant_rate_is_exponential(n_substeps):
    """A constant body rate from identity gives q(t) = Exp(ω t) about any axis."""
    rate = (0.3, -0.2, 0.5)
    model, params = build("simple_quad", n_substeps=n_substeps)
    state = start(model, params)
    for k in range(1, 11):
        state = model.step(state, action(params, 1.0, rate), params)
        expected = quat_exp(torch.tensor(rate, dtype=F64) * (k * DT)).expand_as(state.quat)
        assert torch.allclose(state.quat, expected, atol=1e-12, rtol=0)


@pytest.mark.parametrize("n_substeps", [1, 2])
def test_simple_quad_yaw_rate_lag(n_substeps):
    """With rate lag τ: yaw(t) = r (t − τ (1 − e^{−t/τ})) exactly."""
    tau, r = 0.05, 1.0
    model, params = build("simple_quad", simple_quad={"rate_tau": tau}, n_substeps=n_substeps)
    state = start(model, params)
    for k in range(1, 31):
        state = model.step(state, action(params, 1.0, (0.0, 0.0, r)), params)
        t = k * DT
        expected = r * (t - tau * (1 - math.exp(-t / tau)))
        assert torch.allclose(quat_yaw(state.quat), full(params, expected), atol=TOL, rtol=0)


# ---------------------------------------------------------------------------------------------
# 10. Crazyflie derived numbers
# ---------------------------------------------------------------------------------------------


def close(value: float, expected: float, digits: int = 6) -> bool:
    """``value`` equals ``expected`` to the number of significant digits printed in SPEC.md."""
    return abs(value - expected) <= 0.5 * 10 ** (math.floor(math.log10(abs(expected))) - digits + 1)


def test_crazyflie_derived_numbers():
    cf = get_preset("crazyflie2")
    m, rpm = cf.default("mass"), 60.0 / (2.0 * math.pi)
    hover_98 = m * P.PYBULLET_GRAVITY / 4
    assert close(hover_98, 0.066150, 5)
    assert close(cf.hover_rotor_thrust, 0.0662175, 6)
    assert close(P.rotor_speed(hover_98, P.CF2X_KF_RPM), 14468.429, 8)
    assert close(P.rotor_speed(hover_98), 1515.130, 7)
    assert close(P.rotor_speed(cf.hover_rotor_thrust, P.CF2X_KF_RPM), 14475.809, 8)
    assert close(P.rotor_speed(cf.hover_rotor_thrust), 1515.903, 7)
    assert close(P.rotor_speed(cf.rotor_max_thrust, P.CF2X_KF_RPM), 21702.644, 8)
    assert close(P.rotor_speed(cf.rotor_max_thrust), 2272.696, 7)
    assert close(P.rotor_speed(cf.rotor_max_thrust) * rpm, 21702.644, 8)
    assert close(P.CF2X_KF, 2.8816e-8, 5)
    assert close(cf.rotor_max_thrust, 0.1488375, 7)
    assert close(cf.max_total_thrust, 0.59535, 5)
    assert close(cf.max_total_thrust / (m * P.PYBULLET_GRAVITY), 2.25, 6)
    assert close(cf.thrust_to_weight, 2.24771, 6)
    assert close(cf.max_roll_torque, 8.35637e-3, 6)
    assert close(cf.max_yaw_torque, 7.47956e-3, 6)
    assert close(cf.default("drag_xy"), 5.5626e-3, 5)
    assert close(cf.default("drag_z"), 6.2490e-3, 5)
    assert close(cf.default("drag_xy") / m, 0.20602, 5)
    assert close(cf.default("drag_z") / m, 0.23144, 5)
    assert close(cf.default("yaw_torque_coef"), 0.0251266, 6)
    assert close(P.CF2X_HOVER_ROTOR_SPEED_SUM, 6060.5, 5)
    assert close(get_preset("default").thrust_to_weight, 1.70398, 6)
    assert cf.rate_gain == (20.0, 20.0, 10.0)
    assert (cf.max_collective, cf.max_body_rate, cf.motor_tau) == (2.25, 3.14, 0.072)


def test_preset_tables():
    d, cf = get_preset("default"), get_preset("crazyflie2")
    assert (d.default("mass"), d.params["mass"].low, d.params["mass"].high) == (1.0, 0.8, 1.2)
    assert (d.max_collective, d.max_body_rate, d.rotor_max_thrust) == (5.0, 3.14, 4.179)
    assert (d.rotor_limits, d.motor_lag, d.motor_tau) == (False, False, 0.05)
    assert (cf.rotor_limits, cf.motor_lag) == (True, False)
    for preset in (d, cf):
        for name, spec in preset.params.items():
            assert spec.low <= spec.default <= spec.high, (preset.name, name)
    with pytest.raises(ValueError, match="crazyflie2"):
        get_preset("crazyflie")


# ---------------------------------------------------------------------------------------------
# Options
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "kw", "match"),
    [
        ("quad", {"quad": {"controller_params": "truth"}}, r"quad\.controller_params"),
        ("quad", {"quad": {"motor_tau": -0.1}}, r"quad\.motor_tau"),
        ("quad", {"quad": {"motor_tau": float("nan")}}, r"quad\.motor_tau"),
        ("quad", {"dynamics_preset": "cf2"}, "valid presets"),
        ("quad", {"simple_quad": {"rate_tau": 0.05}}, r"simple_quad options \{'rate_tau'"),
        ("simple_quad", {"simple_quad": {"rate_tau": -1.0}}, r"simple_quad\.rate_tau"),
        ("simple_quad", {"dynamics_params": {"drag": 0.5}}, r"simple_quad\.drag=True"),
        ("simple_quad", {"dynamics_params": {"rate_tau": 0.05}}, r"simple_quad\.rate_tau > 0"),
        ("simple_quad", {"dynamics_preset": "crazyflie2"}, "dynamics_preset"),
        ("simple_quad", {"quad": {"motor_tau": 0.05}}, "quad options .*dynamics='simple_quad'"),
        ("pmc", {"quad": {"rotor_limits": True}}, "quad options .*rotor_limits"),
        ("quad", {"point_mass": {"action_frame": "world"}}, "point_mass options"),
    ],
)
def test_invalid_options(name, kw, match):
    with pytest.raises(ValueError, match=match):
        make_dynamics(name, DynamicsConfig(**kw))


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"quad": {"rotor_limits": "yes"}}, r"^quad\.rotor_limits must be"),
        ({"simple_quad": {"drag": 1}}, r"^simple_quad\.drag must be"),
        ({"quad": {"motr_tau": 1.0}}, r"'quad\.motr_tau'.*Did you mean 'motor_tau'"),
    ],
)
def test_mistyped_options(kw, match):
    """A wrongly typed option is a TypeError naming the key (issue 23 item 6)."""
    with pytest.raises(TypeError, match=match):
        DynamicsConfig(**kw)


def test_unknown_model_name():
    with pytest.raises(ValueError, match="Did you mean 'quad'"):
        make_dynamics("quadd", DynamicsConfig())
    with pytest.raises(ValueError, match="simple_quad"):
        make_dynamics("helicopter", DynamicsConfig())


def test_state_layout_and_shapes():
    for kw in QUAD_VARIANTS:
        model, params = build(n=3, a=2, **kw)
        state = model.step(start(model, params), model.hover_action(params), params)
        assert state.position.shape == (3, 2, 3) and state.quat.shape == (3, 2, 4)
        assert (state.rotor_state is not None) == model.motor_lag
        if model.motor_lag:
            assert state.rotor_state.shape == (3, 2, 4)
        # component-major storage: each component slice is contiguous
        assert state.position[..., 0].is_contiguous() and state.quat[..., 3].is_contiguous()
        lo, hi = model.action_bounds(params)
        assert lo.shape == hi.shape == (3, 2, 4)


# ---------------------------------------------------------------------------------------------
# 3b. Drag in the body frame (R D Rᵀ) at a tilted attitude
# ---------------------------------------------------------------------------------------------


def test_quad_tilted_terminal_velocity_with_anisotropic_drag():
    """v̇ = (T/m) z_B + g_vec − (1/m) R D Rᵀ v (SPEC.md 3.5) with D_xy ≠ D_z at a fixed tilted
    attitude (ω_des = 0 holds it): a_total matches the formula at every step and v tends to
    v∞ = m R D⁻¹ Rᵀ ((T/m) z_B + g_vec)."""
    from diffaero_envs.math.rotations import quat_to_rotmat

    drag = {"drag_xy": 0.3, "drag_z": 0.9}
    model, params = build(dynamics_params=drag)
    q0 = quat_from_euler_zyx(torch.tensor([0.3, -0.4, 1.0], dtype=F64)).expand(2, 1, 4).clone()
    state = start(model, params, quat=q0)
    rot = quat_to_rotmat(q0)
    d = torch.diag(torch.tensor([0.3, 0.3, 0.9], dtype=F64))
    gravity = torch.tensor([0.0, 0.0, -GRAVITY], dtype=F64)
    thrust = 1.2 * GRAVITY * rot[..., :, 2]  # c = 1.2, m = m̂ = 1: T/m = c g
    drag_w = rot @ d @ rot.transpose(-1, -2)
    for k in range(1800):
        state = model.step(state, action(params, 1.2), params)
        if k < 5 or k % 400 == 0:
            v = state.velocity.unsqueeze(-1)
            want = thrust + gravity - (drag_w @ v).squeeze(-1)
            torch.testing.assert_close(state.acc_total, want, rtol=0, atol=1e-12)
    torch.testing.assert_close(state.quat, q0, rtol=0, atol=1e-12)  # the attitude is held
    v_inf = torch.linalg.solve(drag_w, (thrust + gravity).unsqueeze(-1)).squeeze(-1)
    assert v_inf[..., :2].norm(dim=-1).min() > 1.0  # a real horizontal drift
    torch.testing.assert_close(state.velocity, v_inf, rtol=0, atol=1e-6)


def test_quad_gyroscopic_feedback_linearisation_and_cap():
    """τ = Ĵ K (ω_des − ω) + s_x (ω × Ĵ ω), s_x = 1/max(‖ω × Ĵ ω‖/100, 1) (SPEC.md 3.5).

    From a spinning start (all three axes, so ω × J ω ≠ 0) the closed loop is exactly
    ω̇ = K (ω_des − ω): each axis relaxes with the RK4 factor. At rates where the cap is active,
    one Euler step leaves (1 − s_x) of the gyroscopic term uncompensated."""
    model, params = build(quad={"controller_params": "true"})
    w0 = torch.tensor([1.0, -2.0, 1.5], dtype=F64)
    w_des = (0.5, 1.0, -1.0)
    state = start(model, params, body_rate=w0.expand(2, 1, 3).clone())
    phi = rk4_factor(DT)  # K = 1 on every axis (default preset)
    target = torch.tensor(w_des, dtype=F64)
    for k in range(1, 11):
        state = model.step(state, action(params, 1.0, w_des), params)
        want = target + (w0 - target) * phi**k
        torch.testing.assert_close(state.body_rate, want.expand(2, 1, 3), rtol=0, atol=1e-12)
    # the cap: ω = (0, 200, 200) gives ‖ω × J ω‖ = (J_z − J_xy) · 4e4 = 400 > 100, s_x = 1/4
    model, params = build(quad={"controller_params": "true"}, integrator="euler")
    w0 = torch.tensor([0.0, 200.0, 200.0], dtype=F64)
    state = model.step(start(model, params, body_rate=w0.expand(2, 1, 3).clone()),
                       action(params, 1.0, (0.0, 200.0, 200.0)), params)  # fmt: skip
    j = torch.tensor([0.01, 0.01, 0.02], dtype=F64)
    gyro = torch.linalg.cross(w0, j * w0)  # (400, 0, 0)
    assert gyro.norm().item() == pytest.approx(400.0)
    want = w0 + DT * (0.25 - 1.0) * gyro / j  # ω_des = ω: only the uncompensated remainder
    torch.testing.assert_close(state.body_rate, want.expand(2, 1, 3), rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    ("axis", "pattern"),
    [(0, (1, 1, -1, -1)), (1, (-1, 1, 1, -1)), (2, (-1, 1, -1, 1))],
    ids=["roll", "pitch", "yaw"],
)
def test_rotor_allocation_layout(axis, pattern):
    """X layout of SPEC.md 3.5 (rotors FL, BL, BR, FR; a = (1, −1, −1, 1), b = (1, 1, −1, −1),
    spin s = (−1, 1, −1, 1)): a positive roll, pitch or yaw rate command raises the thrust of
    the rotors with b_i > 0, a_i < 0 or s_i > 0, seen in the lagged rotor thrusts."""
    model, params = build(dynamics_preset="crazyflie2", quad={"motor_tau": 0.072})
    hover = get_preset("crazyflie2").hover_rotor_thrust
    rate = [0.0, 0.0, 0.0]
    rate[axis] = 0.5
    state = model.step(start(model, params), action(params, 1.0, rate), params)
    delta = state.rotor_state - hover  # [N, 1, 4]
    assert delta.abs().min() > 1e-9
    torch.testing.assert_close(delta.sign(), torch.tensor(pattern, dtype=F64).expand_as(delta))
    # the collective is unchanged: the torque command redistributes thrust
    torch.testing.assert_close(delta.sum(-1), torch.zeros_like(delta[..., 0]), rtol=0, atol=1e-12)
