"""BatchedEnv: the torch-native core that owns the state and implements the step contract.

The Gymnasium, PettingZoo and TorchRL faces all wrap this one class (DESIGN.md sections 3-4,
SPEC.md section 6). It is assembled at construction from a dynamics model and a task chosen by
config; ``step`` contains no branching on the model type.

Host synchronisations (DESIGN.md section 5), each marked ``# host sync`` where it happens: the
action finiteness check (off with ``check_actions=False``; compiled steps compute it in their
graph and read one flag) and, in eager mode, one ``nonzero`` per step that gathers the finished
rows (the reset then costs those rows only; none when no env finished).

Rows whose state, observation or reward became non-finite are terminated in the step that
produced them (:func:`guard_nonfinite`) and marked in ``info["nonfinite"]``; the flag read of
the next step's action check also reads them, and warns once (:class:`NonFiniteReport`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.config import validate_seed
from diffaero_envs.core.allocator import check_num_envs_fit
from diffaero_envs.core.compiled import (
    PrivateCompiled,
    allow_data_dependent_shapes,
    resets_finished_rows,
    uses_cpp_wrapper,
)
from diffaero_envs.core.validation import (
    NonFiniteReport,
    non_finite_action,
    non_finite_rows,
    validate_action,
    validate_device,
    validate_reset_mask,
)
from diffaero_envs.dynamics import make_dynamics
from diffaero_envs.dynamics.base import tree_detach, tree_map, tree_put, tree_take, tree_where
from diffaero_envs.math.splitmix import KeyedNoise, episode_keys, row_streams
from diffaero_envs.tasks.base import StepOutcome, Task
from diffaero_envs.tasks.config import EnvConfig
from diffaero_envs.tasks.with_imu import WithImu

Obs = Tensor | dict[str, Tensor]


def map_obs(fn: Callable[[Tensor], Tensor], obs: Obs) -> Obs:
    """Apply ``fn`` to an observation: a tensor, or each entry of a dict observation."""
    if isinstance(obs, dict):
        return {k: fn(v) for k, v in obs.items()}
    return fn(obs)


def _squeeze_agent(x: Tensor) -> Tensor:
    return x.squeeze(1)


def _identity(x: Tensor) -> Tensor:
    return x


def physical_action(
    action: Tensor, bounds: tuple[Tensor, Tensor], normalized: bool, clip: bool, observed: bool
) -> tuple[Tensor, Tensor | None]:
    """``(physical action, detached normalized action or None)`` of a validated action.

    A normalized ``action`` is clipped to [-1, 1] (``clip``) and mapped to ``low + scale (a + 1)``
    with ``bounds = (low, scale)``; a physical one is taken as is, and normalized only when it
    is ``observed`` (``last_action_in_obs``).
    """
    low, scale = bounds
    if normalized:
        a = action.clamp(-1.0, 1.0) if clip else action
        u = torch.addcmul(low, scale, a + 1.0)
    else:
        u = action
        a = (u - low) / scale - 1.0 if observed else u
    return u, (a.detach() if observed else None)


class BatchedEnv:
    """``num_envs`` worlds of one task, simulated as batched tensors on one device.

    Args:
        task_cls: the task class, e.g. ``PositionControl``.
        config: an instance of ``task_cls.config_cls``.

    Public shapes squeeze the agent axis for single-agent tasks: actions ``[N, act_dim]``,
    observations ``[N, obs_dim]``, rewards ``[N]``. Multi-agent tasks keep ``[N, A, ...]``.

    """

    # How a compiled step resets finished envs: "rows" (only those rows, through a nonzero in
    # the graph), "masked" (every row, then a select: no host sync) or "auto"
    # (core/compiled.py resets_finished_rows). Both follow the same keyed draws (tests compare).
    compiled_reset = "auto"

    def __init__(self, task_cls: type[Task], config: EnvConfig) -> None:
        if not isinstance(config, task_cls.config_cls):
            raise TypeError(
                f"{task_cls.__name__} needs a {task_cls.config_cls.__name__}, "
                f"got {type(config).__name__}"
            )
        self.config = config
        self.device = config.torch_device
        self.dtype = config.torch_dtype
        self.num_envs = int(config.num_envs)
        validate_device(self.device)
        validate_seed(config.seed)
        self.model = make_dynamics(config.dynamics, config.dynamics_config())
        if self.num_envs > 1:  # before the task: some tasks allocate per env (scenes)
            check_num_envs_fit(
                self.num_envs, bytes_per_env(task_cls, config, self.model), self.device
            )
        self.task = task_cls(config, self.model, self.device, self.dtype)
        # after the whole constructor chain: a subclass may replace its parent's weight table
        self.task.loss_weights = self.task.overridden_loss_weights(self.task.loss_weights)
        if config.imu_in_obs:  # the IMU is simulated only when observed (tasks/with_imu.py)
            self.task = WithImu(self.task)
        # tasks that complete new episodes in after_reset (OA: the scene, the first image)
        self._task_builds_rows = self.task.completes_rows_after_reset
        # eager steps of such tasks cast post-step and first images together (render_images)
        self._defers_render = bool(self.task.defers_render) and not config.compile
        self.n_agents = self.task.n_agents
        self.multi_agent = getattr(self.task, "multi_agent", False)
        self.action_dim = self.model.action_dim
        self.obs_dim = self.task.obs_dim
        self.state_dim = self.task.state_dim
        self.max_steps = self.task.max_steps
        self.dt = float(config.dt)
        self.generator = torch.Generator(device=self.device)
        seed = (
            config.seed
            if config.seed is not None
            else int(np.random.SeedSequence().entropy % 2**63)
        )
        self.generator.manual_seed(seed)
        self._seed = seed
        self._row_streams = row_streams(seed, self.num_envs, self.device)  # reset draws
        self._nonfinite = NonFiniteReport(self.num_envs)
        # what compiled steps read while nothing is pending (same metadata: no recompile)
        self._finite_rows = None
        if config.compile:
            self._finite_rows = torch.zeros(self.num_envs, dtype=self.dtype, device=self.device)
        # compiled steps check action finiteness in their graph, unless the task draws per-step
        # noise before the step (the check must come before the env changes)
        self._check_in_graph = (
            config.compile and config.check_actions and not self.task.draws_per_step
        )
        self._make_cores()
        self._reset_rows(None, reseeded=True)
        if self.config.compile:
            self._warm_caches()

    # ------------------------------------------------------------------------------------------
    # public API
    # ------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[Tensor, dict]:
        """Reset all envs (or ``options["reset_mask"]``) and render their first observation.

        ``seed`` re-seeds the env's generator, so equal seeds give equal trajectories.
        """
        mask = None
        if options:
            unknown = set(options) - {"reset_mask"}
            if unknown:
                raise ValueError(
                    f"unknown reset options {sorted(unknown)}; the only option is 'reset_mask'"
                )
            if options.get("reset_mask") is not None:
                mask = validate_reset_mask(options["reset_mask"], self.num_envs, self.device)
        if seed is not None:
            validate_seed(seed)
            self.generator.manual_seed(int(seed))
            self._seed = int(seed)
            self._row_streams = row_streams(self._seed, self.num_envs, self.device)
        obs, priv = self._reset_rows(mask, reseeded=seed is not None)
        return map_obs(Tensor.detach, self._public(obs)), {"state": priv.detach()}

    def step(self, action: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, dict]:
        """Advance every env by one control period with normalized actions in [-1, 1].

        Returns ``(obs, reward, terminated, truncated, info)`` per DESIGN.md section 4.
        """
        a = validate_action(
            action, self._action_shape(), self.device, self.dtype, self._checks_eagerly,
            self._nonfinite,
        )  # fmt: skip
        if not self.multi_agent:
            a = a.unsqueeze(1)
        return self._advance(a, normalized=True)

    def step_physical(self, action: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, dict]:
        """Step with a physical action (model units, no rescaling or clipping); benchmark parity."""
        u = validate_action(
            action, self._action_shape(), self.device, self.dtype, self._checks_eagerly,
            self._nonfinite,
        )  # fmt: skip
        if not self.multi_agent:
            u = u.unsqueeze(1)
        return self._advance(u, normalized=False)

    def rescale_action(self, action: Tensor) -> Tensor:
        """Map normalized actions in [-1, 1] to the per-env physical range."""
        a = action if self.multi_agent else action.unsqueeze(1)
        u = self.action_low + self.action_scale * (a + 1.0)
        return u if self.multi_agent else u.squeeze(1)

    @property
    def action_high(self) -> Tensor:
        """Per-env physical upper action bounds ``[N, A, act_dim]``."""
        return self.action_low + 2.0 * self.action_scale

    def detach(self) -> None:
        """Cut the autograd graph of every env (learners call this between rollouts)."""
        self.state = tree_detach(self.state)
        self.task_state = tree_detach(self.task_state)
        self.counters = tree_detach(self.counters)

    def get_obs(self, with_grad: bool = False) -> Tensor:
        """The current observation (detached unless ``with_grad``)."""
        obs = self._public(
            self.task.observe(self.state, self.task_state, self.counters.last_action)
        )
        return obs if with_grad else map_obs(Tensor.detach, obs)

    def get_state(self, with_grad: bool = False) -> Tensor:
        """The current privileged state ``[N, S]`` (detached unless ``with_grad``)."""
        state = self.task.privileged_state(self.state, self.task_state)
        return state if with_grad else state.detach()

    @property
    def step_count(self) -> Tensor:
        """Steps taken in each env's current episode ``[N]`` (long); settable (rsl_rl does)."""
        return self.counters.step_count

    @step_count.setter
    def step_count(self, value: Tensor) -> None:
        value = torch.as_tensor(value, device=self.device)
        if (
            value.shape != (self.num_envs,)
            or value.dtype.is_floating_point
            or value.dtype == torch.bool
        ):
            raise ValueError(
                f"step_count must be an integer tensor of shape ({self.num_envs},), "
                f"got {value.dtype} {tuple(value.shape)}"
            )
        if bool(((value < 0) | (value >= self.max_steps)).any()):  # setter, not the step path
            raise ValueError(f"step_count values must lie in [0, {self.max_steps})")
        self.counters = dataclasses.replace(self.counters, step_count=value.long().clone())

    @property
    def episode_return(self) -> Tensor:
        """Sum of rewards in each env's current episode ``[N]``."""
        return self.counters.episode_return

    @property
    def seed(self) -> int:
        """The last seed given to the generator."""
        return self._seed

    # the step closures and compiled graphs that :meth:`_make_cores` builds (not picklable)
    _BUILT = ("_evolve", "_transition", "_masked_reset", "_fused_step", "_reset_noise")

    def __getstate__(self) -> dict[str, Any]:
        """Everything but the built cores: state, params, task state, counters, generator."""
        return {k: v for k, v in self.__dict__.items() if k not in self._BUILT}

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Rebuild the cores; the unpickled env continues the same trajectory."""
        self.__dict__.update(state)
        self._make_cores()
        if self.config.compile:
            self._warm_caches()

    # ------------------------------------------------------------------------------------------
    # internals
    # ------------------------------------------------------------------------------------------
    @property
    def _checks_eagerly(self) -> bool:
        return self.config.check_actions and not self._check_in_graph

    def _action_shape(self) -> tuple[int, ...]:
        if self.multi_agent:
            return (self.num_envs, self.n_agents, self.action_dim)
        return (self.num_envs, self.action_dim)

    def _public(self, x: Obs) -> Obs:
        """Drop the agent axis for single-agent tasks (tensors or dicts of tensors)."""
        return x if self.multi_agent else map_obs(_squeeze_agent, x)

    def _make_cores(self) -> None:
        """Build the pure cores: the step transition, the resets and their keyed draws.

        Reset draws are a pure function of (seed, env row, episode index) (:meth:`_reset_draws`)
        in every mode. Eager steps reset only the finished rows (:meth:`_start_episodes`, one
        ``nonzero`` host sync); ``compile=True`` fuses transition and reset into one compiled
        graph (the finished rows through a ``nonzero`` in the graph, or every row under a
        mask: :meth:`_compiled_resets_rows`). Either way a row's new episode is the same.
        """
        model, task = self.model, self.task
        randomizes = model.randomizes
        row_reset = self.config.compile and self.config.autoreset and self._compiled_resets_rows()
        if self.config.compile:  # nonzero (finished rows, ragged casts) inside the graph
            allow_data_dependent_shapes()
        # the structure of the reset draws, from example draws of 2 and 3 rows
        scratch = torch.Generator(device=self.device)
        n_agents, device, dtype = self.n_agents, self.device, self.dtype
        examples = [
            (
                task.episode_noise(scratch, k),
                model.param_noise(scratch, k, n_agents, device, dtype),
            )
            for k in (2, 3)
        ]
        # (task draws, parameter draws) of the rows with keys [k]
        reset_noise = self._reset_noise = KeyedNoise(examples[0], examples[1], device)

        def evolve(state, params, task_state, step_count, u, render=True):
            heading = task.heading(state, task_state) if model.needs_heading else None
            new_state = model.step(state, u, params, heading)
            t = step_count + 1
            if render:
                outcome = task.evaluate(state, new_state, task_state, t)
            else:  # the images follow in task.render_images (eager steps)
                outcome = task.evaluate(state, new_state, task_state, t, render=False)
            return new_state, t, outcome

        def transition(state, params, task_state, step_count, u, a):
            new_state, t, outcome = evolve(state, params, task_state, step_count, u)
            final_obs = task.observe(new_state, outcome.task_state, a, cache=outcome.cache)
            final_state = task.privileged_state(new_state, outcome.task_state)
            return new_state, t, outcome, final_obs, final_state

        def masked_reset(mask, streams, state, params, task_state, counters):
            """Every row's next episode drawn, the rows of ``mask`` ``[N]`` taken (pure)."""
            keys = episode_keys(streams, counters.episode + 1)
            task_noise, param_noise = reset_noise(keys)
            start, new_task_state = task.episodes_from_noise(task_noise)
            new_params = model.params_from_noise(param_noise) if randomizes else params
            new_state = model.initial_state(start, new_params)
            if randomizes:
                params = tree_where(mask, new_params, params)
            state = tree_where(mask, new_state, state)
            task_state = task.merge_reset(mask, new_task_state, task_state)
            task_state = task.after_reset(state, task_state, mask)  # e.g. first images
            counters = counters.restarted_where(mask)
            obs = task.observe(state, task_state, counters.last_action)
            priv = task.privileged_state(state, task_state)
            return state, params, task_state, counters, obs, priv

        builds_rows = self._task_builds_rows
        spare_row = torch.zeros(1, dtype=torch.long, device=self.device)

        def put_but_spare(tree: Tensor, rows: Tensor, new: Tensor) -> Tensor:
            return index_put_rows(tree, rows[:-1], new[:-1])  # the finished rows, not the spare

        def reset_finished_rows(
            done, rows, noise, state, params, task_state, counters, final_obs, final_state
        ):
            """New episodes in the finished rows only, their draws given (pure).

            ``rows`` ``[k + 1]`` holds the finished rows and a spare one (row 0), so that the
            gathers of :func:`gathered_put` stay in bounds when no row finished.
            """
            slot = (done.cumsum(0) - 1).clamp_min(0)  # each finished row's index into rows
            put = gathered_put(done, slot)
            state, params, task_state, new_rows = start_rows(
                task, model, rows, noise, state, params, task_state, put
            )
            if builds_rows:  # e.g. obstacles and the first image of the new rows
                task_state = task.after_reset(state, task_state, done)
                new_rows = (new_rows[0], None)
            counters = counters.restarted_where(done)
            # row-major observations: a copy with the k rows written (the select of
            # gathered_put reads every row's slot, costly for wide rows); not the spare
            obs, priv = first_observation(
                task, rows, new_rows, task_state, counters.last_action, final_obs, final_state,
                put_but_spare,
            )  # fmt: skip
            return state, params, task_state, counters, obs, priv

        autoreset, multi_agent = self.config.autoreset, self.multi_agent
        clip, with_action = self.config.clip_actions, self.config.last_action_in_obs
        obs_with_grad = self.config.obs_with_grad

        def fused_step(
            state, params, task_state, counters, action, streams, bounds, normalized, check,
            pending=None,
        ):  # fmt: skip
            """Transition and the masked reset in one graph: no host sync (``compile=True``).

            ``action`` is normalized (clipped and rescaled here) if ``normalized``, else
            physical; ``check`` adds its finiteness flag to the outputs, which also reads the
            previous step's non-finite rows ``pending`` ``[N]`` (:class:`NonFiniteReport`).
            The reset draws expand from the keys of the rows' next episodes (row streams
            ``streams`` ``[N]``, :func:`episode_keys`).

            Renders twice (post-step images in ``evaluate``, first images in ``after_reset``):
            one shared cast of N + k views would give the graph a dynamic batch size, which
            compiles to slower code than two casts of static sizes.
            """
            finite = None
            if check:
                finite = torch.isfinite(action).all()
                if pending is not None:
                    finite = finite & torch.isfinite(pending.sum())
            u, a = physical_action(action, bounds, normalized, clip, with_action)
            state, t, outcome, final_obs, final_state = transition(
                state, params, task_state, counters.step_count, u, a
            )
            probe = nonfinite_probe(state, outcome, final_obs)
            outcome, nonfinite = guard_nonfinite(outcome, probe)
            done = outcome.terminated | outcome.truncated
            team_reward = outcome.reward.sum(-1) if multi_agent else outcome.reward[:, 0]
            episode_return = counters.episode_return + team_reward
            counters = _Counters(t, episode_return, a, counters.episode)
            task_state = outcome.task_state
            obs, priv = final_obs, final_state
            if row_reset:
                finished = done.nonzero().squeeze(1)  # host sync: rows-reset tasks, CPU only
                rows = torch.cat((finished, spare_row))  # [k + 1], a dynamic size
                keys = episode_keys(streams[rows], counters.episode[rows] + 1)
                state, params, task_state, counters, obs, priv = reset_finished_rows(
                    done, rows, reset_noise(keys), state, params, task_state,
                    counters, final_obs, final_state,
                )  # fmt: skip
            elif autoreset:
                state, params, task_state, counters, obs, priv = masked_reset(
                    done, streams, state, params, task_state, counters
                )
            if autoreset and randomizes:
                lo, hi = model.action_bounds(params)
                bounds = (lo, 0.5 * (hi - lo))
            step = _StepResult(
                outcome, final_obs, final_state, obs, priv, done, team_reward, episode_return, t,
                -outcome.loss, -outcome.loss.sum(-1) if multi_agent else None, nonfinite, probe,
            )  # fmt: skip
            public = public_step(step, multi_agent, obs_with_grad)
            # what the info dict reads besides `public` (fewer graph outputs to wrap)
            outcome = dataclasses.replace(
                outcome, loss_terms={}, reward_terms={}, task_state=None, cache=None
            )
            step = step._replace(outcome=outcome, final_obs=None, obs=None, priv=None)
            return state, params, task_state, counters, bounds, finite, step, public

        self._evolve = evolve
        self._transition = transition
        self._masked_reset = masked_reset
        self._fused_step = None
        if self.config.compile:
            cpp_wrapper = uses_cpp_wrapper(self.task)
            self._fused_step = PrivateCompiled(fused_step, cpp_wrapper)
            self._masked_reset = PrivateCompiled(masked_reset, cpp_wrapper)

    def _compiled_resets_rows(self) -> bool:
        """Whether compiled steps reset the finished rows only (:attr:`compiled_reset`)."""
        if self.compiled_reset not in ("auto", "rows", "masked"):
            raise ValueError(f"compiled_reset: auto, rows or masked, not {self.compiled_reset!r}")
        if self.compiled_reset == "auto":
            return resets_finished_rows(self.task, self.device)
        return self.compiled_reset == "rows"

    def _advance(
        self, action: Tensor, normalized: bool
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, dict]:
        """Step with the validated action ``[N, A, act]``, normalized or physical.

        Compiled steps rescale it in their graph (:func:`physical_action`).
        """
        # Per-step noise of the task's sensors (none for most tasks), drawn eagerly.
        self.task_state = self.task.prepare_step(self.task_state, self.generator)
        if self._fused_step is not None:
            step, public = self._advance_fused(action, normalized)
        else:
            u, a_obs = physical_action(
                action, (self.action_low, self.action_scale), normalized,
                self.config.clip_actions, self.config.last_action_in_obs,
            )  # fmt: skip
            step = self._advance_eager(u, a_obs)
            public = public_step(step, self.multi_agent, self.config.obs_with_grad)
        outcome, done = step.outcome, step.done
        episode = {"return": step.episode_return, "length": step.length, "success": outcome.success}
        episode.update(outcome.episode_stats or {})  # task statistics, e.g. racing gates
        info = {
            "nonfinite": step.nonfinite,
            "diff_reward": public.diff_reward,
            "state": public.state,
            "success": outcome.success,
            "reward_terms": public.reward_terms,
            "diff_reward_terms": public.diff_reward_terms,
            "final_obs": public.final_obs,
            "_final_obs": done,
            "final_state": step.final_state,
            "episode_stats": episode,
            "_episode_stats": done,
            "final_info": {"success": outcome.success},
            "_final_info": done,
            "reset_mask": done if self.config.autoreset else torch.zeros_like(done),
        }
        if self.multi_agent:
            info["team_reward"] = step.team_reward
            info["team_diff_reward"] = step.team_diff_reward
        return public.obs, public.reward, outcome.terminated, outcome.truncated, info

    def _advance_eager(self, u: Tensor, a_obs: Tensor | None) -> _StepResult:
        """Eager step: only the finished rows are reset (one ``nonzero`` host sync).

        A task that defers rendering casts the post-step images of every row and the first
        images of the reset rows together, after the reset (:meth:`Task.render_images`).
        """
        defer = self._defers_render
        post, t, outcome = self._evolve(
            self.state, self.params, self.task_state, self.counters.step_count, u, not defer
        )
        final_obs = None  # deferred images follow the reset; the state they show is checked
        if not defer:
            final_obs = self.task.observe(post, outcome.task_state, a_obs, cache=outcome.cache)
        probe = nonfinite_probe(post, outcome, final_obs)
        outcome, nonfinite = guard_nonfinite(outcome, probe)
        self._nonfinite.note(probe)
        done = outcome.terminated | outcome.truncated
        team_reward = outcome.reward.sum(-1) if self.multi_agent else outcome.reward[:, 0]
        episode_return = self.counters.episode_return + team_reward
        post_ts = outcome.task_state
        self.state, self.task_state = post, post_ts
        self.counters = _Counters(t, episode_return, a_obs, self.counters.episode)
        rows = None
        if self.config.autoreset:
            rows = done.nonzero().squeeze(1)  # host sync: reset work for these rows only
            if rows.shape[0] == 0:
                rows = None
        new_rows = None if rows is None else self._start_episodes(done, rows, render=not defer)
        if defer:
            reset = None if rows is None else (self.state, self.task_state, rows)
            post_ts, first_ts = self.task.render_images(post, post_ts, reset)
            self.task_state = post_ts if rows is None else first_ts
            final_obs = self.task.observe(post, post_ts, a_obs, cache=outcome.cache)
        final_state = self.task.privileged_state(post, post_ts)
        obs, priv = final_obs, final_state
        if rows is not None:
            obs, priv = self._first_observation(rows, new_rows, final_obs, final_state)
        return _StepResult(
            outcome, final_obs, final_state, obs, priv, done, team_reward, episode_return, t,
            -outcome.loss, -outcome.loss.sum(-1) if self.multi_agent else None, nonfinite, probe,
        )  # fmt: skip

    def _advance_fused(self, action: Tensor, normalized: bool) -> tuple[_StepResult, _PublicStep]:
        """Compiled step: the masked reset always runs, on draws expanded in the graph.

        Nothing of the env changes before the graph's finiteness flag was read.
        """
        check = self._check_in_graph
        pending = self._nonfinite.pending
        pending = self._finite_rows if pending is None else pending
        out = self._fused_step(
            self.state, self.params, self.task_state, self.counters, action, self._row_streams,
            (self.action_low, self.action_scale), normalized, check, pending,
        )  # fmt: skip
        if check and not bool(out[5]):  # host sync: the finiteness check
            rows = non_finite_rows(action)
            if rows:  # outputs discarded
                raise non_finite_action(rows, self._action_shape(), self.dtype)
            self._nonfinite.report(non_finite_rows(pending))
        self.state, self.params, self.task_state, self.counters, bounds = out[:5]
        self.action_low, self.action_scale = bounds
        self._nonfinite.note(out[6].probe)
        return out[6], out[7]

    def _warm_caches(self) -> None:
        """Run one eager transition (result discarded) before tracing.

        Lazily built per-device caches of the model and task then exist already; a cache filled
        inside the compiled graph fails its guards and forces recompiles.
        """
        hover = self.model.hover_action(self.params)
        last = self.counters.last_action  # zeros if observed (tasks concatenate it), else None
        with torch.no_grad():
            self._transition(
                self.state, self.params, self.task_state, self.counters.step_count, hover, last
            )

    def _reset_rows(self, mask: Tensor | None, reseeded: bool = False) -> tuple[Tensor, Tensor]:
        """Re-sample the episodes of ``mask`` rows (all rows when ``None``) with fresh state.

        Every row's episode index advances, except after a new seed (``reseeded``) or at
        construction, where the episodes start from index 0. Returns the new observation
        ``[N, A, D]`` and privileged state ``[N, S]``.
        """
        n, a = self.num_envs, self.n_agents
        if mask is not None and not self.config.compile:
            return self._reset_some(mask, mask.nonzero().squeeze(1))  # host sync
        if mask is None:  # first reset, or reset() of every env: no old state to merge with
            counters = _Counters.zeros(
                n, a, self.action_dim, self.device, self.dtype, self.config.last_action_in_obs
            )
            if not reseeded:
                counters = dataclasses.replace(counters, episode=self.counters.episode + 1)
            keys = episode_keys(self._row_streams, counters.episode)
            task_noise, param_noise = self._reset_noise(keys)
            start, self.task_state = self.task.episodes_from_noise(task_noise)
            self.params = self.model.params_from_noise(param_noise)
            self.state = self.model.initial_state(start, self.params)
            self.task_state = self.task.after_reset(self.state, self.task_state, None)
            self.counters = counters
            obs = self.task.observe(self.state, self.task_state, self.counters.last_action)
            priv = self.task.privileged_state(self.state, self.task_state)
        else:
            self.state, self.params, self.task_state, self.counters, obs, priv = self._masked_reset(
                mask, self._row_streams, self.state, self.params, self.task_state, self.counters
            )
        if mask is None or self.model.randomizes:
            self._update_action_bounds()
        return obs, priv

    def _update_action_bounds(self) -> None:
        """``action_low`` and ``action_scale`` of the current parameters (``[N, A, act_dim]``)."""
        lo, hi = self.model.action_bounds(self.params)
        self.action_low, self.action_scale = lo, 0.5 * (hi - lo)

    def _reset_some(self, mask: Tensor, rows: Tensor) -> tuple[Obs, Tensor]:
        """Eager reset of the rows ``rows`` ``[k]`` (``mask`` ``[N]`` as bool) only.

        For ``reset(options=...)``: every row is observed afterwards.
        """
        self._start_episodes(mask, rows)
        obs = self.task.observe(self.state, self.task_state, self.counters.last_action)
        return obs, self.task.privileged_state(self.state, self.task_state)

    def _start_episodes(
        self, mask: Tensor, rows: Tensor, render: bool = True
    ) -> tuple[Any, Any | None]:
        """New episodes in the rows ``rows`` ``[k]`` (``mask`` ``[N]`` as bool).

        Draws, episode sampling and initial states cost k rows, not N; the k new rows are
        copied into the batch out of place (differentiable). ``render=False``: the task's
        first images wait for :meth:`Task.render_images`. Returns the k rows' dynamics state
        and task state (``None`` where the task completes its rows in ``after_reset``).
        """
        keys = episode_keys(self._row_streams[rows], self.counters.episode[rows] + 1)
        noise = self._reset_noise(keys)
        self.state, self.params, task_state, new_rows = start_rows(
            self.task, self.model, rows, noise, self.state, self.params, self.task_state
        )
        if self._task_builds_rows:  # e.g. obstacles and the first image of the new rows
            if render:
                task_state = self.task.after_reset(self.state, task_state, mask)
            else:
                task_state = self.task.after_reset(self.state, task_state, mask, render=False)
            new_rows = (new_rows[0], None)  # completed in the batch: gathered when observed
        self.task_state = task_state
        self.counters = self.counters.restarted_where(mask)
        if self.model.randomizes:
            self._update_action_bounds()
        return new_rows

    def _first_observation(
        self, rows: Tensor, new_rows: tuple[Any, Any | None], final_obs: Obs, final_state: Tensor
    ) -> tuple[Obs, Tensor]:
        """The step's observation and privileged state (:func:`first_observation`)."""
        return first_observation(
            self.task, rows, new_rows, self.task_state, self.counters.last_action,
            final_obs, final_state,
        )  # fmt: skip

    def snapshot(self) -> dict[str, Any]:
        """Detached copies of everything a step may change (for tests and debugging)."""

        def copy(tree):
            return tree_map(lambda x: x.detach().clone(), tree)

        snap = {
            "state": copy(self.state),
            "params": copy(self.params),
            "task_state": copy(self.task_state),
            "counters": copy(self.counters),
            "generator": self.generator.get_state().clone(),
        }
        return snap


