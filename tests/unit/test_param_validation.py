"""Parameter validation by physics and config type errors (issue 23 items 5, 6; SPEC.md 3.7).

Every check is made once when a model or config is built; these tests build models and configs
(no long rollouts) and step a few models on both sides of a derived stability bound.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing

import gymnasium as gym
import pytest
import torch

import diffaero_envs  # noqa: F401  (registers the ids)
import diffaero_envs.dynamics.base as dynamics_base
from diffaero_envs.config import OWN_TYPE_RULES, sub_config_types
from diffaero_envs.dynamics import PRESETS, DynamicsConfig, make_dynamics
from diffaero_envs.dynamics.stability import REAL_STABILITY_BOUND, stability_function
from diffaero_envs.tasks.config import EnvConfig

F64 = torch.float64
DT = 1.0 / 30.0
ENV_IDS = sorted(k for k in gym.registry if k.startswith("DiffAero/"))


def build(name: str, **kw):
    """A model with randomization off and its parameters for one env, one agent."""
    model = make_dynamics(name, DynamicsConfig(randomize=False, **kw))
    params = model.sample_params(torch.Generator().manual_seed(0), 1, 1, torch.device("cpu"), F64)
    return model, params


def speed_after(name: str, steps: int, **kw) -> float:
    """|v| after ``steps`` hover-action steps from v = (1, 1, 1): a decaying mode shrinks it."""
    model, params = build(name, **kw)
    state = model.initial_state(torch.zeros(1, 1, 3, dtype=F64), params)
    state = dataclasses.replace(state, velocity=torch.ones(1, 1, 3, dtype=F64))
    action = model.hover_action(params).to(F64)
    for _ in range(steps):
        state = model.step(state, action, params)
    return state.velocity.abs().max().item()


def raises_value(match: str, name: str, **kw) -> str:
    with pytest.raises(ValueError, match=match) as info:
        make_dynamics(name, DynamicsConfig(**kw))
    return str(info.value)


# ---------------------------------------------------------------------------------------------
# Everything valid still builds
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_registered_env_builds_with_defaults(env_id):
    gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point").reset(seed=0)


def _quad_variants():
    for preset in PRESETS.values():
        for lag in (None, preset.motor_tau):
            for limits in (False, True):
                for ctrl in ("nominal", "true"):
                    yield {
                        "dynamics_preset": preset.name,
                        "quad": {
                            "motor_tau": lag,
                            "rotor_limits": limits,
                            "controller_params": ctrl,
                        },
                    }


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_every_model_preset_and_option_builds(integrator):
    """Defaults, both presets with every option, both integrators: all pass their checks."""
    for name in ("pmc", "pmd"):
        make_dynamics(name, DynamicsConfig(integrator=integrator))
    for kw in _quad_variants():
        make_dynamics("quad", DynamicsConfig(integrator=integrator, **kw))
    for kw in ({}, {"drag": True}, {"rate_tau": 0.05}, {"drag": True, "rate_tau": 0.05}):
        make_dynamics("simple_quad", DynamicsConfig(integrator=integrator, simple_quad=kw))


def test_checks_run_at_construction_only(monkeypatch):
    """No per-step cost: stepping never calls the stiffness check."""
    env = gym.make_vec(
        "DiffAero/PositionControl-v0", num_envs=2, vectorization_mode="vector_entry_point"
    )
    env.reset(seed=0)

    def fail(*args, **kwargs):
        raise AssertionError("stiffness checked during a step")

    monkeypatch.setattr(dynamics_base, "check_stiffness", fail)
    for _ in range(3):
        env.step(torch.zeros(2, env.single_action_space.shape[0]))


# ---------------------------------------------------------------------------------------------
# EMA factor: v̄ ← v̄ + f (v − v̄) converges iff |1 − f| < 1
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["pmc", "pmd"])
def test_ema_factor_outside_its_convergent_range_is_rejected(name):
    message = raises_value("ema_factor", name, dynamics_params={"ema_factor": 5.0})
    assert "5.0" in message and "0 < ema_factor < 2" in message
    raises_value("0 < ema_factor < 2", name, dynamics_params={"ema_factor": 2.0})
    raises_value("0 < ema_factor < 2", name, dynamics_params={"ema_factor": 0.0})
    make_dynamics(name, DynamicsConfig(dynamics_params={"ema_factor": 1.9}))


def test_ema_bound_is_where_the_recursion_diverges():
    """Error e_k = v̄_k − v for constant v: e_{k+1} = (1 − f) e_k."""
    for f, converges in ((1.99, True), (2.01, False)):
        e = 1.0
        for _ in range(2000):
            e = (1.0 - f) * e
        assert (abs(e) < 1.0) == converges


# ---------------------------------------------------------------------------------------------
# Physical floors and hover
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("param", "value", "floor"),
    [
        ("mass", 1e-6, "mass >= 0.001 kg"),
        ("inertia_xy", 1e-12, "inertia_xy >= 1e-09"),
        ("inertia_z", 0.0, "inertia_z >= 1e-09"),
        ("arm_length", 1e-5, "arm_length >= 0.001 m"),
    ],
)
def test_quad_values_below_the_physical_floor_are_rejected(param, value, floor):
    message = raises_value(param, "quad", dynamics_params={param: value})
    assert floor in message and repr(value) in message


def test_quad_mass_1e_6_through_gym_raises():
    with pytest.raises(ValueError, match=r"dynamics_params\['mass'\] = 1e-06"):
        gym.make_vec(
            "DiffAero/PositionControl-v0",
            num_envs=2,
            vectorization_mode="vector_entry_point",
            dynamics="quad",
            dynamics_params={"mass": 1e-6},
        )


def test_a_vehicle_that_cannot_hover_is_rejected():
    # default preset, nominal controller: c_max m̂ g = 5 · 1 kg · g, so m < 5 kg
    raises_value("cannot hover.*mass < 5 kg", "quad", dynamics_params={"mass": (0.8, 6.0)})
    # crazyflie2 rotor limits: 4 T_max = 0.595 N, so m < 0.0607 kg
    raises_value(
        "rotor limits.*mass < 0.06069",
        "quad",
        dynamics_preset="crazyflie2",
        quad={"controller_params": "true"},
        dynamics_params={"mass": 0.07},
    )
    raises_value("thrust_gain", "simple_quad", dynamics_params={"thrust_gain": 0.15})
    raises_value("max_acc_z > 9.81", "pmc", dynamics_params={"max_acc_z": 9.0})


# ---------------------------------------------------------------------------------------------
# Randomization ranges: both ends checked
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "param", "good", "bad"),
    [
        ("pmc", "ema_factor", 0.1, 3.0),
        ("pmd", "ema_factor", 0.1, -0.1),
        ("pmc", "max_acc_z", 30.0, 5.0),
        ("quad", "mass", 1.0, 1e-5),
        ("quad", "inertia_xy", 0.01, 1e-10),
        ("simple_quad", "thrust_gain", 1.0, 0.1),
    ],
)
def test_both_ends_of_a_randomization_range_are_checked(name, param, good, bad):
    low, high = sorted((good, bad))
    end = "min" if bad == low else "max"
    message = raises_value(param, name, dynamics_params={param: (low, high)})
    assert f"{end} end" in message and repr(bad) in message


def test_a_stiff_end_of_a_range_is_named():
    message = raises_value("drag", "pmc", dynamics_params={"drag": (0.3, 100.0)})
    assert "max end 100.0" in message and "n_substeps=2" in message


def test_mistyped_dynamics_params_name_the_key():
    for value in ("0.3", ("0.3", 0.4), [0.3, None], {"low": 0.3}):
        with pytest.raises(TypeError, match=r"dynamics_params\['drag'\]"):
            make_dynamics("pmc", DynamicsConfig(dynamics_params={"drag": value}))


# ---------------------------------------------------------------------------------------------
# Stiffness: the integrator's stable step
# ---------------------------------------------------------------------------------------------


def test_real_stability_bounds_are_where_the_step_stops_damping():
    for integrator, bound in REAL_STABILITY_BOUND.items():
        assert abs(stability_function(integrator, -bound)) == pytest.approx(1.0, abs=1e-12)
        assert abs(stability_function(integrator, -0.999 * bound)) < 1.0
        assert abs(stability_function(integrator, -1.001 * bound)) > 1.0


def test_drag_100_with_rk4_names_the_bound_and_the_smallest_n_substeps():
    message = raises_value(
        r"dynamics_params\['drag'\] = 100.0", "pmc", dynamics_params={"drag": 100.0}
    )
    bound = REAL_STABILITY_BOUND["rk4"] / DT  # 83.56 1/s
    assert f"drag < {bound:.4g} 1/s" in message and "n_substeps=2" in message
    # and the advice works: n_substeps = 2 builds and damps the velocity
    assert speed_after("pmc", 60, dynamics_params={"drag": 100.0}, n_substeps=2) < 1e-6


@pytest.mark.parametrize(("integrator", "factor"), [("rk4", 0.99), ("euler", 0.99)])
def test_pmc_drag_bound_matches_the_simulation(integrator, factor):
    """Just inside the bound the velocity decays; just outside the check refuses it (and an
    unchecked step would grow: |R(−D h)| > 1, test above)."""
    bound = REAL_STABILITY_BOUND[integrator] / DT
    kw = {"integrator": integrator}
    assert speed_after("pmc", 300, dynamics_params={"drag": factor * bound}, **kw) < 1.0
    message = raises_value("drag", "pmc", dynamics_params={"drag": 1.01 * bound}, **kw)
    assert "n_substeps=2" in message


def test_pmd_drag_bound_and_the_limit_no_substep_can_cure():
    """pmd: stable iff D h < 2 (1 − e^{−λh}); as n_substeps grows the bound tends to D < 2λ."""
    lam = 2.6
    bound = 2.0 * (1.0 - math.exp(-lam * DT)) / DT  # 4.981 1/s
    assert speed_after("pmd", 600, dynamics_params={"drag": 0.9 * bound}) < 1.0
    message = raises_value("drag", "pmd", dynamics_params={"drag": 1.01 * bound})
    assert f"drag < {bound:.4g}" in message
    # 2λ > D = 5.1 > bound(n=1): a few sub-steps cure it; D = 6 > 2λ cannot be cured
    n = int(
        re.search(
            r"n_substeps=(\d+)", raises_value("drag", "pmd", dynamics_params={"drag": 5.1})
        ).group(1)
    )
    make_dynamics("pmd", DynamicsConfig(dynamics_params={"drag": 5.1}, n_substeps=n))
    with pytest.raises(ValueError, match="drag"):
        make_dynamics("pmd", DynamicsConfig(dynamics_params={"drag": 5.1}, n_substeps=n - 1))
    raises_value("No n_substeps", "pmd", dynamics_params={"drag": 6.0})


def test_quad_motor_lag_too_fast_for_the_step():
    message = raises_value("motor_tau = 0.001", "quad", quad={"motor_tau": 0.001})
    n = int(re.search(r"n_substeps=(\d+)", message).group(1))
    assert "motor_tau >" in message and n > 1
    make_dynamics("quad", DynamicsConfig(quad={"motor_tau": 0.001}, n_substeps=n))
    raises_value("motor_tau", "quad", quad={"motor_tau": 0.001}, n_substeps=n - 1)


def test_quad_light_vehicle_makes_the_drag_stiff():
    """D/m = 0.7 / 0.003 = 233 1/s: above the floor, but too stiff at dt = 1/30."""
    message = raises_value("drag_xy", "quad", dynamics_params={"mass": 0.003})
    assert "mass = 0.003" in message and "n_substeps=" in message


def test_quad_rate_loop_with_a_long_control_period():
    """crazyflie2: K Ĵ/J = 20 · 1.4e-5 / 1.12e-5 = 25 1/s; at dt = 0.2 s, 25 · 0.2 > 2.785."""
    message = raises_value("body-rate loop", "quad", dynamics_preset="crazyflie2", dt=0.2)
    assert "n_substeps=2" in message
    make_dynamics("quad", DynamicsConfig(dynamics_preset="crazyflie2", dt=0.2, n_substeps=2))


def test_simple_quad_drag_stiffness():
    message = raises_value(
        "drag", "simple_quad", simple_quad={"drag": True}, dynamics_params={"drag": 300.0}
    )
    assert "n_substeps=4" in message  # 300 h / n < 2.785 for n >= 3.6


# ---------------------------------------------------------------------------------------------
# Task parameters
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"max_time": 0.01}, "max_time"),
        ({"max_time": -1.0}, "max_time"),
        ({"arrive_radius": 0.0}, "arrive_radius"),
        ({"v_max_range": (5.0, 1.0)}, "v_max_range"),
        ({"v_max_range": (0.0, 1.0)}, "v_max_range"),
        ({"wait_before_truncate": float("nan")}, "wait_before_truncate"),
    ],
)
def test_task_parameters(kw, match):
    with pytest.raises(ValueError, match=match):
        gym.make_vec(
            "DiffAero/PositionControl-v0", num_envs=2, vectorization_mode="vector_entry_point", **kw
        )


# ---------------------------------------------------------------------------------------------
# Config type errors name the key (issue 23 item 6)
# ---------------------------------------------------------------------------------------------


def test_alpha_as_a_string_names_alpha():
    with pytest.raises(TypeError, match=r"alpha must be a number or None .*'1\.0'.*str"):
        gym.make_vec(
            "DiffAero/PositionControl-v0",
            num_envs=2,
            vectorization_mode="vector_entry_point",
            alpha="1.0",
        )


def _wrong_value(hint: typing.Any) -> typing.Any:
    """A value that no annotation of the configs accepts: str keys get a number, others a str."""
    args = typing.get_args(hint)
    return 123 if hint is str or str in args else "wrong"


def _config_classes() -> list[type[EnvConfig]]:
    classes = {EnvConfig}
    for env_id in ENV_IDS:
        env = gym.make_vec(env_id, num_envs=1, vectorization_mode="vector_entry_point")
        classes.add(type(env.unwrapped.core.config))
    return sorted(classes, key=lambda c: c.__name__)


@pytest.mark.parametrize("cls", _config_classes(), ids=lambda c: c.__name__)
def test_every_mistyped_key_raises_a_type_error_naming_it(cls):
    hints = typing.get_type_hints(cls)
    checked = 0
    for f in dataclasses.fields(cls):
        if f.name in OWN_TYPE_RULES:
            continue
        value = _wrong_value(hints[f.name])
        with pytest.raises(TypeError) as info:
            cls(**{f.name: value})
        message = str(info.value)
        assert message.startswith(f"{f.name} must be"), message
        assert repr(value) in message and type(value).__name__ in message, message
        checked += 1
    assert checked > 20
    # The same rule inside every sub-config, its keys named by their path (camera.height)
    for name, sub in sub_config_types(cls).items():
        sub_hints = typing.get_type_hints(sub)
        for f in dataclasses.fields(sub):
            value = _wrong_value(sub_hints[f.name])
            with pytest.raises(TypeError) as info:
                cls(**{name: {f.name: value}})
            message = str(info.value)
            assert message.startswith(f"{name}.{f.name} must be"), message
            assert repr(value) in message, message


def test_dynamics_config_types_are_checked_too():
    for key, value in (("dt", "0.1"), ("n_substeps", 2.0), ("alpha", "1")):
        with pytest.raises(TypeError, match=f"^{key} must be"):
            DynamicsConfig(**{key: value})
    with pytest.raises(TypeError, match=r"^quad\.motor_tau must be"):
        DynamicsConfig(quad={"motor_tau": "0.05"})


def test_numpy_numbers_and_lists_are_accepted():
    import numpy as np

    gym.make_vec(
        "DiffAero/PositionControl-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        dt=np.float32(0.05),
        v_max_range=[4.0, np.float64(6.0)],
        dynamics_params={"drag": np.float64(0.4), "ema_factor": (np.float32(0.1), 0.2)},
    )
