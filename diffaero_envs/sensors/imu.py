"""IMU (SPEC.md 5.6): accelerometer and gyroscope with noise, bias walk and mounting rotation.

``acc = R_mᵀ f_b + b_a + n_a``, ``gyro = R_mᵀ ω + b_g + n_g`` with ``f_b = Rᵀ (a_total − g_vec)``
(hover reads ``(0, 0, 9.81)``), the biases walking ``b ← b + σ_bw sqrt(dt) ξ`` every step and the
white noise ``n = σ_n / sqrt(dt) ξ``. Point masses have no body rates: their gyroscope reads the
finite-difference rate ``Log(q_tᶜ ⊗ q_{t+1}) / dt`` (SPEC.md 3.4), and a ``pmd`` drone's
accelerometer uses the finite-difference acceleration ``(v' − v)/dt`` (its ``a_total`` counts
drag twice, SPEC.md 3.3). Biases start at zero in every episode. Every function is pure; the
random draws come in as arguments (drawn eagerly from the env's generator).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from diffaero_envs.config import check_field_types
from diffaero_envs.dynamics.base import GRAVITY
from diffaero_envs.math.rotations import (
    quat_conj,
    quat_log,
    quat_mul,
    quat_rotate_inverse,
    stack_last,
)
from diffaero_envs.scene.obstacles import rotation_zyx

ACC_BOUND = 1e3  # finite observation bound of the accelerometer [m/s²]
GYRO_BOUND = 1e2  # finite observation bound of the gyroscope [rad/s]


@dataclass(frozen=True)
class ImuConfig:
    """IMU options (the ``imu`` sub-config of every task config; defaults are the original's)."""

    noise: bool = True  # white measurement noise
    bias_walk: bool = True  # bias random walk
    acc_noise_std: float = 0.15691  # σ_n of the accelerometer [m/s² √s]
    acc_bias_walk_std: float = 0.13565  # σ_bw of the accelerometer [m/s² / √s]
    gyro_noise_std: float = 0.024435  # σ_n of the gyroscope [rad/s √s]
    gyro_bias_walk_std: float = 1.4353e-3  # σ_bw of the gyroscope [rad/s / √s]
    mount_error_deg: float = 2.0  # roll, pitch, yaw mounting errors ~ U[±this] per episode

    def __post_init__(self) -> None:
        check_field_types(self)
        for name in (
            "acc_noise_std",
            "acc_bias_walk_std",
            "gyro_noise_std",
            "gyro_bias_walk_std",
            "mount_error_deg",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f"{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")

    @property
    def draws_per_step(self) -> int:
        """Standard normals per agent and step: 6 for the noise, 6 for the bias walk."""
        return 6 * int(self.noise) + 6 * int(self.bias_walk)


@dataclass(frozen=True)
class ImuState:
    """Per-episode IMU state, every field ``[N, A, ...]`` (``noise`` None without noise)."""

    acc_bias: Tensor  # [N, A, 3] m/s², sensor frame
    gyro_bias: Tensor  # [N, A, 3] rad/s, sensor frame
    mount: Tensor  # [N, A, 3, 3] R_m (sensor -> body), ZYX mounting error
    reading: Tensor  # [N, A, 6] the last measurement: acc (m/s²), gyro (rad/s)
    noise: Tensor | None  # [N, A, draws_per_step] standard normals of the coming step


def initial_imu_state(cfg: ImuConfig, u: Tensor, randomize: bool) -> ImuState:
    """Fresh IMU of a drone at rest and level (hover reading ``R_mᵀ (0, 0, g)``).

    ``u`` are uniforms ``[3, N, A]`` for the mounting error (ignored without ``randomize``).
    """
    spread = math.radians(cfg.mount_error_deg) if randomize else 0.0
    angles = [spread * (2.0 * u[k] - 1.0) for k in range(3)]
    mount = rotation_zyx(*angles)
    zeros = torch.zeros(*u.shape[1:], 3, dtype=u.dtype, device=u.device)
    acc = mount[..., 2, :] * GRAVITY  # R_mᵀ e3 g: the third row of R_m
    reading = torch.cat((acc, zeros), dim=-1)
    noise = None
    if cfg.draws_per_step:
        noise = torch.zeros(*u.shape[1:], cfg.draws_per_step, dtype=u.dtype, device=u.device)
    return ImuState(zeros, zeros.clone(), mount, reading, noise)


def body_rate(prev_state: Any, state: Any, dt: float) -> Tensor:
    """Body rates ``[N, A, 3]``: the model's ω, or the finite difference of the attitude."""
    if state.body_rate is not None:
        return state.body_rate
    rel = quat_mul(quat_conj(prev_state.quat.detach()), state.quat.detach())
    return quat_log(rel) / dt  # quat_log standardizes to w >= 0 first (SPEC.md 3.4)


def imu_step(
    cfg: ImuConfig,
    imu: ImuState,
    prev_state: Any,
    state: Any,
    dt: float,
    finite_diff_acc: bool,
) -> ImuState:
    """One IMU step at the post-step state: bias walk, then the measurement with noise."""
    acc_w = (state.velocity - prev_state.velocity) / dt if finite_diff_acc else state.acc_total
    ax, ay, az = acc_w.unbind(-1)
    specific = quat_rotate_inverse(state.quat, stack_last((ax, ay, az + GRAVITY)))
    omega = body_rate(prev_state, state, dt)
    mt = imu.mount.transpose(-1, -2)
    acc = (mt @ specific.unsqueeze(-1)).squeeze(-1)
    gyro = (mt @ omega.unsqueeze(-1)).squeeze(-1)
    acc_bias, gyro_bias = imu.acc_bias, imu.gyro_bias
    k = 0
    if cfg.bias_walk:
        xi = imu.noise
        acc_bias = acc_bias + (cfg.acc_bias_walk_std * math.sqrt(dt)) * xi[..., 0:3]
        gyro_bias = gyro_bias + (cfg.gyro_bias_walk_std * math.sqrt(dt)) * xi[..., 3:6]
        k = 6
    acc = acc + acc_bias
    gyro = gyro + gyro_bias
    if cfg.noise:
        xi = imu.noise
        acc = acc + (cfg.acc_noise_std / math.sqrt(dt)) * xi[..., k : k + 3]
        gyro = gyro + (cfg.gyro_noise_std / math.sqrt(dt)) * xi[..., k + 3 : k + 6]
    reading = torch.cat((acc, gyro), dim=-1)
    return ImuState(acc_bias, gyro_bias, imu.mount, reading, imu.noise)


def imu_bounds() -> tuple[list[float], list[float]]:
    """Finite observation bounds of ``[acc (3), gyro (3)]``."""
    high = [ACC_BOUND] * 3 + [GYRO_BOUND] * 3
    return [-h for h in high], high
