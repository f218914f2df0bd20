"""Learning benchmark: success rate against env steps and wall-clock time (issue 7 targets).

Each (algorithm, env, dynamics) run trains with the SPEC.md 9.2 defaults and, every
``--eval-every`` iterations, evaluates the deterministic policy on ``--eval-episodes`` episodes
of a separate env (evaluation time is not counted as training time). A run stops at its time
budget, or once it reached ``--target`` success in two consecutive evaluations. Writes
``<out>.json`` (machine, torch version, git SHA, config, every curve point, and per run the
time and env steps to reach the target) and ``<out>.png`` (the curves).

Targets of issue 7 on the CPU: SHAC and BPTT reach 99% on PositionControl (pmc) within 5
minutes; SHA2C reaches 90% on ObstacleAvoidance (pmc, 9x16 camera) and beats BPTT and SHAC at
equal env steps; the best learner compared over the four dynamics models.

    python benchmarks/learning.py                                     # PC pmc, 3 learners
    python benchmarks/learning.py --algos shac --dynamics pmc pmd quad simple_quad
    python benchmarks/learning.py --env DiffAero/ObstacleAvoidance-v0 --sensor camera \
        --algos sha2c --budget-steps 2621440 --no-early-stop --eval-every 20 --target 0.9 \
        --set normalize_obs=true lr_schedule=linear lr_schedule_steps=2621440 \
        lr_final_ratio=0.1                                             # CNN actor (SPEC 9.1)
    python benchmarks/learning.py --algos bptt --dynamics pmc pmd quad simple_quad \
        --quad-preset crazyflie2 --budget-s 150

``--budget-steps`` with ``--no-early-stop`` gives several learners the same env-step budget;
``--set KEY=VALUE`` overrides any learner-config field (values read as JSON).
Each run records the 1-minute load average (the CPU is shared), and with ``--save-dir`` its
checkpoint (rewritten after every evaluation). The ``default`` quad preset keeps the original's
K = 1/s rate loop, which a memoryless policy does not learn to fly within these budgets (see
``--quad-preset``).

SIGINT (Ctrl-C) or SIGTERM ends the current run at the next iteration boundary and skips the
remaining ones; the JSON (with ``"interrupted": "SIGINT"``), the PNG and, with ``--save-dir``,
the checkpoint of the stopped run are still written, then the process exits with code
``128 + signal``. A second signal ends it at once.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import torch

from diffaero_envs.learners.signals import StopRequest

RESULTS = Path(__file__).resolve().parent / "results"
DYNAMICS = ("pmc", "pmd", "quad", "simple_quad")


def machine_name(device: str) -> str:
    """A short description of the machine the benchmark ran on."""
    if device.startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(0)
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores"


def git_sha() -> str:
    """The current commit, or ``unknown``."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            check=True,
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def parse_overrides(items: list[str]) -> dict:
    """``key=value`` learner-config overrides; values are read as JSON (else kept as text)."""
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set expects key=value, got {item!r}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        out[key.replace("-", "_")] = tuple(value) if isinstance(value, list) else value
    return out


