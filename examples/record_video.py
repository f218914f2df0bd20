"""Record mp4 videos of a policy with Gymnasium's ``RecordVideo`` (chase camera, one per episode).

The policy is a trained checkpoint (``--checkpoint``, any learner's ``save()`` file, loaded with
``Learner.load``) or, without one, a scripted proportional controller that flies a point-mass
drone toward its target (it tracks the observation's target velocity, which points at the
target). ``RecordVideo`` wraps ``gym.make(id, render_mode="rgb_array")``; with ``--num-envs N``
(N > 1) ``gymnasium.wrappers.vector.RecordVideo`` wraps ``gym.make_vec`` and tiles the N worlds.

    python examples/record_video.py                      # scripted, runs/video/*.mp4
    python examples/record_video.py --checkpoint runs/shac/checkpoint.pt --episodes 3
    python examples/record_video.py --num-envs 4 --max-steps 150

Needs MoviePy (``pip install "diffaero_envs[video]"``).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

import diffaero_envs  # noqa: F401  (registers the ids)

Policy = Callable[[Any], Tensor]  # batched observation -> normalized actions [N, act_dim]


def scripted_policy(core: Any) -> Policy:
    """A proportional controller on a point-mass core: thrust ``6 (v* − v) + g`` in the yaw frame.

    It reads the default ``obs_frame="local"`` point-mass observation ``[v*, z_B, v]`` (9 values).
    """
    if core.model.family != "point_mass" or core.config.obs_frame != "local":
        raise SystemExit(
            "the scripted controller flies point-mass dynamics (pmc, pmd) with local observations; "
            "pass --checkpoint for other dynamics"
        )
    low, high = core.action_low[:, 0], core.action_high[:, 0]  # [N, 3] m/s^2

    def act(obs: Tensor) -> Tensor:
        accel = 6.0 * (obs[:, 0:3] - obs[:, 6:9])  # v* = p* − p near the target: P and D
        accel[:, 2] += 9.81  # hover thrust
        return (2.0 * (accel - low) / (high - low) - 1.0).clamp(-1.0, 1.0)

    return act


def checkpoint_policy(path: str, env_id: str, env_kw: dict[str, Any]) -> Policy:
    """The deterministic policy of a learner checkpoint (rebuilt on a one-world vector env)."""
    from diffaero_envs.learners import Learner

    learner = Learner.load(path, gym.make_vec(env_id, num_envs=1, **env_kw))
    policy = learner.policy.eval()

    def act(obs: Any) -> Tensor:
        return policy(obs)

    return act


def as_batch(obs: Any) -> Any:
    """A one-world numpy observation (array or dict of arrays) as a batch of one tensor."""
    if isinstance(obs, dict):
        return {k: as_batch(v) for k, v in obs.items()}
    return torch.as_tensor(np.asarray(obs, dtype=np.float32))[None]


def record_single(args: argparse.Namespace, env_kw: dict[str, Any]) -> None:
    """``args.episodes`` episodes of ``gym.make`` under ``gymnasium.wrappers.RecordVideo``."""
    env = gym.make(args.env, render_mode="rgb_array", max_episode_steps=args.max_steps, **env_kw)
    env = gym.wrappers.RecordVideo(
        env, args.out, episode_trigger=lambda _: True, name_prefix=args.name_prefix
    )
    policy = make_policy(args, env.unwrapped.core, env_kw)
    for episode in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + episode)
        done = False
        while not done:
            with torch.no_grad():
                action = policy(as_batch(obs))[0].numpy()
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    env.close()  # writes the last video


def record_vector(args: argparse.Namespace, env_kw: dict[str, Any]) -> None:
    """``gym.make_vec`` under ``gymnasium.wrappers.vector.RecordVideo``: world 0's episodes.

    The vector env resets finished worlds in the same step, so (as Gymnasium's wrapper warns)
    a video lacks its episode's last frame.
    """
    from gymnasium.wrappers.vector import RecordVideo

    venv = gym.make_vec(
        args.env,
        num_envs=args.num_envs,
        render_mode="rgb_array",
        max_episode_steps=args.max_steps,
        seed=args.seed,
        **env_kw,
    )
    venv.render_envs = args.num_envs  # draw every world (the default is the first 8)
    policy = make_policy(args, venv.core, env_kw)
    fps = round(1.0 / venv.core.dt)
    trigger = lambda episode: episode < args.episodes  # noqa: E731  (not the one started last)
    venv = RecordVideo(
        venv, args.out, episode_trigger=trigger, name_prefix=args.name_prefix, fps=fps
    )
    obs, _ = venv.reset(seed=args.seed)
    if len(venv.env.render()) != args.num_envs:
        raise SystemExit(f"{args.env} renders one world only; record it with --num-envs 1")
    finished = 0
    while finished < args.episodes:
        with torch.no_grad():
            obs, _, terminated, truncated, _ = venv.step(policy(obs))
        finished += int(terminated[0] or truncated[0])
    venv.close()


def make_policy(args: argparse.Namespace, core: Any, env_kw: dict[str, Any]) -> Policy:
    """The checkpoint's policy, or the scripted controller without ``--checkpoint``."""
    if args.checkpoint:
        return checkpoint_policy(args.checkpoint, args.env, env_kw)
    return scripted_policy(core)


def build_parser() -> argparse.ArgumentParser:
    """The command-line options."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="DiffAero/PositionControl-v0")
    p.add_argument("--dynamics", default="pmc", choices=["pmc", "pmd", "quad", "simple_quad"])
    p.add_argument("--checkpoint", default=None, help="a learner checkpoint (default: scripted)")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--max-steps", type=int, default=300, help="episode length cap (steps)")
    p.add_argument("--num-envs", type=int, default=1, help=">1: the vector env, tiled")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/video", help="folder of the mp4 files")
    p.add_argument("--name-prefix", default="diffaero")
    return p


def main(argv: Sequence[str] | None = None) -> list[Path]:
    """Record the videos; returns the mp4 files written."""
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)  # small batches: one thread is fastest
    env_kw = {"dynamics": args.dynamics}
    if args.num_envs > 1:
        record_vector(args, env_kw)
    else:
        record_single(args, env_kw)
    written = sorted(Path(args.out).glob(f"{args.name_prefix}-episode-*.mp4"))
    for path in written:
        print(f"wrote {path}")
    return written


if __name__ == "__main__":
    main()
