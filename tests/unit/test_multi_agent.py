"""Multi-agent Position Control (SPEC.md 7.5): layout, events, episodes, rewards, gradients.

Every quantity is checked against a slow, obviously correct per-world/per-agent Python loop.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import DYNAMICS, POINT_MASS
from tolerances import assert_close_across_paths

from diffaero_envs.tasks.base import target_velocity
from diffaero_envs.tasks.position_control import (
    MA_WEIGHTS,
    distinct_cells,
    observation_gather_index,
    relative_gather,
)
from diffaero_envs.testing import check_vector_env

MA_ID = "DiffAero/MultiAgentPositionControl-v0"


def make_ma(num_envs: int = 8, n_agents: int = 4, dynamics: str = "pmc", **kwargs):
    return gym.make_vec(
        MA_ID,
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        n_agents=n_agents,
        dynamics=dynamics,
        **kwargs,
    )


def with_positions(env, position: torch.Tensor):
    """The env's state with positions replaced by ``position`` ``[N, n, 3]``."""
    return dataclasses.replace(env.core.state, position=position.to(env.dtype))


# ----------------------------------------------------------------------------------------------
# layout
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("dynamics", "n_agents"), [("pmc", 2), ("quad", 3), ("pmd", 5)])
def test_observation_layout_against_a_loop(dynamics, n_agents):
    env = make_ma(5, n_agents, dynamics, dtype="float64", seed=2)
    env.reset(seed=2)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):  # away from the hover start: nonzero velocities
        obs, *_ = env.step(torch.rand(env.action_space.shape, generator=gen, dtype=torch.float64))
    core = env.core
    st, ts = core.state, core.task_state
    p, v, tgt = st.position, st.velocity, ts.target
    tvel = target_velocity(p, tgt, ts.v_max)
    assert obs.shape == (5, n_agents, 3 * n_agents + 4 + 3 + 6 * (n_agents - 1) + 3 * n_agents)
    for w in range(5):
        for i in range(n_agents):
            ref = [tvel[w].reshape(-1), st.quat[w, i], v[w, i]]
            ref += [p[w, j] - p[w, i] for j in range(n_agents) if j != i]
            ref += [v[w, j] - v[w, i] for j in range(n_agents) if j != i]
            ref += [tgt[w, j] - p[w, i] for j in range(n_agents)]
            torch.testing.assert_close(obs[w, i], torch.cat(ref), rtol=0, atol=1e-12)
    state = env.get_state()
    assert state.shape == (5, 13 * n_agents + 6)
    for w in range(5):
        per_agent = [torch.cat([p[w, k], st.quat[w, k], v[w, k]]) for k in range(n_agents)]
        L = core.config.half_size
        box = torch.tensor([L, -L, L, -L, L, -L], dtype=torch.float64)
        torch.testing.assert_close(state[w], torch.cat([*per_agent, tgt[w].reshape(-1), box]))


@pytest.mark.parametrize("n_agents", [2, 3])
def test_relative_gather_operator_gradient_and_registration(n_agents):
    """The operator compiled steps call: finite-difference gradients, fake (meta) shapes, and
    the same values as the eager gathers (``torch.library.opcheck``)."""
    a, b = (torch.tensor(i) for i in observation_gather_index(n_agents))
    start = 3 * n_agents + 7
    gen = torch.Generator().manual_seed(0)
    features = torch.randn(3, 16 * n_agents, generator=gen, dtype=torch.float64)
    args = (a, b, n_agents, start)
    out = relative_gather(features, *args)
    assert out.shape == (3, n_agents, 12 * n_agents + 1)
    assert torch.equal(out.view(3, -1)[:, : 3 * n_agents], features[:, a[: 3 * n_agents]])
    x = features.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f: relative_gather(f, *args), (x,))
    torch.library.opcheck(relative_gather, (features, *args))


