"""Obstacle Avoidance (SPEC.md 7.3): fly to a far target through an obstacle scene.

``DiffAero/ObstacleAvoidance-v0`` (``scene={"preset": "outdoor"}``) and
``DiffAero/ObstacleAvoidanceRoom-v0`` (``scene={"preset": "room"}``), for every dynamics model.

Observation: ``{"state": [N, D], "perception": [N, 1, H, W]}`` with ``state`` in the Position
Control layout (SPEC.md 7.2: target velocity, ``z_B`` or ``q``, velocity; local frame by
default) and ``perception`` the normalized depth image (``sensor="camera"``, 9 x 16 by
default), the LiDAR range image (``"lidar"``, 5 x 36) or the K nearest obstacle vectors
(``"relpos"``, ``[N, K, 3]``, local frame, meters); perception carries no gradient.

Privileged state: ``[perception flattened, nearest point − p for every obstacle in storage
order (3M, world), p* − p (3), q (4), v (3), a_total | ω (3)]``; only v and a_total / ω carry
gradient. ``privileged_layout="sorted"``: the offsets nearest first, then the height above the
ground; ``privileged_grad=True``: the position entries carry the gradient of p too.

Loss terms (graph-carrying unless noted): ``vel``, ``z`` (point masses), ``oa`` (the avoidance
shaping of SPEC.md 7.3, gradient through v only), ``jerk``, ``pos`` (``1 − exp(−d)``, quads
``−exp(−d)``), ``coll`` and ``arrive`` (detached). Episode end: collision (terminated); time
limit, arrival rule or leaving ``|x|, |y| > 1.5 L``, ``|z| > H`` (truncated).

Rendering: the image of the current state lives in the task state. Every env is rendered at
its post-step pose (what the step reports as ``final_obs``) and the rows that start a new
episode once more at their start pose in the new scene, so the first observation of an
episode always shows its own scene. A step of :class:`BatchedEnv` does both in one ray cast
after the reset (:meth:`render_images`; ``evaluate`` and ``after_reset`` with
``render=False``); called alone, :meth:`evaluate` and :meth:`after_reset` render themselves.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.config import (
    check_choice,
    check_field_types,
    check_positive,
    check_range,
    is_number,
)
from diffaero_envs.dynamics.base import DynamicsModel, tree_cat, tree_map, tree_where
from diffaero_envs.math.rotations import quat_to_rotmat, stack_last
from diffaero_envs.math.splitmix import draw_keys
from diffaero_envs.scene.obstacles import (
    PRESETS,
    Scene,
    SceneSpec,
    build_scene,
    hash_uniform,
    nearest_offsets,
    sample_episode,
    scene_noise_from_key,
    start_from_noise,
)
from diffaero_envs.sensors.camera import CameraConfig, DepthCamera
from diffaero_envs.sensors.lidar import Lidar, LidarConfig
from diffaero_envs.sensors.relpos import (
    RELPOS_BOUND,
    RelposConfig,
    nearest_offsets_first,
    relative_positions,
)
from diffaero_envs.tasks.base import (
    StepOutcome,
    Task,
    capped_velocity,
    own_state_layout,
    own_state_observation,
    safe_norm,
    smooth_l1_of_norm,
    squared_norm,
    target_velocity,
    weighted_sum,
)
from diffaero_envs.tasks.config import EnvConfig, RewardConfig

SENSORS = ("camera", "lidar", "relpos")
PRIVILEGED_LAYOUTS = ("storage", "sorted")
SCENES = tuple(PRESETS)  # "outdoor" | "room" | "outdoor_mixed"
VEL_BOUND = 1e3  # finite observation bound for velocities [m/s]
SCENE_DEFAULTS = {  # r_drone [m], v_max range [m/s] (SPEC.md 7.3)
    False: (0.2, (3.0, 6.0)),
    True: (0.14, (2.0, 4.0)),
}


@dataclass(frozen=True)
class SceneConfig:
    """Obstacle scene options (the ``scene`` sub-config): a preset and its overrides.

    ``None`` values take the preset's (SPEC.md 7.3's table, ``scene/obstacles.py``).
    """

    preset: str = "outdoor"  # "outdoor" | "room" | "outdoor_mixed" (10 of each primitive)
    n_spheres: int | None = None  # obstacle counts (None: the preset's)
    n_boxes: int | None = None  # random boxes (room walls come on top)
    n_cylinders: int | None = None
    half_size: float | tuple[float, float] | None = None  # L [m], fixed or (min, max)

    def __post_init__(self) -> None:
        check_field_types(self)
        check_choice(self, "preset", SCENES)
        self.spec()  # the scene distribution validates the counts and sizes

    def spec(self) -> SceneSpec:
        """The scene distribution: the preset with this config's overrides."""
        spec = PRESETS[self.preset]
        changes: dict[str, Any] = {}
        for name in ("n_spheres", "n_boxes", "n_cylinders"):
            if getattr(self, name) is not None:
                changes[name] = getattr(self, name)
        if self.half_size is not None:
            hs = self.half_size
            changes["half_size"] = (float(hs), float(hs)) if is_number(hs) else tuple(hs)
        return dataclasses.replace(spec, **changes) if changes else spec


@dataclass(frozen=True)
class ObstacleAvoidanceRewards(RewardConfig):
    """Obstacle Avoidance's ``rewards`` sub-config: the shared options and the ``oa`` planes."""

    # True: the `oa` shaping term also treats the ground plane as an obstacle (nearest point
    # straight below), penalizing descent faster than the target velocity's near it; False:
    # obstacles (and the room's ceiling) only, as in the original (SPEC.md 7.3).
    oa_ground: bool = False
    # True: the same for the top of the outdoor flight volume (z = +H, above which an episode
    # is truncated; the room's ceiling is an obstacle already); False: as the original.
    oa_top: bool = False


