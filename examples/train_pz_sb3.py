"""Train multi-agent PositionControl with SB3 PPO, one shared policy for every drone.

``diffaero_envs.wrappers.pettingzoo_sb3`` turns the batched PettingZoo env
(``diffaero_envs.parallel_env(..., num_envs=N)``) into an SB3 ``VecEnv`` with one slot per
(world, drone) pair, so PPO trains a single parameter-shared policy on ``N * A`` slots (the
PettingZoo + SB3 recipe, on the env device and without SuperSuit). TensorBoard logs, the model and
the ``VecNormalize`` statistics go to ``--logdir``; the success rate (share of worlds whose first
episode ends in success) of the untrained and trained policy is printed at the end. Needs
``pip install "diffaero-envs[sb3]" tqdm``.

    python examples/train_pz_sb3.py --n-agents 4 --total-steps 5000000
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

import diffaero_envs

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402  (examples/_common.py, next to this script)
    MULTI_AGENT_ID,
    TrainClock,
    base_parser,
    env_kwargs,
    evaluate,
    exit_code,
    report,
    sb3_learn,
    setup,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options (every one has a default)."""
    p = base_parser(
        __doc__,
        logdir="runs/pz_sb3",
        lr=5e-4,
        eval_every="drone steps",
        eval_envs=128,
        multi_agent=True,
    )
    p.add_argument("--total-steps", type=int, default=5_000_000, help="drone steps to train")
    p.add_argument("--num-envs", type=int, default=64, help="worlds (slots = worlds * agents)")
    p.add_argument("--n-steps", type=int, default=64, help="rollout length per slot")
    p.add_argument("--batch-size", type=int, default=4096)
    p.add_argument("--n-epochs", type=int, default=5)
    return p.parse_args(argv)


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train and evaluate before and after (and every ``eval_every`` steps); return the results."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from diffaero_envs.wrappers.pettingzoo_sb3 import PettingZooSb3VecEnv

    setup(args)
    env_kw = env_kwargs(args)
    par = diffaero_envs.parallel_env(
        MULTI_AGENT_ID, num_envs=args.num_envs, seed=args.seed, **env_kw
    )
    venv = VecNormalize(PettingZooSb3VecEnv(par), gamma=args.gamma)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        learning_rate=args.lr,
        gamma=args.gamma,
        policy_kwargs={"net_arch": [128, 128]},
        tensorboard_log=args.logdir,
        seed=args.seed,
        device="cpu",
    )

    def act(obs: torch.Tensor) -> torch.Tensor:
        n, a = obs.shape[:2]
        flat = venv.normalize_obs(obs.reshape(n * a, -1).cpu().numpy().astype(np.float32))
        action = model.predict(flat, deterministic=True)[0]
        return torch.as_tensor(action, device=obs.device).reshape(n, a, -1)

    clock = TrainClock(args, lambda: evaluate(act, args.eval_envs, 10_000 + args.seed, **env_kw))

    checkpoint = sb3_learn(model, venv, args, clock)
    return clock.finish("pz_sb3", model.num_timesteps, checkpoint)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse options, train, print the evaluation."""
    result = train(parse_args(argv))
    report(result, unit="drone")
    return result


if __name__ == "__main__":
    raise SystemExit(exit_code(main()))
