"""Racing gates (SPEC.md 7.4): course layouts, validation, gate-frame transforms, gate boxes.

A gate is a pose ``(x, y, z, ψ)``: its centre in the world frame [m] and its yaw [rad]; the
pass direction is the gate's x axis ``(cos ψ, sin ψ, 0)`` and the world -> gate rotation is
``R_wg = RotZ(ψ)ᵀ``. The opening is the L1 "diamond" ``|y_g| + |z_g| < opening`` in the gate's
y-z plane.

Per-env courses are stored as a *gate table*: logical shape ``[N, G, 9]`` (a view of a
component-major ``[9, N, G]`` buffer, see :mod:`diffaero_envs.math.rotations`) with, per gate,
``(g_x, g_y, g_z, cos ψ, sin ψ, n_x, n_y, n_z, Δψ)`` where ``n = R_wg (g_next − g)`` is the next
gate's position in this gate's frame and ``Δψ = wrap(ψ_next − ψ)``. Everything the racing task
needs about its target gate (and the gates after it) is then one ``index_select``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffaero_envs.math.rotations import stack_last

GATE_FIELDS = ("x", "y", "z", "cos", "sin", "next_x", "next_y", "next_z", "next_dyaw")
TABLE_WIDTH = len(GATE_FIELDS)

# Gate boxes of the depth variant (SPEC.md 7.4): 4 thin bars tracing the diamond opening.
BAR_THICKNESS = 0.1  # m, along the gate x axis and across the bar


def figure_eight(radius: float = 1.5, height: float = 1.5) -> tuple[tuple[float, ...], ...]:
    """The 8-gate figure-eight course of SPEC.md 7.4 as ``(x, y, z, yaw)`` poses, track order."""
    r, h, pi = float(radius), float(height), math.pi
    return (
        (r, -r, h, pi / 2),
        (0.0, 0.0, h, pi),
        (-r, r, h, pi / 2),
        (0.0, 2 * r, h, 0.0),
        (r, r, h, -pi / 2),
        (0.0, 0.0, h, -pi),
        (-r, -r, h, -pi / 2),
        (0.0, -2 * r, h, 0.0),
    )


def validate_gate_poses(poses: object) -> tuple[tuple[float, float, float, float], ...]:
    """Check a course definition and return it as a tuple of ``(x, y, z, yaw)`` float tuples.

    Accepts any sequence of 4-number sequences or a ``[G, 4]`` array.

    Raises:
        TypeError: if ``poses`` is not a sequence of ``(x, y, z, yaw)`` numbers.
        ValueError: for fewer than two gates, a pose that does not have 4 values, or a
            non-finite value (naming the gate).

    """
    if isinstance(poses, (str, bytes)) or not isinstance(poses, (Sequence, np.ndarray, Tensor)):
        raise TypeError(
            "gates must be a sequence of (x, y, z, yaw) poses (m, m, m, rad), "
            f"got {type(poses).__name__}"
        )
    if isinstance(poses, Tensor):
        poses = poses.detach().cpu().numpy()
    out = []
    for i, pose in enumerate(poses):
        try:
            values = np.asarray(pose, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"gate {i} must be (x, y, z, yaw) numbers, got {pose!r}") from None
        if values.shape != (4,):
            raise ValueError(
                f"gate {i} must have 4 values (x, y, z, yaw), got shape {values.shape}: {pose!r}"
            )
        if not np.all(np.isfinite(values)):
            raise ValueError(f"gate {i} has a non-finite pose {tuple(values.tolist())}")
        out.append(tuple(float(v) for v in values))
    if len(out) < 2:
        raise ValueError(f"a racing course needs at least two gates, got {len(out)}")
    return tuple(out)


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles to ``[−π, π)``."""
    return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def world_to_gate(vec: Tensor, cos: Tensor, sin: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Components of ``R_wg vec = RotZ(ψ)ᵀ vec`` for a world vector ``[..., 3]``."""
    vx, vy, vz = vec.unbind(-1)
    return cos * vx + sin * vy, cos * vy - sin * vx, vz


def attitude_parts(quat: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """ZYX roll, pitch and the yaw's ``atan2`` arguments ``(num, den)`` of unit quaternions."""
    w, x, y, z = quat.unbind(-1)
    roll = torch.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = torch.asin((2.0 * (w * y - z * x)).clamp(-1.0 + 1e-6, 1.0 - 1e-6))
    return roll, pitch, 2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)


