"""Examples and benchmark scripts run, and the differentiable example actually learns."""

from __future__ import annotations

import ast
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = sorted((ROOT / "examples").glob("*.py")) + sorted((ROOT / "benchmarks").glob("*.py"))


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_script_help(script: Path) -> None:
    out = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "usage" in out.stdout.lower()


# options that name where an example writes; their defaults must lie under the ignored runs/
OUTPUT_OPTIONS = {"--out", "--output", "--logdir", "--save", "--sdf", "--checkpoint-dir"}


def _output_defaults(path: Path) -> list[tuple[str, object]]:
    """``(option, default)`` of every ``add_argument`` of an output option in ``path``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not (isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument"):
            continue
        names = {a.value for a in node.args if isinstance(a, ast.Constant)}
        for kw in node.keywords:
            if (
                kw.arg == "default"
                and names & OUTPUT_OPTIONS
                and isinstance(kw.value, ast.Constant)
            ):
                found.append((sorted(names & OUTPUT_OPTIONS)[0], kw.value.value))
    return found


@pytest.mark.parametrize("script", sorted((ROOT / "examples").glob("*.py")), ids=lambda p: p.name)
def test_example_outputs_default_under_runs(script: Path) -> None:
    """Run from a checkout, no example writes outside runs/ (which .gitignore ignores)."""
    for option, default in _output_defaults(script):
        if default is not None:
            assert Path(str(default)).parts[0] == "runs", (option, default)
    assert "runs/" in (ROOT / ".gitignore").read_text().split()


def test_export_policy_writes_under_runs_by_default() -> None:
    example = _load(ROOT / "examples" / "export_policy.py")
    args = example.build_parser().parse_args([])
    assert Path(args.out) == Path("runs/exported") and args.sdf is None


def test_fps_benchmark_smoke(tmp_path: Path) -> None:
    """One tiny grid point end to end: JSON with the machine named, and a PNG plot."""
    stem = tmp_path / "fps"
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "fps.py"),
        "--num-envs",
        "64",
        "--steps",
        "10",
        "--dynamics",
        "pmc",
        "--compile-num-envs",
        "--memory-num-envs",
        "64",
        "--threads",
        "1",
        "2",
        "--out",
        str(stem),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    import json

    payload = json.loads(stem.with_suffix(".json").read_text())
    assert payload["machine"] and payload["results"]
    point = payload["results"][0]
    assert point["fps"] > 0 and point["num_envs"] == 64
    # each point ran with both thread counts and keeps the faster
    assert set(point["fps_by_threads"]) == {"1", "2"}
    assert point["fps"] == max(point["fps_by_threads"].values())
    assert stem.with_suffix(".png").stat().st_size > 1000


def test_bptt_example_improves_success_rate() -> None:
    """150 BPTT iterations on 256 pmc envs (~30 s on 2 cores) clearly beat the untrained policy."""
    import torch

    example = _load(ROOT / "examples" / "differentiable_rollout.py")
    torch.manual_seed(0)
    untrained = example.make_policy(9, 3)
    before = example.evaluate(untrained, "DiffAero/PositionControl-v0", 256, seed=1000)
    policy, _ = example.train(iterations=150, num_envs=256, seed=0, log_every=0)
    after = example.evaluate(policy, "DiffAero/PositionControl-v0", 256, seed=1000)
    assert after["success_rate"] >= before["success_rate"] + 0.05, (before, after)
