"""Position Control values (SPEC.md 7.1, 7.2): observations, privileged state and reward terms.

Every expected value is recomputed here from the env's post-step state with the formulas of
SPEC.md written out in plain torch (ZYX yaw and Euler angles, the rotation matrix of a unit
quaternion, the Huber loss), so a flipped sign, a wrong frame or a dropped term in the task
fails. ``test_env_contract.py`` checks the weighted sums of these terms.
"""

from __future__ import annotations

import math

import pytest
import torch
from conftest import DYNAMICS, POINT_MASS, make_vec, random_actions

N = 6
F64 = torch.float64


pytestmark = pytest.mark.usefixtures("one_thread")


def yaw_of(q: torch.Tensor) -> torch.Tensor:
    w, x, y, z = q.unbind(-1)
    return torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def roll_pitch_of(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    w, x, y, z = q.unbind(-1)
    roll = torch.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = torch.asin((2 * (w * y - z * x)).clamp(-1 + 1e-6, 1 - 1e-6))
    return roll, pitch


def body_z(q: torch.Tensor) -> torch.Tensor:
    """Third column of R(q) for a unit q = (w, x, y, z)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], -1)


def to_local(yaw: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``RotZ(yaw)ᵀ v``."""
    c, s = yaw.cos(), yaw.sin()
    return torch.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]], -1)


def huber(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x < 1, 0.5 * x * x, x - 0.5)


def run(dynamics: str, obs_frame: str, steps: int = 4):
    """An env after ``steps`` random steps, with the pre-step yaw and action of the last one."""
    kw = {"point_mass": {"action_frame": "local"}} if dynamics in POINT_MASS else {}
    env = make_vec(dynamics, num_envs=N, seed=3, dtype="float64", obs_frame=obs_frame, **kw)
    env.reset(seed=3)
    gen = torch.Generator().manual_seed(11)
    for _ in range(steps):
        yaw_before = yaw_of(env.core.state.quat[:, 0])
        action = random_actions(env, gen)
        obs, reward, terminated, truncated, info = env.step(action)
    assert not (terminated | truncated).any()  # post-step state == env.core.state
    return env, action, yaw_before, obs, info


