"""PPO on PositionControl (``pmc``) with SB3, rsl_rl and TorchRL: success vs env-steps and time.

Each library is trained by its example script (``examples/train_<lib>_ppo.py``, default
hyperparameters unless overridden here; ``torchrl_mappo``: ``examples/train_torchrl_mappo.py`` on
4-agent PositionControl, env steps counted per world) for ``--time-budget`` seconds of training
wall-clock, on the ``"rl"`` reward preset (SPEC.md 7.2), one torch thread. Every
``--eval-every-steps`` env steps the deterministic policy is evaluated on ``--eval-envs`` fresh
episodes (success rate = share of first episodes that end in success, SPEC.md 7.1); the
evaluation time is excluded from the clock. A library stops early once it meets its target
(0.95; MAPPO 0.80) in ``--stop-streak`` evaluations in a row. Results:
``results/learning_rl.json`` (machine, torch version, git SHA, options, the machine's load
average, one curve per library; libraries not run now keep their earlier entry) and
``results/learning_rl.png``.

Usage::

    python benchmarks/learning_rl.py                       # 20 min per library (issue target)
    python benchmarks/learning_rl.py --time-budget 120     # a short run
    python benchmarks/learning_rl.py --libraries rsl_rl --time-budget 300
    python benchmarks/learning_rl.py --libraries torchrl_mappo --out results/learning_rl_mappo
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results"
LIBRARIES = ("sb3", "rsl_rl", "torchrl", "torchrl_mappo")
SCRIPTS = {
    "sb3": "train_sb3_ppo.py",
    "rsl_rl": "train_rsl_rl_ppo.py",
    "torchrl": "train_torchrl_ppo.py",
    "torchrl_mappo": "train_torchrl_mappo.py",  # 4-agent PositionControl
}


def machine_name() -> str:
    """CPU model, core count and torch version (as in ``benchmarks/fps.py``)."""
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}"


def _example(library: str) -> ModuleType:
    path = ROOT / "examples" / SCRIPTS[library]
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


TASKS = {
    "sb3": "DiffAero/PositionControl-v0",
    "rsl_rl": "DiffAero/PositionControl-v0",
    "torchrl": "DiffAero/PositionControl-v0",
    "torchrl_mappo": "DiffAero/MultiAgentPositionControl-v0 (4 agents)",
}
TARGETS = {"sb3": 0.95, "rsl_rl": 0.95, "torchrl": 0.95, "torchrl_mappo": 0.80}


def example_argv(library: str, args: argparse.Namespace, logdir: Path) -> list[str]:
    """Command-line options of the example for this benchmark's budget and evaluation cadence."""
    common = [
        "--time-budget", str(args.time_budget), "--seed", str(args.seed),
        "--eval-envs", str(args.eval_envs), "--logdir", str(logdir / library), "--no-progress",
        "--threads", str(args.threads or 1),
    ]  # fmt: skip
    if args.stop_streak > 0:
        common += ["--target-success", str(TARGETS[library])]
        common += ["--target-streak", str(args.stop_streak)]
    every = args.eval_every_steps
    big = str(10**12)
    if library == "sb3":
        return [*common, "--total-steps", big, "--eval-every", str(every)]
    # the examples' default num_envs * steps_per_env (MAPPO: worlds)
    per_iter = 1024 * 32 if library == "rsl_rl" else 512 * 32
    n = str(max(1, round(every / per_iter)))
    if library == "rsl_rl":
        return [*common, "--iterations", str(10**7), "--eval-every", n]
    return [*common, "--total-steps", big, "--eval-every", n]


def run_library(library: str, args: argparse.Namespace, logdir: Path) -> dict[str, Any]:
    """Train one library through its example; the example's result dict (or the error)."""
    start = time.perf_counter()
    load_before = os.getloadavg()
    try:
        module = _example(library)
        result = module.train(module.parse_args(example_argv(library, args, logdir)))
    except Exception as err:  # keep the other libraries' results
        return {"library": library, "error": f"{err!r}", "traceback": traceback.format_exc()}
    result["total_s"] = time.perf_counter() - start
    result["load_avg_before"] = load_before  # (1, 5, 15 min) of the shared machine
    result["load_avg_after"] = os.getloadavg()
    result["target"] = TARGETS[library]
    hits = [p for p in result["curve"] if p["success_rate"] >= TARGETS[library]]
    result["first_target_wall_s"] = hits[0]["wall_s"] if hits else None
    result["first_target_env_steps"] = hits[0]["env_steps"] if hits else None
    return result


