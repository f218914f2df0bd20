"""The ray caster (SPEC.md 5.2, 12.9): closed-form hits, edge cases, culled == dense == brute force.

The brute-force oracle at the bottom is an independent scalar implementation of SPEC.md 5.2
(Python floats, one ray and one primitive at a time); the package's vectorized
``reference_cast`` is checked against it too.
"""

from __future__ import annotations

import math

import pytest
import torch
from tolerances import assert_close_across_paths

from diffaero_envs.math.rotations import quat_normalize, quat_to_rotmat
from diffaero_envs.scene.obstacles import (
    PRESETS,
    Scene,
    build_scene,
    rotation_zyx,
    sample_episode,
    scene_noise,
)
from diffaero_envs.sensors.camera import CameraConfig, DepthCamera
from diffaero_envs.sensors.lidar import Lidar, LidarConfig
from diffaero_envs.sensors.raycast import (
    RayCaster,
    RayPattern,
    check_pattern,
    ray_pattern,
    reference_cast,
)

F64 = torch.float64


pytestmark = pytest.mark.usefixtures("one_thread")


def make_scene(spheres=(), boxes=(), cylinders=(), ground=None, ceiling=None, n=1) -> Scene:
    """A float64 scene of ``n`` identical envs from plain tuples."""

    def arr(rows, k):
        t = torch.tensor(rows, dtype=F64).reshape(len(rows), k) if rows else torch.zeros(0, k)
        return t.to(F64).unsqueeze(0).expand(n, -1, -1).clone()

    s_c = arr([s[0] for s in spheres], 3)
    s_r = arr([[s[1]] for s in spheres], 1)[..., 0]
    b_c = arr([b[0] for b in boxes], 3)
    b_h = arr([[0.5 * v for v in b[1]] for b in boxes], 3)
    rpy = arr([b[2] if len(b) > 2 else (0.0, 0.0, 0.0) for b in boxes], 3)
    b_r = rotation_zyx(*rpy.unbind(-1))
    c_c = arr([c[0] for c in cylinders], 3)
    c_r = arr([[c[1]] for c in cylinders], 1)[..., 0]
    c_h = arr([[0.5 * c[2]] for c in cylinders], 1)[..., 0]
    g = torch.full((n,), -math.inf if ground is None else ground, dtype=F64)
    c = torch.full((n,), math.inf if ceiling is None else ceiling, dtype=F64)
    return build_scene(s_c, s_r, b_c, b_h, b_r, c_c, c_r, c_h, g, c)


def cast(scene: Scene, origin, directions, max_range=5.0, strategy="ragged") -> torch.Tensor:
    """Distances of world rays from one origin (identity sensor rotation), ``[R]``."""
    pattern = ray_pattern(torch.tensor(directions, dtype=F64), max_range)
    caster = RayCaster(pattern, strategy)
    o = torch.tensor(origin, dtype=F64).view(1, 1, 3).expand(scene.num_envs, 1, 3)
    rot = torch.eye(3, dtype=F64).expand(scene.num_envs, 1, 3, 3)
    return caster.cast(scene, o, rot)[0, 0].reshape(-1)