@dataclasses.dataclass(frozen=True)
class _Counters:
    """Per-env bookkeeping of the current episode."""

    step_count: Tensor  # [N] long, steps taken in the current episode
    episode_return: Tensor  # [N], sum of (team) rewards in the current episode
    last_action: Tensor | None  # [N, A, act_dim] normalized, zero after reset; None if unused
    episode: Tensor  # [N] long, index of the current episode since the last seed (reset draws)

    @staticmethod
    def zeros(
        n: int, a: int, act_dim: int, device: torch.device, dtype: torch.dtype, with_action: bool
    ) -> _Counters:
        """Counters of first episodes."""
        last = torch.zeros(n, a, act_dim, dtype=dtype, device=device) if with_action else None
        step_count = torch.zeros(n, dtype=torch.long, device=device)
        episode = torch.zeros(n, dtype=torch.long, device=device)
        return _Counters(step_count, torch.zeros(n, dtype=dtype, device=device), last, episode)

    def restarted_where(self, mask: Tensor) -> _Counters:
        """These counters with the rows of ``mask`` ``[N]`` at the start of their next episode."""
        last = self.last_action
        if last is not None:
            last = last.masked_fill(mask.view(-1, *([1] * (last.dim() - 1))), 0.0)
        return _Counters(
            self.step_count.masked_fill(mask, 0),
            self.episode_return.masked_fill(mask, 0.0),
            last,
            self.episode + mask,
        )


