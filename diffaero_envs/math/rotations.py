"""Batched, differentiable rotations (SPEC.md section 2.1).

Conventions: quaternions are scalar-first ``(w, x, y, z)`` with the Hamilton product and rotate
body -> world (``x_w = R(q) x_b``); Euler angles are ZYX intrinsic, ordered (roll, pitch, yaw).
Every function takes tensors of shape ``[..., 3]`` / ``[..., 4]`` / ``[..., 3, 3]``.

Layout note: the simulation core stores vectors component-major (``soa_*`` helpers below), so a
field of logical shape ``[N, A, 3]`` is a view of a ``[3, N, A]`` buffer. Component slices
``x[..., k]`` are then contiguous and per-component arithmetic runs at full speed on the CPU
(contiguous vector loads instead of stride-3 ones). All functions here are written with
component unbinding and ``stack_last``, so they keep that layout and also work on ordinary
contiguous tensors.
"""

from __future__ import annotations

import torch
from torch import Tensor

SMALL_ANGLE = 1e-6


def stack_last(components: list[Tensor] | tuple[Tensor, ...]) -> Tensor:
    """Stack tensors along a new last axis, stored component-major (see the module note)."""
    return torch.stack(tuple(components), dim=0).movedim(0, -1)


def soa_zeros(shape: tuple[int, ...], k: int, **kwargs) -> Tensor:
    """Zeros of logical shape ``[*shape, k]`` stored component-major."""
    return torch.zeros((k, *shape), **kwargs).movedim(0, -1)


def dot(a: Tensor, b: Tensor) -> Tensor:
    """Dot product over the last axis of two 3-vectors (no keepdim)."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return ax * bx + ay * by + az * bz


def norm(a: Tensor) -> Tensor:
    """Euclidean norm over the last axis of 3-vectors (no keepdim)."""
    return dot(a, a).sqrt()


def cross(a: Tensor, b: Tensor) -> Tensor:
    """Cross product ``a x b`` of 3-vectors."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return stack_last((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx))


def quat_mul(p: Tensor, q: Tensor) -> Tensor:
    """Hamilton product ``p ⊗ q`` of scalar-first quaternions."""
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return stack_last(
        (
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        )
    )


def quat_mul_pure(q: Tensor, w: Tensor) -> Tensor:
    """``q ⊗ (0, w)`` for a quaternion q and a 3-vector w (quaternion kinematics)."""
    qw, qx, qy, qz = q.unbind(-1)
    wx, wy, wz = w.unbind(-1)
    return stack_last(
        (
            -qx * wx - qy * wy - qz * wz,
            qw * wx + qy * wz - qz * wy,
            qw * wy - qx * wz + qz * wx,
            qw * wz + qx * wy - qy * wx,
        )
    )


def quat_conj(q: Tensor) -> Tensor:
    """Conjugate ``(w, -x, -y, -z)``."""
    w, x, y, z = q.unbind(-1)
    return stack_last((w, -x, -y, -z))


def quat_normalize(q: Tensor) -> Tensor:
    """Unit quaternion ``q / ‖q‖``."""
    w, x, y, z = q.unbind(-1)
    inv = torch.rsqrt(w * w + x * x + y * y + z * z)
    return q * inv.unsqueeze(-1)


