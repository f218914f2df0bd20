"""Error types of :mod:`diffaero_envs.export`."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["REEXPORT_HINT", "ExportError", "ExportFormatError"]

REEXPORT_HINT = (
    "re-export it with diffaero_envs.export.export_onnx, e.g. "
    "python examples/export_policy.py --checkpoint CHECKPOINT.pt --out runs/exported"
)


class ExportError(ValueError):
    """The policy or the env cannot be exported as asked (e.g. mismatched input sizes)."""


class ExportFormatError(ExportError):
    """A file read by an export loader is missing, empty, truncated or not what it should be.

    Raised by :func:`~diffaero_envs.export.load_contract`,
    :func:`~diffaero_envs.export.onnx_session`, :func:`~diffaero_envs.export.evaluate_onnx`
    and :func:`~diffaero_envs.export.read_scene_sdf`. The message names the file, what is
    wrong with it and what to do.

    Attributes:
        path: the offending file.
        problem: what is wrong with it.
        hint: what to do about it.

    """

    def __init__(self, path: str | os.PathLike, problem: str, hint: str = REEXPORT_HINT) -> None:
        self.path, self.problem, self.hint = Path(path), problem, hint
        super().__init__(f"{self.path}: {problem}; {hint}")

    def __reduce__(self) -> tuple[type, tuple[Path, str, str]]:
        # the default reduce would call cls(message) and lose path/problem (e.g. in workers)
        return type(self), (self.path, self.problem, self.hint)
