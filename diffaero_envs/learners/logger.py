"""Training logs: a progress bar (tqdm when installed, else a plain printer) and TensorBoard.

Metrics stay tensors on the device between log intervals; :class:`MetricAccumulator` sums them
and one host synchronisation per interval turns them into floats.
"""

from __future__ import annotations

import importlib.util
import sys
from typing import Any

import torch
from torch import Tensor


class MetricAccumulator:
    """Running sums of scalar tensors (means) and of masked episode statistics."""

    def __init__(self) -> None:
        self.sums: dict[str, Tensor] = {}
        self.counts: dict[str, int] = {}
        self.episode: dict[str, Tensor] = {}
        self.episodes: Tensor | None = None

    def add(self, metrics: dict[str, Tensor]) -> None:
        """Add one update's scalar metrics (averaged at :meth:`flush`)."""
        for k, v in metrics.items():
            v = v.detach().float()
            self.sums[k] = v if k not in self.sums else self.sums[k] + v
            self.counts[k] = self.counts.get(k, 0) + 1

    def add_episodes(self, episode: dict[str, Tensor], mask: Tensor) -> None:
        """Add the statistics of the finished episodes ``mask`` ``[N]`` (return, length, ...)."""
        m = mask.float()
        for k, v in episode.items():
            v = v.detach().float()
            v = v.sum(-1) if v.ndim > 1 else v
            s = (v * m).sum()
            self.episode[k] = s if k not in self.episode else self.episode[k] + s
        n = m.sum()
        self.episodes = n if self.episodes is None else self.episodes + n

    def flush(self) -> dict[str, float]:
        """Means since the last flush as floats (one host synchronisation), then clear."""
        keys = list(self.sums)
        values = [self.sums[k] / self.counts[k] for k in keys]
        if self.episodes is not None:
            n = self.episodes.clamp_min(1.0)
            keys += [f"episode/{k}" for k in self.episode] + ["episode/count"]
            values += [v / n for v in self.episode.values()] + [self.episodes]
        floats = torch.stack(values).cpu().tolist() if values else []  # host sync: log interval
        out = dict(zip(keys, floats, strict=True))
        if self.episodes is not None and out["episode/count"] == 0:
            out = {k: v for k, v in out.items() if not k.startswith("episode/")}
        self.__init__()
        return out


class TrainLogger:
    """Progress bar and TensorBoard scalars of one training run (rank 0 only).

    Args:
        total: number of iterations of the run (for the bar).
        log_dir: TensorBoard directory; ``None`` disables TensorBoard (also when it is not
            installed: ``pip install diffaero_envs[plot]``).
        progress: show a progress bar / print lines.
        enabled: ``False`` on ranks other than 0.
        initial: iterations already done (a resumed run).

    """

    SHOWN = (
        "episode/success",
        "episode/return",
        "actor_loss",
        "critic_loss",
        "fps",
        "nonfinite_updates",  # only present when updates were skipped
    )

    def __init__(
        self,
        total: int,
        log_dir: str | None = None,
        progress: bool = True,
        enabled: bool = True,
        initial: int = 0,
    ) -> None:
        self.enabled = enabled
        self.bar = None
        self.writer = None
        self.progress = progress and enabled
        self.total, self.done = total, 0
        if self.progress and importlib.util.find_spec("tqdm") is not None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc="train", dynamic_ncols=True, leave=True)
        if enabled and log_dir is not None and importlib.util.find_spec("tensorboard"):
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir=log_dir)
        self.initial = initial

    def step(self) -> None:
        """Advance the bar by one iteration."""
        self.done += 1
        if self.bar is not None:
            self.bar.update(1)

    def log(self, values: dict[str, float], env_steps: int) -> None:
        """Write ``values`` at ``env_steps`` to TensorBoard and the bar (or print a line)."""
        if not self.enabled:
            return
        if self.writer is not None:
            for k, v in values.items():
                self.writer.add_scalar(k, v, env_steps)
        shown = {k.split("/")[-1]: values[k] for k in self.SHOWN if k in values}
        if self.bar is not None:
            self.bar.set_postfix({k: f"{v:.3g}" for k, v in shown.items()}, refresh=False)
        elif self.progress:
            text = "  ".join(f"{k} {v:.4g}" for k, v in shown.items())
            print(f"[{self.done}/{self.total}] steps {env_steps}  {text}", file=sys.stdout)

    def close(self) -> None:
        """Close the bar and flush TensorBoard."""
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.close()


def has_tensorboard() -> bool:
    """Whether TensorBoard logging is available."""
    return importlib.util.find_spec("tensorboard") is not None


def format_metrics(values: dict[str, Any]) -> str:
    """A one-line summary ``key value`` of a metric dict."""
    return "  ".join(f"{k} {v:.4g}" for k, v in values.items())
