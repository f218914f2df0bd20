"""Depth-rendering throughput of ObstacleAvoidance: images per second (SPEC.md section 11).

Method (the original DiffAero benchmark's): ObstacleAvoidance, outdoor scene, ``pmc``
dynamics, ``randomize=False``, ``v_max = 5``, env built, ``reset()`` called, clock started
right after the reset, ``steps`` calls of ``step_physical(0)`` (free fall: drones fall to the
ground or into obstacles, so resets happen continuously and are timed) under
``torch.no_grad()``, device synchronized before the clock stops. Everything in ``step`` is
timed: dynamics, collisions, rewards, rendering, autoresets and the re-render of reset rows.
images/s = ``num_envs × steps / seconds`` (one depth image per env and step); rays/s =
images/s × H × W. LiDAR points report scans/s.

Grid: 64 x 64 camera at 256, 1024 and 2048 envs, the default 9 x 16 at 1024 (and 256, 2048),
a 5 x 36 LiDAR at 1024, each eager and with ``compile=True``; plus cost against resolution and
obstacle count at 1024 envs (eager). Each point runs in a fresh subprocess (peak memory, compile
caches). On a shared CPU, timings are noisy: every point is repeated (``--repeats``) and the
best run is kept.

Usage::

    python benchmarks/render.py                    # CPU grid, writes results/render_cpu.*
    python benchmarks/render.py --device cuda --steps 2000
    python benchmarks/render.py --quick            # a few points, for a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fps import RESULTS, _peak_memory_mb, _sync, count_resets, machine_name  # noqa: E402

ENV_ID = "DiffAero/ObstacleAvoidance-v0"


def _env_kwargs(sensor: str, height: int, width: int, obstacles: int | None) -> dict:
    kw: dict = {"sensor": sensor}
    if sensor == "camera":
        kw.update(camera={"height": height, "width": width})
    if obstacles is not None:  # keep the preset's sphere share (floor(0.33 n) spheres)
        n_sph = int(obstacles * 0.33 + 1e-9)
        kw.update(scene={"n_spheres": n_sph, "n_boxes": obstacles - n_sph})
    return kw


def measure_point(
    sensor: str,
    height: int,
    width: int,
    num_envs: int,
    device: str,
    steps: int,
    compile_: bool,
    obstacles: int | None,
    threads: int,
) -> dict:
    """Time one configuration in this process (called inside the per-point subprocess)."""
    import gymnasium as gym

    import diffaero_envs  # noqa: F401

    torch.set_num_threads(threads)
    env = gym.make_vec(
        ENV_ID,
        num_envs=num_envs,
        device=device,
        dynamics="pmc",
        randomize=False,
        v_max_range=(5.0, 5.0),
        seed=0,
        compile=compile_,
        **_env_kwargs(sensor, height, width, obstacles),
    )
    core = env.unwrapped.core
    zero = torch.zeros(num_envs, core.action_dim, device=device)
    with torch.no_grad():
        t0 = time.perf_counter()
        env.reset(seed=0)
        for _ in range(30 if compile_ else 5):  # compiled kernels are built on first use
            env.step_physical(zero)
        _sync(device)
        warmup = time.perf_counter() - t0
        env.reset(seed=0)
        _sync(device)
        start = time.perf_counter()
        masks = []  # kept as a rollout buffer would; resets counted after the clock (fps.py)
        for _ in range(steps):
            _, _, term, trunc, _ = env.step_physical(zero)
            masks.append((term, trunc))
        _sync(device)
        seconds = time.perf_counter() - start
        resets = count_resets(masks)
    pixels = height * width if sensor == "camera" else 5 * 36
    fps = num_envs * steps / seconds
    return {
        "sensor": sensor,
        "resolution": [height, width] if sensor == "camera" else [5, 36],
        "num_envs": num_envs,
        "compile": compile_,
        "obstacles": obstacles if obstacles is not None else 30,
        "device": device,
        "threads": threads,
        "steps": steps,
        "seconds": seconds,
        "images_per_s": fps,
        "rays_per_s": fps * pixels,
        "ms_per_step": seconds / steps * 1e3,
        "resets_per_step": resets / steps,
        "warmup_seconds": warmup,
        "peak_memory_mb": _peak_memory_mb(device),
    }


def _run(args: list[str]) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, *args], capture_output=True, text=True, check=False
    )
    if out.returncode != 0:
        raise RuntimeError(f"benchmark point {args} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def best_of(point: dict, device: str, steps: int, threads: list[int], repeats: int) -> dict:
    """The fastest of ``repeats`` fresh-subprocess runs for each thread count."""
    best = None
    for n_threads in threads:
        for _ in range(repeats):
            r = _run(
                [
                    "--device", device, "--point", point["sensor"], str(point["h"]),
                    str(point["w"]), str(point["n"]), str(int(point["compile"])), str(steps),
                    str(point.get("obstacles") or 0), str(n_threads),
                ]
            )  # fmt: skip
            if best is None or r["images_per_s"] > best["images_per_s"]:
                best = r
    return best


def grid(quick: bool) -> list[dict]:
    """The benchmark points (main grid, then the resolution and obstacle sweeps)."""
    pts = []
    for compiled in (False, True):
        for n in (256, 1024, 2048):
            pts.append({"sensor": "camera", "h": 64, "w": 64, "n": n, "compile": compiled})
        for n in (256, 1024, 2048):
            pts.append({"sensor": "camera", "h": 9, "w": 16, "n": n, "compile": compiled})
        pts.append({"sensor": "lidar", "h": 5, "w": 36, "n": 1024, "compile": compiled})
    for h, w in ((9, 16), (32, 32), (64, 64), (128, 128)):
        pts.append(
            {"sensor": "camera", "h": h, "w": w, "n": 1024, "compile": False, "sweep": "res"}
        )
    for m in (10, 30, 60, 120):
        pts.append(
            {"sensor": "camera", "h": 64, "w": 64, "n": 1024, "compile": False,
             "obstacles": m, "sweep": "obstacles"}
        )  # fmt: skip
    if quick:
        pts = [p for p in pts if p["n"] == 1024 and "sweep" not in p]
    return pts


SMOKE = [  # tests/integration: one tiny point per sensor, eager
    {"sensor": "camera", "h": 9, "w": 16, "n": 32, "compile": False},
    {"sensor": "lidar", "h": 5, "w": 36, "n": 32, "compile": False},
]


def plot(results: list[dict], path: Path, title: str) -> None:
    """Images/s against env count (camera) and the resolution / obstacle sweeps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    main = [r for r in results if r.get("sweep") is None and r["sensor"] == "camera"]
    for (h, w), marker in (((64, 64), "o"), ((9, 16), "s")):
        for compiled in (False, True):
            pts = sorted(
                (r["num_envs"], r["images_per_s"])
                for r in main
                if r["resolution"] == [h, w] and r["compile"] == compiled
            )
            if pts:
                xs, ys = zip(*pts, strict=True)
                label = f"{h}x{w} {'compiled' if compiled else 'eager'}"
                axes[0].plot(xs, ys, ("--" if compiled else "-") + marker, label=label)
    axes[0].set(xscale="log", yscale="log", xlabel="num_envs", ylabel="depth images / s")
    axes[0].set_title("ObstacleAvoidance outdoor, free fall")
    axes[0].legend(fontsize=8)
    res = sorted((r["resolution"][0] * r["resolution"][1], r["ms_per_step"])
                 for r in results if r.get("sweep") == "res")  # fmt: skip
    if res:
        xs, ys = zip(*res, strict=True)
        axes[1].plot(xs, ys, "-o")
    axes[1].set(xscale="log", yscale="log", xlabel="pixels per image", ylabel="ms / step")
    axes[1].set_title("cost vs resolution (1024 envs, eager)")
    obs = sorted(
        (r["obstacles"], r["ms_per_step"]) for r in results if r.get("sweep") == "obstacles"
    )
    if obs:
        xs, ys = zip(*obs, strict=True)
        axes[2].plot(xs, ys, "-o")
    axes[2].set(xlabel="obstacles per env", ylabel="ms / step")
    axes[2].set_title("cost vs obstacles (64x64, 1024 envs, eager)")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    """Run the grid (or one point with ``--point``) and write JSON + PNG to ``results/``."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--steps", type=int, default=60, help="timed steps per point")
    parser.add_argument("--repeats", type=int, default=2, help="runs per point; best is kept")
    parser.add_argument(
        "--compile-repeats", type=int, default=1, help="runs per compiled point (minutes each)"
    )
    parser.add_argument(
        "--threads", type=int, nargs="+", default=None,
        help="intra-op thread counts to try (best kept); default: 1 and os.cpu_count()",
    )  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="1024-env points only")
    parser.add_argument("--smoke", action="store_true", help="two tiny points (tests)")
    parser.add_argument("--out", default=None, help="output stem (default results/render_<dev>)")
    parser.add_argument("--point", nargs=8, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.point:
        sensor, h, w, n, comp, steps, obstacles, threads = (
            args.point[0], *map(int, args.point[1:])
        )  # fmt: skip
        r = measure_point(
            sensor, h, w, n, args.device, steps, comp == 1, obstacles or None, threads
        )
        print(json.dumps(r))
        return

    threads = args.threads or sorted({1, os.cpu_count() or 1})
    if args.device.startswith("cuda"):
        threads = [os.cpu_count() or 1]
    results = []
    for point in SMOKE if args.smoke else grid(args.quick):
        repeats = args.compile_repeats if point["compile"] else args.repeats
        r = best_of(point, args.device, args.steps, threads, repeats)
        r["sweep"] = point.get("sweep")
        results.append(r)
        h, w = r["resolution"]
        print(
            f"{r['sensor']:6s} {h:3d}x{w:<3d} N={r['num_envs']:5d} M={r['obstacles']:3d} "
            f"{'compiled' if r['compile'] else 'eager   '} {r['images_per_s']:10.0f} img/s  "
            f"{r['ms_per_step']:8.2f} ms/step  resets/step {r['resets_per_step']:6.1f}  "
            f"threads {r['threads']}",
            flush=True,
        )

    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = Path(args.out) if args.out else RESULTS / f"render_{args.device.split(':')[0]}"
    machine = machine_name(args.device)
    payload = {
        "benchmark": "ObstacleAvoidance depth images per second (SPEC.md section 11)",
        "machine": machine,
        "device": args.device,
        "torch": torch.__version__,
        "dtype": "float32",
        "date": time.strftime("%Y-%m-%d"),
        "command": "python benchmarks/render.py " + " ".join(sys.argv[1:]),
        "results": results,
    }
    stem.with_suffix(".json").write_text(json.dumps(payload, indent=2))
    plot(results, stem.with_suffix(".png"), f"diffaero_envs depth rendering — {machine}")
    print(f"wrote {stem.with_suffix('.json')} and {stem.with_suffix('.png')}")


if __name__ == "__main__":
    main()
