"""Shared parts of the RL training examples: options, evaluation, training clock, report.

The ``train_*`` examples (SB3, rsl_rl, TorchRL PPO and MAPPO, PettingZoo + SB3) import this module
from their own folder. Every example trains on ``rewards={"preset": "rl"}`` by default (SPEC.md
7.2: a positive, bounded per-step reward with an arrival bonus; the default preset is negative far
from the target, and PPO then learns to leave the box early) and reports the **success rate** of the
deterministic policy on the first episode of ``--eval-envs`` fresh envs (SPEC.md 7.1).

SIGINT (Ctrl-C) and SIGTERM stop training at the next check of :meth:`TrainClock.should_stop`;
the example then evaluates, saves its checkpoint as after a full run, and exits with code
``128 + signal`` (:func:`exit_code`). A second signal ends the process at once.
"""

from __future__ import annotations

import argparse
import os
import signal
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import torch

import diffaero_envs
from diffaero_envs.learners.signals import StopRequest

SINGLE_AGENT_ID = "DiffAero/PositionControl-v0"
MULTI_AGENT_ID = "DiffAero/MultiAgentPositionControl-v0"


def base_parser(
    doc: str | None,
    *,
    logdir: str,
    lr: float,
    eval_every: str,
    eval_envs: int = 256,
    gamma: float = 0.99,
    multi_agent: bool = False,
) -> argparse.ArgumentParser:
    """The options every example has; each script adds its algorithm's own options."""
    p = argparse.ArgumentParser(
        description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    if multi_agent:
        p.add_argument("--n-agents", type=int, default=4)
    p.add_argument("--time-budget", type=float, default=None, help="stop after this many s")
    p.add_argument("--lr", type=float, default=lr)
    p.add_argument("--gamma", type=float, default=gamma)
    p.add_argument("--dynamics", default="pmc", choices=["pmc", "pmd", "quad", "simple_quad"])
    p.add_argument("--reward-preset", default="rl", choices=["rl", "default"])
    p.add_argument("--device", default="cpu", help="env device")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--eval-envs", type=int, default=eval_envs)
    p.add_argument("--eval-every", type=int, default=0, help=f"evaluate every N {eval_every}")
    p.add_argument(
        "--target-success",
        type=float,
        default=None,
        help="stop once this success rate is reached --target-streak evaluations in a row",
    )
    p.add_argument("--target-streak", type=int, default=2)
    p.add_argument("--logdir", default=logdir)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def env_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """Constructor options shared by the training and the evaluation envs."""
    kw = {"dynamics": args.dynamics, "device": args.device}
    kw["rewards"] = {"preset": args.reward_preset}
    if getattr(args, "n_agents", None) is not None:
        kw["n_agents"] = args.n_agents
    return kw


def setup(args: argparse.Namespace) -> None:
    """Thread count and torch seed."""
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)


@torch.no_grad()
def evaluate(
    act: Callable[[torch.Tensor], torch.Tensor], num_envs: int, seed: int, **kw: Any
) -> dict[str, float]:
    """Success rate, mean return and mean length of the first episode of ``num_envs`` envs.

    With ``n_agents`` in ``kw`` the env is multi-agent PositionControl (batched PettingZoo):
    ``act`` maps stacked observations ``[N, A, D]`` to actions ``[N, A, act_dim]``, the return is
    the team return and success is per world. Otherwise ``act`` maps ``[N, D]`` to ``[N, A]``.
    """
    multi = "n_agents" in kw
    if multi:
        env = diffaero_envs.parallel_env(MULTI_AGENT_ID, num_envs=num_envs, seed=seed, **kw)
        agents, horizon = env.possible_agents, env.max_cycles
    else:
        env = gym.make_vec(SINGLE_AGENT_ID, num_envs=num_envs, seed=seed, **kw)
        horizon = env.max_episode_steps
    obs, _ = env.reset(seed=seed)
    done = torch.zeros(num_envs, dtype=torch.bool, device=env.device)
    success, ret = torch.zeros_like(done), torch.zeros(num_envs, device=env.device)
    length = torch.zeros(num_envs, device=env.device)
    for _ in range(horizon):
        if multi:
            action = act(torch.stack([obs[a] for a in agents], dim=1))
            obs, _, term, trunc, infos = env.step({a: action[:, i] for i, a in enumerate(agents)})
            term, trunc, info = term[agents[0]], trunc[agents[0]], infos[agents[0]]
        else:
            obs, _, term, trunc, info = env.step(act(obs))
        first = (term | trunc) & ~done
        success |= first & info["episode_stats"]["success"]
        ret = torch.where(first, info["episode_stats"]["return"].to(ret.dtype), ret)
        length = torch.where(first, info["episode_stats"]["length"].to(ret.dtype), length)
        done |= first
        if bool(done.all()):
            break
    env.close()
    return {
        "success_rate": success.float().mean().item(),
        "return": ret.mean().item(),
        "length": length.mean().item(),
    }


