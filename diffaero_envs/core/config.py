"""Frozen configuration dataclasses and keyword-override parsing (DESIGN.md section 4, Config).

Every task has a frozen dataclass config; ``gym.make(id, **kw)`` maps keyword arguments onto it
with :func:`build_config`, which rejects unknown keys (suggesting the closest valid key) and
validates values with messages that say what to change.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch

from diffaero_envs.core.validation import validate_seed
from diffaero_envs.dynamics.base import DynamicsConfig, is_number
from diffaero_envs.sensors.imu import ImuConfig

C = TypeVar("C", bound="EnvConfig")

DYNAMICS_NAMES = ("pmc", "pmd", "quad", "simple_quad")
PRESET_NAMES = ("default", "crazyflie2")
DTYPES = {"float32": torch.float32, "float64": torch.float64}


@dataclass(frozen=True)
class EnvConfig:
    """Options shared by every task (SPEC.md section 8, constructor kwargs).

    Dynamics options (``integrator`` ... ``rate_tau``) are documented on
    :class:`diffaero_envs.dynamics.base.DynamicsConfig`.
    """

    num_envs: int = 1  # worlds simulated in one batch
    device: str | torch.device = "cpu"  # torch device of every tensor
    dtype: str | torch.dtype = "float32"  # "float32" | "float64"
    seed: int | None = None  # seed of the env's torch.Generator (None: random)
    dynamics: str = "pmc"  # "pmc" | "pmd" | "quad" | "simple_quad"
    dynamics_preset: str = "default"  # quadrotor family: "default" | "crazyflie2"
    integrator: str = "rk4"  # "rk4" | "euler"
    n_substeps: int = 1  # physics sub-steps per control period
    dt: float = 1.0 / 30.0  # control period [s]
    alpha: float | None = None  # gradient decay rate [1/s]; None: model default
    randomize: bool = True  # per-episode domain randomization
    dynamics_params: Mapping[str, Any] | None = None  # name -> value or (min, max)
    loss_weights: Mapping[str, float] | None = None  # loss term name -> weight (task defaults)
    action_frame: str | None = None  # point mass: "local" | "world"
    align_yaw: str | None = None  # point mass: "vel_ema" | "velocity" | "target"
    controller_params: str | None = None  # quad: "nominal" | "true"
    rotor_limits: bool | None = None  # quad: per-rotor thrust limits
    motor_tau: float | None = None  # quad: motor lag [s]
    drag: bool | None = None  # simple_quad: linear drag
    rate_tau: float | None = None  # simple_quad: body-rate lag [s]
    obs_frame: str = "local"  # "local" (yaw frame) | "world"
    reward_preset: str = "default"  # "default" | "rl"
    last_action_in_obs: bool = False  # append the last normalized action to the observation
    obs_with_grad: bool = False  # returned obs carry the graph to earlier actions
    clip_actions: bool = True  # clamp normalized actions to [-1, 1]
    check_actions: bool = True  # reject non-finite actions (one host sync per step)
    autoreset: bool = True  # same-step autoreset; False: caller resets with reset_mask
    compile: bool = False  # torch.compile the step core
    max_episode_steps: int | None = None  # None: the task's max_time / dt
    # IMU (SPEC.md 5.6; simulated only when the observation reads it, see tasks/with_imu.py)
    imu_in_obs: bool = False  # append [acc (3), gyro (3)] to the (state) observation
    imu_noise: bool = True  # white measurement noise
    imu_bias_walk: bool = True  # bias random walk
    imu_acc_noise_std: float = 0.15691  # σ_n [m/s² √s]
    imu_acc_bias_walk_std: float = 0.13565  # σ_bw [m/s² / √s]
    imu_gyro_noise_std: float = 0.024435  # σ_n [rad/s √s]
    imu_gyro_bias_walk_std: float = 1.4353e-3  # σ_bw [rad/s / √s]
    imu_mount_error_deg: float = 2.0  # mounting roll, pitch, yaw ~ U[±this] per episode

    def __post_init__(self) -> None:
        check_field_types(self)
        check_flags(self)
        _check_int(self, "num_envs", 1)
        _check_int(self, "n_substeps", 1)
        _check_choice(self, "dynamics", DYNAMICS_NAMES)
        _check_choice(self, "dynamics_preset", PRESET_NAMES)
        _check_choice(self, "integrator", ("rk4", "euler"))
        _check_choice(self, "obs_frame", ("local", "world"))
        _check_choice(self, "reward_preset", ("default", "rl"))
        _check_positive(self, "dt")
        if self.alpha is not None and not (math.isfinite(self.alpha) and self.alpha >= 0):
            raise ValueError(
                f"alpha must be a finite number >= 0 (0 disables decay), got {self.alpha!r}"
            )
        if self.max_episode_steps is not None:
            _check_int(self, "max_episode_steps", 1)
        else:
            _check_time_limit(self)
        object.__setattr__(self, "seed", validate_seed(self.seed))  # the one seed rule
        ImuConfig.from_env(self)  # validates the imu_* values
        _check_weights(self, "loss_weights")
        if self.dynamics_params is not None and not isinstance(self.dynamics_params, Mapping):
            raise TypeError("dynamics_params must be a dict: parameter name -> value or (min, max)")
        dtype = self.torch_dtype  # validates
        del dtype
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as err:
            raise ValueError(f"device {self.device!r} is not a valid torch device: {err}") from None

    @property
    def torch_dtype(self) -> torch.dtype:
        """The env dtype as a ``torch.dtype``."""
        if isinstance(self.dtype, torch.dtype):
            if self.dtype not in DTYPES.values():
                raise ValueError(f"dtype must be float32 or float64, got {self.dtype}")
            return self.dtype
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}")
        return DTYPES[self.dtype]

    @property
    def torch_device(self) -> torch.device:
        """The env device as a ``torch.device``."""
        return torch.device(self.device)

    def dynamics_config(self) -> DynamicsConfig:
        """The dynamics part of this config."""
        names = {f.name for f in dataclasses.fields(DynamicsConfig)}
        return DynamicsConfig(**{n: getattr(self, n) for n in names})


def build_config(cls: type[C], overrides: Mapping[str, Any], env_id: str = "") -> C:
    """Build ``cls`` from keyword overrides, rejecting unknown keys with a suggestion."""
    valid = [f.name for f in dataclasses.fields(cls)]
    for key in overrides:
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            where = f" for {env_id}" if env_id else ""
            raise TypeError(
                f"unknown config key {key!r}{where}.{hint} Valid keys: {', '.join(sorted(valid))}"
            )
    return cls(**overrides)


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


def _check_weights(cfg: Any, name: str) -> None:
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


def _check_time_limit(cfg: Any) -> None:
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


def _check_int(cfg: Any, name: str, minimum: int) -> None:
    value = getattr(cfg, name)
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")


def _check_choice(cfg: Any, name: str, choices: tuple[str, ...]) -> None:
    value = getattr(cfg, name)
    if value not in choices:
        close = difflib.get_close_matches(str(value), choices, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"{name} must be one of {choices}, got {value!r}.{hint}")


def _check_positive(cfg: Any, name: str) -> None:
    value = getattr(cfg, name)
    if not is_number(value):
        raise TypeError(f"{name} must be a number, got {value!r} of type {type(value).__name__}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def check_range(cfg: Any, name: str, low: float, high: float) -> None:
    """Validate a ``(min, max)`` pair field with ``low <= min <= max <= high``."""
    value = getattr(cfg, name)
    if not (isinstance(value, (tuple, list)) and len(value) == 2):
        raise TypeError(f"{name} must be a (min, max) pair, got {value!r}")
    lo, hi = value
    if not (low <= lo <= hi <= high):
        raise ValueError(f"{name} = {value} must satisfy {low} <= min <= max <= {high}")


def check_positive(cfg: Any, name: str) -> None:
    """Validate a positive finite float field."""
    _check_positive(cfg, name)
