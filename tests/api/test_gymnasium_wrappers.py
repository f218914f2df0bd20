"""Gymnasium's own vector wrappers over ``gym.make_vec(..., autoreset_mode=NEXT_STEP)``.

One cheap case per wrapper (3 envs, 12 steps of 8-step episodes, so episodes end and restart):
on the numpy env (``to_numpy=True``) and, for torch values, with Gymnasium's array-API bridge
``NumpyToTorch`` on top (Gymnasium's vector wrappers compute in numpy). No warning may come
from a reset or a step. The autoreset-mode keyword, the NEXT_STEP semantics and the episode
statistics key (``episode_stats``, no clash with ``RecordEpisodeStatistics``) are tested here
too.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers import vector as vw

import diffaero_envs  # noqa: F401  (registers the ids)
from diffaero_envs.testing import check_vector_env

ENV_ID = "DiffAero/PositionControl-v0"
N, STEPS = 3, 12
# Small box and a long control period: random actions end episodes (both ways) within 8 steps.
SHORT = {"half_size": 0.6, "dt": 0.1, "max_episode_steps": 8, "dynamics": "pmc", "seed": 3}
NEXT = AutoresetMode.NEXT_STEP


def make(mode: AutoresetMode | str = NEXT, to_numpy: bool = True, **kwargs: Any) -> Any:
    """The short-episode PositionControl vector env."""
    return gym.make_vec(
        ENV_ID, num_envs=N, autoreset_mode=mode, to_numpy=to_numpy, **{**SHORT, **kwargs}
    )


def _f32(value: float) -> np.ndarray:
    return np.full(3, value, dtype=np.float32)  # float32 bounds: no precision warning


# name -> (wrap, check of the wrapped env after the steps)
WRAPPERS: dict[str, Callable[[Any], Any]] = {
    "NormalizeObservation": lambda env: vw.NormalizeObservation(env),
    "NormalizeReward": lambda env: vw.NormalizeReward(env),
    "TransformObservation": lambda env: vw.TransformObservation(
        env, lambda obs: 2.0 * obs, env.observation_space
    ),
    "FlattenObservation": lambda env: vw.FlattenObservation(env),
    "DtypeObservation": lambda env: vw.DtypeObservation(env, np.float64),
    "RecordEpisodeStatistics": lambda env: vw.RecordEpisodeStatistics(env),
    "ClipAction": lambda env: vw.ClipAction(env),
    "RescaleAction": lambda env: vw.RescaleAction(env, _f32(0.0), _f32(1.0)),
    "ClipReward": lambda env: vw.ClipReward(env, -0.5, 0.5),
    "DictInfoToList": lambda env: vw.DictInfoToList(env),
}


def _wrap(name: str, env: Any) -> Any:
    # Gymnasium's Box compares float32 bounds with float64's range when building the float64
    # space (a numpy overflow warning inside Gymnasium, at construction only).
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "overflow encountered in cast", RuntimeWarning)
        return WRAPPERS[name](env)


def _rollout(env: Any, torch_actions: bool) -> list[tuple]:
    """Reset and STEPS random steps (actions beyond [-1, 1] too), every warning an error."""
    gen = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    low = np.where(np.isfinite(low), low, -2.0)
    high = np.where(np.isfinite(high), high, 2.0)
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out.append(env.reset(seed=0))
        for _ in range(STEPS):
            action = gen.uniform(low, high).astype(np.float32)
            out.append(env.step(torch.as_tensor(action) if torch_actions else action))
    return out


def _find(env: Any, cls: type) -> Any:
    """The wrapper of type ``cls`` in the stack of ``env``."""
    while not isinstance(env, cls):
        env = env.env
    return env


def _check(name: str, env: Any, steps: list[tuple], xp: Any) -> None:
    """What each wrapper is for, on its outputs (``xp``: the array type of the values)."""
    obs, reward, terminated, truncated, info = steps[-1]
    assert isinstance(obs, xp) and isinstance(reward, xp)
    done = np.concatenate([np.asarray(s[2]) | np.asarray(s[3]) for s in steps[1:]])
    assert done.any(), "the rollout must end episodes"
    if name == "FlattenObservation":
        assert tuple(obs.shape) == (N, 9)
    elif name == "DtypeObservation":
        assert str(obs.dtype).endswith("float64")
    elif name == "NormalizeObservation":
        assert _find(env, vw.NormalizeObservation).obs_rms.count > STEPS * N
    elif name == "ClipReward":
        assert float(abs(reward).max()) <= 0.5
    elif name == "RescaleAction":
        assert np.all(env.action_space.low == 0.0) and np.all(env.action_space.high == 1.0)
    elif name == "DictInfoToList":
        assert isinstance(info, list) and len(info) == N and all(isinstance(i, dict) for i in info)
    elif name == "RecordEpisodeStatistics":
        # Gymnasium's counts agree with the env's own statistics: NEXT_STEP done right
        ended = [s[4] for s in steps[1:] if "episode" in s[4]]
        assert ended
        for item in ended:
            mask = np.asarray(item["_episode"])
            ours = item["episode_stats"]
            np.testing.assert_array_equal(
                np.asarray(item["episode"]["l"])[mask], np.asarray(ours["length"])[mask]
            )
            np.testing.assert_allclose(
                np.asarray(item["episode"]["r"])[mask], np.asarray(ours["return"])[mask], rtol=1e-5
            )


@pytest.mark.parametrize("name", list(WRAPPERS))
def test_wrapper_on_numpy_next_step_env(name: str) -> None:
    env = _wrap(name, make(to_numpy=True))
    _check(name, env, _rollout(env, torch_actions=False), np.ndarray)


@pytest.mark.parametrize("name", [n for n in WRAPPERS if n != "DictInfoToList"])
def test_wrapper_with_torch_values_through_numpy_to_torch(name: str) -> None:
    # DictInfoToList is left out: its per-env info list is for numpy consumers (SB3 style).
    env = vw.NumpyToTorch(_wrap(name, make(to_numpy=True)))
    _check(name, env, _rollout(env, torch_actions=True), torch.Tensor)


def test_transform_observation_with_a_torch_function_on_the_torch_env() -> None:
    env = make(to_numpy=False)
    wrapped = vw.TransformObservation(env, lambda obs: obs.clamp(-1.0, 1.0), env.observation_space)
    steps = _rollout(wrapped, torch_actions=True)
    assert all(float(s[0].abs().max()) <= 1.0 for s in steps)


@pytest.mark.parametrize("name", ["NormalizeObservation", "FlattenObservation"])
def test_stateful_observation_wrappers_need_next_step(name: str) -> None:
    # why NEXT_STEP exists: these refuse same-step autoreset (their final_obs is not transformed)
    with pytest.raises(ValueError, match="NEXT_STEP"):
        _wrap(name, make(AutoresetMode.SAME_STEP))


def test_record_episode_statistics_does_not_clash_with_same_step() -> None:
    env = vw.RecordEpisodeStatistics(make(AutoresetMode.SAME_STEP))
    env.reset(seed=0)
    ended = 0
    for _ in range(STEPS):
        *_, info = env.step(env.action_space.sample())
        if "episode" in info:  # Gymnasium's statistics beside the env's own
            ended += 1
            np.testing.assert_array_equal(info["_episode"], info["_episode_stats"])
            np.testing.assert_array_equal(
                info["episode"]["l"][info["_episode"]],
                info["episode_stats"]["length"][info["_episode"]],
            )
    assert ended


def test_record_video_keeps_the_last_frame_with_next_step(tmp_path: Path) -> None:
    pytest.importorskip("moviepy")
    env = make(to_numpy=False, render_mode="rgb_array")
    assert env.metadata["render_fps"] == 10  # dt = 0.1 s; RecordVideo's default fps
    folder = tmp_path / "video"
    video = vw.RecordVideo(env, str(folder), episode_trigger=lambda e: e == 0)
    video.reset(seed=0)
    steps, done = 0, False
    while not done and steps < STEPS:
        _, _, terminated, truncated, _ = video.step(torch.zeros(N, 3))
        steps, done = steps + 1, bool(terminated[0] or truncated[0])
    # world 0's episode: the reset frame and one per step, its terminal frame included
    assert done and len(video.recorded_frames) == 1 + steps
    video.step(torch.zeros(N, 3))  # the restart ends the episode's video
    assert [p.suffix for p in folder.iterdir()] == [".mp4"]
    video.close()


# -- the autoreset modes --------------------------------------------------------------------------
def test_autoreset_mode_keyword_names_and_conflicts() -> None:
    for name in ("NEXT_STEP", "next_step", "NextStep", NEXT):
        assert make(name).metadata["autoreset_mode"] is NEXT
    assert make(to_numpy=False, mode=None).autoreset_mode is AutoresetMode.SAME_STEP
    off = gym.make_vec(ENV_ID, num_envs=2, autoreset=False)
    assert off.metadata["autoreset_mode"] is AutoresetMode.DISABLED
    with pytest.raises(ValueError, match="autoreset_mode must be one of"):
        make("sometimes")
    with pytest.raises(ValueError, match="contradicts"):
        make(NEXT, autoreset=True)
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        make(frameskip=2)
    spec = make(NEXT).spec  # the mode as its name: the spec serializes and rebuilds the mode
    again = gym.make_vec(gym.envs.registration.EnvSpec.from_json(spec.to_json()))
    assert again.autoreset_mode is NEXT


@pytest.mark.parametrize("multi_agent", [False, True], ids=["single", "multi_agent"])
def test_next_step_passes_the_vector_checker(multi_agent: bool) -> None:
    if multi_agent:
        env = gym.make_vec(
            "DiffAero/MultiAgentPositionControl-v0",
            num_envs=N,
            n_agents=2,
            autoreset_mode=NEXT,
            **{**SHORT, "half_size": 2.0},
        )
    else:
        env = make(to_numpy=False)
    check_vector_env(env, steps=24)


def test_next_step_semantics_match_a_manual_reset_of_a_disabled_env() -> None:
    nxt, off = make(to_numpy=False), make(AutoresetMode.DISABLED, to_numpy=False)
    obs_n, _ = nxt.reset(seed=1)
    obs_d, _ = off.reset(seed=1)
    gen = torch.Generator().manual_seed(0)
    pending = torch.zeros(N, dtype=torch.bool)
    restarted = False
    for _ in range(STEPS):
        action = 2.0 * torch.rand(N, 3, generator=gen) - 1.0
        obs_n, rew_n, term_n, trunc_n, info_n = nxt.step(action)
        obs_d, rew_d, term_d, trunc_d, _ = off.step(action)
        if pending.any():  # what NEXT_STEP does with the rows that finished last step
            restarted = True
            first, _ = off.reset(options={"reset_mask": pending})
            obs_d = torch.where(pending[:, None], first, obs_d)
            rew_d = rew_d.masked_fill(pending, 0.0)
            term_d, trunc_d = term_d & ~pending, trunc_d & ~pending
        torch.testing.assert_close(obs_n, obs_d)
        torch.testing.assert_close(rew_n, rew_d)
        assert torch.equal(term_n, term_d) and torch.equal(trunc_n, trunc_d)
        assert torch.equal(info_n["reset_mask"], pending)
        assert "final_obs" not in info_n  # the terminal obs is the returned one
        assert not bool(info_n["_episode_stats"][pending].any())
        pending = term_d | trunc_d
    assert restarted


def test_next_step_keeps_the_differentiable_reward() -> None:
    env = make(to_numpy=False)
    env.reset(seed=0)
    action = torch.zeros(N, 3, requires_grad=True)
    _, _, _, _, info = env.step(action)
    info["diff_reward"].sum().backward()
    assert action.grad is not None and bool(action.grad.abs().sum() > 0)
