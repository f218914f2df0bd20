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
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

import diffaero_envs

ENV_ID = "DiffAero/MultiAgentPositionControl-v0"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options (every one has a default)."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--n-agents", type=int, default=4)
    p.add_argument("--total-steps", type=int, default=5_000_000, help="drone steps to train")
    p.add_argument("--time-budget", type=float, default=None, help="stop after this many s")
    p.add_argument("--num-envs", type=int, default=64, help="worlds (slots = worlds * agents)")
    p.add_argument("--n-steps", type=int, default=64, help="rollout length per slot")
    p.add_argument("--batch-size", type=int, default=4096)
    p.add_argument("--n-epochs", type=int, default=5)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--dynamics", default="pmc", choices=["pmc", "pmd", "quad", "simple_quad"])
    p.add_argument("--device", default="cpu", help="env device (SB3 trains on the CPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--eval-envs", type=int, default=128)
    p.add_argument("--logdir", default="runs/pz_sb3")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p.parse_args(argv)


@torch.no_grad()
def evaluate(
    act: Callable[[torch.Tensor], torch.Tensor],
    num_envs: int,
    n_agents: int,
    seed: int,
    **env_kwargs: Any,
) -> dict[str, float]:
    """Success rate, mean team return and length of the first episode of ``num_envs`` worlds.

    ``act`` maps stacked observations ``[N, A, D]`` to actions ``[N, A, act_dim]``.
    """
    env = diffaero_envs.parallel_env(
        ENV_ID, n_agents=n_agents, num_envs=num_envs, seed=seed, **env_kwargs
    )
    obs, _ = env.reset(seed=seed)
    agents = env.possible_agents
    done = torch.zeros(num_envs, dtype=torch.bool, device=env.device)
    success, ret = torch.zeros_like(done), torch.zeros(num_envs, device=env.device)
    length = torch.zeros(num_envs, device=env.device)
    for _ in range(env.max_cycles):
        action = act(torch.stack([obs[a] for a in agents], dim=1))
        obs, _, term, trunc, infos = env.step({a: action[:, i] for i, a in enumerate(agents)})
        info = infos[agents[0]]
        first = (term[agents[0]] | trunc[agents[0]]) & ~done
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
    """Train and evaluate before and after; return the results."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize
    from tqdm import tqdm

    from diffaero_envs.wrappers.pettingzoo_sb3 import PettingZooSb3VecEnv

    if args.threads:
        torch.set_num_threads(args.threads)
    env_kw = {"dynamics": args.dynamics, "device": args.device}
    par = diffaero_envs.parallel_env(
        ENV_ID, n_agents=args.n_agents, num_envs=args.num_envs, seed=args.seed, **env_kw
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

    def run_eval() -> dict[str, float]:
        return evaluate(act, args.eval_envs, args.n_agents, seed=10_000 + args.seed, **env_kw)

    before = run_eval()
    clock = {"train": 0.0}

    class Progress(BaseCallback):
        """Progress bar and time budget."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=args.total_steps, disable=args.no_progress, mininterval=2.0)
            self.start = time.perf_counter()

        def _on_step(self) -> bool:
            self.bar.update(self.model.num_timesteps - self.bar.n)
            clock["train"] = time.perf_counter() - self.start
            return args.time_budget is None or clock["train"] < args.time_budget

        def _on_training_end(self) -> None:
            self.bar.close()

    model.learn(args.total_steps, callback=Progress())
    after = run_eval()
    out = Path(model.logger.get_dir() or args.logdir)
    model.save(out / "model.zip")
    venv.save(str(out / "vecnormalize.pkl"))
    return {
        "library": "pz_sb3",
        "before": before,
        "after": after,
        "env_steps": model.num_timesteps,
        "train_s": clock["train"],
        "checkpoint": str(out / "model.zip"),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse options, train, print the evaluation."""
    args = parse_args(argv)
    result = train(args)
    b, a = result["before"], result["after"]
    print(f"trained {result['env_steps']} drone steps in {result['train_s']:.1f} s")
    print(f"success rate: untrained {b['success_rate']:.3f} -> trained {a['success_rate']:.3f}")
    print(f"team return:  untrained {b['return']:.1f} -> trained {a['return']:.1f}")
    print(f"checkpoint: {result['checkpoint']}")
    return result


if __name__ == "__main__":
    main()
