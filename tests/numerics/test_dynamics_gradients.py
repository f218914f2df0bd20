"""Gradient checks of every dynamics model (SPEC.md 3.1 and 12 item 8), batching and params.

float64 throughout. The pure step is ``integrate`` for the quadrotor models (before the
stop-gradient renormalization and the decay) and ``step`` with α = 0 for the point masses.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from diffaero_envs.dynamics import DynamicsConfig, make_dynamics
from diffaero_envs.dynamics.base import SimpleQuadrotorOptions, tree_map

DT = 1.0 / 30.0
F64 = torch.float64

# (model, options) pairs covering every code path of the four models.
QUAD_CASES = [
    ("quad", {}),
    ("quad", {"integrator": "euler", "n_substeps": 2}),
    ("quad", {"quad": {"controller_params": "true"}}),
    ("quad", {"dynamics_preset": "crazyflie2"}),
    ("quad", {"quad": {"motor_tau": 0.05}}),
    ("quad", {"dynamics_preset": "crazyflie2", "quad": {"motor_tau": 0.072}}),
    ("simple_quad", {}),
    ("simple_quad", {"simple_quad": {"rate_tau": 0.05, "drag": True}}),
    ("simple_quad", {"integrator": "euler", "simple_quad": {"rate_tau": 0.05}, "n_substeps": 2}),
]
PM_CASES = [
    ("pmc", {}),
    ("pmc", {"integrator": "euler", "n_substeps": 2}),
    ("pmd", {}),
    ("pmd", {"n_substeps": 3}),
]
ALL_CASES = QUAD_CASES + PM_CASES


def case_id(case) -> str:
    name, kw = case
    return name + "".join(f"-{k}={v}" for k, v in kw.items())


def build(name: str, n: int = 2, a: int = 2, seed: int = 0, **kw):
    kw.setdefault("randomize", True)
    model = make_dynamics(name, DynamicsConfig(**kw))
    gen = torch.Generator().manual_seed(seed)
    params = model.sample_params(gen, n, a, torch.device("cpu"), F64)
    return model, params


def first_param(params) -> torch.Tensor:
    return getattr(params, dataclasses.fields(params)[0].name)


def random_state(model, params, seed: int = 1):
    """A generic state near hover (moderate rates, tilted, moving), fields requiring no grad."""
    gen = torch.Generator().manual_seed(seed)
    shape = tuple(first_param(params).shape)

    def rnd(k: int, scale: float) -> torch.Tensor:
        return scale * torch.randn(*shape, k, generator=gen, dtype=F64)

    state = model.initial_state(rnd(3, 1.0), params)
    if model.family == "point_mass":
        return dataclasses.replace(
            state,
            velocity=rnd(3, 1.0),
            thrust_acc=state.thrust_acc + rnd(3, 1.0),
            vel_ema=rnd(3, 0.5),
        )
    quat = state.quat + rnd(4, 0.2)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    rotor = state.rotor_state
    if rotor is not None:
        rotor = rotor * (1 + rnd(4, 0.05))
    return dataclasses.replace(
        state,
        quat=quat,
        velocity=rnd(3, 1.0),
        body_rate=rnd(3, 0.5),
        vel_ema=rnd(3, 0.5),
        rotor_state=rotor,
    )


def random_action(model, params, gen: torch.Generator) -> torch.Tensor:
    """A physical action near hover, away from every clamp."""
    hover = model.hover_action(params)
    noise = torch.randn(hover.shape, generator=gen, dtype=F64)
    if model.family == "point_mass":
        return hover + 1.0 * noise
    return hover + noise * torch.tensor([0.1, 0.5, 0.5, 0.5], dtype=F64)


def state_inputs(model, state):
    """Names of the differentiable state fields of the pure step."""
    if model.family == "point_mass":
        return ["position", "velocity", "thrust_acc", "vel_ema"]
    names = ["position", "quat", "velocity", "body_rate"]
    return names + (["rotor_state"] if state.rotor_state is not None else [])


# ---------------------------------------------------------------------------------------------
# 8. gradcheck of one pure step
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ALL_CASES, ids=case_id)
def test_gradcheck_pure_step(case):
    name, kw = case
    model, params = build(name, alpha=0.0, **kw)
    state = random_state(model, params)
    act = random_action(model, params, torch.Generator().manual_seed(2))
    names = state_inputs(model, state)
    inputs = [act.clone().requires_grad_()] + [
        getattr(state, f).clone().requires_grad_() for f in names
    ]

    def fn(a, *fields):
        s = dataclasses.replace(state, **dict(zip(names, fields, strict=True)))
        if model.family == "point_mass":
            out = model.step(s, a, params)
            return out.position, out.velocity, out.thrust_acc, out.vel_ema, out.acc_total
        return model.integrate(s, a, params)

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# 8c. autograd vs central finite differences over 10 steps
# ---------------------------------------------------------------------------------------------


def rollout_positions(model, params, state, actions, with_velocity: bool = False) -> torch.Tensor:
    """Sum of the positions (and velocities) after all steps of ``actions``."""
    for a in actions:
        state = model.step(state, a, params)
    return state.position.sum() + (state.velocity.sum() if with_velocity else 0.0)


def fd_case(name: str, kw: dict) -> dict:
    # Point masses in the world frame: the local-frame yaw comes from the derived attitude,
    # which carries no gradient by design (SPEC.md 3.4), so FD would see a path autograd skips.
    return {"point_mass": {"action_frame": "world"}, **kw} if name in ("pmc", "pmd") else kw


@pytest.mark.parametrize("case", ALL_CASES, ids=case_id)
def test_autograd_matches_finite_differences(case):
    name, kw = case
    model, params = build(name, alpha=0.0, **fd_case(name, kw))
    state = random_state(model, params)
    gen = torch.Generator().manual_seed(5)
    actions = [random_action(model, params, gen) for _ in range(10)]
    a0 = actions[0].clone().requires_grad_()
    loss = rollout_positions(model, params, state, [a0, *actions[1:]])
    (grad,) = torch.autograd.grad(loss, a0)
    fd = torch.zeros(grad.shape, dtype=F64)
    eps = 1e-6
    with torch.no_grad():
        flat = fd.view(-1)
        for i in range(a0.numel()):
            plus = actions[0].contiguous().clone()
            minus = plus.clone()
            plus.view(-1)[i] += eps
            minus.view(-1)[i] -= eps
            lp = rollout_positions(model, params, state, [plus, *actions[1:]])
            lm = rollout_positions(model, params, state, [minus, *actions[1:]])
            flat[i] = (lp - lm) / (2 * eps)
    rel = (grad - fd).norm() / fd.norm()
    assert fd.norm() > 1e-3
    assert rel < 1e-6, rel


# ---------------------------------------------------------------------------------------------
# 8a. gradient decay
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ALL_CASES, ids=case_id)
@pytest.mark.parametrize("k", [1, 4, 10])
def test_gradient_decay_factor(case, k):
    """∂s_k/∂a_0 with decay α equals e^{−α k dt} times the α = 0 value (default α per model).

    s_k = sum of the position and velocity after k steps (after one step the position alone
    does not depend on the action for pmd and Euler).
    """
    name, kw = case
    decayed, params = build(name, **fd_case(name, kw))
    plain, _ = build(name, alpha=0.0, **fd_case(name, kw))
    alpha = decayed.alpha
    assert alpha == {"pmc": 1.0, "pmd": 2.0, "quad": 1.0, "simple_quad": 1.0}[name]
    state = random_state(decayed, params)
    gen = torch.Generator().manual_seed(7)
    actions = [random_action(decayed, params, gen) for _ in range(k)]
    grads = []
    for model in (plain, decayed):
        a0 = actions[0].clone().requires_grad_()
        loss = rollout_positions(model, params, state, [a0, *actions[1:]], with_velocity=True)
        (g,) = torch.autograd.grad(loss, a0)
        grads.append(g)
    assert grads[0].norm() > 1e-6
    assert torch.allclose(grads[1], grads[0] * math.exp(-alpha * k * DT), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("case", QUAD_CASES, ids=case_id)
def test_total_acceleration_gradient_decays_k_times(case):
    """a_total is evaluated at the decayed post-step state: ∂a_k/∂a_0 carries e^{−α k dt}."""
    name, kw = case
    decayed, params = build(name, **kw)
    plain, _ = build(name, alpha=0.0, **kw)
    state = random_state(decayed, params)
    gen = torch.Generator().manual_seed(8)
    actions = [random_action(decayed, params, gen) for _ in range(3)]
    grads = []
    for model in (plain, decayed):
        a0 = actions[0].clone().requires_grad_()
        s = state
        for a in [a0, *actions[1:]]:
            s = model.step(s, a, params)
        (g,) = torch.autograd.grad(s.acc_total.sum(), a0)
        grads.append(g)
    assert grads[0].norm() > 1e-6
    assert torch.allclose(
        grads[1], grads[0] * math.exp(-decayed.alpha * 3 * DT), rtol=1e-12, atol=1e-15
    )


def test_pmd_gradient_closed_form():
    """pmd, D = 0, world, α = 0: ∂p1/∂u0 = 0, ∂v1/∂u0 = ½ w dt I, ∂p2/∂u0 = w dt² I."""
    for alpha in (0.0, 2.0):
        model, params = build(
            "pmd",
            n=1,
            a=1,
            randomize=False,
            point_mass={"action_frame": "world"},
            alpha=alpha,
            dynamics_params={"drag": 0.0},
        )
        w = 1 - math.exp(-2.6 * DT)
        state = random_state(model, params)
        u0 = torch.tensor([[[1.0, -2.0, 12.0]]], dtype=F64, requires_grad=True)
        u1 = torch.tensor([[[0.5, 0.5, 9.0]]], dtype=F64)
        s1 = model.step(state, u0, params)
        s2 = model.step(s1, u1, params)
        decay = math.exp(-alpha * DT)
        eye = torch.eye(3, dtype=F64)

        def jac(out, u):
            if not out.requires_grad:  # no graph to u at all
                return torch.zeros(3, 3, dtype=F64)
            rows = []
            for i in range(3):
                (g,) = torch.autograd.grad(out[0, 0, i], u, retain_graph=True, allow_unused=True)
                rows.append(torch.zeros(3, dtype=F64) if g is None else g[0, 0])
            return torch.stack(rows)

        assert torch.allclose(jac(s1.position, u0), torch.zeros(3, 3, dtype=F64), atol=1e-15)
        assert torch.allclose(jac(s1.velocity, u0), 0.5 * w * DT * eye * decay, atol=1e-15)
        assert torch.allclose(jac(s2.position, u0), w * DT**2 * eye * decay**2, atol=1e-15)


def test_renormalization_stops_norm_gradient():
    """q ← q / sg(‖q‖): the gradient of q_{t+1} w.r.t. q_t is the raw integrator's / ‖q‖."""
    model, params = build("quad", alpha=0.0)
    state = random_state(model, params)
    act = random_action(model, params, torch.Generator().manual_seed(3))
    q0 = state.quat.clone().requires_grad_()
    s = dataclasses.replace(state, quat=q0)
    raw_q = model.integrate(s, act, params)[1]
    out_q = model.step(s, act, params).quat
    weights = torch.randn(out_q.shape, generator=torch.Generator().manual_seed(4), dtype=F64)
    (g_step,) = torch.autograd.grad((out_q * weights).sum(), q0)
    norm = raw_q.detach().norm(dim=-1, keepdim=True)
    (g_raw,) = torch.autograd.grad((raw_q * weights / norm).sum(), q0)
    assert torch.allclose(g_step, g_raw, atol=1e-14)
    assert torch.allclose(out_q.norm(dim=-1), torch.ones(out_q.shape[:-1], dtype=F64), atol=1e-14)


