"""The learner base: config, rollout through the env contract, API, logging and checkpoints.

Every learner is used the same way::

    learner = SHAC(env, SHACConfig(rollout_steps=32))
    learner.learn(total_steps=5_000_000)
    learner.save("shac.pt")
    learner = SHAC.load("shac.pt", env)
    stats = learner.evaluate(eval_env, episodes=256)   # success_rate, return, length
    action = learner.policy(obs)                       # nn.Module: obs -> normalized action

Learners use the env's public contract only (DESIGN.md section 4): ``reset``, ``step``,
``detach``, the spaces and the ``info`` keys ``diff_reward``, ``final_obs``, ``final_state``,
``state``, ``reset_mask``, ``episode`` / ``_episode``, ``reward_terms``, ``diff_reward_terms``
(multi-agent: ``global_state`` / ``final_global_state`` when the env provides them, else
``state`` / ``final_state``).

Units: the loss of a single-agent env is ``[N]``; a multi-agent env gives ``[N, A]``, kept per
agent, or summed to the team loss ``[N]`` when the critic is centralized.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from diffaero_envs.learners.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from diffaero_envs.learners.distributed import DistContext
from diffaero_envs.learners.evaluation import evaluate_policy
from diffaero_envs.learners.logger import MetricAccumulator, TrainLogger
from diffaero_envs.learners.networks import (
    ENCODERS,
    Actor,
    Network,
    Normalizer,
    Obs,
    ObsLayout,
    hidden_scope,
    recurrent_networks,
)
from diffaero_envs.learners.rollout import (
    Rollout,
    critic_state,
    map_obs,
    obs_state,
    stack_obs,
)
from diffaero_envs.learners.signals import StopRequest, active_stop, interrupt_guard

__all__ = [
    "Learner",
    "LearnerConfig",
    "NonFiniteGradientError",
    "Rollout",
    "evaluate_policy",
    "map_obs",
    "stack_obs",
]

LR_SCHEDULES = ("constant", "linear", "cosine")

Callback = Callable[["Learner", "dict[str, float] | None"], "bool | None"]
_PARTS = {"actor": 1, "critic": 2}  # bit of each optimizer in the per-update non-finite flags


class NonFiniteGradientError(RuntimeError):
    """Gradients were non-finite for ``nonfinite_patience`` updates in a row."""


@dataclass(frozen=True)
class LearnerConfig:
    """Options shared by every learner (SPEC.md 9.2 gives the defaults).

    Attributes:
        rollout_steps: T, env steps per rollout; gradients are truncated at each rollout.
        actor_lr: Adam learning rate of the actor.
        actor_grad_clip: global gradient-norm clip of the actor (``None``: off).
        lr_schedule: ``"constant"``, or ``"linear"`` / ``"cosine"`` annealing of every
            learning rate (actor and critic) from its configured value to
            ``lr_final_ratio`` times it over ``lr_schedule_steps`` env steps, then held.
        lr_schedule_steps: env steps of the annealing (needed unless ``"constant"``).
        lr_final_ratio: learning-rate factor at the end of the annealing.
        stochastic: tanh-Gaussian actor (``True``) or deterministic ``tanh`` actor.
        entropy_weight: ``w_H`` of the entropy term (stochastic actors only).
        encoder: actor encoder, one of ``"mlp"``, ``"cnn"``, ``"rnn"``, ``"rcnn"``.
        hidden_sizes: MLP head widths.
        rnn_hidden: GRU width of recurrent encoders.
        normalize_obs: running mean/std normalization of the state vector.
        adam_betas: Adam β.
        adam_eps: Adam ε.
        seed: seed of the initial weights, the exploration noise and the env resets.
        log_dir: TensorBoard directory (``None``: no TensorBoard).
        log_interval: iterations between log lines (one host synchronisation each).
        progress: show a progress bar (tqdm if installed) or print log lines.
        nonfinite_patience: K; an update whose gradient norm or loss is non-finite is
            applied as a zero gradient (and counted in the log as ``nonfinite_updates``);
            K such updates in a row raise :class:`NonFiniteGradientError`. Checked every
            K iterations and at log lines (one small host read each).
        compile: the fast training step: every network's forward runs as one
            ``torch.compile`` d graph with an AOTAutograd backward (one autograd node per
            call), and Adam is the fused kernel. The same updates as eager, up to the rounding
            of fused kernels; the first iterations pay the compilation (tens of seconds on a
            CPU). Pair it with the env's own ``compile=True`` for a compiled transition.

    """

    rollout_steps: int = 32
    actor_lr: float = 1e-3
    actor_grad_clip: float | None = 1.0
    lr_schedule: str = "constant"
    lr_schedule_steps: int | None = None
    lr_final_ratio: float = 0.0
    stochastic: bool = False
    entropy_weight: float = 0.0
    encoder: str = "mlp"
    hidden_sizes: tuple[int, ...] = (256, 128)
    rnn_hidden: int = 512
    normalize_obs: bool = False
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    seed: int = 0
    log_dir: str | None = None
    log_interval: int = 10
    progress: bool = True
    nonfinite_patience: int = 5
    compile: bool = False

    def __post_init__(self) -> None:
        for name in ("rollout_steps", "rnn_hidden", "log_interval", "nonfinite_patience"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        for name in ("actor_lr", "adam_eps"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if self.entropy_weight < 0:
            raise ValueError(f"entropy_weight must be >= 0, got {self.entropy_weight}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        steps = self.lr_schedule_steps
        if self.lr_schedule != "constant" and (
            isinstance(steps, bool) or not isinstance(steps, int) or steps < 1
        ):
            raise ValueError(
                f"lr_schedule {self.lr_schedule!r} needs lr_schedule_steps >= 1, got {steps!r}"
            )
        if not 0.0 <= self.lr_final_ratio <= 1.0:
            raise ValueError(f"lr_final_ratio must be in [0, 1], got {self.lr_final_ratio}")
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        object.__setattr__(self, "adam_betas", tuple(float(b) for b in self.adam_betas))

    def to_dict(self) -> dict[str, Any]:
        """Plain-type dict of the fields (stored in checkpoints)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], **overrides: Any) -> LearnerConfig:
        """Rebuild a config, rejecting unknown keys (e.g. from another learner)."""
        merged = {**values, **overrides}
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(merged) - names)
        if unknown:
            raise TypeError(f"unknown {cls.__name__} keys {unknown}; valid: {sorted(names)}")
        tuples = {k: tuple(v) for k, v in merged.items() if isinstance(v, list)}
        return cls(**{**merged, **tuples})


