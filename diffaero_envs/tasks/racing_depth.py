"""The depth-camera observation of the racing task (SPEC.md 7.4, ``RacingDepth``).

Every gate is also 4 thin boxes tracing its diamond opening (:func:`~diffaero_envs.scene.gates.
gate_boxes`), the ground plane ``z = 0`` is rendered, and a 9 x 16 depth camera (range 10 m)
looks forward from the drone. The observation is a dict::

    "state":      [z_B (world, 3, detached) | q (4, wxyz, grad), Rzᵀ v (3, local, grad)]
                  (+ the last normalized action with ``last_action_in_obs``)
    "perception": [1, H, W] normalized depth, 1 − range / max_range in [0, 1] (no gradient)

and the privileged state is the 34-value racing state followed by the flattened image.

The image of the current state lives in the task state (``RacingState.depth``): it is rendered
once per step in ``evaluate`` (the post-step pose) and once per reset at the start pose, and
``observe`` / ``privileged_state`` only read it. A step therefore renders once, twice when some
env resets (episodes are drawn for the full batch and merged into the reset rows, so the start
images are rendered for every row). The drone starts level with yaw 0 (the hover state of
every model), so the camera looks along world +x at the start, not necessarily at the gate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.dynamics.base import tree_map
from diffaero_envs.math.rotations import quat_body_z, quat_to_rotmat, rotate_z_cs
from diffaero_envs.scene.gates import gate_scene
from diffaero_envs.tasks.racing import Racing, RacingConfig


class GatePerception:
    """Renders the gates and the ground for every env and assembles the dict observation.

    Args:
        camera: the camera options (a ``diffaero_envs.sensors.camera.CameraConfig``).
        course: the nominal course ``[G, 4]`` (x, y, z, yaw).
        opening: the gates' L1 half-diagonal [m].
        num_envs: N (the fixed course's scene is built once for all envs).
        random_course: gate poses come from each env's gate table (scene built per render).
        randomize: draw the camera mount per episode.
        point_mass: the state part holds ``z_B`` (point masses) instead of ``q``.
        compile: compile the ray caster's kernels.

    """

    def __init__(
        self,
        camera: Any,
        course: Tensor,
        opening: float,
        num_envs: int,
        random_course: bool,
        randomize: bool,
        point_mass: bool,
        compile: bool = False,
    ) -> None:
        from diffaero_envs.sensors.camera import DepthCamera

        self.camera = DepthCamera(camera, course.device, course.dtype, compile=compile)
        self.shape = (camera.height, camera.width)
        self.opening = opening
        self.randomize = randomize
        self.point_mass = point_mass
        self.scene = None
        if not random_course:
            unique = distinct_gates(course)
            pos = unique[:, :3].expand(num_envs, *unique[:, :3].shape)
            self.scene = gate_scene(pos, unique[:, 3].expand(num_envs, -1), opening)

    @property
    def state_dim(self) -> int:
        """Width of the ``"state"`` entry (without the last action)."""
        return 6 if self.point_mass else 7

    @property
    def pixels(self) -> int:
        """H·W."""
        return self.shape[0] * self.shape[1]

    def mount_from_noise(self, u: Tensor) -> Tensor:
        """Camera mount rotations ``[N, A, 3, 3]`` from uniforms ``[3, N, A]``."""
        return self.camera.mount_from_noise(u, self.randomize)

    def render(
        self, position: Tensor, quat: Tensor, course: Tensor | None, mount: Tensor
    ) -> Tensor:
        """Normalized depth ``[N, A, H, W]`` at poses ``position``, ``quat`` (detached).

        ``course`` is the per-env gate table ``[N, G, 9]`` of random courses, else ``None``.
        """
        scene = self.scene
        if scene is not None and scene.num_envs != position.shape[0]:  # a reset of k rows
            k = position.shape[0]
            scene = tree_map(lambda x: x[:1].expand(k, *x.shape[1:]).contiguous(), scene)
        if course is not None:
            yaw = torch.atan2(course[..., 4], course[..., 3])
            scene = gate_scene(course[..., :3], yaw, self.opening)
        rotation = quat_to_rotmat(quat.detach())
        return self.camera.render(scene, position.detach(), rotation, mount)

    def observe(self, state: Any, depth: Tensor, last_action: Tensor | None) -> dict[str, Tensor]:
        """``{"state": [N, A, D], "perception": [N, A, 1, H, W]}``."""
        own = depth_state(
            state.quat, state.velocity, state.yaw_cos_sin(), last_action, self.point_mass
        )
        return {"state": own, "perception": depth.unsqueeze(-3)}

    def bounds(self, speed: float, act_dim: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Finite bounds of both entries (unit vectors ±1, speeds ±``speed``, depth [0, 1])."""
        high = np.concatenate(
            [np.ones(self.state_dim - 3), np.full(3, speed), np.ones(act_dim)]
        ).astype(np.float32)
        image = np.zeros((1, *self.shape), dtype=np.float32)
        return {"state": (-high, high), "perception": (image, image + 1.0)}


def depth_state(
    quat: Tensor,
    velocity: Tensor,
    cos_sin: tuple[Tensor, Tensor],
    last_action: Tensor | None,
    point_mass: bool,
) -> Tensor:
    """``[z_B (point mass, no gradient) | q (quads), Rzᵀ v (, last action)]`` (SPEC.md 7.4).

    The state entry of the depth observation from world-frame quantities and the yaw frame
    ``(cos ψ, sin ψ)``; the task's observation and the exported ``observation.onnx`` both
    call this.
    """
    c, s = cos_sin
    velocity = rotate_z_cs(c, -s, velocity)
    attitude = quat_body_z(quat.detach()) if point_mass else quat
    parts = [attitude, velocity] + ([last_action] if last_action is not None else [])
    return torch.cat(parts, dim=-1)


def distinct_gates(course: Tensor) -> Tensor:
    """The gates of ``course [G, 4]`` whose bars differ (construction time, Python loop).

    The figure-eight passes its centre gate twice; yaws that differ by π give the same bars.
    """
    seen, keep = [], []
    for i, (x, y, z, yaw) in enumerate(course.tolist()):
        # Compare with a float32-sized tolerance: ±π rounded to float32 differ in the last bit.
        axis = yaw % math.pi
        axis = 0.0 if math.pi - axis < 1e-5 else axis
        if not any(
            max(abs(x - a), abs(y - b), abs(z - c)) < 1e-5 and abs(axis - w) < 1e-5
            for a, b, c, w in seen
        ):
            seen.append((x, y, z, axis))
            keep.append(i)
    return course[keep]


@dataclass(frozen=True)
class RacingDepthConfig(RacingConfig):
    """:class:`RacingConfig` with ``observation="depth"`` (``DiffAero/RacingDepth-v0``)."""

    observation: str = "depth"  # "depth" (Dict with a depth image) | "state"


class RacingDepth(Racing):
    """Racing with the depth-camera observation (``DiffAero/RacingDepth-v0``).

    Every gate is 4 ray-castable bars around its opening, the ground is solid and rendered;
    see :mod:`diffaero_envs.tasks.racing_depth` for the observation.
    """

    config_cls = RacingDepthConfig
