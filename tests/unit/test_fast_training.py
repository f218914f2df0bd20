"""The fast training step (``compile=True``) makes the same updates as the eager learner.

Compiled networks (inductor kernels, one AOTAutograd backward) and the fused Adam associate
some sums differently from eager kernels, so the parameters after a few iterations agree to a
few units in the last place of the dtype (:mod:`tests.tolerances`), not bit for bit. The toy
env and tiny networks keep the compiled graphs few and small: the cost here is compilation.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from diffaero_envs.learners import BPTT, SHA2C, SHAC, Learner
from diffaero_envs.testing.point_reach import PointReachEnv
from tests.tolerances import cross_path_tolerance

pytestmark = pytest.mark.usefixtures("one_thread")

ITERATIONS = 4
SMALL = {"rollout_steps": 4, "hidden_sizes": (16,), "progress": False, "seed": 0}
CASES = {
    "bptt": (BPTT, {"stochastic": True}),
    "shac": (SHAC, {"critic_hidden_sizes": (16,)}),
    "sha2c": (SHA2C, {"critic_hidden_sizes": (16,), "normalize_obs": True}),
}


@pytest.fixture
def default_dtype(request: pytest.FixtureRequest) -> Iterator[torch.dtype]:
    """Build networks in ``request.param`` (the env computes in it too), restored afterwards."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(request.param)
    yield request.param
    torch.set_default_dtype(before)


def _trained(cls: type[Learner], dtype: torch.dtype, compile: bool, **kw) -> Learner:
    env = PointReachEnv(num_envs=8, max_steps=5, bound=1.5, dtype=dtype, seed=0)
    learner = cls(env, compile=compile, **SMALL, **kw)
    learner.learn(learner.steps_per_iteration * ITERATIONS)
    return learner


def _assert_same_parameters(fast: Learner, eager: Learner, ulps: int) -> None:
    for name, module in eager.modules().items():
        fast_state = fast.modules()[name].state_dict()
        for key, expected in module.state_dict().items():
            tol = cross_path_tolerance(expected, ulps)
            torch.testing.assert_close(fast_state[key], expected, **tol, msg=f"{name}.{key}")


@pytest.mark.parametrize("default_dtype", [torch.float64], indirect=True)
@pytest.mark.parametrize("algo", sorted(CASES))
def test_fast_path_matches_eager_in_float64(algo: str, default_dtype: torch.dtype) -> None:
    cls, kw = CASES[algo]
    eager = _trained(cls, default_dtype, False, **kw)
    fast = _trained(cls, default_dtype, True, **kw)
    assert all(n.compiled for n in _networks(fast)) and not any(
        n.compiled for n in _networks(eager)
    )
    _assert_same_parameters(fast, eager, ulps=16)


@pytest.mark.parametrize("default_dtype", [torch.float32], indirect=True)
def test_fast_path_matches_eager_in_float32(default_dtype: torch.dtype) -> None:
    # Adam divides each gradient by its own running magnitude, so a relative rounding error of
    # a gradient becomes the same relative error of the step, iteration after iteration: the
    # bound is a few more ulps than one pass of the same formula.
    cls, kw = CASES["shac"]
    eager = _trained(cls, default_dtype, False, **kw)
    fast = _trained(cls, default_dtype, True, **kw)
    _assert_same_parameters(fast, eager, ulps=64)


def _networks(learner: Learner) -> list:
    from diffaero_envs.learners.networks import Network

    return [
        m for mod in learner.modules().values() for m in mod.modules() if isinstance(m, Network)
    ]
