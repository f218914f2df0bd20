"""splitmix64 on int64 tensors: counter-based random numbers that compiled code can compute.

A generator call is a host-side op that ``torch.compile`` cannot trace with a user generator,
and on the CPU it is a sequential Mersenne Twister pass over every value, a noticeable part of
a compiled step at large batches. splitmix64 (Steele, Lea and Flood, "Fast splittable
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
    offsets: Tensor  # [*shape] int64 stream increments, a constant
    row_axis: int | None  # the env axis (for draws of some rows only), if known


class KeyedNoise:
    """Expands one key into draws with the structure of an eager draw (``compile=True``).

    ``like`` is an example draw: a tensor, ``None`` or a tuple of those (nested). Float tensors
    become uniforms in (0, 1), int64 tensors uniform 62-bit keys, as the eager draws are; every
    value has its own position in one splitmix64 stream of the key, so the draws of one key are
    independent, and equal keys give equal draws.

    ``row_axes`` (a tree like ``like`` of ints, see :func:`row_axes`) names the env axis of
    every draw: a call with ``rows`` then returns just those rows of the full draw.
    """

    def __init__(self, like: object, device: torch.device, row_axes: object = None) -> None:
        self._next = 0
        self._device = device
        self._specs = self._spec_tree(like, row_axes)

    def _spec_tree(self, like: object, axes: object) -> object:
        if like is None:
            return None
        if isinstance(like, tuple):
            axes = (None,) * len(like) if axes is None else axes
            return tuple(self._spec_tree(x, a) for x, a in zip(like, axes, strict=True))
        if not isinstance(like, Tensor) or like.dtype not in (
            torch.float32,
            torch.float64,
            torch.int64,
        ):
            raise TypeError(f"keyed draws are float32/float64/int64 tensors, got {like!r}")
        count = math.prod(like.shape)
        offsets = stream_offsets(self._next, count, self._device).view(like.shape)
        spec = NoiseSpec(tuple(like.shape), like.dtype, offsets, axes)
        self._next += count
        return spec

    def __call__(self, key: Tensor, rows: Tensor | None = None) -> object:
        """The draws of ``key`` ``[1]`` (int64): same structure, shapes and dtypes as ``like``.

        With ``rows`` ``[k]`` (env indices; needs ``row_axes``): those rows of the full draws.
        """
        return self._expand(key, self._specs, rows)

    def _expand(self, key: Tensor, spec: object, rows: Tensor | None) -> object:
        if spec is None:
            return None
        if isinstance(spec, tuple) and not isinstance(spec, NoiseSpec):
            return tuple(self._expand(key, s, rows) for s in spec)
        offsets = spec.offsets
        if rows is not None:
            if spec.row_axis is None:
                raise ValueError("KeyedNoise: draws of some rows need row_axes")
            offsets = offsets.index_select(spec.row_axis, rows)
        z = mix(key + offsets)
        if spec.dtype == torch.int64:
            return z & ((1 << KEY_BITS) - 1)
        return bits_to_uniform(z, spec.dtype)


def row_axes(two: object, three: object) -> object:
    """The env axis of every draw, from example draws of 2 and of 3 rows (trees alike).

    For :class:`KeyedNoise`: the one axis whose size differs (``None`` for ``None`` draws).
    """
    if two is None:
        return None
    if isinstance(two, tuple):
        return tuple(row_axes(a, b) for a, b in zip(two, three, strict=True))
    differ = [i for i, (a, b) in enumerate(zip(two.shape, three.shape, strict=True)) if a != b]
    if len(differ) != 1:
        raise ValueError(f"no single env axis between draws {tuple(two.shape)} and {three.shape}")
    return differ[0]
