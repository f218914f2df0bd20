"""PositionControl ``rewards={"preset": "rl"}``: positive, bounded, the documented formula, same
loss."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch

import diffaero_envs  # noqa: F401  (registers the ids)
from diffaero_envs.tasks.position_control import MA_RL_NEAR_MARGIN, RL_REWARD

ENV_ID = "DiffAero/PositionControl-v0"
MA_ID = "DiffAero/MultiAgentPositionControl-v0"


def rollout(preset: str, dynamics: str, steps: int = 40) -> list[tuple]:
    """``(reward, diff_reward, reward_terms)`` of ``steps`` seeded random-action steps."""
    env = gym.make_vec(ENV_ID, num_envs=64, seed=3, dynamics=dynamics, rewards={"preset": preset})
    env.reset(seed=3)
    gen = torch.Generator().manual_seed(0)
    out = []
    with torch.no_grad():
        for _ in range(steps):
            action = torch.rand(64, env.single_action_space.shape[0], generator=gen) * 2 - 1
            _, reward, _, _, info = env.step(action)
            out.append((reward, info["diff_reward"], info["reward_terms"]))
    return out


@pytest.mark.parametrize("dynamics", ["pmc", "quad"])
def test_rl_reward_formula_and_unchanged_loss(dynamics: str) -> None:
    family = "point_mass" if dynamics == "pmc" else "quadrotor"
    weights, constant, bonus = RL_REWARD[family]
    default, rl = rollout("default", dynamics), rollout("rl", dynamics)
    for (r_def, l_def, _), (r_rl, l_rl, terms) in zip(default, rl, strict=True):
        torch.testing.assert_close(l_rl, l_def)  # the differentiable channel is the same
        assert not torch.equal(r_rl, r_def)
        assert bool((r_rl > 0).all()) and bool((r_rl <= constant + bonus).all())
        shaped = constant * torch.exp(-sum(w * terms[k] for k, w in weights.items()))
        torch.testing.assert_close(r_rl, shaped + bonus * (1.0 - terms["arrive"]))
        assert "arrive" not in default[0][2]


def test_multi_agent_rl_reward_is_the_per_agent_positive_reward() -> None:
    from diffaero_envs import parallel_env

    weights, constant, bonus = RL_REWARD["point_mass"]
    kw = {"n_agents": 3, "num_envs": 16, "seed": 1}
    envs = {p: parallel_env(MA_ID, rewards={"preset": p}, **kw) for p in ("default", "rl")}
    for env in envs.values():
        env.reset(seed=1)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for _ in range(20):
            action = {a: torch.rand(16, 3, generator=gen) * 2 - 1 for a in envs["rl"].agents}
            out = {p: env.step(action) for p, env in envs.items()}
            for agent in envs["rl"].agents:
                r_rl, info = out["rl"][1][agent], out["rl"][4][agent]
                torch.testing.assert_close(
                    info["diff_reward"], out["default"][4][agent]["diff_reward"]
                )
                assert bool((r_rl >= 0).all()) and bool((r_rl <= constant + bonus).all())
                terms = info["reward_terms"]
                shaped = constant * torch.exp(-sum(w * terms[k] for k, w in weights.items()))
                expected = (shaped + bonus * (1.0 - terms["arrive"])) * (1.0 - terms["near"])
                torch.testing.assert_close(r_rl, expected)
                assert "near" not in out["default"][4][agent]["reward_terms"]


def test_multi_agent_rl_proximity_ramp() -> None:
    """``near``: 0 beyond 3·collision_radius (0.9 m), 1 at collision_radius, linear between."""
    env = gym.make_vec(MA_ID, num_envs=5, n_agents=3, rewards={"preset": "rl"}, seed=0)
    task = env.core.task
    r_c = task.config.collision_radius
    margin = MA_RL_NEAR_MARGIN * r_c
    assert margin < task.config.formation_edge  # agents hovering at their targets: no penalty
    gaps = torch.tensor([2.0, margin, 0.5 * (margin + r_c), r_c, 0.1])  # agent 0 <-> agent 1
    position = torch.zeros(5, 3, 3)
    position[:, 1, 0] = gaps
    position[:, 2, 1] = 5.0  # agent 2 far from both
    near = task.proximity(task.pair_distance_sq(position))
    expected = torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0])
    torch.testing.assert_close(near[:, 0], expected)
    torch.testing.assert_close(near[:, 1], expected)
    torch.testing.assert_close(near[:, 2], torch.zeros(5))
    env.close()
