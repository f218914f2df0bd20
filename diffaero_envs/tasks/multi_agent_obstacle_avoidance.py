"""Multi-agent Obstacle Avoidance (SPEC.md 7.5): a formation flies through an obstacle scene.

``DiffAero/MultiAgentObstacleAvoidance-v0`` (``gym.make_vec`` with ``[N, n, ...]`` tensors, or
:func:`diffaero_envs.parallel_env` for PettingZoo). The scene, sensors, reward terms and
weights are those of :class:`~diffaero_envs.tasks.obstacle_avoidance.ObstacleAvoidance`; this
module adds the formation (starts and targets on a regular n-gon around a centre start and
target), inter-agent collisions, the other drones as spheres of radius ``r_drone`` in every
agent's sensor and avoidance term, per-agent observations and the global state.

How the other drones enter the sensors: the task wraps its sensor's ray caster in a
:class:`DroneAwareCaster`, which casts the obstacle scene as before and a second, per-view
scene that holds only the *other* drones of that world (each view excludes its own drone),
and keeps the nearer hit per ray. The sensor's own pipeline (mount, depth mode, noise,
normalization) then runs on the combined distances, so every sensor option works unchanged.
The relative-position sensor and the OA shaping term see the other drones as spheres through
:func:`drone_offsets`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.config import check_positive, merge_sub_configs
from diffaero_envs.dynamics.base import DynamicsModel
from diffaero_envs.math.rotations import rotate_z_cs, stack_last
from diffaero_envs.scene.obstacles import (
    Scene,
    SceneSpec,
    hash_uniform,
    sample_scene,
    sample_target,
    scene_noise_from_key,
    start_from_noise,
)
from diffaero_envs.sensors.relpos import RelposConfig, relative_positions
from diffaero_envs.tasks.base import safe_norm
from diffaero_envs.tasks.obstacle_avoidance import (
    VEL_BOUND,
    ObstacleAvoidance,
    ObstacleAvoidanceConfig,
    ObstacleAvoidanceState,
    StartRows,
)

POS_BOUND = 1e4  # finite observation bound for relative positions [m]


@dataclass(frozen=True)
class MultiAgentObstacleAvoidanceConfig(ObstacleAvoidanceConfig):
    """Multi-agent Obstacle Avoidance options (SPEC.md 7.5); OA options on the parent class.

    ``relpos.k`` may count the other drones too: it lies in ``[1, M + n − 1]`` (default all).
    """

    n_agents: int = 4  # drones per world (>= 2)
    collision_radius: float = 0.3  # agents i, j collide when ‖p_i − p_j‖ < this [m]
    formation_edge: float = 1.2  # edge of the regular n-gon of starts and targets [m]

    def __post_init__(self) -> None:
        merge_sub_configs(self)  # relpos may still be a dict
        relpos = self.relpos  # the parent bounds relpos.k by M; here the other drones count too
        object.__setattr__(self, "relpos", RelposConfig())
        super().__post_init__()
        object.__setattr__(self, "relpos", relpos)
        k = relpos.k
        n = self.n_agents
        if isinstance(n, bool) or not isinstance(n, int):
            raise TypeError(f"n_agents must be an integer >= 2, got {n!r}")
        if n < 2:
            raise ValueError(
                f"n_agents must be >= 2 for a multi-agent task, got {n}; use "
                "DiffAero/ObstacleAvoidance-v0 for a single drone"
            )
        check_positive(self, "collision_radius")
        check_positive(self, "formation_edge")
        if self.formation_edge <= self.collision_radius:
            raise ValueError(
                f"formation_edge ({self.formation_edge} m) must exceed collision_radius "
                f"({self.collision_radius} m), or the agents collide at the start"
            )
        spec = self.scene_spec()
        room = spec.half_size[0] - 0.5 - self.formation_radius
        if room <= 0.0:
            raise ValueError(
                f"the formation of {n} agents with edge {self.formation_edge} m has radius "
                f"{self.formation_radius:.3f} m and does not fit in the scene (half size "
                f"{spec.half_size[0]} m); use fewer agents or a smaller formation_edge"
            )
        limit = spec.n_obstacles + n - 1
        if k is not None and k > limit:
            raise ValueError(
                f"relpos.k must be in [1, {limit}] (the obstacles of this scene and the "
                f"other drones), got {k}"
            )

    @property
    def formation_radius(self) -> float:
        """Circumradius of the formation polygon: ``edge / (2 sin(π / n))`` [m]."""
        return self.formation_edge / (2.0 * math.sin(math.pi / self.n_agents))


# ----------------------------------------------------------------------------------------------
# agents of one world: pairs, others, formation
# ----------------------------------------------------------------------------------------------
class AgentPairs:
    """Construction-time index tables of the ``n`` agents of a world.

    ``others[i]`` lists the agents ``j ≠ i`` in increasing order (``[n, n − 1]``); the pair
    tables give every pair ``i < j`` once for the inter-agent collision test.
    """

    def __init__(self, n: int, radius: float, device: torch.device, dtype: torch.dtype) -> None:
        self.n = n
        rows = [[j for j in range(n) if j != i] for i in range(n)]  # once, at construction
        self.others = torch.tensor(rows, device=device, dtype=torch.long)
        self.pair_i, self.pair_j = torch.triu_indices(n, n, 1, device=device)
        incidence = torch.zeros(self.pair_i.numel(), n, device=device, dtype=dtype)
        index = torch.arange(self.pair_i.numel(), device=device)
        incidence[index, self.pair_i] = 1.0
        incidence[index, self.pair_j] = 1.0
        self.incidence = incidence  # pair -> its two agents
        self.radius_sq = radius * radius

    def gather_others(self, x: Tensor) -> Tensor:
        """``x_j`` for ``j ≠ i``: ``[N, n, ...]`` -> ``[N, n, n − 1, ...]``."""
        return x[:, self.others]

    def relative(self, x: Tensor) -> Tensor:
        """``x_j − x_i`` for ``j ≠ i`` (increasing j), ``[N, n, n − 1, k]``."""
        return self.gather_others(x) - x.unsqueeze(2)

    def collisions(self, position: Tensor) -> Tensor:
        """Agent i collided: ``min_{j≠i} ‖p_j − p_i‖ < radius``, ``[N, n]`` bool (detached)."""
        p = position.detach().movedim(-1, 0)  # [3, N, n]
        d = p.index_select(2, self.pair_i) - p.index_select(2, self.pair_j)  # [3, N, pairs]
        close = (d * d).sum(0) < self.radius_sq  # [N, pairs]
        return (close.to(self.incidence.dtype) @ self.incidence) > 0


def formation_offsets(phase: Tensor, u: Tensor, radius: float) -> Tensor:
    """Vertex offsets ``[N, n, 3]`` of the n-gon: angle ``2πk/n + φ``, ``φ = u·2π/n``.

    ``phase`` is ``2πk/n`` ``[n]`` and ``u`` ``[N]`` uniforms; the polygon lies in z = 0.
    """
    n = phase.shape[0]
    angle = phase + u.unsqueeze(-1) * (2.0 * math.pi / n)  # [N, n]
    x, y = radius * torch.cos(angle), radius * torch.sin(angle)
    return stack_last((x, y, torch.zeros_like(x)))


def drone_offsets(pairs: AgentPairs, position: Tensor, radius: float) -> tuple[Tensor, Tensor]:
    """Nearest point − p on every other drone's sphere ``[N, n, n − 1, 3]`` and the distances.

    The other drone j is a sphere of ``radius`` around ``p_j``: the offset is
    ``d (1 − r/‖d‖)`` with ``d = p_j − p_i`` (0 inside). Detached, like all geometry.
    """
    with torch.no_grad():
        d = pairs.relative(position.detach())
        norm = safe_norm(d)
        scale = (1.0 - radius / norm).clamp_min(0.0)
        return d * scale.unsqueeze(-1), (norm - radius).clamp_min(0.0)


# ----------------------------------------------------------------------------------------------
# ray casting with the other drones
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneWithDrones:
    """An obstacle scene plus every drone's position, for :class:`DroneAwareCaster`."""

    obstacles: Scene
    drones: Tensor  # [N, n, 3] m, world, detached


