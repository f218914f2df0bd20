"""ObstacleAvoidance (SPEC.md 7.3): Gymnasium conformance, observations, events, rewards,
gradients, autoreset semantics (the first image shows the new scene), rendering, bad configs.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import DYNAMICS
from gymnasium.utils.env_checker import check_env

import diffaero_envs  # noqa: F401
from diffaero_envs.dynamics.base import tree_where
from diffaero_envs.math.rotations import quat_to_rotmat
from diffaero_envs.scene.obstacles import (
    PRESETS,
    nearest_points,
    sample_episode,
    scene_noise_from_key,
)
from diffaero_envs.tasks.obstacle_avoidance import oa_shaping
from diffaero_envs.testing import check_vector_env

OA = "DiffAero/ObstacleAvoidance-v0"
ROOM = "DiffAero/ObstacleAvoidanceRoom-v0"
SENSORS = ["camera", "lidar", "relpos"]


pytestmark = pytest.mark.usefixtures("one_thread")


def make(env_id=OA, n=4, **kw):
    return gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kw)


# ----------------------------------------------------------------------------------------------
# conformance
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("sensor", SENSORS)
def test_check_env_for_each_sensor(sensor):
    env = gym.make(OA, sensor=sensor)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        obs, _ = env.reset(seed=1)
        assert env.observation_space.contains(obs)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_check_env_room_every_dynamics(dynamics):
    env = gym.make(ROOM, dynamics=dynamics)
    check_env(env.unwrapped)
    assert env.unwrapped.core.task.spec.room


@pytest.mark.parametrize("sensor", SENSORS)
def test_check_vector_env(sensor):
    check_vector_env(make(n=6, sensor=sensor, max_episode_steps=6), seed=0, steps=10)


def test_shapes_and_layouts():
    cases = [
        (OA, {}, (1, 9, 16), 247, 9),
        (OA, {"camera": {"height": 64, "width": 64}}, (1, 64, 64), 4199, 9),
        (ROOM, {}, (1, 9, 16), 208, 9),
        (OA, {"sensor": "lidar", "dynamics": "quad"}, (1, 5, 36), 13 + 180 + 90, 10),
        (OA, {"sensor": "relpos", "relpos": {"k": 5}}, (5, 3), 13 + 15 + 90, 9),
        (OA, {"imu_in_obs": True, "obs_frame": "world"}, (1, 9, 16), 247, 16),
        (OA, {"privileged_layout": "sorted"}, (1, 9, 16), 248, 9),
        (ROOM, {"privileged_layout": "sorted"}, (1, 9, 16), 209, 9),
    ]
    for env_id, kw, perception, state_dim, obs_dim in cases:
        env = make(env_id, n=3, **kw)
        obs, info = env.reset(seed=0)
        assert env.single_observation_space["perception"].shape == perception
        assert obs["perception"].shape == (3, *perception)
        assert obs["state"].shape == (3, obs_dim)
        assert info["state"].shape == (3, state_dim) == (3, *env.single_state_space.shape)
        assert env.metadata["render_modes"] == ["rgb_array"]


def test_privileged_state_layout():
    env = make(n=3)
    obs, info = env.reset(seed=2)
    core = env.unwrapped.core
    priv = info["state"]
    assert torch.equal(priv[:, :144], obs["perception"].flatten(1))
    ts = core.task_state
    points, _ = nearest_points(ts.scene, core.state.position, include_ceiling=False)
    rel = (points - core.state.position.unsqueeze(2))[:, 0].flatten(1)
    torch.testing.assert_close(priv[:, 144:234], rel)
    torch.testing.assert_close(priv[:, 234:237], (ts.target - core.state.position)[:, 0])


@pytest.mark.parametrize("env_id", [OA, ROOM])
def test_sorted_privileged_layout_is_the_storage_layout_nearest_first(env_id):
    kw = {"scene": {"n_spheres": 2, "n_boxes": 3}} if env_id == OA else {}
    storage, sorted_ = (
        make(env_id, n=4, privileged_layout=lay, **kw) for lay in ("storage", "sorted")
    )
    _, info_a = storage.reset(seed=3)
    _, info_b = sorted_.reset(seed=3)
    zero = torch.zeros(4, 3)
    for _ in range(5):  # a few steps: the drones move, the order changes
        _, _, _, _, info_a = storage.step(zero)
        _, _, _, _, info_b = sorted_.step(zero)
    core = sorted_.unwrapped.core
    m, pix = core.task.n_obstacles, 144
    a, b = info_a["state"], info_b["state"]
    assert b.shape[1] == a.shape[1] + 1
    torch.testing.assert_close(b[:, :pix], a[:, :pix])
    torch.testing.assert_close(b[:, pix + 3 * m + 1 :], a[:, pix + 3 * m :])  # p* − p, q, v, a
    offsets = a[:, pix : pix + 3 * m].view(4, m, 3)
    dist = core.task_state.dist[:, 0]
    enabled = torch.isfinite(dist)
    order = dist.argsort(dim=-1)
    assert not torch.equal(order, torch.arange(m).expand_as(order))  # the test sorts something
    expected = torch.where(
        enabled.gather(1, order).unsqueeze(-1), offsets[torch.arange(4).unsqueeze(1), order], 0.0
    )
    torch.testing.assert_close(b[:, pix : pix + 3 * m].view(4, m, 3), expected)
    norms = expected.norm(dim=-1)[:, : int(enabled.sum(1).min())]
    assert (norms[:, 1:] >= norms[:, :-1] - 1e-4).all()  # nearest first
    height = core.state.position[:, 0, 2] - core.task_state.scene.ground_z
    torch.testing.assert_close(b[:, pix + 3 * m], height)


@pytest.mark.parametrize("layout", ["storage", "sorted"])
@pytest.mark.parametrize("env_id", [OA, ROOM])
def test_privileged_grad_keeps_the_values_and_gives_the_offsets_the_gradient_of_p(env_id, layout):
    kw = {"scene": {"n_spheres": 2, "n_boxes": 3}} if env_id == OA else {}
    envs = [
        make(env_id, n=3, dtype="float64", privileged_layout=layout, privileged_grad=g, **kw)
        for g in (False, True)
    ]
    privs, grads = [], []
    weights = None
    for env in envs:
        env.reset(seed=5)
        core = env.unwrapped.core
        position = core.state.position.clone().requires_grad_()
        state = dataclasses.replace(core.state, position=position)
        priv = core.task.privileged_state(state, core.task_state)
        if weights is None:
            weights = torch.randn(
                priv.shape, dtype=priv.dtype, generator=torch.Generator().manual_seed(0)
            )
        privs.append(priv.detach())
        if priv.requires_grad:  # detached entries leave nothing to differentiate at a reset
            (grad,) = torch.autograd.grad((priv * weights).sum(), position, allow_unused=True)
        else:
            grad = None
        grads.append(torch.zeros_like(position) if grad is None else grad)
    torch.testing.assert_close(privs[1], privs[0], rtol=0, atol=0)  # one kernel, the same inputs
    assert torch.equal(grads[0], torch.zeros_like(grads[0]))  # detached: no position gradient
    # With the gradient: d(nearest − p)/dp = −I per enabled obstacle (nearest points held fixed),
    # d(p* − p)/dp = −I, d(height)/dp = e_z; disabled obstacles read zeros and pass nothing.
    task, ts = envs[1].unwrapped.core.task, envs[1].unwrapped.core.task_state
    m, pix = task.n_obstacles, math.prod(task.perception_shape)
    w_off = weights[:, pix : pix + 3 * m].view(3, m, 3)
    if layout == "sorted":
        enabled = torch.isfinite(ts.dist[:, 0].sort(dim=-1).values)
    else:
        enabled = torch.isfinite(ts.dist[:, 0])
    expected = -(w_off * enabled.unsqueeze(-1)).sum(1)
    rest = pix + 3 * m
    if layout == "sorted":
        expected[:, 2] += weights[:, rest]  # the height above the ground (below its clamp here)
        rest += 1
    expected -= weights[:, rest : rest + 3]
    torch.testing.assert_close(grads[1][:, 0], expected)


# ----------------------------------------------------------------------------------------------
# autoreset and the first image of an episode (SPEC.md 6 step 11, 12.12)
# ----------------------------------------------------------------------------------------------
def fresh_render(core, rows):
    """Perception of ``rows`` rendered from scratch at the current pose."""
    task, ts = core.task, core.task_state
    scene = ts.scene.select(rows)
    q = core.state.quat[rows]
    return task.sensor.render(scene, core.state.position[rows], quat_to_rotmat(q), ts.mount[rows])


@pytest.mark.parametrize("sensor", ["camera", "lidar"])
def test_first_observation_shows_the_new_scene(sensor):
    env = make(n=6, sensor=sensor, max_episode_steps=3, seed=4, camera={"max_range": 25.0})
    obs, _ = env.reset(seed=4)
    core = env.unwrapped.core
    all_rows = torch.arange(6)
    assert obs["perception"].abs().sum() > 0  # reset() renders (no all-zero image)
    torch.testing.assert_close(obs["perception"][:, 0], fresh_render(core, all_rows)[:, 0])
    old_scene = core.task_state.scene.box_center.clone()
    zero = torch.zeros(6, 3)
    with torch.no_grad():
        for _ in range(3):
            obs, _, term, trunc, info = env.step(zero)
    done = term | trunc
    assert done.all()  # the time limit
    # New episodes: new scenes, and the returned image is a fresh render of the new start.
    assert not torch.equal(core.task_state.scene.box_center, old_scene)
    torch.testing.assert_close(obs["perception"][:, 0], fresh_render(core, all_rows)[:, 0])
    assert not torch.equal(info["final_obs"]["perception"], obs["perception"])
    torch.testing.assert_close(info["state"][:, : obs["perception"][0].numel()],
                               obs["perception"].flatten(1))  # fmt: skip


def test_partial_reset_rebuilds_only_the_reset_rows_like_a_full_rebuild():
    env = make(n=8, seed=5, autoreset=False)
    env.reset(seed=5)
    core = env.unwrapped.core
    before = core.task_state
    mask = torch.tensor([True, False, False, True, False, True, False, False])
    env.reset(options={"reset_mask": mask})
    after = core.task_state
    keep = ~mask
    assert torch.equal(after.scene.box_center[keep], before.scene.box_center[keep])
    assert torch.equal(after.perception[keep], before.perception[keep])
    assert not torch.equal(after.scene.box_center[mask], before.scene.box_center[mask])
    # The rows built in after_reset equal the full-batch sampler on the same draws.
    draws = scene_noise_from_key(core.task.spec, after.pending, torch.float32)
    start, target, half, scene = sample_episode(core.task.spec, draws, True)
    assert torch.equal(scene.box_center[mask], after.scene.box_center[mask])
    assert torch.equal(target[mask], after.target[mask, 0])
    assert torch.equal(start[mask], core.state.position[mask, 0])
    torch.testing.assert_close(after.perception, fresh_render(core, torch.arange(8)))


@pytest.mark.parametrize("env_id", [OA, "DiffAero/MultiAgentObstacleAvoidance-v0"])
def test_every_reset_builds_the_episode_of_its_key_and_restarts_with_the_seed(env_id):
    """Every reset row's target and scene are those of its own episode key, and ``reset(seed)``
    restarts the episodes (equal seeds, equal rollouts)."""
    multi = env_id != OA
    kw = {"n_agents": 2, "camera": {"height": 4, "width": 6}} if multi else {}
    env = make(env_id, n=4, seed=7, max_episode_steps=3, **kw).unwrapped
    core = env.core
    spec = core.task.spec
    shape = core._action_shape()

    reset_rows = 0

    def rollout():
        nonlocal reset_rows
        env.reset(seed=7)
        core.step_count = torch.tensor([0, 1, 2, 1])
        gen = torch.Generator().manual_seed(0)
        out = []
        with torch.no_grad():
            for _ in range(9):
                obs, _, term, trunc, _ = env.step(torch.rand(shape, generator=gen) * 2 - 1)
                out += [obs["perception"], obs["state"], core.task_state.pending]
                ts = core.task_state
                if multi:  # the formation sampler, one fresh batch of these keys
                    built = core.task.build_episodes(ts.pending)
                    target, scene = built.target, built.scene
                else:
                    draws = scene_noise_from_key(spec, ts.pending, torch.float32)
                    _, target, _, scene = sample_episode(spec, draws, True)
                    target = target.unsqueeze(1)
                assert torch.equal(target, ts.target)
                assert torch.equal(scene.box_center, ts.scene.box_center)
                assert torch.equal(scene.sphere_radius, ts.scene.sphere_radius)
                # New episodes' geometry is that of the drones where they are: a fresh
                # distance query of the reset rows.
                new = term | trunc
                nearest, dist = core.task.geometry(ts.scene, core.state.position)
                assert torch.equal(ts.nearest[new], nearest[new])
                assert torch.equal(ts.dist[new], dist[new])
                reset_rows += int(new.sum())
        return out

    a, b = rollout(), rollout()
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert len({int(k) for k in torch.cat(a[2::3])}) > 6  # every episode has its own key
    assert reset_rows > 6


def test_episode_keys_depend_on_seed_row_and_episode_only():
    """A row's episodes are the same in a batch of 3 or of 5 envs (counter-based draws)."""
    five, three = make(n=5, seed=3).unwrapped, make(n=3, seed=3).unwrapped
    five.reset(seed=11)
    three.reset(seed=11)
    assert torch.equal(five.core.task_state.pending[:3], three.core.task_state.pending)
    three.reset()  # the next episode of every row: other keys
    assert not torch.equal(five.core.task_state.pending[:3], three.core.task_state.pending)


