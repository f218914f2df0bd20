"""BPTT / analytic policy gradient (APG and APG-sto of SPEC.md 9.2).

Each iteration rolls the policy out for T steps with the graph kept through the dynamics, then
takes one Adam step on ``L = (1/T) Σ_t mean_i ℓ_{t,i}`` (no discount, no critic), plus
``w_H (1/T) Σ_t mean_i(−H_{t,i})`` for the stochastic actor. ``env.detach()`` at the start of every
rollout truncates the gradient to the rollout.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from diffaero_envs.learners.base import Learner, LearnerConfig
from diffaero_envs.learners.rollout import Rollout


@dataclass(frozen=True)
class BPTTConfig(LearnerConfig):
    """BPTT options; ``stochastic=True`` is APG-sto (entropy weight 0.03 unless given).

    Attributes:
        entropy_weight: ``w_H``; ``None`` picks 0.03 for a stochastic actor, else 0.

    """

    entropy_weight: float | None = None

    def __post_init__(self) -> None:
        if self.entropy_weight is None:
            object.__setattr__(self, "entropy_weight", 0.03 if self.stochastic else 0.0)
        super().__post_init__()


class BPTT(Learner):
    """Backpropagation through time over short rollouts (deterministic or stochastic actor).

    Args:
        env: a batched vector env (DESIGN.md section 4).
        config: a :class:`BPTTConfig`.
        **overrides: config fields to replace.

    """

    config_cls = BPTTConfig

    def actor_loss(self, ro: Rollout) -> tuple[Tensor, dict[str, Tensor]]:
        """``(1/T) Σ_t mean_i ℓ_{t,i}`` (+ ``w_H (1/T) Σ_t mean_i(−H)``) and its metrics."""
        loss = ro.losses.mean()
        metrics = {"actor_loss": loss.detach()}
        if ro.entropy is not None:
            loss = loss - self.config.entropy_weight * ro.entropy.mean()
            metrics["entropy"] = ro.entropy.mean().detach()
        return loss, metrics

    def update(self) -> dict[str, Tensor]:
        """One rollout and one actor step."""
        ro = self._rollout()
        loss, metrics = self.actor_loss(ro)
        metrics["actor_grad_norm"] = self._actor_step(loss)
        self._update_normalizers(ro)
        metrics["reward"] = ro.rewards.mean()
        if self.actor.log_std is not None:
            metrics["log_std"] = self.actor.log_std.detach().mean()
        return {k: torch.as_tensor(v) for k, v in metrics.items()}
