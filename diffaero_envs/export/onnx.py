"""ONNX export of a policy and of the observation function, with a deployment contract (SPEC 10).

:func:`export_onnx` writes three files into a folder:

* ``policy.onnx``: the deterministic policy (``tanh(μ)`` for stochastic actors) from the
  observation to the command a flight controller consumes. Point masses output the world-frame
  thrust-acceleration command ``action`` [m/s²], the attitude command ``quat_wxyz_cmd``
  (SPEC.md 3.4) and ``acc_norm``; quadrotors output the physical ``[c (g), ω_des (rad/s)]``.
  Recurrent policies take ``hidden_in [1, B, H]`` and return ``hidden_out``.
* ``observation.onnx``: the observation function ``(target_vel_w, v_w, quat_wxyz[, last_action]
  [, imu]) -> obs [B, D]`` of SPEC.md 7.2 / 7.3; for racing (SPEC.md 7.4) ``(p_w, v_w,
  quat_wxyz, gate_pos_w, gate_yaw, next_gate_pos_w, next_gate_yaw[, ...])`` (state observation)
  or ``(v_w, quat_wxyz[, ...])`` (depth observation), see :mod:`diffaero_envs.export.racing`.
  The perception image is passed to the policy unchanged.
* ``contract.json``: the deployment contract (frames, quaternion convention, observation layout,
  action semantics, input/output names and shapes, ...). The same JSON string is stored in
  ``metadata_props["diffaero_contract"]`` of both ONNX files; :func:`load_contract` reads it
  from any of the three.

Both models have a dynamic batch axis ``batch`` and embedded weights (no ``.data`` sidecar).
:func:`observation_inputs` and :func:`policy_inputs` gather the inputs of both models from a
running simulator, for tests and software-in-the-loop evaluation.
"""

from __future__ import annotations

import json
import logging
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from diffaero_envs.config import sub_config_dict
from diffaero_envs.dynamics.base import GRAVITY
from diffaero_envs.dynamics.point_mass import point_mass_attitude
from diffaero_envs.export import racing
from diffaero_envs.export.errors import ExportError, ExportFormatError
from diffaero_envs.export.files import (
    FORMAT_VERSION,
    METADATA_KEY,
    check_file,
    parse_contract,
    read_onnx_contract,
    read_text,
)
from diffaero_envs.export.introspect import find_core as _core
from diffaero_envs.export.introspect import inner_task as _inner_task
from diffaero_envs.math.rotations import (
    quat_yaw_cos_sin,
    rotate_z_cs,
)
from diffaero_envs.tasks.base import own_state_layout, own_state_vector, target_velocity

DEFAULT_OPSET = 18
POLICY_FILE, OBSERVATION_FILE, CONTRACT_FILE = "policy.onnx", "observation.onnx", "contract.json"
MAX_BATCH = 65536

__all__ = [
    "FORMAT_VERSION",
    "METADATA_KEY",
    "ExportError",
    "ExportFormatError",
    "evaluate_onnx",
    "export_onnx",
    "load_contract",
    "onnx_session",
    "observation_inputs",
    "policy_inputs",
    "world_to_action_frame",
]


# ----------------------------------------------------------------------------------------------
# env introspection
# ----------------------------------------------------------------------------------------------
def _env_id(env: Any, core: Any) -> str:
    spec = getattr(env, "spec", None)
    if spec is not None and getattr(spec, "id", None):
        return str(spec.id)
    from diffaero_envs.registration import ENV_TABLE

    cls = type(_inner_task(core))
    for env_id, task_cls in ENV_TABLE.items():
        if task_cls is cls:
            return env_id
    return cls.__name__


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (bool, int, str)) or x is None:
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else str(x)
    if isinstance(x, (np.integer, np.floating)):
        return _jsonable(x.item())
    return str(x)


def _config_dict(config: Any) -> dict[str, Any]:
    """The config as JSON, sub-configs nested as they are spelled (``{"camera": {...}}``)."""
    return _jsonable(sub_config_dict(config))


def _check_supported(core: Any) -> None:
    if core.multi_agent:
        raise ExportError(
            "export_onnx supports single-agent tasks; export a multi-agent policy per agent "
            "from a single-agent env with the same observation layout"
        )
    from diffaero_envs.tasks.obstacle_avoidance import ObstacleAvoidance
    from diffaero_envs.tasks.position_control import PositionControl

    task = _inner_task(core)
    if not isinstance(task, (PositionControl, ObstacleAvoidance)) and not racing.is_racing(task):
        raise ExportError(
            f"export_onnx supports Position Control, Obstacle Avoidance and Racing; "
            f"{type(task).__name__} has no exportable observation function yet"
        )