def test_seeding_is_deterministic():
    def rollout():
        env = make(n=4, seed=7, max_episode_steps=5)
        env.reset(seed=7)
        gen = torch.Generator().manual_seed(0)
        out = []
        with torch.no_grad():
            for _ in range(8):
                obs, r, *_ = env.step(torch.rand(4, 3, generator=gen) * 2 - 1)
                out += [obs["perception"], obs["state"], r]
        return out

    a, b = rollout(), rollout()
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# ----------------------------------------------------------------------------------------------
# events and rewards
# ----------------------------------------------------------------------------------------------
def place(env, position):
    core = env.unwrapped.core
    pos = torch.as_tensor(position, dtype=core.dtype).view(-1, 1, 3).expand_as(core.state.position)
    core.state = dataclasses.replace(core.state, position=pos.clone())


def test_collisions_terminate():
    env = make(n=2, seed=3)
    env.reset(seed=3)
    core = env.unwrapped.core
    sphere = core.task_state.scene.sphere_center[:, 0]
    place(env, sphere)  # inside an obstacle
    _, reward, term, trunc, info = env.step(torch.zeros(2, 3))
    assert term.all() and not trunc.any()
    assert torch.all(info["reward_terms"]["coll"] == 1.0)
    env.reset(seed=3)
    ground = core.task_state.scene.ground_z
    place(env, torch.stack([torch.zeros(2), torch.zeros(2), ground + 0.05], -1))
    assert env.step(torch.zeros(2, 3))[2].all()
    room = make(ROOM, n=2, seed=1)
    room.reset(seed=1)
    rc = room.unwrapped.core
    ceiling = rc.task_state.scene.ceiling_z
    place(room, torch.stack([torch.zeros(2), torch.zeros(2), ceiling - 0.05], -1))
    assert room.step(torch.zeros(2, 3))[2].all()


