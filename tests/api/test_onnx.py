"""ONNX export (SPEC.md 10): onnxruntime parity, simulator success rate, contract, errors.

Each architecture is exported once per module (exports take seconds); networks are small.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

import diffaero_envs  # noqa: E402,F401
from diffaero_envs.config import build_config  # noqa: E402
from diffaero_envs.dynamics.point_mass import point_mass_attitude  # noqa: E402
from diffaero_envs.export import (  # noqa: E402
    ExportError,
    ExportFormatError,
    evaluate_onnx,
    export_onnx,
    export_scene_sdf,
    load_contract,
    observation_inputs,
    policy_inputs,
    read_scene_sdf,
    world_to_action_frame,
)
from diffaero_envs.export.onnx import METADATA_KEY  # noqa: E402
from diffaero_envs.learners import evaluate_policy  # noqa: E402
from diffaero_envs.learners.networks import Actor, Network, Normalizer  # noqa: E402

EPS32 = float(torch.finfo(torch.float32).eps)
# onnxruntime (MLAS kernels) and torch (ATen's AVX-512, AVX2 or plain "default" kernels)
# compute the same float32 graphs with different SIMD widths, FMA contraction and summation
# orders, so they agree to rounding, not to the bit. An output's rounding error is a few
# float32 ulps of the magnitude it is computed from: ~1 for tanh / GRU values, the action
# bounds (up to ~40 m/s^2) for physical commands, where a fixed 1e-5 is only ~2 ulps. The worst
# seen, on AVX2 and with ATEN_CPU_CAPABILITY=default, is ~10 ulps of that magnitude (the CNN's
# long dot products). 128 ulps (1.5e-5 relative) leaves ~12x headroom for other CPUs and is
# still ~1000x below the errors of real bugs (a wrong frame, slice, bound or a missing tanh).
ULPS = 128
RTOL = ULPS * EPS32
HIDDEN = 32  # GRU width of the test networks (SPEC default 512; the width is a parameter)

# arch -> (env id, env kwargs, encoder, stochastic)
CASES = {
    "mlp": (
        "DiffAero/PositionControl-v0",
        {"dynamics": "quad", "last_action_in_obs": True},
        "mlp",
        False,
    ),
    "cnn": ("DiffAero/ObstacleAvoidance-v0", {"imu_in_obs": True}, "cnn", True),
    "rnn": ("DiffAero/PositionControl-v0", {"obs_frame": "world"}, "rnn", True),
    "rcnn": ("DiffAero/ObstacleAvoidance-v0", {}, "rcnn", False),
    # racing (SPEC.md 7.4): gate-frame state (random courses: gate yaws from the gate table),
    # depth image with the point-mass z_B and with the quadrotor's quaternion
    "racing_mlp": (
        "DiffAero/Racing-v0",
        {"random_course": True, "last_action_in_obs": True},
        "mlp",
        True,
    ),
    "racing_cnn": ("DiffAero/RacingDepth-v0", {"imu_in_obs": True}, "cnn", False),
    "racing_rcnn": ("DiffAero/RacingDepth-v0", {"dynamics": "quad"}, "rcnn", True),
}


CASES_DIM = {"rnn": 10}  # state width of the normalized case (world frame, point mass)


def _make_env(arch: str, num_envs: int = 7):
    env_id, kw, _, _ = CASES[arch]
    return gym.make_vec(env_id, num_envs=num_envs, seed=0, **kw)


def _session(path: Path):
    # one non-spinning thread: ORT's spinning pool would starve the PyTorch reference
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


class Exported:
    """One exported architecture: env, actor, paths, sessions."""

    def __init__(self, arch: str, root: Path) -> None:
        _, _, encoder, stochastic = CASES[arch]
        self.arch = arch
        self.env = _make_env(arch)
        gen = torch.Generator().manual_seed(1)
        normalizer = None
        if arch == "rnn":  # running state normalization, embedded in the exported graph
            normalizer = Normalizer(CASES_DIM[arch])
            normalizer.mean.uniform_(-1.0, 1.0, generator=gen)
            normalizer.var.uniform_(0.5, 2.0, generator=gen)
        net = Network(
            self.env.single_observation_space, self.env.single_action_space.shape[-1], encoder,
            hidden_sizes=(32,), rnn_hidden=HIDDEN, generator=gen, out_gain=1.0,
            normalizer=normalizer,
        )  # fmt: skip
        self.actor = Actor(net, stochastic)
        self.paths = export_onnx(
            self.actor, self.env, root / arch, training={"algorithm": "none", "seed": 1}
        )
        self.policy = _session(self.paths["policy"])
        self.observation = _session(self.paths["observation"])
        self.recurrent = net.recurrent
        self.point_mass = self.env.core.model.family == "point_mass"

    def reference(self, inputs: dict[str, np.ndarray]) -> list[np.ndarray]:
        """The policy outputs computed with PyTorch (independently of the export graph)."""
        t = {k: torch.from_numpy(v) for k, v in inputs.items()}
        obs = t["state"]
        if "perception" in t:
            obs = {"state": t["state"], "perception": t["perception"].unsqueeze(1)}
        with torch.no_grad():
            if self.recurrent:
                mean, h = self.actor.net.step(obs, t["hidden_in"][0])
                a = torch.tanh(mean)
            else:
                a, h = self.actor(obs), None
            core = self.env.core
            if self.point_mass:
                lo, hi = t["min_action"], t["max_action"]
                u = lo + (hi - lo) * (a + 1.0) / 2.0
                if core.model.action_frame == "local":
                    u = torch.einsum("bij,bj->bi", t["Rz"], u)
                outs = [u, point_mass_attitude(u, t["orientation"]), u.norm(dim=-1)]
            else:
                lo, hi = core.action_low[0, 0], core.action_high[0, 0]
                outs = [lo + (hi - lo) * (a + 1.0) / 2.0]
        if h is not None:
            outs.append(h.unsqueeze(0))
        return [o.numpy() for o in outs]

    def action_bound(self, inputs: dict[str, np.ndarray]) -> float:
        """The largest physical action bound: the magnitude commands are computed from."""
        if self.point_mass:
            lo, hi = inputs["min_action"], inputs["max_action"]
        else:
            lo, hi = self.env.core.action_low.numpy(), self.env.core.action_high.numpy()
        return float(max(np.abs(lo).max(), np.abs(hi).max()))

    def random_inputs(self, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Random inputs of ``policy.onnx`` at batch size ``batch``."""
        out: dict[str, np.ndarray] = {}
        for i in self.policy.get_inputs():
            shape = [batch if d == "batch" else d for d in i.shape]
            if i.name == "perception":
                x = rng.uniform(0.0, 1.0, shape)
            elif i.name == "Rz":
                yaw = rng.uniform(-math.pi, math.pi, batch)
                c, s, z, o = np.cos(yaw), np.sin(yaw), np.zeros(batch), np.ones(batch)
                x = np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(batch, 3, 3)
            elif i.name == "min_action":
                axy = rng.uniform(10, 20, batch)
                x = np.stack([-axy, -axy, np.zeros(batch)], -1)
            elif i.name == "max_action":
                axy, az = -out["min_action"][:, 0], rng.uniform(25, 40, batch)
                x = np.stack([axy, axy, az], -1)
            else:
                x = rng.normal(0.0, 1.0, shape)
            out[i.name] = np.ascontiguousarray(x, dtype=np.float32)
        return out


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    # small networks on a shared CPU: one intra-op thread is ~10x faster than a contended pool
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("onnx")


