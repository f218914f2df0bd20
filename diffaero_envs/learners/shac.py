"""SHAC: short-horizon actor-critic (Xu et al. 2022) with the fixes of SPEC.md 9.2.

Each iteration: ``env.detach()``; a T-step rollout of the tanh-Gaussian actor keeping the graph
through the dynamics; the actor loss of
:func:`~diffaero_envs.learners.returns.short_horizon_actor_loss` with the **target** critic's
``V̄(final_obs)/s`` added at truncations and at the rollout end (never at terminations), gradient
flowing through ``final_obs`` into the dynamics; one Adam step of the actor; TD(λ) targets on
``s·ℓ`` from the target critic's ``V⁺``; one shuffled pass of 8 MSE minibatches for the online
critic; Polyak update of the target critic.

Multi-agent envs (loss ``[N, A]``): a parameter-shared actor; by default a per-agent critic on
each agent's observation; with ``centralized_critic=True`` a critic on the global state trained
on the team loss ``Σ_i ℓ_i``, with the entropy summed over agents (MASHAC-style).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from diffaero_envs.learners.base import Learner, LearnerConfig
from diffaero_envs.learners.networks import Critic, Normalizer
from diffaero_envs.learners.returns import short_horizon_actor_loss, td_lambda_targets
from diffaero_envs.learners.rollout import (
    Obs,
    Rollout,
    critic_state,
    frozen,
    map_obs,
    stack_obs,
)


@dataclass(frozen=True)
class SHACConfig(LearnerConfig):
    """SHAC options (defaults of SPEC.md 9.2).

    Attributes:
        gamma: discount γ.
        lam: λ of the TD(λ) targets.
        critic_lr: Adam learning rate of the critic.
        critic_grad_clip: gradient-norm clip of the critic (``None``: off).
        critic_epochs: passes over the rollout per iteration.
        critic_minibatches: shuffled minibatches per pass.
        target_tau: Polyak rate of the target critic per iteration (``None``: no target
            critic; the online critic bootstraps).
        value_scale: ``s``: the critic learns ``s·(discounted loss)``; the actor adds ``V/s``.
        critic_encoder: critic encoder (``None``: the actor's on observations, ``"mlp"`` on
            the privileged state).
        critic_hidden_sizes: critic head widths (``None``: the actor's; 256, 128 on the state).
        centralized_critic: critic on the (global) privileged state, team loss for multi-agent.

    """

    stochastic: bool = True
    entropy_weight: float = 0.01
    gamma: float = 0.99
    lam: float = 0.95
    critic_lr: float = 3e-3
    critic_grad_clip: float | None = None
    critic_epochs: int = 1
    critic_minibatches: int = 8
    target_tau: float | None = 0.005
    value_scale: float = 0.1
    critic_encoder: str | None = None
    critic_hidden_sizes: tuple[int, ...] | None = None
    centralized_critic: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.gamma <= 1.0 or not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"need 0 < gamma <= 1 and 0 <= lam <= 1, got {self.gamma}, {self.lam}")
        if self.target_tau is not None and not 0.0 < self.target_tau <= 1.0:
            raise ValueError(f"target_tau must be in (0, 1] or None, got {self.target_tau}")
        if not self.value_scale > 0:
            raise ValueError(f"value_scale must be > 0, got {self.value_scale}")
        for name in ("critic_epochs", "critic_minibatches"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.critic_hidden_sizes is not None:
            sizes = tuple(int(h) for h in self.critic_hidden_sizes)
            object.__setattr__(self, "critic_hidden_sizes", sizes)


class SHAC(Learner):
    """Short-horizon actor-critic with a symmetric (observation) critic and a target critic.

    Args:
        env: a batched vector env (DESIGN.md section 4).
        config: a :class:`SHACConfig`.
        **overrides: config fields to replace.

    """

    config_cls = SHACConfig
    uses_critic = True
    asymmetric = False  # SHA2C: critic on the privileged state, reward channel, subtract V

    # -- construction -----------------------------------------------------------------------
    @property
    def critic_on_state(self) -> bool:
        """Whether the critic reads the privileged (global) state instead of observations."""
        return self.asymmetric or self.config.centralized_critic

    def _build(self, generator: torch.Generator) -> None:
        c = self.config
        self.state_normalizer: Normalizer | None = None
        if self.critic_on_state:
            space = getattr(self.env, "single_global_state_space", None)
            space = space if space is not None else self.env.single_state_space
            if c.normalize_obs:
                self.state_normalizer = Normalizer(int(space.shape[-1]))
            net = self._network(
                space,
                1,
                generator,
                encoder="mlp" if c.critic_encoder is None else c.critic_encoder,
                hidden_sizes=(256, 128) if c.critic_hidden_sizes is None else c.critic_hidden_sizes,
                normalizer=self.state_normalizer,
            )
        else:
            net = self._network(
                self.obs_space,
                1,
                generator,
                encoder=c.critic_encoder,
                hidden_sizes=c.critic_hidden_sizes,
            )
        self.critic = Critic(net).to(self.device)
        self.critic_optim = self._adam(self.critic.parameters(), c.critic_lr)
        self.target_critic: Critic | None = None
        if c.target_tau is not None:
            self.target_critic = copy.deepcopy(self.critic)
            self.target_critic.requires_grad_(False)

    def modules(self) -> dict[str, nn.Module]:
        """Actor, critic and (SHAC) target critic."""
        out = {"actor": self.actor, "critic": self.critic}
        if self.target_critic is not None:
            out["target_critic"] = self.target_critic
        return out

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Actor and critic optimizers."""
        return {"actor": self.actor_optim, "critic": self.critic_optim}

    def normalizers(self) -> list[tuple[Normalizer, str]]:
        """The observation normalizer and the critic's own ones (target copy included)."""
        out = super().normalizers()
        critics = [self.critic] + ([self.target_critic] if self.target_critic else [])
        for critic in critics:
            norm = critic.net.normalizer
            if norm is not None and all(norm is not n for n, _ in out):
                out.append((norm, "critic" if self.critic_on_state else "obs"))
        return out

    @property
    def bootstrap_critic(self) -> Critic:
        """The critic of the terminal values: the target critic, else the online one."""
        return self.target_critic if self.target_critic is not None else self.critic

    # -- rollout hooks ----------------------------------------------------------------------
    def _units(self, x: Tensor) -> Tensor:
        """Team sums ``[N]`` of per-agent values ``[N, A]`` for a state critic."""
        if self.critic_on_state and x.ndim >= 2:
            return x.sum(-1)
        return x

    def _critic_input(self, obs: Obs, state: Tensor | None) -> Obs:
        if self.critic_on_state:
            if state is None:
                raise KeyError("the env's info has no 'state' for the privileged critic")
            return state.detach()
        return map_obs(torch.Tensor.detach, obs)

    def _before_step(self, critic_input: Obs | None) -> Tensor | None:
        """Advance recurrent critics on ``o_t``; returns the online critic's prior hidden."""
        if not self.critic.net.recurrent:
            return None
        prior = self.critic.net.current_hidden(critic_input)
        with torch.no_grad():
            self.critic(critic_input)
            if self.target_critic is not None:
                self.target_critic(critic_input)
        return prior

    def _terminal_input(self, info: dict[str, Any]) -> tuple[Obs, Tensor | None]:
        """The pre-reset ``final_obs`` / ``final_state`` (graph) and the critic's hidden."""
        final = critic_state(info, final=True) if self.critic_on_state else info["final_obs"]
        return final, self.bootstrap_critic.net.current_hidden(final)

    def _terminal(self, finals: list[tuple[Obs, Tensor | None]]) -> tuple[Tensor, Tensor]:
        """``±V(final_t)/s`` for the actor loss and ``V(final_t)`` for the targets, ``[T, *U]``.

        One call of the bootstrap critic on all T steps (``Network.step`` is pure, so a
        recurrent critic takes the hidden state it held at each step).
        """
        obs = stack_obs([final for final, _ in finals])
        hidden = None if finals[0][1] is None else torch.stack([h for _, h in finals])
        value = self.bootstrap_critic.step(obs, hidden)[0]
        sign = -1.0 if self.asymmetric else 1.0
        return sign * value / self.config.value_scale, value.detach()

    def _rollout(self) -> Rollout:
        """The base rollout with the critic's parameters frozen.

        Terminal values pass their gradient to ``final_obs`` / ``final_state`` but never
        train the critic.
        """
        with frozen(self.critic):
            return super()._rollout()

    def _targets_channel(self, ro: Rollout) -> Tensor:
        """``y_t``: ``s·ℓ_t`` (SHAC) or ``s·r_t``, the non-differentiable reward (SHA2C)."""
        channel = ro.rewards if self.asymmetric else ro.losses.detach()
        return self.config.value_scale * channel

    # -- update -----------------------------------------------------------------------------
    def actor_loss(self, ro: Rollout) -> tuple[Tensor, dict[str, Tensor]]:
        """``L/(N T) + w_H Σ(−H)/(N T)`` of a rollout, and its metrics (SPEC.md 9.2)."""
        c = self.config
        count = ro.losses.numel()
        total = short_horizon_actor_loss(
            ro.losses, ro.terminal_values, ro.terminated, ro.truncated, c.gamma
        )
        loss = total / count
        metrics = {"actor_loss": loss.detach()}
        if ro.entropy is not None:
            loss = loss - c.entropy_weight * ro.entropy.sum() / count
            metrics["entropy"] = ro.entropy.mean().detach()
        return loss, metrics

    def critic_targets(self, ro: Rollout) -> Tensor:
        """TD(λ) targets ``G_t`` ``[T, *U]`` of a rollout."""
        c = self.config
        channel = self._targets_channel(ro)
        return td_lambda_targets(channel, ro.next_values, ro.terminated, ro.done, c.gamma, c.lam)

    def update(self) -> dict[str, Tensor]:
        """Rollout → targets → actor step → critic pass → Polyak update."""
        c = self.config
        ro = self._rollout()
        targets = self.critic_targets(ro)
        actor_loss, metrics = self.actor_loss(ro)
        metrics["actor_grad_norm"] = self._actor_step(actor_loss)
        critic_loss, critic_norm = self._critic_update(ro, targets)
        if self.target_critic is not None:
            with torch.no_grad():
                for tp, p in zip(
                    self.target_critic.parameters(), self.critic.parameters(), strict=True
                ):
                    tp.lerp_(p, c.target_tau)
        self._update_normalizers(ro)
        metrics.update(
            critic_loss=critic_loss,
            critic_grad_norm=critic_norm,
            value=ro.next_values.mean(),
            target=targets.mean(),
            loss=ro.losses.detach().mean(),
            reward=ro.rewards.mean(),
        )
        if self.actor.log_std is not None:
            metrics["log_std"] = self.actor.log_std.detach().mean()
        return metrics

    def _critic_update(self, ro: Rollout, targets: Tensor) -> tuple[Tensor, Tensor]:
        """One shuffled pass (per epoch) of MSE minibatches on ``(input_t, G_t)``."""
        c = self.config
        lead = targets.ndim  # [T, *U]
        inputs = map_obs(lambda x: x.flatten(0, lead - 1), stack_obs(ro.critic_inputs))
        hidden = None
        if ro.critic_hidden[0] is not None:
            hidden = torch.stack(ro.critic_hidden).flatten(0, lead - 1)
        flat_targets = targets.flatten()
        samples = flat_targets.shape[0]
        size = math.ceil(samples / c.critic_minibatches)
        losses, norms = [], []
        params = list(self.critic.parameters())
        for _ in range(c.critic_epochs):
            perm = torch.randperm(samples, generator=self.generator, device=self.device)
            for start in range(0, samples, size):
                idx = perm[start : start + size]
                batch = map_obs(lambda x, i=idx: x[i], inputs)
                h = None if hidden is None else hidden[idx]
                value = self.critic.step(batch, h)[0]
                loss = ((value - flat_targets[idx]) ** 2).mean()
                norms.append(
                    self._optimizer_step(
                        loss, self.critic_optim, params, c.critic_grad_clip, part="critic"
                    )
                )
                losses.append(loss.detach())
        return torch.stack(losses).mean(), torch.stack(norms).mean()
