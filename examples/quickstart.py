"""Quickstart: train a Position Control policy with SHAC on the CPU in a couple of minutes.

Trains ``DiffAero/PositionControl-v0`` (point-mass ``pmc`` dynamics) with SHAC for a fixed
number of env steps (``--steps``), evaluating the deterministic policy on 128 separate episodes
after every 10 iterations; then prints the success rate and writes

* ``learning_curve.png``: evaluation success rate against env steps and wall-clock time;
* ``policy.gif``: a top view of eight trained drones flying to the target at the origin;
* ``shac.pt``: the checkpoint (``SHAC.load("shac.pt", env)``).

The budget is counted in env steps, not seconds, so with the same seed the printed success rate
is the same on a fast or a busy machine; only the printed times differ.

    python examples/quickstart.py              # writes runs/quickstart/
    python examples/quickstart.py --steps 327680 --out /tmp/qs
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import torch

import diffaero_envs  # noqa: F401  (registers the ids)
from diffaero_envs.learners import SHAC

ENV_ID = "DiffAero/PositionControl-v0"
STEPS = 1_310_720  # default budget: 160 SHAC iterations of 256 envs x 32 steps
EVAL_EVERY_ITERATIONS = 10


def train(
    steps: int, num_envs: int, seed: int, max_seconds: float | None = None
) -> tuple[SHAC, list[dict[str, float]]]:
    """SHAC for ``steps`` env steps (whole iterations); returns the learner and the eval curve.

    ``max_seconds`` (smoke tests only) also stops after that much training time, which makes
    the result depend on the host's speed.
    """
    env = gym.make_vec(ENV_ID, num_envs=num_envs, seed=seed)
    eval_env = gym.make_vec(ENV_ID, num_envs=128, seed=seed + 1)
    learner = SHAC(env, seed=seed, progress=False, log_interval=10)
    chunk = learner.steps_per_iteration * EVAL_EVERY_ITERATIONS
    curve = [{"env_steps": 0, "time": 0.0, **learner.evaluate(eval_env, 128, seed=7)}]
    elapsed = 0.0
    while learner.env_steps < steps and (max_seconds is None or elapsed < max_seconds):
        start = time.perf_counter()
        learner.learn(min(chunk, steps - learner.env_steps))
        elapsed += time.perf_counter() - start
        stats = learner.evaluate(eval_env, 128, seed=7)
        curve.append({"env_steps": learner.env_steps, "time": elapsed, **stats})
        print(
            f"{elapsed:6.1f} s  {learner.env_steps:>9d} steps  "
            f"success {stats['success_rate']:.3f}  return {stats['return']:7.1f}"
        )
    return learner, curve


def plot_curve(curve: list[dict[str, float]], path: Path) -> None:
    """Success rate against env steps and training time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
    for ax, key, label in ((axes[0], "env_steps", "env steps"), (axes[1], "time", "seconds")):
        ax.plot([c[key] for c in curve], [c["success_rate"] for c in curve], marker="o")
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate")
    fig.suptitle("SHAC on DiffAero/PositionControl-v0 (pmc, CPU)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


@torch.no_grad()
def record(learner: SHAC, n: int = 8, seed: int = 3, max_steps: int = 300) -> torch.Tensor:
    """Positions ``[steps, n, 3]`` of one episode of ``n`` drones under the trained policy.

    The Position Control privileged state starts with ``p* − p`` and the target is the origin
    (SPEC.md 7.2), so the position is minus its first three entries.
    """
    env = gym.make_vec(ENV_ID, num_envs=n, seed=seed)
    obs, info = env.reset(seed=seed)
    positions, alive = [-info["state"][:, :3]], torch.ones(n, dtype=torch.bool)
    for _ in range(min(max_steps, env.max_episode_steps)):
        obs, _, term, trunc, info = env.step(learner.policy(obs))
        alive &= ~(term | trunc)
        positions.append(torch.where(alive[:, None], -info["state"][:, :3], positions[-1]))
        if not bool(alive.any()):
            break
    return torch.stack(positions)


def animate(positions: torch.Tensor, path: Path, every: int = 4) -> None:
    """A top-view GIF (x-y plane) of the recorded trajectories, via matplotlib and Pillow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    xy = positions[..., :2].numpy()
    fig, ax = plt.subplots(figsize=(4, 4))
    ax.set(xlim=(-10, 10), ylim=(-10, 10), xlabel="x [m]", ylabel="y [m]", aspect="equal")
    ax.plot(0, 0, "r*", markersize=14)
    lines = [ax.plot([], [], lw=1)[0] for _ in range(xy.shape[1])]
    dots = ax.scatter(xy[0, :, 0], xy[0, :, 1], s=20, c="k")
    frames = range(0, xy.shape[0], every)
    fig.tight_layout()

    def draw(t: int) -> list:
        for i, line in enumerate(lines):
            line.set_data(xy[: t + 1, i, 0], xy[: t + 1, i, 1])
        dots.set_offsets(xy[t])
        ax.set_title(f"t = {t / 30:.1f} s")
        return [*lines, dots]

    FuncAnimation(fig, draw, frames=frames, blit=False).save(path, writer=PillowWriter(fps=15))
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    """Train, report, and write the plot, the GIF and the checkpoint."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--steps", type=int, default=STEPS, help="training budget in env steps (whole iterations)"
    )
    parser.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="also stop after this much training time (smoke tests; host-dependent result)",
    )
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (1 is fastest on small CPUs)"
    )
    parser.add_argument("--gif-steps", type=int, default=300, help="steps shown in the GIF")
    parser.add_argument("--out", default="runs/quickstart", help="output directory")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    learner, curve = train(args.steps, args.num_envs, args.seed, args.seconds)
    final = curve[-1]
    print(
        f"success rate {curve[0]['success_rate']:.3f} (untrained) -> "
        f"{final['success_rate']:.3f} after {final['env_steps']} env steps, {final['time']:.0f} s"
    )
    plot_curve(curve, out / "learning_curve.png")
    animate(record(learner, max_steps=args.gif_steps), out / "policy.gif")
    learner.save(out / "shac.pt")
    print(f"wrote {out / 'learning_curve.png'}, {out / 'policy.gif'}, {out / 'shac.pt'}")
    return final


if __name__ == "__main__":
    main()