def _is_racing(core: Any) -> bool:
    return racing.is_racing(_inner_task(core))


def _has_perception(core: Any) -> bool:
    task = _inner_task(core)
    if racing.is_racing(task):
        return racing.is_depth(task)
    return hasattr(task, "perception_shape")


def _perception_shape(core: Any) -> tuple[int, int]:
    """Perception as the policy sees it, without the channel axis: ``(H, W)`` or ``(K, 3)``."""
    task = _inner_task(core)
    if racing.is_racing(task):
        return racing.perception_camera(task)[1]
    shape = tuple(task.perception_shape)
    return (shape[1], shape[2]) if len(shape) == 3 else (shape[0], shape[1])


def _observation_frame(core: Any) -> str:
    """The frame of the observation's vector entries: ``gate``, ``local`` or ``world``."""
    task = _inner_task(core)
    if racing.is_racing(task):
        return "local" if racing.is_depth(task) else "gate"
    return "local" if task.local else "world"


def _observation_names(core: Any) -> list[str]:
    """Inputs of ``observation.onnx`` in order."""
    task = _inner_task(core)
    names = racing.input_names(task) if racing.is_racing(task) else [
        "target_vel_w", "v_w", "quat_wxyz"]  # fmt: skip
    names += ["last_action"] if core.config.last_action_in_obs else []
    names += ["imu"] if core.config.imu_in_obs else []
    return names


# ----------------------------------------------------------------------------------------------
# contract
# ----------------------------------------------------------------------------------------------
def _task_layout(core: Any) -> list[tuple[str, int, str, str, bool]]:
    """``(name, size, frame, units, grad)`` of the task's own entries (before last action, IMU)."""
    task = _inner_task(core)
    if racing.is_racing(task):
        return racing.layout_entries(task)
    return own_state_layout(task.local, task.point_mass)


def _observation_layout(core: Any) -> list[dict[str, Any]]:
    entries = _task_layout(core)
    if core.config.last_action_in_obs:
        entries.append(("last_action", core.action_dim, "action", "normalized [-1, 1]", False))
    if core.config.imu_in_obs:
        entries.append(("imu_acc", 3, "body", "m/s^2", False))
        entries.append(("imu_gyro", 3, "body", "rad/s", False))
    out, start = [], 0
    for name, size, fr, units, grad in entries:
        out.append(
            {
                "name": name,
                "slice": [start, start + size],
                "frame": fr,
                "units": units,
                "grad": grad,
            }  # fmt: skip
        )
        start += size
    return out


def _perception_contract(core: Any) -> dict[str, Any] | None:
    if not _has_perception(core):
        return None
    task = _inner_task(core)
    h, w = _perception_shape(core)
    if racing.is_racing(task):
        cfg, kind = racing.perception_camera(task)[0], "camera"
    elif task.sensor is None:
        return {
            "type": "relpos", "H": h, "W": w, "frame": "local", "units": "m",
            "normalization": "none",
            "meaning": "nearest-point - p of the K nearest obstacles, sorted by distance",
        }  # fmt: skip
    else:
        cfg, kind = task.sensor.cfg, task.sensor_kind
    info: dict[str, Any] = {"type": kind, "H": h, "W": w, "max_range": float(cfg.max_range)}
    if kind == "camera":
        hfov = float(cfg.hfov_deg)
        vfov = math.degrees(2.0 * math.atan(math.tan(math.radians(hfov) / 2.0) * h / w))
        info.update(hfov_deg=hfov, vfov_deg=vfov, mode=cfg.depth_mode)
    else:
        info.update(
            hfov_deg=360.0,
            vfov_deg=float(cfg.elevation_max_deg - cfg.elevation_min_deg),
            mode="range",
        )
    info["normalization"] = "1 - value / max_range, in [0, 1]" if cfg.normalize else "none (m)"
    return info


