"""Registration by import path, one meaning of ``max_episode_steps``, and pickling (issue 25).

Specs name their entry points as ``"module:function"`` strings (``spec.to_json()`` round-trips)
and hold the task's default step limit; ``gym.make`` and ``gym.make_vec`` give the env one
limit, which Gymnasium's ``TimeLimit`` agrees with; the single, vector and PettingZoo envs
pickle with the standard :mod:`pickle` and continue the same trajectory.
"""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.registration import EnvSpec
from gymnasium.wrappers import TimeAwareObservation

import diffaero_envs
from diffaero_envs.pettingzoo import position_control_v0

PC = "DiffAero/PositionControl-v0"
SINGLE_IDS = [k for k, v in diffaero_envs.ENV_TABLE.items() if not getattr(v, "multi_agent", 0)]


@pytest.mark.parametrize("env_id", list(diffaero_envs.ENV_TABLE))
def test_spec_has_the_task_limit_and_json_round_trips(env_id):
    spec = gym.spec(env_id)
    config = diffaero_envs.ENV_TABLE[env_id].config_cls()
    assert spec.max_episode_steps == round(config.max_time / config.dt)
    assert isinstance(spec.entry_point, str) and isinstance(spec.vector_entry_point, str)
    assert EnvSpec.from_json(spec.to_json()) == spec


def test_made_env_spec_round_trips_and_remakes():
    env = gym.make(PC, seed=3)
    spec = EnvSpec.from_json(env.spec.to_json())
    assert spec == env.spec
    again = gym.make(spec)
    obs, _ = again.reset(seed=1)
    assert np.array_equal(obs, env.reset(seed=1)[0])


def test_spec_default_is_the_limit_of_both_makes():
    assert gym.make(PC).unwrapped.core.max_steps == 600
    assert gym.make_vec(PC, num_envs=2).core.max_steps == 600


@pytest.mark.parametrize("steps", [5, 1000])
def test_make_keyword_sets_the_env_limit_and_time_limit_agrees(steps):
    """The keyword lengthens as well as shortens; one truncation, on step ``steps``."""
    env = gym.make(PC, max_episode_steps=steps, seed=0)
    assert env.unwrapped.core.max_steps == steps and env.spec.max_episode_steps == steps
    assert gym.make_vec(PC, num_envs=2, max_episode_steps=steps).core.max_steps == steps
    if steps > 5:
        return
    env.reset(seed=0)
    hover = np.zeros(env.action_space.shape, np.float32)
    truncations = []
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(hover)
        truncations.append(trunc)
        assert not term
    assert truncations == [False] * (steps - 1) + [True]


def test_make_longer_limit_is_not_cut_by_a_hidden_one():
    """gym.make(id, max_episode_steps=601) runs past the task's 600 steps (it stopped there)."""
    env = gym.make(PC, max_episode_steps=601, seed=0)
    env.reset(seed=0)
    env.unwrapped.core.step_count = torch.full((1,), 599)  # skip to the old limit
    _, _, term, trunc, _ = env.step(np.zeros(env.action_space.shape, np.float32))
    assert not (term or trunc)
    _, _, term, trunc, _ = env.step(np.zeros(env.action_space.shape, np.float32))
    assert trunc and not term


def test_make_minus_one_keeps_the_env_limit_without_time_limit():
    env = gym.make(PC, max_episode_steps=-1)
    assert env.unwrapped.core.max_steps == 600
    assert "TimeLimit" not in str(env)


def test_max_time_still_sets_the_limit_and_a_cut_longer_one_warns():
    assert gym.make(PC, max_time=2.0).unwrapped.core.max_steps == 60
    assert gym.make_vec(PC, num_envs=2, max_time=2.0).core.max_steps == 60
    with pytest.warns(UserWarning, match="pass max_episode_steps=1200"):
        gym.make(PC, max_time=40.0)


def test_time_aware_observation_works():
    env = TimeAwareObservation(gym.make(PC))
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape


def _equal(a, b) -> bool:
    """Equal nested outputs (tensors, arrays, dicts, tuples, scalars)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def _continues_after_pickle(env, action, steps: int = 4) -> None:
    """Pickle mid-episode; the copy and the original step alike."""
    for _ in range(3):
        env.step(action)
    copy = pickle.loads(pickle.dumps(env))
    for _ in range(steps):
        assert _equal(env.step(action), copy.step(action))


@pytest.mark.parametrize("env_id", SINGLE_IDS)
def test_single_env_pickles_and_continues(env_id):
    env = gym.make(env_id, seed=1)
    env.reset(seed=1)
    _continues_after_pickle(env, env.action_space.sample())


@pytest.mark.parametrize("env_id", list(diffaero_envs.ENV_TABLE))
def test_vector_env_pickles_and_continues(env_id):
    kw = {"n_agents": 2} if getattr(diffaero_envs.ENV_TABLE[env_id], "multi_agent", 0) else {}
    env = gym.make_vec(env_id, num_envs=3, seed=1, max_episode_steps=5, **kw)
    env.reset(seed=1)
    action = torch.rand(env.action_space.shape, generator=torch.Generator().manual_seed(0))
    _continues_after_pickle(env, 2 * action - 1, steps=8)  # through an autoreset


@pytest.mark.parametrize("num_envs", [None, 3])
def test_pettingzoo_envs_pickle_and_continue(num_envs):
    env = position_control_v0.parallel_env(n_agents=2, num_envs=num_envs, seed=2)
    env.reset(seed=2)
    shape = env.action_space("drone_0").shape
    shape = shape if num_envs is None else (num_envs, *shape)
    value = np.full(shape, 0.1, np.float32)
    action = {a: value if num_envs is None else torch.as_tensor(value) for a in env.agents}
    _continues_after_pickle(env, action)


def test_aec_env_pickles():
    env = position_control_v0.env(n_agents=2)
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        copy = pickle.loads(pickle.dumps(env))
    assert copy.agents == env.agents


@pytest.mark.slow
def test_compiled_vector_env_pickles_and_continues():
    """compile=True: the compiled cores are rebuilt, the episode counters kept (through a reset).

    test_one_engine's pc-pmc configuration, so the compiled graph is shared with it.
    """
    env = gym.make_vec(
        PC, num_envs=6, dynamics="pmc", seed=1, compile=True, dtype="float64",
        max_episode_steps=9, randomize=True,
    )  # fmt: skip
    env.reset(seed=1)
    action = torch.full(env.action_space.shape, 0.1, dtype=torch.float64)
    _continues_after_pickle(env, action, steps=10)


def test_vector_spec_reports_the_env_limit_and_round_trips():
    env = gym.make_vec(PC, num_envs=2, max_episode_steps=7)
    assert env.spec.max_episode_steps == 7 == env.max_episode_steps
    assert gym.make_vec(PC, num_envs=2, max_time=2.0).spec.max_episode_steps == 60
    spec = EnvSpec.from_json(env.spec.to_json())
    assert spec == env.spec and gym.make_vec(spec).core.max_steps == 7
