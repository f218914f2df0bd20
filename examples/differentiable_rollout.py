"""Train a PositionControl policy by backpropagating through the simulator (plain BPTT).

This is the smallest complete use of the differentiable contract (DESIGN.md section 4): the
policy acts, ``info["diff_reward"]`` carries a graph back through the dynamics to every action
of the rollout, ``env.detach()`` cuts the graph between rollouts. The full learners (BPTT, SHAC,
SHA2C) live in ``diffaero_envs.learners``; this script has no critic and no tricks.

    python examples/differentiable_rollout.py --iterations 150
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from torch import nn

import diffaero_envs  # noqa: F401  (registers the ids)

ENV_ID = "DiffAero/PositionControl-v0"


def make_policy(obs_dim: int, act_dim: int) -> nn.Module:
    """MLP (Linear -> LayerNorm -> ELU) x 2 with a tanh output in [-1, 1].

    Orthogonal init with a small output gain (0.01) starts every env near the action-range centre,
    as the DiffAero learners do; BPTT is sensitive to large initial actions.
    """
    layers: list[nn.Module] = []
    width = obs_dim
    for hidden in (256, 128):
        linear = nn.Linear(width, hidden)
        nn.init.orthogonal_(linear.weight, gain=2**0.5)
        nn.init.zeros_(linear.bias)
        layers += [linear, nn.LayerNorm(hidden), nn.ELU()]
        width = hidden
    head = nn.Linear(width, act_dim)
    nn.init.orthogonal_(head.weight, gain=0.01)
    nn.init.zeros_(head.bias)
    return nn.Sequential(*layers, head, nn.Tanh())


@torch.no_grad()
def evaluate(
    policy: nn.Module, env_id: str, num_envs: int, seed: int, **env_kwargs
) -> dict[str, float]:
    """Success rate and mean return over the first episode of ``num_envs`` fresh envs."""
    env = gym.make_vec(env_id, num_envs=num_envs, seed=seed, **env_kwargs)
    obs, _ = env.reset(seed=seed)
    finished = torch.zeros(num_envs, dtype=torch.bool)
    success = torch.zeros(num_envs, dtype=torch.bool)
    returns = torch.zeros(num_envs)
    for _ in range(env.max_episode_steps):
        obs, _, term, trunc, info = env.step(policy(obs))
        first = (term | trunc) & ~finished
        success |= first & info["episode_stats"]["success"]
        returns = torch.where(first, info["episode_stats"]["return"], returns)
        finished |= first
        if bool(finished.all()):
            break
    return {"success_rate": success.float().mean().item(), "mean_return": returns.mean().item()}


def train(
    iterations: int = 150,
    num_envs: int = 256,
    horizon: int = 32,
    dynamics: str = "pmc",
    lr: float = 1e-3,
    seed: int = 0,
    log_every: int = 25,
) -> tuple[nn.Module, list[float]]:
    """BPTT over ``horizon``-step rollouts; returns the policy and the loss per iteration."""
    torch.manual_seed(seed)
    env = gym.make_vec(ENV_ID, num_envs=num_envs, dynamics=dynamics, seed=seed)
    policy = make_policy(env.single_observation_space.shape[0], env.single_action_space.shape[0])
    optim = torch.optim.Adam(policy.parameters(), lr=lr)
    obs, _ = env.reset(seed=seed)
    losses = []
    start = time.perf_counter()
    for it in range(iterations):
        env.detach()  # gradients flow within one rollout only
        loss = torch.zeros(())
        for _ in range(horizon):
            obs, _, _, _, info = env.step(policy(obs))
            loss = loss - info["diff_reward"].mean()
        loss = loss / horizon
        optim.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        optim.step()
        losses.append(loss.item())
        if log_every and (it % log_every == 0 or it == iterations - 1):
            fps = (it + 1) * horizon * num_envs / (time.perf_counter() - start)
            print(f"iter {it:4d}  loss {loss.item():8.4f}  {fps / 1e3:7.1f} k env-steps/s")
    return policy, losses


def main() -> None:
    """Train, then print the success rate before and after training."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=32)
    parser.add_argument("--dynamics", default="pmc", choices=["pmc", "pmd", "quad", "simple_quad"])
    parser.add_argument("--eval-envs", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    probe = gym.make_vec(ENV_ID, num_envs=1, dynamics=args.dynamics)
    obs_dim, act_dim = probe.single_observation_space.shape[0], probe.single_action_space.shape[0]
    torch.manual_seed(args.seed)
    untrained = make_policy(obs_dim, act_dim)
    before = evaluate(untrained, ENV_ID, args.eval_envs, seed=1000, dynamics=args.dynamics)
    policy, _ = train(args.iterations, args.num_envs, args.horizon, args.dynamics, seed=args.seed)
    after = evaluate(policy, ENV_ID, args.eval_envs, seed=1000, dynamics=args.dynamics)
    for key in ("success_rate", "mean_return"):
        print(f"{key:12s}: untrained {before[key]:8.3f} -> trained {after[key]:8.3f}")


if __name__ == "__main__":
    main()