def _action_contract(core: Any) -> dict[str, Any]:
    model = core.model
    lo = core.action_low[:, 0].detach().cpu().double()
    hi = core.action_high[:, 0].detach().cpu().double()
    if model.family == "point_mass":
        names = ["acc_x", "acc_y", "acc_z"]
        units = ["m/s^2"] * 3
        frame = model.action_frame
        semantics = "thrust acceleration command (gravity not included)"
        bounds_note = (
            "per-env physical bounds are inputs min_action / max_action of policy.onnx "
            "(-a_xy, -a_xy, 0) .. (a_xy, a_xy, a_z); the randomization range is 'physical_range'"
        )
        spec = getattr(model, "param_specs", {})
        ranges = {
            k: [float(spec[k].low), float(spec[k].high)]
            for k in ("max_acc_xy", "max_acc_z")
            if k in spec
        }
    else:
        names = ["collective_thrust", "rate_x", "rate_y", "rate_z"]
        units = ["g", "rad/s", "rad/s", "rad/s"]
        frame = "body"
        semantics = "collective thrust in units of g and desired body rates (FLU)"
        bounds_note = "bounds are baked into policy.onnx from the dynamics preset"
        ranges = {}
    return {
        "dim": int(core.action_dim),
        "names": names,
        "units": units,
        "frame": frame,
        "semantics": semantics,
        "normalized_range": [-1.0, 1.0],
        "rescale": "u = min + (max - min) * (a + 1) / 2",
        "physical_min": lo.min(0).values.tolist(),
        "physical_max": hi.max(0).values.tolist(),
        "bounds": bounds_note,
        "physical_range": ranges,
    }


def _io_contract(core: Any, recurrent: bool, hidden: int) -> dict[str, Any]:
    d, a = int(core.obs_dim), int(core.action_dim)
    policy_in: list[dict[str, Any]] = [{"name": "state", "shape": ["batch", d]}]
    if _has_perception(core):
        h, w = _perception_shape(core)
        policy_in.append({"name": "perception", "shape": ["batch", h, w]})
    if recurrent:
        policy_in.append({"name": "hidden_in", "shape": [1, "batch", hidden]})
    point_mass = core.model.family == "point_mass"
    if point_mass:
        policy_in += [
            {"name": "orientation", "shape": ["batch", 3]},
            {"name": "Rz", "shape": ["batch", 3, 3]},
            {"name": "min_action", "shape": ["batch", 3]},
            {"name": "max_action", "shape": ["batch", 3]},
        ]
        policy_out = [
            {"name": "action", "shape": ["batch", 3], "frame": "world", "units": "m/s^2"},
            {"name": "quat_wxyz_cmd", "shape": ["batch", 4], "frame": "body->world"},
            {"name": "acc_norm", "shape": ["batch"], "units": "m/s^2"},
        ]
    else:
        policy_out = [{"name": "action", "shape": ["batch", a], "units": ["g", "rad/s"]}]
    if recurrent:
        policy_out.append({"name": "hidden_out", "shape": [1, "batch", hidden]})
    task = _inner_task(core)
    if racing.is_racing(task):
        obs_in = racing.input_contract(task)
    else:
        obs_in = [
            {"name": "target_vel_w", "shape": ["batch", 3], "frame": "world", "units": "m/s"},
            {"name": "v_w", "shape": ["batch", 3], "frame": "world", "units": "m/s"},
            {"name": "quat_wxyz", "shape": ["batch", 4], "frame": "body->world"},
        ]
    if core.config.last_action_in_obs:
        obs_in.append({"name": "last_action", "shape": ["batch", a], "units": "normalized"})
    if core.config.imu_in_obs:
        obs_in.append({"name": "imu", "shape": ["batch", 6], "frame": "body"})
    obs_out = [{"name": "obs", "shape": ["batch", d]}]
    return {
        "policy": {"inputs": policy_in, "outputs": policy_out},
        "observation": {"inputs": obs_in, "outputs": obs_out},
    }


def build_contract(
    core: Any,
    env_id: str,
    recurrent: bool,
    hidden_size: int,
    normalization: str,
    training: Mapping[str, Any] | None,
    opset: int,
) -> dict[str, Any]:
    """The deployment contract of SPEC.md 10 as a JSON-serializable dict."""
    from diffaero_envs import __version__

    model, config = core.model, core.config
    dynamics = {"model": config.dynamics, "family": model.family, "preset": config.dynamics_preset}
    if model.family == "point_mass":
        dynamics.update(action_frame=model.action_frame, align_yaw=model.align_yaw)
        dynamics["orientation_input"] = {
            "vel_ema": "velocity EMA (world)",
            "velocity": "velocity (world)",
            "target": "target velocity (world)",
        }[model.align_yaw]
    frames = {
        "world": "z-up, gravity -z",
        "body": "FLU (x forward, y left, z up)",
        "local": "yaw-only, ZYX yaw of the attitude quaternion",
    }
    if _is_racing(core):
        frames["gate"] = racing.GATE_FRAME
    return {
        "format_version": FORMAT_VERSION,
        "package": "diffaero_envs",
        "package_version": __version__,
        "task": env_id,
        "config": _config_dict(config),
        "dynamics": dynamics,
        "dt": float(config.dt),
        "gravity": {"g": GRAVITY, "vector": [0.0, 0.0, -GRAVITY], "units": "m/s^2"},
        "frames": frames,
        "quaternion": {
            "order": "wxyz",
            "product": "Hamilton",
            "rotation": "body->world",
            "standardized": "w >= 0",
        },
        "observation": {
            "dim": int(core.obs_dim),
            "frame": _observation_frame(core),
            "layout": _observation_layout(core),
            "normalization": normalization,
        },
        "perception": _perception_contract(core),
        "action": _action_contract(core),
        "io": _io_contract(core, recurrent, hidden_size),
        "rnn": (
            {
                "hidden_size": hidden_size,
                "layers": 1,
                "type": "GRU",
                "initial": "zeros at episode start",
                "shape": [1, "batch", hidden_size],
            }  # fmt: skip
            if recurrent
            else None
        ),
        "training": _jsonable(dict(training or {})),
        "onnx": {"opset": opset, "batch_axis": "batch", "files": [POLICY_FILE, OBSERVATION_FILE]},
        **({"racing": racing.course_contract(_inner_task(core))} if _is_racing(core) else {}),
    }


