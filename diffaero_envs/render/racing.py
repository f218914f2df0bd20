"""Top-view ``rgb_array`` frames of the racing task: the gates, the target and the drone's path.

Pure numpy rasterization (no plotting library needed, a few milliseconds per frame). The view
looks down the world z axis with x to the right and y up, over the arena ``[−b, b]²``.
Colours: gates blue, the target gate orange (a short tick marks each gate's pass direction),
the path dark grey, the drone red, the arena border light grey.
"""

from __future__ import annotations

from typing import Any

import numpy as np

BACKGROUND = (255, 255, 255)
BORDER = (200, 200, 200)
GATE = (40, 90, 200)
TARGET = (245, 140, 20)
PATH = (70, 70, 70)
DRONE = (220, 30, 30)


def render_topview(
    course: np.ndarray,
    target: int,
    path: np.ndarray,
    opening: float,
    bound: float,
    size: tuple[int, int] = (400, 400),
) -> np.ndarray:
    """One frame ``[H, W, 3]`` uint8.

    Args:
        course: per gate ``(x, y, z, cos ψ, sin ψ)`` (the first 5 gate-table fields), ``[G, ≥5]``.
        target: index of the target gate (drawn highlighted).
        path: drone positions so far, ``[T, ≥2]`` (world, m); the last one is the drone.
        opening: the gates' L1 half-diagonal (their drawn half width) [m].
        bound: half width of the square view [m].
        size: ``(height, width)`` in pixels.

    """
    h, w = size
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    canvas = _Canvas(img, bound)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=float) * bound
    canvas.polyline(corners * 0.995, BORDER, 1.0)
    course = np.asarray(course, dtype=float)
    for k, (x, y, _, c, s) in enumerate(course[:, :5]):
        colour = TARGET if k == target else GATE
        half = np.array([-s, c]) * opening
        centre = np.array([x, y])
        canvas.polyline(np.stack([centre - half, centre + half]), colour, 2.5)
        canvas.polyline(np.stack([centre, centre + 0.5 * np.array([c, s])]), colour, 2.0)
    path = np.asarray(path, dtype=float)[:, :2]
    if len(path) > 1:
        canvas.polyline(path, PATH, 1.0)
    if len(path):
        canvas.disk(path[-1:], DRONE, 5.0)
    return img


class _Canvas:
    """World-to-pixel mapping and stamped-disk drawing on an image."""

    def __init__(self, img: np.ndarray, bound: float) -> None:
        self.img = img
        self.h, self.w = img.shape[:2]
        self.bound = bound

    def pixels(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (column, row) of world points ``[K, 2]``."""
        scale = 0.5 / self.bound
        col = (xy[:, 0] * scale + 0.5) * (self.w - 1)
        row = (0.5 - xy[:, 1] * scale) * (self.h - 1)
        return col, row

    def disk(self, xy: np.ndarray, colour: tuple[int, int, int], radius: float) -> None:
        """Stamp a disk of ``radius`` pixels at every point ``[K, 2]``."""
        r = int(np.ceil(radius))
        oy, ox = np.mgrid[-r : r + 1, -r : r + 1]
        keep = ox * ox + oy * oy <= radius * radius
        ox, oy = ox[keep], oy[keep]
        col, row = self.pixels(xy)
        cols = (np.round(col)[:, None] + ox).astype(np.int64).ravel()
        rows = (np.round(row)[:, None] + oy).astype(np.int64).ravel()
        inside = (cols >= 0) & (cols < self.w) & (rows >= 0) & (rows < self.h)
        self.img[rows[inside], cols[inside]] = colour

    def polyline(self, xy: np.ndarray, colour: tuple[int, int, int], width: float) -> None:
        """Draw the segments through points ``[K, 2]`` with a line ``width`` pixels wide."""
        finite = np.all(np.isfinite(xy), axis=-1)
        xy = np.clip(xy[finite], -4.0 * self.bound, 4.0 * self.bound)
        if len(xy) < 2:
            return
        per_metre = (self.w - 1) / (2.0 * self.bound)
        seg = np.diff(xy, axis=0)
        steps = np.maximum(2, np.ceil(np.linalg.norm(seg, axis=-1) * per_metre * 2).astype(int))
        t = [np.linspace(0.0, 1.0, n) for n in steps]
        points = np.concatenate(
            [a + ti[:, None] * d for a, d, ti in zip(xy[:-1], seg, t, strict=True)]
        )
        self.disk(points, colour, max(width / 2.0, 0.5))


class RacingRenderer:
    """Records env ``index``'s path on a racing env core and draws :func:`render_topview` frames.

    Call :meth:`record` after every reset and step; the path restarts when the env's episode
    does (step counter 0). :meth:`render` draws the current frame.
    """

    def __init__(
        self, core: Any, index: int = 0, size: tuple[int, int] = (400, 400), max_path: int = 5000
    ) -> None:
        self.core = core
        self.index = index
        self.size = size
        self.max_path = max_path
        self.path: list[np.ndarray] = []

    def record(self) -> None:
        """Append the drone's current position (clearing the path at an episode start)."""
        i = self.index
        if int(self.core.step_count[i]) == 0:  # host sync: rendering only
            self.path = []
        position = self.core.state.position[i, 0].detach().cpu().numpy().astype(float)
        self.path.append(position)
        if len(self.path) > self.max_path:
            self.path = self.path[-self.max_path :]

    def render(self) -> np.ndarray:
        """The frame ``[H, W, 3]`` uint8 of the current state."""
        if not self.path:
            self.record()
        ts, cfg = self.core.task_state, self.core.config
        course = self.core.task.course_table(ts, self.index)[:, :5].detach().cpu().numpy()
        target = int(ts.target[self.index, 0])
        bound = max(cfg.bound_xy, 1e-3)
        return render_topview(course, target, np.stack(self.path), cfg.opening, bound, self.size)