INF = math.inf
S10 = (math.cos(math.radians(10)), math.sin(math.radians(10)), 0.0)
ORACLES = [  # (scene kwargs, origin, direction, max range, expected) from SPEC.md 12.9
    ({"spheres": [((3, 0, 0), 1.0)]}, (0, 0, 0), (1, 0, 0), 5, 2.0),
    ({"spheres": [((3, 0, 0), 1.0)]}, (0, 0, 0), S10, 5, 2.1008327),
    ({"spheres": [((3, 0, 0), 1.0)]}, (0, 0, 0), (0, 1, 0), 5, INF),
    ({"spheres": [((3, 0, 0), 1.0)]}, (0, 0, 0), (-1, 0, 0), 5, INF),
    ({"spheres": [((0.5, 0, 0), 1.0)]}, (0, 0, 0), (0, 0, 1), 5, 0.0),
    ({"boxes": [((4, 0, 0), (2, 2, 2))]}, (0, 0, 0), (1, 0, 0), 5, 3.0),
    ({"boxes": [((4, 0, 0), (2, 2, 2), (0, 0, math.pi / 4))]}, (0, 0, 0), (1, 0, 0), 5, 4 - 2**0.5),
    ({"boxes": [((4, 0, 0), (2, 2, 2))]}, (0, 0.5, 0), (1, 0, 0), 5, 3.0),
    ({"cylinders": [((5, 0, 0), 1.0, 2.0)]}, (0, 0, 0), (1, 0, 0), 10, 4.0),
    ({"cylinders": [((5, 0, 0), 1.0, 2.0)]}, (0, 0, 0), (4, 0, 0.5), 10, 4.0311289),
    ({"cylinders": [((5, 0, 0), 1.0, 2.0)]}, (5, 0, 3), (0, 0, -1), 10, 2.0),
    ({"cylinders": [((5, 0, 0), 1.0, 2.0)]}, (0, 0, 1.5), (1, 0, 0), 10, INF),
    ({"cylinders": [((5, 0, 0), 1.0, 2.0)]}, (5, 0, 0), (0, 1, 0), 10, 0.0),
    ({"ground": -1.0}, (0, 0, 0), (0, 0, -1), 5, 1.0),
    ({"ground": -1.0}, (0, 0, 0), (1, 0, -1), 5, 2**0.5),
    ({"ground": -1.0}, (0, 0, 0), (0, 0, 1), 5, INF),
    ({"ceiling": 2.0}, (0, 0, 0), (0, 0, 1), 5, 2.0),
    # Edge cases: grazing (tangent) rays hit, a hair beyond misses; parallel to a face inside
    # and outside the slab; beyond range is a miss; inside every primitive reads 0.
    ({"spheres": [((3, 0, 0), 1.0)]}, (0, 1, 0), (1, 0, 0), 5, 3.0),
    ({"spheres": [((3, 0, 0), 1.0)]}, (0, 1 + 1e-9, 0), (1, 0, 0), 5, INF),
    ({"boxes": [((4, 0, 0), (2, 2, 2))]}, (0, 1.5, 0), (1, 0, 0), 5, INF),
    ({"boxes": [((4, 0, 0), (2, 2, 2))]}, (0, 0, 0.99), (1, 0, 0), 5, 3.0),
    ({"boxes": [((4, 0, 0), (2, 2, 2))]}, (4, 0.5, 0.5), (0, 1, 0), 5, 0.0),
    ({"boxes": [((4, 0, 0), (2, 2, 2))]}, (0, 0, 0), (1, 0, 0), 2.5, INF),
    ({"cylinders": [((5, 0, 0), 1.0, 2.0)]}, (5, 2, 0), (0, -1, 0), 10, 1.0),
    ({"cylinders": [((5, 0, 0), 1.0, 2.0)]}, (5, 0, -3), (0, 0, 1), 10, 2.0),
    ({"cylinders": [((5, 0, 0), 1.0, 2.0)]}, (5, 1, 3), (0, 0, -1), 10, 2.0),  # cap rim
    ({"ground": -1.0}, (0, 0, -2), (1, 0, 0), 5, 0.0),
    ({"ceiling": 2.0}, (0, 0, 3), (1, 0, 0), 5, 0.0),
]


@pytest.mark.parametrize("strategy", ["ragged", "dense"])
@pytest.mark.parametrize("case", range(len(ORACLES)))
def test_closed_form_hits(case, strategy):
    kwargs, origin, direction, max_range, expected = ORACLES[case]
    scene = make_scene(**kwargs)
    t = cast(scene, origin, [direction], max_range, strategy)[0].item()
    if math.isinf(expected):
        assert math.isinf(t), f"expected a miss, got {t}"
    else:
        assert t == pytest.approx(expected, abs=1e-7)
    # The independent scalar oracle agrees on every case.
    assert brute_force(scene, 0, origin, direction, max_range) == pytest.approx(expected, abs=1e-7)


