"""Eager and compiled steps run one transition and one reset: the same episodes, across resets.

Reset draws are keyed by (seed, env row, episode index), so the two ways of running a step
follow the same trajectories through every reset; what differs is only floating-point
rounding of fused kernels, held here in float64 (SPEC.md 4.2, DESIGN.md 3).
"""

from __future__ import annotations

import os

import gymnasium as gym
import pytest
import torch

import diffaero_envs  # noqa: F401

TOL = {"rtol": 1e-10, "atol": 1e-10}  # float64 across code paths (fused vs eager kernels)
N = 6
slow_compile = pytest.mark.skipif(
    not os.environ.get("DIFFAERO_SLOW_COMPILE"),
    reason="each case compiles new graphs (1-2 minutes of a 2-core CPU with a cold inductor "
    "cache); the default suite compiles pc-pmc only; set DIFFAERO_SLOW_COMPILE=1 for all",
)


def _case(env_id: str, kw: dict, name: str, default: bool = False):
    return pytest.param(env_id, kw, id=name, marks=() if default else slow_compile)


PC = "DiffAero/PositionControl-v0"
CASES = (
    [_case(PC, {"dynamics": "pmc"}, "pc-pmc", default=True)]
    + [_case(PC, {"dynamics": d}, f"pc-{d}") for d in ("pmd", "simple_quad", "quad")]
    + [
        _case("DiffAero/MultiAgentPositionControl-v0", {"n_agents": 2, "dynamics": "pmc"}, "mapc"),
        _case("DiffAero/Racing-v0", {"dynamics": "pmc"}, "racing"),
        _case("DiffAero/ObstacleAvoidance-v0", {}, "oa"),
        _case("DiffAero/ObstacleAvoidanceRoom-v0", {}, "oa-room"),
        _case("DiffAero/RacingDepth-v0", {}, "racing-depth"),
        _case("DiffAero/MultiAgentObstacleAvoidance-v0", {"n_agents": 2}, "maoa"),
    ]
)


def _pair(env_id: str, kw: dict, max_steps: int):
    envs = [
        gym.make_vec(
            env_id,
            num_envs=N,
            seed=5,
            compile=c,
            dtype="float64",
            max_episode_steps=max_steps,
            randomize=True,
            **kw,
        )  # fmt: skip
        for c in (False, True)
    ]
    for env in envs:
        env.reset(seed=5)
    return envs


def _actions(env, steps: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    shape = env.action_space.shape
    return [torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1 for _ in range(steps)]


def _assert_tree_close(x, y) -> None:
    if isinstance(x, dict):
        assert x.keys() == y.keys()
        for k in x:
            _assert_tree_close(x[k], y[k])
    else:
        torch.testing.assert_close(x, y, **TOL)


@pytest.mark.slow
@pytest.mark.parametrize(("env_id", "kw"), CASES)
def test_compiled_steps_follow_the_eager_episodes_through_resets(env_id, kw):
    """200 steps with a reset every few steps: observations, rewards, ``diff_reward``, states,
    final observations and masks agree, and the same rows finish at the same steps."""
    eager, compiled = _pair(env_id, kw, max_steps=9)
    finished = 0
    with torch.no_grad():
        for a in _actions(eager, 200):
            (obs_e, r_e, term_e, trunc_e, info_e) = eager.step(a)
            (obs_c, r_c, term_c, trunc_c, info_c) = compiled.step(a)
            assert torch.equal(term_e, term_c) and torch.equal(trunc_e, trunc_c)
            _assert_tree_close(obs_e, obs_c)
            _assert_tree_close(info_e["final_obs"], info_c["final_obs"])
            for key in ("diff_reward", "state", "success"):
                torch.testing.assert_close(info_e[key], info_c[key], **TOL)
            torch.testing.assert_close(r_e, r_c, **TOL)
            finished += int((term_e | trunc_e).sum())
    assert finished >= 3 * N  # every row reset several times
    core_e, core_c = eager.unwrapped.core, compiled.unwrapped.core
    assert torch.equal(core_e.counters.episode, core_c.counters.episode)
    _assert_tree_close(core_e.snapshot()["state"].position, core_c.snapshot()["state"].position)


GRAD_CASES = [c for c in CASES if c.id in ("pc-pmc", "pc-quad", "mapc", "racing")]


@pytest.mark.slow
@pytest.mark.parametrize(("env_id", "kw"), GRAD_CASES)
def test_compiled_rollout_gradients_equal_the_eager_ones(env_id, kw):
    """The gradient of a 32-step rollout's summed ``diff_reward`` (resets inside) w.r.t. its
    actions is the same through the compiled graphs as through the eager steps."""
    grads = []
    for env in _pair(env_id, kw, max_steps=9):  # the value test's graphs, with autograd
        actions = [a.requires_grad_(True) for a in _actions(env, 32)]
        total = sum(env.step(a)[4]["diff_reward"].sum() for a in actions)
        total.backward()
        grads.append(torch.stack([a.grad for a in actions]))
    torch.testing.assert_close(grads[0], grads[1], **TOL)
    assert grads[0].abs().sum() > 0
