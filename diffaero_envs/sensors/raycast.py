"""Batched analytic ray casting with field-of-view and range culling (SPEC.md 5.2).

A sensor is a fixed :class:`RayPattern`: unit ray directions in the sensor frame, grouped in
rectangular *tiles* of the image, each ray with its own search range. :class:`RayCaster` casts
the pattern from every view (env x agent) into a :class:`~diffaero_envs.scene.obstacles.Scene`
and returns the distance to the first hit per ray (``+inf`` when nothing is hit within the
ray's range). Rendering carries no gradient (SPEC.md 5.2).

Strategies (both give the same distances, tested):

* ``"ragged"`` (default on every device: it intersects only what culling keeps, where
  ``"dense"`` intersects every ray with every primitive): a dense, static-shape pass tests the
  culling capsule of every (view, primitive) pair against the range and the sensor's outer
  bounds; the surviving pairs are gathered with ``nonzero`` (a host synchronisation), tested
  against every tile's bounding planes (factorized into tile rows and columns), and the
  surviving (pair, tile) triples are intersected with the rays of their tile only. Results are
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

import torch
from torch import Tensor

from diffaero_envs.scene.obstacles import Scene, rotate
from diffaero_envs.sensors.ray_kernels import (
    EPS_DIR,
    PREFIX,
    Views,
    box_block,
    box_kernel,
    cylinder_block,
    cylinder_kernel,
    pair_params,
    plane_kernel,
    primitive_distances,
    sphere_block,
    sphere_kernel,
)
from diffaero_envs.sensors.ray_pattern import (
    RayPattern,
    check_pattern,
    default_tile,
    ray_pattern,
    tile_rays,
)
from diffaero_envs.sensors.ray_reference import reference_cast

__all__ = [
    "EPS_DIR",
    "STRATEGIES",
    "RayCaster",
    "RayPattern",
    "box_kernel",
    "check_pattern",
    "cylinder_kernel",
    "default_tile",
    "plane_kernel",
    "primitive_distances",
    "ray_pattern",
    "reference_cast",
    "sphere_kernel",
    "tile_rays",
]

STRATEGIES = ("auto", "ragged", "dense")
CULL_MARGIN = 1e-4  # relative widening of every culling test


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
            "sphere": sphere_block,
            "box": box_block,
            "cylinder": cylinder_block,
        }
        self.kernels = kernels
        # The stages of the ragged strategy (plain functions; a table so that profilers and
        # tests can wrap them).
        self.pieces: dict[str, Callable] = {
            "front": self._front,
            "tiles": self._tile_visibility,
            "planes": _plane_hits,
            "params": pair_params,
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
            views = Views(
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
    def _planes(self, scene: Scene, views: Views) -> Tensor:
        """Ground and ceiling hits of every ray, ``[V, T·R_t]`` (contiguous, written to)."""
        rep = views.n_agents
        oz = views.origin[2].unsqueeze(-1)
        ground = scene.ground_z.repeat_interleave(rep).unsqueeze(-1)
        ceiling = scene.ceiling_z.repeat_interleave(rep).unsqueeze(-1)
        u = tuple(views.rot[6 + k].unsqueeze(-1) for k in range(3))
        return plane_kernel(u, oz - ground, ceiling - oz, self._flat_dirs).contiguous()

    def _front(self, scene: Scene, views: Views) -> tuple:
        """The static-shape tests of the ragged strategy: capsules and planes."""
        vis, geom = self._cull(scene, views)
        return vis, geom, self._plane_visibility(scene, views)

    def _plane_visibility(self, scene: Scene, views: Views) -> tuple[Tensor, ...]:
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

    def _cull(self, scene: Scene, views: Views) -> tuple[Tensor, tuple]:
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

    def _dense(self, scene: Scene, views: Views, out: Tensor) -> Tensor:
        """Every primitive against every ray, chunked over rays (no culling, static shapes)."""
        rep = views.n_agents
        params = pair_params(scene, views, None)  # per type: tuples of [V·M_type, 1]
        counts = scene.counts
        n_views, n_rays = out.shape
        for kind, m_type in zip(("sphere", "box", "cylinder"), counts, strict=True):
            if m_type == 0:
                continue
            enabled = getattr(scene, f"{PREFIX[kind]}_enabled")
            enabled = enabled.repeat_interleave(rep, dim=0).reshape(-1, 1)
            step = max(1, self.chunk_elements // (n_views * m_type))
            for r0 in range(0, n_rays, step):
                d = tuple(x[:, r0 : r0 + step] for x in self._flat_dirs)
                t = self.kernels[kind](params[kind], d)
                t = torch.where(enabled, t, math.inf).view(n_views, m_type, -1).amin(1)
                out[:, r0 : r0 + step] = torch.minimum(out[:, r0 : r0 + step], t)
        return out

    def _ragged(self, scene: Scene, views: Views) -> Tensor:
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


def _ragged_region(caster: RayCaster, scene: Scene, views: Views) -> Tensor:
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
    return sphere_block(*_triple_inputs(params, lp, tile, dirs_rows))


def _triples_box(params: tuple, lp: Tensor, tile: Tensor, dirs_rows: Tensor) -> Tensor:
    """Box hits of (pair, tile) triples."""
    return box_block(*_triple_inputs(params, lp, tile, dirs_rows))


def _triples_cylinder(params: tuple, lp: Tensor, tile: Tensor, dirs_rows: Tensor) -> Tensor:
    """Cylinder hits of (pair, tile) triples."""
    return cylinder_block(*_triple_inputs(params, lp, tile, dirs_rows))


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
