"""Racing (SPEC.md 7.4): course definitions, the pass and collision tests, observations, rewards.

States are placed by hand on a batched env's core and the task's pure ``evaluate`` / ``observe``
/ ``privileged_state`` are called on them, so every expected value below is computed by hand.
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import DYNAMICS, POINT_MASS

from diffaero_envs.core.batched_env import BatchedEnv
from diffaero_envs.math.rotations import quat_from_euler_zyx, quat_from_yaw, quat_rotate_inverse
from diffaero_envs.scene.gates import figure_eight, gate_boxes, validate_gate_poses
from diffaero_envs.tasks.racing import Racing, RacingConfig

ENV_ID = "DiffAero/Racing-v0"
R, H = 1.5, 1.5
PI = math.pi
# The figure-eight of SPEC.md 7.4, copied independently of the package.
COURSE = [
    (R, -R, H, PI / 2),
    (0, 0, H, PI),
    (-R, R, H, PI / 2),
    (0, 2 * R, H, 0),
    (R, R, H, -PI / 2),
    (0, 0, H, -PI),
    (-R, -R, H, -PI / 2),
    (0, -2 * R, H, 0),
]
# Weights of SPEC.md 7.4 (an independent copy: the test must not import the task's table).
LOSS_WEIGHTS = {
    "point_mass": {"vel": 0.5, "jerk": 2e-6},
    "quadrotor": {"vel": 1.0, "jerk": 0.001, "pos": 3.0, "att": 0.1},
}
REWARD_WEIGHTS = {
    "point_mass": {"progress": 1.0, "coll": 10.0},
    "quadrotor": {"jerk": 0.1, "progress": 10.0, "coll": 10.0},
}


def make_core(dynamics: str = "pmc", num_envs: int = 1, **kwargs) -> BatchedEnv:
    """A core with the parity loss (the gate-frame objective: test_racing_objective.py)."""
    kwargs.setdefault("dtype", "float64")
    kwargs.setdefault("objective", "parity")
    return BatchedEnv(Racing, RacingConfig(num_envs=num_envs, dynamics=dynamics, seed=0, **kwargs))


def aim(core: BatchedEnv, target: int) -> None:
    """Make gate ``target`` every env's target gate (fresh task state)."""
    task, ts = core.task, core.task_state
    index = torch.full_like(ts.target, target)
    core.task_state = task.make_state(ts.course, index, ts.v_max)


def placed(core: BatchedEnv, position, velocity=(0.0, 0.0, 0.0), yaw: float = 0.0):
    """The core's state moved to ``position`` with ``velocity`` and a pure-yaw attitude."""
    kw = {"dtype": core.dtype}
    n = core.num_envs
    p = torch.tensor(position, **kw).expand(n, 1, 3).clone()
    v = torch.tensor(velocity, **kw).expand(n, 1, 3).clone()
    q = quat_from_yaw(torch.full((n, 1), yaw, **kw))
    return dataclasses.replace(core.state, position=p, velocity=v, quat=q)


def gate_point(gate: int, x: float, y: float = 0.0, z: float = 0.0) -> tuple[float, float, float]:
    """World position of the gate-frame point ``(x, y, z)`` of a figure-eight gate."""
    gx, gy, gz, yaw = COURSE[gate]
    c, s = math.cos(yaw), math.sin(yaw)
    return (gx + c * x - s * y, gy + s * x + c * y, gz + z)


def move(core: BatchedEnv, before, after, step: int = 1):
    """Evaluate one step from ``before`` to ``after`` (positions) on the current task state."""
    count = torch.full((core.num_envs,), step, dtype=torch.long)
    return core.task.evaluate(placed(core, before), placed(core, after), core.task_state, count)


# ----------------------------------------------------------------------------------------------
# course definitions
# ----------------------------------------------------------------------------------------------
def test_default_course_is_the_figure_eight():
    np.testing.assert_allclose(np.array(figure_eight()), np.array(COURSE), atol=1e-12)
    assert RacingConfig().gates == validate_gate_poses(COURSE)
    assert make_core().task.n_gates == 8


