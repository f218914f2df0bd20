"""Train a policy with BPTT (analytic policy gradient) through the differentiable simulator.

The gradient of the dense differentiable reward flows through the dynamics to every action of a
T-step rollout; env.detach() truncates it between rollouts (SPEC.md 9.2, APG). Add
--stochastic for the tanh-Gaussian actor with an entropy bonus (APG-sto).

    python examples/train_bptt.py --dynamics pmc --num-envs 512 --steps 3e6
"""

from __future__ import annotations

from collections.abc import Sequence

from diffaero_envs.learners import BPTT
from diffaero_envs.learners.cli import main as train_main


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the command line, train, evaluate and optionally save a checkpoint."""
    train_main(BPTT, __doc__, argv)


if __name__ == "__main__":
    main()