class DroneAwareCaster:
    """A ray caster that also sees the other drones of each world as spheres.

    Wraps a :class:`~diffaero_envs.sensors.raycast.RayCaster`: ``cast`` takes a
    :class:`SceneWithDrones`, casts the obstacles as the wrapped caster does and, for every
    view (world x agent), a scene of the ``n − 1`` other drones (radius ``radius``); the nearer
    hit wins per ray. The second cast uses the wrapped caster too (same rays, culling and
    strategy) on a sphere-only scene of ``N·n`` rows.
    """

    def __init__(self, inner: Any, radius: float, pairs: AgentPairs) -> None:
        self.inner = inner
        self.pattern = inner.pattern
        self.radius = radius
        self.pairs = pairs
        self._constant: dict[tuple, dict[str, Tensor]] = {}

    def cast(self, scene: SceneWithDrones, origin: Tensor, rot: Tensor, cap: bool = True) -> Tensor:
        """Distances ``[N, n, H, W]`` of every ray to the nearest obstacle or other drone."""
        t = self.inner.cast(scene.obstacles, origin, rot, cap)
        n, a = origin.shape[:2]
        drones = self.drone_scene(scene.drones)
        view_origin = origin.reshape(n * a, 1, 3)
        view_rot = rot.reshape(n * a, 1, 3, 3)
        t_drones = self.inner.cast(drones, view_origin, view_rot, cap)
        return torch.minimum(t, t_drones.view_as(t))

    def drone_scene(self, position: Tensor) -> Scene:
        """One scene row per view: the other drones of its world as spheres (no planes)."""
        n, a = position.shape[:2]
        centre = self.pairs.gather_others(position.detach()).reshape(n * a, a - 1, 3)
        c = self._constants(n * a, a - 1, centre)
        return Scene(
            sphere_center=centre,
            sphere_radius=c["radius"],
            sphere_enabled=c["on"],
            box_center=c["empty3"],
            box_half=c["empty3"],
            box_rot=c["empty33"],
            box_enabled=c["off"],
            cyl_center=c["empty3"],
            cyl_radius=c["empty"],
            cyl_half_height=c["empty"],
            cyl_enabled=c["off"],
            ground_z=c["ground"],
            ceiling_z=c["ceiling"],
            cull_center=centre,
            cull_axis=c["axis"],
            cull_radius=c["radius"],
        )

    def _constants(self, views: int, others: int, like: Tensor) -> dict[str, Tensor]:
        """The constant fields of :meth:`drone_scene`: one cached row expanded to ``views``.

        (``views`` varies with the number of reset rows; one entry per size would grow.)
        """
        key = (others, like.device, like.dtype)
        if key not in self._constant:
            kw = {"device": like.device, "dtype": like.dtype}
            flag = {"device": like.device, "dtype": torch.bool}
            self._constant[key] = {
                "radius": torch.full((1, others), self.radius, **kw),
                "on": torch.ones(1, others, **flag),
                "off": torch.zeros(1, 0, **flag),
                "empty": torch.zeros(1, 0, **kw),
                "empty3": torch.zeros(1, 0, 3, **kw),
                "empty33": torch.zeros(1, 0, 3, 3, **kw),
                "ground": torch.full((1,), -math.inf, **kw),
                "ceiling": torch.full((1,), math.inf, **kw),
                "axis": torch.zeros(1, others, 3, **kw),
            }
        return {k: v.expand(views, *v.shape[1:]) for k, v in self._constant[key].items()}