@pytest.mark.parametrize(
    ("gates", "exc", "match"),
    [
        ([], ValueError, "at least two gates, got 0"),
        ([(0, 0, 1.5, 0)], ValueError, "at least two gates, got 1"),
        ([(0, 0, 1.5, 0), (1, 0, float("nan"), 0)], ValueError, "gate 1 has a non-finite"),
        ([(0, 0, 1.5, 0), (1, 0, 1.5, float("inf"))], ValueError, "gate 1 has a non-finite"),
        ([(0, 0, 1.5, 0), (1, 0, 1.5)], ValueError, "gate 1 must have 4 values"),
        ([(0, 0, 1.5, 0), ("a", 0, 1.5, 0)], TypeError, "gate 1 must be"),
        ("figure8", TypeError, "sequence of \\(x, y, z, yaw\\)"),
        (3.0, TypeError, "sequence of \\(x, y, z, yaw\\)"),
        ([(0, 0, 1.5, 0), (5.2, 0, 1.5, 0)], ValueError, "gate 1 at .* outside the arena"),
        ([(0, 0, 1.5, 0), (4.5, 0, 1.5, PI)], ValueError, "start point of gate 1"),
        ([(0, 0, 1.5, 0), (1, 0, 8.0, 0)], ValueError, "ceiling"),
    ],
)
def test_bad_course_definitions_raise_clear_errors(gates, exc, match):
    with pytest.raises(exc, match=match):
        RacingConfig(gates=gates)
    if not isinstance(gates, str):
        with pytest.raises(exc, match=match):
            gym.make(ENV_ID, gates=gates)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"observation": "rgb"}, "observation must be one of"),
        ({"obs_frame": "world"}, "obs_frame does not apply"),
        ({"opening": 0.0}, "opening"),
        ({"gate_pos_jitter": -1.0}, "gate_pos_jitter"),
        ({"random_course": True, "gate_pos_jitter": 2.0}, "jitter 2.0 m"),
        ({"v_max_range": (5.0, 1.0)}, "v_max_range"),
    ],
)
def test_bad_options_raise(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        RacingConfig(**kwargs)


def test_custom_course_from_an_array():
    gates = np.array([(-2.0, 0.0, 1.0, 0.0), (2.0, 0.0, 2.0, PI)])
    core = make_core(num_envs=64, gates=gates)
    assert core.task.n_gates == 2
    ts = core.task_state
    # Target drawn from both gates; the start is 1 m before the target on its axis.
    assert set(ts.target[:, 0].tolist()) == {0, 1}
    start = core.state.position[:, 0]
    gx = torch.where(ts.target[:, 0] == 0, -2.0, 2.0).double()
    np.testing.assert_allclose(start[:, 0], gx - torch.where(gx < 0, 1.0, -1.0), atol=1e-12)
    # The next gate of the last is the first (closed course).
    obs = core.get_obs()
    expected = torch.tensor([[4.0, 0.0, 1.0]]).expand(64, 3)
    np.testing.assert_allclose(obs[:, 9:12].abs(), expected, atol=1e-12)


def test_random_course_jitters_every_gate_within_bounds():
    core = make_core(num_envs=32, random_course=True, gate_pos_jitter=0.25, gate_yaw_jitter_deg=10)
    course = core.task_state.course  # [N, G, 9]
    base = torch.tensor(COURSE, dtype=torch.float64)
    offset = course[..., :3] - base[:, :3]
    assert offset.abs().max() <= 0.25 and offset.abs().max() > 0.2
    yaw = torch.atan2(course[..., 4], course[..., 3])
    dyaw = torch.remainder(yaw - base[:, 3] + PI, 2 * PI) - PI
    assert dyaw.abs().max() <= math.radians(10) + 1e-9
    assert not torch.equal(course[0], course[1])  # per-env courses
    again = make_core(num_envs=32, random_course=True, gate_pos_jitter=0.25, gate_yaw_jitter_deg=10)
    assert torch.equal(again.task_state.course, course)  # seeded


def test_gate_boxes_trace_the_diamond_opening():
    pos = torch.tensor([[1.0, -2.0, 1.5]], dtype=torch.float64)
    yaw = torch.tensor([0.7], dtype=torch.float64)
    centre, size, rpy = gate_boxes(pos, yaw, 1.5)
    assert centre.shape == size.shape == rpy.shape == (4, 3)
    np.testing.assert_allclose(size[0], [0.1, 1.5 * math.sqrt(2) + 0.1, 0.1])
    q = quat_from_euler_zyx(rpy)
    c, s = math.cos(0.7), math.sin(0.7)
    for k, (sy, sz) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]):
        # In the gate frame the bar centre is (0, σy, σz)·0.78536 ...
        ly, lz = sy * 0.785355339, sz * 0.785355339
        world = pos[0] + torch.tensor([-s * ly, c * ly, lz], dtype=torch.float64)
        np.testing.assert_allclose(centre[k], world, atol=1e-8)
        # ... and the opening's edge (its end points and midpoint) lies on the bar's inner face.
        for a, b in [(1.5, 0.0), (0.0, 1.5), (0.75, 0.75)]:
            edge = torch.tensor([0.0, sy * a, sz * b], dtype=torch.float64)
            edge_w = pos[0] + torch.tensor(
                [-s * edge[1], c * edge[1], edge[2]], dtype=torch.float64
            )
            inner = quat_rotate_inverse(q[k], edge_w - centre[k])
            assert abs(abs(inner[2]) - 0.05) < 1e-8 and abs(inner[0]) < 1e-12
            assert abs(inner[1]) <= 0.75 * math.sqrt(2) + 1e-8


