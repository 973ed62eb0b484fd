"""The controller plug-in contract: one step shape for every controller.

``step(state, reference, dt_s) -> Command`` -- pure, no I/O, no clock, no asyncio (PX4's
``PositionControl`` is the model).  A command with any non-finite number is invalid: the runner falls back
to a position-hold setpoint and logs the event (``Command.is_finite``).

Optional declarations a controller class may make (the runner reads them; none is a special case):

* ``rate_hz``: the rate it must be stepped at (the service then runs the loop at that rate, or refuses one
  it cannot keep); absent or None: the caller's rate.
* ``preview``: a :class:`PreviewRequest`; the runner then calls ``step(state, reference, dt_s,
  preview=ReferencePreview)`` with the trajectory sampled over that horizon (its analytic form, the same
  frames and units as :class:`Reference`; the first row is ``reference`` itself when the horizon starts at 0).
* ``command_kind``: the :class:`Command` kind ``step`` returns (required; :data:`COMMAND_KINDS`).

Frames and units are in the names: world NED, body FRD, quaternions ``[w, x, y, z]`` FRD -> NED, SI units,
``t_us`` in the vehicle's microseconds since boot.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np


def _f(a: Any) -> np.ndarray:
    return np.asarray(a, dtype=float)


@dataclass(frozen=True)
class VehicleState:
    """The state estimate a controller sees."""

    t_us: int
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    q_frd2ned: np.ndarray
    rates_frd_rad_s: np.ndarray
    acc_ned_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Estimated acceleration (without gravity), if the estimator gives one."""
    disturbance_acc_ned_m_s2: np.ndarray | None = None
    """Lumped disturbance estimate (ESO Delta_v), if the estimator gives one."""
    disturbance_ang_acc_frd_rad_s2: np.ndarray | None = None
    """Lumped angular disturbance estimate (ESO Delta_omega), if any."""

    @staticmethod
    def hover_at(pos_ned_m: Any, t_us: int = 0, yaw_rad: float = 0.0) -> VehicleState:
        from firmware_profiles.frames import euler_to_quat

        return VehicleState(t_us, _f(pos_ned_m), np.zeros(3), euler_to_quat(0.0, 0.0, yaw_rad), np.zeros(3))


@dataclass(frozen=True)
class Reference:
    """The trajectory's value at one instant (analytic derivatives)."""

    t_us: int
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    acc_ned_m_s2: np.ndarray
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    jerk_ned_m_s3: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @staticmethod
    def hold(pos_ned_m: Any, t_us: int = 0, yaw_rad: float = 0.0) -> Reference:
        return Reference(t_us, _f(pos_ned_m), np.zeros(3), np.zeros(3), yaw_rad, 0.0)


@dataclass(frozen=True)
class PreviewRequest:
    """The reference horizon a controller asks for: ``count`` points ``step_s`` apart starting at the
    current tick (``step_s=0.1, count=20``: now .. now + 1.9 s), or explicit offsets ``times_s`` (s from
    now, non-decreasing)."""

    step_s: float = 0.0
    count: int = 0
    times_s: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.times_s is not None:
            t = tuple(float(x) for x in self.times_s)
            if not t or not all(np.isfinite(t)) or bool(np.any(np.diff(t) < 0.0)) or t[0] < 0.0:
                raise ValueError(f"preview times_s must be finite, >= 0 and non-decreasing, got {self.times_s!r}")
            object.__setattr__(self, "times_s", t)
        elif not (int(self.count) == self.count and self.count >= 1 and np.isfinite(self.step_s)
                  and self.step_s > 0.0):
            raise ValueError(f"preview needs count >= 1 and step_s > 0 (or times_s), got {self}")

    def offsets_s(self) -> np.ndarray:
        """Offsets from the current trajectory time, s."""
        if self.times_s is not None:
            return np.array(self.times_s, dtype=float)
        return np.arange(int(self.count), dtype=float) * float(self.step_s)


@dataclass(frozen=True)
class ReferencePreview:
    """The reference over a horizon: row ``i`` is the trajectory at ``t_us[i]`` (what ``Reference`` gives at
    that instant, stacked)."""

    t_us: np.ndarray
    """(N,) int64, the same clock as ``Reference.t_us``."""
    pos_ned_m: np.ndarray
    """(N, 3)"""
    vel_ned_m_s: np.ndarray
    acc_ned_m_s2: np.ndarray
    yaw_rad: np.ndarray
    """(N,)"""
    yaw_rate_rad_s: np.ndarray
    jerk_ned_m_s3: np.ndarray

    @staticmethod
    def stack(refs: list[Reference]) -> ReferencePreview:
        return ReferencePreview(
            np.array([r.t_us for r in refs], dtype=np.int64), np.array([r.pos_ned_m for r in refs], dtype=float),
            np.array([r.vel_ned_m_s for r in refs], dtype=float), np.array([r.acc_ned_m_s2 for r in refs], dtype=float),
            np.array([r.yaw_rad for r in refs], dtype=float), np.array([r.yaw_rate_rad_s for r in refs], dtype=float),
            np.array([r.jerk_ned_m_s3 for r in refs], dtype=float))

    def __len__(self) -> int:
        return int(self.t_us.shape[0])

    def at(self, i: int) -> Reference:
        """Row ``i`` as a :class:`Reference`."""
        return Reference(int(self.t_us[i]), self.pos_ned_m[i].copy(), self.vel_ned_m_s[i].copy(),
                         self.acc_ned_m_s2[i].copy(), float(self.yaw_rad[i]), float(self.yaw_rate_rad_s[i]),
                         self.jerk_ned_m_s3[i].copy())


