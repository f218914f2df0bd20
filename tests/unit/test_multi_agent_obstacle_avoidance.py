"""Multi-agent Obstacle Avoidance (SPEC.md 7.5): formation, visibility, layout, events, gradients.

Sensor images with the other drones are checked against the plain sensor rendering a scene
that holds the other drones as extra spheres; layouts and episodes against per-world loops.
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import pytest
import torch
from conftest import DYNAMICS

from diffaero_envs.math.rotations import quat_to_rotmat
from diffaero_envs.scene.obstacles import build_scene, nearest_offsets
from diffaero_envs.tasks.multi_agent_obstacle_avoidance import DroneAwareCaster
from diffaero_envs.testing import check_vector_env

MA_OA = "DiffAero/MultiAgentObstacleAvoidance-v0"
EMPTY = {"scene": {"n_spheres": 0, "n_boxes": 0, "n_cylinders": 0}}  # a scene without obstacles


def make(num_envs: int = 4, n_agents: int = 3, dynamics: str = "pmc", **kwargs):
    return gym.make_vec(
        MA_OA,
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        n_agents=n_agents,
        dynamics=dynamics,
        **kwargs,
    )


def evaluate_at(env, position: torch.Tensor, steps: int = 1):
    """The task's step outcome with the drones moved to ``position`` ``[N, n, 3]``."""
    core = env.core
    state = dataclasses.replace(core.state, position=position.to(env.dtype))
    count = torch.full((core.num_envs,), steps, dtype=torch.long)
    return state, core.task.evaluate(core.state, state, core.task_state, count)


def camera_axis(env, agent: int) -> torch.Tensor:
    """World direction of agent ``agent``'s optical axis in world 0, ``[3]``."""
    core = env.core
    rot = quat_to_rotmat(core.state.quat[0, agent]) @ core.task_state.mount[0, agent]
    return rot[:, 0]


