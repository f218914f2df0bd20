"""Export loaders reject bad files with one error naming the file, the fault and the fix.

``load_contract``, ``onnx_session``, ``evaluate_onnx`` and ``read_scene_sdf`` on missing,
empty, truncated, foreign and wrong-schema files. No policy is exported here (that takes
seconds): the contract comes from ``build_contract`` of a real env and the ONNX files are tiny
hand-built models carrying it, so every case runs in milliseconds.
"""

from __future__ import annotations

import copy
import json
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

import diffaero_envs  # noqa: E402,F401
from diffaero_envs.export import (  # noqa: E402
    ExportError,
    ExportFormatError,
    evaluate_onnx,
    export_scene_sdf,
    load_contract,
    onnx_session,
    read_scene_sdf,
)
from diffaero_envs.export.onnx import METADATA_KEY, build_contract  # noqa: E402

REEXPORT = "examples/export_policy.py"  # the fix every contract / ONNX error suggests


@pytest.fixture(scope="module")
def pc_env() -> Any:
    return gym.make_vec("DiffAero/PositionControl-v0", num_envs=1, seed=0)


@pytest.fixture(scope="module")
def contract(pc_env: Any) -> dict[str, Any]:
    """The contract ``export_onnx`` writes for Position Control, as JSON reads it back."""
    made = build_contract(pc_env.core, "DiffAero/PositionControl-v0", False, 0, "none", {}, 18)
    return json.loads(json.dumps(made))


def _model(contract_json: str | None, name: str = "state") -> Any:
    """A small valid ONNX model ``y = x + w`` (with a 256-float weight, like a real export)."""
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.linspace(-1, 1, 256, dtype=np.float32), "w")
    graph = helper.make_graph(
        [helper.make_node("Add", [name, "w"], ["action"])],
        "g",
        [helper.make_tensor_value_info(name, TensorProto.FLOAT, ["batch", 256])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 256])],
        [w],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    if contract_json is not None:
        helper.set_model_props(model, {METADATA_KEY: contract_json})
    return model


def _write_model(path: Path, contract_json: str | None) -> Path:
    path.write_bytes(_model(contract_json).SerializeToString())
    return path


@pytest.fixture
def folder(tmp_path: Path, contract: dict[str, Any]) -> Path:
    """An export folder: contract.json and both ONNX files carrying the same contract."""
    text = json.dumps(contract, indent=2)
    (tmp_path / "contract.json").write_text(text + "\n")
    for name in ("policy.onnx", "observation.onnx"):
        _write_model(tmp_path / name, text)
    return tmp_path


def _raises(fn: Callable[[Path], Any], path: Path, match: str, hint: str = REEXPORT) -> None:
    """``fn(path)`` raises one ExportFormatError naming the file, the fault and the fix."""
    with pytest.raises(ExportFormatError, match=match) as info:
        fn(path)
    message = str(info.value)
    assert str(path) in message and hint in message, message
    assert info.value.path == path


def _edited(contract: dict[str, Any], key: str, value: Any) -> dict[str, Any]:
    """``contract`` with dotted ``key`` set to ``value`` (``...`` deletes it)."""
    out = copy.deepcopy(contract)
    *parents, last = key.split(".")
    node = out
    for part in parents:
        node = node[part]
    if value is ...:
        del node[last]
    else:
        node[last] = value
    return out


# ----------------------------------------------------------------------------------------------
# contract.json
# ----------------------------------------------------------------------------------------------
def test_valid_export_folder_loads(folder: Path, contract: dict[str, Any]) -> None:
    assert load_contract(folder) == contract
    assert load_contract(folder / "policy.onnx") == contract
    assert onnx_session(folder / "policy.onnx").get_inputs()[0].name == "state"


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (None, "no such file"),
        (b"", "empty"),
        (b"[1, 2, 3]", "JSON array, not a deployment contract"),
        (b'"contract"', "JSON string, not a deployment contract"),
        (b"null", "JSON null, not a deployment contract"),
        (b"policy: mlp\n", "not valid JSON"),
        (b"\x80\x04\x95 pickle", "not a text file"),
        (b'{"task": "DiffAero/PositionControl-v0"}', "not a diffaero_envs deployment contract"),
    ],
    ids=["missing", "empty", "list", "string", "null", "yaml", "binary", "foreign_object"],
)
def test_contract_json_not_a_contract(tmp_path: Path, content: bytes | None, match: str) -> None:
    path = tmp_path / "contract.json"
    if content is not None:
        path.write_bytes(content)
    _raises(load_contract, path, match)


