"""``render_mode="rgb_array"``: a chase-camera frame of one world, shaded by ray casting.

A virtual pinhole camera flies behind and above the drone (along its heading) and looks at it.
Every pixel's ray is intersected with the world's obstacles, the ground and ceiling, the drone
(a red sphere of radius ``r_drone`` with a nose marker) and the target (a green sphere); hits
are shaded with a Lambertian light, a checkered ground and distance fog. The result is a
``[H, W, 3]`` uint8 numpy array. Rendering reuses the ray caster's analytic kernels on one
world, so it costs a few milliseconds per frame on a CPU.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.math.rotations import quat_yaw_cos_sin
from diffaero_envs.scene.obstacles import Scene, build_scene
from diffaero_envs.sensors.raycast import primitive_distances

_COLORS = {  # base colors (RGB in [0, 1])
    "sphere": (0.95, 0.55, 0.20),
    "box": (0.55, 0.62, 0.75),
    "cylinder": (0.65, 0.45, 0.30),
    "drone": (0.90, 0.10, 0.10),
    "teammate": (0.20, 0.35, 0.95),
    "target": (0.15, 0.85, 0.25),
}
_LIGHT = np.array([0.4, 0.3, 0.85]) / np.linalg.norm([0.4, 0.3, 0.85])


def look_at(eye: Tensor, target: Tensor) -> Tensor:
    """Rotation (camera -> world, FLU: x forward) of a camera at ``eye`` looking at ``target``."""
    x = target - eye
    x = x / x.norm()
    up = torch.tensor([0.0, 0.0, 1.0], dtype=eye.dtype)
    y = torch.linalg.cross(up, x)
    y = y / y.norm().clamp_min(1e-9)
    z = torch.linalg.cross(x, y)
    return torch.stack((x, y, z), dim=1)


def frame_rays(height: int, width: int, hfov_deg: float) -> Tensor:
    """Pinhole ray directions ``[H·W, 3]`` (camera frame, row 0 top, column 0 left)."""
    ty = math.tan(math.radians(hfov_deg) / 2)
    tz = ty * height / width
    y = torch.linspace(ty, -ty, width, dtype=torch.float64)
    z = torch.linspace(tz, -tz, height, dtype=torch.float64)
    d = torch.stack(
        torch.broadcast_tensors(torch.ones(height, width), y.view(1, -1), z.view(-1, 1)), -1
    )
    d = d.double()
    return (d / d.norm(dim=-1, keepdim=True)).reshape(-1, 3)


def _with_markers(
    scene: Scene,
    env: int,
    drone: Tensor,
    nose: Tensor,
    target: Tensor,
    r: float,
    teammates: Tensor | None = None,
) -> Scene:
    """Env ``env`` of the scene with the markers appended as spheres.

    First the ``K`` teammates (``[K, 3]``, radius ``r``), then the drone, its nose and the target
    (always the last three).
    """
    one = scene.select(torch.tensor([env]))
    f64 = {k: v.double() if v.is_floating_point() else v for k, v in vars(one).items()}
    mates = torch.zeros(0, 3) if teammates is None else teammates.detach().cpu()
    extra_c = torch.cat((mates.double(), torch.stack((drone, nose, target)).double())).unsqueeze(0)
    extra_r = torch.tensor([[r] * mates.shape[0] + [r, 0.45 * r, 0.3]], dtype=torch.float64)
    return build_scene(
        torch.cat((f64["sphere_center"], extra_c), 1),
        torch.cat((f64["sphere_radius"], extra_r), 1),
        f64["box_center"],
        f64["box_half"],
        f64["box_rot"],
        f64["cyl_center"],
        f64["cyl_radius"],
        f64["cyl_half_height"],
        f64["ground_z"],
        f64["ceiling_z"],
        torch.cat((one.sphere_enabled, torch.ones(1, extra_c.shape[1], dtype=torch.bool)), 1),
        one.box_enabled,
        one.cyl_enabled,
    )


def _without_markers(world: Scene, n_markers: int = 3) -> Scene:
    """The world without its marker spheres (the last ``n_markers`` spheres)."""
    keep = torch.ones_like(world.sphere_enabled)
    keep[:, world.sphere_enabled.shape[1] - n_markers :] = False
    return build_scene(
        world.sphere_center,
        world.sphere_radius,
        world.box_center,
        world.box_half,
        world.box_rot,
        world.cyl_center,
        world.cyl_radius,
        world.cyl_half_height,
        world.ground_z,
        world.ceiling_z,
        world.sphere_enabled & keep,
        world.box_enabled,
        world.cyl_enabled,
    )


def cast_ids(scene: Scene, eye: Tensor, rot: Tensor, rays: Tensor) -> tuple[Tensor, Tensor]:
    """First hit distance ``[R]`` and the hit's label ``[R]`` for one world (no culling).

    Labels: ``−1`` nothing, ``0..M−1`` primitives in storage order, ``M`` ground, ``M+1``
    ceiling.
    """
    t_all = primitive_distances(scene, eye, rot, rays)  # [M + 2, R]
    t, label = t_all.min(0)
    return t, torch.where(torch.isfinite(t), label, -1)


def shade(
    scene: Scene,
    eye: Tensor,
    rays_w: Tensor,
    t: Tensor,
    label: Tensor,
    size: tuple[int, int],
    n_teammates: int = 0,
) -> np.ndarray:
    """Lambertian shading with screen-space normals, a checkered ground and fog."""
    h, w = size
    S, B, C = scene.counts
    m = S + B + C
    n_markers = 3 + n_teammates
    t_np = t.numpy().reshape(h, w)
    lab = label.numpy().reshape(h, w)
    hit = np.isfinite(t_np)
    pts = (eye.view(1, 3) + rays_w * t.clamp_max(1e6).view(-1, 1)).numpy().reshape(h, w, 3)
    # Normals from the hit points of neighbouring pixels (one-sided at depth edges).
    du = np.gradient(pts, axis=1)
    dv = np.gradient(pts, axis=0)
    normal = np.cross(dv, du)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True).clip(1e-9)
    view = rays_w.numpy().reshape(h, w, 3)
    flip = (normal * view).sum(-1, keepdims=True) > 0
    normal = np.where(flip, -normal, normal)
    lambert = 0.35 + 0.65 * np.clip((normal * _LIGHT).sum(-1), 0.0, 1.0)
    base = np.zeros((h, w, 3))
    kinds = np.full(lab.shape, "", dtype=object)
    kinds[(lab >= 0) & (lab < S - n_markers)] = "sphere"
    kinds[(lab >= S - n_markers) & (lab < S - 3)] = "teammate"
    kinds[lab == S - 3] = "drone"
    kinds[lab == S - 2] = "drone"
    kinds[lab == S - 1] = "target"
    kinds[(lab >= S) & (lab < S + B)] = "box"
    kinds[(lab >= S + B) & (lab < m)] = "cylinder"
    for name, color in _COLORS.items():
        base[kinds == name] = color
    ground = lab == m
    checker = (np.floor(pts[..., 0]) + np.floor(pts[..., 1])) % 2 == 0
    base[ground] = np.where(checker[ground, None], (0.42, 0.50, 0.38), (0.34, 0.41, 0.31))
    base[lab == m + 1] = (0.80, 0.80, 0.85)
    color = base * lambert[..., None]
    color[lab == S - 2] = (1.0, 1.0, 0.2)  # the nose marker stays bright
    # Sky gradient and distance fog.
    sky = np.linspace(0.95, 0.65, h)[:, None, None] * np.array([0.55, 0.75, 1.0])
    fog = np.clip(np.where(hit, t_np, 1e3) / 60.0, 0.0, 1.0)[..., None] ** 1.5
    out = np.where(hit[..., None], color * (1 - fog) + sky * fog, sky)
    return (out.clip(0, 1) * 255).round().astype(np.uint8)


def render_world(
    scene: Scene,
    env: int,
    position: Tensor,
    quat: Tensor,
    target: Tensor,
    r_drone: float,
    size: tuple[int, int] = (144, 192),
    distance: float = 4.0,
    height: float = 1.6,
    teammates: Tensor | None = None,
) -> np.ndarray:
    """A chase-camera frame ``[H, W, 3]`` of env ``env``: drone at ``position`` ``[3]``.

    ``teammates`` ``[K, 3]`` (multi-agent tasks) are drawn as blue spheres of radius ``r_drone``.
    """
    p = position.detach().double().cpu()
    c, s = quat_yaw_cos_sin(quat.detach().double().cpu())
    heading = torch.stack((c, s, torch.zeros_like(c)))
    offset = -distance * heading + torch.tensor([0.0, 0.0, height], dtype=torch.float64)
    nose = p + 1.2 * r_drone * heading
    world = _with_markers(scene, env, p, nose, target.detach().double().cpu(), r_drone, teammates)
    k = 0 if teammates is None else teammates.shape[0]
    # Like a game's chase camera: stay in front of whatever lies between drone and camera
    # (room walls, the ceiling), casting one ray from the drone (markers excluded).
    reach = offset.norm()
    back = (offset / reach).view(1, 3)
    eye_rot = torch.eye(3, dtype=torch.float64)
    t_back = primitive_distances(_without_markers(world, 3 + k), p, eye_rot, back)[:, 0].min()
    eye = p + offset / reach * torch.clamp(t_back - 0.15, 0.3, float(reach))
    rot = look_at(eye, p + 1.5 * heading)
    rays = frame_rays(*size, hfov_deg=75.0)
    rays_w = rays @ rot.T
    t, label = cast_ids(world, eye, rot, rays)
    return shade(world, eye, rays_w, t, label, size, k)


class ChaseCamera:
    """``rgb_array`` renderer of one world of a core (the task's renderer).

    It follows agent 0 of the world; in the multi-agent tasks the other agents are blue spheres.
    The obstacles are the task state's ``scene`` (obstacle tasks) or the fixed one-world
    ``scene`` given here (PositionControl: :func:`open_sky`); the drone marker's radius is the
    task's ``r_drone`` unless given.

    ``record()`` is called after every reset and step; ``render()`` draws the current frame.
    """

    def __init__(
        self,
        core: Any,
        size: tuple[int, int] = (144, 192),
        scene: Scene | None = None,
        r_drone: float | None = None,
    ) -> None:
        self.core = core
        self.size = size
        self.scene = scene
        task = getattr(core.task, "inner", core.task)
        self.r_drone = task.r_drone if r_drone is None else r_drone

    def record(self) -> None:
        """Nothing to record: frames are drawn from the current state on demand."""

    def render(self, env: int = 0) -> np.ndarray:
        """The chase frame of world ``env`` (``[H, W, 3]`` uint8)."""
        core = self.core
        scene, row = (core.task_state.scene, env) if self.scene is None else (self.scene, 0)
        return render_world(
            scene,
            row,
            core.state.position[env, 0],
            core.state.quat[env, 0],
            core.task_state.target[env, 0],
            self.r_drone,
            self.size,
            teammates=core.state.position[env, 1:],
        )


def open_sky(ground_z: float) -> Scene:
    """A one-world scene without obstacles: a ground plane at ``ground_z``, no ceiling."""
    kw = {"dtype": torch.float64}
    none3, none = torch.zeros(1, 0, 3, **kw), torch.zeros(1, 0, **kw)
    return build_scene(
        sphere_center=none3,
        sphere_radius=none,
        box_center=none3,
        box_half=none3,
        box_rot=torch.zeros(1, 0, 3, 3, **kw),
        cyl_center=none3,
        cyl_radius=none,
        cyl_half_height=none,
        ground_z=torch.full((1,), ground_z, **kw),
        ceiling_z=torch.full((1,), math.inf, **kw),
    )