class TrainClock:
    """Training wall-clock with evaluations excluded, the learning curve and the stop rule.

    Construction evaluates the untrained policy (``before``). Call :meth:`start` before
    training, :meth:`evaluate` at evaluation points (the clock pauses meanwhile; every point
    also records the 1-minute load average of the machine), :meth:`should_stop` to apply the
    time budget, the ``--target-success`` rule and SIGINT / SIGTERM (caught from the first
    :meth:`start` to :meth:`finish`), and :meth:`finish` for the result dict.
    """

    def __init__(self, args: argparse.Namespace, run_eval: Callable[[], dict[str, float]]):
        self.args = args
        self.run_eval = run_eval
        self.before = run_eval()
        self.curve: list[dict[str, float]] = []
        self.train_s = 0.0
        self._since: float | None = None
        self.stop: StopRequest | None = None

    def start(self) -> None:
        """(Re)start the training clock; the first call starts catching SIGINT and SIGTERM."""
        if self.stop is None:
            self.stop = StopRequest().__enter__()
        self._since = time.perf_counter()

    def elapsed(self) -> float:
        """Training seconds so far (the clock keeps running)."""
        running = 0.0 if self._since is None else time.perf_counter() - self._since
        return self.train_s + running

    def _pause(self) -> None:
        self.train_s = self.elapsed()
        self._since = None

    def evaluate(self, env_steps: int) -> dict[str, float]:
        """Evaluate now (clock paused), append the point to the curve and return it."""
        self._pause()
        point = {"env_steps": int(env_steps), "wall_s": self.train_s, **self.run_eval()}
        point["load1"] = os.getloadavg()[0]
        self.curve.append(point)
        if self.args.no_progress:  # one line per evaluation instead of the progress bar
            print(
                f"{point['env_steps']:>10d} steps {point['wall_s']:7.1f} s: success "
                f"{point['success_rate']:.3f}, return {point['return']:.1f} "
                f"(load {point['load1']:.1f})",
                flush=True,
            )
        self.start()
        return point

    def should_stop(self) -> bool:
        """Time budget spent, or the success target met in the last ``target_streak`` points."""
        if self.stop is not None and self.stop.requested:
            return True
        budget = self.args.time_budget
        if budget is not None and self.elapsed() >= budget:
            return True
        target, streak = self.args.target_success, self.args.target_streak
        if target is None or len(self.curve) < streak:
            return False
        return all(p["success_rate"] >= target for p in self.curve[-streak:])

    def finish(self, library: str, env_steps: int, checkpoint: str) -> dict[str, Any]:
        """Stop the clock, evaluate unless just done, and return the result dict."""
        self._pause()
        if not self.curve or self.curve[-1]["env_steps"] != env_steps:
            self.evaluate(env_steps)
            self._pause()
        after = {k: self.curve[-1][k] for k in self.before}
        interrupted = None
        if self.stop is not None:
            self.stop.__exit__(None, None, None)
            interrupted = self.stop.signal_name
        return {
            "library": library,
            "before": self.before,
            "after": after,
            "env_steps": int(env_steps),
            "train_s": self.train_s,
            "curve": self.curve,
            "checkpoint": checkpoint,
            "interrupted": interrupted,
        }


def sb3_learn(model: Any, venv: Any, args: argparse.Namespace, clock: TrainClock) -> str:
    """``model.learn`` with a progress bar, evaluations off the clock and the stop rule.

    Saves the model and the ``VecNormalize`` statistics; returns the model's path.
    """
    from pathlib import Path

    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Progress(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=args.total_steps, disable=args.no_progress, mininterval=2.0)
            self.next_eval = args.eval_every or None
            clock.start()

        def _on_step(self) -> bool:
            self.bar.update(self.model.num_timesteps - self.bar.n)
            if self.next_eval and self.model.num_timesteps >= self.next_eval:
                point = clock.evaluate(self.model.num_timesteps)
                self.logger.record("eval/success_rate", point["success_rate"])
                self.next_eval += args.eval_every
            return not clock.should_stop()

        def _on_training_end(self) -> None:
            self.bar.close()

    model.learn(args.total_steps, callback=Progress())
    out = Path(model.logger.get_dir() or args.logdir)
    model.save(out / "model.zip")
    venv.save(str(out / "vecnormalize.pkl"))
    return str(out / "model.zip")


def torchrl_ppo_parts(loss_fn: Any, frames: int, args: argparse.Namespace) -> tuple[Any, Any]:
    """Adam on the loss module's parameters and a minibatch buffer of one batch of frames."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement

    optim = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(frames, device=args.device),
        sampler=SamplerWithoutReplacement(),
        batch_size=frames // args.minibatches,
    )
    return optim, buffer


def torchrl_ppo_update(
    data: Any, advantage: Callable, loss_fn: Any, optim: Any, buffer: Any, args: argparse.Namespace
) -> Any:
    """``args.epochs`` PPO epochs over one batch (advantages recomputed per epoch); last losses."""
    for _ in range(args.epochs):
        with torch.no_grad():
            advantage(data)
        buffer.extend(data.reshape(-1))
        for _ in range(args.minibatches):
            losses = loss_fn(buffer.sample())
            loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
            optim.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), 1.0)
            optim.step()
    return losses


def report(result: dict[str, Any], unit: str = "env") -> None:
    """Print the before/after evaluation of a result dict."""
    b, a = result["before"], result["after"]
    print(f"trained {result['env_steps']} {unit} steps in {result['train_s']:.1f} s")
    print(f"success rate: untrained {b['success_rate']:.3f} -> trained {a['success_rate']:.3f}")
    print(f"mean return:  untrained {b['return']:.1f} -> trained {a['return']:.1f}")
    print(f"mean length:  untrained {b['length']:.1f} -> trained {a['length']:.1f} steps")
    print(f"checkpoint: {result['checkpoint']}")
    if result.get("interrupted"):
        print(f"stopped early by {result['interrupted']}")


def exit_code(result: dict[str, Any]) -> int:
    """The process exit code of a run: ``128 + signal`` when a signal stopped it, else 0."""
    name = result.get("interrupted")
    return 0 if not name else 128 + int(getattr(signal, name))


if __name__ == "__main__":  # ``python examples/_common.py --help`` lists the shared options
    base_parser(__doc__, logdir="runs", lr=1e-3, eval_every="updates").parse_args()