@pytest.mark.parametrize("obs_frame", ["local", "world"])
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_observation_and_privileged_state_values(dynamics, obs_frame):
    env, _, _, obs, info = run(dynamics, obs_frame)
    core = env.core
    s, ts = core.state, core.task_state
    p, v, q = s.position[:, 0], s.velocity[:, 0], s.quat[:, 0]
    delta = ts.target[:, 0] - p
    v_max = ts.v_max[:, 0]
    tvel = delta / torch.clamp(delta.norm(dim=-1) / v_max, min=1.0).unsqueeze(-1)
    assert (tvel.norm(dim=-1) <= v_max + 1e-12).all()
    yaw = yaw_of(q)
    if obs_frame == "local":
        tv, vel = to_local(yaw, tvel), to_local(yaw, v)
    else:
        tv, vel = tvel, v
    if dynamics in POINT_MASS and obs_frame == "local":
        middle = body_z(q)  # z_B in world coordinates (SPEC.md 7.1)
        # the body z axis of a point mass is its thrust direction (SPEC.md 3.4)
        thrust = s.thrust_acc[:, 0]
        torch.testing.assert_close(middle, thrust / thrust.norm(dim=-1, keepdim=True))
    else:
        middle = q
    expected = torch.cat([tv, middle, vel], -1)
    assert obs.shape == expected.shape
    torch.testing.assert_close(obs, expected, rtol=1e-10, atol=1e-10)
    last = s.acc_total[:, 0] if dynamics in POINT_MASS else s.body_rate[:, 0]
    priv = torch.cat([delta, q, v, last], -1)
    torch.testing.assert_close(info["state"], priv, rtol=1e-10, atol=1e-10)
    # final_obs of a non-reset env is the same observation, graph-carrying
    torch.testing.assert_close(info["final_obs"].detach(), expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_reward_term_values(dynamics):
    env, action, yaw_before, _, info = run(dynamics, "local")
    core = env.core
    s, ts = core.state, core.task_state
    p, v, q = s.position[:, 0], s.velocity[:, 0], s.quat[:, 0]
    delta = ts.target[:, 0] - p
    dist = delta.norm(dim=-1)
    tvel = delta / torch.clamp(dist / ts.v_max[:, 0], min=1.0).unsqueeze(-1)
    ebar = s.vel_ema[:, 0] if dynamics in POINT_MASS else v
    expected = {
        "vel": huber((ebar - tvel).norm(dim=-1)),
        "pos": 1 - torch.exp(-dist),
    }
    if dynamics in POINT_MASS:
        # jerk = ‖u_w − a'‖², u_w = RotZ(ψ_t) u: the local command rotated by the yaw at the
        # start of the step, u = lo + (hi − lo)(a + 1)/2
        lo, hi = core.action_low[:, 0], core.action_high[:, 0]
        u = lo + (hi - lo) * (action.clamp(-1, 1) + 1) / 2
        c, sn = yaw_before.cos(), yaw_before.sin()
        u_w = torch.stack([c * u[:, 0] - sn * u[:, 1], sn * u[:, 0] + c * u[:, 1], u[:, 2]], -1)
        expected["jerk"] = ((u_w - s.thrust_acc[:, 0]) ** 2).sum(-1)
    else:
        expected["jerk"] = s.body_rate[:, 0].norm(dim=-1)
        roll, pitch = roll_pitch_of(q)
        expected["att"] = roll**2 + pitch**2
    assert set(info["reward_terms"]) == set(expected)
    for name, want in expected.items():
        assert want.abs().max() > 1e-6, name  # a meaningful value
        for terms in (info["reward_terms"], info["diff_reward_terms"]):
            torch.testing.assert_close(terms[name], want, rtol=1e-9, atol=1e-12, msg=name)


def test_target_velocity_caps_at_v_max_and_points_at_the_target():
    env = make_vec("pmc", num_envs=64, seed=5, dtype="float64", obs_frame="world")
    obs, info = env.reset(seed=5)
    delta = info["state"][:, :3]
    tvel = obs[:, :3]
    v_max = env.core.task_state.v_max[:, 0]
    assert ((v_max >= 5) & (v_max <= 10)).all() and v_max.std() > 0.5
    far = delta.norm(dim=-1) > v_max
    assert far.any() and (~far).any()
    torch.testing.assert_close(tvel.norm(dim=-1)[far], v_max[far])
    torch.testing.assert_close(tvel[~far], delta[~far])  # near: the offset itself
    cos = (tvel * delta).sum(-1) / (tvel.norm(dim=-1) * delta.norm(dim=-1))
    torch.testing.assert_close(cos, torch.ones_like(cos))
    # starts lie in [−L + 0.5, L − 0.5]^3 around the target at the origin
    assert (delta.abs() <= 9.5).all() and delta.abs().max() > 8.0
    assert torch.equal(env.core.task_state.target, torch.zeros_like(env.core.task_state.target))
    assert math.isclose(env.core.dt, 1 / 30)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_gradient_flags_of_observation_and_privileged_state(dynamics):
    """SPEC.md 7.2: in final_state p* − p and q are detached, v and a_total | ω carry gradient;
    in final_obs the target velocity and the point-mass z_B / q are detached, v (and the quads'
    q) carry it."""
    env = make_vec(dynamics, num_envs=3, seed=4, dtype="float64", obs_frame="world")
    env.reset(seed=4)
    gen = torch.Generator().manual_seed(0)
    a = random_actions(env, gen, -0.5, 0.5).requires_grad_(True)
    env.step(a)
    _, _, _, _, info = env.step(random_actions(env, gen, -0.5, 0.5))

    def reaches(x: torch.Tensor) -> list[bool]:
        out = []
        for k in range(x.shape[1]):
            (g,) = torch.autograd.grad(x[:, k].sum(), a, retain_graph=True, allow_unused=True)
            out.append(g is not None and bool(g.abs().sum() > 0))
        return out

    state = reaches(info["final_state"])
    assert state[:7] == [False] * 7 and all(state[7:10])
    # (simple_quad without rate lag sets ω = ω_des of the last action: no path to the first)
    assert any(state[10:13]) or dynamics == "simple_quad"
    obs = reaches(info["final_obs"])
    quad = dynamics not in POINT_MASS
    assert obs[:3] == [False] * 3 and all(obs[7:10])
    assert any(obs[3:7]) if quad else obs[3:7] == [False] * 4


@pytest.mark.parametrize("align_yaw", ["vel_ema", "velocity", "target"])
@pytest.mark.parametrize("dynamics", POINT_MASS)
def test_point_mass_heading_follows_align_yaw(dynamics, align_yaw):
    """SPEC.md 3.4: q = (cos ψ_h/2, 0, 0, sin ψ_h/2) ⊗ q_tilt, ψ_h = atan2(e_y, e_x), with a
    tilt about a horizontal axis (no z part); e = vel_ema, v (post-step) or the target velocity
    (of the pre-step position)."""
    env = make_vec(
        dynamics, num_envs=N, seed=6, dtype="float64", point_mass={"align_yaw": align_yaw}
    )
    env.reset(seed=6)
    gen = torch.Generator().manual_seed(4)
    for _ in range(3):
        before = env.core.state.position[:, 0].clone()
        _, _, terminated, truncated, _ = env.step(random_actions(env, gen))
    assert not (terminated | truncated).any()
    s = env.core.state
    e = {
        "vel_ema": s.vel_ema[:, 0],
        "velocity": s.velocity[:, 0],
        "target": env.core.task_state.target[:, 0] - before,
    }[align_yaw]
    half = torch.atan2(e[:, 1], e[:, 0]) / 2
    q = s.quat[:, 0]
    w, x, y, z = q.unbind(-1)
    c, sn = half.cos(), half.sin()  # (c, 0, 0, −s) ⊗ q: the tilt quaternion
    tilt = torch.stack([c * w + sn * z, c * x + sn * y, c * y - sn * x, c * z - sn * w], -1)
    torch.testing.assert_close(tilt[:, 3], torch.zeros(N, dtype=F64), rtol=0, atol=1e-12)
    assert tilt[:, 1:3].norm(dim=-1).min() > 1e-3  # a real tilt
    torch.testing.assert_close(
        body_z(q), s.thrust_acc[:, 0] / s.thrust_acc[:, 0].norm(dim=-1, keepdim=True)
    )


@pytest.mark.parametrize("dynamics", ["pmc", "quad"])
def test_last_action_is_zero_after_every_reset(dynamics):
    """last_action_in_obs appends the last normalized action, zero after a reset (SPEC.md 7.1):
    after reset(), after a same-step autoreset (final_obs keeps it) and in masked-reset rows."""
    env = make_vec(dynamics, num_envs=4, seed=0, last_action_in_obs=True, max_episode_steps=2)
    obs, _ = env.reset(seed=0)
    width = env.single_action_space.shape[0]
    assert torch.all(obs[:, -width:] == 0)
    a = torch.linspace(-0.6, 0.6, 4 * width).view(4, width)
    obs, *_ = env.step(a)
    assert torch.equal(obs[:, -width:], a)
    obs, _, _, truncated, info = env.step(a)
    assert truncated.all() and torch.all(obs[:, -width:] == 0)
    assert torch.equal(info["final_obs"][:, -width:].detach(), a)
    env = make_vec(dynamics, num_envs=4, seed=0, last_action_in_obs=True, autoreset=False)
    env.reset(seed=0)
    env.step(a)
    mask = torch.tensor([True, False, True, False])
    obs, _ = env.reset(options={"reset_mask": mask})
    assert torch.all(obs[mask, -width:] == 0) and torch.equal(obs[~mask, -width:], a[~mask])