def test_disabled_primitives_are_invisible():
    scene = make_scene(spheres=[((3, 0, 0), 1.0)], boxes=[((4, 0, 0), (2, 2, 2))])
    off = build_scene(
        scene.sphere_center,
        scene.sphere_radius,
        scene.box_center,
        scene.box_half,
        scene.box_rot,
        scene.cyl_center,
        scene.cyl_radius,
        scene.cyl_half_height,
        scene.ground_z,
        scene.ceiling_z,
        sphere_enabled=torch.zeros(1, 1, dtype=torch.bool),
    )
    for strategy in ("ragged", "dense"):
        assert cast(scene, (0, 0, 0), [(1, 0, 0)], strategy=strategy).item() == 2.0
        assert cast(off, (0, 0, 0), [(1, 0, 0)], strategy=strategy).item() == 3.0


# ----------------------------------------------------------------------------------------------
# random scenes: culled (ragged) == dense == brute force
# ----------------------------------------------------------------------------------------------
def random_views(preset: str, n: int, seed: int, dtype=torch.float32):
    """Scenes of ``preset`` and random poses near each env's path (some inside obstacles)."""
    g = torch.Generator().manual_seed(seed)
    spec = PRESETS[preset]
    start, target, _, scene = sample_episode(spec, scene_noise(spec, g, n), True)
    tau = torch.rand(n, 1, generator=g)
    p = start + tau * (target - start) + 1.5 * torch.randn(n, 3, generator=g)
    q = torch.randn(n, 4, generator=g) * torch.tensor([3.0, 0.4, 0.4, 1.0])
    rot = quat_to_rotmat(quat_normalize(q.to(dtype)))  # orthonormal to the working precision
    convert = {f: getattr(scene, f).to(dtype) for f in scene.__dataclass_fields__}
    convert = {k: (v if v.dtype != torch.bool else getattr(scene, k)) for k, v in convert.items()}
    for k in ("sphere_enabled", "box_enabled", "cyl_enabled"):
        convert[k] = getattr(scene, k)
    return Scene(**convert), p.to(dtype).unsqueeze(1), rot.to(dtype).unsqueeze(1)


def world_rays(pattern: RayPattern, rot: torch.Tensor) -> torch.Tensor:
    d = pattern.directions.reshape(-1, 3).to(rot.dtype)
    return torch.einsum("naij,rj->nari", rot, d)


SENSORS = {
    "camera9x16": lambda dt: DepthCamera(CameraConfig(), "cpu", dt),
    "camera64z": lambda dt: DepthCamera(
        CameraConfig(height=64, width=64, depth_mode="z", tile=(8, 16)), "cpu", dt
    ),
    "lidar": lambda dt: Lidar(LidarConfig(), "cpu", dt),
}


@pytest.mark.parametrize("sensor", list(SENSORS))
@pytest.mark.parametrize("preset", ["outdoor_mixed", "room"])
def test_culled_equals_dense_on_random_scenes(sensor, preset):
    n = 100 if sensor != "camera64z" else 4
    scene, p, rot = random_views(preset, n, seed=7)
    pattern = SENSORS[sensor](torch.float32).pattern
    ragged = RayCaster(pattern, "ragged").cast(scene, p, rot)
    chunked = RayCaster(pattern, "ragged", chunk_elements=3000).cast(scene, p, rot)
    dense = RayCaster(pattern, "dense", chunk_elements=1 << 18).cast(scene, p, rot)
    assert torch.isfinite(ragged).any() and torch.isinf(ragged).any()  # a meaningful scene
    for other in (chunked, dense):
        assert torch.equal(torch.isinf(ragged), torch.isinf(other))
        finite = torch.isfinite(ragged)
        assert (ragged[finite] - other[finite]).abs().max() <= 1e-6


@pytest.mark.parametrize("sensor", list(SENSORS))
def test_float64_caster_matches_reference(sensor):
    scene, p, rot = random_views("outdoor_mixed", 16, seed=3, dtype=F64)
    pattern = SENSORS[sensor](F64).pattern
    t = RayCaster(pattern, "ragged").cast(scene, p, rot)
    ref = reference_cast(scene, p, world_rays(pattern, rot), pattern.ray_range.reshape(-1))
    ref = pattern.to_image(ref.view(*ref.shape[:2], *pattern.ray_range.shape))  # image layout
    assert torch.equal(torch.isinf(t), torch.isinf(ref))
    finite = torch.isfinite(t)
    assert (t[finite] - ref[finite]).abs().max() <= 1e-9


