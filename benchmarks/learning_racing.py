"""Racing learning benchmark (issue 27): runs of ``examples/train_racing.py``, one JSON, one PNG.

Each run trains (or flies the scripted controller) through ``examples/train_racing.py`` and its
summary becomes one entry of ``runs`` in ``benchmarks/results/learning_racing.json``: ``learner``,
``env_id``, ``env_kwargs``, ``env_steps``, ``train_seconds``, ``lap_success`` (first lap of 1024
fresh episodes, seed ``10_000 + seed``, never a training seed), ``mean_lap_time_s``,
``gates_per_second``, ``checkpoint``, plus the command, the learning curve, the CPU, the commit
and the load average. A run that repeats an entry's learner, env id and env options replaces it.
Everything after ``--`` goes to ``train_racing.py``::

    python benchmarks/learning_racing.py -- --learner bptt --time-budget 420 --eval-every-s 60
    python benchmarks/learning_racing.py --add runs/racing/summary.json   # an existing summary
    python benchmarks/learning_racing.py --plot-only
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results" / "learning_racing.json"


def _load(path: Path) -> Any:
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def entry(summary: dict[str, Any], command: list[str], label: str | None = None) -> dict[str, Any]:
    """One ``runs`` entry from a ``train_racing.py`` summary."""
    machine = _load(HERE / "machine.py")
    keys = ("learner", "env_id", "env_kwargs", "env_steps", "train_seconds", "lap_success")
    keys += ("mean_lap_time_s", "gates_per_second", "mean_gates", "episodes", "checkpoint")
    out = {k: summary.get(k) for k in keys}
    checkpoint = out["checkpoint"]
    if checkpoint and Path(checkpoint).is_absolute() and Path(checkpoint).is_relative_to(ROOT):
        out["checkpoint"] = str(Path(checkpoint).relative_to(ROOT))
    out.update(
        label=label,
        untrained=summary.get("untrained"),
        curve=summary.get("curve", []),
        eval_seed=summary.get("eval_seed"),
        command=" ".join(["python examples/train_racing.py", *command]),
        cpu=machine.cpu_model(),
        commit=machine.git_sha(ROOT),
        load1=os.getloadavg()[0],
    )
    return out


def merge(results: dict[str, Any], new: dict[str, Any]) -> None:
    """Add ``new`` to ``results["runs"]``, replacing an entry of the same run."""

    def key(run: dict[str, Any]) -> str:
        return json.dumps([run["learner"], run["env_id"], run["env_kwargs"]], sort_keys=True)

    runs = [r for r in results.setdefault("runs", []) if key(r) != key(new)]
    results["runs"] = [*runs, new]


def plot(results: dict[str, Any], path: Path) -> None:
    """Lap success over training seconds (one line per run; the scripted controller dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for run in results["runs"]:
        label = run.get("label") or f"{run['learner']} {run['env_kwargs'].get('dynamics', '')}"
        if run["learner"] == "scripted":
            ax.axhline(run["lap_success"], ls="--", c="grey", label=f"{label} (no training)")
            continue
        curve = run.get("curve") or []
        xs = [0.0] + [p["train_s"] for p in curve] + [run["train_seconds"]]
        ys = [run["untrained"]["lap_success"]] + [p["lap_success"] for p in curve]
        ys.append(run["lap_success"])
        ax.plot(xs, ys, marker="o", ms=3, label=label)
    ax.set_xlabel("training time [s] (2-core CPU, 1 thread)")
    ax.set_ylabel("lap success (fresh episodes)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("Racing-v0: first lap of fresh episodes")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run (or add) one racing run, merge it into the results JSON, redraw the PNG."""
    argv = sys.argv[1:] if argv is None else argv
    passthrough: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, passthrough = argv[:cut], argv[cut + 1 :]
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--results", type=Path, default=RESULTS, help="the JSON to merge into")
    p.add_argument("--add", type=Path, default=None, help="merge this existing summary JSON")
    p.add_argument("--command", default="", help="with --add: the options it was run with")
    p.add_argument("--label", default=None, help="the run's name in the plot")
    p.add_argument("--plot-only", action="store_true", help="only redraw the PNG")
    args = p.parse_args(argv)
    results = json.loads(args.results.read_text()) if args.results.exists() else {"runs": []}
    if args.add is not None:
        summary = json.loads(args.add.read_text())
        merge(results, entry(summary, args.command.split(), args.label))
    elif not args.plot_only:
        summary = _load(ROOT / "examples" / "train_racing.py").main(passthrough)
        merge(results, entry(summary, passthrough, args.label))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(results, indent=2) + "\n")
    if results["runs"]:
        plot(results, args.results.with_suffix(".png"))
    return results


if __name__ == "__main__":
    main()