class _PublicStep(NamedTuple):
    """A step's outputs as the env returns them (no agent axis for single-agent tasks)."""

    obs: Obs  # next observation, detached unless obs_with_grad
    reward: Tensor  # [N(, A)] non-differentiable reward
    diff_reward: Tensor  # [N(, A)] −loss, graph-carrying
    reward_terms: dict[str, Tensor]  # name -> [N(, A)], detached
    diff_reward_terms: dict[str, Tensor]  # name -> [N(, A)], detached
    final_obs: Obs  # pre-reset observation, graph-carrying
    state: Tensor  # [N, S] next privileged state, detached


Put = Callable[[Any, Tensor, Any], Any]  # (batch tree, rows [k], k-row tree) -> merged tree


def index_put_rows(tree: Any, rows: Tensor, new: Any) -> Any:
    """The k rows ``new`` written into ``tree`` at ``rows`` (``index_copy``, out of place)."""
    if isinstance(tree, Tensor):
        return tree.index_copy(0, rows, new)
    return tree_put(tree, rows, new)


def gathered_put(done: Tensor, slot: Tensor) -> Put:
    """A merge for compiled steps: ``where(done, new[slot], tree)``, row-wise.

    ``slot`` ``[N]`` is each finished row's index into the k-row tree. A select keeps the
    layout of ``tree`` (a compiled ``index_copy`` returns contiguous tensors: the state's
    strides would change and the step recompile) and fuses into the step's kernel.
    """
    keep = ~done

    def put(tree: Any, rows: Tensor, new: Any) -> Any:
        # `tree` first: the result takes its strides (eager stride rules, kept by inductor)
        if isinstance(tree, Tensor):
            mask = keep.view(-1, *([1] * (tree.dim() - 1)))
            return torch.where(mask, tree, new.index_select(0, slot))
        return tree_where(keep, tree, tree_take(new, slot))

    return put


