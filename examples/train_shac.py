"""Train a policy with SHAC (short-horizon actor-critic) through the differentiable simulator.

Short differentiable rollouts with a target critic bootstrapping at truncations and at the end
of each rollout (SPEC.md 9.2).

    python examples/train_shac.py --dynamics pmc --num-envs 512 --steps 3e6
    torchrun --nproc-per-node 2 examples/train_shac.py --device cuda
"""

from __future__ import annotations

from collections.abc import Sequence

from diffaero_envs.learners import SHAC
from diffaero_envs.learners.cli import main as train_main


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the command line, train, evaluate and optionally save a checkpoint."""
    train_main(SHAC, __doc__, argv)


if __name__ == "__main__":
    main()
