"""The rendering example writes a GIF, and the rendering benchmark writes its JSON and plot."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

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
