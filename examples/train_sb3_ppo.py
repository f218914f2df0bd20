"""Train PositionControl with Stable-Baselines3 PPO through ``diffaero_envs.wrappers.sb3``.

The batched torch env becomes an SB3 ``VecEnv`` (numpy at the boundary) under ``VecNormalize``;
PPO trains on ``--num-envs`` worlds with the ``"rl"`` reward preset (SPEC.md 7.2). TensorBoard
logs, the model and the normalization statistics go to ``--logdir``; the success rate of the
untrained and the trained (deterministic) policy on fresh episodes is printed at the end. Needs
``pip install "diffaero-envs[sb3]" tqdm``.

    python examples/train_sb3_ppo.py --total-steps 3000000
    tensorboard --logdir runs
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402  (examples/_common.py, next to this script)
    SINGLE_AGENT_ID,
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
    p = base_parser(__doc__, logdir="runs/sb3_ppo", lr=1e-3, eval_every="env steps")
    p.add_argument("--total-steps", type=int, default=3_000_000, help="env steps to train")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--n-steps", type=int, default=64, help="rollout length per env")
    p.add_argument("--batch-size", type=int, default=4096)
    p.add_argument("--n-epochs", type=int, default=5)
    p.add_argument("--hidden", type=int, nargs="+", default=[128, 128])
    return p.parse_args(argv)


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train, evaluate before/after (and every ``eval_every`` steps); return the results."""
    setup(args)
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from diffaero_envs.wrappers.sb3 import Sb3VecEnv

    env_kw = env_kwargs(args)
    venv = Sb3VecEnv(
        gym.make_vec(SINGLE_AGENT_ID, num_envs=args.num_envs, seed=args.seed, **env_kw)
    )
    venv = VecNormalize(venv, gamma=args.gamma)
    model = PPO(
        "MultiInputPolicy" if isinstance(venv.observation_space, gym.spaces.Dict) else "MlpPolicy",
        venv,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        learning_rate=args.lr,
        gamma=args.gamma,
        policy_kwargs={"net_arch": list(args.hidden)},
        tensorboard_log=args.logdir,
        seed=args.seed,
        device="cpu",
    )

    def act(obs: torch.Tensor) -> torch.Tensor:
        scaled = venv.normalize_obs(obs.cpu().numpy().astype(np.float32))
        return torch.as_tensor(model.predict(scaled, deterministic=True)[0], device=obs.device)

    clock = TrainClock(args, lambda: evaluate(act, args.eval_envs, 10_000 + args.seed, **env_kw))

    checkpoint = sb3_learn(model, venv, args, clock)
    return clock.finish("sb3", model.num_timesteps, checkpoint)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse options, train, print the evaluation."""
    result = train(parse_args(argv))
    report(result)
    return result


if __name__ == "__main__":
    raise SystemExit(exit_code(main()))