class Learner:
    """Base class of BPTT, SHAC and SHA2C: ``Learner(env, config)``, ``learn``, ``save``, ...

    Args:
        env: a batched vector env of this package (torch in/out, DESIGN.md section 4).
        config: the learner's config dataclass (defaults if ``None``).
        **overrides: config fields to replace, e.g. ``rollout_steps=16``.

    """

    config_cls: ClassVar[type[LearnerConfig]] = LearnerConfig
    registry: ClassVar[dict[str, type[Learner]]] = {}
    uses_critic: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        Learner.registry[cls.__name__] = cls

    def __init__(self, env: Any, config: LearnerConfig | None = None, **overrides: Any) -> None:
        config = self.config_cls() if config is None else config
        if not isinstance(config, self.config_cls):
            raise TypeError(
                f"{type(self).__name__} needs a {self.config_cls.__name__}, "
                f"got {type(config).__name__}"
            )
        self.config = dataclasses.replace(config, **overrides) if overrides else config
        self.env = env
        self.device = torch.device(getattr(env, "device", "cpu"))
        self.dist = DistContext.current()
        self.num_envs = int(env.num_envs)
        self.obs_space = env.single_observation_space
        self.act_dim = int(env.single_action_space.shape[-1])
        self.layout = ObsLayout(self.obs_space)
        self.iteration = 0
        self.env_steps = 0
        self.history: list[dict[str, float]] = []
        init = torch.Generator().manual_seed(self.config.seed)  # same weights on every rank
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(_seed_of(self.config.seed, self.dist.rank, 0)))
        self.obs_normalizer = (
            Normalizer(self.layout.state_dim) if self.config.normalize_obs else None
        )
        actor_net = self._network(self.obs_space, self.act_dim, init)
        self.actor = Actor(actor_net, self.config.stochastic).to(self.device)
        self.actor_optim = self._adam(self.actor.parameters(), self.config.actor_lr)
        self._build(init)
        for module in self.modules().values():
            self.dist.broadcast_module(module)
        if self.config.compile:
            for net in _networks(*self.modules().values()):
                net.compile_step()
        self._obs: Obs | None = None
        self._critic_state: Tensor | None = None
        self._acc = MetricAccumulator()
        self._consistent = True  # False from an update's start until its counters are counted
        self._reset_nonfinite()

    # -- construction helpers ---------------------------------------------------------------
    def _network(
        self,
        space: Any,
        out_dim: int,
        generator: torch.Generator,
        encoder: str | None = None,
        hidden_sizes: tuple[int, ...] | None = None,
        normalizer: Normalizer | None | str = "obs",
    ) -> Network:
        norm = self.obs_normalizer if normalizer == "obs" else normalizer
        return Network(
            space,
            out_dim,
            self.config.encoder if encoder is None else encoder,
            self.config.hidden_sizes if hidden_sizes is None else hidden_sizes,
            self.config.rnn_hidden,
            norm,
            generator,
        )

    def _adam(self, params: Any, lr: float) -> torch.optim.Adam:
        c = self.config
        # fused: one kernel over all parameters instead of ~10 ops each (same arithmetic)
        fused = True if c.compile else None
        optim = torch.optim.Adam(params, lr=lr, betas=c.adam_betas, eps=c.adam_eps, fused=fused)
        for group in optim.param_groups:
            group["base_lr"] = lr  # the scheduled rate is base_lr · lr_factor()
        return optim

    def lr_factor(self, env_steps: int | None = None) -> float:
        """The learning-rate factor of ``lr_schedule`` at ``env_steps`` (default: now)."""
        c = self.config
        if c.lr_schedule == "constant":
            return 1.0
        done = min(1.0, (self.env_steps if env_steps is None else env_steps) / c.lr_schedule_steps)
        shape = 1.0 - done if c.lr_schedule == "linear" else 0.5 * (1.0 + math.cos(math.pi * done))
        return c.lr_final_ratio + (1.0 - c.lr_final_ratio) * shape

    def _apply_lr_schedule(self) -> None:
        """Set every optimizer's rate to its configured value times :meth:`lr_factor`."""
        if self.config.lr_schedule == "constant":
            return
        factor = self.lr_factor()
        for optim in self.optimizers().values():
            for group in optim.param_groups:
                group["lr"] = group["base_lr"] * factor

    def _build(self, generator: torch.Generator) -> None:
        """Build the learner's other networks and optimizers (critics)."""

    def modules(self) -> dict[str, nn.Module]:
        """The learner's networks by name (saved in checkpoints)."""
        return {"actor": self.actor}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """The learner's optimizers by name (saved in checkpoints)."""
        return {"actor": self.actor_optim}

    def normalizers(self) -> list[tuple[Normalizer, str]]:
        """Every normalizer with its data source: ``"obs"`` (state vector) or ``"critic"``."""
        return [] if self.obs_normalizer is None else [(self.obs_normalizer, "obs")]

    @property
    def policy(self) -> Actor:
        """The deterministic policy: an ``nn.Module`` from observation to normalized action."""
        return self.actor

    @property
    def steps_per_iteration(self) -> int:
        """Env steps of one iteration over all ranks: ``N · T · world_size``."""
        return self.num_envs * self.config.rollout_steps * self.dist.world_size

    # -- training ---------------------------------------------------------------------------
    def learn(
        self, total_steps: int, callback: Callback | None = None, reset: bool | None = None
    ) -> Learner:
        """Train for ``total_steps`` env steps (all ranks together), then return ``self``.

        Args:
            total_steps: env steps of this call, rounded up to whole iterations.
            callback: ``callback(learner, log)`` after every iteration, with ``log`` the logged
                floats on log iterations (else ``None``); returning ``False`` stops training.
            reset: reset the env first (seeded by the config seed, the rank and the iteration
                count). ``None``: only on the first call, so consecutive calls continue the
                same episodes. A learner restored with :meth:`load` resets on its first call,
                so it repeats exactly the updates of the saved learner after :meth:`reset`.

        Training stops between two updates (never inside one) when a
        :class:`~diffaero_envs.learners.signals.StopRequest` is active and a signal arrived;
        without one, a first Ctrl-C is deferred to the end of the current update and then
        raised as ``KeyboardInterrupt``, so the learner can still be saved.

        Raises:
            NonFiniteGradientError: ``nonfinite_patience`` updates in a row had a non-finite
                gradient or loss.

        """
        if reset or (reset is None and self._obs is None):
            self.reset()
        iterations = max(1, math.ceil(total_steps / self.steps_per_iteration))
        logger = TrainLogger(
            iterations, self.config.log_dir, self.config.progress, self.dist.is_main
        )
        start, steps0 = time.perf_counter(), self.env_steps
        outer = active_stop()  # a caller's StopRequest, else Ctrl-C deferred to a boundary
        guard = contextlib.nullcontext(outer) if outer is not None else interrupt_guard()
        with guard as stop:
            try:
                for i in range(iterations):
                    self._apply_lr_schedule()
                    self._counted_update()
                    logger.step()
                    log = None
                    if self.iteration % self.config.log_interval == 0 or i == iterations - 1:
                        log = self._acc.flush()
                        elapsed = time.perf_counter() - start
                        log.update(
                            fps=(self.env_steps - steps0) / max(elapsed, 1e-9),
                            env_steps=float(self.env_steps),
                            iteration=float(self.iteration),
                            time=elapsed,
                        )
                    self._check_nonfinite(log)
                    if log is not None:
                        self.history.append(log)
                        logger.log(log, self.env_steps)
                    if callback is not None and callback(self, log) is False:
                        break
                    if self._stop_requested(stop):
                        if stop is not outer:
                            raise KeyboardInterrupt  # deferred from inside the update
                        break
            finally:
                logger.close()
        return self

    def _counted_update(self) -> None:
        """One :meth:`update` and its counters, as one step for :meth:`save`."""
        self._consistent = False
        self._update_flags.zero_()
        self._acc.add(self.update())
        self.iteration += 1
        self.env_steps += self.steps_per_iteration
        self._count_nonfinite()
        self._consistent = True

    def _stop_requested(self, stop: StopRequest) -> bool:
        """Whether to stop at this boundary; all ranks agree (a rank alone would deadlock)."""
        if not self.dist.enabled:
            return stop.requested
        flag = torch.tensor(float(stop.requested), device=self.device)
        return bool(self.dist.all_reduce_sum(flag).item() > 0)  # host sync: distributed only

    # -- non-finite updates -----------------------------------------------------------------
    def _reset_nonfinite(self) -> None:
        # streak, non-finite updates since the last log, parts seen (bits), iteration hitting K
        self._nonfinite = torch.tensor([0, 0, 0, -1], dtype=torch.long, device=self.device)
        self._update_flags = torch.zeros((), dtype=torch.long, device=self.device)

    def _count_nonfinite(self) -> None:
        """Fold this update's flags into the streak, kept on the device (no host sync)."""
        bad = (self._update_flags != 0).long()
        streak, count, parts, hit = self._nonfinite.unbind()
        streak = (streak + 1) * bad
        reached = (streak >= self.config.nonfinite_patience) & (hit < 0)
        hit = torch.where(reached, torch.full_like(hit, self.iteration), hit)
        self._nonfinite = torch.stack([streak, count + bad, parts | self._update_flags, hit])

    def _check_nonfinite(self, log: dict[str, float] | None) -> None:
        """Raise after K non-finite updates in a row; report skipped ones in ``log``."""
        patience = self.config.nonfinite_patience
        if log is None and self.iteration % patience != 0:
            return
        streak, count, parts, hit = self._nonfinite.tolist()  # host sync: every K iterations
        names = [name for name, bit in _PARTS.items() if parts & bit] or ["actor"]
        if hit >= 0:
            raise NonFiniteGradientError(self._nonfinite_message(hit, names))
        if log is None or count == 0:
            return
        log["nonfinite_updates"] = float(count)
        self._nonfinite[1:3] = torch.tensor([0, 0], device=self.device)
        warnings.warn(
            f"{type(self).__name__}: {count} update(s) before iteration {self.iteration} had a "
            f"non-finite {'/'.join(names)} gradient or loss and were applied as zero "
            f"gradients; {patience} in a row raise NonFiniteGradientError",
            RuntimeWarning,
            stacklevel=3,
        )

    def _nonfinite_message(self, hit: int, names: list[str]) -> str:
        k = self.config.nonfinite_patience
        return (
            f"{type(self).__name__}: the {'/'.join(names)} gradient or loss was non-finite "
            f"(NaN or inf) for {k} updates in a row (iterations {hit - k + 1} to {hit}, "
            f"detected at iteration {self.iteration}); they were applied as zero gradients, so "
            "training had stopped. This usually means the rollout itself became non-finite: "
            "unstable dynamics or task parameters (e.g. a near-zero mass or inertia, an EMA "
            "factor above 2, drag or lag rates too stiff for dt, n_substeps and the "
            "integrator), or a learning rate too high. Check the env's parameters and the "
            f"logged 'loss' and 'reward', lower the learning rates, or raise "
            f"nonfinite_patience (now {k})."
        )

    def update(self) -> dict[str, Tensor]:
        """One iteration: rollout and updates; returns scalar metric tensors."""
        raise NotImplementedError

    def reset(self) -> None:
        """Reset the env (seeded by config seed, rank and iteration) and all hidden states."""
        seed = int(_seed_of(self.config.seed, self.dist.rank, self.iteration))
        obs, info = self.env.reset(seed=seed)
        self._obs = obs
        self._critic_state = critic_state(info, final=False)
        for net in recurrent_networks(*self.modules().values()):
            net.reset_hidden()

    # -- rollout hooks (overridden by the critic learners) -----------------------------------
    def _units(self, x: Tensor) -> Tensor:
        """Per-env or per-agent values ``[N(, A)]`` in the learner's loss units."""
        return x

    def _critic_input(self, obs: Obs, state: Tensor) -> Obs | None:
        """What the critic sees at a step (``None``: no critic)."""
        return None

    def _before_step(self, critic_input: Obs | None) -> Tensor | None:
        """Advance recurrent critics on the step's input; returns the critic's prior hidden."""
        return None

    def _terminal_input(self, info: dict[str, Any]) -> tuple[Obs, Tensor | None] | None:
        """What the bootstrap critic reads after a step: ``(final input, its hidden)``.

        ``None``: no critic. Gathered at every step, evaluated once by :meth:`_terminal`.
        """
        return None

    def _terminal(
        self, finals: list[tuple[Obs, Tensor | None]]
    ) -> tuple[Tensor | None, Tensor | None]:
        """``[T, *U]`` ``(value added to the actor loss (graph), V⁺ for the targets)``."""
        return None, None

    def _reset_hidden(self, mask: Tensor) -> None:
        for net in recurrent_networks(*self.modules().values()):
            net.reset_hidden(mask)

    def _rollout(self) -> Rollout:
        """T steps of the current policy through the env, keeping the graph of the losses."""
        if self._obs is None:
            self.reset()
        self.env.detach()
        for net in recurrent_networks(*self.modules().values()):
            net.detach_hidden()
        losses, rewards, terms, truncs, ents, finals = [], [], [], [], [], []
        inputs, hiddens, states = [], [], []
        term_sums: dict[str, Tensor] = {}
        for _ in range(self.config.rollout_steps):
            obs = self._obs
            c_in = self._critic_input(obs, self._critic_state)
            hiddens.append(self._before_step(c_in))
            inputs.append(c_in)
            states.append(obs_state(obs))
            action, entropy = self.actor.sample(obs, self.generator)
            obs, reward, terminated, truncated, info = self.env.step(action)
            losses.append(self._units(-info["diff_reward"]))
            rewards.append(self._units(reward.detach()))
            terms.append(terminated)
            truncs.append(truncated)
            if entropy is not None:
                ents.append(self._units(entropy))
            finals.append(self._terminal_input(info))
            self._accumulate_step(info, term_sums)
            self._obs = obs
            self._critic_state = critic_state(info, final=False)
            self._reset_hidden(info["reset_mask"])
        self._acc.add({k: v / self.config.rollout_steps for k, v in term_sums.items()})
        # The bootstrap critic's parameters are fixed during the rollout, so its T calls are
        # one [T·N] call: the same values and gradients, T times fewer ops and autograd nodes.
        tvals, nvals = (None, None) if finals[0] is None else self._terminal(finals)
        return Rollout(
            torch.stack(losses),
            torch.stack(rewards),
            torch.stack(terms),
            torch.stack(truncs),
            torch.stack(ents) if ents else None,
            tvals,
            nvals,
            inputs,
            hiddens,
            states,
        )

    def _accumulate_step(self, info: dict[str, Any], sums: dict[str, Tensor]) -> None:
        """Add one step's reward terms and finished-episode statistics to the logs."""
        for prefix, key in (("reward_terms", "reward_terms"), ("loss_terms", "diff_reward_terms")):
            for name, value in info.get(key, {}).items():
                k = f"{prefix}/{name}"
                v = value.detach().float().mean()
                sums[k] = v if k not in sums else sums[k] + v
        if "episode_stats" in info:
            self._acc.add_episodes(info["episode_stats"], info["_episode_stats"])

    # -- update helpers ---------------------------------------------------------------------
    def _actor_step(self, loss: Tensor) -> Tensor:
        """Backward, all-reduce, clip and apply the actor gradient; returns its norm."""
        return self._optimizer_step(
            loss, self.actor_optim, list(self.actor.parameters()), self.config.actor_grad_clip
        )

    def _optimizer_step(
        self,
        loss: Tensor,
        optim: torch.optim.Optimizer,
        params: list[nn.Parameter],
        clip: float | None,
        part: str = "actor",
    ) -> Tensor:
        """Backward, all-reduce, clip and step; a non-finite gradient or loss is zeroed.

        The zeroed step is flagged on the device under ``part`` (``"actor"`` / ``"critic"``)
        for the non-finite streak of :meth:`learn`; nothing is read on the host here.
        """
        optim.zero_grad(set_to_none=True)
        loss.backward()
        self.dist.average_gradients(params)
        with_grad = [p for p in params if p.grad is not None]
        norm = nn.utils.clip_grad_norm_(with_grad, clip if clip is not None else math.inf)
        loss_bad = (~torch.isfinite(loss.detach())).any().float()
        loss_bad = self.dist.all_reduce_sum(loss_bad)  # every rank zeroes the same steps
        finite = torch.isfinite(norm) & (loss_bad == 0)
        for p in with_grad:
            p.grad = torch.where(finite, p.grad, torch.zeros_like(p.grad))
        optim.step()
        self._update_flags |= torch.where(finite, 0, _PARTS[part])
        return norm

    def _update_normalizers(self, rollout: Rollout) -> None:
        """Merge this rollout's inputs into the running statistics (all ranks alike)."""
        reduce = self.dist.all_reduce_sum if self.dist.enabled else None
        for norm, source in self.normalizers():
            if source == "obs":
                data = torch.stack(rollout.actor_states)
            else:
                data = obs_state(stack_obs(rollout.critic_inputs))
            norm.update(data, reduce)

    # -- evaluation, checkpoints ------------------------------------------------------------
    def evaluate(self, env: Any, episodes: int = 64, seed: int | None = None) -> dict[str, float]:
        """Success rate, mean return and mean length of the deterministic policy on ``env``.

        Use a separate env: evaluating on the training env would disturb the training rollout.
        """
        with hidden_scope(self.actor):
            return evaluate_policy(self.actor, env, episodes, seed)

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs (see :mod:`diffaero_envs.learners.checkpoint`)."""
        return {
            "algorithm": type(self).__name__,
            "config": self.config.to_dict(),
            "modules": {k: m.state_dict() for k, m in self.modules().items()},
            "optimizers": {k: o.state_dict() for k, o in self.optimizers().items()},
            "generator": self.generator.get_state(),
            "counters": {"iteration": self.iteration, "env_steps": self.env_steps},
            "spaces": {"observation": str(self.obs_space), "action_dim": self.act_dim},
            "package_version": _package_version(),
        }

    def load_state_dict(self, payload: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved (the env itself is not part of it).

        Raises:
            ValueError: the payload was trained on other spaces.
            CheckpointError: the payload lacks networks or optimizers of this learner, or
                their tensors do not fit.

        """
        saved_obs = payload["spaces"]["observation"]
        if saved_obs != str(self.obs_space) or payload["spaces"]["action_dim"] != self.act_dim:
            raise ValueError(
                f"checkpoint was trained on observation space {saved_obs} with "
                f"{payload['spaces']['action_dim']} actions; this env has {self.obs_space} "
                f"with {self.act_dim}"
            )
        for key, wanted in (("modules", self.modules()), ("optimizers", self.optimizers())):
            missing = sorted(set(wanted) - set(payload[key]))
            if missing:
                raise CheckpointError(
                    f"the checkpoint's {key!r} lack {missing} (this {type(self).__name__} "
                    f"has {sorted(wanted)})"
                )
        try:
            self._restore(payload)
        except (RuntimeError, ValueError, KeyError, TypeError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise CheckpointError(
                f"the checkpoint does not fit this {type(self).__name__} ({first}); were "
                "architecture options (hidden_sizes, encoder, ...) overridden?"
            ) from exc
        self._consistent = True

    def _restore(self, payload: dict[str, Any]) -> None:
        for k, m in self.modules().items():
            m.load_state_dict(payload["modules"][k])
        for k, o in self.optimizers().items():
            bases = [g.get("base_lr") for g in o.param_groups]
            o.load_state_dict(payload["optimizers"][k])
            for group, base in zip(o.param_groups, bases, strict=True):
                group["base_lr"] = base  # this config's rates (a checkpoint may predate them)
        self.generator.set_state(payload["generator"])
        self.iteration = int(payload["counters"]["iteration"])
        self.env_steps = int(payload["counters"]["env_steps"])

    def save(self, path: str | Path) -> Path | None:
        """Write a checkpoint (rank 0 only; other ranks return ``None``).

        Raises:
            CheckpointError: the learner is inside an update, or an exception (e.g. a second
                Ctrl-C) escaped one: its networks may be an optimizer step ahead of its
                counters. ``learn`` defers the first Ctrl-C to the end of the update.

        """
        if not self._consistent:
            raise CheckpointError(
                f"cannot save {type(self).__name__} to {path}: update {self.iteration + 1} did "
                "not finish (it is running, or an exception escaped it), so the networks may "
                "be an optimizer step ahead of the counters; save between iterations, e.g. "
                "from a learn() callback or after learn() returns"
            )
        if not self.dist.is_main:
            return None
        return save_checkpoint(path, self.state_dict())

    @classmethod
    def load(cls, path: str | Path, env: Any, **overrides: Any) -> Learner:
        """Rebuild a learner on ``env`` from a checkpoint; ``overrides`` replace config fields.

        ``Learner.load`` picks the saved algorithm; ``SHAC.load`` insists on SHAC.

        Raises:
            FileNotFoundError: no file at ``path``.
            CheckpointError: the file is not an intact, complete checkpoint of a known learner
                (see :func:`~diffaero_envs.learners.checkpoint.load_checkpoint`).
            ValueError: it holds another algorithm than ``cls`` or was trained on other spaces.

        """
        payload = load_checkpoint(path, map_location=getattr(env, "device", "cpu"))
        algo = payload["algorithm"]
        target = Learner.registry.get(algo)
        if target is None:
            known = sorted(Learner.registry)
            raise CheckpointError(f"{path}: checkpoint algorithm {algo!r} is unknown ({known})")
        if cls is not Learner and target is not cls:
            raise ValueError(f"{path} holds a {algo} checkpoint, not {cls.__name__}")
        config = target.config_cls.from_dict(payload["config"], **overrides)
        learner = target(env, config)
        try:
            learner.load_state_dict(payload)
        except CheckpointError as exc:
            raise CheckpointError(f"{path}: {exc}") from exc.__cause__
        return learner


# ----------------------------------------------------------------------------------------------
# free functions
# ----------------------------------------------------------------------------------------------
def _networks(*modules: nn.Module) -> list[Network]:
    """The :class:`Network` s inside ``modules``, each once."""
    seen: dict[int, Network] = {}
    for module in modules:
        for m in module.modules():
            if isinstance(m, Network):
                seen.setdefault(id(m), m)
    return list(seen.values())


def _seed_of(seed: int, rank: int, iteration: int) -> int:
    """A collision-free 63-bit seed from (seed, rank, iteration)."""
    return int(np.random.SeedSequence([seed, rank, iteration]).generate_state(2, np.uint64)[0] >> 1)


def _package_version() -> str:
    from diffaero_envs import __version__

    return __version__
