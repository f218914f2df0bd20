"""Input validation at the env boundary (DESIGN.md section 4, step 1), and non-finite rows.

Actions, reset masks and devices are checked here (seeds by the one seed rule,
:func:`diffaero_envs.config.validate_seed`); :class:`NonFiniteReport` warns about env rows whose
state, observation or reward became non-finite.

Every check runs before anything of the env changes, and every error says what was wrong, what
was expected and, for non-finite actions, which env rows are affected.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch
from torch import Tensor


def validate_device(device: torch.device) -> None:
    """Fail with a clear ``ValueError`` for a CUDA or MPS device this torch build or machine lacks.

    Without it torch fails later and elsewhere (e.g. "Cannot get CUDA generator without
    ATen_cuda library", or an ``AssertionError`` from a tensor constructor).
    """
    name = str(device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = (
                "this torch build has no CUDA support"
                if torch.version.cuda is None
                else "no CUDA device is visible (check the driver and CUDA_VISIBLE_DEVICES)"
            )
            raise ValueError(
                f"device={name!r} was requested, but CUDA is not available: {why} "
                f"(torch {torch.__version__}); use device='cpu'"
            )
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(
                f"device={name!r} was requested, but only {count} CUDA device(s) are visible "
                f"(cuda:0 to cuda:{count - 1})"
            )
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(
            f"device={name!r} was requested, but MPS is not available on this machine; "
            "use device='cpu'"
        )


class NonFiniteReport:
    """Env rows a step found non-finite, warned about once per env at the next flag read.

    A step stores its per-row probe in :attr:`pending` (``[N]``: NaN in the rows whose state,
    observation or reward became non-finite, 0 in the others). The next action finiteness
    check adds ``pending.sum()`` to the flag it reads anyway, so the report needs no host sync
    of its own; it fires one step late. After the one warning nothing is pending any more.
    """

    def __init__(self, num_envs: int) -> None:
        self.num_envs = num_envs
        self.pending: Tensor | None = None
        self.warned = False

    def note(self, probe: Tensor) -> None:
        """Keep the probe of the latest step (until the one warning was given)."""
        if not self.warned:
            self.pending = probe

    def report(self, rows: list[int]) -> None:
        """Warn about the rows ``rows`` (once per env; no rows: nothing to say)."""
        if not rows or self.warned:
            return
        self.warned, self.pending = True, None
        shown = rows[:10] + (["..."] if len(rows) > 10 else [])
        warnings.warn(
            f"env rows {shown} ({len(rows)} of {self.num_envs}) became non-finite at the last "
            "step (NaN or inf in the state, observation or reward): they were terminated "
            "(and reset, with autoreset), their reward and diff_reward set to 0, and "
            'info["nonfinite"] marks them. Check the actions (step_physical takes them '
            "unscaled) and the dynamics parameters. This warning is shown once per env.",
            RuntimeWarning,
            stacklevel=5,
        )


def validate_action(
    action: Any,
    shape: tuple[int, ...],
    device: torch.device,
    dtype: torch.dtype,
    check_finite: bool = True,
    nonfinite: NonFiniteReport | None = None,
) -> Tensor:
    """Return ``action`` as a ``dtype`` tensor on ``device`` of exactly ``shape``.

    Accepts floating-point torch tensors (on the env device) and floating-point numpy arrays
    (or nested lists of floats). Raises ``TypeError`` for integer, bool, complex, string or
    ``None`` actions and for tensors on another device; ``ValueError`` for a wrong shape or
    non-finite values. The finiteness check also reads the rows ``nonfinite`` holds from the
    env's last step, and reports them (:class:`NonFiniteReport`).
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
    if not check_finite:
        return tensor
    pending = None if nonfinite is None else nonfinite.pending
    flag = tensor.sum() if pending is None else tensor.sum() + pending.sum()
    if not bool(torch.isfinite(flag)):  # host sync: the finiteness check
        rows = non_finite_rows(tensor)  # a finite action's sum may still overflow to inf
        if rows:
            raise non_finite_action(rows, shape, dtype)
        if pending is not None:
            nonfinite.report(non_finite_rows(pending))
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
