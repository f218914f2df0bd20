"""Sensor models (SPEC.md 5.3-5.6): camera geometry and depth modes, LiDAR layout, IMU."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import pytest
import torch
from conftest import DYNAMICS, POINT_MASS, hover_physical, normalized

import diffaero_envs  # noqa: F401
from diffaero_envs.math.rotations import quat_from_euler_zyx, quat_to_rotmat
from diffaero_envs.scene.obstacles import build_scene
from diffaero_envs.sensors.camera import CameraConfig, DepthCamera, camera_pattern
from diffaero_envs.sensors.imu import ImuConfig, ImuState, imu_step, initial_imu_state
from diffaero_envs.sensors.lidar import Lidar, LidarConfig, lidar_pattern
from diffaero_envs.testing import check_vector_env

F64 = torch.float64


pytestmark = pytest.mark.usefixtures("one_thread")


def wall_scene(x: float = 3.0, n: int = 1, extra_spheres=()) -> object:
    """A large box whose face lies at ``x`` (normal −e1), no ground; optional spheres."""
    s_c = torch.tensor([s[0] for s in extra_spheres], dtype=F64).reshape(1, -1, 3)
    s_r = torch.tensor([s[1] for s in extra_spheres], dtype=F64).reshape(1, -1)
    return build_scene(
        s_c.expand(n, -1, -1),
        s_r.expand(n, -1),
        torch.tensor([[[x + 50.0, 0.0, 0.0]]], dtype=F64).expand(n, 1, 3),
        torch.tensor([[[50.0, 500.0, 500.0]]], dtype=F64).expand(n, 1, 3),
        torch.eye(3, dtype=F64).expand(n, 1, 3, 3),
        torch.zeros(n, 0, 3, dtype=F64),
        torch.zeros(n, 0, dtype=F64),
        torch.zeros(n, 0, dtype=F64),
        torch.full((n,), -math.inf, dtype=F64),
        torch.full((n,), math.inf, dtype=F64),
    )


def render(sensor, scene, rpy=(0.0, 0.0, 0.0), mount=None, p=(0.0, 0.0, 0.0)) -> torch.Tensor:
    n = scene.num_envs
    q = quat_from_euler_zyx(torch.tensor(rpy, dtype=F64)).expand(n, 1, 4)
    mount = torch.eye(3, dtype=F64).expand(n, 1, 3, 3) if mount is None else mount
    pos = torch.tensor(p, dtype=F64).expand(n, 1, 3)
    return sensor.render(scene, pos, quat_to_rotmat(q), mount)[:, 0]


# ----------------------------------------------------------------------------------------------
# camera (SPEC.md 5.3, 12.9)
# ----------------------------------------------------------------------------------------------
def test_camera_fov_and_corner_rays():
    cfg = CameraConfig()
    assert cfg.vfov_deg == pytest.approx(55.35759, abs=1e-5)
    assert CameraConfig(height=64, width=64).vfov_deg == pytest.approx(86.0)
    pattern, cos_gamma = camera_pattern(cfg)
    image = pattern.to_image(pattern.directions.movedim(-1, 0))  # [3, H, W]
    top_left = image[:, 0, 0]
    want = torch.tensor([1.0, 0.932515, 0.524540], dtype=F64)
    assert torch.allclose(top_left, want / want.norm(), atol=1e-6)
    # Outermost rays lie exactly on the FOV edges; row 0 is the top, column 0 the left.
    h = math.degrees(math.atan2(image[1, 4, 0], image[0, 4, 0]))
    v = math.degrees(math.atan2(image[2, 0, 7], image[0, 0, 7]))
    assert h == pytest.approx(43.0, abs=1e-9) and image[1, 4, -1] < 0
    assert v == pytest.approx(55.35759 / 2, abs=1e-5) and image[2, -1, 7] < 0
    assert pattern.to_image(cos_gamma)[0, 0].item() == pytest.approx(0.6828323, abs=1e-7)


def test_depth_modes_normalization_and_cosine():
    scene = wall_scene(3.0)
    rng = DepthCamera(CameraConfig(normalize=False), "cpu", F64)
    z = DepthCamera(CameraConfig(normalize=False, depth_mode="z"), "cpu", F64)
    range_img, z_img = render(rng, scene), render(z, scene)
    assert torch.allclose(z_img, torch.full_like(z_img, 3.0), atol=1e-9)  # a plane at x = 3
    _, cos_gamma = camera_pattern(CameraConfig())
    cos_img = rng.pattern.to_image(cos_gamma)
    assert torch.allclose(range_img * cos_img, z_img, atol=1e-9)  # z = t cos γ
    assert range_img[0, 0, 0].item() == pytest.approx(4.39346, abs=1e-5)  # SPEC.md 12.9
    # Farther wall: the corners leave the range in range mode, not in z mode.
    far_range, far_z = render(rng, wall_scene(4.0)), render(z, wall_scene(4.0))
    assert far_range[0, 0, 0] == 5.0 and (far_range < 5.0).sum() > 0
    assert torch.allclose(far_z, torch.full_like(far_z, 4.0), atol=1e-9)
    # Normalization: a hit at 2 m -> 0.6, nothing -> 0.0.
    norm = DepthCamera(CameraConfig(), "cpu", F64)
    img = render(norm, wall_scene(2.0), p=(0.0, 0.0, 0.0))
    centre = img[0, 4, 7].item()
    assert centre == pytest.approx(1.0 - 2.0 / cos_img[4, 7].item() / 5.0, abs=1e-9)
    assert render(norm, wall_scene(50.0)).max().item() == 0.0


def test_mount_rotation_moves_the_image():
    cam = DepthCamera(CameraConfig(normalize=False, max_range=10.0), "cpu", F64)
    scene = wall_scene(50.0, extra_spheres=[((4.0, 0.0, 0.0), 0.3)])

    def column(img):
        return (img[0] < 10.0).nonzero()[:, 1].double().mean().item()

    def row(img):
        return (img[0] < 10.0).nonzero()[:, 0].double().mean().item()

    base = render(cam, scene)
    assert column(base) == pytest.approx(7.5) and row(base) == pytest.approx(4.0)
    yaw_left = quat_to_rotmat(quat_from_euler_zyx(torch.tensor([0.0, 0.0, 0.3], dtype=F64)))
    left = render(cam, scene, mount=yaw_left.view(1, 1, 3, 3))
    assert column(left) > column(base) + 1  # camera turned left: the object moves right
    down = quat_to_rotmat(quat_from_euler_zyx(torch.tensor([0.0, 0.3, 0.0], dtype=F64)))
    pitched = render(cam, scene, mount=down.view(1, 1, 3, 3))
    assert row(pitched) < row(base) - 1  # nose-down mount: the object moves up
    # The body attitude acts the same way as the mount.
    assert torch.equal(render(cam, scene, rpy=(0.0, 0.0, 0.3)), left)


@pytest.mark.parametrize(
    ("sensor", "limits"),
    [
        (lambda: DepthCamera(CameraConfig(), "cpu", F64), (3.0, 5.0, 3.0)),
        (lambda: Lidar(LidarConfig(), "cpu", F64), (3.0, 3.0, 10.0)),
    ],
    ids=["camera", "lidar"],
)
def test_mount_randomization_ranges(sensor, limits):
    """SPEC.md 4.1: camera roll ±3°, pitch ±5°, yaw ±3°; LiDAR roll ±3°, pitch ±3°, yaw ±10°."""
    cam = sensor()
    u = torch.rand(3, 4000, 1, dtype=F64)
    rot = cam.mount_from_noise(u, randomize=True)
    pitch = torch.asin(-rot[..., 2, 0])
    yaw = torch.atan2(rot[..., 1, 0], rot[..., 0, 0])
    roll = torch.atan2(rot[..., 2, 1], rot[..., 2, 2])
    for angle, limit in zip((roll, pitch, yaw), limits, strict=True):
        assert angle.abs().max().item() <= math.radians(limit) + 1e-9
        assert angle.abs().max().item() > math.radians(limit) * 0.95
    fixed = cam.mount_from_noise(u, randomize=False)
    assert torch.allclose(fixed, torch.eye(3, dtype=F64).expand_as(fixed))


def test_depth_noise_and_dropout():
    cam = DepthCamera(
        CameraConfig(normalize=False, noise_std=0.05, dropout=0.2, height=32, width=32),
        "cpu",
        F64,
    )
    scene = wall_scene(3.0)
    clean = render(cam, scene)
    noise = torch.stack((torch.randn(1, 1, 32, 32, dtype=F64), torch.rand(1, 1, 32, 32)))
    q = torch.zeros(1, 1, 4, dtype=F64)
    q[..., 0] = 1
    noisy = cam.render(
        scene,
        torch.zeros(1, 1, 3, dtype=F64),
        quat_to_rotmat(q),
        torch.eye(3, dtype=F64).view(1, 1, 3, 3),
        noise,
    )[:, 0]
    dropped = noise[1, :, 0] < 0.2
    assert torch.all(noisy[dropped] == 5.0)
    keep = ~dropped & (clean < 5.0)
    resid = (noisy - clean)[keep] / 0.05
    assert resid.std().item() == pytest.approx(1.0, abs=0.15)
    assert noisy.min() >= 0 and noisy.max() <= 5.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"height": 0}, "^height must be"),
        ({"width": 0}, "^width must be"),
        ({"hfov_deg": 180.0}, "^hfov_deg must be"),
        ({"hfov_deg": 0.0}, "^hfov_deg must be"),
        ({"max_range": -1.0}, "^max_range must be"),
        ({"depth_mode": "disparity"}, "^depth_mode must be"),
        ({"dropout": 1.0}, "^dropout must be"),
        ({"tile": (4, 4)}, "^tile"),
        ({"normalize": "yes"}, "^normalize must be True or False"),
        ({"mount_randomization_deg": (-1, 0, 0)}, "randomization"),
    ],
)
def test_bad_camera_configs(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        CameraConfig(**kwargs)


def test_bad_lidar_configs():
    for kwargs, match in (
        ({"height": 0}, "^height must be"),
        ({"max_range": -5.0}, "^max_range must be"),
        ({"elevation_min_deg": 30.0}, "^elevation_min_deg"),
    ):
        with pytest.raises((ValueError, TypeError), match=match):
            LidarConfig(**kwargs)


# ----------------------------------------------------------------------------------------------
# LiDAR (SPEC.md 5.4, 12.9)
# ----------------------------------------------------------------------------------------------
def test_lidar_layout():
    pattern = lidar_pattern(LidarConfig())
    image = pattern.to_image(pattern.directions.movedim(-1, 0))  # [3, 5, 36]
    assert torch.allclose(image[:, 2, 0], torch.tensor([1.0, 0.0, 0.0], dtype=F64))
    assert torch.allclose(image[:, 2, 9], torch.tensor([0.0, 1.0, 0.0], dtype=F64), atol=1e-12)
    assert math.degrees(math.asin(image[2, 0, 0])) == pytest.approx(20.0)
    assert math.degrees(math.asin(image[2, 4, 0])) == pytest.approx(-20.0)
    lidar = Lidar(LidarConfig(normalize=False), "cpu", F64)
    scan = render(lidar, wall_scene(3.0))
    assert scan[0, 2, 0].item() == pytest.approx(3.0)
    assert scan[0, 2, 18].item() == 20.0  # looking backwards: nothing


# ----------------------------------------------------------------------------------------------
# IMU (SPEC.md 5.6)
# ----------------------------------------------------------------------------------------------
def test_imu_defaults_per_step():
    cfg = ImuConfig()
    dt = 1.0 / 30.0
    assert cfg.acc_noise_std / math.sqrt(dt) == pytest.approx(0.8594, abs=1e-4)
    assert cfg.acc_bias_walk_std * math.sqrt(dt) == pytest.approx(0.02477, abs=1e-5)
    assert cfg.gyro_noise_std / math.sqrt(dt) == pytest.approx(0.13384, abs=1e-5)
    assert cfg.gyro_bias_walk_std * math.sqrt(dt) == pytest.approx(2.620e-4, abs=1e-7)
    with pytest.raises(ValueError, match="^acc_noise_std must be"):
        ImuConfig(acc_noise_std=-1.0)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_imu_reads_specific_force_at_hover(dynamics):
    env = gym.make_vec(
        "DiffAero/PositionControl-v0",
        num_envs=4,
        dynamics=dynamics,
        randomize=False,
        imu_in_obs=True,
        imu={"noise": False, "bias_walk": False, "mount_error_deg": 0.0},
    )
    obs, _ = env.reset(seed=0)
    assert obs.shape[-1] == env.unwrapped.core.task.inner.obs_dim + 6
    assert torch.allclose(obs[:, -6:], torch.tensor([0, 0, 9.81, 0, 0, 0.0]), atol=1e-5)
    action = normalized(env.unwrapped, hover_physical(env.unwrapped))
    for _ in range(3):
        obs, *_ = env.step(action)
    assert torch.allclose(obs[:, -6:], torch.tensor([0, 0, 9.81, 0, 0, 0.0]), atol=1e-3)


def test_imu_noise_bias_and_mount():
    cfg = ImuConfig()
    n, dt = 20000, 1.0 / 30.0
    u = torch.rand(3, n, 1, dtype=F64)
    imu = initial_imu_state(cfg, u, randomize=True)
    assert torch.all(imu.acc_bias == 0) and torch.all(imu.gyro_bias == 0)
    # Mounting error: the hover reading is R_mᵀ (0, 0, g), tilted by at most 2°.
    tilt = torch.acos(imu.reading[..., 2] / 9.81)
    assert tilt.max() <= math.radians(2.0) * 2**0.5 + 1e-9 and tilt.max() > math.radians(1.0)

    class S:  # a level drone at rest
        def __init__(self):
            self.velocity = torch.zeros(n, 1, 3, dtype=F64)
            self.acc_total = torch.zeros(n, 1, 3, dtype=F64)
            self.quat = torch.tensor([1.0, 0, 0, 0], dtype=F64).expand(n, 1, 4)
            self.body_rate = torch.zeros(n, 1, 3, dtype=F64)

    level = ImuState(imu.acc_bias, imu.gyro_bias, torch.eye(3, dtype=F64).expand(n, 1, 3, 3),
                     imu.reading, torch.randn(n, 1, 12, dtype=F64))  # fmt: skip
    out = imu_step(cfg, level, S(), S(), dt, finite_diff_acc=False)
    acc_noise = out.reading[..., :3] - torch.tensor([0, 0, 9.81], dtype=F64) - out.acc_bias
    assert acc_noise.std().item() == pytest.approx(0.8594, rel=0.03)
    assert out.acc_bias.std().item() == pytest.approx(0.02477, rel=0.03)
    assert (out.reading[..., 3:] - out.gyro_bias).std().item() == pytest.approx(0.13384, rel=0.03)


@pytest.mark.parametrize("dynamics", POINT_MASS)
def test_point_mass_gyro_is_the_attitude_rate(dynamics):
    env = gym.make_vec(
        "DiffAero/PositionControl-v0",
        num_envs=2,
        dynamics=dynamics,
        imu_in_obs=True,
        imu={"noise": False, "bias_walk": False, "mount_error_deg": 0.0},
    )
    env.reset(seed=1)
    core = env.unwrapped.core
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        q0 = core.state.quat.clone()
        obs, *_ = env.step(torch.rand(2, 3, generator=gen) * 2 - 1)
        q1 = core.state.quat
        # Rotating q0 by the measured rate over dt gives q1 (small steps: first order).
        from diffaero_envs.math.rotations import quat_exp, quat_mul

        pred = quat_mul(q0, quat_exp(obs[:, None, -3:] * core.dt))
        assert torch.allclose(pred.abs(), q1.abs(), atol=1e-5)


def test_imu_env_passes_the_vector_checker():
    env = gym.make_vec("DiffAero/PositionControl-v0", num_envs=4, imu_in_obs=True, dynamics="quad")
    check_vector_env(env, seed=0, steps=8)
    assert env.single_observation_space.shape == (16,)


def test_imu_reading_at_any_attitude_with_mount_bias_and_noise():
    """acc = R_mᵀ Rᵀ (a_total − g_vec) + b_a + n_a, gyro = R_mᵀ ω + b_g + n_g (SPEC.md 5.6),
    with the bias updated first, b ← b + σ_bw √dt ξ, and n = σ_n / √dt ξ, on given draws."""
    from diffaero_envs.scene.obstacles import rotation_zyx

    n, dt = 64, 1.0 / 30.0
    g = torch.Generator().manual_seed(4)

    def rnd(*shape, scale=1.0):
        return scale * torch.randn(n, 1, *shape, generator=g, dtype=F64)

    class S:
        def __init__(self, velocity):
            quat = rnd(4)
            self.quat = quat / quat.norm(dim=-1, keepdim=True)
            self.velocity = velocity
            self.acc_total = rnd(3, scale=5.0)
            self.body_rate = rnd(3)

    prev, state = S(rnd(3)), S(rnd(3))
    angles = rnd(3, scale=0.3).unbind(-1)
    mount = rotation_zyx(*angles)
    base = ImuState(rnd(3), rnd(3), mount, torch.zeros(n, 1, 6, dtype=F64), rnd(12))
    rot = quat_to_rotmat(state.quat)
    gravity = torch.tensor([0.0, 0.0, -9.81], dtype=F64)
    mt = mount.transpose(-1, -2)

    def expected(acc_world, cfg):
        specific = (rot.transpose(-1, -2) @ (acc_world - gravity).unsqueeze(-1)).squeeze(-1)
        acc = (mt @ specific.unsqueeze(-1)).squeeze(-1)
        gyro = (mt @ state.body_rate.unsqueeze(-1)).squeeze(-1)
        xi = base.noise
        b_a, b_g, k = base.acc_bias, base.gyro_bias, 0
        if cfg.bias_walk:
            b_a = b_a + cfg.acc_bias_walk_std * math.sqrt(dt) * xi[..., 0:3]
            b_g = b_g + cfg.gyro_bias_walk_std * math.sqrt(dt) * xi[..., 3:6]
            k = 6
        acc, gyro = acc + b_a, gyro + b_g
        if cfg.noise:
            acc = acc + cfg.acc_noise_std / math.sqrt(dt) * xi[..., k : k + 3]
            gyro = gyro + cfg.gyro_noise_std / math.sqrt(dt) * xi[..., k + 3 : k + 6]
        return torch.cat([acc, gyro], -1), b_a, b_g

    for noise, walk in ((False, False), (True, False), (False, True), (True, True)):
        cfg = ImuConfig(noise=noise, bias_walk=walk)
        imu = dataclasses.replace(base, noise=base.noise[..., : cfg.draws_per_step])
        out = imu_step(cfg, imu, prev, state, dt, finite_diff_acc=False)
        want, b_a, b_g = expected(state.acc_total, cfg)
        torch.testing.assert_close(out.reading, want, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(out.acc_bias, b_a, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(out.gyro_bias, b_g, rtol=1e-12, atol=1e-12)
    # pmd: the finite-difference acceleration (v' − v)/dt replaces a_total (SPEC.md 3.3)
    cfg = ImuConfig(noise=False, bias_walk=False)
    out = imu_step(cfg, base, prev, state, dt, finite_diff_acc=True)
    want, _, _ = expected((state.velocity - prev.velocity) / dt, cfg)
    torch.testing.assert_close(out.reading, want, rtol=1e-12, atol=1e-12)


def test_depth_noise_std_grows_with_the_square_of_the_depth():
    """std = σ_0 + σ_2 · value² on hit pixels (SPEC.md 5.3), applied before normalization."""
    cfg = CameraConfig(normalize=False, noise_std=0.01, noise_std_quadratic=0.02)
    cam = DepthCamera(cfg, "cpu", F64)
    scene = wall_scene(4.0)
    clean = render(cam, scene)
    xi = torch.randn(1, 1, 9, 16, dtype=F64, generator=torch.Generator().manual_seed(0))
    noise = torch.stack((xi, torch.ones(1, 1, 9, 16, dtype=F64)))  # no dropout draws hit
    q = torch.tensor([1.0, 0, 0, 0], dtype=F64).view(1, 1, 4)
    noisy = cam.render(
        scene, torch.zeros(1, 1, 3, dtype=F64), quat_to_rotmat(q),
        torch.eye(3, dtype=F64).view(1, 1, 3, 3), noise,
    )[:, 0]  # fmt: skip
    hit = clean < 5.0
    assert hit.any() and (~hit).any()  # the corners see nothing within 5 m
    want = (clean + (0.01 + 0.02 * clean**2) * xi[:, 0]).clamp(0.0, 5.0)
    torch.testing.assert_close(noisy[hit], want[hit])
    assert torch.equal(noisy[~hit], clean[~hit])  # no return stays no return
    # normalized output: 1 − value / max_range of the noisy metric value
    norm = DepthCamera(dataclasses.replace(cfg, normalize=True), "cpu", F64)
    img = norm.render(
        scene, torch.zeros(1, 1, 3, dtype=F64), quat_to_rotmat(q),
        torch.eye(3, dtype=F64).view(1, 1, 3, 3), noise,
    )[:, 0]  # fmt: skip
    torch.testing.assert_close(img, 1.0 - noisy / 5.0)


@pytest.mark.parametrize("kind", ["camera", "lidar"])
def test_mount_offset_moves_the_sensor_with_the_body(kind):
    """Ray origins o = p + R r_mount (SPEC.md 5.2): a 0.5 m forward mount on a drone yawed 90°
    sits at p + (0, 0.5, 0), 0.5 m nearer a wall whose face is the plane y = 3."""
    wall = build_scene(
        torch.zeros(1, 0, 3, dtype=F64),
        torch.zeros(1, 0, dtype=F64),
        torch.tensor([[[0.0, 53.0, 0.0]]], dtype=F64),
        torch.tensor([[[500.0, 50.0, 500.0]]], dtype=F64),
        torch.eye(3, dtype=F64).view(1, 1, 3, 3),
        torch.zeros(1, 0, 3, dtype=F64),
        torch.zeros(1, 0, dtype=F64),
        torch.zeros(1, 0, dtype=F64),
        torch.full((1,), -math.inf, dtype=F64),
        torch.full((1,), math.inf, dtype=F64),
    )
    yawed = (0.0, 0.0, math.pi / 2)
    if kind == "camera":
        cfg = CameraConfig(normalize=False, depth_mode="z")
        plain = render(DepthCamera(cfg, "cpu", F64), wall, rpy=yawed)
        moved = CameraConfig(normalize=False, depth_mode="z", mount_pos=(0.5, 0.0, 0.0))
        shifted = render(DepthCamera(moved, "cpu", F64), wall, rpy=yawed)
        torch.testing.assert_close(plain, torch.full_like(plain, 3.0))
        torch.testing.assert_close(shifted, torch.full_like(shifted, 2.5))
    else:
        cfg = LidarConfig(normalize=False)
        plain = render(Lidar(cfg, "cpu", F64), wall, rpy=yawed)[0, 2, 0]  # the forward beam
        moved = LidarConfig(normalize=False, mount_pos=(0.5, 0.0, 0.0))
        shifted = render(Lidar(moved, "cpu", F64), wall, rpy=yawed)[0, 2, 0]
        assert plain.item() == pytest.approx(3.0) and shifted.item() == pytest.approx(2.5)


def test_imu_biases_restart_at_zero_in_reset_rows_only():
    """SPEC.md 5.6: the bias random walk restarts from zero at each env's reset."""
    env = gym.make_vec(
        "DiffAero/PositionControl-v0",
        num_envs=4,
        imu_in_obs=True,
        imu={"noise": False},
        autoreset=False,
        dtype="float64",
    )
    env.reset(seed=0)
    core = env.unwrapped.core
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        env.step(torch.rand((4, 3), generator=gen, dtype=torch.float64) * 0.2 - 0.1)
    before = core.task_state.imu
    assert (before.acc_bias.abs().sum(-1) > 0).all() and (before.gyro_bias.abs().sum(-1) > 0).all()
    mask = torch.tensor([True, False, True, False])
    obs, _ = env.reset(options={"reset_mask": mask})
    after = core.task_state.imu
    for old, new in ((before.acc_bias, after.acc_bias), (before.gyro_bias, after.gyro_bias)):
        assert torch.all(new[mask] == 0)
        assert torch.equal(new[~mask], old[~mask])
    # the reset rows read the fresh hover reading R_mᵀ (0, 0, g), ω = 0
    torch.testing.assert_close(obs[mask, -6:], after.reading[mask, 0])
    torch.testing.assert_close(obs[mask, -6:].norm(dim=-1), torch.full((2,), 9.81, dtype=F64))