# ----------------------------------------------------------------------------------------------
# graphs
# ----------------------------------------------------------------------------------------------
def _find_net(policy: nn.Module) -> Any:
    from diffaero_envs.learners.networks import Actor, Network

    if isinstance(policy, Actor):
        return policy.net
    if isinstance(policy, Network):
        return policy
    return None


class PolicyGraph(nn.Module):
    """The exported policy: observation (+ hidden) -> physical command (SPEC.md 10).

    Args:
        policy: observation -> normalized action: an :class:`Actor` (``tanh(μ)``), or a
            :class:`Network` or any module whose output is the normalized action (clamped
            to [-1, 1] as the env does).
        names: input names in the order of ``forward``'s positional arguments.
        point_mass: add the point-mass post-processing (world command, attitude, norm).
        local_action: the point-mass action frame is the local (yaw) frame.
        low, high: baked physical bounds of quadrotor actions ``[A]``.

    """

    def __init__(
        self,
        policy: nn.Module,
        names: Sequence[str],
        point_mass: bool,
        local_action: bool,
        low: Tensor | None = None,
        high: Tensor | None = None,
    ) -> None:
        super().__init__()
        self.policy = policy
        self.net = _find_net(policy)
        self.apply_tanh = self.net is not None and self.net is not policy
        self.names = tuple(names)
        self.point_mass, self.local_action = point_mass, local_action
        self.recurrent = "hidden_in" in self.names
        if low is not None:
            self.register_buffer("low", low.clone())
            self.register_buffer("high", high.clone())

    def normalized_action(self, inputs: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        """Normalized action in [-1, 1] and the next hidden state ``[1, B, H]``."""
        state = inputs["state"]
        obs: Any = state
        if "perception" in inputs:
            obs = {"state": state, "perception": inputs["perception"].unsqueeze(1)}
        hidden_out = None
        if self.recurrent:
            out, h = self.net.step(obs, inputs["hidden_in"][0])
            a = torch.tanh(out) if self.apply_tanh else out
            hidden_out = h.unsqueeze(0)
        else:
            a = self.policy(obs)
        return a.clamp(-1.0, 1.0), hidden_out

    def forward(self, *xs: Tensor) -> tuple[Tensor, ...]:
        """Positional inputs in the order of ``names``; outputs as in the contract."""
        inputs = dict(zip(self.names, xs, strict=True))
        a, hidden_out = self.normalized_action(inputs)
        tail = () if hidden_out is None else (hidden_out,)
        if not self.point_mass:
            return (self.low + (self.high - self.low) * (a + 1.0) * 0.5, *tail)
        lo, hi = inputs["min_action"], inputs["max_action"]
        u = lo + (hi - lo) * (a + 1.0) * 0.5
        if self.local_action:
            u = torch.matmul(inputs["Rz"], u.unsqueeze(-1)).squeeze(-1)
        quat = point_mass_attitude(u, inputs["orientation"])
        acc_norm = torch.sqrt((u * u).sum(-1))
        return (u, quat, acc_norm, *tail)


class ObservationGraph(nn.Module):
    """The observation function of SPEC.md 7.2 / 7.3 from measured world quantities."""

    def __init__(self, names: Sequence[str], point_mass: bool, local: bool) -> None:
        super().__init__()
        self.names = tuple(names)
        self.point_mass, self.local = point_mass, local

    def forward(self, *xs: Tensor) -> Tensor:
        """``(target_vel_w, v_w, quat_wxyz[, last_action][, imu]) -> obs [B, D]``."""
        inputs = dict(zip(self.names, xs, strict=True))
        tvel, vel, quat = inputs["target_vel_w"], inputs["v_w"], inputs["quat_wxyz"]
        cos_sin = quat_yaw_cos_sin(quat) if self.local else None
        last = inputs.get("last_action")
        obs = own_state_vector(tvel, quat, vel, cos_sin, last, self.point_mass)
        if "imu" in inputs:
            obs = torch.cat([obs, inputs["imu"]], dim=-1)
        return obs


# ----------------------------------------------------------------------------------------------
# export
# ----------------------------------------------------------------------------------------------
def _check_policy(policy: nn.Module, core: Any, dummy: dict[str, Tensor]) -> None:
    """Raise :class:`ExportError` when the policy's input or output size does not fit the env."""
    net = _find_net(policy)
    d = int(core.obs_dim)
    if net is not None:
        layout = net.layout
        if layout.state_dim != d:
            raise ExportError(
                f"the policy expects a state vector of {layout.state_dim} values but the env's "
                f"observation has {d} ({_layout_names(core)}); export with the env it was "
                f"trained on"
            )
        has = _has_perception(core)
        if has and layout.image_shape is not None:
            if tuple(layout.image_shape) != _perception_shape(core):
                raise ExportError(
                    f"the policy expects a perception image {tuple(layout.image_shape)} but the "
                    f"env gives {_perception_shape(core)}"
                )
        elif has != (layout.image_shape is not None):
            raise ExportError(
                f"the policy {'expects' if layout.image_shape else 'does not take'} a "
                f"perception input but the env {'has' if has else 'has none'}"
            )
        if net.out_dim != core.action_dim:
            raise ExportError(
                f"the policy outputs {net.out_dim} actions but the env takes {core.action_dim}"
            )
        return
    try:
        with torch.no_grad():
            obs: Any = dummy["state"]
            if "perception" in dummy:
                obs = {"state": dummy["state"], "perception": dummy["perception"].unsqueeze(1)}
            out = policy(obs)
    except RuntimeError as e:
        raise ExportError(
            f"the policy does not accept the env's observation (state of {d} values: "
            f"{_layout_names(core)}): {e}"
        ) from e
    if out.shape[-1] != core.action_dim:
        raise ExportError(
            f"the policy outputs {out.shape[-1]} actions but the env takes {core.action_dim}"
        )


def _layout_names(core: Any) -> str:
    return ", ".join(f"{e['name']}[{e['slice'][0]}:{e['slice'][1]}]" for e in
                     _observation_layout(core))  # fmt: skip


def _export_one(
    module: nn.Module,
    args: tuple[Tensor, ...],
    names: Sequence[str],
    outputs: Sequence[str],
    path: Path,
    contract_json: str,
    opset: int,
    optimize: bool = True,
) -> None:
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    shapes = tuple({1: batch} if n == "hidden_in" else {0: batch} for n in names)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        level = logging.getLogger("torch.onnx").level
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)
        try:
            prog = torch.onnx.export(
                module.eval(),
                args,
                dynamo=True,
                input_names=list(names),
                output_names=list(outputs),
                dynamic_shapes=(shapes,),
                opset_version=opset,
                external_data=False,
                optimize=optimize,
                verbose=False,
            )
        finally:
            logging.getLogger("torch.onnx").setLevel(level)
    prog.model.metadata_props[METADATA_KEY] = contract_json
    prog.model.producer_name = "diffaero_envs"
    prog.save(os.fspath(path), external_data=False)


