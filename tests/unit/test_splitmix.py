"""splitmix64 on int64 tensors and the keyed reset draws (math/splitmix.py)."""

from __future__ import annotations

import pytest
import torch

from diffaero_envs.math.splitmix import (
    GOLDEN,
    KEY_BITS,
    KeyedNoise,
    bits_to_uniform,
    episode_keys,
    mix,
    row_axes,
    row_streams,
    stream_offsets,
)


def _unsigned(x: torch.Tensor) -> list[int]:
    return [int(v) & (2**64 - 1) for v in x.flatten()]


def test_mix_is_the_reference_splitmix64():
    """The first outputs of splitmix64 seeded with 0 (Vigna's reference implementation)."""
    seed = torch.zeros(1, dtype=torch.int64)
    out = mix(seed + stream_offsets(0, 3))
    assert _unsigned(out) == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F]
    assert _unsigned(stream_offsets(1, 2)) == [(2 * GOLDEN) % 2**64, (3 * GOLDEN) % 2**64]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_uniforms_stay_inside_the_open_interval(dtype):
    extremes = torch.tensor([0, -1, 2**63 - 1, -(2**63)], dtype=torch.int64)  # all bit patterns
    u = bits_to_uniform(extremes, dtype)
    assert u.dtype == dtype
    assert bool((u > 0).all()) and bool((u < 1).all())
    assert float(u.max()) == 1.0 - 2.0 ** -(53 if dtype == torch.float64 else 24)


def test_keyed_noise_has_the_structure_of_the_example_draw():
    def like(n):
        return ((torch.rand(4, n, 1), None), torch.randint(0, 5, (n,)), torch.rand(3, n).double())

    noise = KeyedNoise(like(2), like(3), torch.device("cpu"))
    (u, none), keys, v = noise(torch.tensor([12345, 7, 7]))
    assert none is None
    assert u.shape == (4, 3, 1) and u.dtype == torch.float32
    assert keys.shape == (3,) and keys.dtype == torch.int64
    assert v.shape == (3, 3) and v.dtype == torch.float64
    assert bool((keys >= 0).all()) and bool((keys < 2**KEY_BITS).all())
    assert torch.equal(u[:, 1], u[:, 2]) and not torch.equal(u[:, 0], u[:, 1])  # row = key
    with pytest.raises(TypeError, match="keyed draws"):
        KeyedNoise(torch.zeros(2, dtype=torch.bool), torch.zeros(3, dtype=torch.bool), "cpu")


def test_keyed_noise_is_a_function_of_the_key():
    noise = KeyedNoise(torch.rand(2, 1000), torch.rand(3, 1000), torch.device("cpu"))
    a1 = noise(torch.tensor([7, 9]))
    a2 = noise(torch.tensor([9, 7]))
    a3 = noise(torch.tensor([8]))
    assert torch.equal(a1, a2.flip(0))  # a row's draws do not depend on the other rows
    assert (a1[0] != a3[0]).float().mean() > 0.99  # another key: other draws
    assert (a1[0, :-1] != a1[0, 1:]).float().mean() > 0.99  # every value has its own position


def test_keyed_uniforms_are_uniform_and_uncorrelated():
    n = 100_000
    noise = KeyedNoise(torch.rand(2, 2), torch.rand(3, 2), torch.device("cpu"))
    keys = episode_keys(row_streams(2026, n, torch.device("cpu")), torch.zeros(n, dtype=torch.long))
    u = noise(keys).double().T  # [2, n]: two draws per row, rows of consecutive streams
    assert abs(float(u.mean()) - 0.5) < 3e-3  # std of the mean: 6.5e-4
    assert abs(float(u.var()) - 1.0 / 12.0) < 2e-3
    counts = torch.histc(u[0], bins=10, min=0.0, max=1.0)
    chi2 = float(((counts - n / 10) ** 2 / (n / 10)).sum())
    assert chi2 < 30.0  # 9 degrees of freedom: p < 5e-4 by chance
    corr = torch.corrcoef(torch.stack((u[0], u[1], u[0].roll(1))))
    assert float(corr[0, 1].abs()) < 0.015 and float(corr[0, 2].abs()) < 0.015


def test_episode_keys_are_a_function_of_seed_row_and_episode():
    cpu = torch.device("cpu")
    streams = row_streams(3, 8, cpu)
    assert torch.equal(streams[:5], row_streams(3, 5, cpu))  # rows do not depend on N
    assert not torch.equal(streams, row_streams(4, 8, cpu))
    first = episode_keys(streams, torch.zeros(8, dtype=torch.long))
    second = episode_keys(streams, torch.ones(8, dtype=torch.long))
    assert len(set(first.tolist()) | set(second.tolist())) == 16
    rows = torch.tensor([6, 2])
    assert torch.equal(episode_keys(streams[rows], torch.ones(2, dtype=torch.long)), second[rows])


def test_row_axes_finds_the_env_axis_of_every_draw():
    two = (torch.rand(4, 2, 2), (torch.rand(2, 2, 3), None), torch.randint(0, 9, (2,)))
    three = (torch.rand(4, 3, 2), (torch.rand(3, 2, 3), None), torch.randint(0, 9, (3,)))
    assert row_axes(two, three) == (1, (0, None), 0)
    with pytest.raises(ValueError, match="env axis"):
        row_axes(torch.rand(2, 2), torch.rand(3, 3))