def test_mount_rotation_composes_after_the_body_attitude():
    """Ray directions d = R R_mount d_s (SPEC.md 5.2): a nose-down mount on a drone yawed 90°
    looks along RotZ(90°) RotY(0.3) e1 = (0, cos 0.3, −sin 0.3); the other order looks level."""
    cam = DepthCamera(CameraConfig(normalize=False, max_range=10.0), "cpu", F64)
    axis = (0.0, math.cos(0.3), -math.sin(0.3))
    scene = wall_scene(500.0, extra_spheres=[(tuple(4.0 * a for a in axis), 0.4)])
    mount = quat_to_rotmat(quat_from_euler_zyx(torch.tensor([0.0, 0.3, 0.0], dtype=F64)))
    img = render(cam, scene, rpy=(0.0, 0.0, math.pi / 2), mount=mount.view(1, 1, 3, 3))[0]
    hit = (img < 10.0).nonzero().double()
    assert len(hit) > 0
    # the sphere sits on the optical axis: centred in the image (row 4, between columns 7 and 8)
    assert hit[:, 0].mean().item() == pytest.approx(4.0) and hit[:, 1].mean().item() == 7.5
    # the two central rays are atan(tan(43°)/15) off the axis: t = 4 cos θ − sqrt(r² − 16 sin² θ)
    theta = math.atan(math.tan(math.radians(43.0)) / 15)
    t = 4 * math.cos(theta) - math.sqrt(0.4**2 - 16 * math.sin(theta) ** 2)
    assert img.min().item() == pytest.approx(t, abs=1e-9)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_env_imu_reads_the_model_acceleration(dynamics):
    """In the env, acc = Rᵀ (a − g_vec) with a = a_total, except pmd, whose a_total counts drag
    twice: its IMU uses (v' − v)/dt (SPEC.md 3.3); gyro = ω (point masses: the attitude rate)."""
    env = gym.make_vec(
        "DiffAero/PositionControl-v0",
        num_envs=4,
        dynamics=dynamics,
        dtype="float64",
        imu_in_obs=True,
        imu={"noise": False, "bias_walk": False, "mount_error_deg": 0.0},
    )
    env.reset(seed=2)
    core = env.unwrapped.core
    gen = torch.Generator().manual_seed(5)
    for _ in range(3):
        v_before = core.state.velocity.clone()
        a = torch.rand(env.action_space.shape, generator=gen, dtype=F64) * 2 - 1
        obs, _, term, trunc, _ = env.step(a)
    assert not (term | trunc).any()
    s = core.state
    acc = (s.velocity - v_before) / core.dt if dynamics == "pmd" else s.acc_total
    gravity = torch.tensor([0.0, 0.0, -9.81], dtype=F64)
    rot = quat_to_rotmat(s.quat)
    want = (rot.transpose(-1, -2) @ (acc - gravity).unsqueeze(-1)).squeeze(-1)[:, 0]
    torch.testing.assert_close(obs[:, -6:-3], want)
    if dynamics == "pmd":  # the difference to a_total is the doubled drag, well above noise
        other = (rot.transpose(-1, -2) @ (s.acc_total - gravity).unsqueeze(-1)).squeeze(-1)
        assert (other[:, 0] - want).abs().max() > 1e-3
    if s.body_rate is not None:
        torch.testing.assert_close(obs[:, -3:], s.body_rate[:, 0])


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize(
    "options",
    [{"depth_mode": "z"}, {"noise_std": 0.05}, {"depth_mode": "z", "noise_std": 0.05}, {}],
    ids=["z", "noise", "z_noise", "range"],
)
def test_normalized_images_stay_in_the_unit_interval(options, dtype):
    """Normalized output 1 − value/max_range ∈ [0, 1] (SPEC.md 5.3): pixels with no return read
    exactly 0, in every depth mode and with noise (1 − R·(1/R) rounds below 0 otherwise)."""
    cam = DepthCamera(CameraConfig(**options), "cpu", dtype)
    scene = wall_scene(4.0)  # the corners see nothing within 5 m
    scene = type(scene)(**{k: (v.to(dtype) if v.is_floating_point() else v)
                           for k, v in vars(scene).items()})  # fmt: skip
    q = torch.tensor([1.0, 0, 0, 0], dtype=dtype).view(1, 1, 4)
    noise = torch.stack(
        (torch.randn(1, 1, 9, 16, dtype=dtype), torch.ones(1, 1, 9, 16, dtype=dtype))
    )
    img = cam.render(
        scene, torch.zeros(1, 1, 3, dtype=dtype), quat_to_rotmat(q),
        torch.eye(3, dtype=dtype).view(1, 1, 3, 3), noise,
    )  # fmt: skip
    assert img.min() >= 0.0 and img.max() <= 1.0
    if options.get("depth_mode") != "z":
        assert img[0, 0, 0, 0] == 0.0  # the corner ray has no return
    far = wall_scene(50.0)
    far = type(far)(
        **{k: (v.to(dtype) if v.is_floating_point() else v) for k, v in vars(far).items()}
    )
    empty = cam.render(
        far, torch.zeros(1, 1, 3, dtype=dtype), quat_to_rotmat(q),
        torch.eye(3, dtype=dtype).view(1, 1, 3, 3), noise,
    )  # fmt: skip
    assert torch.all(empty == 0.0)


