"""Train PositionControl with rsl_rl's PPO runner through ``diffaero_envs.wrappers.rsl_rl``.

The batched torch env becomes an rsl_rl ``VecEnv`` (TensorDict groups ``policy`` and the
privileged ``critic`` state, ``time_outs`` for bootstrapping at truncations), on the ``"rl"``
reward preset (SPEC.md 7.2). The runner config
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
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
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
    setup,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options (every one has a default)."""
    p = base_parser(__doc__, logdir="runs/rsl_rl_ppo", lr=1e-3, eval_every="iterations")
    p.add_argument("--iterations", type=int, default=300, help="PPO iterations")
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--steps-per-env", type=int, default=32, help="rollout length per iteration")
    p.add_argument("--hidden", type=int, nargs="+", default=[128, 128])
    p.add_argument("--init-std", type=float, default=1.0)
    p.add_argument("--entropy-coef", type=float, default=0.01)
    p.add_argument("--verbose", action="store_true", help="print rsl_rl's per-iteration log")
    return p.parse_args(argv)


def runner_cfg(args: argparse.Namespace) -> dict[str, Any]:
    """The OnPolicyRunner config: the adapter's default with this script's options."""
    from diffaero_envs.wrappers.rsl_rl import default_runner_cfg

    distribution = {"class_name": "GaussianDistribution", "init_std": args.init_std}
    return default_runner_cfg(
        num_steps_per_env=args.steps_per_env,
        save_interval=10**9,  # one checkpoint at the end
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
    setup(args)
    from rsl_rl.runners import OnPolicyRunner
    from tensordict import TensorDict
    from tqdm import tqdm

    from diffaero_envs.wrappers.rsl_rl import RslRlVecEnv

    env_kw = env_kwargs(args)
    env = RslRlVecEnv(
        gym.make_vec(SINGLE_AGENT_ID, num_envs=args.num_envs, seed=args.seed, **env_kw)
    )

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

        result = evaluate(act, args.eval_envs, 10_000 + args.seed, **env_kw)
        runner.alg.train_mode()
        return result

    clock = TrainClock(args, run_eval)
    # runner.learn(n) continues from the last iteration; chunks allow evaluations in between
    # and the stop rule (time budget, SIGINT / SIGTERM) checked between chunks.
    chunk = args.eval_every or 10
    done_it, per_iter = 0, args.num_envs * args.steps_per_env
    clock.start()
    with tqdm(total=args.iterations, disable=args.no_progress, unit="it", mininterval=2.0) as bar:
        while done_it < args.iterations and not clock.should_stop():
            n = min(chunk, args.iterations - done_it)
            with quiet():
                runner.learn(n)
            done_it += n
            bar.update(n)
            if args.eval_every and done_it % args.eval_every == 0:
                point = clock.evaluate(done_it * per_iter)
                bar.set_postfix(success=f"{point['success_rate']:.2f}")
    checkpoint = Path(args.logdir) / f"model_{runner.current_learning_iteration}.pt"
    result = clock.finish("rsl_rl", done_it * per_iter, str(checkpoint))
    runner.save(str(checkpoint))
    return result


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse options, train, print the evaluation."""
    result = train(parse_args(argv))
    report(result)
    return result


if __name__ == "__main__":
    raise SystemExit(exit_code(main()))