def gate_relative(
    gate: tuple[Tensor, ...], p: Tensor, v: Tensor, att: tuple[Tensor, ...]
) -> list[Tensor]:
    """``[pos_g (3), vel_g (3), rpy_g (3)]`` components of a drone relative to gate rows.

    ``gate`` is the 9 gate-table fields (any shape broadcasting with the drone's ``[N, A]`` or
    ``[N, A, 1]`` components ``p``, ``v`` (unbound) and ``att`` from :func:`attitude_parts`).
    The yaw of ``R_wg R = RotZ(ψ − ψ_g) RotY(θ) RotX(φ)`` is ``ψ − ψ_g``, so roll and pitch are
    the drone's own.
    """
    gx, gy, gz, c, s = gate[:5]
    px, py, pz = p
    vx, vy, vz = v
    roll, pitch, num, den = att
    dx, dy, dz = gx - px, gy - py, gz - pz
    yaw = torch.atan2(c * num - s * den, c * den + s * num)
    return [
        c * dx + s * dy,
        c * dy - s * dx,
        dz,
        c * vx + s * vy,
        c * vy - s * vx,
        vz,
        roll,
        pitch,
        yaw,
    ]


def gate_table(position: Tensor, yaw: Tensor) -> Tensor:
    """The gate table ``[..., G, 9]`` (component-major) of gates ``position [..., G, 3]``, ``yaw``.

    ``yaw`` is ``[..., G]``; the course is closed (the gate after the last is the first).
    """
    gx, gy, gz = position.unbind(-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    nxt = torch.roll(position, -1, dims=-2) - position
    nx, ny, nz = world_to_gate(nxt, c, s)
    dyaw = wrap_angle(torch.roll(yaw, -1, dims=-1) - yaw)
    return stack_last((gx, gy, gz, c, s, nx, ny, nz, dyaw))


def row_index(n_gates: int, rows: int, device: torch.device | None = None) -> Tensor:
    """``[rows, G]`` long: ``(t + j) mod G`` at ``[j, t]``, the gates ``j`` places after ``t``."""
    gates = torch.arange(n_gates, device=device)
    return (gates.unsqueeze(0) + torch.arange(rows, device=device).unsqueeze(1)) % n_gates


def ahead_table(table: Tensor, rows: int) -> Tensor:
    """Field-major rows ahead of every target of one course: ``[9, rows, G]``.

    ``out[k, j, t]`` is field ``GATE_FIELDS[k]`` of gate ``(t + j) mod G`` of ``table [G, 9]``.
    """
    return table.movedim(-1, 0)[:, row_index(table.shape[-2], rows, table.device)]


def gates_ahead(lookup: Tensor, index: Tensor) -> Tensor:
    """Columns ``index`` of a field-major table ``[9, R, M]``: ``[9, R, *index.shape]``.

    With ``lookup = ahead_table(...)`` and ``index`` the target gates this gives the target's
    rows and the rows after it in one ``index_select`` (a contiguous ``[N, A]`` per field and
    row).
    """
    k, r, m = lookup.shape
    flat = lookup.reshape(k * r, m).index_select(1, index.reshape(-1))
    return flat.view(k, r, *index.shape)


def random_course(
    base: Tensor, noise: Tensor, pos_jitter: float, yaw_jitter: float
) -> tuple[Tensor, Tensor]:
    """Per-env perturbed courses: each gate moved by ``U[±pos_jitter]³`` and turned by ``U[±yaw]``.

    Args:
        base: the nominal course ``[G, 4]`` (x, y, z, yaw).
        noise: uniform draws in [0, 1), ``[4, N, G]``.
        pos_jitter: half-width of the position perturbation [m].
        yaw_jitter: half-width of the yaw perturbation [rad].

    Returns:
        Gate positions ``[N, G, 3]`` and yaws ``[N, G]``.

    """
    offset = 2.0 * noise - 1.0  # [4, N, G] in [-1, 1)
    scale = offset.new_tensor([pos_jitter, pos_jitter, pos_jitter, yaw_jitter])
    pose = base.T.unsqueeze(1) + scale.view(4, 1, 1) * offset
    return pose[:3].movedim(0, -1), pose[3]


def gate_boxes(position: Tensor, yaw: Tensor, opening: float) -> tuple[Tensor, Tensor, Tensor]:
    """The 4 thin bars of each gate, tracing its diamond opening (SPEC.md 7.4, ``RacingDepth``).

    Bar size ``(0.1, opening·√2 + 0.1, 0.1)``; centre in the gate frame
    ``(0, σ_y c, σ_z c)`` with ``c = opening/2 + 0.05/√2`` (0.78536 for 1.5); roll
    ``−σ_y σ_z · 45°`` about the gate x axis, for ``σ_y, σ_z ∈ {±1}``. The inner faces of the
    bars coincide with the opening's edges.

    Args:
        position: gate centres ``[..., G, 3]`` (world).
        yaw: gate yaws ``[..., G]``.
        opening: the L1 half-diagonal of the opening [m].

    Returns:
        Box centres ``[..., 4G, 3]``, sizes ``[..., 4G, 3]`` and ZYX angles ``[..., 4G, 3]``
        (roll, pitch, yaw), gate-major (the bars of gate k are rows ``4k .. 4k + 3``).

    """
    offset = opening / 2 + BAR_THICKNESS / (2 * math.sqrt(2))
    signs = position.new_tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])  # [4, 2]
    sy, sz = signs.unbind(-1)
    c, s = torch.cos(yaw).unsqueeze(-1), torch.sin(yaw).unsqueeze(-1)  # [..., G, 1]
    ly, lz = sy * offset, sz * offset  # bar centres in the gate frame (x = 0)
    gx, gy, gz = (x.unsqueeze(-1) for x in position.unbind(-1))
    centre = stack_last((gx - s * ly, gy + c * ly, gz + lz))  # RotZ(ψ) (0, l_y, l_z) + g
    shape = centre.shape
    roll = (-sy * sz * (math.pi / 4)).expand(shape[:-1])
    angles = stack_last((roll, torch.zeros_like(roll), yaw.unsqueeze(-1).expand(shape[:-1])))
    size = position.new_tensor(
        [BAR_THICKNESS, opening * math.sqrt(2) + BAR_THICKNESS, BAR_THICKNESS]
    ).expand(shape)
    return (
        centre.flatten(-3, -2),
        size.flatten(-3, -2),
        angles.flatten(-3, -2),
    )


def gate_scene(position: Tensor, yaw: Tensor, opening: float, ground_z: float = 0.0) -> Any:
    """A ray-castable :class:`~diffaero_envs.scene.obstacles.Scene` of the gates' bars.

    ``position [N, G, 3]`` and ``yaw [N, G]`` per env; the scene has the ``4G`` bars of
    :func:`gate_boxes`, a ground plane at ``ground_z`` and no ceiling, spheres or cylinders.
    """
    from diffaero_envs.scene.obstacles import build_scene, rotation_zyx

    centre, size, rpy = gate_boxes(position, yaw, opening)
    roll, pitch, yaw_box = rpy.unbind(-1)
    n = position.shape[0]
    kw = {"device": position.device, "dtype": position.dtype}
    none3, none = torch.zeros(n, 0, 3, **kw), torch.zeros(n, 0, **kw)
    return build_scene(
        sphere_center=none3,
        sphere_radius=none,
        box_center=centre,
        box_half=0.5 * size,
        box_rot=rotation_zyx(roll, pitch, yaw_box),
        cyl_center=none3,
        cyl_radius=none,
        cyl_half_height=none,
        ground_z=torch.full((n,), ground_z, **kw),
        ceiling_z=torch.full((n,), math.inf, **kw),
    )
