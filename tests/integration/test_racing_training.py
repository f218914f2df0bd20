"""A short BPTT run on Racing-v0 passes more gates than the untrained policy (issue 27).

Runs ``examples/train_racing.py`` end to end (training, the lap evaluation on fresh episodes,
the checkpoint and the JSON summary) on a small budget; episodes are cut at 10 s to keep the
evaluation cheap.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import gymnasium as gym

from diffaero_envs.learners import Learner

ROOT = Path(__file__).resolve().parents[2]


def _example():
    path = ROOT / "examples" / "train_racing.py"
    spec = importlib.util.spec_from_file_location("train_racing", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_short_bptt_training_passes_more_gates(tmp_path: Path) -> None:
    out = tmp_path / "summary.json"
    argv = ["--learner", "bptt", "--steps", "163840", "--num-envs", "128"]
    argv += ["--eval-episodes", "64", "--env-set", "max_episode_steps=300"]
    argv += ["--out", str(out), "--save", str(tmp_path / "bptt.pt"), "--no-progress"]
    result = _example().main(argv)
    assert json.loads(out.read_text())["mean_gates"] == result["mean_gates"]
    before = result["untrained"]
    assert result["env_steps"] >= 163840
    # The untrained policy passes hardly any gate in 10 s; after ~15 s of training it flies
    # through several (about 5 on this budget).
    assert result["mean_gates"] >= before["mean_gates"] + 1.0, (before, result)
    assert result["gates_per_second"] > before["gates_per_second"]
    env = gym.make_vec("DiffAero/Racing-v0", num_envs=2, max_episode_steps=300)
    learner = Learner.load(result["checkpoint"], env)
    assert learner.env_steps == result["env_steps"]