def run_one(
    args: argparse.Namespace, algo: str, dynamics: str, stop: StopRequest | None = None
) -> dict:
    """Train one learner and return its curve (up to the stop, once ``stop`` is requested)."""
    stop = StopRequest(signals=()) if stop is None else stop
    import gymnasium as gym

    import diffaero_envs  # noqa: F401  (registers the ids)
    from diffaero_envs.learners import ALGORITHMS

    kwargs = {"dynamics": dynamics, "device": args.device}
    if args.sensor:
        kwargs["sensor"] = args.sensor
    if dynamics == "quad":
        kwargs["dynamics_preset"] = args.quad_preset
    kwargs.update(parse_overrides(args.env_set or []))
    env = gym.make_vec(args.env, num_envs=args.num_envs, seed=args.seed, **kwargs)
    eval_env = gym.make_vec(args.env, num_envs=args.eval_episodes, seed=10_000, **kwargs)
    overrides = {}
    if args.encoder:
        overrides["encoder"] = args.encoder
    elif "perception" in getattr(env.single_observation_space, "spaces", {}):
        overrides["encoder"] = "cnn"  # SPEC.md 9.1: the CNN encoder for depth images
    if args.rollout_steps:
        overrides["rollout_steps"] = args.rollout_steps
    if args.actor_lr:
        overrides["actor_lr"] = args.actor_lr
    overrides.update(parse_overrides(args.set or []))
    learner = ALGORITHMS[algo](env, seed=args.seed, progress=False, log_interval=10, **overrides)
    per_chunk = learner.steps_per_iteration * args.eval_every
    untrained = learner.evaluate(eval_env, args.eval_episodes, seed=7)
    curve, elapsed, hits = [{"env_steps": 0, "time_s": 0.0, **untrained}], 0.0, 0
    reached, first = None, None
    load = [os.getloadavg()[0]]
    while elapsed < args.budget_s and learner.env_steps < (args.budget_steps or float("inf")):
        if stop.requested:
            break
        start = time.perf_counter()
        learner.learn(per_chunk)  # returns at an iteration boundary once a signal arrived
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        elapsed += time.perf_counter() - start
        if stop.requested:
            break
        stats = learner.evaluate(eval_env, args.eval_episodes, seed=7)
        point = {"env_steps": learner.env_steps, "time_s": round(elapsed, 2), **stats}
        load.append(os.getloadavg()[0])
        curve.append(point)
        hits = hits + 1 if stats["success_rate"] >= args.target else 0
        if hits == 1 and reached is None:
            reached = {"env_steps": learner.env_steps, "time_s": round(elapsed, 2)}
        if hits == 0:
            reached = None
        if hits == 2 and first is None:
            first = reached
        print(
            f"{algo:6s} {dynamics:11s} {elapsed:7.1f} s {learner.env_steps:>10d} steps  "
            f"success {stats['success_rate']:.3f}  return {stats['return']:8.1f}",
            flush=True,
        )
        if args.save_dir:  # after every evaluation: a stopped run keeps its latest policy
            learner.save(Path(args.save_dir) / f"{algo}_{dynamics}.pt")
        if hits >= 2 and not args.no_early_stop:
            break
    if stop.requested and args.save_dir:  # the updates since the last evaluation too
        print(f"{stop.signal_name}: saving {algo} / {dynamics} at {learner.env_steps} steps")
        learner.save(Path(args.save_dir) / f"{algo}_{dynamics}.pt")
    return {
        "algorithm": algo,
        "env": args.env,
        "dynamics": dynamics,
        "dynamics_preset": kwargs.get("dynamics_preset"),
        "num_envs": args.num_envs,
        "env_overrides": parse_overrides(args.env_set or []),
        "learner_config": learner.config.to_dict(),
        "loadavg_1min": {"mean": round(sum(load) / len(load), 2), "max": round(max(load), 2)},
        "curve": curve,
        "final_success": curve[-1]["success_rate"],
        "best_success": max(p["success_rate"] for p in curve),
        "reached_target": first,
        "interrupted": stop.requested,
        "env_steps_trained": learner.env_steps,
    }