# ----------------------------------------------------------------------------------------------
# pass and collision tests
# ----------------------------------------------------------------------------------------------
def test_pass_counts_exactly_once_and_the_next_gate_becomes_the_target():
    core = make_core()
    aim(core, 2)
    out = move(core, gate_point(2, -0.1, 0.3, 0.2), gate_point(2, 0.1, 0.3, 0.2))
    ts = out.task_state
    assert ts.target.item() == 3 and ts.n_passed.item() == 1
    assert not out.terminated.item() and out.reward_terms["coll"].item() == 0
    # Moving on beyond the gate, back through it (backwards) and forward again: no more counts,
    # because gate 2 is no longer the target.
    core.task_state = ts
    for before, after in [
        (gate_point(2, 0.1, 0.3, 0.2), gate_point(2, 0.5, 0.3, 0.2)),
        (gate_point(2, 0.5, 0.3, 0.2), gate_point(2, -0.2, 0.3, 0.2)),
        (gate_point(2, -0.2, 0.3, 0.2), gate_point(2, 0.2, 0.3, 0.2)),
    ]:
        out = move(core, before, after)
        assert out.task_state.target.item() == 3 and out.task_state.n_passed.item() == 1
        assert not out.terminated.item()
        core.task_state = out.task_state
    # The next target's rows: gate 3 and the two after it.
    ahead = core.task_state.ahead[0, 0]  # [9 fields, 3 gates]
    np.testing.assert_allclose(ahead[:3].T, torch.tensor(COURSE)[[3, 4, 5], :3], atol=1e-12)


def test_target_wraps_from_the_last_gate_to_the_first():
    core = make_core()
    aim(core, 7)
    out = move(core, gate_point(7, -0.05), gate_point(7, 0.05))
    assert out.task_state.target.item() == 0 and out.task_state.n_passed.item() == 1


@pytest.mark.parametrize(
    ("y", "z", "passes"),
    [
        (0.0, 0.0, True),
        (1.4, 0.0, True),
        (0.0, -1.4, True),
        (0.7, 0.7, True),
        (-0.74, 0.74, True),
        (0.8, 0.8, False),  # inside the bounding square, outside the L1 diamond
        (1.0, -0.6, False),
        (1.6, 0.0, False),
        (0.0, 3.0, False),
        (4.0, 0.0, False),  # far beside the gate, in its plane: still a gate collision (parity)
    ],
)
def test_crossing_outside_the_opening_is_a_collision(y, z, passes):
    core = make_core()
    aim(core, 1)
    out = move(core, gate_point(1, -0.2, y, z), gate_point(1, 0.1, y, z))
    assert out.task_state.n_passed.item() == int(passes)
    assert out.task_state.target.item() == (2 if passes else 1)
    assert out.terminated.item() is (not passes)
    assert out.reward_terms["coll"].item() == float(not passes)
    assert not out.truncated.item()


