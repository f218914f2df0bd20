"""Depth camera (SPEC.md 5.3): pinhole rays, mount pose, range or z depth, noise, normalization.

The camera frame is FLU like the body: x is the optical axis, y points left, z up. Sensor-frame
rays are ``d_s ∝ (1, y_j, z_i)`` with ``y_j = linspace(+tan(hfov/2), −tan(hfov/2), W)`` and
``z_i = linspace(+tan(vfov/2), −tan(vfov/2), H)``, ``vfov = 2 atan(tan(hfov/2) H/W)``: row 0 is
the top, column 0 the left, and the outermost rays lie exactly on the FOV edges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.config import check_field_types
from diffaero_envs.scene.obstacles import Scene, rotation_zyx
from diffaero_envs.sensors.raycast import RayCaster, RayPattern, default_tile, tile_rays

DEPTH_MODES = ("range", "z")


def check_int(name: str, value: object, minimum: int = 1) -> None:
    """Validate an integer option ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")


def check_number(name: str, value: object, low: float, high: float, closed: bool) -> None:
    """Validate a finite number in ``[low, high)`` (``closed``) or ``(low, high)``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a number, got {value!r}")
    ok = low <= value < high if closed else low < value < high
    if not (ok and math.isfinite(value)):
        lo_br = "[" if closed else "("
        raise ValueError(f"{name} must be in {lo_br}{low}, {high}), got {value!r}")


def check_mount(pos: object, rpy: object, rand: object) -> None:
    """Validate a sensor mount: position (3), nominal rpy (3, deg), randomization (3, deg >= 0)."""
    for name, value in (("pos", pos), ("rpy_deg", rpy), ("randomization_deg", rand)):
        if not (isinstance(value, (tuple, list)) and len(value) == 3):
            raise TypeError(f"mount_{name} must be a 3-tuple, got {value!r}")
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value):
            raise ValueError(f"mount_{name} must hold finite numbers, got {value!r}")
    if any(v < 0 for v in rand):
        raise ValueError(f"mount_randomization_deg must be >= 0, got {rand!r}")


@dataclass(frozen=True)
class CameraConfig:
    """Depth camera options (the ``camera`` sub-config of a task config, SPEC.md 5.3, 4.1).

    Error messages name the keys as written here; a task config names them by their path
    (``camera.height``).
    """

    height: int = 9  # H [pixels]
    width: int = 16  # W [pixels]
    hfov_deg: float = 86.0  # horizontal field of view, in (0, 180) degrees
    max_range: float = 5.0  # m
    depth_mode: str = "range"  # "range": distance along the ray; "z": t·cos γ
    normalize: bool = True  # output 1 − value/max_range in [0, 1]; False: meters
    mount_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # body frame [m]
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # nominal (roll, pitch, yaw)
    mount_randomization_deg: tuple[float, float, float] = (3.0, 5.0, 3.0)  # ± (roll, pitch, yaw)
    noise_std: float = 0.0  # σ_0 [m] of the Gaussian depth noise on hit pixels
    noise_std_quadratic: float = 0.0  # σ_2 [1/m]: std = σ_0 + σ_2 value²
    dropout: float = 0.0  # probability that a pixel returns nothing
    tile: tuple[int, int] | None = None  # culling tile (rows, cols); None: divisors <= 8
    strategy: str = "auto"  # ray caster strategy: "auto" | "ragged" | "dense"

    def __post_init__(self) -> None:
        check_field_types(self)  # types first: the value checks below assume them
        check_int("height", self.height)
        check_int("width", self.width)
        check_number("hfov_deg", self.hfov_deg, 0.0, 180.0, closed=False)
        check_number("max_range", self.max_range, 0.0, math.inf, closed=False)
        if self.depth_mode not in DEPTH_MODES:
            raise ValueError(f"depth_mode must be one of {DEPTH_MODES}, got {self.depth_mode!r}")
        check_number("noise_std", self.noise_std, 0.0, math.inf, closed=True)
        check_number("noise_std_quadratic", self.noise_std_quadratic, 0.0, math.inf, closed=True)
        check_number("dropout", self.dropout, 0.0, 1.0, closed=True)
        check_mount(self.mount_pos, self.mount_rpy_deg, self.mount_randomization_deg)
        if self.tile is not None:
            th, tw = self.tile
            if self.height % th or self.width % tw:
                raise ValueError(
                    f"tile {self.tile} must divide the image ({self.height}, {self.width})"
                )

    @property
    def vfov_deg(self) -> float:
        """Pinhole vertical field of view ``2 atan(tan(hfov/2) H/W)`` [deg]."""
        t = math.tan(math.radians(self.hfov_deg) / 2) * self.height / self.width
        return math.degrees(2.0 * math.atan(t))

    @property
    def has_noise(self) -> bool:
        """Whether any per-step noise is drawn."""
        return self.noise_std > 0 or self.noise_std_quadratic > 0 or self.dropout > 0


def _edges(n: int, half_tan: float) -> Tensor:
    """``linspace(+t, −t, n)`` in float64 (a single ray looks along the axis)."""
    if n == 1:
        return torch.zeros(1, dtype=torch.float64)
    return torch.linspace(half_tan, -half_tan, n, dtype=torch.float64)


def _unit(v: Tensor) -> Tensor:
    return v / v.norm(dim=-1, keepdim=True)


def camera_pattern(cfg: CameraConfig) -> tuple[RayPattern, Tensor]:
    """The tiled rays of the camera and ``cos γ`` per ray (both float64, ``[T, R_t]``)."""
    h, w = cfg.height, cfg.width
    ty = math.tan(math.radians(cfg.hfov_deg) / 2)
    tz = math.tan(math.radians(cfg.vfov_deg) / 2)
    y, z = _edges(w, ty), _edges(h, tz)
    raw = torch.stack(torch.broadcast_tensors(torch.ones(h, w), y.view(1, w), z.view(h, 1)), -1)
    raw = raw.double()
    norm = raw.norm(dim=-1, keepdim=True)
    tile = cfg.tile or (default_tile(h), default_tile(w))
    dirs = tile_rays(raw / norm, tile)
    cos_gamma = tile_rays(1.0 / norm, tile)[..., 0]
    ray_range = (
        cfg.max_range / cos_gamma if cfg.depth_mode == "z" else cos_gamma * 0 + cfg.max_range
    )
    th, tw = tile
    zero_w, zero_h = torch.zeros(w // tw), torch.zeros(h // th)
    y0, y1 = y[0::tw], y[tw - 1 :: tw]
    z0, z1 = z[0::th], z[th - 1 :: th]
    one_w, one_h = torch.ones(w // tw), torch.ones(h // th)
    col = torch.stack(
        (
            _unit(torch.stack((y0, -one_w, zero_w), -1)),  # y <= y_left x
            _unit(torch.stack((-y1, one_w, zero_w), -1)),  # y >= y_right x
        ),
        dim=1,
    )
    row = torch.stack(
        (
            _unit(torch.stack((z0, zero_h, -one_h), -1)),  # z <= z_top x
            _unit(torch.stack((-z1, zero_h, one_h), -1)),  # z >= z_bottom x
        ),
        dim=1,
    )
    outer = torch.stack((col[0, 0], col[-1, 1], row[0, 0], row[-1, 1]))
    pattern = RayPattern(
        directions=dirs,
        ray_range=ray_range,
        image_shape=(h, w),
        tile_shape=tile,
        row_planes=row,
        col_planes=col,
        outer_planes=outer,
        elevation=None,
        max_range=float(ray_range.max()),
    )
    return pattern, cos_gamma


def mount_rotation(u: Tensor, nominal_deg: tuple, spread_deg: tuple, randomize: bool) -> Tensor:
    """Per-env mount rotation ``[N, A, 3, 3]`` from uniforms ``u`` ``[3, N, A]``.

    Roll, pitch and yaw lie in ``nominal ± spread`` degrees (the nominal mount when
    ``randomize`` is off); the rotation is ZYX like every attitude here.
    """
    angles = []
    for k in range(3):
        base = math.radians(nominal_deg[k])
        spread = math.radians(spread_deg[k]) if randomize else 0.0
        angles.append(base + spread * (2.0 * u[k] - 1.0))
    return rotation_zyx(*angles)


def sensor_pose(
    position: Tensor, rotation: Tensor, mount_rot: Tensor, mount_pos: Tensor | None
) -> tuple[Tensor, Tensor]:
    """Sensor origin ``p + R r_mount`` and rotation ``R R_mount`` (detached), ``[N, A, ...]``."""
    rot = rotation.detach()
    origin = position.detach()
    if mount_pos is not None:
        origin = origin + (rot * mount_pos).sum(-1)
    return origin, rot @ mount_rot


def apply_depth_noise(value: Tensor, noise: Tensor, cfg: CameraConfig, hit: Tensor) -> Tensor:
    """Gaussian noise on hit pixels and dropout (SPEC.md 5.3); ``noise`` = ``[2, ...]`` draws.

    ``noise[0]`` is standard normal, ``noise[1]`` uniform; values stay in ``[0, max_range]``
    and dropped pixels read ``max_range`` (no return).
    """
    std = cfg.noise_std + cfg.noise_std_quadratic * value * value
    noisy = torch.where(hit, (value + std * noise[0]).clamp(0.0, cfg.max_range), value)
    if cfg.dropout > 0:
        noisy = torch.where(noise[1] < cfg.dropout, cfg.max_range, noisy)
    return noisy


class DepthCamera:
    """A depth camera on every drone: ``render`` returns ``[N, A, H, W]`` images.

    Args:
        cfg: the camera options.
        device, dtype: of the env.
        compile: the camera renders inside compiled steps (``compile=True`` envs), see
            :class:`~diffaero_envs.sensors.raycast.RayCaster`.

    """

    def __init__(
        self, cfg: CameraConfig, device: torch.device, dtype: torch.dtype, compile: bool = False
    ) -> None:
        self.cfg = cfg
        pattern, cos_gamma = camera_pattern(cfg)
        self.pattern = pattern.to(device, dtype)
        self.caster = RayCaster(self.pattern, cfg.strategy, compile=compile)
        scale = self.pattern.to_image(cos_gamma.to(device, dtype))  # [H, W]
        self.depth_scale = scale if cfg.depth_mode == "z" else None
        mount = torch.tensor(cfg.mount_pos, device=device, dtype=dtype)
        self.mount_pos = mount if any(v != 0 for v in cfg.mount_pos) else None
        self.shape = (cfg.height, cfg.width)
        self.high = 1.0 if cfg.normalize else cfg.max_range

    def mount_from_noise(self, u: Tensor, randomize: bool) -> Tensor:
        """Mount rotations ``[N, A, 3, 3]`` from uniforms ``[3, N, A]``."""
        cfg = self.cfg
        return mount_rotation(u, cfg.mount_rpy_deg, cfg.mount_randomization_deg, randomize)

    def metric(self, scene: Scene, origin: Tensor, rot: Tensor) -> Tensor:
        """Metric depth ``[N, A, H, W]`` capped at ``max_range`` (no hit: ``max_range``)."""
        t = self.caster.cast(scene, origin, rot, cap=False)  # clamped here instead
        if self.depth_scale is not None:
            t = t * self.depth_scale
        return t.clamp_max_(self.cfg.max_range)

    def render(
        self,
        scene: Scene,
        position: Tensor,
        rotation: Tensor,
        mount_rot: Tensor,
        noise: Tensor | None = None,
    ) -> Tensor:
        """Depth images ``[N, A, H, W]`` (normalized unless ``normalize=False``).

        ``rotation`` is the body attitude ``R(q)`` ``[N, A, 3, 3]``; ``noise`` the per-step draws
        ``[2, N, A, H, W]`` when the camera has noise (else ignored).
        """
        origin, rot = sensor_pose(position, rotation, mount_rot, self.mount_pos)
        cfg = self.cfg
        if noise is not None and cfg.has_noise:
            value = self.metric(scene, origin, rot)
            value = apply_depth_noise(value, noise, cfg, value < cfg.max_range)
        elif cfg.normalize and self.depth_scale is None:  # fused: 1 − min(t, R)/R in 2 passes
            t = self.caster.cast(scene, origin, rot, cap=False)
            return torch.add(1.0, t, alpha=-1.0 / cfg.max_range).clamp_min_(0.0)
        else:
            value = self.metric(scene, origin, rot)
        if cfg.normalize:  # clamped: 1 − R·(1/R) rounds below 0 for "no return" pixels
            return torch.add(1.0, value, alpha=-1.0 / cfg.max_range).clamp_min_(0.0)
        return value
