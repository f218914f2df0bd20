"""One fresh-process timing of a registered task's step (for ab.py's task points, e.g. ``oa:1024``).

Runs the revision on ``PYTHONPATH`` through the public API only (``gym.make_vec`` with default
options), so any two revisions compare. Prints one JSON line ``{"fps": env-steps/s}``: the best
of ``rounds`` rounds of ``steps`` steps with uniform random actions, after two warm-up rounds
(compilation included there).

Usage::

    python benchmarks/task_point.py DiffAero/ObstacleAvoidance-v0 1024 1 50 3 2
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import torch


def main() -> None:
    """Parse the point, time it in this process, print one JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env_id")
    parser.add_argument("num_envs", type=int)
    parser.add_argument("compile", choices=("0", "1"))
    parser.add_argument("steps", type=int)
    parser.add_argument("rounds", type=int)
    parser.add_argument("threads", type=int)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    import diffaero_envs  # noqa: F401  (registers the ids of the revision on PYTHONPATH)

    n = args.num_envs
    env = gym.make_vec(args.env_id, num_envs=n, compile=args.compile == "1", seed=0)
    env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    shape = env.action_space.shape
    actions = [torch.rand(shape, generator=gen) * 2 - 1 for _ in range(args.steps)]
    best = float("inf")
    with torch.no_grad():
        for r in range(args.rounds + 2):
            start = time.perf_counter()
            for a in actions:
                env.step(a)
            if r >= 2:
                best = min(best, time.perf_counter() - start)
    print(json.dumps({"env_id": args.env_id, "num_envs": n, "fps": n * args.steps / best}))


if __name__ == "__main__":
    main()