def sample_preview(trajectory: Any, t_s: float, request: PreviewRequest) -> ReferencePreview:
    """The preview of ``trajectory`` at trajectory time ``t_s``: its ``preview(times_s)`` when it has one,
    else its ``sample`` at each time."""
    times = float(t_s) + request.offsets_s()
    fn = getattr(trajectory, "preview", None)
    if fn is not None:
        return fn(times)
    return ReferencePreview.stack([trajectory.sample(float(t)) for t in times])


class Command:
    """Base of the four command kinds.  ``kind`` names the MAVLink path the runner uses."""

    kind: ClassVar[str] = ""

    def arrays(self) -> tuple[Any, ...]:
        raise NotImplementedError

    def is_finite(self) -> bool:
        return all(bool(np.all(np.isfinite(np.asarray(a, dtype=float)))) for a in self.arrays())


@dataclass(frozen=True)
class PositionTarget(Command):
    """Position + velocity + acceleration feed-forward for the vehicle's onboard cascade
    (SET_POSITION_TARGET_LOCAL_NED).  ``None`` fields are not sent (PX4 type_mask ignores them)."""

    kind: ClassVar[str] = "position"
    pos_ned_m: np.ndarray | None
    vel_ned_m_s: np.ndarray | None = None
    acc_ned_m_s2: np.ndarray | None = None
    yaw_rad: float | None = 0.0
    yaw_rate_rad_s: float | None = None

    def arrays(self) -> tuple[Any, ...]:
        return tuple(a for a in (self.pos_ned_m, self.vel_ned_m_s, self.acc_ned_m_s2, self.yaw_rad,
                                 self.yaw_rate_rad_s) if a is not None)


@dataclass(frozen=True)
class AttitudeThrust(Command):
    """Attitude + collective thrust (SET_ATTITUDE_TARGET with a quaternion).  Thrust in newtons; the
    runner maps it to the vehicle's normalized thrust through the thrust mapping."""

    kind: ClassVar[str] = "attitude"
    q_frd2ned: np.ndarray
    thrust_n: float
    yaw_rate_ff_rad_s: float = 0.0

    def arrays(self) -> tuple[Any, ...]:
        return (self.q_frd2ned, self.thrust_n, self.yaw_rate_ff_rad_s)


@dataclass(frozen=True)
class RatesThrust(Command):
    """Body rates + collective thrust (SET_ATTITUDE_TARGET with body rates)."""

    kind: ClassVar[str] = "rates"
    rates_frd_rad_s: np.ndarray
    thrust_n: float

    def arrays(self) -> tuple[Any, ...]:
        return (self.rates_frd_rad_s, self.thrust_n)


@dataclass(frozen=True)
class ThrustTorques(Command):
    """Collective thrust (N, along body -z) + body torques (N m, FRD).  The runner allocates them to
    per-rotor thrusts with the profile's allocation matrix and to per-motor commands with the thrust
    mapping (simplant's SET_ACTUATOR_CONTROL_TARGET extension; refused against a real PX4)."""

    kind: ClassVar[str] = "thrust_torques"
    thrust_n: float
    torque_frd_nm: np.ndarray

    def arrays(self) -> tuple[Any, ...]:
        return (self.thrust_n, self.torque_frd_nm)


COMMAND_KINDS = (PositionTarget.kind, AttitudeThrust.kind, RatesThrust.kind, ThrustTorques.kind)
"""Every command kind (the MAVLink paths the runner has)."""


@runtime_checkable
class Controller(Protocol):
    """Every controller implements this.  Constructed with the vehicle profile (nominal mass, inertia,
    allocation limits) and keyword gains; no I/O in the constructor or anywhere else."""

    name: str
    command_kind: str
    """The ``Command.kind`` its ``step`` returns (the runner checks the vehicle can take it)."""

    def reset(self, state: VehicleState, reference: Reference) -> None:
        """Clear integrators and filters; called once before the first step and after a fallback."""
        ...

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> Command:
        ...

    def internals(self) -> Mapping[str, Any]:
        """JSON-able snapshot of the last step's internals (errors, integrators, saturation), logged."""
        ...

    def config(self) -> Mapping[str, Any]:
        """JSON-able gains and parameters, written into the run's metadata."""
        ...
