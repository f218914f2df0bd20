"""Position Control (SPEC.md 7.2): fly to the origin from a random start and hover there."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.config import check_positive, check_range
from diffaero_envs.math.rotations import (
    quat_to_euler_zyx,
    soa_zeros,
    stack_last,
)
from diffaero_envs.tasks.base import (
    StepOutcome,
    Task,
    capped_velocity,
    cat_last,
    own_state_layout,
    own_state_observation,
    safe_norm,
    smooth_l1_of_norm,
    squared_norm,
    target_velocity,
    weighted_sum,
)
from diffaero_envs.tasks.config import EnvConfig


@dataclass(frozen=True)
class PositionControlConfig(EnvConfig):
    """Position Control options; the shared options are documented on :class:`EnvConfig`."""

    half_size: float = 10.0  # L [m]: start box [-L+0.5, L-0.5]^3, terminate beyond |p_k| > L
    max_time: float = 20.0  # episode time limit [s] (600 steps at dt = 1/30)
    v_max_range: tuple[float, float] = (5.0, 10.0)  # per-episode speed cap of target_vel [m/s]
    arrive_radius: float = 0.5  # arrival when ‖p − p*‖ < this [m]
    wait_before_truncate: float = 5.0  # truncate this long after the first arrival [s]

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "half_size")
        if self.half_size <= 0.5:
            raise ValueError(
                f"half_size must be > 0.5 m (starts lie in ±(L − 0.5)), got {self.half_size}"
            )
        check_positive(self, "max_time")
        check_range(self, "v_max_range", 1e-3, 1e3)
        check_positive(self, "arrive_radius")
        check_positive(self, "wait_before_truncate")


@dataclass(frozen=True)
class PositionControlState:
    """Per-episode task state."""

    target: Tensor  # [N, A, 3] m, world
    v_max: Tensor  # [N, A] m/s, speed cap of the target velocity
    arrive_time: Tensor  # [N] s, time of the first arrival (0 = not yet)


# Weights of SPEC.md 7.2: (loss weights, reward weights, reward constant C).
WEIGHTS = {
    "point_mass": (
        {"vel": 1.0, "jerk": 0.01, "pos": 0.1},
        {"vel": 0.5, "jerk": 0.01, "pos": 0.1},
        1.0,
    ),
    "quadrotor": (
        {"vel": 1.0, "jerk": 0.001, "pos": 3.0, "att": 0.1},
        {"vel": 1.0, "jerk": 0.001, "pos": 3.0, "att": 0.1},
        1.0,
    ),
}

# rewards.preset="rl" (for PPO & co.; SPEC.md 7.2): per family (weights, C, arrival bonus) of
# r = C·exp(−Σ_k w_k·term_k) + bonus·[arrived]: positive and bounded every step, so leaving the
# box early (termination) forfeits reward instead of saving penalties, and hovering inside the
# arrival radius is worth twice a step anywhere else.
RL_REWARD = {
    "point_mass": ({"vel": 0.5, "jerk": 0.01, "pos": 0.5}, 1.0, 1.0),
    "quadrotor": ({"vel": 0.5, "jerk": 0.001, "pos": 1.0, "att": 0.1}, 1.0, 1.0),
}

VEL_BOUND = 1e3  # finite observation bound for velocities [m/s]


class PositionControl(Task):
    """Single-agent Position Control with any dynamics model (``DiffAero/PositionControl-v0``).

    Reward presets (``info["diff_reward"]`` = −loss is the same for both):

    * ``"default"``: ``C − Σ_k wᴿ_k·term_k`` with the weights of SPEC.md 7.2 (the original's
      shaped reward; the SHA2C critic trains on it). Far from the target it is negative, so an
      RL agent that maximizes it learns to leave the box early (termination is free).
    * ``"rl"`` (for PPO and other model-free learners): ``C·exp(−Σ_k w_k·term_k) +
      b·[‖p − p*‖ < arrive_radius]``, point mass ``w = (vel 0.5, jerk 0.01, pos 0.5)``, quads
      ``(vel 0.5, jerk 0.001, pos 1, att 0.1)``, ``C = b = 1`` (:data:`RL_REWARD`). Every step is
      worth ``(0, 2]``, so termination forfeits reward and hovering inside the arrival radius
      pays double; ``info["reward_terms"]`` gains the ``arrive`` term (``1 − [arrived]``).
    """

    config_cls = PositionControlConfig
    render_modes = ("rgb_array",)

    def __init__(self, config: PositionControlConfig, model, device, dtype) -> None:
        super().__init__(config, model, device, dtype)
        self.max_time = config.max_time
        self.point_mass = model.family == "point_mass"
        self.local = config.obs_frame == "local"
        self.loss_weights, self.reward_weights, self.reward_constant = WEIGHTS[model.family]
        self.rl_reward = RL_REWARD[model.family] if config.rewards.preset == "rl" else None
        base = sum(e[1] for e in own_state_layout(self.local, self.point_mass))  # 9 | 10
        self.act_dim = model.action_dim
        self.obs_dim = base + (self.act_dim if config.last_action_in_obs else 0)
        self.state_dim = 13

    def make_renderer(self, core, render_mode: str):
        """A chase-camera renderer (``render_mode="rgb_array"``): drone, target, box floor."""
        from diffaero_envs.render.frames import ChaseCamera, open_sky

        return ChaseCamera(core, scene=open_sky(-float(self.config.half_size)), r_drone=0.15)

    # -- spaces -----------------------------------------------------------------------------
    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds: target velocity ±v_max, unit vectors/quaternions ±1, velocities ±1e3 m/s."""
        vmax = float(self.config.v_max_range[1])
        middle = 3 if (self.point_mass and self.local) else 4
        high = np.concatenate(
            [np.full(3, vmax), np.ones(middle), np.full(3, VEL_BOUND)]
            + ([np.ones(self.act_dim)] if self.config.last_action_in_obs else [])
        ).astype(np.float32)
        return -high, high

    # -- episodes ---------------------------------------------------------------------------
    def episode_noise(self, generator: torch.Generator, num_envs: int) -> Tensor:
        """Uniform draws ``[4, N, A]``: start position (3) and speed cap (1)."""
        shape = (4, num_envs, self.n_agents)
        return torch.rand(shape, generator=generator, device=self.device, dtype=self.dtype)

    def episodes_from_noise(self, u: Tensor) -> tuple[Tensor, PositionControlState]:
        """Start ``p ~ U[−L+0.5, L−0.5]³``, target at the origin, ``v_max ~ U[range]``."""
        num_envs = u.shape[1]
        kw = {"device": u.device, "dtype": u.dtype}
        span = self.config.half_size - 0.5
        start = (2.0 * span) * u[:3].movedim(0, -1) - span
        lo, hi = self.config.v_max_range
        v_max = lo + (hi - lo) * u[3]
        target = soa_zeros((num_envs, self.n_agents), 3, **kw)
        arrive = torch.zeros(num_envs, **kw)
        return start, PositionControlState(target, v_max, arrive)

    def heading(self, state, task_state: PositionControlState) -> Tensor:
        """Target velocity, for ``align_yaw='target'``."""
        return target_velocity(state.position, task_state.target, task_state.v_max)

    # -- observations -----------------------------------------------------------------------
    def observe(
        self, state, task_state: PositionControlState, last_action: Tensor | None, cache=None
    ) -> Tensor:
        """The observation table of SPEC.md 7.2, ``[N, A, D]``."""
        if cache is None:
            tvel = target_velocity(state.position, task_state.target, task_state.v_max)
        else:
            tvel = cache["target_vel"]
        last = last_action if self.config.last_action_in_obs else None
        return own_state_observation(state, tvel, last, self.local, self.point_mass)

    def privileged_state(self, state, task_state: PositionControlState) -> Tensor:
        """``[p* − p, q, v, a_total | ω]`` (13); p and q detached (SPEC.md 7.2)."""
        rel = (task_state.target - state.position).detach()
        last = state.acc_total if self.point_mass else state.body_rate
        out = cat_last([rel, state.quat.detach(), state.velocity, last])
        return out[:, 0]

    # -- rewards and events -----------------------------------------------------------------
    def terms(
        self, state, task_state: PositionControlState, dist: Tensor, tvel: Tensor
    ) -> dict[str, Tensor]:
        """Unweighted loss terms ``[N, A]`` (graph-carrying) of SPEC.md 7.1.

        ``dist`` is ``‖p − p*‖`` (graph-carrying) and ``tvel`` the target velocity (detached).
        """
        ebar = state.vel_ema if self.point_mass else state.velocity
        terms = {"vel": smooth_l1_of_norm(ebar - tvel), "pos": 1.0 - torch.exp(-dist)}
        if self.point_mass:
            terms["jerk"] = squared_norm(state.command - state.thrust_acc.detach())
        else:
            terms["jerk"] = safe_norm(state.body_rate)
            rpy = quat_to_euler_zyx(state.quat)
            roll, pitch, _ = rpy.unbind(-1)
            terms["att"] = roll * roll + pitch * pitch
        return terms

    def geometry(
        self, state, task_state: PositionControlState
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(‖p − p*‖ with graph, detached, target velocity, out of the box [N, A])``."""
        offset = state.position - task_state.target  # graph-carrying, shared by every term
        dist_g = safe_norm(offset)
        dist = dist_g.detach()
        tvel = capped_velocity(-offset.detach(), dist, task_state.v_max)  # SPEC.md 7.1
        px, py, pz = state.position.detach().abs().unbind(-1)
        out_of_box = torch.maximum(torch.maximum(px, py), pz) > self.config.half_size  # [N, A]
        return dist_g, dist, tvel, out_of_box

    def episode_end(
        self, failed: Tensor, dist: Tensor, task_state: PositionControlState, step_count: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(terminated, truncated, success, arrive_time)`` ``[N]`` (SPEC.md 7.1, 7.2).

        ``failed`` ``[N, A]`` terminates the world if any agent failed; arrival needs every
        agent within ``arrive_radius`` of its own target.
        """
        terminated = failed.any(-1)
        arrived = (dist < self.config.arrive_radius).all(-1)  # [N]
        now = step_count.to(self.dtype) * self.dt
        first = arrived & (task_state.arrive_time <= 0)
        arrive_time = torch.where(first, now, task_state.arrive_time)
        waited = arrived & (now > arrive_time + self.config.wait_before_truncate)
        timeout = step_count >= self.max_steps
        truncated = (timeout | waited) & ~terminated
        success = arrived & truncated
        return terminated, truncated, success, arrive_time

    def evaluate(
        self, prev_state, state, task_state: PositionControlState, step_count: Tensor
    ) -> StepOutcome:
        """Termination (out of the box), truncation (time limit, arrival rule), both rewards."""
        dist_g, dist, tvel, out_of_box = self.geometry(state, task_state)
        terminated, truncated, success, arrive_time = self.episode_end(
            out_of_box, dist, task_state, step_count
        )
        terms = self.terms(state, task_state, dist_g, tvel)
        loss = weighted_sum(terms, self.loss_weights)
        detached = {k: v.detach() for k, v in terms.items()}
        if self.rl_reward is None:
            reward = self.reward_constant - weighted_sum(detached, self.reward_weights)
        else:
            reward = self.positive_reward(detached, dist)
        new_task_state = PositionControlState(task_state.target, task_state.v_max, arrive_time)
        return StepOutcome.of(
            (loss, reward, terms, detached),
            (terminated, truncated, success),
            new_task_state,
            cache={"target_vel": tvel},
        )

    def positive_reward(self, detached: dict[str, Tensor], dist: Tensor) -> Tensor:
        """``rewards.preset="rl"``: ``C·exp(−Σ w_k term_k) + bonus·[‖p − p*‖ < r]`` ``[N, A]``.

        Adds the detached ``arrive`` term (``1 − [arrived]``, SPEC.md 7.1) to ``detached``.
        """
        weights, constant, bonus = self.rl_reward
        detached["arrive"] = (dist >= self.config.arrive_radius).to(dist.dtype)
        shaped = constant * torch.exp(-weighted_sum(detached, weights))
        return shaped + bonus * (1.0 - detached["arrive"])


# ----------------------------------------------------------------------------------------------
# Multi-agent Position Control (SPEC.md 7.5)
# ----------------------------------------------------------------------------------------------
LATTICE_PER_AXIS = 5  # start cells: a 5 x 5 x 5 lattice spanning [-L + 0.5, L - 0.5]^3
POS_BOUND = 1e4  # finite observation bound for relative positions [m]


@dataclass(frozen=True)
class MultiAgentPositionControlConfig(PositionControlConfig):
    """Multi-agent Position Control options (SPEC.md 7.5); shared options on :class:`EnvConfig`."""

    n_agents: int = 4  # drones per world (>= 2)
    obs_frame: str = "world"  # multi-agent observations are in the world frame only
    v_max_range: tuple[float, float] = (5.0, 5.0)  # speed cap of target_vel [m/s] (fixed: 5)
    collision_radius: float = 0.3  # agents i, j collide when ‖p_i − p_j‖ < this [m]
    formation_edge: float = 1.2  # edge of the regular n-gon of targets [m] (4 × 0.3)

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.n_agents
        if isinstance(n, bool) or not isinstance(n, int):
            raise TypeError(f"n_agents must be an integer >= 2, got {n!r}")
        cells = LATTICE_PER_AXIS**3
        if not 2 <= n <= cells:
            raise ValueError(
                f"n_agents must be >= 2 for a multi-agent task (at most {cells}, one start "
                f"cell each), got {n}; use DiffAero/PositionControl-v0 for a single drone"
            )
        if self.obs_frame != "world":
            raise ValueError(
                "multi-agent Position Control observes in the world frame only (SPEC.md 7.5); "
                f"got obs_frame={self.obs_frame!r}"
            )
        check_positive(self, "collision_radius")
        check_positive(self, "formation_edge")
        spacing = (2.0 * self.half_size - 1.0) / (LATTICE_PER_AXIS - 1)
        if spacing <= self.collision_radius:
            raise ValueError(
                f"half_size = {self.half_size} m gives start cells {spacing:.3f} m apart, not "
                f"more than collision_radius = {self.collision_radius} m; enlarge half_size"
            )
        if self.formation_radius >= self.half_size:
            raise ValueError(
                f"the target polygon of {n} agents with edge {self.formation_edge} m has radius "
                f"{self.formation_radius:.3f} m, outside the box (half_size {self.half_size} m)"
            )

    @property
    def formation_radius(self) -> float:
        """Circumradius of the target polygon: ``edge / (2 sin(π / n))`` [m]."""
        return self.formation_edge / (2.0 * math.sin(math.pi / self.n_agents))


# Weights of SPEC.md 7.5, per agent: (loss weights, reward weights, reward constant C).
MA_WEIGHTS = {
    "point_mass": (
        {"vel": 1.0, "jerk": 1e-4, "pos": 1.0, "coll": 5.0},
        {"vel": 1.0, "jerk": 0.005, "pos": 1.0, "coll": 16.0},
        4.0,
    ),
    "quadrotor": (
        {"vel": 1.0, "jerk": 0.001, "pos": 3.0, "att": 0.1, "coll": 5.0},
        {"vel": 1.0, "jerk": 0.001, "pos": 3.0, "att": 0.1, "coll": 16.0},
        4.0,
    ),
}


# rewards.preset="rl" of the multi-agent task: the per-agent positive reward is scaled by
# 1 − near, near ramping from 0 at MA_RL_NEAR_MARGIN·collision_radius (0.9 m, less than the
# formation edge 1.2 m) to 1 at collision_radius.
MA_RL_NEAR_MARGIN = 3.0


# Columns of one agent's entry in the feature rows that observations gather from
# (:func:`observation_gather_index`): offset of each block, and the entry's width.
FEATURE_OFFSETS = {"tvel": 0, "quat": 3, "vel": 7, "pos": 10, "tgt": 13}
FEATURE_WIDTH = 16


def observation_gather_index(n: int) -> tuple[list[int], list[int]]:
    """Column indices ``(a, b)`` of the observation gathers (construction time).

    ``F`` is one world's feature row ``[target_vel, q, v, p, p*]`` of agent 0, then of agent
    1, … (16 values per agent, :data:`FEATURE_OFFSETS`). Agent i's observation (SPEC.md 7.5)
    is ``F[a_i]`` with ``F[b_i]`` subtracted from its relative part (the last ``9n − 6``
    entries): every agent's observation comes from two gathers of F, for all worlds at once.
    """

    def col(block: str, j: int, c: int) -> int:
        return FEATURE_WIDTH * j + FEATURE_OFFSETS[block] + c

    a: list[int] = []
    b: list[int] = []
    for i in range(n):
        others = [j for j in range(n) if j != i]
        a += [col("tvel", j, c) for j in range(n) for c in range(3)]
        a += [col("quat", i, c) for c in range(4)] + [col("vel", i, c) for c in range(3)]
        for block, agents, minus in (
            ("pos", others, "pos"),
            ("vel", others, "vel"),
            ("tgt", range(n), "pos"),
        ):
            for j in agents:
                a += [col(block, j, c) for c in range(3)]
                b += [col(minus, i, c) for c in range(3)]
    return a, b


# Rows per block of the CPU gathers: one block's subtrahend (``rows x len(b)`` floats) stays
# in the L2 cache instead of a batch-sized temporary (4096 worlds of 8: 8.6 MB).
GATHER_BLOCK_ELEMENTS = 1 << 17


def _relative_gather(features: Tensor, a: Tensor, b: Tensor, n: int, start: int) -> Tensor:
    """``features[:, a]`` as ``[R, n, K]``, ``features[:, b]`` subtracted from entries ``start:``.

    The observation gathers of :meth:`MultiAgentPositionControl.observe`: ``features``
    ``[R, C]`` are the per-world feature rows, ``a`` ``[n K]`` and ``b`` ``[n (K − start)]``
    the column indices of :func:`observation_gather_index`. Runs below autograd
    (:func:`relative_gather` carries the backward).
    """
    rows, width = features.shape[0], a.shape[0] // n
    out = features.new_empty(rows, a.shape[0])
    block = rows
    if features.device.type == "cpu":
        block = max(64, GATHER_BLOCK_ELEMENTS // max(1, b.shape[0]))
    for r0 in range(0, rows, block):  # blocks of rows (a few, like the ray caster's chunks)
        f, o = features[r0 : r0 + block], out[r0 : r0 + block]
        torch.index_select(f, 1, a, out=o)
        relative = f.index_select(1, b).view(-1, n, width - start)
        o.view(-1, n, width)[..., start:].sub_(relative)  # in place: no third obs-sized buffer
    return out.view(rows, n, width)


@torch.library.custom_op("diffaero_envs::relative_gather", mutates_args=())
def relative_gather(features: Tensor, a: Tensor, b: Tensor, n: int, start: int) -> Tensor:
    """:func:`_relative_gather` as an operator (eager and compiled steps call it as it is).

    Inductor lowers ``index_select`` with constant indices to scalar indirect loads with bounds
    checks inside its fused loops, and a broadcast-difference form to strided loops with
    integer division per element, both slower than ATen's gather kernels. An
    opaque operator keeps ATen's kernels; its backward scatters the gradient back with
    ``index_add``.
    """
    return _relative_gather(features, a, b, n, start)


@relative_gather.register_fake
def _(features: Tensor, a: Tensor, b: Tensor, n: int, start: int) -> Tensor:
    return features.new_empty(features.shape[0], n, a.shape[0] // n)


def _relative_gather_setup(ctx, inputs, output) -> None:
    features, a, b, _, start = inputs
    ctx.save_for_backward(a, b)
    ctx.start, ctx.columns = start, features.shape[1]


def _relative_gather_backward(ctx, grad: Tensor):
    a, b = ctx.saved_tensors
    rows = grad.shape[0]
    g = grad.new_zeros(rows, ctx.columns).index_add_(1, a, grad.reshape(rows, -1))
    g.index_add_(1, b, grad[..., ctx.start :].reshape(rows, -1), alpha=-1.0)
    return g, None, None, None, None


relative_gather.register_autograd(_relative_gather_backward, setup_context=_relative_gather_setup)


def distinct_cells(u: Tensor, n_cells: int) -> Tensor:
    """Distinct cells ``[N, n]``, uniform over the ordered n-subsets of ``range(n_cells)``.

    ``u`` ``[N, n]`` are uniform draws. They become a Lehmer code ``e_k = floor(u_k (M − k))``
    (``e_k`` uniform in ``{0, …, M − 1 − k}``, M = ``n_cells``): agent k gets the ``e_k``-th
    smallest cell not taken by agents ``0 … k − 1``, decoded by insertion from the right. The
    code is a bijection onto ordered n-subsets, so the result has the law of the n smallest of
    M i.i.d. uniform keys (SPEC.md 7.5; up to the float resolution of ``u``) from n draws
    instead of M and O(n²) work instead of a top-k over M keys per world (on the CPU, drawing
    and ranking ``[4096, 125]`` keys costs more than a whole Position Control step). The decode
    runs n − 1 insertion rounds, each vectorized over all worlds: a fixed, small number of ops,
    like integrator stages.
    """
    n = u.shape[1]
    span = (n_cells - torch.arange(n, device=u.device)).unsqueeze(-1)  # M − k, [n, 1]
    cells = torch.minimum((u.T * span).long(), span - 1)  # [n, N] Lehmer code, agent-major
    for k in range(n - 2, -1, -1):  # insertion rounds (n − 1 of them), not a loop over envs
        later = cells[k + 1 :]  # contiguous rows: two in-place ops per round
        later += later >= cells[k]
    return cells.T


class MultiAgentPositionControl(PositionControl):
    """Multi-agent Position Control (``DiffAero/MultiAgentPositionControl-v0``, SPEC.md 7.5).

    Description:
        ``n_agents`` drones per world fly from distinct cells of a 5×5×5 start lattice to the
        vertices of a regular polygon (a formation) without colliding with each other. Every
        dynamics model works; all agents of a world share the model, each draws its own
        parameters.

    Observation (per agent i, world frame, ``12 n + 1`` values, 49 for n = 4):

        ==========================  ======  ===========================================  ====
        block                       size    meaning                                      grad
        ==========================  ======  ===========================================  ====
        ``target_vel`` of all       3n      every agent's target velocity, agent order   no
        ``q_i``                     4       own attitude, wxyz (point masses: no grad)   yes
        ``v_i``                     3       own velocity [m/s]                           yes
        ``p_j − p_i``, j ≠ i        3(n−1)  relative positions, increasing j [m]         yes
        ``v_j − v_i``, j ≠ i        3(n−1)  relative velocities [m/s]                    yes
        ``p*_j − p_i``, all j       3n      every target relative to agent i [m]         yes
        ==========================  ======  ===========================================  ====

        ``last_action_in_obs`` appends agent i's last normalized action.

    Global state (``13 n + 6``, for centralized critics; ``info["state"]``, ``state()``):
        ``[p_k, q_k, v_k]`` for every agent k (10n; p and q detached), all targets (3n), then
        ``(L, −L, L, −L, L, −L)``.

    Action: per agent, the dynamics model's normalized action; the env takes ``[N, n, A]``.

    Reward terms (per agent, ``[N, n]``): the Position Control terms (``vel``, ``jerk``,
    ``pos``, quads also ``att``) plus ``coll`` = [agent i is closer than ``collision_radius``
    to another agent]; weights of SPEC.md 7.5 (loss ``coll`` 5, reward ``coll`` 16, C = 4).
    ``info["team_reward"]`` and ``info["team_diff_reward"]`` sum over agents.
    ``rewards.preset="rl"``: each agent gets the single-agent positive reward (see
    :class:`PositionControl`; no ``coll`` weight: a collision ends the episode and forfeits the
    rest of it) times ``1 − near_i``, a dense, bounded proximity factor: ``near_i`` is 0 while
    agent i's nearest neighbour is farther than ``3·collision_radius`` (0.9 m, below the 1.2 m
    formation edge, so the formation itself is not penalized), 1 at ``collision_radius`` and
    linear between (:data:`MA_RL_NEAR_MARGIN`, :meth:`proximity`). Every step is worth
    ``[0, C + b]``; closing in on another agent fades the reward to the value of a terminated
    episode before the collision ends it. ``info["reward_terms"]`` gains ``arrive`` and ``near``.

    Starting state: hover at n distinct cells of the lattice, uniformly random and in random
    agent order, with the law of the n smallest of 125 uniform keys (:func:`distinct_cells`).
    Targets: the n-gon in z = 0 around the origin with edge ``formation_edge`` (1.2 m), vertex
    k at angle ``2πk/n + φ``, ``φ ~ U[0, 2π/n)``.

    Episode end (all agents together): terminated on any inter-agent collision or any agent with
    ``|p_k| > L``; truncated at the time limit (20 s) or ``wait_before_truncate`` (5 s) after
    every agent is within 0.5 m of its target; success = all arrived ∧ truncated.

    Arguments (:class:`MultiAgentPositionControlConfig`, plus every shared option):
        ``n_agents`` (4), ``collision_radius`` (0.3 m), ``formation_edge`` (1.2 m),
        ``v_max_range`` ((5, 5) m/s), ``half_size`` (L = 10 m), ``max_time`` (20 s),
        ``arrive_radius`` (0.5 m), ``wait_before_truncate`` (5 s); ``obs_frame`` is ``"world"``.

    Interfaces: ``diffaero_envs.parallel_env(id, n_agents=n)`` (PettingZoo, one world or
    ``num_envs=N`` worlds) and ``gym.make_vec(id, num_envs=N, n_agents=n)`` (tensors
    ``[N, n, ...]``). ``gym.make(id)`` raises: a one-world ``gym.Env`` has one scalar reward.

    Gradient notes: ``coll`` is an indicator (no gradient); the other terms and the
    relative blocks carry the graph through the shared dynamics, so each agent's
    ``diff_reward`` depends on its own earlier actions only.

    Version history: v0 — first release.
    """

    config_cls = MultiAgentPositionControlConfig
    multi_agent = True
    pettingzoo_name = "position_control_v0"

    def __init__(self, config: MultiAgentPositionControlConfig, model, device, dtype) -> None:
        super().__init__(config, model, device, dtype)
        n = self.n_agents = int(config.n_agents)
        self.loss_weights, self.reward_weights, self.reward_constant = MA_WEIGHTS[model.family]
        self.obs_dim = 12 * n + 1 + (self.act_dim if config.last_action_in_obs else 0)
        self.state_dim = 13 * n + 6
        kw = {"device": device, "dtype": dtype}
        # construction-time tables (Python loops here run once, never in step/reset)
        gather_a, gather_b = observation_gather_index(n)
        self._gather_a = torch.tensor(gather_a, device=device)
        self._gather_b = torch.tensor(gather_b, device=device)
        pair_i, pair_j = torch.triu_indices(n, n, 1, device=device)  # every pair i < j
        self._pair_i, self._pair_j = pair_i, pair_j
        incidence = torch.zeros(pair_i.numel(), n, **kw)  # pair -> its two agents
        rows = torch.arange(pair_i.numel(), device=device)
        incidence[rows, pair_i] = 1.0
        incidence[rows, pair_j] = 1.0
        self._incidence = incidence
        span = config.half_size - 0.5
        axis = torch.linspace(-span, span, LATTICE_PER_AXIS, **kw)
        self._lattice = torch.cartesian_prod(axis, axis, axis).T.contiguous()  # [3, 125]
        self._angles = torch.arange(n, **kw) * (2.0 * math.pi / n)  # [n]
        self._radius = config.formation_radius
        L = config.half_size
        self._box = torch.tensor([L, -L, L, -L, L, -L], **kw)
        self._coll_sq = config.collision_radius**2

    # -- spaces -----------------------------------------------------------------------------
    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds per block: ±v_max, ±1 (q), ±1e3 m/s, ±1e4 m, ±2e3 m/s, ±1e4 m (, ±1)."""
        n, vmax = self.n_agents, float(self.config.v_max_range[1])
        blocks = [
            np.full(3 * n, vmax),
            np.ones(4),
            np.full(3, VEL_BOUND),
            np.full(3 * (n - 1), POS_BOUND),
            np.full(3 * (n - 1), 2.0 * VEL_BOUND),
            np.full(3 * n, POS_BOUND),
        ]
        if self.config.last_action_in_obs:
            blocks.append(np.ones(self.act_dim))
        high = np.concatenate(blocks).astype(np.float32)
        return -high, high

    # -- episodes ---------------------------------------------------------------------------
    def episode_noise(self, generator: torch.Generator, num_envs: int) -> Tensor:
        """Uniform draws ``[N, 2 + n]``: polygon angle, speed cap, start cells."""
        shape = (num_envs, 2 + self.n_agents)
        return torch.rand(shape, generator=generator, device=self.device, dtype=self.dtype)

    def episodes_from_noise(self, u: Tensor) -> tuple[Tensor, PositionControlState]:
        """Starts at n distinct lattice cells; targets on the randomly rotated polygon."""
        num_envs, n = u.shape[0], self.n_agents
        cells = distinct_cells(u[:, 2:], self._lattice.shape[1])  # [N, n]
        start = self._lattice[:, cells].movedim(0, -1)  # [N, n, 3], component-major
        angle = self._angles + u[:, :1] * (2.0 * math.pi / n)  # [N, n]
        x, y = self._radius * torch.cos(angle), self._radius * torch.sin(angle)
        target = stack_last((x, y, torch.zeros_like(x)))
        lo, hi = self.config.v_max_range
        v_max = (lo + (hi - lo) * u[:, 1:2]).expand(num_envs, n).contiguous()
        arrive = torch.zeros(num_envs, device=u.device, dtype=u.dtype)
        return start, PositionControlState(target, v_max, arrive)

    # -- observations -----------------------------------------------------------------------
    def observe(
        self, state, task_state: PositionControlState, last_action: Tensor | None, cache=None
    ) -> Tensor:
        """The per-agent observation of SPEC.md 7.5, ``[N, n, 12 n + 1]``."""
        p = state.position
        if cache is None:
            tvel = target_velocity(p, task_state.target, task_state.v_max)
        else:
            tvel = cache["target_vel"]
        quat = state.quat.detach() if self.point_mass else state.quat
        obs = self._gathered_observation(tvel, quat, state.velocity, p, task_state.target)
        if self.config.last_action_in_obs:
            obs = torch.cat([obs, last_action], dim=-1)
        return obs

    def _gathered_observation(
        self, tvel: Tensor, quat: Tensor, velocity: Tensor, position: Tensor, target: Tensor
    ) -> Tensor:
        """The per-agent observations by two gathers of the per-world feature rows."""
        num_envs, n = position.shape[:2]
        blocks = (tvel, quat, velocity, position, target)
        # one copy of the (component-major) state into agent-major rows
        features = torch.cat(blocks, dim=-1).reshape(num_envs, -1)  # [N, 16 n], a view
        return relative_gather(features, self._gather_a, self._gather_b, n, 3 * n + 7)

    def privileged_state(self, state, task_state: PositionControlState) -> Tensor:
        """Global state ``[N, 13 n + 6]``: all ``[p, q, v]``, all targets, the box bounds."""
        num_envs = state.position.shape[0]
        agents = torch.cat([state.position.detach(), state.quat.detach(), state.velocity], -1)
        return torch.cat(
            [
                agents.reshape(num_envs, -1),
                task_state.target.reshape(num_envs, -1),
                self._box.expand(num_envs, 6),
            ],
            dim=-1,
        )

    # -- rewards and events -----------------------------------------------------------------
    def pair_distance_sq(self, position: Tensor) -> Tensor:
        """``‖p_i − p_j‖²`` of every pair i < j, ``[N, pairs]`` (detached)."""
        num_envs, n = position.shape[:2]
        # [3 N, n] rows (a view: component-major state); a gather along the last axis of a 2-D
        # tensor takes the fast path, along the last of [3, N, n] a slow generic one
        p = position.detach().movedim(-1, 0).reshape(3 * num_envs, n)
        d = p.index_select(1, self._pair_i) - p.index_select(1, self._pair_j)  # [3 N, pairs]
        d = d.view(3, num_envs, -1)
        return (d * d).sum(0)

    def collisions(self, position: Tensor, dist_sq: Tensor | None = None) -> Tensor:
        """Agent i collided: ``min_{j≠i} ‖p_j − p_i‖ < collision_radius``, ``[N, n]`` bool."""
        if dist_sq is None:
            dist_sq = self.pair_distance_sq(position)
        close = dist_sq < self._coll_sq  # [N, pairs]
        return (close.to(self._incidence.dtype) @ self._incidence) > 0

    def proximity(self, dist_sq: Tensor) -> Tensor:
        """The ``near`` term ``[N, n]`` of ``rewards.preset="rl"`` from the pair distances².

        0 beyond ``MA_RL_NEAR_MARGIN·r_c``, 1 at ``r_c`` (``collision_radius``), linear in
        between, read at agent i's nearest neighbour (the largest ramp value over i's pairs).
        """
        r_c = self.config.collision_radius
        margin = MA_RL_NEAR_MARGIN * r_c
        ramp = ((margin - dist_sq.sqrt()) / (margin - r_c)).clamp(0.0, 1.0)  # [N, pairs]
        return (ramp.unsqueeze(-1) * self._incidence).amax(-2)

    def evaluate(
        self, prev_state, state, task_state: PositionControlState, step_count: Tensor
    ) -> StepOutcome:
        """Termination (collision, out of the box), truncation, per-agent rewards."""
        dist_g, dist, tvel, out_of_box = self.geometry(state, task_state)
        dist_sq = self.pair_distance_sq(state.position)
        collided = self.collisions(state.position, dist_sq)
        terminated, truncated, success, arrive_time = self.episode_end(
            out_of_box | collided, dist, task_state, step_count
        )
        terms = self.terms(state, task_state, dist_g, tvel)
        terms["coll"] = collided.to(dist.dtype)
        loss = weighted_sum(terms, self.loss_weights)
        detached = {k: v.detach() for k, v in terms.items()}
        if self.rl_reward is None:
            reward = self.reward_constant - weighted_sum(detached, self.reward_weights)
        else:  # rewards.preset="rl": the single-agent positive reward, scaled by 1 − near
            detached["near"] = self.proximity(dist_sq).to(dist.dtype)
            reward = self.positive_reward(detached, dist) * (1.0 - detached["near"])
        new_task_state = PositionControlState(task_state.target, task_state.v_max, arrive_time)
        return StepOutcome.of(
            (loss, reward, terms, detached),
            (terminated, truncated, success),
            new_task_state,
            cache={"target_vel": tvel},
        )
