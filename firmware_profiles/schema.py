"""Frozen dataclasses describing one vehicle: the shared truth used by simplant and flightsvc.

Units are in every field name (``_kg``, ``_m``, ``_s``, ``_n``, ``_nm``, ...).  Frames: body FRD, world NED
(see :mod:`firmware_profiles.frames`).  The loader (:mod:`firmware_profiles.loader`) builds these from TOML
and validates them; nothing here does I/O.

Split of knowledge:

* ``vehicle``, ``geometry``, ``autopilot``, ``sensors``, ``sim``: what both sides may know (nominal mass and
  inertia, rotor layout and hence the allocation matrix, the onboard controller's parameters).
* ``plant``: the simulated vehicle's *true* actuator and aerodynamic behaviour (motor lag, thrust
  coefficient, command -> thrust curve, drag).  simplant uses it; flightsvc only uses ``plant.command`` as
  the nominal curve until an identified calibration replaces it (issue 5).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import Literal

import numpy as np

from .delta_arm import DeltaArm

GRAVITY_M_S2 = 9.80665
"""Standard gravity (PX4's CONSTANTS_ONE_G)."""

Vec3 = tuple[float, float, float]

SpinDirection = Literal["cw", "ccw"]
"""Rotor spin seen from above.  A CCW rotor's reaction torque turns the body clockwise seen from above,
i.e. positive yaw in FRD."""


@dataclass(frozen=True)
class Rotor:
    pos_frd_m: Vec3
    """Rotor hub position relative to the centre of mass, body FRD."""
    direction: SpinDirection
    axis_frd: Vec3 = (0.0, 0.0, -1.0)
    """Unit thrust direction in FRD (up is -z)."""

    @property
    def yaw_sign(self) -> float:
        """+1 for a CCW rotor (its reaction torque is positive yaw in FRD), -1 for CW."""
        return 1.0 if self.direction == "ccw" else -1.0


@dataclass(frozen=True)
class Geometry:
    frame: str
    """``quad_x``, ``quad_plus``, ... (informative; the rotors are the truth)."""
    rotors: tuple[Rotor, ...]
    """In the autopilot's motor order (PX4's order for PX4 profiles, the Crazyflie's M1..M4 for it)."""
    moment_ratio_m: float
    """Yaw reaction moment per newton of rotor thrust (N m / N), nominal; shared by allocation and plant."""

    @property
    def n_rotors(self) -> int:
        return len(self.rotors)

    @property
    def effectiveness(self) -> np.ndarray:
        """(4, n) read-only allocation matrix of this geometry (:func:`effectiveness_of`)."""
        return effectiveness_of(self)


@lru_cache(maxsize=64)
def effectiveness_of(geometry: Geometry) -> np.ndarray:
    """(4, n) read-only effectiveness matrix: per-rotor thrust (N) -> ``[thrust_n up, tau_x, tau_y, tau_z]``
    (FRD), conventions in :mod:`firmware_profiles.allocation` (which re-exports it as
    ``effectiveness_matrix``).  Computed once per geometry, with NumPy only, so a profile loads and
    validates without the compiled kernels."""
    n = geometry.n_rotors
    B = np.zeros((4, n))
    for i, rotor in enumerate(geometry.rotors):
        r = np.asarray(rotor.pos_frd_m, dtype=float)
        a = np.asarray(rotor.axis_frd, dtype=float)
        a = a / np.linalg.norm(a)
        km = rotor.yaw_sign * geometry.moment_ratio_m
        moment = np.cross(r, a) - km * a
        B[0, i] = -a[2]
        B[1:, i] = moment
    B.setflags(write=False)
    return B


@dataclass(frozen=True)
class VehicleInfo:
    name: str
    description: str
    mass_kg: float
    inertia_kg_m2: tuple[Vec3, Vec3, Vec3]
    """Full 3x3 inertia about the centre of mass in FRD."""
    max_total_thrust_n: float
    """Sum of the rotors' thrust at full command (derived from the plant curve if not given)."""
    max_torque_nm: Vec3 | None = None
    """Controller-side torque limits where a paper gives them (e.g. 7 N m), else None."""

    @property
    def inertia(self) -> np.ndarray:
        return np.array(self.inertia_kg_m2, dtype=float)


@dataclass(frozen=True)
class CommandCurve:
    """Motor command -> static thrust of one rotor, the plant's true curve.

    The autopilot speaks a normalized command ``u`` in [0, 1] (what MAVLink and PX4 call normalized motor
    output); ``raw = raw_min + u * (raw_max - raw_min)`` is the vehicle's real command (Crazyflie 16-bit
    thrust, PWM in microseconds, or ``normalized`` itself).
    """

    raw_unit: str
    """``crazyflie_u16``, ``pwm_us`` or ``normalized``."""
    raw_min: float
    raw_max: float
    thrust_poly_raw_n: tuple[float, ...]
    """Thrust in N as a polynomial of the raw command, ascending powers (c0 + c1 raw + c2 raw^2 ...)."""
    idle_raw: float
    """At or below this raw command the motor is stopped (zero thrust)."""

    def normalized_to_raw(self, u: float | np.ndarray) -> float | np.ndarray:
        return self.raw_min + np.clip(u, 0.0, 1.0) * (self.raw_max - self.raw_min)

    def raw_to_normalized(self, raw: float | np.ndarray) -> float | np.ndarray:
        return np.clip((raw - self.raw_min) / (self.raw_max - self.raw_min), 0.0, 1.0)

    def thrust_n(self, u: float | np.ndarray) -> float | np.ndarray:
        """True static thrust of one rotor (N) at normalized command ``u`` (clipped to [0, 1])."""
        raw = self.normalized_to_raw(u)
        t = np.polynomial.polynomial.polyval(raw, self.thrust_poly_raw_n)
        return np.where(raw <= self.idle_raw, 0.0, np.maximum(t, 0.0))

    @cached_property
    def _inverse_table(self) -> tuple[np.ndarray, np.ndarray]:
        u = np.linspace(0.0, 1.0, 4097)
        t = np.maximum.accumulate(self.thrust_n(u))  # monotonic by construction (validated on load)
        return t, u

    @property
    def max_thrust_n(self) -> float:
        return float(self.thrust_n(1.0))

    def u_for_thrust(self, thrust_n: float | np.ndarray) -> float | np.ndarray:
        """Inverse of :meth:`thrust_n`: the smallest normalized command giving ``thrust_n`` (saturates at
        0 and 1; accurate to ~1e-6 in u by interpolation on a dense table)."""
        t, u = self._inverse_table
        return np.interp(thrust_n, t, u)


@dataclass(frozen=True)
class MotorModel:
    time_constant_s: float
    """First-order lag of the rotor speed."""
    thrust_coefficient_n_s2: float
    """k_f in T = k_f * omega^2 (N / (rad/s)^2)."""
    max_speed_rad_s: float


@dataclass(frozen=True)
class Drag:
    linear_n_per_m_s: Vec3
    """Body-axis linear drag, force = -c * v_air (FRD)."""
    quadratic_n_per_m2_s2: Vec3
    """Body-axis quadratic drag, force = -c * v_air * |v_air| (FRD)."""
    angular_damping_nm_per_rad_s: Vec3


@dataclass(frozen=True)
class Plant:
    motor: MotorModel
    command: CommandCurve
    drag: Drag
    battery_cells: int = 0
    """0: no battery model."""


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations (1 sigma) and constant biases of the vehicle's sensors."""

    pos_noise_m: float
    vel_noise_m_s: float
    att_noise_rad: float
    gyro_noise_rad_s: float
    accel_noise_m_s2: float
    gyro_bias_rad_s: Vec3 = (0.0, 0.0, 0.0)
    accel_bias_m_s2: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ParamValue:
    """One autopilot parameter (PX4 name), with its MAVLink type and unit."""

    name: str
    value: float
    type: Literal["float", "int32"]
    unit: str
    source: str


@dataclass(frozen=True)
class CrazyflieGains:
    """The Crazyflie firmware's attitude (outer) and rate (inner) PID, 500 Hz (controller_pid).

    Units are the firmware's: the attitude PID takes Euler angle errors in **degrees** and outputs a rate
    setpoint in **deg/s** (kp in (deg/s)/deg, ki in (deg/s)/(deg s), kd in (deg/s)/(deg/s)); the rate PID
    takes rate errors in deg/s and outputs int16 **command units** (saturated to +-32767) that
    power_distribution mixes into the uint16 motor commands (legacy quad X mixer: roll and pitch halved,
    ``m1 = thrust - r/2 + p/2 + yaw`` ..., M1 front-right).  Integration limits in the same units as the
    integral term (deg s for the attitude loop, deg for the rate loop).
    """

    rate_hz: float
    roll_kp: float
    roll_ki: float
    roll_kd: float
    pitch_kp: float
    pitch_ki: float
    pitch_kd: float
    yaw_kp: float
    yaw_ki: float
    yaw_kd: float
    rollrate_kp: float
    rollrate_ki: float
    rollrate_kd: float
    pitchrate_kp: float
    pitchrate_ki: float
    pitchrate_kd: float
    yawrate_kp: float
    yawrate_ki: float
    yawrate_kd: float
    roll_i_limit: float = 20.0
    pitch_i_limit: float = 20.0
    yaw_i_limit: float = 360.0
    rollrate_i_limit: float = 33.3
    pitchrate_i_limit: float = 33.3
    yawrate_i_limit: float = 166.7


@dataclass(frozen=True)
class Autopilot:
    kind: Literal["px4", "crazyflie"]
    """``px4``: PX4 cascade at the rates below; ``crazyflie``: PX4 position/velocity loops with the
    Crazyflie firmware's attitude and rate PID at ``crazyflie.rate_hz`` underneath."""
    params: Mapping[str, ParamValue]
    """PX4 parameters served over MAVLink and read by the onboard cascade (MPC_*, MC_*, COM_*, ...)."""
    position_rate_hz: float = 50.0
    attitude_rate_hz: float = 250.0
    rate_rate_hz: float = 1000.0
    crazyflie: CrazyflieGains | None = None


@dataclass(frozen=True)
class Sim:
    physics_rate_hz: float = 1000.0


@dataclass(frozen=True)
class Px4Hil:
    """How real PX4 firmware flies this plant through PX4's simulator MAVLink API (``simplant hil``).

    ``motor_outputs[i]`` is the PX4 actuator output (1-based: Motor n, ``PWM_MAIN_FUNCn = 100 + n``,
    ``HIL_ACTUATOR_CONTROLS.controls[n - 1]``) that drives the profile's rotor ``i`` (profile order);
    the CA_ROTOR geometry printed for PX4 follows PX4's output order."""

    sim_model: str
    """``PX4_SIM_MODEL`` of the SITL airframe that runs simulator_mavlink (e.g. ``none_iris``)."""
    sys_autostart: int
    """Its ``SYS_AUTOSTART`` (``PX4_SYS_AUTOSTART``); must not be a SIH (0, 1100-series) or Gazebo one."""
    motor_outputs: tuple[int, ...]
    imu_rate_hz: float = 250.0
    """HIL_SENSOR (IMU) rate: one lockstep step; PX4 SITL's IMU_INTEG_RATE default is 250 Hz."""
    gps_rate_hz: float = 10.0
    mag_rate_hz: float = 50.0
    baro_rate_hz: float = 50.0
    params: Mapping[str, ParamValue] = field(default_factory=dict)
    """Extra PX4 parameters for the HIL airframe (on top of the derived geometry and autopilot.params)."""


@dataclass(frozen=True)
class Profile:
    vehicle: VehicleInfo
    geometry: Geometry
    plant: Plant
    sensors: SensorNoise
    autopilot: Autopilot
    sim: Sim
    sources: Mapping[str, str] = field(default_factory=dict)
    """Dotted key (``vehicle.mass_kg``) -> where the value comes from (paper, datasheet, chosen...)."""
    path: str = ""
    """File the profile was loaded from."""
    px4_hil: Px4Hil | None = None
    """``[px4_hil]``: the PX4 airframe and parameters for hardware/software in the loop, if given."""
    arm: DeltaArm | None = None
    """The Delta arm under the base (``[arm]`` section, :mod:`firmware_profiles.delta_arm`), else None.
    With an arm, ``vehicle.mass_kg`` / ``inertia`` describe the whole vehicle with the arm at its home pose
    and no payload (what a controller knows); the plant splits them (``delta_arm.base_rigid_body``)."""

    @property
    def name(self) -> str:
        return self.vehicle.name

    @property
    def hover_thrust_n(self) -> float:
        return self.vehicle.mass_kg * GRAVITY_M_S2
