"""Evaluation of a policy on a batched env: success rate, return and episode length."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from diffaero_envs.learners.networks import Obs, recurrent_networks
from diffaero_envs.learners.rollout import obs_state


@torch.no_grad()
def evaluate_policy(
    policy: Callable[[Obs], Tensor], env: Any, episodes: int = 64, seed: int | None = None
) -> dict[str, float]:
    """Run ``policy`` on ``env`` until every env finished ``⌈episodes / N⌉`` episodes.

    Each env contributes its first ``⌈episodes / N⌉`` episodes, so short (failed) episodes are
    not over-represented. Recurrent networks inside ``policy`` restart at every episode.

    Returns:
        ``success_rate``, ``return`` (mean episode return), ``length`` (mean steps) and
        ``episodes`` (the number of episodes averaged).

    """
    obs, _ = env.reset(seed=seed)
    nets = recurrent_networks(policy) if isinstance(policy, nn.Module) else []
    for net in nets:
        net.reset_hidden()
    n = int(env.num_envs)
    rounds = max(1, math.ceil(episodes / n))
    counts = torch.zeros(n, dtype=torch.long, device=obs_state(obs).device)
    sums = {k: torch.zeros(n, device=counts.device) for k in ("success", "return", "length")}
    max_steps = int(getattr(env, "max_episode_steps", 10_000) or 10_000)
    for step in range(rounds * max_steps + 1):
        obs, _, _, _, info = env.step(policy(obs))
        take = info["_episode_stats"] & (counts < rounds)
        for k in sums:
            value = info["episode_stats"][k].float()
            value = value.sum(-1) if value.ndim > 1 else value
            sums[k] += torch.where(take, value, torch.zeros_like(value))
        counts += info["_episode_stats"].long()
        for net in nets:
            net.reset_hidden(info["reset_mask"])
        if step % 16 == 15 and bool((counts >= rounds).all()):  # host sync every 16 steps
            break
    total = counts.clamp(max=rounds).sum().clamp_min(1)
    out = {k: (v.sum() / total).item() for k, v in sums.items()}
    return {
        "success_rate": out["success"],
        "return": out["return"],
        "length": out["length"],
        "episodes": float(total.item()),
    }
