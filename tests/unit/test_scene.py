"""Scenes (SPEC.md 5.1, 7.3): samplers, nearest surface points, culling capsules, bad configs."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from diffaero_envs.math.rotations import stack_last
from diffaero_envs.scene.obstacles import (
    MAX_OBSTACLES,
    OUTDOOR,
    PRESETS,
    ROOM,
    SceneSpec,
    build_scene,
    derive_keys,
    hash_uniform,
    nearest_points,
    obstacle_counts,
    rotation_zyx,
    sample_episode,
    sample_target,
    scene_noise,
    scene_noise_from_key,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def episode(preset: str, n: int, seed: int = 0, randomize: bool = True):
    spec = PRESETS[preset]
    g = torch.Generator().manual_seed(seed)
    return spec, *sample_episode(spec, scene_noise(spec, g, n), randomize)


def test_counts_and_sizes_of_the_presets():
    assert obstacle_counts(30, 0.33, 0.0) == (9, 21, 0)
    assert obstacle_counts(12, 0.4, 0.0) == (4, 8, 0)
    assert obstacle_counts(30, 1 / 3, 1 / 3) == (10, 10, 10)
    assert OUTDOOR.n_obstacles == 30
    assert ROOM.n_obstacles == 4 + 12 + 1  # spheres, walls + boxes, ceiling (SPEC.md 7.3: 17)
    _, start, target, L, scene = episode("room", 64)
    assert scene.counts == (4, 12, 0)
    assert ((L >= 3.0) & (L <= 7.0)).all() and L.std() > 0.5
    walls = scene.box_half[:, :4]
    assert torch.allclose(walls[:, 0], torch.stack((L, 0.05 + 0 * L, L / 4), -1))
    assert torch.isfinite(scene.ceiling_z).all() and torch.allclose(scene.ceiling_z, L / 4)
    _, _, _, L_fixed, _ = episode("room", 8, randomize=False)
    assert torch.all(L_fixed == 5.0)
    _, _, _, _, out = episode("outdoor", 256)
    radii = set(out.sphere_radius.flatten().unique().tolist())
    assert torch.allclose(torch.tensor(sorted(radii)), torch.tensor([0.6, 1.0, 1.4, 1.8]))
    assert set((2 * out.box_half[..., 2]).flatten().tolist()) == {10.0, 11.0, 12.0, 13.0, 14.0}
    assert torch.all(out.ground_z == -6.25) and torch.all(torch.isinf(out.ceiling_z))


def test_box_attitude_ranges():
    _, _, _, _, scene = episode("outdoor", 512)
    rot = scene.box_rot
    pitch = torch.asin(-rot[..., 2, 0])
    roll = torch.atan2(rot[..., 2, 1], rot[..., 2, 2])
    assert (
        pitch.abs().max() <= math.radians(15) + 1e-5 and roll.abs().max() <= math.radians(15) + 1e-5
    )
    eye = torch.eye(3).expand_as(rot)
    assert torch.allclose(rot @ rot.transpose(-1, -2), eye, atol=1e-5)
    _, _, _, _, room = episode("room", 16)
    assert torch.allclose(room.box_rot[:, :4], torch.eye(3).expand(16, 4, 3, 3))  # walls


def test_target_is_far_on_the_lattice_and_uniform():
    spec, start, target, L, _ = episode("outdoor", 2048)
    d_min = math.sqrt(2 * 24**2 + 5.25**2)
    assert d_min == pytest.approx(34.34476, abs=1e-5)
    assert ((target - start).norm(dim=-1) > d_min - 1e-4).all()
    lattice = torch.linspace(-24.5, 24.5, 10)
    assert torch.isclose(target[:, :2].unsqueeze(-1), lattice).any(-1).all()
    # Fixed start: every valid lattice point is equally likely, invalid ones never appear.
    n = 60000
    g = torch.Generator().manual_seed(1)
    s = torch.tensor([[0.95, 0.9, 0.5]]) * torch.tensor([24.5, 24.5, 5.75])  # near a corner
    s = s.expand(n, 3)
    t = sample_target(spec, torch.full((n,), 25.0), s, torch.rand(n, generator=g))
    axes = [torch.linspace(-24.5, 24.5, 10)] * 2 + [torch.linspace(-5.75, 5.75, 10)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    valid = (grid - s[0]).norm(dim=-1) > d_min
    ij = ((t[:, :2] + 24.5) / (49 / 9)).round().long()
    k = ((t[:, 2] + 5.75) / (11.5 / 9)).round().long()
    idx = (ij[:, 0] * 10 + ij[:, 1]) * 10 + k
    counts = torch.bincount(idx, minlength=1000).float()
    assert counts[~valid].sum() == 0
    expected = n / valid.sum()
    assert (counts[valid] - expected).abs().max() < 5 * expected.sqrt()


def test_no_obstacle_overlaps_the_start_or_target():
    for preset in ("outdoor", "room", "outdoor_mixed"):
        spec, start, target, _, scene = episode(preset, 512, seed=3)
        ends = torch.stack((start, target), dim=1)
        _, dist = nearest_points(scene, ends, include_ceiling=spec.room)
        assert dist.min() >= min(spec.clearance, 0.45) - 1e-6, preset  # walls keep 0.45 m
        random = slice(0, spec.n_spheres)
        assert dist[..., random].min() >= spec.clearance


def test_room_encloses_its_drones():
    spec, start, target, L, scene = episode("room", 512, seed=4)
    H = spec.height_scale * L
    for p in (start, target):
        inner = L.unsqueeze(-1) - 0.05  # inner wall faces
        assert (p[:, :2].abs() < inner).all()
        assert (p[:, 2] > scene.ground_z).all() and (p[:, 2] < scene.ceiling_z).all()
    # Every horizontal ray from the start hits a wall within the room's diagonal.
    from diffaero_envs.sensors.raycast import RayCaster, ray_pattern

    walls = build_scene(
        scene.sphere_center[:, :0],
        scene.sphere_radius[:, :0],
        scene.box_center[:, :4],
        scene.box_half[:, :4],
        scene.box_rot[:, :4],
        scene.cyl_center,
        scene.cyl_radius,
        scene.cyl_half_height,
        scene.ground_z - 1e9,
        scene.ceiling_z + 1e9,
    )
    a = torch.linspace(0, 6.2, 24)
    caster = RayCaster(ray_pattern(torch.stack([a.cos(), a.sin(), 0 * a], -1), 20.0))
    t = caster.cast(walls, start.unsqueeze(1), torch.eye(3).expand(512, 1, 3, 3)).flatten(1)
    assert torch.isfinite(t).all() and (t <= (2 * 2**0.5 * L).unsqueeze(-1)).all()
    assert torch.allclose(-scene.ground_z, H)


def _brute_nearest(points: torch.Tensor, samples: torch.Tensor) -> torch.Tensor:
    """Smallest distance from each query point to a dense sample of the solid."""
    return torch.cdist(points, samples).amin(-1)


def test_nearest_points_against_brute_force():
    torch.manual_seed(0)
    rot = rotation_zyx(torch.tensor([0.2]), torch.tensor([-0.15]), torch.tensor([1.1]))
    scene = build_scene(
        torch.tensor([[[1.0, 2.0, 0.5]]]),
        torch.tensor([[0.8]]),
        torch.tensor([[[-2.0, 0.0, 0.0]]]),
        torch.tensor([[[0.5, 0.3, 2.0]]]),
        rot.view(1, 1, 3, 3),
        torch.tensor([[[0.0, -2.5, 0.0]]]),
        torch.tensor([[0.6]]),
        torch.tensor([[1.5]]),
        torch.tensor([-3.0]),
        torch.tensor([2.5]),
    )
    p = (torch.rand(1, 400, 3) - 0.5) * torch.tensor([8.0, 8.0, 6.0])
    points, dist = nearest_points(scene, p, include_ceiling=True)
    assert points.shape == (1, 400, 4, 3) and dist.shape == (1, 400, 4)
    assert torch.allclose((points - p.unsqueeze(2)).norm(dim=-1), dist, atol=1e-6)
    # Dense samples of each solid (grids in its own frame).
    u = torch.linspace(-1, 1, 41)
    cube = torch.stack(torch.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3)
    ball = cube[cube.norm(dim=-1) <= 1] * 0.8 + torch.tensor([1.0, 2.0, 0.5])
    box = (cube * torch.tensor([0.5, 0.3, 2.0])) @ rot[0].T + torch.tensor([-2.0, 0.0, 0.0])
    disk = cube[cube[:, :2].norm(dim=-1) <= 1] * torch.tensor([0.6, 0.6, 1.5])
    cyl = disk + torch.tensor([0.0, -2.5, 0.0])
    steps = (0.8 / 20 * 3**0.5, (0.5**2 + 0.3**2 + 2**2) ** 0.5 / 20, 1.5 / 20 * 3**0.5)
    for j, (solid, h) in enumerate(zip((ball, box, cyl), steps, strict=True)):
        brute = _brute_nearest(p[0], solid)
        assert (dist[0, :, j] <= brute + 1e-5).all()  # never farther than any solid point
        assert (dist[0, :, j] >= brute - h).all()  # and as close as the sampling allows
    # Ceiling: vertical distance, 0 above it.
    want = (2.5 - p[0, :, 2]).clamp_min(0)
    assert torch.allclose(dist[0, :, 3], want, atol=1e-6)
    # Inside points are their own nearest point.
    inside = torch.tensor([[[1.0, 2.0, 0.6], [-2.0, 0.1, 1.0], [0.2, -2.4, 1.0]]])
    pts, d = nearest_points(scene, inside, include_ceiling=False)
    assert torch.all(d.diagonal(dim1=1, dim2=2) == 0)


@pytest.mark.parametrize("kept", [(), ("sphere",), ("box", "cyl"), ("sphere", "box", "cyl")])
def test_nearest_points_of_scenes_missing_primitive_kinds(kept):
    """Kinds with no primitive are skipped: shapes ``[N, A, M(+1)]``, the others unchanged."""
    full = build_scene(
        torch.tensor([[[1.0, 2.0, 0.5]]]), torch.tensor([[0.8]]),
        torch.tensor([[[-2.0, 0.0, 0.0]]]), torch.tensor([[[0.5, 0.3, 2.0]]]),
        torch.eye(3).view(1, 1, 3, 3),
        torch.tensor([[[0.0, -2.5, 0.0]]]), torch.tensor([[0.6]]), torch.tensor([[1.5]]),
        torch.tensor([-3.0]), torch.tensor([2.5]),
    )  # fmt: skip
    n = {k: 1 if k in kept else 0 for k in ("sphere", "box", "cyl")}
    scene = build_scene(
        full.sphere_center[:, : n["sphere"]], full.sphere_radius[:, : n["sphere"]],
        full.box_center[:, : n["box"]], full.box_half[:, : n["box"]],
        full.box_rot[:, : n["box"]],
        full.cyl_center[:, : n["cyl"]], full.cyl_radius[:, : n["cyl"]],
        full.cyl_half_height[:, : n["cyl"]], full.ground_z, full.ceiling_z,
    )  # fmt: skip
    p = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]])
    columns = [j for j, k in enumerate(("sphere", "box", "cyl")) if k in kept]
    for ceiling in (False, True):
        points, dist = nearest_points(scene, p, include_ceiling=ceiling)
        want_pts, want_dist = nearest_points(full, p, include_ceiling=ceiling)
        keep = columns + ([3] if ceiling else [])
        assert dist.shape == (1, 2, len(keep)) and points.shape == (1, 2, len(keep), 3)
        assert torch.equal(dist, want_dist[:, :, keep])
        assert torch.equal(points, want_pts[:, :, keep])


def test_derived_episode_keys_are_distinct_62_bit_and_reproducible():
    key = torch.tensor([123456789012345], dtype=torch.int64)
    keys = derive_keys(key, 256)
    assert keys.shape == (256,) and keys.dtype == torch.int64
    assert ((keys >= 0) & (keys < 2**62)).all()
    assert len(set(keys.tolist())) == 256 and int(key) not in set(keys.tolist())
    assert torch.equal(keys, derive_keys(key, 256))
    assert not torch.equal(keys[:8], derive_keys(key + 1, 8))
    # Their episodes' uniforms look independent: mean and spread of U(0, 1).
    u = hash_uniform(keys, 64, torch.float64)
    assert abs(float(u.mean()) - 0.5) < 0.01 and abs(float(u.std()) - 12**-0.5) < 0.01


def test_culling_capsules_contain_their_primitives():
    _, _, _, _, scene = episode("outdoor_mixed", 8, seed=2)
    u = torch.rand(2000, 3) * 2 - 1
    S, B, C = scene.counts
    for env in range(8):
        pts = []
        for j in range(S):
            pts.append(
                scene.sphere_center[env, j]
                + u / u.norm(dim=-1, keepdim=True) * scene.sphere_radius[env, j]
            )
        for j in range(B):
            pts.append(
                scene.box_center[env, j] + (u * scene.box_half[env, j]) @ scene.box_rot[env, j].T
            )
        for j in range(C):
            r, hh = scene.cyl_radius[env, j], scene.cyl_half_height[env, j]
            xy = u[:, :2] / u[:, :2].norm(dim=-1, keepdim=True).clamp_min(1.0)
            pts.append(
                scene.cyl_center[env, j] + stack_last((xy[:, 0] * r, xy[:, 1] * r, u[:, 2] * hh))
            )
        for j, x in enumerate(pts):
            c, s = scene.cull_center[env, j], scene.cull_axis[env, j]
            mu = (((x - c) @ s) / (s @ s).clamp_min(1e-12)).clamp(-1, 1)
            gap = (x - c - mu.unsqueeze(-1) * s).norm(dim=-1)
            assert gap.max() <= scene.cull_radius[env, j] + 1e-5


def test_sampling_is_deterministic_and_vectorized():
    a = episode("outdoor_mixed", 16, seed=9)
    b = episode("outdoor_mixed", 16, seed=9)
    c = episode("outdoor_mixed", 16, seed=10)
    assert torch.equal(a[1], b[1]) and torch.equal(a[4].box_center, b[4].box_center)
    assert not torch.equal(a[4].box_center, c[4].box_center)
    # Rows are independent draws: env 0 of a batch of 16 differs from env 1.
    assert not torch.equal(a[4].sphere_center[0], a[4].sphere_center[1])


def test_bad_scene_configs_raise():
    with pytest.raises(ValueError, match="do not fit"):
        obstacle_counts(10, 0.7, 0.5)
    with pytest.raises(ValueError, match="more obstacles than fit"):
        dataclasses.replace(OUTDOOR, n_boxes=MAX_OBSTACLES + 1)
    with pytest.raises(ValueError, match="n_spheres"):
        dataclasses.replace(OUTDOOR, n_spheres=-1)
    with pytest.raises(ValueError, match="half_size"):
        dataclasses.replace(ROOM, half_size=(0.4, 7.0))
    with pytest.raises(ValueError, match="sphere_radii"):
        dataclasses.replace(OUTDOOR, sphere_radii=(0.0, 1.0))
    assert isinstance(OUTDOOR, SceneSpec)


def test_keyed_draws_are_uniform_independent_and_reproducible():
    keys = torch.randint(0, 1 << 62, (20000,), generator=torch.Generator().manual_seed(0))
    u = hash_uniform(keys, 6, torch.float64)
    assert ((u > 0) & (u < 1)).all()
    assert u.mean().item() == pytest.approx(0.5, abs=0.01)
    assert u.var().item() == pytest.approx(1 / 12, abs=0.003)
    corr = torch.corrcoef(u)
    assert (corr - torch.eye(6, dtype=torch.float64)).abs().max() < 0.03  # rows independent
    assert torch.corrcoef(torch.stack((u[0, :-1], u[0, 1:])))[0, 1].abs() < 0.03  # envs too
    # Any subset of rows and envs regenerates exactly (reset rows are built alone).
    assert torch.equal(hash_uniform(keys[5:9], 3, torch.float64, first=2), u[2:5, 5:9])
    spec = PRESETS["outdoor_mixed"]
    noise = scene_noise_from_key(spec, keys, torch.float64)
    normal = noise[spec.n_uniform :]
    assert normal.mean().abs().item() < 0.01 and normal.std().item() == pytest.approx(1, abs=0.01)
    assert torch.equal(scene_noise_from_key(spec, keys[:7], torch.float64), noise[:, :7])


def test_rotation_zyx_is_rz_ry_rx():
    """Box attitude R = RotZ(ψ) RotY(θ) RotX(φ) (SPEC.md 5.1, ZYX; the original used XYZ)."""
    g = torch.Generator().manual_seed(0)
    roll, pitch, yaw = (torch.rand(64, generator=g, dtype=torch.float64) * 4 - 2 for _ in "rpy")
    c, s = torch.cos, torch.sin
    one, zero = torch.ones_like(roll), torch.zeros_like(roll)

    def mat(rows):
        return torch.stack([torch.stack(r, -1) for r in rows], -2)

    rx = mat([[one, zero, zero], [zero, c(roll), -s(roll)], [zero, s(roll), c(roll)]])
    ry = mat([[c(pitch), zero, s(pitch)], [zero, one, zero], [-s(pitch), zero, c(pitch)]])
    rz = mat([[c(yaw), -s(yaw), zero], [s(yaw), c(yaw), zero], [zero, zero, one]])
    torch.testing.assert_close(rotation_zyx(roll, pitch, yaw), rz @ ry @ rx)


@pytest.mark.parametrize("preset", ["outdoor", "room"])
def test_obstacle_placement_follows_the_path_distribution(preset):
    """Centres are ``p0 + τΔ + n1 e_h + n2 e_3`` (SPEC.md 7.3): τ ~ U(0, 1) along the path,
    n1 ~ N(0, σ²) horizontally across it, n2 ~ N(0, (σ h)²) in the vertical plane through it,
    σ = 2|τ − ½|(σ_max − σ_min) + σ_min (σ_max at the ends). The offset is perpendicular to Δ
    (the push rule too moves along it), so τ and (n1, n2) are recovered by projection."""
    spec, start, target, _, scene = episode(preset, 2048 if preset == "outdoor" else 8192, seed=6)
    walls = spec.n_walls
    centres = torch.cat([scene.sphere_center, scene.box_center[:, walls:], scene.cyl_center], 1)
    delta = (target - start).unsqueeze(1)  # [N, 1, 3]
    rel = centres - start.unsqueeze(1)
    tau = (rel * delta).sum(-1) / (delta * delta).sum(-1)
    assert tau.min() >= -1e-5 and tau.max() <= 1 + 1e-5
    assert tau.mean().item() == pytest.approx(0.5, abs=0.01)
    assert tau.var().item() == pytest.approx(1 / 12, abs=0.003)
    e_h = torch.stack([-delta[..., 1], delta[..., 0], torch.zeros_like(delta[..., 0])], -1)
    e_h = e_h / e_h.norm(dim=-1, keepdim=True)
    e_3 = torch.linalg.cross(delta / delta.norm(dim=-1, keepdim=True), e_h)
    offset = rel - tau.unsqueeze(-1) * delta
    n1, n2 = (offset * e_h).sum(-1), (offset * e_3).sum(-1)
    torch.testing.assert_close(offset, n1.unsqueeze(-1) * e_h + n2.unsqueeze(-1) * e_3)
    sigma = 2 * (tau - 0.5).abs() * (spec.sigma_max - spec.sigma_min) + spec.sigma_min
    z1, z2 = n1 / sigma, n2 / (sigma * spec.height_scale)
    # Obstacles that the push rule cannot have moved: along the path, farther than ρ + safety
    # from both ends whatever the offset (the selection depends on τ and ρ only, not on n).
    rho = torch.cat(
        [
            scene.sphere_radius,
            scene.box_half[:, walls:].norm(dim=-1),
            torch.hypot(scene.cyl_radius, scene.cyl_half_height),
        ],
        1,
    )
    length = delta.norm(dim=-1)
    unpushed = torch.minimum(tau, 1 - tau) * length > rho + spec.safety + 1e-6
    half_normal_median = 0.6745  # median of |N(0, 1)|
    middle = unpushed & ((tau - 0.5).abs() < 0.1)
    ends = unpushed & ((tau - 0.5).abs() > 0.3)
    assert middle.sum() > 3000 and ends.sum() > 1000, (middle.sum(), ends.sum())
    for z in (z1, z2):
        assert z[unpushed].mean().abs() < 0.03
        for part in (middle, ends):  # the spread follows σ(τ) along the path
            assert z[part].abs().median().item() == pytest.approx(half_normal_median, abs=0.05)
    assert (z1 * z2)[unpushed].mean().abs() < 0.03


@pytest.mark.parametrize("preset", ["outdoor", "room"])
def test_starts_fill_the_start_box(preset):
    """p_xy ~ U[−L + 0.5, L − 0.5]², p_z ~ U[−H + 0.5, H − 0.5] with the episode's L (SPEC 7.3)."""
    spec, start, _, L, _ = episode(preset, 4096, seed=8)
    H = spec.height_scale * L
    u_xy = (start[:, :2] + (L - 0.5).unsqueeze(-1)) / (2 * (L - 0.5)).unsqueeze(-1)
    u_z = (start[:, 2] + H - 0.5) / (2 * (H - 0.5))
    for u in (u_xy[:, 0], u_xy[:, 1], u_z):
        assert u.min() >= -1e-6 and u.max() <= 1 + 1e-6
        assert u.min() < 0.01 and u.max() > 0.99
        assert u.mean().item() == pytest.approx(0.5, abs=0.02)
        assert u.var().item() == pytest.approx(1 / 12, abs=0.005)


