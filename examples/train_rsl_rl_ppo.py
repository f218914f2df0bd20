"""Train PositionControl with rsl_rl's PPO runner through ``diffaero_envs.wrappers.rsl_rl``.

The batched torch env becomes an rsl_rl ``VecEnv`` (TensorDict groups ``policy`` and the
privileged ``critic`` state, ``time_outs`` for bootstrapping at truncations). The runner config
is :func:`diffaero_envs.wrappers.rsl_rl.default_runner_cfg` with the options below. TensorBoard
logs and checkpoints (``model_<it>.pt``) go to ``--logdir``; the success rate of the untrained and
the trained (deterministic) policy on fresh episodes is printed at the end. Needs
``pip install "diffaero-envs[rsl_rl]" tqdm``.

    python examples/train_rsl_rl_ppo.py --iterations 300
    tensorboard --logdir runs
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch

import diffaero_envs  # noqa: F401  (registers the ids)

ENV_ID = "DiffAero/PositionControl-v0"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options (every one has a default)."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--iterations", type=int, default=300, help="PPO iterations")
    p.add_argument("--time-budget", type=float, default=None, help="stop after this many s")
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--steps-per-env", type=int, default=32, help="rollout length per iteration")
    p.add_argument("--hidden", type=int, nargs="+", default=[128, 128])
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--init-std", type=float, default=1.0)
    p.add_argument("--entropy-coef", type=float, default=0.01)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--dynamics", default="pmc", choices=["pmc", "pmd", "quad", "simple_quad"])
    p.add_argument("--device", default="cpu", help="env and training device")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--eval-envs", type=int, default=256)
    p.add_argument("--eval-every", type=int, default=0, help="evaluate every N iterations")
    p.add_argument("--logdir", default="runs/rsl_rl_ppo")
    p.add_argument("--verbose", action="store_true", help="print rsl_rl's per-iteration log")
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


def runner_cfg(args: argparse.Namespace) -> dict[str, Any]:
    """The OnPolicyRunner config: the adapter's default with this script's options."""
    from diffaero_envs.wrappers.rsl_rl import default_runner_cfg

    distribution = {"class_name": "GaussianDistribution", "init_std": args.init_std}
    return default_runner_cfg(
        num_steps_per_env=args.steps_per_env,
        save_interval=50,
        algorithm={
            "learning_rate": args.lr,
            "entropy_coef": args.entropy_coef,
            "gamma": args.gamma,
        },
        actor={"hidden_dims": list(args.hidden), "distribution_cfg": distribution},
        critic={"hidden_dims": list(args.hidden)},
    )


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train, evaluate before/after (and every ``eval_every`` iterations); return the results."""
    if args.threads:
        torch.set_num_threads(args.threads)
    from rsl_rl.runners import OnPolicyRunner
    from tensordict import TensorDict
    from tqdm import tqdm

    from diffaero_envs.wrappers.rsl_rl import RslRlVecEnv

    torch.manual_seed(args.seed)
    env_kw = {"dynamics": args.dynamics, "device": args.device}
    env = RslRlVecEnv(gym.make_vec(ENV_ID, num_envs=args.num_envs, seed=args.seed, **env_kw))

    def quiet() -> contextlib.AbstractContextManager:
        """rsl_rl prints a block per iteration; keep it unless ``--verbose``."""
        return (
            contextlib.nullcontext() if args.verbose else contextlib.redirect_stdout(io.StringIO())
        )

    with quiet():
        runner = OnPolicyRunner(env, runner_cfg(args), log_dir=args.logdir, device=args.device)

    def run_eval() -> dict[str, float]:
        policy = runner.get_inference_policy()  # deterministic mean action, eval mode

        def act(obs: torch.Tensor) -> torch.Tensor:
            return policy(TensorDict({"policy": obs}, batch_size=[obs.shape[0]]))

        result = evaluate(act, args.eval_envs, seed=10_000 + args.seed, **env_kw)
        runner.alg.train_mode()
        return result

    before = run_eval()
    curve: list[dict[str, float]] = []
    # runner.learn(n) continues from the last iteration; chunks allow evaluations in between
    # and a time budget checked between chunks.
    chunk = args.eval_every or (10 if args.time_budget is not None else args.iterations)
    done_it, train_s = 0, 0.0
    per_iter = args.num_envs * args.steps_per_env
    with tqdm(total=args.iterations, disable=args.no_progress, unit="it", mininterval=2.0) as bar:
        while done_it < args.iterations:
            if args.time_budget is not None and train_s >= args.time_budget:
                break
            n = min(chunk, args.iterations - done_it)
            start = time.perf_counter()
            with quiet():
                runner.learn(n)
            train_s += time.perf_counter() - start
            done_it += n
            bar.update(n)
            if args.eval_every and done_it % args.eval_every == 0:
                curve.append({"env_steps": done_it * per_iter, "wall_s": train_s, **run_eval()})
                bar.set_postfix(success=f"{curve[-1]['success_rate']:.2f}")
    if curve and curve[-1]["env_steps"] == done_it * per_iter:  # just evaluated
        after = {k: curve[-1][k] for k in before}
    else:
        after = run_eval()
        curve.append({"env_steps": done_it * per_iter, "wall_s": train_s, **after})
    checkpoint = Path(args.logdir) / f"model_{runner.current_learning_iteration}.pt"
    runner.save(str(checkpoint))
    return {
        "library": "rsl_rl",
        "before": before,
        "after": after,
        "env_steps": done_it * per_iter,
        "train_s": train_s,
        "curve": curve,
        "checkpoint": str(checkpoint),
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
