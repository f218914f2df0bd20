"""Batched analytic ray casting with field-of-view and range culling (SPEC.md 5.2).

A sensor is a fixed :class:`RayPattern`: unit ray directions in the sensor frame, grouped in
rectangular *tiles* of the image, each ray with its own search range. :class:`RayCaster` casts
the pattern from every view (env x agent) into a :class:`~diffaero_envs.scene.obstacles.Scene`
and returns the distance to the first hit per ray (``+inf`` when nothing is hit within the
ray's range). Rendering carries no gradient (SPEC.md 5.2).

Strategies (both give the same distances, tested):

* ``"ragged"`` (default on every device; measured several times faster than ``"dense"`` on the
  CPU at every size of the benchmark grid): a dense, static-shape pass tests the culling capsule
  of every (view, primitive) pair against the range and the sensor's outer bounds; the
  surviving pairs are gathered with ``nonzero`` (a host synchronisation), tested against every
  tile's bounding planes (factorized into tile rows and columns), and the surviving
  (pair, tile) triples are intersected with the rays of their tile only. Results are
  scatter-min'ed into the ground/ceiling hits. Cost follows what each sensor can see.
* ``"dense"``: every primitive against every ray, chunked over rays; static shapes, no host
  synchronisation (for CUDA graphs / full-graph compilation), cost ``N·M·rays``.

Culling is conservative: a primitive is skipped only if its culling capsule (SPEC.md 5.1: the
bounding sphere test of 5.2 generalized to a segment, which is much tighter for tall boxes and
cylinders) lies outside the sensor's range or entirely on the outer side of a bounding plane
(or, for a LiDAR, entirely above or below its elevation band), widened by a margin of
``1e-4 (t_max + ρ)`` so that rounding cannot cull a grazing hit. Hits beyond a ray's range are
always reported as misses, so culling never changes an output.

Compilation: the ragged strategy is written without host-side integers, so an enclosing
``torch.compile`` traces it whole (``nonzero`` with dynamic output shapes) once dynamo captures
data-dependent shapes; ``RayCaster(compile=True)`` (and ``compile=True`` envs) turn that on
(``torch._dynamo.config.capture_dynamic_output_shape_ops``). Eagerly, the triples are processed
in cache-sized chunks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.scene.obstacles import Scene, rotate

STRATEGIES = ("auto", "ragged", "dense")
EPS_DIR = 1e-12  # |d'_k| below this is replaced by ±EPS_DIR in the slab test (SPEC.md 5.2)
CULL_MARGIN = 1e-4  # relative widening of every culling test


@dataclass(frozen=True)
class RayPattern:
    """The fixed rays of a sensor, grouped into ``Th x Tw`` tiles of ``th x tw`` rays.

    ``directions[t, r]`` is ray ``r`` of tile ``t = ti·Tw + tj``, covering image rows
    ``ti·th + r // tw`` and columns ``tj·tw + r % tw``. Every ray of tile ``(ti, tj)`` lies on
    the inner side (``n·d >= 0``) of the planes ``row_planes[ti]`` and ``col_planes[tj]``, and
    every ray of the sensor on the inner side of ``outer_planes``.
    """

    directions: Tensor  # [T, R_t, 3] unit, sensor frame
    ray_range: Tensor  # [T, R_t] m, search range per ray
    image_shape: tuple[int, int]  # (H, W)
    tile_shape: tuple[int, int]  # (th, tw)
    row_planes: Tensor  # [Th, K_r, 3] unit inward normals through the origin (K_r may be 0)
    col_planes: Tensor  # [Tw, K_c, 3] unit inward normals through the origin (K_c may be 0)
    outer_planes: Tensor  # [K, 3] unit inward normals bounding the whole sensor (K may be 0)
    elevation: tuple[float, float] | None  # (e_min, e_max) rad of a LiDAR band, else None
    max_range: float  # the largest per-ray range [m]

    @property
    def grid(self) -> tuple[int, int]:
        """``(Th, Tw)``: tiles per image column and row."""
        (h, w), (th, tw) = self.image_shape, self.tile_shape
        return h // th, w // tw

    @property
    def num_rays(self) -> int:
        """Rays per view, ``H·W``."""
        return self.image_shape[0] * self.image_shape[1]

    def to_image(self, x: Tensor) -> Tensor:
        """``[..., T, R_t]`` tile-major values -> ``[..., H, W]`` image."""
        (th_n, tw_n), (th, tw) = self.grid, self.tile_shape
        lead = x.shape[:-2]
        x = x.reshape(*lead, th_n, tw_n, th, tw).transpose(-3, -2)
        return x.reshape(*lead, *self.image_shape)

    def from_image(self, x: Tensor) -> Tensor:
        """``[..., H, W]`` image -> ``[..., T, R_t]`` tile-major values."""
        (th_n, tw_n), (th, tw) = self.grid, self.tile_shape
        lead = x.shape[:-2]
        x = x.reshape(*lead, th_n, th, tw_n, tw).transpose(-3, -2)
        return x.reshape(*lead, th_n * tw_n, th * tw)

    def to(self, device: torch.device, dtype: torch.dtype) -> RayPattern:
        """A copy with every tensor on ``device`` in ``dtype``."""

        def cast(t: Tensor) -> Tensor:
            return t.to(device=device, dtype=dtype)

        return RayPattern(
            cast(self.directions),
            cast(self.ray_range),
            self.image_shape,
            self.tile_shape,
            cast(self.row_planes),
            cast(self.col_planes),
            cast(self.outer_planes),
            self.elevation,
            self.max_range,
        )


def ray_pattern(directions: Tensor, max_range: float | Tensor) -> RayPattern:
    """A single-tile pattern of arbitrary unit rays ``[R, 3]`` (range culling only).

    ``max_range`` is one range for every ray or a per-ray ``[R]`` tensor.
    """
    d = directions / directions.norm(dim=-1, keepdim=True)
    r = torch.as_tensor(max_range, dtype=d.dtype, device=d.device).expand(d.shape[0])
    empty = d.new_zeros(1, 0, 3)
    return RayPattern(
        directions=d.unsqueeze(0),
        ray_range=r.unsqueeze(0).clone(),
        image_shape=(1, d.shape[0]),
        tile_shape=(1, d.shape[0]),
        row_planes=empty,
        col_planes=empty,
        outer_planes=d.new_zeros(0, 3),
        elevation=None,
        max_range=float(r.max()),
    )


def default_tile(n: int, target: int = 8) -> int:
    """The largest divisor of ``n`` that is at most ``target`` (tile size along one axis)."""
    return max(d for d in range(1, min(n, target) + 1) if n % d == 0)


def tile_rays(image: Tensor, tile_shape: tuple[int, int]) -> Tensor:
    """``[H, W, k]`` per-pixel values -> ``[T, R_t, k]`` tile-major (see :class:`RayPattern`)."""
    h, w, k = image.shape
    th, tw = tile_shape
    x = image.reshape(h // th, th, w // tw, tw, k).transpose(1, 2)
    return x.reshape((h // th) * (w // tw), th * tw, k)


def check_pattern(pattern: RayPattern, tol: float = 1e-6) -> None:
    """Assert that every ray lies inside its tile's planes and the outer planes.

    Raises:
        ValueError: if a bounding plane would cull one of its own rays.

    """
    d = pattern.directions  # [T, R, 3]
    th_n, tw_n = pattern.grid
    rows = torch.arange(d.shape[0], device=d.device) // tw_n
    cols = torch.arange(d.shape[0], device=d.device) % tw_n
    checks = [
        (pattern.row_planes[rows], "row"),
        (pattern.col_planes[cols], "column"),
        (pattern.outer_planes.expand(d.shape[0], -1, -1), "outer"),
    ]
    for planes, name in checks:
        if planes.shape[-2] == 0:
            continue
        inner = (planes.unsqueeze(1) * d.unsqueeze(2)).sum(-1)  # [T, R, K]
        if bool((inner < -tol).any()):
            raise ValueError(f"a {name} bounding plane of the ray pattern excludes its own rays")


# ----------------------------------------------------------------------------------------------
# per-primitive kernels in the sensor frame (all inputs broadcast: pair params [Q, 1], rays
# [Q, R] or [1, R]); they return the hit distance, +inf for no hit, 0 from inside
# ----------------------------------------------------------------------------------------------
def sphere_kernel(cx: Tensor, cy: Tensor, cz: Tensor, kappa: Tensor, d: tuple) -> Tensor:
    """Sphere with centre ``c'`` (sensor frame, relative to the origin), ``κ = ‖c'‖² − r²``.

    With ``w = c'·d``: hit iff ``w > 0`` and ``w² ≥ κ``, ``t = w − sqrt(w² − κ)``; ``κ ≤ 0``
    (origin inside) gives 0.
    """
    dx, dy, dz = d
    w = cx * dx + cy * dy + cz * dz
    disc = w * w - kappa
    t = w - disc.clamp_min(0.0).sqrt()
    # masked_fill with Python scalars: no 0-dim tensor per call (measurable in eager mode)
    t = t.masked_fill_((w <= 0) | (disc < 0), math.inf)
    return t.masked_fill_(kappa <= 0, 0.0)


def box_kernel(o: tuple, m: tuple, h: tuple, d: tuple) -> Tensor:
    """Oriented box (slab test of SPEC.md 5.2).

    ``o`` is the origin in the box frame, ``m`` the 9 row-major components of the sensor->box
    rotation, ``h`` the half sizes.
    """
    dx, dy, dz = d
    s_min = f_min = None
    for k in range(3):
        dk = torch.addcmul(torch.addcmul(m[3 * k] * dx, m[3 * k + 1], dy), m[3 * k + 2], dz)
        # |d| < 1e-12 -> ±1e-12 (SPEC.md 5.2) as a clamp of 1/d (a zero keeps its IEEE sign:
        # -0.0 gives -1e12 where the SPEC says +1e12; only a ray lying exactly in a face plane
        # could tell, and there both readings are a touching hit or a miss).
        inv = torch.reciprocal(dk).clamp_(-1.0 / EPS_DIR, 1.0 / EPS_DIR)
        u = o[k] * inv
        v = h[k] * inv.abs()
        # Slab k spans t in [−(u + v), v − u]; track min(u + v) and min(v − u).
        s_k, f_k = u + v, v - u
        s_min = s_k if s_min is None else torch.minimum(s_min, s_k)
        f_min = f_k if f_min is None else torch.minimum(f_min, f_k)
    # t_in = −s_min, t_out = f_min: hit iff t_in <= t_out and t_out >= 0; t = max(t_in, 0).
    miss = (s_min + f_min < 0) | (f_min < 0)
    return s_min.neg().clamp_min_(0.0).masked_fill_(miss, math.inf)


def cylinder_kernel(m: tuple, u: tuple, mzw: Tensor, c: Tensor, hh: Tensor, d: tuple) -> Tensor:
    """Vertical cylinder: the side and the cap facing the ray (SPEC.md 5.2).

    ``m = Rᵀ(o − c)`` (sensor frame), ``u = Rᵀ e3``, ``mzw = (o − c)_z``,
    ``c = ‖(o − c)_xy‖² − r²``, half height ``hh``.
    """
    dx, dy, dz_s = d
    dz = u[0] * dx + u[1] * dy + u[2] * dz_s  # world z of the ray
    b = m[0] * dx + m[1] * dy + m[2] * dz_s - mzw * dz  # (o − c)_xy · d_xy
    a = 1.0 - dz * dz  # ‖d_xy‖²
    disc = b * b - a * c
    ts = (-b - disc.clamp_min(0.0).sqrt()) / a.clamp_min(1e-30)
    zs = mzw + ts * dz
    side = (a > 0) & (disc >= 0) & (ts >= 0) & (zs.abs() <= hh)
    # The cap facing the ray: the only cap that can be the first hit from outside.
    flat = dz == 0
    tc = (torch.where(dz > 0, -hh, hh) - mzw) / dz.masked_fill(flat, 1.0)
    no_cap = flat | (tc < 0) | (c + tc * (2.0 * b + tc * a) > 0)
    t = torch.minimum(ts.masked_fill_(~side, math.inf), tc.masked_fill_(no_cap, math.inf))
    inside = (c <= 0) & (mzw.abs() <= hh)
    return t.masked_fill_(inside, 0.0)


def plane_kernel(u: tuple, above_ground: Tensor, below_ceiling: Tensor, d: tuple) -> Tensor:
    """Ground and ceiling planes; 0 when the origin is beyond a plane.

    ``u = Rᵀ e3``; the heights of the origin above the ground and below the ceiling are
    ``+inf`` when a plane is absent.
    """
    dx, dy, dz_s = d
    dz = u[0] * dx + u[1] * dy + u[2] * dz_s
    t = torch.where(dz < 0, -above_ground, below_ceiling) / dz  # ±0 -> ±inf; -inf: a miss
    t = t.masked_fill_(t < 0, math.inf)
    return t.masked_fill_((above_ground <= 0) | (below_ceiling <= 0), 0.0)


# ----------------------------------------------------------------------------------------------
# the caster
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Views:
    """Sensor poses of every view (env x agent), flattened to ``V = N·A`` rows."""

    origin: tuple[Tensor, Tensor, Tensor]  # world, [V] each
    rot: list[Tensor]  # 9 row-major components of R (sensor -> world), [V] each
    n_agents: int


class RayCaster:
    """Cast a :class:`RayPattern` from every view into a scene.

    Args:
        pattern: the sensor's rays (on the env's device and dtype).
        strategy: ``"auto"`` (= ``"ragged"``), ``"ragged"`` or ``"dense"``.
        chunk_elements: bound on the elements of one ``[rows, rays]`` intersection block in
            eager mode (memory stays bounded and blocks stay in cache at any batch size);
            ``None``: 65536. Traced (compiled) code runs one fused block.
        compile: the caster will run inside ``torch.compile``d code: let dynamo capture the
            data-dependent shapes of ``nonzero`` so that the caster traces into one graph
            (process-wide dynamo setting, only ever turned on).

    """

    def __init__(
        self,
        pattern: RayPattern,
        strategy: str = "auto",
        chunk_elements: int | None = None,
        compile: bool = False,
    ) -> None:
        if strategy not in STRATEGIES:
            raise ValueError(f"raycast strategy must be one of {STRATEGIES}, got {strategy!r}")
        if chunk_elements is not None and (
            isinstance(chunk_elements, bool) or not isinstance(chunk_elements, int)
        ):
            raise TypeError(f"chunk_elements must be an int or None, got {chunk_elements!r}")
        if chunk_elements is not None and chunk_elements < 1:
            raise ValueError(f"chunk_elements must be >= 1, got {chunk_elements}")
        check_pattern(pattern)
        self.pattern = pattern
        self.strategy = "ragged" if strategy == "auto" else strategy
        self.chunk_elements = chunk_elements or 1 << 16  # eager: cache-sized blocks
        if compile:
            torch._dynamo.config.capture_dynamic_output_shape_ops = True
        kernels: dict[str, Callable] = {
            "sphere": _sphere_block,
            "box": _box_block,
            "cylinder": _cylinder_block,
        }
        self.kernels = kernels
        # The stages of the ragged strategy (plain functions; a table so that profilers and
        # tests can wrap them).
        self.pieces: dict[str, Callable] = {
            "front": self._front,
            "tiles": self._tile_visibility,
            "planes": _plane_hits,
            "params": _pair_params,
            "sphere": _triples_sphere,
            "box": _triples_box,
            "cylinder": _triples_cylinder,
        }
        d = pattern.directions
        self._dirs = tuple(d[..., k] for k in range(3))  # [T, R_t] each
        # Image-ordered rays (dense strategy) and, per tile ray, its pixel index: every
        # strategy writes its distances straight into the [V, H·W] image layout.
        self._flat_dirs = tuple(pattern.to_image(x).reshape(1, -1) for x in self._dirs)
        self._dirs_rows = d.transpose(1, 2).reshape(d.shape[0], -1)  # [T, 3·R_t], for gathers
        self._range = pattern.ray_range
        self._range_img = pattern.to_image(pattern.ray_range)  # [H, W]
        n_pix = pattern.num_rays
        self._pix = pattern.from_image(
            torch.arange(n_pix, device=d.device).view(pattern.image_shape)
        )
        self._outer = pattern.outer_planes.tolist()  # Python constants of the capsule tests
        # Bounding cone of every tile (axis, cos/sin of the half-angle widened by 1e-4 rad) and
        # its largest ray range: the ground/ceiling test per (view, tile).
        axis = d.sum(1)
        axis = axis / axis.norm(dim=-1, keepdim=True)
        half = torch.acos((d * axis.unsqueeze(1)).sum(-1).clamp(-1.0, 1.0)).amax(1) + 1e-4
        self._cone = (*axis.unbind(-1), half.cos(), half.sin())
        self._tile_range = pattern.ray_range.amax(1) * (1.0 + CULL_MARGIN)

    # -- public ---------------------------------------------------------------------------
    def cast(self, scene: Scene, origin: Tensor, rot: Tensor, cap: bool = True) -> Tensor:
        """Distances ``[N, A, H, W]`` of every ray (image layout).

        ``origin`` ``[N, A, 3]`` (world) and ``rot`` ``[N, A, 3, 3]`` (sensor -> world) are the
        detached sensor poses; ``+inf`` marks rays without a hit within their range. With
        ``cap=False`` hits beyond a ray's range may be reported too (whether they are depends
        on culling), for callers that clamp at the range themselves.
        """
        n, a = origin.shape[:2]
        with torch.no_grad():
            views = _Views(
                tuple(x.reshape(-1) for x in origin.detach().unbind(-1)),
                [x.reshape(-1) for x in rot.detach().flatten(-2).unbind(-1)],
                a,
            )
            if self.strategy == "dense":
                out = self._dense(scene, views, self._planes(scene, views))
            else:
                out = _ragged_region(self, scene, views)
            t = out.view(n, a, *self.pattern.image_shape)
            if cap:
                t = t.masked_fill(t > self._range_img, math.inf)
        return t

    # -- shared pieces --------------------------------------------------------------------
    def _planes(self, scene: Scene, views: _Views) -> Tensor:
        """Ground and ceiling hits of every ray, ``[V, T·R_t]`` (contiguous, written to)."""
        rep = views.n_agents
        oz = views.origin[2].unsqueeze(-1)
        ground = scene.ground_z.repeat_interleave(rep).unsqueeze(-1)
        ceiling = scene.ceiling_z.repeat_interleave(rep).unsqueeze(-1)
        u = tuple(views.rot[6 + k].unsqueeze(-1) for k in range(3))
        return plane_kernel(u, oz - ground, ceiling - oz, self._flat_dirs).contiguous()

    def _front(self, scene: Scene, views: _Views) -> tuple:
        """The static-shape tests of the ragged strategy: capsules and planes."""
        vis, geom = self._cull(scene, views)
        return vis, geom, self._plane_visibility(scene, views)

    def _plane_visibility(self, scene: Scene, views: _Views) -> tuple[Tensor, ...]:
        """Which (view, tile) can see the ground or ceiling within range, ``[V, T]``.

        The smallest and largest world-z component of a tile's rays are bounded through its
        bounding cone: for ``cos θ = u·axis`` (``u = Rᵀ e3``), ``min d_z = cos(θ + β)`` (or
        −1 once ``θ + β ≥ π``), likewise the maximum. Returns the mask, ``u`` and the heights.
        """
        rep = views.n_agents
        oz = views.origin[2].unsqueeze(-1)
        above = oz - scene.ground_z.repeat_interleave(rep).unsqueeze(-1)  # [V, 1]
        below = scene.ceiling_z.repeat_interleave(rep).unsqueeze(-1) - oz
        u = tuple(views.rot[6 + k].unsqueeze(-1) for k in range(3))
        ax, ay, az, cb, sb = self._cone
        c = u[0] * ax + u[1] * ay + u[2] * az  # [V, T]
        s = (1.0 - c * c).clamp_min(0.0).sqrt()
        dz_min = (c * cb - s * sb).masked_fill_(c <= -cb, -1.0)
        dz_max = (c * cb + s * sb).masked_fill_(c >= cb, 1.0)
        reach = self._tile_range
        ground = (dz_min * reach < -above) | (above <= 0)
        ceiling = (dz_max * reach > below) | (below <= 0)
        return ground | ceiling, u, above, below

    def _cull(self, scene: Scene, views: _Views) -> tuple[Tensor, tuple]:
        """Static-shape capsule tests of every (view, primitive): visibility ``[M, N, A]``.

        Also returns the sensor-frame capsule geometry ``(δ', s', ρ)`` per pair, ``[N, A, M]``.
        """
        rep = views.n_agents
        n = scene.num_envs
        o = [x.view(n, rep, 1) for x in views.origin]
        rot = [x.view(n, rep, 1) for x in views.rot]
        cc = scene.cull_center.unsqueeze(1).unbind(-1)  # [N, 1, M] each
        delta = [c - ok for c, ok in zip(cc, o, strict=True)]  # world, centre − origin
        axis = scene.cull_axis.unsqueeze(1).unbind(-1)
        t_max = self.pattern.max_range
        rho = scene.cull_radius.unsqueeze(1)
        rho = rho + CULL_MARGIN * (t_max + rho.clamp_min(0.0))
        # Range: distance from the origin to the capsule segment c + μ s, μ in [−1, 1].
        ds = delta[0] * axis[0] + delta[1] * axis[1] + delta[2] * axis[2]
        ss = axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]
        mu = (-ds / ss.clamp_min(1e-30)).clamp(-1.0, 1.0)
        near = [dk + mu * sk for dk, sk in zip(delta, axis, strict=True)]
        dist2 = near[0] * near[0] + near[1] * near[1] + near[2] * near[2]
        limit = (t_max * (1.0 + CULL_MARGIN) + rho).clamp_min(0.0)
        vis = (dist2 <= limit * limit) & (rho > -math.inf)
        dl = rotate(rot, delta, transpose=True)  # sensor frame
        sl = rotate(rot, axis, transpose=True)
        for plane in self._outer:
            vis = vis & _plane_keep(plane, dl, sl, rho)
        if self.pattern.elevation is not None:
            vis = vis & ~_beyond_band(self.pattern.elevation, dl, sl, rho)
        return vis.permute(2, 0, 1), (dl, sl, rho)

    def _dense(self, scene: Scene, views: _Views, out: Tensor) -> Tensor:
        """Every primitive against every ray, chunked over rays (no culling, static shapes)."""
        rep = views.n_agents
        params = _pair_params(scene, views, None)  # per type: tuples of [V·M_type, 1]
        counts = scene.counts
        n_views, n_rays = out.shape
        for kind, m_type in zip(("sphere", "box", "cylinder"), counts, strict=True):
            if m_type == 0:
                continue
            enabled = getattr(scene, f"{_PREFIX[kind]}_enabled")
            enabled = enabled.repeat_interleave(rep, dim=0).reshape(-1, 1)
            step = max(1, self.chunk_elements // (n_views * m_type))
            for r0 in range(0, n_rays, step):
                d = tuple(x[:, r0 : r0 + step] for x in self._flat_dirs)
                t = self.kernels[kind](params[kind], d)
                t = torch.where(enabled, t, math.inf).view(n_views, m_type, -1).amin(1)
                out[:, r0 : r0 + step] = torch.minimum(out[:, r0 : r0 + step], t)
        return out

    def _ragged(self, scene: Scene, views: _Views) -> Tensor:
        """Gather visible pairs, cull per tile, intersect each triple with its tile's rays.

        Returns the distances ``[V, T·R_t]``: the planes' hits first (only the (view, tile)
        pairs that can see one), then the scatter-min of the primitives' hits. Written without
        host-side integers so that a compiled step can trace it whole (``nonzero`` with dynamic
        output shapes); eagerly, the triples are processed in cache-sized chunks.
        """
        rep = views.n_agents
        n_tiles, r_t = self._range.shape
        n_views = views.origin[0].shape[0]
        vis, geom, planes = self.pieces["front"](scene, views)
        rho_all = geom[2]
        n_pix = n_tiles * r_t
        out = torch.full((n_views, n_pix), math.inf, dtype=rho_all.dtype, device=rho_all.device)
        flat_out = out.view(n_views * n_pix)
        # Ground and ceiling, only where a tile can see them (no duplicates: a plain copy).
        hits = planes[0].nonzero()  # host sync: ragged path (SPEC.md 2.2); [G, 2] = (view, tile)
        for chunk in self._chunks(hits):
            v, tile = chunk.unbind(-1)
            t = self.pieces["planes"](planes[1:], v, tile, self._dirs_rows)
            pos = (v * n_pix).unsqueeze(-1) + self._pix.index_select(0, tile)
            flat_out.index_copy_(0, pos.view(-1), t.view(-1))
        tw_n = self.pattern.grid[1]
        n_prims = vis.shape[0]
        m0 = 0
        for kind, m_type in zip(("sphere", "box", "cylinder"), scene.counts, strict=True):
            if m_type == 0:
                continue
            pairs = vis[m0 : m0 + m_type].nonzero()  # host sync: ragged path; (m, n, a)
            m_idx, n_idx, a_idx = pairs.unbind(-1)
            view = n_idx * rep + a_idx
            flat = view * n_prims + (m_idx + m0)  # into the [N, A, M] capsule geometry
            tiles = self.pieces["tiles"](geom, flat, scene.num_envs, rep)  # [P, Th, Tw]
            triples = tiles.nonzero()  # host sync: ragged path; [Q, 3] = (pair, ti, tj)
            params = self.pieces["params"](scene, views, (n_idx, view, m_idx), kind)
            for chunk in self._chunks(triples):
                p_idx = chunk[:, 0]
                tile = chunk[:, 1] * tw_n + chunk[:, 2]
                t = self.pieces[kind](params, p_idx, tile, self._dirs_rows)
                start = (view.index_select(0, p_idx) * n_pix).unsqueeze(-1)
                pos = start + self._pix.index_select(0, tile)
                flat_out.scatter_reduce_(0, pos.view(-1), t.view(-1), "amin")
            m0 += m_type
        return out

    def _chunks(self, items: Tensor) -> list[Tensor]:
        """``items`` in blocks of ``chunk_elements / R_t`` rows (one block when compiling)."""
        if torch.compiler.is_compiling():
            return [items]
        step = max(1, self.chunk_elements // self._range.shape[1])
        return [items[i : i + step] for i in range(0, items.shape[0], step)]

    def _tile_visibility(self, geom: tuple, flat: Tensor, n_envs: int, rep: int) -> Tensor:
        """Per visible pair and tile: the capsule is not outside a tile plane, ``[P, Th, Tw]``.

        ``geom`` is the sensor-frame capsule geometry ``(δ', s', ρ)`` of every (view,
        primitive) and ``flat`` the flat indices of the visible pairs.
        """
        dl = [x.reshape(-1).index_select(0, flat) for x in geom[0]]
        sl = [x.reshape(-1).index_select(0, flat) for x in geom[1]]
        rho = geom[2].expand(n_envs, rep, -1).reshape(-1).index_select(0, flat)
        th_n, tw_n = self.pattern.grid
        p = rho.shape[0]
        ok_rows = torch.ones(p, th_n, dtype=torch.bool, device=rho.device)
        ok_cols = torch.ones(p, tw_n, dtype=torch.bool, device=rho.device)
        x = [v.unsqueeze(-1) for v in (*dl, *sl, rho)]
        for planes, ok in ((self.pattern.row_planes, ok_rows), (self.pattern.col_planes, ok_cols)):
            for k in range(planes.shape[1]):
                n = planes[:, k]  # [T_axis, 3]
                ok &= _plane_keep_t(n, x)
        return ok_rows.unsqueeze(-1) & ok_cols.unsqueeze(-2)


_PREFIX = {"sphere": "sphere", "box": "box", "cylinder": "cyl"}


def _ragged_region(caster: RayCaster, scene: Scene, views: _Views) -> Tensor:
    """The ragged strategy (synchronizes with the host through ``nonzero``).

    Inside a compiled step it is traced whole when dynamo captures dynamic output shapes
    (``torch._dynamo.config.capture_dynamic_output_shape_ops``, which the obstacle tasks turn
    on for ``compile=True``); otherwise dynamo breaks the graph at each ``nonzero``.
    """
    return caster._ragged(scene, views)


def _plane_hits(planes: tuple, v: Tensor, tile: Tensor, dirs_rows: Tensor) -> Tensor:
    """Ground/ceiling distances of the rays of the (view, tile) pairs ``(v, tile)``."""
    u, above, below = planes
    r_t = dirs_rows.shape[1] // 3
    d = dirs_rows.index_select(0, tile).view(v.shape[0], 3, r_t).unbind(1)
    uv = tuple(x.index_select(0, v) for x in u)
    return plane_kernel(uv, above.index_select(0, v), below.index_select(0, v), d)


def _triple_inputs(params: tuple, lp: Tensor, tile: Tensor, dirs_rows: Tensor) -> tuple:
    """The pair parameters of each triple (``lp`` indexes the pairs) and its tile's rays."""
    d = dirs_rows.index_select(0, tile)
    rays = d.view(d.shape[0], 3, dirs_rows.shape[1] // 3).unbind(1)  # explicit sizes: Q may be 0
    return tuple(x.index_select(0, lp) for x in params), rays


def _triples_sphere(params: tuple, lp: Tensor, tile: Tensor, dirs_rows: Tensor) -> Tensor:
    """Sphere hits of (pair, tile) triples: gather the pair parameters and tile rays, cast."""
    return _sphere_block(*_triple_inputs(params, lp, tile, dirs_rows))


def _triples_box(params: tuple, lp: Tensor, tile: Tensor, dirs_rows: Tensor) -> Tensor:
    """Box hits of (pair, tile) triples."""
    return _box_block(*_triple_inputs(params, lp, tile, dirs_rows))


def _triples_cylinder(params: tuple, lp: Tensor, tile: Tensor, dirs_rows: Tensor) -> Tensor:
    """Cylinder hits of (pair, tile) triples."""
    return _cylinder_block(*_triple_inputs(params, lp, tile, dirs_rows))


def _plane_keep(plane: list[float], dl: list, sl: list, rho: Tensor) -> Tensor:
    """Capsule not entirely outside the plane ``n·x >= 0`` (constant unit normal)."""
    nd = sum(c * x for c, x in zip(plane, dl, strict=True) if c != 0.0)
    ns = sum(c * x for c, x in zip(plane, sl, strict=True) if c != 0.0)
    return nd + ns.abs() >= -rho


def _plane_keep_t(n: Tensor, x: list) -> Tensor:
    """``_plane_keep`` for per-tile normals ``n`` ``[T_axis, 3]`` and pairs ``[P, 1]``."""
    dx, dy, dz, sx, sy, sz, rho = x
    nx, ny, nz = n.unbind(-1)
    nd = dx * nx + dy * ny + dz * nz
    ns = sx * nx + sy * ny + sz * nz
    return nd + ns.abs() >= -rho


def _beyond_band(band: tuple[float, float], dl: list, sl: list, rho: Tensor) -> Tensor:
    """Capsule entirely above ``e_max`` or entirely below ``e_min`` (LiDAR elevation band).

    For ``e_max >= 0`` the region above the band is a convex cone; eroding it by ρ moves its
    apex up by ``ρ / cos e_max``, so the capsule is above iff both segment ends are in the
    shifted cone (likewise below for ``e_min <= 0``).
    """
    e_min, e_max = band
    out = torch.zeros_like(rho, dtype=torch.bool).expand(dl[0].shape)
    ends = [
        [d - s for d, s in zip(dl, sl, strict=True)],
        [d + s for d, s in zip(dl, sl, strict=True)],
    ]
    rho_pos = rho.clamp_min(0.0)
    if e_max >= 0:
        above = None
        for x, y, z in ends:
            horiz = (x * x + y * y).sqrt()
            inside = z - rho_pos / math.cos(e_max) > math.tan(e_max) * horiz
            above = inside if above is None else above & inside
        out = out | above
    if e_min <= 0:
        below = None
        for x, y, z in ends:
            horiz = (x * x + y * y).sqrt()
            inside = -z - rho_pos / math.cos(e_min) > math.tan(-e_min) * horiz
            below = inside if below is None else below & inside
        out = out | below
    return out


def _pair_params(
    scene: Scene, views: _Views, pairs: tuple | None, kind: str | None = None
) -> tuple | dict[str, tuple]:
    """Kernel parameters per (view, primitive) pair.

    ``pairs = (env, view, primitive-of-type)`` index tensors for the ragged path (``kind``
    names the type), or ``None`` for every pair of every type (dense path: a dict
    ``kind -> params`` with rows ordered view-major, ``[V·M_type, 1]``).
    """
    if pairs is None:
        rep = views.n_agents
        n = scene.num_envs
        out = {}
        for k in ("sphere", "box", "cylinder"):
            m_type = scene.counts[("sphere", "box", "cylinder").index(k)]
            if m_type == 0:
                continue
            env = torch.arange(n, device=scene.ground_z.device).repeat_interleave(rep * m_type)
            view = torch.arange(n * rep, device=env.device).repeat_interleave(m_type)
            prim = torch.arange(m_type, device=env.device).repeat(n * rep)
            out[k] = _pair_params(scene, views, (env, view, prim), k)
        return out
    env, view, prim = pairs
    o = [x[view] for x in views.origin]
    rot = [x[view] for x in views.rot]
    if kind == "sphere":
        c = scene.sphere_center[env, prim].unbind(-1)
        delta = [ck - ok for ck, ok in zip(c, o, strict=True)]
        cl = rotate(rot, delta, transpose=True)
        r = scene.sphere_radius[env, prim]
        kappa = delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2 - r * r
        return tuple(x.unsqueeze(-1) for x in (*cl, kappa))
    if kind == "box":
        c = scene.box_center[env, prim].unbind(-1)
        rb = scene.box_rot[env, prim].flatten(-2).unbind(-1)
        rel = [ok - ck for ck, ok in zip(c, o, strict=True)]
        ob = rotate(list(rb), rel, transpose=True)  # origin in the box frame
        # M = R_boxᵀ R_s: row i = box axis i in sensor coordinates.
        m = []
        for i in range(3):
            for j in range(3):
                m.append(rb[i] * rot[j] + rb[3 + i] * rot[3 + j] + rb[6 + i] * rot[6 + j])
        h = scene.box_half[env, prim].unbind(-1)
        return tuple(x.unsqueeze(-1) for x in (*ob, *m, *h))
    c = scene.cyl_center[env, prim].unbind(-1)
    rel = [ok - ck for ck, ok in zip(c, o, strict=True)]
    ml = rotate(rot, rel, transpose=True)
    u = (rot[6], rot[7], rot[8])
    r = scene.cyl_radius[env, prim]
    cc = rel[0] ** 2 + rel[1] ** 2 - r * r
    hh = scene.cyl_half_height[env, prim]
    return tuple(x.unsqueeze(-1) for x in (*ml, *u, rel[2], cc, hh))


def _sphere_block(p: tuple, d: tuple) -> Tensor:
    return sphere_kernel(p[0], p[1], p[2], p[3], d)


def _box_block(p: tuple, d: tuple) -> Tensor:
    return box_kernel(p[0:3], p[3:12], p[12:15], d)


def _cylinder_block(p: tuple, d: tuple) -> Tensor:
    return cylinder_kernel(p[0:3], p[3:6], p[6], p[7], p[8], d)


def primitive_distances(scene: Scene, origin: Tensor, rot: Tensor, directions: Tensor) -> Tensor:
    """Every primitive's hit distance for the rays of one view of env 0, no culling.

    ``origin`` ``[3]``, ``rot`` ``[3, 3]`` (sensor -> world), ``directions`` ``[R, 3]`` in the
    sensor frame. Returns ``[S + B + C + 2, R]``: the primitives in storage order, then the
    ground and the ceiling (``+inf`` for misses and disabled primitives); renderers take the
    argmin to label pixels.
    """
    views = _Views(tuple(origin.view(1, 3).unbind(-1)), list(rot.reshape(1, 9).unbind(-1)), 1)
    params = _pair_params(scene.select(torch.zeros(1, dtype=torch.long)), views, None)
    d = tuple(directions[:, k].view(1, -1) for k in range(3))
    blocks = []
    for kind, fn in (("sphere", _sphere_block), ("box", _box_block), ("cylinder", _cylinder_block)):
        if kind in params:
            enabled = getattr(scene, f"{_PREFIX[kind]}_enabled")[0].reshape(-1, 1)
            blocks.append(torch.where(enabled, fn(params[kind], d), math.inf))
    u = tuple(rot[2, k].view(1, 1) for k in range(3))
    oz = origin[2]
    inf = torch.full((1, 1), math.inf, dtype=directions.dtype, device=directions.device)
    blocks.append(plane_kernel(u, (oz - scene.ground_z[0]).view(1, 1), inf, d))
    blocks.append(plane_kernel(u, inf, (scene.ceiling_z[0] - oz).view(1, 1), d))
    return torch.cat(blocks, dim=0)


# ----------------------------------------------------------------------------------------------
# brute-force reference (tests): world frame, every ray against every primitive, float64
# ----------------------------------------------------------------------------------------------
def reference_cast(scene: Scene, origin: Tensor, directions: Tensor, ray_range: Tensor) -> Tensor:
    """Closed-form SPEC.md 5.2 hits, one primitive at a time, no culling (slow; tests only).

    ``origin`` ``[N, A, 3]``, ``directions`` ``[N, A, R, 3]`` (world, unit), ``ray_range``
    ``[R]``; returns ``[N, A, R]`` distances with ``+inf`` for no hit within range.
    """
    o = origin.double().unsqueeze(2)  # [N, A, 1, 3]
    d = directions.double()
    best = torch.full(d.shape[:-1], math.inf, dtype=torch.float64, device=d.device)
    S, B, C = scene.counts
    for j in range(S):
        c = scene.sphere_center[:, j].double().view(-1, 1, 1, 3)
        r = scene.sphere_radius[:, j].double().view(-1, 1, 1)
        m = o - c
        b = (m * d).sum(-1)
        kappa = (m * m).sum(-1) - r * r
        disc = b * b - kappa
        t = torch.where((b < 0) & (disc >= 0), -b - disc.clamp_min(0).sqrt(), math.inf)
        t = torch.where(kappa <= 0, 0.0, t)
        best = torch.minimum(
            best, torch.where(scene.sphere_enabled[:, j].view(-1, 1, 1), t, math.inf)
        )
    for j in range(B):
        c = scene.box_center[:, j].double().view(-1, 1, 1, 3)
        rb = scene.box_rot[:, j].double().view(-1, 1, 1, 3, 3)
        h = scene.box_half[:, j].double().view(-1, 1, 1, 3)
        ol = ((o - c).unsqueeze(-1) * rb).sum(-2)
        dl = (d.unsqueeze(-1) * rb).sum(-2)
        dl = torch.where(dl.abs() < EPS_DIR, torch.where(dl < 0, -EPS_DIR, EPS_DIR), dl)
        t1, t2 = (-h - ol) / dl, (h - ol) / dl
        t_in = torch.minimum(t1, t2).amax(-1)
        t_out = torch.maximum(t1, t2).amin(-1)
        t = torch.where((t_in <= t_out) & (t_out >= 0), t_in.clamp_min(0), math.inf)
        best = torch.minimum(best, torch.where(scene.box_enabled[:, j].view(-1, 1, 1), t, math.inf))
    for j in range(C):
        c = scene.cyl_center[:, j].double().view(-1, 1, 1, 3)
        r = scene.cyl_radius[:, j].double().view(-1, 1, 1)
        hh = scene.cyl_half_height[:, j].double().view(-1, 1, 1)
        m = o - c
        mxy, dxy = m[..., :2], d[..., :2]
        A = (dxy * dxy).sum(-1)
        Bq = (m[..., :2] * dxy).sum(-1)
        Cq = (mxy * mxy).sum(-1) - r * r
        disc = Bq * Bq - A * Cq
        ts = (-Bq - disc.clamp_min(0).sqrt()) / A.clamp_min(1e-300)
        zs = m[..., 2] + ts * d[..., 2]
        cands = [torch.where((A > 0) & (disc >= 0) & (ts >= 0) & (zs.abs() <= hh), ts, math.inf)]
        dz = d[..., 2]
        for zc in (-hh, hh):
            tc = (zc - m[..., 2]) / torch.where(dz == 0, 1.0, dz)
            pxy = mxy + tc.unsqueeze(-1) * dxy
            ok = (dz != 0) & (tc >= 0) & ((pxy * pxy).sum(-1) <= r * r)
            cands.append(torch.where(ok, tc, math.inf))
        t = torch.stack(cands).amin(0)
        t = torch.where((Cq <= 0) & (m[..., 2].abs() <= hh), 0.0, t)
        best = torch.minimum(best, torch.where(scene.cyl_enabled[:, j].view(-1, 1, 1), t, math.inf))
    oz, dz = o[..., 2], d[..., 2]
    zg = scene.ground_z.double().view(-1, 1, 1)
    zc = scene.ceiling_z.double().view(-1, 1, 1)
    tg = torch.where(dz < 0, (zg - oz) / torch.where(dz < 0, dz, -1.0), math.inf)
    tg = torch.where(oz <= zg, 0.0, tg)
    tcl = torch.where(dz > 0, (zc - oz) / torch.where(dz > 0, dz, 1.0), math.inf)
    tcl = torch.where(oz >= zc, 0.0, tcl)
    best = torch.minimum(best, torch.minimum(tg, tcl))
    return torch.where(best <= ray_range.double(), best, math.inf)