_OUTDOOR = {
    "n_spheres": 9, "n_boxes": 21, "n_cylinders": 0, "half_size": (25.0, 25.0),
    "height_scale": 0.25, "sphere_radii": (0.6, 1.0, 1.4, 1.8), "box_lengths": (0.6, 0.8, 1.0, 1.2),
    "box_heights": (10, 11, 12, 13, 14), "cylinder_radii": (0.3, 0.4, 0.5, 0.6),
    "cylinder_heights": (10, 11, 12, 13, 14), "box_tilt_deg": 15.0, "sigma_min": 6.0,
    "sigma_max": 7.0, "safety": 1.7, "room": False,
}  # fmt: skip
# The scene table of SPEC.md 7.3, an independent copy (clearance is a package choice).
SPEC_SCENES = {
    "outdoor": _OUTDOOR,
    "outdoor_mixed": {**_OUTDOOR, "n_spheres": 10, "n_boxes": 10, "n_cylinders": 10},
    "room": {
        "n_spheres": 4, "n_boxes": 8, "n_cylinders": 0, "half_size": (3.0, 7.0),
        "height_scale": 0.25, "sphere_radii": (0.1, 0.2, 0.3, 0.4),
        "box_lengths": (0.1, 0.2, 0.3, 0.4, 0.5), "box_heights": (3, 4),
        "cylinder_radii": (0.1, 0.15, 0.2, 0.25), "cylinder_heights": (3, 4),
        "box_tilt_deg": 15.0, "sigma_min": 1.0, "sigma_max": 1.5, "safety": 1.0, "room": True,
    },
}  # fmt: skip


@pytest.mark.parametrize("preset", list(SPEC_SCENES))
def test_scene_presets_match_the_spec_table(preset):
    spec = dataclasses.asdict(PRESETS[preset])
    for name, want in SPEC_SCENES[preset].items():
        assert spec[name] == pytest.approx(want), name


def test_task_defaults_per_scene():
    """r_drone 0.2 / 0.14 m and v_max U[3, 6] / U[2, 4] for outdoor / room (SPEC.md 7.3)."""
    import gymnasium as gym

    for env_id, r, v in (
        ("DiffAero/ObstacleAvoidance-v0", 0.2, (3.0, 6.0)),
        ("DiffAero/ObstacleAvoidanceRoom-v0", 0.14, (2.0, 4.0)),
    ):
        env = gym.make_vec(env_id, num_envs=256, vectorization_mode="vector_entry_point")
        task, ts = env.unwrapped.core.task, env.unwrapped.core.task_state
        assert task.r_drone == r
        v_max = ts.v_max
        assert v_max.min() >= v[0] and v_max.max() <= v[1] and v_max.std() > 0.4