def start_rows(
    task: Task,
    model: Any,
    rows: Tensor,
    noise: tuple,
    state: Any,
    params: Any,
    task_state: Any,
    put: Put = index_put_rows,
) -> tuple[Any, Any, Any, tuple[Any, Any]]:
    """New episodes in the rows ``rows`` ``[k]`` from their reset draws ``noise`` (pure).

    Returns the merged ``(state, params, task_state)`` and the k rows' ``(state, task_state)``;
    ``put`` merges the k rows into the batch, out of place (differentiable).
    """
    task_noise, param_noise = noise
    start, new_task_state = task.episodes_from_noise(task_noise)
    if model.randomizes:
        new_params = model.params_from_noise(param_noise)
        params = put(params, rows, new_params)
    else:  # not randomized: every row holds the same (default) values, row 0 serves all
        k = rows.shape[0]
        new_params = tree_map(lambda x: x[:1].expand(k, *x.shape[1:]), params)
    new_state = model.initial_state(start, new_params)
    state = put(state, rows, new_state)
    task_state = put(task_state, rows, new_task_state)
    return state, params, task_state, (new_state, new_task_state)


def first_observation(
    task: Task,
    rows: Tensor,
    new_rows: tuple[Any, Any | None],
    task_state: Any,
    last_action: Tensor | None,
    final_obs: Obs,
    final_state: Tensor,
    put: Put = index_put_rows,
) -> tuple[Obs, Tensor]:
    """The step's observation and privileged state after the rows ``rows`` reset (pure).

    The new episodes' first ones in ``rows`` (``new_rows`` from :func:`start_rows`; a ``None``
    task state is gathered from the merged ``task_state``), the pre-reset ``final_obs`` /
    ``final_state`` (reused, not recomputed) elsewhere.
    """
    k = rows.shape[0]
    new_state, new_task_state = new_rows
    if new_task_state is None:
        new_task_state = tree_take(task_state, rows)
    last = None if last_action is None else last_action.new_zeros(k, *last_action.shape[1:])
    obs_k = task.observe(new_state, new_task_state, last)
    if isinstance(final_obs, dict):
        obs = {key: put(v, rows, obs_k[key]) for key, v in final_obs.items()}
    else:
        obs = put(final_obs, rows, obs_k)
    priv_k = task.privileged_state(new_state, new_task_state)
    return obs, put(final_state, rows, priv_k)