@dataclass(frozen=True)
class ObstacleAvoidanceConfig(EnvConfig):
    """Obstacle Avoidance options (SPEC.md 7.3); shared options are on :class:`EnvConfig`.

    ``sensor`` picks the perception; each sensor's options are its sub-config (``camera``,
    ``lidar``, ``relpos``: :class:`~diffaero_envs.sensors.camera.CameraConfig`,
    :class:`~diffaero_envs.sensors.lidar.LidarConfig`,
    :class:`~diffaero_envs.sensors.relpos.RelposConfig`), the obstacles are ``scene``
    (:class:`SceneConfig`). ``None`` values of ``r_drone`` and ``v_max_range`` take the scene's.
    """

    scene: SceneConfig = SceneConfig()  # obstacle preset and counts
    sensor: str = "camera"  # "camera" | "lidar" | "relpos"
    camera: CameraConfig = CameraConfig()  # sensor="camera": 9 x 16 depth image
    lidar: LidarConfig = LidarConfig()  # sensor="lidar": 5 x 36 range image
    relpos: RelposConfig = RelposConfig()  # sensor="relpos": K nearest obstacle vectors
    r_drone: float | None = None  # drone radius for collisions [m] (0.2 outdoor, 0.14 room)
    v_max_range: tuple[float, float] | None = None  # speed cap of target_vel [m/s]
    max_time: float = 30.0  # episode time limit [s] (900 steps)
    arrive_radius: float = 0.5  # arrival when ‖p − p*‖ < this [m]
    wait_before_truncate: float = 5.0  # truncate this long after the first arrival [s]
    # Privileged state's obstacle block: "storage" (SPEC.md 7.3, the original's layout) or
    # "sorted" (offsets nearest first, disabled ones zero, then the height above the ground).
    privileged_layout: str = "storage"
    # True: the privileged state's position entries (obstacle offsets with the nearest points
    # held fixed, p* − p, the height) carry the gradient of p, so a critic's terminal value
    # pulls positions too; False: detached, as in the original (SPEC.md 7.3).
    privileged_grad: bool = False
    rewards: ObstacleAvoidanceRewards = ObstacleAvoidanceRewards()  # preset, weights, oa planes

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.sensor not in SENSORS:
            raise ValueError(f"unknown sensor {self.sensor!r}: choose one of {SENSORS}")
        if self.privileged_layout not in PRIVILEGED_LAYOUTS:
            raise ValueError(
                f"unknown privileged_layout {self.privileged_layout!r}: choose one of "
                f"{PRIVILEGED_LAYOUTS}"
            )
        check_positive(self, "max_time")
        check_positive(self, "arrive_radius")
        check_positive(self, "wait_before_truncate")
        if self.r_drone is not None:
            check_positive(self, "r_drone")
        if self.v_max_range is not None:
            check_range(self, "v_max_range", 1e-3, 1e3)
        spec = self.scene_spec()
        k = self.relpos.k
        if k is not None and k > spec.n_obstacles:
            raise ValueError(
                f"relpos.k must be in [1, {spec.n_obstacles}] (the obstacles of this scene), "
                f"got {k}"
            )

    def scene_spec(self) -> SceneSpec:
        """The scene distribution: the preset with the ``scene`` overrides."""
        return self.scene.spec()


@dataclass(frozen=True)
class ObstacleAvoidanceState:
    """Per-episode task state (every tensor ``[N, ...]``)."""

    target: Tensor  # [N, A, 3] m, world
    v_max: Tensor  # [N, A] m/s, speed cap of the target velocity
    arrive_time: Tensor  # [N] s, time of the first arrival (0 = not yet)
    half_size: Tensor  # [N] m, L of this episode
    scene: Scene  # the obstacles, ground and ceiling of this episode
    mount: Tensor  # [N, A, 3, 3] sensor mount rotation (identity for relpos)
    nearest: Tensor  # [N, A, M, 3] m, nearest point − p per obstacle (world), current pose
    dist: Tensor  # [N, A, M] m, distance to each obstacle (+inf: disabled)
    perception: Tensor | None  # [N, A, H, W] current image (camera, lidar), else None
    noise: Tensor | None  # [N, A, 2, H, W] camera noise draws of the coming step, or None
    pending: Tensor  # [N] int64 key of the episode's draws (target, obstacles: after_reset)


SHARED_CAST_MAX_PIXELS = 1024  # largest image rendered in one cast with the reset rows' images


@dataclass(frozen=True)
class Episodes:
    """What an episode key determines beyond the start state: target, scene, start geometry.

    Rows ``[R]``; the geometry is that of the agents' start positions, where every new episode
    begins (hover at the start), so a reset needs no distance query of its own.
    """

    target: Tensor  # [R, A, 3] m
    scene: Scene  # [R] obstacles, ground and ceiling
    nearest: Tensor  # [R, A, M, 3] m, nearest point − start per obstacle (world)
    dist: Tensor  # [R, A, M] m, distance from the start to each obstacle (+inf: disabled)


@dataclass(frozen=True)
class StartRows:
    """New episodes' start positions ``[R, A, 3]`` and task-state rows (with placeholders)."""

    start: Tensor
    state: ObstacleAvoidanceState


