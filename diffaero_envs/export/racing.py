"""The racing part of the ONNX export (SPEC.md 7.4, 10): observation graph, layout, inputs.

``DiffAero/Racing-v0`` (``observation="state"``) observes the drone in the target gate's frame
``R_wg = RotZ(ψ_g)ᵀ``, so its ``observation.onnx`` takes the measured pose and velocity and the
target and next gates' world poses::

    p_w [B, 3], v_w [B, 3], quat_wxyz [B, 4], gate_pos_w [B, 3], gate_yaw [B],
    next_gate_pos_w [B, 3], next_gate_yaw [B]   -> obs [B, 13 (+ last_action) (+ imu)]

``DiffAero/RacingDepth-v0`` observes ``[z_B | q, Rzᵀ v]`` and a depth image; its
``observation.onnx`` takes ``v_w`` and ``quat_wxyz`` only, and the (normalized) depth image is
the ``perception`` input of ``policy.onnx``, as for Obstacle Avoidance.

The graph reuses the task's own gate-frame functions (:mod:`diffaero_envs.scene.gates`), so
the exported observation is the simulator's to float32 rounding.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from diffaero_envs.math.rotations import quat_yaw_cos_sin
from diffaero_envs.scene.gates import attitude_parts, gate_relative, world_to_gate, wrap_angle
from diffaero_envs.tasks.racing_depth import depth_state

GATE_FRAME = "target gate: R_wg = RotZ(gate_yaw)^T, x = pass direction, z up"
STATE_INPUTS = (
    "p_w", "v_w", "quat_wxyz", "gate_pos_w", "gate_yaw", "next_gate_pos_w", "next_gate_yaw",
)  # fmt: skip
DEPTH_INPUTS = ("v_w", "quat_wxyz")

# contract entries of the measured inputs: name -> (shape after the batch axis, frame, units)
_INPUT_SPECS: dict[str, tuple[tuple[int, ...], str, str]] = {
    "p_w": ((3,), "world", "m"),
    "v_w": ((3,), "world", "m/s"),
    "quat_wxyz": ((4,), "body->world", "unit quaternion"),
    "gate_pos_w": ((3,), "world", "m"),
    "gate_yaw": ((), "world", "rad"),
    "next_gate_pos_w": ((3,), "world", "m"),
    "next_gate_yaw": ((), "world", "rad"),
}
_INPUT_MEANING = {
    "gate_pos_w": "centre of the target gate (the next one to pass)",
    "gate_yaw": "yaw of the target gate; pass direction (cos, sin, 0)",
    "next_gate_pos_w": "centre of the gate after the target gate",
    "next_gate_yaw": "yaw of the gate after the target gate",
}


def is_racing(task: Any) -> bool:
    """Whether ``task`` (unwrapped) is a racing task."""
    from diffaero_envs.tasks.racing import Racing

    return isinstance(task, Racing)


def is_depth(task: Any) -> bool:
    """Whether the racing task observes a depth image (``RacingDepth``)."""
    return task.perception is not None


def layout_entries(task: Any) -> list[tuple[str, int, str, str, bool]]:
    """``(name, size, frame, units, grad)`` of the task's own observation entries (SPEC 7.4)."""
    if is_depth(task):
        att = [("z_B", 3, "world", "unit vector", False)] if task.point_mass else [
            ("quat_wxyz", 4, "body->world", "unit quaternion", True)]  # fmt: skip
        return [*att, ("velocity", 3, "local", "m/s", True)]
    return [
        ("gate_pos", 3, "gate", "m", True),  # R_wg (g - p)
        ("gate_vel", 3, "gate", "m/s", True),  # R_wg v
        ("gate_rpy", 3, "gate", "rad", False),  # ZYX (roll, pitch, yaw) of R_wg R
        ("next_gate_pos", 3, "gate", "m", False),  # R_wg (g_next - g)
        ("next_gate_dyaw", 1, "gate", "rad", False),  # wrap(yaw_next - yaw_g) in [-pi, pi)
    ]


def input_names(task: Any) -> list[str]:
    """Inputs of ``observation.onnx`` before the optional ``last_action`` and ``imu``."""
    return list(DEPTH_INPUTS if is_depth(task) else STATE_INPUTS)


def input_contract(task: Any) -> list[dict[str, Any]]:
    """Contract entries ``{name, shape, frame, units[, meaning]}`` of :func:`input_names`."""
    out = []
    for name in input_names(task):
        shape, frame, units = _INPUT_SPECS[name]
        entry = {"name": name, "shape": ["batch", *shape], "frame": frame, "units": units}
        if name in _INPUT_MEANING:
            entry["meaning"] = _INPUT_MEANING[name]
        out.append(entry)
    return out


def input_shape(name: str) -> tuple[int, ...] | None:
    """Shape of one measured racing input after the batch axis (``None``: not a racing input)."""
    spec = _INPUT_SPECS.get(name)
    return None if spec is None else spec[0]


def perception_camera(task: Any) -> tuple[Any, tuple[int, int]]:
    """The depth camera's config and the image shape ``(H, W)`` of ``RacingDepth``."""
    return task.perception.camera.cfg, tuple(task.perception.shape)