@pytest.mark.parametrize("fraction", [0.01, 0.5, 0.99])
def test_truncated_contract_json(folder: Path, fraction: float) -> None:
    path = folder / "contract.json"
    text = path.read_text()
    path.write_text(text[: int(len(text) * fraction)])
    _raises(load_contract, path, r"not valid JSON .*truncated")
    # given the folder, the message names the file in it
    _raises(lambda _: load_contract(folder), path, r"not valid JSON .*truncated")


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("format_version", 2, "format version 2, but this diffaero_envs reads version 1"),
        ("format_version", 0, "format version 0"),
        ("format_version", "1", 'integer "format_version"'),
        ("format_version", True, 'integer "format_version"'),
        ("format_version", ..., 'integer "format_version"'),
        ("package", "other_envs", "not a diffaero_envs deployment contract"),
        ("dt", ..., "no 'dt' entry"),
        ("dt", "0.033", "'dt' must be a number, got a JSON string"),
        ("dt", 0.0, "'dt' must be a positive number"),
        ("observation.layout", ..., "no 'observation.layout' entry"),
        ("observation.layout", {}, "'observation.layout' must be an array, got a JSON object"),
        ("observation.dim", 9.0, "'observation.dim' must be an integer"),
        ("observation.dim", True, "'observation.dim' must be an integer, got a JSON boolean"),
        ("observation.dim", 10, r"covers \[0, 9\) but observation.dim is 10"),
        ("action.dim", 0, "'action.dim' must be a positive integer"),
        ("io.policy.inputs", ..., "no 'io.policy.inputs' entry"),
        ("io.policy.inputs", [{"name": "state"}], r"io.policy.inputs\[0\] is not an entry"),
        ("io", [], "'io' must be an object, got a JSON array"),
        ("rnn", [512], "'rnn' must be an object or null"),
        ("rnn", {"layers": 1}, "'rnn.hidden_size' must be a positive integer"),
        ("perception", "depth", "'perception' must be an object or null"),
        ("quaternion.order", ..., "no 'quaternion.order' entry"),
    ],
)
def test_contract_json_wrong_schema(
    tmp_path: Path, contract: dict[str, Any], key: str, value: Any, match: str
) -> None:
    path = tmp_path / "contract.json"
    path.write_text(json.dumps(_edited(contract, key, value)))
    _raises(load_contract, path, match)


def test_contract_layout_slices_must_tile_the_observation(
    tmp_path: Path, contract: dict[str, Any]
) -> None:
    layout = copy.deepcopy(contract["observation"]["layout"])
    layout[1]["slice"] = [layout[1]["slice"][0] + 1, layout[1]["slice"][1]]  # a gap
    path = tmp_path / "contract.json"
    path.write_text(json.dumps(_edited(contract, "observation.layout", layout)))
    _raises(load_contract, path, r"observation.layout\[1\] is not an entry")


def test_contract_extra_keys_are_allowed(tmp_path: Path, contract: dict[str, Any]) -> None:
    path = tmp_path / "contract.json"
    path.write_text(json.dumps({**contract, "deployment_notes": "flown on 2025-01-01"}))
    assert load_contract(path)["deployment_notes"]


# ----------------------------------------------------------------------------------------------
# ONNX files
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("loader", [load_contract, onnx_session], ids=["contract", "session"])
@pytest.mark.parametrize(
    ("content", "match"),
    [
        (None, "no such file"),
        (b"", "empty"),
        (b"hello, not a model\n", "ONNX model"),
        (b"[1, 2, 3]", "ONNX model"),
        (bytes(range(256)) * 4, "ONNX model"),
    ],
    ids=["missing", "empty", "text", "json", "random"],
)
def test_onnx_file_not_a_model(
    tmp_path: Path, loader: Callable, content: bytes | None, match: str
) -> None:
    path = tmp_path / "policy.onnx"
    if content is not None:
        path.write_bytes(content)
    _raises(loader, path, match)


@pytest.mark.parametrize("loader", [load_contract, onnx_session], ids=["contract", "session"])
@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.6, 0.95])
def test_truncated_onnx_file(folder: Path, loader: Callable, fraction: float) -> None:
    path = folder / "policy.onnx"
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    _raises(loader, path, "ONNX model|metadata")


def test_onnx_contract_metadata_missing_or_invalid(tmp_path: Path, contract: dict) -> None:
    # without the metadata: what a cut right before the last field (metadata_props) leaves
    path = _write_model(tmp_path / "policy.onnx", None)
    _raises(load_contract, path, "no 'diffaero_contract' metadata entry")
    _write_model(path, '{"format_version": 1, "package": "diffaero_envs"')
    _raises(load_contract, path, "'diffaero_contract' metadata entry: not valid JSON")
    _write_model(path, json.dumps({**contract, "format_version": 3}))
    _raises(load_contract, path, "metadata entry: contract format version 3")


