"""splitmix64 on int64 tensors: counter-based random numbers that compiled code can compute.

A generator call is a host-side op that ``torch.compile`` cannot trace with a user generator,
and a generator's stream depends on which rows happened to draw before. splitmix64 (Steele,
Lea and Flood, "Fast splittable pseudorandom number generators", OOPSLA 2014) is a pure
function of a seed and a counter: every reset draw of an env row is expanded from the key of
(seed, row, episode) (:func:`row_streams`, :func:`episode_keys`, :class:`KeyedNoise`), the same
in eager and compiled steps, a handful of fused integer ops.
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
EPISODE_STRIDE = -3335678366873096957  # 0xD1B54A32D192ED03: odd, a row stream's step per episode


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


def row_streams(seed: int, num_rows: int, device: torch.device) -> Tensor:
    """The splitmix64 stream state ``[num_rows]`` (int64) of every env row under ``seed``.

    Row ``r``'s stream is the ``r``-th output of splitmix64 seeded with the mixed seed: rows are
    independent, and a row's stream does not depend on how many rows the env has.
    """
    base = mix(torch.tensor([seed % (1 << 63)], dtype=torch.int64, device=device))
    return mix(base + stream_offsets(0, num_rows, device))


def episode_keys(streams: Tensor, episode: Tensor) -> Tensor:
    """The keys ``[k]`` of episode ``episode`` ``[k]`` (long) of the rows with ``streams`` ``[k]``.

    ``stream + (episode + 1)·δ`` with an odd δ other than the draws' γ: a pure function of
    (seed, row, episode), so a row's episodes are the same whichever rows reset with it and
    however the step runs. The draws hash each key again (:class:`KeyedNoise`).
    """
    return streams + (episode + 1) * EPISODE_STRIDE


class NoiseSpec(NamedTuple):
    """Where one draw of a :class:`KeyedNoise` sits in a row's stream, and its layout."""

    start: int  # first stream position of the draw within a row
    shape: tuple[int, ...]  # the draw's shape without its env axis
    dtype: torch.dtype
    row_axis: int  # the env axis


class KeyedNoise:
    """Reset draws of some rows, each row expanded from its own key.

    ``two`` and ``three`` are example draws of 2 and 3 rows (a tensor, ``None`` or a tuple of
    those, nested); the one axis whose size differs is each draw's env axis (:func:`row_axes`).
    A call with keys ``[k]`` returns draws of the same structure for k rows: float tensors
    become uniforms in (0, 1), int64 tensors uniform 62-bit keys, as the example draws are.
    Every value of a row has its own position in that row's key's splitmix64 stream (all draws
    of a row in one expansion), so the draws of one key are independent and equal keys give
    equal rows.
    """

    def __init__(self, two: object, three: object, device: torch.device) -> None:
        self._count = 0
        self._specs = self._spec_tree(two, row_axes(two, three))
        self._offsets = stream_offsets(0, self._count, device)  # [M] a row's stream positions
        self._float_dtypes = {
            s.dtype for s in _spec_leaves(self._specs) if s.dtype.is_floating_point
        }

    def _spec_tree(self, like: object, axis: object) -> object:
        if like is None:
            return None
        if isinstance(like, tuple):
            return tuple(self._spec_tree(x, a) for x, a in zip(like, axis, strict=True))
        if not isinstance(like, Tensor) or like.dtype not in (
            torch.float32,
            torch.float64,
            torch.int64,
        ):
            raise TypeError(f"keyed draws are float32/float64/int64 tensors, got {like!r}")
        shape = tuple(like.shape[:axis] + like.shape[axis + 1 :])
        spec = NoiseSpec(self._count, shape, like.dtype, axis)
        self._count += math.prod(shape)
        return spec

    def __call__(self, keys: Tensor) -> object:
        """The draws of ``keys.shape[0]`` rows, row ``i`` from ``keys[i]`` (int64)."""
        z = mix(keys.unsqueeze(1) + self._offsets)  # [k, M]
        values = {dtype: bits_to_uniform(z, dtype) for dtype in self._float_dtypes}
        if any(s.dtype == torch.int64 for s in _spec_leaves(self._specs)):
            values[torch.int64] = z & ((1 << KEY_BITS) - 1)
        return self._expand(values, self._specs)

    def _expand(self, values: dict[torch.dtype, Tensor], spec: object) -> object:
        if spec is None:
            return None
        if isinstance(spec, tuple) and not isinstance(spec, NoiseSpec):
            return tuple(self._expand(values, s) for s in spec)
        flat = values[spec.dtype][:, spec.start : spec.start + math.prod(spec.shape)]
        draw = flat.view(-1, *spec.shape)  # [k, ...] row-major within the row
        return draw.movedim(0, spec.row_axis) if spec.row_axis else draw


def _spec_leaves(spec: object) -> list[NoiseSpec]:
    if spec is None:
        return []
    if isinstance(spec, tuple) and not isinstance(spec, NoiseSpec):
        return [leaf for s in spec for leaf in _spec_leaves(s)]
    return [spec]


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
