"""Command line of the training examples: ``examples/train_{bptt,shac,sha2c}.py``.

    python examples/train_shac.py --dynamics pmc --num-envs 1024 --steps 2e7 --save shac.pt
    torchrun --nproc-per-node 2 examples/train_shac.py --device cuda   # one env batch per GPU

Under ``torchrun`` every rank builds its own env on its own device with seed ``seed + rank``;
rank 0 logs, evaluates and writes the checkpoint.

SIGINT (Ctrl-C) or SIGTERM stops training at the next iteration boundary; rank 0 then writes
the ``--save`` checkpoint (the evaluation is skipped) and the process exits with code
``128 + signal`` (130, 143). A second signal ends the process at once, without saving.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import torch

from diffaero_envs.learners.base import Learner
from diffaero_envs.learners.distributed import init_from_environment
from diffaero_envs.learners.networks import ENCODERS
from diffaero_envs.learners.signals import StopRequest

DYNAMICS = ("pmc", "pmd", "quad", "simple_quad")
SENSORS = ("camera", "lidar", "relpos")


def build_parser(algorithm: str, description: str) -> argparse.ArgumentParser:
    """The shared options of the training scripts."""
    p = argparse.ArgumentParser(
        prog=f"train_{algorithm}.py",
        description=description,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", default="DiffAero/PositionControl-v0", help="Gymnasium id")
    p.add_argument("--dynamics", default="pmc", choices=DYNAMICS)
    p.add_argument("--sensor", default=None, choices=SENSORS, help="exteroceptive sensor")
    p.add_argument("--num-envs", type=int, default=1024, help="envs per rank")
    p.add_argument("--steps", type=float, default=5e6, help="env steps over all ranks")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu, cuda")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rollout-steps", type=int, default=32, help="T, steps per rollout")
    p.add_argument("--encoder", default="mlp", choices=ENCODERS, help="actor encoder")
    p.add_argument(
        "--stochastic",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="tanh-Gaussian actor (default: the algorithm's)",
    )
    p.add_argument("--normalize-obs", action="store_true", help="running obs normalization")
    p.add_argument("--log-dir", default=None, help="TensorBoard directory")
    p.add_argument(
        "--save", default=None, help="checkpoint path, written after training or on SIGINT/SIGTERM"
    )
    p.add_argument("--resume", default=None, help="checkpoint to continue from")
    p.add_argument("--eval-episodes", type=int, default=256, help="0 skips the evaluation")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def make_env(args: argparse.Namespace, num_envs: int, seed: int, device: str) -> Any:
    """The vector env of the command line options."""
    kwargs: dict[str, Any] = {"dynamics": args.dynamics}
    if args.sensor is not None:
        kwargs["sensor"] = args.sensor
    return gym.make_vec(args.env, num_envs=num_envs, seed=seed, device=device, **kwargs)


def run(
    learner_cls: type[Learner], args: argparse.Namespace, **config: Any
) -> tuple[Learner, dict[str, float] | None]:
    """Train per ``args``; returns the learner and rank 0's evaluation (``None`` elsewhere)."""
    import diffaero_envs  # noqa: F401  (registers the ids)

    if args.threads:
        torch.set_num_threads(args.threads)
    ctx, device = init_from_environment(args.device)
    env = make_env(args, args.num_envs, args.seed + ctx.rank, device)
    overrides = dict(
        seed=args.seed,
        rollout_steps=args.rollout_steps,
        encoder=args.encoder,
        normalize_obs=args.normalize_obs,
        log_dir=args.log_dir,
        progress=not args.no_progress,
        **config,
    )
    if args.stochastic is not None:
        overrides["stochastic"] = args.stochastic
    if args.resume:
        learner = learner_cls.load(args.resume, env, **overrides)
    else:
        learner = learner_cls(env, learner_cls.config_cls(**overrides))
    start = time.perf_counter()
    with StopRequest() as stop:
        if ctx.is_main:
            print("training (Ctrl-C or SIGTERM: stop after this iteration and save)", flush=True)
        learner.learn(int(args.steps))
    if stop.requested:
        _save_interrupted(learner, args, stop, ctx.is_main)
    stats = None
    if ctx.is_main:
        minutes = (time.perf_counter() - start) / 60
        print(f"trained {learner.env_steps} env steps in {minutes:.1f} min")
        if args.eval_episodes > 0:
            n = min(args.eval_episodes, 1024)
            stats = learner.evaluate(make_env(args, n, 10_000 + args.seed, device), n, seed=7)
            print(
                f"success rate {stats['success_rate']:.3f}  return {stats['return']:.1f}  "
                f"length {stats['length']:.0f}  ({stats['episodes']:.0f} episodes)"
            )
        if args.save:
            print(f"checkpoint: {learner.save(args.save)}")
    return learner, stats


def _save_interrupted(
    learner: Learner, args: argparse.Namespace, stop: StopRequest, is_main: bool
) -> None:
    """Write the checkpoint of a run stopped by a signal, then exit with ``128 + signal``."""
    if is_main:
        print(
            f"stopped by {stop.signal_name} after {learner.iteration} iterations "
            f"({learner.env_steps} env steps)",
            flush=True,
        )
        if args.save:
            print(f"checkpoint: {learner.save(args.save)}", flush=True)
    raise SystemExit(stop.exit_code)


def main(
    learner_cls: type[Learner], description: str, argv: Sequence[str] | None = None
) -> tuple[Learner, dict[str, float] | None]:
    """Parse ``argv`` and train (the body of the training examples)."""
    args = build_parser(learner_cls.__name__.lower(), description).parse_args(argv)
    return run(learner_cls, args)