def _observation_graph(core: Any, names: Sequence[str]) -> nn.Module:
    """The task's observation function as a module of the ``observation.onnx`` inputs."""
    task = _inner_task(core)
    point_mass = core.model.family == "point_mass"
    if racing.is_racing(task):
        return racing.RacingObservationGraph(names, point_mass, racing.is_depth(task))
    return ObservationGraph(names, point_mass, task.local)


def _dummy_inputs(core: Any, names: Sequence[str], hidden: int, batch: int = 2) -> dict:
    kw = {"dtype": torch.float32}
    g = torch.Generator().manual_seed(0)
    shapes: dict[str, tuple[int, ...]] = {
        "state": (batch, int(core.obs_dim)),
        "hidden_in": (1, batch, hidden),
        "orientation": (batch, 3),
        "target_vel_w": (batch, 3),
        "v_w": (batch, 3),
        "last_action": (batch, int(core.action_dim)),
        "imu": (batch, 6),
    }
    if _has_perception(core):
        shapes["perception"] = (batch, *_perception_shape(core))
    out = {}
    for n in names:
        if n == "Rz":
            out[n] = torch.eye(3, **kw).expand(batch, 3, 3).contiguous()
        elif n in ("min_action", "max_action"):
            sign = -1.0 if n == "min_action" else 1.0
            out[n] = torch.full((batch, 3), sign * 10.0, **kw)
        elif n == "quat_wxyz":
            q = torch.randn(batch, 4, generator=g, **kw)
            out[n] = q / q.norm(dim=-1, keepdim=True)
        elif n == "perception":
            out[n] = torch.rand(shapes[n], generator=g, **kw)
        elif (x := racing.dummy_input(n, batch, g)) is not None:
            out[n] = x.to(**kw)
        else:
            out[n] = torch.randn(shapes[n], generator=g, **kw)
    return out


