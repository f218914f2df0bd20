"""Racing (SPEC.md 7.4): fly through a closed course of gates, in order, as fast as possible.

Description:
    One drone races through G gates (default: the 8-gate figure-eight of SPEC.md 7.4; any list
    of gate poses, optionally perturbed per episode with ``random_course=True``). The target
    gate is passed when the drone crosses its plane forward (pre-step gate-frame x < 0,
    post-step x > 0) inside the L1 "diamond" opening ``|y_g| + |z_g| < opening``; crossing it
    forward outside the opening is a gate collision. Crossing backward counts for nothing. On a
    pass the next gate of the course becomes the target.

Observation (13, ``observation="state"``), all in the target gate's frame ``R_wg = RotZ(ψ_g)ᵀ``:

    ====  =========================================================  =====  =========
    idx   meaning                                                    unit   gradient
    ====  =========================================================  =====  =========
    0:3   ``pos_g = R_wg (g − p)``, target gate relative to drone    m      yes
    3:6   ``vel_g = R_wg v``                                         m/s    yes
    6:9   ``rpy_g``: ZYX (roll, pitch, yaw) of ``R_wg R``            rad    no
    9:12  next gate position in the target gate's frame              m      no
    12    ``wrap(ψ_next − ψ_g)``                                     rad    no
    ====  =========================================================  =====  =========

    With ``last_action_in_obs`` the last normalized action is appended. ``observation="depth"``
    (``DiffAero/RacingDepth-v0``) gives ``{"state", "perception"}`` instead: see
    :mod:`diffaero_envs.tasks.racing_depth`.

Privileged state (34): ``[v (3, world), q (4)]`` then ``[pos_g, vel_g, rpy_g]`` of the target
gate and the two gates after it (depth variant: followed by the flattened depth image).

Action: the dynamics model's normalized action (every model of SPEC.md section 3).

Reward terms (SPEC.md 7.4 table): ``vel`` (ρ of the velocity error to the target velocity
toward the gate; ``ē = vel_ema`` for point masses, ``v`` for quads), ``jerk`` (SPEC.md 7.1),
``pos`` (``1 − exp(−‖p − g‖)``, quads), ``att`` (``φ² + θ²``, quads), ``progress``
(``‖p − g‖ − ‖sg(p⁻) − g‖``, g the target after the pass update) and ``coll`` (gate
collision). ``objective="gates"`` (default) adds the gate-frame terms ``margin`` (lateral
offset toward the opening's edge), ``align`` (speed off the gate normal), both near the plane,
and ``handover`` (progress toward the next gate near the plane), and weights ``progress``;
``objective="parity"`` keeps the original loss. ``loss = Σ wᴸ term`` (graph-carrying),
``reward = sg(−Σ wᴿ term)``; ``rewards.preset="rl"`` is Kaufmann et al.'s progress reward
(``progress``, ``perc``, ``jerk``, ``crash``).

Starting state: target gate ~ U{0..G−1}, hover 1 m (``start_distance``) before it on its axis;
``v_max ~ U[5, 10]`` m/s.

Episode end: terminated on a gate collision; truncated at the time limit (40 s = 1200 steps),
out of bounds (``|p_x| > 5``, ``|p_y| > 5`` or ``p_z > 7``; no floor, parity; the depth
variant terminates on ``p_z − 0.1 < 0``, the rendered ground) or after ``finish_laps`` laps
(if > 0). Success = the episode ended with at least one lap (every gate passed once, in
order; a collision would have ended it first). ``info["episode_stats"]`` adds
``n_passed_gates``, ``laps``, ``lap_time`` (the first lap: time of the G-th pass; 0 = none)
and ``best_lap_time`` (the shortest lap; 0 = none).

Gradient notes: the pass/collision test and the target switch are discrete and detached;
``pos_g``, ``vel_g``, the loss terms and the progress term carry the graph through p and v.

Version history: v0 — first release.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.config import check_positive, check_range
from diffaero_envs.dynamics.base import DynamicsModel
from diffaero_envs.math.rotations import stack_last
from diffaero_envs.scene.gates import (
    TABLE_WIDTH,
    ahead_table,
    attitude_parts,
    figure_eight,
    gate_relative,
    gate_table,
    gates_ahead,
    random_course,
    row_index,
    validate_gate_poses,
    world_to_gate,
)
from diffaero_envs.sensors.camera import CameraConfig
from diffaero_envs.tasks.base import (
    NORM_EPS_SQ,
    StepOutcome,
    Task,
    capped_velocity,
    safe_norm,
    smooth_l1_of_norm,
    squared_norm,
    target_velocity,
    weighted_sum,
)
from diffaero_envs.tasks.config import EnvConfig

OBSERVATIONS = ("state", "depth")
OBJECTIVES = ("gates", "parity")


@dataclass(frozen=True)
class RacingConfig(EnvConfig):
    """Racing options; the shared options are documented on :class:`EnvConfig`."""

    gates: tuple[tuple[float, float, float, float], ...] | None = None
    """Course as ``(x [m], y [m], z [m], yaw [rad])`` gate poses in track order (closed loop);
    ``None``: the figure-eight of SPEC.md 7.4. At least two gates, all values finite."""
    observation: str = "state"  # "state" (13 values) | "depth" (Dict with a depth image)
    max_time: float = 40.0  # episode time limit [s] (1200 steps at dt = 1/30)
    v_max_range: tuple[float, float] = (5.0, 10.0)  # per-episode speed cap of target_vel [m/s]
    opening: float = 1.5  # L1 half-diagonal of the diamond opening [m]
    start_distance: float = 1.0  # the drone starts this far before its first gate [m]
    bound_xy: float = 5.0  # truncate when |p_x| or |p_y| exceeds this [m]
    ceiling: float = 7.0  # truncate when p_z exceeds this [m]
    random_course: bool = False  # perturb every gate pose per episode (domain randomization)
    gate_pos_jitter: float = 0.3  # random course: position offset ~ U[±this]³ per gate [m]
    gate_yaw_jitter_deg: float = 15.0  # random course: yaw offset ~ U[±this] per gate [deg]
    objective: str = "gates"  # loss channel: "gates" (SPEC.md 7.4 gate-frame terms) | "parity"
    crossing_width: float = 0.5  # σ of the gate-plane proximity weight exp(−(x_g/σ)²) [m]
    margin_start: float = 0.5  # margin term: penalize (|y_g| + |z_g|)/opening above this [1]
    finish_laps: int = 0  # truncate (with success) after this many laps; 0: fly to the time limit
    # The depth observation's camera (observation="depth"): 9 x 16 pixels, 10 m range.
    camera: CameraConfig = CameraConfig(max_range=10.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {self.observation!r}")
        if self.obs_frame != "local":
            raise ValueError(
                "Racing observations are expressed in the target gate's frame; obs_frame does "
                f"not apply (got obs_frame={self.obs_frame!r})"
            )
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        for name in (
            "max_time",
            "opening",
            "start_distance",
            "bound_xy",
            "ceiling",
            "crossing_width",
        ):
            check_positive(self, name)
        if not (isinstance(self.margin_start, (int, float)) and 0 <= self.margin_start < 1):
            raise ValueError(f"margin_start must be in [0, 1), got {self.margin_start!r}")
        laps = self.finish_laps
        if isinstance(laps, bool) or not isinstance(laps, int) or laps < 0:
            raise ValueError(f"finish_laps must be an integer >= 0, got {laps!r}")
        check_range(self, "v_max_range", 1e-3, 1e3)
        if not isinstance(self.random_course, bool):
            raise TypeError(f"random_course must be True or False, got {self.random_course!r}")
        for name in ("gate_pos_jitter", "gate_yaw_jitter_deg"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        gates = figure_eight() if self.gates is None else validate_gate_poses(self.gates)
        object.__setattr__(self, "gates", gates)
        self._check_course_in_bounds(gates)
        if self.camera.has_noise:  # the gate images are rendered noise-free (racing_depth.py)
            raise ValueError(
                "Racing's depth camera has no noise model: camera.noise_std, "
                "camera.noise_std_quadratic and camera.dropout must be 0"
            )

    def _check_course_in_bounds(self, gates: tuple[tuple[float, ...], ...]) -> None:
        """Every gate (with its jitter) and every start point must lie inside the bounds."""
        margin = self.gate_pos_jitter if self.random_course else 0.0
        for i, (x, y, z, yaw) in enumerate(gates):
            d = self.start_distance
            start = (x - d * math.cos(yaw), y - d * math.sin(yaw))
            for what, (px, py) in ((f"gate {i}", (x, y)), (f"the start point of gate {i}", start)):
                if max(abs(px), abs(py)) + margin >= self.bound_xy or z + margin >= self.ceiling:
                    raise ValueError(
                        f"{what} at ({px:.3f}, {py:.3f}, {z:.3f}) m lies outside the "
                        f"arena (|x|, |y| < bound_xy = {self.bound_xy}, z < ceiling = "
                        f"{self.ceiling}" + (f", jitter {margin} m" if margin else "") + ")"
                    )


@dataclass(frozen=True)
class RacingState:
    """Per-episode task state; ``course`` and ``ahead`` hold gate-table fields (scene.gates)."""

    course: Tensor | None  # [N, G, 9] per-env gate table (random_course), else None (shared)
    target: Tensor  # [N, A] long, index of the target gate
    # [N, A, 9, 3] fields of the target gate and the two after it, a view of a [9, 3, N, A]
    # buffer (``fields(ahead)``): every (field, gate) slice is a contiguous [N, A]
    ahead: Tensor
    v_max: Tensor  # [N, A] m/s, speed cap of the target velocity
    n_passed: Tensor  # [N, A] long, gates passed in this episode
    lap_time: Tensor  # [N] s, time of the G-th pass: the first lap (0 = no full lap yet)
    lap_end: Tensor  # [N] s, time of the latest lap's last pass (0 = none yet)
    best_lap: Tensor  # [N] s, shortest lap of the episode so far (0 = no full lap yet)
    mount: Tensor | None = None  # [N, A, 3, 3] camera mount rotation (depth observation)
    depth: Tensor | None = None  # [N, A, H, W] depth image of the current state (depth obs)


def fields(ahead: Tensor) -> Tensor:
    """The ``[9, 3, N, A]`` field-major view of :attr:`RacingState.ahead`."""
    return ahead.permute(2, 3, 0, 1)


# Weights of SPEC.md 7.4: (loss weights of objective="parity", reward weights, reward constant C).
WEIGHTS = {
    "point_mass": (
        {"vel": 0.5, "jerk": 2e-6, "progress": 0.0},
        {"progress": 1.0, "coll": 10.0},
        0.0,
    ),
    "quadrotor": (
        {"vel": 1.0, "jerk": 0.001, "pos": 3.0, "att": 0.1},
        {"jerk": 0.1, "progress": 10.0, "coll": 10.0},
        0.0,
    ),
}
# objective="gates" (SPEC.md 7.4): the parity terms plus the gate-frame ones. ``progress`` pulls
# toward the target's centre, ``margin`` and ``align`` shape the crossing (only near the plane),
# ``handover`` starts the turn toward the next gate before the pass switches the target.
GATE_TERMS = ("margin", "align", "handover")
GATES_LOSS = {
    "point_mass": {
        "vel": 0.5,
        "jerk": 2e-6,
        "progress": 1.0,
        "margin": 2.0,
        "align": 0.5,
        "handover": 0.5,
    },
    "quadrotor": {
        "vel": 1.0,
        "jerk": 0.001,
        "pos": 3.0,
        "att": 0.1,
        "progress": 1.0,
        "margin": 2.0,
        "align": 0.5,
        "handover": 0.5,
    },
}
# rewards.preset="rl": the progress reward of Kaufmann et al. (Nature 2023, Methods), r =
# (d⁻ − d) + 0.02·exp(−10 δ⁴) − λ·jerk − 5·[crash], written as r = −Σ w·term with
# perc = −exp(−10 δ⁴). Their command terms map onto each family's jerk term: the body rate ‖ω‖
# of quads (λ₄ = 2e-4) and the command change ‖u − a'‖² of point masses (λ₅ = 1e-4).
RL_WEIGHTS = {
    "point_mass": {"progress": 1.0, "perc": 0.02, "jerk": 1e-4, "crash": 5.0},
    "quadrotor": {"progress": 1.0, "perc": 0.02, "jerk": 2e-4, "crash": 5.0},
}
PERC_SHARPNESS = 10.0  # λ₃ of the perception term exp(−λ₃ δ⁴), δ in rad

DRONE_RADIUS = 0.1  # m: the depth variant's ground collision is p_z − r_drone < 0
# m/s^2, above |thrust + g| of every model and preset with randomization (largest: 5 g of
# collective with κ_T = 1.25 or m̂/m = 1.25, plus g: 71 m/s²): bounds speed and distance
MAX_ACC = 100.0


class Racing(Task):
    """Single-agent drone racing with any dynamics model (``DiffAero/Racing-v0``)."""

    config_cls = RacingConfig
    render_modes = ("rgb_array",)

    def __init__(
        self,
        config: RacingConfig,
        model: DynamicsModel,
        device: torch.device,
        dtype: torch.dtype,
    ) -> None:
        super().__init__(config, model, device, dtype)
        self.max_time = config.max_time
        self.point_mass = model.family == "point_mass"
        self.loss_weights, self.reward_weights, self.reward_constant = WEIGHTS[model.family]
        self.gate_objective = config.objective == "gates"
        if self.gate_objective:
            self.loss_weights = dict(GATES_LOSS[model.family])
        self.rl_reward = config.rewards.preset == "rl"
        if self.rl_reward:
            self.reward_weights, self.reward_constant = dict(RL_WEIGHTS[model.family]), 0.0
        self.act_dim = model.action_dim
        self.base_course = torch.tensor(config.gates, device=device, dtype=dtype)  # [G, 4]
        self.perception = None
        extra = self.act_dim if config.last_action_in_obs else 0
        self.obs_dim, self.state_dim = 13 + extra, 34
        if config.observation == "depth":
            from diffaero_envs.tasks.racing_depth import GatePerception

            self.perception = GatePerception(
                config.camera,
                self.base_course,
                config.opening,
                config.num_envs,
                config.random_course,
                config.randomize,
                self.point_mass,
                config.compile,
            )
            self.obs_dim = self.perception.state_dim + extra
            self.state_dim = 34 + self.perception.pixels
        self.n_gates = self.base_course.shape[0]
        self.base_table = gate_table(self.base_course[:, :3], self.base_course[:, 3])  # [G, 9]
        self.lookup = ahead_table(self.base_table, 3)  # [9, 3, G]: rows ahead of each target
        self.rows = row_index(self.n_gates, 3, device)  # [3, G]: (t + j) mod G
        self.next_gate = self.rows[1]  # [G]: the gate after each gate
        self.yaw_jitter = math.radians(config.gate_yaw_jitter_deg)

    def make_renderer(self, core: Any, render_mode: str) -> Any:
        """Top-view frames of env 0: gates, target gate and the drone's path."""
        from diffaero_envs.render.racing import RacingRenderer

        return RacingRenderer(core)

    # -- spaces -----------------------------------------------------------------------------
    def _motion_bounds(self) -> tuple[float, float]:
        """Finite bounds on speed and gate distance over one episode (no floor: free fall)."""
        horizon = self.max_steps * self.dt
        speed = MAX_ACC * horizon + 10.0
        extent = np.abs(np.asarray(self.config.gates)[:, :3]).max()
        return speed, 0.5 * MAX_ACC * horizon**2 + 2.0 * extent + 20.0

    def _next_gate_bound(self) -> float:
        """Bound on the next gate's offset ``|R_wg (g_next − g)|``, jitter included."""
        pos = np.asarray(self.config.gates)[:, :3]
        gap = np.linalg.norm(np.roll(pos, -1, axis=0) - pos, axis=-1).max()
        jitter = 2.0 * math.sqrt(3.0) * self.config.gate_pos_jitter
        return float(gap + (jitter if self.config.random_course else 0.0) + 1e-3)

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray] | dict:
        """Bounds: positions, speeds from the episode length; angles ±π; next gate: the course."""
        speed, dist = self._motion_bounds()
        if self.perception is not None:
            extra = self.act_dim if self.config.last_action_in_obs else 0
            return self.perception.bounds(speed, extra)
        pi = math.pi + 1e-3
        nxt = self._next_gate_bound()
        high = np.concatenate(
            [np.full(3, dist), np.full(3, speed), [pi, pi / 2, pi], np.full(3, nxt), [pi]]
            + ([np.ones(self.act_dim)] if self.config.last_action_in_obs else [])
        ).astype(np.float32)
        return -high, high

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the privileged state, from the same motion bounds."""
        speed, dist = self._motion_bounds()
        pi = math.pi + 1e-3
        gate = [np.full(3, dist), np.full(3, speed), [pi, pi / 2, pi]]
        high = np.concatenate([np.full(3, speed), np.ones(4), *gate * 3]).astype(np.float32)
        if self.perception is None:
            return -high, high
        pixels = self.perception.pixels
        return np.concatenate([-high, np.zeros(pixels, np.float32)]), np.concatenate(
            [high, np.ones(pixels, np.float32)]
        )

    # -- episodes ---------------------------------------------------------------------------
    def episode_noise(self, generator: torch.Generator, num_envs: int) -> Tensor:
        """Uniform draws ``[2A (+ 4G) (+ 3A), N]``: target, speed cap (jitter, camera mount)."""
        rows = 2 * self.n_agents + (4 * self.n_gates if self.config.random_course else 0)
        rows += 3 * self.n_agents if self.perception is not None else 0
        shape = (rows, num_envs)
        return torch.rand(shape, generator=generator, device=self.device, dtype=self.dtype)

    def episodes_from_noise(self, u: Tensor) -> tuple[Tensor, RacingState]:
        """Target ``~ U{0..G−1}``, start 1 m before it on its axis, ``v_max ~ U[range]``."""
        num_envs, a, g = u.shape[1], self.n_agents, self.n_gates
        draws = u[: 2 * a].view(2, a, num_envs).transpose(1, 2)  # [2, N, A]
        rest = u[2 * a :]
        course = None
        if self.config.random_course:
            jitter = rest[: 4 * g].view(4, g, num_envs).transpose(1, 2)  # [4, N, G]
            rest = rest[4 * g :]
            pos, yaw = random_course(
                self.base_course, jitter, self.config.gate_pos_jitter, self.yaw_jitter
            )
            course = gate_table(pos, yaw)
        target = (draws[0] * g).long().clamp_max(g - 1)
        lo, hi = self.config.v_max_range
        v_max = lo + (hi - lo) * draws[1]
        state = self.make_state(course, target, v_max)
        gx, gy, gz, c, s = fields(state.ahead)[:5, 0].unbind(0)
        d = self.config.start_distance
        start = stack_last((gx - d * c, gy - d * s, gz))
        if self.perception is not None:  # the first image, at the (level) start pose
            mount = self.perception.mount_from_noise(rest.view(3, a, num_envs).transpose(1, 2))
            level = stack_last((torch.ones_like(gx), *(torch.zeros_like(gx),) * 3))
            depth = self.perception.render(start, level, course, mount)
            state = dataclasses.replace(state, mount=mount, depth=depth)
        return start, state

    def make_state(self, course: Tensor | None, target: Tensor, v_max: Tensor) -> RacingState:
        """A fresh task state (no gate passed) aiming at gate ``target [N, A]``.

        ``course`` is the per-env gate table ``[N, G, 9]`` (random courses) or ``None``.
        """
        zeros = torch.zeros_like(target)
        lap = torch.zeros(target.shape[0], device=v_max.device, dtype=v_max.dtype)
        ahead = self.gates_ahead(course, target)
        return RacingState(course, target, ahead, v_max, zeros, lap, lap, lap)

    def gates_ahead(self, course: Tensor | None, target: Tensor) -> Tensor:
        """:attr:`RacingState.ahead` for target gates ``[N, A]`` (one ``index_select``)."""
        if course is None:
            rows = gates_ahead(self.lookup, target)  # [9, 3, N, A]
        else:  # per-env tables: flat column index env * G + (t + j) mod G
            num_envs, g = course.shape[0], self.n_gates
            env = torch.arange(num_envs, device=target.device).view(num_envs, 1) * g
            flat = course.permute(2, 0, 1).reshape(TABLE_WIDTH, 1, num_envs * g)
            rows = gates_ahead(flat, self.rows[:, target] + env).squeeze(1)
        return rows.permute(2, 3, 0, 1)

    def course_table(self, task_state: RacingState, index: int) -> Tensor:
        """Gate table ``[G, 9]`` of env ``index`` (for rendering)."""
        return self.base_table if task_state.course is None else task_state.course[index]

    def heading(self, state: Any, task_state: RacingState) -> Tensor:
        """Target velocity toward the target gate, for ``align_yaw='target'``."""
        gate = stack_last(fields(task_state.ahead)[:3, 0].unbind(0))
        return target_velocity(state.position, gate, task_state.v_max)

    # -- observations -----------------------------------------------------------------------
    def observe(
        self,
        state: Any,
        task_state: RacingState,
        last_action: Tensor | None,
        cache: Any = None,
    ) -> Tensor | dict[str, Tensor]:
        """The 13-value gate-frame observation of SPEC.md 7.4, ``[N, A, D]``.

        With ``observation="depth"``: the dict of :mod:`~diffaero_envs.tasks.racing_depth`.
        """
        if self.perception is not None:
            return self.perception.observe(state, task_state.depth, last_action)
        row = fields(task_state.ahead)[:, 0].unbind(0)  # 9 x [N, A]: the target gate
        att = attitude_parts(state.quat.detach())
        parts = gate_relative(row, state.position.unbind(-1), state.velocity.unbind(-1), att)
        parts.extend(row[5:9])
        if self.config.last_action_in_obs:
            parts.extend(last_action.unbind(-1))
        # Stacking contiguous components on a leading axis, then one transposing copy, avoids
        # the element-strided writes of stacking on the last axis.
        return torch.stack(parts, dim=0).movedim(0, -1).contiguous()

    def privileged_state(self, state: Any, task_state: RacingState) -> Tensor:
        """``[v, q]`` + ``[pos_g, vel_g, rpy_g]`` of the target gate and the next two (34)."""
        rows = fields(task_state.ahead).unbind(0)  # 9 x [3, N, A]
        quat = state.quat.detach()
        v = state.velocity.unbind(-1)
        att = attitude_parts(quat)
        parts = [
            x.expand_as(rows[0]) for x in gate_relative(rows, state.position.unbind(-1), v, att)
        ]
        parts[6:9] = [x.detach() for x in parts[6:9]]
        gates = [part[j] for j in range(3) for part in parts]  # gate-major
        out = torch.stack([*v, *quat.unbind(-1), *gates], dim=0)  # [34, N, A]
        out = out.movedim(0, -1)[:, 0].contiguous()
        if self.perception is None:
            return out
        return torch.cat([out, task_state.depth[:, 0].flatten(-2)], dim=-1)

    # -- rewards and events -----------------------------------------------------------------
    def terms(self, state: Any, geometry: dict[str, Tensor], collided: Tensor) -> dict[str, Tensor]:
        """Unweighted terms ``[N, A]`` (graph-carrying except ``coll``) of SPEC.md 7.1 / 7.4.

        ``geometry`` holds :meth:`geometry`'s values: ``dist`` ``‖p − g‖`` (graph), ``prev_dist``
        ``‖sg(p⁻) − g‖``, the detached target velocity ``tvel`` and, for ``objective="gates"``,
        the gate-frame offset and velocity, the plane weight and the next gate's distances.
        """
        dist_g = geometry["dist"]
        ebar = state.vel_ema if self.point_mass else state.velocity
        terms = {
            "vel": smooth_l1_of_norm(ebar - geometry["tvel"]),
            "progress": dist_g - geometry["prev_dist"],
            "coll": collided.to(dist_g.dtype),
        }
        if self.point_mass:
            terms["jerk"] = squared_norm(state.command - state.thrust_acc.detach())
        else:
            terms["jerk"] = safe_norm(state.body_rate)
            terms["pos"] = 1.0 - torch.exp(-dist_g)
            roll, pitch, _, _ = attitude_parts(state.quat)
            terms["att"] = roll * roll + pitch * pitch
        if self.gate_objective:
            _, y_g, z_g = geometry["offset_g"]
            weight = geometry["plane_weight"]
            terms["margin"] = margin_term(
                y_g, z_g, weight, self.config.opening, self.config.margin_start
            )
            terms["align"] = align_term(geometry["vel_g"], weight)
            inside = geometry["lateral"] < 1.0
            terms["handover"] = handover_term(
                geometry["next_dist"], geometry["prev_next_dist"], weight * inside
            )
        return terms

    def geometry(self, prev_p: Tensor, state: Any, task_state: RacingState) -> dict[str, Tensor]:
        """Distances and gate-frame quantities of the target gate ``g`` (after the pass update).

        Graph-carrying: ``dist``, ``offset_g`` (``R_wg (p − g)``, 3 x ``[N, A]``), ``vel_g``
        (``R_wg v``), ``next_dist`` (``‖p − g_next‖``); detached: ``prev_dist``,
        ``prev_next_dist`` (from ``p⁻``), ``tvel`` ``[N, A, 3]``, ``plane_weight``
        ``exp(−(x_g/σ)²)`` and ``lateral`` ``(|y_g| + |z_g|)/opening``.
        """
        rows = fields(task_state.ahead)  # [9, 3, N, A]
        gate = stack_last(rows[:3, 0].unbind(0))
        offset = state.position - gate  # graph-carrying, shared by every term
        dist = safe_norm(offset)
        out = {
            "dist": dist,
            "prev_dist": safe_norm(prev_p - gate),
            # toward the gate (SPEC.md 7.1)
            "tvel": capped_velocity(-offset.detach(), dist.detach(), task_state.v_max),
        }
        if self.gate_objective:
            c, s = rows[3, 0], rows[4, 0]
            offset_g = world_to_gate(offset, c, s)
            x_g, y_g, z_g = (x.detach() for x in offset_g)
            nxt = stack_last(rows[:3, 1].unbind(0))
            out.update(
                offset_g=offset_g,
                vel_g=world_to_gate(state.velocity, c, s),
                plane_weight=crossing_weight(x_g, self.config.crossing_width),
                lateral=(y_g.abs() + z_g.abs()) / self.config.opening,
                next_dist=safe_norm(state.position - nxt),
                prev_next_dist=safe_norm(prev_p - nxt),
            )
        return out

    def gate_events(
        self, prev_position: Tensor, position: Tensor, task_state: RacingState
    ) -> tuple[Tensor, Tensor, RacingState]:
        """Pass and collision tests on the target gate (detached positions).

        Returns ``passed``, ``collided`` (``[N, A]`` bool) and the task state after the pass
        update (target, gate rows, pass count; the lap time is set by :meth:`evaluate`).
        """
        gx, gy, gz, c, s = fields(task_state.ahead)[:5, 0].unbind(0)
        qx, qy, _ = prev_position.unbind(-1)
        px, py, pz = position.unbind(-1)
        x_prev = c * (qx - gx) + s * (qy - gy)
        dx, dy = px - gx, py - gy
        x_now = c * dx + s * dy
        crossed = (x_prev < 0) & (x_now > 0)
        inside = (c * dy - s * dx).abs() + (pz - gz).abs() < self.config.opening
        passed = crossed & inside
        target = torch.where(passed, self.next_gate[task_state.target], task_state.target)
        new_state = dataclasses.replace(
            task_state,
            target=target,
            ahead=self.gates_ahead(task_state.course, target),
            n_passed=task_state.n_passed + passed.long(),
        )
        return passed, crossed & ~inside, new_state

    def evaluate(
        self, prev_state: Any, state: Any, task_state: RacingState, step_count: Tensor
    ) -> StepOutcome:
        """Gate events, laps, termination (collision), truncation (time, bounds), both rewards."""
        prev_p = prev_state.position.detach()
        p_det = state.position.detach()
        _, collided, ts = self.gate_events(prev_p, p_det, task_state)  # passes: in ts
        geometry = self.geometry(prev_p, state, ts)

        px, py, pz = p_det.unbind(-1)
        bound = self.config.bound_xy
        out = (torch.maximum(px.abs(), py.abs()) > bound) | (pz > self.config.ceiling)
        if self.perception is not None:  # the ground is solid in the depth variant
            collided = collided | (pz - DRONE_RADIUS < 0)
        ts, laps = self.lap_update(task_state, ts, step_count)
        terminated = collided.any(-1)
        timeout = step_count >= self.max_steps
        out_of_bounds = out.any(-1)
        finished = laps >= self.config.finish_laps if self.config.finish_laps > 0 else timeout
        truncated = (timeout | out_of_bounds | finished) & ~terminated
        # A lap is flown without a collision (one terminates the episode), and a later crash
        # does not undo it: success depends on the first lap only, not on the episode length.
        success = (terminated | truncated) & (laps >= 1)
        if self.perception is not None:
            depth = self.perception.render(p_det, state.quat, ts.course, ts.mount)
            ts = dataclasses.replace(ts, depth=depth)

        terms = self.terms(state, geometry, collided)
        loss = weighted_sum(terms, self.loss_weights)
        detached = {k: v.detach() for k, v in terms.items()}
        if self.rl_reward:
            to_gate = stack_last(fields(ts.ahead)[:3, 0].unbind(0)) - p_det
            detached["perc"] = perception_term(state.quat.detach(), to_gate)
            detached["crash"] = (collided | out).to(loss.dtype)
        reward = self.reward_constant - weighted_sum(detached, self.reward_weights)
        return StepOutcome.of(
            (loss, reward, terms, detached),
            (terminated, truncated, success),
            ts,
            episode_stats={
                "n_passed_gates": ts.n_passed.sum(-1),
                "laps": laps,
                "lap_time": ts.lap_time,
                "best_lap_time": ts.best_lap,
            },
        )

    def lap_update(
        self, before: RacingState, after: RacingState, step_count: Tensor
    ) -> tuple[RacingState, Tensor]:
        """Lap times after this step's passes, and the completed laps ``[N]`` (long).

        A lap is ``G`` consecutive passes (the target only advances on a pass, so they are in
        track order); lap ``k`` ends at the ``kG``-th pass and lasts from the end of lap
        ``k − 1`` (the episode start for the first).
        """
        g = self.n_gates
        laps = (after.n_passed // g).amin(-1)
        done = laps > (before.n_passed // g).amin(-1)
        now = step_count.to(self.dtype) * self.dt
        duration = now - after.lap_end
        best = torch.where(after.best_lap > 0, torch.minimum(after.best_lap, duration), duration)
        new_state = dataclasses.replace(
            after,
            lap_time=torch.where(done & (after.lap_time <= 0), now, after.lap_time),
            lap_end=torch.where(done, now, after.lap_end),
            best_lap=torch.where(done, best, after.best_lap),
        )
        return new_state, laps


def crossing_weight(x_g: Tensor, width: float) -> Tensor:
    """``exp(−(x_g/σ)²)``: 1 on the gate's plane, ``e⁻¹`` at ``|x_g| = σ`` (SPEC.md 7.4)."""
    return torch.exp(-((x_g / width) ** 2))


