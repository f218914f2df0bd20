"""Physics throughput of PositionControl: env-steps per second (SPEC.md section 11).

Method (the original DiffAero benchmark's): PositionControl, ``randomize=False``, env built,
``reset()`` called, clock started right after the reset, ``steps`` calls of ``step`` under
``torch.no_grad()``, device synchronized before the clock stops. Everything in ``step`` is
timed: action checks, dynamics, termination, rewards, observations and same-step autoresets.
Each point repeats reset + timed steps ``--rounds`` times (default 3) and reports the best round
(``fps``) with the median and every round (``fps_median``, ``fps_rounds``).

Variants: ``freefall`` (zero *physical* action through ``step_physical``, so drones fall out of
the box and resets happen continuously) and ``random`` (uniform normalized actions drawn inside
the timed loop from a seeded generator). Each (dynamics, num_envs, mode) point runs in a fresh
subprocess so that peak memory (``ru_maxrss``) and compile caches do not leak between points.

Multi-agent grid (``--multi-agent``): MultiAgentPositionControl with 4 and 8 agents per world at
1024 and 4096 worlds, reported as agent-steps per second, next to single-agent PositionControl
timed in the same process (interleaved rounds, best round) at the same number of worlds (N envs)
and of drones (N·n envs), with the cost per agent-step relative to both. Written to
``results/fps_ma_<device>.json``. On a shared CPU add ``--threads 1 --cpu-time``.
``--ma-task oa`` times MultiAgentObstacleAvoidance against single-agent ObstacleAvoidance
instead (default camera 9x16, outdoor scene; 256 and 1024 worlds), written to
``results/fps_ma_oa_<device>.json``.

Usage::

    python benchmarks/fps.py                      # CPU grid, eager + compiled, writes results/
    python benchmarks/fps.py --device cuda --steps 2000
    python benchmarks/fps.py --quick              # small grid, for a smoke run
    python benchmarks/fps.py --multi-agent        # agent-steps/s of the multi-agent task
    python benchmarks/fps.py --multi-agent --ma-task oa --quick   # multi-agent obstacle avoidance
    python benchmarks/fps.py --multi-agent --ma-compile --threads 1  # every env compile=True
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

from diffaero_envs import keep_freed_memory

RESULTS = Path(__file__).resolve().parent / "results"
DYNAMICS = ("pmc", "pmd", "quad", "simple_quad")
PC_ID = "DiffAero/PositionControl-v0"
MA_ID = "DiffAero/MultiAgentPositionControl-v0"
# --ma-task: (multi-agent id, its single-agent baseline id)
MA_TASKS = {
    "pc": (MA_ID, PC_ID),
    "oa": ("DiffAero/MultiAgentObstacleAvoidance-v0", "DiffAero/ObstacleAvoidance-v0"),
}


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
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}"


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def make_stepper(
    env_id: str, num_envs: int, mode: str, device: str, dynamics: str, **kwargs: object
) -> tuple[object, object]:
    """``(env, one_step)``: the env (``randomize=False``, seed 0) and a step of ``mode``.

    ``one_step()`` returns ``(terminated, truncated)``; ``freefall`` is the zero physical
    action, ``random`` uniform normalized actions from a seeded generator (drawn inside the
    step). The timed loops keep the step's masks, as a rollout buffer would, and count the
    resets after the clock stopped (:func:`count_resets`): a reduction per step costs ~5 % of a
    compiled step at 4096 envs.
    """
    import gymnasium as gym

    import diffaero_envs  # noqa: F401

    env = gym.make_vec(
        env_id, num_envs=num_envs, device=device, dynamics=dynamics, randomize=False, seed=0,
        **kwargs,
    )  # fmt: skip
    shape = env.action_space.shape  # [N, act] or, multi-agent, [N, n_agents, act]
    gen = torch.Generator(device=device).manual_seed(0)
    zero_physical = torch.zeros(shape, device=device)

    def one_step() -> tuple[torch.Tensor, torch.Tensor]:
        if mode == "freefall":
            _, _, term, trunc, _ = env.step_physical(zero_physical)
        else:
            action = torch.rand(shape, generator=gen, device=device) * 2 - 1
            _, _, term, trunc, _ = env.step(action)
        return term, trunc

    return env, one_step


def count_resets(masks: list[tuple[torch.Tensor, torch.Tensor]]) -> int:
    """Envs that finished (terminated or truncated) over the kept ``(term, trunc)`` masks."""
    return sum(int((term | trunc).sum()) for term, trunc in masks)


def _clock(cpu_time: bool):
    """The process CPU clock (``--cpu-time``: robust to other processes) or the wall clock."""
    return time.process_time if cpu_time else time.perf_counter


def measure_point(
    dynamics: str,
    num_envs: int,
    mode: str,
    device: str,
    steps: int,
    compile_: bool,
    threads: int | None = None,
    cpu_time: bool = False,
    rounds: int = 3,
) -> dict:
    """Time one configuration in this process (called inside the per-point subprocess)."""
    torch.set_num_threads(threads or max(1, os.cpu_count() or 1))
    clock = _clock(cpu_time)
    env, one_step = make_stepper(PC_ID, num_envs, mode, device, dynamics, compile=compile_)
    with torch.no_grad():
        t_compile = time.perf_counter()
        env.reset(seed=0)
        warmup = 60 if compile_ else 5  # compiled cores are built on first use
        for _ in range(warmup):
            one_step()
        _sync(device)
        compile_s = time.perf_counter() - t_compile
        times = []
        for _ in range(rounds):  # every round starts from the same reset
            env.reset(seed=0)
            _sync(device)
            start = clock()
            masks = [one_step() for _ in range(steps)]
            _sync(device)
            times.append(clock() - start)
            resets = count_resets(masks)
    seconds = min(times)
    return {
        "dynamics": dynamics,
        "num_envs": num_envs,
        "mode": mode,
        "compile": compile_,
        "device": device,
        "steps": steps,
        "seconds": seconds,
        "fps": num_envs * steps / seconds,
        "fps_median": num_envs * steps / sorted(times)[len(times) // 2],
        "fps_rounds": [num_envs * steps / t for t in times],
        "us_per_step": seconds / steps * 1e6,
        "resets_per_step": resets / steps,
        "warmup_seconds": compile_s,
        "peak_memory_mb": _peak_memory_mb(device),
    }


def measure_multi_agent(
    dynamics: str,
    num_envs: int,
    n_agents: int,
    mode: str,
    device: str,
    steps: int,
    rounds: int = 5,
    threads: int | None = None,
    cpu_time: bool = False,
    task: str = "pc",
    compile_: bool = False,
) -> dict:
    """Multi-agent PC vs single-agent PC with N and N·n envs, timed in interleaved rounds.

    ``task="oa"`` compares multi-agent and single-agent Obstacle Avoidance instead (the
    ``pc_*`` keys then name the single-agent OA baseline). ``compile_``: all three envs with
    ``compile=True``.

    The three envs live in this process; every round resets each (seed 0) and times ``steps``
    steps of each in turn, so load changes on a shared machine hit all three alike. The best
    round of each gives its nanoseconds per agent-step (the median is reported too).
    """
    torch.set_num_threads(threads or max(1, os.cpu_count() or 1))
    clock = _clock(cpu_time)
    ma_id, single_id = MA_TASKS[task]
    kw = {"compile": compile_}
    cases = {
        "ma": make_stepper(ma_id, num_envs, mode, device, dynamics, n_agents=n_agents, **kw),
        "pc_same_worlds": make_stepper(single_id, num_envs, mode, device, dynamics, **kw),
        "pc_same_drones": make_stepper(
            single_id, num_envs * n_agents, mode, device, dynamics, **kw
        ),
    }
    agents = {"ma": num_envs * n_agents, "pc_same_worlds": num_envs}
    agents["pc_same_drones"] = num_envs * n_agents
    times: dict[str, list[float]] = {k: [] for k in cases}
    resets = 0.0
    with torch.no_grad():
        for env, one_step in cases.values():
            env.reset(seed=0)
            for _ in range(5):
                one_step()
        for _ in range(rounds):
            for name, (env, one_step) in cases.items():
                env.reset(seed=0)
                _sync(device)
                start = clock()
                masks = [one_step() for _ in range(steps)]
                _sync(device)
                times[name].append(clock() - start)
                if name == "ma":
                    resets = count_resets(masks) / steps
    ns = {k: min(v) / (steps * agents[k]) * 1e9 for k, v in times.items()}
    median = {k: sorted(v)[len(v) // 2] / (steps * agents[k]) * 1e9 for k, v in times.items()}
    return {
        "task": ma_id,
        "dynamics": dynamics,
        "num_envs": num_envs,
        "n_agents": n_agents,
        "mode": mode,
        "compile": compile_,
        "device": device,
        "steps": steps,
        "rounds": rounds,
        "clock": "process" if cpu_time else "wall",
        "agent_steps_per_s": 1e9 / ns["ma"],
        "ns_per_agent_step": ns["ma"],
        "ns_per_agent_step_median": median["ma"],
        "pc_same_worlds_ns": ns["pc_same_worlds"],
        "pc_same_drones_ns": ns["pc_same_drones"],
        "vs_pc_same_worlds": ns["ma"] / ns["pc_same_worlds"],
        "vs_pc_same_drones": ns["ma"] / ns["pc_same_drones"],
        "vs_pc_same_drones_median": median["ma"] / median["pc_same_drones"],
        "resets_per_step": resets,
    }


def measure_rollout_memory(dynamics: str, num_envs: int, device: str, horizon: int = 32) -> dict:
    """Peak memory of a ``horizon``-step differentiable rollout with backward."""
    import gymnasium as gym

    import diffaero_envs  # noqa: F401

    env = gym.make_vec(
        "DiffAero/PositionControl-v0",
        num_envs=num_envs,
        device=device,
        dynamics=dynamics,
        randomize=False,
        seed=0,
    )
    core = env.unwrapped.core
    env.reset(seed=0)
    policy = torch.nn.Sequential(
        torch.nn.Linear(core.obs_dim, 128),
        torch.nn.ELU(),
        torch.nn.Linear(128, core.action_dim),
        torch.nn.Tanh(),
    ).to(device)
    obs = env.get_obs()
    start = time.perf_counter()
    loss = 0.0
    for _ in range(horizon):
        obs, _, _, _, info = env.step(policy(obs))
        loss = loss - info["diff_reward"].mean()
    loss.backward()
    _sync(device)
    return {
        "dynamics": dynamics,
        "num_envs": num_envs,
        "horizon": horizon,
        "device": device,
        "seconds": time.perf_counter() - start,
        "peak_memory_mb": _peak_memory_mb(device),
    }


def _peak_memory_mb(device: str) -> float:
    if device.startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def _run_subprocess(args: list[str]) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, *args], capture_output=True, text=True, check=False
    )
    if out.returncode != 0:
        raise RuntimeError(f"benchmark point {args} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def plot(results: list[dict], path: Path, title: str) -> None:
    """FPS against env count, one line per (dynamics, mode, compile)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for ax, mode in zip(axes, ("freefall", "random"), strict=True):
        for dyn in DYNAMICS:
            for compiled in (False, True):
                pts = sorted(
                    (r["num_envs"], r["fps"])
                    for r in results
                    if r["dynamics"] == dyn and r["mode"] == mode and r["compile"] == compiled
                )
                if pts:
                    xs, ys = zip(*pts, strict=True)
                    style = "-o" if not compiled else "--s"
                    ax.plot(xs, ys, style, label=f"{dyn} {'compiled' if compiled else 'eager'}")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("num_envs")
        ax.set_title(f"PositionControl, {mode} actions")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("env-steps / s")
    axes[1].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    """Run the grid (or one point with ``--point``) and write JSON + PNG to ``results/``."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--steps", type=int, default=200, help="timed steps per point (GPU: use 2000+)"
    )
    parser.add_argument("--num-envs", type=int, nargs="+", default=[256, 1024, 4096, 8192])
    parser.add_argument("--dynamics", nargs="+", default=list(DYNAMICS), choices=DYNAMICS)
    parser.add_argument(
        "--modes", nargs="+", default=["freefall", "random"], choices=["freefall", "random"]
    )
    parser.add_argument(
        "--compile-num-envs",
        type=int,
        nargs="*",
        default=[4096, 8192],
        help="env counts also measured with compile=True (empty: none)",
    )
    parser.add_argument(
        "--rounds", type=int, default=3, help="timed rounds per point (the best is reported)"
    )
    parser.add_argument("--memory-num-envs", type=int, default=4096)
    parser.add_argument("--quick", action="store_true", help="small grid: 1024/4096 envs, 50 steps")
    parser.add_argument(
        "--multi-agent",
        action="store_true",
        help="multi-agent grid (agent-steps/s, vs single-agent PC) instead of the PC grid",
    )
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 8], help="--multi-agent")
    parser.add_argument(
        "--ma-task",
        choices=sorted(MA_TASKS),
        default="pc",
        help="--multi-agent: position control (pc) or obstacle avoidance (oa)",
    )
    parser.add_argument(
        "--ma-compile",
        action="store_true",
        help="--multi-agent: every env (multi-agent and baselines) with compile=True",
    )
    parser.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=None,
        help="torch CPU threads (default: all cores); several: each PC point runs with each and "
        "keeps the fastest (the multi-agent grid uses the first)",
    )
    parser.add_argument(
        "--cpu-time",
        action="store_true",
        help="CPU device: time with the process CPU clock (shared machines; use --threads 1)",
    )
    parser.add_argument(
        "--keep-freed-memory",
        action="store_true",
        help="call diffaero_envs.keep_freed_memory() first (glibc keeps freed large blocks)",
    )
    parser.add_argument("--out", default=None, help="output stem (default results/fps_<device>)")
    parser.add_argument(
        "--point", nargs=5, metavar=("DYN", "N", "MODE", "COMPILE", "STEPS"), help=argparse.SUPPRESS
    )
    parser.add_argument("--memory-point", nargs=2, metavar=("DYN", "N"), help=argparse.SUPPRESS)
    parser.add_argument(
        "--ma-point",
        nargs=5,
        metavar=("DYN", "N", "AGENTS", "MODE", "STEPS"),
        help=argparse.SUPPRESS,
    )
    args = parser.parse_args()
    if args.keep_freed_memory and not keep_freed_memory():
        print("keep_freed_memory: not glibc, the default allocator is used", file=sys.stderr)
    thread_counts = args.threads or [None]
    args.threads = thread_counts[0]  # the per-point subprocesses and the multi-agent grid

    if args.point:
        dyn, n, mode, comp, steps = args.point
        r = measure_point(
            dyn, int(n), mode, args.device, int(steps), comp == "1", args.threads, args.cpu_time,
            args.rounds,
        )  # fmt: skip
        print(json.dumps(r))
        return
    if args.ma_point:
        dyn, n, agents, mode, steps = args.ma_point
        r = measure_multi_agent(
            dyn, int(n), int(agents), mode, args.device, int(steps),
            threads=args.threads, cpu_time=args.cpu_time, task=args.ma_task,
            compile_=args.ma_compile,
        )  # fmt: skip
        print(json.dumps(r))
        return
    if args.multi_agent:
        run_multi_agent(args)
        return
    if args.memory_point:
        dyn, n = args.memory_point
        print(json.dumps(measure_rollout_memory(dyn, int(n), args.device)))
        return

    if args.quick:
        args.num_envs, args.steps, args.compile_num_envs = [1024, 4096], 50, []
    results, memory = [], []
    for dyn in args.dynamics:
        for n in args.num_envs:
            for mode in args.modes:
                for comp in (False, True):
                    if comp and n not in args.compile_num_envs:
                        continue
                    point = ["--point", dyn, str(n), mode, str(int(comp)), str(args.steps)]
                    runs = []
                    for threads in thread_counts:
                        cmd = [*_thread_args(args, threads), "--device", args.device, *point]
                        r = _run_subprocess(cmd)
                        r["threads"] = threads or os.cpu_count()
                        runs.append(r)
                    r = max(runs, key=lambda run: run["fps"])  # the fastest thread count
                    r["fps_by_threads"] = {str(run["threads"]): run["fps"] for run in runs}
                    results.append(r)
                    print(
                        f"{dyn:12s} N={n:5d} {mode:8s} {'compiled' if comp else 'eager   '} "
                        f"{r['fps'] / 1e6:7.3f} M env-steps/s  {r['us_per_step']:8.1f} us/step  "
                        f"resets/step {r['resets_per_step']:7.2f}  ({r['threads']} threads)",
                        flush=True,
                    )
        m = _run_subprocess(
            ["--device", args.device, "--memory-point", dyn, str(args.memory_num_envs)]
        )
        memory.append(m)
        print(
            f"{dyn:12s} 32-step differentiable rollout + backward at N={m['num_envs']}: "
            f"peak {m['peak_memory_mb']:.0f} MB, {m['seconds']:.2f} s",
            flush=True,
        )

    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = Path(args.out) if args.out else RESULTS / f"fps_{args.device.split(':')[0]}"
    machine = machine_name(args.device)
    payload = {
        "benchmark": "PositionControl physics FPS (SPEC.md section 11)",
        "machine": machine,
        "device": args.device,
        "torch": torch.__version__,
        "dtype": "float32",
        "date": time.strftime("%Y-%m-%d"),
        "allocator": _allocator(args),
        "command": "python benchmarks/fps.py " + " ".join(sys.argv[1:]),
        "results": results,
        "rollout_memory": memory,
    }
    stem.with_suffix(".json").write_text(json.dumps(payload, indent=2))
    plot(results, stem.with_suffix(".png"), f"diffaero_envs PositionControl FPS — {machine}")
    print(f"wrote {stem.with_suffix('.json')} and {stem.with_suffix('.png')}")


def _allocator(args: argparse.Namespace) -> str:
    """How CPU memory was allocated (recorded with the figures)."""
    return "glibc, keep_freed_memory()" if args.keep_freed_memory else "default"


def _thread_args(args: argparse.Namespace, threads: int | None = None) -> list[str]:
    """Options forwarded to the per-point subprocesses (``threads``: else ``args.threads``)."""
    threads = args.threads if threads is None else threads
    out = [] if threads is None else ["--threads", str(threads)]
    out += ["--rounds", str(args.rounds)]
    out += ["--keep-freed-memory"] if args.keep_freed_memory else []
    return out + (["--cpu-time"] if args.cpu_time else [])


def run_multi_agent(args: argparse.Namespace) -> None:
    """Agent-steps/s of MultiAgentPositionControl and the cost per agent-step vs single-agent PC.

    Each (dynamics, N worlds, n agents, mode) runs in a fresh subprocess that times, in
    interleaved rounds, the multi-agent env and two single-agent PositionControl baselines: N
    envs (the same world count) and N·n envs (the same drone count). ``vs_pc_same_worlds`` /
    ``vs_pc_same_drones`` are ratios of nanoseconds per agent-step (1.0 = as cheap per drone
    as single-agent PC).
    """
    dynamics = args.dynamics if args.dynamics != list(DYNAMICS) else ["pmc"]
    default_envs = [256, 1024] if args.ma_task == "oa" else [1024, 4096]
    num_envs = args.num_envs if args.num_envs != [256, 1024, 4096, 8192] else default_envs
    steps = 20 if args.quick else max(1, args.steps // 4)  # per round; 5 rounds
    results = []
    for dyn in dynamics:
        for n in num_envs:
            for mode in args.modes:
                for agents in args.agents:
                    r = _run_subprocess(
                        [*_thread_args(args), "--device", args.device, "--ma-task", args.ma_task]
                        + ["--ma-point", dyn, str(n), str(agents), mode, str(steps)]
                        + (["--ma-compile"] if args.ma_compile else [])
                    )
                    results.append(r)
                    print(
                        f"{dyn:12s} N={n:5d} agents={agents} {mode:8s} "
                        f"{r['agent_steps_per_s'] / 1e6:7.3f} M agent-steps/s  "
                        f"{r['ns_per_agent_step']:6.0f} ns/agent-step  vs single-agent: "
                        f"{r['vs_pc_same_worlds']:.2f}x (N envs), "
                        f"{r['vs_pc_same_drones']:.2f}x (N*n envs)  "
                        f"resets/step {r['resets_per_step']:6.1f}",
                        flush=True,
                    )
    RESULTS.mkdir(parents=True, exist_ok=True)
    kind = ("ma" if args.ma_task == "pc" else "ma_oa") + ("_compiled" if args.ma_compile else "")
    stem = Path(args.out) if args.out else RESULTS / f"fps_{kind}_{args.device.split(':')[0]}"
    ma_id, single_id = MA_TASKS[args.ma_task]
    payload = {
        "benchmark": f"{ma_id} agent-steps/s vs {single_id} (SPEC.md 11)",
        "machine": machine_name(args.device),
        "device": args.device,
        "torch": torch.__version__,
        "dtype": "float32",
        "threads": args.threads or os.cpu_count(),
        "clock": "process" if args.cpu_time else "wall",
        "compile": args.ma_compile,
        "date": time.strftime("%Y-%m-%d"),
        "allocator": _allocator(args),
        "command": "python benchmarks/fps.py " + " ".join(sys.argv[1:]),
        "results": results,
    }
    stem.with_suffix(".json").write_text(json.dumps(payload, indent=2))
    print(f"wrote {stem.with_suffix('.json')}")


if __name__ == "__main__":
    main()
