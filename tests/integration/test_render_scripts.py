"""The rendering example writes a GIF, and the rendering benchmark writes its JSON and plot."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_render_flight_writes_a_gif(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location(
        "render_flight", ROOT / "examples" / "render_flight.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = module.main(["--steps", "6", "--out", str(tmp_path / "flight.gif")])
    from PIL import Image

    gif = Image.open(out)
    assert gif.n_frames == 6 and gif.size[0] > 300


def test_render_benchmark_smoke(tmp_path: Path) -> None:
    stem = tmp_path / "render"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "render.py"), "--smoke", "--steps", "5",
           "--repeats", "1", "--threads", "1", "--out", str(stem)]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    payload = json.loads(stem.with_suffix(".json").read_text())
    assert payload["machine"] and len(payload["results"]) == 2
    assert all(r["images_per_s"] > 0 for r in payload["results"])
    assert stem.with_suffix(".png").stat().st_size > 1000


def test_oa_failure_report_splits_every_episode(tmp_path: Path) -> None:
    """benchmarks/oa_failures.py on an untrained SHA2C checkpoint: the outcomes add up."""
    import gymnasium as gym

    from diffaero_envs.learners import SHA2C

    env = gym.make_vec("DiffAero/ObstacleAvoidance-v0", num_envs=8, seed=0, max_episode_steps=40)
    path = SHA2C(env, hidden_sizes=(16,), progress=False).save(tmp_path / "ckpt.pt")
    cmd = [sys.executable, str(ROOT / "benchmarks" / "oa_failures.py"), str(path), "--episodes",
           "8", "--env-set", "max_episode_steps=40"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    failures = sum(report["collisions"].values()) + report["other_failures"]
    assert report["episodes"] == 8
    assert round(report["success"] * 8) + failures == 8
    outcomes = report["outcomes"]
    assert outcomes["success"] == report["success"]
    assert round((outcomes["ground"] + outcomes["obstacle"]) * 8) == sum(
        report["collisions"].values()
    )
    assert sum(outcomes.values()) == pytest.approx(1.0)
    layers = report["by_target_height"]  # the target lattice's heights above the ground
    assert sum(row["episodes"] for row in layers) == 8
    heights = [row["target_height_m"] for row in layers]
    assert heights == sorted(heights) and heights[0] > 0.0 and heights[-1] <= 12.0 + 1e-6
