"""Obstacle scenes as padded per-env primitive arrays (SPEC.md 5.1, 7.3).

A :class:`Scene` holds, for every env, a fixed number of spheres, oriented boxes and vertical
cylinders (static shapes; an ``enabled`` mask switches entries off), plus an optional ground
plane and ceiling plane (``-inf`` / ``+inf`` when absent). Storage order of the obstacles is
spheres, boxes (room walls first), cylinders, then the ceiling as a pseudo-obstacle for
nearest-point purposes.

Samplers (:func:`sample_scene`) are vectorized: one full-batch draw of noise, no Python loop
over envs. :func:`nearest_points` gives the nearest surface point of every obstacle, taken on
the solid (the query point itself when it is inside), used for collisions, the avoidance
shaping term, the relative-position sensor and the privileged state.

Every scene also carries a conservative *culling capsule* per finite primitive (a segment
``center ± axis`` and a radius that contain the primitive), which the ray caster tests against
sensor frusta; disabled primitives get radius ``-inf`` so that every test culls them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.math.rotations import cross, dot, stack_last
from diffaero_envs.math.splitmix import KEY_BITS, mix, shift_right, stream_offsets

MAX_OBSTACLES = 512  # per env and type: a bound on the padded arrays (memory, culling cost)


@dataclass(frozen=True)
class Scene:
    """Obstacles of every env; S spheres, B boxes, C cylinders (any of them may be 0)."""

    sphere_center: Tensor  # [N, S, 3] m, world
    sphere_radius: Tensor  # [N, S] m
    sphere_enabled: Tensor  # [N, S] bool
    box_center: Tensor  # [N, B, 3] m, world
    box_half: Tensor  # [N, B, 3] m, half sizes (l, w, h)/2 along the box axes
    box_rot: Tensor  # [N, B, 3, 3] R_box (box -> world), ZYX: RotZ(ψ) RotY(θ) RotX(φ)
    box_enabled: Tensor  # [N, B] bool
    cyl_center: Tensor  # [N, C, 3] m, world
    cyl_radius: Tensor  # [N, C] m
    cyl_half_height: Tensor  # [N, C] m: the cylinder spans center_z ± half_height
    cyl_enabled: Tensor  # [N, C] bool
    ground_z: Tensor  # [N] m, ground plane height (-inf: no ground)
    ceiling_z: Tensor  # [N] m, ceiling plane height (+inf: no ceiling)
    # Culling capsules of the S + B + C finite primitives in storage order (derived).
    cull_center: Tensor  # [N, S + B + C, 3] m, world
    cull_axis: Tensor  # [N, S + B + C, 3] m: the capsule segment is center ± axis
    cull_radius: Tensor  # [N, S + B + C] m (-inf exactly for the disabled primitives)

    @property
    def counts(self) -> tuple[int, int, int]:
        """``(S, B, C)``: padded numbers of spheres, boxes and cylinders."""
        return self.sphere_radius.shape[1], self.box_half.shape[1], self.cyl_radius.shape[1]

    @property
    def num_envs(self) -> int:
        """Number of envs N."""
        return self.ground_z.shape[0]

    def select(self, rows: Tensor) -> Scene:
        """The scene of the env rows ``rows`` (an index tensor), for sub-batch rendering."""
        return Scene(
            **{
                f.name: getattr(self, f.name).index_select(0, rows)
                for f in dataclasses.fields(self)
            }
        )

    def with_enabled(self, enabled: Tensor) -> Scene:
        """The same scene with exactly the primitives of ``enabled`` ``[N, S + B + C]`` on.

        ``enabled`` is in storage order; the others are disabled, culling radius ``-inf``
        included (the distance query and the ray caster read it).
        """
        s_on, b_on, c_on = (_row_major(x) for x in enabled.split(self.counts, dim=1))
        return dataclasses.replace(
            self,
            sphere_enabled=s_on,
            box_enabled=b_on,
            cyl_enabled=c_on,
            cull_radius=torch.where(enabled, self.cull_radius, -math.inf),
        )

    def put(self, rows: Tensor, sub: Scene, inplace: bool = False) -> Scene:
        """The scene with the env rows ``rows`` replaced by the rows of ``sub``.

        ``inplace`` writes into this scene's tensors (only for tensors nobody else holds).
        """
        out = {}
        for f in dataclasses.fields(self):
            x, y = getattr(self, f.name), getattr(sub, f.name)
            out[f.name] = x.index_copy_(0, rows, y) if inplace else x.index_copy(0, rows, y)
        return Scene(**out)


def build_scene(
    sphere_center: Tensor,
    sphere_radius: Tensor,
    box_center: Tensor,
    box_half: Tensor,
    box_rot: Tensor,
    cyl_center: Tensor,
    cyl_radius: Tensor,
    cyl_half_height: Tensor,
    ground_z: Tensor,
    ceiling_z: Tensor,
    sphere_enabled: Tensor | None = None,
    box_enabled: Tensor | None = None,
    cyl_enabled: Tensor | None = None,
) -> Scene:
    """A :class:`Scene` with its culling capsules (all primitives enabled unless masks given).

    Capsules: a sphere is its own capsule (zero axis); a box gets a segment along its longest
    axis spanning the whole box, with radius ``sqrt(h_i² + h_j²)`` of the two other half sizes;
    a cylinder gets its vertical axis and its radius. Each contains its primitive.
    """

    def ones(x: Tensor) -> Tensor:
        return torch.ones(x.shape, dtype=torch.bool, device=x.device)

    sphere_enabled = ones(sphere_radius) if sphere_enabled is None else sphere_enabled
    box_enabled = ones(box_half[..., 0]) if box_enabled is None else box_enabled
    cyl_enabled = ones(cyl_radius) if cyl_enabled is None else cyl_enabled
    # Box: longest half size k*, axis = R_box e_k* h_k*, radius² = Σ h² − h_k*² (written per
    # component: reductions over a last axis of size 3 are slow on the CPU).
    hx, hy, hz = box_half.unbind(-1)
    use_x = (hx >= hy) & (hx >= hz)
    use_y = ~use_x & (hy >= hz)
    h_long = torch.where(use_x, hx, torch.where(use_y, hy, hz))
    col = [box_rot[..., :, k] for k in range(3)]
    box_axis = torch.where(
        use_x.unsqueeze(-1), col[0], torch.where(use_y.unsqueeze(-1), col[1], col[2])
    ) * h_long.unsqueeze(-1)
    box_rad = (hx * hx + hy * hy + hz * hz - h_long * h_long).clamp_min(0.0).sqrt()
    zeros_c = torch.zeros_like(cyl_radius)
    cyl_axis = stack_last((zeros_c, zeros_c, cyl_half_height))
    radius = torch.cat((sphere_radius, box_rad, cyl_radius), dim=1)
    enabled = torch.cat((sphere_enabled, box_enabled, cyl_enabled), dim=1)
    fields = {
        "sphere_center": sphere_center,
        "sphere_radius": sphere_radius,
        "sphere_enabled": sphere_enabled,
        "box_center": box_center,
        "box_half": box_half,
        "box_rot": box_rot,
        "box_enabled": box_enabled,
        "cyl_center": cyl_center,
        "cyl_radius": cyl_radius,
        "cyl_half_height": cyl_half_height,
        "cyl_enabled": cyl_enabled,
        "ground_z": ground_z,
        "ceiling_z": ceiling_z,
        "cull_center": torch.cat((sphere_center, box_center, cyl_center), dim=1),
        "cull_axis": torch.cat((torch.zeros_like(sphere_center), box_axis, cyl_axis), dim=1),
        "cull_radius": radius.masked_fill(~enabled, -math.inf),
    }
    # One (row-major) layout for every field, whatever built it: compiled steps guard on
    # strides, and a scene built eagerly must look like one that came out of a graph.
    return Scene(**{k: _row_major(v) for k, v in fields.items()})


def _row_major(x: Tensor) -> Tensor:
    """``x`` in row-major layout (an empty tensor counts as contiguous whatever its strides).

    A type without primitives is empty along the static dim 1 and gets fresh strides.
    """
    return x.new_empty(x.shape) if x.dim() > 1 and x.shape[1] == 0 else x.contiguous()


def rotation_zyx(roll: Tensor, pitch: Tensor, yaw: Tensor) -> Tensor:
    """``RotZ(ψ) RotY(θ) RotX(φ)`` as ``[..., 3, 3]`` (SPEC.md 5.1 box attitude)."""
    cr, sr = torch.cos(roll), torch.sin(roll)
    cp, sp = torch.cos(pitch), torch.sin(pitch)
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    rows = (
        cy * cp,
        cy * sp * sr - sy * cr,
        cy * sp * cr + sy * sr,
        sy * cp,
        sy * sp * sr + cy * cr,
        sy * sp * cr - cy * sr,
        -sp,
        cp * sr,
        cp * cr,
    )
    # Component-major storage (see diffaero_envs.math.rotations): each R_ij is contiguous.
    return torch.stack(rows, dim=0).movedim(0, -1).unflatten(-1, (3, 3))


# ----------------------------------------------------------------------------------------------
# nearest surface points (SPEC.md 5.1)
# ----------------------------------------------------------------------------------------------
def nearest_points(scene: Scene, p: Tensor, include_ceiling: bool) -> tuple[Tensor, Tensor]:
    """Nearest surface point of every obstacle to the points ``p`` ``[N, A, 3]``.

    Returns ``(points [N, A, M, 3], dist [N, A, M])`` in storage order (spheres, boxes,
    cylinders, then the ceiling if ``include_ceiling``); the point is ``p`` itself (distance 0)
    when ``p`` is inside. Disabled obstacles report the point ``p`` and distance ``+inf``.
    No gradient (geometry is detached, SPEC.md 7.3).
    """
    offsets, dist = nearest_offsets(scene, p, include_ceiling)
    return p.detach().unsqueeze(2) + offsets, dist


def nearest_offsets(scene: Scene, p: Tensor, include_ceiling: bool) -> tuple[Tensor, Tensor]:
    """``nearest point − p`` ``[N, A, M, 3]`` (component-major storage) and the distances.

    As :func:`nearest_points`, written per component on contiguous ``[N, A, M]`` slices (the
    step path calls it every step): disabled obstacles read a zero offset and ``+inf``.
    """
    with torch.no_grad():
        px, py, pz = (x.unsqueeze(2) for x in p.detach().unbind(-1))  # [N, A, 1]
        # Kinds with no primitive are skipped (an empty tensor still costs every op's dispatch).
        n_spheres, n_boxes, n_cylinders = scene.counts
        parts: list[tuple[Tensor, Tensor, Tensor]] = []
        if n_spheres:  # spheres: nearest − p = (p − c)(min(1, r/‖p − c‖) − 1); 0 inside
            cx, cy, cz = (c.unsqueeze(1) for c in scene.sphere_center.unbind(-1))
            dx, dy, dz = px - cx, py - cy, pz - cz
            dn = (dx * dx + dy * dy + dz * dz).sqrt()
            k = (scene.sphere_radius.unsqueeze(1) / dn.clamp_min(1e-30)).clamp_max(1.0) - 1.0
            parts.append((dx * k, dy * k, dz * k))
        if n_boxes:  # boxes: R (clamp(local) − local), local = R_boxᵀ (p − c); 0 inside
            cx, cy, cz = (c.unsqueeze(1) for c in scene.box_center.unbind(-1))
            rot = [r.unsqueeze(1) for r in scene.box_rot.flatten(-2).unbind(-1)]  # R_ij
            half = [h.unsqueeze(1) for h in scene.box_half.unbind(-1)]
            local = rotate(rot, (px - cx, py - cy, pz - cz), transpose=True)
            step = [lk.clamp(-hk, hk) - lk for lk, hk in zip(local, half, strict=True)]
            parts.append(tuple(rotate(rot, step, transpose=False)))
        if n_cylinders:  # vertical cylinders: clamp the horizontal offset to r, z to the span
            cx, cy, cz = (c.unsqueeze(1) for c in scene.cyl_center.unbind(-1))
            dx, dy = px - cx, py - cy
            hn = (dx * dx + dy * dy).sqrt()
            k = (scene.cyl_radius.unsqueeze(1) / hn.clamp_min(1e-30)).clamp_max(1.0) - 1.0
            hh = scene.cyl_half_height.unsqueeze(1)
            z_off = torch.maximum(torch.minimum(pz, cz + hh), cz - hh) - pz
            parts.append((dx * k, dy * k, z_off))
        # Disabled primitives read -inf culling radii: a float compare, where a concatenation
        # of the bool masks loads them through an out-of-line mask cast in compiled steps.
        radius = [scene.cull_radius]
        if include_ceiling:  # the solid above z_c: (0, 0, max(z_c − p_z, 0))
            up = (scene.ceiling_z.view(-1, 1, 1) - pz).clamp_min(0.0)
            zero = torch.zeros_like(up)
            parts.append((zero, zero, up))
            ceiling = scene.ceiling_z.unsqueeze(1)
            radius.append(torch.where(torch.isfinite(ceiling), 0.0, -math.inf))
        if not parts:  # no obstacle at all: [N, A, 0]
            empty = px[..., :0]
            parts.append((empty, empty, empty))
        off = (torch.cat(radius, dim=1) == -math.inf).unsqueeze(1)  # [N, 1, M] disabled
        comps = [torch.cat([q[k] for q in parts], dim=2).masked_fill_(off, 0.0) for k in range(3)]
        ox, oy, oz = comps
        dist = (ox * ox + oy * oy + oz * oz).sqrt_().masked_fill_(off, math.inf)
    return stack_last(comps), dist


def rotate(rot: list[Tensor], v: list[Tensor] | tuple[Tensor, ...], transpose: bool) -> list:
    """``R v`` (or ``Rᵀ v``) from the 9 row-major components of R and the 3 of v."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
    x, y, z = v
    if transpose:
        return [
            r00 * x + r10 * y + r20 * z,
            r01 * x + r11 * y + r21 * z,
            r02 * x + r12 * y + r22 * z,
        ]
    return [r00 * x + r01 * y + r02 * z, r10 * x + r11 * y + r12 * z, r20 * x + r21 * y + r22 * z]


