"""Where one training iteration spends its time (issue 26, item 1).

Wraps the methods of a learner, its env, networks and optimizers from the outside (the
learner code is unchanged) and accumulates the *exclusive* wall-clock time of each phase of
``learn()``: the rollout (policy forward, env step, terminal values from the critic, the
rollout's own bookkeeping), the actor loss, its backward through the dynamics, the actor's
gradient clip and Adam step, the TD(λ) targets, the critic epochs (forward, backward, Adam,
minibatch glue), the normalizer, logging, and what is left in ``update()`` / ``learn()``
(Python glue). One evaluation is timed separately and amortized over ``--eval-every``
iterations. A further iteration runs under ``torch.profiler`` to count the ATen ops and
autograd nodes per iteration, the share of the wall time spent inside ATen ops, and the top
ops by self time.

Each configuration: ``--warmup`` iterations untimed, then ``--iterations`` timed ones, then
(unless ``--no-torch-profiler``) one profiled iteration, then one evaluation. Writes
``benchmarks/results/profile_training.json`` (machine, torch version, per-phase seconds per
iteration and fractions, env-steps/s). On a CPU every op is synchronous, so wall-clock phase
times are exact; on CUDA the script synchronizes at each phase boundary (which slows it).

    python benchmarks/profile_training.py                      # SHAC/PC and SHA2C/OA, 256 and 1024
    python benchmarks/profile_training.py --learner shac --env pc --num-envs 4096
    python benchmarks/profile_training.py --learner bptt sha2c --env oa --iterations 5

``--env pc`` is PositionControl ``pmc`` with the learner defaults; ``--env oa`` is
ObstacleAvoidance with the 9x16 depth camera, the CNN actor and the options of the
docs/LEARNING.md recipe (``rewards={"loss_weights": {"oa": 10}, "oa_ground": True,
"oa_top": True}``, ``normalize_obs``, linear learning-rate schedule).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import Any

from machine import cpu_model, git_sha

RESULTS = Path(__file__).resolve().parent / "results"

ENVS: dict[str, dict[str, Any]] = {
    "pc": {
        "id": "DiffAero/PositionControl-v0",
        "env_kwargs": {"dynamics": "pmc"},
        "learner_overrides": {},
        "eval_every": 10,
    },
    "oa": {
        "id": "DiffAero/ObstacleAvoidance-v0",
        "env_kwargs": {
            "dynamics": "pmc",
            "sensor": "camera",
            "rewards": {"loss_weights": {"oa": 10.0}, "oa_ground": True, "oa_top": True},
        },
        "learner_overrides": {
            "encoder": "cnn",
            "normalize_obs": True,
            "lr_schedule": "linear",
            "lr_schedule_steps": 5_242_880,
            "lr_final_ratio": 0.1,
        },
        "eval_every": 20,
    },
}

# exclusive-time paths (see PhaseTimer) -> the rows of the report
CATEGORIES = (
    ("rollout: policy forward", ("rollout/policy",)),
    ("rollout: env step", ("rollout/env_step", "rollout/env_detach")),
    (
        "rollout: critic (terminal values)",
        ("rollout/terminal", "rollout/terminal/forward", "rollout/before_step"),
    ),
    ("rollout: glue (stacking, inputs, resets)", ("rollout",)),
    ("actor loss", ("actor_loss",)),
    ("actor backward (through the dynamics)", ("actor_step/optimizer/backward",)),
    ("actor clip + finite check", ("actor_step", "actor_step/optimizer")),
    ("actor Adam step", ("actor_step/optimizer/adam",)),
    ("targets (TD-lambda)", ("targets",)),
    ("critic epochs: forward", ("critic_update/forward",)),
    ("critic epochs: backward", ("critic_update/optimizer/backward",)),
    ("critic epochs: Adam step", ("critic_update/optimizer/adam",)),
    ("critic epochs: clip + minibatch glue", ("critic_update", "critic_update/optimizer")),
    ("normalizer", ("normalizer",)),
    ("logging / bookkeeping", ("logging", "rollout/logging")),
    ("update glue (Polyak, metrics)", ("update",)),
    ("learn loop (Python)", ("learn",)),
    ("evaluation (amortized)", ("evaluation",)),
)


def machine() -> dict[str, Any]:
    """CPU model, core count, torch and Python versions."""
    import torch

    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "threads": torch.get_num_threads(),
    }


class PhaseTimer:
    """Exclusive wall-clock time per nested phase path (``"actor_step/backward"``, ...).

    Time inside a nested phase counts for the nested path only, so the paths add up to the
    wall time of the outermost phase. With ``profiling`` each phase is also a
    ``torch.profiler.record_function`` range.
    """

    def __init__(self, sync: Callable[[], None] | None = None) -> None:
        self.stack: list[str] = []
        self.excl: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.t = time.perf_counter()
        self.sync = sync
        self.profiling = False

    def enter(self, name: str) -> str:
        """Start phase ``name`` inside the current one; returns its path."""
        if self.sync is not None:
            self.sync()
        now = time.perf_counter()
        if self.stack:
            self.excl[self.stack[-1]] += now - self.t
        top = self.stack[-1] if self.stack else "learn"
        path = name if top in ("learn", "update") else f"{top}/{name}"
        self.stack.append(path)
        self.calls[path] += 1
        self.t = now
        return path

    def exit(self) -> None:
        """End the innermost phase."""
        if self.sync is not None:
            self.sync()
        now = time.perf_counter()
        self.excl[self.stack.pop()] += now - self.t
        self.t = now

    def reset(self) -> None:
        """Forget the accumulated times."""
        self.excl.clear()
        self.calls.clear()

    def wrap(self, obj: Any, attr: str, name: str) -> None:
        """Replace ``obj.attr`` by a timed call of the original (an instance attribute)."""
        import torch

        orig = getattr(obj, attr)

        def timed(*args: Any, **kwargs: Any) -> Any:
            path = self.enter(name)
            ctx = torch.profiler.record_function(path) if self.profiling else nullcontext()
            try:
                with ctx:
                    return orig(*args, **kwargs)
            finally:
                self.exit()

        setattr(obj, attr, timed)


def instrument(learner: Any, timer: PhaseTimer) -> Callable[[], None]:
    """Wrap the learner's phases; returns a function that undoes the class-level patch."""
    import torch

    w = timer.wrap
    w(learner, "update", "update")
    w(learner, "_rollout", "rollout")
    w(learner.actor, "sample", "policy")
    w(learner.env, "step", "env_step")
    w(learner.env, "detach", "env_detach")
    w(learner, "_terminal", "terminal")
    w(learner, "_before_step", "before_step")
    w(learner, "_accumulate_step", "logging")
    w(learner, "actor_loss", "actor_loss")
    w(learner, "_actor_step", "actor_step")
    w(learner, "_optimizer_step", "optimizer")
    w(learner.actor_optim, "step", "adam")
    w(learner, "_update_normalizers", "normalizer")
    w(learner._acc, "add", "logging")
    w(learner._acc, "flush", "logging")
    w(learner, "_check_nonfinite", "logging")
    w(learner, "_count_nonfinite", "logging")
    if getattr(learner, "uses_critic", False):
        w(learner, "critic_targets", "targets")
        w(learner, "_critic_update", "critic_update")
        w(learner.critic, "step", "forward")
        w(learner.critic_optim, "step", "adam")
    orig_backward = torch.Tensor.backward

    def backward(self: torch.Tensor, *args: Any, **kwargs: Any) -> None:
        timer.enter("backward")
        ctx = torch.profiler.record_function("backward") if timer.profiling else nullcontext()
        try:
            with ctx:
                orig_backward(self, *args, **kwargs)
        finally:
            timer.exit()

    torch.Tensor.backward = backward

    def undo() -> None:
        torch.Tensor.backward = orig_backward

    return undo