# (loss weights, reward weights, reward constant C) of SPEC.md 7.3 by (family, room, preset).
_PM_RL = {"vel": 0.06, "z": 0.2, "oa": 0.6, "jerk": 5e-4, "pos": 0.5, "arrive": 0.0, "coll": 5.0}
_QUAD_LOSS = {"vel": 1.0, "oa": 1.0, "jerk": 1.0, "pos": 5.0, "coll": 0.0}
_QUAD_REWARD = {"vel": 1.0, "oa": 1.0, "jerk": 1.0, "pos": 5.0, "coll": 50.0}
WEIGHTS = {
    ("point_mass", False, "default"): (
        {"vel": 2.0, "z": 1.0, "oa": 5.0, "jerk": 0.01, "pos": 5.0, "coll": 0.0},
        {"jerk": 0.001, "arrive": 1.0, "coll": 50.0},
        2.0,
    ),
    ("point_mass", True, "default"): (
        {"vel": 1.0, "z": 2.0, "oa": 4.0, "jerk": 0.02, "pos": 5.0, "coll": 0.0},
        {"jerk": 0.001, "arrive": 1.0, "coll": 50.0},
        1.0,
    ),
    ("quadrotor", False, "default"): (_QUAD_LOSS, _QUAD_REWARD, 2.0),
    ("quadrotor", True, "default"): (_QUAD_LOSS, _QUAD_REWARD, 1.0),
}


def oa_shaping(
    nearest: Tensor, dist: Tensor, velocity: Tensor, radius: float, allowance: Tensor | None = None
) -> Tensor:
    """The avoidance term of SPEC.md 7.3, ``[N, A]``; geometry detached, gradient through v.

    ``n_j`` = unit vector to obstacle j's nearest point (0 inside), ``κ_j = exp(−max(d_j −
    (r + 0.2), 0))``, ``v_j = n_j·v``, ``P_j = [v_j > 0] v_j κ_j``, ``j* = argmax P_j``;
    ``oa = P_j* − 0.5 [v_j* > 0] ‖v − sg(v_j*) n_j*‖ κ_j*``. Written per component.
    ``allowance`` ``[N, A, M]`` (detached, ≥ 0): approach speed toward obstacle j that goes
    unpenalized, ``v_j`` replaced by ``v_j − allowance_j`` in ``P_j`` and the indicators.
    """
    if dist.shape[-1] == 0:  # nothing to avoid
        return torch.zeros_like(velocity[..., 0])
    d = dist.detach()
    inv = torch.where(d < 1e-9, 0.0, d.clamp_min(1e-9).reciprocal())  # 0 inside; inf -> 0
    nx, ny, nz = (c.detach() * inv for c in nearest.unbind(-1))
    kappa = torch.exp((radius + 0.2) - d).clamp_max(1.0)  # exp(−max(d − (r + 0.2), 0))
    vx, vy, vz = velocity.unbind(-1)
    vj = nx * vx.unsqueeze(-1) + ny * vy.unsqueeze(-1) + nz * vz.unsqueeze(-1)  # grad via v
    excess = vj if allowance is None else vj - allowance
    p = (excess * kappa).masked_fill(excess <= 0, 0.0)
    best = p.detach().argmax(-1, keepdim=True)  # [N, A, 1]

    def at(x: Tensor) -> Tensor:
        return x.gather(-1, best).squeeze(-1)

    p_best, vj_best, k_best = at(p), at(vj).detach(), at(kappa)
    n_best = (at(nx), at(ny), at(nz))
    tangential = velocity - stack_last(tuple(vj_best * c for c in n_best))
    side = (0.5 * safe_norm(tangential) * k_best).masked_fill(at(excess).detach() <= 0, 0.0)
    return p_best - side


def with_plane(
    nearest: Tensor, dist: Tensor, position: Tensor, z: Tensor, below: bool
) -> tuple[Tensor, Tensor]:
    """Append the horizontal plane at height ``z`` as one more obstacle of ``(nearest − p, d)``.

    The solid is the half-space below ``z`` (``below``: the ground) or above it (the top of the
    flight volume). Its nearest point lies straight below or above: offset ``(0, 0, z − p_z)``,
    distance ``|z − p_z|`` (0 inside the solid). Geometry only: detached like ``nearest``.
    ``nearest`` ``[N, A, M, 3]``, ``dist`` ``[N, A, M]``, ``position`` ``[N, A, 3]``, ``z``
    ``[N, 1]``; returns ``[N, A, M + 1, 3]`` and ``[N, A, M + 1]``.
    """
    gap = z - position[..., 2].detach()
    gap = gap.clamp_max(0.0) if below else gap.clamp_min(0.0)
    zero = torch.zeros_like(gap)
    offset = torch.stack((zero, zero, gap), dim=-1).unsqueeze(2)
    return torch.cat((nearest, offset), dim=2), torch.cat((dist, gap.abs().unsqueeze(-1)), dim=-1)


def plane_allowance(tvel: Tensor, below: bool) -> Tensor:
    """The speed toward a horizontal plane that the target velocity asks for, ``[N, A, 1]``.

    A target near the ground (or the top) is reached by flying toward that plane: approaching
    it no faster than ``tvel`` does goes unpenalized in ``oa`` (``tvel`` is detached).
    """
    toward = -tvel[..., 2] if below else tvel[..., 2]
    return toward.clamp_min(0.0).unsqueeze(-1)


