"""Shared pieces of the dynamics models: parameter tables, integrators, gradient decay.

A dynamics model (SPEC.md section 3) is an object that holds its configuration and exposes a
pure ``step(state, action, params) -> state`` over a frozen state dataclass whose fields are
shaped ``[N, A, ...]`` (N envs, A agents). The env owns the state and the per-env parameters.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import torch
from torch import Tensor

from diffaero_envs.config import check_choice, check_field_types, is_number, merge_sub_configs
from diffaero_envs.dynamics.stability import StiffMode, check_stiffness

GRAVITY = 9.81  # m/s^2, world z-up: gravity vector (0, 0, -GRAVITY)

T = TypeVar("T")


@dataclass(frozen=True)
class ParamSpec:
    """One physical parameter: its default, its per-episode randomization range and its limits.

    Values must lie in the interval from ``minimum`` (exclusive if ``positive``) to ``maximum``
    (exclusive if ``below``): the range where the model is physical and stable (SPEC.md 3.7);
    ``why`` says what the limits mean. Both ends of the randomization range are checked.
    """

    default: float
    low: float
    high: float
    unit: str = ""
    doc: str = ""
    minimum: float = 0.0
    positive: bool = True
    maximum: float = math.inf
    below: bool = True
    why: str = ""

    def allowed(self, name: str) -> str:
        """The allowed interval as text, e.g. ``0 < ema_factor < 2`` or ``mass >= 0.001 kg``."""
        if math.isinf(self.maximum):
            text = f"{name} {'>' if self.positive else '>='} {self.minimum:g}"
        else:
            low = f"{self.minimum:g} {'<' if self.positive else '<='} "
            text = f"{low}{name} {'<' if self.below else '<='} {self.maximum:g}"
        return f"{text} {self.unit}".rstrip()

    def admits(self, value: float) -> bool:
        """Whether ``value`` lies in the allowed interval."""
        above = value > self.minimum if self.positive else value >= self.minimum
        under = value < self.maximum if self.below else value <= self.maximum
        return math.isfinite(value) and above and under

    def check(self, name: str, given: Any = None) -> None:
        """Raise ``ValueError`` unless both range ends (and the default) are allowed.

        ``given`` is the user's override, quoted in the message (``None``: a preset table).
        """
        where = f"dynamics_params[{name!r}] = {given!r}" if given is not None else f"{name}"
        if not self.low <= self.default <= self.high:
            raise ValueError(
                f"{where}: default {self.default} lies outside its range ({self.low}, {self.high})"
            )
        for end, v in (("min", self.low), ("max", self.high)):
            if self.admits(v):
                continue
            part = f" ({end} end of the range)" if self.low != self.high else ""
            reason = f": {self.why}" if self.why else ""
            raise ValueError(
                f"{where}: {v!r}{part} is outside the allowed range {self.allowed(name)}"
                f"{reason} (SPEC.md 3.7)"
            )

    def with_override(self, name: str, value: float | tuple[float, float]) -> ParamSpec:
        """Return a spec fixed at ``value`` (a number) or randomized in ``value = (min, max)``."""
        if is_number(value):
            low = high = default = float(value)
        elif (
            isinstance(value, (tuple, list))
            and len(value) == 2
            and all(is_number(v) for v in value)
        ):
            low, high = float(value[0]), float(value[1])
            if low > high:
                raise ValueError(f"dynamics_params[{name!r}] = {value}: min must be <= max")
            default = min(max(self.default, low), high)
        else:
            raise TypeError(
                f"dynamics_params[{name!r}] must be a number or a (min, max) pair of numbers, "
                f"got {value!r} ({type(value).__name__})"
            )
        spec = dataclasses.replace(self, default=default, low=low, high=high)
        spec.check(name, value)
        return spec


def apply_param_overrides(
    specs: Mapping[str, ParamSpec], overrides: Mapping[str, Any] | None, model: str
) -> dict[str, ParamSpec]:
    """Merge user overrides into a model's parameter table, rejecting unknown names.

    Every entry of the merged table is checked against its allowed range (presets too).
    """
    merged = dict(specs)
    for name, value in (overrides or {}).items():
        if name not in merged:
            import difflib

            close = difflib.get_close_matches(str(name), list(merged), n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise KeyError(
                f"unknown dynamics parameter {name!r} for dynamics={model!r}.{hint} "
                f"Valid names: {sorted(merged)}"
            )
        merged[name] = merged[name].with_override(name, value)
    for name, spec in merged.items():
        if name not in (overrides or {}):
            spec.check(name)
    return merged


def param_noise(
    params_cls: type,
    generator: torch.Generator,
    shape: tuple[int, int],
    device: torch.device,
    dtype: torch.dtype,
) -> Tensor:
    """One full-batch uniform draw ``[P, N, A]`` for the P parameters of ``params_cls``.

    The generator advances by the same amount whether or not randomization is on, and resets
    stay loop-free (the env merges the rows it resets with ``torch.where``).
    """
    n_params = len(param_names(params_cls))
    return torch.rand((n_params, *shape), generator=generator, device=device, dtype=dtype)


def params_from_noise(
    params_cls: type[T], specs: Mapping[str, ParamSpec], randomize: bool, noise: Tensor
) -> T:
    """Map uniform noise ``[P, N, A]`` to parameters: ``low + (high − low) u``, or the defaults."""
    values = {}
    for i, name in enumerate(param_names(params_cls)):
        spec = specs[name]
        if randomize and spec.high > spec.low:
            values[name] = spec.low + (spec.high - spec.low) * noise[i]
        else:
            values[name] = torch.full_like(noise[i], spec.default)
    return params_cls(**values)


def param_names(params_cls: type) -> tuple[str, ...]:
    """The field names of a parameter dataclass, in order.

    Read from ``__dataclass_fields__`` (parameter classes have no ``ClassVar``): dynamo traces
    that, while ``dataclasses.fields`` of a class broke the compiled step's graph in two.
    """
    return tuple(params_cls.__dataclass_fields__)


def sample_params(
    params_cls: type[T],
    specs: Mapping[str, ParamSpec],
    randomize: bool,
    generator: torch.Generator,
    shape: tuple[int, int],
    device: torch.device,
    dtype: torch.dtype,
) -> T:
    """Draw one value per env and agent for every parameter of ``params_cls``."""
    noise = param_noise(params_cls, generator, shape, device, dtype)
    return params_from_noise(params_cls, specs, randomize, noise)


def tree_where(mask: Tensor, new: T, old: T) -> T:
    """Field-wise ``torch.where(mask, new, old)`` over a dataclass of ``[N, ...]`` tensors.

    ``mask`` is ``[N]`` bool; fields that are ``None`` stay ``None``; nested dataclasses (e.g. a
    scene inside a task state) are merged field by field.
    """
    out = {}
    views: dict[int, Tensor] = {}  # mask viewed per field rank: one view op per rank, not field
    for f in dataclasses.fields(old):
        a, b = getattr(new, f.name), getattr(old, f.name)
        if b is None:
            out[f.name] = None
            continue
        if dataclasses.is_dataclass(b):
            out[f.name] = tree_where(mask, a, b)
            continue
        m = views.get(b.dim())
        if m is None:
            m = views[b.dim()] = mask.view(mask.shape[0], *([1] * (b.dim() - 1)))
        out[f.name] = torch.where(m, a, b)
    return type(old)(**out)


def tree_take(tree: T, rows: Tensor) -> T:
    """The env rows ``rows`` ``[k]`` (long) of every ``[N, ...]`` field, as ``[k, ...]`` fields."""
    return tree_map(lambda x: x.index_select(0, rows), tree)


def tree_cat(first: T, second: T) -> T:
    """The rows of ``first`` then those of ``second`` for every field (``cat`` on dim 0).

    Accepts plain tensors as well as dataclasses of them (nested ones recursively).
    """
    if isinstance(first, Tensor):
        return torch.cat((first, second), dim=0)
    out = {}
    for f in dataclasses.fields(first):
        a, b = getattr(first, f.name), getattr(second, f.name)
        out[f.name] = None if a is None else tree_cat(a, b)
    return type(first)(**out)


def tree_put(tree: T, rows: Tensor, new: T) -> T:
    """``tree`` with its env rows ``rows`` ``[k]`` replaced by the ``[k, ...]`` fields of ``new``.

    Out of place (``index_copy``): differentiable, and the result owns fresh tensors. Fields that
    are ``None`` stay ``None``; nested dataclasses are merged field by field.
    """
    out = {}
    for f in dataclasses.fields(tree):
        old, sub = getattr(tree, f.name), getattr(new, f.name)
        if old is None:
            out[f.name] = None
        elif dataclasses.is_dataclass(old):
            out[f.name] = tree_put(old, rows, sub)
        else:
            out[f.name] = old.index_copy(0, rows, sub)
    return type(tree)(**out)


def tree_map(fn: Callable[[Tensor], Tensor], tree: T) -> T:
    """Apply ``fn`` to every tensor field of a dataclass (``None`` fields stay ``None``).

    Nested dataclasses are mapped recursively.
    """

    def leaf(x: Any) -> Any:
        if x is None:
            return None
        return tree_map(fn, x) if dataclasses.is_dataclass(x) else fn(x)

    return type(tree)(**{f.name: leaf(getattr(tree, f.name)) for f in dataclasses.fields(tree)})


def tree_detach(tree: T) -> T:
    """Detach every tensor field of a dataclass."""
    return tree_map(Tensor.detach, tree)


class _GradDecay(torch.autograd.Function):
    """Identity in the forward pass; multiplies the incoming gradient by ``factor`` backwards."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, factor: float) -> Tensor:
        ctx.factor = factor
        return x.view_as(x)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None]:
        return grad * ctx.factor, None


