"""Tolerances for floats that two code paths compute from the same inputs.

Two paths that evaluate the same formula (a ragged subset of rows against the full batch, one
fused ray cast against two, onnxruntime against torch) may associate sums differently, and
which association a kernel uses depends on the CPU's SIMD width (AVX-512, AVX2, plain). Their
results then agree to a few units in the last place of the largest value involved, not bit for
bit. Bit equality is kept for determinism tests only, where one kernel recomputes the same
thing.

``ULPS`` units of ``eps`` relative, plus the same number of ulps of the tensor's largest finite
magnitude absolute (an element near zero inherits the rounding of the larger terms it was
computed from). Integer and bool tensors must be equal; non-finite entries must match exactly.
"""

from __future__ import annotations

import torch
from torch import Tensor

ULPS = 16


def cross_path_tolerance(expected: Tensor, ulps: int = ULPS) -> dict[str, float]:
    """``rtol`` / ``atol`` for ``torch.testing.assert_close`` against ``expected``."""
    if not expected.is_floating_point():
        return {"rtol": 0.0, "atol": 0.0}
    eps = torch.finfo(expected.dtype).eps
    finite = expected[torch.isfinite(expected)]
    scale = float(finite.abs().max()) if finite.numel() else 0.0
    return {"rtol": ulps * eps, "atol": ulps * eps * max(scale, 1e-30)}


def assert_close_across_paths(actual: Tensor, expected: Tensor, ulps: int = ULPS) -> None:
    """``actual`` equals ``expected`` up to the rounding of a different summation order."""
    torch.testing.assert_close(actual, expected, **cross_path_tolerance(expected, ulps))