def course_contract(task: Any) -> dict[str, Any]:
    """The course and the gate rules a deployment must track (the ``racing`` contract entry)."""
    cfg = task.config
    return {
        "course": [list(g) for g in cfg.gates],
        "course_units": ["m", "m", "m", "rad"],
        "random_course": cfg.random_course,
        "jitter": {"position_m": cfg.gate_pos_jitter, "yaw_deg": cfg.gate_yaw_jitter_deg}
        if cfg.random_course
        else None,
        "opening": cfg.opening,
        "opening_shape": "L1 diamond |y_g| + |z_g| < opening in the gate's y-z plane",
        "target_rule": (
            "the target gate (inputs gate_pos_w / gate_yaw of the state observation) is the "
            "next one to pass; it is passed when the drone crosses its plane forward (gate-frame "
            "x from < 0 to > 0) inside the opening, then the next gate in track order (closed "
            "loop) becomes the target; a forward crossing outside the opening is a collision. "
            "next_gate_* is the gate after the target."
        ),
        "depth_gates": "4 bars per gate (scene.gates.gate_boxes) and the ground z = 0"
        if is_depth(task)
        else None,
    }


class RacingObservationGraph(nn.Module):
    """The racing observation of SPEC.md 7.4 from measured world quantities."""

    def __init__(self, names: Sequence[str], point_mass: bool, depth: bool) -> None:
        super().__init__()
        self.names = tuple(names)
        self.point_mass, self.depth = point_mass, depth

    def forward(self, *xs: Tensor) -> Tensor:
        """Positional inputs in the order of ``names`` -> ``obs [B, D]``."""
        inputs = dict(zip(self.names, xs, strict=True))
        parts = self._depth_state(inputs) if self.depth else self._gate_state(inputs)
        parts += [inputs[k] for k in ("last_action", "imu") if k in inputs]
        return torch.cat(parts, dim=-1)

    @staticmethod
    def _gate_state(inputs: dict[str, Tensor]) -> list[Tensor]:
        """``[pos_g, vel_g, rpy_g, R_wg (g_next - g), wrap(ψ_next - ψ_g)]`` (13 values)."""
        gate, yaw = inputs["gate_pos_w"], inputs["gate_yaw"]
        c, s = torch.cos(yaw), torch.sin(yaw)
        row = (*gate.unbind(-1), c, s)
        att = attitude_parts(inputs["quat_wxyz"])
        rel = gate_relative(row, inputs["p_w"].unbind(-1), inputs["v_w"].unbind(-1), att)
        nxt = world_to_gate(inputs["next_gate_pos_w"] - gate, c, s)
        dyaw = wrap_angle(inputs["next_gate_yaw"] - yaw)
        return [torch.stack([*rel, *nxt, dyaw], dim=-1)]

    def _depth_state(self, inputs: dict[str, Tensor]) -> list[Tensor]:
        """``[z_B (point mass) | q (quads), Rzᵀ v]`` of ``RacingDepth``."""
        quat = inputs["quat_wxyz"]
        return [depth_state(quat, inputs["v_w"], quat_yaw_cos_sin(quat), None, self.point_mass)]


def _gate_yaws(task: Any, task_state: Any, rows: Tensor) -> tuple[Tensor, Tensor]:
    """Yaws ``[N]`` of the target gate and the next one (table column 0 and 1 of ``rows``)."""
    if task_state.course is None:  # the fixed course: its exact yaws
        yaw = task.base_course[:, 3]
        target = task_state.target[:, 0]
        return yaw[target], yaw[task.next_gate[target]]
    cos, sin = rows[3], rows[4]  # random courses store (cos ψ, sin ψ) only
    return torch.atan2(sin[:, 0], cos[:, 0]), torch.atan2(sin[:, 1], cos[:, 1])


def measurements(core: Any, task: Any) -> dict[str, Tensor]:
    """The measured racing inputs of ``observation.onnx`` from the env's current state ``[N, ...]``.

    ``task`` is the unwrapped racing task; ``gate_*`` come from the env's target gate and the
    one after it (``RacingState.ahead``).
    """
    state = core.state
    out = {"v_w": state.velocity[:, 0], "quat_wxyz": state.quat[:, 0]}
    if is_depth(task):
        return out
    ts = getattr(core.task_state, "inner", core.task_state)
    rows = ts.ahead[:, 0].permute(1, 0, 2)  # [9, N, 3]: the target gate and 2 after
    gate_yaw, next_yaw = _gate_yaws(task, ts, rows)
    out.update(
        p_w=state.position[:, 0],
        gate_pos_w=rows[:3, :, 0].T,
        gate_yaw=gate_yaw,
        next_gate_pos_w=rows[:3, :, 1].T,
        next_gate_yaw=next_yaw,
    )
    return out


def dummy_input(name: str, batch: int, generator: torch.Generator) -> Tensor | None:
    """A random export example for a measured racing input (``None``: not a racing input)."""
    shape = input_shape(name)
    if shape is None or name in ("v_w", "quat_wxyz"):
        return None
    if name.endswith("_yaw"):
        return (torch.rand(batch, generator=generator) * 2.0 - 1.0) * math.pi
    return torch.randn(batch, *shape, generator=generator)
