"""PettingZoo conformance of the multi-agent tasks, and the batched extension against one world.

The one-world view (``num_envs=None``) runs PettingZoo's own tests: ``parallel_api_test``,
``parallel_seed_test``, the state test, ``api_test`` on ``parallel_to_aec`` and
``max_cycles_test``. The batched extension (``num_envs=N``) is checked against one-world envs.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from conftest import DYNAMICS
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test
from pettingzoo.test.state_test import state_test
from pettingzoo.utils.conversions import parallel_to_aec

import diffaero_envs
from diffaero_envs.dynamics.base import tree_map
from diffaero_envs.pettingzoo import position_control_v0

MA_IDS = ["DiffAero/MultiAgentPositionControl-v0"]
MA_ID = MA_IDS[0]


def _no_warnings(fn, *args, **kwargs) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("env_id", MA_IDS)
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_pettingzoo_official_tests(env_id, dynamics):
    def make():
        return diffaero_envs.parallel_env(env_id, dynamics=dynamics)

    _no_warnings(parallel_api_test, make(), num_cycles=1000)
    _no_warnings(parallel_seed_test, make)
    _no_warnings(state_test, parallel_to_aec(make()), make())
    _no_warnings(api_test, parallel_to_aec(make()), num_cycles=200)


@pytest.mark.parametrize("n_agents", [2, 3, 8])
def test_parallel_api_for_other_agent_counts(n_agents):
    env = diffaero_envs.parallel_env(MA_ID, n_agents=n_agents, obs_frame="world")
    _no_warnings(parallel_api_test, env, num_cycles=1000)
    assert env.possible_agents == [f"drone_{i}" for i in range(n_agents)]
    assert env.observation_space("drone_0").shape == (12 * n_agents + 1,)
    assert env.state_space.shape == (13 * n_agents + 6,)


def test_pettingzoo_module_and_max_cycles():
    _no_warnings(max_cycles_test, position_control_v0)
    env = position_control_v0.parallel_env(n_agents=3, max_cycles=5)
    assert env.max_cycles == 5
    env.reset(seed=0)
    for _ in range(5):
        assert env.agents == env.possible_agents
        _, _, term, trunc, _ = env.step({a: np.zeros(3, np.float32) for a in env.agents})
    assert trunc == dict.fromkeys(env.possible_agents, True) and not any(term.values())
    assert env.agents == []
    env.max_cycles = 7  # settable, as parallel_api_test does
    assert env.max_cycles == 7 and env.core.task.max_steps == 7
    aec = position_control_v0.env(n_agents=2)
    aec.reset(seed=0)
    assert aec.possible_agents == ["drone_0", "drone_1"]


def test_spaces_are_cached_per_agent_and_describe_one_agent():
    env = diffaero_envs.parallel_env(MA_ID, n_agents=4, dynamics="quad")
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert env.action_space(agent).shape == (4,)
        assert env.observation_space(agent).shape == (49,)
    assert env.action_space("drone_0") is not env.action_space("drone_1")
    batched = diffaero_envs.parallel_env(MA_ID, num_envs=3, dtype="float64")
    assert batched.observation_space("drone_0").shape == (49,)
    assert batched.observation_space("drone_0").dtype == np.float64
    assert batched.state_space.shape == (58,)


def test_one_world_view_values_and_episode_end():
    env = diffaero_envs.parallel_env(MA_ID, seed=3)
    obs, infos = env.reset(seed=3)
    assert set(obs) == set(infos) == set(env.possible_agents)
    assert all(isinstance(o, np.ndarray) and o.dtype == np.float32 for o in obs.values())
    assert env.state_space.contains(env.state())
    step = 0
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rew, term, trunc, infos = env.step(actions)
        step += 1
        assert all(isinstance(r, float) for r in rew.values())
        assert len(set(term.values())) == 1 and len(set(trunc.values())) == 1
        team = infos["drone_0"]["team_reward"]
        assert team == pytest.approx(sum(rew.values()), rel=1e-5, abs=1e-5)
        assert set(infos["drone_0"]) == {
            "diff_reward", "team_reward", "success", "nonfinite", "reward_terms"
        }  # fmt: skip
        assert env.state_space.contains(env.state())
    assert any(term.values()) or any(trunc.values())
    with pytest.raises(RuntimeError, match="reset"):
        env.step(actions)
    env.reset()
    assert env.agents == env.possible_agents


def test_batched_extension_values_autoreset_and_gradients():
    n_envs = 6
    env = diffaero_envs.parallel_env(MA_ID, num_envs=n_envs, seed=0, max_cycles=3)
    obs, _ = env.reset(seed=0)
    assert all(o.shape == (n_envs, 49) for o in obs.values())
    assert env.state().shape == (n_envs, 58)
    gen = torch.Generator().manual_seed(0)
    first = {a: torch.rand(n_envs, 3, generator=gen).requires_grad_(True) for a in env.agents}
    env.step(first)
    env.step({a: torch.rand(n_envs, 3, generator=gen) * 2 - 1 for a in env.agents})
    obs, rew, term, trunc, infos = env.step({a: torch.zeros(n_envs, 3) for a in env.agents})
    assert env.agents == env.possible_agents  # worlds reset themselves
    done = term["drone_0"] | trunc["drone_0"]
    assert bool(done.all())  # max_cycles = 3
    info = infos["drone_2"]
    assert torch.equal(info["_final_obs"], done) and torch.equal(info["reset_mask"], done)
    assert info["final_obs"].shape == (n_envs, 49) and info["final_obs"].requires_grad
    assert not torch.equal(info["final_obs"], obs["drone_2"])
    assert info["team_reward"] is infos["drone_0"]["team_reward"]
    assert info["final_state"] is infos["drone_0"]["final_state"]
    assert torch.allclose(info["team_reward"], sum(rew.values()))
    # agent 2's differentiable reward reaches its own first action, not the others'
    grads = torch.autograd.grad(info["diff_reward"].sum(), list(first.values()), allow_unused=True)
    for agent, g in zip(first, grads, strict=True):
        nonzero = g is not None and bool((g != 0).any())
        assert nonzero == (agent == "drone_2"), agent
    env.detach()


def _load_world(src, i: int, dst) -> None:
    """Copy world ``i`` of batched core ``src`` (episode, parameters, counters) into ``dst``."""

    def row(x):
        return x[i : i + 1].detach().clone()

    dst.state, dst.params = tree_map(row, src.state), tree_map(row, src.params)
    dst.task_state, dst.counters = tree_map(row, src.task_state), tree_map(row, src.counters)
    dst.action_low, dst.action_scale = row(src.action_low), row(src.action_scale)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_batched_extension_agrees_with_one_world_envs(dynamics):
    """N one-world envs reproduce the N worlds of a batched env, step by step.

    The normative random stream (SPEC.md 4.2) is one generator per env instance with full-batch
    draws, so world i's episode depends on N and no seed of a one-world env reproduces it.
    Each one-world env therefore gets world i's drawn episode, parameters (randomized here)
    and counters copied in; both are then stepped with the same actions and must agree in
    observations, rewards, differentiable rewards, terminations, truncations and the global
    state until world i's episode ends (where the one-world terminal observation is the
    batched ``final_obs``). Same-seed agreement for N = 1 is tested separately.
    """
    n_envs, kw = 3, {"dynamics": dynamics, "dtype": "float64", "max_cycles": 40}
    batched = diffaero_envs.parallel_env(MA_ID, num_envs=n_envs, seed=7, **kw)
    batched.reset(seed=7)
    worlds = []
    for i in range(n_envs):
        world = diffaero_envs.parallel_env(MA_ID, seed=100 + i, **kw)
        world.reset(seed=100 + i)
        _load_world(batched.core, i, world.core)
        worlds.append(world)
    gen = torch.Generator().manual_seed(1)
    live = [True] * n_envs
    agents = batched.possible_agents
    shape = (n_envs, batched.core.action_dim)
    with torch.no_grad():
        for _ in range(40):
            actions = {
                a: torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1 for a in agents
            }
            obs, rew, term, trunc, infos = batched.step(actions)
            for i, world in enumerate(worlds):
                if not live[i]:
                    continue
                w_obs, w_rew, w_term, w_trunc, w_info = world.step(
                    {a: actions[a][i].numpy() for a in agents}
                )
                done = bool(term["drone_0"][i] | trunc["drone_0"][i])
                assert (w_term["drone_0"], w_trunc["drone_0"]) == (
                    bool(term["drone_0"][i]),
                    bool(trunc["drone_0"][i]),
                )
                for a in agents:
                    expected = (infos[a]["final_obs"] if done else obs[a])[i].numpy()
                    np.testing.assert_allclose(w_obs[a], expected, rtol=1e-6, atol=1e-5)
                    assert w_rew[a] == pytest.approx(float(rew[a][i]), rel=1e-9, abs=1e-9)
                    diff = float(infos[a]["diff_reward"][i])
                    assert w_info[a]["diff_reward"] == pytest.approx(diff, rel=1e-9, abs=1e-9)
                final = infos["drone_0"]["final_state"][i].numpy()
                np.testing.assert_allclose(world.state(), final, rtol=1e-6, atol=1e-5)
                live[i] = not done
            if not any(live):
                break
    assert not any(live)  # every world ended within max_cycles (= 40)


def test_one_world_view_is_the_batched_env_with_one_world():
    """With equal seeds and N = 1 the one-world view and the batched extension coincide."""
    one = diffaero_envs.parallel_env(MA_ID, n_agents=3, seed=5)
    batched = diffaero_envs.parallel_env(MA_ID, n_agents=3, num_envs=1, seed=5)
    obs_one, _ = one.reset(seed=11)
    obs_b, _ = batched.reset(seed=11)
    gen = torch.Generator().manual_seed(2)
    while one.agents:
        for a in one.agents:
            np.testing.assert_array_equal(obs_one[a], obs_b[a][0].numpy())
        np.testing.assert_array_equal(one.state(), batched.state()[0].numpy())
        actions = {a: torch.rand(1, 3, generator=gen) * 2 - 1 for a in one.agents}
        obs_one, rew_one, term_one, _, _ = one.step({a: v[0].numpy() for a, v in actions.items()})
        with torch.no_grad():
            obs_b, rew_b, term_b, _, info_b = batched.step(actions)
        obs_b = {a: info_b[a]["final_obs"] for a in obs_b}  # the one-world view never resets
        for a in rew_one:
            assert rew_one[a] == float(rew_b[a][0])
            assert term_one[a] == bool(term_b[a][0])


# ----------------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------------
def _zeros(env, batch: tuple[int, ...] = ()):
    return {a: np.zeros((*batch, env.core.action_dim), np.float32) for a in env.possible_agents}


def test_bad_action_dicts_raise_clear_errors():
    env = diffaero_envs.parallel_env(MA_ID)
    env.reset(seed=0)
    before = env.core.snapshot()
    good = _zeros(env)
    with pytest.raises(ValueError, match=r"missing for agent\(s\) \['drone_3'\]"):
        env.step({a: v for a, v in good.items() if a != "drone_3"})
    with pytest.raises(ValueError, match=r"unknown agent\(s\) \['drone_7'\]"):
        env.step({**good, "drone_7": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match=r"action of drone_1 has shape \(4,\), expected \(3,\)"):
        env.step({**good, "drone_1": np.zeros(4, np.float32)})
    with pytest.raises(TypeError, match="action of drone_2 has dtype int64"):
        env.step({**good, "drone_2": np.zeros(3, np.int64)})
    with pytest.raises(TypeError, match="action of drone_0 is None"):
        env.step({**good, "drone_0": None})
    with pytest.raises(TypeError, match="dict agent -> action"):
        env.step(np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        env.step({**good, "drone_0": np.full(3, np.nan, np.float32)})
    with pytest.raises(ValueError, match="unknown agent 'drone_9'"):
        env.observation_space("drone_9")
    from conftest import assert_snapshots_equal

    assert_snapshots_equal(before, env.core.snapshot())  # nothing changed


def test_bad_batched_actions_raise():
    env = diffaero_envs.parallel_env(MA_ID, num_envs=4)
    env.reset(seed=0)
    good = {a: torch.zeros(4, 3) for a in env.possible_agents}
    with pytest.raises(ValueError, match=r"action of drone_0 has shape \(3,\), expected \(4, 3\)"):
        env.step({**good, "drone_0": torch.zeros(3)})
    with pytest.raises(TypeError, match="action of drone_1 has dtype torch.int64"):
        env.step({**good, "drone_1": torch.zeros(4, 3, dtype=torch.long)})


def test_bad_construction_raises():
    with pytest.raises(ValueError, match="n_agents must be >= 2"):
        diffaero_envs.parallel_env(MA_ID, n_agents=1)
    with pytest.raises(ValueError, match="n_agents must be >= 2"):
        position_control_v0.parallel_env(n_agents=0, num_envs=4)
    with pytest.raises(TypeError, match="n_agents must be an integer"):
        diffaero_envs.parallel_env(MA_ID, n_agents=2.5)
    with pytest.raises(ValueError, match="single-agent task"):
        diffaero_envs.parallel_env("DiffAero/PositionControl-v0")
    with pytest.raises(ValueError, match="Did you mean 'DiffAero/MultiAgentPositionControl-v0'"):
        diffaero_envs.parallel_env("DiffAero/MultiAgentPositionControl-v1")
    with pytest.raises(ValueError, match="no autoreset"):
        diffaero_envs.parallel_env(MA_ID, autoreset=True)
    with pytest.raises(ValueError, match="world frame only"):
        diffaero_envs.parallel_env(MA_ID, obs_frame="local")
    with pytest.raises(TypeError, match="unknown config key 'n_agent'"):
        diffaero_envs.parallel_env(MA_ID, n_agent=3)
    with pytest.raises(ValueError, match="one world"):
        position_control_v0.env(num_envs=4)


def test_batched_view_accepts_the_options_of_pettingzoo_tests():
    """reset(seed, options) as PettingZoo's tests call it; reset_mask still acts."""
    env = position_control_v0.parallel_env(n_agents=2, num_envs=3)
    env.reset(seed=0, options=None)
    env.reset(seed=0, options={"options": 1})  # parallel_test / api_test pass this
    before = env.state().clone()
    mask = torch.tensor([True, False, False])
    env.reset(options={"reset_mask": mask, "options": 1})
    assert torch.equal(env.state()[1:], before[1:]) and not torch.equal(env.state()[0], before[0])


def test_render_test_refuses_human_with_the_reason_and_passes_on_rgb_array():
    """render_test asks for render_mode="human" first: refused, the message says why."""
    from pettingzoo.test import render_test

    with pytest.raises(ValueError, match="no 'human' mode: the envs are headless.*render_test"):
        render_test(position_control_v0.env)

    def rgb_env(render_mode=None):
        return position_control_v0.env(n_agents=2, render_mode="rgb_array")

    render_test(rgb_env)  # its rgb_array checks on every mode the env lists