def test_out_of_bounds_truncates():
    env = make(n=2, seed=3)
    env.reset(seed=3)
    place(env, [[40.0, 0.0, 0.0], [0.0, -40.0, 0.0]])  # |x|, |y| > 1.5 L = 37.5
    _, _, term, trunc, _ = env.step(torch.zeros(2, 3))
    assert trunc.all() and not term.any()


@pytest.mark.parametrize(
    "dynamics,preset", [("pmc", "default"), ("quad", "default"), ("pmd", "rl")]
)
def test_weighted_terms_give_both_channels(dynamics, preset):
    env = make(n=4, dynamics=dynamics, rewards={"preset": preset}, seed=2)
    env.reset(seed=2)
    task = env.unwrapped.core.task
    _, reward, _, _, info = env.step(torch.rand(4, env.single_action_space.shape[0]) * 2 - 1)
    terms, loss_terms = info["reward_terms"], info["diff_reward_terms"]
    want_r = task.reward_constant - sum(w * terms[k] for k, w in task.reward_weights.items())
    want_l = sum(w * loss_terms[k] for k, w in task.loss_weights.items())
    torch.testing.assert_close(reward, want_r)
    torch.testing.assert_close(info["diff_reward"].detach(), -want_l)
    expected = {"vel", "oa", "jerk", "pos", "coll"} | (
        {"z", "arrive"} if dynamics != "quad" else set()
    )
    assert set(terms) == expected
    if dynamics == "pmd":  # the "rl" weights of SPEC.md 7.3
        assert task.reward_weights["oa"] == 0.6 and task.reward_constant == 1.0


