"""Interleaved A/B step throughput of two revisions: faster, slower or the same.

Absolute env-steps/s move by 10-30 % on a shared host, so a before/after comparison of two
separate benchmark runs says little. This script checks out revision A (default: ``HEAD~1``) and
B (``--head``; default: the working tree) in temporary git worktrees and times each point of
``benchmarks/fps.py`` (``--point``: one fresh process, best of ``--rounds`` rounds) alternately
with A's code and B's, ``--pairs`` times, so both see the same load. It reports every pair's
ratio B / A and their median per point.

Usage::

    python benchmarks/ab.py --base 5a50e62                    # default grid, 1 thread
    python benchmarks/ab.py --base main~3 --points pmc:4096 quad:1024 --pairs 7
    python benchmarks/ab.py --base main~3 --points oa:1024 --compile --steps 50   # a task

Writes ``results/ab_<name>.json`` and a PNG (``--name``, default ``step``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from machine import cpu_name

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DEFAULT_POINTS = ["pmc:1024", "pmc:8192", "quad:1024", "quad:8192"]
# task points (``oa:1024``): the task's default options (9 x 16 depth camera for OA)
TASK_POINTS = {"oa": "DiffAero/ObstacleAvoidance-v0", "racing": "DiffAero/Racing-v0"}


def worktree(path: Path, rev: str) -> Path:
    """A detached git worktree of ``rev`` at ``path``."""
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev],
        check=True, capture_output=True,
    )  # fmt: skip
    return path


def revision(tree: Path) -> str:
    """The commit checked out in ``tree`` (``+dirty`` for uncommitted changes)."""
    rev = subprocess.run(
        ["git", "-C", str(tree), "rev-parse", "--short", "HEAD"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    dirty = subprocess.run(
        ["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    return rev + ("+dirty" if dirty else "")


def time_point(tree: Path, point: str, args: argparse.Namespace) -> dict:
    """One fresh process of ``tree``'s ``fps.py --point``; ``tree`` is first on the path."""
    dynamics, num_envs = point.split(":")
    if dynamics in TASK_POINTS:  # a whole task through the public API (task_point.py)
        cmd = [
            sys.executable, str(ROOT / "benchmarks" / "task_point.py"), TASK_POINTS[dynamics],
            num_envs, "1" if args.compile else "0", str(args.steps), str(args.rounds),
            str(args.threads),
        ]  # fmt: skip
        env = {**os.environ, "PYTHONPATH": str(tree)}
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
        if out.returncode != 0:
            raise RuntimeError(f"{tree}: point {point} failed:\n{out.stderr[-3000:]}")
        return json.loads(out.stdout.strip().splitlines()[-1])
    cmd = [
        sys.executable, str(tree / "benchmarks" / "fps.py"), "--device", args.device,
        "--threads", str(args.threads), "--rounds", str(args.rounds),
        "--point", dynamics, num_envs, args.mode, "1" if args.compile else "0", str(args.steps),
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(tree)}  # this tree's package, not the installed one
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"{tree}: point {point} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare(base: Path, head: Path, args: argparse.Namespace) -> list[dict]:
    """Every point, ``--pairs`` alternating A/B runs (the order flips every pair)."""
    rows = []
    for point in args.points:
        fps_a, fps_b = [], []
        for k in range(args.pairs):
            order = ((base, fps_a), (head, fps_b)) if k % 2 == 0 else ((head, fps_b), (base, fps_a))
            for tree, sink in order:
                sink.append(time_point(tree, point, args)["fps"])
        ratios = [b / a for a, b in zip(fps_a, fps_b, strict=True)]
        rows.append({
            "point": point, "fps_a": fps_a, "fps_b": fps_b, "ratios": ratios,
            "median_ratio": statistics.median(ratios),
        })  # fmt: skip
        print(f"{point:>12}: B/A median {rows[-1]['median_ratio']:.3f}  "
              f"({', '.join(f'{r:.3f}' for r in ratios)})", flush=True)  # fmt: skip
    return rows


def plot(rows: list[dict], path: Path, title: str) -> None:
    """Each pair's B/A ratio per point, with the median."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.6 * len(rows) + 3, 4))
    for i, row in enumerate(rows):
        ax.plot([i] * len(row["ratios"]), row["ratios"], "o", alpha=0.5, color="C0")
        ax.plot([i - 0.2, i + 0.2], [row["median_ratio"]] * 2, "-", color="C3", lw=2)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(range(len(rows)), [r["point"] for r in rows])
    ax.set_ylabel("env-steps/s, B / A")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    """Parse the options, build A's worktree, run the interleaved pairs, write JSON and PNG."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--base", default="HEAD~1", help="revision A")
    parser.add_argument("--head", default=None, help="revision B (default: the working tree)")
    parser.add_argument(
        "--points", nargs="+", default=DEFAULT_POINTS, help="DYNAMICS:NUM_ENVS or oa:NUM_ENVS"
    )
    parser.add_argument("--mode", default="random", choices=("random", "freefall"))
    parser.add_argument("--compile", action="store_true", help="compile=True in both")
    parser.add_argument("--steps", type=int, default=200, help="timed steps per round")
    parser.add_argument("--rounds", type=int, default=3, help="rounds per process (best kept)")
    parser.add_argument("--pairs", type=int, default=5, help="A/B pairs per point")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--name", default="step", help="results/ab_<name>.json")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # a kill still removes the worktrees

    with tempfile.TemporaryDirectory() as tmp:
        base = worktree(Path(tmp) / "a", args.base)
        head = ROOT if args.head is None else worktree(Path(tmp) / "b", args.head)
        try:
            revs = {"a": revision(base), "b": revision(head)}
            print(f"A = {revs['a']}, B = {revs['b']}", flush=True)
            rows = compare(base, head, args)
        finally:
            for tree in {base, head} - {ROOT}:
                subprocess.run(
                    ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                    check=False,
                )
    options = {k: v for k, v in vars(args).items() if k != "name"}
    result = {"machine": cpu_name(), "revisions": revs, "options": options, "points": rows}
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"ab_{args.name}.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    title = f"A {revs['a']} vs B {revs['b']}, {args.mode}, {args.threads} thread(s)"
    title += f"; {result['machine']}"
    plot(rows, out.with_suffix(".png"), title)
    print(f"wrote {out} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
