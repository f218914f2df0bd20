"""Stability of the integrators on the models' stiff linear modes (SPEC.md 3.7).

A model lists its linear(ized) modes as :class:`StiffMode` objects: what the mode is, which
parameters it reads and the growth factor (spectral radius) of one sub-step of length ``h``.
:func:`check_stiffness` evaluates every mode at every corner of the parameters' randomization
ranges once, when the model is built, and raises a ``ValueError`` that names the parameter, its
value, the allowed range and the smallest stable ``n_substeps``.

For a mode ``ẋ = λ x`` an explicit Runge-Kutta step multiplies ``x`` by its stability function
``R(hλ)``: ``1 + z`` (Euler) or ``Σ_{j<=4} z^j / j!`` (RK4). The step is stable iff
``|R(hλ)| < 1``; on the negative real axis (a decay rate ``k``) this is ``k h < 2`` (Euler) or
``k h < 2.785293563...`` (RK4, the real root of ``z³ + 4z² + 12z + 24 = 0``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

INTEGRATOR_ORDER = {"rk4": 4, "euler": 1}
# |R(−x)| = 1 at x = this bound: the largest stable h·k for a real decay rate k.
REAL_STABILITY_BOUND = {"euler": 2.0, "rk4": 2.785293563405289}
INTEGRATOR_NAMES = {"euler": "explicit Euler", "rk4": "RK4"}
MAX_SUBSTEPS = 1 << 20  # search limit of the smallest stable n_substeps

Values = Mapping[str, float]


def stability_function(integrator: str, z: complex) -> complex:
    """``R(z)``: the factor one step of ``integrator`` applies to ``ẋ = λx`` at ``z = hλ``."""
    term, total = 1.0 + 0j, 1.0 + 0j
    for j in range(1, INTEGRATOR_ORDER[integrator] + 1):
        term *= z / j
        total += term
    return total


def ode_growth(integrator: str, eigenvalues: Sequence[complex], h: float) -> float:
    """Largest ``|R(hλ)|`` over the non-zero eigenvalues (0 if there are none).

    ``λ = 0`` modes are neutral in the ODE itself (e.g. no drag), so they are left out.
    """
    return max(
        (abs(stability_function(integrator, h * lam)) for lam in eigenvalues if lam), default=0
    )


@dataclass(frozen=True)
class StiffMode:
    """One linear(ized) mode of a model and how one sub-step amplifies it.

    ``growth(values, h)`` is the spectral radius of one sub-step of length ``h``; the mode is
    stable iff it is < 1. ``values`` holds the parameters named in ``params``: the model's
    parameter-table entries (checked at both ends of their ranges) and fixed options.
    ``blame`` is the value a user should change (a key of ``params``), ``stiffer`` says in
    which direction of it the mode gets stiffer (``"higher"`` or ``"lower"``).
    """

    label: str
    params: tuple[str, ...]
    growth: Callable[[Values, float], float]
    blame: str
    stiffer: str = "higher"
    unit: str = ""


def check_stiffness(
    model: str,
    integrator: str,
    dt: float,
    n_substeps: int,
    modes: Sequence[StiffMode],
    specs: Mapping[str, Any],
    options: Values,
) -> None:
    """Raise ``ValueError`` if a sub-step ``h = dt / n_substeps`` amplifies any mode."""
    h = dt / n_substeps
    for mode in modes:
        # the worst corner of the ranges names the values in the message
        growth, values = max(
            ((mode.growth(v, h), v) for v in corners(mode.params, specs, options)),
            key=lambda pair: pair[0],
        )
        if growth >= 1.0:
            fix = smallest_stable_substeps(dt, modes, specs, options)
            raise ValueError(
                stiff_message(model, integrator, dt, n_substeps, mode, values, growth, fix, specs)
            )


def corners(names: Sequence[str], specs: Mapping[str, Any], options: Values) -> Iterator[Values]:
    """Every combination of range ends (``low``/``high``) of the table parameters in ``names``.

    Names that are not in ``specs`` take their value from ``options``.
    """
    table = [n for n in names if n in specs]
    ends = [sorted({specs[n].low, specs[n].high}) for n in table]
    fixed = {n: options[n] for n in names if n not in specs}
    for combo in itertools.product(*ends):
        yield {**fixed, **dict(zip(table, combo, strict=True))}


def stable_at(
    h: float, modes: Sequence[StiffMode], specs: Mapping[str, Any], options: Values
) -> bool:
    """Whether a sub-step ``h`` is stable for every mode at every range corner."""
    return all(
        mode.growth(values, h) < 1.0
        for mode in modes
        for values in corners(mode.params, specs, options)
    )


def smallest_stable_substeps(
    dt: float, modes: Sequence[StiffMode], specs: Mapping[str, Any], options: Values
) -> int | None:
    """The smallest ``n_substeps`` stable for all modes (doubling, then bisection).

    ``None`` if none up to :data:`MAX_SUBSTEPS` is (e.g. ``pmd`` with ``D >= 2 λ``, SPEC.md 3.7).
    """
    hi = 1
    while not stable_at(dt / hi, modes, specs, options):
        hi *= 2
        if hi > MAX_SUBSTEPS:
            return None
    lo = hi // 2  # unstable (or 0)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if stable_at(dt / mid, modes, specs, options):
            hi = mid
        else:
            lo = mid
    return hi


def stable_boundary(mode: StiffMode, values: Values, h: float) -> float | None:
    """The value of ``mode.blame`` where the mode turns stable, others held at ``values``.

    Searched geometrically toward the less stiff side, then bisected (relative 1e-6); ``None``
    if no value within 40 factors of 2 is stable (the parameter does not cure this mode).
    """
    name, value = mode.blame, values[mode.blame]
    step = 0.5 if mode.stiffer == "higher" else 2.0

    def stable(x: float) -> bool:
        return mode.growth({**values, name: x}, h) < 1.0

    good = value
    for _ in range(40):
        good *= step
        if stable(good):
            break
    else:
        return None
    bad = value
    while abs(bad - good) > 1e-6 * abs(good):
        mid = math.sqrt(bad * good)
        bad, good = (bad, mid) if stable(mid) else (mid, good)
    return good


def stiff_message(
    model: str,
    integrator: str,
    dt: float,
    n_substeps: int,
    mode: StiffMode,
    values: Values,
    growth: float,
    fix: int | None,
    specs: Mapping[str, Any],
) -> str:
    """The error message of an unstable mode: parameter, value, allowed range, fix."""
    h = dt / n_substeps
    name = mode.blame
    key = f"dynamics_params[{name!r}]" if name in specs else name
    shown = _shown_value(name, values, specs)
    others = ", ".join(f"{n} = {values[n]:.4g}" for n in mode.params if n != name)
    method = INTEGRATOR_NAMES.get(integrator, integrator) if model != "pmd" else "pmd's update"
    text = (
        f"{key} = {shown} makes the {mode.label} of dynamics={model!r} unstable with "
        f"{method} at dt = {dt:.6g} s, n_substeps = {n_substeps} (sub-step h = {h:.4g} s)"
        + (f", with {others}" if others else "")
        + f": one sub-step multiplies it by {growth:.4g} (stable needs < 1"
    )
    if model != "pmd":
        bound = REAL_STABILITY_BOUND[integrator]
        text += f"; for a decay rate k, {method} needs k·h < {bound:.4g}"
    text += ", SPEC.md 3.7)."
    boundary = stable_boundary(mode, values, h)
    if boundary is not None:
        relation = "<" if mode.stiffer == "higher" else ">"
        text += (
            f" Allowed range at this n_substeps: {name} {relation} {boundary:.4g} {mode.unit}"
        ).rstrip() + "."
    if fix is None:
        text += f" No n_substeps up to {MAX_SUBSTEPS} is stable; change {name}."
    else:
        text += f" Use n_substeps={fix} (the smallest stable value) or change {name}."
    return text


def _shown_value(name: str, values: Values, specs: Mapping[str, Any]) -> str:
    """``value`` or ``(low, high)``, naming the end of a randomization range that fails."""
    if name not in specs or specs[name].low == specs[name].high:
        return f"{values[name]!r}"
    spec = specs[name]
    end = "max" if values[name] == spec.high else "min"
    return f"({spec.low!r}, {spec.high!r}) (its {end} end {values[name]!r})"