def test_relative_gather_in_row_blocks_equals_one_gather():
    """The CPU gathers run in blocks of rows (cache-sized subtrahends): across block edges
    they equal one whole-batch gather and subtraction."""
    from diffaero_envs.tasks.position_control import GATHER_BLOCK_ELEMENTS

    n = 8
    a, b = (torch.tensor(i) for i in observation_gather_index(n))
    rows = 2 * GATHER_BLOCK_ELEMENTS // b.numel() + 37  # three blocks, the last one partial
    features = torch.randn(rows, 16 * n, generator=torch.Generator().manual_seed(1))
    ref = features[:, a].view(rows, n, -1).clone()
    ref[..., 3 * n + 7 :] -= features[:, b].view(rows, n, -1)
    assert torch.equal(relative_gather(features, a, b, n, 3 * n + 7), ref)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_observation_gradient_flags(dynamics):
    env = make_ma(3, 3, dynamics, obs_with_grad=True, seed=0)
    env.reset(seed=0)
    action = torch.zeros(env.action_space.shape, requires_grad=True)
    obs, *_ = env.step(action)
    n = 3
    q_cols = slice(3 * n, 3 * n + 4)

    weights = torch.rand(obs.shape, generator=torch.Generator().manual_seed(0))

    def grad_of(cols):  # random weights: plain sums of the antisymmetric blocks cancel
        out = (obs[..., cols] * weights[..., cols]).sum()
        (g,) = torch.autograd.grad(out, action, retain_graph=True, allow_unused=True)
        return g is not None and bool((g != 0).any())

    assert not grad_of(slice(0, 3 * n))  # target velocities: detached
    assert grad_of(slice(3 * n + 4, 3 * n + 7))  # own velocity
    assert grad_of(slice(3 * n + 7, None))  # relative blocks
    if dynamics not in POINT_MASS:  # point-mass attitude is derived, without gradient
        assert grad_of(q_cols)


def test_observation_dimension_and_spaces():
    for n in (2, 4, 8):
        env = make_ma(2, n)
        assert env.single_observation_space.shape == (n, 3 * n + 4 + 3 + 6 * (n - 1) + 3 * n)
        assert env.single_action_space.shape == (n, 3)
        assert env.single_state_space.shape == (13 * n + 6,)
        assert env.action_space.shape == (2, n, 3)
    assert make_ma(2, 4).single_observation_space.shape == (4, 49)
    last = make_ma(2, 4, "quad", last_action_in_obs=True)
    obs, _ = last.reset(seed=0)
    assert obs.shape == (2, 4, 53) and not bool(obs[..., 49:].any())


# ----------------------------------------------------------------------------------------------
# events
# ----------------------------------------------------------------------------------------------
def _brute_force_collisions(p: torch.Tensor, radius: float) -> torch.Tensor:
    n_envs, n = p.shape[:2]
    out = torch.zeros(n_envs, n, dtype=torch.bool)
    for w, i, j in itertools.product(range(n_envs), range(n), range(n)):
        if i != j and math.dist(p[w, i].tolist(), p[w, j].tolist()) < radius:
            out[w, i] = True
    return out


@pytest.mark.parametrize("n_agents", [2, 5])
def test_collisions_against_brute_force(n_agents):
    env = make_ma(64, n_agents, dtype="float64", seed=0)
    env.reset(seed=0)
    gen = torch.Generator().manual_seed(n_agents)
    p = (torch.rand(64, n_agents, 3, generator=gen, dtype=torch.float64) - 0.5) * 0.8
    expected = _brute_force_collisions(p, 0.3)
    assert 0 < int(expected.sum()) < expected.numel()  # both cases occur
    task = env.core.task
    soa = torch.stack(p.unbind(-1)).movedim(0, -1)  # the state's component-major layout
    assert torch.equal(task.collisions(p), expected)
    assert torch.equal(task.collisions(soa), expected)
    # through the task's events: termination and the `coll` term of both channels
    state = with_positions(env, soa)
    steps = torch.ones(64, dtype=torch.long)
    out = task.evaluate(env.core.state, state, env.core.task_state, steps)
    assert torch.equal(out.terminated, expected.any(-1))
    assert torch.equal(out.reward_terms["coll"], expected.to(torch.float64))
    assert torch.equal(out.loss_terms["coll"], expected.to(torch.float64))


@pytest.mark.parametrize("n_agents", [2, 8])
def test_pair_distances_against_brute_force_in_every_layout(n_agents):
    """``pair_distance_sq`` (the i < j pairs, triu order) for the state's component-major
    layout, a contiguous one and a strided slice: the 2-D gather it uses must not depend on it."""
    env = make_ma(7, n_agents, seed=0)
    task = env.core.task
    gen = torch.Generator().manual_seed(1)
    wide = torch.randn(7, n_agents, 5, generator=gen)
    p = wide[..., 1:4]  # strided: rows of 5
    pairs = list(itertools.combinations(range(n_agents), 2))
    expected = torch.tensor(
        [[math.dist(p[w, i].tolist(), p[w, j].tolist()) ** 2 for i, j in pairs] for w in range(7)]
    )
    soa = torch.stack(p.unbind(-1)).movedim(0, -1)
    for layout in (soa, p.contiguous(), p):
        torch.testing.assert_close(task.pair_distance_sq(layout), expected, rtol=1e-6, atol=0)
    assert_close_across_paths(task.pair_distance_sq(soa), task.pair_distance_sq(p))


