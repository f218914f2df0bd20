"""Frozen configuration dataclasses and keyword-override parsing (DESIGN.md section 4, Config).

Every task has a frozen dataclass config; ``gym.make(id, **kw)`` maps keyword arguments onto it
with :func:`build_config`, which rejects unknown keys (suggesting the closest valid key) and
validates values with messages that say what to change.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch

from diffaero_envs.dynamics.base import DynamicsConfig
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
        if self.seed is not None and not isinstance(self.seed, int):
            raise TypeError(f"seed must be an int or None, got {type(self.seed).__name__}")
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
        number = isinstance(w, (int, float, np.integer, np.floating)) and not isinstance(w, bool)
        if not isinstance(key, str) or not number or not math.isfinite(w):
            raise ValueError(f"{name}[{key!r}] must be a finite number, got {w!r}")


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
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a number, got {value!r}")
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
