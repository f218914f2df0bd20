"""Rollout data and observation helpers shared by the learners.

Observations are a tensor or a dict of tensors (``{"state", "perception"}``); the helpers here
map, stack and split both alike. :class:`Rollout` holds one T-step rollout time-major, in the
layout :mod:`diffaero_envs.learners.returns` expects.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from diffaero_envs.learners.networks import Obs

__all__ = ["Obs", "Rollout", "critic_state", "frozen", "map_obs", "obs_state", "stack_obs"]


def map_obs(fn: Callable[[Tensor], Tensor], obs: Obs) -> Obs:
    """Apply ``fn`` to a tensor observation or to each entry of a dict observation."""
    if isinstance(obs, dict):
        return {k: fn(v) for k, v in obs.items()}
    return fn(obs)


def stack_obs(items: list[Obs]) -> Obs:
    """Stack a list of (dict) observations along a new leading time axis."""
    if isinstance(items[0], dict):
        return {k: torch.stack([o[k] for o in items]) for k in items[0]}
    return torch.stack(items)


def obs_state(obs: Obs) -> Tensor:
    """The state vector of an observation (the tensor itself, or ``obs["state"]``)."""
    return obs["state"] if isinstance(obs, dict) else obs


def critic_state(info: dict[str, Any], final: bool) -> Tensor | None:
    """Privileged critic input from ``info``: the global state if given, else ``state``."""
    if final:
        return info.get("final_global_state", info.get("final_state"))
    return info.get("global_state", info.get("state"))


@contextlib.contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """Disable parameter gradients of ``modules`` inside the block (restored afterwards).

    Gradients still flow through the modules to their inputs.
    """
    params = [p for m in modules for p in m.parameters()]
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, f in zip(params, flags, strict=True):
            p.requires_grad_(f)


@dataclass
class Rollout:
    """One rollout of T steps, time-major (see :mod:`diffaero_envs.learners.returns`)."""

    losses: Tensor  # [T, *U] ℓ_t, graph-carrying
    rewards: Tensor  # [T, *U] r_t, detached non-differentiable reward
    terminated: Tensor  # [T, N] bool
    truncated: Tensor  # [T, N] bool
    entropy: Tensor | None  # [T, *U] per-unit entropy of the stochastic actor
    terminal_values: Tensor | None  # [T, *U] value added after each step (actor), graph
    next_values: Tensor | None  # [T, *U] V⁺_t for the critic targets, detached
    critic_inputs: list[Obs]  # critic input at each step (detached)
    critic_hidden: list[Tensor | None]  # recurrent critics: hidden state before each step
    actor_states: list[Tensor]  # state vectors of the actor observations (normalizer)

    @property
    def done(self) -> Tensor:
        """``terminated | truncated`` ``[T, N]``."""
        return self.terminated | self.truncated
