"""Racing through the public interfaces: ``check_env``, ``check_vector_env``, a scripted lap.

The scripted controller flies toward the centre of each next gate; completing a full lap from
every start gate shows that the course is flyable and that passes and target switches work.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import DYNAMICS
from gymnasium.utils.env_checker import check_env

from diffaero_envs.core.vector_env import DiffAeroVectorEnv
from diffaero_envs.testing import check_vector_env
from diffaero_envs.testing.racing import gate_controller

ENV_ID = "DiffAero/Racing-v0"


def make_vec(dynamics: str, num_envs: int = 8, **kwargs):
    return gym.make_vec(
        ENV_ID,
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        dynamics=dynamics,
        **kwargs,
    )


@pytest.mark.parametrize(
    "variant", [{}, {"last_action_in_obs": True}, {"random_course": True}], ids=str
)
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_check_env_without_warnings(dynamics, variant):
    env = gym.make(ENV_ID, dynamics=dynamics, **variant)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        obs, _ = env.reset(seed=3)
        extra = env.unwrapped.core.action_dim if variant.get("last_action_in_obs") else 0
        assert obs.shape == (13 + extra,) and env.observation_space.contains(obs)
    assert [str(w.message) for w in caught] == []
    env.close()


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_check_vector_env(dynamics):
    env = make_vec(dynamics)
    assert isinstance(env, DiffAeroVectorEnv) and env.spec.id == ENV_ID
    assert env.single_observation_space.shape == (13,)
    assert env.single_state_space.shape == (34,)
    check_vector_env(env, seed=0, steps=16)


def test_check_vector_env_random_course_float64():
    check_vector_env(make_vec("pmc", num_envs=6, random_course=True, dtype="float64"), steps=12)


def test_random_actions_stay_inside_the_spaces():
    env = make_vec("simple_quad", num_envs=64)
    obs, info = env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    for _ in range(60):
        action = 2 * torch.rand(env.action_space.shape, generator=gen) - 1
        obs, _, _, _, info = env.step(action)
        assert env.observation_space.contains(obs.numpy())
        assert env.state_space.contains(info["state"].numpy())


# ----------------------------------------------------------------------------------------------
# a scripted controller flies laps
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("dynamics", "options"),
    [
        ("pmc", {"point_mass": {"action_frame": "world"}}),
        ("pmd", {"point_mass": {"action_frame": "world"}}),
        ("simple_quad", {}),
        # The default quad's rate loop (K = 1/s) is too slow for this simple cascade.
        ("quad", {"dynamics_preset": "crazyflie2"}),
    ],
)
def test_scripted_controller_completes_a_lap(dynamics, options):
    env = make_vec(dynamics, num_envs=8, randomize=False, **options)
    env.reset(seed=0)
    core = env.core
    start = core.task_state.target[:, 0].clone()
    assert len(set(start.tolist())) >= 4  # laps from several start gates
    target_changes = 0
    with torch.no_grad():
        for _ in range(900):
            before = core.task_state.target.clone()
            obs, _, terminated, truncated, info = env.step(gate_controller(core))
            assert not (terminated | truncated).any(), "no gate collision, no leaving the arena"
            changed = core.task_state.target != before
            target_changes += int(changed.sum())
            # The target only ever advances by one gate, and the observation follows it.
            assert torch.all(~changed | (core.task_state.target == (before + 1) % 8))
            if (core.task_state.lap_time > 0).all():
                break
    ts = core.task_state
    assert torch.all(ts.n_passed[:, 0] >= 8) and torch.all(ts.lap_time > 0)
    assert target_changes == int(ts.n_passed.sum())
    assert torch.equal(ts.target[:, 0], (start + ts.n_passed[:, 0]) % 8)
    assert torch.all(ts.lap_time < 20.0)


def test_episode_statistics_report_gates_and_lap_time():
    kw = {"randomize": False, "point_mass": {"action_frame": "world"}, "max_episode_steps": 400}
    env = make_vec("pmc", num_envs=4, autoreset=False, **kw)
    env.reset(seed=0)
    with torch.no_grad():
        for _ in range(400):
            _, _, terminated, truncated, info = env.step(gate_controller(env.core))
            if (terminated | truncated).any():
                break
    episode, ts = info["episode_stats"], env.core.task_state
    keys = {"return", "length", "success", "n_passed_gates", "laps", "lap_time", "best_lap_time"}
    assert set(episode) == keys
    assert torch.all(info["_episode_stats"]) and torch.all(episode["length"] == 400)
    assert torch.all(episode["success"])  # at least one lap, no collision
    assert torch.equal(episode["n_passed_gates"], ts.n_passed[:, 0])
    assert torch.equal(episode["laps"], ts.n_passed[:, 0] // 8)
    assert torch.equal(episode["lap_time"], ts.lap_time)
    assert torch.equal(episode["best_lap_time"], ts.best_lap)
    assert torch.all(ts.n_passed >= 8) and torch.all(ts.lap_time > 0)
    # lap_time is the time of the 8th pass: a multiple of dt within the episode; the best lap
    # is no longer than the first (the first also includes the climb from the hover start).
    steps = ts.lap_time * 30
    assert torch.allclose(steps, steps.round(), atol=1e-3) and torch.all(steps < 400)
    assert torch.all((ts.best_lap > 0) & (ts.best_lap <= ts.lap_time))
    env.reset(options={"reset_mask": torch.tensor([True, False, True, False])})
    ts = env.core.task_state
    assert ts.n_passed[:, 0].tolist()[::2] == [0, 0] and ts.lap_time[::2].tolist() == [0, 0]
    assert torch.all(ts.n_passed[1::2] >= 8)


# ----------------------------------------------------------------------------------------------
# render_mode="rgb_array"
# ----------------------------------------------------------------------------------------------
def _pixel(bound: float, size: int, x: float, y: float) -> tuple[int, int]:
    """(row, column) of the world point (x, y) in a square top view of half width ``bound``."""
    return round((0.5 - y / (2 * bound)) * (size - 1)), round((0.5 + x / (2 * bound)) * (size - 1))


def test_rgb_array_frames_show_gates_target_and_path():
    env = gym.make(ENV_ID, render_mode="rgb_array", dynamics="pmc",
                   point_mass={"action_frame": "world"})  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    assert env.metadata["render_modes"] == ["rgb_array"] and env.metadata["render_fps"] == 30
    core = env.unwrapped.core
    # Gates 1 and 5 share the figure-eight's centre and the later one is drawn over the
    # earlier: start at a gate of its own.
    seed = next(s for s in range(20) if env.reset(seed=s) and core.task_state.target[0, 0] % 4 != 1)
    frame = env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    target = int(core.task_state.target[0, 0])
    gx, gy = core.task.course_table(core.task_state, 0)[target, :2].tolist()
    assert tuple(frame[_pixel(5.0, 400, gx, gy)]) == (245, 140, 20)  # the target gate, orange
    x, y = core.state.position[0, 0, :2].tolist()
    assert tuple(frame[_pixel(5.0, 400, x, y)]) == (220, 30, 30)  # the drone, red
    with torch.no_grad():
        for _ in range(30):
            env.step(gate_controller(core)[0].numpy())
    later = env.render()
    assert tuple(later[_pixel(5.0, 400, x, y)]) == (70, 70, 70)  # the path from the start
    assert len(env.unwrapped._renderer.path) == 31
    env.reset(seed=seed + 1)
    assert len(env.unwrapped._renderer.path) == 1  # a new episode starts a new path


def test_render_mode_errors_name_the_supported_modes():
    with pytest.raises(ValueError, match="one of \\['rgb_array'\\]"):
        gym.make(ENV_ID, render_mode="human")
    with pytest.raises(ValueError, match="one of \\['rgb_array'\\]"):
        gym.make("DiffAero/PositionControl-v0", render_mode="human")
    assert gym.make(ENV_ID).unwrapped.render() is None


# ----------------------------------------------------------------------------------------------
# the depth variant
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_depth_variant_conforms(dynamics):
    # The default ("ragged") ray caster for pmc; the static-shape one (faster at tiny batches).
    strategy = {"camera": {"strategy": "auto" if dynamics == "pmc" else "dense"}}
    env = gym.make("DiffAero/RacingDepth-v0", dynamics=dynamics, **strategy)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        obs, _ = env.reset(seed=3)
        assert env.observation_space.contains(obs) and obs["perception"].shape == (1, 9, 16)
    assert [str(w.message) for w in caught] == []
    venv = gym.make_vec(
        "DiffAero/RacingDepth-v0",
        num_envs=4,
        vectorization_mode="vector_entry_point",
        dynamics=dynamics,
        random_course=dynamics == "pmd",
        **strategy,
    )
    check_vector_env(venv, seed=0, steps=8)


def test_depth_variant_with_obs_with_grad_conforms():
    venv = gym.make_vec(
        "DiffAero/RacingDepth-v0", num_envs=4, vectorization_mode="vector_entry_point",
        obs_with_grad=True, max_episode_steps=5,
    )  # fmt: skip
    check_vector_env(venv, seed=0, steps=8)


def test_a_scripted_lap_succeeds_and_a_hover_does_not():
    """Success is a completed lap (SPEC.md 7.4); ``finish_laps=1`` ends the episode there."""
    kw = {"randomize": False, "point_mass": {"action_frame": "world"}}
    env = make_vec("pmc", num_envs=4, finish_laps=1, **kw)
    env.reset(seed=0)
    first: dict[int, dict] = {}  # env -> statistics of its first episode
    with torch.no_grad():
        for _ in range(900):
            _, _, terminated, truncated, info = env.step(gate_controller(env.core))
            for i in torch.nonzero(terminated | truncated).flatten().tolist():
                ep = info["episode_stats"]
                first.setdefault(i, {k: v[i].item() for k, v in ep.items()} | {
                    "terminated": bool(terminated[i])
                })  # fmt: skip
            if len(first) == 4:
                break
    assert len(first) == 4
    for ep in first.values():
        assert not ep["terminated"] and ep["success"]
        assert ep["laps"] == 1 and ep["n_passed_gates"] == 8
        # The episode ends on the lap's last pass: its length is the lap time.
        assert ep["lap_time"] == pytest.approx(ep["length"] / 30, rel=1e-5)
    # A hover (speed 0 toward the gate) reaches the time limit without a lap: no success.
    env = make_vec("pmc", num_envs=4, max_episode_steps=45, autoreset=False, **kw)
    env.reset(seed=0)
    with torch.no_grad():
        for _ in range(45):
            _, _, terminated, truncated, info = env.step(gate_controller(env.core, speed=0.0))
    episode = info["episode_stats"]
    assert torch.all(truncated) and not terminated.any()
    assert not episode["success"].any() and torch.all(episode["laps"] == 0)
