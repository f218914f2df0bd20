"""Relative-position sensor (SPEC.md 5.5): vectors to the K nearest obstacles, local frame.

Output ``[N, A, K, 3]``: the vectors from the drone to the nearest surface points of its K
nearest obstacle primitives (walls and ceiling included, ground excluded), sorted by distance,
expressed in the yaw-only local frame (``Rzᵀ·``), in meters. Disabled (padding) obstacles sort
last and read as zero vectors.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.math.rotations import rotate_z_cs

RELPOS_BOUND = 1e3  # finite observation bound [m]


@dataclass(frozen=True)
class RelposConfig:
    """Relative-position sensor options (the ``relpos`` sub-config of a task config).

    The task bounds ``k`` by what its scene holds (obstacles, and other drones in the
    multi-agent task).
    """

    k: int | None = None  # nearest obstacles reported (None: all of them)

    def __post_init__(self) -> None:
        k = self.k
        if k is not None and (isinstance(k, bool) or not isinstance(k, int)):
            raise TypeError(f"k must be an integer >= 1 or None, got {k!r}")
        if k is not None and k < 1:
            raise ValueError(f"k must be an integer >= 1 or None, got {k}")


def relative_positions(
    offsets: Tensor, dist: Tensor, cos_sin: tuple[Tensor, Tensor], k: int
) -> Tensor:
    """The K nearest of ``offsets`` ``[N, A, M, 3]`` (nearest point − p, world) by ``dist``.

    ``cos_sin`` is the yaw frame ``(cos ψ, sin ψ)`` ``[N, A]`` of each drone.
    """
    picked = nearest_offsets_first(offsets, dist, k)
    c, s = cos_sin
    return rotate_z_cs(c.unsqueeze(-1), -s.unsqueeze(-1), picked)


def nearest_offsets_first(offsets: Tensor, dist: Tensor, k: int) -> Tensor:
    """The K nearest of ``offsets`` ``[N, A, M, 3]`` by ``dist`` ``[N, A, M]``, nearest first.

    Disabled obstacles (``dist = +inf``) sort last and read as zero vectors. ``[N, A, K, 3]``.
    """
    _, idx = torch.topk(dist, k, dim=-1, largest=False, sorted=True)  # [N, A, K]
    picked = offsets.gather(2, idx.unsqueeze(-1).expand(*idx.shape, 3))
    return torch.where(torch.isfinite(dist.gather(2, idx)).unsqueeze(-1), picked, 0.0)