def export_onnx(
    policy: Any,
    env: Any,
    path: str | os.PathLike,
    *,
    training: Mapping[str, Any] | None = None,
    opset: int = DEFAULT_OPSET,
    optimize: bool = True,
) -> dict[str, Path]:
    """Write ``policy.onnx``, ``observation.onnx`` and ``contract.json`` into folder ``path``.

    Args:
        policy: the policy (observation -> normalized action), e.g. ``learner.policy``; a
            learner itself is accepted (its policy and training metadata are used).
        env: the env the policy was trained on (vector env or :class:`BatchedEnv`); its
            observation layout, action bounds and config go into the contract. Single-agent
            Position Control, Obstacle Avoidance and Racing (state and depth observations)
            are supported.
        path: output folder (created).
        training: training metadata for the contract (algorithm, seed, iterations, ...).
        opset: ONNX opset (>= 17).
        optimize: run the ONNX graph optimizer of ``torch.onnx.export``.

    Returns:
        ``{"policy": ..., "observation": ..., "contract": ...}`` paths.

    Raises:
        ExportError: the policy's input or output size does not match the env, or the task
            is not exportable.

    """
    if opset < 17:
        raise ExportError(f"opset must be >= 17 (SPEC.md 10), got {opset}")
    if not isinstance(policy, nn.Module) and hasattr(policy, "policy"):
        learner = policy
        info = {
            "algorithm": type(learner).__name__,
            "seed": getattr(getattr(learner, "config", None), "seed", None),
            "iterations": getattr(learner, "iteration", None),
            "env_steps": getattr(learner, "env_steps", None),
        }
        training = {**info, **dict(training or {})}
        policy = learner.policy
    if not isinstance(policy, nn.Module):
        raise ExportError(f"policy must be a torch nn.Module, got {type(policy).__name__}")
    core = _core(env)
    _check_supported(core)
    net = _find_net(policy)
    recurrent = bool(net is not None and net.recurrent)
    if not recurrent and any(
        isinstance(m, (nn.GRUCell, nn.GRU, nn.LSTM, nn.RNN)) for m in policy.modules()
    ):
        raise ExportError(
            "recurrent policies must be diffaero_envs Actor/Network modules (the exporter "
            "needs their pure step(obs, hidden) form)"
        )
    hidden = int(net.encoder.hidden_size) if recurrent else 0
    normalization = "embedded" if (net is not None and net.normalizer is not None) else "none"
    point_mass = core.model.family == "point_mass"

    names = ["state"] + (["perception"] if _has_perception(core) else [])
    names += ["hidden_in"] if recurrent else []
    names += ["orientation", "Rz", "min_action", "max_action"] if point_mass else []
    outputs = ["action", "quat_wxyz_cmd", "acc_norm"] if point_mass else ["action"]
    outputs += ["hidden_out"] if recurrent else []
    obs_names = _observation_names(core)

    dummy = _dummy_inputs(core, names + obs_names, hidden)
    was_training = policy.training
    policy = policy.eval()
    param = next(iter(policy.parameters()), None)
    if param is not None and (param.device.type != "cpu" or param.dtype != torch.float32):
        raise ExportError("move the policy to the CPU in float32 before export (policy.cpu())")
    _check_policy(policy, core, dummy)

    env_id = _env_id(env, core)
    contract = build_contract(core, env_id, recurrent, hidden, normalization, training, opset)
    contract_json = json.dumps(contract, indent=2, sort_keys=False)

    out_dir = Path(path)
    out_dir.mkdir(parents=True, exist_ok=True)
    low = high = None
    if not point_mass:
        low = core.action_low[0, 0].detach().cpu().float()
        high = core.action_high[0, 0].detach().cpu().float()
    graph = PolicyGraph(policy, names, point_mass, core.model.action_frame == "local"
                        if point_mass else False, low, high)  # fmt: skip
    try:
        _export_one(graph, tuple(dummy[n] for n in names), names, outputs,
                    out_dir / POLICY_FILE, contract_json, opset, optimize)  # fmt: skip
        obs_graph = _observation_graph(core, obs_names)
        _export_one(obs_graph, tuple(dummy[n] for n in obs_names), obs_names, ["obs"],
                    out_dir / OBSERVATION_FILE, contract_json, opset, optimize)  # fmt: skip
    finally:
        policy.train(was_training)
    (out_dir / CONTRACT_FILE).write_text(contract_json + "\n")
    return {
        "policy": out_dir / POLICY_FILE,
        "observation": out_dir / OBSERVATION_FILE,
        "contract": out_dir / CONTRACT_FILE,
    }


