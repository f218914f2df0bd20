"""Env introspection shared by the exporters: the core and task behind whatever env is passed."""

from __future__ import annotations

from typing import Any

from diffaero_envs.export.errors import ExportError


def find_core(env: Any) -> Any:
    """The :class:`BatchedEnv` behind a vector env, a wrapper or the core itself."""
    seen = env
    for _ in range(16):
        if hasattr(seen, "task") and hasattr(seen, "model") and hasattr(seen, "state"):
            return seen
        nxt = getattr(seen, "core", None) or getattr(seen, "env", None)
        if nxt is None:
            nxt = getattr(seen, "unwrapped", None)
            if nxt is seen:
                nxt = None
        if nxt is None:
            break
        seen = nxt
    raise ExportError(f"cannot find a diffaero_envs BatchedEnv inside {type(env).__name__}")


def inner_task(core: Any) -> Any:
    """The task a core runs, looking through a wrapping task (e.g. ``WithImu``)."""
    task = core.task
    return getattr(task, "inner", task)