def grad_decay(x: Tensor, alpha: float, dt: float) -> Tensor:
    """The gradient-decay identity ``G_α`` of SPEC.md 3.1 (backward scale ``exp(−α dt)``).

    A no-op when α <= 0, when grad mode is off, or when x carries no graph.
    """
    if alpha <= 0.0 or not torch.is_grad_enabled() or not x.requires_grad:
        return x
    return _GradDecay.apply(x, math.exp(-alpha * dt))


State = tuple[Tensor, ...]
Derivative = Callable[[State], State]


def euler_step(f: Derivative, x: State, h: float) -> State:
    """Explicit Euler ``x' = x + h f(x)`` over a tuple of tensors."""
    k = f(x)
    return tuple(torch.add(xi, ki, alpha=h) for xi, ki in zip(x, k, strict=True))


def rk4_step(f: Derivative, x: State, h: float) -> State:
    """Classical 4-stage Runge-Kutta over a tuple of tensors (SPEC.md 2.3)."""
    # torch.add(x, k, alpha=c) computes x + c k in one kernel: fewer dispatches per stage.
    k1 = f(x)
    k2 = f(tuple(torch.add(xi, ki, alpha=0.5 * h) for xi, ki in zip(x, k1, strict=True)))
    k3 = f(tuple(torch.add(xi, ki, alpha=0.5 * h) for xi, ki in zip(x, k2, strict=True)))
    k4 = f(tuple(torch.add(xi, ki, alpha=h) for xi, ki in zip(x, k3, strict=True)))
    return tuple(
        torch.add(xi, torch.add(a + d, b + c, alpha=2.0), alpha=h / 6.0)
        for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)
    )


