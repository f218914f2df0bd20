"""Short PPO trainings through each adapter improve PositionControl's return.

Each library trains through its example (``examples/train_<lib>_ppo.py``) for a fixed number of
env steps, capped at 60 s of training on one CPU thread, and the deterministic policy is evaluated
on the first episode of 128 fresh envs before and after. The measure is the **mean episode
return**, not the success rate: reaching the target and hovering there for 5 s (PositionControl's
success) takes far more than 60 s of CPU PPO, so both rates are 0 here (the benchmark
``benchmarks/learning_rl.py`` records success over longer runs). Most of the early return gain
comes from shorter episodes: per-step rewards are negative far from the target and leaving the box
ends the episode without a penalty.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
MAX_TRAIN_S = 60.0
MIN_GAIN = 30.0  # required return improvement (untrained ~ -200 to -240)

# Fixed step budgets (about 10-35 s of training on an idle 2-core CPU).
RUNS = {
    "sb3": ["--total-steps", "150000", "--num-envs", "128", "--n-steps", "32",
            "--batch-size", "1024"],
    "rsl_rl": ["--iterations", "40", "--num-envs", "256", "--steps-per-env", "32"],
    "torchrl": ["--total-steps", "250000", "--num-envs", "256", "--steps-per-env", "32"],
}  # fmt: skip
LIBRARY_MODULE = {"sb3": "stable_baselines3", "rsl_rl": "rsl_rl", "torchrl": "torchrl"}


def _example(library: str):
    path = ROOT / "examples" / f"train_{library}_ppo.py"
    spec = importlib.util.spec_from_file_location(f"train_{library}_ppo", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def one_thread():
    """One torch thread (faster on a shared 2-core CPU), restored afterwards."""
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("library", list(RUNS))
def test_short_training_improves_return(library, tmp_path, one_thread):
    pytest.importorskip(LIBRARY_MODULE[library])
    pytest.importorskip("tqdm")
    module = _example(library)
    argv = [
        *RUNS[library],
        "--time-budget", str(MAX_TRAIN_S), "--threads", "1", "--eval-envs", "128",
        "--logdir", str(tmp_path), "--no-progress",
    ]  # fmt: skip
    result = module.train(module.parse_args(argv))
    before, after = result["before"], result["after"]
    print(library, result["env_steps"], f"{result['train_s']:.1f}s", before, after)
    assert result["train_s"] <= MAX_TRAIN_S + 15.0  # the budget is checked between updates
    assert result["env_steps"] > 0 and Path(result["checkpoint"]).exists()
    assert after["return"] > before["return"] + MIN_GAIN, (before, after)
    assert 0.0 <= after["success_rate"] <= 1.0


def test_learning_benchmark_drives_the_examples(tmp_path):
    """The benchmark's options parse in every example, and its plot is written (no training)."""
    path = ROOT / "benchmarks" / "learning_rl.py"
    spec = importlib.util.spec_from_file_location("learning_rl", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    opts = bench.argparse.Namespace(time_budget=5.0, seed=0, eval_envs=8, eval_every_steps=65536)
    for library in bench.LIBRARIES:
        module = bench._example(library)
        args = module.parse_args(bench.example_argv(library, opts, tmp_path))
        assert args.time_budget == 5.0 and args.no_progress
        assert args.eval_every >= 1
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
