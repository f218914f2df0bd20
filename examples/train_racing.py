"""Train a racing policy on ``DiffAero/Racing-v0`` (or ``RacingDepth-v0``) and measure its laps.

``--learner bptt|shac|sha2c`` trains through the differentiable simulator on the gate-frame loss
(SPEC.md 7.4, ``objective="gates"``); ``--learner ppo`` trains Stable-Baselines3 PPO through
``diffaero_envs.wrappers.sb3`` on Kaufmann et al.'s progress reward (``rewards={"preset": "rl"}``).
``--learner scripted`` flies the gate controller of the tests (no training): the reference lap
time. After training the policy flies the first episode of ``--eval-episodes`` fresh envs (seed
``10_000 + --seed``, never used in training) until its first lap (``finish_laps=1``), and the JSON
summary (``--out``) holds its ``lap_success``, ``mean_lap_time_s`` (over the laps flown) and
``gates_per_second`` (gates passed per second of flight, over all episodes), with the untrained
policy's for comparison. The differentiable learners' checkpoint loads with
``Learner.load(path, env)``; PPO's is SB3's ``model.zip`` beside ``vecnormalize.pkl``.

    python examples/train_racing.py --learner bptt --steps 3e6 --save runs/racing/bptt.pt
    python examples/train_racing.py --learner ppo --time-budget 480 --threads 1
    python examples/train_racing.py --learner scripted --eval-episodes 1024
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from torch import Tensor

import diffaero_envs  # noqa: F401  (registers the ids)
from diffaero_envs.learners import ALGORITHMS
from diffaero_envs.testing.racing import gate_controller

LEARNERS = (*ALGORITHMS, "ppo", "scripted")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Command-line options (every one has a default)."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--learner", default="bptt", choices=LEARNERS)
    p.add_argument("--env", default="DiffAero/Racing-v0", help="Gymnasium id")
    p.add_argument("--dynamics", default="pmc", choices=["pmc", "pmd", "quad", "simple_quad"])
    p.add_argument("--dynamics-preset", default=None, help="e.g. crazyflie2 for quad")
    p.add_argument("--random-course", action="store_true", help="perturb the gates per episode")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--steps", type=float, default=3e6, help="env steps to train")
    p.add_argument("--time-budget", type=float, default=None, help="stop training after s")
    p.add_argument("--rollout-steps", type=int, default=32, help="T (differentiable learners)")
    p.add_argument("--lr", type=float, default=None, help="actor (PPO: model) learning rate")
    p.add_argument(
        "--lr-decay",
        action="store_true",
        help="differentiable learners: decay the learning rates linearly to 0.1x over --steps",
    )
    p.add_argument(
        "--env-set",
        nargs="*",
        default=[],
        metavar="KEY=JSON",
        help='extra env options, e.g. rewards=\'{"loss_weights": {"margin": 4}}\'',
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--eval-episodes", type=int, default=1024)
    p.add_argument(
        "--eval-every-s",
        type=float,
        default=0.0,
        help="evaluate --curve-episodes every this many training seconds (0: off)",
    )
    p.add_argument("--curve-episodes", type=int, default=256)
    p.add_argument("--save", default=None, help="checkpoint path (default: next to --out)")
    p.add_argument("--out", default="runs/racing/summary.json", help="JSON summary path")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def env_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """Constructor options shared by the training and the evaluation envs."""
    kw: dict[str, Any] = {"dynamics": args.dynamics, "random_course": args.random_course}
    if args.dynamics_preset:
        kw["dynamics_preset"] = args.dynamics_preset
    if args.learner == "ppo":
        kw["rewards"] = {"preset": "rl"}
    if args.dynamics in ("pmc", "pmd") and args.learner == "scripted":
        # the controller commands world-frame accelerations
        kw["point_mass"] = {"action_frame": "world"}
    for item in args.env_set:
        key, _, value = item.partition("=")
        kw[key] = json.loads(value)
    if args.learner == "ppo":  # Kaufmann et al.'s progress reward (SPEC.md 7.4)
        kw["rewards"] = {**kw.get("rewards", {}), "preset": "rl"}
    return kw


# ----------------------------------------------------------------------------------------------
# evaluation: the first lap of fresh episodes
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def evaluate_laps(
    act: Callable[[Any, Any], Tensor], env_id: str, episodes: int, seed: int, **kw: Any
) -> dict[str, float]:
    """Fly the first episode of ``episodes`` envs until their first lap; lap statistics.

    ``act(obs, env)`` gives the normalized actions. Returns ``lap_success`` (fraction of
    episodes with a lap), ``mean_lap_time_s`` (over those; ``None`` without any),
    ``gates_per_second`` (all gates passed over all flight time), ``mean_gates`` and
    ``episodes``.
    """
    env = gym.make_vec(env_id, num_envs=episodes, seed=seed, finish_laps=1, **kw)
    obs, _ = env.reset(seed=seed)
    done = torch.zeros(episodes, dtype=torch.bool)
    stats = {k: torch.zeros(episodes) for k in ("success", "lap_time", "gates", "length")}
    for _ in range(env.max_episode_steps):
        obs, _, term, trunc, info = env.step(act(obs, env))
        first = (term | trunc).cpu() & ~done
        if not bool(first.any()):
            continue
        # the env's episode statistics ("episode" before the vector env renamed them)
        stats_now = info["episode_stats"] if "episode_stats" in info else info["episode"]
        ep = {k: v.cpu().float() for k, v in stats_now.items()}
        for key, name in (("success", "success"), ("lap_time", "lap_time"), ("length", "length")):
            stats[key] = torch.where(first, ep[name], stats[key])
        stats["gates"] = torch.where(first, ep["n_passed_gates"], stats["gates"])
        done |= first
        if bool(done.all()):
            break
    dt = float(env.core.dt)
    env.close()
    success = stats["success"] > 0
    laps = stats["lap_time"][success]
    return {
        "lap_success": success.float().mean().item(),
        "mean_lap_time_s": laps.mean().item() if laps.numel() else None,
        "gates_per_second": (stats["gates"].sum() / (stats["length"].sum() * dt)).item(),
        "mean_gates": stats["gates"].mean().item(),
        "episodes": float(episodes),
    }


# ----------------------------------------------------------------------------------------------
# training
# ----------------------------------------------------------------------------------------------
class Clock:
    """Training seconds (evaluations excluded), the learning curve and the time budget."""

    def __init__(self, args: argparse.Namespace, act: Callable, evaluate: Callable) -> None:
        self.args, self.act, self.evaluate = args, act, evaluate
        self.curve: list[dict[str, float]] = []
        self.train_s = 0.0
        self.since = time.perf_counter()
        self.next_eval = args.eval_every_s or math.inf

    def tick(self, env_steps: int) -> bool:
        """Record a curve point when due; ``False`` once the time budget is spent."""
        now = time.perf_counter()
        self.train_s += now - self.since
        self.since = now
        if self.train_s >= self.next_eval:
            point = self.evaluate(self.act, self.args.curve_episodes)
            self.curve.append({"env_steps": int(env_steps), "train_s": self.train_s, **point})
            if self.args.no_progress:
                print(
                    f"{env_steps:>10d} steps {self.train_s:6.0f} s: lap success "
                    f"{point['lap_success']:.3f}, {point['gates_per_second']:.2f} gates/s",
                    flush=True,
                )
            self.next_eval += self.args.eval_every_s
            self.since = time.perf_counter()  # the evaluation is off the clock
        budget = self.args.time_budget
        return budget is None or self.train_s < budget


def train_differentiable(args: argparse.Namespace, kw: dict[str, Any], evaluate: Callable):
    """BPTT / SHAC / SHA2C; returns (result fields, checkpoint path)."""
    env = gym.make_vec(args.env, num_envs=args.num_envs, seed=args.seed, **kw)
    cls = ALGORITHMS[args.learner]
    overrides: dict[str, Any] = {
        "seed": args.seed,
        "rollout_steps": args.rollout_steps,
        "normalize_obs": True,
        "progress": not args.no_progress,
    }
    if args.env == "DiffAero/RacingDepth-v0":
        overrides["encoder"] = "cnn"
    if args.lr is not None:
        overrides["actor_lr"] = args.lr
    if args.lr_decay:
        overrides.update(
            lr_schedule="linear", lr_schedule_steps=int(args.steps), lr_final_ratio=0.1
        )
    learner = cls(env, cls.config_cls(**overrides))

    def act(obs: Any, _env: Any) -> Tensor:
        return learner.policy(obs)

    before = evaluate(act)
    clock = Clock(args, act, evaluate)
    learner.learn(int(args.steps), callback=lambda lrn, _log: clock.tick(lrn.env_steps))
    clock.tick(learner.env_steps)
    after = evaluate(act)
    path = Path(args.save or Path(args.out).with_name(f"{args.learner}_{args.dynamics}.pt"))
    path.parent.mkdir(parents=True, exist_ok=True)
    learner.save(path)
    return learner.env_steps, clock, before, after, str(path)


def train_ppo(args: argparse.Namespace, kw: dict[str, Any], evaluate: Callable):
    """SB3 PPO through the adapter (VecNormalize); returns as :func:`train_differentiable`."""
    import numpy as np
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    from diffaero_envs.wrappers.sb3 import Sb3VecEnv

    venv = VecNormalize(
        Sb3VecEnv(gym.make_vec(args.env, num_envs=args.num_envs, seed=args.seed, **kw))
    )
    policy = (
        "MultiInputPolicy" if isinstance(venv.observation_space, gym.spaces.Dict) else "MlpPolicy"
    )
    model = PPO(
        policy,
        venv,
        n_steps=64,
        batch_size=4096,
        n_epochs=5,
        learning_rate=args.lr or 3e-4,
        gamma=0.99,
        policy_kwargs={"net_arch": [256, 128]},
        seed=args.seed,
        device="cpu",
        verbose=0,
    )

    def act(obs: Tensor, _env: Any) -> Tensor:
        scaled = venv.normalize_obs(obs.cpu().numpy().astype(np.float32))
        return torch.as_tensor(model.predict(scaled, deterministic=True)[0], dtype=obs.dtype)

    before = evaluate(act)
    clock = Clock(args, act, evaluate)

    class Budget(BaseCallback):
        def _on_step(self) -> bool:
            return clock.tick(self.model.num_timesteps)

    model.learn(int(args.steps), callback=Budget())
    clock.tick(model.num_timesteps)
    after = evaluate(act)
    path = Path(args.save or Path(args.out).with_name("ppo_model.zip"))
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    venv.save(str(path.with_name("vecnormalize.pkl")))
    return int(model.num_timesteps), clock, before, after, str(path)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse options, train (or fly the scripted controller), evaluate, write the summary."""
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    kw = env_kwargs(args)
    eval_kw = {k: v for k, v in kw.items() if k != "rewards"}  # laps, not rewards
    seed = 10_000 + args.seed  # never a training seed

    def evaluate(act: Callable, episodes: int | None = None) -> dict[str, float]:
        return evaluate_laps(act, args.env, episodes or args.eval_episodes, seed, **eval_kw)

    if args.learner == "scripted":
        steps, curve, seconds, checkpoint = 0, [], 0.0, None
        before = after = evaluate(lambda _obs, env: gate_controller(env.core))
    else:
        train = train_ppo if args.learner == "ppo" else train_differentiable
        steps, clock, before, after, checkpoint = train(args, kw, evaluate)
        curve, seconds = clock.curve, clock.train_s
    result = {
        "learner": args.learner,
        "env_id": args.env,
        "env_kwargs": kw,
        "env_steps": int(steps),
        "train_seconds": round(seconds, 1),
        **after,
        "untrained": before,
        "curve": curve,
        "eval_seed": seed,
        "checkpoint": checkpoint,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"{args.learner}: {steps} env steps in {seconds:.0f} s; lap success "
        f"{before['lap_success']:.3f} -> {after['lap_success']:.3f}, mean lap "
        f"{after['mean_lap_time_s'] or math.nan:.2f} s, {after['gates_per_second']:.2f} gates/s "
        f"(untrained {before['gates_per_second']:.2f}); summary {out}"
    )
    return result


if __name__ == "__main__":
    main()