def test_vectorized_reference_matches_scalar_brute_force():
    """A few hundred rays of a camera and a LiDAR, every ray against every primitive."""
    scene, p, rot = random_views("outdoor_mixed", 3, seed=11, dtype=F64)
    for sensor in ("camera9x16", "lidar"):
        pattern = SENSORS[sensor](F64).pattern
        d = world_rays(pattern, rot)
        rng = pattern.ray_range.reshape(-1)
        ref = reference_cast(scene, p, d, rng)
        t = pattern.from_image(RayCaster(pattern, "ragged").cast(scene, p, rot)).reshape(ref.shape)
        for env in range(3):
            for r in range(0, d.shape[2], 2):
                want = brute_force(scene, env, p[env, 0].tolist(), d[env, 0, r].tolist(), rng[r])
                for got in (ref[env, 0, r].item(), t[env, 0, r].item()):
                    if math.isinf(want):
                        assert math.isinf(got)
                    else:
                        assert got == pytest.approx(want, abs=1e-9)


def test_agents_axis_and_subsets():
    """Two agents per env render like two separate single-agent batches."""
    scene, p, rot = random_views("outdoor_mixed", 6, seed=5)
    caster = DepthCamera(CameraConfig(), "cpu", torch.float32).caster
    p2 = torch.cat((p, p.flip(0)), dim=1)
    r2 = torch.cat((rot, rot.flip(0)), dim=1)
    both = caster.cast(scene, p2, r2)
    # other batch shapes may vectorize the sums differently: equal up to rounding
    assert_close_across_paths(both[:, :1], caster.cast(scene, p, rot))
    alone = caster.cast(scene, p.flip(0), rot.flip(0))
    assert_close_across_paths(both[:, 1:], alone)
    rows = torch.tensor([4, 1])
    sub = caster.cast(scene.select(rows), p[rows], rot[rows])
    assert_close_across_paths(sub, caster.cast(scene, p, rot)[rows])


@pytest.mark.slow  # about 30 s of compilation on a 2-core CPU; the only trace of the caster
def test_compiled_caster_equals_eager():
    """The ragged caster traced whole by torch.compile (nonzero captured) equals eager."""
    scene, p, rot = random_views("outdoor_mixed", 8, seed=7)
    caster = RayCaster(SENSORS["camera9x16"](torch.float32).pattern, "ragged", compile=True)
    compiled = torch.compile(caster.cast, dynamic=False)
    for seed in (7, 8):  # a second scene: other nonzero sizes, no recompilation needed
        scene, p, rot = random_views("outdoor_mixed", 8, seed=seed)
        got, want = compiled(scene, p, rot), caster.cast(scene, p, rot)
        assert torch.equal(torch.isinf(got), torch.isinf(want))
        finite = torch.isfinite(want)
        assert (got[finite] - want[finite]).abs().max() <= 1e-6


def test_bad_caster_arguments():
    pattern = ray_pattern(torch.eye(3), 5.0)
    with pytest.raises(ValueError, match="strategy"):
        RayCaster(pattern, "fast")
    with pytest.raises(ValueError, match="chunk_elements"):
        RayCaster(pattern, chunk_elements=0)
    broken = RayPattern(
        directions=torch.tensor([[[1.0, 0.0, 0.0]]]),
        ray_range=torch.ones(1, 1),
        image_shape=(1, 1),
        tile_shape=(1, 1),
        row_planes=torch.tensor([[[-1.0, 0.0, 0.0]]]),
        col_planes=torch.zeros(1, 0, 3),
        outer_planes=torch.zeros(0, 3),
        elevation=None,
        max_range=1.0,
    )
    with pytest.raises(ValueError, match="bounding plane"):
        check_pattern(broken)