def test_evaluate_onnx_checks_every_file_of_the_folder(
    folder: Path, contract: dict, pc_env: Any
) -> None:
    def evaluate(_path: Path) -> Any:
        return evaluate_onnx(folder, pc_env, episodes=1)

    other = json.dumps({**contract, "task": "DiffAero/ObstacleAvoidance-v0"})
    _write_model(folder / "policy.onnx", other)
    _raises(evaluate, folder / "policy.onnx", "differs from contract.json .*different exports")
    _write_model(folder / "policy.onnx", None)
    _raises(evaluate, folder / "policy.onnx", "no 'diffaero_contract' metadata entry")
    (folder / "policy.onnx").unlink()
    _raises(evaluate, folder / "policy.onnx", "no such file")
    data = (folder / "observation.onnx").read_bytes()
    _write_model(folder / "policy.onnx", json.dumps(contract))
    (folder / "observation.onnx").write_bytes(data[: len(data) // 2])
    _raises(evaluate, folder / "observation.onnx", "ONNX model")
    (folder / "contract.json").write_text("[1, 2, 3]")
    _raises(evaluate, folder / "contract.json", "JSON array")


def test_error_type_is_a_value_error_and_pickles(tmp_path: Path) -> None:
    path = tmp_path / "contract.json"
    path.write_text("[1, 2, 3]")
    with pytest.raises(ValueError) as info:
        load_contract(path)
    err = info.value
    assert isinstance(err, ExportFormatError) and isinstance(err, ExportError)
    back = pickle.loads(pickle.dumps(err))
    assert (str(back), back.path, back.problem) == (str(err), err.path, err.problem)


# ----------------------------------------------------------------------------------------------
# SDF worlds
# ----------------------------------------------------------------------------------------------
SDF_FIX = "export_scene_sdf"


@pytest.fixture(scope="module")
def sdf_text(tmp_path_factory: pytest.TempPathFactory) -> str:
    env = gym.make_vec("DiffAero/ObstacleAvoidance-v0", num_envs=1, seed=4)
    env.reset(seed=4)
    path = export_scene_sdf(env, 0, tmp_path_factory.mktemp("sdf") / "world.sdf")
    return path.read_text()


def _world(models: str) -> str:
    return f'<?xml version="1.0"?><sdf version="1.9"><world name="w">{models}</world></sdf>'


START = '<model name="start_marker"><pose>0 0 1 0 0 0</pose></model>'
MARKERS = START + '<model name="target_marker"><pose>5 0 1 0 0 0</pose></model>'


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (None, "no such file"),
        ("", "empty"),
        ("{}", "not well-formed XML"),
        ('<?xml version="1.0"?><world name="w"/>', "root element is <world>, not <sdf>"),
        ('<sdf version="1.9"></sdf>', "has no <world>"),
        (_world(""), "no start_marker and target_marker model"),
        (_world(START), "no target_marker model"),
        (
            _world(MARKERS + '<model name="box_1"><pose>0 0 0 0 0</pose></model>'),
            r"model 'box_1': <pose> '0 0 0 0 0' is not 6 finite numbers",
        ),
        (
            _world(MARKERS + '<model name="sphere_0"><pose>0 0 nan 0 0 0</pose></model>'),
            "model 'sphere_0': <pose> .* is not 6 finite numbers",
        ),
        (
            _world(MARKERS + '<model name="sphere_0"><pose>0 0 0 0 0 0</pose></model>'),
            "model 'sphere_0': no <link/visual/geometry/sphere/radius>",
        ),
        (_world(MARKERS + '<model name="box_walls"/>'), "model 'box_walls': the index 'walls'"),
        (_world(MARKERS + '<model name="gate_0"/>'), "model 'gate_0': a gate without bars"),
    ],
    ids=[
        "missing",
        "empty",
        "json",
        "no_sdf",
        "no_world",
        "no_markers",
        "no_target",
        "short_pose",
        "nan_pose",
        "no_radius",
        "bad_index",
        "gate_no_bars",
    ],  # fmt: skip
)
def test_sdf_world_rejected(tmp_path: Path, content: str | None, match: str) -> None:
    path = tmp_path / "world.sdf"
    if content is not None:
        path.write_text(content)
    _raises(read_scene_sdf, path, match, SDF_FIX)


@pytest.mark.parametrize("fraction", [0.02, 0.5, 0.98])
def test_truncated_sdf_world(tmp_path: Path, sdf_text: str, fraction: float) -> None:
    path = tmp_path / "world.sdf"
    path.write_text(sdf_text[: int(len(sdf_text) * fraction)])
    _raises(read_scene_sdf, path, "not well-formed XML", SDF_FIX)


def test_sdf_world_with_foreign_models_reads(tmp_path: Path, sdf_text: str) -> None:
    path = tmp_path / "world.sdf"
    path.write_text(sdf_text.replace("</world>", '<model name="sun_light"/></world>'))
    assert read_scene_sdf(path)["start"].shape == (3,)
