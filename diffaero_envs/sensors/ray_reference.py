"""Brute-force reference ray caster (tests): world frame, every ray against every primitive.

Independent of the sensor-frame kernels of :mod:`diffaero_envs.sensors.ray_kernels`, written
directly from the closed forms of SPEC.md 5.2 in float64, so that tests can compare the culled,
tiled caster against it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from diffaero_envs.scene.obstacles import Scene
from diffaero_envs.sensors.ray_kernels import EPS_DIR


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
