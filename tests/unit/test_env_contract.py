"""The step contract of the batched env (DESIGN.md section 4, SPEC.md sections 6, 7.1, 7.2, 12.12).

Info keys and shapes, termination vs truncation, the time limit, free fall, arrival, episode
statistics, the gradient channels, clipping, disabled autoreset with masked resets.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import (
    DYNAMICS,
    POINT_MASS,
    flatten_snapshot,
    hover_physical,
    make_vec,
    normalized,
    random_actions,
)

N = 8
DT = 1.0 / 30.0

# Weights of SPEC.md 7.2 (an independent copy: the test must not import the task's table).
LOSS_WEIGHTS = {
    "point_mass": {"vel": 1.0, "jerk": 0.01, "pos": 0.1},
    "quadrotor": {"vel": 1.0, "jerk": 0.001, "pos": 3.0, "att": 0.1},
}
REWARD_WEIGHTS = {
    "point_mass": {"vel": 0.5, "jerk": 0.01, "pos": 0.1},
    "quadrotor": {"vel": 1.0, "jerk": 0.001, "pos": 3.0, "att": 0.1},
}


def family(dynamics: str) -> str:
    return "point_mass" if dynamics in POINT_MASS else "quadrotor"


def obs_dim(dynamics: str, obs_frame: str = "local") -> int:
    return 9 if (dynamics in POINT_MASS and obs_frame == "local") else 10


def zero_physical(env) -> torch.Tensor:
    """Zero physical action: no thrust (and zero body rates for the quadrotor family)."""
    return torch.zeros(env.action_space.shape, dtype=env.dtype)


def place_at_target(env) -> None:
    """Move every drone onto its target (hover state otherwise unchanged)."""
    core = env.core
    core.state = dataclasses.replace(core.state, position=core.task_state.target.clone())


# ----------------------------------------------------------------------------------------------
# keys, shapes, dtypes (SPEC.md section 6 table)
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_info_keys_and_shapes(dynamics, generator):
    env = make_vec(dynamics, num_envs=N, seed=0)
    obs, info = env.reset(seed=0)
    d = obs_dim(dynamics)
    assert obs.shape == (N, d) and obs.dtype == torch.float32
    assert set(info) == {"state"} and info["state"].shape == (N, 13)
    obs, reward, terminated, truncated, info = env.step(random_actions(env, generator))
    assert obs.shape == (N, d)
    assert reward.shape == (N,) and reward.dtype == torch.float32
    assert terminated.shape == truncated.shape == (N,)
    assert terminated.dtype == truncated.dtype == torch.bool
    expected = {
        "diff_reward",
        "state",
        "success",
        "reward_terms",
        "diff_reward_terms",
        "final_obs",
        "_final_obs",
        "final_state",
        "episode_stats",
        "_episode_stats",
        "final_info",
        "_final_info",
        "reset_mask",
    }
    assert expected <= set(info)
    assert info["diff_reward"].shape == (N,)
    assert info["state"].shape == info["final_state"].shape == (N, 13)
    assert info["final_obs"].shape == (N, d)
    for key in ("_final_obs", "_episode_stats", "_final_info", "reset_mask", "success"):
        assert info[key].shape == (N,) and info[key].dtype == torch.bool, key
    assert set(info["episode_stats"]) >= {"return", "length", "success"}
    for value in info["episode_stats"].values():
        assert value.shape == (N,)
    term_names = set(LOSS_WEIGHTS[family(dynamics)])
    assert set(info["reward_terms"]) == set(info["diff_reward_terms"]) == term_names
    for terms in (info["reward_terms"], info["diff_reward_terms"]):
        for name, value in terms.items():
            assert value.shape == (N,) and not value.requires_grad, name
    # The env spaces describe what it returns.
    assert env.single_observation_space.shape == (d,)
    assert env.single_action_space.shape == (4 if family(dynamics) == "quadrotor" else 3,)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_rewards_are_the_weighted_terms(dynamics, generator):
    env = make_vec(dynamics, num_envs=N, seed=1)
    env.reset(seed=1)
    for _ in range(3):
        _, reward, _, _, info = env.step(random_actions(env, generator, -0.5, 0.5))
    fam = family(dynamics)
    expect_r = 1.0 - sum(w * info["reward_terms"][k] for k, w in REWARD_WEIGHTS[fam].items())
    expect_l = sum(w * info["diff_reward_terms"][k] for k, w in LOSS_WEIGHTS[fam].items())
    torch.testing.assert_close(reward, expect_r)
    torch.testing.assert_close(info["diff_reward"], -expect_l)


# ----------------------------------------------------------------------------------------------
# termination, truncation, time limit
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_time_limit_truncates_at_exactly_max_steps(dynamics):
    env = make_vec(dynamics, num_envs=N, seed=2, max_episode_steps=5, randomize=False)
    env.reset(seed=2)
    for t in range(1, 11):
        obs, _, terminated, truncated, info = env.step(normalized(env, hover_physical(env)))
        assert not terminated.any()
        boundary = t % 5 == 0
        assert bool(truncated.all()) if boundary else not bool(truncated.any()), t
        assert torch.equal(info["_final_obs"], truncated)
        if boundary:
            assert torch.equal(info["episode_stats"]["length"], torch.full((N,), 5))
            assert torch.equal(env.core.step_count, torch.zeros(N, dtype=torch.long))
        else:
            assert torch.equal(env.core.step_count, torch.full((N,), t % 5))


def test_max_time_sets_the_step_limit():
    env = make_vec("pmc", num_envs=2, seed=0, max_time=0.2)  # round(0.2 / dt) = 6 steps
    assert env.max_episode_steps == 6 and env.core.max_steps == 6
    assert make_vec("pmc", num_envs=1).max_episode_steps == 600
    env.reset(seed=0)
    hover = normalized(env, hover_physical(env))
    flags = [bool(env.step(hover)[3].all()) for _ in range(6)]
    assert flags == [False] * 5 + [True]


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_free_fall_terminates_out_of_the_box_and_resets(dynamics):
    half = 3.0
    env = make_vec(dynamics, num_envs=N, seed=3, half_size=half)
    env.reset(seed=3)
    ended = torch.zeros(N, dtype=torch.bool)
    count = torch.zeros(N, dtype=torch.long)
    for _ in range(300):
        _, _, terminated, truncated, info = env.step_physical(zero_physical(env))
        count += 1
        assert not (terminated & truncated).any()
        assert not truncated.any()  # nothing else ends a falling episode this early
        if terminated.any():
            rows = terminated
            final_p = -info["final_state"][rows, 0:3]  # final_state starts with p* - p, p* = 0
            assert (final_p.abs().amax(-1) > half).all()
            assert (final_p[:, 2] < -half).all()  # it fell through the floor of the box
            new_p = -info["state"][rows, 0:3]
            assert (new_p.abs() <= half - 0.5).all()  # a fresh start in the box
            assert torch.equal(info["state"][rows, 7:10], torch.zeros_like(new_p))  # at rest
            assert torch.equal(info["episode_stats"]["length"][rows], count[rows])
            assert torch.equal(env.core.step_count[rows], torch.zeros_like(count[rows]))
            count = torch.where(terminated, 0, count)
            ended |= terminated
        if ended.all():
            break
    assert ended.all(), f"free fall did not leave the box for envs {(~ended).nonzero().flatten()}"


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_terminated_masks_truncated_at_the_time_limit(dynamics):
    half = 2.0
    probe = make_vec(dynamics, num_envs=N, seed=4, half_size=half)
    probe.reset(seed=4)
    first = None
    for t in range(1, 300):
        terminated = probe.step_physical(zero_physical(probe))[2]
        if terminated.any():  # the first termination of any env
            first, crashed = t, terminated
            break
    assert first is not None
    # The same episodes, with the time limit falling on that termination step.
    env = make_vec(dynamics, num_envs=N, seed=4, half_size=half, max_episode_steps=first)
    env.reset(seed=4)
    for _ in range(first):
        _, _, terminated, truncated, info = env.step_physical(zero_physical(env))
    assert torch.equal(terminated, crashed)
    assert torch.equal(truncated, ~crashed)  # the crashed envs are not also truncated
    assert torch.equal(info["_final_obs"], torch.ones(N, dtype=torch.bool))
    assert not (info["success"] & ~truncated).any()  # success implies truncated


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_arrival_truncates_with_success(dynamics):
    wait = 0.25  # first arrival at t = 1 (dt); truncation when t dt > dt + wait: t = 9
    env = make_vec(dynamics, num_envs=4, seed=5, randomize=False, wait_before_truncate=wait)
    env.reset(seed=5)
    place_at_target(env)
    hover = normalized(env, hover_physical(env))
    for t in range(1, 10):
        _, _, terminated, truncated, info = env.step(hover)
        assert not terminated.any()
        if t < 9:
            assert not truncated.any() and not info["success"].any(), t
            assert (info["state"][:, 0:3].norm(dim=-1) < 0.5).all()  # still at the target
    assert truncated.all() and info["success"].all()
    assert info["episode_stats"]["success"].all() and info["final_info"]["success"].all()
    assert torch.equal(info["episode_stats"]["length"], torch.full((4,), 9))
    # The new episodes start far from the target again, without success.
    _, _, _, truncated, info = env.step(hover)
    assert not truncated.any() and not info["success"].any()


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_episode_statistics(dynamics, generator):
    env = make_vec(dynamics, num_envs=N, seed=6, max_episode_steps=4)
    env.reset(seed=6)
    total = torch.zeros(N, dtype=torch.float32)
    length = torch.zeros(N, dtype=torch.long)
    finished = 0
    for _ in range(9):
        _, reward, terminated, truncated, info = env.step(random_actions(env, generator))
        done = terminated | truncated
        total, length = total + reward, length + 1
        assert torch.equal(info["_episode_stats"], done)
        assert not (info["success"] & ~truncated).any()  # success implies truncated
        assert torch.equal(info["episode_stats"]["success"], info["success"])
        if done.any():
            torch.testing.assert_close(info["episode_stats"]["return"][done], total[done])
            assert torch.equal(info["episode_stats"]["length"][done], length[done])
            finished += int(done.sum())
        total = torch.where(done, 0.0, total)
        length = torch.where(done, 0, length)
    assert finished == 2 * N


# ----------------------------------------------------------------------------------------------
# gradients
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_reward_detached_diff_reward_and_final_obs_carry_grad(dynamics, generator):
    env = make_vec(dynamics, num_envs=N, seed=7)
    env.reset(seed=7)
    action = random_actions(env, generator, -0.5, 0.5).requires_grad_(True)
    obs, reward, _, _, info = env.step(action)
    assert not reward.requires_grad
    assert info["diff_reward"].requires_grad
    assert info["final_obs"].requires_grad and info["final_state"].requires_grad
    assert not obs.requires_grad and not info["state"].requires_grad
    for terms in (info["reward_terms"], info["diff_reward_terms"]):
        assert not any(v.requires_grad for v in terms.values())
    (grad,) = torch.autograd.grad(info["diff_reward"].sum(), action)
    assert torch.isfinite(grad).all() and (grad.abs().sum(-1) > 0).all()
    # Without grad actions (or under no_grad) nothing carries a graph.
    env.detach()
    _, _, _, _, info = env.step(random_actions(env, generator))
    assert not info["diff_reward"].requires_grad and not info["final_obs"].requires_grad
    with torch.no_grad():
        _, _, _, _, info = env.step(action)
    assert not info["diff_reward"].requires_grad


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_obs_with_grad_cuts_the_graph_at_reset(dynamics, generator):
    env = make_vec(dynamics, num_envs=N, seed=8, obs_with_grad=True, max_episode_steps=2)
    env.reset(seed=8)
    a0 = random_actions(env, generator, -0.5, 0.5).requires_grad_(True)
    obs0, _, _, truncated, _ = env.step(a0)
    assert not truncated.any() and obs0.requires_grad
    (g,) = torch.autograd.grad(obs0.sum(), a0, retain_graph=True)
    assert (g.abs().sum(-1) > 0).all()  # obs carries the graph within an episode
    a1 = random_actions(env, generator, -0.5, 0.5).requires_grad_(True)
    obs1, _, _, truncated, info = env.step(a1)
    assert truncated.all()  # every env reset in this step
    g_final = torch.autograd.grad(info["final_obs"].sum(), [a0, a1], retain_graph=True)
    assert all((gi.abs().sum(-1) > 0).all() for gi in g_final)
    g_new = torch.autograd.grad(obs1.sum(), [a0, a1], retain_graph=True, allow_unused=True)
    for gi in g_new:
        assert gi is None or torch.equal(gi, torch.zeros_like(gi))
    state_g = env.get_state(with_grad=True)
    g_state = torch.autograd.grad(state_g.sum(), [a0, a1], allow_unused=True)
    for gi in g_state:
        assert gi is None or torch.equal(gi, torch.zeros_like(gi))


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_detach_cuts_the_graph(dynamics, generator):
    env = make_vec(dynamics, num_envs=N, seed=9)
    env.reset(seed=9)
    a0 = random_actions(env, generator, -0.5, 0.5).requires_grad_(True)
    env.step(a0)
    a1 = random_actions(env, generator, -0.5, 0.5).requires_grad_(True)
    info = env.step(a1)[4]
    (g,) = torch.autograd.grad(info["diff_reward"].sum(), a0)
    assert (g.abs().sum(-1) > 0).all()
    env.detach()
    info = env.step(a1)[4]
    grads = torch.autograd.grad(info["diff_reward"].sum(), [a0, a1], allow_unused=True)
    assert grads[0] is None or torch.equal(grads[0], torch.zeros_like(a0))
    assert grads[1] is not None and (grads[1].abs().sum(-1) > 0).all()


# ----------------------------------------------------------------------------------------------
# actions and resets
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_out_of_range_actions_are_clipped(dynamics, generator):
    kw = {"num_envs": N, "seed": 10, "last_action_in_obs": True}
    clipped_env, wide_env = make_vec(dynamics, **kw), make_vec(dynamics, **kw)
    raw_env = make_vec(dynamics, clip_actions=False, **kw)
    for e in (clipped_env, wide_env, raw_env):
        e.reset(seed=10)
    act_dim = wide_env.single_action_space.shape[0]
    for _ in range(3):
        wide = random_actions(wide_env, generator, -3.0, 3.0)
        out_wide = wide_env.step(wide)
        out_clip = clipped_env.step(wide.clamp(-1.0, 1.0))
        out_raw = raw_env.step(wide)
        for x, y in zip(out_wide[:4], out_clip[:4], strict=True):
            assert torch.equal(x, y)
        assert torch.equal(out_wide[4]["state"], out_clip[4]["state"])
        assert torch.equal(out_wide[4]["diff_reward"], out_clip[4]["diff_reward"])
        # The observed last action is the clipped one.
        assert torch.equal(out_wide[0][:, -act_dim:], wide.clamp(-1.0, 1.0))
    assert not torch.equal(out_raw[4]["state"], out_wide[4]["state"])  # clipping mattered


@pytest.mark.parametrize("mask_kind", ["numpy", "torch"])
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_disabled_autoreset_and_masked_reset(dynamics, mask_kind):
    env = make_vec(dynamics, num_envs=6, seed=11, autoreset=False, max_episode_steps=3)
    env.reset(seed=11)
    hover = normalized(env, hover_physical(env))
    for _ in range(4):
        obs, _, terminated, truncated, info = env.step(hover)
    assert truncated.all() and not terminated.any()  # still truncated: nothing reset by itself
    assert torch.equal(info["final_obs"], obs)
    assert not info["reset_mask"].any()
    assert torch.equal(env.core.step_count, torch.full((6,), 4))
    before = flatten_snapshot(env.core.snapshot())
    mask_np = np.array([True, False, True, False, False, True])
    mask = mask_np if mask_kind == "numpy" else torch.from_numpy(mask_np)
    keep = torch.from_numpy(~mask_np)
    new_obs, info = env.reset(options={"reset_mask": mask})
    after = flatten_snapshot(env.core.snapshot())
    assert torch.equal(new_obs[keep], obs[keep])
    assert not (new_obs[~keep] == obs[~keep]).all(-1).any()
    assert torch.equal(env.core.step_count, torch.where(keep, 4, 0))
    for name, old in before.items():
        if name == "generator":
            continue
        assert old.shape[0] == 6, name
        assert torch.equal(old[keep], after[name][keep]), name  # rows outside the mask kept
    moved = [n for n in before if n != "generator" and not torch.equal(before[n], after[n])]
    assert any("position" in n for n in moved)  # the masked rows got new starts
    _, _, _, truncated, _ = env.step(hover)
    assert torch.equal(truncated, keep)


@pytest.mark.parametrize("obs_with_grad", [False, True])
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_reset_returns_detached_obs_and_state(dynamics, obs_with_grad, generator):
    env = make_vec(dynamics, num_envs=4, seed=12, obs_with_grad=obs_with_grad)
    env.reset(seed=12)
    action = random_actions(env, generator, -0.5, 0.5).requires_grad_(True)
    env.step(action)
    assert env.get_obs(with_grad=True).requires_grad  # there is a graph to cut
    obs, info = env.reset(options={"reset_mask": torch.tensor([True, False, True, False])})
    assert not obs.requires_grad and not info["state"].requires_grad
    obs, info = env.reset()
    assert not obs.requires_grad and not info["state"].requires_grad
    assert torch.equal(obs, env.get_obs()) and torch.equal(info["state"], env.get_state())


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_dt_override_reaches_the_dynamics_and_the_time_limit(dynamics):
    """dt = 0.02 s: max_steps = round(20 / 0.02) = 1000, and one free-fall step (no drag) drops
    ½ g dt² with v_z = −g dt (SPEC.md 2.3, 12.1)."""
    drag = {"drag": 0.0} if dynamics in POINT_MASS else {"drag_xy": 0.0, "drag_z": 0.0}
    kw = {} if dynamics == "simple_quad" else {"dynamics_params": drag}
    env = make_vec(dynamics, num_envs=3, seed=0, dt=0.02, dtype="float64", randomize=False, **kw)
    assert env.core.max_steps == 1000 and env.core.dt == 0.02
    env.reset(seed=0)
    p0 = env.core.state.position.clone()
    # the thrust state of a point mass lags: start it at zero so the action is the acceleration
    if dynamics in POINT_MASS:
        env.core.state = dataclasses.replace(env.core.state, thrust_acc=torch.zeros_like(p0))
    env.step_physical(zero_physical(env))
    dz = env.core.state.position[..., 2] - p0[..., 2]
    torch.testing.assert_close(dz, torch.full_like(dz, -0.5 * 9.81 * 0.02**2), rtol=0, atol=1e-12)
    vz = env.core.state.velocity[..., 2]
    torch.testing.assert_close(vz, torch.full_like(vz, -9.81 * 0.02), rtol=0, atol=1e-12)


def test_integrator_and_substeps_reach_the_dynamics():
    """integrator="euler", n_substeps=2: free fall after k steps is z = −g h² M(M−1)/2 with
    M = 2k sub-steps of h = dt/2 (SPEC.md 2.3, 12.1), not the exact RK4 −½ g (k dt)²."""
    env = make_vec("pmc", num_envs=2, seed=0, dtype="float64", randomize=False,
                   integrator="euler", n_substeps=2, dynamics_params={"drag": 0.0})  # fmt: skip
    env.reset(seed=0)
    p0 = env.core.state.position.clone()
    env.core.state = dataclasses.replace(env.core.state, thrust_acc=torch.zeros_like(p0))
    h = DT / 2
    for k in range(1, 4):
        env.step_physical(zero_physical(env))
        m = 2 * k
        dz = env.core.state.position[..., 2] - p0[..., 2]
        want = torch.full_like(dz, -9.81 * h**2 * m * (m - 1) / 2)
        torch.testing.assert_close(dz, want, rtol=0, atol=1e-12)