# ----------------------------------------------------------------------------------------------
# episodes: the formation in the OA scene
# ----------------------------------------------------------------------------------------------
def formation_centres(
    spec: SceneSpec, draws: Tensor, randomize: bool, radius: float, with_target: bool
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Half size L ``[N]``, centre start ``[N, 3]`` and centre target ``[N, 3]`` from draws.

    As SPEC.md 7.3 with the xy ranges shrunk by the formation radius R: the start and the
    target lattice of the full box are scaled by ``(L − 0.5 − R)/(L − 0.5)`` in x and y, so the
    start is uniform over the shrunk box and every vertex of the formation stays in the full
    one. The target (the expensive part) is ``None`` unless ``with_target``.
    """
    L, start = start_from_noise(spec, draws, randomize)
    s = (L - 0.5 - radius) / (L - 0.5)
    scale = stack_last((s, s, torch.ones_like(s)))  # [N, 3]
    target = None
    if with_target:
        target = sample_target(spec, L, start, draws[1]) * scale
    return L, start * scale, target


# ----------------------------------------------------------------------------------------------
# the task
# ----------------------------------------------------------------------------------------------
class MultiAgentObstacleAvoidance(ObstacleAvoidance):
    """Multi-agent Obstacle Avoidance (``DiffAero/MultiAgentObstacleAvoidance-v0``, SPEC.md 7.5).

    Description:
        ``n_agents`` drones per world fly in formation from a start to a far target through
        the Obstacle Avoidance scene (``scene={"preset": "outdoor"}`` default, ``"room"``,
        ``"outdoor_mixed"``), avoiding obstacles, the ground (and ceiling) and each other.
        Every dynamics model and sensor works; each agent has its own sensor, and the other
        drones are visible to it as spheres of radius ``r_drone``.

    Observation (per agent i): ``{"state": [D], "perception": ...}`` with ``state`` =

        =============================  =======  ========================================  ====
        block                          size     meaning                                   grad
        =============================  =======  ========================================  ====
        own OA state                   9 | 10   target velocity, ``z_B`` or ``q``, v       as OA
                                                (SPEC.md 7.3; + last action if enabled)
        per other agent j (increasing  6(n−1)   ``Rz_iᵀ(p_j − p_i)`` [m], then             yes
        j ≠ i)                                  ``Rz_iᵀ(v_j − v_i)`` [m/s] (world frame
                                                for ``obs_frame="world"``)
        =============================  =======  ========================================  ====

        ``imu_in_obs`` appends the IMU after these. ``perception`` is agent i's depth image
        ``[1, H, W]``, LiDAR image ``[1, 5, 36]`` or the K nearest of the M obstacles and the
        n − 1 other drones ``[K, 3]`` (relpos, default K = M + n − 1); no gradient.

    Global state (``16 n + 3 M n``, ``info["state"]``, ``state()``): per agent
        ``[p (3, detached), q (4, detached), v (3), a_total | ω (3), p* (3)]``, then per agent
        the nearest-point vectors of the M obstacles (3M, world, detached).

    Action: per agent, the dynamics model's normalized action; the env takes ``[N, n, A]``.

    Starting state: a centre start and centre target as in Obstacle Avoidance with the xy
    ranges shrunk by the formation radius R = ``formation_edge / (2 sin(π/n))``; agent k starts
    and ends at centre + vertex k of the n-gon (edge 1.2 m, angle ``2πk/n + φ``,
    ``φ ~ U[0, 2π/n)``, the same for start and target), hovering. Obstacles lie along the
    centre line; the push rule uses the nearest of all starts/targets and obstacles within
    the scene's clearance of any start or target are disabled. One speed cap per world.

    Reward terms (per agent ``[N, n]``): the OA terms with the single-agent OA weights; the
    ``oa`` shaping also treats the other drones as spheres; ``coll`` = obstacle, ground,
    ceiling or inter-agent collision (``‖p_i − p_j‖ < collision_radius``, 0.3 m).
    ``info["team_reward"]`` and ``info["team_diff_reward"]`` sum over agents.

    Episode end (all agents together): terminated on any collision; truncated at the time
    limit, ``wait_before_truncate`` after every agent reached its own target, or when any
    agent leaves the bounds; success = all arrived ∧ truncated.

    Arguments (:class:`MultiAgentObstacleAvoidanceConfig`, plus every OA option):
        ``n_agents`` (4), ``collision_radius`` (0.3 m), ``formation_edge`` (1.2 m).

    Gradient notes: geometry, perception and ``coll`` are detached; each agent's
    ``diff_reward`` depends on its own earlier actions only.

    Version history: v0 — first release.
    """

    config_cls = MultiAgentObstacleAvoidanceConfig
    multi_agent = True
    pettingzoo_name = "obstacle_avoidance_v0"

    def __init__(
        self,
        config: MultiAgentObstacleAvoidanceConfig,
        model: DynamicsModel,
        device: torch.device,
        dtype: torch.dtype,
    ) -> None:
        super().__init__(config, model, device, dtype)
        n = self.n_agents = int(config.n_agents)
        self.pairs = AgentPairs(n, config.collision_radius, device, dtype)
        self.formation_radius = config.formation_radius
        self._phase = torch.arange(n, device=device, dtype=dtype) * (2.0 * math.pi / n)
        if self.sensor is not None:  # the other drones appear in every sensor image
            self.sensor.caster = DroneAwareCaster(self.sensor.caster, self.r_drone, self.pairs)
        else:
            self.relpos_k = config.relpos.k or self.n_obstacles + n - 1
            self.perception_shape = (self.relpos_k, 3)
        self.obs_dim = self.state_width + 6 * (n - 1)
        self.state_dim = 16 * n + (3 * self.n_obstacles + int(self.sorted_privileged)) * n
        self._placeholder = self._placeholder_row()  # with n agents

    # -- spaces ---------------------------------------------------------------------------
    def observation_bounds(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """OA bounds, then ±1e4 m and ±2e3 m/s for every other agent's relative block."""
        bounds = super().observation_bounds()
        low, high = bounds["state"]
        per_other = np.concatenate([np.full(3, POS_BOUND), np.full(3, 2.0 * VEL_BOUND)])
        extra = np.tile(per_other, self.n_agents - 1).astype(np.float32)
        state = (np.concatenate([low, -extra]), np.concatenate([high, extra]))
        return {**bounds, "state": state}

    # -- episodes -------------------------------------------------------------------------
    def _extra_draws(self, keys: Tensor) -> Tensor:
        """Per-episode draws past the scene's: speed cap, φ, 3 mount angles per agent."""
        first = self.spec.n_uniform + 2 * self.spec.n_random
        return hash_uniform(keys, 2 + 3 * self.n_agents, self.dtype, first)

    def episode_starts(self, keys: Tensor) -> StartRows:
        """Agent starts ``[N, n, 3]`` (centre + vertex), speed cap and sensor mounts.

        Target and obstacles are built for the reset rows only, in :meth:`after_reset`.
        """
        n, a = keys.shape[0], self.n_agents
        head = hash_uniform(keys, 5, self.dtype)  # L, target pick, start (SPEC.md 7.3 rows)
        half, centre, _ = formation_centres(
            self.spec, head, self.config.randomize, self.formation_radius, False
        )
        extra = self._extra_draws(keys)
        lo, hi = self.v_max_range
        v_max = (lo + (hi - lo) * extra[0]).unsqueeze(-1).expand(n, a).contiguous()
        start = centre.unsqueeze(1) + formation_offsets(
            self._phase, extra[1], self.formation_radius
        )
        return self.start_rows(keys, start, half, v_max, extra[2:].view(3, a, n).transpose(1, 2))

    def episode(self, keys: Tensor) -> tuple[Tensor, Tensor, Scene]:
        """Agent starts, agent targets ``[R, n, 3]`` and the scene of episodes with ``keys``."""
        draws = scene_noise_from_key(self.spec, keys, self.dtype)
        half, centre, target_c = formation_centres(
            self.spec, draws, self.config.randomize, self.formation_radius, True
        )
        offsets = formation_offsets(self._phase, self._extra_draws(keys)[1], self.formation_radius)
        starts = centre.unsqueeze(1) + offsets
        targets = target_c.unsqueeze(1) + offsets
        ends = torch.cat((starts, targets), dim=1)
        scene = sample_scene(self.spec, draws, half, centre, target_c, ends)
        return starts, targets, scene

    # -- geometry and sensors -------------------------------------------------------------
    def render(
        self, scene: Scene, position: Tensor, quat: Tensor, mount: Tensor, noise: Tensor | None
    ) -> Tensor:
        """Sensor images ``[N, n, H, W]``: the obstacles and the other drones."""
        with_drones = SceneWithDrones(scene, position.detach())
        return super().render(with_drones, position, quat, mount, noise)

    def perception(self, state: Any, task_state: ObstacleAvoidanceState) -> Tensor:
        """Images ``[N, n, 1, H, W]``, or relpos over the obstacles and other drones."""
        if self.sensor is not None:
            return task_state.perception.unsqueeze(2)
        d_near, d_dist = drone_offsets(self.pairs, state.position, self.r_drone)
        nearest = torch.cat((task_state.nearest, d_near), dim=2)
        dist = torch.cat((task_state.dist, d_dist), dim=2)
        return relative_positions(nearest, dist, state.yaw_cos_sin(), self.relpos_k)

    # -- observations ---------------------------------------------------------------------
    def observe(
        self,
        state: Any,
        task_state: ObstacleAvoidanceState,
        last_action: Tensor | None,
        cache: Any = None,
    ) -> dict[str, Tensor]:
        """Per-agent ``{"state": [N, n, D], "perception": ...}`` (SPEC.md 7.5)."""
        own = super().observe(state, task_state, last_action, cache)
        rel_p = self.pairs.relative(state.position)  # [N, n, n − 1, 3], graph-carrying
        rel_v = self.pairs.relative(state.velocity)
        if self.local:
            c, s = (x.unsqueeze(-1) for x in state.yaw_cos_sin())
            rel_p, rel_v = rotate_z_cs(c, -s, rel_p), rotate_z_cs(c, -s, rel_v)
        rel = torch.cat((rel_p, rel_v), dim=-1).flatten(2)  # per other agent: p, then v
        return {**own, "state": torch.cat((own["state"], rel), dim=-1)}

    def privileged_state(self, state: Any, task_state: ObstacleAvoidanceState) -> Tensor:
        """Global state ``[N, 16 n + 3 M n]`` (SPEC.md 7.5; ``"sorted"`` layout: + n)."""
        num_envs = state.position.shape[0]
        last = state.acc_total if self.point_mass else state.body_rate
        parts = (self.privileged_position(state), state.quat.detach(), state.velocity, last)
        agents = torch.cat((*parts, task_state.target), dim=-1).reshape(num_envs, -1)
        obstacles = self.privileged_obstacles(state, task_state).reshape(num_envs, -1)
        return torch.cat((agents, obstacles), dim=-1)

    # -- rewards and events ---------------------------------------------------------------
    def collisions(self, position: Tensor) -> Tensor:
        """Inter-agent collisions ``[N, n]`` bool (``‖p_i − p_j‖ < collision_radius``)."""
        return self.pairs.collisions(position)

    def other_drones(self, position: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The other drones as spheres of radius ``r_drone``, and the inter-agent collisions.

        See :meth:`ObstacleAvoidance.other_drones`; the spheres count in ``oa`` (SPEC.md 7.5).
        """
        d_near, d_dist = drone_offsets(self.pairs, position, self.r_drone)
        return d_near, d_dist, self.collisions(position)  # detached there