INTEGRATORS: dict[str, Callable[[Derivative, State, float], State]] = {
    "rk4": rk4_step,
    "euler": euler_step,
}


ACTION_FRAMES = ("local", "world")
ALIGN_YAW_MODES = ("vel_ema", "velocity", "target")
CONTROLLER_PARAMS = ("nominal", "true")


@dataclass(frozen=True)
class PointMassOptions:
    """Options of the point-mass models ``pmc`` and ``pmd`` (the ``point_mass`` sub-config)."""

    action_frame: str = "local"  # "local": the action in the yaw frame | "world"
    align_yaw: str = "vel_ema"  # attitude's yaw follows "vel_ema" | "velocity" | "target"

    def __post_init__(self) -> None:
        check_field_types(self)
        check_choice(self, "action_frame", ACTION_FRAMES)
        check_choice(self, "align_yaw", ALIGN_YAW_MODES)


@dataclass(frozen=True)
class QuadrotorOptions:
    """Options of the full quadrotor ``quad`` (the ``quad`` sub-config; SPEC.md 3.5).

    ``None`` takes the value of the ``dynamics_preset``.
    """

    controller_params: str = "nominal"  # body-rate controller uses "nominal" | "true" params
    rotor_limits: bool | None = None  # per-rotor thrust limits (None: the preset's)
    motor_tau: float | None = None  # motor lag time constant [s], 0 = off (None: the preset's)

    def __post_init__(self) -> None:
        check_field_types(self)
        check_choice(self, "controller_params", CONTROLLER_PARAMS)
        tau = self.motor_tau
        if tau is not None and not (math.isfinite(tau) and tau >= 0):
            raise ValueError(f"motor_tau must be >= 0 s (0 = no motor lag), got {tau!r}")


