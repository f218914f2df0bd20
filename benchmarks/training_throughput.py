"""Training throughput: env-steps/s of BPTT, SHAC and SHA2C, eager against the fast path.

A point is (learner, workload, N envs). The **eager** path is the default learner on the default
env; the **fast** path is ``compile=True`` on both: the env's compiled transition
(``make_vec(..., compile=True)``) and the learner's compiled networks with fused Adam (see
``LearnerConfig.compile``). Workloads:

* ``pmc``: PositionControl, point mass with control lag, the SPEC.md 9.2 learner defaults;
* ``quad``: PositionControl, the quadrotor with the ``crazyflie2`` preset;
* ``oa``: ObstacleAvoidance with the 9x16 depth camera and the residual CNN actor, with the
  options of the docs/LEARNING.md recipe (``oa`` loss weight 10, ground and ceiling,
  ``normalize_obs``, the linear learning-rate schedule).

Every measurement is one fresh process (``--point``): it builds the learner, runs
``--warmup`` untimed iterations (compilation, first allocations), then times ``--iterations``
iterations of ``learn()`` (no evaluation: this is the learner's own training figure). For each
point the eager and the fast process alternate ``--pairs`` times, the order flipping every
pair, so both see the same load on a shared host; the report gives every pair's ratio
fast / eager and their median, and the 1-minute load average of each run. With
``--in-process`` each pair is one fresh process holding both learners, alternating their
iterations: the ratio of a pair is the median over its iterations of eager time / fast time,
which holds up under a load that moves faster than a process lives. ``--eager-env`` leaves the
env eager in the fast path (the compiled ObstacleAvoidance step takes minutes to compile).

Usage::

    python benchmarks/training_throughput.py --quick          # 2 points, 1 pair (minutes)
    python benchmarks/training_throughput.py                  # the full grid (an hour or more)
    python benchmarks/training_throughput.py --points shac:pmc:256 sha2c:oa:1024 --pairs 3

Writes ``results/training_throughput.json`` (``--name``) and a PNG of env-steps/s per point.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from machine import cpu_name, git_sha
from profile_training import ENVS as PROFILED_ENVS

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
ALGOS = ("bptt", "shac", "sha2c")
SIZES = (256, 1024, 4096)
MODES = ("eager", "fast")
QUICK_POINTS = ["shac:pmc:256", "sha2c:pmc:1024"]

WORKLOADS: dict[str, dict[str, Any]] = {
    "pmc": {
        "id": "DiffAero/PositionControl-v0",
        "env_kwargs": {"dynamics": "pmc"},
        "learner_overrides": {},
    },
    "quad": {
        "id": "DiffAero/PositionControl-v0",
        "env_kwargs": {"dynamics": "quad", "dynamics_preset": "crazyflie2"},
        "learner_overrides": {},
    },
    # the OA 9x16 SHA2C recipe that profile_training.py profiles (one definition)
    "oa": {k: v for k, v in PROFILED_ENVS["oa"].items() if k != "eval_every"},
}


# ----------------------------------------------------------------------------------------------
# one measurement (a fresh process)
# ----------------------------------------------------------------------------------------------
def build(algo: str, workload: str, num_envs: int, mode: str, args: argparse.Namespace) -> Any:
    """The learner of one point on its own env; ``mode="fast"`` compiles env and learner."""
    import gymnasium as gym
    import torch

    import diffaero_envs  # noqa: F401  (registers the ids)
    from diffaero_envs.learners import ALGORITHMS

    torch.set_num_threads(args.threads)
    spec = WORKLOADS[workload]
    fast = mode == "fast"
    kwargs = {**spec["env_kwargs"], "device": args.device, "compile": fast and not args.eager_env}
    env = gym.make_vec(spec["id"], num_envs=num_envs, seed=args.seed, **kwargs)
    return ALGORITHMS[algo](
        env, seed=args.seed, progress=False, compile=fast, **spec["learner_overrides"]
    )


def warm_up(learner: Any, args: argparse.Namespace) -> float:
    """``args.warmup`` untimed iterations (compilation, first allocations); their seconds."""
    start = time.perf_counter()
    learner.learn(learner.steps_per_iteration * args.warmup)
    return time.perf_counter() - start


def timed_iteration(learner: Any) -> float:
    """Seconds of one training iteration (``learn`` of one iteration's env steps)."""
    start = time.perf_counter()
    learner.learn(learner.steps_per_iteration)
    return time.perf_counter() - start


def summary(learner: Any, times: list[float], warmup_s: float) -> dict:
    """env-steps/s of the median iteration, with the raw times."""
    iteration_s = statistics.median(times)
    return {
        "fps": learner.steps_per_iteration / iteration_s,
        "iteration_s": iteration_s,
        "iteration_s_all": times,
        "warmup_s": warmup_s,
        "loadavg_1min": os.getloadavg()[0],
    }


def measure(algo: str, workload: str, num_envs: int, mode: str, args: argparse.Namespace) -> dict:
    """One learner (``mode`` eager / fast) or, for ``mode="both"``, both interleaved.

    ``both`` builds the eager and the fast learner in this process and alternates their
    iterations (the order flipping every round): on a busy host both then see the same load
    at the granularity of one iteration, which separate processes minutes apart do not.
    """
    modes = MODES if mode == "both" else (mode,)
    learners = {m: build(algo, workload, num_envs, m, args) for m in modes}
    warm = {m: warm_up(learner, args) for m, learner in learners.items()}
    times: dict[str, list[float]] = {m: [] for m in modes}
    for k in range(args.iterations):
        for m in modes if k % 2 == 0 else modes[::-1]:
            times[m].append(timed_iteration(learners[m]))
    out = {m: summary(learners[m], times[m], warm[m]) for m in modes}
    for learner in learners.values():
        learner.env.close()
    return out if mode == "both" else out[mode]


def run_point(point: str, mode: str, args: argparse.Namespace) -> dict:
    """``measure`` in a fresh process of this script (``--point``)."""
    cmd = [
        sys.executable, str(Path(__file__).resolve()), "--point", point, mode,
        "--threads", str(args.threads), "--warmup", str(args.warmup),
        "--iterations", str(args.iterations), "--device", args.device, "--seed", str(args.seed),
    ] + (["--eager-env"] if args.eager_env else [])  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": str(args.threads)}
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"point {point} {mode} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------------------------
# the interleaved comparison
# ----------------------------------------------------------------------------------------------
def compare(args: argparse.Namespace) -> list[dict]:
    """Every point: ``--pairs`` alternating eager / fast processes (order flips every pair)."""
    rows = []
    for point in args.points:
        runs: dict[str, list[dict]] = {m: [] for m in MODES}
        ratios = []
        for k in range(args.pairs):
            if args.in_process:
                both = run_point(point, "both", args)
                for mode in MODES:
                    runs[mode].append(both[mode])
                eager, fast = both["eager"]["iteration_s_all"], both["fast"]["iteration_s_all"]
                ratios.append(statistics.median(e / f for e, f in zip(eager, fast, strict=True)))
                continue
            for mode in MODES if k % 2 == 0 else MODES[::-1]:
                runs[mode].append(run_point(point, mode, args))
            ratios.append(runs["fast"][-1]["fps"] / runs["eager"][-1]["fps"])
        row = {
            "point": point,
            "fps_eager": [r["fps"] for r in runs["eager"]],
            "fps_fast": [r["fps"] for r in runs["fast"]],
            "ratios": ratios,
            "median_ratio": statistics.median(ratios),
            "warmup_s_fast": [r["warmup_s"] for r in runs["fast"]],
            "loadavg_1min": [r["loadavg_1min"] for m in MODES for r in runs[m]],
            "runs": runs,
        }
        rows.append(row)
        print(
            f"{point:>16}: eager {statistics.median(row['fps_eager']):>9.0f}  fast "
            f"{statistics.median(row['fps_fast']):>9.0f} env-steps/s  fast/eager "
            f"{row['median_ratio']:.2f} ({', '.join(f'{r:.2f}' for r in ratios)})  "
            f"load {max(row['loadavg_1min']):.1f}",
            flush=True,
        )
    return rows


def plot(rows: list[dict], path: Path, title: str) -> None:
    """Median env-steps/s of both paths per point (log scale), with the ratio on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.3 * len(rows) + 3, 4.2))
    x = range(len(rows))
    eager = [statistics.median(r["fps_eager"]) for r in rows]
    fast = [statistics.median(r["fps_fast"]) for r in rows]
    ax.bar([i - 0.2 for i in x], eager, 0.4, label="eager", color="C0")
    ax.bar([i + 0.2 for i in x], fast, 0.4, label="fast (compile=True)", color="C1")
    for i, row in enumerate(rows):
        ax.text(i, max(eager[i], fast[i]) * 1.08, f"{row['median_ratio']:.2f}x", ha="center",
                fontsize=8)  # fmt: skip
    ax.set_yscale("log")
    ax.set_xticks(list(x), [r["point"] for r in rows], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("training env-steps/s")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def full_grid() -> list[str]:
    """Every learner on every workload at every size."""
    return [f"{a}:{w}:{n}" for a, w, n in itertools.product(ALGOS, WORKLOADS, SIZES)]


def check_point(point: str) -> str:
    """``ALGO:WORKLOAD:N`` with known names, else ``argparse.ArgumentTypeError``."""
    parts = point.split(":")
    if len(parts) != 3 or parts[0] not in ALGOS or parts[1] not in WORKLOADS:
        raise argparse.ArgumentTypeError(
            f"a point is ALGO:WORKLOAD:N with ALGO in {ALGOS}, WORKLOAD in {tuple(WORKLOADS)}, "
            f"got {point!r}"
        )
    int(parts[2])
    return point


def main() -> None:
    """Parse the options; either one measurement (``--point``) or the whole comparison."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--points", nargs="+", type=check_point, default=None,
        help="ALGO:WORKLOAD:N (default: the full grid; --quick: 2 points)",
    )  # fmt: skip
    parser.add_argument("--quick", action="store_true", help=f"points {QUICK_POINTS}, 1 pair")
    parser.add_argument("--pairs", type=int, default=None, help="eager/fast pairs (default 3)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed iterations per process")
    parser.add_argument("--iterations", type=int, default=5, help="timed iterations")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument(
        "--in-process", action="store_true",
        help="eager and fast learner in one process per pair, iterations alternating "
        "(robust ratios on a busy host; each pair is still a fresh process)",
    )  # fmt: skip
    parser.add_argument(
        "--eager-env", action="store_true",
        help="the fast path compiles the learner only (the env stays eager)",
    )  # fmt: skip
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--name", default="training_throughput", help="results/<name>.json")
    parser.add_argument("--point", nargs=2, metavar=("POINT", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.point is not None:  # a child process: one measurement, one JSON line
        algo, workload, num_envs = check_point(args.point[0]).split(":")
        print(json.dumps(measure(algo, workload, int(num_envs), args.point[1], args)))
        return
    if args.points is None:
        args.points = QUICK_POINTS if args.quick else full_grid()
    if args.pairs is None:
        args.pairs = 1 if args.quick else 3
    signal.signal(signal.SIGTERM, signal.default_int_handler)

    import torch

    rows = compare(args)
    options = {k: v for k, v in vars(args).items() if k not in ("name", "point")}
    result = {
        "machine": cpu_name(),
        "device": args.device,
        "torch": torch.__version__,
        "commit": git_sha(ROOT),
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "options": options,
        "workloads": WORKLOADS,
        "points": rows,
    }
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"{args.name}.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    title = f"training env-steps/s, eager vs compile=True, {args.threads} thread(s); "
    title += result["machine"]
    plot(rows, out.with_suffix(".png"), title)
    print(f"wrote {out} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
