"""Input validation at the env boundary: actions and reset masks (DESIGN.md section 4, step 1).

Every check runs before anything of the env changes, and every error says what was wrong, what
was expected and, for non-finite actions, which env rows are affected.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor


def validate_action(
    action: Any,
    shape: tuple[int, ...],
    device: torch.device,
    dtype: torch.dtype,
    check_finite: bool = True,
) -> Tensor:
    """Return ``action`` as a ``dtype`` tensor on ``device`` of exactly ``shape``.

    Accepts floating-point torch tensors (on the env device) and floating-point numpy arrays
    (or nested lists of floats). Raises ``TypeError`` for integer, bool, complex, string or
    ``None`` actions and for tensors on another device; ``ValueError`` for a wrong shape or
    non-finite values.
    """
    if action is None:
        raise TypeError(f"action is None; pass a float tensor or array of shape {shape}")
    if isinstance(action, Tensor):
        if action.is_complex() or not action.is_floating_point():
            raise TypeError(
                f"action has dtype {action.dtype}; actions must be floating point "
                f"(float32 or float64), e.g. action.float()"
            )
        if action.device != device and not _same_device(action.device, device):
            raise TypeError(
                f"action is on device {action.device} but the env runs on {device}; "
                f"move it with action.to({str(device)!r})"
            )
        tensor = action
    else:
        array = action if isinstance(action, np.ndarray) else _as_array(action, shape)
        if array.dtype.kind != "f":
            raise TypeError(
                f"action has dtype {array.dtype}; actions must be floating point "
                f"(float32 or float64), e.g. np.asarray(action, dtype=np.float32)"
            )
        tensor = torch.as_tensor(array, device=device)
    if tuple(tensor.shape) != tuple(shape):
        raise ValueError(
            f"action has shape {tuple(tensor.shape)}, expected {tuple(shape)} "
            "(num_envs first, then [n_agents,] action_dim)"
        )
    if tensor.dtype != dtype:  # check after the cast: float64 beyond float32's range -> inf
        tensor = tensor.to(dtype)
    if check_finite and not bool(torch.isfinite(tensor.sum())):  # host sync: finiteness check
        rows = non_finite_rows(tensor)  # a finite action's sum may still overflow to inf
        if rows:
            raise non_finite_action(rows, shape, dtype)
    return tensor


def non_finite_rows(action: Tensor) -> list[int]:
    """The env rows (first axis) of ``action`` that hold NaN or inf."""
    bad = ~torch.isfinite(action).reshape(action.shape[0], -1).all(-1)
    return torch.nonzero(bad).flatten().tolist()


def non_finite_action(rows: list[int], shape: tuple[int, ...], dtype: torch.dtype) -> ValueError:
    """The error for an action with NaN or inf in the env rows ``rows``."""
    shown = rows[:10] + (["..."] if len(rows) > 10 else [])
    return ValueError(
        f"action contains NaN or inf (in {dtype}) in env rows {shown} "
        f"({len(rows)} of {shape[0]}); check the policy output, or pass "
        f"check_actions=False to skip this check"
    )


def validate_reset_mask(mask: Any, num_envs: int, device: torch.device) -> Tensor:
    """A reset mask as a ``[num_envs]`` bool tensor on ``device`` (numpy or torch input)."""
    if isinstance(mask, np.ndarray):
        if mask.dtype != np.bool_:
            raise TypeError(f"reset_mask must be a bool array, got dtype {mask.dtype}")
        mask = torch.as_tensor(mask, device=device)
    elif isinstance(mask, Tensor):
        if mask.dtype != torch.bool:
            raise TypeError(f"reset_mask must be a bool tensor, got dtype {mask.dtype}")
        mask = mask.to(device)
    else:
        raise TypeError(
            f"reset_mask must be a bool numpy array or torch tensor, got {type(mask).__name__}"
        )
    if tuple(mask.shape) != (num_envs,):
        raise ValueError(f"reset_mask has shape {tuple(mask.shape)}, expected ({num_envs},)")
    return mask


def _as_array(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    if isinstance(action, (str, bytes)):
        raise TypeError(
            f"action is a string ({action!r}); pass a float tensor or array of shape {shape}"
        )
    try:
        return np.asarray(action)
    except (TypeError, ValueError) as err:
        raise TypeError(f"action of type {type(action).__name__} is not numeric: {err}") from None


def _same_device(a: torch.device, b: torch.device) -> bool:
    """``cuda`` and ``cuda:0`` name the same device when the current device is 0."""
    if a.type != b.type:
        return False
    if a.type != "cuda":
        return a.index == b.index or a.index is None or b.index is None
    current = torch.cuda.current_device()
    return (a.index if a.index is not None else current) == (
        b.index if b.index is not None else current
    )
