"""TorchRL adapter: check_env_specs, rollouts with partial resets, seeding, gradients."""

from __future__ import annotations

import pytest
import torch
from adapter_helpers import (
    ENV_ID,
    MA_ENV_ID,
    SHORT,
    SHORT_MA,
    DictObsVectorEnv,
    has_multi_agent,
    make_parallel,
    make_vec,
    random_actions,
)

import diffaero_envs

pytest.importorskip("torchrl")

from tensordict.nn import TensorDictModule  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from diffaero_envs.wrappers.torchrl import TorchRLEnv, make_torchrl_env  # noqa: E402


def _env(num_envs: int = 6, dict_obs: bool = False, differentiable: bool = False, **kwargs):
    kw = {**SHORT, "seed": 5, **kwargs}
    inner = make_vec(num_envs, autoreset=False, **kw)
    if dict_obs:
        inner = DictObsVectorEnv(inner)
    return TorchRLEnv(inner, differentiable=differentiable)


@pytest.mark.parametrize(
    "variant",
    [{}, {"dict_obs": True}, {"differentiable": True}, {"dynamics": "quad"}],
    ids=["box", "dict", "differentiable", "quad"],
)
def test_check_env_specs(variant):
    env = _env(**variant)
    assert isinstance(env, EnvBase) and env.batch_size == torch.Size([6])
    check_env_specs(env, seed=0)
    obs_keys = set(env.observation_spec.keys())
    expected = {"state", "perception"} if variant.get("dict_obs") else {"observation"}
    assert obs_keys == expected | {"privileged_state", "success"}
    expected_rewards = {"reward", "diff_reward"} if variant.get("differentiable") else {"reward"}
    assert set(env.full_reward_spec.keys()) == expected_rewards
    assert env.action_spec.shape == (6, 4 if variant.get("dynamics") == "quad" else 3)
    assert env.full_done_spec["done"].shape == (6, 1)


def test_factory_and_rejects_autoreset_env():
    env = make_torchrl_env(ENV_ID, 3, seed=0)
    assert env.batch_size == torch.Size([3]) and env.max_episode_steps == 600
    with pytest.raises(ValueError, match="autoreset"):
        TorchRLEnv(make_vec(2))
    with pytest.raises(ValueError, match="autoreset"):
        make_torchrl_env(ENV_ID, 2, autoreset=True)


def test_rollout_with_partial_resets_keeps_terminal_observations():
    env = _env()
    gen = torch.Generator().manual_seed(0)
    actions = random_actions(6 * 30, 3, gen).reshape(30, 6, 3)
    steps = iter(actions)

    def policy(td):
        return td.set("action", next(steps))

    td = env.rollout(30, policy=policy, break_when_any_done=False)
    assert td.batch_size == torch.Size([6, 30])
    done = td["next", "done"].squeeze(-1)  # [6, 30]
    partial = done.any(0) & ~done.all(0)
    assert partial.any(), "expected steps where only some envs finished"
    term, trunc = td["next", "terminated"].squeeze(-1), td["next", "truncated"].squeeze(-1)
    assert torch.equal(done, term | trunc) and not (term & trunc).any()
    assert term.any() and trunc.any()
    now, nxt = td["next", "observation"][:, :-1], td["observation"][:, 1:]
    carried = ~done[:, :-1]
    # Envs that did not finish continue from their "next" observation...
    torch.testing.assert_close(nxt[carried], now[carried])
    # ...finished ones start a new episode: the terminal observation is kept in "next".
    assert not torch.allclose(nxt[~carried], now[~carried])

    # The terminal observation equals that of an identical raw env stepped by hand.
    raw = make_vec(6, autoreset=False, **{**SHORT, "seed": 5})
    raw.reset(seed=0)  # what set_seed(0) does, then a plain reset
    raw_first, _ = raw.reset()
    env2 = _env()
    env2.set_seed(0)
    td2 = env2.reset()
    torch.testing.assert_close(td2["observation"], raw_first)
    for t in range(5):
        td2 = env2.step(td2.set("action", actions[t]))
        raw_obs, _, raw_term, raw_trunc, _ = raw.step(actions[t])
        torch.testing.assert_close(td2["next", "observation"], raw_obs)
        assert torch.equal(td2["next", "terminated"].squeeze(-1), raw_term)
        td2 = td2["next"].exclude("reward", "done", "terminated", "truncated")


def test_set_seed_makes_resets_reproducible():
    a, b = _env(seed=1), _env(seed=2)
    a.set_seed(42)
    b.set_seed(42)
    torch.testing.assert_close(a.reset()["observation"], b.reset()["observation"])
    current = a.reset()
    before = current["observation"].clone()
    current["_reset"] = torch.tensor([True, False] * 3).unsqueeze(-1)
    after = a.reset(current)["observation"]
    torch.testing.assert_close(after[1::2], before[1::2])  # untouched rows
    assert not torch.allclose(after[0::2], before[0::2])


