"""The depth-camera racing variant (SPEC.md 7.4 ``RacingDepth``): ray-castable gates, the
rendered ground, the dict observation and its first image after a reset."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import POINT_MASS

from diffaero_envs.core.batched_env import BatchedEnv
from diffaero_envs.math.rotations import quat_from_yaw
from diffaero_envs.tasks.racing import Racing, RacingConfig
from diffaero_envs.tasks.racing_depth import (
    RacingDepth,
    RacingDepthConfig,
    distinct_gates,
)

H, W, MAX_RANGE = 9, 16, 10.0
TAN_H = math.tan(math.radians(43.0))  # y of the outermost columns (hfov 86°)
TAN_V = TAN_H * H / W  # z of the outermost rows (pinhole vfov)


def make_core(dynamics: str = "pmc", num_envs: int = 1, **kwargs) -> BatchedEnv:
    kwargs.setdefault("randomize", False)  # nominal camera mount: identity
    config = RacingDepthConfig(num_envs=num_envs, dynamics=dynamics, seed=0, **kwargs)
    return BatchedEnv(RacingDepth, config)


def render_at(core: BatchedEnv, position, yaw: float = 0.0) -> torch.Tensor:
    """Metric depth [H, W] of env 0 at a level pose (m, capped at the range)."""
    p = torch.tensor(position, dtype=core.dtype).view(1, 1, 3).expand(core.num_envs, 1, 3)
    q = quat_from_yaw(torch.full((core.num_envs, 1), yaw, dtype=core.dtype))
    ts = core.task_state
    image = core.task.perception.render(p, q, ts.course, ts.mount)
    return (1.0 - image[0, 0]) * MAX_RANGE


def test_dict_observation_and_privileged_state(dynamics):
    core = make_core(dynamics, num_envs=3)
    obs, info = core.reset(seed=0)
    width = 6 if dynamics in POINT_MASS else 7
    assert set(obs) == {"state", "perception"}
    assert obs["state"].shape == (3, width) and obs["perception"].shape == (3, 1, H, W)
    assert info["state"].shape == (3, 34 + H * W)
    assert torch.all((obs["perception"] >= 0) & (obs["perception"] <= 1))
    # The privileged state is the state variant's 34 values followed by the image.
    state_task = Racing(RacingConfig(dynamics=dynamics, num_envs=3), core.model, core.device,
                        core.dtype)  # fmt: skip
    plain = dataclasses.replace(core.task_state, mount=None, depth=None)
    np.testing.assert_allclose(
        info["state"][:, :34], state_task.privileged_state(core.state, plain), atol=1e-6
    )
    np.testing.assert_allclose(info["state"][:, 34:], obs["perception"].flatten(1), atol=0)
    # state = [z_B | q, Rzᵀ v]: at the level hover start z_B = e3 / q = identity, v = 0.
    expected = [0, 0, 1, 0, 0, 0] if dynamics in POINT_MASS else [1, 0, 0, 0, 0, 0, 0]
    np.testing.assert_allclose(obs["state"], torch.tensor([expected] * 3).float(), atol=1e-6)


def test_a_gate_bar_at_a_known_distance():
    core = make_core()  # figure-eight; gate 3 at (0, 3, 1.5) with yaw 0
    d = 1.55 / TAN_H + 0.05  # column 0 (y = tan 43°) meets the bar's front face at y = 1.55
    depth = render_at(core, (-d, 3.0, 1.5))
    expected = (d - 0.05) * math.sqrt(1 + TAN_H**2)
    np.testing.assert_allclose(depth[H // 2, 0].item(), expected, rtol=1e-5)
    # Straight ahead the rays pass through the opening: nothing within the next 2.5 m.
    assert torch.all(depth[H // 2, 6:10] > 2.5)


def test_the_ground_is_rendered():
    gates = [(-3.0, -3.0, 1.5, 0.0), (3.0, -3.0, 1.5, math.pi)]
    core = make_core(gates=gates)
    depth = render_at(core, (-3.0, 3.0, 1.5))  # level, facing +x, nothing but the ground
    d = math.sqrt(1 + TAN_H**2 + TAN_V**2)  # length of the bottom-left ray (1, tan, −tan)
    np.testing.assert_allclose(depth[H - 1, 0].item(), 1.5 * d / TAN_V, rtol=1e-5)
    assert torch.all(depth[: H // 2] == MAX_RANGE)  # upper half: sky


def test_ground_contact_terminates():
    core = make_core()
    low = dataclasses.replace(core.state, position=torch.tensor([[[0.5, -3.0, 0.05]]]))
    high = dataclasses.replace(core.state, position=torch.tensor([[[0.5, -3.0, 0.2]]]))
    step = torch.ones(1, dtype=torch.long)
    out = core.task.evaluate(high, low, core.task_state, step)
    assert out.terminated.item() and out.reward_terms["coll"].item() == 1.0
    out = core.task.evaluate(low, high, core.task_state, step)
    assert not out.terminated.item()


def test_evaluate_renders_the_post_step_pose():
    core = make_core(num_envs=2)
    gen = torch.Generator().manual_seed(0)
    action = 2 * torch.rand((2, core.action_dim), generator=gen) - 1
    with torch.no_grad():
        _, _, _, _, info = core.step(action)
    ts = core.task_state
    fresh = core.task.perception.render(core.state.position, core.state.quat, None, ts.mount)
    torch.testing.assert_close(info["final_obs"]["perception"][:, 0], fresh[:, 0])


def test_autoreset_returns_the_new_start_image():
    core = make_core(num_envs=4, max_episode_steps=3, randomize=True)
    with torch.no_grad():
        for _ in range(3):
            obs, _, terminated, truncated, info = core.step(torch.zeros(4, core.action_dim))
    assert torch.all(terminated | truncated)
    ts = core.task_state
    level = quat_from_yaw(torch.zeros(4, 1))
    start = core.task.perception.render(core.state.position, level, None, ts.mount)
    torch.testing.assert_close(obs["perception"][:, 0], start[:, 0])
    assert not torch.equal(obs["perception"], info["final_obs"]["perception"])
    assert torch.all(obs["perception"].flatten(1).amax(-1) > 0)  # never an all-zero image
    assert not torch.allclose(ts.mount, torch.eye(3))  # mounts are randomized per episode


def test_random_courses_move_the_bars():
    core = make_core(num_envs=2, random_course=True, gate_pos_jitter=0.3)
    d = 1.55 / TAN_H + 0.05
    p = torch.tensor([-d, 3.0, 1.5]).view(1, 1, 3).expand(2, 1, 3)
    q = quat_from_yaw(torch.zeros(2, 1))
    ts = core.task_state
    images = core.task.perception.render(p, q, ts.course, ts.mount)
    assert not torch.equal(images[0], images[1])


def test_distinct_gates_merges_the_twice_passed_centre_gate():
    for dtype in (torch.float64, torch.float32):  # float32 rounds ±π apart in the last bit
        course = torch.tensor(RacingConfig().gates, dtype=dtype)
        assert distinct_gates(course).shape == (7, 4)
        assert distinct_gates(course[:3]).shape == (3, 4)


def test_gradients_flow_through_the_state_entry_only():
    core = make_core("quad", num_envs=2)
    action = torch.zeros((2, 4), requires_grad=True)
    _, _, _, _, info = core.step(action)
    final = info["final_obs"]
    assert final["state"].requires_grad and not final["perception"].requires_grad
    (grad,) = torch.autograd.grad(final["state"][:, 4:].sum(), action)
    assert grad.abs().sum() > 0


def test_racing_with_observation_depth_is_racing_depth():
    a = gym.make_vec("DiffAero/Racing-v0", num_envs=2, observation="depth")
    b = gym.make_vec("DiffAero/RacingDepth-v0", num_envs=2)
    assert a.single_observation_space == b.single_observation_space
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=5)
    for key in ("state", "perception"):
        torch.testing.assert_close(oa[key], ob[key])


def test_bad_camera_options_raise():
    with pytest.raises(ValueError, match="camera.max_range must be"):
        RacingDepthConfig(camera={"max_range": -1.0})
    with pytest.raises(ValueError, match="camera.hfov_deg must be"):
        gym.make("DiffAero/RacingDepth-v0", camera={"hfov_deg": 190.0})
    with pytest.raises(ValueError, match="no noise model"):
        RacingDepthConfig(camera={"noise_std": 0.1})
