"""Dynamics models (SPEC.md section 3) and their registry.

``make_dynamics(name, config)`` builds a model by its short name: ``"pmc"`` (continuous point
mass), ``"pmd"`` (discrete point mass), ``"quad"`` (full quadrotor) and ``"simple_quad"``
(simplified quadrotor).
"""

from __future__ import annotations

import difflib

from diffaero_envs.dynamics.base import (
    GRAVITY,
    DynamicsConfig,
    DynamicsModel,
    ParamSpec,
    PointMassOptions,
    QuadrotorOptions,
    SimpleQuadrotorOptions,
)
from diffaero_envs.dynamics.point_mass import (
    ContinuousPointMass,
    DiscretePointMass,
    PointMassParams,
    PointMassState,
)
from diffaero_envs.dynamics.presets import PRESETS, QuadrotorPreset, get_preset
from diffaero_envs.dynamics.quadrotor import Quadrotor, QuadrotorParams, QuadrotorState
from diffaero_envs.dynamics.simple_quadrotor import SimpleQuadrotor, SimpleQuadrotorParams

MODELS: dict[str, type[DynamicsModel]] = {
    "pmc": ContinuousPointMass,
    "pmd": DiscretePointMass,
    "quad": Quadrotor,
    "simple_quad": SimpleQuadrotor,
}


def make_dynamics(name: str, config: DynamicsConfig | None = None) -> DynamicsModel:
    """Build the dynamics model registered as ``name`` (default config: ``DynamicsConfig()``).

    Raises:
        ValueError: for an unknown name, listing the valid ones and the closest match.

    """
    try:
        cls = MODELS[name]
    except (KeyError, TypeError):
        close = difflib.get_close_matches(str(name), list(MODELS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(
            f"unknown dynamics {name!r}.{hint} Valid models: {sorted(MODELS)}"
        ) from None
    return cls(DynamicsConfig() if config is None else config)


__all__ = [
    "GRAVITY",
    "MODELS",
    "PRESETS",
    "ContinuousPointMass",
    "DiscretePointMass",
    "DynamicsConfig",
    "DynamicsModel",
    "ParamSpec",
    "PointMassOptions",
    "PointMassParams",
    "PointMassState",
    "Quadrotor",
    "QuadrotorOptions",
    "QuadrotorParams",
    "QuadrotorPreset",
    "QuadrotorState",
    "SimpleQuadrotor",
    "SimpleQuadrotorOptions",
    "SimpleQuadrotorParams",
    "get_preset",
    "make_dynamics",
]