# ---------------------------------------------------------------------------------------------
# batching and parameters
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ALL_CASES, ids=case_id)
def test_batched_equals_single_rows(case):
    """Stepping N envs at once equals stepping each env alone (randomized parameters)."""
    name, kw = case
    model, params = build(name, n=5, a=2, **kw)
    state = random_state(model, params)
    gen = torch.Generator().manual_seed(9)
    actions = [random_action(model, params, gen) for _ in range(3)]
    with torch.no_grad():
        batched = state
        for a in actions:
            batched = model.step(batched, a, params)
        for i in range(5):
            row = lambda t, i=i: t[i : i + 1]  # noqa: E731
            single, p_i = tree_map(row, state), tree_map(row, params)
            for a in actions:
                single = model.step(single, a[i : i + 1], p_i)
            for f in dataclasses.fields(batched):
                b, s = getattr(batched, f.name), getattr(single, f.name)
                if b is None:
                    assert s is None
                    continue
                assert torch.allclose(b[i : i + 1], s, atol=1e-12, rtol=1e-12), f.name


@pytest.mark.parametrize(
    "case",
    ALL_CASES + [("simple_quad", {"simple_quad": {"drag": True, "rate_tau": 0.1}})],
    ids=case_id,
)
def test_randomized_params_in_range(case):
    name, kw = case
    model, params = build(name, n=500, a=2, **kw)
    for f in dataclasses.fields(params):
        spec, value = model.param_specs[f.name], getattr(params, f.name)
        assert value.shape == (500, 2)
        assert value.min() >= spec.low and value.max() <= spec.high, f.name
        if spec.high > spec.low:
            assert value.std() > 0.2 * (spec.high - spec.low) / math.sqrt(12), f.name
    fixed, fixed_params = build(name, n=4, a=1, **{**kw, "randomize": False})
    for f in dataclasses.fields(fixed_params):
        assert torch.all(getattr(fixed_params, f.name) == fixed.param_specs[f.name].default)


