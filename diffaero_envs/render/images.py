"""Depth and LiDAR observations as RGB images for humans (uint8 ``[H, W, 3]`` numpy arrays)."""

from __future__ import annotations

import numpy as np
import torch

# A perceptually ordered ramp (dark blue -> cyan -> yellow -> dark red), 6 stops.
_RAMP = np.array(
    [
        [0.19, 0.07, 0.23],
        [0.16, 0.47, 0.93],
        [0.10, 0.85, 0.71],
        [0.64, 0.99, 0.24],
        [0.98, 0.73, 0.22],
        [0.48, 0.02, 0.01],
    ]
)


def colormap(x: np.ndarray) -> np.ndarray:
    """Values in ``[0, 1]`` -> RGB uint8 through a turbo-like ramp."""
    x = np.clip(np.nan_to_num(np.asarray(x, dtype=np.float64)), 0.0, 1.0) * (len(_RAMP) - 1)
    lo = np.floor(x).astype(int).clip(0, len(_RAMP) - 2)
    w = (x - lo)[..., None]
    rgb = _RAMP[lo] * (1 - w) + _RAMP[lo + 1] * w
    return (rgb * 255).round().astype(np.uint8)


def _array(x: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x, dtype=np.float64)
    while x.ndim > 2 and x.shape[0] == 1:  # [1, H, W] perception, [1, 1, H, W]
        x = x[0]
    if x.ndim != 2:
        raise ValueError(f"expected one image [H, W] (or [1, H, W]), got shape {x.shape}")
    return x


def upscale(image: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour upscaling of ``[H, W, ...]`` by an integer factor."""
    if factor < 1:
        raise ValueError(f"upscale factor must be >= 1, got {factor}")
    return image.repeat(factor, axis=0).repeat(factor, axis=1)


def depth_to_rgb(
    depth: np.ndarray | torch.Tensor,
    normalized: bool = True,
    max_range: float = 5.0,
    scale: int = 8,
) -> np.ndarray:
    """A depth observation as a color image: near = warm, far/nothing = dark.

    ``depth`` is one image ``[H, W]`` (or the ``[1, H, W]`` perception entry): normalized
    (``1 − d/max_range``, the default observation) or metric meters (``normalized=False``).
    """
    x = _array(depth)
    closeness = x if normalized else 1.0 - x / max_range
    return upscale(colormap(closeness), scale)


def lidar_to_rgb(
    ranges: np.ndarray | torch.Tensor,
    normalized: bool = True,
    max_range: float = 20.0,
    size: int = 160,
) -> np.ndarray:
    """A LiDAR scan ``[H, W]`` as a bird's-eye view (sensor at the centre, +x up, +y left).

    Each beam's return is drawn as a dot colored by its elevation row; beams without a return
    are not drawn. The outer circle is ``max_range``.
    """
    x = _array(ranges)
    dist = (1.0 - x) * max_range if normalized else x
    h, w = dist.shape
    img = np.full((size, size, 3), 24, dtype=np.uint8)
    c = (size - 1) / 2.0
    yy, xx = np.mgrid[0:size, 0:size]
    ring = np.abs(np.hypot(yy - c, xx - c) - c) < 0.7
    img[ring] = 90
    elev = np.linspace(1.0, 0.0, h) if h > 1 else np.ones(1)
    colors = colormap(elev)
    az = np.arange(w) * 2 * np.pi / w
    for i in range(h):
        hit = dist[i] < max_range * (1 - 1e-6)
        r = dist[i][hit] / max_range * c
        col = c - r * np.sin(az[hit])  # +y (left) to the image's left
        row = c - r * np.cos(az[hit])  # +x up
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr = np.clip(np.round(row + dr).astype(int), 0, size - 1)
                cc = np.clip(np.round(col + dc).astype(int), 0, size - 1)
                img[rr, cc] = colors[i]
    img[int(c) - 1 : int(c) + 2, int(c) - 1 : int(c) + 2] = (255, 255, 255)
    return img


def side_by_side(*frames: np.ndarray, pad: int = 4) -> np.ndarray:
    """Frames placed left to right on a dark background (heights may differ)."""
    h = max(f.shape[0] for f in frames)
    w = sum(f.shape[1] for f in frames) + pad * (len(frames) + 1)
    out = np.full((h + 2 * pad, w, 3), 16, dtype=np.uint8)
    x = pad
    for f in frames:
        top = pad + (h - f.shape[0]) // 2
        out[top : top + f.shape[0], x : x + f.shape[1]] = f
        x += f.shape[1] + pad
    return out
