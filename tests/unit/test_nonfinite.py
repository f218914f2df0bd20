"""Rows whose state, observation or reward became non-finite (issue 23, item 4).

Such rows are terminated in the step that produced them (and reset, with autoreset), their
reward and diff_reward are 0, ``info["nonfinite"]`` marks them, and one warning per env names
them at the next step's action flag read (no host sync of its own).
"""

from __future__ import annotations

import dataclasses
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import DYNAMICS, ENV_ID, make_vec

import diffaero_envs

N = 8
BAD = [1, 4, 6]


def poison(env, rows=BAD) -> None:
    """Write NaN into the position of ``rows`` (as a diverged integrator would leave it)."""
    core = env.core
    position = core.state.position.clone()
    position[rows] = float("nan")
    core.state = dataclasses.replace(core.state, position=position)


def mask(rows, n=N) -> list[bool]:
    return [i in rows for i in range(n)]


def finite(*xs) -> bool:
    return all(bool(torch.isfinite(x).all()) for x in xs)


def nonfinite_warnings(record) -> list[str]:
    return [str(w.message) for w in record if "non-finite" in str(w.message)]


def test_a_huge_body_rate_through_step_physical_never_leaks_nan():
    # the case: 1e4 rad/s gave NaN obs and state from step 2 in every row, unreported
    env = make_vec("quad", num_envs=N, seed=0)
    env.reset(seed=0)
    command = env.core.action_high[:, 0].clone()
    command[:, 1:] = 1e4  # [thrust, body rates]
    flagged = 0
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        for _ in range(12):
            obs, reward, terminated, truncated, info = env.step_physical(command)
            bad = info["nonfinite"]
            assert bad.shape == (N,) and bad.dtype == torch.bool
            assert finite(
                obs, reward, info["state"], info["diff_reward"], info["episode_stats"]["return"]
            )
            assert bool((terminated[bad]).all()) and not bool(truncated[bad].any())
            assert bool(info["reset_mask"][bad].all())
            flagged += int(bad.sum())
    assert flagged > 0
    messages = nonfinite_warnings(record)
    assert len(messages) == 1, messages  # once per env
    assert "env rows [" in messages[0] and 'info["nonfinite"]' in messages[0]


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_nan_rows_are_terminated_reset_and_stay_finite(dynamics):
    env = make_vec(dynamics, num_envs=N, seed=0)
    env.reset(seed=0)
    action = torch.zeros(env.action_space.shape)
    env.step(action)
    poison(env)
    with pytest.warns(RuntimeWarning, match=r"env rows \[1, 4, 6\] \(3 of 8\)"):
        obs, reward, terminated, truncated, info = env.step(action)
        assert info["nonfinite"].tolist() == mask(BAD)
        assert terminated[BAD].all() and not truncated[BAD].any()
        assert (reward[BAD] == 0).all() and (info["diff_reward"][BAD] == 0).all()
        assert torch.isnan(info["final_obs"][BAD]).any(-1).all()  # the terminal values stay
        assert finite(obs, reward, info["state"])  # the reset replaced the rows fully
        assert (env.core.step_count[BAD] == 0).all()
        env.step(action)  # the warning comes with the next flag read
    for _ in range(30):  # the NaN written into the rows does not persist
        obs, reward, _, _, info = env.step(action)
        assert finite(obs, reward, info["state"]) and not info["nonfinite"].any()


def test_the_rows_are_detected_in_step_physical_and_without_autoreset():
    env = make_vec("pmc", num_envs=N, seed=0, autoreset=False)
    env.reset(seed=0)
    poison(env)
    hover = env.core.model.hover_action(env.core.params)[:, 0]
    _, reward, terminated, _, info = env.step_physical(hover)
    assert info["nonfinite"].tolist() == mask(BAD) and terminated[BAD].all()
    assert finite(reward) and not info["reset_mask"].any()  # the caller resets them
    obs, _ = env.reset(options={"reset_mask": info["nonfinite"].numpy()})
    assert finite(obs)