# ----------------------------------------------------------------------------------------------
# every dynamics model and sensor
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_every_dynamics_model_constructs_and_steps(dynamics):
    env = make(3, 3, dynamics, seed=0)
    obs, info = env.reset(seed=0)
    act = env.core.action_dim
    assert env.action_space.shape == (3, 3, act)
    width = 9 if dynamics in ("pmc", "pmd") else 10
    assert obs["state"].shape == (3, 3, width + 12)
    assert obs["perception"].shape == (3, 3, 1, 9, 16)
    assert info["state"].shape == (3, 16 * 3 + 3 * 30 * 3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        action = torch.rand(env.action_space.shape, generator=gen) * 2 - 1
        obs, reward, term, trunc, info = env.step(action)
    assert reward.shape == (3, 3) and term.shape == trunc.shape == (3,)
    assert torch.isfinite(obs["state"]).all() and torch.isfinite(reward).all()
    torch.testing.assert_close(info["team_reward"], reward.sum(-1))
    torch.testing.assert_close(info["team_diff_reward"], info["diff_reward"].sum(-1))


@pytest.mark.parametrize(
    ("sensor", "shape"), [("camera", (1, 4, 6)), ("lidar", (1, 5, 36)), ("relpos", (17 + 2, 3))]
)
def test_sensors_room_and_vector_env_checker(sensor, shape):
    env = make(
        3, 3, "quad", scene={"preset": "room"}, sensor=sensor, camera={"height": 4, "width": 6}
    )
    assert env.single_observation_space["perception"].shape == (3, *shape)
    check_vector_env(env, seed=0, steps=6)


# ----------------------------------------------------------------------------------------------
# the other drones in the sensors
# ----------------------------------------------------------------------------------------------
def test_a_drone_in_front_of_the_camera_lowers_the_depth_at_the_image_centre():
    env = make(1, 2, "quad", dtype="float64", randomize=False, seed=0, **EMPTY)
    env.reset(seed=0)
    p0 = env.core.state.position[0, 0]
    axis = camera_axis(env, 0)
    far = torch.stack((p0, p0 - 20.0 * axis)).unsqueeze(0)  # drone 1 far behind drone 0
    _, alone = evaluate_at(env, far)
    image = alone.task_state.perception[0, 0]  # [H, W] normalized depth, 0 = nothing
    assert float(image.max()) == 0.0  # no obstacles, no ground in range, not itself
    near = torch.stack((p0, p0 + 1.5 * axis)).unsqueeze(0)  # 1.5 m in front
    _, seen = evaluate_at(env, near)
    image = seen.task_state.perception[0, 0]
    centre = image[3:6, 6:10]  # the rays around the optical axis (9 x 16 image)
    expected = 1.0 - (1.5 - 0.2) / 5.0  # the sphere surface, r_drone = 0.2 m
    assert float(centre.max()) == pytest.approx(expected, abs=0.01)
    assert float(image[0, 0]) == 0.0 and float(image[-1, -1]) == 0.0  # corners miss it
    assert float(seen.task_state.perception[0, 1].max()) == 0.0  # drone 1 looks away


@pytest.mark.parametrize("sensor", ["camera", "lidar"])
def test_images_equal_the_plain_sensor_on_a_scene_with_the_other_drones(sensor):
    """Each agent's image = the sensor alone on obstacles + the other drones as spheres."""
    n, a = 3, 4
    env = make(n, a, "pmc", dtype="float64", sensor=sensor, seed=1, scene={"preset": "room"})
    env.reset(seed=1)
    task, ts = env.core.task, env.core.task_state
    gen = torch.Generator().manual_seed(3)
    centre = env.core.state.position.mean(1, keepdim=True)
    position = centre + (torch.rand(n, a, 3, generator=gen, dtype=torch.float64) - 0.5) * 3.0
    quat = env.core.state.quat
    images = task.render(ts.scene, position, quat, ts.mount, None)
    caster = task.sensor.caster
    assert isinstance(caster, DroneAwareCaster)
    s = ts.scene
    try:
        task.sensor.caster = caster.inner  # the plain sensor
        for i in range(a):
            others = [j for j in range(a) if j != i]
            centres = torch.cat((s.sphere_center, position[:, others]), dim=1)
            radii = torch.cat((s.sphere_radius, torch.full((n, a - 1), task.r_drone).double()), 1)
            on = torch.cat((s.sphere_enabled, torch.ones(n, a - 1, dtype=torch.bool)), 1)
            scene = build_scene(
                centres, radii, s.box_center, s.box_half, s.box_rot, s.cyl_center,
                s.cyl_radius, s.cyl_half_height, s.ground_z, s.ceiling_z,
                on, s.box_enabled, s.cyl_enabled,
            )  # fmt: skip
            ref = task.sensor.render(
                scene, position[:, i : i + 1], quat_to_rotmat(quat[:, i : i + 1]),
                ts.mount[:, i : i + 1],
            )  # fmt: skip
            torch.testing.assert_close(images[:, i], ref[:, 0], rtol=0, atol=1e-9)
    finally:
        task.sensor.caster = caster
    assert bool((images > 0).any())


def test_relpos_and_oa_shaping_see_the_other_drones():
    env = make(1, 3, "pmc", dtype="float64", sensor="relpos", **EMPTY)
    env.reset(seed=0)
    p = torch.tensor([[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, -4.0, 0.0]]], dtype=torch.float64)
    state, out = evaluate_at(env, p)
    yaw_frame = env.core.state.yaw_cos_sin()
    assert env.core.task.relpos_k == 2  # no obstacles: the two other drones
    rel = env.core.task.perception(state, out.task_state)[0, 0]  # agent 0, local frame
    c, s = (x[0, 0] for x in yaw_frame)
    world = torch.stack((c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1], rel[:, 2]))
    torch.testing.assert_close(world.T, torch.tensor([[1.8, 0.0, 0.0], [0.0, -3.8, 0.0]]).double())
    # moving toward a drone raises the avoidance term of SPEC.md 7.3
    v = torch.zeros(1, 3, 3, dtype=torch.float64)
    v[0, 0, 0] = 2.0
    moving = dataclasses.replace(state, velocity=v, vel_ema=v)
    _, still = evaluate_at(env, p)
    ts = env.core.task_state
    out = env.core.task.evaluate(env.core.state, moving, ts, torch.ones(1, dtype=torch.long))
    assert float(out.reward_terms["oa"][0, 0]) > float(still.reward_terms["oa"][0, 0]) + 0.1


def test_oa_ground_makes_the_ground_count_in_the_avoidance_term():
    """Drones far apart descending at 1 m and 5 m above the ground: ``oa`` = v_z·κ(height)."""
    out = {}
    for flag in (False, True):
        env = make(
            1, 3, "pmc", dtype="float64", sensor="relpos", rewards={"oa_ground": flag}, **EMPTY
        )
        env.reset(seed=0)
        z = float(env.core.task_state.scene.ground_z[0]) + 1.0
        p = torch.tensor([[[0.0, 0.0, z], [8.0, 0.0, z + 4], [0.0, -8.0, z + 4]]]).double()
        state, _ = evaluate_at(env, p)
        v = torch.zeros(1, 3, 3, dtype=torch.float64)
        v[0, :, 2] = -2.0
        moving = dataclasses.replace(state, velocity=v, vel_ema=v)
        count = torch.ones(1, dtype=torch.long)
        oa = env.core.task.evaluate(env.core.state, moving, env.core.task_state, count)
        out[flag] = oa.reward_terms["oa"][0]
    kappa = [math.exp(-(h - (0.2 + 0.2))) for h in (1.0, 5.0, 5.0)]  # r_drone 0.2 outdoors
    torch.testing.assert_close(out[True], 2.0 * torch.tensor(kappa).double(), rtol=1e-6, atol=0)
    assert float(out[False].abs().max()) < 1e-9  # the other drones are far away