def test_collision_radius_boundary_and_pair_symmetry():
    env = make_ma(1, 3, dtype="float64")
    task = env.core.task
    p = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.2999, 0.0], [5.0, 0.0, 0.0]]], dtype=torch.float64)
    assert task.collisions(p).tolist() == [[True, True, False]]
    p[0, 1, 1] = 0.3001
    assert task.collisions(p).tolist() == [[False, False, False]]


def test_out_of_box_terminates_the_world():
    env = make_ma(2, 3, dtype="float64", seed=0)
    env.reset(seed=0)
    p = env.core.state.position.clone()
    p[1, 2, 0] = 10.01  # agent 2 of world 1 leaves the box
    task = env.core.task
    out = task.evaluate(
        env.core.state, with_positions(env, p), env.core.task_state, torch.ones(2, dtype=torch.long)
    )
    assert out.terminated.tolist() == [False, True]
    assert not out.truncated.any()


# ----------------------------------------------------------------------------------------------
# episodes
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("n_agents", "radius"), [(3, 0.692820), (4, 0.848528), (8, None)])
def test_formation_targets(n_agents, radius):
    env = make_ma(256, n_agents, dtype="float64", seed=1)
    env.reset(seed=1)
    t = env.core.task_state.target  # [N, n, 3]
    r = t[..., :2].norm(dim=-1)
    expected = 1.2 / (2 * math.sin(math.pi / n_agents))
    torch.testing.assert_close(r, torch.full_like(r, expected))
    if radius is not None:
        assert expected == pytest.approx(radius, abs=1e-6)
    assert bool((t[..., 2] == 0).all())
    edges = (t - t.roll(-1, dims=1)).norm(dim=-1)  # vertex k to k + 1 (polygon order)
    torch.testing.assert_close(edges, torch.full_like(edges, 1.2))
    first = torch.atan2(t[:, 0, 1], t[:, 0, 0]) % (2 * math.pi)
    assert bool((first < 2 * math.pi / n_agents + 1e-9).all())  # φ ~ U[0, 2π/n)
    assert float(first.std()) > 0.1 / n_agents  # and it is random


def test_start_cells_are_distinct_lattice_points():
    n_envs, n = 2048, 8
    env = make_ma(n_envs, n, dtype="float64", seed=3)
    env.reset(seed=3)
    p = env.core.state.position
    axis = torch.linspace(-9.5, 9.5, 5, dtype=torch.float64)
    on_lattice = (p.unsqueeze(-1) - axis).abs().amin(-1) < 1e-12
    assert bool(on_lattice.all())
    index = ((p + 9.5) / 4.75).round().long()
    cell = index[..., 0] * 25 + index[..., 1] * 5 + index[..., 2]  # [N, n]
    assert bool((cell.sort(-1).values.diff(dim=-1) > 0).all())  # distinct in every world
    counts = torch.bincount(cell.flatten(), minlength=125).double()
    expected = n_envs * n / 125
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 200  # 124 degrees of freedom: p ≈ 1e-4 at 170 for a uniform draw
    agent0 = torch.bincount(cell[:, 0], minlength=125)
    assert int((agent0 > 0).sum()) > 110  # agent order is random too


def test_distinct_cells_is_a_bijection_onto_ordered_subsets():
    """Every Lehmer code decodes to a distinct ordered n-subset: the law is exactly uniform."""
    for M, n in ((6, 3), (5, 5), (7, 2)):
        codes = list(itertools.product(*[range(M - k) for k in range(n)]))
        u = (torch.tensor(codes, dtype=torch.float64) + 0.5) / (M - torch.arange(n))
        tuples = {tuple(row) for row in distinct_cells(u, M).tolist()}
        assert len(tuples) == len(codes) == math.perm(M, n)
        assert all(len(set(t)) == n and max(t) < M for t in tuples)


def test_resets_sample_new_formations_and_cells():
    env = make_ma(16, 4, seed=0, max_episode_steps=2)
    env.reset(seed=0)
    before = (env.core.state.position.clone(), env.core.task_state.target.clone())
    zero = torch.zeros(env.action_space.shape)
    env.step(zero)
    env.step(zero)  # every world truncates and resets
    after = (env.core.state.position, env.core.task_state.target)
    assert not torch.equal(before[0], after[0]) and not torch.equal(before[1], after[1])


