"""The Task protocol and shared reward terms (SPEC.md 7.1).

A task owns episode sampling for the whole batch (the env merges the rows it resets), the
observation, the privileged state, the two reward channels as named weighted terms,
termination, truncation and success. It never owns the dynamics state: the env passes it in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.dynamics.base import DynamicsModel, tree_where
from diffaero_envs.math.rotations import quat_body_z, rotate_z_cs
from diffaero_envs.tasks.config import EnvConfig

NORM_EPS_SQ = 1e-12  # squared-norm floor: keeps d‖x‖/dx finite at x = 0


@dataclass(frozen=True)
class StepOutcome:
    """What a task reports for one step, evaluated on the post-step, pre-reset state.

    Term dictionaries map a term name to ``[N, A]`` values (unweighted). ``loss`` carries the
    graph; everything else is detached.
    """

    loss: Tensor  # [N, A] weighted differentiable loss ℓ
    reward: Tensor  # [N, A] non-differentiable reward r (detached)
    loss_terms: dict[str, Tensor]  # name -> [N, A], graph-carrying
    reward_terms: dict[str, Tensor]  # name -> [N, A], detached
    terminated: Tensor  # [N] bool
    truncated: Tensor  # [N] bool, already masked by ~terminated
    success: Tensor  # [N] bool
    task_state: Any  # the task state after this step's events (e.g. arrival time)
    cache: Any = None  # values of this state that ``observe(..., cache=)`` may reuse
    # task statistics of the episode so far, name -> [N] (merged into info["episode_stats"])
    episode_stats: dict[str, Tensor] | None = None

    @classmethod
    def of(
        cls,
        channels: tuple[Tensor, Tensor, dict[str, Tensor], dict[str, Tensor]],
        flags: tuple[Tensor, Tensor, Tensor],
        task_state: Any,
        cache: Any = None,
        episode_stats: dict[str, Tensor] | None = None,
    ) -> StepOutcome:
        """The outcome of one step from its channels, flags and new task state.

        ``channels = (loss, reward, loss terms, reward terms)``, ``flags = (terminated,
        truncated, success)``: the order of the fields above.
        """
        return cls(*channels, *flags, task_state, cache, episode_stats)


class Task:
    """Base class of the tasks; subclasses implement the methods below.

    ``observe``, ``privileged_state`` and ``evaluate`` are pure functions of their inputs and are
    called with grad mode on or off; they never mutate anything.
    """

    config_cls: ClassVar[type[EnvConfig]]
    render_modes: ClassVar[tuple[str, ...]] = ()  # modes :meth:`make_renderer` supports
    max_time: float  # seconds until the time limit
    obs_dim: int
    state_dim: int
    # True if ``evaluate`` and ``after_reset`` take ``render=False`` and then leave the sensor
    # images to :meth:`render_images` (an eager step casts all its images in one call).
    defers_render: bool = False

    def __init__(
        self, config: EnvConfig, model: DynamicsModel, device: torch.device, dtype: torch.dtype
    ) -> None:
        self.config = config
        self.model = model
        self.device = device
        self.dtype = dtype
        self.dt = float(config.dt)
        self.n_agents = 1

    def overridden_loss_weights(self, defaults: dict[str, float]) -> dict[str, float]:
        """The task's loss weights with the config's ``rewards.loss_weights`` entries replaced.

        :class:`BatchedEnv` applies it once the task is built. Raises ``ValueError`` for a
        name that is not one of this task's loss terms.
        """
        overrides = self.config.rewards.loss_weights
        if not overrides:
            return defaults
        unknown = sorted(set(overrides) - set(defaults))
        if unknown:
            raise ValueError(
                f"rewards.loss_weights: unknown term(s) {unknown}; the loss terms of this task and "
                f"dynamics are {sorted(defaults)}"
            )
        return {**defaults, **{name: float(w) for name, w in overrides.items()}}

    @property
    def max_steps(self) -> int:
        """Episode step limit ``round(max_time / dt)`` unless ``max_episode_steps`` overrides it."""
        if self.config.max_episode_steps is not None:
            return int(self.config.max_episode_steps)
        return int(round(self.max_time / self.dt))

    def make_renderer(self, core: Any, render_mode: str) -> Any:
        """A renderer of one world of ``core`` (a :class:`BatchedEnv`) for ``render_mode``.

        It has ``record()`` (called after every reset and step) and ``render()`` (the frame).
        """
        raise NotImplementedError(f"{type(self).__name__} has no renderer")

    def observation_bounds(
        self,
    ) -> tuple[np.ndarray, np.ndarray] | dict[str, tuple[np.ndarray, np.ndarray]]:
        """Finite ``(low, high)`` bounds of one agent's observation (per key for a dict)."""
        raise NotImplementedError

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Finite per-entry bounds of the privileged state."""
        bound = np.full(self.state_dim, 1e4, dtype=np.float32)
        return -bound, bound

    def sample(self, generator: torch.Generator, num_envs: int) -> tuple[Tensor, Any]:
        """Draw episodes for all rows: start positions ``[N, A, 3]`` and the task state."""
        return self.episodes_from_noise(self.episode_noise(generator, num_envs))

    def episode_noise(self, generator: torch.Generator, num_envs: int) -> Tensor:
        """The random draws behind :meth:`sample` (drawn eagerly, outside compiled code)."""
        raise NotImplementedError

    def episodes_from_noise(self, noise: Tensor) -> tuple[Tensor, Any]:
        """Start positions ``[N, A, 3]`` and task state from :meth:`episode_noise` (pure)."""
        raise NotImplementedError

    @property
    def draws_per_step(self) -> bool:
        """Whether :meth:`prepare_step` draws from the generator (tasks that override it do)."""
        return type(self).prepare_step is not Task.prepare_step

    def prepare_step(self, task_state: Any, generator: torch.Generator) -> Any:
        """Per-step random draws (sensor and IMU noise), stored in the returned task state.

        Called eagerly before every step (outside compiled code), after the action was
        validated. The default draws nothing.
        """
        return task_state

    def merge_reset(self, mask: Tensor, new: Any, old: Any) -> Any:
        """The task state of a masked reset: rows ``mask`` ``[N]`` from ``new``, others ``old``.

        Called by the compiled masked reset before :meth:`after_reset`. The default merges
        every field (``tree_where``).
        """
        return tree_where(mask, new, old)

    @property
    def completes_rows_after_reset(self) -> bool:
        """Whether :meth:`after_reset` completes new episodes (tasks that override it do)."""
        return type(self).after_reset is not Task.after_reset

    def after_reset(self, state: Any, task_state: Any, mask: Tensor | None) -> Any:
        """Task state after the rows ``mask`` (all rows if ``None``) started new episodes.

        Called with the merged state; a task with exteroceptive sensors renders the first
        image of the new episodes here (only the reset rows). The default changes nothing.
        """
        return task_state

    def render_images(
        self, state: Any, task_state: Any, reset: tuple[Any, Any, Tensor] | None = None
    ) -> tuple[Any, Any]:
        """The sensor images deferred by ``evaluate(render=False)`` / ``after_reset(render=False)``.

        ``state`` / ``task_state`` are the post-step ones; ``reset = (state, task_state, rows)``
        the merged ones of a step whose rows ``rows`` ``[k]`` started new episodes. Returns
        ``(post-step task state, reset task state or None)`` with their images. Only tasks
        with :attr:`defers_render` implement it.
        """
        raise NotImplementedError(f"{type(self).__name__} does not defer rendering")

    def heading(self, state: Any, task_state: Any) -> Tensor | None:
        """Heading vector for point-mass yaw alignment (``align_yaw='target'``), ``[N, A, 3]``."""
        return None

    def observe(
        self, state: Any, task_state: Any, last_action: Tensor | None, cache: Any = None
    ) -> Tensor:
        """Observation ``[N, A, D]`` (graph-carrying where SPEC.md says so).

        ``last_action`` is ``None`` unless ``last_action_in_obs``; ``cache`` is the
        :attr:`StepOutcome.cache` of the step that produced ``state``, if any.
        """
        raise NotImplementedError

    def privileged_state(self, state: Any, task_state: Any) -> Tensor:
        """Privileged critic state ``[N, S]``."""
        raise NotImplementedError

    def evaluate(
        self,
        prev_state: Any,
        state: Any,
        task_state: Any,
        step_count: Tensor,
    ) -> StepOutcome:
        """Events, termination, truncation, success and both reward channels for one step."""
        raise NotImplementedError


def safe_norm(x: Tensor) -> Tensor:
    """‖x‖ over the last axis of 3-vectors, with a finite gradient at 0."""
    ax, ay, az = x.unbind(-1)
    return (ax * ax + ay * ay + az * az).clamp_min(NORM_EPS_SQ).sqrt()


def squared_norm(x: Tensor) -> Tensor:
    """‖x‖² over the last axis of 3-vectors."""
    ax, ay, az = x.unbind(-1)
    return ax * ax + ay * ay + az * az


def smooth_l1_of_norm(x: Tensor) -> Tensor:
    """ρ(‖x‖) with ρ the Huber loss, β = 1: ``‖x‖²/2`` below 1, ``‖x‖ − 1/2`` above."""
    sq = squared_norm(x)
    return torch.where(sq < 1.0, 0.5 * sq, sq.clamp_min(NORM_EPS_SQ).sqrt() - 0.5)


def target_velocity(position: Tensor, target: Tensor, v_max: Tensor) -> Tensor:
    """``(p* − p) / max(‖p* − p‖ / v_max, 1)`` (detached), ``[N, A, 3]`` (SPEC.md 7.1)."""
    delta = (target - position).detach()
    return capped_velocity(delta, safe_norm(delta), v_max)


def capped_velocity(delta: Tensor, dist: Tensor, v_max: Tensor) -> Tensor:
    """The target velocity ``delta / max(dist / v_max, 1)`` ``[N, A, 3]`` (SPEC.md 7.1).

    ``delta = p* − p`` (detached) and ``dist = ‖delta‖`` ``[N, A]``: the one definition of the
    formula, for a step that has the distance at hand already; :func:`target_velocity`
    computes both from the positions.
    """
    return delta / (dist / v_max).clamp_min(1.0).unsqueeze(-1)


def own_state_observation(
    state: Any, tvel: Tensor, last_action: Tensor | None, local: bool, point_mass: bool
) -> Tensor:
    """``[target velocity, z_B | q, v (, last action)]`` ``[N, A, D]`` (SPEC.md 7.2, 7.3).

    :func:`own_state_vector` of the state's attitude, velocity and (local layout) yaw frame.
    """
    cos_sin = state.yaw_cos_sin() if local else None
    return own_state_vector(tvel, state.quat, state.velocity, cos_sin, last_action, point_mass)


def own_state_vector(
    tvel: Tensor,
    quat: Tensor,
    velocity: Tensor,
    cos_sin: tuple[Tensor, Tensor] | None,
    last_action: Tensor | None,
    point_mass: bool,
) -> Tensor:
    """The own-state observation from world-frame quantities, laid out as :func:`own_state_layout`.

    ``cos_sin`` ``(cos ψ, sin ψ)`` selects the local layout: the vectors are rotated into the
    yaw frame. Point masses show z_B (local) or q (world) without gradient, quadrotors q with
    its graph. The tasks' observations and the exported ``observation.onnx`` both call this.
    """
    if cos_sin is not None:
        c, s = cos_sin
        tvel, velocity = rotate_z_cs(c, -s, tvel), rotate_z_cs(c, -s, velocity)
    middle = quat  # quadrotors: q with its graph
    if point_mass:  # z_B (world) in the local layout, q (no gradient) in the world one
        middle = quat_body_z(quat.detach()) if cos_sin is not None else quat.detach()
    parts = [tvel, middle, velocity]
    if last_action is not None:
        parts.append(last_action)
    return cat_last(parts)


def own_state_layout(local: bool, point_mass: bool) -> list[tuple[str, int, str, str, bool]]:
    """``(name, size, frame, units, grad)`` of :func:`own_state_vector`'s entries.

    Before the last action (SPEC.md 7.2, 7.3); the ONNX contract records it.
    """
    frame = "local" if local else "world"
    entries: list[tuple[str, int, str, str, bool]] = [("target_vel", 3, frame, "m/s", False)]
    if point_mass and local:
        entries.append(("z_B", 3, "world", "unit vector", False))
    else:
        entries.append(("quat_wxyz", 4, "body->world", "unit quaternion", not point_mass))
    entries.append(("velocity", 3, frame, "m/s", True))
    return entries


def cat_last(parts: list[Tensor]) -> Tensor:
    """``torch.cat(parts, dim=-1)``; in compiled code, from the parts' components.

    The parts are stored component-major and the result row-major: inductor turns a ``cat``
    of such parts into 16x16 tile transposes (padded for 3-vectors) and one of the components
    into strided stores, which are cheaper.
    """
    if torch.compiler.is_compiling():
        return torch.stack([c for p in parts for c in p.unbind(-1)], dim=-1)
    return torch.cat(parts, dim=-1)


def weighted_sum(terms: dict[str, Tensor], weights: dict[str, float]) -> Tensor:
    """``Σ_k w_k term_k`` over the weights' keys (terms absent from ``weights`` are ignored)."""
    total = None
    for name, w in weights.items():
        if w == 0.0:
            continue
        value = w * terms[name]
        total = value if total is None else total + value
    if total is None:
        return torch.zeros_like(next(iter(terms.values())))
    return total
