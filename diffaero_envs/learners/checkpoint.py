"""Learner checkpoints: networks, optimizers, normalizer statistics, RNG state and counters.

A checkpoint is one ``torch.save`` file with a small versioned payload::

    {"format": 1, "algorithm": "SHAC", "config": {...}, "modules": {name: state_dict},
     "optimizers": {name: state_dict}, "generator": ByteTensor, "counters": {...},
     "spaces": {"observation": str, "action": str}, "package_version": str}

Normalizer statistics are buffers of the networks, so they travel with ``modules``. Files are
written atomically (temporary file, then rename), so an interrupted save never leaves a
truncated checkpoint behind.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

FORMAT_VERSION = 1


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save({"format": FORMAT_VERSION, **payload}, f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`, checking its format version."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    payload = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_VERSION:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(
            f"{path} is not a diffaero_envs learner checkpoint of format {FORMAT_VERSION} "
            f"(found {found!r})"
        )
    return payload