def test_simple_quad_rate_tau_range_follows_option():
    model, params = build("simple_quad", n=200, a=1, simple_quad={"rate_tau": 0.05})
    spec = model.param_specs["rate_tau"]
    assert (spec.default, spec.low, spec.high) == pytest.approx((0.05, 0.04, 0.06))


@pytest.mark.parametrize("name", ["quad", "pmc"])
def test_param_overrides_validated(name):
    param = "mass" if name == "quad" else "drag"
    if name == "quad":
        with pytest.raises(ValueError, match="mass"):
            make_dynamics(name, DynamicsConfig(dynamics_params={"mass": -1.0}))
    with pytest.raises(KeyError, match=f"Did you mean '{param}'"):
        make_dynamics(name, DynamicsConfig(dynamics_params={param[:-1] + "x": 1.0}))
    model = make_dynamics(name, DynamicsConfig(dynamics_params={param: (0.5, 0.6)}))
    params = model.sample_params(torch.Generator().manual_seed(0), 100, 1, torch.device("cpu"), F64)
    values = getattr(params, param)
    assert values.min() >= 0.5 and values.max() <= 0.6


# Randomization table of SPEC.md 3.5 and 4.1, an independent copy: name -> (default, low, high).
SPEC_RANGES = {
    ("pmc", ()): {
        "drag": (0.375, 0.30, 0.45), "lag_rate": (2.6, 2.5, 2.7), "ema_factor": (0.1, 0.08, 0.12),
        "max_acc_xy": (20, 10, 20), "max_acc_z": (40, 25, 40),
    },
    ("pmd", ()): {
        "drag": (0.375, 0.30, 0.45), "lag_rate": (2.6, 2.6, 2.6), "ema_factor": (0.1, 0.08, 0.12),
        "max_acc_xy": (20, 10, 20), "max_acc_z": (40, 25, 40),
    },
    ("quad", ()): {
        "mass": (1.0, 0.8, 1.2), "arm_length": (0.15, 0.10, 0.20),
        "yaw_torque_coef": (0.0133, 0.010, 0.0166), "inertia_xy": (0.01, 0.008, 0.012),
        "inertia_z": (0.02, 0.015, 0.025), "drag_xy": (0.6, 0.5, 0.7), "drag_z": (0.6, 0.5, 0.7),
    },
    ("quad", (("dynamics_preset", "crazyflie2"),)): {
        "mass": (0.027, 0.025, 0.032), "arm_length": (0.0397, 0.0357, 0.0437),
        "yaw_torque_coef": (0.0251266, 0.0201, 0.0302), "inertia_xy": (1.4e-5, 1.12e-5, 1.68e-5),
        "inertia_z": (2.17e-5, 1.74e-5, 2.60e-5), "drag_xy": (5.563e-3, 4.45e-3, 6.68e-3),
        "drag_z": (6.249e-3, 5.00e-3, 7.50e-3),
    },
    ("simple_quad", (("simple_quad", SimpleQuadrotorOptions(drag=True, rate_tau=0.05)),)): {
        "thrust_gain": (1.0, 0.833, 1.25), "drag": (0.6, 0.5, 0.7), "rate_tau": (0.05, 0.04, 0.06),
    },
}  # fmt: skip