# ----------------------------------------------------------------------------------------------
# rewards and gradients
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dynamics", ["pmc", "quad"])
def test_weighted_terms_give_both_channels(dynamics):
    env = make_ma(32, 4, dynamics, dtype="float64", seed=0)
    env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    action = torch.rand(env.action_space.shape, generator=gen, dtype=torch.float64) * 2 - 1
    _, reward, _, _, info = env.step(action)
    family = env.core.model.family
    loss_w, reward_w, constant = MA_WEIGHTS[family]
    assert constant == 4.0 and loss_w["coll"] == 5.0 and reward_w["coll"] == 16.0
    names = {"vel", "jerk", "pos", "coll"} | ({"att"} if family == "quadrotor" else set())
    assert set(info["reward_terms"]) == names
    terms = info["reward_terms"]
    expected = constant - sum(w * terms[k] for k, w in reward_w.items())
    torch.testing.assert_close(reward, expected)
    loss = sum(w * info["diff_reward_terms"][k] for k, w in loss_w.items())
    torch.testing.assert_close(info["diff_reward"], -loss)
    assert reward.shape == (32, 4) and info["team_reward"].shape == (32,)
    torch.testing.assert_close(info["team_reward"], reward.sum(-1))
    torch.testing.assert_close(info["team_diff_reward"], info["diff_reward"].sum(-1))


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_agent_diff_reward_reaches_its_own_earlier_actions_only(dynamics):
    n = 3
    env = make_ma(4, n, dynamics, dtype="float64", seed=0)
    env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    a0 = torch.rand(env.action_space.shape, generator=gen, dtype=torch.float64) * 0.2
    a0.requires_grad_(True)
    env.step(a0)
    a1 = torch.rand(env.action_space.shape, generator=gen, dtype=torch.float64) * 0.2
    env.step(a1)
    _, _, term, trunc, info = env.step(torch.zeros_like(a1))
    assert not bool((term | trunc).any())
    for k in range(n):
        (g,) = torch.autograd.grad(info["diff_reward"][:, k].sum(), a0, retain_graph=True)
        assert bool((g[:, k] != 0).any(-1).all()), f"agent {k}: no gradient to its own action"
        others = [j for j in range(n) if j != k]
        assert not bool(g[:, others].any()), f"agent {k}: gradient to another agent's action"
    env.detach()


# ----------------------------------------------------------------------------------------------
# the Gymnasium vector id
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_check_vector_env_on_the_multi_agent_id(dynamics):
    check_vector_env(make_ma(6, 3, dynamics), seed=0, steps=12)


def test_vector_id_defaults_and_errors():
    env = gym.make_vec(MA_ID, num_envs=2)
    assert env.n_agents == 4 and env.multi_agent
    assert env.unwrapped.core.config.v_max_range == (5.0, 5.0)
    assert env.unwrapped.core.max_steps == 600
    with pytest.raises(ValueError, match="no one-world gym.make view.*parallel_env"):
        gym.make(MA_ID)
    with pytest.raises(ValueError, match="n_agents must be >= 2"):
        gym.make_vec(MA_ID, num_envs=2, n_agents=1)
    with pytest.raises(ValueError, match="start cells .* apart"):
        gym.make_vec(MA_ID, num_envs=2, half_size=0.6)
    with pytest.raises(ValueError, match="outside the box"):
        gym.make_vec(MA_ID, num_envs=2, n_agents=60)
    with pytest.raises(ValueError, match=r"action has shape \(2, 3, 3\), expected \(2, 4, 3\)"):
        env.step(torch.zeros(2, 3, 3))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.full((2, 4, 3), float("nan")))


def test_single_agent_position_control_is_unchanged_by_the_shared_helpers():
    """PC's evaluate, rebuilt from the shared geometry / episode_end helpers, matches SPEC 7.2."""
    env = gym.make_vec("DiffAero/PositionControl-v0", num_envs=4, dtype="float64", seed=0)
    env.reset(seed=0)
    core = env.unwrapped.core
    p = core.state.position.clone()
    p[0, 0] = torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64)  # arrived
    p[1, 0, 2] = -10.5  # out of the box
    state = dataclasses.replace(core.state, position=p)
    steps = torch.tensor([1, 1, 600, 1])
    out = core.task.evaluate(core.state, state, core.task_state, steps)
    assert out.terminated.tolist() == [False, True, False, False]
    assert out.truncated.tolist() == [False, False, True, False]
    assert float(out.task_state.arrive_time[0]) == pytest.approx(1 / 30)
    assert np.isclose(float(out.reward_terms["pos"][0, 0]), 1 - math.exp(-0.1))
