"""``torch.distributed`` scale-out of the learners: one env batch per rank, gradients all-reduced.

Under ``torchrun`` every rank builds its own env (on its own device and seed) and its own
learner; the learner broadcasts rank 0's initial weights, averages gradients with one flat
all-reduce per update (so clipping and Adam see identical gradients and the networks stay
identical), merges normalizer statistics, and only rank 0 logs and writes checkpoints.

    torchrun --nproc-per-node 2 examples/train_shac.py --device cuda
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor, nn


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in the process group (``world_size == 1``: not distributed)."""

    rank: int = 0
    world_size: int = 1

    @property
    def enabled(self) -> bool:
        """Whether gradients and statistics are reduced across ranks."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Whether this rank logs and writes checkpoints."""
        return self.rank == 0

    @staticmethod
    def current() -> DistContext:
        """The context of the initialized default process group, or a single process."""
        if dist.is_available() and dist.is_initialized():
            return DistContext(dist.get_rank(), dist.get_world_size())
        return DistContext()

    def all_reduce_sum(self, x: Tensor) -> Tensor:
        """Sum of ``x`` over ranks (``x`` itself when not distributed)."""
        if not self.enabled:
            return x
        y = x.clone()
        dist.all_reduce(y, op=dist.ReduceOp.SUM)
        return y

    def all_reduce_mean(self, x: Tensor) -> Tensor:
        """Mean of ``x`` over ranks."""
        return self.all_reduce_sum(x) / self.world_size if self.enabled else x

    def broadcast_module(self, module: nn.Module) -> None:
        """Copy rank 0's parameters and buffers into ``module`` on every rank."""
        if not self.enabled:
            return
        with torch.no_grad():
            for t in [*module.parameters(), *module.buffers()]:
                dist.broadcast(t.data, src=0)

    def average_gradients(self, params: Iterable[nn.Parameter]) -> None:
        """Replace every gradient by its mean over ranks (one flat all-reduce).

        Parameters without a gradient count as zeros, so every rank reduces the same buffer.
        """
        if not self.enabled:
            return
        params = list(params)
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat /= self.world_size
        offset = 0
        for p in params:
            n = p.numel()
            p.grad = flat[offset : offset + n].view_as(p).clone()
            offset += n


def init_from_environment(device: str = "cpu") -> tuple[DistContext, str]:
    """Initialize the process group from ``torchrun``'s variables, if ``WORLD_SIZE > 1``.

    Returns the context and the device of this rank (``cuda:LOCAL_RANK`` for a CUDA device,
    gloo on CPU, nccl on CUDA).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext(), device
    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        dist.init_process_group(backend=backend)
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        device = f"cuda:{local_rank}"
        torch.cuda.set_device(device)
    return DistContext.current(), device
