"""Export the scene of one env as a Gazebo SDF world (software-in-the-loop testing).

:func:`export_scene_sdf` writes the enabled obstacles of one env of an Obstacle Avoidance task
(spheres, boxes including room walls, cylinders), the ground and ceiling planes, and visual-only
markers at the start and target, so an exported policy can be flown in the very scene it was
evaluated on. :func:`read_scene_sdf` reads such a file back into numpy arrays in the layout of
:class:`diffaero_envs.scene.obstacles.Scene` (enabled primitives only, in storage order).

For Racing the world holds one static model ``gate_k`` per course gate (track order, the env's
fixed or sampled pose ``x y z 0 0 ψ``) made of the 4 bars of
:func:`diffaero_envs.scene.gates.gate_boxes` (the boxes ``RacingDepth`` ray-casts) as links
posed in the gate frame, the ground plane ``z = 0`` for ``RacingDepth`` only (Racing-v0 has no
floor), a start marker at the drone and a target marker at the target gate's centre. Racing-v0
counts any forward crossing of a gate's plane outside the diamond opening as a collision; the
bars are the physical part of that region. The figure-eight passes its centre gate twice, so
two of its models coincide.

Poses are ``x y z roll pitch yaw`` (SDF's fixed-axis XYZ = intrinsic ZYX, ``R = RotZ(ψ)
RotY(θ) RotX(φ)``, the package convention of SPEC.md 2.1); sizes are full extents (SDF box
``size``, cylinder ``length``) in meters.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import torch

from diffaero_envs.export import racing
from diffaero_envs.export.errors import ExportError, ExportFormatError
from diffaero_envs.export.files import check_file
from diffaero_envs.export.introspect import find_core, inner_task
from diffaero_envs.scene.gates import BAR_THICKNESS, gate_boxes

SDF_VERSION = "1.9"
PLANE_EXTENT = 1000.0  # m, visual size of the ground and ceiling planes
SDF_HINT = "write it again with diffaero_envs.export.export_scene_sdf(env, env_index, path)"

__all__ = ["export_scene_sdf", "read_scene_sdf"]


def _f(x: float) -> str:
    return repr(float(x))


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """ZYX ``(roll, pitch, yaw)`` of a rotation matrix."""
    pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw


def _rotmat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``RotZ(yaw) RotY(pitch) RotX(roll)``."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _model(world: ET.Element, name: str, pose: str, geometry: ET.Element, collide: bool) -> None:
    model = ET.SubElement(world, "model", name=name)
    ET.SubElement(model, "static").text = "true"
    ET.SubElement(model, "pose").text = pose
    link = ET.SubElement(model, "link", name="link")
    parts = ("collision", "visual") if collide else ("visual",)
    for part in parts:
        el = ET.SubElement(link, part, name=part)
        el.append(geometry)


def _geometry(kind: str, **values: str) -> ET.Element:
    geom = ET.Element("geometry")
    shape = ET.SubElement(geom, kind)
    for k, v in values.items():
        ET.SubElement(shape, k).text = v
    return geom


def _pose(p: np.ndarray, rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> str:
    return " ".join(_f(v) for v in (*p, *rpy))


def _plane(world: ET.Element, name: str, z: float) -> None:
    normal = "0 0 1" if name == "ground_plane" else "0 0 -1"
    geom = _geometry("plane", normal=normal, size=f"{PLANE_EXTENT} {PLANE_EXTENT}")
    _model(world, name, _pose(np.array([0.0, 0.0, float(z)])), geom, True)


def _obstacles(world: ET.Element, scene: Any, i: int) -> None:
    """The enabled obstacles of env ``i`` of an obstacle :class:`Scene` and its planes."""

    def row(x: Any) -> np.ndarray:
        return x[i].detach().cpu().double().numpy()

    for name, z in (("ground_plane", row(scene.ground_z)), ("ceiling", row(scene.ceiling_z))):
        if np.isfinite(z):
            _plane(world, name, float(z))
    for k in np.flatnonzero(row(scene.sphere_enabled)):
        geom = _geometry("sphere", radius=_f(row(scene.sphere_radius)[k]))
        _model(world, f"sphere_{k}", _pose(row(scene.sphere_center)[k]), geom, True)
    centers, halves, rots = row(scene.box_center), row(scene.box_half), row(scene.box_rot)
    for k in np.flatnonzero(row(scene.box_enabled)):
        size = " ".join(_f(2.0 * h) for h in halves[k])
        pose = _pose(centers[k], _rpy(rots[k]))
        _model(world, f"box_{k}", pose, _geometry("box", size=size), True)
    radius, half_h = row(scene.cyl_radius), row(scene.cyl_half_height)
    for k in np.flatnonzero(row(scene.cyl_enabled)):
        geom = _geometry("cylinder", radius=_f(radius[k]), length=_f(2.0 * half_h[k]))
        _model(world, f"cylinder_{k}", _pose(row(scene.cyl_center)[k]), geom, True)


def _gate_model(world: ET.Element, k: int, pose: np.ndarray, opening: float) -> None:
    """Static model ``gate_k``: the 4 bars of :func:`gate_boxes` as links in the gate frame."""
    zero = torch.zeros(1, 3, dtype=torch.float64)
    centres, sizes, angles = (x.numpy() for x in gate_boxes(zero, zero[:, 0], opening))
    model = ET.SubElement(world, "model", name=f"gate_{k}")
    ET.SubElement(model, "static").text = "true"
    ET.SubElement(model, "pose").text = _pose(pose[:3], (0.0, 0.0, float(pose[3])))
    for j in range(centres.shape[0]):
        link = ET.SubElement(model, "link", name=f"bar_{j}")
        ET.SubElement(link, "pose").text = _pose(centres[j], tuple(angles[j]))
        size = " ".join(_f(v) for v in sizes[j])
        for part in ("collision", "visual"):
            ET.SubElement(link, part, name=part).append(_geometry("box", size=size))


def _gates(world: ET.Element, task: Any, task_state: Any, i: int) -> np.ndarray:
    """The gates of env ``i`` (and the depth variant's ground); returns the target gate's centre."""
    table = task.course_table(task_state, i).detach().cpu().double().numpy()  # [G, 9]
    if task_state.course is None:  # the fixed course: its exact yaws
        yaw = task.base_course[:, 3].detach().cpu().double().numpy()
    else:
        yaw = np.arctan2(table[:, 4], table[:, 3])
    if racing.is_depth(task):  # the rendered, solid ground of RacingDepth
        _plane(world, "ground_plane", 0.0)
    for k in range(table.shape[0]):
        _gate_model(world, k, np.append(table[k, :3], yaw[k]), float(task.config.opening))
    return table[int(task_state.target[i, 0]), :3]


def export_scene_sdf(env: Any, env_index: int, path: str | os.PathLike) -> Path:
    """Write the scene of env ``env_index`` as an SDF world file at ``path``; returns the path.

    The drone's current position is marked as the start (call it right after ``reset``) and
    the task target (for racing: the target gate's centre) as the target. Obstacle Avoidance:
    only enabled obstacles are written, one static model each (``sphere_k``, ``box_k``,
    ``cylinder_k`` with k the storage index). Racing: one model ``gate_k`` per course gate.

    Raises:
        ExportError: the task has no obstacle scene or gates, or ``env_index`` is out of range.

    """
    core = find_core(env)
    task = inner_task(core)
    task_state = getattr(core.task_state, "inner", core.task_state)
    scene = getattr(task_state, "scene", None)
    if scene is None and not racing.is_racing(task):
        raise ExportError(f"{type(task).__name__} has no obstacle scene to export")
    if not 0 <= env_index < core.num_envs:
        raise ExportError(f"env_index must be in [0, {core.num_envs}), got {env_index}")
    i = int(env_index)
    sdf = ET.Element("sdf", version=SDF_VERSION)
    world = ET.SubElement(sdf, "world", name=f"diffaero_env_{i}")
    ET.SubElement(world, "gravity").text = "0 0 -9.81"
    if scene is not None:
        _obstacles(world, scene, i)
        target = task_state.target[i, 0].detach().cpu().double().numpy()
    else:
        target = _gates(world, task, task_state, i)
    start = core.state.position[i, 0].detach().cpu().double().numpy()
    for name, p in (("start_marker", start), ("target_marker", target)):
        _model(world, name, _pose(p), _geometry("sphere", radius="0.25"), False)
    ET.indent(sdf)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(sdf).write(out, encoding="utf-8", xml_declaration=True)
    return out


def _floats(el: ET.Element, tag: str, n: int, default: str | None = None) -> np.ndarray:
    """The ``n`` finite numbers of child ``tag`` of ``el`` (``ValueError`` naming the tag)."""
    text = el.findtext(tag, default)
    if text is None:
        raise ValueError(f"no <{tag}>")
    try:
        values = np.array([float(v) for v in text.split()])
    except ValueError:
        raise ValueError(f"<{tag}> {text.strip()!r} is not {n} numbers") from None
    if values.shape != (n,) or not np.isfinite(values).all():
        raise ValueError(f"<{tag}> {text.strip()!r} is not {n} finite numbers")
    return values


def _read_gate(model: ET.Element, pose: np.ndarray, out: dict[str, list[Any]]) -> None:
    """Append one ``gate_k`` model: its pose, opening and its bars' world boxes."""
    links = model.findall("link")
    if not links:
        raise ValueError("a gate without bars (no <link>)")
    out["gate_pos"].append(pose[:3])
    out["gate_yaw"].append(pose[5])
    rot = _rotmat(*pose[3:6])
    for link in links:
        local = _floats(link, "pose", 6, "0 0 0 0 0 0")
        size = _floats(link, "visual/geometry/box/size", 3)
        out["gate_bar_center"].append(pose[:3] + rot @ local[:3])
        out["gate_bar_half"].append(0.5 * size)
        out["gate_bar_rot"].append(rot @ _rotmat(*local[3:6]))
    # the bars' long side is opening·√2 + thickness (scene.gates.gate_boxes)
    out["gate_opening"].append((size[1] - BAR_THICKNESS) / math.sqrt(2.0))


def _read_primitive(kind: str, model: ET.Element, pose: np.ndarray, out: dict[str, list]) -> None:
    """Append one ``sphere_k``, ``box_k`` or ``cylinder_k`` model."""
    shape = f"link/visual/geometry/{kind}"
    if kind == "sphere":
        out["sphere_center"].append(pose[:3])
        out["sphere_radius"].append(float(_floats(model, f"{shape}/radius", 1)[0]))
    elif kind == "box":
        out["box_center"].append(pose[:3])
        out["box_half"].append(0.5 * _floats(model, f"{shape}/size", 3))
        out["box_rot"].append(_rotmat(*pose[3:6]))
    else:
        out["cyl_center"].append(pose[:3])
        out["cyl_radius"].append(float(_floats(model, f"{shape}/radius", 1)[0]))
        out["cyl_half_height"].append(0.5 * float(_floats(model, f"{shape}/length", 1)[0]))


_PREFIX = {"sphere": "sphere", "box": "box", "cylinder": "cyl", "gate": "gate"}


def _read_model(model: ET.Element, out: dict[str, list], result: dict[str, Any]) -> None:
    """One ``<model>`` of an exported world into ``out`` (lists) or ``result`` (planes, markers)."""
    name = model.get("name", "")
    pose = _floats(model, "pose", 6, "0 0 0 0 0 0")
    kind, _, index = name.rpartition("_")
    if name == "ground_plane":
        result["ground_z"] = pose[2]
    elif name == "ceiling":
        result["ceiling_z"] = pose[2]
    elif name in ("start_marker", "target_marker"):
        result[name.split("_")[0]] = pose[:3]
    elif kind in _PREFIX:
        if not index.isdigit():
            raise ValueError(f"the index {index!r} after {kind}_ is not a storage index")
        out[f"{_PREFIX[kind]}_index"].append(int(index))
        if kind == "gate":
            _read_gate(model, pose, out)
        else:
            _read_primitive(kind, model, pose, out)


def _world(path: Path) -> ET.Element:
    """The ``<world>`` of an SDF file, or :class:`ExportFormatError`."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise ExportFormatError(
            path, f"not well-formed XML, so not an SDF world (truncated? {err})", SDF_HINT
        ) from err
    if root.tag != "sdf":
        raise ExportFormatError(path, f"the root element is <{root.tag}>, not <sdf>", SDF_HINT)
    world = root.find("world")
    if world is None:
        raise ExportFormatError(path, "the <sdf> element has no <world>", SDF_HINT)
    return world


def read_scene_sdf(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a world written by :func:`export_scene_sdf` back into arrays.

    Returns ``sphere_index``, ``sphere_center [S, 3]``, ``sphere_radius [S]``, ``box_index``,
    ``box_center [B, 3]``, ``box_half [B, 3]``, ``box_rot [B, 3, 3]``, ``cyl_index``,
    ``cyl_center [C, 3]``, ``cyl_radius [C]``, ``cyl_half_height [C]``, ``ground_z``,
    ``ceiling_z`` (±inf when absent), ``start [3]`` and ``target [3]`` (float64), with the
    ``*_index`` arrays holding the storage indices of the enabled primitives. Racing gates:
    ``gate_index [G]`` (track order), ``gate_pos [G, 3]``, ``gate_yaw [G]``, ``gate_opening
    [G]`` and the world boxes of their bars ``gate_bar_center``, ``gate_bar_half [4G, 3]``,
    ``gate_bar_rot [4G, 3, 3]`` (gate-major, as :func:`~diffaero_envs.scene.gates.gate_boxes`).
    Models with other names are ignored.

    Raises:
        ExportFormatError: the file is missing, empty, not well-formed XML, not an SDF world,
            has no start or target marker, or a model lacks a field or has a malformed one.

    """
    p = check_file(path, "SDF world", SDF_HINT)
    world = _world(p)
    out: dict[str, list[Any]] = {k: [] for k in (
        "sphere_index", "sphere_center", "sphere_radius", "box_index", "box_center", "box_half",
        "box_rot", "cyl_index", "cyl_center", "cyl_radius", "cyl_half_height", "gate_index",
        "gate_pos", "gate_yaw", "gate_opening", "gate_bar_center", "gate_bar_half",
        "gate_bar_rot")}  # fmt: skip
    result: dict[str, Any] = {"ground_z": -math.inf, "ceiling_z": math.inf}
    for model in world.findall("model"):
        try:
            _read_model(model, out, result)
        except ValueError as err:
            raise ExportFormatError(p, f"model {model.get('name', '')!r}: {err}", SDF_HINT) from err
    missing = [m for m in ("start", "target") if m not in result]
    if missing:
        names = " and ".join(f"{m}_marker" for m in missing)
        raise ExportFormatError(p, f"no {names} model (not written by export_scene_sdf?)", SDF_HINT)
    shapes = {"center": (0, 3), "half": (0, 3), "rot": (0, 3, 3), "pos": (0, 3)}
    for k, v in out.items():
        empty = shapes.get(k.rsplit("_", 1)[1], (0,))
        dtype = np.int64 if k.endswith("index") else np.float64
        result[k] = np.asarray(v, dtype=dtype) if v else np.zeros(empty, dtype=dtype)
    return result
