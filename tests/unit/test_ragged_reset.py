"""Eager autoreset builds only the finished rows (SPEC.md 2.2): the result must be what a full
rebuild gives.

After every step the returned observation and privileged state must equal a fresh observation
of the env's merged state (``get_obs`` / ``get_state``), the rows that did not finish must keep
the pre-reset observation (``final_obs``) and every state, parameter and task-state row outside
the reset must be untouched. Runs every task family, with randomized parameters, dict
observations and the agent axis.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import pytest
import torch
from tolerances import assert_close_across_paths

import diffaero_envs  # noqa: F401
from diffaero_envs.dynamics.base import tree_map

CASES = {
    "pc_pmc": ("DiffAero/PositionControl-v0", {"dynamics": "pmc"}),
    "pc_quad_last_action": (
        "DiffAero/PositionControl-v0",
        {"dynamics": "quad", "last_action_in_obs": True},
    ),
    "ma_pc_pmd": ("DiffAero/MultiAgentPositionControl-v0", {"dynamics": "pmd", "n_agents": 3}),
    "oa_camera": (
        "DiffAero/ObstacleAvoidance-v0",
        {"dynamics": "simple_quad", "camera": {"height": 6, "width": 8}},
    ),
    "ma_oa_lidar": (
        "DiffAero/MultiAgentObstacleAvoidance-v0",
        {"dynamics": "pmc", "sensor": "lidar", "n_agents": 2},
    ),
    "racing": ("DiffAero/Racing-v0", {"dynamics": "pmc"}),
    "racing_random_course": ("DiffAero/Racing-v0", {"dynamics": "pmd", "random_course": True}),
    "racing_depth": ("DiffAero/RacingDepth-v0", {"dynamics": "pmc"}),
    "oa_room_imu": ("DiffAero/ObstacleAvoidanceRoom-v0", {"sensor": "relpos", "imu_in_obs": True}),
    "ma_oa_camera": (
        "DiffAero/MultiAgentObstacleAvoidance-v0",
        {"n_agents": 2, "camera": {"height": 4, "width": 6}},
    ),
}


def _leaves(tree) -> list[torch.Tensor]:
    out: list[torch.Tensor] = []
    tree_map(lambda x: out.append(x) or x, tree)
    return out


def _map_obs(fn, *obs):
    if isinstance(obs[0], dict):
        return {k: fn(*(o[k] for o in obs)) for k in obs[0]}
    return fn(*obs)


def _assert_rows_equal(a: torch.Tensor, b: torch.Tensor, rows: torch.Tensor) -> None:
    assert torch.equal(a[rows], b[rows])


@pytest.mark.parametrize("case", list(CASES))
def test_autoreset_of_some_rows_equals_a_fresh_observation(case):
    env_id, kwargs = CASES[case]
    n = 6
    env = gym.make_vec(
        env_id, num_envs=n, seed=3, randomize=True, max_episode_steps=4, **kwargs
    ).unwrapped
    core = env.core
    env.reset(seed=3)
    gen = torch.Generator().manual_seed(0)
    shape = core._action_shape()
    core.step_count = torch.tensor([0, 1, 2, 3, 1, 2])  # staggered: some rows reset per step
    resets = 0
    with torch.no_grad():
        for _ in range(6):
            params_before = _leaves(core.params)
            obs, _, term, trunc, info = core.step(torch.rand(shape, generator=gen) * 2 - 1)
            done = term | trunc
            keep = ~done
            resets += int(done.sum())
            # the returned observation is a fresh observation of the merged state (ragged rows
            # against the full batch: equal up to summation order)
            _map_obs(assert_close_across_paths, obs, core.get_obs())
            assert_close_across_paths(info["state"], core.get_state())
            # rows that did not finish keep their pre-reset observation and parameters
            _map_obs(lambda a, b, rows=keep: _assert_rows_equal(a, b, rows), obs, info["final_obs"])
            for old, new in zip(params_before, _leaves(core.params), strict=True):
                _assert_rows_equal(old, new, keep)
            # reset rows start at rest and count from step 0
            assert not core.step_count[done].any()
            v = core.state.velocity[done]
            assert torch.equal(v, torch.zeros_like(v))
    assert resets >= n  # the staggered counters made every row reset at least once


def test_autoreset_with_randomized_params_merges_the_new_rows_only():
    env = gym.make_vec(
        "DiffAero/PositionControl-v0", num_envs=5, seed=1, randomize=True, max_episode_steps=3
    ).unwrapped
    core = env.core
    env.reset(seed=1)
    core.step_count = torch.tensor([2, 0, 2, 0, 0])  # rows 0 and 2 hit the limit next step
    params_before = dataclasses.asdict(core.params)
    low_before = core.action_low.clone()
    hover = core.model.hover_action(core.params)[:, 0]
    with torch.no_grad():
        _, _, _, trunc, _ = core.step_physical(hover)
    assert trunc.tolist() == [True, False, True, False, False]
    reset, keep = trunc, ~trunc
    for name, old in params_before.items():
        new = getattr(core.params, name)
        assert torch.equal(new[keep], old[keep]), name
    changed = [
        k
        for k, old in params_before.items()
        if not torch.equal(getattr(core.params, k)[reset], old[reset])
    ]
    assert changed  # randomized parameters were redrawn for the reset rows
    lo, _ = core.model.action_bounds(core.params)
    torch.testing.assert_close(core.action_low, lo)  # action bounds follow the new parameters
    assert torch.equal(core.action_low[keep], low_before[keep])


@pytest.mark.parametrize("case", list(CASES))
def test_reset_with_an_empty_or_partial_mask(case):
    """``reset(options={"reset_mask": ...})``: no row for an empty mask, the masked rows only."""
    env_id, kwargs = CASES[case]
    env = gym.make_vec(env_id, num_envs=4, seed=2, autoreset=False, **kwargs)
    obs, _ = env.reset(seed=2)
    same, _ = env.reset(options={"reset_mask": torch.zeros(4, dtype=torch.bool)})
    _map_obs(assert_close_across_paths, obs, same)
    mask = torch.tensor([True, False, False, True])
    partial, _ = env.reset(options={"reset_mask": mask})
    _map_obs(lambda a, b: _assert_rows_equal(a, b, ~mask), obs, partial)
    _map_obs(assert_close_across_paths, partial, env.unwrapped.core.get_obs())


DEFERRED = {
    "oa_camera_noise_imu": (
        "DiffAero/ObstacleAvoidance-v0",
        {
            "camera": {"height": 6, "width": 8, "noise_std": 0.05, "dropout": 0.2},
            "imu_in_obs": True,
        },
    ),  # fmt: skip
    "oa_lidar": ("DiffAero/ObstacleAvoidanceRoom-v0", {"sensor": "lidar", "dynamics": "quad"}),
    "ma_oa_camera": CASES["ma_oa_camera"],
    "ma_oa_lidar": CASES["ma_oa_lidar"],
}


@pytest.mark.parametrize("case", list(DEFERRED))
def test_one_cast_of_post_step_and_first_images_equals_two_casts(case):
    """An eager step casts the post-step images and the reset rows' first images together
    (``Task.render_images``); observations, final observations and states must be those of
    the two separate casts (post-step in ``evaluate``, first images in ``after_reset``)."""
    env_id, kwargs = DEFERRED[case]
    cores = []
    for defer in (True, False):
        env = gym.make_vec(env_id, num_envs=6, seed=5, randomize=True, max_episode_steps=4,
                           **kwargs).unwrapped  # fmt: skip
        env.reset(seed=5)
        assert env.core.task.defers_render
        env.core._defers_render = defer
        env.core.step_count = torch.tensor([0, 1, 2, 3, 1, 2])
        cores.append(env.core)
    gen = torch.Generator().manual_seed(1)
    resets = 0
    with torch.no_grad():
        for _ in range(6):
            action = torch.rand(cores[0]._action_shape(), generator=gen) * 2 - 1
            (obs_a, rew_a, term, trunc, info_a), (obs_b, rew_b, _, _, info_b) = (
                core.step(action) for core in cores
            )
            resets += int((term | trunc).sum())
            for a, b in ((obs_a, obs_b), (info_a["final_obs"], info_b["final_obs"])):
                _map_obs(assert_close_across_paths, a, b)
            for key in ("state", "final_state"):
                assert_close_across_paths(info_a[key], info_b[key])
            assert_close_across_paths(rew_a, rew_b)
            for x, y in zip(
                _leaves(cores[0].task_state), _leaves(cores[1].task_state), strict=True
            ):
                assert_close_across_paths(x, y)
    assert resets >= 6
