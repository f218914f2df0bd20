"""splitmix64 on int64 tensors and the keyed draws of compiled steps (math/splitmix.py)."""

from __future__ import annotations

import pytest
import torch

from diffaero_envs.math.splitmix import (
    GOLDEN,
    KEY_BITS,
    KeyedNoise,
    bits_to_uniform,
    mix,
    row_axes,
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
    like = (
        (torch.rand(4, 8, 1), None),
        torch.randint(0, 5, (8,)),
        torch.rand(3, dtype=torch.float64),
    )
    noise = KeyedNoise(like, torch.device("cpu"))
    (u, none), keys, v = noise(torch.tensor([12345]))
    assert none is None
    assert u.shape == (4, 8, 1) and u.dtype == torch.float32
    assert keys.shape == (8,) and keys.dtype == torch.int64
    assert v.shape == (3,) and v.dtype == torch.float64
    assert bool((keys >= 0).all()) and bool((keys < 2**KEY_BITS).all())
    with pytest.raises(TypeError, match="keyed draws"):
        KeyedNoise(torch.zeros(2, dtype=torch.bool), torch.device("cpu"))


def test_keyed_noise_is_a_function_of_the_key():
    noise = KeyedNoise((torch.rand(2, 1000), torch.rand(1000)), torch.device("cpu"))
    a1, b1 = noise(torch.tensor([7]))
    a2, b2 = noise(torch.tensor([7]))
    a3, _ = noise(torch.tensor([8]))
    assert torch.equal(a1, a2) and torch.equal(b1, b2)
    assert (a1 != a3).float().mean() > 0.99  # another key: other draws
    assert (a1[0] != a1[1]).float().mean() > 0.99  # every value has its own stream position


def test_keyed_uniforms_are_uniform_and_uncorrelated():
    n = 200_000
    noise = KeyedNoise(torch.rand(2, n), torch.device("cpu"))
    u = noise(torch.tensor([2026])).double()
    assert abs(float(u.mean()) - 0.5) < 3e-3  # std of the mean: 6.5e-4
    assert abs(float(u.var()) - 1.0 / 12.0) < 2e-3
    counts = torch.histc(u[0], bins=10, min=0.0, max=1.0)
    chi2 = float(((counts - n / 10) ** 2 / (n / 10)).sum())
    assert chi2 < 30.0  # 9 degrees of freedom: p < 5e-4 by chance
    corr = torch.corrcoef(torch.stack((u[0], u[1], u[0].roll(1))))
    assert float(corr[0, 1].abs()) < 0.01 and float(corr[0, 2].abs()) < 0.01


def test_keyed_noise_of_some_rows_equals_those_rows_of_the_full_draw():
    like = (torch.rand(4, 6, 2), (torch.rand(6, 2, 3), None), torch.randint(0, 9, (6,)))
    two = (torch.rand(4, 2, 2), (torch.rand(2, 2, 3), None), torch.randint(0, 9, (2,)))
    three = (torch.rand(4, 3, 2), (torch.rand(3, 2, 3), None), torch.randint(0, 9, (3,)))
    axes = row_axes(two, three)
    assert axes == (1, (0, None), 0)
    noise = KeyedNoise(like, torch.device("cpu"), axes)
    key = torch.tensor([12345], dtype=torch.int64)
    full = noise(key)
    rows = torch.tensor([4, 0, 4])
    part = noise(key, rows)
    # counter-based draws are elementwise per row (no reduction): a subset is bit equal
    torch.testing.assert_close(part[0], full[0][:, rows], rtol=0, atol=0)
    torch.testing.assert_close(part[1][0], full[1][0][rows], rtol=0, atol=0)
    assert part[1][1] is None
    assert torch.equal(part[2], full[2][rows])
    with pytest.raises(ValueError, match="row_axes"):
        KeyedNoise(like, torch.device("cpu"))(key, rows)
    with pytest.raises(ValueError, match="env axis"):
        row_axes(torch.rand(2, 2), torch.rand(3, 3))