def test_imu_mounting_error_ranges():
    """Mounting error R_m = ZYX of roll, pitch, yaw each ~ U[±2°] (SPEC.md 4.1, 5.6)."""
    u = torch.rand(3, 4000, 1, dtype=F64, generator=torch.Generator().manual_seed(0))
    mount = initial_imu_state(ImuConfig(), u, randomize=True).mount
    pitch = torch.asin(-mount[..., 2, 0])
    yaw = torch.atan2(mount[..., 1, 0], mount[..., 0, 0])
    roll = torch.atan2(mount[..., 2, 1], mount[..., 2, 2])
    for angle in (roll, pitch, yaw):
        assert angle.abs().max().item() <= math.radians(2.0) + 1e-12
        assert angle.abs().max().item() > math.radians(2.0) * 0.95
        assert angle.std().item() == pytest.approx(math.radians(4.0) / math.sqrt(12), rel=0.05)
    fixed = initial_imu_state(ImuConfig(), u, randomize=False).mount
    assert torch.equal(fixed, torch.eye(3, dtype=F64).expand_as(fixed))


def test_point_mass_gyro_across_the_heading_wrap():
    """ω = Log(q_tᶜ ⊗ q_{t+1}) / dt with the relative quaternion standardized to w ≥ 0
    (SPEC.md 3.4): a 0.2° heading step across ±180° reads 0.2°/dt, not a −2π turn; identity
    reads exactly 0."""
    from diffaero_envs.math.rotations import quat_from_yaw
    from diffaero_envs.sensors.imu import body_rate

    class S:
        body_rate = None

        def __init__(self, yaw):
            self.quat = quat_from_yaw(torch.tensor([[yaw]], dtype=F64))

    dt = 1.0 / 30.0
    step = math.radians(0.2)
    rate = body_rate(S(math.pi - step / 2), S(-math.pi + step / 2), dt)
    torch.testing.assert_close(rate[0, 0], torch.tensor([0.0, 0.0, step / dt], dtype=F64))
    # q and −q are the same attitude: the standardized step is still +0.2°
    prev, post = S(0.3), S(0.3 + step)
    post.quat = -post.quat
    torch.testing.assert_close(
        body_rate(prev, post, dt)[0, 0, 2], torch.tensor(step / dt, dtype=F64)
    )
    assert torch.equal(body_rate(prev, prev, dt), torch.zeros(1, 1, 3, dtype=F64))