def load_contract(path: str | os.PathLike) -> dict[str, Any]:
    """The deployment contract from an export folder, ``contract.json`` or either ONNX file.

    Raises:
        ExportFormatError: the file is missing, empty, truncated, not JSON (not ONNX), or
            not a deployment contract of this format version (missing keys, wrong types);
            the message names the file and what is wrong.

    """
    p = Path(path)
    if p.is_dir():
        p = p / CONTRACT_FILE
    if p.suffix == ".onnx":
        return read_onnx_contract(p)
    return parse_contract(read_text(p, "deployment contract"), p)


# ----------------------------------------------------------------------------------------------
# inputs from a running simulator
# ----------------------------------------------------------------------------------------------
def _np(x: Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().cpu().to(torch.float32).numpy())


def observation_inputs(env: Any) -> dict[str, np.ndarray]:
    """Inputs of ``observation.onnx`` measured from the env's current state (float32 numpy)."""
    core = _core(env)
    _check_supported(core)
    task, ts = _inner_task(core), core.task_state
    if racing.is_racing(task):
        out = {k: _np(v) for k, v in racing.measurements(core, task).items()}
    else:
        out = _target_measurements(core, task)
    if core.config.last_action_in_obs:
        out["last_action"] = _np(core.counters.last_action[:, 0])
    if core.config.imu_in_obs:
        out["imu"] = _np(ts.imu.reading[:, 0])
    return out


def _target_measurements(core: Any, task: Any) -> dict[str, np.ndarray]:
    """``target_vel_w``, ``v_w`` and ``quat_wxyz`` of Position Control / Obstacle Avoidance."""
    state, ts = core.state, core.task_state
    ts_inner = getattr(ts, "inner", ts)
    tvel = target_velocity(state.position, ts_inner.target, ts_inner.v_max)
    return {
        "target_vel_w": _np(tvel[:, 0]),
        "v_w": _np(state.velocity[:, 0]),
        "quat_wxyz": _np(state.quat[:, 0]),
    }


def policy_inputs(env: Any, obs: Any, hidden: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Inputs of ``policy.onnx`` for the env's current state and observation ``obs``.

    ``obs`` is the env's observation (tensor or dict, or the ``obs`` output of
    ``observation.onnx`` as the state vector); ``hidden`` the recurrent state ``[1, N, H]``.
    """
    core = _core(env)
    if isinstance(obs, dict):
        state, perception = obs["state"], obs.get("perception")
    else:
        state, perception = obs, None
    out = {"state": state if isinstance(state, np.ndarray) else _np(state)}
    if perception is not None:
        p = perception if isinstance(perception, np.ndarray) else _np(perception)
        out["perception"] = p.reshape(p.shape[0], *_perception_shape(core))
    if hidden is not None:
        out["hidden_in"] = hidden
    if core.model.family == "point_mass":
        s = core.state
        mode = core.model.align_yaw
        if mode == "vel_ema":
            heading = s.vel_ema
        elif mode == "velocity":
            heading = s.velocity
        else:
            heading = core.task.heading(s, core.task_state)
        c, sn = s.yaw_cos_sin()
        c, sn = c[:, 0], sn[:, 0]
        zero, one = torch.zeros_like(c), torch.ones_like(c)
        rz = torch.stack((c, -sn, zero, sn, c, zero, zero, zero, one), -1).reshape(-1, 3, 3)
        out.update(
            orientation=_np(heading[:, 0]),
            Rz=_np(rz),
            min_action=_np(core.action_low[:, 0]),
            max_action=_np(core.action_high[:, 0]),
        )
    return out


def world_to_action_frame(env: Any, action_w: np.ndarray) -> Tensor:
    """Physical point-mass command in the env's action frame from the world command ``[N, 3]``.

    For :meth:`step_physical` of a simulator that runs a point-mass ``policy.onnx``.
    """
    core = _core(env)
    u = torch.as_tensor(action_w, device=core.device, dtype=core.dtype)
    if core.model.family != "point_mass" or core.model.action_frame == "world":
        return u
    c, s = core.state.yaw_cos_sin()
    return rotate_z_cs(c[:, 0], -s[:, 0], u)


def onnx_session(path: str | os.PathLike, threads: int = 1) -> Any:
    """An onnxruntime CPU session with ``threads`` non-spinning threads.

    A spinning ORT thread pool (the default) starves a simulator running in the same process.

    Raises:
        ExportFormatError: the file is missing, empty, or onnxruntime cannot load it
            (truncated, not ONNX, ...).

    """
    import onnxruntime as ort

    p = check_file(path, "ONNX model")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(os.fspath(p), options, providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime's load errors share no base class below Exception
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ExportFormatError(p, f"onnxruntime cannot load this ONNX model ({reason})") from err


def _check_session_contract(session: Any, path: Path, contract: dict[str, Any]) -> None:
    """The contract embedded in an ONNX file is the export folder's ``contract.json``."""
    text = session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
    if text is None:
        raise ExportFormatError(
            path, f"no {METADATA_KEY!r} metadata entry (truncated, or not written by export_onnx)"
        )
    if parse_contract(text, path, f"its {METADATA_KEY!r} metadata entry: ") != contract:
        problem = f"its contract differs from {CONTRACT_FILE} beside it (different exports?)"
        raise ExportFormatError(path, problem)