def margin_term(y_g: Tensor, z_g: Tensor, weight: Tensor, opening: float, start: float) -> Tensor:
    """Gate-frame collision margin ``w·max(m − m₀, 0)²``, ``m = (|y_g| + |z_g|)/opening``.

    ``m = 1`` is the edge of the diamond opening; the term grows from ``m₀`` (``start``) on,
    near the plane (``weight``), and its gradient points the lateral offset back to the centre.
    """
    m = (y_g.abs() + z_g.abs()) / opening
    excess = (m - start).clamp_min(0.0)
    return weight * excess * excess


def align_term(vel_g: tuple[Tensor, Tensor, Tensor], weight: Tensor) -> Tensor:
    """Crossing alignment ``w·(‖v‖ − v_x)``: the speed not along the gate's normal (``≥ 0``)."""
    vx, vy, vz = vel_g
    speed = (vx * vx + vy * vy + vz * vz).clamp_min(NORM_EPS_SQ).sqrt()
    return weight * (speed - vx)


def handover_term(next_dist: Tensor, prev_next_dist: Tensor, weight: Tensor) -> Tensor:
    """Hand-over ``w·(‖p − g_next‖ − ‖sg(p⁻) − g_next‖)``: progress to the gate after the target.

    Active near the target's plane and inside its opening (``weight``), so the turn toward the
    next gate starts before the pass switches the target.
    """
    return weight * (next_dist - prev_next_dist)


def perception_term(quat: Tensor, to_gate: Tensor) -> Tensor:
    """``−exp(−10 δ⁴)``, δ the angle between the body x axis and ``to_gate`` (detached).

    Kaufmann et al.'s perception reward, as a penalty term (−1 with the gate dead ahead).
    """
    w, x, y, z = quat.unbind(-1)
    axis = stack_last((1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)))
    cos = (axis * to_gate).sum(-1) / safe_norm(to_gate)
    delta = torch.acos(cos.clamp(-1.0, 1.0))
    return -torch.exp(-PERC_SHARPNESS * delta**4)