def test_loss_weights_override_the_named_loss_terms_only():
    action = torch.rand(4, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    out = {}
    for weights in (None, {"oa": 10.0, "vel": 0.5}):
        env = make(n=4, seed=2, rewards={"loss_weights": weights})
        env.reset(seed=2)
        _, reward, _, _, info = env.step(action)
        out[weights is None] = (reward, info)
    (reward_0, info_0), (reward_1, info_1) = out[True], out[False]
    torch.testing.assert_close(reward_1, reward_0)  # the reward channel keeps its weights
    terms = info_1["diff_reward_terms"]
    spec = {"vel": 0.5, "z": 1.0, "oa": 10.0, "jerk": 0.01, "pos": 5.0, "coll": 0.0}  # 7.3
    want = -sum(w * terms[k] for k, w in spec.items())
    torch.testing.assert_close(info_1["diff_reward"].detach(), want)
    assert not torch.allclose(info_1["diff_reward"], info_0["diff_reward"])


@pytest.mark.parametrize("plane", ["ground", "top"])
@pytest.mark.parametrize("enabled", [False, True])
def test_oa_ground_and_top_add_the_planes_to_the_avoidance_term(plane, enabled):
    """No obstacles: the drone flies toward the ground (or the top of the flight volume, z = +H)
    from 1 m away; ``oa`` sees that plane iff ``rewards.oa_ground`` (``oa_top``) is on,
    penalizing the approach speed beyond the target velocity's."""
    flags = {
        "rewards": {
            "oa_ground": enabled and plane == "ground",
            "oa_top": enabled and plane == "top",
        }
    }
    env = make(n=2, seed=4, scene={"n_spheres": 0, "n_boxes": 0}, dtype="float64", **flags)
    env.reset(seed=4)
    core = env.unwrapped.core
    ts = core.task_state
    sign = -1.0 if plane == "ground" else 1.0  # toward the plane
    z = ts.scene.ground_z if plane == "ground" else core.task.spec.height_scale * ts.half_size
    zero = torch.zeros_like(z)
    place(env, torch.stack([zero, zero, z - sign * 1.0], -1))
    v0 = torch.tensor([0.5, 0.0, 2.0 * sign], dtype=z.dtype).expand(2, 1, 3).clone()
    core.state = dataclasses.replace(core.state, velocity=v0.requires_grad_(True))
    _, _, term, trunc, info = env.step(torch.zeros(2, 3))
    assert not (term | trunc).any()
    oa = info["diff_reward_terms"]["oa"]
    if not enabled:
        assert torch.all(oa == 0)
        return
    p = core.state.position[:, 0].detach()  # post-step, no reset happened
    gap = sign * (z - p[:, 2])
    vx, vy, vz = core.state.velocity[:, 0].detach().unbind(-1)
    kappa = torch.exp(-(gap - (0.2 + 0.2)).clamp_min(0.0))  # r_drone 0.2 outdoors
    delta = ts.target[:, 0] - p  # the target velocity's speed toward the plane goes unpenalized
    tvel = delta / (delta.norm(dim=-1) / ts.v_max[:, 0]).clamp_min(1.0).unsqueeze(-1)
    excess = sign * vz - (sign * tvel[:, 2]).clamp_min(0.0)
    assert bool((excess > 0).all())
    want = excess * kappa - 0.5 * torch.hypot(vx, vy) * kappa
    torch.testing.assert_close(oa, want)
    (grad,) = torch.autograd.grad(-info["diff_reward"].sum(), v0)
    assert torch.all(sign * grad[:, 0, 2] > 0)  # slowing the approach lowers the loss


# ----------------------------------------------------------------------------------------------
# gradients (SPEC.md 7.3: the shaping term's geometry is detached, gradient through v only)
# ----------------------------------------------------------------------------------------------
def test_oa_shaping_gradient_flows_through_velocity_only():
    torch.manual_seed(0)
    nearest = torch.tensor(
        [[[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, -0.5]]]], dtype=torch.float64
    )
    dist = nearest.norm(dim=-1)
    nearest.requires_grad_(True)
    v = torch.tensor([[[2.0, 0.5, -0.3]]], dtype=torch.float64, requires_grad=True)
    oa = oa_shaping(nearest, dist, v, 0.2)
    # j* = obstacle 0 (approached fastest, closest): P = v_x κ, κ = exp(−(1 − 0.4)).
    kappa = math.exp(-0.6)
    tang = math.hypot(0.5, 0.3)
    assert oa.item() == pytest.approx(2.0 * kappa - 0.5 * tang * kappa)
    (g_v, g_n) = torch.autograd.grad(oa.sum(), (v, nearest), allow_unused=True)
    want = torch.tensor([kappa, -0.5 * kappa * 0.5 / tang, 0.5 * kappa * 0.3 / tang])
    torch.testing.assert_close(g_v[0, 0], want.double())
    assert g_n is None or torch.all(g_n == 0)
    assert torch.autograd.gradcheck(lambda x: oa_shaping(nearest, dist, x, 0.2), (v,))


def test_oa_shaping_allowance_spares_the_allowed_approach_speed():
    nearest = torch.tensor([[[[0.0, 0.0, -0.8]]]], dtype=torch.float64)  # a plane 0.8 m below
    dist = nearest.norm(dim=-1)
    v = torch.tensor([[[0.3, 0.0, -2.0]]], dtype=torch.float64)
    kappa = math.exp(-(0.8 - 0.4))
    for allowed, excess in [(0.0, 2.0), (1.5, 0.5), (2.5, 0.0)]:
        oa = oa_shaping(nearest, dist, v, 0.2, torch.full((1, 1, 1), allowed).double())
        want = excess * kappa - (0.5 * 0.3 * kappa if excess > 0 else 0.0)
        assert oa.item() == pytest.approx(want)


@pytest.mark.parametrize("dynamics", ["pmc", "quad"])
def test_diff_reward_has_a_graph_to_the_action(dynamics):
    env = make(n=3, dynamics=dynamics, seed=6)
    env.reset(seed=6)
    a = (torch.rand(3, env.single_action_space.shape[0]) * 0.5).requires_grad_(True)
    _, reward, _, _, info = env.step(a)
    obs, *_ = env.step(torch.zeros_like(a))
    assert not reward.requires_grad and not obs["perception"].requires_grad
    (g,) = torch.autograd.grad(info["diff_reward"].sum(), a)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    assert info["final_obs"]["state"].requires_grad
    assert not info["final_obs"]["perception"].requires_grad  # rendering has no gradient


