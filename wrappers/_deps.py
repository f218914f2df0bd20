"""Import guard shared by the adapters: a missing optional library names the extra to install."""

from __future__ import annotations

import importlib
from types import ModuleType


def require(module: str, extra: str, purpose: str) -> ModuleType:
    """Import ``module``, or raise an ``ImportError`` naming ``pip install "diffaero-envs[extra]"``.

    Args:
        module: the module to import, e.g. ``"stable_baselines3"``.
        extra: the ``diffaero-envs`` extra that installs it, e.g. ``"sb3"``.
        purpose: what needs it, for the message (e.g. ``"the Stable-Baselines3 adapter"``).

    """
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(
            f"{purpose} needs the optional package {module!r}, which could not be imported "
            f'({err}). Install it with: pip install "diffaero-envs[{extra}]"'
        ) from err