@pytest.mark.parametrize("y", [0.0, 3.0])
def test_crossing_backwards_counts_for_nothing(y):
    core = make_core()
    aim(core, 4)
    out = move(core, gate_point(4, 0.2, y), gate_point(4, -0.2, y))
    assert out.task_state.target.item() == 4 and out.task_state.n_passed.item() == 0
    assert not out.terminated.item() and out.reward_terms["coll"].item() == 0


def test_no_crossing_no_event():
    core = make_core()
    aim(core, 0)
    for before, after in [((-0.5,), (-0.1,)), ((0.1,), (0.5,)), ((-0.3,), (0.0,))]:
        out = move(core, gate_point(0, *before), gate_point(0, *after))
        assert out.task_state.n_passed.item() == 0 and not out.terminated.item()


def test_pass_and_collision_are_per_env():
    core = make_core(num_envs=3)
    aim(core, 5)
    lateral = torch.tensor([[0.0], [1.0], [2.0]], dtype=torch.float64)
    c, s = math.cos(COURSE[5][3]), math.sin(COURSE[5][3])
    g = torch.tensor(COURSE[5][:3], dtype=torch.float64)

    def at(x):
        return (g + torch.cat([c * x - s * lateral, s * x + c * lateral, 0 * lateral], -1))[:, None]

    prev = dataclasses.replace(core.state, position=at(-0.1))
    post = dataclasses.replace(core.state, position=at(0.1))
    out = core.task.evaluate(prev, post, core.task_state, torch.ones(3, dtype=torch.long))
    assert out.task_state.n_passed[:, 0].tolist() == [1, 1, 0]
    assert out.task_state.target[:, 0].tolist() == [6, 6, 5]
    assert out.terminated.tolist() == [False, False, True]


# ----------------------------------------------------------------------------------------------
# observations at known poses
# ----------------------------------------------------------------------------------------------
def test_observation_at_a_known_pose():
    core = make_core()
    aim(core, 1)  # gate (0, 0, 1.5), yaw π; next gate (−1.5, 1.5, 1.5), yaw π/2
    state = placed(core, (1.0, 0.5, 1.0), velocity=(1.0, 2.0, 3.0), yaw=math.radians(30))
    obs = core.task.observe(state, core.task_state, None)[0, 0]
    # R_wg = RotZ(π)ᵀ flips x and y: g − p = (−1, −0.5, 0.5) -> (1, 0.5, 0.5); v -> (−1, −2, 3);
    # yaw 30° − 180° = −150°; next gate offset (−1.5, 1.5, 0) -> (1.5, −1.5, 0); π/2 − π.
    expected = [1, 0.5, 0.5, -1, -2, 3, 0, 0, math.radians(-150), 1.5, -1.5, 0, -PI / 2]
    np.testing.assert_allclose(obs, expected, atol=1e-12)


def test_observation_rpy_is_relative_to_the_gate():
    core = make_core()
    aim(core, 0)  # yaw π/2
    rpy = torch.tensor([0.3, -0.2, 2.0], dtype=torch.float64)
    state = dataclasses.replace(
        placed(core, (0.0, 0.0, 0.0)), quat=quat_from_euler_zyx(rpy).view(1, 1, 4)
    )
    obs = core.task.observe(state, core.task_state, None)[0, 0]
    np.testing.assert_allclose(obs[6:9], [0.3, -0.2, 2.0 - PI / 2], atol=1e-12)
    # next gate: gate 1 (0, 0) from gate 0 (1.5, −1.5) with yaw π/2: world (−1.5, 1.5, 0)
    # -> gate frame (1.5, 1.5, 0); yaw π − π/2.
    np.testing.assert_allclose(obs[9:], [1.5, 1.5, 0.0, PI / 2], atol=1e-12)


