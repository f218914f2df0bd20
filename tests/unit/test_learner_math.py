"""Learner mathematics against hand-computed values (SPEC.md 9.1-9.2).

The rollout tests use the tiny deterministic ``PointReachEnv`` (x' = x + 0.5 a, ℓ = x'²) with
two envs starting at x = +1.0 and x = -1.0, ``bound = 1.2`` and ``max_steps = 2``, a constant
actor ``a = tanh(b) = 0.8`` and a linear critic, T = 3, γ = 0.5, λ = 0.5, so that

* env 0 moves to 1.4 > 1.2 and **terminates** at every step (reset to 1.0 each time): ℓ = 1.96
  at t = 0, 1, 2, including the last step of the rollout (no terminal value there either);
* env 1 moves -1.0 -> -0.6 -> -0.2 and is **truncated** at t = 1 (max_steps = 2), then restarts:
  ℓ = 0.36, 0.04, 0.36, with terminal values after t = 1 (truncation) and t = 2 (rollout end).

The arithmetic of every expected number is written out beside it.
"""

from __future__ import annotations

import math

import pytest
import torch

from diffaero_envs.learners import BPTT, SHA2C, SHAC
from diffaero_envs.learners.networks import (
    Actor,
    Network,
    gaussian_entropy,
    tanh_gaussian_log_prob,
)
from diffaero_envs.learners.returns import (
    gae,
    running_discounts,
    short_horizon_actor_loss,
    td_lambda_targets,
)
from diffaero_envs.testing.point_reach import PointReachEnv

GAMMA, LAM = 0.5, 0.5
C = 0.8  # the constant action
B = math.atanh(C)  # the actor's output bias


pytestmark = pytest.mark.usefixtures("one_thread")


def _toy_env() -> PointReachEnv:
    return PointReachEnv(num_envs=2, starts=[1.0, -1.0], bound=1.2, max_steps=2, gain=0.5)


def _constant_actor(actor: Actor) -> torch.nn.Linear:
    """Make the actor output tanh(B) for every observation; returns its output layer."""
    out = actor.net.head.layers[-1]
    with torch.no_grad():
        out.weight.zero_()
        out.bias.fill_(B)
    return out


def _linear_critic(critic, weights: list[float], bias: float) -> None:
    (layer,) = critic.net.head.layers  # critic_hidden_sizes=(): the head is one Linear
    with torch.no_grad():
        layer.weight.copy_(torch.tensor([weights]))
        layer.bias.fill_(bias)


def _learner(cls, **kw):
    env = _toy_env()
    cfg = dict(
        rollout_steps=3, stochastic=False, entropy_weight=0.0, gamma=GAMMA, lam=LAM, progress=False
    )
    if cls is BPTT:
        cfg = dict(rollout_steps=3, progress=False)
    learner = cls(env, **{**cfg, **kw})
    out = _constant_actor(learner.actor)
    return learner, out


# ----------------------------------------------------------------------------------------------
# pure functions
# ----------------------------------------------------------------------------------------------
def test_running_discounts_restart_after_done() -> None:
    done = torch.tensor([[False], [True], [False], [False]])
    g = running_discounts(done, 0.9, torch.zeros(4, 1))
    # g_0 = 1, g_1 = 0.9, done at t=1 -> g_2 = 1, g_3 = 0.9
    assert torch.allclose(g[:, 0], torch.tensor([1.0, 0.9, 1.0, 0.9]))


