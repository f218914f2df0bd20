"""A scripted Racing controller: the baseline lap of the tests, examples and benchmarks."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from diffaero_envs.dynamics.base import GRAVITY
from diffaero_envs.math.rotations import cross, quat_body_z, quat_rotate_inverse, quat_yaw


def gate_controller(core: Any, speed: float = 2.5, kv: float = 3.0, kr: float = 6.0) -> Tensor:
    """Normalized actions ``[N, act_dim]`` that fly each env toward its target gate's centre.

    ``core`` is a Racing env's core (``env.unwrapped.core``). Velocity reference
    ``speed · (g − p)/‖g − p‖`` [m/s], acceleration ``kv (v_ref − v) + g e₃``; point masses (world
    action frame) command it directly (plus drag); quadrotors get the collective ``a·z_B / g``
    and body rates ``kr · Rᵀ(z_B × a/‖a‖)`` with the yaw held at 0.
    """
    state, ts = core.state, core.task_state
    gate = ts.ahead[:, 0, :3, 0]  # [N, 3]: position of the target gate
    p, v = state.position[:, 0], state.velocity[:, 0]
    d = gate - p
    v_ref = speed * d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    acc = kv * (v_ref - v) + torch.tensor([0.0, 0.0, GRAVITY], dtype=p.dtype, device=p.device)
    if core.model.family == "point_mass":
        u = acc + core.params.drag[:, 0, None] * v
    else:
        q = state.quat[:, 0]
        z_b = quat_body_z(q)
        rate = kr * quat_rotate_inverse(q, cross(z_b, acc / acc.norm(dim=-1, keepdim=True)))
        yaw_rate = -2.0 * quat_yaw(q)
        u = torch.stack([(acc * z_b).sum(-1) / GRAVITY, rate[:, 0], rate[:, 1], yaw_rate], -1)
    low, high = core.action_low[:, 0], core.action_high[:, 0]
    return (2 * (u - low) / (high - low) - 1).clamp(-1, 1)
