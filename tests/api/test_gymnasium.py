"""Gymnasium conformance: ``check_env`` on the one-world view, ``check_vector_env`` on make_vec.

Also checks that :func:`diffaero_envs.testing.check_vector_env` rejects envs that break the
contract, so a passing check means something.
"""

from __future__ import annotations

import dataclasses
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import DYNAMICS, ENV_ID, make_vec
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, VectorEnv

from diffaero_envs.core.vector_env import DiffAeroVectorEnv
from diffaero_envs.testing import check_vector_env

SINGLE_VARIANTS = [{}, {"obs_frame": "world"}, {"last_action_in_obs": True}]


@pytest.mark.parametrize("variant", SINGLE_VARIANTS, ids=["default", "world", "last_action"])
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_check_env_without_warnings(dynamics, variant):
    env = gym.make(ENV_ID, dynamics=dynamics, **variant)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        obs, _ = env.reset(seed=3)
        assert env.observation_space.contains(obs)
    assert [str(w.message) for w in caught] == []
    env.close()


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_check_vector_env(dynamics):
    env = make_vec(dynamics, num_envs=8)
    check_vector_env(env, seed=0, steps=16)


@pytest.mark.parametrize(
    "variant",
    [
        {"max_episode_steps": 5},
        {"max_episode_steps": 5, "autoreset": False},
        {"obs_with_grad": True, "obs_frame": "world", "last_action_in_obs": True},
    ],
    ids=["short", "disabled", "obs_with_grad"],
)
def test_check_vector_env_variants(variant):
    env = make_vec("pmc", num_envs=6, **variant)
    check_vector_env(env, seed=1, steps=12)


def test_make_vec_returns_our_class_without_warnings():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make_vec(ENV_ID, num_envs=4, vectorization_mode="vector_entry_point")
        default = gym.make_vec(ENV_ID, num_envs=4)
    assert [str(w.message) for w in caught] == []
    for e in (env, default):
        assert isinstance(e, DiffAeroVectorEnv)
        assert isinstance(e, VectorEnv)
        assert e.num_envs == 4
        assert e.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
        assert e.spec.id == ENV_ID
        assert e.spec.kwargs["num_envs"] == 4
    obs, _ = env.reset(seed=0)
    assert isinstance(obs, torch.Tensor) and obs.shape == (4, env.single_observation_space.shape[0])


def test_disabled_autoreset_metadata():
    env = make_vec("pmc", num_envs=2, autoreset=False)
    assert env.metadata["autoreset_mode"] is AutoresetMode.DISABLED
    assert env.autoreset_mode is AutoresetMode.DISABLED


def test_make_with_num_envs_points_to_make_vec():
    with pytest.raises(ValueError, match="make_vec"):
        gym.make(ENV_ID, num_envs=4)
    with pytest.raises(ValueError, match="make_vec"):
        gym.make(ENV_ID, device="meta")


