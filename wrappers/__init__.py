"""Thin adapters to RL libraries (installed as ``diffaero_envs.wrappers``).

Each adapter lives in its own module and imports its library when that module is imported, so
importing this package never requires Stable-Baselines3, rsl_rl or TorchRL:

========================================  ========================  =========================
module                                    adapters                  install with
========================================  ========================  =========================
``diffaero_envs.wrappers.sb3``            ``Sb3VecEnv``             ``"diffaero-envs[sb3]"``
``diffaero_envs.wrappers.rsl_rl``         ``RslRlVecEnv``           ``"diffaero-envs[rsl_rl]"``
``diffaero_envs.wrappers.torchrl``        ``TorchRLEnv``,           ``"diffaero-envs[torchrl]"``
                                          ``MultiAgentTorchRLEnv``
``diffaero_envs.wrappers.pettingzoo_sb3`` ``PettingZooSb3VecEnv``   ``"diffaero-envs[sb3]"``
========================================  ========================  =========================

The adapters convert formats only: no algorithm code and no task knowledge. The names above are
also reachable lazily from this package (``from diffaero_envs.wrappers import Sb3VecEnv``).

For PPO and other model-free learners build the env with ``rewards={"preset": "rl"}`` (SPEC.md
7.2): the default Position Control reward is negative far from the target, and PPO then learns
to leave the box early; the ``"rl"`` preset is positive and bounded with an arrival bonus, and
PPO in each library reaches 95-100 % success (``benchmarks/learning_rl.py``).
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "Sb3VecEnv": "sb3",
    "RslRlVecEnv": "rsl_rl",
    "TorchRLEnv": "torchrl",
    "make_torchrl_env": "torchrl",
    "MultiAgentTorchRLEnv": "torchrl",
    "make_torchrl_marl_env": "torchrl",
    "PettingZooSb3VecEnv": "pettingzoo_sb3",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    """Import an adapter's module on first access of its class."""
    if name in _LAZY:
        module = importlib.import_module(f"{__name__}.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