def categorize(per_iter: dict[str, float]) -> tuple[dict[str, float], dict[str, float]]:
    """Seconds per report row, and the paths no row claimed (kept under ``other``)."""
    rows: dict[str, float] = {}
    claimed = set()
    for label, paths in CATEGORIES:
        rows[label] = sum(per_iter.get(p, 0.0) for p in paths)
        claimed.update(paths)
    other = {p: s for p, s in per_iter.items() if p not in claimed}
    if other:
        rows["other"] = sum(other.values())
    return rows, other


def profile_ops(learner: Any, timer: PhaseTimer, top: int) -> dict[str, Any]:
    """One iteration under ``torch.profiler``: op counts, ATen share of the wall time, top ops."""
    from torch.profiler import ProfilerActivity, profile

    timer.profiling = True
    start = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        learner.learn(learner.steps_per_iteration)
    wall = time.perf_counter() - start
    timer.profiling = False
    events = prof.events()
    aten_self = sum(e.self_cpu_time_total for e in events if e.name.startswith("aten::")) / 1e6
    nodes = sum(1 for e in events if e.name.startswith("autograd::engine::evaluate_function"))
    # top-level ATen ops (not called from inside another ATen op): the dispatches Python makes
    # ATen ops not called from inside another ATen op: the dispatches of Python and of the
    # autograd engine, counted per phase (the innermost enclosing phase range)
    paths = set(timer.calls)
    top_level = 0
    per_range: dict[str, int] = defaultdict(int)
    for e in events:
        if not e.name.startswith("aten::"):
            continue
        parent = e.cpu_parent
        if parent is not None and parent.name.startswith("aten::"):
            continue
        top_level += 1
        while parent is not None and parent.name not in paths:
            parent = parent.cpu_parent
        per_range[parent.name if parent is not None else "(outside phases)"] += 1
    # backward time by the phase whose forward op created the autograd node (sequence_nr)
    created: dict[int, str] = {}
    for e in events:
        if e.sequence_nr >= 0 and e.name.startswith("aten::"):
            parent = e.cpu_parent
            while parent is not None and parent.name not in paths:
                parent = parent.cpu_parent
            created.setdefault(e.sequence_nr, parent.name if parent is not None else "(outside)")
    by_phase: dict[str, float] = defaultdict(float)
    for e in events:
        if e.name.startswith("autograd::engine::evaluate_function"):
            if e.sequence_nr >= 0:
                origin = created.get(e.sequence_nr, "(unknown)")
            else:
                origin = "(AccumulateGrad)" if "AccumulateGrad" in e.name else "(unknown)"
            by_phase[origin] += e.cpu_time_total / 1e6
    actor_back = {k: v for k, v in by_phase.items() if not k.startswith("critic_update")}
    actor_total = sum(actor_back.values())
    averages = prof.key_averages()
    ranked = sorted(
        (a for a in averages if a.key.startswith(("aten::", "autograd::"))),
        key=lambda a: a.self_cpu_time_total,
        reverse=True,
    )[:top]
    return {
        "wall_s_under_profiler": round(wall, 4),
        "aten_self_s": round(aten_self, 4),
        "aten_share_of_wall": round(aten_self / wall, 4) if wall > 0 else None,
        "top_level_aten_ops": top_level,
        "top_level_aten_ops_by_range": dict(
            sorted(per_range.items(), key=lambda kv: kv[1], reverse=True)
        ),
        "autograd_nodes_evaluated": nodes,
        "backward_s_by_forward_phase": {
            k: round(v, 4) for k, v in sorted(by_phase.items(), key=lambda kv: -kv[1])
        },
        "actor_backward_share_by_forward_phase": {
            k: round(v / actor_total, 4)
            for k, v in sorted(actor_back.items(), key=lambda kv: -kv[1])
            if actor_total > 0
        },
        "top_ops_self_s": [
            {"op": a.key, "self_s": round(a.self_cpu_time_total / 1e6, 4), "calls": a.count}
            for a in ranked
        ],
    }