_CACHE: dict[str, Exported] = {}


@pytest.fixture(scope="module")
def exported(root: Path):
    def get(arch: str) -> Exported:
        if arch not in _CACHE:
            _CACHE[arch] = Exported(arch, root)
        return _CACHE[arch]

    yield get
    _CACHE.clear()


def assert_float32_close(actual: Any, expected: Any, scale: float = 1.0, what: str = "") -> None:
    """``|actual - expected| <= RTOL * (|expected| + m)``, ``m = max(1, scale, max |expected|)``.

    ``scale``: the magnitude the values are computed from when it exceeds the values'
    own (a small command from large action bounds).
    """
    e = torch.as_tensor(np.asarray(expected))
    magnitude = max(1.0, float(scale), float(e.abs().max()))
    torch.testing.assert_close(
        torch.as_tensor(np.asarray(actual)), e, rtol=RTOL, atol=RTOL * magnitude,
        msg=lambda m: f"{what} (atol = {ULPS} ulps of {magnitude:.3g}): {m}",
    )  # fmt: skip


def assert_outputs_close(ex: Exported, inputs: dict, actual: list, expected: list) -> None:
    """All policy outputs of ``ex``; commands (and their norm) scaled by the action bounds."""
    assert len(actual) == len(expected)
    commands = {0, 2} if ex.point_mass else {0}  # action, acc_norm; not quat_wxyz_cmd, hidden
    bound = ex.action_bound(inputs)
    for i, (a, e) in enumerate(zip(actual, expected, strict=True)):
        assert_float32_close(a, e, bound if i in commands else 1.0, f"{ex.arch} output {i}")


