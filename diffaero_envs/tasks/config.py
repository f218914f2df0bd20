"""The options every task shares: :class:`EnvConfig` (SPEC.md section 8, constructor kwargs).

Each task config extends it. It lives with the tasks, below the core, because it combines the
dynamics and IMU configs and every task reads it; the parsing and validation helpers it uses are
the config base, :mod:`diffaero_envs.config` (DESIGN.md section 2).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from diffaero_envs.config import (
    check_choice,
    check_field_types,
    check_flags,
    check_int,
    check_positive,
    check_time_limit,
    check_weights,
    merge_sub_configs,
    validate_seed,
)
from diffaero_envs.dynamics.base import (
    DynamicsConfig,
    PointMassOptions,
    QuadrotorOptions,
    SimpleQuadrotorOptions,
)
from diffaero_envs.sensors.imu import ImuConfig

DYNAMICS_NAMES = ("pmc", "pmd", "quad", "simple_quad")
PRESET_NAMES = ("default", "crazyflie2")
DTYPES = {"float32": torch.float32, "float64": torch.float64}


@dataclass(frozen=True)
class RewardConfig:
    """Reward and loss options (the ``rewards`` sub-config of every task config, SPEC.md 7).

    ``preset="default"`` is the shaped reward of SPEC.md 7 (``C − Σ wᴿ term``, what the SHA2C
    critic trains on); ``"rl"`` a positive, bounded reward for PPO and other model-free
    learners (SPEC.md 7.2). ``info["diff_reward"]`` (−loss) is the same for both.
    """

    preset: str = "default"  # "default" | "rl"
    loss_weights: Mapping[str, float] | None = None  # loss term name -> weight (None: the task's)

    def __post_init__(self) -> None:
        check_field_types(self)
        check_choice(self, "preset", ("default", "rl"))
        check_weights(self, "loss_weights")  # term names are checked by the task


@dataclass(frozen=True)
class EnvConfig:
    """Options shared by every task (SPEC.md section 8, constructor kwargs).

    Options of one concern are sub-configs (``imu``, ``rewards``, and per dynamics model
    ``point_mass``, ``quad``, ``simple_quad``; a task adds its sensors, scene, ...): a
    dict merges onto the sub-config's defaults (``imu={"noise": False}``), an instance is taken
    as it is, and their keys are named by their path in errors (``imu.noise``).

    Dynamics options (``integrator`` ... ``simple_quad``) are documented on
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
    # The options of one dynamics model (set for another model, they raise):
    point_mass: PointMassOptions = PointMassOptions()  # pmc, pmd: action frame, yaw alignment
    quad: QuadrotorOptions = QuadrotorOptions()  # controller params, rotor limits, motor lag
    simple_quad: SimpleQuadrotorOptions = SimpleQuadrotorOptions()  # drag, body-rate lag
    obs_frame: str = "local"  # "local" (yaw frame) | "world"
    rewards: RewardConfig = RewardConfig()  # reward preset, loss weights
    last_action_in_obs: bool = False  # append the last normalized action to the observation
    obs_with_grad: bool = False  # returned obs carry the graph to earlier actions
    clip_actions: bool = True  # clamp normalized actions to [-1, 1]
    check_actions: bool = True  # reject non-finite actions (one host sync per step)
    autoreset: bool = True  # same-step autoreset; False: caller resets with reset_mask
    compile: bool = False  # torch.compile the step core
    max_episode_steps: int | None = None  # None: the task's max_time / dt
    # IMU (SPEC.md 5.6; simulated only when the observation reads it, see tasks/with_imu.py)
    imu_in_obs: bool = False  # append [acc (3), gyro (3)] to the (state) observation
    imu: ImuConfig = ImuConfig()  # noise, bias walk, mounting error (sensors/imu.py)

    def __post_init__(self) -> None:
        merge_sub_configs(self)  # sub-config dicts onto their defaults, first: types below
        check_field_types(self)
        check_flags(self)
        check_int(self, "num_envs", 1)
        check_int(self, "n_substeps", 1)
        check_choice(self, "dynamics", DYNAMICS_NAMES)
        check_choice(self, "dynamics_preset", PRESET_NAMES)
        check_choice(self, "integrator", ("rk4", "euler"))
        check_choice(self, "obs_frame", ("local", "world"))
        check_positive(self, "dt")
        if self.alpha is not None and not (math.isfinite(self.alpha) and self.alpha >= 0):
            raise ValueError(
                f"alpha must be a finite number >= 0 (0 disables decay), got {self.alpha!r}"
            )
        if self.max_episode_steps is not None:
            check_int(self, "max_episode_steps", 1)
        else:
            check_time_limit(self)
        object.__setattr__(self, "seed", validate_seed(self.seed))  # the one seed rule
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