@dataclass(frozen=True)
class SimpleQuadrotorOptions:
    """Options of the simplified quadrotor ``simple_quad`` (the ``simple_quad`` sub-config)."""

    drag: bool = False  # linear drag on/off
    rate_tau: float = 0.0  # body-rate lag time constant [s], 0 = off

    def __post_init__(self) -> None:
        check_field_types(self)
        if not (math.isfinite(self.rate_tau) and self.rate_tau >= 0):
            raise ValueError(f"rate_tau must be >= 0 s (0 = no rate lag), got {self.rate_tau!r}")


# The model-specific sub-configs and the models they apply to.
MODEL_OPTIONS = {"point_mass": ("pmc", "pmd"), "quad": ("quad",), "simple_quad": ("simple_quad",)}


@dataclass(frozen=True)
class DynamicsConfig:
    """Options of the dynamics models (SPEC.md section 3 and section 8's constructor kwargs).

    ``None`` means "the model's default". The options of one model are its sub-config
    (``point_mass``, ``quad``, ``simple_quad``); setting another model's raises.
    """

    dt: float = 1.0 / 30.0  # control period [s]
    integrator: str = "rk4"  # "rk4" | "euler" (pmd ignores it: one explicit update)
    n_substeps: int = 1  # physics sub-steps per control step
    alpha: float | None = None  # gradient decay rate [1/s]; None = model default
    randomize: bool = True  # per-episode domain randomization of every parameter
    dynamics_preset: str = "default"  # "default" | "crazyflie2" (quadrotor family)
    dynamics_params: Mapping[str, Any] | None = None  # name -> value or (min, max)
    point_mass: PointMassOptions = PointMassOptions()  # pmc, pmd
    quad: QuadrotorOptions = QuadrotorOptions()
    simple_quad: SimpleQuadrotorOptions = SimpleQuadrotorOptions()

    def __post_init__(self) -> None:
        merge_sub_configs(self)
        check_field_types(self)


