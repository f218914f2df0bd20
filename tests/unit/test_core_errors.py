"""Clear errors of the core and every face (issue 23, item 6).

``num_envs`` beyond the free memory fails before allocating, naming ``num_envs`` and the
estimated bytes; a CUDA device without CUDA says so in every face; seeds follow one rule
(``validate_seed``) in every layer and raise ``ValueError`` / ``TypeError`` only.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import ENV_ID

import diffaero_envs
from diffaero_envs import BatchedEnv
from diffaero_envs.config import build_config
from diffaero_envs.core import allocator
from diffaero_envs.pettingzoo import position_control_v0
from diffaero_envs.tasks.position_control import PositionControl

MA_ID = "DiffAero/MultiAgentPositionControl-v0"


def batched(**kwargs) -> BatchedEnv:
    return BatchedEnv(PositionControl, build_config(PositionControl.config_cls, kwargs))


# ----------------------------------------------------------------------------------------------
# num_envs beyond the free memory
# ----------------------------------------------------------------------------------------------
# Each face with a num_envs far beyond any machine (old main: torch's allocator error, or a
# start on the allocation).
HUGE = 10**12
FACES = {
    "BatchedEnv": lambda **kw: batched(**kw),
    "make_vec": lambda **kw: gym.make_vec(ENV_ID, **kw),
    "make_vec_depth": lambda **kw: gym.make_vec("DiffAero/RacingDepth-v0", **kw),
    "parallel_env": lambda **kw: diffaero_envs.parallel_env(MA_ID, **kw),
}


@pytest.mark.parametrize("face", FACES)
def test_num_envs_beyond_the_free_memory_fails_before_allocating(face):
    with pytest.raises(ValueError, match=rf"num_envs={HUGE} needs an estimated \d+ bytes") as err:
        FACES[face](num_envs=HUGE)
    assert "available" in str(err.value) and "num_envs <=" in str(err.value)


def test_the_memory_check_uses_the_free_memory_and_skips_where_it_is_unknown(monkeypatch):
    free = allocator.available_bytes(torch.device("cpu"))
    assert free is None or free > 0
    monkeypatch.setattr(allocator, "available_bytes", lambda device: 10**6)
    with pytest.raises(ValueError, match=r"num_envs=4096 .* 1000000 bytes"):
        gym.make_vec(ENV_ID, num_envs=4096)
    gym.make_vec(ENV_ID, num_envs=64)  # fits in 1 MB
    monkeypatch.setattr(allocator, "available_bytes", lambda device: None)
    gym.make_vec(ENV_ID, num_envs=4096)  # unknown: not checked


def test_cgroup_and_meminfo_readers_return_bytes_or_none():
    for value in (allocator._meminfo_available(), allocator._cgroup_free()):
        assert value is None or (isinstance(value, int) and value >= 0)


# ----------------------------------------------------------------------------------------------
# device="cuda" without CUDA
# ----------------------------------------------------------------------------------------------
DEVICE_FACES = {
    "BatchedEnv": lambda device: batched(device=device),
    "make_vec": lambda device: gym.make_vec(ENV_ID, num_envs=2, device=device),
    "parallel_env": lambda device: diffaero_envs.parallel_env(MA_ID, num_envs=2, device=device),
    "parallel_env_one_world": lambda device: diffaero_envs.parallel_env(MA_ID, device=device),
    "pettingzoo_module": lambda device: position_control_v0.parallel_env(device=device),
}


@pytest.fixture
def no_cuda(monkeypatch):
    """A machine without CUDA, also where there is one."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.mark.parametrize("face", DEVICE_FACES)
def test_cuda_without_cuda_says_so_in_every_face(no_cuda, face):
    with pytest.raises(ValueError, match=r"device='cuda' was requested, but CUDA is not available"):
        DEVICE_FACES[face]("cuda")


def test_gym_make_names_the_device_too(no_cuda):
    with pytest.raises(ValueError, match=r"device='cuda' is not allowed.*make_vec"):
        gym.make(ENV_ID, device="cuda")


def test_a_cuda_index_beyond_the_visible_devices(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match=r"'cuda:3' was requested, but only 1 CUDA device"):
        batched(device="cuda:3")


# ----------------------------------------------------------------------------------------------
# one seed rule
# ----------------------------------------------------------------------------------------------
BAD_SEEDS = [
    (-1, ValueError),  # BatchedEnv.reset took it as 2**64 - 1
    (2**64, ValueError),
    (2**70, ValueError),  # "Overflow when unpacking long long"
    (True, TypeError),
    (1.5, TypeError),
    ("0", TypeError),
    (np.float64(3.0), TypeError),
]
GOOD_SEEDS = [0, 2**64 - 1, np.int64(3), np.uint64(2**64 - 1), np.int32(7)]


def _vec():
    return gym.make_vec(ENV_ID, num_envs=2)


def _single():
    return gym.make(ENV_ID)


def _pz(num_envs=2):
    return diffaero_envs.parallel_env(MA_ID, num_envs=num_envs, n_agents=2)


# every layer that takes a seed: construction and reset of each face
SEED_LAYERS = {
    "BatchedEnv(seed=)": lambda seed: batched(seed=seed),
    "BatchedEnv.reset": lambda seed: batched().reset(seed=seed),
    "make_vec(seed=)": lambda seed: gym.make_vec(ENV_ID, num_envs=2, seed=seed),
    "vector reset": lambda seed: _vec().reset(seed=seed),
    "make(seed=)": lambda seed: gym.make(ENV_ID, seed=seed),
    "single reset": lambda seed: _single().reset(seed=seed),
    "parallel_env(seed=)": lambda seed: diffaero_envs.parallel_env(MA_ID, n_agents=2, seed=seed),
    "parallel reset": lambda seed: _pz().reset(seed=seed),
    "parallel one-world reset": lambda seed: _pz(None).reset(seed=seed),
}


@pytest.mark.parametrize("layer", SEED_LAYERS)
@pytest.mark.parametrize(("seed", "exc"), BAD_SEEDS, ids=repr)
def test_bad_seeds_give_one_error_in_every_layer(layer, seed, exc):
    with pytest.raises((ValueError, TypeError)) as err:
        SEED_LAYERS[layer](seed)
    assert type(err.value) is exc, err.value
    assert str(err.value).startswith("seed must be an int in [0, 2**64 - 1] or None")


@pytest.mark.parametrize("layer", SEED_LAYERS)
@pytest.mark.parametrize("seed", GOOD_SEEDS, ids=repr)
def test_good_seeds_are_accepted_in_every_layer(layer, seed):
    SEED_LAYERS[layer](seed)


def test_a_numpy_seed_gives_the_python_seed_trajectory():
    envs = [gym.make_vec(ENV_ID, num_envs=2) for _ in range(2)]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, (np.uint64(5), 5), strict=True)]
    torch.testing.assert_close(obs[0], obs[1], rtol=0, atol=0)  # one kernel, one seed
    assert envs[0].core.seed == 5
