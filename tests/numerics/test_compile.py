"""``compile=True`` (one fused, compiled graph per step) agrees with the eager step."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch

import diffaero_envs  # noqa: F401

ENV_ID = "DiffAero/PositionControl-v0"
N = 16
# test_one_engine's pc-pmc configuration: tests that use it share its compiled graphs (inductor's
# graph cache), so the suite compiles the pmc step once with and once without gradients
SHARED = {"num_envs": 6, "dynamics": "pmc", "compile": True, "dtype": "float64"}
SHARED.update(max_episode_steps=9, randomize=True)


def _pair(dynamics: str, **kw):
    envs = [
        gym.make_vec(
            ENV_ID, num_envs=N, dynamics=dynamics, seed=3, compile=c, dtype="float64", **kw
        )
        for c in (False, True)
    ]
    for env in envs:
        env.reset(seed=3)
    return envs


@pytest.mark.slow
def test_compiled_envs_keep_their_own_graphs_and_grad_mode():
    """Compiled cores guard on tensors and global state only (``compile_private``): two envs with
    equal shapes but different settings must not share a graph, and a graph compiled without
    gradients must not serve a step that needs them."""
    short = gym.make_vec(ENV_ID, seed=0, **SHARED)  # 9 steps
    long_ = gym.make_vec(ENV_ID, seed=0, **{**SHARED, "max_episode_steps": 10})
    zero = torch.zeros((6, 3), dtype=torch.float64)
    truncated = {9: [], 10: []}
    for env in (short, long_):
        env.reset(seed=0)
    with torch.no_grad():
        for _ in range(10):
            for env, limit in ((short, 9), (long_, 10)):
                truncated[limit].append(bool(env.step(zero)[3].all()))
    assert [i for i, t in enumerate(truncated[9]) if t] == [8]
    assert [i for i, t in enumerate(truncated[10]) if t] == [9]
    action = torch.zeros((6, 3), dtype=torch.float64, requires_grad=True)
    _, _, _, _, info = short.step(action)  # grad mode on: a second graph, with autograd
    info["diff_reward"].sum().backward()
    assert action.grad is not None and torch.isfinite(action.grad).all()
    assert action.grad.abs().sum() > 0


def test_a_graph_break_falls_back_to_a_fully_guarded_compile():
    """PrivateCompiled drops guards only for one whole graph; a break must warn and compile with
    every guard instead, with the same results."""
    from diffaero_envs.core.compiled import PrivateCompiled

    def core(x):
        y = x + 1.0
        torch._dynamo.graph_break()
        return y * 2.0

    compiled = PrivateCompiled(core)
    with pytest.warns(UserWarning, match="does not compile to one graph"):
        assert torch.equal(compiled(torch.ones(3)), torch.full((3,), 4.0))
    assert torch.equal(compiled(torch.zeros(3)), torch.full((3,), 2.0))


@pytest.mark.slow
def test_compiled_steps_check_actions_in_their_graph_and_change_nothing_on_error():
    """The finiteness flag comes out of the graph; a bad action raises before any state moves."""
    from conftest import assert_snapshots_equal

    env = gym.make_vec(ENV_ID, seed=0, **SHARED)
    env.reset(seed=0)
    core = env.unwrapped.core
    assert core._check_in_graph
    zero = torch.zeros((6, 3), dtype=torch.float64)
    with torch.no_grad():
        env.step(zero)
        for method, bad_value in (("step", float("nan")), ("step_physical", -float("inf"))):
            bad = zero.clone()
            bad[2, 1] = bad_value
            before = core.snapshot()
            with pytest.raises(ValueError, match=r"NaN or inf .* rows \[2\]"):
                getattr(env, method)(bad)
            assert_snapshots_equal(before, core.snapshot())
        inf = zero.clone()
        inf[0, 0] = float("inf")  # clipping would turn it into 1: still rejected
        with pytest.raises(ValueError, match="NaN or inf"):
            env.step(inf)
        obs = env.step(zero)[0]  # the env steps on after a rejected action
        assert torch.isfinite(obs).all()


@pytest.mark.slow
def test_compiled_resets_follow_the_seed():
    """Reset draws are keyed by (seed, row, episode): equal seeds give equal episodes.

    test_one_engine's configuration: its compiled graph serves this test too.
    """
    kw = {"num_envs": 6, "dynamics": "pmc", "compile": True, "max_episode_steps": 9}
    kw.update(dtype="float64", randomize=True)
    first, second = (gym.make_vec(ENV_ID, seed=0, **kw) for _ in range(2))
    zero = torch.zeros((6, 3), dtype=torch.float64)

    def starts(env, seed):  # the first observations of two auto-reset episodes
        env.reset(seed=seed)
        with torch.no_grad():
            out = [env.step(zero) for _ in range(18)]
        assert out[8][3].all() and out[17][3].all()  # every env truncated at steps 9 and 18
        return out[8][0], out[17][0]

    a = starts(first, 5)
    b = starts(second, 5)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])  # same seed, same episodes
    assert not torch.equal(a[0], a[1])  # each episode has its own draws
    c = starts(second, 6)
    assert not torch.equal(a[0], c[0])  # another seed, other episodes


@pytest.mark.parametrize(
    "env_id, kwargs, in_graph",
    [
        (ENV_ID, {}, True),
        (ENV_ID, {"check_actions": False}, False),
        (ENV_ID, {"imu_in_obs": True}, False),  # IMU noise is drawn before the step
        ("DiffAero/ObstacleAvoidance-v0", {}, True),
        ("DiffAero/ObstacleAvoidance-v0", {"camera": {"noise_std": 0.05}}, False),
    ],
)
def test_the_finiteness_check_moves_into_the_graph_only_without_per_step_draws(
    env_id, kwargs, in_graph
):
    """A task that draws per-step noise before the step keeps the eager check, which runs
    before anything (the generator included) changes; construction does not compile."""
    env = gym.make_vec(env_id, num_envs=2, compile=True, **kwargs)
    core = env.unwrapped.core
    assert core._check_in_graph is in_graph
    assert core._checks_eagerly is (not in_graph and core.config.check_actions)


@pytest.mark.slow
def test_compiled_row_reset_equals_the_masked_reset(monkeypatch):
    """Both compiled reset strategies expand the same keyed draws: the same trajectories.

    Multi-agent Position Control resets its finished rows only on the CPU (a nonzero in the
    graph); the masked reset of every row is the accelerator default. The configuration is
    test_one_engine's, so the rows graph is compiled once for both files.
    """
    from diffaero_envs.core.batched_env import BatchedEnv

    runs = []
    for strategy in ("rows", "masked"):
        monkeypatch.setattr(BatchedEnv, "compiled_reset", strategy)
        env = gym.make_vec(
            "DiffAero/MultiAgentPositionControl-v0", num_envs=6, n_agents=2, dynamics="pmc",
            seed=5, compile=True, dtype="float64", max_episode_steps=9, randomize=True,
        )  # fmt: skip
        assert env.unwrapped.core._compiled_resets_rows() == (strategy == "rows")
        env.reset(seed=5)
        gen = torch.Generator().manual_seed(2)
        steps = []
        with torch.no_grad():
            for _ in range(30):
                u = torch.rand(env.action_space.shape, generator=gen, dtype=torch.float64)
                obs, reward, term, trunc, info = env.step(2.0 * u - 1.0)
                steps.append((obs, reward, term | trunc, info["final_obs"], info["state"]))
        runs.append(steps)
    done = torch.stack([s[2] for s in runs[0]])
    assert done.sum() >= 6
    for rows_step, masked_step in zip(*runs, strict=True):
        for x, y in zip(rows_step, masked_step, strict=True):
            torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    ("env_id", "kw"),
    [
        ("DiffAero/MultiAgentPositionControl-v0", {"n_agents": 2}),
        ("DiffAero/Racing-v0", {}),
        ("DiffAero/PositionControl-v0", {}),
    ],
)
def test_compiled_envs_with_the_last_action_observed_construct(env_id, kw):
    """The pre-trace warm-up transition observes a zero last action, as a reset env does."""
    env = gym.make_vec(env_id, num_envs=2, compile=True, last_action_in_obs=True, **kw)
    obs, _ = env.reset(seed=0)
    assert torch.all(obs[..., -env.single_action_space.shape[-1] :] == 0)
