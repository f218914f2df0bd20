"""How a compiled step runs: the one module of torch.compile machinery (DESIGN.md 3).

The env core runs the same pure transition and reset eagerly or through :class:`PrivateCompiled`;
this module holds what compiling needs and nothing of the physics: the guard filter, the
inductor options, the process-wide dynamo setting for data-dependent shapes, and which reset
strategy and wrapper a compiled step uses, chosen from the task's structure (tasks know none of
it). ``tests/numerics/test_one_engine.py`` holds the compiled steps equal to the eager ones.
"""

from __future__ import annotations

import types
import warnings
from collections.abc import Callable
from typing import Any

import torch

from diffaero_envs.tasks.base import Task


def allow_data_dependent_shapes() -> None:
    """Let dynamo trace ops whose output size depends on data (``nonzero``) into one graph.

    Process-wide and only ever turned on: code without such ops compiles as before. The
    ragged ray caster and the finished-rows reset use it; without the setting (a torch release
    that renames it) those ops break the graph, and :class:`PrivateCompiled` falls back to a
    guarded compile with a warning.
    """
    config = torch._dynamo.config
    if hasattr(config, "capture_dynamic_output_shape_ops"):
        config.capture_dynamic_output_shape_ops = True


def resets_finished_rows(task: Task, device: torch.device) -> bool:
    """Whether a compiled step resets the finished rows only (a ``nonzero`` in the graph).

    On the CPU for multi-agent tasks whose episodes the reset builds whole (the distinct start
    cells cost per row, so only the finished rows should pay); otherwise every row is reset
    under a mask (no host sync: the accelerator default, and cheaper where a new episode is).
    """
    multi_agent = getattr(task, "multi_agent", False)
    return device.type == "cpu" and multi_agent and not task.completes_rows_after_reset


def uses_cpp_wrapper(task: Task) -> bool:
    """Whether inductor generates the graph's wrapper in C++ instead of Python.

    Pays off for the large graphs of tasks that build scenes and render images on reset
    (~190 buffers per step, each a Python call otherwise), not for small graphs, whose
    compile it slows.
    """
    return task.completes_rows_after_reset


class PrivateCompiled:
    """``torch.compile`` of a private copy of the closure ``fn``, guarded on its inputs only.

    Dynamo caches compiled graphs per code object and tells them apart by guards: here about
    450 per call, most on the task's and model's Python attributes that a step reads, and
    checking them all is a visible part of a small compiled step. Those objects (frozen config,
    constants set at construction) never change once an env is built, so only the guards that
    can fail are kept (:func:`input_guards`), and the copy gives every env a cache of its own:
    envs with equal shapes but other settings (e.g. ``max_episode_steps``) never share a graph.

    ``cpp_wrapper`` (:func:`uses_cpp_wrapper`) generates the code that allocates buffers and
    calls the kernels in C++ instead of Python.

    That holds for one whole graph only (``fullgraph=True``): a graph break would compile the
    functions it calls on their shared code objects. If a configuration breaks the graph, the
    core falls back to a plain ``torch.compile`` with every guard (and says so once).
    """

    def __init__(self, fn: Callable, cpp_wrapper: bool = False) -> None:
        code = fn.__code__.replace()  # a new code object: a cache of its own
        own = types.FunctionType(code, fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)
        arguments = set(code.co_varnames[: code.co_argcount])
        options = {
            "guard_filter_fn": lambda entries: input_guards(entries, arguments),
            "cpp_wrapper": cpp_wrapper,  # the wrapper around the kernels in C++, not Python
        }
        self._fn = fn
        self._strict = torch.compile(own, dynamic=False, fullgraph=True, options=options)
        self._guarded: Callable | None = None

    def __call__(self, *args: Any) -> Any:
        """Run the compiled core (compiling it on first use and on new input metadata)."""
        if self._guarded is None:
            try:
                return self._strict(*args)
            except torch._dynamo.exc.Unsupported as err:  # a graph break: keep every guard
                first_line = str(err).splitlines()[0] if str(err) else type(err).__name__
                warnings.warn(
                    f"compile=True: the step does not compile to one graph ({first_line}); "
                    "compiling it with every dynamo guard instead (slower per step)",
                    stacklevel=3,
                )
                self._guarded = torch.compile(self._fn, dynamic=False)
        return self._guarded(*args)


def input_guards(entries: list, arguments: set[str]) -> list[bool]:
    """Which dynamo guards to keep: global state and everything about the arguments.

    Global state (grad mode, autocast, default device, dynamic-shape facts) has an empty source
    name; guards on the arguments (tensor shape, stride, dtype, device, ``requires_grad``,
    which inputs are one tensor, which are ``None``, container types) are named from the
    argument. Guards on closure variables and globals (the env's fixed objects) are dropped.
    """
    keep = []
    for entry in entries:
        name = entry.name
        root = name.split(".", 1)[0].split("[", 1)[0]
        keep.append(name == "" or (not entry.is_global and root in arguments))
    return keep