def test_finite_rows_keep_their_values_and_gradients():
    env, twin = make_vec("quad", num_envs=N, seed=0), make_vec("quad", num_envs=N, seed=0)
    env.reset(seed=0)
    twin.reset(seed=0)
    poison(env)
    gen = torch.Generator().manual_seed(0)
    base = 0.5 * torch.rand(env.action_space.shape, generator=gen)
    action, twin_action = base.clone().requires_grad_(True), base.clone().requires_grad_(True)
    with pytest.warns(RuntimeWarning):
        out = env.step(action)
        env.step(base)
    ref = twin.step(twin_action)
    good = [i for i in range(N) if i not in BAD]
    diff, twin_diff = out[4]["diff_reward"], ref[4]["diff_reward"]
    assert torch.isfinite(diff.sum())  # a batch loss stays finite: 0 in the bad rows
    (grad,) = torch.autograd.grad(diff.sum(), action)
    (twin_grad,) = torch.autograd.grad(twin_diff.sum(), twin_action)
    assert torch.isfinite(grad[good]).all()
    torch.testing.assert_close(grad[good], twin_grad[good])
    torch.testing.assert_close(diff[good], twin_diff[good])
    torch.testing.assert_close(out[0][good], ref[0][good])


def test_a_non_finite_action_still_raises_and_changes_nothing():
    env = make_vec("pmc", num_envs=N, seed=0)
    env.reset(seed=0)
    poison(env)
    env.step(torch.zeros(env.action_space.shape))  # rows found: the report is pending
    before = env.core.snapshot()
    action = torch.zeros(env.action_space.shape)
    action[2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"NaN or inf .* env rows \[2\]"):
        env.step(action)
    for key in ("generator",):
        assert torch.equal(before[key], env.core.snapshot()[key])
    with pytest.warns(RuntimeWarning, match=r"env rows \[1, 4, 6\]"):
        env.step(torch.zeros(env.action_space.shape))


def test_without_the_action_check_rows_are_still_terminated_but_not_warned():
    env = make_vec("pmc", num_envs=N, seed=0, check_actions=False)
    env.reset(seed=0)
    poison(env)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        obs, _, terminated, _, info = env.step(torch.zeros(env.action_space.shape))
        env.step(torch.zeros(env.action_space.shape))
    assert info["nonfinite"].tolist() == mask(BAD) and terminated[BAD].all() and finite(obs)
    assert not nonfinite_warnings(record)  # no flag read, no host sync: nothing to warn with


def test_every_face_marks_the_rows():
    one = gym.make(ENV_ID)
    one.reset(seed=0)
    poison(one.unwrapped, rows=[0])
    _, reward, terminated, truncated, info = one.step(np.zeros(one.action_space.shape, np.float32))
    assert info["nonfinite"] is True and terminated and not truncated and np.isfinite(reward)

    ma = diffaero_envs.parallel_env("DiffAero/MultiAgentPositionControl-v0", num_envs=4, seed=0)
    ma.reset(seed=0)
    poison(ma, rows=[2])
    actions = {a: torch.zeros(4, ma.core.action_dim) for a in ma.agents}
    with pytest.warns(RuntimeWarning, match=r"env rows \[2\] \(1 of 4\)"):
        obs, rewards, terms, _, infos = ma.step(actions)
        ma.step(actions)
    for agent in ma.agents:
        assert infos[agent]["nonfinite"].tolist() == [False, False, True, False]
        assert terms[agent][2] and finite(obs[agent], rewards[agent])

    world = diffaero_envs.parallel_env("DiffAero/MultiAgentPositionControl-v0", seed=0)
    world.reset(seed=0)
    poison(world, rows=[0])
    _, _, terms, _, infos = world.step({a: np.zeros(world.core.action_dim) for a in world.agents})
    assert all(info["nonfinite"] is True for info in infos.values()) and all(terms.values())
    assert world.agents == []  # the world ended


@pytest.mark.slow
def test_compiled_steps_detect_the_same_rows_as_eager():
    envs = [make_vec("pmc", num_envs=N, seed=0, compile=c) for c in (False, True)]
    results = []
    for env in envs:
        env.reset(seed=0)
        poison(env)
        with pytest.warns(RuntimeWarning, match=r"env rows \[1, 4, 6\]"):
            obs, reward, terminated, _, info = env.step(torch.zeros(env.action_space.shape))
            env.step(torch.zeros(env.action_space.shape))
        assert finite(obs, reward, info["state"])
        results.append((info["nonfinite"], terminated, reward))
    for eager, compiled in zip(*results, strict=True):
        torch.testing.assert_close(compiled, eager)