def _open_export(folder: Path) -> tuple[dict[str, Any], Any, Any]:
    """The contract and the policy and observation sessions of an export folder, checked."""
    contract = load_contract(folder)
    sessions = []
    for name in (POLICY_FILE, OBSERVATION_FILE):
        session = onnx_session(folder / name)
        _check_session_contract(session, folder / name, contract)
        sessions.append(session)
    return contract, sessions[0], sessions[1]


@torch.no_grad()
def evaluate_onnx(
    path: str | os.PathLike, env: Any, episodes: int = 64, seed: int | None = None
) -> dict[str, float]:
    """Run an exported policy with onnxruntime in ``env``; success rate, return and length.

    Every step evaluates ``observation.onnx`` on the measured state, feeds its output (and the
    perception image) to ``policy.onnx`` and steps the env with the physical command, so the
    whole deployed chain is exercised. Episodes are counted as
    :func:`diffaero_envs.learners.evaluate_policy` counts them (each env contributes its first
    ``⌈episodes / N⌉``), so both give the same numbers for the same policy and seed.

    Raises:
        ExportFormatError: a file of the export is missing or invalid (see
            :func:`load_contract`, :func:`onnx_session`), or an ONNX file's embedded contract
            is missing or differs from ``contract.json`` (files of different exports).

    """
    folder = Path(path)
    folder = folder if folder.is_dir() else folder.parent
    contract, policy, observation = _open_export(folder)
    core = _core(env)
    obs, _ = env.reset(seed=seed)
    n = int(core.num_envs)
    rnn = contract.get("rnn")
    hidden = np.zeros((1, n, rnn["hidden_size"]), np.float32) if rnn else None
    rounds = max(1, math.ceil(episodes / n))
    counts = np.zeros(n, dtype=np.int64)
    sums = {k: np.zeros(n) for k in ("success", "return", "length")}
    names = [o.name for o in policy.get_outputs()]
    for step in range(rounds * int(core.max_steps) + 1):
        state = observation.run(None, observation_inputs(env))[0]
        feed = dict(obs) if isinstance(obs, dict) else {}
        feed["state"] = state
        out = dict(zip(names, policy.run(None, policy_inputs(env, feed, hidden)), strict=True))
        obs, _, _, _, info = env.step_physical(world_to_action_frame(env, out["action"]))
        done = info["_episode_stats"].cpu().numpy()
        take = done & (counts < rounds)
        for k in sums:
            sums[k] += np.where(take, info["episode_stats"][k].double().cpu().numpy(), 0.0)
        counts += done
        if hidden is not None:
            reset = info["reset_mask"].cpu().numpy()
            hidden = np.where(reset[None, :, None], 0.0, out["hidden_out"]).astype(np.float32)
        if step % 16 == 15 and bool((counts >= rounds).all()):
            break
    total = max(int(np.minimum(counts, rounds).sum()), 1)
    return {
        "success_rate": float(sums["success"].sum() / total),
        "return": float(sums["return"].sum() / total),
        "length": float(sums["length"].sum() / total),
        "episodes": float(total),
    }