# ----------------------------------------------------------------------------------------------
# check_vector_env catches violations
# ----------------------------------------------------------------------------------------------
class _Broken(VectorEnv):
    """Delegates to a real env and breaks one part of the contract (``flaw``)."""

    def __init__(self, flaw: str, **kwargs):
        self.inner = make_vec("pmc", num_envs=4, max_episode_steps=5, **kwargs)
        self.flaw = flaw
        for name in ("num_envs", "device", "single_observation_space", "single_action_space"):
            setattr(self, name, getattr(self.inner, name))
        self.observation_space, self.action_space = (
            self.inner.observation_space,
            self.inner.action_space,
        )
        self.single_state_space, self.state_space = (
            self.inner.single_state_space,
            self.inner.state_space,
        )
        self.max_episode_steps = self.inner.max_episode_steps
        self.metadata = dict(self.inner.metadata)
        self.autoreset_mode = self.inner.autoreset_mode
        if flaw == "string_mode":
            self.metadata["autoreset_mode"] = "SameStep"
        self._buffer = None

    def reset(self, *, seed=None, options=None):
        obs, info = self.inner.reset(
            seed=None if self.flaw == "ignore_seed" else seed, options=options
        )
        if self.flaw == "reset_grad":
            obs = obs.clone().requires_grad_(True)
        return obs, info

    def detach(self):
        if self.flaw != "no_detach":
            self.inner.detach()

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.inner.step(actions)
        info = dict(info)
        if self.flaw == "reuse":
            if self._buffer is None:
                self._buffer = obs.clone()
            self._buffer.copy_(obs)
            obs = self._buffer
        elif self.flaw == "both":
            terminated = terminated | truncated
        elif self.flaw == "mask":
            info["_final_obs"] = torch.zeros_like(info["_final_obs"])
        elif self.flaw == "out_of_bounds":
            obs = obs.clone()
            obs[0, 0] = 1e6
        elif self.flaw == "stale_obs":  # returns the terminal obs instead of the new episode's
            obs = info["final_obs"].detach()
        elif self.flaw == "obs_grad":
            obs = self.inner.get_obs(with_grad=True)
        elif self.flaw == "reward_shape":
            reward = reward[:, None]
        elif self.flaw == "float_flags":
            truncated = truncated.float()
        elif self.flaw == "length":
            stats = info["episode_stats"]
            info["episode_stats"] = dict(stats, length=stats["length"] + 1)
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize(
    ("flaw", "message"),
    [
        ("string_mode", "AutoresetMode"),
        ("reuse", "shares its storage"),
        ("both", "both terminated and truncated"),
        ("mask", "_final_obs"),
        ("out_of_bounds", "outside its space"),
        ("stale_obs", "returned obs equals final_obs"),
        ("obs_grad", "requires_grad"),
        ("reset_grad", "reset\\(\\) obs requires grad"),
        ("reward_shape", "reward has shape"),
        ("float_flags", "truncated has dtype"),
        ("length", "episode length"),
        ("ignore_seed", "different trajectories"),
        ("no_detach", "after env.detach"),
    ],
)
def test_checker_catches_violations(flaw, message):
    with pytest.raises(AssertionError, match=message):
        check_vector_env(_Broken(flaw), seed=0, steps=8)


def test_checker_catches_masked_reset_of_all_rows():
    class AllRows(_Broken):
        def reset(self, *, seed=None, options=None):
            return self.inner.reset(seed=seed)  # ignores reset_mask

    with pytest.raises(AssertionError, match="outside the mask"):
        check_vector_env(AllRows("none", autoreset=False), seed=0, steps=8)


def test_checker_rejects_bad_steps_argument():
    with pytest.raises(ValueError, match="steps"):
        check_vector_env(make_vec("pmc", num_envs=2), steps=1)


def test_check_vector_env_float64():
    check_vector_env(make_vec("pmc", num_envs=4, dtype="float64"), steps=4)


@pytest.mark.parametrize(
    ("env_id", "kw"),
    [(ENV_ID, {"dynamics": d}) for d in DYNAMICS]
    + [("DiffAero/ObstacleAvoidance-v0", {}), ("DiffAero/RacingDepth-v0", {})],
    ids=DYNAMICS + ["oa", "racing_depth"],
)
def test_one_world_view_equals_the_batched_env(env_id, kw):
    """``gym.make`` is the one-env batched env with numpy at the boundary (DESIGN.md section 4):
    same seed and actions give the same observations, rewards and flags (float32 numpy)."""
    import numpy as np

    one = gym.make(env_id, max_episode_steps=12, **kw)
    vec = gym.make_vec(env_id, num_envs=1, vectorization_mode="vector_entry_point",
                       max_episode_steps=12, **kw)  # fmt: skip
    o1, _ = one.reset(seed=3)
    ov, _ = vec.reset(seed=3)
    rng = np.random.default_rng(0)

    def leaves(obs):
        return obs.values() if isinstance(obs, dict) else [obs]

    for t in range(16):  # across the time limit: the one-world view does not autoreset
        for x, y in zip(leaves(o1), leaves(ov), strict=True):
            assert isinstance(x, np.ndarray) and x.dtype == np.float32
            np.testing.assert_array_equal(x, y[0].numpy())
        a = rng.uniform(-1, 1, one.action_space.shape).astype(np.float32)
        o1, r1, te1, tr1, _ = one.step(a)
        ov, rv, tev, trv, info = vec.step(torch.as_tensor(a)[None])
        assert isinstance(r1, float) and r1 == rv[0].item()
        assert (te1, tr1) == (bool(tev[0]), bool(trv[0]))
        if te1 or tr1:
            assert t == 11 or te1  # the time limit of 12 steps
            for x, y in zip(leaves(o1), leaves(info["final_obs"]), strict=True):
                np.testing.assert_array_equal(x, y[0].detach().numpy())
            o1, _ = one.reset(seed=4)
            ov, _ = vec.reset(seed=4)


