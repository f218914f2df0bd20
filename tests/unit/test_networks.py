"""Networks of the learners (SPEC.md 9.1): layers, init, CNN shapes, hidden states, normalizer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from gymnasium import spaces
from torch import nn

from diffaero_envs.learners.networks import (
    Actor,
    Critic,
    MLPHead,
    Network,
    Normalizer,
    ResidualCNN,
    hidden_scope,
)

BOX = spaces.Box(-1.0, 1.0, (9,), np.float32)


def _dict_space(h: int, w: int, d: int = 5) -> spaces.Dict:
    return spaces.Dict(
        {
            "state": spaces.Box(-1.0, 1.0, (d,), np.float32),
            "perception": spaces.Box(0.0, 1.0, (1, h, w), np.float32),
        }
    )


def _dict_obs(lead: tuple[int, ...], h: int, w: int, d: int = 5, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "state": torch.randn(*lead, d, generator=g),
        "perception": torch.rand(*lead, 1, h, w, generator=g),
    }


def test_mlp_head_layers_and_orthogonal_init() -> None:
    head = MLPHead(9, (256, 128), 3, torch.Generator().manual_seed(0))
    kinds = [type(m) for m in head.layers]
    assert kinds == [nn.Linear, nn.LayerNorm, nn.ELU, nn.Linear, nn.LayerNorm, nn.ELU, nn.Linear]
    first, second, out = head.layers[0], head.layers[3], head.layers[6]
    # orthogonal with gain g: W^T W = g² I on the smaller side (9 inputs < 256 rows)
    assert torch.allclose(first.weight.T @ first.weight, 2.0 * torch.eye(9), atol=1e-4)
    assert torch.allclose(second.weight @ second.weight.T, 2.0 * torch.eye(128), atol=1e-4)
    assert torch.allclose(out.weight @ out.weight.T, 1e-4 * torch.eye(3), atol=1e-7)
    assert all(not m.bias.detach().any() for m in (first, second, out))


def test_init_is_seeded_and_leaves_global_rng_alone() -> None:
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    a = Network(BOX, 3, generator=torch.Generator().manual_seed(7))
    assert torch.equal(torch.random.get_rng_state(), before)
    b = Network(BOX, 3, generator=torch.Generator().manual_seed(7))
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)


@pytest.mark.parametrize(
    ("h", "w", "features", "pad"),
    [(9, 16, 96, (0, 0, 1, 2)), (64, 64, 2048, (0, 0, 0, 0)), (10, 7, 8 * 3 * 2, (0, 1, 1, 1))],
)
def test_cnn_padding_and_feature_size(h: int, w: int, features: int, pad: tuple) -> None:
    cnn = ResidualCNN((h, w))
    assert cnn.out_dim == features and cnn.pad == pad
    out = cnn(torch.rand(3, 1, h, w))
    assert out.shape == (3, features)
    strides = [b.conv1.stride[0] for b in cnn.blocks]
    channels = [(b.conv1.in_channels, b.conv1.out_channels) for b in cnn.blocks]
    assert strides == [1, 2, 1, 2] and channels == [(1, 8), (8, 16), (16, 8), (8, 8)]
    assert cnn.blocks[0].skip is not None and cnn.blocks[3].skip is not None  # shape changes
    assert all(c.bias is None for b in cnn.blocks for c in (b.conv1, b.conv2))


@pytest.mark.parametrize("encoder", ["mlp", "cnn", "rnn", "rcnn"])
def test_encoders_on_dict_observations_with_agent_axis(encoder: str) -> None:
    net = Network(_dict_space(9, 16), 4, encoder=encoder, hidden_sizes=(32,), rnn_hidden=16)
    obs = _dict_obs((6, 3), 9, 16)  # [N, A, ...]: a parameter-shared network
    out = net(obs)
    assert out.shape == (6, 3, 4)
    flat = net.step({k: v.flatten(0, 1) for k, v in obs.items()}, None)[0]
    assert torch.allclose(out.flatten(0, 1), flat, atol=1e-6)  # agents are independent rows
    if net.recurrent:
        assert net.hidden.shape == (6, 3, 16)
    expected_in = {"mlp": 5 + 144, "cnn": 96 + 5, "rnn": 16, "rcnn": 16}[encoder]
    assert net.head.layers[0].in_features == expected_in


def test_encoder_errors_are_clear() -> None:
    with pytest.raises(ValueError, match="perception"):
        Network(BOX, 3, encoder="cnn")
    with pytest.raises(ValueError, match="encoder must be one of"):
        Network(BOX, 3, encoder="transformer")
    with pytest.raises(ValueError, match="'state' key"):
        Network(spaces.Dict({"image": spaces.Box(0, 1, (1, 4, 4))}), 3)


def test_recurrent_hidden_state_reset_and_detach() -> None:
    net = Network(BOX, 2, encoder="rnn", hidden_sizes=(16,), rnn_hidden=8)
    g = torch.Generator().manual_seed(0)
    obs = [torch.randn(4, 9, generator=g) for _ in range(3)]
    assert net.hidden is None
    first = net(obs[0])
    net(obs[1])
    h = net.hidden
    assert h.shape == (4, 8) and h.grad_fn is not None
    mask = torch.tensor([True, False, True, False])
    net.reset_hidden(mask)
    assert torch.equal(net.hidden[mask], torch.zeros(2, 8))
    assert torch.equal(net.hidden[~mask], h[~mask])
    net.detach_hidden()
    assert net.hidden.grad_fn is None
    # a reset env behaves like a fresh episode: same output as the first step from zeros
    out = net(obs[0])
    assert torch.allclose(out[mask], first[mask], atol=1e-6)
    assert not torch.allclose(out[~mask], first[~mask], atol=1e-4)
    # the pure form reproduces the stateful sequence
    net.reset_hidden()
    seq = [net(o) for o in obs]
    hidden = None
    for o, expected in zip(obs, seq, strict=True):
        value, hidden = net.step(o, hidden)
        assert torch.allclose(value, expected, atol=1e-6)


def test_hidden_scope_restores_training_state() -> None:
    actor = Actor(Network(BOX, 3, encoder="rnn", rnn_hidden=8), stochastic=False)
    actor(torch.randn(5, 9))
    saved = actor.net.hidden
    with hidden_scope(actor):
        assert actor.net.hidden is None
        actor(torch.randn(2, 9))  # an evaluation batch of another size
    assert actor.net.hidden is saved


def test_deterministic_actor_and_critic_shapes() -> None:
    net = Network(BOX, 3, generator=torch.Generator().manual_seed(0))
    actor = Actor(net, stochastic=False)
    obs = torch.randn(7, 9)
    a, entropy = actor.sample(obs)
    assert entropy is None and actor.log_std is None
    assert torch.allclose(a, torch.tanh(net(obs))) and torch.allclose(actor(obs), a)
    critic = Critic(Network(BOX, 1))
    assert critic(obs).shape == (7,)
    assert critic(obs.reshape(7, 1, 9)).shape == (7, 1)


def test_normalizer_matches_batch_statistics() -> None:
    g = torch.Generator().manual_seed(0)
    batches = [3.0 + 2.0 * torch.randn(50, 4, generator=g) for _ in range(3)]
    norm = Normalizer(4)
    for b in batches:
        norm.update(b)
    data = torch.cat(batches)
    assert torch.allclose(norm.mean, data.mean(0), atol=1e-5)
    assert torch.allclose(norm.var, data.var(0, unbiased=False), atol=1e-4)
    assert norm.count.item() == 150
    y = norm(data)
    assert torch.allclose(y.mean(0), torch.zeros(4), atol=1e-5)
    assert torch.allclose(y.std(0, unbiased=False), torch.ones(4), atol=1e-4)
    assert float(norm(torch.full((1, 4), 1e6)).max()) == 10.0  # clipped


def test_network_applies_normalizer_to_state_only() -> None:
    norm = Normalizer(5)
    norm.update(torch.randn(100, 5) * 4 + 1)
    net = Network(_dict_space(4, 4), 2, normalizer=norm, hidden_sizes=(8,))
    obs = _dict_obs((3,), 4, 4)
    raw = Network(_dict_space(4, 4), 2, hidden_sizes=(8,))
    raw.load_state_dict({k: v for k, v in net.state_dict().items() if "normalizer" not in k})
    manual = {"state": norm(obs["state"]), "perception": obs["perception"]}
    assert torch.allclose(net(obs), raw(manual), atol=1e-6)
    assert {"normalizer.mean", "normalizer.var", "normalizer.count"} <= set(net.state_dict())


def test_log_std_range() -> None:
    actor = Actor(Network(BOX, 2), stochastic=True)
    with torch.no_grad():
        actor.log_std_raw.copy_(torch.tensor([-50.0, 0.0]))
    assert actor.log_std.tolist() == pytest.approx([-5.0, -1.5])
    assert math.exp(-1.5) == pytest.approx(0.2231, abs=1e-4)