def public_step(step: _StepResult, multi_agent: bool, obs_with_grad: bool) -> _PublicStep:
    """The public shapes of a step's outputs (pure: compiled steps compute it in their graph)."""
    squeeze = _identity if multi_agent else _squeeze_agent
    outcome = step.outcome
    obs = map_obs(squeeze, step.obs)
    return _PublicStep(
        obs if obs_with_grad else map_obs(Tensor.detach, obs),
        squeeze(outcome.reward),
        squeeze(step.diff_reward),
        {k: squeeze(v) for k, v in outcome.reward_terms.items()},
        {k: squeeze(v.detach()) for k, v in outcome.loss_terms.items()},
        map_obs(squeeze, step.final_obs),
        step.priv.detach(),
    )


class _StepResult(NamedTuple):
    """What one step produced, before the info dict is assembled."""

    outcome: StepOutcome
    final_obs: Obs  # pre-reset observation, graph-carrying (compiled: None, see _PublicStep)
    final_state: Tensor  # pre-reset privileged state, graph-carrying
    obs: Obs  # next observation (new episode for reset rows; compiled: None)
    priv: Tensor  # next privileged state (compiled: None)
    done: Tensor  # [N] bool
    team_reward: Tensor  # [N]
    episode_return: Tensor  # [N], including this step
    length: Tensor  # [N] long, steps of the episode including this step
    diff_reward: Tensor  # [N, A], −loss, graph-carrying
    team_diff_reward: Tensor | None  # [N], summed over agents (multi-agent tasks)
    nonfinite: Tensor  # [N] bool, rows with NaN or inf after the step (guard_nonfinite)
    probe: Tensor  # [N], NaN in those rows, 0 elsewhere (nonfinite_probe)