def test_to_numpy_vector_env_returns_numpy_equal_to_the_torch_env():
    """``make_vec(..., to_numpy=True)``: numpy in and out, the same values as the torch env."""
    kw = dict(num_envs=3, seed=4, dynamics="pmc", randomize=False)
    np_env = gym.make_vec("DiffAero/PositionControl-v0", to_numpy=True, **kw)
    torch_env = gym.make_vec("DiffAero/PositionControl-v0", **kw)
    obs_np, info_np = np_env.reset(seed=4)
    obs_t, _ = torch_env.reset(seed=4)
    assert isinstance(obs_np, np.ndarray) and isinstance(info_np["state"], np.ndarray)
    np.testing.assert_array_equal(obs_np, obs_t.numpy())
    assert np_env.observation_space.contains(obs_np)
    action = np.random.default_rng(0).uniform(-1, 1, (3, 3)).astype(np.float32)
    out_np = np_env.step(action)
    out_t = torch_env.step(torch.as_tensor(action))
    for got, want in zip(out_np[:4], out_t[:4], strict=True):
        assert isinstance(got, np.ndarray)
        np.testing.assert_array_equal(got, want.detach().numpy())
    assert isinstance(out_np[4]["diff_reward"], np.ndarray)
    assert isinstance(out_np[4]["episode_stats"]["return"], np.ndarray)
    with pytest.raises(TypeError, match="to_numpy"):
        gym.make_vec("DiffAero/PositionControl-v0", num_envs=1, to_numpy="yes")


def _red_pixels(frame: np.ndarray) -> int:
    r, g, b = (frame[..., k].astype(int) for k in range(3))
    return int(((r > 150) & (g < 80) & (b < 80)).sum())


def test_position_control_rgb_array_frames():
    """The chase camera shows the drone (red) over the box floor, per world, and follows it."""
    env = gym.make(ENV_ID, render_mode="rgb_array", dynamics="pmc")
    assert env.metadata["render_modes"] == ["rgb_array"]
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (144, 192, 3) and first.dtype == np.uint8
    assert _red_pixels(first) > 0 and first.std() > 10  # the drone above a checkered floor
    for _ in range(20):
        env.step(np.zeros(3, dtype=np.float32))
    assert not np.array_equal(env.render(), first)  # the drone moved, the camera follows
    venv = gym.make_vec(ENV_ID, num_envs=3, render_mode="rgb_array")
    venv.reset(seed=1)
    frames = venv.render()
    assert len(frames) == 3 and not np.array_equal(frames[0], frames[1])
    with pytest.raises(ValueError, match="render_mode"):
        gym.make(ENV_ID, render_mode="human")


def _blue_pixels(frame: np.ndarray) -> int:
    r, g, b = (frame[..., k].astype(int) for k in range(3))
    return int(((b > 150) & (r < 90) & (g < 120)).sum())


@pytest.mark.parametrize(
    "env_id", ["DiffAero/MultiAgentPositionControl-v0", "DiffAero/MultiAgentObstacleAvoidance-v0"]
)
def test_multi_agent_rgb_array_frames_show_the_teammates(env_id):
    """The chase camera follows agent 0 (red); its teammates are blue spheres."""
    from diffaero_envs import parallel_env

    venv = gym.make_vec(env_id, num_envs=2, n_agents=4, render_mode="rgb_array")
    venv.reset(seed=0)
    core = venv.unwrapped.core
    near = core.state.position.clone()
    offsets = torch.tensor([[0.6, 0.0, 0.0], [0.0, 0.6, 0.0], [0.0, 0.0, 0.6]])
    near[:, 1:] = near[:, :1] + offsets  # teammates beside agent 0, which the camera follows
    core.state = dataclasses.replace(core.state, position=near)
    frames = venv.render()
    assert len(frames) == 2 and all(f.shape == (144, 192, 3) for f in frames)
    far = near.clone()
    far[:, 1:] += 1e3  # teammates far out of sight: no blue left
    with_mates = frames[0]
    core.state = dataclasses.replace(core.state, position=far)
    without = venv.render()[0]
    assert _red_pixels(with_mates) > 0 and _blue_pixels(with_mates) > _blue_pixels(without)
    pz = parallel_env(env_id, n_agents=3, render_mode="rgb_array")
    pz.reset(seed=0)
    frame = pz.render()
    assert frame.shape == (144, 192, 3) and frame.dtype == np.uint8
    assert pz.metadata["render_modes"] == ["rgb_array"]
    assert parallel_env(env_id, n_agents=3).render() is None
    with pytest.raises(ValueError, match="render_mode"):
        parallel_env(env_id, n_agents=3, render_mode="human")
