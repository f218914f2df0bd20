"""ONNX export and SDF worlds of the racing tasks (SPEC.md 7.4, 10).

The network parity cases (MLP on Racing-v0, CNN / RCNN on RacingDepth-v0) are the ``racing_*``
entries of ``test_onnx.CASES``; this file checks the racing observation against the SPEC
formulas on random inputs, flies an exported gate controller with onnxruntime against PyTorch,
and round-trips the gates through an SDF world.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

import diffaero_envs  # noqa: E402,F401
from diffaero_envs.export import (  # noqa: E402
    evaluate_onnx,
    export_onnx,
    export_scene_sdf,
    load_contract,
    observation_inputs,
    onnx_session,
    policy_inputs,
    read_scene_sdf,
    world_to_action_frame,
)
from diffaero_envs.learners import evaluate_policy  # noqa: E402
from diffaero_envs.scene.gates import gate_boxes  # noqa: E402
from diffaero_envs.scene.obstacles import rotation_zyx  # noqa: E402

# onnxruntime's float32 graph against the float64 SPEC formulas: rounding error is a few
# float32 ulps of each entry's magnitude (the worst seen is ~2 ulps; asin near the ±80° pitch
# limit amplifies by ~6). 128 ulps (1.5e-5 relative) leaves headroom for other CPUs' kernels
# and is ~1000x below a real bug (a wrong frame, sign or angle convention). As test_onnx.ULPS.
RTOL = 128 * float(np.finfo(np.float32).eps)
GROUPS = [(0, 3), (3, 6), (6, 9), (9, 12), (12, 13)]  # layout entries: their own magnitudes
ANGLES = [6, 7, 8, 12]  # rpy_g and the next gate's yaw offset: compared modulo 2π
ENV_KW = dict(randomize=False, max_time=4.0)


class GateController(nn.Module):
    """A hand-made point-mass racing policy: fly 3 m/s at a point 0.6 m behind the target gate."""

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        pos, vel, yaw = obs[..., 0:3], obs[..., 3:6], obs[..., 8]  # gate frame, yaw ψ − ψ_g
        aim = pos + pos.new_tensor([0.6, 0.0, 0.0])
        acc = 4.0 * (3.0 * aim / aim.norm(dim=-1, keepdim=True).clamp_min(1.0) - vel)
        c, s = torch.cos(yaw), torch.sin(yaw)  # gate frame -> the drone's local frame
        ax, ay = c * acc[..., 0] + s * acc[..., 1], c * acc[..., 1] - s * acc[..., 0]
        u = torch.stack([ax / 20.0, ay / 20.0, (acc[..., 2] + 9.81) / 20.0 - 1.0], dim=-1)
        return u.clamp(-1.0, 1.0)  # nominal bounds: a_xy = 20, a_z in [0, 40] m/s^2


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    # small networks on a shared CPU: one intra-op thread is ~10x faster than a contended pool
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def deployed(tmp_path_factory: pytest.TempPathFactory):
    """Racing-v0 (point mass, nominal parameters) with the exported :class:`GateController`."""
    env = gym.make_vec("DiffAero/Racing-v0", num_envs=8, seed=0, **ENV_KW)
    folder = tmp_path_factory.mktemp("racing_onnx")
    paths = export_onnx(GateController(), env, folder, training={"algorithm": "hand-made"})
    return env, paths, onnx_session(paths["policy"]), onnx_session(paths["observation"])


def _rot_z(yaw: np.ndarray) -> np.ndarray:
    c, s, z, o = np.cos(yaw), np.sin(yaw), np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(-1, 3, 3)


def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q.T
    return np.stack(
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1,
    ).reshape(-1, 3, 3)  # fmt: skip


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.remainder(a + math.pi, 2 * math.pi) - math.pi


def _spec_observation(x: dict[str, np.ndarray]) -> np.ndarray:
    """The 13-value observation of SPEC.md 7.4 in float64, from rotation matrices."""
    x = {k: v.astype(np.float64) for k, v in x.items()}
    r_wg = _rot_z(x["gate_yaw"]).transpose(0, 2, 1)
    m = r_wg @ _quat_to_rot(x["quat_wxyz"])
    rpy = np.stack(
        [np.arctan2(m[:, 2, 1], m[:, 2, 2]), np.arcsin(-m[:, 2, 0]),
         np.arctan2(m[:, 1, 0], m[:, 0, 0])], -1,
    )  # fmt: skip
    parts = [
        np.einsum("bij,bj->bi", r_wg, x["gate_pos_w"] - x["p_w"]),
        np.einsum("bij,bj->bi", r_wg, x["v_w"]),
        rpy,
        np.einsum("bij,bj->bi", r_wg, x["next_gate_pos_w"] - x["gate_pos_w"]),
        _wrap(x["next_gate_yaw"] - x["gate_yaw"])[:, None],
    ]
    return np.concatenate(parts, -1)


def _random_measurements(batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random poses (pitch within ±80°, away from the ZYX singularity), gates and velocities."""
    roll, yaw = rng.uniform(-math.pi, math.pi, (2, batch))
    pitch = rng.uniform(-1.4, 1.4, batch)
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (np.cos, np.sin))
    quat = np.stack(
        [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
         cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1,
    )  # fmt: skip
    out = {
        "p_w": rng.uniform(-5, 5, (batch, 3)),
        "v_w": rng.normal(0, 3, (batch, 3)),
        "quat_wxyz": quat,
        "gate_pos_w": rng.uniform(-5, 5, (batch, 3)),
        "gate_yaw": rng.uniform(-math.pi, math.pi, batch),
        "next_gate_pos_w": rng.uniform(-5, 5, (batch, 3)),
        "next_gate_yaw": rng.uniform(-math.pi, math.pi, batch),
    }
    return {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in out.items()}


def test_racing_observation_matches_spec_on_random_inputs(deployed) -> None:
    _, _, _, observation = deployed
    rng = np.random.default_rng(0)
    for batch in (1, 7):
        for _ in range(64 // batch):
            x = _random_measurements(batch, rng)
            out = observation.run(None, x)[0]
            ref = _spec_observation(x)
            assert out.shape == (batch, 13)
            got = out.astype(np.float64)
            got[:, ANGLES] = ref[:, ANGLES] + _wrap(got[:, ANGLES] - ref[:, ANGLES])  # ±π cut
            for a, b in GROUPS:
                magnitude = max(1.0, float(np.abs(ref[:, a:b]).max()))
                torch.testing.assert_close(
                    torch.from_numpy(got[:, a:b]), torch.from_numpy(ref[:, a:b]),
                    rtol=RTOL, atol=RTOL * magnitude, msg=lambda m, a=a: f"obs[{a}:]: {m}",
                )  # fmt: skip


def test_racing_contract_describes_gate_inputs(deployed) -> None:
    env, paths, _, observation = deployed
    contract = load_contract(paths["observation"])
    assert contract == load_contract(paths["policy"]) == load_contract(paths["contract"])
    assert contract["task"] == "DiffAero/Racing-v0"
    assert contract["observation"]["frame"] == "gate"
    assert "RotZ(gate_yaw)^T" in contract["frames"]["gate"]
    layout = {e["name"]: e for e in contract["observation"]["layout"]}
    slices = {k: tuple(e["slice"]) for k, e in layout.items()}
    assert slices == {"gate_pos": (0, 3), "gate_vel": (3, 6), "gate_rpy": (6, 9),
                      "next_gate_pos": (9, 12), "next_gate_dyaw": (12, 13)}  # fmt: skip
    assert [layout[k]["grad"] for k in layout] == [True, True, False, False, False]
    inputs = contract["io"]["observation"]["inputs"]
    assert (
        [i["name"] for i in inputs]
        == [i.name for i in observation.get_inputs()]
        == ["p_w", "v_w", "quat_wxyz", "gate_pos_w", "gate_yaw", "next_gate_pos_w", "next_gate_yaw"]
    )
    assert {i["name"]: i["shape"] for i in inputs}["gate_yaw"] == ["batch"]
    gates = contract["config"]["gates"]
    assert np.allclose(gates, env.core.task.base_course.numpy())
    course = contract["racing"]
    assert course["course"] == gates and course["opening"] == env.core.task.config.opening
    assert course["random_course"] is False and "track order" in course["target_rule"]
    assert contract["training"] == {"algorithm": "hand-made"}
    assert contract["perception"] is None


def _episodes(env, act, steps: int) -> list[tuple[bool, int, int]]:
    """``(success, gates passed, length)`` of every episode that ends within ``steps``."""
    out = []
    obs, _ = env.reset(seed=11)
    for _ in range(steps):
        obs, _, _, _, info = act(obs)
        ep = info["episode_stats"]
        for i in torch.nonzero(info["_episode_stats"]).flatten().tolist():
            out.append((bool(ep["success"][i]), int(ep["n_passed_gates"][i]), int(ep["length"][i])))
    return out


def test_racing_onnx_policy_in_simulator_matches_pytorch(deployed) -> None:
    env, paths, policy, observation = deployed
    controller = GateController()
    steps = env.max_episode_steps + 1
    with torch.no_grad():
        reference = _episodes(env, lambda o: env.step(controller(o)), steps)

    def onnx_step(_obs):
        state = observation.run(None, observation_inputs(env))[0]
        action_w = policy.run(["action"], policy_inputs(env, state))[0]
        return env.step_physical(world_to_action_frame(env, action_w))

    deployed_episodes = _episodes(env, onnx_step, steps)
    assert len(reference) == env.num_envs
    assert sum(n for _, n, _ in reference) >= 2 * env.num_envs  # it does race
    assert deployed_episodes == reference
    torch_stats = evaluate_policy(controller, env, episodes=8, seed=5)
    onnx_stats = evaluate_onnx(paths["policy"].parent, env, episodes=8, seed=5)
    # Success is a full lap (SPEC.md 7.4), longer than these 4 s episodes: the passed gates
    # above show that it races; here both paths must agree.
    assert onnx_stats["success_rate"] == torch_stats["success_rate"]
    assert onnx_stats["length"] == pytest.approx(torch_stats["length"])
    assert onnx_stats["return"] == pytest.approx(torch_stats["return"], rel=1e-4, abs=1e-4)


def _bars_of(table: torch.Tensor, yaw: torch.Tensor, opening: float) -> list[np.ndarray]:
    """World boxes ``(centre, half size, rotation)`` of the bars of a gate table's gates."""
    centre, size, rpy = gate_boxes(table[:, :3].double(), yaw.double(), opening)
    return [centre.numpy(), 0.5 * size.numpy(), rotation_zyx(*rpy.unbind(-1)).numpy()]


@pytest.mark.parametrize(
    ("env_id", "kw"),
    [("DiffAero/Racing-v0", {}), ("DiffAero/RacingDepth-v0", {"random_course": True})],
)
def test_racing_scene_sdf_round_trips(tmp_path: Path, env_id: str, kw: dict) -> None:
    env = gym.make_vec(env_id, num_envs=3, seed=4, **kw)
    env.reset(seed=4)
    k = 2
    path = export_scene_sdf(env, k, tmp_path / "race.sdf")
    world = ET.parse(path).getroot().find("world")
    names = [m.get("name") for m in world.findall("model")]
    task, ts = env.core.task, env.core.task_state
    table = task.course_table(ts, k)
    g = table.shape[0]
    assert [n for n in names if n.startswith("gate_")] == [f"gate_{i}" for i in range(g)]
    assert all(len(world.find(f"model[@name='gate_{i}']").findall("link")) == 4 for i in range(g))
    back = read_scene_sdf(path)
    np.testing.assert_array_equal(back["gate_index"], np.arange(g))
    np.testing.assert_allclose(back["gate_pos"], table[:, :3].double().numpy(), atol=1e-6)
    yaw = torch.atan2(table[:, 4], table[:, 3]).double()
    np.testing.assert_allclose(_wrap(back["gate_yaw"] - yaw.numpy()), 0.0, atol=1e-6)
    np.testing.assert_allclose(back["gate_opening"], task.config.opening, atol=1e-9)
    # the bars are the boxes the depth variant ray-casts (scene.gates.gate_boxes)
    for got, want in zip(
        (back["gate_bar_center"], back["gate_bar_half"], back["gate_bar_rot"]),
        _bars_of(table, yaw, task.config.opening),
        strict=True,
    ):
        np.testing.assert_allclose(got, want, atol=1e-6)
    depth = "Depth" in env_id
    assert ("ground_plane" in names) == depth
    assert back["ground_z"] == (0.0 if depth else -math.inf)
    assert not back["box_index"].size and not back["sphere_index"].size
    np.testing.assert_allclose(back["start"], env.core.state.position[k, 0].numpy(), atol=1e-6)
    target = table[int(ts.target[k, 0]), :3].double().numpy()
    np.testing.assert_allclose(back["target"], target, atol=1e-6)