def run_config(args: argparse.Namespace, algo: str, env_key: str, num_envs: int) -> dict:
    """Profile one (learner, env, num_envs) configuration."""
    import gymnasium as gym
    import torch

    import diffaero_envs  # noqa: F401  (registers the ids)
    from diffaero_envs.learners import ALGORITHMS

    spec = ENVS[env_key]
    kwargs = {**spec["env_kwargs"], "device": args.device}
    t0 = time.perf_counter()
    env = gym.make_vec(spec["id"], num_envs=num_envs, seed=args.seed, **kwargs)
    eval_env = gym.make_vec(spec["id"], num_envs=args.eval_episodes, seed=10_000, **kwargs)
    overrides = dict(spec["learner_overrides"])
    learner = ALGORITHMS[algo](env, seed=args.seed, progress=False, log_interval=10, **overrides)
    setup_s = time.perf_counter() - t0
    spi = learner.steps_per_iteration

    sync = torch.cuda.synchronize if args.device.startswith("cuda") else None
    timer = PhaseTimer(sync)
    undo = instrument(learner, timer)
    try:
        learner.learn(spi * args.warmup)  # untimed: first-call allocations, caches
        timer.reset()
        timer.enter("learn")
        start = time.perf_counter()
        learner.learn(spi * args.iterations)
        wall = time.perf_counter() - start
        timer.exit()
        train_phases = {p: s / args.iterations for p, s in timer.excl.items()}
        calls = {p: n / args.iterations for p, n in timer.calls.items()}
        ops = None
        if not args.no_torch_profiler:
            timer.reset()
            ops = profile_ops(learner, timer, args.top_ops)
        start = time.perf_counter()
        learner.evaluate(eval_env, args.eval_episodes, seed=7)
        eval_s = time.perf_counter() - start
    finally:
        undo()
    eval_every = args.eval_every or spec["eval_every"]
    per_iter = dict(train_phases)
    per_iter["evaluation"] = eval_s / eval_every
    rows, other = categorize(per_iter)
    total = sum(rows.values())
    iter_s = wall / args.iterations
    out = {
        "learner": algo,
        "env": spec["id"],
        "env_key": env_key,
        "env_kwargs": spec["env_kwargs"],
        "learner_overrides": overrides,
        "num_envs": num_envs,
        "rollout_steps": learner.config.rollout_steps,
        "env_steps_per_iteration": spi,
        "setup_s": round(setup_s, 3),
        "warmup_iterations": args.warmup,
        "iterations": args.iterations,
        "iteration_s": round(iter_s, 4),
        "env_steps_per_s_training": round(spi / iter_s, 1),
        "evaluation": {
            "episodes": args.eval_episodes,
            "every_iterations": eval_every,
            "seconds": round(eval_s, 4),
        },
        "env_steps_per_s_with_evaluation": round(spi / total, 1),
        "phase_s_per_iteration": {k: round(v, 5) for k, v in rows.items()},
        "phase_fraction": {k: round(v / total, 4) for k, v in rows.items()},
        "paths_s_per_iteration": {k: round(v, 5) for k, v in sorted(per_iter.items())},
        "calls_per_iteration": dict(sorted(calls.items())),
        "unclaimed_paths": other,
        "torch_profiler": ops,
        "loadavg_1min_after": round(os.getloadavg()[0], 2),
    }
    env.close()
    eval_env.close()
    return out


