"""Export a trained policy to ONNX and fly it with onnxruntime against the simulator.

Writes ``policy.onnx``, ``observation.onnx`` and ``contract.json`` (SPEC.md 10) into ``--out``,
then runs the exported chain (observation.onnx -> policy.onnx -> physical command) in a loop
against the simulator and prints its success rate next to the PyTorch policy's on the same
seeds. The env options must be those the checkpoint was trained with.

    python examples/train_bptt.py --num-envs 256 --steps 1e6 --save runs/bptt.pt
    python examples/export_policy.py --checkpoint runs/bptt.pt      # writes runs/exported/
    python examples/export_policy.py --env DiffAero/ObstacleAvoidance-v0 --train-steps 0
    python examples/export_policy.py --env DiffAero/Racing-v0 --train-steps 0 --sdf runs/race.sdf
    python examples/export_policy.py --env DiffAero/RacingDepth-v0 --dynamics quad --train-steps 0

Without ``--checkpoint`` a BPTT policy is trained for ``--train-steps`` env steps first (0: an
untrained policy, a smoke test of the pipeline). Position Control, Obstacle Avoidance and the
racing ids (gate-frame state or depth image) are exportable; ``--sdf`` also writes the scene
(obstacles or gates) of the first evaluation env as a Gazebo SDF world.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym

import diffaero_envs  # noqa: F401  (registers the ids)
from diffaero_envs.export import evaluate_onnx, export_onnx, export_scene_sdf, load_contract
from diffaero_envs.learners import BPTT, Learner
from diffaero_envs.learners.cli import DYNAMICS, SENSORS


def build_parser() -> argparse.ArgumentParser:
    """The command line options."""
    p = argparse.ArgumentParser(
        prog="export_policy.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--checkpoint", default=None, help="learner checkpoint (Learner.save)")
    p.add_argument(
        "--env",
        default="DiffAero/PositionControl-v0",
        help="Gymnasium id: PositionControl, ObstacleAvoidance(Room), Racing, RacingDepth",
    )
    p.add_argument("--dynamics", default="pmc", choices=DYNAMICS)
    p.add_argument("--sensor", default=None, choices=SENSORS, help="exteroceptive sensor")
    p.add_argument("--out", default="runs/exported", help="output folder")
    p.add_argument("--sdf", default=None, help="also write env 0's scene as an SDF world here")
    p.add_argument("--episodes", type=int, default=64, help="evaluation episodes")
    p.add_argument("--num-envs", type=int, default=32, help="envs of the evaluation")
    p.add_argument("--seed", type=int, default=7, help="evaluation seed")
    p.add_argument("--train-envs", type=int, default=256, help="envs of the training env")
    p.add_argument("--train-steps", type=float, default=0, help="BPTT steps without --checkpoint")
    return p


def make_env(args: argparse.Namespace, num_envs: int, seed: int) -> Any:
    """The vector env of the command line options."""
    kwargs: dict[str, Any] = {"dynamics": args.dynamics}
    if args.sensor is not None:
        kwargs["sensor"] = args.sensor
    return gym.make_vec(args.env, num_envs=num_envs, seed=seed, **kwargs)


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    """Export, evaluate with onnxruntime and with PyTorch; returns the ONNX statistics."""
    args = build_parser().parse_args(argv)
    train_env = make_env(args, args.train_envs, 0)
    if args.checkpoint:
        learner = Learner.load(args.checkpoint, train_env)
        print(f"loaded {type(learner).__name__} checkpoint {args.checkpoint}")
    else:
        learner = BPTT(train_env, progress=False)
        if args.train_steps > 0:
            learner.learn(int(args.train_steps))
        print(f"no checkpoint: BPTT policy after {learner.env_steps} env steps")
    start = time.perf_counter()
    paths = export_onnx(learner, train_env, args.out)
    print(f"exported in {time.perf_counter() - start:.1f} s:")
    for p in paths.values():
        print(f"  {p}")
    contract = load_contract(args.out)
    layout = ", ".join(f"{e['name']}{e['slice']}" for e in contract["observation"]["layout"])
    print(f"observation layout: {layout}")
    print("policy io:", json.dumps([i["name"] for i in contract["io"]["policy"]["inputs"]]), "->",
          json.dumps([o["name"] for o in contract["io"]["policy"]["outputs"]]))  # fmt: skip

    eval_env = make_env(args, min(args.num_envs, args.episodes), 10_000)
    if args.sdf:  # the scene of evaluation env 0 at its first episode
        eval_env.reset(seed=args.seed)
        print(f"scene of env 0: {export_scene_sdf(eval_env, 0, args.sdf)}")
    torch_stats = learner.evaluate(eval_env, args.episodes, seed=args.seed)
    onnx_stats = evaluate_onnx(args.out, eval_env, args.episodes, seed=args.seed)
    for name, s in (("pytorch", torch_stats), ("onnxruntime", onnx_stats)):
        print(
            f"{name:12s} success rate {s['success_rate']:.3f}  return {s['return']:.1f}  "
            f"length {s['length']:.0f}  ({s['episodes']:.0f} episodes)"
        )
    return onnx_stats


if __name__ == "__main__":
    main()