# ----------------------------------------------------------------------------------------------
# episodes
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scene", ["outdoor", "room"])
def test_formation_starts_targets_and_clear_obstacles(scene):
    n, a = 32, 4
    env = make(n, a, "pmc", dtype="float64", scene={"preset": scene}, seed=2)
    env.reset(seed=2)
    core, ts = env.core, env.core.task_state
    start, target = core.state.position, ts.target
    radius = 1.2 / (2 * math.sin(math.pi / a))
    for points in (start, target):
        offsets = points - points.mean(1, keepdim=True)
        torch.testing.assert_close(
            offsets[..., :2].norm(dim=-1), torch.full((n, a), radius).double()
        )
        assert bool((offsets[..., 2].abs() < 1e-12).all())
        edges = (points - points.roll(-1, dims=1)).norm(dim=-1)
        torch.testing.assert_close(edges, torch.full_like(edges, 1.2))
    shift = target - start  # the same polygon (angle φ) at both ends
    torch.testing.assert_close(shift, shift[:, :1].expand_as(shift))
    L = ts.half_size.view(n, 1)
    H = 0.25 * L
    assert bool((start[..., :2].abs() <= L.unsqueeze(-1) - 0.5 + 1e-9).all())
    assert bool((start[..., 2].abs() <= H - 0.5 + 1e-9).all())
    assert bool((target[..., :2].abs() <= L.unsqueeze(-1) - 0.5 + 1e-9).all())
    # far target: d_min of SPEC.md 7.3, scaled with the xy ranges shrunk by the radius
    d_min = (2 * (L - 1) ** 2 + (H - 1) ** 2).sqrt().squeeze(-1)
    shrink = (L.squeeze(-1) - 0.5 - radius) / (L.squeeze(-1) - 0.5)
    assert bool((shift[:, 0].norm(dim=-1) > shrink * d_min).all())
    # every enabled random obstacle keeps the clearance from every start and target
    ends = torch.cat((start, target), dim=1)
    _, dist = nearest_offsets(ts.scene, ends, include_ceiling=False)
    walls = core.task.spec.n_walls
    S = core.task.spec.n_spheres
    random = torch.cat((dist[..., :S], dist[..., S + walls :]), dim=-1)
    assert bool((random >= core.task.spec.clearance).all())  # disabled ones read +inf
    assert not bool(core.step(torch.zeros(env.action_space.shape))[2].any())  # no hit at t = 1


# ----------------------------------------------------------------------------------------------
# layout
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dynamics", ["pmd", "simple_quad"])
def test_observation_and_global_state_layout_against_a_loop(dynamics):
    n, a = 3, 3
    env = make(n, a, dynamics, dtype="float64", sensor="relpos", seed=4)
    env.reset(seed=4)
    gen = torch.Generator().manual_seed(0)
    for _ in range(2):
        obs, *_ = env.step(torch.rand(env.action_space.shape, generator=gen).double() * 2 - 1)
    st, ts = env.core.state, env.core.task_state
    own = 9 if dynamics == "pmd" else 10
    c, s = st.yaw_cos_sin()
    for w in range(n):
        for i in range(a):
            ref = []
            for j in (j for j in range(a) if j != i):
                for x in (st.position, st.velocity):
                    d = x[w, j] - x[w, i]
                    ci, si = c[w, i], s[w, i]
                    ref += [ci * d[0] + si * d[1], -si * d[0] + ci * d[1], d[2]]
            torch.testing.assert_close(obs["state"][w, i, own:], torch.stack(ref))
    state = env.get_state()
    last = st.acc_total if dynamics == "pmd" else st.body_rate
    for w in range(n):
        per_agent = [
            torch.cat([st.position[w, k], st.quat[w, k], st.velocity[w, k], last[w, k],
                       ts.target[w, k]])
            for k in range(a)
        ]  # fmt: skip
        ref = torch.cat([*per_agent, ts.nearest[w].reshape(-1)])
        torch.testing.assert_close(state[w], ref)