def quat_standardize(q: Tensor) -> Tensor:
    """Flip the sign of q where ``w < 0`` so that ``w >= 0`` (same rotation)."""
    sign = torch.where(q[..., 0] < 0, -1.0, 1.0).to(q.dtype)
    return q * sign.unsqueeze(-1)


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate v by unit quaternion q: ``R(q) v`` (body -> world)."""
    w, x, y, z = q.unbind(-1)
    vx, vy, vz = v.unbind(-1)
    # t = 2 q_v x v ; v' = v + w t + q_v x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return stack_last(
        (
            vx + w * tx + (y * tz - z * ty),
            vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx),
        )
    )


def quat_rotate_inverse(q: Tensor, v: Tensor) -> Tensor:
    """Rotate v by the inverse of unit quaternion q: ``R(q)ᵀ v`` (world -> body)."""
    return quat_rotate(quat_conj(q), v)


def quat_body_z(q: Tensor) -> Tensor:
    """Third column of ``R(q)``: the body z axis in the world frame, ``R(q) e3``."""
    w, x, y, z = q.unbind(-1)
    return stack_last((2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)))


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrix ``R(q)`` of a unit quaternion, shape ``[..., 3, 3]``."""
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).unflatten(-1, (3, 3))


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method, branch by largest term)."""
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    candidates = torch.stack(
        (
            torch.stack((1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01), -1),
            torch.stack((m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20), -1),
            torch.stack((m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21), -1),
            torch.stack((m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22), -1),
        ),
        dim=-2,
    )
    diag = torch.stack((m00 + m11 + m22, m00, m11, m22), -1)
    best = diag.argmax(-1, keepdim=True).unsqueeze(-1).expand(*diag.shape[:-1], 1, 4)
    q = torch.gather(candidates, -2, best).squeeze(-2)
    return quat_standardize(quat_normalize(q))


def quat_exp(theta: Tensor) -> Tensor:
    """Exponential map of a rotation vector: ``(cos(|θ|/2), sin(|θ|/2) θ/|θ|)``.

    Below ``|θ| = 1e-6`` the Taylor form is used; the exact branch sees the norm clamped to
    ``>= 1e-6`` so that neither branch produces a 0/0 in the backward pass.
    """
    tx, ty, tz = theta.unbind(-1)
    sq = tx * tx + ty * ty + tz * tz
    angle = sq.clamp_min(SMALL_ANGLE**2).sqrt()
    small = sq < SMALL_ANGLE**2
    w = torch.where(small, 1.0 - sq / 8.0, torch.cos(angle / 2))
    scale = torch.where(small, 0.5 * (1.0 - sq / 24.0), torch.sin(angle / 2) / angle)
    return stack_last((w, tx * scale, ty * scale, tz * scale))


def quat_log(q: Tensor) -> Tensor:
    """Rotation vector of a unit quaternion (inverse of :func:`quat_exp`, w >= 0 branch)."""
    q = quat_standardize(q)
    w, x, y, z = q.unbind(-1)
    sq = x * x + y * y + z * z
    vnorm = sq.clamp_min(SMALL_ANGLE**2).sqrt()
    small = sq < SMALL_ANGLE**2
    scale = torch.where(small, 2.0 / w.clamp_min(SMALL_ANGLE), 2.0 * torch.atan2(vnorm, w) / vnorm)
    return stack_last((x * scale, y * scale, z * scale))


def quat_yaw(q: Tensor) -> Tensor:
    """ZYX yaw ``ψ = atan2(2(wz + xy), 1 − 2(y² + z²))``."""
    w, x, y, z = q.unbind(-1)
    return torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_yaw_cos_sin(q: Tensor) -> tuple[Tensor, Tensor]:
    """``(cos ψ, sin ψ)`` of the ZYX yaw without evaluating ``atan2`` (yaw 0 when undefined)."""
    w, x, y, z = q.unbind(-1)
    num = 2.0 * (w * z + x * y)
    den = 1.0 - 2.0 * (y * y + z * z)
    sq = num * num + den * den
    inv = torch.rsqrt(sq.clamp_min(1e-30))
    undefined = sq < 1e-30
    return (den * inv).masked_fill(undefined, 1.0), (num * inv).masked_fill(undefined, 0.0)


def rotate_z_cs(cos: Tensor, sin: Tensor, v: Tensor) -> Tensor:
    """``RotZ(ψ) v`` given ``cos ψ`` and ``sin ψ`` (pass ``-sin`` for ``RotZ(ψ)ᵀ v``)."""
    vx, vy, vz = v.unbind(-1)
    return stack_last((cos * vx - sin * vy, sin * vx + cos * vy, vz))


def quat_to_euler_zyx(q: Tensor) -> Tensor:
    """(roll, pitch, yaw) of the ZYX decomposition ``R = Rz(ψ) Ry(θ) Rx(φ)``.

    The pitch argument of ``asin`` is clamped to ``±(1 − 1e-6)`` so the gradient stays finite.
    """
    w, x, y, z = q.unbind(-1)
    roll = torch.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = torch.asin((2.0 * (w * y - z * x)).clamp(-1.0 + 1e-6, 1.0 - 1e-6))
    yaw = torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return stack_last((roll, pitch, yaw))


def quat_from_euler_zyx(rpy: Tensor) -> Tensor:
    """Quaternion of ZYX Euler angles ``(roll, pitch, yaw)``: ``q = q_z(ψ) ⊗ q_y(θ) ⊗ q_x(φ)``."""
    roll, pitch, yaw = (rpy * 0.5).unbind(-1)
    cr, sr = torch.cos(roll), torch.sin(roll)
    cp, sp = torch.cos(pitch), torch.sin(pitch)
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    return stack_last(
        (
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        )
    )


def quat_from_yaw(yaw: Tensor) -> Tensor:
    """Pure-yaw quaternion ``(cos ψ/2, 0, 0, sin ψ/2)``."""
    zero = torch.zeros_like(yaw)
    return stack_last((torch.cos(yaw / 2), zero, zero, torch.sin(yaw / 2)))


def rotmat_z(yaw: Tensor) -> Tensor:
    """``RotZ(ψ)`` as ``[..., 3, 3]``."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack((c, -s, zero, s, c, zero, zero, zero, one), dim=-1).unflatten(-1, (3, 3))


def yaw_frame(q: Tensor) -> Tensor:
    """The local (yaw-only) frame ``Rz = RotZ(ψ(q))`` of an attitude, ``[..., 3, 3]``."""
    return rotmat_z(quat_yaw(q))


def rotate_z(yaw: Tensor, v: Tensor) -> Tensor:
    """``RotZ(ψ) v`` without building the matrix."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    vx, vy, vz = v.unbind(-1)
    return stack_last((c * vx - s * vy, s * vx + c * vy, vz))


def world_to_local(q: Tensor, v: Tensor) -> Tensor:
    """``Rzᵀ v``: a world vector in the yaw-only frame of attitude q."""
    c, s = quat_yaw_cos_sin(q)
    return rotate_z_cs(c, -s, v)


def local_to_world(q: Tensor, v: Tensor) -> Tensor:
    """``Rz v``: a yaw-frame vector of attitude q expressed in the world frame."""
    c, s = quat_yaw_cos_sin(q)
    return rotate_z_cs(c, s, v)
