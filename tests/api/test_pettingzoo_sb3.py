"""PettingZoo -> SB3: (world, agent) slots, terminal observations, per-agent returns, PPO."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from adapter_helpers import SHORT_MA, has_multi_agent, make_parallel

pytest.importorskip("stable_baselines3")
if not has_multi_agent():
    pytest.skip("multi-agent PositionControl (issue 5) is not available", allow_module_level=True)

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv  # noqa: E402

from diffaero_envs.wrappers.pettingzoo_sb3 import PettingZooSb3VecEnv  # noqa: E402

N, A = 4, 3


def _twins(**kwargs):
    kw = {**SHORT_MA, "seed": 3, **kwargs}
    return PettingZooSb3VecEnv(make_parallel(N, A, **kw)), make_parallel(N, A, **kw)


def test_slots_match_the_parallel_env():
    env, raw = _twins()
    assert isinstance(env, VecEnv) and env.num_envs == N * A
    assert env.observation_space.shape == raw.observation_space("drone_0").shape
    obs = env.reset()
    raw_obs, _ = raw.reset()
    assert obs.dtype == np.float32 and obs.shape == (N * A, *env.observation_space.shape)
    # world-major: slot k is world k // A, agent k % A
    np.testing.assert_allclose(obs[A * 2 + 1], raw_obs["drone_1"][2].numpy(), atol=1e-6)
    gen = torch.Generator().manual_seed(0)
    returns = torch.zeros(N, A)
    finished = {"terminated": 0, "truncated": 0}
    for _ in range(20):
        act = 2.0 * torch.rand(N, A, 3, generator=gen) - 1.0
        obs, rewards, dones, infos = env.step(act.reshape(N * A, 3).numpy())
        r_obs, r_rew, term, trunc, info = raw.step({f"drone_{i}": act[:, i] for i in range(A)})
        reward = torch.stack([r_rew[f"drone_{i}"] for i in range(A)], dim=1)
        np.testing.assert_allclose(rewards, reward.reshape(-1).numpy(), atol=1e-6)
        done = (term["drone_0"] | trunc["drone_0"]).repeat_interleave(A)
        np.testing.assert_array_equal(dones, done.numpy())
        np.testing.assert_allclose(obs[A * 3], r_obs["drone_0"][3].numpy(), atol=1e-6)
        returns += reward
        for k in np.flatnonzero(dones):
            w, i = divmod(int(k), A)
            agent_info = info[f"drone_{i}"]
            final = agent_info["final_obs"][w].numpy()
            np.testing.assert_allclose(infos[k]["terminal_observation"], final, atol=1e-6)
            assert infos[k]["TimeLimit.truncated"] == bool(
                trunc["drone_0"][w] and not term["drone_0"][w]
            )
            assert infos[k]["episode"]["r"] == pytest.approx(float(returns[w, i]), abs=1e-3)
            assert infos[k]["episode"]["l"] == int(agent_info["episode_stats"]["length"][w])
            assert infos[k]["is_success"] == bool(agent_info["episode_stats"]["success"][w])
            finished["terminated" if term["drone_0"][w] else "truncated"] += 1
        world_done = term["drone_0"] | trunc["drone_0"]
        returns[world_done] = 0.0
    assert finished["terminated"] > 0 and finished["truncated"] > 0, finished


def test_ppo_shares_one_policy_across_drones():
    env, _ = _twins()
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=48, n_epochs=2, seed=0, device="cpu")
    model.learn(2 * 8 * N * A)
    assert model.num_timesteps == 2 * 8 * N * A
    assert len(model.ep_info_buffer) > 0


def test_rejects_the_one_world_view():
    import diffaero_envs

    one_world = diffaero_envs.parallel_env("DiffAero/MultiAgentPositionControl-v0", n_agents=2)
    with pytest.raises(ValueError, match="batched"):
        PettingZooSb3VecEnv(one_world)
