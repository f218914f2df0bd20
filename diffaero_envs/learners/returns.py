"""Shared learner mathematics (SPEC.md 9.2): short-horizon actor loss and TD(λ) / GAE targets.

Every function takes time-major tensors ``[T, *U]``: T rollout steps and U the units that carry a
loss (``[N]`` envs, or ``[N, A]`` agents of a decentralized multi-agent learner). Episode flags
``terminated`` / ``truncated`` / ``done`` are ``[T, N]`` bool and broadcast over trailing unit
axes. The functions are pure and have no host synchronisation.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _like(mask: Tensor, x: Tensor) -> Tensor:
    """``mask`` ``[T, N]`` with trailing singleton axes so that it broadcasts against ``x``."""
    return mask.reshape(*mask.shape, *([1] * (x.ndim - mask.ndim)))


def running_discounts(done: Tensor, gamma: float, like: Tensor) -> Tensor:
    """The per-step discount ``g_t`` of the actor recursion, ``[T, *U]``.

    ``g_0 = 1``; ``g_{t+1} = 1`` where ``done_t``, else ``γ g_t``: the discount of step t relative
    to the start of the rollout or of the episode, whichever is later.
    """
    d = _like(done, like).expand_as(like)
    out = []
    g = like.new_ones(like.shape[1:])
    for t in range(like.shape[0]):
        out.append(g)
        g = (g * gamma).masked_fill(d[t], 1.0)
    return torch.stack(out)


def short_horizon_actor_loss(
    losses: Tensor,
    terminal_values: Tensor | None,
    terminated: Tensor,
    truncated: Tensor,
    gamma: float,
) -> Tensor:
    """The summed actor loss ``L`` of the SHAC / SHA2C recursion (SPEC.md 9.2).

    Per unit, with ``g`` from :func:`running_discounts`:
    ``L = Σ_t g_t ℓ_t + Σ_t [(truncated_t ∨ t = T−1) ∧ ¬terminated_t] g_t γ V_t``.
    This equals the accumulator form of the spec: the partial sums ``C`` are added at every
    episode end and at ``t = T−1``, so every ``g_t ℓ_t`` is added exactly once.

    Args:
        losses: ``ℓ_t`` ``[T, *U]`` (graph-carrying).
        terminal_values: the value to add after step t in loss units, ``[T, *U]`` (SHAC:
            ``V̄(final_obs_t) / s``; SHA2C: ``−V_φ(final_state_t)``), or ``None`` (no critic).
        terminated: ``[T, N]`` bool, episode failures: no terminal value.
        truncated: ``[T, N]`` bool, time-outs and task truncations: terminal value.
        gamma: discount ``γ``.

    Returns:
        The scalar ``L`` summed over steps and units (divide by ``T·|U|`` for the mean).

    """
    done = terminated | truncated
    g = running_discounts(done, gamma, losses)
    total = (g.detach() * losses).sum()
    if terminal_values is None:
        return total
    last = done.clone()
    last[-1] = True  # the rollout end bootstraps every unit that did not terminate
    boot = _like((truncated | last) & ~terminated, terminal_values)
    # where, not a product with the mask: a masked value can never poison the gradient
    bootstrap = (g.detach() * gamma) * terminal_values
    return total + bootstrap.where(boot, bootstrap.new_zeros(())).sum()


def td_lambda_targets(
    rewards: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    done: Tensor,
    gamma: float,
    lam: float,
) -> Tensor:
    """TD(λ) critic targets ``G_t`` ``[T, *U]``, computed backwards from ``t = T−1``.

    ``G_t = y_t + γ (1 − term_t) V⁺_t`` if ``done_t`` or ``t = T−1``, else
    ``G_t = y_t + γ ((1 − λ) V⁺_t + λ G_{t+1})``; ``V⁺_t`` is the value of the pre-reset
    observation (or state) after step t, evaluated at rollout time.

    Args:
        rewards: ``y_t`` ``[T, *U]`` (SHAC: ``s·ℓ_t``; SHA2C: ``r_t``).
        next_values: ``V⁺_t`` ``[T, *U]``.
        terminated: ``[T, N]`` bool.
        done: ``[T, N]`` bool (terminated or truncated).
        gamma: discount ``γ``.
        lam: ``λ``.

    """
    rewards, next_values = rewards.detach(), next_values.detach()
    term, cut = _like(terminated, rewards), _like(done, rewards)
    out = [rewards[0]] * rewards.shape[0]
    following = None
    for t in reversed(range(rewards.shape[0])):
        boot = gamma * next_values[t].where(~term[t], next_values.new_zeros(()))
        if following is not None:
            mixed = gamma * ((1.0 - lam) * next_values[t] + lam * following)
            boot = boot.where(cut[t], mixed)
        out[t] = rewards[t] + boot
        following = out[t]
    return torch.stack(out)


def gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    done: Tensor,
    gamma: float,
    lam: float,
) -> tuple[Tensor, Tensor]:
    """Generalized advantage estimation: ``(A_t, G_t = A_t + V_t)``, each ``[T, *U]``.

    ``δ_t = y_t + γ (1 − term_t) V⁺_t − V_t``, ``A_t = δ_t + γλ (1 − done_t) A_{t+1}``, ``A_T = 0``.
    With ``V_{t+1} = V⁺_t`` wherever ``¬done_t`` (values from the same critic), ``G_t`` equals
    :func:`td_lambda_targets`.
    """
    rewards, values, next_values = rewards.detach(), values.detach(), next_values.detach()
    term, cut = _like(terminated, rewards), _like(done, rewards)
    zero = rewards.new_zeros(())
    adv = [rewards[0]] * rewards.shape[0]
    following = rewards.new_zeros(rewards.shape[1:])
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_values[t].where(~term[t], zero) - values[t]
        following = delta + (gamma * lam) * following.where(~cut[t], zero)
        adv[t] = following
    advantages = torch.stack(adv)
    return advantages, advantages + values