def test_sorted_global_state_orders_each_agents_obstacles_nearest_first():
    n, a = 2, 3
    env = make(n, a, "pmc", dtype="float64", sensor="relpos", seed=4, privileged_layout="sorted")
    env.reset(seed=4)
    gen = torch.Generator().manual_seed(0)
    for _ in range(2):
        env.step(torch.rand(env.action_space.shape, generator=gen).double() * 2 - 1)
    st, ts = env.core.state, env.core.task_state
    m = env.core.task.n_obstacles
    state = env.get_state()
    assert state.shape == (n, 16 * a + (3 * m + 1) * a)
    for w in range(n):
        for k in range(a):
            block = state[w, 16 * a + k * (3 * m + 1) :][: 3 * m + 1]
            order = sorted(range(m), key=lambda j: ts.dist[w, k, j].item())
            ref = [ts.nearest[w, k, j] for j in order]
            ground = st.position[w, k, 2] - ts.scene.ground_z[w]
            torch.testing.assert_close(block, torch.cat([*ref, ground.view(1)]))


def test_privileged_grad_passes_each_agents_position_gradient_through_the_global_state():
    n, a = 2, 3
    env = make(n, a, "pmc", dtype="float64", sensor="relpos", seed=4, privileged_grad=True)
    env.reset(seed=4)
    core = env.core
    m = core.task.n_obstacles
    position = core.state.position.clone().requires_grad_()
    state = dataclasses.replace(core.state, position=position)
    glob = core.task.privileged_state(state, core.task_state)
    # get_state runs the same privileged_state kernel on the same inputs: bit equal
    torch.testing.assert_close(glob.detach(), env.get_state(), rtol=0, atol=0)
    enabled = torch.isfinite(core.task_state.dist).sum(-1, keepdim=True)  # [N, n, 1]
    agents = glob[:, : 16 * a].view(n, a, 16)
    (grad,) = torch.autograd.grad(agents[..., :3].sum(), position, retain_graph=True)
    torch.testing.assert_close(grad, torch.ones_like(grad))  # p itself
    (grad,) = torch.autograd.grad(glob[:, 16 * a :].view(n, a, m, 3).sum(), position)
    torch.testing.assert_close(grad, -enabled.double().expand(n, a, 3))  # nearest − p


# ----------------------------------------------------------------------------------------------
# events, rewards, gradients
# ----------------------------------------------------------------------------------------------
def test_inter_agent_and_obstacle_collisions_terminate_and_count_in_both_channels():
    env = make(3, 3, "quad", dtype="float64", seed=0, **EMPTY)
    env.reset(seed=0)
    p = torch.tensor([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 4.0, 0.0]], dtype=torch.float64)
    p = p.expand(3, 3, 3).clone()
    p[1, 1] = torch.tensor([0.0, 0.29, 0.0])  # agents 0, 1 of world 1 collide
    p[2, 2, 2] = env.core.task_state.scene.ground_z[2] + 0.1  # agent 2 of world 2 hits ground
    _, out = evaluate_at(env, p)
    assert out.terminated.tolist() == [False, True, True]
    coll = [[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    assert out.reward_terms["coll"].tolist() == coll
    assert out.loss_terms["coll"].tolist() == coll
    family_reward = env.core.task.reward_weights
    expected = env.core.task.reward_constant - sum(
        w * out.reward_terms[k] for k, w in family_reward.items()
    )
    torch.testing.assert_close(out.reward, expected)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_agent_diff_reward_reaches_its_own_earlier_actions_only(dynamics):
    n, a = 2, 3
    env = make(n, a, dynamics, dtype="float64", seed=0, camera={"height": 3, "width": 4})
    env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    a0 = torch.rand(env.action_space.shape, generator=gen, dtype=torch.float64) * 0.2
    a0.requires_grad_(True)
    env.step(a0)
    env.step(torch.rand(env.action_space.shape, generator=gen, dtype=torch.float64) * 0.2)
    _, _, term, trunc, info = env.step(torch.zeros(env.action_space.shape, dtype=torch.float64))
    assert not bool((term | trunc).any())
    for k in range(a):
        (g,) = torch.autograd.grad(info["diff_reward"][:, k].sum(), a0, retain_graph=True)
        assert bool((g[:, k] != 0).any(-1).all()), f"agent {k}: no gradient to its own action"
        others = [j for j in range(a) if j != k]
        assert not bool(g[:, others].any()), f"agent {k}: gradient to another agent's action"
    env.detach()


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="n_agents must be >= 2"):
        make(2, 1)
    with pytest.raises(TypeError, match="n_agents must be an integer"):
        make(2, 2.0)
    with pytest.raises(ValueError, match="does not fit in the scene"):
        make(2, 16, scene={"preset": "room"})
    with pytest.raises(ValueError, match=r"relpos.k must be in \[1, 32\]"):
        make(2, 3, sensor="relpos", relpos={"k": 33})
    with pytest.raises(ValueError, match="must exceed collision_radius"):
        make(2, 3, formation_edge=0.2)
    with pytest.raises(ValueError, match="no one-world gym.make view"):
        gym.make(MA_OA)
    assert make(2, 3, sensor="relpos", relpos={"k": 32}).single_observation_space[
        "perception"
    ].shape == (
        3,
        32,
        3,
    )
