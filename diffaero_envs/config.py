"""The config base: keyword-override parsing and field validation (DESIGN.md section 4, Config).

Every task has a frozen dataclass config; ``gym.make(id, **kw)`` maps keyword arguments onto it
with :func:`build_config`, which rejects unknown keys (suggesting the closest valid key), and the
checks here validate values with messages that say what to change. The options every task
shares are :class:`diffaero_envs.tasks.config.EnvConfig`.

This module imports nothing of the package: every layer (dynamics, sensors, tasks, core, the
faces) validates its own configs with it (DESIGN.md section 2).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import operator
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np

C = TypeVar("C")

MAX_SEED = 2**64 - 1  # torch.Generator.manual_seed takes 64 bits


def is_number(value: Any) -> bool:
    """A real number (Python or NumPy), not a bool."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


def validate_seed(seed: Any) -> int | None:
    """The one seed rule of every face: ``None``, or an int in ``[0, 2**64 - 1]``.

    Python and numpy integers are accepted (returned as a Python int); ``bool``, floats and
    strings raise ``TypeError``, integers out of range ``ValueError``.
    """
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise TypeError(
            f"seed must be an int in [0, 2**64 - 1] or None, got {seed!r} ({type(seed).__name__})"
        )
    value = operator.index(seed)
    if not 0 <= value <= MAX_SEED:
        raise ValueError(f"seed must be an int in [0, 2**64 - 1] or None, got {value}")
    return value


def build_config(cls: type[C], overrides: Mapping[str, Any], env_id: str = "") -> C:
    """Build ``cls`` from keyword overrides, rejecting unknown keys with a suggestion.

    A sub-config key (a field whose type is a config dataclass, e.g. ``camera``) takes a dict,
    merged onto that field's default, or an instance; its keys get the same check, named by
    their path (``camera.hieght``).
    """
    check_keys(cls, overrides, env_id=env_id)
    return cls(**overrides)


def check_keys(cls: type, overrides: Mapping[str, Any], path: str = "", env_id: str = "") -> None:
    """Raise ``TypeError`` for a key of ``overrides`` that ``cls`` lacks, naming the closest one.

    Sub-config dicts are checked recursively; ``path`` is the dotted prefix of ``cls``'s keys.
    """
    valid = [f.name for f in dataclasses.fields(cls)]
    subs = sub_config_types(cls)
    for key, value in overrides.items():
        if key not in valid:
            close = difflib.get_close_matches(str(key), valid, n=1, cutoff=0.5)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            where = f" for {env_id}" if env_id else ""
            raise TypeError(
                f"unknown config key {path + str(key)!r}{where}.{hint} Valid keys"
                f"{' of ' + path[:-1] if path else ''}: {', '.join(sorted(valid))}"
            )
        if key in subs and isinstance(value, Mapping):
            check_keys(subs[key], value, f"{path}{key}.", env_id)


def is_config_type(tp: Any) -> bool:
    """Whether the annotation ``tp`` is a config dataclass (a sub-config field's type)."""
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


@functools.cache
def sub_config_types(cls: type) -> dict[str, type]:
    """The sub-config fields of a config class: name -> config dataclass type."""
    hints = _type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if is_config_type(hints[f.name])}


def merge_sub_configs(cfg: Any) -> None:
    """Replace every sub-config dict of ``cfg`` by that field's default with the dict merged on.

    Called first in ``__post_init__``, so a config built directly takes dicts too. A config
    instance is kept as it is; anything else raises ``TypeError``. The sub-config's own errors
    come back naming the key by its path (``camera.height must be ...``).
    """
    for name, tp in sub_config_types(type(cfg)).items():
        value = getattr(cfg, name)
        if isinstance(value, tp):
            continue
        if not isinstance(value, Mapping):
            raise TypeError(
                f"{name} must be a dict of {tp.__name__} options (e.g. {name}={{...}}) or a "
                f"{tp.__name__}, got {value!r} of type {type(value).__name__}"
            )
        check_keys(tp, value, f"{name}.")
        field = next(f for f in dataclasses.fields(cfg) if f.name == name)
        default = field.default if field.default_factory is dataclasses.MISSING else None
        base = default if isinstance(default, tp) else tp()
        try:
            merged = dataclasses.replace(base, **value)
        except (TypeError, ValueError) as err:
            raise type(err)(qualify(name, str(err), tp)) from None
        object.__setattr__(cfg, name, merged)


def qualify(name: str, message: str, cls: type) -> str:
    """``message`` of sub-config ``name`` with the key it starts with named by its path.

    ``"height must be ..."`` -> ``"camera.height must be ..."``; other messages get the
    sub-config's name in front (``"camera: ..."``).
    """
    head = message.split(" ", 1)[0].split("[", 1)[0].split("=", 1)[0]
    if head in {f.name for f in dataclasses.fields(cls)}:
        return f"{name}.{message}"
    return f"{name}: {message}"