# ----------------------------------------------------------------------------------------------
# rendering, configs
# ----------------------------------------------------------------------------------------------
def test_rgb_array_frames():
    env = gym.make(OA, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (144, 192, 3) and frame.dtype == np.uint8
    assert frame.std() > 10  # a scene, not a blank image
    venv = make(ROOM, n=3, render_mode="rgb_array")
    venv.reset(seed=0)
    frames = venv.render()
    assert len(frames) == 3 and all(f.shape == (144, 192, 3) for f in frames)
    assert not np.array_equal(frames[0], frames[1])
    assert make(n=2).render() is None
    with pytest.raises(ValueError, match="render_mode"):
        gym.make(OA, render_mode="human")


@pytest.mark.parametrize(
    "kw, error, match",
    [
        ({"sensor": "sonar"}, ValueError, "unknown sensor"),
        ({"scene": {"preset": "forest"}}, ValueError, r"scene.preset must be one of"),
        ({"scene": "room"}, TypeError, r"scene must be a dict of SceneConfig options"),
        ({"camera": {"height": 0}}, ValueError, r"camera.height must be"),
        ({"camera": {"width": 0}}, ValueError, r"camera.width must be"),
        ({"camera": {"hfov_deg": 180.0}}, ValueError, r"camera.hfov_deg must be"),
        ({"camera": {"max_range": -1.0}}, ValueError, r"camera.max_range must be"),
        ({"lidar": {"max_range": -2.0}}, ValueError, r"lidar.max_range must be"),
        ({"lidar": {"width": 0}}, ValueError, r"lidar.width must be"),
        ({"scene": {"n_boxes": 100000}}, ValueError, "more obstacles than fit"),
        ({"relpos": {"k": 31}}, ValueError, r"relpos.k must be in \[1, 30\]"),
        ({"privileged_layout": "nearest"}, ValueError, "privileged_layout"),
        ({"r_drone": -0.1}, ValueError, "r_drone"),
        ({"camera": {"heigth": 9}}, TypeError, "'camera.heigth'.*Did you mean 'height'"),
        ({"camera_height": 9}, TypeError, "unknown config key 'camera_height'"),
        ({"imu": {"acc_noise_std": -1.0}}, ValueError, r"imu.acc_noise_std must be"),
        ({"privileged_grad": "false"}, TypeError, "privileged_grad must be True or False"),
        ({"randomize": 0}, TypeError, "randomize must be True or False"),
        ({"simple_quad": {"drag": "yes"}}, TypeError, r"simple_quad\.drag must be True or False"),
        ({"rewards": {"loss_weights": {"collision": 1.0}}}, ValueError, "unknown term.*'coll'"),
        (
            {"rewards": {"loss_weights": {"oa": math.inf}}},
            ValueError,
            r"^rewards\.loss_weights\['oa'\]",
        ),
        ({"rewards": {"loss_weights": 5.0}}, TypeError, r"^rewards\.loss_weights must be a dict"),
        ({"rewards": {"preset": "ppo"}}, ValueError, r"^rewards\.preset must be one of"),
        ({"reward_preset": "rl"}, TypeError, "unknown config key 'reward_preset'"),
    ],
)
def test_bad_configs_raise_clear_errors(kw, error, match):
    with pytest.raises(error, match=match):
        make(n=1, **kw)


def test_scene_presets_and_counts():
    env = make(n=2, scene={"preset": "outdoor_mixed"})
    assert env.unwrapped.core.task_state.scene.counts == (10, 10, 10)
    env = make(n=2, scene={"n_spheres": 3, "n_boxes": 4, "n_cylinders": 2})
    env.reset(seed=0)
    assert env.unwrapped.core.task_state.scene.counts == (3, 4, 2)
    assert env.single_state_space.shape == (13 + 144 + 27,)
    assert PRESETS["room"].n_obstacles == 17


SLOW_COMPILE = pytest.mark.skipif(
    not os.environ.get("DIFFAERO_SLOW_COMPILE"),
    reason="compiling the obstacle step takes minutes on a 2-core CPU; set DIFFAERO_SLOW_COMPILE=1",
)


@pytest.mark.parametrize(
    "compile", [False, pytest.param(True, marks=[pytest.mark.slow, SLOW_COMPILE])]
)
def test_every_returned_image_shows_the_current_state_across_resets(compile):
    """After each step every row's image is a fresh render of its current pose and scene: the
    post-step pose for running rows, the start pose in the new scene for reset rows (one cast
    serves both, ``Task.render_images``)."""
    env = make(n=8, seed=4, compile=compile, max_episode_steps=3,
               camera={"height": 6, "width": 8}).unwrapped  # fmt: skip
    env.reset(seed=4)
    core = env.core
    core.step_count = torch.tensor([0, 1, 2, 0, 1, 2, 0, 1])
    gen = torch.Generator().manual_seed(0)
    resets = 0
    with torch.no_grad():
        for _ in range(5):
            obs, _, term, trunc, _ = env.step(torch.rand((8, 3), generator=gen) * 2 - 1)
            resets += int((term | trunc).sum())
            ts, state = core.task_state, core.state
            fresh = core.task.render(ts.scene, state.position, state.quat, ts.mount, None)
            torch.testing.assert_close(obs["perception"][:, 0], fresh[:, 0], rtol=0, atol=1e-6)
    assert resets >= 8


@pytest.mark.parametrize("env_id, imu", [(OA, False), (OA, True), (ROOM, False)])
def test_the_masked_reset_writes_the_reset_rows_into_the_kept_scene(env_id, imu):
    """``merge_reset`` keeps the env's scene (no merge of every row) and ``after_reset`` writes
    the reset rows into it in place: equal to a full merge, the other rows untouched."""
    env = make(env_id, n=6, seed=2, imu_in_obs=imu).unwrapped
    env.reset(seed=2)
    core, task = env.core, env.core.task
    mask = torch.tensor([True, False, False, True, False, True])
    with torch.no_grad():
        keys = torch.randint(0, 1 << 62, (6,), generator=torch.Generator().manual_seed(5))
        start, new = task.episodes_from_noise((keys, torch.rand(3, 6, 1)) if imu else keys)
        fresh = core.model.initial_state(start, core.params)
        state = tree_where(mask, fresh, core.state)
        old = core.task_state
        scene = (old.inner if imu else old).scene
        before = {f.name: getattr(scene, f.name).clone() for f in dataclasses.fields(scene)}
        full = task.after_reset(state, tree_where(mask, new, old), mask)  # copies every field
        kept = task.after_reset(state, task.merge_reset(mask, new, old), mask)
    kept, full = (kept.inner, full.inner) if imu else (kept, full)
    assert kept.scene.box_rot.data_ptr() == scene.box_rot.data_ptr()  # written in place
    for f in dataclasses.fields(scene):
        got = getattr(kept.scene, f.name)
        assert torch.equal(got, getattr(full.scene, f.name)), f.name
        assert torch.equal(got[~mask], before[f.name][~mask]), f.name
    assert not torch.equal(kept.scene.box_center[mask], before["box_center"][mask])
    for f in dataclasses.fields(kept):
        if f.name != "scene" and getattr(full, f.name) is not None:
            assert torch.equal(getattr(kept, f.name), getattr(full, f.name)), f.name


@pytest.mark.slow
@SLOW_COMPILE
def test_compiled_step_matches_eager_until_a_reset():
    envs = [make(n=16, seed=3, compile=c) for c in (False, True)]
    for env in envs:
        env.reset(seed=3)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for _ in range(6):
            a = torch.rand((16, 3), generator=gen) * 0.2 - 0.1
            out_e, out_c = envs[0].step(a), envs[1].step(a)
            assert not (out_e[2] | out_e[3]).any()
            for key in ("state", "perception"):
                torch.testing.assert_close(out_e[0][key], out_c[0][key], rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(out_e[1], out_c[1], rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------------------------------------------
# reward weights and term values, recomputed from SPEC.md 7.1 and 7.3
# ----------------------------------------------------------------------------------------------
# (loss weights, reward weights, C) of SPEC.md 7.3, an independent copy of the table.
_PM_REWARD = {"vel": 0, "z": 0, "oa": 0, "jerk": 0.001, "pos": 0, "arrive": 1, "coll": 50}
_PM_OUT = ({"vel": 2, "z": 1, "oa": 5, "jerk": 0.01, "pos": 5, "coll": 0}, _PM_REWARD, 2.0)
_PM_ROOM = ({"vel": 1, "z": 2, "oa": 4, "jerk": 0.02, "pos": 5, "coll": 0}, _PM_REWARD, 1.0)
_PM_RL = {"vel": 0.06, "z": 0.2, "oa": 0.6, "jerk": 5e-4, "pos": 0.5, "arrive": 0, "coll": 5}
_QUAD_LOSS = {"vel": 1, "oa": 1, "jerk": 1, "pos": 5, "coll": 0}
_QUAD_REWARD = {"vel": 1, "oa": 1, "jerk": 1, "pos": 5, "coll": 50}
SPEC_WEIGHTS = {
    ("pmc", "outdoor", "default"): _PM_OUT,
    ("pmd", "room", "default"): _PM_ROOM,
    ("pmc", "outdoor", "rl"): (_PM_OUT[0], _PM_RL, 1.0),
    ("pmd", "room", "rl"): (_PM_ROOM[0], _PM_RL, 1.0),
    ("quad", "outdoor", "default"): (_QUAD_LOSS, _QUAD_REWARD, 2.0),
    ("simple_quad", "room", "default"): (_QUAD_LOSS, _QUAD_REWARD, 1.0),
    ("quad", "room", "rl"): (_QUAD_LOSS, _QUAD_REWARD, 1.0),  # quads: "rl" = default
}


def _yaw(q):
    w, x, y, z = q.unbind(-1)
    return torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _rot_z(yaw, v, sign=1.0):
    """``RotZ(sign · yaw) v`` for ``v`` ``[N, 3]``."""
    c, s = yaw.cos(), sign * yaw.sin()
    return torch.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], -1)


def _oa_term(offsets, d, v, r_drone):
    """SPEC.md 7.3 shaping term from nearest-point offsets ``[N, M, 3]`` and distances ``[N, M]``
    (+inf for disabled obstacles), ``v`` ``[N, 3]``."""
    n = torch.where(d.unsqueeze(-1) < 1e-9, 0.0, offsets / d.clamp_min(1e-12).unsqueeze(-1))
    kappa = torch.exp(-torch.clamp(d - (r_drone + 0.2), min=0.0))
    vj = (n * v.unsqueeze(1)).sum(-1)
    p = torch.where(vj > 0, vj * kappa, 0.0)
    j = p.argmax(-1)
    rows = torch.arange(len(j))
    tang = (v - vj[rows, j].unsqueeze(-1) * n[rows, j]).norm(dim=-1)
    return p[rows, j] - 0.5 * (vj[rows, j] > 0) * tang * kappa[rows, j]


@pytest.mark.parametrize("case", list(SPEC_WEIGHTS), ids="-".join)
def test_reward_terms_and_weights_follow_the_spec(case):
    dynamics, scene, preset = case
    n = 5
    env = make(n=n, dynamics=dynamics, scene={"preset": scene}, rewards={"preset": preset}, seed=8,
               dtype="float64", sensor="relpos")  # fmt: skip
    env.reset(seed=8)
    core = env.unwrapped.core
    point_mass = dynamics in ("pmc", "pmd")
    gen = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for _ in range(4):
            yaw_before = _yaw(core.state.quat[:, 0])
            action = torch.rand((n, core.action_dim), generator=gen, dtype=torch.float64) * 2 - 1
            _, reward, term, trunc, info = env.step(action)
    assert not (term | trunc).any()  # core.state is the post-step state
    s, ts = core.state, core.task_state
    p, v = s.position[:, 0], s.velocity[:, 0]
    delta = ts.target[:, 0] - p
    dist = delta.norm(dim=-1)
    tvel = delta / torch.clamp(dist / ts.v_max[:, 0], min=1.0).unsqueeze(-1)
    ebar = s.vel_ema[:, 0] if point_mass else v
    r_drone = 0.2 if scene == "outdoor" else 0.14
    points, _ = nearest_points(ts.scene, s.position, include_ceiling=scene == "room")
    offsets = (points - s.position.unsqueeze(2))[:, 0]
    sc = ts.scene  # disabled obstacles (cleared from the start and target) are far away
    enabled = [sc.sphere_enabled, sc.box_enabled, sc.cyl_enabled]
    if scene == "room":
        enabled.append(torch.ones_like(sc.sphere_enabled[:, :1]))  # the ceiling
    d_all = torch.where(torch.cat(enabled, 1), offsets.norm(dim=-1), math.inf)
    d_obst = d_all.amin(-1)
    coll = (d_obst < r_drone) | (p[:, 2] - r_drone < ts.scene.ground_z)
    err = (ebar - tvel).norm(dim=-1)
    want = {
        "vel": torch.where(err < 1, 0.5 * err**2, err - 0.5),  # Huber, β = 1
        "oa": _oa_term(offsets, d_all, v, r_drone),
        "coll": coll.double(),
    }
    if point_mass:
        lo, hi = core.action_low[:, 0], core.action_high[:, 0]
        u_w = _rot_z(yaw_before, lo + (hi - lo) * (action + 1) / 2)  # local action frame
        a = s.thrust_acc[:, 0]
        want["jerk"] = ((u_w - a) ** 2).sum(-1) + 5 * (u_w.norm(dim=-1) - a.norm(dim=-1)) ** 2
        want["pos"] = 1 - torch.exp(-dist)
        want["z"] = 1 - torch.exp(-(p[:, 2] - ts.target[:, 0, 2]).abs())
        want["arrive"] = (dist >= 0.5).double()
    else:
        want["jerk"] = s.body_rate[:, 0].norm(dim=-1)
        want["pos"] = -torch.exp(-dist)  # pos_q
    assert set(info["reward_terms"]) == set(want)
    for name, value in want.items():
        torch.testing.assert_close(
            info["reward_terms"][name], value, msg=lambda m, name=name: f"{name}: {m}"
        )
        torch.testing.assert_close(
            info["diff_reward_terms"][name], value, msg=lambda m, name=name: f"{name}: {m}"
        )
    assert want["oa"].abs().max() > 1e-4 and want["jerk"].abs().max() > 1e-4
    # Both channels are the SPEC.md 7.3 weightings of these terms.
    loss_w, reward_w, constant = SPEC_WEIGHTS[case]
    expect_r = constant - sum(w * want[k] for k, w in reward_w.items())
    expect_l = sum(w * want[k] for k, w in loss_w.items())
    torch.testing.assert_close(reward, expect_r)
    torch.testing.assert_close(info["diff_reward"], -expect_l)
    # The state observation is Position Control's layout (SPEC.md 7.3).
    yaw = _yaw(s.quat[:, 0])
    obs = core.get_obs()["state"]
    torch.testing.assert_close(obs[:, :3], _rot_z(yaw, tvel, -1.0))
    torch.testing.assert_close(obs[:, -3:], _rot_z(yaw, v, -1.0))


def _sdf_distances(scene, p):
    """Distances ``[N, M]`` from points ``p`` ``[N, 3]`` to every enabled solid, written as
    signed-distance formulas (independent of the clamp-based nearest points of the package)."""
    out = []
    d = (p.unsqueeze(1) - scene.sphere_center).norm(dim=-1) - scene.sphere_radius
    out.append(torch.where(scene.sphere_enabled, d.clamp_min(0), math.inf))
    local = torch.einsum("nmji,nmj->nmi", scene.box_rot, p.unsqueeze(1) - scene.box_center)
    d = (local.abs() - scene.box_half).clamp_min(0).norm(dim=-1)
    out.append(torch.where(scene.box_enabled, d, math.inf))
    rel = p.unsqueeze(1) - scene.cyl_center
    dxy = (rel[..., :2].norm(dim=-1) - scene.cyl_radius).clamp_min(0)
    dz = (rel[..., 2].abs() - scene.cyl_half_height).clamp_min(0)
    out.append(torch.where(scene.cyl_enabled, torch.hypot(dxy, dz), math.inf))
    out.append((scene.ceiling_z - p[:, 2]).clamp_min(0).unsqueeze(1))  # inf without a ceiling
    return torch.cat(out, dim=1)


@pytest.mark.parametrize("scene", ["outdoor_mixed", "room"])
def test_collisions_against_brute_force(scene):
    """Collision = surface distance < r_drone (any obstacle, wall or ceiling) or below the ground
    + r_drone, checked at points scattered around the obstacles of every env."""
    n = 16
    env = make(n=n, scene={"preset": scene}, sensor="relpos", dtype="float64", seed=12)
    env.reset(seed=12)
    core = env.unwrapped.core
    ts = core.task_state
    sc = ts.scene
    r_drone = 0.2 if scene != "room" else 0.14
    centres = torch.cat([sc.sphere_center, sc.box_center, sc.cyl_center], 1)  # [N, M, 3]
    gen = torch.Generator().manual_seed(0)
    hits = misses = 0
    for k in range(24):
        j = torch.randint(0, centres.shape[1], (n,), generator=gen)
        p = centres[torch.arange(n), j] + torch.randn(n, 3, generator=gen, dtype=torch.float64)
        if k % 4 == 0:  # near the ground (and the room's ceiling)
            p[:, 2] = sc.ground_z + r_drone * (2 * torch.rand(n, generator=gen) - 0.5)
        elif k % 4 == 1 and scene == "room":
            p[:, 2] = sc.ceiling_z - r_drone * (2 * torch.rand(n, generator=gen) - 0.5)
        dist = _sdf_distances(sc, p).amin(-1)
        want = (dist < r_drone) | (p[:, 2] - r_drone < sc.ground_z)
        state = dataclasses.replace(core.state, position=p.unsqueeze(1).contiguous())
        out = core.task.evaluate(state, state, ts, torch.zeros(n, dtype=torch.long))
        margin = (dist - r_drone).abs() > 1e-9  # skip points exactly on the boundary
        assert torch.equal(out.terminated[margin], want[margin])
        assert torch.equal(out.reward_terms["coll"][:, 0][margin], want[margin].double())
        hits, misses = hits + int(want.sum()), misses + int((~want).sum())
    assert hits > 40 and misses > 40  # both outcomes are exercised


def test_time_limits_and_default_camera():
    """max_time 30 s -> 900 steps (SPEC.md 12.11) in both scenes; default camera 9×16,
    hfov 86°, pinhole vfov 55.35759°, 5 m range (SPEC.md 5.3)."""
    for env_id in (OA, ROOM):
        core = make(env_id, n=1).unwrapped.core
        assert core.max_steps == 900
        cfg = core.task.sensor.cfg
        assert (cfg.height, cfg.width, cfg.hfov_deg, cfg.max_range) == (9, 16, 86.0, 5.0)
        assert cfg.vfov_deg == pytest.approx(55.35759, abs=1e-5)
    assert make(n=1, max_time=2.0).unwrapped.core.max_steps == 60


@pytest.mark.parametrize("dynamics", ["pmc", "quad"])
def test_privileged_state_gradient_only_through_velocity_and_acceleration(dynamics):
    """SPEC.md 7.3: in final_state only v and a_total | ω carry gradient; perception, nearest
    points, p* − p and q are detached. The loss's gradient reaches the action."""
    env = make(n=3, dynamics=dynamics, seed=6, dtype="float64")
    env.reset(seed=6)
    a = torch.full((3, env.single_action_space.shape[0]), 0.1, dtype=torch.float64)
    a = a.requires_grad_(True)
    env.step(a)
    _, _, _, _, info = env.step(torch.zeros_like(a))
    final = info["final_state"]
    m3 = final.shape[1] - 13
    grads = []
    for k in range(final.shape[1]):
        (g,) = torch.autograd.grad(final[:, k].sum(), a, retain_graph=True, allow_unused=True)
        grads.append(0.0 if g is None else g.abs().sum().item())
    grads = torch.tensor(grads)
    assert torch.all(grads[: m3 + 7] == 0)  # perception, nearest points, p* − p, q
    assert torch.all(grads[m3 + 7 : m3 + 10] > 0)  # v
    assert grads[m3 + 10 :].sum() > 0  # a_total (point mass) or ω (quad)


@pytest.mark.parametrize("scene", ["outdoor", "room"])
def test_relpos_is_the_k_nearest_surface_points_in_the_local_frame(scene):
    """SPEC.md 5.5: vectors to the nearest surface points of the K nearest obstacles (walls and
    the room's ceiling included, ground excluded), ascending distance, in the local frame."""
    k, n = 6, 5
    env = make(n=n, scene={"preset": scene}, sensor="relpos", relpos={"k": k}, dtype="float64",
               seed=9)  # fmt: skip
    env.reset(seed=9)
    core = env.unwrapped.core
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for _ in range(3):
            obs, _, term, trunc, _ = env.step(torch.rand((n, 3), generator=gen) * 2 - 1)
    assert not (term | trunc).any()
    s, sc = core.state, core.task_state.scene
    points, _ = nearest_points(sc, s.position, include_ceiling=scene == "room")
    offsets = (points - s.position.unsqueeze(2))[:, 0]  # [N, M, 3], world
    enabled = [sc.sphere_enabled, sc.box_enabled, sc.cyl_enabled]
    if scene == "room":
        enabled.append(torch.ones_like(sc.sphere_enabled[:, :1]))
    d = torch.where(torch.cat(enabled, 1), offsets.norm(dim=-1), math.inf)
    order = d.argsort(dim=-1)[:, :k]
    picked = offsets.gather(1, order.unsqueeze(-1).expand(n, k, 3))
    w, x, y, z = s.quat[:, 0].unbind(-1)
    yaw = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    c, sn = yaw.cos()[:, None], yaw.sin()[:, None]
    local = torch.stack(
        [c * picked[..., 0] + sn * picked[..., 1], -sn * picked[..., 0] + c * picked[..., 1],
         picked[..., 2]], -1,
    )  # fmt: skip
    torch.testing.assert_close(obs["perception"], local)
    dist = obs["perception"].norm(dim=-1)
    assert torch.all(dist[:, 1:] >= dist[:, :-1] - 1e-12)  # ascending
    ground_gap = s.position[:, 0, 2] - sc.ground_z
    assert not torch.isclose(dist, ground_gap.unsqueeze(-1)).any()  # the ground is excluded


def test_arrival_truncates_with_success_and_height_bound():
    """SPEC.md 7.1/7.3: arrival (‖p − p*‖ < 0.5) truncates wait_before_truncate after the first
    arrival, with success; |p_z| > H truncates (no success), |p_x| ≤ 1.5 L does not."""
    env = make(n=2, seed=5, randomize=False, wait_before_truncate=0.21, sensor="relpos")
    env.reset(seed=5)
    core = env.unwrapped.core
    hover = torch.tensor([[0.0, 0.0, -0.5095]]).expand(2, 3)  # normalized hover (SPEC.md 12.2)
    place(env, core.task_state.target[:, 0])
    flags = []
    for _ in range(8):
        _, _, term, trunc, info = env.step(hover)
        assert not term.any()
        flags.append(bool(trunc.all()))
        if trunc.any():
            break
    # first arrival at t = 1 (dt); truncation when t dt > dt + 0.21 s: t = 8
    assert flags == [False] * 7 + [True]
    assert info["success"].all() and info["episode_stats"]["success"].all()
    env.reset(seed=5)
    H = core.task.spec.height_scale * core.task_state.half_size
    place(env, torch.stack([torch.zeros(2), torch.zeros(2), H + 0.1], -1))
    _, _, term, trunc, info = env.step(hover)
    assert trunc.all() and not term.any() and not info["success"].any()
    place(env, [[37.0, 0.0, 0.0], [0.0, -37.0, 0.0]])  # inside 1.5 L = 37.5
    out = core.task.evaluate(
        core.state, core.state, core.task_state, torch.zeros(2, dtype=torch.long)
    )
    assert not out.truncated.any()


@pytest.mark.parametrize(
    "options",
    [
        {"camera": {"depth_mode": "z", "height": 16, "width": 16}},
        {"camera": {"noise_std": 0.05, "dropout": 0.1}},
        {"camera": {"normalize": False, "max_range": 8.0}},
    ],
    ids=["z", "noise", "metric"],
)
def test_check_env_camera_variants(options):
    """The issue's camera overrides: observations stay inside their spaces (no-return pixels
    of normalized z-mode / noisy images used to read −1e−8, below the Box(0, 1) bound)."""
    env = gym.make(OA, sensor="camera", **options)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    venv = make(n=4, seed=1, **options)
    obs, _ = venv.reset(seed=1)
    space = venv.single_observation_space["perception"]
    with torch.no_grad():
        for _ in range(3):
            assert space.contains(obs["perception"][0].numpy())
            obs, *_ = venv.step(torch.zeros(4, 3))


def test_reset_seed_replays_noisy_sensors_and_autoresets():
    """reset(seed) alone fixes the trajectory (SPEC.md 4.2, 12.11): depth noise, dropout, IMU
    noise and autoreset scenes come from the env's generator, whatever the construction seed."""

    def rollout(ctor_seed, seed):
        env = make(n=4, seed=ctor_seed, camera={"noise_std": 0.05, "dropout": 0.1},
                   imu_in_obs=True, max_episode_steps=4)  # fmt: skip
        obs, _ = env.reset(seed=seed)
        out = [obs["perception"].clone(), obs["state"].clone()]
        gen = torch.Generator().manual_seed(0)
        with torch.no_grad():
            for _ in range(9):  # two autoresets
                obs, r, *_ = env.step(torch.rand(4, 3, generator=gen) * 2 - 1)
                out += [obs["perception"].clone(), obs["state"].clone(), r.clone()]
        return out

    a, b = rollout(1, 7), rollout(2, 7)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    c = rollout(1, 8)
    assert not torch.equal(a[0], c[0]) and not torch.equal(a[-3], c[-3])


@pytest.mark.parametrize("sensor", ["camera", "relpos"])
def test_check_vector_env_with_obs_with_grad(sensor):
    """obs_with_grad=True: the state entry carries the graph, the perception never does."""
    env = make(n=4, sensor=sensor, obs_with_grad=True, max_episode_steps=5)
    check_vector_env(env, seed=0, steps=8)


def test_checker_rejects_a_differentiable_perception():
    class GradPerception(gym.vector.VectorEnv):
        def __init__(self):
            self.inner = make(n=4, obs_with_grad=True, max_episode_steps=5)
            for name in (
                "num_envs",
                "device",
                "single_observation_space",
                "observation_space",
                "single_action_space",
                "action_space",
                "single_state_space",
                "state_space",
                "max_episode_steps",
                "metadata",
                "autoreset_mode",
            ):
                setattr(self, name, getattr(self.inner, name))  # fmt: skip

        def reset(self, *, seed=None, options=None):
            return self.inner.reset(seed=seed, options=options)

        def detach(self):
            self.inner.detach()

        def step(self, actions):
            obs, *rest = self.inner.step(actions)
            if actions.requires_grad:  # a graph-carrying perception
                obs = dict(obs, perception=obs["perception"] + 0 * actions.sum())
            return (obs, *rest)

    message = r"obs\['perception'\]\.requires_grad is True, expected False \(obs_with_grad=True\)"
    with pytest.raises(AssertionError, match=message):
        check_vector_env(GradPerception(), seed=0, steps=8, obs_with_grad=True)
