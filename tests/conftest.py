"""Shared fixtures: the dynamics names every env test is parametrized over, and env factories."""

from __future__ import annotations

import dataclasses
import os

import gymnasium as gym
import pytest
import torch

import diffaero_envs  # noqa: F401  (registers the ids)

ENV_ID = "DiffAero/PositionControl-v0"

# Every dynamics model of SPEC.md section 3; env-level tests are parametrized over all of them.
DYNAMICS = ["pmc", "pmd", "quad", "simple_quad"]
POINT_MASS = ("pmc", "pmd")


def pytest_configure(config):
    """One torch thread per pytest-xdist worker: the workers already use every core, and
    intra-op threads on top of them would oversubscribe it."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        torch.set_num_threads(1)


@pytest.fixture
def one_thread():
    """One intra-op torch thread for the test (small tensors: threads only add OpenMP stalls on
    a shared 2-core CPU), restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True, scope="session")
def _sb3_log_dir(tmp_path_factory):
    """SB3 models made without a log folder create ``$TMPDIR/SB3-<date>`` each (hundreds per
    suite); point them at one pytest-managed folder instead (``SB3_LOGDIR``)."""
    previous = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3_logs"))
    yield
    if previous is None:
        os.environ.pop("SB3_LOGDIR", None)
    else:
        os.environ["SB3_LOGDIR"] = previous


def make_vec(dynamics: str = "pmc", num_envs: int = 8, **kwargs):
    """``gym.make_vec`` of the Position Control id with the vector entry point."""
    return gym.make_vec(
        ENV_ID,
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        dynamics=dynamics,
        **kwargs,
    )


def random_actions(env, generator: torch.Generator, low: float = -1.0, high: float = 1.0):
    """Uniform normalized actions ``[N, act_dim]`` in ``[low, high]`` on the env device."""
    shape = env.action_space.shape
    u = torch.rand(shape, generator=generator, dtype=env.dtype)
    return (low + (high - low) * u).to(env.device)


def normalized(env, physical: torch.Tensor) -> torch.Tensor:
    """Normalized action ``[N, act_dim]`` of a physical action ``[N, act_dim]`` (per env)."""
    low, high = env.core.action_low[:, 0], env.core.action_high[:, 0]
    return 2.0 * (physical - low) / (high - low) - 1.0


def hover_physical(env) -> torch.Tensor:
    """The physical hover action ``[N, act_dim]`` of every env (model-specific)."""
    return env.core.model.hover_action(env.core.params)[:, 0].to(env.dtype)


@pytest.fixture(params=DYNAMICS)
def dynamics(request) -> str:
    """Each dynamics model name in turn."""
    return request.param


@pytest.fixture
def generator() -> torch.Generator:
    """A seeded CPU generator for test actions."""
    return torch.Generator().manual_seed(1234)


def flatten_snapshot(snapshot) -> dict[str, torch.Tensor]:
    """``env.core.snapshot()`` as ``name -> tensor``, walking nested dicts and dataclasses."""
    out: dict[str, torch.Tensor] = {}

    def walk(name: str, value) -> None:
        if isinstance(value, torch.Tensor):
            out[name] = value
        elif isinstance(value, dict):
            for key, item in value.items():
                walk(f"{name}.{key}" if name else str(key), item)
        elif dataclasses.is_dataclass(value):
            for f in dataclasses.fields(value):
                walk(f"{name}.{f.name}", getattr(value, f.name))
        elif value is not None:
            raise TypeError(f"unexpected snapshot entry {name}: {type(value).__name__}")

    walk("", snapshot)
    return out


def assert_snapshots_equal(before, after) -> None:
    """Every tensor of two ``env.core.snapshot()`` s is bit-identical (torch.equal)."""
    a, b = flatten_snapshot(before), flatten_snapshot(after)
    assert a.keys() == b.keys()
    changed = [name for name in a if not torch.equal(a[name], b[name])]
    assert not changed, f"env state changed: {changed}"
