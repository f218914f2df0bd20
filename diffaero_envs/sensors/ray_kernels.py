"""Per-primitive ray intersection kernels in the sensor frame (SPEC.md 5.2).

Inputs broadcast: pair parameters ``[Q, 1]``, rays ``[Q, R]`` or ``[1, R]``. Every kernel
returns the hit distance, ``+inf`` for no hit and 0 when the origin is inside the primitive.
:func:`pair_params` builds the kernel parameters of (view, primitive) pairs from a scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.scene.obstacles import Scene, rotate

EPS_DIR = 1e-12  # |d'_k| below this is replaced by ±EPS_DIR in the slab test (SPEC.md 5.2)
KINDS = ("sphere", "box", "cylinder")
PREFIX = {"sphere": "sphere", "box": "box", "cylinder": "cyl"}  # Scene field prefixes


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


@dataclass(frozen=True)
class Views:
    """Sensor poses of every view (env x agent), flattened to ``V = N·A`` rows."""

    origin: tuple[Tensor, Tensor, Tensor]  # world, [V] each
    rot: list[Tensor]  # 9 row-major components of R (sensor -> world), [V] each
    n_agents: int


def pair_params(
    scene: Scene, views: Views, pairs: tuple | None, kind: str | None = None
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
            out[k] = pair_params(scene, views, (env, view, prim), k)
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


def sphere_block(p: tuple, d: tuple) -> Tensor:
    """:func:`sphere_kernel` on the parameter tuple of :func:`pair_params`."""
    return sphere_kernel(p[0], p[1], p[2], p[3], d)


def box_block(p: tuple, d: tuple) -> Tensor:
    """:func:`box_kernel` on the parameter tuple of :func:`pair_params`."""
    return box_kernel(p[0:3], p[3:12], p[12:15], d)


def cylinder_block(p: tuple, d: tuple) -> Tensor:
    """:func:`cylinder_kernel` on the parameter tuple of :func:`pair_params`."""
    return cylinder_kernel(p[0:3], p[3:6], p[6], p[7], p[8], d)


def primitive_distances(scene: Scene, origin: Tensor, rot: Tensor, directions: Tensor) -> Tensor:
    """Every primitive's hit distance for the rays of one view of env 0, no culling.

    ``origin`` ``[3]``, ``rot`` ``[3, 3]`` (sensor -> world), ``directions`` ``[R, 3]`` in the
    sensor frame. Returns ``[S + B + C + 2, R]``: the primitives in storage order, then the
    ground and the ceiling (``+inf`` for misses and disabled primitives); renderers take the
    argmin to label pixels.
    """
    views = Views(tuple(origin.view(1, 3).unbind(-1)), list(rot.reshape(1, 9).unbind(-1)), 1)
    params = pair_params(scene.select(torch.zeros(1, dtype=torch.long)), views, None)
    d = tuple(directions[:, k].view(1, -1) for k in range(3))
    blocks = []
    for kind, fn in (("sphere", sphere_block), ("box", box_block), ("cylinder", cylinder_block)):
        if kind in params:
            enabled = getattr(scene, f"{PREFIX[kind]}_enabled")[0].reshape(-1, 1)
            blocks.append(torch.where(enabled, fn(params[kind], d), math.inf))
    u = tuple(rot[2, k].view(1, 1) for k in range(3))
    oz = origin[2]
    inf = torch.full((1, 1), math.inf, dtype=directions.dtype, device=directions.device)
    blocks.append(plane_kernel(u, (oz - scene.ground_z[0]).view(1, 1), inf, d))
    blocks.append(plane_kernel(u, inf, (scene.ceiling_z[0] - oz).view(1, 1), d))
    return torch.cat(blocks, dim=0)
