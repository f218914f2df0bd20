"""splitmix64 on int64 tensors: counter-based random numbers that compiled code can compute.

A generator call is a host-side op that ``torch.compile`` cannot trace with a user generator,
and on the CPU it costs about 3 ns per value (Mersenne Twister), which is ~10 % of a compiled
Position Control step at 4096 envs. splitmix64 (Steele, Lea and Flood, "Fast splittable
pseudorandom number generators", OOPSLA 2014) is a pure function of a seed and a counter, so a
whole batch of draws is a handful of fused integer ops: the compiled step takes one drawn key
and expands every reset draw from it inside its graph.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

# splitmix64 constants as signed int64 (0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB)
GOLDEN = -7046029254386353131
MIX1 = -4658895280553007687
MIX2 = -7723592293110705685
KEY_BITS = 62  # keys drawn from torch generators: uniform in [0, 2^62)


def shift_right(x: Tensor, s: int) -> Tensor:
    """Logical right shift of int64 (torch's ``>>`` is arithmetic)."""
    return (x >> s) & ((1 << (64 - s)) - 1)


def mix(z: Tensor) -> Tensor:
    """The splitmix64 output function of int64 states ``z`` (wraps mod 2^64)."""
    z = (z ^ shift_right(z, 30)) * MIX1
    z = (z ^ shift_right(z, 27)) * MIX2
    return z ^ shift_right(z, 31)


def stream_offsets(first: int, count: int, device: torch.device | str = "cpu") -> Tensor:
    """The splitmix64 state increments ``(i + 1)·γ mod 2^64`` for ``i in [first, first + count)``.

    Built eagerly as a constant: compiled code must not see ``arange * γ``, which inductor folds
    into an index expression that overflows int64.
    """
    return torch.arange(first + 1, first + count + 1, dtype=torch.int64, device=device) * GOLDEN


def bits_to_uniform(z: Tensor, dtype: torch.dtype) -> Tensor:
    """Uniforms in (0, 1) from int64 hashes: 23 random bits for float32 (52 for float64).

    ``(b + ½)/2^k`` with one bit less than the mantissa holds: every value, 1 − 2^−(k+1) the
    largest, is exact, so none rounds to 1.
    """
    bits = 52 if dtype == torch.float64 else 23
    return (shift_right(z, 64 - bits).to(dtype) + 0.5) * (1.0 / (1 << bits))


def draw_keys(generator: torch.Generator, n: int, device: torch.device) -> Tensor:
    """``n`` keys ``[n]`` (int64, uniform in [0, 2^62)) from ``generator``."""
    return torch.randint(0, 1 << KEY_BITS, (n,), generator=generator, device=device)


class NoiseSpec(NamedTuple):
    """Shape, dtype and splitmix64 stream of one keyed draw (see :class:`KeyedNoise`)."""

    shape: tuple[int, ...]
    dtype: torch.dtype
    offsets: Tensor  # [numel] int64 stream increments, a constant


class KeyedNoise:
    """Expands one key into draws with the structure of an eager draw (``compile=True``).

    ``like`` is an example draw: a tensor, ``None`` or a tuple of those (nested). Float tensors
    become uniforms in (0, 1), int64 tensors uniform 62-bit keys, as the eager draws are; every
    value has its own position in one splitmix64 stream of the key, so the draws of one key are
    independent, and equal keys give equal draws.
    """

    def __init__(self, like: object, device: torch.device) -> None:
        self._next = 0
        self._device = device
        self._specs = self._spec_tree(like)

    def _spec_tree(self, like: object) -> object:
        if like is None:
            return None
        if isinstance(like, tuple):
            return tuple(self._spec_tree(x) for x in like)
        if not isinstance(like, Tensor) or like.dtype not in (
            torch.float32,
            torch.float64,
            torch.int64,
        ):
            raise TypeError(f"keyed draws are float32/float64/int64 tensors, got {like!r}")
        count = math.prod(like.shape)
        spec = NoiseSpec(
            tuple(like.shape), like.dtype, stream_offsets(self._next, count, self._device)
        )
        self._next += count
        return spec

    def __call__(self, key: Tensor) -> object:
        """The draws of ``key`` ``[1]`` (int64): same structure, shapes and dtypes as ``like``."""
        return self._expand(key, self._specs)

    def _expand(self, key: Tensor, spec: object) -> object:
        if spec is None:
            return None
        if isinstance(spec, tuple) and not isinstance(spec, NoiseSpec):
            return tuple(self._expand(key, s) for s in spec)
        z = mix(key + spec.offsets).view(spec.shape)
        if spec.dtype == torch.int64:
            return z & ((1 << KEY_BITS) - 1)
        return bits_to_uniform(z, spec.dtype)
