"""Train a policy with SHA2C (short-horizon asymmetric actor-critic), the DiffAero paper algorithm.

The actor learns through the differentiable reward like SHAC; the critic reads the privileged
state and learns the non-differentiable reward (SPEC.md 9.2).

    python examples/train_sha2c.py --env DiffAero/ObstacleAvoidance-v0 --sensor camera
"""

from __future__ import annotations

from collections.abc import Sequence

from diffaero_envs.learners import SHA2C
from diffaero_envs.learners.cli import main as train_main


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the command line, train, evaluate and optionally save a checkpoint."""
    train_main(SHA2C, __doc__, argv)


if __name__ == "__main__":
    main()
