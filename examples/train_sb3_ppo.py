"""Train PositionControl with Stable-Baselines3 PPO through ``diffaero_envs.wrappers.sb3``.

The batched torch env becomes an SB3 ``VecEnv`` (numpy at the boundary) under ``VecNormalize``;
PPO trains on ``--num-envs`` worlds. TensorBoard logs, the model and the normalization statistics
go to ``--logdir``; the success rate of the untrained and the trained (deterministic) policy on
fresh episodes is printed at the end. Needs ``pip install "diffaero-envs[sb3]" tqdm``.

    python examples/train_sb3_ppo.py --total-steps 3000000
    tensorboard --logdir runs
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import diffaero_envs  # noqa: F401  (registers the ids)

ENV_ID = "DiffAero/PositionControl-v0"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options (every one has a default)."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--total-steps", type=int, default=3_000_000, help="env steps to train")
    p.add_argument("--time-budget", type=float, default=None, help="stop after this many s")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--n-steps", type=int, default=64, help="rollout length per env")
    p.add_argument("--batch-size", type=int, default=4096)
    p.add_argument("--n-epochs", type=int, default=5)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--dynamics", default="pmc", choices=["pmc", "pmd", "quad", "simple_quad"])
    p.add_argument("--device", default="cpu", help="env device (SB3 trains on the CPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--eval-envs", type=int, default=256)
    p.add_argument("--eval-every", type=int, default=0, help="evaluate every N env steps (0: end)")
    p.add_argument("--logdir", default="runs/sb3_ppo")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p.parse_args(argv)


@torch.no_grad()
def evaluate(
    act: Callable[[torch.Tensor], torch.Tensor], num_envs: int, seed: int, **env_kwargs: Any
) -> dict[str, float]:
    """Success rate, mean return and mean length of the first episode of ``num_envs`` envs."""
    env = gym.make_vec(ENV_ID, num_envs=num_envs, seed=seed, **env_kwargs)
    obs, _ = env.reset(seed=seed)
    done = torch.zeros(num_envs, dtype=torch.bool, device=env.device)
    success, ret = torch.zeros_like(done), torch.zeros(num_envs, device=env.device)
    length = torch.zeros(num_envs, device=env.device)
    for _ in range(env.max_episode_steps):
        obs, _, term, trunc, info = env.step(act(obs))
        first = (term | trunc) & ~done
        success |= first & info["episode"]["success"]
        ret = torch.where(first, info["episode"]["return"].to(ret.dtype), ret)
        length = torch.where(first, info["episode"]["length"].to(ret.dtype), length)
        done |= first
        if bool(done.all()):
            break
    return {
        "success_rate": success.float().mean().item(),
        "return": ret.mean().item(),
        "length": length.mean().item(),
    }


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train, evaluate before/after (and every ``eval_every`` steps); return the results."""
    if args.threads:
        torch.set_num_threads(args.threads)
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize
    from tqdm import tqdm

    from diffaero_envs.wrappers.sb3 import Sb3VecEnv

    env_kw = {"dynamics": args.dynamics, "device": args.device}
    venv = Sb3VecEnv(gym.make_vec(ENV_ID, num_envs=args.num_envs, seed=args.seed, **env_kw))
    venv = VecNormalize(venv, gamma=args.gamma)
    model = PPO(
        "MultiInputPolicy" if isinstance(venv.observation_space, gym.spaces.Dict) else "MlpPolicy",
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
        scaled = venv.normalize_obs(obs.cpu().numpy().astype(np.float32))
        return torch.as_tensor(model.predict(scaled, deterministic=True)[0], device=obs.device)

    def run_eval() -> dict[str, float]:
        return evaluate(act, args.eval_envs, seed=10_000 + args.seed, **env_kw)

    before = run_eval()
    curve: list[dict[str, float]] = []
    clock = {"train": 0.0, "since": time.perf_counter()}

    class Progress(BaseCallback):
        """Progress bar, time budget and periodic evaluation (excluded from the clock)."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=args.total_steps, disable=args.no_progress, unit="step")
            self.next_eval = args.eval_every or None

        def _on_step(self) -> bool:
            self.bar.update(self.model.num_timesteps - self.bar.n)
            wall = clock["train"] + time.perf_counter() - clock["since"]
            if self.next_eval and self.model.num_timesteps >= self.next_eval:
                clock["train"] = wall
                curve.append({"env_steps": self.model.num_timesteps, "wall_s": wall, **run_eval()})
                self.logger.record("eval/success_rate", curve[-1]["success_rate"])
                self.next_eval += args.eval_every
                clock["since"] = time.perf_counter()
            return args.time_budget is None or wall < args.time_budget

        def _on_training_end(self) -> None:
            clock["train"] += time.perf_counter() - clock["since"]
            self.bar.close()

    model.learn(args.total_steps, callback=Progress())
    if curve and curve[-1]["env_steps"] == model.num_timesteps:  # just evaluated
        after = {k: curve[-1][k] for k in before}
    else:
        after = run_eval()
        curve.append({"env_steps": model.num_timesteps, "wall_s": clock["train"], **after})
    out = Path(model.logger.get_dir() or args.logdir)
    model.save(out / "model.zip")
    venv.save(str(out / "vecnormalize.pkl"))
    return {
        "library": "sb3",
        "before": before,
        "after": after,
        "env_steps": model.num_timesteps,
        "train_s": clock["train"],
        "curve": curve,
        "checkpoint": str(out / "model.zip"),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse options, train, print the evaluation."""
    args = parse_args(argv)
    result = train(args)
    b, a = result["before"], result["after"]
    print(f"trained {result['env_steps']} env steps in {result['train_s']:.1f} s")
    print(f"success rate: untrained {b['success_rate']:.3f} -> trained {a['success_rate']:.3f}")
    print(f"mean return:  untrained {b['return']:.1f} -> trained {a['return']:.1f}")
    print(f"mean length:  untrained {b['length']:.1f} -> trained {a['length']:.1f} steps")
    print(f"checkpoint: {result['checkpoint']}")
    return result


if __name__ == "__main__":
    main()
