"""Stable-Baselines3 adapter: the VecEnv contract, terminal observations, PPO/SAC, evaluation."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from adapter_helpers import SHORT, DictObsVectorEnv, make_vec, random_actions, to_dict_obs

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO, SAC  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize  # noqa: E402

from diffaero_envs.wrappers.sb3 import Sb3VecEnv  # noqa: E402


def _twins(num_envs: int = 6, dict_obs: bool = False, **kwargs):
    """An adapter and a raw torch env with the same seed (so they stay identical)."""
    kw = {**SHORT, "seed": 7, **kwargs}
    raw, inner = make_vec(num_envs, **kw), make_vec(num_envs, **kw)
    if dict_obs:
        inner = DictObsVectorEnv(inner)
    return Sb3VecEnv(inner), raw


def _assert_obs_close(actual, expected) -> None:
    if isinstance(expected, dict):
        assert set(actual) == set(expected)
        for key in expected:
            _assert_obs_close(actual[key], expected[key])
        return
    assert isinstance(actual, np.ndarray) and actual.dtype == np.float32
    np.testing.assert_allclose(actual, expected.numpy(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("dict_obs", [False, True], ids=["box", "dict"])
def test_step_matches_raw_env_and_terminal_obs_is_pre_reset(dict_obs):
    env, raw = _twins(dict_obs=dict_obs)
    assert isinstance(env, VecEnv) and env.num_envs == 6
    obs = env.reset()
    raw_obs, _ = raw.reset()
    convert = to_dict_obs if dict_obs else (lambda x: x)
    _assert_obs_close(obs, convert(raw_obs))
    first = {k: v[0] for k, v in obs.items()} if dict_obs else obs[0]
    assert env.observation_space.contains(first)
    gen = torch.Generator().manual_seed(0)
    seen = {"terminated": 0, "truncated": 0}
    for _ in range(20):
        actions = random_actions(6, 3, gen)
        obs, rewards, dones, infos = env.step(actions.numpy())
        r_obs, r_rew, term, trunc, info = raw.step(actions)
        assert rewards.dtype == np.float32 and rewards.shape == (6,)
        assert dones.dtype == np.bool_ and len(infos) == 6
        np.testing.assert_allclose(rewards, r_rew.numpy(), atol=1e-6)
        np.testing.assert_array_equal(dones, (term | trunc).numpy())
        _assert_obs_close(obs, convert(r_obs))  # reset observation for finished envs
        for i, item in enumerate(infos):
            if not dones[i]:
                assert item == {}
                continue
            final = convert(info["final_obs"])
            row = {k: v[i] for k, v in final.items()} if dict_obs else final[i]
            _assert_obs_close(item["terminal_observation"], row)
            assert item["TimeLimit.truncated"] == bool(trunc[i] and not term[i])
            assert item["episode"]["l"] == int(info["episode_stats"]["length"][i])
            assert item["episode"]["r"] == pytest.approx(float(info["episode_stats"]["return"][i]))
            assert item["is_success"] == bool(info["episode_stats"]["success"][i])
            seen["terminated" if term[i] else "truncated"] += 1
        # The terminal observation is the pre-reset one, not the returned reset observation.
        done_rows = np.flatnonzero(dones)
        if done_rows.size and not dict_obs:
            i = done_rows[0]
            assert not np.allclose(infos[i]["terminal_observation"], obs[i])
    assert seen["terminated"] > 0 and seen["truncated"] > 0, seen


def test_seed_reset_and_attribute_plumbing():
    env, _ = _twins()
    env.seed(3)
    first = env.reset()
    env.seed(3)
    np.testing.assert_array_equal(env.reset(), first)
    assert not np.array_equal(env.reset(), first)  # the seed is consumed by one reset
    assert env.get_attr("max_episode_steps") == [8] * 6
    assert env.get_attr("num_envs", indices=[1, 2]) == [6, 6]
    assert env.get_attr("render_mode") == [None] * 6 and env.render_mode is None
    env.set_attr("custom_flag", 5)
    assert env.get_attr("custom_flag", indices=0) == [5]
    with pytest.raises(ValueError, match="all of them"):
        env.set_attr("custom_flag", 1, indices=[0])
    assert env.env_method("get_state", indices=[0, 1])[0].shape == (6, 13)
    assert env.env_is_wrapped(Monitor) == [False] * 6  # its own VecMonitor counts episodes
    assert env.env_is_wrapped(VecNormalize) == [False] * 6


def test_vec_monitor_on_top_is_quiet_and_counts_the_env_episodes():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "statistics will be overwritten" would fail the test
        env = VecMonitor(_twins()[0])
    _, raw = _twins()
    env.reset()
    raw.reset()
    gen = torch.Generator().manual_seed(2)
    episodes = 0
    for _ in range(20):
        actions = random_actions(6, 3, gen)
        _, _, dones, infos = env.step(actions.numpy())
        *_, info = raw.step(actions)
        for i in np.flatnonzero(dones):
            assert infos[i]["episode"]["l"] == int(info["episode_stats"]["length"][i])
            ret = float(info["episode_stats"]["return"][i])
            assert infos[i]["episode"]["r"] == pytest.approx(ret)
            assert infos[i]["is_success"] == bool(info["episode_stats"]["success"][i])
            episodes += 1
    assert episodes > 6


def test_get_images_gives_one_frame_per_env():
    env = Sb3VecEnv(make_vec(10, render_mode="rgb_array", **SHORT, seed=0))  # more than 8
    env.reset()
    images = env.get_images()
    assert len(images) == 10
    assert all(im.dtype == np.uint8 and im.shape == images[0].shape for im in images)
    assert images[0].ndim == 3 and images[0].shape[2] == 3
    assert not np.array_equal(images[0], images[9])  # each world's own chase camera
    assert env.render().ndim == 3  # SB3 tiles them
    assert len(env.env.render()) == env.env.render_envs  # the vector env's own default stays
    with pytest.raises(RuntimeError, match="rgb_array"):
        _twins()[0].get_images()


def test_rejects_env_without_same_step_autoreset():
    with pytest.raises(ValueError, match="SAME_STEP"):
        Sb3VecEnv(make_vec(2, autoreset=False))


def test_steps_grow_no_graph():
    raw = make_vec(4, seed=0)
    raw.reset(seed=0)
    grad_actions = torch.zeros(4, 3, requires_grad=True)
    raw.step(grad_actions)  # leaves a graph in the env state
    assert raw.core.state.position.grad_fn is not None
    env = Sb3VecEnv(raw)
    env.reset()
    env.step(np.zeros((4, 3), dtype=np.float32))
    assert raw.core.state.position.grad_fn is None
    assert not raw.core.state.position.requires_grad


@pytest.mark.parametrize("dict_obs", [False, True], ids=["box", "dict"])
def test_ppo_updates_fill_episode_buffers(dict_obs):
    env, _ = _twins(num_envs=8, dict_obs=dict_obs)
    policy = "MultiInputPolicy" if dict_obs else "MlpPolicy"
    model = PPO(policy, env, n_steps=16, batch_size=64, n_epochs=2, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(3 * 16 * 8)
    assert model.num_timesteps == 3 * 16 * 8
    assert len(model.ep_info_buffer) > 0 and len(model.ep_success_buffer) > 0
    assert all(info["l"] <= 8 for info in model.ep_info_buffer)
    after = list(model.policy.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))


def test_sac_learns_a_few_steps():
    env, _ = _twins(num_envs=4)
    model = SAC("MlpPolicy", env, learning_starts=8, batch_size=16, seed=0, device="cpu")
    model.learn(64)
    assert model.replay_buffer.size() > 0
    assert model.replay_buffer.timeouts.any()  # TimeLimit.truncated reached the buffer


def test_evaluate_policy_uses_episode_infos_without_warning():
    env, _ = _twins(num_envs=4)
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=32, seed=0, device="cpu")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the Monitor warning would fail the test
        rewards, lengths = evaluate_policy(
            model, env, n_eval_episodes=8, return_episode_rewards=True
        )
    assert len(rewards) == 8 and all(1 <= n <= 8 for n in lengths)


def test_vec_normalize_keeps_raw_episode_returns():
    env, raw = _twins(num_envs=4)
    norm = VecNormalize(env, norm_obs=True, norm_reward=True)
    norm.reset()
    raw.reset()
    gen = torch.Generator().manual_seed(1)
    returns = []
    for _ in range(12):
        actions = random_actions(4, 3, gen)
        obs, rewards, dones, infos = norm.step(actions.numpy())
        r_obs, r_rew, *_ = raw.step(actions)
        np.testing.assert_allclose(norm.get_original_obs(), r_obs.numpy(), atol=1e-6)
        np.testing.assert_allclose(norm.get_original_reward(), r_rew.numpy(), atol=1e-6)
        assert not np.allclose(obs, r_obs.numpy())  # observations are normalized
        returns += [info["episode"]["r"] for info in infos if "episode" in info]
    assert returns and all(np.isfinite(returns))
    model = PPO("MlpPolicy", norm, n_steps=8, batch_size=32, seed=0, device="cpu")
    model.learn(2 * 8 * 4)
    assert model.num_timesteps == 64
