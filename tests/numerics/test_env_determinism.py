"""Determinism and randomization (SPEC.md sections 4 and 12 item 11; DESIGN.md section 4 Seeding).

Two env instances with the same seed give bit-identical trajectories on the CPU under the same
random actions, with domain randomization on and autoresets inside the rollout; different
seeds differ; randomized parameters change in reset rows only; float64 envs work.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import DYNAMICS, flatten_snapshot, make_vec, random_actions

N = 8
STEPS = 24


def rollout(env, seed: int, action_seed: int = 99, steps: int = STEPS) -> list[torch.Tensor]:
    """Every tensor an env returns over a seeded random-action rollout (detached clones)."""
    gen = torch.Generator().manual_seed(action_seed)
    obs, info = env.reset(seed=seed)
    out = [obs.clone(), info["state"].clone()]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(random_actions(env, gen))
        out += [obs, reward, terminated, truncated, info["state"], info["final_obs"].detach()]
        out += [info["diff_reward"].detach(), info["episode_stats"]["return"]]
        torch.randn(3)  # the global RNG must not matter
    return [x.clone() for x in out]


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_same_seed_gives_bit_identical_trajectories(dynamics):
    kwargs = {"num_envs": N, "max_episode_steps": 10}  # autoresets happen inside the rollout
    a = make_vec(dynamics, seed=123, **kwargs)
    torch.manual_seed(0)
    first = rollout(a, seed=7)
    b = make_vec(dynamics, seed=456, **kwargs)  # a different construction seed: reset wins
    torch.manual_seed(1)
    second = rollout(b, seed=7)
    assert len(first) == len(second)
    for i, (x, y) in enumerate(zip(first, second, strict=True)):
        assert torch.equal(x, y), f"returned tensor #{i} differs"
    # Resetting the same instance with the seed again replays it too.
    assert all(torch.equal(x, y) for x, y in zip(first, rollout(a, seed=7), strict=True))


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_construction_seed_is_deterministic(dynamics):
    a, b = make_vec(dynamics, num_envs=N, seed=5), make_vec(dynamics, num_envs=N, seed=5)
    assert torch.equal(a.get_obs(), b.get_obs())
    pa, pb = flatten_snapshot(a.core.snapshot()), flatten_snapshot(b.core.snapshot())
    assert all(torch.equal(pa[name], pb[name]) for name in pa)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_different_seeds_differ(dynamics):
    env = make_vec(dynamics, num_envs=N, seed=0)
    first = rollout(env, seed=1, steps=3)
    other = rollout(env, seed=2, steps=3)
    assert not torch.equal(first[0], other[0])  # the first observation differs
    before = flatten_snapshot(env.core.snapshot())
    env.reset(seed=3)
    after = flatten_snapshot(env.core.snapshot())
    randomized = [
        n for n in before if n.startswith("params.") and not torch.equal(before[n], after[n])
    ]
    assert randomized, "no dynamics parameter changed between seeds with randomize=True"


def _params(env) -> dict[str, torch.Tensor]:
    return {
        f.name: getattr(env.core.params, f.name).clone()
        for f in dataclasses.fields(env.core.params)
    }


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_randomized_params_change_in_reset_rows_only(dynamics):
    env = make_vec(dynamics, num_envs=N, seed=3, half_size=2.0)
    env.reset(seed=3)
    zero = torch.zeros(env.action_space.shape)
    changed_rows = torch.zeros(N, dtype=torch.bool)
    for _ in range(200):
        before = _params(env)
        _, _, terminated, truncated, _ = env.step_physical(zero)  # free fall: staggered resets
        done = terminated | truncated
        after = _params(env)
        changed = torch.zeros(N, dtype=torch.bool)
        for name in before:
            diff = (before[name] != after[name]).reshape(N, -1).any(-1)
            assert not (diff & ~done).any(), f"{name} changed in envs that did not reset"
            changed |= diff
        assert torch.equal(changed, done), "a reset env kept all of its randomized parameters"
        changed_rows |= changed
        if changed_rows.all() and not done.all():
            break
    assert changed_rows.all()
    # The masked reset of reset() follows the same rule.
    before = _params(env)
    mask = torch.tensor([True, False] * (N // 2))
    env.reset(options={"reset_mask": mask})
    changed = torch.zeros(N, dtype=torch.bool)
    for name, old in before.items():
        new = getattr(env.core.params, name)
        assert torch.equal(old[~mask], new[~mask]), name
        changed |= (old != new).reshape(N, -1).any(-1)
    assert torch.equal(changed, mask)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_randomize_false_uses_the_defaults(dynamics):
    env = make_vec(dynamics, num_envs=N, seed=4, randomize=False, max_episode_steps=2)
    env.reset(seed=4)
    first = _params(env)
    for name, value in first.items():
        assert torch.equal(value, value[:1].expand_as(value)), f"{name} varies across envs"
    gen = torch.Generator().manual_seed(0)
    for _ in range(4):  # two autoresets of every env
        env.step(random_actions(env, gen))
    for name, value in _params(env).items():
        assert torch.equal(value, first[name]), name
    # The task distribution stays random: the starts differ across envs.
    start = -env.get_state()[:, 0:3]
    assert (start[1:] != start[:1]).any(-1).all()


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_float64_envs(dynamics):
    env = make_vec(dynamics, num_envs=N, seed=5, dtype="float64", max_episode_steps=6)
    twin = make_vec(dynamics, num_envs=N, seed=5, dtype="float64", max_episode_steps=6)
    obs, info = env.reset(seed=5)
    twin.reset(seed=5)
    assert obs.dtype == info["state"].dtype == torch.float64
    assert all(v.dtype == torch.float64 for v in _params(env).values())
    gen = torch.Generator().manual_seed(0)
    for _ in range(8):
        action32 = random_actions(env, gen).to(torch.float32)
        obs, reward, terminated, truncated, info = env.step(action32)
        obs_t, reward_t, *_ = twin.step(action32.numpy().astype(np.float64))
        for x in (obs, reward, info["diff_reward"], info["final_obs"], info["state"]):
            assert x.dtype == torch.float64
            assert torch.isfinite(x).all()
        assert torch.equal(obs, obs_t) and torch.equal(reward, reward_t)
    assert env.core.step_count.max() <= 6