def test_privileged_state_at_a_known_pose():
    core = make_core()
    aim(core, 3)  # gates 3 (0, 3), yaw 0; 4 (1.5, 1.5), yaw −π/2; 5 (0, 0), yaw −π
    state = placed(core, (0.5, 1.0, 2.0), velocity=(1.0, -1.0, 0.5), yaw=0.25)
    priv = core.task.privileged_state(state, core.task_state)[0]
    assert priv.shape == (34,)
    q = [math.cos(0.125), 0, 0, math.sin(0.125)]
    gate3 = [-0.5, 2.0, -0.5, 1.0, -1.0, 0.5, 0, 0, 0.25]
    # RotZ(−π/2)ᵀ = RotZ(π/2): (x, y) -> (−y, x)
    gate4 = [-0.5, 1.0, -0.5, 1.0, 1.0, 0.5, 0, 0, 0.25 + PI / 2]
    gate5 = [0.5, 1.0, -0.5, -1.0, 1.0, 0.5, 0, 0, 0.25 + PI - 2 * PI]
    np.testing.assert_allclose(priv, [1.0, -1.0, 0.5, *q, *gate3, *gate4, *gate5], atol=1e-12)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_reset_starts_one_metre_before_the_target_in_hover(dynamics):
    core = make_core(dynamics, num_envs=16)
    ts = core.task_state
    target = ts.target[:, 0]
    assert len(set(target.tolist())) >= 5  # drawn from the whole course
    course = torch.tensor(COURSE, dtype=torch.float64)[target]
    g, yaw = course[:, :3], course[:, 3]
    start = g - torch.stack([yaw.cos(), yaw.sin(), 0 * yaw], -1)
    np.testing.assert_allclose(core.state.position[:, 0], start, atol=1e-12)
    assert torch.all(core.state.velocity == 0)
    obs = core.get_obs()
    np.testing.assert_allclose(obs[:, :3], torch.tensor([[1.0, 0, 0]]).expand(16, 3), atol=1e-12)
    assert torch.all((ts.v_max >= 5) & (ts.v_max <= 10))
    assert core.max_steps == 1200


# ----------------------------------------------------------------------------------------------
# termination, truncation, rewards
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("position", "truncated"),
    [
        ((5.1, 0.0, 1.5), True),
        ((0.0, -5.1, 1.5), True),
        ((0.0, 0.0, 7.1), True),
        ((4.9, 4.9, 6.9), False),
        ((0.0, 0.0, -50.0), False),  # no floor (parity)
    ],
)
def test_out_of_bounds_truncates(position, truncated):
    core = make_core()
    aim(core, 0)
    out = move(core, position, position)
    assert out.truncated.item() is truncated
    assert not out.terminated.item() and not out.success.item()