# ----------------------------------------------------------------------------------------------
# samplers (SPEC.md 7.3)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneSpec:
    """Distribution of an obstacle scene (one row of SPEC.md 7.3's table)."""

    n_spheres: int
    n_boxes: int
    n_cylinders: int
    half_size: tuple[float, float]  # L range [m] (equal ends: fixed)
    height_scale: float  # h: the scene spans z in ±H, H = h L
    sphere_radii: tuple[float, ...]  # m
    box_lengths: tuple[float, ...]  # l and w, drawn independently [m]
    box_heights: tuple[float, ...]  # m
    cylinder_radii: tuple[float, ...]  # m
    cylinder_heights: tuple[float, ...]  # m
    box_tilt_deg: float  # roll, pitch ~ U[±tilt]; yaw ~ U[±180°]
    sigma_min: float  # placement spread at the path's middle (τ = ½) [m]
    sigma_max: float  # placement spread at the path's ends (τ = 0, 1) [m]
    safety: float  # push distance of the start/target rule [m]
    room: bool  # four walls and a ceiling at +H
    clearance: float  # obstacles closer than this to the start or target are disabled [m]

    def __post_init__(self) -> None:
        for name in ("n_spheres", "n_boxes", "n_cylinders"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
            if value > MAX_OBSTACLES:
                raise ValueError(
                    f"{name} = {value} is more obstacles than fit: at most {MAX_OBSTACLES} "
                    "per type and env (padded arrays)"
                )
        lo, hi = self.half_size
        if not (0.5 < lo <= hi and math.isfinite(hi)):
            raise ValueError(f"half_size must satisfy 0.5 < min <= max < inf, got {self.half_size}")
        for name in (
            "sphere_radii",
            "box_lengths",
            "box_heights",
            "cylinder_radii",
            "cylinder_heights",
        ):
            values = getattr(self, name)
            if not values or any(not (v > 0 and math.isfinite(v)) for v in values):
                raise ValueError(f"{name} must be a non-empty tuple of sizes > 0, got {values}")
        if not (self.height_scale > 0 and self.sigma_min >= 0 and self.sigma_max >= 0):
            raise ValueError("height_scale must be > 0 and sigma_min, sigma_max >= 0")
        if self.safety < 0 or self.clearance < 0:
            raise ValueError("safety and clearance must be >= 0")
        # The room must leave space for the start box and the smallest obstacle.
        if self.room and lo * self.height_scale <= 0.5:
            raise ValueError(
                f"half_size {lo} with height_scale {self.height_scale} leaves no room: "
                "H = h L must exceed 0.5 m"
            )

    @property
    def n_walls(self) -> int:
        """Walls stored at the front of the box arrays (4 in a room, else 0)."""
        return 4 if self.room else 0

    @property
    def n_obstacles(self) -> int:
        """M: obstacles with a nearest point (walls and the ceiling included)."""
        return self.n_spheres + self.n_boxes + self.n_walls + self.n_cylinders + int(self.room)

    @property
    def n_uniform(self) -> int:
        """Uniform draws per env: L, target, start (3), 2 per sphere/cylinder, 5 per box."""
        return 5 + 2 * self.n_spheres + 5 * self.n_boxes + 2 * self.n_cylinders

    @property
    def default_half_size(self) -> float:
        """L without randomization: the middle of the range (5 m for the room)."""
        return 0.5 * (self.half_size[0] + self.half_size[1])

    @property
    def n_random(self) -> int:
        """Randomly placed obstacles per env (walls excluded)."""
        return self.n_spheres + self.n_boxes + self.n_cylinders


def obstacle_counts(n: int, sphere_fraction: float, cylinder_fraction: float) -> tuple[int, ...]:
    """``(n_sph, n_box, n_cyl)`` with ``n_sph = floor(n f_sph + 1e-9)`` (SPEC.md 7.3)."""
    if sphere_fraction < 0 or cylinder_fraction < 0:
        raise ValueError("obstacle fractions must be >= 0")
    n_sph = math.floor(n * sphere_fraction + 1e-9)
    n_cyl = math.floor(n * cylinder_fraction + 1e-9)
    if n_sph + n_cyl > n:
        raise ValueError(
            f"sphere_fraction + cylinder_fraction = {sphere_fraction + cylinder_fraction} > 1: "
            f"{n_sph} spheres and {n_cyl} cylinders do not fit in {n} obstacles"
        )
    return n_sph, n - n_sph - n_cyl, n_cyl


OUTDOOR = SceneSpec(
    n_spheres=9,
    n_boxes=21,
    n_cylinders=0,
    half_size=(25.0, 25.0),
    height_scale=0.25,
    sphere_radii=(0.6, 1.0, 1.4, 1.8),
    box_lengths=(0.6, 0.8, 1.0, 1.2),
    box_heights=(10.0, 11.0, 12.0, 13.0, 14.0),
    cylinder_radii=(0.3, 0.4, 0.5, 0.6),
    cylinder_heights=(10.0, 11.0, 12.0, 13.0, 14.0),
    box_tilt_deg=15.0,
    sigma_min=6.0,
    sigma_max=7.0,
    safety=1.7,
    room=False,
    clearance=0.5,
)
ROOM = SceneSpec(
    n_spheres=4,
    n_boxes=8,
    n_cylinders=0,
    half_size=(3.0, 7.0),
    height_scale=0.25,
    sphere_radii=(0.1, 0.2, 0.3, 0.4),
    box_lengths=(0.1, 0.2, 0.3, 0.4, 0.5),
    box_heights=(3.0, 4.0),
    cylinder_radii=(0.1, 0.15, 0.2, 0.25),
    cylinder_heights=(3.0, 4.0),
    box_tilt_deg=15.0,
    sigma_min=1.0,
    sigma_max=1.5,
    safety=1.0,
    room=True,
    clearance=0.35,
)
PRESETS: dict[str, SceneSpec] = {
    "outdoor": OUTDOOR,
    "room": ROOM,
    "outdoor_mixed": dataclasses.replace(OUTDOOR, n_spheres=10, n_boxes=10, n_cylinders=10),
}


def scene_noise(spec: SceneSpec, generator: torch.Generator, num_envs: int, **kw) -> Tensor:
    """One full-batch draw for :func:`sample_episode`: ``[n_uniform + 2 n_random, N]``.

    The first ``spec.n_uniform`` rows are uniforms (L, target pick, start, then per obstacle),
    the rest standard normals (the lateral and vertical placement offsets of each obstacle).
    """
    u = torch.rand((spec.n_uniform, num_envs), generator=generator, **kw)
    n = torch.randn((2 * spec.n_random, num_envs), generator=generator, **kw)
    return torch.cat((u, n))


# The splitmix64 stream offsets (i + 1)·γ mod 2^64 as a constant table (stream_offsets).
_STREAM_ROWS = 1 << 14
_STREAM = stream_offsets(0, _STREAM_ROWS)
_STREAM_BY_DEVICE: dict[torch.device, Tensor] = {}


def _stream(first: int, rows: int, device: torch.device) -> Tensor:
    if first + rows > _STREAM_ROWS:
        raise ValueError(f"at most {_STREAM_ROWS} keyed draws per env, asked for {first + rows}")
    table = _STREAM_BY_DEVICE.get(device)
    if table is None:
        table = _STREAM_BY_DEVICE[device] = _STREAM.to(device)
    return table[first : first + rows]


def hash_uniform(key: Tensor, rows: int, dtype: torch.dtype, first: int = 0) -> Tensor:
    """``[rows, N]`` uniforms in (0, 1) from per-env int64 keys ``[N]`` (splitmix64 stream).

    Row ``i`` is the ``(first + i)``-th output of the splitmix64 generator seeded with each
    key (24 random bits per value, ``(bits + 0.5) / 2^24``), so any subset of rows or envs can
    be regenerated on its own: a reset draws one key per env from the env's generator and the
    episode's scene is expanded from it only for the rows that reset.
    """
    z = mix(key.view(1, -1) + _stream(first, rows, key.device).view(-1, 1))  # wraps mod 2^64
    return (shift_right(z, 40).to(dtype) + 0.5) * (1.0 / (1 << 24))


def derive_keys(key: Tensor, count: int) -> Tensor:
    """``count`` further 62-bit episode keys ``[count]`` from one int64 key ``[1]`` (no draw).

    splitmix64 outputs on the last rows of the stream table, which scene draws (the first
    rows, :func:`hash_uniform`) never reach.
    """
    z = mix(key.view(1) + _stream(_STREAM_ROWS - count, count, key.device))
    return z & ((1 << KEY_BITS) - 1)


def scene_noise_from_key(spec: SceneSpec, key: Tensor, dtype: torch.dtype) -> Tensor:
    """The draws of :func:`scene_noise` (same layout) expanded from per-env keys ``[N]``.

    Normals come from the uniforms by the Box-Muller transform (pairs of rows).
    """
    n_u, n_n = spec.n_uniform, spec.n_random
    u = hash_uniform(key, n_u + 2 * n_n, dtype)
    radius = (-2.0 * torch.log(u[n_u : n_u + n_n])).sqrt()
    angle = (2.0 * math.pi) * u[n_u + n_n :]
    return torch.cat((u[:n_u], radius * torch.cos(angle), radius * torch.sin(angle)))


def table_lookup(table: tuple[float, ...], index: Tensor, like: Tensor) -> Tensor:
    """``table[index]`` as a tensor of ``like``'s dtype and device."""
    return torch.tensor(table, dtype=like.dtype, device=like.device)[index]


def uniform_choices(u: Tensor, sizes: tuple[int, ...]) -> list[Tensor]:
    """Independent uniform integer choices in ``range(s)`` for each s, from one uniform."""
    total = math.prod(sizes)
    idx = (u * total).long().clamp_(0, total - 1)
    out = []
    for s in sizes:
        out.append(idx % s)
        idx = idx // s
    return out


def start_from_noise(spec: SceneSpec, noise: Tensor, randomize: bool) -> tuple[Tensor, Tensor]:
    """Half size L ``[N]`` and start ``[N, 3]`` from :func:`scene_noise` (rows 0 and 2-4).

    L is drawn from ``spec.half_size`` if ``randomize`` (the room's env-size randomization),
    else the middle of the range; the start is ``U[−L+0.5, L−0.5]² × U[−H+0.5, H−0.5]``.
    """
    lo, hi = spec.half_size
    u = noise[0]
    L = lo + (hi - lo) * u if randomize else torch.full_like(u, spec.default_half_size)
    H = spec.height_scale * L
    span = torch.stack((L - 0.5, L - 0.5, H - 0.5))  # [3, N]
    return L, ((2.0 * noise[2:5] - 1.0) * span).movedim(0, -1)


def sample_target(spec: SceneSpec, half_size: Tensor, start: Tensor, u_target: Tensor) -> Tensor:
    """A target on the 10×10×10 lattice farther than ``d_min`` from the start (SPEC.md 7.3).

    ``half_size`` L ``[N]``, ``start`` ``[N, 3]``, ``u_target`` ``[N]`` uniforms. The target is
    uniform over the points of the lattice spanning the start box that lie farther than
    ``d_min = sqrt(2(L − 1)² + (H − 1)²)`` from the start. Instead of one key per lattice point
    (1000 draws per env) the valid points are counted per (x, y) column from the sorted squared
    z offsets and one uniform picks the k-th valid point: the same distribution from one draw
    and ``[N, 100]`` work. Returns ``[N, 3]``.
    """
    L = half_size
    H = spec.height_scale * L
    span = torch.stack((L - 0.5, L - 0.5, H - 0.5))  # [3, N]
    grid = torch.linspace(-1.0, 1.0, 10, dtype=L.dtype, device=L.device)
    lat = grid.view(1, 1, 10) * span.unsqueeze(-1)  # [3, N, 10] lattice coordinates per axis
    off2 = (lat - start.movedim(-1, 0).unsqueeze(-1)) ** 2  # [3, N, 10] squared offsets
    d2 = 2.0 * (L - 1.0) ** 2 + (H - 1.0) ** 2
    # A point (i, j, k) is valid iff off_z[k]² > d² − off_x[i]² − off_y[j]².
    need = d2.view(-1, 1, 1) - off2[0].unsqueeze(-1) - off2[1].unsqueeze(-2)  # [N, 10, 10]
    z_sorted, z_order = off2[2].sort(dim=-1)  # ascending squared z offsets, [N, 10]
    first = torch.searchsorted(z_sorted, need.flatten(1), right=True)  # [N, 100]
    count = 10 - first  # valid k per (i, j) column: the largest z offsets
    cum = count.cumsum(-1)
    total = cum[:, -1]
    pick = (u_target * total).long().clamp_max(total - 1).clamp_min(0)  # [N]
    cell = torch.searchsorted(cum, pick.unsqueeze(-1), right=True).clamp_max(99)  # [N, 1]
    before = cum.gather(-1, cell) - count.gather(-1, cell)
    rank = first.gather(-1, cell) + (pick.unsqueeze(-1) - before)  # position in z_sorted
    k = z_order.gather(-1, rank.clamp_max(9))
    ij = cell.squeeze(-1)
    return torch.stack(
        (
            lat[0].gather(-1, (ij // 10).unsqueeze(-1)).squeeze(-1),
            lat[1].gather(-1, (ij % 10).unsqueeze(-1)).squeeze(-1),
            lat[2].gather(-1, k).squeeze(-1),
        ),
        dim=-1,
    )


def place_along_path(
    spec: SceneSpec,
    start: Tensor,
    target: Tensor,
    tau: Tensor,
    normal: Tensor,
    rho: Tensor,
    ends: Tensor,
) -> Tensor:
    """Obstacle centres around the start-target segment (SPEC.md 7.3), ``[N, K, 3]``.

    ``start``, ``target`` ``[N, 3]``; ``tau`` ``[N, K]`` uniforms; ``normal`` ``[2, N, K]``
    standard normals; ``rho`` ``[N, K]`` bounding radii for the push rule: once, by
    ``safety`` along the lateral offset, when a centre is closer than ``ρ + safety`` to the
    nearest of ``ends`` ``[N, E, 3]`` (the start and the target; every agent's with several).
    """
    delta = target - start  # [N, 3]
    dx, dy, _ = delta.unbind(-1)
    zero = torch.zeros_like(dx)
    e_h = stack_last((-dy, dx, zero))
    e_h = e_h / dot(e_h, e_h).clamp_min(1e-12).sqrt().unsqueeze(-1)
    e_d = delta / dot(delta, delta).clamp_min(1e-12).sqrt().unsqueeze(-1)
    e_3 = cross(e_d, e_h)
    sigma = 2.0 * (tau - 0.5).abs() * (spec.sigma_max - spec.sigma_min) + spec.sigma_min
    n1 = normal[0] * sigma
    n2 = normal[1] * sigma * spec.height_scale
    offset = n1.unsqueeze(-1) * e_h.unsqueeze(1) + n2.unsqueeze(-1) * e_3.unsqueeze(1)
    centre = start.unsqueeze(1) + tau.unsqueeze(-1) * delta.unsqueeze(1) + offset
    # Parity push: once, by `safety`, along the offset direction, if too close to any end.
    gap = centre.unsqueeze(2) - ends.unsqueeze(1)  # [N, K, E, 3]
    near = dot(gap, gap).amin(-1) < (rho + spec.safety) ** 2  # [N, K]
    direction = offset / dot(offset, offset).clamp_min(1e-12).sqrt().unsqueeze(-1)
    return torch.where(near.unsqueeze(-1), centre + spec.safety * direction, centre)


def sample_episode(
    spec: SceneSpec, noise: Tensor, randomize: bool
) -> tuple[Tensor, Tensor, Tensor, Scene]:
    """Start, target, half size and obstacle scene of every env from :func:`scene_noise`.

    Pure and vectorized. Returns ``(start [N, 3], target [N, 3], L [N], scene)``; L is drawn
    from ``spec.half_size`` if ``randomize`` (the room's env-size randomization), else the
    middle of the range. The scene is :func:`sample_scene` around the start-target segment.
    """
    L, start = start_from_noise(spec, noise, randomize)
    target = sample_target(spec, L, start, noise[1])
    ends = torch.stack((start, target), dim=1)  # [N, 2, 3]
    return start, target, L, sample_scene(spec, noise, L, start, target, ends)


def sample_scene(
    spec: SceneSpec, noise: Tensor, L: Tensor, start: Tensor, target: Tensor, ends: Tensor
) -> Scene:
    """The obstacle scene of every env along ``start -> target`` ``[N, 3]`` (SPEC.md 7.3).

    Sizes and attitudes from the discrete sets and the placement (:func:`place_along_path`)
    come from the draws of :func:`scene_noise`; ``L`` ``[N]`` is the half size. ``ends``
    ``[N, E, 3]`` are the points obstacles keep clear of: pushed away from (the parity push)
    and, when their surface still lies within ``spec.clearance`` of one, disabled [fix: the
    original's single push does not always clear tall boxes]. One agent's are its start and
    target; a formation's every agent's (SPEC.md 7.5).
    """
    n_env = noise.shape[1]
    S, B, C = spec.n_spheres, spec.n_boxes, spec.n_cylinders
    u = noise[: spec.n_uniform]
    normal = noise[spec.n_uniform :].view(2, spec.n_random, n_env).transpose(1, 2)
    H = spec.height_scale * L
    pos = 5
    u_s, pos = u[pos : pos + 2 * S].view(2, S, n_env).transpose(1, 2), pos + 2 * S
    u_b, pos = u[pos : pos + 5 * B].view(5, B, n_env).transpose(1, 2), pos + 5 * B
    u_c = u[pos : pos + 2 * C].view(2, C, n_env).transpose(1, 2)
    # Sizes from the discrete sets.
    (ri,) = uniform_choices(u_s[1], (len(spec.sphere_radii),))
    s_rad = table_lookup(spec.sphere_radii, ri, start)
    li, wi, hi_ = uniform_choices(u_b[1], (len(spec.box_lengths),) * 2 + (len(spec.box_heights),))
    b_half = 0.5 * stack_last(
        (
            table_lookup(spec.box_lengths, li, start),
            table_lookup(spec.box_lengths, wi, start),
            table_lookup(spec.box_heights, hi_, start),
        )
    )
    tilt = math.radians(spec.box_tilt_deg)
    b_rot = rotation_zyx(
        (2.0 * u_b[2] - 1.0) * tilt, (2.0 * u_b[3] - 1.0) * tilt, (2.0 * u_b[4] - 1.0) * math.pi
    )
    ci, chi = uniform_choices(u_c[1], (len(spec.cylinder_radii), len(spec.cylinder_heights)))
    c_rad = table_lookup(spec.cylinder_radii, ci, start)
    c_hh = 0.5 * table_lookup(spec.cylinder_heights, chi, start)
    # Placement along the path, all random obstacles at once.
    tau = torch.cat((u_s[0], u_b[0], u_c[0]), dim=1)
    rho = torch.cat((s_rad, dot(b_half, b_half).sqrt(), (c_rad**2 + c_hh**2).sqrt()), dim=1)
    centre = place_along_path(spec, start, target, tau, normal, rho, ends)
    s_c, b_c, c_c = centre.split((S, B, C), dim=1)
    if spec.room:
        b_c, b_half, b_rot = with_walls(b_c, b_half, b_rot, L, H)
    ground = -H
    ceiling = H if spec.room else torch.full_like(H, math.inf)
    scene = build_scene(s_c, s_rad, b_c, b_half, b_rot, c_c, c_rad, c_hh, ground, ceiling)
    # Disable random obstacles that touch the clearance balls of the ends.
    _, dist = nearest_offsets(scene, ends, include_ceiling=False)
    free = (dist >= spec.clearance).all(1)  # [N, S + walls + B + C]
    walls = spec.n_walls
    if walls:  # the walls stay (the start box keeps 0.45 m from them)
        free[:, S : S + walls] = True
    return scene.with_enabled(free)  # the same scene with the masks (cheaper than a rebuild)


def with_walls(
    centre: Tensor, half: Tensor, rot: Tensor, L: Tensor, H: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Prepend the four room walls (axis-aligned, 0.1 m thick, spanning ±H) to the boxes."""
    zero = torch.zeros_like(L)
    thick = zero + 0.05
    w_c = torch.stack(
        (
            stack_last((zero, L, zero)),
            stack_last((zero, -L, zero)),
            stack_last((L, zero, zero)),
            stack_last((-L, zero, zero)),
        ),
        dim=1,
    )
    w_half = torch.stack(
        (
            stack_last((L, thick, H)),
            stack_last((L, thick, H)),
            stack_last((thick, L, H)),
            stack_last((thick, L, H)),
        ),
        dim=1,
    )
    eye = torch.eye(3, dtype=L.dtype, device=L.device).expand(L.shape[0], 4, 3, 3)
    return (
        torch.cat((w_c, centre), dim=1),
        torch.cat((w_half, half), dim=1),
        torch.cat((eye, rot), dim=1),
    )