class ObstacleAvoidance(Task):
    """Single-agent Obstacle Avoidance with any dynamics model and sensor (SPEC.md 7.3)."""

    config_cls = ObstacleAvoidanceConfig
    render_modes = ("rgb_array",)

    def __init__(
        self,
        config: ObstacleAvoidanceConfig,
        model: DynamicsModel,
        device: torch.device,
        dtype: torch.dtype,
    ) -> None:
        super().__init__(config, model, device, dtype)
        self.max_time = config.max_time
        self.spec = config.scene_spec()
        self.room = self.spec.room
        r_default, v_default = SCENE_DEFAULTS[self.room]
        self.r_drone = float(config.r_drone if config.r_drone is not None else r_default)
        self.v_max_range = config.v_max_range or v_default
        self.point_mass = model.family == "point_mass"
        self.local = config.obs_frame == "local"
        self.n_obstacles = self.spec.n_obstacles
        loss_w, reward_w, constant = WEIGHTS[(model.family, self.room, "default")]
        if config.rewards.preset == "rl" and self.point_mass:
            reward_w, constant = _PM_RL, 1.0
        self.loss_weights, self.reward_weights, self.reward_constant = loss_w, reward_w, constant
        self.act_dim = model.action_dim
        self.sensor_kind = config.sensor
        self.sensor: DepthCamera | Lidar | None = None
        if config.sensor == "camera":
            self.sensor = DepthCamera(config.camera, device, dtype, config.compile)
        elif config.sensor == "lidar":
            self.sensor = Lidar(config.lidar, device, dtype, config.compile)
        if config.compile and hasattr(model, "gravity"):  # fill the model's constant cache
            model.gravity(torch.zeros(3, device=device, dtype=dtype))  # before tracing
        self.relpos_k = config.relpos.k or self.n_obstacles
        if self.sensor is not None:
            self.perception_shape: tuple[int, ...] = (1, *self.sensor.shape)
        else:
            self.perception_shape = (self.relpos_k, 3)
        own = sum(e[1] for e in own_state_layout(self.local, self.point_mass))  # 9 | 10
        self.state_width = own + (self.act_dim if config.last_action_in_obs else 0)
        self.obs_dim = self.state_width
        self.sorted_privileged = config.privileged_layout == "sorted"
        self.state_dim = 13 + math.prod(self.perception_shape) + 3 * self.n_obstacles
        self.state_dim += int(self.sorted_privileged)  # the height above the ground
        self.camera_noise = config.sensor == "camera" and self.sensor.cfg.has_noise
        # One cast for the post-step and the first images (Task.render_images) saves a cast's
        # fixed culling cost; above ~32 x 32 pixels per image the per-pixel work dominates and
        # the varying N + k image buffer costs more in allocator page faults than it saves.
        self.defers_render = (
            self.sensor is not None and math.prod(self.sensor.shape) <= SHARED_CAST_MAX_PIXELS
        )
        self._placeholder = self._placeholder_row()  # constant: what reset rows start from

    # -- spaces ---------------------------------------------------------------------------
    def observation_bounds(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """State bounds as Position Control's; perception [0, 1] (normalized) or metric."""
        vmax = float(self.v_max_range[1])
        middle = 3 if (self.point_mass and self.local) else 4
        high = np.concatenate(
            [np.full(3, vmax), np.ones(middle), np.full(3, VEL_BOUND)]
            + ([np.ones(self.act_dim)] if self.config.last_action_in_obs else [])
        ).astype(np.float32)
        shape = self.perception_shape
        if self.sensor is None:
            low_p, high_p = np.full(shape, -RELPOS_BOUND), np.full(shape, RELPOS_BOUND)
        else:
            low_p, high_p = np.zeros(shape), np.full(shape, float(self.sensor.high))
        return {
            "state": (-high, high),
            "perception": (low_p.astype(np.float32), high_p.astype(np.float32)),
        }

    # -- episodes -------------------------------------------------------------------------
    def episode_noise(self, generator: torch.Generator, num_envs: int) -> Tensor:
        """One 62-bit key per env ``[N]`` (int64): every draw of the episode derives from it.

        The scene needs about 190 numbers per env; the key is expanded
        (:func:`~diffaero_envs.scene.obstacles.hash_uniform`) for the reset rows only, and the
        target and obstacles only once the start is merged (:meth:`after_reset`).
        """
        return draw_keys(generator, num_envs, self.device)

    def episode_changes(
        self, ts: ObstacleAvoidanceState, rows: Tensor | None, put: Any
    ) -> tuple[dict[str, Any], Episodes]:
        """The fields ``after_reset`` sets in ``rows`` (target, scene, geometry) and the episodes.

        ``put(old, new)`` writes the rows' values into a batch tensor.
        """
        keys = ts.pending if rows is None else ts.pending.index_select(0, rows)
        new = self.build_episodes(keys)
        changes = {
            "target": put(ts.target, new.target),
            "scene": new.scene if rows is None else ts.scene.put(rows, new.scene, inplace=True),
            "nearest": put(ts.nearest, new.nearest),
            "dist": put(ts.dist, new.dist),
        }
        return changes, new

    def build_episodes(self, keys: Tensor) -> Episodes:
        """Targets, scenes and start geometry of the episodes with ``keys`` ``[R]`` (pure)."""
        starts, targets, scene = self.episode(keys)
        nearest, dist = self.geometry(scene, starts)
        return Episodes(targets, scene, nearest, dist)

    def episode(self, keys: Tensor) -> tuple[Tensor, Tensor, Scene]:
        """Starts, targets ``[R, A, 3]`` and the scene of the episodes with ``keys`` (pure)."""
        draws = scene_noise_from_key(self.spec, keys, self.dtype)
        start, target, _, scene = sample_episode(self.spec, draws, self.config.randomize)
        a = self.n_agents
        return start.unsqueeze(1).expand(-1, a, 3), target.unsqueeze(1).expand(-1, a, 3), scene

    def episodes_from_noise(self, keys: Tensor) -> tuple[Tensor, ObstacleAvoidanceState]:
        """Start (SPEC.md 7.3), speed cap and sensor mount of every row.

        Target and obstacles depend on the start and are the expensive part, so the rows
        keep their keys (``pending``) and :meth:`after_reset` builds them for the reset rows
        only: the returned state holds placeholders there.
        """
        rows = self.episode_starts(keys)
        return rows.start, rows.state

    def episode_starts(self, keys: Tensor) -> StartRows:
        """The rows of :meth:`episodes_from_noise` for ``keys``, computed now (pure)."""
        n, a = keys.shape[0], self.n_agents
        head = hash_uniform(keys, 5, self.dtype)  # rows 0-4 of the scene draws: L, target, start
        half, start = start_from_noise(self.spec, head, self.config.randomize)
        first = self.spec.n_uniform + 2 * self.spec.n_random  # past the scene's own draws
        extra = hash_uniform(keys, 4 * a, self.dtype, first).view(4, a, n).transpose(1, 2)
        lo, hi = self.v_max_range
        v_max = (lo + (hi - lo) * extra[0]).contiguous()
        return self.start_rows(keys, start.unsqueeze(1).expand(n, a, 3), half, v_max, extra[1:])

    def start_rows(
        self, keys: Tensor, start: Tensor, half: Tensor, v_max: Tensor, mount_noise: Tensor
    ) -> StartRows:
        """:class:`StartRows` of ``keys`` ``[R]``, placeholders where :meth:`after_reset` fills in.

        From the starts ``[R, A, 3]``, half sizes ``[R]``, speed caps ``[R, A]`` and sensor
        mount draws ``[3, R, A]``.
        """
        n, a = start.shape[:2]
        if self.sensor is not None:  # row-major: compiled steps guard on strides
            mount = self.sensor.mount_from_noise(mount_noise, self.config.randomize).contiguous()
        else:
            mount = torch.eye(3, device=start.device, dtype=start.dtype).expand(n, a, 3, 3)
        blank = self._blank(n, start)
        state = dataclasses.replace(blank, v_max=v_max, half_size=half, mount=mount, pending=keys)
        return StartRows(start, state)

    def _blank(self, n: int, like: Tensor) -> ObstacleAvoidanceState:
        """Placeholder rows (shapes only): the placeholder row expanded to ``n`` (any reset size).

        Never written in place (the merge into the batch copies it).
        """
        return tree_map(lambda x: x.expand(n, *x.shape[1:]), self._placeholder)

    def _placeholder_row(self) -> ObstacleAvoidanceState:
        """One row of zeros (identity rotations) with the layout of a task-state row."""
        a, m = self.n_agents, self.n_obstacles
        S, B, C = self.spec.n_spheres, self.spec.n_boxes + self.spec.n_walls, self.spec.n_cylinders
        kw = {"device": self.device, "dtype": self.dtype}

        def z(*shape: int) -> Tensor:
            return torch.zeros(*shape, **kw)

        eye = torch.eye(3, **kw).expand(1, B, 3, 3)
        scene = build_scene(z(1, S, 3), z(1, S), z(1, B, 3), z(1, B, 3), eye, z(1, C, 3),
                            z(1, C), z(1, C), z(1), z(1))  # fmt: skip
        return ObstacleAvoidanceState(
            target=z(1, a, 3),
            v_max=z(1, a),
            arrive_time=z(1),
            half_size=z(1),
            scene=scene,
            mount=torch.eye(3, **kw).expand(1, a, 3, 3),
            nearest=z(1, a, m, 3),
            dist=z(1, a, m),
            perception=z(1, a, *self.sensor.shape) if self.sensor is not None else None,
            noise=z(1, a, 2, *self.sensor.shape) if self.camera_noise else None,
            pending=torch.zeros(1, dtype=torch.int64, device=self.device),
        )

    @property
    def draws_per_step(self) -> bool:
        """Only camera noise or dropout draws per step."""
        return self.camera_noise

    def prepare_step(
        self, task_state: ObstacleAvoidanceState, generator: torch.Generator
    ) -> ObstacleAvoidanceState:
        """Camera noise of the coming step (only when noise or dropout is configured)."""
        if not self.camera_noise:
            return task_state
        shape = task_state.noise.shape
        kw = {"generator": generator, "device": self.device, "dtype": self.dtype}
        draws = torch.stack((torch.randn(shape[:2] + shape[3:], **kw),
                             torch.rand(shape[:2] + shape[3:], **kw)), dim=2)  # fmt: skip
        return dataclasses.replace(task_state, noise=draws)

    def merge_reset(
        self, mask: Tensor, new: ObstacleAvoidanceState, old: ObstacleAvoidanceState
    ) -> ObstacleAvoidanceState:
        """Rows ``mask`` from ``new``, except the scene: :meth:`after_reset` writes its rows.

        The old scene is kept and its reset rows are overwritten in place. A merge of the
        scene (~600 floats per env outdoors) would copy all of it every compiled step for the
        few rows that reset; the env's scene is its own (a full reset builds fresh tensors),
        and nothing returned by a step holds it.
        """
        merged = tree_where(mask, dataclasses.replace(new, scene=None),
                            dataclasses.replace(old, scene=None))  # fmt: skip
        return dataclasses.replace(merged, scene=old.scene)

    def after_reset(
        self,
        state: Any,
        task_state: ObstacleAvoidanceState,
        mask: Tensor | None,
        render: bool = True,
    ) -> ObstacleAvoidanceState:
        """Target, obstacles, geometry and first image of the rows that start new episodes.

        Only the rows of ``mask`` (all rows if ``None``) are built: they are gathered with
        ``nonzero`` (a host sync, the ragged rendering path) so that a step with a few resets
        samples and renders a few episodes, not N. ``render=False`` leaves the first image to
        :meth:`render_images`.
        """
        return _refresh_rows(self, state, task_state, mask, render)

    def render_images(
        self,
        state: Any,
        task_state: ObstacleAvoidanceState,
        reset: tuple[Any, ObstacleAvoidanceState, Tensor] | None = None,
    ) -> tuple[ObstacleAvoidanceState, ObstacleAvoidanceState | None]:
        """Post-step images of every row and the reset rows' first images in one ray cast.

        ``state`` / ``task_state`` are the post-step ones (``evaluate(render=False)``);
        ``reset = (state, task_state, rows)`` the merged ones after ``after_reset(render=False)``
        and the long rows ``[k]`` that start new episodes. One cast of N + k views costs about
        one of N (each cast pays its fixed culling ops whatever its size).
        Returns both task states with their images (the reset one ``None`` without ``reset``);
        the reset state's image buffer is overwritten in place (it must be owned by that state,
        as the env's out-of-place row merge makes it).
        """
        ts, n = task_state, task_state.perception.shape[0]
        views = [ts.scene, state.position, state.quat, ts.mount, ts.noise]
        if reset is not None:
            new_state, new_ts, rows = reset
            quiet = None  # first images are noise-free: no Gaussian draw, no dropout
            if ts.noise is not None:
                quiet = ts.noise.new_zeros(rows.shape[0], *ts.noise.shape[1:])
                quiet[:, :, 1] = 1.0  # [k, A, (normal, uniform), H, W]: uniform 1 never drops
            first = [new_ts.scene.select(rows), new_state.position.index_select(0, rows),
                     new_state.quat.index_select(0, rows), new_ts.mount.index_select(0, rows),
                     quiet]  # fmt: skip
            views = [v if v is None else tree_cat(v, w) for v, w in zip(views, first, strict=True)]
        with torch.no_grad():
            images = self.render(*views)
        post = dataclasses.replace(ts, perception=images[:n])
        if reset is None:
            return post, None
        # The merged state's image buffer is its own (a fresh copy from the env's row merge):
        # fill it in place rather than allocate another N images (64 x 64: 16 MB per step).
        merged = reset[1].perception.copy_(post.perception).index_copy_(0, reset[2], images[n:])
        return post, dataclasses.replace(reset[1], perception=merged)

    def heading(self, state: Any, task_state: ObstacleAvoidanceState) -> Tensor:
        """Target velocity, for ``align_yaw='target'``."""
        return target_velocity(state.position, task_state.target, task_state.v_max)

    # -- geometry and sensors -------------------------------------------------------------
    def geometry(self, scene: Scene, position: Tensor) -> tuple[Tensor, Tensor]:
        """Nearest point − p ``[N, A, M, 3]`` and distance ``[N, A, M]`` of every obstacle."""
        return nearest_offsets(scene, position, include_ceiling=self.room)

    def render(
        self, scene: Scene, position: Tensor, quat: Tensor, mount: Tensor, noise: Tensor | None
    ) -> Tensor:
        """The sensor image ``[N, A, H, W]`` at the given (detached) poses."""
        rotation = quat_to_rotmat(quat.detach())
        draws = noise.movedim(2, 0) if noise is not None else None
        return self.sensor.render(scene, position.detach(), rotation, mount, draws)

    # -- observations ---------------------------------------------------------------------
    def perception(self, state: Any, task_state: ObstacleAvoidanceState) -> Tensor:
        """The perception entry ``[N, A, 1, H, W]`` (or ``[N, A, K, 3]`` for relpos)."""
        if self.sensor is not None:
            return task_state.perception.unsqueeze(2)
        cos_sin = state.yaw_cos_sin()
        return relative_positions(task_state.nearest, task_state.dist, cos_sin, self.relpos_k)

    def observe(
        self,
        state: Any,
        task_state: ObstacleAvoidanceState,
        last_action: Tensor | None,
        cache: Any = None,
    ) -> dict[str, Tensor]:
        """``{"state": [N, A, D], "perception": ...}`` (SPEC.md 7.3)."""
        if cache is None:
            tvel = target_velocity(state.position, task_state.target, task_state.v_max)
        else:
            tvel = cache["target_vel"]
        last = last_action if self.config.last_action_in_obs else None
        own = own_state_observation(state, tvel, last, self.local, self.point_mass)
        return {"state": own, "perception": self.perception(state, task_state)}

    def privileged_state(self, state: Any, task_state: ObstacleAvoidanceState) -> Tensor:
        """``[perception, nearest − p (3M), p* − p, q, v, a_total | ω]`` (SPEC.md 7.3).

        With ``privileged_layout="sorted"`` the offsets come nearest first (a critic then
        needs no permutation of the storage order to find the closest obstacle) and the
        height above the ground follows them.
        """
        perception = self.perception(state, task_state).detach().flatten(2)
        rel = task_state.target - self.privileged_position(state)
        last = state.acc_total if self.point_mass else state.body_rate
        offsets = self.privileged_obstacles(state, task_state)
        parts = [perception, offsets, rel, state.quat.detach()]
        out = torch.cat([*parts, state.velocity, last], dim=-1)
        return out[:, 0]

    def privileged_obstacles(self, state: Any, task_state: ObstacleAvoidanceState) -> Tensor:
        """The obstacle block of the privileged state, ``[N, A, 3M]`` (``"sorted"``: 3M + 1).

        ``"storage"``: nearest point − p of every obstacle in storage order. ``"sorted"``: the
        same offsets nearest first (disabled obstacles last, as zeros), then ``p_z − z_g``.
        """
        nearest, position = task_state.nearest, self.privileged_position(state)
        if self.config.privileged_grad:  # the value of nearest − p, the gradient −I of p
            shift = (position.detach() - position).unsqueeze(2)
            nearest = nearest + torch.where(
                torch.isfinite(task_state.dist).unsqueeze(-1), shift, 0.0
            )
        if not self.sorted_privileged:
            return nearest.flatten(2)
        offsets = nearest_offsets_first(nearest, task_state.dist, self.n_obstacles)
        ground = task_state.scene.ground_z.view(-1, 1, 1)
        height = (position[..., 2:] - ground).clamp_max(RELPOS_BOUND)
        return torch.cat([offsets.flatten(2), height], dim=-1)

    def privileged_position(self, state: Any) -> Tensor:
        """``p`` ``[N, A, 3]`` for the privileged state (detached unless ``privileged_grad``)."""
        return state.position if self.config.privileged_grad else state.position.detach()

    # -- rewards and events ---------------------------------------------------------------
    def terms(
        self,
        state: Any,
        dist_g: Tensor,
        tvel: Tensor,
        nearest: Tensor,
        dist: Tensor,
        ts: ObstacleAvoidanceState,
    ) -> dict[str, Tensor]:
        """Unweighted loss terms ``[N, A]`` (SPEC.md 7.1, 7.3); ``coll``/``arrive`` added later.

        ``nearest``/``dist`` are the obstacles the ``oa`` term avoids; ``rewards.oa_ground`` and
        ``rewards.oa_top`` add the ground and (outdoors) the top of the flight volume to them.
        """
        planes = []
        if self.config.rewards.oa_ground:
            planes.append((ts.scene.ground_z.unsqueeze(1), True))
        if self.config.rewards.oa_top and not self.room:  # the room ceiling is an obstacle already
            planes.append(((self.spec.height_scale * ts.half_size).unsqueeze(1), False))
        allowance = None
        if planes:  # obstacles: no allowance (SPEC.md 7.3); planes: the target's approach speed
            parts = [torch.zeros_like(dist)]
            for z, below in planes:
                nearest, dist = with_plane(nearest, dist, state.position, z, below)
                parts.append(plane_allowance(tvel, below))
            allowance = torch.cat(parts, dim=-1)
        target = ts.target
        ebar = state.vel_ema if self.point_mass else state.velocity
        terms = {
            "vel": smooth_l1_of_norm(ebar - tvel),
            "oa": oa_shaping(nearest, dist, state.velocity, self.r_drone, allowance),
        }
        if self.point_mass:
            terms["z"] = 1.0 - torch.exp(-(state.position[..., 2] - target[..., 2]).abs())
            terms["pos"] = 1.0 - torch.exp(-dist_g)
            u_w, a = state.command, state.thrust_acc.detach()
            magnitude = safe_norm(u_w) - safe_norm(a)
            terms["jerk"] = squared_norm(u_w - a) + 5.0 * magnitude * magnitude
        else:
            terms["pos"] = -torch.exp(-dist_g)
            terms["jerk"] = safe_norm(state.body_rate)
        return terms

    def target_geometry(
        self, position: Tensor, ts: ObstacleAvoidanceState
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(‖p − p*‖ with graph, detached, target velocity (detached))``, ``[N, A(, 3)]``."""
        offset = position - ts.target
        dist_g = safe_norm(offset)
        dist_t = dist_g.detach()
        tvel = capped_velocity(-offset.detach(), dist_t, ts.v_max)
        return dist_g, dist_t, tvel

    def episode_end(
        self, ts: ObstacleAvoidanceState, p: Tensor, dist_t: Tensor, hit: Tensor, step_count: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """``(terminated, truncated, success, arrived [N], arrive_time)`` (SPEC.md 7.1, 7.3).

        ``hit`` ``[N, A]`` terminates the world; leaving the scene bounds truncates it; arrival
        needs every agent within ``arrive_radius`` of its target.
        """
        px, py, pz = p.unbind(-1)
        terminated = hit.any(-1)
        half = ts.half_size.unsqueeze(1)
        height = self.spec.height_scale * half
        out = (px.abs() > 1.5 * half) | (py.abs() > 1.5 * half) | (pz.abs() > height)
        arrived = (dist_t < self.config.arrive_radius).all(-1)
        now = step_count.to(self.dtype) * self.dt
        arrive_time = torch.where(arrived & (ts.arrive_time <= 0), now, ts.arrive_time)
        waited = arrived & (now > arrive_time + self.config.wait_before_truncate)
        truncated = ((step_count >= self.max_steps) | waited | out.any(-1)) & ~terminated
        return terminated, truncated, arrived & truncated, arrived, arrive_time

    def channels(
        self, terms: dict[str, Tensor], hit: Tensor, arrived: Tensor
    ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """Add ``coll`` (and point-mass ``arrive``); return ``(loss, reward, detached terms)``."""
        terms["coll"] = hit.to(self.dtype)
        if self.point_mass:
            terms["arrive"] = (~arrived).to(self.dtype).unsqueeze(-1).expand_as(hit)
        loss = weighted_sum(terms, self.loss_weights)
        detached = {k: v.detach() for k, v in terms.items()}
        reward = self.reward_constant - weighted_sum(detached, self.reward_weights)
        return loss, reward, detached

    def other_drones(self, position: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:
        """What the other drones of a world add to :meth:`evaluate`; ``None`` (one drone).

        Multi-agent tasks return ``(nearest − p [N, A, K, 3], distance [N, A, K], collided
        [N, A])``: the K other drones as obstacles of the ``oa`` term, and the inter-agent
        collisions.
        """
        return None

    def evaluate(
        self,
        prev_state: Any,
        state: Any,
        task_state: ObstacleAvoidanceState,
        step_count: Tensor,
        render: bool = True,
    ) -> StepOutcome:
        """Collisions, truncations and both reward channels; renders the post-step image.

        Obstacles, the ground (and ceiling) and, with several agents, the other drones
        (:meth:`other_drones`) count as collisions and in the ``oa`` term. ``render=False``
        keeps the previous image (for :meth:`render_images`).
        """
        ts = task_state
        dist_g, dist_t, tvel = self.target_geometry(state.position, ts)
        nearest, dist = self.geometry(ts.scene, state.position)
        p = state.position.detach()
        ground = ts.scene.ground_z.unsqueeze(1)
        # `any` over the obstacles is False for a scene without any (`amin` would raise)
        hit = (dist < self.r_drone).any(-1) | (p[..., 2] - self.r_drone < ground)  # [N, A]
        avoid_near, avoid_dist = nearest, dist
        others = self.other_drones(state.position)
        if others is not None:
            d_near, d_dist, collided = others
            hit = hit | collided
            avoid_near = torch.cat((nearest, d_near), dim=2)
            avoid_dist = torch.cat((dist, d_dist), dim=2)
        terminated, truncated, success, arrived, arrive_time = self.episode_end(
            ts, p, dist_t, hit, step_count
        )
        terms = self.terms(state, dist_g, tvel, avoid_near, avoid_dist, ts)
        loss, reward, detached = self.channels(terms, hit, arrived)
        perception = ts.perception
        if self.sensor is not None and render:
            perception = _render_region(self, ts, state.position, state.quat)
        new_state = dataclasses.replace(  # row-major nearest: one layout eager and compiled
            ts,
            arrive_time=arrive_time,
            nearest=nearest.contiguous(),
            dist=dist,
            perception=perception,
        )
        return StepOutcome.of(
            (loss, reward, terms, detached),
            (terminated, truncated, success),
            new_state,
            cache={"target_vel": tvel},
        )

    def make_renderer(self, core: Any, render_mode: str) -> Any:
        """A chase-camera renderer of env 0 (``render_mode="rgb_array"``)."""
        from diffaero_envs.render.frames import ChaseCamera

        return ChaseCamera(core)


def _render_region(
    task: ObstacleAvoidance, ts: ObstacleAvoidanceState, position: Tensor, quat: Tensor
) -> Tensor:
    """Render every env at the post-step pose (the ray caster's ragged path)."""
    return task.render(ts.scene, position, quat, ts.mount, ts.noise)


def _refresh_rows(
    task: ObstacleAvoidance,
    state: Any,
    ts: ObstacleAvoidanceState,
    mask: Tensor | None,
    render: bool = True,
) -> ObstacleAvoidanceState:
    """Target, obstacles, geometry and (if ``render``) first image of the rows ``mask``.

    All rows for ``mask=None``.
    """
    with torch.no_grad():
        if mask is None:
            rows = None
        else:
            rows = mask.nonzero().squeeze(-1)  # host sync: build only the reset rows
            if not torch.compiler.is_compiling() and rows.shape[0] == 0:
                return ts

        def pick(x: Tensor) -> Tensor:
            return x if rows is None else x.index_select(0, rows)

        def put(old: Tensor, new: Tensor) -> Tensor:
            # In place: after a masked reset every field is a fresh output of the merge
            # (tree_where) or the env's own scene (merge_reset), so no copy of the batch.
            return new.contiguous() if rows is None else old.index_copy_(0, rows, new)

        rendering = task.sensor is not None and render
        changes, new = task.episode_changes(ts, rows, put)  # hover at the starts
        if rendering:
            position, quat = pick(state.position), pick(state.quat)
            image = task.render(new.scene, position, quat, pick(ts.mount), None)  # noise-free
            changes["perception"] = put(ts.perception, image)
        out = dataclasses.replace(ts, **changes)
        if rows is None:
            # Built eagerly (first reset): give every tensor the standard strides a compiled
            # step returns (size-1 and empty dims included), or its guards recompile once.
            out = tree_map(lambda x: x.new_empty(x.shape).copy_(x), out)
    return out


@dataclass(frozen=True)
class ObstacleAvoidanceRoomConfig(ObstacleAvoidanceConfig):
    """:class:`ObstacleAvoidanceConfig` in the room (``…ObstacleAvoidanceRoom-v0``).

    A ``scene`` dict merges onto the room preset (``scene={"n_boxes": 4}`` stays indoors).
    """

    scene: SceneConfig = SceneConfig(preset="room")


class ObstacleAvoidanceRoom(ObstacleAvoidance):
    """Obstacle Avoidance in the indoor room (``DiffAero/ObstacleAvoidanceRoom-v0``)."""

    config_cls = ObstacleAvoidanceRoomConfig
