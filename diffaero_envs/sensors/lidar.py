"""LiDAR (SPEC.md 5.4): a ring of beams at fixed elevations, azimuth counter-clockwise from +x.

Beam ``(i, k)`` points along ``(cos e_i cos a_k, cos e_i sin a_k, sin e_i)`` in the sensor
frame (FLU), with ``e_i = linspace(e_max, e_min, H)`` and ``a_k = k·360°/W`` (column 9 of the
default 5 x 36 pattern looks along +y). Values are ranges, capped and normalized like the
camera's ``range`` mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.config import check_field_types
from diffaero_envs.scene.obstacles import Scene
from diffaero_envs.sensors.camera import check_int, check_mount, check_number, mount_rotation
from diffaero_envs.sensors.camera import sensor_pose as _sensor_pose
from diffaero_envs.sensors.raycast import RayCaster, RayPattern, tile_rays


@dataclass(frozen=True)
class LidarConfig:
    """LiDAR options (the ``lidar`` sub-config of a task config, SPEC.md 5.4, 4.1)."""

    height: int = 5  # beams per column (elevations)
    width: int = 36  # columns (azimuths), evenly spaced over 360°
    elevation_max_deg: float = 20.0  # top beam elevation
    elevation_min_deg: float = -20.0  # bottom beam elevation
    max_range: float = 20.0  # m
    normalize: bool = True  # output 1 − range/max_range in [0, 1]; False: meters
    mount_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # body frame [m]
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount_randomization_deg: tuple[float, float, float] = (3.0, 3.0, 10.0)  # ± (roll, pitch, yaw)
    strategy: str = "auto"  # ray caster strategy

    def __post_init__(self) -> None:
        check_field_types(self)  # types first: the value checks below assume them
        check_int("height", self.height)
        check_int("width", self.width)
        check_number("max_range", self.max_range, 0.0, math.inf, closed=False)
        for name in ("elevation_max_deg", "elevation_min_deg"):
            check_number(name, getattr(self, name), -90.0, 90.0, closed=False)
        if self.elevation_min_deg > self.elevation_max_deg:
            raise ValueError(
                f"elevation_min_deg ({self.elevation_min_deg}) must be <= "
                f"elevation_max_deg ({self.elevation_max_deg})"
            )
        check_mount(self.mount_pos, self.mount_rpy_deg, self.mount_randomization_deg)


def lidar_pattern(cfg: LidarConfig) -> RayPattern:
    """The tiled beams (float64): tiles are azimuth wedges spanning every elevation."""
    h, w = cfg.height, cfg.width
    e_hi, e_lo = math.radians(cfg.elevation_max_deg), math.radians(cfg.elevation_min_deg)
    elev = torch.linspace(e_hi, e_lo, h, dtype=torch.float64) if h > 1 else torch.tensor([e_hi])
    step = 2.0 * math.pi / w
    azim = torch.arange(w, dtype=torch.float64) * step
    e, a = elev.double().view(h, 1), azim.view(1, w)
    dirs = torch.stack(torch.broadcast_tensors(e.cos() * a.cos(), e.cos() * a.sin(), e.sin()), -1)
    # Wedges must stay well below 180° to be convex: at most 90° per tile.
    tw = max(d for d in range(1, min(w, 8) + 1) if w % d == 0 and (d - 1) * step <= math.pi / 2)
    tile = (h, tw)
    a0, a1 = azim[0::tw], azim[tw - 1 :: tw]
    zero = torch.zeros_like(a0)
    col = torch.stack(
        (
            torch.stack((-a0.sin(), a0.cos(), zero), -1),  # azimuth >= a0
            torch.stack((a1.sin(), -a1.cos(), zero), -1),  # azimuth <= a1
        ),
        dim=1,
    )
    tiled = tile_rays(dirs, tile)
    return RayPattern(
        directions=tiled,
        ray_range=torch.full(tiled.shape[:-1], cfg.max_range, dtype=torch.float64),
        image_shape=(h, w),
        tile_shape=tile,
        row_planes=torch.zeros(1, 0, 3, dtype=torch.float64),
        col_planes=col,
        outer_planes=torch.zeros(0, 3, dtype=torch.float64),
        elevation=(float(elev.min()), float(elev.max())),
        max_range=cfg.max_range,
    )


class Lidar:
    """A LiDAR on every drone: ``render`` returns ``[N, A, H, W]`` range images."""

    def __init__(
        self, cfg: LidarConfig, device: torch.device, dtype: torch.dtype, compile: bool = False
    ) -> None:
        self.cfg = cfg
        self.pattern = lidar_pattern(cfg).to(device, dtype)
        self.caster = RayCaster(self.pattern, cfg.strategy, compile=compile)
        mount = torch.tensor(cfg.mount_pos, device=device, dtype=dtype)
        self.mount_pos = mount if any(v != 0 for v in cfg.mount_pos) else None
        self.shape = (cfg.height, cfg.width)
        self.high = 1.0 if cfg.normalize else cfg.max_range

    def mount_from_noise(self, u: Tensor, randomize: bool) -> Tensor:
        """Mount rotations ``[N, A, 3, 3]`` from uniforms ``[3, N, A]``."""
        cfg = self.cfg
        return mount_rotation(u, cfg.mount_rpy_deg, cfg.mount_randomization_deg, randomize)

    def render(
        self,
        scene: Scene,
        position: Tensor,
        rotation: Tensor,
        mount_rot: Tensor,
        noise: Tensor | None = None,
    ) -> Tensor:
        """Range images ``[N, A, H, W]`` (normalized unless ``normalize=False``)."""
        del noise  # the LiDAR model has no noise options
        origin, rot = _sensor_pose(position, rotation, mount_rot, self.mount_pos)
        t = self.caster.cast(scene, origin, rot, cap=False)  # [N, A, H, W]
        if self.cfg.normalize:  # 1 − min(t, R)/R
            return torch.add(1.0, t, alpha=-1.0 / self.cfg.max_range).clamp_min_(0.0)
        return t.clamp_max_(self.cfg.max_range)