def plot(payload: dict, path: Path) -> None:
    """Success rate against env steps (left) and wall-clock training time (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    env_counts = {run.get("num_envs") for run in payload["runs"]}
    rates = {run.get("learner_config", {}).get("actor_lr") for run in payload["runs"]}
    labels = [(r["algorithm"], r["dynamics"], r.get("num_envs")) for r in payload["runs"]]
    budgets = {run["curve"][-1]["env_steps"] for run in payload["runs"]}
    budgets = budgets if len(set(labels)) < len(labels) else set()  # only to tell runs apart
    overrides = {
        json.dumps(run.get("env_overrides") or {}, sort_keys=True) for run in payload["runs"]
    }
    for run in payload["runs"]:
        label = f"{run['algorithm']} / {run['dynamics']}"
        if run.get("dynamics_preset"):
            label += f" ({run['dynamics_preset']})"
        if len(env_counts) > 1:
            label += f", {run.get('num_envs')} envs"
        if len(rates) > 1:
            label += f", lr {run.get('learner_config', {}).get('actor_lr'):g}"
        if len(budgets) > 1:
            label += f", {run['curve'][-1]['env_steps'] / 1e6:.1f} M steps"
        if len(overrides) > 1 and run.get("env_overrides"):
            label += ", " + ", ".join(f"{k}={v}" for k, v in run["env_overrides"].items())
        label = run.get("label", label)  # merged ablation files name their runs
        steps = [p["env_steps"] for p in run["curve"]]
        times = [p["time_s"] for p in run["curve"]]
        success = [p["success_rate"] for p in run["curve"]]
        axes[0].plot(steps, success, marker=".", label=label)
        axes[1].plot(times, success, marker=".", label=label)
    for ax, xlabel in zip(axes, ("env steps", "training time [s]"), strict=True):
        ax.axhline(payload["config"]["target"], color="grey", ls="--", lw=0.8)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate (deterministic policy)")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"{payload['config']['env']} on {payload['machine']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    """Run the grid of (algorithm, dynamics) and write JSON + PNG."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--env", default="DiffAero/PositionControl-v0")
    p.add_argument("--algos", nargs="+", default=["bptt", "shac", "sha2c"])
    p.add_argument("--dynamics", nargs="+", default=["pmc"], choices=DYNAMICS)
    p.add_argument("--sensor", default=None)
    p.add_argument(
        "--quad-preset",
        default="default",
        choices=("default", "crazyflie2"),
        help="dynamics_preset of quad runs (default: the original's 1/s rate loop)",
    )
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget-s", type=float, default=120.0, help="training seconds per run")
    p.add_argument("--budget-steps", type=int, default=None, help="env steps per run")
    p.add_argument("--no-early-stop", action="store_true", help="use the whole budget")
    p.add_argument("--encoder", default=None, help="actor encoder (default: cnn with images)")
    p.add_argument("--rollout-steps", type=int, default=None, help="override T")
    p.add_argument("--actor-lr", type=float, default=None, help="override the actor lr")
    p.add_argument(
        "--set",
        nargs="+",
        metavar="KEY=VALUE",
        help="learner-config overrides, values as JSON, e.g. --set encoder=rcnn "
        "actor_lr_schedule=linear hidden_sizes=[512,256]",
    )
    p.add_argument(
        "--env-set",
        nargs="+",
        metavar="KEY=VALUE",
        help="env keyword overrides (training and evaluation env), values as JSON, e.g. "
        "--env-set privileged_layout=sorted",
    )
    p.add_argument("--eval-every", type=int, default=10, help="iterations between evals")
    p.add_argument("--eval-episodes", type=int, default=128)
    p.add_argument("--target", type=float, default=0.99)
    p.add_argument("--save-dir", default=None, help="each run's checkpoint, after every evaluation")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--out", default=str(RESULTS / "learning"), help="output path stem")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    with StopRequest() as stop:  # held until the files are written
        runs = []
        for d, a in itertools.product(args.dynamics, args.algos):
            runs.append(run_one(args, a, d, stop))
            if stop.requested:
                break
        write_results(args, runs, stop.signal_name)
    if stop.requested:
        raise SystemExit(stop.exit_code)


def write_results(args: argparse.Namespace, runs: list[dict], interrupted: str | None) -> None:
    """Write ``<out>.json`` and ``<out>.png`` and print each run's time to target."""
    payload = {
        "benchmark": "learning",
        "machine": machine_name(args.device),
        "device": args.device,
        "torch": torch.__version__,
        "threads": args.threads,
        "git_sha": git_sha(),
        "config": vars(args),
        "interrupted": interrupted,
        "runs": runs,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    os.replace(tmp, out.with_suffix(".json"))  # never a half-written JSON
    plot(payload, out.with_suffix(".png"))
    for run in runs:
        r = run["reached_target"]
        when = f"{r['time_s']} s / {r['env_steps']} steps" if r else "not reached"
        print(f"{run['algorithm']:6s} {run['dynamics']:11s} target {args.target}: {when}")
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
