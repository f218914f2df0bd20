"""Reading and validating exported files: the deployment contract and ONNX models (SPEC 10).

Every problem with a file (missing, empty, truncated, not JSON / not ONNX, a contract of
another schema or format version) raises one :class:`ExportFormatError` that names the file,
what is wrong and what to do, instead of a raw ``JSONDecodeError`` or protobuf ``DecodeError``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from diffaero_envs.export.errors import REEXPORT_HINT, ExportFormatError

FORMAT_VERSION = 1
METADATA_KEY = "diffaero_contract"

__all__ = [
    "FORMAT_VERSION",
    "METADATA_KEY",
    "check_file",
    "parse_contract",
    "read_onnx_contract",
    "read_text",
    "validate_contract",
]

_KINDS: dict[str, Callable[[Any], bool]] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    # bool is an int in Python but not a count in JSON
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}
_ARTICLE = {k: f"an {k}" if k[0] in "aeiou" else f"a {k}" for k in _KINDS} | {"null": "null"}

# (dotted key, JSON kinds): what a deployment reads from the contract, parents before children
_SCHEMA: tuple[tuple[str, str], ...] = (
    ("package", "string"),
    ("task", "string"),
    ("dt", "number"),
    ("dynamics", "object"),
    ("dynamics.model", "string"),
    ("dynamics.family", "string"),
    ("frames", "object"),
    ("quaternion", "object"),
    ("quaternion.order", "string"),
    ("observation", "object"),
    ("observation.dim", "integer"),
    ("observation.layout", "array"),
    ("perception", "object|null"),
    ("action", "object"),
    ("action.dim", "integer"),
    ("io", "object"),
    ("io.policy", "object"),
    ("io.policy.inputs", "array"),
    ("io.policy.outputs", "array"),
    ("io.observation", "object"),
    ("io.observation.inputs", "array"),
    ("io.observation.outputs", "array"),
    ("rnn", "object|null"),
    ("onnx", "object"),
    ("onnx.opset", "integer"),
)


def check_file(path: str | os.PathLike, what: str, hint: str = REEXPORT_HINT) -> Path:
    """``path`` as a :class:`Path` if it is a non-empty regular file, else ExportFormatError."""
    p = Path(path)
    if not p.exists():
        raise ExportFormatError(p, f"no such file (expected the {what})", hint)
    if not p.is_file():
        raise ExportFormatError(p, f"not a regular file (expected the {what})", hint)
    if p.stat().st_size == 0:
        raise ExportFormatError(p, f"the {what} is empty (0 bytes: an interrupted write?)", hint)
    return p


def read_text(path: str | os.PathLike, what: str) -> str:
    """The UTF-8 text of a non-empty file, or :class:`ExportFormatError`."""
    p = check_file(path, what)
    try:
        return p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise ExportFormatError(p, f"not a text file, so not the {what} ({err.reason})") from err


def _json_kind(value: Any) -> str:
    for kind, test in _KINDS.items():
        if test(value):
            return "number" if kind == "integer" else kind
    return type(value).__name__


def parse_contract(text: str, path: str | os.PathLike, where: str = "") -> dict[str, Any]:
    """The validated contract in JSON ``text`` read from ``path`` (``where``: part of the file)."""
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as err:
        at = f"{err.msg} at line {err.lineno} column {err.colno}: truncated?"
        problem = f"{where}not valid JSON ({at}), so not a deployment contract"
        raise ExportFormatError(path, problem) from err
    return validate_contract(obj, path, where)


def _lookup(obj: dict[str, Any], dotted: str) -> tuple[bool, Any]:
    value: Any = obj
    for part in dotted.split("."):
        if not isinstance(value, dict) or part not in value:
            return False, None
        value = value[part]
    return True, value


def _check_version(obj: Any, path: Path | str, where: str) -> None:
    if not isinstance(obj, dict):
        kind = _json_kind(obj)
        raise ExportFormatError(
            path, f"{where}a JSON {kind}, not a deployment contract (an object)"
        )
    version = obj.get("format_version")
    if obj.get("package") != "diffaero_envs" or not _KINDS["integer"](version):
        needs = '"package": "diffaero_envs" and integer "format_version"'
        raise ExportFormatError(
            path, f"{where}not a diffaero_envs deployment contract (no {needs})"
        )
    if version != FORMAT_VERSION:
        raise ExportFormatError(
            path,
            f"{where}contract format version {version}, but this diffaero_envs reads version "
            f"{FORMAT_VERSION}",
        )


def _check_entries(obj: dict[str, Any], path: Path | str, where: str) -> None:
    """Observation layout and io entries: names, shapes, contiguous slices ``[0, dim)``."""
    dim, start = obj["observation"]["dim"], 0
    for i, e in enumerate(obj["observation"]["layout"]):
        s = e.get("slice") if isinstance(e, dict) else None
        ok = isinstance(s, list) and len(s) == 2 and all(_KINDS["integer"](v) for v in s)
        if not (ok and isinstance(e.get("name"), str) and s[0] == start and s[1] > start):
            entry = f'{{"name", "slice": [{start}, end > {start}]}}'
            raise ExportFormatError(path, f"{where}observation.layout[{i}] is not an entry {entry}")
        start = s[1]
    if start != dim:
        covers = f"observation.layout covers [0, {start}) but observation.dim is {dim}"
        raise ExportFormatError(path, f"{where}{covers}")
    for model in ("policy", "observation"):
        for side in ("inputs", "outputs"):
            for i, e in enumerate(obj["io"][model][side]):
                named = isinstance(e, dict) and isinstance(e.get("name"), str)
                if not (named and isinstance(e.get("shape"), list)):
                    entry = f'io.{model}.{side}[{i}] is not an entry {{"name", "shape"}}'
                    raise ExportFormatError(path, f"{where}{entry}")


def _check_values(obj: dict[str, Any], path: Path | str, where: str) -> None:
    rnn = obj["rnn"]
    size = rnn.get("hidden_size") if isinstance(rnn, dict) else 1
    checks = (
        ("dt", math.isfinite(obj["dt"]) and obj["dt"] > 0, "a positive number"),
        ("observation.dim", obj["observation"]["dim"] > 0, "a positive integer"),
        ("action.dim", obj["action"]["dim"] > 0, "a positive integer"),
        ("rnn.hidden_size", _KINDS["integer"](size) and size > 0, "a positive integer"),
    )
    for key, ok, expected in checks:
        if not ok:
            raise ExportFormatError(path, f"{where}{key!r} must be {expected}")


def validate_contract(obj: Any, path: str | os.PathLike, where: str = "") -> dict[str, Any]:
    """``obj`` if it is a deployment contract of this format version, else ExportFormatError.

    Checks what a deployment reads: the format version first (a contract of another version
    says so rather than listing missing keys), then the keys and JSON types of SPEC.md 10,
    then the observation layout (contiguous slices covering ``observation.dim``) and the io
    entries. Unknown extra keys are allowed.
    """
    p = Path(path)
    _check_version(obj, p, where)
    for key, kinds in _SCHEMA:
        found, value = _lookup(obj, key)
        if not found:
            raise ExportFormatError(p, f"{where}the contract has no {key!r} entry")
        if not any(_KINDS[k](value) for k in kinds.split("|")):
            expected = " or ".join(_ARTICLE[k] for k in kinds.split("|"))
            raise ExportFormatError(
                p, f"{where}{key!r} must be {expected}, got a JSON {_json_kind(value)}"
            )
    _check_values(obj, p, where)
    _check_entries(obj, p, where)
    return obj


def _parse_onnx(path: Path) -> Any:
    import onnx
    from google.protobuf.message import Error as ProtobufError

    try:
        model = onnx.load(os.fspath(path), load_external_data=False)
    except ProtobufError as err:
        raise ExportFormatError(
            path, f"not a readable ONNX model (truncated, or another kind of file: {err})"
        ) from err
    if not model.ir_version or not model.HasField("graph"):
        raise ExportFormatError(path, "not an ONNX model (no IR version or graph)")
    return model


def read_onnx_contract(path: str | os.PathLike) -> dict[str, Any]:
    """The validated contract in the ``metadata_props`` of an ONNX file written by export_onnx."""
    p = check_file(path, "ONNX model")
    for prop in _parse_onnx(p).metadata_props:
        if prop.key == METADATA_KEY:
            return parse_contract(prop.value, p, f"its {METADATA_KEY!r} metadata entry: ")
    raise ExportFormatError(
        p, f"no {METADATA_KEY!r} metadata entry (truncated, or not written by export_onnx)"
    )
