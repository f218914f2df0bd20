"""One fresh-process timing of a registered task's step (for ab.py's task points, e.g. ``oa:1024``).

Runs the revision on ``PYTHONPATH`` through the public API only (``gym.make_vec`` with default
options), so any two revisions compare. Prints one JSON line ``{"fps": env-steps/s}``: the best
of ``rounds`` rounds of ``steps`` steps with uniform random actions, after two warm-up rounds
(compilation included there).

Usage::

    python benchmarks/task_point.py DiffAero/ObstacleAvoidance-v0 1024 1 50 3 2
"""

from __future__ import annotations

import json
import sys
import time

import gymnasium as gym
import torch


def main() -> None:
    """``ENV_ID NUM_ENVS COMPILE STEPS ROUNDS THREADS`` -> one JSON line."""
    env_id, n, compile_, steps, rounds, threads = sys.argv[1:7]
    n, steps, rounds = int(n), int(steps), int(rounds)
    torch.set_num_threads(int(threads))
    import diffaero_envs  # noqa: F401  (registers the ids of the revision on PYTHONPATH)

    env = gym.make_vec(env_id, num_envs=n, compile=compile_ == "1", seed=0)
    env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    shape = env.action_space.shape
    actions = [torch.rand(shape, generator=gen) * 2 - 1 for _ in range(steps)]
    best = float("inf")
    with torch.no_grad():
        for r in range(rounds + 2):
            start = time.perf_counter()
            for a in actions:
                env.step(a)
            if r >= 2:
                best = min(best, time.perf_counter() - start)
    print(json.dumps({"env_id": env_id, "num_envs": n, "fps": n * steps / best}))


if __name__ == "__main__":
    main()