def test_time_limit_truncates_and_success_needs_a_lap():
    core = make_core()
    aim(core, 0)
    far = gate_point(0, -0.5)
    out = move(core, far, far, step=1200)
    # Reaching the time limit without a lap (a hover) is no success.
    assert out.truncated.item() and not out.success.item() and not out.terminated.item()
    out = move(core, far, far, step=1199)
    assert not out.truncated.item()
    # A collision on the last step terminates: no truncation, no success.
    out = move(core, gate_point(0, -0.1, 2.0), gate_point(0, 0.1, 2.0), step=1200)
    assert out.terminated.item() and not out.truncated.item() and not out.success.item()


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_rewards_are_the_weighted_terms(dynamics):
    fam = "point_mass" if dynamics in POINT_MASS else "quadrotor"
    core = make_core(dynamics, num_envs=4)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        action = 2 * torch.rand((4, core.action_dim), generator=gen, dtype=torch.float64) - 1
        _, reward, _, _, info = core.step(action)
    terms, dterms = info["reward_terms"], info["diff_reward_terms"]
    expected_keys = {"vel", "jerk", "progress", "coll"} | (
        set() if fam == "point_mass" else {"pos", "att"}
    )
    assert set(terms) == set(dterms) == expected_keys
    expected_reward = -sum(w * terms[k] for k, w in REWARD_WEIGHTS[fam].items())
    expected_loss = sum(w * dterms[k] for k, w in LOSS_WEIGHTS[fam].items())
    np.testing.assert_allclose(reward, expected_reward, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(-info["diff_reward"], expected_loss, rtol=1e-12, atol=1e-12)


def test_progress_is_the_change_of_distance_to_the_new_target():
    core = make_core()
    aim(core, 0)
    out = move(core, gate_point(0, -0.9), gate_point(0, -0.4))
    np.testing.assert_allclose(out.reward_terms["progress"].item(), -0.5, atol=1e-12)
    np.testing.assert_allclose(out.reward.item(), 0.5, atol=1e-12)  # point mass: r = −prog
    # On a pass the progress is measured to the new target (gate 1) from both positions.
    before, after = gate_point(0, -0.1), gate_point(0, 0.1)
    out = move(core, before, after)
    g1 = np.array(COURSE[1][:3])
    expected = np.linalg.norm(np.array(after) - g1) - np.linalg.norm(np.array(before) - g1)
    np.testing.assert_allclose(out.reward_terms["progress"].item(), expected, atol=1e-12)
    # A collision costs 10.
    out = move(core, gate_point(0, -0.1, 2.0), gate_point(0, 0.1, 2.0))
    np.testing.assert_allclose(out.reward.item(), -out.reward_terms["progress"].item() - 10.0)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_loss_and_observation_carry_the_graph(dynamics):
    core = make_core(dynamics, num_envs=2)
    action = torch.zeros((2, core.action_dim), dtype=torch.float64, requires_grad=True)
    _, reward, _, _, info = core.step(action)
    assert not reward.requires_grad
    (grad,) = torch.autograd.grad(info["diff_reward"].sum(), action, retain_graph=True)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    final = info["final_obs"]
    assert final.requires_grad and info["final_state"].requires_grad
    (gp,) = torch.autograd.grad(final[:, :6].sum(), action, retain_graph=True)  # pos_g, vel_g
    assert gp.abs().sum() > 0
    gnext = torch.autograd.grad(final[:, 9:].sum(), action, allow_unused=True)[0]
    assert gnext is None or gnext.abs().sum() == 0  # the course carries no graph


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_reward_term_values(dynamics):
    """Each term recomputed from the post-step state (SPEC.md 7.1, 7.4): vel toward the target
    gate (ē for point masses, v for quads), progress ‖p − g‖ − ‖p⁻ − g‖, jerk, pos, att."""
    core = make_core(dynamics, num_envs=6)
    gen = torch.Generator().manual_seed(1)
    for _ in range(3):
        before = core.state.position[:, 0].clone()
        yaw_before = core.state.yaw_cos_sin()
        action = 2 * torch.rand((6, core.action_dim), generator=gen, dtype=torch.float64) - 1
        _, _, terminated, truncated, info = core.step(action)
    assert not (terminated | truncated).any()
    s, ts = core.state, core.task_state
    gate = torch.tensor(COURSE, dtype=torch.float64)[ts.target[:, 0], :3]
    p, v = s.position[:, 0], s.velocity[:, 0]
    delta = gate - p
    dist = delta.norm(dim=-1)
    tvel = delta / torch.clamp(dist / ts.v_max[:, 0], min=1.0).unsqueeze(-1)
    ebar = s.vel_ema[:, 0] if dynamics in POINT_MASS else v
    err = (ebar - tvel).norm(dim=-1)
    want = {
        "vel": torch.where(err < 1, 0.5 * err**2, err - 0.5),
        "progress": dist - (gate - before).norm(dim=-1),
        "coll": torch.zeros(6, dtype=torch.float64),
    }
    if dynamics in POINT_MASS:
        lo, hi = core.action_low[:, 0], core.action_high[:, 0]
        u = lo + (hi - lo) * (action + 1) / 2  # local action frame, yaw frozen at the step start
        c, sn = (x[:, 0] for x in yaw_before)
        u_w = torch.stack([c * u[:, 0] - sn * u[:, 1], sn * u[:, 0] + c * u[:, 1], u[:, 2]], -1)
        want["jerk"] = ((u_w - s.thrust_acc[:, 0]) ** 2).sum(-1)
    else:
        w, x, y, z = s.quat[:, 0].unbind(-1)
        roll = torch.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = torch.asin(2 * (w * y - z * x))
        want["jerk"] = s.body_rate[:, 0].norm(dim=-1)
        want["pos"] = 1 - torch.exp(-dist)
        want["att"] = roll**2 + pitch**2
    assert set(info["reward_terms"]) == set(want)
    for name, value in want.items():
        np.testing.assert_allclose(info["reward_terms"][name], value, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(
            info["diff_reward_terms"][name], value, rtol=1e-9, atol=1e-12, err_msg=name
        )