class DynamicsModel:
    """Base class of the dynamics models.

    Subclasses set the class attributes, define ``params_cls`` (a dataclass of ``[N, A]``
    tensors) and ``param_specs``, and implement :meth:`initial_state`, :meth:`step`,
    :meth:`action_bounds` and :meth:`hover_action`.
    """

    name: ClassVar[str]
    family: ClassVar[str]  # "point_mass" | "quadrotor": picks observation/reward layouts
    state_dim: ClassVar[int]
    action_dim: ClassVar[int]
    default_alpha: ClassVar[float]
    params_cls: ClassVar[type]

    def __init__(self, config: DynamicsConfig, specs: Mapping[str, ParamSpec]) -> None:
        check_foreign_options(self.name, config)
        if config.integrator not in INTEGRATORS:
            raise ValueError(
                f"integrator must be one of {sorted(INTEGRATORS)}, got {config.integrator!r}"
            )
        if not (isinstance(config.n_substeps, int) and config.n_substeps >= 1):
            raise ValueError(f"n_substeps must be an integer >= 1, got {config.n_substeps!r}")
        if not (config.dt > 0 and math.isfinite(config.dt)):
            raise ValueError(f"dt must be a positive finite number of seconds, got {config.dt!r}")
        self.config = config
        self.dt = float(config.dt)
        self.h = self.dt / config.n_substeps
        self.n_substeps = config.n_substeps
        self.alpha = self.default_alpha if config.alpha is None else float(config.alpha)
        self.integrate_fn = INTEGRATORS[config.integrator]
        self.param_specs = apply_param_overrides(specs, config.dynamics_params, self.name)

    def stiff_modes(self) -> tuple[StiffMode, ...]:
        """The model's linear(ized) modes whose stability depends on the sub-step (SPEC.md 3.7)."""
        return ()

    def stiffness_options(self) -> dict[str, float]:
        """Values of the non-table options that :meth:`stiff_modes` read (e.g. ``motor_tau``)."""
        return {}

    def check_physics(self) -> None:
        """Reject parameters whose modes the integrator cannot step stably (once, at build).

        Subclasses call it at the end of ``__init__``; the parameter table itself was checked
        against its allowed ranges by :func:`apply_param_overrides`.
        """
        cfg = self.config
        check_stiffness(
            self.name,
            cfg.integrator,
            self.dt,
            self.n_substeps,
            self.stiff_modes(),
            self.param_specs,
            self.stiffness_options(),
        )

    def sample_params(
        self,
        generator: torch.Generator,
        num_envs: int,
        n_agents: int,
        device: torch.device,
        dtype: torch.dtype,
    ) -> Any:
        """Per-env, per-agent parameters for new episodes (defaults if randomization is off)."""
        noise = self.param_noise(generator, num_envs, n_agents, device, dtype)
        return self.params_from_noise(noise)

    def param_noise(
        self,
        generator: torch.Generator,
        num_envs: int,
        n_agents: int,
        device: torch.device,
        dtype: torch.dtype,
    ) -> Tensor:
        """The uniform draw ``[P, N, A]`` behind :meth:`sample_params` (eager, not compiled)."""
        return param_noise(self.params_cls, generator, (num_envs, n_agents), device, dtype)

    def params_from_noise(self, noise: Tensor) -> Any:
        """Parameters from the uniform draw of :meth:`param_noise` (pure, compilable)."""
        return params_from_noise(self.params_cls, self.param_specs, self.config.randomize, noise)

    @property
    def randomizes(self) -> bool:
        """Whether any parameter varies between episodes."""
        return self.config.randomize and any(s.high > s.low for s in self.param_specs.values())

    def decay(self, x: Tensor) -> Tensor:
        """Apply this model's gradient decay to one post-step state tensor."""
        return grad_decay(x, self.alpha, self.dt)


def check_foreign_options(model: str, config: DynamicsConfig) -> None:
    """Raise if ``config`` sets an option sub-config of a model other than ``model``.

    A user who sets ``quad={"motor_tau": 0.05}`` but flies ``pmc`` gets told, not ignored.
    """
    for key, owners in MODEL_OPTIONS.items():
        value = getattr(config, key)
        if model in owners or value == type(value)():
            continue
        changed = {
            f.name: getattr(value, f.name)
            for f in dataclasses.fields(value)
            if getattr(value, f.name) != f.default
        }
        raise ValueError(
            f"{key} options {changed} apply to dynamics in {owners}, not to dynamics={model!r}; "
            "remove them or choose one of those models"
        )
