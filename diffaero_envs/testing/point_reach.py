"""A tiny differentiable "reach" env for learner tests: a 1-D point per agent, target 0.

It keeps the batched env contract of DESIGN.md section 4 (same-step autoreset, ``diff_reward``
with a graph to earlier actions, ``final_obs`` / ``final_state`` with gradients, detached
``obs`` and ``state``, ``env.detach()``), so learners run on it unchanged, and its numbers are
simple enough to check by hand:

* action ``a ∈ [−1, 1]`` (clipped); position ``x' = x + gain·a``;
* loss ``ℓ = x'²`` (``diff_reward = −ℓ``), reward ``r = 1 − x'²`` (detached);
* observation ``[x]`` (or ``{"state": [x], "perception": x·1 [1, H, W]}``), privileged state
  ``[x_0 .. x_{A−1}, t / max_steps]``;
* terminated when some ``|x'| > bound``; truncated after ``max_steps`` steps;
  success = truncated with every ``|x'| < 0.1``.

The optimal policy is ``a = −x/gain`` (zero loss from the first step on) while ``|x| <= gain``.

>>> from diffaero_envs.testing.point_reach import PointReachEnv
>>> env = PointReachEnv(num_envs=4, seed=0)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from torch import Tensor


class PointReachEnv(VectorEnv):
    """``num_envs`` worlds of ``n_agents`` 1-D points that should move to 0.

    Args:
        num_envs: batch size N.
        n_agents: ``None`` for a single-agent env (shapes ``[N, ...]``), else A (``[N, A, ...]``).
        max_steps: episode length limit (truncation).
        gain: position change per unit action.
        start_range: uniform start positions ``(low, high)``.
        starts: fixed start positions; env i starts at ``starts[i % len(starts)]`` (overrides
            ``start_range``).
        bound: terminate when some ``|x'| > bound`` (``None``: never).
        perception: dict observations with a constant image ``x`` of ``image_shape``.
        image_shape: ``(H, W)`` of the image.
        seed: seed of the env's generator.
        dtype: torch dtype.
        device: torch device.

    """

    def __init__(
        self,
        num_envs: int = 8,
        n_agents: int | None = None,
        max_steps: int = 16,
        gain: float = 0.5,
        start_range: tuple[float, float] = (-0.4, 0.4),
        starts: Sequence[float] | None = None,
        bound: float | None = None,
        perception: bool = False,
        image_shape: tuple[int, int] = (4, 4),
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ) -> None:
        self.num_envs = num_envs
        self.multi_agent = n_agents is not None
        self.n_agents = 1 if n_agents is None else int(n_agents)
        self.max_episode_steps = max_steps
        self.gain, self.start_range, self.bound = gain, start_range, bound
        self.device, self.dtype = torch.device(device), dtype
        self.perception, self.image_shape = perception, tuple(image_shape)
        self._starts = None if starts is None else torch.tensor(starts, dtype=dtype)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "torch": True}
        self.render_mode = None
        self.single_action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        state = spaces.Box(-1e3, 1e3, (1,), np.float32)
        if perception:
            image = spaces.Box(-1e3, 1e3, (1, *self.image_shape), np.float32)
            self.single_observation_space = spaces.Dict({"state": state, "perception": image})
        else:
            self.single_observation_space = state
        self.single_state_space = spaces.Box(-1e3, 1e3, (self.n_agents + 1,), np.float32)
        if self.multi_agent:
            self.single_global_state_space = self.single_state_space
        self.x = torch.zeros(num_envs, self.n_agents, dtype=dtype, device=self.device)
        self.t = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self.episode_return = torch.zeros(num_envs, dtype=dtype, device=self.device)

    # -- contract ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        """Reset every env; ``seed`` re-seeds the generator."""
        if seed is not None:
            self.generator.manual_seed(int(seed))
        self.x = self._sample_starts()
        self.t = torch.zeros_like(self.t)
        self.episode_return = torch.zeros_like(self.episode_return)
        return _detach(self._obs(self.x)), {"state": self._state(self.x, self.t).detach()}

    def step(self, action: Tensor) -> tuple[Any, Tensor, Tensor, Tensor, dict]:
        """Move every point by ``gain · clip(a)``; same-step autoreset of finished envs."""
        a = action.to(self.dtype).clamp(-1.0, 1.0)[..., 0]
        x_next = self.x + self.gain * (a if self.multi_agent else a.unsqueeze(-1))
        t = self.t + 1
        loss = x_next * x_next  # [N, A]
        reward = (1.0 - loss).detach()
        terminated = torch.zeros_like(t, dtype=torch.bool)
        if self.bound is not None:
            terminated = (x_next.detach().abs() > self.bound).any(-1)
        truncated = (t >= self.max_episode_steps) & ~terminated
        done = terminated | truncated
        success = truncated & (x_next.detach().abs() < 0.1).all(-1)
        episode_return = self.episode_return + reward.sum(-1)
        final_obs, final_state = self._obs(x_next), self._state(x_next, t)
        fresh = self._sample_starts()
        self.x = torch.where(done.unsqueeze(-1), fresh, x_next)
        self.t = torch.where(done, torch.zeros_like(t), t)
        self.episode_return = torch.where(done, torch.zeros_like(episode_return), episode_return)
        info = {
            "diff_reward": self._public(-loss),
            "state": self._state(self.x, self.t).detach(),
            "success": success,
            "reward_terms": {"pos": self._public(loss.detach())},
            "diff_reward_terms": {"pos": self._public(loss.detach())},
            "final_obs": final_obs,
            "_final_obs": done,
            "final_state": final_state,
            "episode_stats": {"return": episode_return, "length": t, "success": success},
            "_episode_stats": done,
            "reset_mask": done,
        }
        if self.multi_agent:
            info["global_state"], info["final_global_state"] = info["state"], final_state
        return _detach(self._obs(self.x)), self._public(reward), terminated, truncated, info

    def detach(self) -> None:
        """Cut the autograd graph."""
        self.x = self.x.detach()

    # -- helpers ----------------------------------------------------------------------------
    def _sample_starts(self) -> Tensor:
        shape = (self.num_envs, self.n_agents)
        if self._starts is not None:
            idx = torch.arange(self.num_envs) % len(self._starts)
            return self._starts[idx].unsqueeze(-1).expand(shape).to(self.device).clone()
        lo, hi = self.start_range
        u = torch.rand(shape, generator=self.generator, device=self.device, dtype=self.dtype)
        return lo + (hi - lo) * u

    def _public(self, x: Tensor) -> Tensor:
        return x if self.multi_agent else x.squeeze(1)

    def _obs(self, x: Tensor) -> Tensor | dict[str, Tensor]:
        state = self._public(x.unsqueeze(-1))
        if not self.perception:
            return state
        image = state[..., None, None].expand(*state.shape[:-1], 1, *self.image_shape)
        return {"state": state, "perception": image}

    def _state(self, x: Tensor, t: Tensor) -> Tensor:
        frac = (t.to(self.dtype) / self.max_episode_steps).unsqueeze(-1)
        return torch.cat([x, frac], dim=-1)


def _detach(obs: Tensor | dict[str, Tensor]) -> Tensor | dict[str, Tensor]:
    if isinstance(obs, dict):
        return {k: v.detach() for k, v in obs.items()}
    return obs.detach()
