"""Learner checkpoints: networks, optimizers, normalizer statistics, RNG state and counters.

A checkpoint file is one header line followed by a ``torch.save`` payload::

    DIFFAERO-CHECKPOINT 2 sha256=<64 lowercase hex digits> bytes=<payload length> (newline)
    <payload: torch.save of {"format": 2, "algorithm": "SHAC", "config": {...},
     "modules": {name: state_dict}, "optimizers": {name: state_dict}, "generator": ByteTensor,
     "counters": {"iteration": int, "env_steps": int},
     "spaces": {"observation": str, "action_dim": int}, "package_version": str}>

The SHA-256 digest and the length of the payload are verified before anything is unpickled,
so any changed, missing or extra byte is reported instead of loading altered weights; the
payload is then read with ``torch.load(weights_only=True)``. Every file that is not a complete,
intact checkpoint raises :class:`CheckpointError` naming the file and the fault. Files of
format 1 (a bare ``torch.save`` zip, without digest) still load, with a warning.

Normalizer statistics are buffers of the networks, so they travel with ``modules``. Files are
written to a temporary file beside the target, ``fsync``'d, renamed over the target and the
directory ``fsync``'d, so a killed save never leaves a truncated checkpoint behind; temporary
files ``.NAME.<pid>.*.tmp`` left by killed saves are removed by the next save of that path.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import io
import os
import pickle
import re
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import torch

FORMAT_VERSION = 2
LEGACY_FORMAT = 1  # a bare torch.save zip without digest (still readable)
MAGIC = b"DIFFAERO-CHECKPOINT "
_HEADER = re.compile(
    rb"DIFFAERO-CHECKPOINT ([0-9]{1,6}) sha256=([0-9a-f]{64}) bytes=([0-9]{1,20})\n"
)
_MAX_HEADER = 160
_ZIP_MAGIC = b"PK\x03\x04"
# payload key -> required type; "package_version" is informative only
REQUIRED_KEYS: dict[str, type] = {
    "algorithm": str,
    "config": dict,
    "modules": dict,
    "optimizers": dict,
    "generator": torch.Tensor,
    "counters": dict,
    "spaces": dict,
}
_NESTED_KEYS = {"counters": ("iteration", "env_steps"), "spaces": ("observation", "action_dim")}
# a temporary file whose writer cannot be identified is stale after this many seconds
_UNOWNED_TMP_AGE_S = 60.0
_OWNED_TMP_AGE_S = 86_400.0  # guards against a reused pid keeping a dead save's file alive


class CheckpointError(ValueError):
    """A file is not a complete, intact learner checkpoint (the message names file and fault)."""


# ----------------------------------------------------------------------------------------------
# saving
# ----------------------------------------------------------------------------------------------
def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write ``payload`` with its digest to ``path`` atomically and durably; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    body = _serialize({**payload, "format": FORMAT_VERSION})
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp"
    )
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(_header(body))
            f.write(body)
            f.flush()
            os.fsync(f.fileno())  # the data is on disk before the rename makes it visible
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_directory(path.parent)
    return path


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Delete temporary files of earlier, killed saves of ``path``; returns those removed.

    A temporary file is stale when the process that wrote it is gone (its pid is in the name),
    when its writer is unknown and it is older than a minute, or when it is older than a day.
    """
    path = Path(path)
    pattern = os.path.join(glob.escape(str(path.parent)), f".{glob.escape(path.name)}.*.tmp")
    removed = []
    for name in glob.glob(pattern):
        tmp = Path(name)
        if _is_stale(tmp, path.name):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
                removed.append(tmp)
    return removed


def _is_stale(tmp: Path, target: str) -> bool:
    try:
        age = time.time() - tmp.stat().st_mtime
    except FileNotFoundError:
        return False
    middle = tmp.name[len(target) + 2 : -len(".tmp")]  # "<pid>.<random>" for this version
    pid_text, _, rest = middle.partition(".")
    if not (pid_text.isdigit() and rest):
        return age > _UNOWNED_TMP_AGE_S
    pid = int(pid_text)
    if pid == os.getpid():
        return False  # a save in progress in another thread of this process
    return age > _OWNED_TMP_AGE_S or not _process_alive(pid)


def _process_alive(pid: int) -> bool:
    if os.name != "posix":
        return True  # no portable probe; the age rule applies
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # alive, owned by another user
    return True


def _fsync_directory(directory: Path) -> None:
    """Make the rename durable (POSIX); platforms without directory handles skip it."""
    if os.name != "posix":
        return
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems do not support fsync on directories
    finally:
        os.close(fd)


