"""TorchRL's multi-agent PPO stack end to end on the multi-agent env (MAPPO as in TorchRL's guide).

``group_map``, the per-agent ``("agents", "done")`` / ``("agents", "terminated")`` that GAE and
``ClipPPOLoss`` read, a ``MultiAgentMLP`` actor and centralised critic: a rollout, the advantage,
the loss and one optimizer step. Tiny sizes (4 worlds, 2 agents, 8 steps).
"""

from __future__ import annotations

import pytest
import torch
from adapter_helpers import SHORT_MA, has_multi_agent, make_parallel

pytest.importorskip("torchrl")

from tensordict.nn import NormalParamExtractor, TensorDictModule  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal  # noqa: E402
from torchrl.objectives import ClipPPOLoss, ValueEstimators  # noqa: E402

from diffaero_envs.wrappers.torchrl import MultiAgentTorchRLEnv  # noqa: E402

pytestmark = pytest.mark.skipif(not has_multi_agent(), reason="no multi-agent task")
N, A = 4, 2


def _env() -> MultiAgentTorchRLEnv:
    return MultiAgentTorchRLEnv(make_parallel(N, A, autoreset=False, **{**SHORT_MA, "seed": 1}))


def test_group_map_and_per_agent_done_keys() -> None:
    env = _env()
    assert env.group_map == {"agents": ["drone_0", "drone_1"]}
    check_env_specs(env, seed=0)
    keys = {k if isinstance(k, str) else "/".join(k) for k in env.done_keys}
    assert keys == {"done", "terminated", "truncated"} | {
        f"agents/{k}" for k in ("done", "terminated", "truncated")
    }
    td = env.rollout(12, break_when_any_done=False)
    done, agents_done = td["next", "done"], td["next", "agents", "done"]
    assert agents_done.shape == td["next", "agents", "reward"].shape == (N, 12, A, 1)
    assert torch.equal(agents_done, done.unsqueeze(-2).expand_as(agents_done))
    assert done.any(), "expected episodes to end (partial resets)"


def test_mappo_loss_backward_and_step() -> None:
    torch.manual_seed(0)
    env = _env()
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    act_dim = env.full_action_spec["agents", "action"].shape[-1]
    actor_net = nn.Sequential(
        MultiAgentMLP(obs_dim, 2 * act_dim, n_agents=A, centralised=False, share_params=True,
                      depth=1, num_cells=16, activation_class=nn.Tanh),
        NormalParamExtractor(),
    )  # fmt: skip
    actor = ProbabilisticActor(
        TensorDictModule(
            actor_net,
            in_keys=[("agents", "observation")],
            out_keys=[("agents", "loc"), ("agents", "scale")],
        ),
        spec=env.full_action_spec["agents", "action"],
        in_keys=[("agents", "loc"), ("agents", "scale")],
        out_keys=[env.action_key],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
    )
    critic = TensorDictModule(
        MultiAgentMLP(obs_dim, 1, n_agents=A, centralised=True, share_params=True, depth=1,
                      num_cells=16, activation_class=nn.Tanh),
        in_keys=[("agents", "observation")],
        out_keys=[("agents", "state_value")],
    )  # fmt: skip
    loss = ClipPPOLoss(actor_network=actor, critic_network=critic, entropy_coeff=0.01)
    loss.set_keys(
        reward=env.reward_key,
        action=env.action_key,
        value=("agents", "state_value"),
        advantage=("agents", "advantage"),
        value_target=("agents", "value_target"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.9)
    with torch.no_grad():
        data = env.rollout(8, policy=actor, break_when_any_done=False)
        loss.value_estimator(
            data,
            params=loss.critic_network_params,
            target_params=loss.target_critic_network_params,
        )
    assert data["agents", "advantage"].shape == (N, 8, A, 1)
    assert torch.isfinite(data["agents", "advantage"]).all()
    out = loss(data)
    total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
    assert torch.isfinite(total)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in loss.parameters()]
    total.backward()
    optim.step()
    assert any(not torch.equal(b, p) for b, p in zip(before, loss.parameters(), strict=True))
