"""Racing's gate-frame objective, RL reward, laps and success (SPEC.md 7.4).

Each term's closed form is checked at hand-computed points, and the sign of its gradient where
it steers (a lateral offset toward the centre, the velocity toward the gate normal, the drone
toward the next gate); the states are placed by hand as in ``test_racing.py``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from test_racing import COURSE, gate_point, make_core, placed

from diffaero_envs.tasks.racing import (
    align_term,
    crossing_weight,
    handover_term,
    margin_term,
    perception_term,
)

# objective="gates" weights of SPEC.md 7.4 (an independent copy of the task's table).
GATES_LOSS = {
    "point_mass": {
        "vel": 0.5,
        "jerk": 2e-6,
        "progress": 1.0,
        "margin": 2.0,
        "align": 0.5,
        "handover": 0.5,
    },
    "quadrotor": {
        "vel": 1.0,
        "jerk": 0.001,
        "pos": 3.0,
        "att": 0.1,
        "progress": 1.0,
        "margin": 2.0,
        "align": 0.5,
        "handover": 0.5,
    },
}
RL_WEIGHTS = {"progress": 1.0, "perc": 0.02, "jerk": 1e-4, "crash": 5.0}  # point masses
F64 = {"dtype": torch.float64}


def gates_core(**kwargs):
    kwargs.setdefault("objective", "gates")
    return make_core(**kwargs)


def step_from(core, before, after, velocity=(0.0, 0.0, 0.0), step=1, grad=False):
    """``evaluate`` of a step from ``before`` to ``after``; ``after`` and ``velocity`` as leaves."""
    state = placed(core, after, velocity)
    p = state.position.clone().requires_grad_(grad)
    v = state.velocity.clone().requires_grad_(grad)
    state = dataclasses.replace(state, position=p, velocity=v)
    count = torch.full((core.num_envs,), step, dtype=torch.long)
    out = core.task.evaluate(placed(core, before), state, core.task_state, count)
    return out, p, v


def aim_with(core, target: int, n_passed: int = 0) -> None:
    task, ts = core.task, core.task_state
    fresh = task.make_state(ts.course, torch.full_like(ts.target, target), ts.v_max)
    core.task_state = dataclasses.replace(fresh, n_passed=torch.full_like(ts.target, n_passed))


# ----------------------------------------------------------------------------------------------
# closed forms of the terms
# ----------------------------------------------------------------------------------------------
def test_crossing_weight_is_one_on_the_plane_and_one_over_e_at_sigma():
    x = torch.tensor([0.0, 0.5, -0.5, 2.0], **F64)
    want = [1.0, math.exp(-1.0), math.exp(-1.0), math.exp(-16.0)]
    np.testing.assert_allclose(crossing_weight(x, 0.5), want, rtol=1e-12)


def test_margin_value_and_gradient_point_back_to_the_centre():
    y = torch.tensor([0.6, -0.6, 0.2], requires_grad=True, **F64)
    z = torch.tensor([0.3, 0.3, 0.1], requires_grad=True, **F64)
    weight = torch.tensor([1.0, 0.5, 1.0], **F64)
    value = margin_term(y, z, weight, opening=1.5, start=0.5)
    # m = 0.9 / 1.5 = 0.6: excess 0.1, squared 0.01; inside m₀ (m = 0.2): zero.
    np.testing.assert_allclose(value.detach(), [0.01, 0.005, 0.0], rtol=1e-12, atol=1e-15)
    gy, gz = torch.autograd.grad(value.sum(), (y, z))
    # d/dy = w·2·excess·sign(y)/opening: descent moves y and z toward 0.
    np.testing.assert_allclose(gy, [0.2 / 1.5, -0.1 / 1.5, 0.0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(gz, [0.2 / 1.5, 0.1 / 1.5, 0.0], rtol=1e-12, atol=1e-15)


def test_align_is_the_speed_off_the_normal_and_its_gradient_turns_toward_it():
    vel = torch.tensor(
        [[3.0, 4.0, 0.0], [2.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], requires_grad=True, **F64
    )
    value = align_term(vel.unbind(-1), torch.ones(3, **F64))
    np.testing.assert_allclose(value.detach(), [2.0, 0.0, 2.0], rtol=1e-12, atol=1e-12)
    (grad,) = torch.autograd.grad(value.sum(), vel)
    # v/‖v‖ − e_x: more normal speed lowers it, lateral speed raises it.
    np.testing.assert_allclose(grad[0], [-0.4, 0.8, 0.0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(grad[1], [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(grad[2], [-2.0, 0.0, 0.0], rtol=1e-12)


def test_handover_is_weighted_progress_to_the_next_gate():
    nxt = torch.tensor([2.0, 3.0], requires_grad=True, **F64)
    value = handover_term(nxt, torch.tensor([2.5, 2.5], **F64), torch.tensor([0.5, 0.0], **F64))
    np.testing.assert_allclose(value.detach(), [-0.25, 0.0], atol=1e-15)
    (grad,) = torch.autograd.grad(value.sum(), nxt)
    np.testing.assert_allclose(grad, [0.5, 0.0])


def test_perception_term_is_minus_one_facing_the_gate():
    yaw = torch.tensor([0.0, math.pi / 2, 0.3], **F64)
    quat = torch.stack([torch.cos(yaw / 2), 0 * yaw, 0 * yaw, torch.sin(yaw / 2)], -1)
    to_gate = torch.tensor([[2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.0, 0.0]], **F64)
    want = [-1.0, -math.exp(-10.0 * (math.pi / 2) ** 4), -math.exp(-10.0 * 0.3**4)]
    np.testing.assert_allclose(perception_term(quat, to_gate), want, rtol=1e-9, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# the terms inside the task, gradients through the state
# ----------------------------------------------------------------------------------------------
def test_gate_terms_at_a_known_pose_and_their_gradient_signs():
    core = gates_core()
    aim_with(core, 0)
    # 0.1 m before gate 0 (pass direction +y), 0.6 m to its side (gate y = world −x) and 0.3 up.
    before, after = gate_point(0, -0.3, 0.6, 0.3), gate_point(0, -0.1, 0.6, 0.3)
    velocity = (-1.0, 3.0, 0.0)  # world: 3 m/s along the normal, 1 m/s along gate y
    out, p, v = step_from(core, before, after, velocity, grad=True)
    terms = out.loss_terms
    weight = math.exp(-((0.1 / 0.5) ** 2))
    np.testing.assert_allclose(terms["margin"].item(), weight * 0.01, rtol=1e-9)
    np.testing.assert_allclose(terms["align"].item(), weight * (math.sqrt(10.0) - 3.0), rtol=1e-9)
    g_next = np.array(COURSE[1][:3])
    want = np.linalg.norm(np.array(after) - g_next) - np.linalg.norm(np.array(before) - g_next)
    np.testing.assert_allclose(terms["handover"].item(), weight * want, rtol=1e-9)
    # margin: the gradient in p points away from the centre line (descent: back to it). The
    # gate's y axis is world −x, so a positive y_g offset is a negative world x.
    (gp,) = torch.autograd.grad(terms["margin"].sum(), p, retain_graph=True)
    assert gp[0, 0, 0] < 0 and gp[0, 0, 2] > 0 and abs(gp[0, 0, 1]) < 1e-12  # plane weight sg
    # align: the lateral speed (world −x) grows it, the normal speed (world +y) shrinks it.
    (gv,) = torch.autograd.grad(terms["align"].sum(), v, retain_graph=True)
    assert gv[0, 0, 0] < 0 and gv[0, 0, 1] < 0
    # handover: descent moves p toward gate 1 at (0, 0, 1.5).
    (gh,) = torch.autograd.grad(terms["handover"].sum(), p)
    direction = torch.as_tensor(g_next - np.array(after))
    assert float((gh[0, 0] * direction).sum()) < 0


def test_gate_terms_vanish_far_from_the_plane_and_outside_the_opening():
    core = gates_core()
    aim_with(core, 0)
    out, _, _ = step_from(core, gate_point(0, -3.2, 0.9, 0.3), gate_point(0, -3.0, 0.9, 0.3))
    assert out.loss_terms["margin"].item() < 1e-15  # weight exp(−36)
    core = gates_core()
    aim_with(core, 0)
    out, _, _ = step_from(core, gate_point(0, -0.3, 1.2, 0.6), gate_point(0, -0.1, 1.2, 0.6))
    assert out.loss_terms["handover"].item() == 0  # outside the opening: no hand-over yet
    assert out.loss_terms["margin"].item() > 0


@pytest.mark.parametrize("dynamics", ["pmc", "quad"])
def test_gates_loss_is_the_weighted_terms(dynamics):
    fam = "point_mass" if dynamics == "pmc" else "quadrotor"
    core = gates_core(dynamics=dynamics, num_envs=4)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        action = 2 * torch.rand((4, core.action_dim), generator=gen, **F64) - 1
        _, _, _, _, info = core.step(action)
    dterms = info["diff_reward_terms"]
    assert set(dterms) == set(GATES_LOSS[fam]) | {"coll"}
    expected = sum(w * dterms[k] for k, w in GATES_LOSS[fam].items())
    np.testing.assert_allclose(-info["diff_reward"], expected, rtol=1e-12, atol=1e-12)


def test_parity_objective_keeps_the_original_terms():
    core = make_core(objective="parity")
    assert set(core.task.loss_weights) == {"vel", "jerk", "progress"}


def test_rl_reward_is_kaufmanns_progress_reward():
    core = gates_core(rewards={"preset": "rl"})
    aim_with(core, 0)
    before, after = gate_point(0, -0.9), gate_point(0, -0.4)
    out, _, _ = step_from(core, before, after)
    t = out.reward_terms
    np.testing.assert_allclose(t["progress"].item(), -0.5, atol=1e-12)
    assert t["crash"].item() == 0 and -1.0 <= t["perc"].item() <= 0.0
    want = -sum(w * t[k] for k, w in RL_WEIGHTS.items())
    np.testing.assert_allclose(out.reward, want, rtol=1e-12, atol=1e-12)
    # A gate collision, or leaving the arena, costs the crash penalty 5.
    out, _, _ = step_from(core, gate_point(0, -0.1, 2.0), gate_point(0, 0.1, 2.0))
    assert out.reward_terms["crash"].item() == 1 and out.terminated.item()
    out, _, _ = step_from(core, (5.05, 0.0, 1.5), (5.1, 0.0, 1.5))
    assert out.reward_terms["crash"].item() == 1 and out.truncated.item()
    assert out.reward.item() < -4.9


# ----------------------------------------------------------------------------------------------
# laps and success
# ----------------------------------------------------------------------------------------------
def test_lap_times_first_and_best():
    core = gates_core()
    task = core.task
    aim_with(core, 0, n_passed=7)
    ts = core.task_state
    # The 8th pass at step 300 ends lap 1 (10 s) ...
    after = dataclasses.replace(ts, n_passed=ts.n_passed + 1)
    ts1, laps = task.lap_update(ts, after, torch.tensor([300]))
    assert laps.tolist() == [1]
    assert ts1.lap_time.tolist() == [10.0] and ts1.best_lap.tolist() == [10.0]
    # ... the 16th at step 510 ends lap 2 (7 s): the best lap, the first stays.
    ts15 = dataclasses.replace(ts1, n_passed=ts1.n_passed + 7)
    ts2, laps = task.lap_update(
        ts15, dataclasses.replace(ts15, n_passed=ts15.n_passed + 1), torch.tensor([510])
    )
    assert laps.tolist() == [2]
    np.testing.assert_allclose(ts2.lap_time, [10.0])
    np.testing.assert_allclose(ts2.best_lap, [7.0], rtol=1e-12)
    np.testing.assert_allclose(ts2.lap_end, [17.0], rtol=1e-12)


def test_success_needs_a_lap_and_finish_laps_ends_the_episode():
    far = gate_point(0, -0.5)
    core = gates_core()
    aim_with(core, 0, n_passed=8)  # one lap flown already
    out, _, _ = step_from(core, far, far, step=1200)
    assert out.truncated.item() and out.success.item()
    out, _, _ = step_from(core, far, far, step=600)
    assert not out.truncated.item() and not out.success.item()  # not over yet
    # A crash after the lap ends the episode; the lap still counts.
    out, _, _ = step_from(core, gate_point(0, -0.1, 2.0), gate_point(0, 0.1, 2.0), step=600)
    assert out.terminated.item() and out.success.item()
    # finish_laps=1: the pass that completes the lap truncates with success.
    core = gates_core(finish_laps=1)
    aim_with(core, 0, n_passed=7)
    out, _, _ = step_from(core, gate_point(0, -0.1), gate_point(0, 0.1), step=250)
    assert out.truncated.item() and out.success.item() and not out.terminated.item()
    assert out.episode_stats["laps"].tolist() == [1]
    np.testing.assert_allclose(out.episode_stats["lap_time"], [250 / 30], rtol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"objective": "fast"}, "objective"),
        ({"finish_laps": -1}, "finish_laps"),
        ({"margin_start": 1.0}, "margin_start"),
        ({"crossing_width": 0.0}, "crossing_width"),
    ],
)
def test_bad_objective_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_core(**kwargs)