def sub_config_dict(cfg: Any) -> dict[str, Any]:
    """A config as a dict, its sub-configs as nested dicts (what ``build_config`` takes)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        out[f.name] = sub_config_dict(value) if is_config_type(type(value)) else value
    return out


# Keys whose type has its own rule with a key-naming message (the seed rule, torch.device's
# parser, validate_gate_poses, which also takes arrays and names the bad gate).
OWN_TYPE_RULES = frozenset({"seed", "device", "gates"})


def check_field_types(cfg: Any) -> None:
    """Raise ``TypeError`` naming the key, the expected type and the value for a mistyped field.

    Types are read from the dataclass annotations: a float key takes any real number (not a
    bool), an int key an integer, a tuple key a tuple or list of the right length and element
    types, a ``Mapping`` key a dict (its entries are checked by the key's own rule).
    """
    hints = _type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name in OWN_TYPE_RULES or _matches(value, hint := hints[f.name]):
            continue
        raise TypeError(
            f"{f.name} must be {describe_type(hint)} ({_type_text(hint)}), got {value!r} of "
            f"type {type(value).__name__}"
        )


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    """The resolved annotations of a config class (cached: configs are built often)."""
    return typing.get_type_hints(cls)


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _matches(value: Any, tp: Any) -> bool:
    """Whether ``value`` is an instance of the annotation ``tp`` (see :func:`check_field_types`)."""
    if tp is Any:
        return True
    if tp is type(None):
        return value is None
    if _is_union(tp):
        return any(_matches(value, arg) for arg in typing.get_args(tp))
    if tp is bool:
        return isinstance(value, (bool, np.bool_))
    if tp is int:
        return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if tp is float:
        return is_number(value)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if not isinstance(value, (tuple, list, np.ndarray)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        if len(value) != len(args):
            return False
        return all(_matches(v, a) for v, a in zip(value, args, strict=True))
    return isinstance(value, origin if isinstance(origin, type) else tp)


TYPE_WORDS = {bool: "True or False", int: "an integer", float: "a number", str: "a string"}
SHORT_WORDS = {int: "int", float: "number", str: "str", bool: "bool"}


def describe_type(tp: Any) -> str:
    """Plain words for an annotation: ``float | None`` -> ``a number or None``."""
    if _is_union(tp):
        parts: list[str] = []
        for arg in typing.get_args(tp):
            parts += ["True", "False"] if arg is bool else [describe_type(arg)]
        return ", ".join(parts[:-1]) + " or " + parts[-1]
    if tp is type(None):
        return "None"
    if tp in TYPE_WORDS:
        return TYPE_WORDS[tp]
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a sequence of {_type_text(args[0])}"
        return "a (" + ", ".join(SHORT_WORDS.get(a, _type_text(a)) for a in args) + ") tuple"
    if isinstance(origin, type) and issubclass(origin, Mapping):
        return "a dict"
    return f"a {_type_text(tp)}"


def _type_text(tp: Any) -> str:
    """The annotation as written (``float | None``, ``tuple[float, float]``)."""
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("collections.abc.", "").replace("typing.", "")


FLAG_TYPES = {bool: False, "bool": False, bool | None: True, "bool | None": True}


def check_flags(cfg: Any) -> None:
    """Reject non-bool values of the ``bool`` fields (a string ``"false"`` would read as True)."""
    for f in dataclasses.fields(cfg):
        optional = FLAG_TYPES.get(f.type)
        if optional is None:
            continue
        value = getattr(cfg, name := f.name)
        if isinstance(value, (bool, np.bool_)) or (optional and value is None):
            continue
        allowed = "True, False or None" if optional else "True or False"
        raise TypeError(f"{name} must be {allowed}, got {value!r}")


def check_weights(cfg: Any, name: str) -> None:
    """A ``{term name: finite number}`` dict or ``None`` (names are checked by the task)."""
    value = getattr(cfg, name)
    if value is None:
        return
    if not isinstance(value, Mapping):
        raise TypeError(f"{name} must be a dict of term name -> weight, got {value!r}")
    for key, w in value.items():
        if not isinstance(key, str):
            raise TypeError(f"{name} keys must be term names (str), got {key!r}")
        if not is_number(w):
            raise TypeError(
                f"{name}[{key!r}] must be a finite number, got {w!r} of type {type(w).__name__}"
            )
        if not math.isfinite(w):
            raise ValueError(f"{name}[{key!r}] must be a finite number, got {w!r}")


def check_time_limit(cfg: Any) -> None:
    """A task's ``max_time`` must give at least one step, ``round(max_time / dt) >= 1``.

    Runs before the task checks ``max_time`` itself, so other values are left to that check.
    """
    max_time = getattr(cfg, "max_time", None)
    if not (is_number(max_time) and max_time > 0 and math.isfinite(max_time)):
        return
    if round(max_time / cfg.dt) < 1:
        raise ValueError(
            f"max_time = {max_time} s gives round(max_time / dt) = 0 steps at dt = {cfg.dt} s: "
            f"the time limit must exceed half a control period (max_time > {cfg.dt / 2:g} "
            "s); raise max_time or set max_episode_steps"
        )


def check_int(cfg: Any, name: str, minimum: int) -> None:
    """Validate an integer field (not a bool) ``>= minimum``."""
    value = getattr(cfg, name)
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")


def check_choice(cfg: Any, name: str, choices: tuple[str, ...]) -> None:
    """Validate a field that takes one of ``choices``, suggesting the closest one."""
    value = getattr(cfg, name)
    if value not in choices:
        close = difflib.get_close_matches(str(value), choices, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"{name} must be one of {choices}, got {value!r}.{hint}")


def check_range(cfg: Any, name: str, low: float, high: float) -> None:
    """Validate a ``(min, max)`` pair field with ``low <= min <= max <= high``."""
    value = getattr(cfg, name)
    if not (isinstance(value, (tuple, list)) and len(value) == 2):
        raise TypeError(f"{name} must be a (min, max) pair, got {value!r}")
    lo, hi = value
    if not (low <= lo <= hi <= high):
        raise ValueError(f"{name} = {value} must satisfy {low} <= min <= max <= {high}")


def check_positive(cfg: Any, name: str) -> None:
    """Validate a positive finite number field."""
    value = getattr(cfg, name)
    if not is_number(value):
        raise TypeError(f"{name} must be a number, got {value!r} of type {type(value).__name__}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