def tensor_leaves(tree: Any) -> list[Tensor]:
    """The floating-point tensors of a tensor, dict, tuple or dataclass tree (``None`` skipped)."""
    if isinstance(tree, Tensor):
        return [tree] if tree.is_floating_point() else []
    if isinstance(tree, dict):
        values = list(tree.values())
    elif isinstance(tree, (tuple, list)):
        values = list(tree)
    elif dataclasses.is_dataclass(tree):
        values = [getattr(tree, f.name) for f in dataclasses.fields(tree)]
    else:
        return []
    return [x for v in values for x in tensor_leaves(v)]


def nonfinite_probe(state: Any, outcome: StepOutcome, obs: Obs | None) -> Tensor:
    """``[N]``: NaN in the rows with NaN or inf in the reward, loss or ``obs``; else 0.

    What a step returns is checked, not every dynamics leaf: each leaf of the post-step
    ``state`` reaches the observation or the loss within the step (positions, velocities and
    attitude directly, thrust, rotor and rate states through the integration), and the few
    returned tensors cost far fewer ops than the whole state. Without an observation (tasks
    that cast their images after the reset) the ``state`` leaves stand in for it. One
    concatenation and one reduction; ``x * 0`` is NaN exactly for NaN and ±inf (a plain sum
    could overflow). Outside autograd: it steers no gradient.
    """
    with torch.no_grad():
        leaves = tensor_leaves((outcome.reward, outcome.loss, state if obs is None else obs))
        parts = [_components(x) for x in leaves]
        return (torch.cat(parts, dim=0) * 0.0).sum((0, 2))


