"""Physics throughput of PositionControl: env-steps per second (SPEC.md section 11).

Method (the original DiffAero benchmark's): PositionControl, ``randomize=False``, env built,
``reset()`` called, clock started right after the reset, ``steps`` calls of ``step`` under
``torch.no_grad()``, device synchronized before the clock stops. Everything in ``step`` is
timed: action checks, dynamics, termination, rewards, observations and same-step autoresets.

Variants: ``freefall`` (zero *physical* action through ``step_physical``, so drones fall out of
the box and resets happen continuously) and ``random`` (uniform normalized actions drawn inside
the timed loop from a seeded generator). Each (dynamics, num_envs, mode) point runs in a fresh
subprocess so that peak memory (``ru_maxrss``) and compile caches do not leak between points.

Usage::

    python benchmarks/fps.py                      # CPU grid, eager + compiled, writes results/
    python benchmarks/fps.py --device cuda --steps 2000
    python benchmarks/fps.py --quick              # small grid, for a smoke run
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
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}"


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def measure_point(
    dynamics: str, num_envs: int, mode: str, device: str, steps: int, compile_: bool
) -> dict:
    """Time one configuration in this process (called inside the per-point subprocess)."""
    import gymnasium as gym

    import diffaero_envs  # noqa: F401

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    env = gym.make_vec(
        "DiffAero/PositionControl-v0",
        num_envs=num_envs,
        device=device,
        dynamics=dynamics,
        randomize=False,
        seed=0,
        compile=compile_,
    )
    core = env.unwrapped.core
    gen = torch.Generator(device=device).manual_seed(0)
    zero_physical = torch.zeros(num_envs, core.action_dim, device=device)

    def one_step() -> torch.Tensor:
        if mode == "freefall":
            _, _, term, trunc, _ = env.step_physical(zero_physical)
        else:
            action = torch.rand((num_envs, core.action_dim), generator=gen, device=device) * 2 - 1
            _, _, term, trunc, _ = env.step(action)
        return term | trunc

    with torch.no_grad():
        t_compile = time.perf_counter()
        env.reset(seed=0)
        warmup = 60 if compile_ else 5  # compiled cores are built on first use
        for _ in range(warmup):
            one_step()
        _sync(device)
        compile_s = time.perf_counter() - t_compile
        env.reset(seed=0)
        resets = torch.zeros((), device=device, dtype=torch.long)
        _sync(device)
        start = time.perf_counter()
        for _ in range(steps):
            resets += one_step().sum()
        _sync(device)
        seconds = time.perf_counter() - start
    return {
        "dynamics": dynamics,
        "num_envs": num_envs,
        "mode": mode,
        "compile": compile_,
        "device": device,
        "steps": steps,
        "seconds": seconds,
        "fps": num_envs * steps / seconds,
        "us_per_step": seconds / steps * 1e6,
        "resets_per_step": float(resets) / steps,
        "warmup_seconds": compile_s,
        "peak_memory_mb": _peak_memory_mb(device),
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
    parser.add_argument("--memory-num-envs", type=int, default=4096)
    parser.add_argument("--quick", action="store_true", help="small grid: 1024/4096 envs, 50 steps")
    parser.add_argument("--out", default=None, help="output stem (default results/fps_<device>)")
    parser.add_argument(
        "--point", nargs=5, metavar=("DYN", "N", "MODE", "COMPILE", "STEPS"), help=argparse.SUPPRESS
    )
    parser.add_argument("--memory-point", nargs=2, metavar=("DYN", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.point:
        dyn, n, mode, comp, steps = args.point
        print(json.dumps(measure_point(dyn, int(n), mode, args.device, int(steps), comp == "1")))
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
                    r = _run_subprocess(
                        [
                            "--device",
                            args.device,
                            "--point",
                            dyn,
                            str(n),
                            mode,
                            str(int(comp)),
                            str(args.steps),
                        ]
                    )
                    results.append(r)
                    print(
                        f"{dyn:12s} N={n:5d} {mode:8s} {'compiled' if comp else 'eager   '} "
                        f"{r['fps'] / 1e6:7.3f} M env-steps/s  {r['us_per_step']:8.1f} us/step  "
                        f"resets/step {r['resets_per_step']:7.2f}",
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
        "command": "python benchmarks/fps.py " + " ".join(sys.argv[1:]),
        "results": results,
        "rollout_memory": memory,
    }
    stem.with_suffix(".json").write_text(json.dumps(payload, indent=2))
    plot(results, stem.with_suffix(".png"), f"diffaero_envs PositionControl FPS — {machine}")
    print(f"wrote {stem.with_suffix('.json')} and {stem.with_suffix('.png')}")


if __name__ == "__main__":
    main()
