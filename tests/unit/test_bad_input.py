"""Bad inputs get clear errors and leave the env untouched (DESIGN.md section 4, step 1).

After every rejected step or reset, ``env.core.snapshot()`` (state fields, parameters, task
state, counters, generator state) is bit-identical to the one taken before.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import DYNAMICS, ENV_ID, assert_snapshots_equal, make_vec, random_actions

N = 4


@pytest.fixture(params=DYNAMICS)
def env(request, generator):
    """A reset env that has taken two steps (so counters and the graph are not trivial)."""
    e = make_vec(request.param, num_envs=N, seed=0)
    e.reset(seed=0)
    for _ in range(2):
        e.step(random_actions(e, generator))
    return e


def rejects(env, exc, match, call):
    """``call()`` raises ``exc`` matching ``match`` and changes nothing of ``env``."""
    before = env.core.snapshot()
    with pytest.raises(exc, match=match) as info:
        call()
    assert_snapshots_equal(before, env.core.snapshot())
    return str(info.value)


def rejects_action(env, exc, match, action, method="step"):
    """``env.<method>(action)`` raises ``exc`` matching ``match`` and changes nothing."""
    return rejects(env, exc, match, lambda: getattr(env, method)(action))


def good_action(env) -> torch.Tensor:
    return torch.zeros(env.action_space.shape, dtype=torch.float32)


# ----------------------------------------------------------------------------------------------
# actions
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["step", "step_physical"])
def test_wrong_action_shape(env, method):
    n, a = env.action_space.shape
    for shape in [(n, a + 1), (n - 1, a), (a,), (n, a, 1), (n * a,), ()]:
        msg = rejects_action(env, ValueError, "shape", torch.zeros(shape), method)
        assert str((n, a)) in msg  # names the expected shape
    rejects_action(env, ValueError, "shape", np.zeros((n, a + 1), dtype=np.float32), method)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("method", ["step", "step_physical"])
def test_non_finite_actions_name_the_rows(env, bad, method):
    action = good_action(env)
    action[1, 0] = bad
    action[3, -1] = bad
    msg = rejects_action(env, ValueError, "NaN or inf", action, method)
    assert "[1, 3]" in msg
    # numpy too, and a single bad row; also with an action that requires grad
    array = np.zeros(env.action_space.shape, dtype=np.float64)
    array[2, 1] = bad
    msg = rejects_action(env, ValueError, "NaN or inf", array, method)
    assert "[2]" in msg and "[1, 3]" not in msg
    rejects_action(env, ValueError, "NaN or inf", action.requires_grad_(True), method)


def test_non_finite_check_can_be_disabled():
    env = make_vec("pmc", num_envs=N, seed=0, check_actions=False, clip_actions=False)
    env.reset(seed=0)
    action = torch.zeros(env.action_space.shape)
    action[1, 2] = float("nan")
    obs, _, terminated, _, info = env.step(action)  # no error: the check is off
    assert torch.isnan(info["final_obs"][1]).any()  # the row went non-finite
    assert info["nonfinite"].tolist() == [False, True, False, False]  # rows stay independent
    assert terminated[1] and torch.isfinite(obs).all()  # ... and row 1 was reset


@pytest.mark.parametrize(
    "action",
    [
        pytest.param(lambda s: torch.zeros(s, dtype=torch.int64), id="torch_int"),
        pytest.param(lambda s: torch.zeros(s, dtype=torch.int32), id="torch_int32"),
        pytest.param(lambda s: torch.zeros(s, dtype=torch.bool), id="torch_bool"),
        pytest.param(lambda s: torch.zeros(s, dtype=torch.complex64), id="torch_complex"),
        pytest.param(lambda s: np.zeros(s, dtype=np.int64), id="numpy_int"),
        pytest.param(lambda s: np.zeros(s, dtype=bool), id="numpy_bool"),
        pytest.param(lambda s: np.zeros(s, dtype=np.complex128), id="numpy_complex"),
        pytest.param(lambda s: np.full(s, "0.0"), id="numpy_str"),
        pytest.param(lambda s: [[0] * s[1]] * s[0], id="list_of_ints"),
        pytest.param(lambda s: [[True] * s[1]] * s[0], id="list_of_bools"),
        pytest.param(lambda s: "0.0", id="string"),
        pytest.param(lambda s: b"0.0", id="bytes"),
        pytest.param(lambda s: None, id="None"),
        pytest.param(lambda s: {"action": 0.0}, id="dict"),
    ],
)
def test_non_float_actions_are_type_errors(env, action):
    rejects_action(env, TypeError, "action", action(env.action_space.shape))


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_float_actions_of_any_precision_are_accepted(dynamics):
    env, twin = make_vec(dynamics, num_envs=N, seed=0), make_vec(dynamics, num_envs=N, seed=0)
    env.reset(seed=0)
    twin.reset(seed=0)
    shape = env.action_space.shape
    value = np.linspace(-0.5, 0.5, shape[0] * shape[1]).reshape(shape).astype(np.float32)
    obs64 = env.step(value.astype(np.float64))[0]  # numpy float64
    obs32 = twin.step(torch.as_tensor(value))[0]  # torch float32
    assert obs64.dtype == obs32.dtype == torch.float32
    assert torch.equal(obs64, obs32)  # float32 values survive the float64 round trip
    obs_list = env.step(value.tolist())[0]  # nested lists of floats
    obs_t64 = twin.step(torch.as_tensor(value, dtype=torch.float64))[0]
    assert torch.equal(obs_list, obs_t64)


def test_action_on_another_device(env):
    action = torch.zeros(env.action_space.shape, device="meta")
    msg = rejects_action(env, TypeError, "device", action)
    assert "meta" in msg and "cpu" in msg  # both devices are named
    rejects_action(env, TypeError, "device", action, "step_physical")


def test_single_env_rejects_bad_actions():
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4, dtype=np.float32))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([0.0, np.nan, 0.0], dtype=np.float32))
    with pytest.raises(TypeError):
        env.step(np.zeros(3, dtype=np.int64))
    env.step(np.zeros(3, dtype=np.float32))  # still usable


# ----------------------------------------------------------------------------------------------
# resets
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("mask", "exc", "match"),
    [
        (np.ones(N, dtype=np.int64), TypeError, "bool"),
        (np.ones(N + 1, dtype=bool), ValueError, "shape"),
        (np.ones((N, 1), dtype=bool), ValueError, "shape"),
        (torch.ones(N), TypeError, "bool"),
        (torch.ones(N - 1, dtype=torch.bool), ValueError, "shape"),
        ([True] * N, TypeError, "reset_mask"),
        ("all", TypeError, "reset_mask"),
        (3, TypeError, "reset_mask"),
    ],
    ids=["np_int", "np_long", "np_2d", "torch_float", "torch_short", "list", "str", "int"],
)
def test_bad_reset_mask(env, mask, exc, match):
    rejects(env, exc, match, lambda: env.reset(options={"reset_mask": mask}))


def test_bad_reset_arguments(env):
    mask = np.ones(N, dtype=bool)
    rejects(env, ValueError, "reset_mask", lambda: env.reset(options={"mask": mask}))
    for seed, exc in (("0", TypeError), (1.5, TypeError), (True, TypeError), (-1, ValueError)):
        rejects(env, exc, "seed", lambda seed=seed: env.reset(seed=seed))


# ----------------------------------------------------------------------------------------------
# construction
# ----------------------------------------------------------------------------------------------
def test_unknown_config_key_suggests_the_closest():
    with pytest.raises((TypeError, ValueError), match="Did you mean 'num_envs'"):
        make_vec("pmc", num_envs=2, num_env=3)
    with pytest.raises((TypeError, ValueError), match="Did you mean 'obs_frame'"):
        make_vec("pmc", num_envs=2, obs_fram="world")
    with pytest.raises((TypeError, ValueError), match="Did you mean 'num_envs'"):
        gym.make(ENV_ID, num_env=1)


def test_non_physical_dynamics_params():
    with pytest.raises(ValueError, match="mass"):
        make_vec("quad", num_envs=2, dynamics_params={"mass": -1.0})
    with pytest.raises(ValueError, match="mass"):
        make_vec("quad", num_envs=2, dynamics_params={"mass": (-1.0, 1.0)})
    with pytest.raises(ValueError, match="drag"):
        make_vec("pmc", num_envs=2, dynamics_params={"drag": -0.1})
    with pytest.raises((KeyError, ValueError), match="mass"):
        make_vec("pmc", num_envs=2, dynamics_params={"mass": 1.0})  # not a point-mass parameter


def test_loss_weights_of_another_task_or_model_are_rejected():
    # "att" is a quadrotor term of PositionControl; the point mass has none
    with pytest.raises(ValueError, match=r"unknown term\(s\) \['att'\].*'jerk', 'pos', 'vel'"):
        make_vec("pmc", num_envs=2, rewards={"loss_weights": {"att": 1.0}})
    env = make_vec("quad", num_envs=2, rewards={"loss_weights": {"att": 1.0}})
    assert env.unwrapped.core.task.loss_weights["att"] == 1.0
    # a multi-agent term, checked against the multi-agent table (not its parent's)
    ma = gym.make_vec(
        "DiffAero/MultiAgentPositionControl-v0",
        num_envs=2,
        n_agents=3,
        rewards={"loss_weights": {"coll": 1.0}},
    )
    assert ma.unwrapped.core.task.loss_weights == {
        "vel": 1.0,
        "jerk": 1e-4,
        "pos": 1.0,
        "coll": 1.0,
    }


@pytest.mark.parametrize(("num_envs", "exc"), [(0, ValueError), (-3, ValueError), (2.5, TypeError)])
def test_invalid_num_envs(num_envs, exc):
    with pytest.raises(exc, match="num_envs"):
        make_vec("pmc", num_envs=num_envs)


def test_unknown_dynamics_name():
    with pytest.raises(ValueError, match="dynamics") as info:
        make_vec("quadd", num_envs=2)
    assert "'quad'" in str(info.value)  # the closest valid name
    with pytest.raises(ValueError, match="dynamics"):
        make_vec("point_mass", num_envs=2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"dtype": "float16"}, "dtype"),
        ({"obs_frame": "body"}, "obs_frame"),
        ({"dt": -0.1}, "dt"),
        ({"alpha": -1.0}, "alpha"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"half_size": 0.25}, "half_size"),
    ],
)
def test_invalid_config_values(kwargs, match):
    with pytest.raises((TypeError, ValueError), match=match):
        make_vec("pmc", num_envs=2, **kwargs)


def test_actions_that_overflow_the_env_dtype_are_rejected():
    env = make_vec("pmc", num_envs=N, seed=0)
    env.reset(seed=0)
    huge = np.full(env.action_space.shape, 1e300)
    rejects_action(env, ValueError, "NaN or inf", huge, "step_physical")


def test_configs_are_frozen():
    """Config dataclasses are frozen (issue 2, DESIGN.md section 4): no mutation after build."""
    import dataclasses

    from diffaero_envs.dynamics import DynamicsConfig
    from diffaero_envs.scene.obstacles import OUTDOOR
    from diffaero_envs.sensors.camera import CameraConfig

    env = make_vec("pmc", num_envs=2)
    oa = gym.make_vec(
        "DiffAero/ObstacleAvoidance-v0", num_envs=1, vectorization_mode="vector_entry_point"
    )
    for config, field in (
        (env.core.config, "dt"),
        (oa.unwrapped.core.config, "camera"),
        (oa.unwrapped.core.config.camera, "height"),
        (DynamicsConfig(), "alpha"),
        (CameraConfig(), "max_range"),
        (OUTDOOR, "n_boxes"),
    ):
        assert dataclasses.is_dataclass(config)
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(config, field, 1)


@pytest.mark.parametrize(
    "env_id", ["DiffAero/ObstacleAvoidance-v0", "DiffAero/Racing-v0", "DiffAero/RacingDepth-v0"]
)
def test_bad_actions_leave_other_tasks_untouched(env_id, generator):
    """The same validation guards the obstacle and racing tasks (scene, images, gates)."""
    e = gym.make_vec(env_id, num_envs=N, vectorization_mode="vector_entry_point", seed=0)
    e.reset(seed=0)
    core = e.unwrapped.core
    shape = e.action_space.shape
    with torch.no_grad():
        e.step(torch.rand(shape, generator=generator) * 2 - 1)
    env = type("Env", (), {"core": core, "step": e.step})()  # what rejects_action needs
    bad = torch.zeros(shape)
    bad[2, 0] = float("nan")
    assert "[2]" in rejects_action(env, ValueError, "NaN or inf", bad)
    rejects_action(env, ValueError, "shape", torch.zeros(shape[0], shape[1] + 1))
    rejects_action(env, TypeError, "action", torch.zeros(shape, dtype=torch.int64))
