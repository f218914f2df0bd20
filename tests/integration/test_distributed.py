"""torch.distributed scale-out: two CPU gloo ranks keep identical networks after updates."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from diffaero_envs.learners import SHA2C, SHAC
from diffaero_envs.testing.point_reach import PointReachEnv

WORLD = 2
ITERATIONS = 3
N, T = 8, 4


def _flat(learner) -> torch.Tensor:
    tensors = [t for m in learner.modules().values() for t in m.state_dict().values()]
    return torch.cat([t.detach().float().reshape(-1) for t in tensors])


def _learner(cls, seed_env: int):
    env = PointReachEnv(num_envs=N, max_steps=6, seed=seed_env)
    return cls(
        env, rollout_steps=T, hidden_sizes=(16, 16), normalize_obs=True, progress=False, seed=0
    )


ALGOS = {"shac": SHAC, "sha2c": SHA2C}


def _worker(rank: int, init_file: str, out_dir: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    try:
        for algo, cls in ALGOS.items():
            learner = _learner(cls, seed_env=100 + rank)  # each rank simulates other worlds
            init = _flat(learner)
            learner.learn(N * T * WORLD * ITERATIONS)
            path = learner.save(Path(out_dir) / f"{algo}.pt")
            torch.save(
                {
                    "init": init,
                    "final": _flat(learner),
                    "iteration": learner.iteration,
                    "env_steps": learner.env_steps,
                    "saved": path is not None,
                    "count": learner.obs_normalizer.count.item(),
                },
                Path(out_dir) / f"{algo}_rank{rank}.pt",
            )
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Run both learners on two gloo ranks once; the tests read the per-rank results."""
    out = tmp_path_factory.mktemp("dist")
    mp.spawn(_worker, args=(str(out / "pg_init"), str(out)), nprocs=WORLD, join=True)
    return out


@pytest.mark.parametrize("algo", list(ALGOS))
def test_two_gloo_ranks_keep_identical_networks(algo: str, results: Path) -> None:
    r0, r1 = (torch.load(results / f"{algo}_rank{r}.pt") for r in range(WORLD))
    assert torch.equal(r0["init"], r1["init"])  # rank 0's initial weights were broadcast
    assert torch.equal(r0["final"], r1["final"])  # identical after the updates
    assert not torch.equal(r0["init"], r0["final"])  # and the updates did something
    assert r0["iteration"] == ITERATIONS and r0["env_steps"] == N * T * WORLD * ITERATIONS
    assert r0["count"] == r1["count"] == N * T * WORLD * ITERATIONS  # merged normalizer stats
    assert r0["saved"] and not r1["saved"]  # only rank 0 writes checkpoints
    # rank 1's data mattered: a single process on rank 0's worlds ends elsewhere
    torch.set_num_threads(1)
    alone = _learner(ALGOS[algo], seed_env=100)
    assert torch.equal(_flat(alone), r0["init"])
    alone.learn(N * T * ITERATIONS)
    assert not torch.allclose(_flat(alone), r0["final"])
