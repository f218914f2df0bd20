"""Short PPO trainings through each adapter raise PositionControl's success rate.

Each library trains through its example (``examples/train_<lib>_ppo.py``,
``rewards={"preset": "rl"}``) for a fixed number of env steps on one CPU thread (a generous time
cap only guards a hang), and the deterministic policy is evaluated on the first episode of 128
fresh envs before and after. The untrained policy never succeeds (0 %); each short training must
reach at least 50 % (on an idle 2-core CPU they reach 90-100 %; ``benchmarks/learning_rl.py``
records the full curves).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
# A safety cap only: the budgets below are in env-steps, so what a run learns does not depend on
# the host's speed (a wall-clock budget stopped TorchRL's PPO short of its steps on a busy CPU,
# below the success threshold). Each run takes 20-130 s on one core of the 2-core CI CPU.
MAX_TRAIN_S = {"sb3": 600.0, "rsl_rl": 600.0, "torchrl": 600.0}
MIN_SUCCESS_GAIN = 0.5  # required success-rate improvement (the untrained policy: 0)

# Fixed step budgets (about 20-90 s of training on an idle 2-core CPU), stopped early once the
# success rate reaches 0.6 in an evaluation (above the 0.5 the test asks for; the full curves to
# 0.9 and beyond are benchmarks/learning_rl.py's).
RUNS = {
    "sb3": ["--total-steps", "800000", "--eval-every", "200000"],
    "rsl_rl": ["--iterations", "60", "--num-envs", "512", "--eval-every", "10"],
    "torchrl": ["--total-steps", "1200000", "--num-envs", "512", "--eval-every", "10"],
}  # fmt: skip
LIBRARY_MODULE = {"sb3": "stable_baselines3", "rsl_rl": "rsl_rl", "torchrl": "torchrl"}


def _example(library: str):
    path = ROOT / "examples" / f"train_{library}_ppo.py"
    spec = importlib.util.spec_from_file_location(f"train_{library}_ppo", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("library", list(RUNS))
def test_short_training_improves_success(library, tmp_path, one_thread):
    pytest.importorskip(LIBRARY_MODULE[library])
    pytest.importorskip("tqdm")
    module = _example(library)
    argv = [
        *RUNS[library],
        "--time-budget", str(MAX_TRAIN_S[library]), "--threads", "1", "--eval-envs", "128",
        "--logdir", str(tmp_path), "--no-progress", "--target-success", "0.6",
        "--target-streak", "1",
    ]  # fmt: skip
    result = module.train(module.parse_args(argv))
    before, after = result["before"], result["after"]
    print(library, result["env_steps"], f"{result['train_s']:.1f}s", before, after)
    assert result["train_s"] <= MAX_TRAIN_S[library] + 15.0  # checked between updates
    assert result["env_steps"] > 0 and Path(result["checkpoint"]).exists()
    assert after["success_rate"] >= before["success_rate"] + MIN_SUCCESS_GAIN, (before, after)
    assert after["return"] > before["return"], (before, after)


def test_learning_benchmark_drives_the_examples(tmp_path):
    """The benchmark's options parse in every example, and its plot is written (no training)."""
    path = ROOT / "benchmarks" / "learning_rl.py"
    spec = importlib.util.spec_from_file_location("learning_rl", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    opts = bench.argparse.Namespace(
        time_budget=5.0, seed=0, eval_envs=8, eval_every_steps=65536, threads=1, stop_streak=2
    )
    for library in bench.LIBRARIES:
        module = bench._example(library)
        args = module.parse_args(bench.example_argv(library, opts, tmp_path))
        assert args.time_budget == 5.0 and args.no_progress and args.threads == 1
        assert args.eval_every >= 1 and args.reward_preset == "rl"
        assert args.target_success == bench.TARGETS[library] and args.target_streak == 2
    point = {"env_steps": 10, "wall_s": 1.0, "success_rate": 0.5, "return": 1.0}
    payload = {
        "machine": bench.machine_name(),
        "results": [
            {"library": "sb3", "before": {"success_rate": 0.0}, "curve": [point]},
            {"library": "rsl_rl", "error": "skipped"},
        ],
    }
    bench.plot(payload, tmp_path / "curve.png")
    assert (tmp_path / "curve.png").stat().st_size > 1000


MULTI_AGENT_RUNS = {
    "torchrl_mappo": ["--total-steps", "2048", "--num-envs", "32", "--steps-per-env", "16"],
    "pz_sb3": ["--total-steps", "2048", "--num-envs", "16", "--n-steps", "16",
               "--batch-size", "256"],
}  # fmt: skip


@pytest.mark.parametrize("name", list(MULTI_AGENT_RUNS))
def test_multi_agent_examples_run(name, tmp_path, one_thread):
    """The multi-agent examples train a few batches and save a checkpoint (no learning claim)."""
    import diffaero_envs
    from diffaero_envs.registration import ENV_TABLE

    if "DiffAero/MultiAgentPositionControl-v0" not in ENV_TABLE:
        pytest.skip("multi-agent PositionControl (issue 5) is not available")
    pytest.importorskip("torchrl" if name.startswith("torchrl") else "stable_baselines3")
    assert hasattr(diffaero_envs, "parallel_env")
    path = ROOT / "examples" / f"train_{name}.py"
    spec = importlib.util.spec_from_file_location(f"train_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    argv = [*MULTI_AGENT_RUNS[name], "--n-agents", "3", "--eval-envs", "8", "--threads", "1",
            "--logdir", str(tmp_path), "--no-progress"]  # fmt: skip
    result = module.train(module.parse_args(argv))
    assert result["env_steps"] >= 2048 and Path(result["checkpoint"]).exists()
    for phase in ("before", "after"):
        assert 0.0 <= result[phase]["success_rate"] <= 1.0
        assert torch.isfinite(torch.tensor(result[phase]["return"]))
