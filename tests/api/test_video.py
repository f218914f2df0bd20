"""Videos: examples/record_video.py (Gymnasium's RecordVideo, single and vector) and SB3's recorder.

The [video] extra is part of [test], so these tests fail (not skip) without MoviePy. MoviePy 2
drops the last frame of some clip lengths (floating-point frame times), so the episodes here are
sized where it writes every frame (11 frames at 30 fps).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import imageio_ffmpeg  # MoviePy's ffmpeg (the [video] extra, in [test]): no skip without it
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
ENV_ID = "DiffAero/PositionControl-v0"


def _example():
    path = ROOT / "examples" / "record_video.py"
    spec = importlib.util.spec_from_file_location("record_video", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _frames(path: Path) -> tuple[int, tuple[int, int]]:
    """Frame count and ``(width, height)`` of an mp4, decoding every frame."""
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    return sum(1 for _ in reader), tuple(meta["size"])


def test_scripted_episode_video_has_one_frame_per_step_and_the_reset(tmp_path: Path):
    written = _example().main(["--out", str(tmp_path / "video"), "--max-steps", "10"])
    assert [p.name for p in written] == ["diffaero-episode-0.mp4"]
    assert _frames(written[0]) == (11, (192, 144))  # reset + 10 steps, the chase camera


def test_checkpoint_policy_is_recorded(tmp_path: Path):
    from diffaero_envs.learners import BPTT

    ckpt = BPTT(gym.make_vec(ENV_ID, num_envs=1, dynamics="pmc")).save(tmp_path / "bptt.pt")
    out = tmp_path / "video"
    args = ["--checkpoint", str(ckpt), "--out", str(out), "--max-steps", "10"]
    written = _example().main(args)
    assert len(written) == 1 and _frames(written[0])[0] == 11


def test_vector_record_video_tiles_the_worlds(tmp_path: Path):
    out = str(tmp_path / "video")
    args = ["--num-envs", "2", "--episodes", "2", "--max-steps", "11", "--out", out]
    with pytest.warns(UserWarning, match="same-step"):  # Gymnasium: no last frame per episode
        written = _example().main(args)
    assert [p.name for p in written] == ["diffaero-episode-0.mp4", "diffaero-episode-1.mp4"]
    for path in written:  # reset + steps 1..10; step 11 already shows the next episode
        assert _frames(path) == (11, (2 * 192, 144))


def test_sb3_vec_video_recorder_writes_the_tiled_frames(tmp_path: Path):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import VecVideoRecorder

    from diffaero_envs.wrappers.sb3 import Sb3VecEnv

    vec = gym.make_vec(ENV_ID, num_envs=4, render_mode="rgb_array", dynamics="pmc", seed=0)
    out = tmp_path / "video"
    env = VecVideoRecorder(Sb3VecEnv(vec), str(out), lambda step: step == 0, video_length=10)
    env.reset()
    for _ in range(10):
        env.step(np.zeros((4, 3), dtype=np.float32))
    env.close()
    (path,) = out.glob("*.mp4")
    count, size = _frames(path)
    assert count == 11 and size == (2 * 192, 2 * 144)  # SB3 tiles 4 frames as 2 x 2