def plot(payload: dict[str, Any], path: Path) -> None:
    """Success rate vs env steps and vs training wall-clock; return and episode length vs steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    panels = [
        (axes[0, 0], "env_steps", "success_rate", "env steps", "success rate"),
        (axes[0, 1], "wall_s", "success_rate", "training wall-clock [s]", "success rate"),
        (axes[1, 0], "env_steps", "return", "env steps", "mean episode return"),
        (axes[1, 1], "env_steps", "length", "env steps", "mean episode length [steps]"),
    ]
    for ax, x_key, y_key, x_label, y_label in panels:
        for res in payload["results"]:
            if "curve" not in res or y_key not in res["before"]:
                continue
            xs = [0] + [p[x_key] for p in res["curve"]]
            ys = [res["before"][y_key]] + [p[y_key] for p in res["curve"]]
            ax.plot(xs, ys, marker="o", ms=3, label=res["library"])
        if y_key == "success_rate":  # the targets (single-agent 0.95, MAPPO 0.8)
            targets = {r.get("target", TARGETS.get(r["library"], 0.95)) for r in payload["results"]}
            for target in targets:
                ax.axhline(target, color="grey", ls="--", lw=0.8)
            ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel(x_label)
        ax.set_ylabel(y_label)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8)
    fig.suptitle(
        f"PPO on {payload.get('task', 'PositionControl')} (pmc, rewards.preset='rl'), "
        f"deterministic evaluation — {payload['machine']}",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the selected libraries, write JSON and PNG, print a summary."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--libraries", nargs="+", default=list(LIBRARIES), choices=LIBRARIES)
    p.add_argument("--time-budget", type=float, default=1200.0, help="training s per library")
    p.add_argument("--eval-every-steps", type=int, default=500_000)
    p.add_argument("--eval-envs", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    p.add_argument(
        "--stop-streak",
        type=int,
        default=2,
        help="stop a library once its target is met this many evaluations in a row (0: never)",
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="drop the results of libraries not run now (default: keep them from --out)",
    )
    p.add_argument("--out", default=str(RESULTS / "learning_rl"), help="output path stem")
    p.add_argument("--logdir", default="runs/learning_rl")
    args = p.parse_args(argv)

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        sha = ""
    results = []
    for library in args.libraries:
        print(f"== {library}: {args.time_budget:.0f} s of training", flush=True)
        res = run_library(library, args, Path(args.logdir))
        res["task"] = TASKS[library]
        res["git_sha"] = sha
        res["options"] = vars(args)
        results.append(res)
        if "error" in res:
            print(f"   failed: {res['error']}", flush=True)
        else:
            print(
                f"   {res['env_steps']} env steps in {res['train_s']:.0f} s: success "
                f"{res['before']['success_rate']:.3f} -> {res['after']['success_rate']:.3f}, "
                f"return {res['before']['return']:.1f} -> {res['after']['return']:.1f}",
                flush=True,
            )
    stem = Path(args.out)
    json_path = stem.with_suffix(".json")
    if json_path.exists() and not args.fresh:  # keep the other libraries' earlier runs
        ran = {r["library"] for r in results}
        kept = [r for r in json.loads(json_path.read_text())["results"] if r["library"] not in ran]
        results = sorted(kept + results, key=lambda r: LIBRARIES.index(r["library"]))
    payload = {
        "benchmark": "learning_rl",
        "task": " / ".join(sorted({r.get("task", TASKS[r["library"]]) for r in results})),
        "dynamics": "pmc",
        "machine": machine_name(),
        "torch_threads": torch.get_num_threads(),
        "python": sys.version.split()[0],
        "git_sha": sha,
        "options": vars(args),
        "reward_preset": "rl",
        "target": "success rate >= 0.95 within 20 min of training per library "
        "(torchrl_mappo, 4 agents: >= 0.80); 2-core machine shared with other jobs: "
        "see load_avg_* and each curve point's load1",
        "results": results,
    }
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(payload, indent=2))
    plot(payload, stem.with_suffix(".png"))
    print(f"wrote {stem.with_suffix('.json')} and {stem.with_suffix('.png')}")
    return payload


if __name__ == "__main__":
    main()
