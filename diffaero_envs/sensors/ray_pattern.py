"""Ray patterns: the fixed rays of a sensor, grouped into culling tiles (SPEC.md 5.2-5.4).

A :class:`RayPattern` holds unit ray directions in the sensor frame, grouped in rectangular
tiles of the image, each ray with its own search range, and the bounding planes the ray caster
culls against (per tile row and column, and for the whole sensor).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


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
