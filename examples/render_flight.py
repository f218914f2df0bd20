"""Render a scripted obstacle-avoidance flight to a GIF: chase camera and the drone's depth image.

A simple scripted controller flies a point-mass drone toward its target and steers away from
the closest returns of its depth camera; every frame shows the chase camera
(``render_mode="rgb_array"``) beside the observation the policy would see.

    python examples/render_flight.py                    # writes runs/render_flight.gif
    python examples/render_flight.py --env DiffAero/ObstacleAvoidanceRoom-v0 --steps 150
    python examples/render_flight.py --sensor lidar --out /tmp/lidar.gif

Needs Pillow (``pip install "diffaero_envs[plot]"``) to write the GIF.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import diffaero_envs  # noqa: F401  (registers the ids)
from diffaero_envs.render.images import depth_to_rgb, lidar_to_rgb, side_by_side


def scripted_action(env: gym.Env, obs: dict[str, np.ndarray]) -> np.ndarray:
    """Track the target velocity, pushed sideways away from the nearest depth returns."""
    state = obs["state"]  # [target_vel (local), z_B, v (local)]
    accel = 2.0 * (state[:3] - state[6:9])
    image = obs["perception"][0]
    if image.shape[0] > 1 and image.shape[1] > 1:  # a camera-like image: dodge the near side
        width = image.shape[1]
        left, right = image[:, : width // 2].max(), image[:, width // 2 :].max()
        accel[1] += 6.0 * (right - left)  # +y is left: move away from the closer half
    accel[2] += 9.81
    core = env.unwrapped.core
    low, high = core.action_low[0, 0].numpy(), core.action_high[0, 0].numpy()
    return np.clip(2.0 * (accel - low) / (high - low) - 1.0, -1.0, 1.0).astype(np.float32)


def perception_frame(obs: dict[str, np.ndarray], sensor: str, height: int) -> np.ndarray:
    """The observation as an image of about ``height`` pixels."""
    image = obs["perception"][0]
    if sensor == "lidar":
        return lidar_to_rgb(image, size=height)
    return depth_to_rgb(image, scale=max(1, height // image.shape[0]))


def fly(env_id: str, sensor: str, steps: int, seed: int) -> list[np.ndarray]:
    """Frames of one scripted flight (a new episode starts after a crash or a timeout)."""
    env = gym.make(env_id, sensor=sensor, render_mode="rgb_array", v_max_range=(2.0, 3.0))
    obs, _ = env.reset(seed=seed)
    frames = []
    for _ in range(steps):
        chase = env.render()
        frames.append(side_by_side(chase, perception_frame(obs, sensor, chase.shape[0])))
        obs, _, terminated, truncated, _ = env.step(scripted_action(env, obs))
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return frames


def write_gif(frames: list[np.ndarray], path: Path, fps: int) -> None:
    """Write an animated GIF with Pillow."""
    try:
        from PIL import Image
    except ImportError as err:  # pragma: no cover - Pillow is in the "plot" extra
        raise SystemExit('writing a GIF needs Pillow: pip install "diffaero_envs[plot]"') from err
    images = [Image.fromarray(f) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=1000 // fps, loop=0)


def main(argv: Sequence[str] | None = None) -> Path:
    """Fly, render and write the GIF; returns its path."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--env", default="DiffAero/ObstacleAvoidance-v0")
    parser.add_argument("--sensor", default="camera", choices=["camera", "lidar"])
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--fps", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/render_flight.gif")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # one world: tiny tensors
    frames = fly(args.env, args.sensor, args.steps, args.seed)
    out = Path(args.out)
    write_gif(frames, out, args.fps)
    print(f"wrote {out} ({len(frames)} frames)")
    return out


if __name__ == "__main__":
    main()