def _serialize(payload: dict[str, Any]) -> bytes:
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return buffer.getvalue()


def _header(body: bytes) -> bytes:
    digest = hashlib.sha256(body).hexdigest()
    return MAGIC + f"{FORMAT_VERSION} sha256={digest} bytes={len(body)}\n".encode("ascii")


# ----------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------
def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`, verifying digest and contents.

    Raises:
        FileNotFoundError: there is no file at ``path``.
        CheckpointError: the file is empty, truncated, corrupted, not a learner checkpoint,
            or lacks part of the payload.

    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    data = path.read_bytes()
    if not data:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes): a save did not complete")
    if data.startswith(MAGIC) or MAGIC.startswith(data):
        payload = _unpickle(path, _verified_body(path, data), map_location)
        expected = FORMAT_VERSION
    elif data.startswith(_ZIP_MAGIC):
        payload = _unpickle(path, data, map_location)
        expected = LEGACY_FORMAT
    else:
        raise CheckpointError(
            f"{path} is not a diffaero_envs learner checkpoint: it starts with {data[:24]!r}, "
            f"not {MAGIC.decode()!r} (written by Learner.save / save_checkpoint)"
        )
    _validate(path, payload, expected)
    if expected == LEGACY_FORMAT:
        warnings.warn(
            f"{path} is a format-1 checkpoint without digest, loaded unverified; "
            "save it again to add one",
            stacklevel=2,
        )
    return payload


def _verified_body(path: Path, data: bytes) -> bytes:
    """The payload bytes after the header, checked against the header's length and digest."""
    end = data.find(b"\n", 0, _MAX_HEADER)
    match = _HEADER.fullmatch(data[: end + 1]) if end >= 0 else None
    if match is None:
        if end < 0 and len(data) < _MAX_HEADER:
            raise CheckpointError(f"checkpoint {path} is truncated inside its header")
        raise CheckpointError(f"checkpoint {path} has a corrupted header: {data[: end + 1][:96]!r}")
    version, digest, size = int(match[1]), match[2].decode(), int(match[3])
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format {version}; this version of diffaero_envs reads "
            f"formats {LEGACY_FORMAT} and {FORMAT_VERSION}"
        )
    body = data[end + 1 :]
    if len(body) < size:
        raise CheckpointError(
            f"checkpoint {path} is truncated: {len(body)} of {size} payload bytes present"
        )
    if len(body) > size:
        raise CheckpointError(
            f"checkpoint {path} has {len(body) - size} bytes after its {size}-byte payload"
        )
    if hashlib.sha256(body).hexdigest() != digest:
        raise CheckpointError(
            f"checkpoint {path} is corrupted: the SHA-256 digest of its payload does not match "
            "the one written with it"
        )
    return body


def _unpickle(path: Path, body: bytes, map_location: Any) -> Any:
    """``torch.load(weights_only=True)`` with every failure turned into a CheckpointError."""
    try:
        return torch.load(io.BytesIO(body), map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for bad files; report one
        if isinstance(exc, pickle.UnpicklingError):
            why = "it holds objects other than tensors and plain containers"
        else:
            why = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
            why = f"{type(exc).__name__}{': ' + why if why else ''}"
        raise CheckpointError(
            f"{path} is not a readable diffaero_envs learner checkpoint ({why})"
        ) from None


def _validate(path: Path, payload: Any, expected: int) -> None:
    """Check the payload's type, format version and keys."""
    if not isinstance(payload, dict):
        raise CheckpointError(
            f"{path} is not a diffaero_envs learner checkpoint: it holds a "
            f"{type(payload).__name__}, not a dict"
        )
    found = payload.get("format")
    if found != expected:
        raise CheckpointError(
            f"{path} is not a diffaero_envs learner checkpoint of format {expected} "
            f"(its 'format' is {found!r})"
        )
    missing = sorted(set(REQUIRED_KEYS) - set(payload))
    if missing:
        raise CheckpointError(f"checkpoint {path} is incomplete: missing payload keys {missing}")
    for key, kind in REQUIRED_KEYS.items():
        if not isinstance(payload[key], kind):
            raise CheckpointError(
                f"checkpoint {path}: payload key {key!r} is a {type(payload[key]).__name__}, "
                f"expected {kind.__name__}"
            )
    for key, names in _NESTED_KEYS.items():
        absent = [n for n in names if n not in payload[key]]
        if absent:
            raise CheckpointError(f"checkpoint {path} is incomplete: {key!r} lacks {absent}")
