"""Parameter presets of the full quadrotor model ``quad`` (SPEC.md 3.5).

A preset is two things: a table of the randomized physical parameters (:class:`ParamSpec` per
name, default and per-episode range) and the constants that are never randomized (rate gain,
action range, rotor thrust limit, motor lag). ``dynamics_preset`` in :class:`DynamicsConfig`
selects one by name through :func:`get_preset`.

Numbers of the ``crazyflie2`` preset are derived here from the gym-pybullet-drones CF2X
description (not typed in as rounded results), so the derived quantities of SPEC.md 12 item 10
follow from the provenance values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from diffaero_envs.dynamics.base import GRAVITY, ParamSpec

# --- gym-pybullet-drones CF2X description (``cf2x.urdf``) --------------------------------------
CF2X_MASS = 0.027  # kg
CF2X_ARM = 0.0397  # m, centre -> rotor
CF2X_IXX = 1.4e-5  # kg m^2 (= Iyy)
CF2X_IZZ = 2.17e-5  # kg m^2
CF2X_KF_RPM = 3.16e-10  # N / RPM^2, rotor thrust coefficient
CF2X_KM_RPM = 7.94e-12  # N m / RPM^2, rotor drag-torque coefficient
CF2X_THRUST_TO_WEIGHT = 2.25  # at that project's g
CF2X_DRAG_COEF_XY = 9.1785e-7  # N s/m per rad/s of summed rotor speed
CF2X_DRAG_COEF_Z = 10.311e-7  # N s/m per rad/s of summed rotor speed
PYBULLET_GRAVITY = 9.8  # m/s^2, the g used by gym-pybullet-drones

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
CF2X_KF = CF2X_KF_RPM / RPM_TO_RAD_S**2  # N / (rad/s)^2 = 2.8816e-8
CF2X_YAW_TORQUE_COEF = CF2X_KM_RPM / CF2X_KF_RPM  # m, k_m / k_f = 0.0251266
CF2X_MAX_ROTOR_THRUST = CF2X_THRUST_TO_WEIGHT * CF2X_MASS * PYBULLET_GRAVITY / 4.0  # 0.1488375 N
# Summed rotor speed at the g = 9.8 hover, 4 sqrt(m g / (4 k_f)) = 6060.5 rad/s.
CF2X_HOVER_ROTOR_SPEED_SUM = 4.0 * math.sqrt(CF2X_MASS * PYBULLET_GRAVITY / 4.0 / CF2X_KF)
CF2X_DRAG_XY = CF2X_DRAG_COEF_XY * CF2X_HOVER_ROTOR_SPEED_SUM  # 5.5626e-3 N s/m
CF2X_DRAG_Z = CF2X_DRAG_COEF_Z * CF2X_HOVER_ROTOR_SPEED_SUM  # 6.2490e-3 N s/m


# Physical floors of the quadrotor parameters (SPEC.md 3.7): far below any flying quadrotor (the
# lightest weigh a few grams, with arms of centimetres and inertias of ~1e-6 kg m^2), and far
# above the values where 1/m and 1/J turn float32 step sizes into inf (mass=1e-6 did).
MASS_FLOOR = 1e-3  # kg
LENGTH_FLOOR = 1e-3  # m
INERTIA_FLOOR = 1e-9  # kg m^2: 1 g at 1 mm
FLOOR_WHY = "below this floor no quadrotor flies, and 1/m, 1/J overflow the step"


def rotor_speed(thrust: float, kf: float = CF2X_KF) -> float:
    """Rotor speed ``sqrt(thrust / k_f)`` (rad/s for the default ``k_f`` in N/(rad/s)^2)."""
    return math.sqrt(thrust / kf)


def _quad_specs(
    mass: tuple[float, float, float],
    arm: tuple[float, float, float],
    yaw_coef: tuple[float, float, float],
    ixy: tuple[float, float, float],
    iz: tuple[float, float, float],
    drag_xy: tuple[float, float, float],
    drag_z: tuple[float, float, float],
) -> dict[str, ParamSpec]:
    """Build a quadrotor parameter table from ``(default, low, high)`` triples.

    Mass, arm and inertias have physical floors (SPEC.md 3.7); the drag's upper limit (through
    ``D/m``) and the rate loop's depend on the integrator and step (``Quadrotor.stiff_modes``).
    """
    return {
        "mass": ParamSpec(*mass, "kg", "vehicle mass m", MASS_FLOOR, False, why=FLOOR_WHY),
        "arm_length": ParamSpec(
            *arm, "m", "arm length L_arm, centre to rotor", LENGTH_FLOOR, False, why=FLOOR_WHY
        ),
        "yaw_torque_coef": ParamSpec(*yaw_coef, "m", "yaw torque per unit thrust c_τ"),
        "inertia_xy": ParamSpec(
            *ixy, "kg m^2", "roll/pitch inertia J_xy", INERTIA_FLOOR, False, why=FLOOR_WHY
        ),
        "inertia_z": ParamSpec(
            *iz, "kg m^2", "yaw inertia J_z", INERTIA_FLOOR, False, why=FLOOR_WHY
        ),
        "drag_xy": ParamSpec(*drag_xy, "N s/m", "linear drag D_xy (body x, y)", positive=False),
        "drag_z": ParamSpec(*drag_z, "N s/m", "linear drag D_z (body z)", positive=False),
    }


@dataclass(frozen=True)
class QuadrotorPreset:
    """One quadrotor parameter set: randomized table plus fixed constants.

    Attributes:
        name: preset name, the value of ``dynamics_preset``.
        params: randomized parameters (names of :class:`QuadrotorParams`), default and range.
        rate_gain: body-rate loop gain ``K`` per axis (x, y, z) [1/s].
        max_collective: upper bound ``c_max`` of the collective thrust action [units of g]
            (the lower bound is 0).
        max_body_rate: bound of the desired body rates, ``±max_body_rate`` per axis [rad/s].
        rotor_max_thrust: per-rotor thrust limit ``T_max`` [N] (used when rotor limits are on).
        rotor_limits: whether per-rotor thrust limits are on by default.
        motor_tau: motor time constant ``τ_m`` [s] to use when motor lag is enabled.
        motor_lag: whether motor lag is on by default (then ``motor_tau`` applies).
        doc: provenance notes.

    """

    name: str
    params: Mapping[str, ParamSpec]
    rate_gain: tuple[float, float, float]
    max_collective: float
    max_body_rate: float
    rotor_max_thrust: float
    rotor_limits: bool
    motor_tau: float
    motor_lag: bool = False
    doc: str = ""

    def default(self, name: str) -> float:
        """Default value of one randomized parameter."""
        return self.params[name].default

    @property
    def hover_rotor_thrust(self) -> float:
        """Per-rotor thrust at hover of the default vehicle, ``m g / 4`` [N] (g = 9.81)."""
        return self.default("mass") * GRAVITY / 4.0

    @property
    def max_total_thrust(self) -> float:
        """Total thrust with every rotor at ``T_max``, ``4 T_max`` [N]."""
        return 4.0 * self.rotor_max_thrust

    @property
    def thrust_to_weight(self) -> float:
        """Thrust-to-weight ratio of the default vehicle with rotor limits, ``4 T_max / (m g)``."""
        return self.max_total_thrust / (self.default("mass") * GRAVITY)

    @property
    def max_roll_torque(self) -> float:
        """Largest roll (= pitch) torque the X mixer allows, ``2 T_max L_arm/√2`` [N m]."""
        return 2.0 * self.rotor_max_thrust * self.default("arm_length") / math.sqrt(2.0)

    @property
    def max_yaw_torque(self) -> float:
        """Largest yaw torque the mixer allows, ``2 c_τ T_max`` [N m]."""
        return 2.0 * self.default("yaw_torque_coef") * self.rotor_max_thrust


DEFAULT_PRESET = QuadrotorPreset(
    name="default",
    params=_quad_specs(
        mass=(1.0, 0.8, 1.2),
        arm=(0.15, 0.10, 0.20),
        yaw_coef=(0.0133, 0.010, 0.0166),
        ixy=(0.01, 0.008, 0.012),
        iz=(0.02, 0.015, 0.025),
        drag_xy=(0.6, 0.5, 0.7),
        drag_z=(0.6, 0.5, 0.7),
    ),
    rate_gain=(1.0, 1.0, 1.0),
    max_collective=5.0,
    max_body_rate=3.14,
    rotor_max_thrust=4.179,
    rotor_limits=False,
    motor_tau=0.05,
    doc=(
        "The original DiffAero release's quadrotor: 1 kg, arm 0.15 m, J = diag(0.01, 0.01, "
        "0.02) kg m^2, isotropic linear drag 0.6 N s/m, unit rate gains, action c in [0, 5] g "
        "and ±3.14 rad/s. Its per-rotor limit (4.179 N, T/W 1.70398 with g = 9.81) and motor "
        "lag (0.05 s) were configured but unused there; here they are optional and off."
    ),
)

CRAZYFLIE2_PRESET = QuadrotorPreset(
    name="crazyflie2",
    params=_quad_specs(
        mass=(CF2X_MASS, 0.025, 0.032),
        arm=(CF2X_ARM, 0.0357, 0.0437),
        yaw_coef=(CF2X_YAW_TORQUE_COEF, 0.0201, 0.0302),
        ixy=(CF2X_IXX, 1.12e-5, 1.68e-5),
        iz=(CF2X_IZZ, 1.74e-5, 2.60e-5),
        drag_xy=(CF2X_DRAG_XY, 4.45e-3, 6.68e-3),
        drag_z=(CF2X_DRAG_Z, 5.00e-3, 7.50e-3),
    ),
    rate_gain=(20.0, 20.0, 10.0),
    max_collective=CF2X_THRUST_TO_WEIGHT,
    max_body_rate=3.14,
    rotor_max_thrust=CF2X_MAX_ROTOR_THRUST,
    rotor_limits=True,
    motor_tau=0.072,
    doc=(
        "Bitcraze Crazyflie 2.x as shipped by gym-pybullet-drones (CF2X): mass 0.027 kg, arm "
        "0.0397 m, J = diag(1.4e-5, 1.4e-5, 2.17e-5) kg m^2, k_f = 3.16e-10 N/RPM^2 "
        "(2.8816e-8 N/(rad/s)^2), k_m = 7.94e-12 N m/RPM^2, so c_τ = k_m/k_f = 0.0251266 m, "
        "and thrust-to-weight 2.25. That project uses g = 9.8; T_max = 2.25 m 9.8 / 4 = "
        "0.1488375 N per rotor is kept, so with g = 9.81 the T/W is 2.2477 and c_max = 2.25 "
        "slightly exceeds it (the rotor limits then clip). Drag: its rotor-speed-proportional "
        "coefficients (9.1785e-7, 10.311e-7 N s/m per rad/s) linearized at the g = 9.8 hover "
        "speed, Σω = 6060.5 rad/s: D_xy = 5.5626e-3, D_z = 6.2490e-3 N s/m. Ranges (±20 % "
        "inertia, c_τ, drag; ±10 % arm; 0.025-0.032 kg mass), the rate gains (20, 20, 10) and "
        "the motor time constant 0.072 s (RotorPy's Crazyflie value) are project choices. "
        "Other published Crazyflie identifications (inertia 9.4e-6 ... 2.4e-5 kg m^2, yaw "
        "torque ratio 0.006 ... 0.025 m) lie partly outside these ranges; widen them with "
        "dynamics_params if needed."
    ),
)

PRESETS: dict[str, QuadrotorPreset] = {p.name: p for p in (DEFAULT_PRESET, CRAZYFLIE2_PRESET)}


def get_preset(name: str) -> QuadrotorPreset:
    """Return the quadrotor preset called ``name`` (``"default"`` or ``"crazyflie2"``)."""
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown dynamics_preset {name!r}; valid presets: {sorted(PRESETS)}"
        ) from None
