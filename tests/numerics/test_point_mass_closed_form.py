"""Closed-form oracles of SPEC.md section 12 for the point-mass models ``pmc`` and ``pmd``.

Randomization off, float64, dt = 1/30, tolerance 1e-9 unless stated.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from diffaero_envs.dynamics import DynamicsConfig, make_dynamics
from diffaero_envs.dynamics.base import GRAVITY
from diffaero_envs.dynamics.point_mass import point_mass_attitude
from diffaero_envs.math.rotations import quat_body_z

DT = 1.0 / 30.0
TOL = 1e-9
F64 = torch.float64


def build(name: str, n: int = 2, a: int = 1, **kw):
    kw.setdefault("randomize", False)
    model = make_dynamics(name, DynamicsConfig(**kw))
    params = model.sample_params(torch.Generator().manual_seed(0), n, a, torch.device("cpu"), F64)
    return model, params


def start(model, params, z0: float = 0.0, **fields):
    pos = torch.zeros(*params.drag.shape, 3, dtype=F64)
    pos[..., 2] = z0
    return dataclasses.replace(model.initial_state(pos, params), **fields)


def const(values, like: torch.Tensor) -> torch.Tensor:
    """A constant vector broadcast to the shape of ``like`` ``[N, A, k]``."""
    return torch.tensor(values, dtype=F64).expand_as(like).clone()


def run(model, state, action, params, steps: int):
    for _ in range(steps):
        state = model.step(state, action, params)
    return state


def rk4_factor(x: float) -> float:
    return 1 - x + x**2 / 2 - x**3 / 6 + x**4 / 24


# ---------------------------------------------------------------------------------------------
# 1. Free fall
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["pmc", "pmd"])
@pytest.mark.parametrize("steps", [1, 30])
def test_free_fall_exact(name, steps):
    """pmc with RK4 and pmd are exact for free fall: z = z0 − ½ g t², v_z = −g t."""
    model, params = build(name, dynamics_params={"drag": 0.0}, point_mass={"action_frame": "world"})
    zero = torch.zeros(2, 1, 3, dtype=F64)
    state = start(model, params, z0=10.0, thrust_acc=zero.clone())
    state = run(model, state, zero, params, steps)
    t = steps * DT
    assert torch.allclose(
        state.position[..., 2],
        torch.full((2, 1), 10.0 - 0.5 * GRAVITY * t**2, dtype=F64),
        atol=TOL,
        rtol=0,
    )
    assert torch.allclose(
        state.velocity[..., 2], torch.full((2, 1), -GRAVITY * t, dtype=F64), atol=TOL, rtol=0
    )
    assert torch.all(state.position[..., :2] == 0)
    if steps == 30:
        assert abs(state.position[0, 0, 2].item() - 10.0 + 4.905) < TOL
        assert abs(state.velocity[0, 0, 2].item() + 9.81) < TOL
    else:
        assert abs(state.position[0, 0, 2].item() - 10.0 + 0.0054500) < 1e-9


def test_free_fall_pmc_euler():
    """pmc Euler: z = z0 − g dt² N(N−1)/2 (N = 30: −4.7415 m)."""
    model, params = build("pmc", dynamics_params={"drag": 0.0}, integrator="euler")
    zero = torch.zeros(2, 1, 3, dtype=F64)
    state = run(model, start(model, params, thrust_acc=zero.clone()), zero, params, 30)
    expected = -GRAVITY * DT**2 * 30 * 29 / 2
    assert abs(expected + 4.7415) < 1e-9
    assert torch.allclose(
        state.position[..., 2], torch.full((2, 1), expected, dtype=F64), atol=TOL, rtol=0
    )
    assert torch.allclose(
        state.velocity[..., 2], torch.full((2, 1), -GRAVITY * 30 * DT, dtype=F64), atol=TOL, rtol=0
    )


# ---------------------------------------------------------------------------------------------
# 2. Hover equilibrium
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["pmc", "pmd"])
@pytest.mark.parametrize("frame", ["local", "world"])
@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_hover_equilibrium(name, frame, integrator):
    """v = 0, a = u_w = (0, 0, g): the state is unchanged after 300 steps."""
    model, params = build(name, n=3, a=2, point_mass={"action_frame": frame}, integrator=integrator)
    s0 = start(model, params, z0=1.5)
    hover = model.hover_action(params)
    assert torch.allclose(hover, const([0.0, 0.0, GRAVITY], hover))
    state = run(model, s0, hover, params, 300)
    for field in ("position", "velocity", "thrust_acc"):
        assert (getattr(state, field) - getattr(s0, field)).abs().max() <= TOL, field
    assert state.acc_total.abs().max() <= TOL
    # Normalized hover action with a_z = 40: (0, 0, −0.509500).
    lo, hi = model.action_bounds(params)
    normalized = 2 * (hover - lo) / (hi - lo) - 1
    assert torch.allclose(normalized, const([0.0, 0.0, -0.5095], hover), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# 3. Terminal velocity (linear drag)
# ---------------------------------------------------------------------------------------------


def test_terminal_velocity_pmc():
    """World u = (2, 0, g), D = 0.375: v -> (5.33333, 0, 0), within 1e-6 after 60 s."""
    model, params = build("pmc", point_mass={"action_frame": "world"})
    u = const([2.0, 0.0, GRAVITY], torch.zeros(2, 1, 3))
    state = start(model, params)
    # After 1/D = 2.667 s the velocity covers ~1 − 1/e of the way (lag adds a short delay).
    mid = run(model, state, u, params, 80)
    assert 0.5 < mid.velocity[0, 0, 0].item() / (2.0 / 0.375) < 0.75
    state = run(model, mid, u, params, 1800 - 80)
    target = const([2.0 / 0.375, 0.0, 0.0], u)
    assert (state.velocity - target).abs().max() < 1e-6
    assert abs(2.0 / 0.375 - 5.33333) < 1e-5


def test_terminal_velocity_pmd():
    """World u = (10, 0, g): v -> w u_x / D = 2.213795 (drag folded into the acceleration)."""
    model, params = build("pmd", point_mass={"action_frame": "world"})
    w = 1.0 - math.exp(-2.6 * DT)
    assert abs(w - 0.0830173) < 1e-7
    u = const([10.0, 0.0, GRAVITY], torch.zeros(2, 1, 3))
    state = run(model, start(model, params), u, params, 1800)
    assert abs(w * 10.0 / 0.375 - 2.213795) < 1e-6
    target = const([w * 10.0 / 0.375, 0.0, 0.0], u)
    assert (state.velocity - target).abs().max() < 1e-6


# ---------------------------------------------------------------------------------------------
# 4. First-order lag
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("integrator", "factor"), [("euler", 0.9169827), ("rk4", 0.9203353)])
def test_lag_factor_pmc(integrator, factor):
    """Per-step factor of (a − u): Euler e^{−λ dt}, RK4 the 4th-order polynomial of k dt."""
    model, params = build("pmc", point_mass={"action_frame": "world"}, integrator=integrator)
    k = (1 - math.exp(-2.6 * DT)) / DT
    assert abs(k - 2.490519) < 1e-6
    exact = math.exp(-2.6 * DT) if integrator == "euler" else rk4_factor(k * DT)
    assert abs(exact - factor) < 1e-7
    u = const([1.0, -2.0, 3.0], torch.zeros(2, 1, 3))
    state = start(model, params, thrust_acc=torch.zeros(2, 1, 3, dtype=F64))
    for step in range(1, 6):
        state = model.step(state, u, params)
        assert torch.allclose(state.thrust_acc - u, -u * exact**step, atol=TOL, rtol=0)


def test_lag_factor_pmd():
    """pmd with D = 0: (a − u) shrinks by exactly e^{−λ h} = 0.9169827 per step."""
    model, params = build(
        "pmd", point_mass={"action_frame": "world"}, dynamics_params={"drag": 0.0}
    )
    exact = math.exp(-2.6 * DT)
    assert abs(exact - 0.9169827) < 1e-7
    u = const([1.0, -2.0, 3.0], torch.zeros(2, 1, 3))
    state = start(model, params, thrust_acc=torch.zeros(2, 1, 3, dtype=F64))
    for step in range(1, 6):
        state = model.step(state, u, params)
        assert torch.allclose(state.thrust_acc - u, -u * exact**step, atol=TOL, rtol=0)


# ---------------------------------------------------------------------------------------------
# 7. Point-mass attitude
# ---------------------------------------------------------------------------------------------


def test_point_mass_attitude_thrust_axis():
    """R(q) e3 = a/‖a‖ for random thrust and heading; q is unit with w >= 0."""
    gen = torch.Generator().manual_seed(3)
    a = torch.randn(256, 3, generator=gen, dtype=F64) * 5
    a[:8] = torch.tensor([0.0, 0.0, 9.81], dtype=F64)  # exact hover
    a[8:12] = torch.tensor([0.0, 0.0, -2.0], dtype=F64)  # upside down
    heading = torch.randn(256, 3, generator=gen, dtype=F64)
    heading[:4] = 0.0
    q = point_mass_attitude(a, heading)
    assert torch.allclose(q.norm(dim=-1), torch.ones(256, dtype=F64), atol=1e-12)
    assert torch.all(q[:, 0] >= 0)
    assert torch.allclose(quat_body_z(q), a / a.norm(dim=-1, keepdim=True), atol=TOL)


@pytest.mark.parametrize("name", ["pmc", "pmd"])
@pytest.mark.parametrize("psi_deg", [0.0, 30.0, 135.0, -100.0, 180.0])
def test_hover_attitude_is_heading_yaw(name, psi_deg):
    """At hover q = (cos ψ/2, 0, 0, sin ψ/2) with ψ = atan2(ē_y, ē_x) of the EMA velocity."""
    model, params = build(name)
    psi = math.radians(psi_deg)
    ema = const([0.3 * math.cos(psi), 0.3 * math.sin(psi), 0.0], torch.zeros(2, 1, 3))
    state = model.step(start(model, params, vel_ema=ema), model.hover_action(params), params)
    half = math.atan2(math.sin(psi), math.cos(psi)) / 2
    expected = const([math.cos(half), 0.0, 0.0, math.sin(half)], torch.zeros(2, 1, 4))
    assert torch.allclose(state.quat, expected, atol=TOL)


# ---------------------------------------------------------------------------------------------
# Read-outs (SPEC.md 3.1): velocity EMA and total acceleration at the post-step state
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["pmc", "pmd", "quad", "simple_quad"])
def test_velocity_ema_and_total_acceleration_readouts(name):
    """vel_ema ← vel_ema + f_ema (v' − vel_ema) with the post-step v' (f_ema randomized for point
    masses, 0.1 for quads); point masses: a_total = a' + g_vec − D v' (pmd counts drag twice)."""
    frame = {"point_mass": {"action_frame": "world"}} if name in ("pmc", "pmd") else {}
    model = make_dynamics(name, DynamicsConfig(randomize=True, **frame))
    params = model.sample_params(torch.Generator().manual_seed(1), 8, 2, torch.device("cpu"), F64)
    g = torch.Generator().manual_seed(2)
    shape = (8, 2)
    state = model.initial_state(torch.randn(*shape, 3, generator=g, dtype=F64), params)
    ema0 = torch.randn(*shape, 3, generator=g, dtype=F64)
    state = dataclasses.replace(
        state, velocity=torch.randn(*shape, 3, generator=g, dtype=F64), vel_ema=ema0
    )
    hover = model.hover_action(params)
    act = hover + 0.3 * torch.randn(hover.shape, generator=g, dtype=F64)
    out = model.step(state, act, params)
    f = params.ema_factor.unsqueeze(-1) if name in ("pmc", "pmd") else 0.1
    if name in ("pmc", "pmd"):
        assert params.ema_factor.std() > 0  # randomized in [0.08, 0.12]
    torch.testing.assert_close(out.vel_ema, ema0 + f * (out.velocity - ema0), rtol=0, atol=1e-13)
    if name in ("pmc", "pmd"):
        gravity = torch.tensor([0.0, 0.0, -GRAVITY], dtype=F64)
        want = out.thrust_acc + gravity - params.drag.unsqueeze(-1) * out.velocity
        torch.testing.assert_close(out.acc_total, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize(("integrator", "substeps"), [("euler", 2), ("euler", 3), ("rk4", 2)])
def test_pmc_lag_rate_uses_the_control_period(integrator, substeps):
    """k = (1 − e^{−λ dt})/dt with the control period dt, independent of M (SPEC.md 3.2): the
    per-step factor of (a − u) is the M-th power of the per-sub-step one, x = k dt / M."""
    model, params = build(
        "pmc", point_mass={"action_frame": "world"}, integrator=integrator, n_substeps=substeps
    )
    k = (1 - math.exp(-2.6 * DT)) / DT
    x = k * DT / substeps
    per_sub = 1 - x if integrator == "euler" else rk4_factor(x)
    u = const([1.0, -2.0, 3.0], torch.zeros(2, 1, 3))
    state = start(model, params, thrust_acc=torch.zeros(2, 1, 3, dtype=F64))
    for step in range(1, 4):
        state = model.step(state, u, params)
        expected = -u * per_sub ** (substeps * step)
        assert torch.allclose(state.thrust_acc - u, expected, atol=TOL, rtol=0)


@pytest.mark.parametrize("substeps", [1, 3])
def test_pmd_terminal_velocity_with_substeps(substeps):
    """pmd with M sub-steps: v∞ = w_h u_x / D with w_h = 1 − e^{−λ h}, h = dt/M (SPEC.md 3.3:
    the drag folding makes M > 1 lower v∞)."""
    model, params = build("pmd", point_mass={"action_frame": "world"}, n_substeps=substeps)
    w = 1.0 - math.exp(-2.6 * DT / substeps)
    u = const([10.0, 0.0, GRAVITY], torch.zeros(2, 1, 3))
    state = run(model, start(model, params), u, params, 1800)
    target = const([w * 10.0 / 0.375, 0.0, 0.0], u)
    assert (state.velocity - target).abs().max() < 1e-6


@pytest.mark.parametrize("substeps", [1, 3])
@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_pmc_closed_form_step_equals_the_integrator_stages(integrator, substeps):
    """pmc's step map (linear ODE, constant input) equals the generic integrator on ``f``."""
    from diffaero_envs.dynamics.base import INTEGRATORS

    model, params = build("pmc", n=5, randomize=True, integrator=integrator, n_substeps=substeps)
    gen = torch.Generator().manual_seed(3)
    rand = lambda *s: torch.randn(*s, generator=gen, dtype=F64)  # noqa: E731
    state = start(model, params, velocity=rand(5, 1, 3), thrust_acc=rand(5, 1, 3) + 9.81)
    state = dataclasses.replace(state, position=rand(5, 1, 3))
    u = rand(5, 1, 3) * 5.0
    got = model.step(state, u, params)
    # reference: the integrator's stages on the right-hand side, from the SPEC.md 3.2 equations
    u_w = model.command_world(state, u)
    drag = params.drag.unsqueeze(-1)
    k = ((1.0 - torch.exp(-params.lag_rate * DT)) / DT).unsqueeze(-1)
    g = torch.tensor([0.0, 0.0, -GRAVITY], dtype=F64)

    def f(x):
        _, v, a = x
        return v, a + g - drag * v, k * (u_w - a)

    x = (state.position, state.velocity, state.thrust_acc)
    for _ in range(substeps):
        x = INTEGRATORS[integrator](f, x, DT / substeps)
    for name, want in zip(("position", "velocity", "thrust_acc"), x, strict=True):
        torch.testing.assert_close(getattr(got, name), want, rtol=1e-12, atol=1e-12)


def test_pmc_step_map_cache_follows_the_parameters():
    """The cached step map is rebuilt when the parameter tensors are replaced or edited."""
    model, params = build("pmc", n=3, randomize=True)
    state = start(model, params)
    hover = model.hover_action(params)
    first = model.step(state, hover, params)
    assert torch.equal(model.step(state, hover, params).velocity, first.velocity)  # reused
    heavier = dataclasses.replace(params, drag=params.drag * 3.0)  # new tensors
    state_moving = dataclasses.replace(state, velocity=torch.ones_like(state.velocity))
    slow = model.step(state_moving, hover, heavier).velocity
    assert not torch.equal(slow, model.step(state_moving, hover, params).velocity)
    params.drag.mul_(3.0)  # in place: the version counter changes
    torch.testing.assert_close(model.step(state_moving, hover, params).velocity, slow)
