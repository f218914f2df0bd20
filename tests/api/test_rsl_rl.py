"""rsl_rl adapter: the 5.x VecEnv contract, time_outs at truncation, OnPolicyRunner.learn."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from adapter_helpers import SHORT, DictObsVectorEnv, make_vec, random_actions

pytest.importorskip("rsl_rl")

from rsl_rl.env import VecEnv  # noqa: E402
from rsl_rl.runners import OnPolicyRunner  # noqa: E402

from diffaero_envs.wrappers.rsl_rl import RslRlVecEnv, default_runner_cfg  # noqa: E402


def _twins(num_envs: int = 6, dict_obs: bool = False, clip_actions=None, **kwargs):
    kw = {**SHORT, "seed": 11, **kwargs}
    raw, inner = make_vec(num_envs, **kw), make_vec(num_envs, **kw)
    if dict_obs:
        inner = DictObsVectorEnv(inner)
    env = RslRlVecEnv(inner, clip_actions=clip_actions)
    raw.reset()
    return env, raw


def _small_cfg(**overrides):
    hidden = {"hidden_dims": [16, 16]}
    return default_runner_cfg(num_steps_per_env=8, actor=hidden, critic=hidden, **overrides)


def test_attributes_and_observation_groups():
    env, raw = _twins()
    assert isinstance(env, VecEnv)
    assert (env.num_envs, env.num_actions, env.max_episode_length) == (6, 3, 8)
    assert env.device == torch.device("cpu") and env.unwrapped is env
    assert env.step_dt == pytest.approx(0.1) and env.cfg["dynamics"] == "pmc"
    obs = env.get_observations()
    assert obs.batch_size == torch.Size([6])
    assert set(obs.keys()) == {"policy", "critic"}
    torch.testing.assert_close(obs["policy"], raw.get_obs())
    torch.testing.assert_close(obs["critic"], raw.get_state())
    # get_observations never resets or steps.
    steps = env.episode_length_buf.clone()
    torch.testing.assert_close(env.get_observations()["policy"], obs["policy"])
    assert torch.equal(env.episode_length_buf, steps)


def test_dict_observations_become_groups():
    env, _ = _twins(dict_obs=True)
    obs = env.get_observations()
    assert set(obs.keys()) == {"policy", "perception", "critic"}
    assert obs["perception"].shape == (6, 1, 4, 4) and obs["policy"].shape == (6, 9)


def test_step_time_outs_and_post_reset_observations():
    env, raw = _twins()
    gen = torch.Generator().manual_seed(0)
    seen = {"terminated": 0, "truncated": 0}
    for _ in range(24):
        actions = random_actions(6, 3, gen)
        obs, rewards, dones, extras = env.step(actions)
        r_obs, r_rew, term, trunc, info = raw.step(actions)
        torch.testing.assert_close(obs["policy"], r_obs)  # same-step reset observation
        torch.testing.assert_close(obs["critic"], info["state"])
        torch.testing.assert_close(rewards, r_rew)
        assert dones.dtype == torch.long and torch.equal(dones.bool(), term | trunc)
        assert torch.equal(extras["time_outs"], trunc & ~term)
        done = term | trunc
        if done.any():
            log = extras["log"]
            assert set(log) == {"return", "success"}  # rsl_rl counts the length itself
            torch.testing.assert_close(log["return"], info["episode_stats"]["return"][done])
            success = info["episode_stats"]["success"][done].float()
            torch.testing.assert_close(log["success"], success)
        else:
            assert "log" not in extras
        seen["terminated"] += int(term.sum())
        seen["truncated"] += int(trunc.sum())
    assert seen["terminated"] > 0 and seen["truncated"] > 0, seen


def test_clip_actions_clamps_before_stepping_and_narrows_the_space():
    env, raw = _twins(clip_actions=0.25)
    assert env.clip_actions == 0.25
    assert env.single_action_space.shape == (3,) and env.action_space.shape == (6, 3)
    assert (env.single_action_space.low == -0.25).all()
    assert (env.single_action_space.high == 0.25).all()
    actions = 2.0 * torch.ones(6, 3)
    obs, *_ = env.step(actions)
    r_obs, *_ = raw.step(actions.clamp(-0.25, 0.25))
    torch.testing.assert_close(obs["policy"], r_obs)
    unclipped, _ = _twins()
    assert (unclipped.single_action_space.low == -1).all() and unclipped.clip_actions is None
    with pytest.raises(ValueError, match="clip_actions"):
        _twins(clip_actions=0.0)


def test_reset_seed_spaces_and_render_mode():
    env, raw = _twins()
    obs, extras = env.reset()
    assert isinstance(extras, dict) and obs.batch_size == torch.Size([6])
    raw_obs, _ = raw.reset()  # the second reset of each (the adapter reset once when built)
    torch.testing.assert_close(obs["policy"], raw_obs)
    assert env.get_observations() is obs
    assert env.seed(5) == 5
    first = env.get_observations()["policy"].clone()
    env.step(torch.zeros(6, 3))
    env.seed(5)
    torch.testing.assert_close(env.get_observations()["policy"], first)
    assert torch.equal(env.episode_length_buf, torch.zeros(6, dtype=torch.long))
    assert isinstance(env.seed(), int)  # -1: a random seed, returned
    single = env.single_observation_space
    assert set(single.spaces) == {"policy", "critic"}
    assert single["policy"].shape == (9,) and single["critic"].shape == (13,)
    assert env.observation_space["policy"].shape == (6, 9)
    assert env.single_action_space.shape == (3,) and env.action_space.shape == (6, 3)
    assert env.render_mode is None
    rendering, _ = _twins(render_mode="rgb_array")
    assert rendering.render_mode == "rgb_array"


def test_runner_prints_mean_episode_length_once(tmp_path: Path, capsys):
    env, _ = _twins(num_envs=16)
    torch.manual_seed(0)
    OnPolicyRunner(env, _small_cfg(), log_dir=str(tmp_path), device="cpu").learn(2)
    printed = capsys.readouterr().out
    assert printed.count("Learning iteration") == 2
    assert printed.count("Mean episode length") == 2  # rsl_rl's own, once per iteration
    assert printed.count("Mean episode success") == 2


def test_episode_length_buf_is_settable():
    env, _ = _twins()
    env.episode_length_buf = torch.full((6,), 7, dtype=torch.long)
    assert torch.equal(env.episode_length_buf, torch.full((6,), 7))
    _, _, dones, extras = env.step(torch.zeros(6, 3))
    # Step 8 of 8: every env that did not leave the box is truncated by the time limit.
    assert bool(dones.all())
    assert extras["time_outs"].any()
    assert torch.equal(env.episode_length_buf, torch.zeros(6, dtype=torch.long))
    with pytest.raises(ValueError, match="shape"):
        env.episode_length_buf = torch.zeros(5, dtype=torch.long)


def test_runner_learns_two_iterations_and_logs(tmp_path: Path):
    env, _ = _twins(num_envs=16)
    torch.manual_seed(0)
    runner = OnPolicyRunner(env, _small_cfg(), log_dir=str(tmp_path), device="cpu")
    before = [p.detach().clone() for p in runner.alg.actor.parameters()]
    runner.learn(2, init_at_random_ep_len=True)
    assert runner.current_learning_iteration == 1
    after = list(runner.alg.actor.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert (tmp_path / "model_1.pt").exists()
    assert list(tmp_path.glob("events.out.tfevents.*"))
    policy = runner.get_inference_policy()
    actions = policy(env.get_observations())
    assert actions.shape == (16, 3) and torch.isfinite(actions).all()


def test_runner_with_dict_observations(tmp_path: Path):
    env, _ = _twins(num_envs=8, dict_obs=True)
    cfg = _small_cfg(obs_groups={"actor": ["policy"], "critic": ["policy", "critic"]})
    runner = OnPolicyRunner(env, cfg, log_dir=None, device="cpu")
    runner.learn(1)
    assert runner.current_learning_iteration == 0


def test_env_usable_with_gradients_after_inference_mode_rollout(tmp_path: Path):
    env, _ = _twins(num_envs=8)
    OnPolicyRunner(env, _small_cfg(), log_dir=None, device="cpu").learn(1)
    # rsl_rl rolled out under torch.inference_mode(); the env state must not be inference tensors
    assert not env.core.state.position.is_inference()
    actions = torch.zeros(8, 3, requires_grad=True)
    _, _, _, _, info = env.env.step(actions)
    info["diff_reward"].sum().backward()
    assert actions.grad is not None and torch.isfinite(actions.grad).all()


def test_default_runner_cfg_merges_and_rejects_unknown_keys():
    cfg = default_runner_cfg(algorithm={"learning_rate": 3e-4})
    assert cfg["algorithm"]["learning_rate"] == 3e-4 and cfg["algorithm"]["class_name"] == "PPO"
    cfg["actor"]["hidden_dims"].append(1)
    assert default_runner_cfg()["actor"]["hidden_dims"] == [256, 256, 256]  # fresh copies
    with pytest.raises(KeyError, match="num_steps"):
        default_runner_cfg(num_step_per_env=4)