def test_actor_loss_recursion_hand_values() -> None:
    losses = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    values = torch.tensor([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
    terminated = torch.tensor([[False, False], [True, False], [False, True]])
    truncated = torch.tensor([[False, True], [False, False], [False, False]])
    got = short_horizon_actor_loss(losses, values, terminated, truncated, 0.5)
    # unit 0: g = 1, 0.5, 1 (terminated at t=1): Σ gℓ = 1 + 1.5 + 5 = 7.5;
    #   t=1 terminated: no value; t=2 rollout end: g γ V = 1 * 0.5 * 50 = 25      -> 32.5
    # unit 1: g = 1, 1, 0.5 (truncated at t=0): Σ gℓ = 2 + 4 + 3 = 9;
    #   t=0 truncated: 1 * 0.5 * 20 = 10; t=2 terminated (also the end): nothing  -> 19
    assert got.item() == pytest.approx(32.5 + 19.0)
    no_critic = short_horizon_actor_loss(losses, None, terminated, truncated, 0.5)
    assert no_critic.item() == pytest.approx(7.5 + 9.0)


def test_actor_loss_masked_value_cannot_poison_gradient() -> None:
    values = torch.tensor([[float("inf")]], requires_grad=True)
    loss = short_horizon_actor_loss(
        torch.ones(1, 1), values, torch.tensor([[True]]), torch.tensor([[False]]), 0.9
    )
    loss.backward()
    assert loss.item() == 1.0 and values.grad.item() == 0.0


def test_td_lambda_targets_hand_values() -> None:
    y = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
    v_next = torch.tensor([[10.0], [20.0], [30.0], [40.0]])
    terminated = torch.tensor([[False], [False], [True], [False]])
    truncated = torch.tensor([[False], [False], [False], [False]])
    done = terminated | truncated
    got = td_lambda_targets(y, v_next, terminated, done, 0.5, 0.5)[:, 0]
    # t=3 (last): 4 + 0.5*40 = 24
    # t=2 (terminated): 3 + 0 = 3
    # t=1: 2 + 0.5*(0.5*20 + 0.5*3) = 2 + 5.75 = 7.75
    # t=0: 1 + 0.5*(0.5*10 + 0.5*7.75) = 1 + 4.4375 = 5.4375
    assert got.tolist() == pytest.approx([5.4375, 7.75, 3.0, 24.0])
    truncated_at_1 = torch.tensor([[False], [True], [False], [False]])
    got = td_lambda_targets(y, v_next, torch.zeros_like(done), truncated_at_1, 0.5, 0.5)[:, 0]
    # t=1 truncated: 2 + 0.5*20 = 12 (bootstrap, not the next episode's return)
    assert got[1].item() == pytest.approx(12.0)
    assert got[0].item() == pytest.approx(1 + 0.5 * (0.5 * 10 + 0.5 * 12))


def test_gae_equals_td_lambda_with_consistent_values() -> None:
    g = torch.Generator().manual_seed(0)
    t, n = 6, 5
    y = torch.randn(t, n, generator=g)
    values = torch.randn(t + 1, n, generator=g)
    terminated = torch.rand(t, n, generator=g) < 0.2
    truncated = (torch.rand(t, n, generator=g) < 0.2) & ~terminated
    done = terminated | truncated
    # V⁺_t = V_{t+1} where the episode goes on; a fresh value where it ended
    v_plus = torch.where(done, torch.randn(t, n, generator=g), values[1:])
    adv, returns = gae(y, values[:-1], v_plus, terminated, done, 0.9, 0.8)
    expected = td_lambda_targets(y, v_plus, terminated, done, 0.9, 0.8)
    assert torch.allclose(returns, expected, atol=1e-6)
    assert torch.allclose(adv, expected - values[:-1], atol=1e-6)


def test_targets_broadcast_over_agents() -> None:
    y = torch.ones(2, 3, 4)  # [T, N, A]
    term = torch.tensor([[True, False, False], [False, False, False]])
    got = td_lambda_targets(y, torch.ones(2, 3, 4), term, term, 0.5, 1.0)
    assert torch.allclose(got[0, 0], torch.ones(4))  # terminated env: y only
    assert torch.allclose(got[0, 1], torch.full((4,), 1 + 0.5 * 1.5))  # λ=1: y + γ G_1


# ----------------------------------------------------------------------------------------------
# tanh-Gaussian
# ----------------------------------------------------------------------------------------------
def test_tanh_gaussian_entropy_at_init() -> None:
    net = Network(PointReachEnv(num_envs=1).single_observation_space, 3, hidden_sizes=(8,))
    actor = Actor(net, stochastic=True)
    # log σ = −5 + 3.5 (tanh(0) + 1) = −1.5; H = Σ (1/2 + ln(2π)/2 + log σ)
    assert actor.log_std.tolist() == pytest.approx([-1.5] * 3)
    per_dim = 0.5 + 0.5 * math.log(2 * math.pi) - 1.5  # = −0.0810615
    assert per_dim == pytest.approx(-0.0810615, abs=1e-7)
    assert gaussian_entropy(actor.log_std).item() == pytest.approx(3 * per_dim, abs=1e-6)
    with torch.no_grad():
        actor.log_std_raw.fill_(50.0)
    assert actor.log_std.tolist() == pytest.approx([2.0] * 3)  # upper bound of [−5, 2]


def test_tanh_gaussian_log_prob_hand_value() -> None:
    x, mu, sigma = 0.5, 0.2, 0.5
    z = (x - mu) / sigma  # 0.6
    normal = -0.5 * z * z - math.log(sigma) - 0.5 * math.log(2 * math.pi)  # −0.4057913
    jacobian = math.log(1 - math.tanh(x) ** 2 + 1e-8)  # −0.2402285
    expected = normal - jacobian
    assert expected == pytest.approx(-0.1655628, abs=1e-6)
    got = tanh_gaussian_log_prob(
        torch.tensor([[x, x]]), torch.tensor([[mu, mu]]), torch.tensor([math.log(sigma)] * 2)
    )
    assert got.item() == pytest.approx(2 * expected, abs=1e-6)  # summed over 2 dims
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(torch.tensor(mu), torch.tensor(sigma)),
        [torch.distributions.TanhTransform()],
    )
    assert dist.log_prob(torch.tanh(torch.tensor(x))).item() == pytest.approx(expected, abs=1e-5)


def test_stochastic_actor_samples_reparameterized() -> None:
    net = Network(PointReachEnv(num_envs=1).single_observation_space, 1, hidden_sizes=())
    actor = Actor(net, stochastic=True)
    _constant_actor(actor)
    obs = torch.zeros(20000, 1)
    a, entropy = actor.sample(obs, torch.Generator().manual_seed(0))
    pre = torch.atanh(a.clamp(-1 + 1e-6, 1 - 1e-6))
    assert pre.mean().item() == pytest.approx(B, abs=0.01)
    assert pre.std().item() == pytest.approx(math.exp(-1.5), rel=0.02)
    assert entropy.shape == (20000,)
    a.sum().backward()  # gradient reaches the mean and the std parameter
    assert actor.log_std_raw.grad is not None and actor.log_std_raw.grad.abs().item() > 0
    assert torch.allclose(actor(obs[:2]), torch.full((2, 1), C))  # test mode: tanh(μ)


# ----------------------------------------------------------------------------------------------
# rollouts on the toy env
# ----------------------------------------------------------------------------------------------
def test_toy_rollout_events() -> None:
    learner, _ = _learner(BPTT)
    ro = learner._rollout()
    assert ro.terminated.tolist() == [[True, False], [True, False], [True, False]]
    assert ro.truncated.tolist() == [[False, False], [False, True], [False, False]]
    expected = torch.tensor([[1.96, 0.36], [1.96, 0.04], [1.96, 0.36]])
    assert torch.allclose(ro.losses.detach(), expected, atol=1e-6)


def test_bptt_loss_hand_value() -> None:
    learner, out = _learner(BPTT)
    loss, _ = learner.actor_loss(learner._rollout())
    # mean of ℓ over 3 steps x 2 envs: (3 * 1.96 + 0.36 + 0.04 + 0.36) / 6
    assert loss.item() == pytest.approx((5.88 + 0.76) / 6, abs=1e-6)
    (grad,) = torch.autograd.grad(loss, out.bias)
    # dℓ/dc: env 0: 3 * 2 * 1.4 * 0.5 = 4.2; env 1: x1 = −0.6 (dx/dc 0.5) -> −0.6,
    # x2 = −0.2 (dx/dc 1.0) -> 2 * −0.2 = −0.4, after the reset −0.6 again: −1.6 in all
    # d/db = (4.2 − 1.6) / 6 * (1 − c²)
    assert grad.item() == pytest.approx((4.2 - 1.6) / 6 * (1 - C * C), abs=1e-5)


def test_shac_actor_loss_truncation_bootstraps_termination_does_not() -> None:
    learner, out = _learner(SHAC, critic_hidden_sizes=(), value_scale=0.1)
    _linear_critic(learner.target_critic, [2.0], 0.5)  # V̄(x) = 2x + 0.5
    _linear_critic(learner.critic, [-7.0], 3.0)  # the online critic is not used by SHAC's actor
    ro = learner._rollout()
    loss, _ = learner.actor_loss(ro)
    # env 0 (terminated at every step): Σ g ℓ = 3 * 1.96 = 5.88, no terminal value at all
    # env 1: g = 1, γ, 1: Σ g ℓ = 0.36 + 0.5 * 0.04 + 0.36 = 0.74
    #   t=1 truncated: g γ V̄(−0.2)/s = 0.5 * 0.5 * (−0.4 + 0.5) / 0.1 = 0.25
    #   t=2 rollout end: g γ V̄(−0.6)/s = 1 * 0.5 * (−1.2 + 0.5) / 0.1 = −3.5
    expected = (5.88 + 0.74 + 0.25 - 3.5) / 6  # L / (N T)
    assert loss.item() == pytest.approx(expected, abs=1e-5)
    (grad,) = torch.autograd.grad(loss, out.bias)
    # dL/dc: env 0: 4.2; env 1 ℓ terms: −0.6 + 0.5 * (2 * −0.2) − 0.6 = −1.4;
    # value terms (gradient through final_obs): 0.25 * 2 * 1 / 0.1 = 5, 0.5 * 2 * 0.5 / 0.1 = 5
    assert grad.item() == pytest.approx((4.2 - 1.4 + 5 + 5) / 6 * (1 - C * C), abs=1e-5)
    # critic targets: y = s ℓ, V⁺ = V̄(final_obs) = −0.7, 0.1, −0.7 for env 1
    targets = learner.critic_targets(ro)
    assert targets[:, 0].tolist() == pytest.approx([0.196] * 3, abs=1e-6)  # terminated: y only
    g2 = 0.036 + 0.5 * -0.7  # rollout end: −0.314
    g1 = 0.004 + 0.5 * 0.1  # truncated: 0.054
    g0 = 0.036 + 0.5 * (0.5 * -0.7 + 0.5 * g1)  # −0.1255
    assert targets[:, 1].tolist() == pytest.approx([g0, g1, g2], abs=1e-6)


def test_sha2c_actor_loss_subtracts_online_state_value() -> None:
    learner, out = _learner(SHA2C, critic_hidden_sizes=())
    assert learner.target_critic is None
    _linear_critic(learner.critic, [2.0, 1.0], 0.5)  # V(x, t/T) = 2x + t/T + 0.5
    ro = learner._rollout()
    loss, _ = learner.actor_loss(ro)
    # env 1: t=1 truncated, final_state (−0.2, 2/2): g γ V = 0.25 * 1.1 = 0.275 (subtracted)
    #        t=2 end, final_state (−0.6, 1/2): g γ V = 0.5 * (−0.2) = −0.1 (subtracted)
    expected = (5.88 + 0.74 - 0.275 + 0.1) / 6
    assert loss.item() == pytest.approx(expected, abs=1e-5)
    loss.backward()
    # value terms: −0.25 * 2 * 1 − 0.5 * 2 * 0.5 = −1.0
    assert out.bias.grad.item() == pytest.approx((4.2 - 1.4 - 1.0) / 6 * (1 - C * C), abs=1e-5)
    assert all(p.grad is None for p in learner.critic.parameters())  # actor loss: actor only
    # critic targets on the reward r = 1 − ℓ with V⁺ = V(final_state) at rollout time
    targets = learner.critic_targets(ro)
    assert targets[:, 0].tolist() == pytest.approx([1 - 1.96] * 3, abs=1e-6)
    v = [2 * -0.6 + 0.5 + 0.5, 2 * -0.2 + 1.0 + 0.5, 2 * -0.6 + 0.5 + 0.5]  # −0.2, 1.1, −0.2
    g2 = 0.64 + 0.5 * v[2]
    g1 = 0.96 + 0.5 * v[1]
    g0 = 0.64 + 0.5 * (0.5 * v[0] + 0.5 * g1)
    assert targets[:, 1].tolist() == pytest.approx([g0, g1, g2], abs=1e-6)


def test_entropy_term_in_actor_loss() -> None:
    learner, _ = _learner(SHAC, critic_hidden_sizes=(), stochastic=True, entropy_weight=0.1)
    _linear_critic(learner.target_critic, [0.0], 0.0)
    ro = learner._rollout()
    loss, metrics = learner.actor_loss(ro)
    per_dim = 0.5 + 0.5 * math.log(2 * math.pi) - 1.5  # entropy at init, one action dim
    assert metrics["entropy"].item() == pytest.approx(per_dim, abs=1e-6)
    assert (loss - metrics["actor_loss"]).item() == pytest.approx(-0.1 * per_dim, abs=1e-6)


def test_centralized_critic_uses_team_units() -> None:
    env = PointReachEnv(num_envs=3, n_agents=2, max_steps=4)
    central = SHAC(env, rollout_steps=2, centralized_critic=True, progress=False)
    ro = central._rollout()
    assert ro.losses.shape == (2, 3) and ro.next_values.shape == (2, 3)
    assert ro.critic_inputs[0].shape == (3, 3)  # global state: 2 positions + time
    per_agent = SHAC(env, rollout_steps=2, progress=False)
    ro = per_agent._rollout()
    assert ro.losses.shape == (2, 3, 2) and ro.entropy.shape == (2, 3, 2)
    team = SHA2C(env, rollout_steps=2, progress=False)._rollout()
    assert team.rewards.shape == (2, 3) and team.entropy.shape == (2, 3)


# ----------------------------------------------------------------------------------------------
# learning-rate schedule
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("schedule", ["linear", "cosine"])
def test_lr_schedule_anneals_every_optimizer_then_holds(schedule: str) -> None:
    from diffaero_envs.testing.point_reach import PointReachEnv

    env = PointReachEnv(num_envs=4, max_steps=4, seed=0)
    per_iter = 4 * 2  # N · T
    learner = SHA2C(
        env, rollout_steps=2, hidden_sizes=(8,), critic_hidden_sizes=(8,), progress=False,
        actor_lr=1e-3, critic_lr=3e-3, lr_schedule=schedule, lr_schedule_steps=4 * per_iter,
        lr_final_ratio=0.1,
    )  # fmt: skip
    assert learner.lr_factor(0) == pytest.approx(1.0)
    assert learner.lr_factor(2 * per_iter) == pytest.approx(0.55)  # halfway: both shapes
    quarter = 0.75 if schedule == "linear" else 0.5 * (1 + math.cos(math.pi / 4))
    assert learner.lr_factor(per_iter) == pytest.approx(0.1 + 0.9 * quarter)
    assert learner.lr_factor(99 * per_iter) == pytest.approx(0.1)
    rates = []
    for _ in range(6):
        learner.learn(per_iter)  # the rate of an update is the factor at its start
        rates.append((learner.actor_optim.param_groups[0]["lr"],
                      learner.critic_optim.param_groups[0]["lr"]))  # fmt: skip
    for i, (actor, critic) in enumerate(rates):
        factor = learner.lr_factor(i * per_iter)
        assert actor == pytest.approx(1e-3 * factor) and critic == pytest.approx(3e-3 * factor)
    assert rates[-1][0] == pytest.approx(1e-4)


def test_lr_schedule_config_is_checked() -> None:
    from diffaero_envs.learners.bptt import BPTTConfig

    with pytest.raises(ValueError, match="lr_schedule_steps"):
        BPTTConfig(lr_schedule="linear")
    with pytest.raises(ValueError, match="lr_schedule must be"):
        BPTTConfig(lr_schedule="step", lr_schedule_steps=10)
    with pytest.raises(ValueError, match="lr_final_ratio"):
        BPTTConfig(lr_schedule="linear", lr_schedule_steps=10, lr_final_ratio=2.0)
    assert BPTTConfig().lr_schedule == "constant"