def print_table(runs: list[dict]) -> None:
    """The fractions per phase, one column per configuration."""
    heads = [f"{r['learner']}/{r['env_key']}/{r['num_envs']}" for r in runs]
    labels = list(runs[0]["phase_fraction"]) if runs else []
    for r in runs[1:]:
        labels += [k for k in r["phase_fraction"] if k not in labels]
    print(f"{'phase':44s}" + "".join(f"{h:>18s}" for h in heads))
    for label in labels:
        cells = "".join(f"{100 * r['phase_fraction'].get(label, 0.0):17.1f}%" for r in runs)
        print(f"{label:44s}{cells}")
    print(f"{'iteration [s]':44s}" + "".join(f"{r['iteration_s']:18.3f}" for r in runs))
    print(
        f"{'env-steps/s (training)':44s}"
        + "".join(f"{r['env_steps_per_s_training']:18.0f}" for r in runs)
    )


def main() -> None:
    """Profile the grid of configurations and write the JSON."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--learner",
        nargs="+",
        default=["shac", "sha2c"],
        choices=("bptt", "shac", "sha2c"),
        help="learners, paired with --env (or one of either broadcast)",
    )
    p.add_argument("--env", nargs="+", default=["pc", "oa"], choices=sorted(ENVS))
    p.add_argument("--num-envs", nargs="+", type=int, default=[256, 1024])
    p.add_argument("--iterations", type=int, default=3, help="timed iterations per config")
    p.add_argument("--warmup", type=int, default=2, help="untimed iterations first")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=128, help="envs of the evaluation")
    p.add_argument(
        "--eval-every",
        type=int,
        default=None,
        help="iterations per evaluation to amortize over (default: 10 for pc, 20 for oa)",
    )
    p.add_argument("--no-torch-profiler", action="store_true", help="skip the op-level pass")
    p.add_argument("--top-ops", type=int, default=12, help="ops listed per config")
    p.add_argument("--out", default=str(RESULTS / "profile_training.json"))
    args = p.parse_args()
    learners, envs = list(args.learner), list(args.env)
    if len(learners) != len(envs):
        if len(learners) == 1:
            learners *= len(envs)
        elif len(envs) == 1:
            envs *= len(learners)
        else:
            p.error("--learner and --env need the same length, or one of them a single value")

    import torch

    torch.set_num_threads(args.threads)
    load_before = round(os.getloadavg()[0], 2)
    runs = []
    for algo, env_key in zip(learners, envs, strict=True):
        for n in args.num_envs:
            print(f"profiling {algo} on {env_key} with {n} envs ...", flush=True)
            runs.append(run_config(args, algo, env_key, n))
            r = runs[-1]
            print(
                f"  {r['iteration_s']:.3f} s/iteration, "
                f"{r['env_steps_per_s_training']:.0f} env-steps/s",
                flush=True,
            )
    payload = {
        "benchmark": "profile_training",
        "machine": machine(),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "git_sha": git_sha(),
        "device": args.device,
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "loadavg_1min_before": load_before,
        "notes": (
            "exclusive wall-clock seconds per phase and iteration; evaluation amortized over "
            "eval_every iterations; fractions of (iteration + amortized evaluation)"
        ),
        "runs": runs,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    os.replace(tmp, out)
    print_table(runs)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