@pytest.mark.parametrize("arch", list(CASES))
def test_random_inputs_match_pytorch(exported, arch: str) -> None:
    ex = exported(arch)
    rng = np.random.default_rng(0)
    for batch in (1, 7):
        for _ in range(64 // batch if not ex.recurrent else 4):
            inputs = ex.random_inputs(batch, rng)
            if not ex.recurrent:
                assert_outputs_close(ex, inputs, ex.policy.run(None, inputs), ex.reference(inputs))
                continue
            hidden = np.zeros((1, batch, HIDDEN), np.float32)
            hidden_ref = hidden.copy()
            for _ in range(10):  # chained steps: hidden_out fed back
                step = ex.random_inputs(batch, rng)
                out = ex.policy.run(None, {**step, "hidden_in": hidden})
                ref = ex.reference({**step, "hidden_in": hidden_ref})
                assert_outputs_close(ex, step, out, ref)
                hidden, hidden_ref = out[-1], ref[-1]


@pytest.mark.parametrize("arch", list(CASES))
def test_real_observations_match_pytorch_and_env(exported, arch: str) -> None:
    ex = exported(arch)
    env = ex.env
    obs, _ = env.reset(seed=3)
    gen = torch.Generator().manual_seed(0)
    hidden = np.zeros((1, env.num_envs, HIDDEN), np.float32) if ex.recurrent else None
    hidden_ref = None if hidden is None else hidden.copy()
    for _ in range(12):
        state = obs["state"] if isinstance(obs, dict) else obs
        obs_onnx = ex.observation.run(None, observation_inputs(env))[0]
        assert_float32_close(obs_onnx, state.numpy(), what=f"{arch} observation")
        inputs = policy_inputs(env, obs, hidden)
        out = ex.policy.run(None, inputs)
        ref = ex.reference({**inputs, **({"hidden_in": hidden_ref} if ex.recurrent else {})})
        assert_outputs_close(ex, inputs, out, ref)
        if ex.recurrent:
            hidden, hidden_ref = out[-1], ref[-1]
        # the exported command is the env's physical action of the PyTorch policy
        with torch.no_grad():
            if ex.recurrent:
                o = obs
                if isinstance(obs, dict):
                    o = {"state": obs["state"], "perception": obs["perception"]}
                a = torch.tanh(ex.actor.net.step(o, torch.from_numpy(inputs["hidden_in"][0]))[0])
            else:
                a = ex.actor(obs)
        u = env.core.rescale_action(a)
        bound = ex.action_bound(inputs)
        assert_float32_close(world_to_action_frame(env, out[0]), u, bound, f"{arch} command")
        noisy = (a + 0.3 * torch.randn(a.shape, generator=gen)).clamp(-1, 1)
        obs, *_ = env.step(noisy)


@pytest.mark.parametrize("arch", list(CASES))
def test_contract_round_trips_and_matches_env(exported, arch: str) -> None:
    ex = exported(arch)
    env = ex.env
    contract = load_contract(ex.paths["policy"].parent)
    assert contract == json.loads(ex.paths["contract"].read_text())
    for key in ("policy", "observation"):
        assert load_contract(ex.paths[key]) == contract
        meta = _session(ex.paths[key]).get_modelmeta().custom_metadata_map
        assert json.loads(meta["diffaero_contract"]) == contract
        assert not Path(str(ex.paths[key]) + ".data").exists()
    assert contract["quaternion"]["order"] == "wxyz"
    assert contract["dt"] == pytest.approx(1 / 30)
    assert contract["task"] == CASES[arch][0]
    assert contract["training"] == {"algorithm": "none", "seed": 1}
    assert contract["observation"]["normalization"] == ("embedded" if arch == "rnn" else "none")
    config = env.core.config  # recorded nested, as spelled, and builds again
    assert contract["config"]["imu"] == dataclasses.asdict(config.imu)
    assert build_config(type(config), contract["config"]).imu == config.imu
    space = env.single_observation_space
    state_space = space["state"] if isinstance(space, gym.spaces.Dict) else space
    layout = contract["observation"]["layout"]
    assert layout[0]["slice"][0] == 0
    assert all(a["slice"][1] == b["slice"][0] for a, b in zip(layout, layout[1:], strict=False))
    assert layout[-1]["slice"][1] == state_space.shape[-1] == contract["observation"]["dim"]
    names = [e["name"] for e in layout]
    expected = {
        "mlp": ["target_vel", "quat_wxyz", "velocity", "last_action"],
        "cnn": ["target_vel", "z_B", "velocity", "imu_acc", "imu_gyro"],
        "rnn": ["target_vel", "quat_wxyz", "velocity"],
        "rcnn": ["target_vel", "z_B", "velocity"],
        "racing_mlp": ["gate_pos", "gate_vel", "gate_rpy", "next_gate_pos", "next_gate_dyaw",
                       "last_action"],
        "racing_cnn": ["z_B", "velocity", "imu_acc", "imu_gyro"],
        "racing_rcnn": ["quat_wxyz", "velocity"],
    }[arch]  # fmt: skip
    assert names == expected
    if isinstance(space, gym.spaces.Dict):
        h, w = space["perception"].shape[-2:]
        assert (contract["perception"]["H"], contract["perception"]["W"]) == (h, w)
    else:
        assert contract["perception"] is None
    assert contract["action"]["dim"] == env.single_action_space.shape[-1]
    assert (contract["rnn"] is not None) == ex.recurrent
    for key, sess in (("policy", ex.policy), ("observation", ex.observation)):
        io = contract["io"][key]
        assert [i["name"] for i in io["inputs"]] == [i.name for i in sess.get_inputs()]
        assert [o["name"] for o in io["outputs"]] == [o.name for o in sess.get_outputs()]
        for spec, actual in zip(io["inputs"], sess.get_inputs(), strict=True):
            assert spec["shape"] == actual.shape


def test_truncated_export_is_rejected(exported, tmp_path: Path) -> None:
    """Cuts of a real policy.onnx: in the weights, just before the metadata, inside it."""
    import shutil

    ex = exported("mlp")
    data = ex.paths["policy"].read_bytes()
    meta = data.index(METADATA_KEY.encode())  # metadata_props: written after the graph
    for name in ("observation.onnx", "contract.json"):
        shutil.copy(ex.paths[name.split(".")[0]], tmp_path / name)
    path = tmp_path / "policy.onnx"
    # meta - 5: the entry's field tag, length and key header; ORT loads that cut
    for cut in (16, len(data) // 2, meta - 5, len(data) - 1):
        path.write_bytes(data[:cut])
        for load in (load_contract, lambda p: evaluate_onnx(p.parent, ex.env, episodes=1)):
            with pytest.raises(ExportFormatError, match="policy.onnx: .*export_policy.py"):
                load(path)


class Controller(nn.Module):
    """A hand-made point-mass policy for local Position Control (reaches the target)."""

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        tvel, vel = obs[..., 0:3], obs[..., 6:9]
        acc = 2.0 * (tvel - vel)
        u = torch.cat([acc[..., :2] / 20.0, (acc[..., 2:] + 9.81) / 20.0 - 1.0], dim=-1)
        return u.clamp(-1.0, 1.0)


def _success_count(env, act, steps: int) -> tuple[int, int]:
    successes = episodes = 0
    obs, _ = env.reset(seed=11)
    for _ in range(steps):
        obs, _, _, _, info = act(obs)
        done = info["_episode_stats"]
        successes += int((info["episode_stats"]["success"] & done).sum())
        episodes += int(done.sum())
    return successes, episodes


def test_onnx_policy_in_simulator_matches_pytorch(tmp_path: Path) -> None:
    kw = dict(half_size=3.0, max_time=6.0, wait_before_truncate=1.0, randomize=False)
    env = gym.make_vec("DiffAero/PositionControl-v0", num_envs=16, seed=0, **kw)
    paths = export_onnx(Controller(), env, tmp_path)
    policy, observation = _session(paths["policy"]), _session(paths["observation"])
    steps = 2 * env.max_episode_steps
    controller = Controller()
    with torch.no_grad():
        torch_result = _success_count(env, lambda o: env.step(controller(o)), steps)

    def onnx_step(_obs):
        state = observation.run(None, observation_inputs(env))[0]
        action_w = policy.run(["action"], policy_inputs(env, state))[0]
        return env.step_physical(world_to_action_frame(env, action_w))

    onnx_result = _success_count(env, onnx_step, steps)
    assert torch_result[0] > 0
    assert onnx_result == torch_result
    # the library evaluation helpers agree as well
    reference = evaluate_policy(controller, env, episodes=32, seed=5)
    deployed = evaluate_onnx(tmp_path, env, episodes=32, seed=5)
    assert reference["success_rate"] > 0
    assert deployed["success_rate"] == reference["success_rate"]
    assert deployed["episodes"] == reference["episodes"]
    assert deployed["length"] == pytest.approx(reference["length"])


def test_mismatched_input_size_raises(tmp_path: Path) -> None:
    pc = gym.make_vec("DiffAero/PositionControl-v0", num_envs=2, seed=0)
    world = gym.make_vec("DiffAero/PositionControl-v0", num_envs=2, seed=0, obs_frame="world")
    net = Network(pc.single_observation_space, 3, "mlp", hidden_sizes=(8,))
    with pytest.raises(ExportError, match="state vector of 9 values.*has 10"):
        export_onnx(Actor(net, False), world, tmp_path / "a")
    with pytest.raises(ExportError, match="does not accept the env's observation"):
        export_onnx(nn.Sequential(nn.Linear(7, 3), nn.Tanh()), pc, tmp_path / "b")
    with pytest.raises(ExportError, match="outputs 4 actions"):
        export_onnx(nn.Sequential(nn.Linear(9, 4), nn.Tanh()), pc, tmp_path / "c")
    assert not (tmp_path / "a").exists()
    multi = gym.make_vec("DiffAero/MultiAgentPositionControl-v0", num_envs=1, seed=0)
    with pytest.raises(ExportError, match="single-agent"):
        export_onnx(nn.Sequential(nn.Linear(4, 4), nn.Tanh()), multi, tmp_path / "d")


@pytest.mark.parametrize(
    "env_id", ["DiffAero/ObstacleAvoidance-v0", "DiffAero/ObstacleAvoidanceRoom-v0"]
)
def test_scene_sdf_round_trips(tmp_path: Path, env_id: str) -> None:
    import xml.etree.ElementTree as ET

    env = gym.make_vec(env_id, num_envs=3, seed=4)
    env.reset(seed=4)
    k = 2
    path = export_scene_sdf(env, k, tmp_path / "world.sdf")
    root = ET.parse(path).getroot()
    assert root.tag == "sdf" and root.find("world") is not None
    scene = env.core.task_state.scene
    back = read_scene_sdf(path)

    def arr(x):
        return x[k].detach().double().numpy()

    models = [m.get("name") for m in root.find("world").findall("model")]
    for prefix, enabled, fields in (
        ("sphere", scene.sphere_enabled, {"center": scene.sphere_center,
                                          "radius": scene.sphere_radius}),
        ("box", scene.box_enabled, {"center": scene.box_center, "half": scene.box_half,
                                    "rot": scene.box_rot}),
        ("cyl", scene.cyl_enabled, {"center": scene.cyl_center, "radius": scene.cyl_radius,
                                    "half_height": scene.cyl_half_height}),
    ):  # fmt: skip
        idx = np.flatnonzero(arr(enabled))
        np.testing.assert_array_equal(back[f"{prefix}_index"], idx)
        name = "cylinder" if prefix == "cyl" else prefix
        assert sum(m.startswith(f"{name}_") for m in models) == len(idx)
        for field, value in fields.items():
            np.testing.assert_allclose(back[f"{prefix}_{field}"], arr(value)[idx], atol=1e-5)
    assert back["ground_z"] == pytest.approx(float(scene.ground_z[k]))
    room = "Room" in env_id
    assert math.isfinite(back["ceiling_z"]) == room
    if room:
        assert back["ceiling_z"] == pytest.approx(float(scene.ceiling_z[k]))
        assert len(back["box_index"]) >= 4  # the walls
    np.testing.assert_allclose(back["start"], arr(env.core.state.position)[0], atol=1e-6)
    np.testing.assert_allclose(back["target"], arr(env.core.task_state.target)[0], atol=1e-6)
    with pytest.raises(ExportError, match="env_index"):
        export_scene_sdf(env, 3, tmp_path / "x.sdf")
    with pytest.raises(ExportError, match="no obstacle scene"):
        export_scene_sdf(gym.make_vec("DiffAero/PositionControl-v0", num_envs=1), 0, path)
