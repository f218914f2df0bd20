"""``compile=True`` (one fused, compiled graph per step) agrees with the eager step."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch

import diffaero_envs  # noqa: F401
from diffaero_envs.math.splitmix import GOLDEN, mix

ENV_ID = "DiffAero/PositionControl-v0"
N = 16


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
@pytest.mark.parametrize("dynamics", ["pmc", "quad"])
def test_compiled_trajectory_matches_eager_until_a_reset(dynamics):
    eager, compiled = _pair(dynamics)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for _ in range(8):  # starts are >= 0.5 m inside the box: no env finishes in 8 steps
            a = (
                torch.rand(
                    (N, eager.single_action_space.shape[0]), generator=gen, dtype=torch.float64
                )
                * 0.2
                - 0.1
            )
            out_e, out_c = eager.step(a), compiled.step(a)
            assert not out_e[2].any() and not out_e[3].any()
            for x, y in zip(out_e[:4], out_c[:4], strict=True):
                torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(out_e[4]["diff_reward"], out_c[4]["diff_reward"])
            torch.testing.assert_close(out_e[4]["state"], out_c[4]["state"], rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_fused_core_equals_eager_transition_plus_masked_reset():
    """Same inputs and the same reset noise: identical next state, observation and info."""
    eager, compiled = _pair("pmc", randomize=True)
    ce, cc = eager.unwrapped.core, compiled.unwrapped.core
    gen = torch.Generator().manual_seed(1)
    u = ce.rescale_action(torch.rand((N, 3), generator=gen, dtype=torch.float64) * 2 - 1).unsqueeze(
        1
    )
    # the compiled step expands its reset draws from the next key of its splitmix64 stream
    task_noise, param_noise = cc._keyed_noise(mix(cc._noise_state + GOLDEN))
    # Eager reference: transition, then the masked reset of the finished rows.
    state, t, outcome, final_obs, final_state = ce._transition(
        ce.state, ce.params, ce.task_state, ce.counters.step_count, u, None
    )
    done = torch.zeros(N, dtype=torch.bool)
    done[::3] = True  # force some resets through the mask
    from diffaero_envs.core.batched_env import _Counters

    counters = _Counters(t, ce.counters.episode_return + outcome.reward[:, 0], None)
    ref = ce._masked_reset(
        done, task_noise, param_noise, state, ce.params, outcome.task_state, counters
    )
    # Fused compiled core, with the same mask forced by a monkeypatched termination.
    fused = cc._fused_step
    with torch.no_grad():
        got = fused(
            cc.state, cc.params, cc.task_state, cc.counters, u, cc._noise_state,
            (cc.action_low, cc.action_scale), False, False,
        )  # fmt: skip
    step, public = got[7], got[8]  # public: the env's output shapes (no agent axis)
    assert torch.equal(got[5], cc._noise_state + GOLDEN)  # the stream advanced by one key
    # No env of a fresh episode finishes in one small step, so compare the no-reset rows and
    # the transition outputs; then the reset rows through the reference with done = step.done.
    torch.testing.assert_close(public.final_obs, final_obs[:, 0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(step.final_state, final_state, rtol=1e-5, atol=1e-5)
    assert torch.equal(step.done, outcome.terminated | outcome.truncated)
    ref_same = ce._masked_reset(
        step.done, task_noise, param_noise, state, ce.params, outcome.task_state, counters
    )
    torch.testing.assert_close(got[0].position, ref_same[0].position, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(public.obs, ref_same[4][:, 0], rtol=1e-5, atol=1e-5)
    # The masked reset itself (compiled separately in compile mode) agrees with eager.
    got_reset = cc._masked_reset(
        done, task_noise, param_noise, state, ce.params, outcome.task_state, counters
    )
    torch.testing.assert_close(got_reset[0].position, ref[0].position)
    torch.testing.assert_close(got_reset[4], ref[4], rtol=1e-5, atol=1e-5)
    assert not torch.equal(ref[0].position[done], state.position[done])  # the reset did happen


@pytest.mark.slow
def test_compiled_envs_keep_their_own_graphs_and_grad_mode():
    """Compiled cores guard on tensors and global state only (``compile_private``): two envs with
    equal shapes but different settings must not share a graph, and a graph compiled without
    gradients must not serve a step that needs them."""
    kw = {"num_envs": 4, "dynamics": "pmc", "seed": 0, "compile": True, "randomize": False}
    short, long_ = (gym.make_vec(ENV_ID, max_episode_steps=m, **kw) for m in (2, 3))
    zero = torch.zeros((4, 3))
    truncated = {2: [], 3: []}
    for env in (short, long_):
        env.reset(seed=0)
    with torch.no_grad():
        for _ in range(3):
            for env, limit in ((short, 2), (long_, 3)):
                truncated[limit].append(bool(env.step(zero)[3].all()))
    assert truncated == {2: [False, True, False], 3: [False, False, True]}
    action = torch.zeros((4, 3), requires_grad=True)
    _, _, _, _, info = short.step(action)  # grad mode on: a second graph, with autograd
    info["diff_reward"].sum().backward()
    assert action.grad is not None and torch.isfinite(action.grad).all()
    assert action.grad.abs().sum() > 0


def test_a_graph_break_falls_back_to_a_fully_guarded_compile():
    """PrivateCompiled drops guards only for one whole graph; a break must warn and compile with
    every guard instead, with the same results."""
    from diffaero_envs.core.batched_env import PrivateCompiled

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

    env = gym.make_vec(ENV_ID, num_envs=4, dynamics="pmc", seed=0, compile=True)
    env.reset(seed=0)
    core = env.unwrapped.core
    assert core._check_in_graph
    zero = torch.zeros((4, 3))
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
    """Reset draws of compiled steps come from a splitmix64 stream seeded by ``reset(seed)``."""
    kw = {"num_envs": 4, "dynamics": "pmc", "compile": True, "max_episode_steps": 3}
    first, second = (gym.make_vec(ENV_ID, seed=0, **kw) for _ in range(2))
    zero = torch.zeros((4, 3))

    def starts(env, seed):  # the first observations of two auto-reset episodes
        env.reset(seed=seed)
        with torch.no_grad():
            out = [env.step(zero) for _ in range(6)]
        assert out[2][3].all() and out[5][3].all()  # every env truncated at steps 3 and 6
        return out[2][0], out[5][0]

    a = starts(first, 5)
    b = starts(second, 5)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])  # same seed, same episodes
    assert not torch.equal(a[0], a[1])  # the stream moves on between resets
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
def test_compiled_multi_agent_steps_match_eager_values_and_gradients():
    """The compiled multi-agent observation (one opaque gather operator, ``relative_gather``)
    gives the eager observations, and the same gradients of the agents' differentiable
    rewards with respect to the actions (its registered backward)."""
    envs = [
        gym.make_vec(
            "DiffAero/MultiAgentPositionControl-v0",
            num_envs=5,
            n_agents=3,
            dynamics="pmc",  # the gather operator is under test; the quad graph compiles far longer
            seed=2,
            compile=c,
            dtype="float64",
        )  # fmt: skip
        for c in (False, True)
    ]
    for env in envs:
        env.reset(seed=2)
    gen = torch.Generator().manual_seed(3)
    for _ in range(4):  # starts are >= 0.5 m inside the box: no world finishes in 4 steps
        u = torch.rand(envs[0].action_space.shape, generator=gen, dtype=torch.float64)
        outs, grads = [], []
        for env in envs:
            action = (0.2 * u - 0.1).requires_grad_(True)
            obs, _, term, trunc, info = env.step(action)
            assert not (term | trunc).any()
            (info["diff_reward"].sum() + info["final_obs"].sum()).backward()
            outs.append((obs, info["final_obs"].detach(), info["diff_reward"].detach()))
            grads.append(action.grad)
            env.unwrapped.core.detach()
        for x, y in zip(*outs, strict=True):
            torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(grads[0], grads[1], rtol=1e-9, atol=1e-9)
        assert grads[0].abs().sum() > 0


@pytest.mark.slow
def test_compiled_row_reset_equals_the_masked_reset(monkeypatch):
    """Both compiled reset strategies expand the same keyed draws: the same trajectories.

    Multi-agent Position Control resets its finished rows only (a nonzero in the graph,
    ``Task.compiled_reset_rows``); the masked reset of every row is the accelerator default.
    """
    from diffaero_envs.core.batched_env import BatchedEnv

    runs = []
    for strategy in ("rows", "masked"):
        monkeypatch.setattr(BatchedEnv, "compiled_reset", strategy)
        env = gym.make_vec(
            "DiffAero/MultiAgentPositionControl-v0",
            num_envs=6, n_agents=2, seed=4, compile=True, dtype="float64",
        )  # fmt: skip
        assert env.unwrapped.core._compiled_resets_rows() == (strategy == "rows")
        env.reset(seed=4)
        gen = torch.Generator().manual_seed(2)
        steps = []
        with torch.no_grad():
            for _ in range(45):  # pushed down and sideways: worlds leave the box and reset
                u = torch.rand(env.action_space.shape, generator=gen, dtype=torch.float64)
                obs, reward, term, trunc, info = env.step(2.0 * u - 1.5)
                steps.append((obs, reward, term | trunc, info["final_obs"], info["state"]))
        runs.append(steps)
    done = torch.stack([s[2] for s in runs[0]])
    assert done.sum() >= 3 and not done.all(-1).all()  # some worlds reset, not all at once
    for rows_step, masked_step in zip(*runs, strict=True):
        for x, y in zip(rows_step, masked_step, strict=True):
            torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-9)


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
