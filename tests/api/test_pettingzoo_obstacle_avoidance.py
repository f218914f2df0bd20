"""PettingZoo conformance of Multi-agent Obstacle Avoidance (dict observations per agent).

The one-world view runs PettingZoo's own tests; the batched extension is checked against
one-world envs holding the same worlds, and bad inputs against their messages.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from conftest import DYNAMICS, assert_snapshots_equal
from gymnasium import spaces
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test
from pettingzoo.test.state_test import state_test
from pettingzoo.utils.conversions import parallel_to_aec

import diffaero_envs
from diffaero_envs.dynamics.base import tree_map
from diffaero_envs.pettingzoo import obstacle_avoidance_v0

MA_OA = "DiffAero/MultiAgentObstacleAvoidance-v0"
SMALL = {"camera": {"height": 3, "width": 4}}  # small images: the checks stay fast


def _no_warnings(fn, *args, **kwargs) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_pettingzoo_official_tests(dynamics):
    def make():
        return diffaero_envs.parallel_env(MA_OA, n_agents=3, dynamics=dynamics, **SMALL)

    _no_warnings(parallel_api_test, make(), num_cycles=300)
    _no_warnings(parallel_seed_test, make, num_cycles=100)
    _no_warnings(state_test, parallel_to_aec(make()), make())
    _no_warnings(api_test, parallel_to_aec(make()), num_cycles=50)


@pytest.mark.parametrize("sensor", ["lidar", "relpos"])
def test_parallel_api_with_other_sensors_and_the_room(sensor):
    env = diffaero_envs.parallel_env(MA_OA, n_agents=2, sensor=sensor, scene={"preset": "room"})
    _no_warnings(parallel_api_test, env, num_cycles=300)
    space = env.observation_space("drone_1")
    assert isinstance(space, spaces.Dict) and set(space) == {"state", "perception"}
    assert space["state"].shape == (9 + 6,)


def test_module_spaces_and_max_cycles():
    _no_warnings(max_cycles_test, obstacle_avoidance_v0)
    env = obstacle_avoidance_v0.parallel_env(n_agents=3, max_cycles=4, **SMALL)
    assert env.metadata["name"] == "obstacle_avoidance_v0"
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.observation_space(agent)["perception"].shape == (1, 3, 4)
    assert env.state_space.shape == (16 * 3 + 3 * 30 * 3,)
    obs, _ = env.reset(seed=0)
    assert all(env.observation_space(a).contains(obs[a]) for a in env.agents)
    steps = 0
    while env.agents:
        _, _, term, trunc, _ = env.step({a: np.zeros(3, np.float32) for a in env.agents})
        steps += 1
    assert steps <= 4 and (any(term.values()) or all(trunc.values()))
    aec = obstacle_avoidance_v0.env(n_agents=2)
    aec.reset(seed=0)
    assert aec.possible_agents == ["drone_0", "drone_1"]


def _load_world(src, i: int, dst) -> None:
    """Copy world ``i`` of batched core ``src`` (episode, parameters, counters) into ``dst``."""

    def row(x):
        return x[i : i + 1].detach().clone()

    dst.state, dst.params = tree_map(row, src.state), tree_map(row, src.params)
    dst.task_state, dst.counters = tree_map(row, src.task_state), tree_map(row, src.counters)
    dst.action_low, dst.action_scale = row(src.action_low), row(src.action_scale)


@pytest.mark.parametrize("dynamics", ["pmc", "quad"])
def test_batched_extension_agrees_with_one_world_envs(dynamics):
    """N one-world envs holding world i of a batched env reproduce it step by step.

    A world's episode depends on N (one keyed draw per env from the env's generator,
    SPEC.md 4.2), so each one-world env gets world i's episode, parameters and counters
    copied in, then both are stepped with the same actions until world i's episode ends.
    """
    n_envs, kw = 3, {"dynamics": dynamics, "dtype": "float64", "max_cycles": 30, **SMALL}
    batched = diffaero_envs.parallel_env(MA_OA, n_agents=3, num_envs=n_envs, seed=7, **kw)
    batched.reset(seed=7)
    worlds = []
    for i in range(n_envs):
        world = diffaero_envs.parallel_env(MA_OA, n_agents=3, seed=100 + i, **kw)
        world.reset(seed=100 + i)
        _load_world(batched.core, i, world.core)
        worlds.append(world)
    gen = torch.Generator().manual_seed(1)
    live = [True] * n_envs
    agents = batched.possible_agents
    shape = (n_envs, batched.core.action_dim)
    with torch.no_grad():
        for _ in range(30):
            actions = {a: torch.rand(shape, generator=gen).double() * 2 - 1 for a in agents}
            obs, rew, term, trunc, infos = batched.step(actions)
            for i, world in enumerate(worlds):
                if not live[i]:
                    continue
                w_obs, w_rew, w_term, w_trunc, w_info = world.step(
                    {a: actions[a][i].numpy() for a in agents}
                )
                done = bool(term["drone_0"][i] | trunc["drone_0"][i])
                assert w_term["drone_0"] == bool(term["drone_0"][i])
                assert w_trunc["drone_0"] == bool(trunc["drone_0"][i])
                for a in agents:
                    expected = infos[a]["final_obs"] if done else obs[a]
                    for key in ("state", "perception"):
                        np.testing.assert_allclose(
                            w_obs[a][key], expected[key][i].numpy(), rtol=1e-6, atol=1e-5
                        )
                    assert w_rew[a] == pytest.approx(float(rew[a][i]), rel=1e-9, abs=1e-9)
                    diff = float(infos[a]["diff_reward"][i])
                    assert w_info[a]["diff_reward"] == pytest.approx(diff, rel=1e-9, abs=1e-9)
                final = infos["drone_0"]["final_state"][i].numpy()
                np.testing.assert_allclose(world.state(), final, rtol=1e-6, atol=1e-5)
                live[i] = not done
            if not any(live):
                break
    assert not any(live)


def test_one_world_view_is_the_batched_env_with_one_world():
    """With equal seeds and N = 1 the one-world view and the batched extension coincide."""
    one = diffaero_envs.parallel_env(MA_OA, n_agents=2, seed=5, **SMALL)
    batched = diffaero_envs.parallel_env(MA_OA, n_agents=2, num_envs=1, seed=5, **SMALL)
    obs_one, _ = one.reset(seed=11)
    obs_b, _ = batched.reset(seed=11)
    gen = torch.Generator().manual_seed(2)
    steps = 0
    while one.agents:
        for a in one.agents:
            for key in ("state", "perception"):
                np.testing.assert_array_equal(obs_one[a][key], obs_b[a][key][0].numpy())
        np.testing.assert_array_equal(one.state(), batched.state()[0].numpy())
        actions = {a: torch.rand(1, 3, generator=gen) * 2 - 1 for a in one.agents}
        obs_one, rew_one, term_one, _, _ = one.step({a: v[0].numpy() for a, v in actions.items()})
        with torch.no_grad():
            obs_b, rew_b, term_b, _, info_b = batched.step(actions)
        obs_b = {a: info_b[a]["final_obs"] for a in obs_b}  # the one-world view never resets
        for a in rew_one:
            assert rew_one[a] == float(rew_b[a][0])
            assert term_one[a] == bool(term_b[a][0])
        steps += 1
    assert steps > 1


def test_batched_values_and_gradients():
    n_envs = 4
    env = diffaero_envs.parallel_env(MA_OA, n_agents=3, num_envs=n_envs, seed=0, **SMALL)
    obs, _ = env.reset(seed=0)
    assert obs["drone_0"]["perception"].shape == (n_envs, 1, 3, 4)
    assert obs["drone_0"]["state"].shape == (n_envs, 9 + 12)
    first = {a: torch.zeros(n_envs, 3, requires_grad=True) for a in env.agents}
    env.step(first)
    obs, rew, term, trunc, infos = env.step({a: torch.zeros(n_envs, 3) for a in env.agents})
    assert infos["drone_1"]["final_obs"]["state"].requires_grad
    torch.testing.assert_close(infos["drone_0"]["team_reward"], sum(rew.values()))
    grads = torch.autograd.grad(
        infos["drone_1"]["diff_reward"].sum(), list(first.values()), allow_unused=True
    )
    for agent, g in zip(first, grads, strict=True):
        nonzero = g is not None and bool((g != 0).any())
        assert nonzero == (agent == "drone_1"), agent
    env.detach()


def test_bad_inputs_raise_clear_errors():
    env = diffaero_envs.parallel_env(MA_OA, n_agents=3, **SMALL)
    env.reset(seed=0)
    before = env.core.snapshot()
    good = {a: np.zeros(3, np.float32) for a in env.possible_agents}
    with pytest.raises(ValueError, match=r"missing for agent\(s\) \['drone_2'\]"):
        env.step({a: v for a, v in good.items() if a != "drone_2"})
    with pytest.raises(ValueError, match=r"unknown agent\(s\) \['drone_5'\]"):
        env.step({**good, "drone_5": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match=r"action of drone_1 has shape \(2,\), expected \(3,\)"):
        env.step({**good, "drone_1": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="unknown agent 'drone_3'"):
        env.observation_space("drone_3")
    assert_snapshots_equal(before, env.core.snapshot())  # nothing changed
    batched = diffaero_envs.parallel_env(MA_OA, n_agents=2, num_envs=2, **SMALL)
    with pytest.raises(ValueError, match=r"action of drone_0 has shape \(3,\), expected \(2, 3\)"):
        batched.step({"drone_0": torch.zeros(3), "drone_1": torch.zeros(2, 3)})
    with pytest.raises(ValueError, match="n_agents must be >= 2"):
        diffaero_envs.parallel_env(MA_OA, n_agents=1)
    with pytest.raises(ValueError, match="n_agents must be >= 2"):
        obstacle_avoidance_v0.parallel_env(n_agents=0, num_envs=2)
    with pytest.raises(ValueError, match="Did you mean 'DiffAero/MultiAgentObstacleAvoidance-v0'"):
        diffaero_envs.parallel_env("DiffAero/MultiAgentObstacleAvoidance-v1")
    with pytest.raises(ValueError, match="one world"):
        obstacle_avoidance_v0.env(num_envs=2)