@pytest.mark.parametrize("shape", [(9, 16), (64, 64), (7, 5), (1, 3), (48, 64)])
def test_camera_tiles_bound_their_rays(shape):
    cam = DepthCamera(CameraConfig(height=shape[0], width=shape[1]), "cpu", F64)
    check_pattern(cam.pattern)  # raises if a tile plane excludes one of its rays
    assert cam.pattern.num_rays == shape[0] * shape[1]


# ----------------------------------------------------------------------------------------------
# independent scalar oracle (SPEC.md 5.2 formulas in plain Python)
# ----------------------------------------------------------------------------------------------
def _sub(a, b):
    return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _sphere(o, d, c, r):
    m = _sub(o, c)
    b, k = _dot(m, d), _dot(m, m) - r * r
    if k <= 0:
        return 0.0
    if b < 0 and b * b - k >= 0:
        return -b - math.sqrt(b * b - k)
    return INF


def _box(o, d, c, half, rot):
    m = _sub(o, c)
    ol = [sum(rot[i][k] * m[i] for i in range(3)) for k in range(3)]
    dl = [sum(rot[i][k] * d[i] for i in range(3)) for k in range(3)]
    t_in, t_out = -INF, INF
    for k in range(3):
        dk = dl[k]
        if abs(dk) < 1e-12:
            dk = -1e-12 if dk < 0 else 1e-12
        t1, t2 = (-half[k] - ol[k]) / dk, (half[k] - ol[k]) / dk
        t_in, t_out = max(t_in, min(t1, t2)), min(t_out, max(t1, t2))
    return max(t_in, 0.0) if (t_in <= t_out and t_out >= 0) else INF


def _cylinder(o, d, c, r, hh):
    m = _sub(o, c)
    if m[0] ** 2 + m[1] ** 2 <= r * r and abs(m[2]) <= hh:
        return 0.0
    best = INF
    a = d[0] ** 2 + d[1] ** 2
    b = m[0] * d[0] + m[1] * d[1]
    cc = m[0] ** 2 + m[1] ** 2 - r * r
    if a > 0 and b * b - a * cc >= 0:
        ts = (-b - math.sqrt(b * b - a * cc)) / a
        if ts >= 0 and abs(m[2] + ts * d[2]) <= hh:
            best = ts
    if d[2] != 0:
        for zc in (-hh, hh):
            tc = (zc - m[2]) / d[2]
            x, y = m[0] + tc * d[0], m[1] + tc * d[1]
            if tc >= 0 and x * x + y * y <= r * r:
                best = min(best, tc)
    return best


def brute_force(scene: Scene, env: int, origin, direction, max_range) -> float:
    """Distance of one world ray in env ``env`` (inf beyond ``max_range``)."""
    o = [float(v) for v in origin]
    n = math.sqrt(sum(float(v) ** 2 for v in direction))
    d = [float(v) / n for v in direction]
    best = INF
    S, B, C = scene.counts
    for j in range(S):
        if scene.sphere_enabled[env, j]:
            c = scene.sphere_center[env, j].tolist()
            best = min(best, _sphere(o, d, c, scene.sphere_radius[env, j].item()))
    for j in range(B):
        if scene.box_enabled[env, j]:
            c, h = scene.box_center[env, j].tolist(), scene.box_half[env, j].tolist()
            best = min(best, _box(o, d, c, h, scene.box_rot[env, j].tolist()))
    for j in range(C):
        if scene.cyl_enabled[env, j]:
            c = scene.cyl_center[env, j].tolist()
            r, hh = scene.cyl_radius[env, j].item(), scene.cyl_half_height[env, j].item()
            best = min(best, _cylinder(o, d, c, r, hh))
    zg, zc = scene.ground_z[env].item(), scene.ceiling_z[env].item()
    if o[2] <= zg:
        best = 0.0
    elif d[2] < 0:
        best = min(best, (zg - o[2]) / d[2])
    if o[2] >= zc:
        best = 0.0
    elif d[2] > 0:
        best = min(best, (zc - o[2]) / d[2])
    return best if best <= float(max_range) else INF