def test_gradients_flow_through_rollout_when_differentiable():
    torch.manual_seed(0)
    module = TensorDictModule(
        nn.Sequential(nn.Linear(9, 3), nn.Tanh()), in_keys=["observation"], out_keys=["action"]
    )
    env = _env(differentiable=True, max_episode_steps=50)
    td = env.rollout(4, policy=module, auto_reset=True)
    loss = -td["next", "diff_reward"].sum()
    assert loss.requires_grad
    loss.backward()
    grads = [p.grad for p in module.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)
    assert not td["next", "reward"].requires_grad  # the RL reward stays detached
    env.detach()

    plain = _env(max_episode_steps=50)
    td = plain.rollout(4, policy=module)
    assert "diff_reward" not in td["next"]
    assert not td["next", "observation"].requires_grad


# -- multi-agent ----------------------------------------------------------------------------------
needs_multi_agent = pytest.mark.skipif(
    not has_multi_agent(), reason="multi-agent PositionControl (issue 5) is not available"
)


def _marl(num_envs: int = 4, n_agents: int = 3, differentiable: bool = False, **kwargs):
    from diffaero_envs.wrappers.torchrl import MultiAgentTorchRLEnv

    kw = {**SHORT_MA, "seed": 5, **kwargs}
    inner = make_parallel(num_envs, n_agents, autoreset=False, **kw)
    return MultiAgentTorchRLEnv(inner, differentiable=differentiable)


@needs_multi_agent
@pytest.mark.parametrize("differentiable", [False, True], ids=["plain", "differentiable"])
def test_multi_agent_specs_keys_and_shapes(differentiable):
    env = _marl(differentiable=differentiable)
    check_env_specs(env, seed=0)
    assert env.action_keys == [("agents", "action")]
    rewards = [("agents", "reward")] + ([("agents", "diff_reward")] if differentiable else [])
    assert sorted(env.reward_keys) == sorted(rewards)
    flags = ["done", "terminated", "truncated"]
    assert sorted(k for k in env.done_keys if isinstance(k, str)) == flags
    assert sorted(k for k in env.done_keys if not isinstance(k, str)) == [
        ("agents", k) for k in flags
    ]
    td = env.reset()
    assert td["agents"].batch_size == torch.Size([4, 3])
    assert td["agents", "observation"].shape[:2] == (4, 3)
    assert td["state"].shape == (4, env.env.state_space.shape[0])
    td = env.rand_step(td)
    assert td["next", "agents", "reward"].shape == (4, 3, 1)
    assert td["next", "done"].shape == (4, 1)


@needs_multi_agent
def test_multi_agent_rollout_matches_parallel_env_and_resets_partially():
    env = _marl()
    raw = make_parallel(4, 3, autoreset=False, **{**SHORT_MA, "seed": 5})
    env.set_seed(0)
    raw.reset(seed=0)
    td = env.reset()
    raw_obs, _ = raw.reset()
    torch.testing.assert_close(td["agents", "observation"][:, 1], raw_obs["drone_1"])
    gen = torch.Generator().manual_seed(0)
    for _ in range(4):
        action = 2.0 * torch.rand(4, 3, 3, generator=gen) - 1.0
        td = env.step(td.set(("agents", "action"), action))
        o, r, term, _, info = raw.step({f"drone_{i}": action[:, i] for i in range(3)})
        torch.testing.assert_close(td["next", "agents", "observation"][:, 2], o["drone_2"])
        torch.testing.assert_close(td["next", "agents", "reward"][:, 0, 0], r["drone_0"])
        torch.testing.assert_close(td["next", "state"], info["drone_0"]["state"])
        assert torch.equal(td["next", "terminated"].squeeze(-1), term["drone_0"])
        td = td["next"].exclude("done", "terminated", "truncated")
        td["agents"] = td["agents"].exclude("reward")
    long = env.rollout(30, break_when_any_done=False)
    done = long["next", "done"].squeeze(-1)
    assert (done.any(0) & ~done.all(0)).any(), "expected partial resets"
    carried = ~done[:, :-1]
    now = long["next", "agents", "observation"][:, :-1]
    nxt = long["agents", "observation"][:, 1:]
    torch.testing.assert_close(nxt[carried], now[carried])


@needs_multi_agent
def test_multi_agent_gradients_and_rejections():
    env = _marl(differentiable=True, max_episode_steps=50)
    action = torch.zeros(4, 3, 3, requires_grad=True)
    td = env.reset()
    td = env.step(td.set(("agents", "action"), action))
    td["next", "agents", "diff_reward"].sum().backward()
    assert action.grad is not None and action.grad.abs().sum() > 0
    from diffaero_envs.wrappers.torchrl import MultiAgentTorchRLEnv, make_torchrl_marl_env

    with pytest.raises(ValueError, match="autoreset"):
        MultiAgentTorchRLEnv(make_parallel(2, 2))
    with pytest.raises(ValueError, match="batched"):
        MultiAgentTorchRLEnv(diffaero_envs.parallel_env(MA_ENV_ID, n_agents=2))
    marl = make_torchrl_marl_env(MA_ENV_ID, 2, n_agents=2, seed=0)
    assert marl.batch_size == torch.Size([2])