def _components(x: Tensor) -> Tensor:
    """An ``[N, A, ...]`` tensor as a ``[k, N, A]`` view (``[N, A]``: k = 1).

    Component-major, as the state's leaves are stored: the concatenation copies whole blocks.
    """
    if x.dim() == 3:
        return x.permute(2, 0, 1)
    return x.unsqueeze(0) if x.dim() == 2 else x.flatten(2).permute(2, 0, 1)


def guard_nonfinite(outcome: StepOutcome, probe: Tensor) -> tuple[StepOutcome, Tensor]:
    """``outcome`` with the rows of ``probe`` that are NaN terminated, and those rows' mask ``[N]``.

    Their reward and loss become 0 through a select (a product with a mask would keep NaN), so
    they cannot poison a batch; finite rows keep their values and gradient paths.
    """
    bad = probe.isnan()
    rows = bad.unsqueeze(1)  # against [N, A]
    guarded = dataclasses.replace(
        outcome,
        terminated=outcome.terminated | bad,
        truncated=outcome.truncated & ~bad,
        reward=torch.where(rows, 0.0, outcome.reward),
        loss=torch.where(rows, 0.0, outcome.loss),
    )
    return guarded, bad


def bytes_per_env(task_cls: type[Task], config: EnvConfig, model: Any) -> int:
    """An estimate from below of one env's memory, from a one-env probe of the task.

    A step keeps about ten copies of a row's observation, privileged state and action alive
    (the graph, reset rows, info); counting six keeps the estimate below every task's
    measured use, so a batch that fits is never rejected.
    """
    probe = task_cls(
        dataclasses.replace(config, num_envs=1), model, torch.device("cpu"), config.torch_dtype
    )
    bounds = probe.observation_bounds()
    parts = bounds.values() if isinstance(bounds, dict) else [bounds]
    n_agents = probe.n_agents
    obs = sum(np.size(low) for low, _ in parts) * n_agents
    values = obs + probe.state_dim + n_agents * model.action_dim
    return 6 * values * config.torch_dtype.itemsize