@pytest.mark.parametrize(
    "key", list(SPEC_RANGES), ids=lambda k: k[0] + "".join(str(v) for v in k[1])
)
def test_parameter_table_matches_the_spec(key):
    name, options = key
    model = make_dynamics(name, DynamicsConfig(**dict(options)))
    specs = {k: (v.default, v.low, v.high) for k, v in model.param_specs.items()}
    assert set(specs) == set(SPEC_RANGES[key])
    for param, want in SPEC_RANGES[key].items():
        assert specs[param] == pytest.approx(want, rel=1e-3), param


@pytest.mark.parametrize("name", ["pmc", "pmd", "quad"])
def test_velocity_ema_gradient_is_the_ema_of_decayed_velocity_gradients(name):
    """vel_ema does not pass through G_α itself (SPEC.md 3.1): it is the EMA of the decayed
    post-step velocities, so ∂ē_k/∂a_0 = Σ_j f (1 − f)^{k−j} e^{−α j dt} ∂v_j/∂a_0|_{α=0}."""
    k = 5
    kw = {"point_mass": {"action_frame": "world"}} if name in ("pmc", "pmd") else {}
    decayed, params = build(name, randomize=False, **kw)
    plain, _ = build(name, alpha=0.0, randomize=False, **kw)
    f = 0.1  # f_ema with randomization off
    state = random_state(decayed, params)
    gen = torch.Generator().manual_seed(3)
    actions = [random_action(decayed, params, gen) for _ in range(k)]
    weights = torch.randn(first_param(params).shape + (3,), generator=gen, dtype=F64)

    def grads(model, field):
        a0 = actions[0].clone().requires_grad_()
        s, out = state, []
        for a in [a0, *actions[1:]]:
            s = model.step(s, a, params)
            out.append((getattr(s, field) * weights).sum())
        return [torch.autograd.grad(x, a0, retain_graph=True)[0] for x in out]

    v0 = grads(plain, "velocity")  # ∂v_j/∂a_0 without decay, j = 1..k
    ema = grads(decayed, "vel_ema")[-1]
    # the EMA starts from the given vel_ema (no graph to a_0), so only the v_j terms remain
    want = sum(f * (1 - f) ** (k - j) * math.exp(-decayed.alpha * j * DT) * v0[j - 1]
               for j in range(1, k + 1))  # fmt: skip
    assert want.norm() > 1e-6
    torch.testing.assert_close(ema, want, rtol=1e-10, atol=1e-14)
