"""Unit tests for ``diffaero_envs.math.rotations`` (SPEC.md §2.1 and §12 item 7).

All checks run in float64. Reference values are built independently of the module under test
(elementary rotation matrices, a matrix form of the Hamilton product, Rodrigues' formula), so a
wrong sign or transposition in the module shows up as a failure here.
"""

from __future__ import annotations

import math

import pytest
import torch

from diffaero_envs.math import rotations as rot

DT = torch.float64
TOL = {"rtol": 0.0, "atol": 1e-12}
N, A = 7, 3


# --------------------------------------------------------------------------------------------
# Independent references
# --------------------------------------------------------------------------------------------


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


def rand_quat(*shape: int, gen: torch.Generator) -> torch.Tensor:
    q = torch.randn(*shape, 4, dtype=DT, generator=gen)
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def rand_vec(*shape: int, gen: torch.Generator, k: int = 3) -> torch.Tensor:
    return torch.randn(*shape, k, dtype=DT, generator=gen)


def t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=DT)


def RotX(a: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    return torch.stack((o, z, z, z, c, -s, z, s, c), -1).reshape(*a.shape, 3, 3)


def RotY(a: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    return torch.stack((c, z, s, z, o, z, -s, z, c), -1).reshape(*a.shape, 3, 3)


def RotZ(a: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    return torch.stack((c, -s, z, s, c, z, z, z, o), -1).reshape(*a.shape, 3, 3)


def ref_quat_mul(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product as ``L(p) q`` with the left-multiplication matrix of p."""
    w, x, y, z = p.unbind(-1)
    L = torch.stack(
        (
            torch.stack((w, -x, -y, -z), -1),
            torch.stack((x, w, -z, y), -1),
            torch.stack((y, z, w, -x), -1),
            torch.stack((z, -y, x, w), -1),
        ),
        -2,
    )
    return (L @ q.unsqueeze(-1)).squeeze(-1)


def ref_rotmat(q: torch.Tensor) -> torch.Tensor:
    """``R(q)`` whose column i is the vector part of ``q ⊗ (0, e_i) ⊗ q*`` (reference product)."""
    qc = q * t(1.0, -1.0, -1.0, -1.0)
    cols = []
    for i in range(3):
        e = torch.zeros(*q.shape[:-1], 4, dtype=DT)
        e[..., i + 1] = 1.0
        cols.append(ref_quat_mul(ref_quat_mul(q, e), qc)[..., 1:])
    return torch.stack(cols, -1)


def rodrigues(theta: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of a rotation vector (θ ≠ 0)."""
    angle = torch.linalg.vector_norm(theta, dim=-1)
    u = theta / angle.unsqueeze(-1)
    ux, uy, uz = u.unbind(-1)
    zero = torch.zeros_like(ux)
    K = torch.stack((zero, -uz, uy, uz, zero, -ux, -uy, ux, zero), -1).reshape(*u.shape[:-1], 3, 3)
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=DT).expand_as(K)
    return eye + s * K + (1 - c) * (K @ K)


def matvec(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (R @ v.unsqueeze(-1)).squeeze(-1)


def same_rotation(p: torch.Tensor, q: torch.Tensor) -> None:
    """Assert p and q are equal up to sign (the same rotation)."""
    torch.testing.assert_close(rot.quat_standardize(p), rot.quat_standardize(q), **TOL)


def to_soa(x: torch.Tensor, k_dims: int = 1) -> torch.Tensor:
    """Copy of x stored component-major over its last ``k_dims`` axes (same values)."""
    nd = x.dim()
    last = list(range(nd - k_dims, nd))
    lead = list(range(nd - k_dims))
    y = x.permute(*last, *lead).contiguous()
    inv = [0] * nd
    for i, d in enumerate(last + lead):
        inv[d] = i
    return y.permute(*inv)


E1, E2, E3 = t(1.0, 0.0, 0.0), t(0.0, 1.0, 0.0), t(0.0, 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# Vector helpers
# --------------------------------------------------------------------------------------------


def test_cross_dot_norm_match_torch_linalg(gen):
    a, b = rand_vec(N, A, gen=gen), rand_vec(N, A, gen=gen)
    torch.testing.assert_close(rot.cross(a, b), torch.linalg.cross(a, b), **TOL)
    torch.testing.assert_close(rot.dot(a, b), torch.linalg.vecdot(a, b), **TOL)
    torch.testing.assert_close(rot.norm(a), torch.linalg.vector_norm(a, dim=-1), **TOL)
    assert rot.dot(a, b).shape == (N, A)
    assert rot.norm(a).shape == (N, A)
    # right-handed: e1 x e2 = e3 (not -e3)
    torch.testing.assert_close(rot.cross(E1, E2), E3, **TOL)


def test_stack_last_and_soa_zeros_are_component_major():
    parts = [torch.full((N, A), float(k), dtype=DT) for k in range(4)]
    s = rot.stack_last(parts)
    assert s.shape == (N, A, 4)
    assert s.movedim(-1, 0).is_contiguous()
    for k in range(4):
        assert s[..., k].is_contiguous()
        assert torch.equal(s[..., k], parts[k])
    z = rot.soa_zeros((N, A), 3, dtype=DT)
    assert z.shape == (N, A, 3) and z.dtype == DT
    assert z.movedim(-1, 0).is_contiguous()
    assert torch.count_nonzero(z) == 0


# --------------------------------------------------------------------------------------------
# Hamilton product, conjugate, normalization
# --------------------------------------------------------------------------------------------

ONE, I, J, K = t(1, 0, 0, 0), t(0, 1, 0, 0), t(0, 0, 1, 0), t(0, 0, 0, 1)


@pytest.mark.parametrize(
    ("p", "q", "expected"),
    [
        (I, J, K),
        (J, K, I),
        (K, I, J),
        (J, I, -K),
        (K, J, -I),
        (I, K, -J),
        (I, I, -ONE),
        (J, J, -ONE),
        (K, K, -ONE),
        (ONE, I, I),
        (J, ONE, J),
    ],
)
def test_hamilton_product_basis(p, q, expected):
    torch.testing.assert_close(rot.quat_mul(p, q), expected, **TOL)


def test_hamilton_product_known_value():
    # (1 + 2i + 3j + 4k)(5 + 6i + 7j + 8k) = -60 + 12i + 30j + 24k
    p, q = t(1, 2, 3, 4), t(5, 6, 7, 8)
    torch.testing.assert_close(rot.quat_mul(p, q), t(-60, 12, 30, 24), **TOL)
    # and it does not commute: (5 + 6i + 7j + 8k)(1 + 2i + 3j + 4k) = -60 + 20i + 14j + 32k
    torch.testing.assert_close(rot.quat_mul(q, p), t(-60, 20, 14, 32), **TOL)


def test_hamilton_product_matches_reference_and_is_associative(gen):
    p, q, r = (rand_quat(N, A, gen=gen) for _ in range(3))
    torch.testing.assert_close(rot.quat_mul(p, q), ref_quat_mul(p, q), **TOL)
    lhs = rot.quat_mul(rot.quat_mul(p, q), r)
    rhs = rot.quat_mul(p, rot.quat_mul(q, r))
    torch.testing.assert_close(lhs, rhs, **TOL)
    # the product of unit quaternions is a unit quaternion
    torch.testing.assert_close(
        torch.linalg.vector_norm(lhs, dim=-1), torch.ones(N, A, dtype=DT), **TOL
    )
    # composition: R(p ⊗ q) = R(p) R(q)
    torch.testing.assert_close(
        rot.quat_to_rotmat(rot.quat_mul(p, q)), rot.quat_to_rotmat(p) @ rot.quat_to_rotmat(q), **TOL
    )


def test_conjugate_is_inverse(gen):
    q = rand_quat(N, A, gen=gen)
    qc = rot.quat_conj(q)
    torch.testing.assert_close(qc, q * t(1, -1, -1, -1), **TOL)
    ident = ONE.expand(N, A, 4)
    torch.testing.assert_close(rot.quat_mul(q, qc), ident, **TOL)
    torch.testing.assert_close(rot.quat_mul(qc, q), ident, **TOL)


def test_quat_mul_pure_equals_product_with_pure_quaternion(gen):
    q = rand_quat(N, A, gen=gen)
    w = rand_vec(N, A, gen=gen)
    pure = torch.cat((torch.zeros(N, A, 1, dtype=DT), w), -1)
    torch.testing.assert_close(rot.quat_mul_pure(q, w), rot.quat_mul(q, pure), **TOL)
    torch.testing.assert_close(rot.quat_mul_pure(q, w), ref_quat_mul(q, pure), **TOL)


def test_normalize_and_standardize(gen):
    raw = torch.randn(N, A, 4, dtype=DT, generator=gen) * 3.0
    qn = rot.quat_normalize(raw)
    torch.testing.assert_close(qn, raw / torch.linalg.vector_norm(raw, dim=-1, keepdim=True), **TOL)
    qs = rot.quat_standardize(qn)
    assert bool((qs[..., 0] >= 0).all())
    assert bool((qn[..., 0] < 0).any()), "test data should contain w < 0"
    # each row either unchanged or negated, and the rotation is the same
    sign = torch.where(qn[..., :1] < 0, -1.0, 1.0).to(DT)
    torch.testing.assert_close(qs, qn * sign, **TOL)
    torch.testing.assert_close(rot.quat_to_rotmat(qs), rot.quat_to_rotmat(qn), **TOL)
    assert qs.dtype == DT


# --------------------------------------------------------------------------------------------
# Rotation of vectors, rotation matrices
# --------------------------------------------------------------------------------------------


def test_rotation_direction_body_to_world():
    # q = rotation of +90° about world z: the body x axis points along world +y
    s = math.sqrt(0.5)
    q = t(s, 0, 0, s)
    torch.testing.assert_close(rot.quat_rotate(q, E1), E2, **TOL)
    torch.testing.assert_close(rot.quat_rotate_inverse(q, E2), E1, **TOL)
    R = rot.quat_to_rotmat(q)
    torch.testing.assert_close(R, t(0, -1, 0, 1, 0, 0, 0, 0, 1).reshape(3, 3), **TOL)


def test_quat_to_rotmat_matches_reference_and_is_rotation(gen):
    q = rand_quat(N, A, gen=gen)
    R = rot.quat_to_rotmat(q)
    assert R.shape == (N, A, 3, 3)
    torch.testing.assert_close(R, ref_rotmat(q), **TOL)
    eye = torch.eye(3, dtype=DT).expand(N, A, 3, 3)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, **TOL)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, **TOL)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(N, A, dtype=DT), **TOL)


def test_quat_rotate_and_inverse_match_rotmat(gen):
    q = rand_quat(N, A, gen=gen)
    v = rand_vec(N, A, gen=gen)
    R = rot.quat_to_rotmat(q)
    torch.testing.assert_close(rot.quat_rotate(q, v), matvec(R, v), **TOL)
    torch.testing.assert_close(rot.quat_rotate_inverse(q, v), matvec(R.transpose(-1, -2), v), **TOL)
    torch.testing.assert_close(rot.quat_rotate_inverse(q, rot.quat_rotate(q, v)), v, **TOL)


def test_quat_body_z_is_third_column(gen):
    q = rand_quat(N, A, gen=gen)
    R = rot.quat_to_rotmat(q)
    torch.testing.assert_close(rot.quat_body_z(q), R[..., :, 2], **TOL)
    torch.testing.assert_close(rot.quat_body_z(q), rot.quat_rotate(q, E3.expand(N, A, 3)), **TOL)


def test_rotmat_to_quat_round_trip(gen):
    q = rand_quat(N, A, gen=gen)
    out = rot.rotmat_to_quat(rot.quat_to_rotmat(q))
    torch.testing.assert_close(out, rot.quat_standardize(q), **TOL)
    assert bool((out[..., 0] >= 0).all())


@pytest.mark.parametrize(
    "q",
    [
        (1.0, 0.0, 0.0, 0.0),  # identity (trace branch)
        (0.0, 1.0, 0.0, 0.0),  # 180° about x (x branch)
        (0.0, 0.0, 1.0, 0.0),  # 180° about y (y branch)
        (0.0, 0.0, 0.0, 1.0),  # 180° about z (z branch)
        (0.1, 0.9, -0.3, 0.2),
        (0.1, -0.2, 0.95, 0.1),
        (0.05, 0.2, -0.1, -0.97),
        (-0.3, 0.5, 0.6, -0.5),
    ],
)
def test_rotmat_to_quat_every_branch(q):
    q = torch.tensor(q, dtype=DT)
    q = q / torch.linalg.vector_norm(q)
    out = rot.rotmat_to_quat(rot.quat_to_rotmat(q))
    torch.testing.assert_close(rot.quat_to_rotmat(out), rot.quat_to_rotmat(q), **TOL)
    if q[0] != 0:
        torch.testing.assert_close(out, rot.quat_standardize(q), **TOL)


# --------------------------------------------------------------------------------------------
# Euler angles (ZYX intrinsic, rpy ordering)
# --------------------------------------------------------------------------------------------


def rand_rpy(*shape: int, gen: torch.Generator, max_pitch: float = 1.4) -> torch.Tensor:
    u = torch.rand(*shape, 3, dtype=DT, generator=gen) * 2 - 1
    return u * t(math.pi * 0.999, max_pitch, math.pi * 0.999)


def test_euler_rotmat_is_rz_ry_rx(gen):
    rpy = rand_rpy(N, A, gen=gen)
    roll, pitch, yaw = rpy.unbind(-1)
    q = rot.quat_from_euler_zyx(rpy)
    torch.testing.assert_close(
        torch.linalg.vector_norm(q, dim=-1), torch.ones(N, A, dtype=DT), **TOL
    )
    expected = RotZ(yaw) @ RotY(pitch) @ RotX(roll)
    torch.testing.assert_close(rot.quat_to_rotmat(q), expected, **TOL)
    # and as a product of elementary quaternions q_z ⊗ q_y ⊗ q_x
    zero = torch.zeros_like(roll)
    qx = rot.quat_from_euler_zyx(torch.stack((roll, zero, zero), -1))
    qy = rot.quat_from_euler_zyx(torch.stack((zero, pitch, zero), -1))
    qz = rot.quat_from_euler_zyx(torch.stack((zero, zero, yaw), -1))
    torch.testing.assert_close(qz, rot.quat_from_yaw(yaw), **TOL)
    torch.testing.assert_close(rot.quat_mul(rot.quat_mul(qz, qy), qx), q, **TOL)


def test_euler_round_trip(gen):
    rpy = rand_rpy(N, A, gen=gen)
    q = rot.quat_from_euler_zyx(rpy)
    torch.testing.assert_close(rot.quat_to_euler_zyx(q), rpy, **TOL)
    torch.testing.assert_close(rot.quat_yaw(q), rpy[..., 2], **TOL)
    # any unit quaternion (away from gimbal lock) survives q -> rpy -> q up to sign
    q = rand_quat(64, gen=gen)
    q = q[(2 * (q[:, 0] * q[:, 2] - q[:, 3] * q[:, 1])).abs() < 0.999]
    e = rot.quat_to_euler_zyx(q)
    assert bool((e[:, 1].abs() <= math.pi / 2).all())
    same_rotation(rot.quat_from_euler_zyx(e), q)


def test_positive_pitch_tilts_nose_down():
    for theta in (0.3, 1.0, -0.7):
        expected = t(math.cos(theta), 0.0, -math.sin(theta))
        torch.testing.assert_close(matvec(RotY(torch.tensor(theta, dtype=DT)), E1), expected, **TOL)
        q = rot.quat_from_euler_zyx(t(0.0, theta, 0.0))
        torch.testing.assert_close(rot.quat_rotate(q, E1), expected, **TOL)
        torch.testing.assert_close(rot.quat_to_euler_zyx(q), t(0.0, theta, 0.0), **TOL)


def test_positive_roll_and_yaw_directions():
    # positive roll about +x lifts the body y axis (left) towards +z
    q = rot.quat_from_euler_zyx(t(0.4, 0.0, 0.0))
    torch.testing.assert_close(rot.quat_rotate(q, E2), t(0.0, math.cos(0.4), math.sin(0.4)), **TOL)
    # positive yaw turns the nose towards +y (left)
    q = rot.quat_from_euler_zyx(t(0.0, 0.0, 0.4))
    torch.testing.assert_close(rot.quat_rotate(q, E1), t(math.cos(0.4), math.sin(0.4), 0.0), **TOL)


def test_euler_pitch_gradient_finite_at_gimbal_lock():
    q = rot.quat_from_euler_zyx(t(0.0, math.pi / 2, 0.0)).requires_grad_(True)
    pitch = rot.quat_to_euler_zyx(q)[..., 1]
    assert abs(pitch.item() - math.asin(1 - 1e-6)) < 1e-9  # clamped
    (g,) = torch.autograd.grad(pitch, q)
    assert bool(torch.isfinite(g).all())


# --------------------------------------------------------------------------------------------
# Yaw-only (local) frame — SPEC.md §12 item 7
# --------------------------------------------------------------------------------------------


def test_yaw_frame_is_rotation_about_z(gen):
    q = rand_quat(N, A, gen=gen)
    Rz = rot.yaw_frame(q)
    assert Rz.shape == (N, A, 3, 3)
    eye = torch.eye(3, dtype=DT).expand(N, A, 3, 3)
    torch.testing.assert_close(Rz.transpose(-1, -2) @ Rz, eye, **TOL)
    torch.testing.assert_close(torch.linalg.det(Rz), torch.ones(N, A, dtype=DT), **TOL)
    torch.testing.assert_close(matvec(Rz, E3.expand(N, A, 3)), E3.expand(N, A, 3), **TOL)
    torch.testing.assert_close(Rz, RotZ(rot.quat_yaw(q)), **TOL)
    torch.testing.assert_close(rot.rotmat_z(rot.quat_yaw(q)), Rz, **TOL)


def test_quat_yaw_formula(gen):
    q = rand_quat(N, A, gen=gen)
    w, x, y, z = q.unbind(-1)
    expected = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    torch.testing.assert_close(rot.quat_yaw(q), expected, **TOL)
    # yaw is the heading of the body x axis projected on the ground plane
    fwd = rot.quat_rotate(q, E1.expand(N, A, 3))
    torch.testing.assert_close(rot.quat_yaw(q), torch.atan2(fwd[..., 1], fwd[..., 0]), **TOL)


def test_world_local_round_trip(gen):
    q = rand_quat(N, A, gen=gen)
    x = rand_vec(N, A, gen=gen)
    Rz = rot.yaw_frame(q)
    local = rot.world_to_local(q, x)
    torch.testing.assert_close(local, matvec(Rz.transpose(-1, -2), x), **TOL)
    torch.testing.assert_close(rot.local_to_world(q, x), matvec(Rz, x), **TOL)
    torch.testing.assert_close(rot.world_to_local(q, rot.local_to_world(q, x)), x, **TOL)
    torch.testing.assert_close(rot.local_to_world(q, local), x, **TOL)
    yaw = rot.quat_yaw(q)
    torch.testing.assert_close(rot.rotate_z(yaw, x), matvec(RotZ(yaw), x), **TOL)


def test_pure_yaw_frame_equals_attitude(gen):
    yaw = (torch.rand(N, A, dtype=DT, generator=gen) * 2 - 1) * math.pi * 0.999
    q = rot.quat_from_yaw(yaw)
    torch.testing.assert_close(
        q, torch.stack((torch.cos(yaw / 2), 0 * yaw, 0 * yaw, torch.sin(yaw / 2)), -1), **TOL
    )
    torch.testing.assert_close(rot.yaw_frame(q), rot.quat_to_rotmat(q), **TOL)
    torch.testing.assert_close(rot.quat_yaw(q), yaw, **TOL)


def test_yaw_frame_removes_heading(gen):
    q = rand_quat(N, A, gen=gen)
    R = rot.quat_to_rotmat(q)
    Rz = rot.yaw_frame(q)
    tilt = Rz.transpose(-1, -2) @ R
    # the body x axis seen from the yaw frame has no lateral component
    torch.testing.assert_close(tilt[..., 1, 0], torch.zeros(N, A, dtype=DT), **TOL)
    roll, pitch, _ = rot.quat_to_euler_zyx(q).unbind(-1)
    torch.testing.assert_close(tilt, RotY(pitch) @ RotX(roll), **TOL)


# --------------------------------------------------------------------------------------------
# Exponential and logarithm maps
# --------------------------------------------------------------------------------------------


def test_quat_exp_known_values():
    s = math.sqrt(0.5)
    torch.testing.assert_close(rot.quat_exp(t(0, 0, math.pi / 2)), t(s, 0, 0, s), **TOL)
    torch.testing.assert_close(rot.quat_exp(t(math.pi, 0, 0)), t(0, 1, 0, 0), **TOL)
    torch.testing.assert_close(rot.quat_exp(t(0, 0, 0)), ONE, **TOL)
    # rotation of π/2 about z maps e1 to e2
    torch.testing.assert_close(rot.quat_rotate(rot.quat_exp(t(0, 0, math.pi / 2)), E1), E2, **TOL)
    torch.testing.assert_close(rot.quat_log(t(s, 0, 0, s)), t(0, 0, math.pi / 2), **TOL)


def test_quat_exp_is_axis_angle(gen):
    axis = rand_vec(N, A, gen=gen)
    axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
    angle = torch.rand(N, A, 1, dtype=DT, generator=gen) * 6.0 + 1e-3
    theta = axis * angle
    expected = torch.cat((torch.cos(angle / 2), torch.sin(angle / 2) * axis), -1)
    q = rot.quat_exp(theta)
    torch.testing.assert_close(q, expected, **TOL)
    torch.testing.assert_close(rot.quat_to_rotmat(q), rodrigues(theta), **TOL)
    torch.testing.assert_close(
        torch.linalg.vector_norm(q, dim=-1), torch.ones(N, A, dtype=DT), **TOL
    )


def test_exp_log_round_trip(gen):
    # |θ| < π: Log(Exp(θ)) = θ
    axis = rand_vec(N, A, gen=gen)
    axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
    angle = torch.rand(N, A, 1, dtype=DT, generator=gen) * (math.pi - 1e-3)
    theta = axis * angle
    torch.testing.assert_close(rot.quat_log(rot.quat_exp(theta)), theta, **TOL)
    # π < |θ| < 2π: the w >= 0 branch returns the equivalent shorter rotation
    big = axis * (angle * 0.9 + math.pi + 0.05)
    big_norm = torch.linalg.vector_norm(big, dim=-1, keepdim=True)
    torch.testing.assert_close(
        rot.quat_log(rot.quat_exp(big)), big - 2 * math.pi * big / big_norm, **TOL
    )
    # Exp(Log(q)) = standardized q for any unit q
    q = rand_quat(N, A, gen=gen)
    torch.testing.assert_close(rot.quat_exp(rot.quat_log(q)), rot.quat_standardize(q), **TOL)
    assert bool((torch.linalg.vector_norm(rot.quat_log(q), dim=-1) <= math.pi + 1e-12).all())


def test_quat_exp_small_angle_branch_is_continuous():
    direction = t(0.3, -0.5, 0.8)
    direction = direction / torch.linalg.vector_norm(direction)
    for mag in (1e-6 * (1 - 1e-9), 1e-6, 1e-6 * (1 + 1e-9), 5e-7, 2e-6, 1e-9):
        theta = direction * mag
        expected = torch.cat((t(math.cos(mag / 2)), math.sin(mag / 2) * direction))
        torch.testing.assert_close(rot.quat_exp(theta), expected, rtol=1e-12, atol=3e-16)
    # the inputs differ by 2e-15; a jump between the branches would be far larger
    below = rot.quat_exp(direction * (1e-6 * (1 - 1e-9)))
    above = rot.quat_exp(direction * (1e-6 * (1 + 1e-9)))
    torch.testing.assert_close(below, above, rtol=0.0, atol=1e-14)
    # and its Jacobian is continuous too
    jb = torch.autograd.functional.jacobian(rot.quat_exp, direction * (1e-6 * (1 - 1e-9)))
    ja = torch.autograd.functional.jacobian(rot.quat_exp, direction * (1e-6 * (1 + 1e-9)))
    torch.testing.assert_close(jb, ja, rtol=0.0, atol=1e-10)


def test_quat_log_small_branch_is_continuous():
    direction = t(-0.2, 0.9, 0.4)
    direction = direction / torch.linalg.vector_norm(direction)
    for mag in (1e-6 * (1 - 1e-9), 1e-6 * (1 + 1e-9)):
        half = mag / 2
        q = torch.cat((t(math.cos(half)), math.sin(half) * direction))
        torch.testing.assert_close(rot.quat_log(q), mag * direction, rtol=1e-12, atol=1e-20)


def test_quat_exp_gradient_finite_at_zero():
    theta = torch.zeros(N, A, 3, dtype=DT, requires_grad=True)
    q = rot.quat_exp(theta)
    torch.testing.assert_close(q, ONE.expand(N, A, 4), **TOL)
    (g,) = torch.autograd.grad(q.sum(), theta)
    assert not bool(torch.isnan(g).any())
    torch.testing.assert_close(g, torch.full((N, A, 3), 0.5, dtype=DT), **TOL)
    # full Jacobian at 0: dw/dθ = 0, d(x, y, z)/dθ = I/2
    jac = torch.autograd.functional.jacobian(rot.quat_exp, torch.zeros(3, dtype=DT))
    expected = torch.cat((torch.zeros(1, 3, dtype=DT), 0.5 * torch.eye(3, dtype=DT)))
    torch.testing.assert_close(jac, expected, **TOL)


def test_quat_log_gradient_finite_at_identity():
    q = ONE.clone().requires_grad_(True)
    v = rot.quat_log(q)
    torch.testing.assert_close(v, torch.zeros(3, dtype=DT), **TOL)
    jac = torch.autograd.functional.jacobian(rot.quat_log, ONE.clone())
    assert not bool(torch.isnan(jac).any())
    expected = torch.cat((torch.zeros(3, 1, dtype=DT), 2.0 * torch.eye(3, dtype=DT)), 1)
    torch.testing.assert_close(jac, expected, **TOL)


def test_exp_log_gradcheck(gen):
    theta = rand_vec(4, gen=gen).requires_grad_(True)
    assert torch.autograd.gradcheck(rot.quat_exp, (theta,))
    q = rand_quat(4, gen=gen)
    q = rot.quat_standardize(q).requires_grad_(True)
    assert torch.autograd.gradcheck(rot.quat_log, (q,))


# --------------------------------------------------------------------------------------------
# Layout (component-major vs contiguous) and batched shapes
# --------------------------------------------------------------------------------------------

# name -> (function, kinds of arguments, output trailing shape)
CASES = {
    "dot": (rot.dot, ("v", "v"), ()),
    "norm": (rot.norm, ("v",), ()),
    "cross": (rot.cross, ("v", "v"), (3,)),
    "quat_mul": (rot.quat_mul, ("q", "q"), (4,)),
    "quat_mul_pure": (rot.quat_mul_pure, ("q", "v"), (4,)),
    "quat_conj": (rot.quat_conj, ("q",), (4,)),
    "quat_normalize": (rot.quat_normalize, ("raw",), (4,)),
    "quat_standardize": (rot.quat_standardize, ("q",), (4,)),
    "quat_rotate": (rot.quat_rotate, ("q", "v"), (3,)),
    "quat_rotate_inverse": (rot.quat_rotate_inverse, ("q", "v"), (3,)),
    "quat_body_z": (rot.quat_body_z, ("q",), (3,)),
    "quat_to_rotmat": (rot.quat_to_rotmat, ("q",), (3, 3)),
    "rotmat_to_quat": (rot.rotmat_to_quat, ("R",), (4,)),
    "quat_exp": (rot.quat_exp, ("v",), (4,)),
    "quat_log": (rot.quat_log, ("q",), (3,)),
    "quat_yaw": (rot.quat_yaw, ("q",), ()),
    "quat_to_euler_zyx": (rot.quat_to_euler_zyx, ("q",), (3,)),
    "quat_from_euler_zyx": (rot.quat_from_euler_zyx, ("v",), (4,)),
    "quat_from_yaw": (rot.quat_from_yaw, ("s",), (4,)),
    "rotmat_z": (rot.rotmat_z, ("s",), (3, 3)),
    "yaw_frame": (rot.yaw_frame, ("q",), (3, 3)),
    "rotate_z": (rot.rotate_z, ("s", "v"), (3,)),
    "world_to_local": (rot.world_to_local, ("q", "v"), (3,)),
    "local_to_world": (rot.local_to_world, ("q", "v"), (3,)),
}


def make_arg(kind: str, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(contiguous, component-major) copies of one argument of shape [N, A, ...]."""
    if kind == "q":
        # built the way the simulation core builds it: a [4, N, A] buffer viewed as [N, A, 4]
        soa = torch.randn(4, N, A, dtype=DT, generator=gen).movedim(0, -1)
        soa = soa / torch.linalg.vector_norm(soa, dim=-1, keepdim=True)
        soa = rot.stack_last(soa.unbind(-1))
        return soa.contiguous(), soa
    if kind == "raw":
        soa = torch.randn(4, N, A, dtype=DT, generator=gen).movedim(0, -1)
        return soa.contiguous(), soa
    if kind == "v":
        soa = torch.randn(3, N, A, dtype=DT, generator=gen).movedim(0, -1)
        return soa.contiguous(), soa
    if kind == "s":
        s = torch.randn(N, A, dtype=DT, generator=gen)
        return s, s
    if kind == "R":
        R = rot.quat_to_rotmat(rand_quat(N, A, gen=gen))
        return R.contiguous(), to_soa(R, k_dims=2)
    raise AssertionError(kind)


@pytest.mark.parametrize("name", sorted(CASES))
def test_component_major_layout_gives_same_results(name, gen):
    fn, kinds, trailing = CASES[name]
    pairs = [make_arg(k, gen) for k in kinds]
    for kind, (c, s) in zip(kinds, pairs, strict=True):
        assert torch.equal(c, s)
        if kind in ("q", "raw", "v"):
            assert c.is_contiguous() and not s.is_contiguous()
            assert s.movedim(-1, 0).is_contiguous()
    out_c = fn(*(c for c, _ in pairs))
    out_s = fn(*(s for _, s in pairs))
    assert out_c.shape == out_s.shape == (N, A, *trailing)
    assert out_c.dtype == out_s.dtype == DT
    # the same arithmetic; only vectorised vs strided kernels may differ in the last ulp
    torch.testing.assert_close(out_s, out_c, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("name", sorted(CASES))
def test_batched_shapes_preserved(name, gen):
    fn, kinds, trailing = CASES[name]
    for batch in ((), (5,), (2, 3), (2, 3, 4)):
        args = []
        for kind in kinds:
            if kind in ("q", "raw"):
                args.append(rand_quat(*batch, gen=gen))
            elif kind == "v":
                args.append(rand_vec(*batch, gen=gen))
            elif kind == "s":
                args.append(torch.randn(batch, dtype=DT, generator=gen))
            else:
                args.append(rot.quat_to_rotmat(rand_quat(*batch, gen=gen)))
        out = fn(*args)
        assert out.shape == (*batch, *trailing), (name, batch)
        assert out.dtype == DT
        # row i of the batch equals the function applied to row i alone
        if batch:
            flat = [a.reshape(-1, *a.shape[len(batch) :]) for a in args]
            ref = torch.stack([fn(*(a[i] for a in flat)) for i in range(flat[0].shape[0])])
            torch.testing.assert_close(out.reshape(-1, *trailing), ref, rtol=1e-14, atol=1e-14)


def test_component_major_outputs_stay_component_major(gen):
    q = make_arg("q", gen)[1]
    v = make_arg("v", gen)[1]
    for out in (rot.quat_mul(q, q), rot.quat_rotate(q, v), rot.cross(v, v), rot.quat_exp(v)):
        assert out.movedim(-1, 0).is_contiguous()
