"""A scenario's initial state: where a run starts when it starts in the air (shared by both sides).

The papers' simulations start from a given state in flight (the CBF-QP paper: p0 = [3, 1, 0], eta0 =
[-0.5, 0.6, 0.7], omega0 = [1, 1, 0]; the SSA-MPC-SMC paper: eta(0) = (0, 5, 0, 0, 0, 0)), not from the
ground.  ``simplant serve --initial-state SPEC`` boots the vehicle armed, airborne and *held* at exactly this
state (a test rig's hook: the physics does not run, the rotors turn at hover speed) until it enters OFFBOARD;
then it is released, so the scenario's t = 0 is the start of offboard control and nothing moves before it.
The service passes the same spec (``FlightService.simulate(initial_state=...)``, ``flightsvc fly
--initial-state``) and then skips the takeoff.

Spec syntax (keys optional, numbers separated by ``/``)::

    pos_ned_m=3/-1/-2,vel_ned_m_s=0/0/0,euler_rad=-0.5/0.6/0.7,rates_frd_rad_s=1/1/0

``euler_rad`` is (roll, pitch, yaw) of FRD relative to NED (ZYX), as :func:`frames.euler_to_quat`.  A paper's
z-up state is placed with :meth:`InitialState.from_paper` (the trajectories' reading of those worlds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .specs import Param, SpecError, parse_spec

__all__ = ["INITIAL_STATE_PARAMS", "InitialState", "parse_initial_state"]

INITIAL_STATE_PARAMS = (
    Param("pos_ned_m", tuple, (0.0, 0.0, -1.0), "m", "position, NED (down negative is up)"),
    Param("vel_ned_m_s", tuple, (0.0, 0.0, 0.0), "m/s", "velocity, NED"),
    Param("euler_rad", tuple, (0.0, 0.0, 0.0), "rad", "roll/pitch/yaw, FRD relative to NED (ZYX)"),
    Param("rates_frd_rad_s", tuple, (0.0, 0.0, 0.0), "rad/s", "body rates, FRD"),
)
_BY_NAME = {p.name: p for p in INITIAL_STATE_PARAMS}
MAX_ABS_POS_M = 10_000.0
MAX_SPEED_M_S = 100.0
MAX_RATE_RAD_S = 50.0


@dataclass(frozen=True)
class InitialState:
    """The exact state a held vehicle starts from (NED world, FRD body, SI units)."""

    pos_ned_m: tuple[float, float, float] = (0.0, 0.0, -1.0)
    vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rates_frd_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for p in INITIAL_STATE_PARAMS:
            v = tuple(float(x) for x in getattr(self, p.name))
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                raise SpecError(f"initial state: {p.name} needs 3 finite numbers, got {getattr(self, p.name)!r}")
            object.__setattr__(self, p.name, v)
        if max(abs(x) for x in self.pos_ned_m) > MAX_ABS_POS_M:
            raise SpecError(f"initial state: pos_ned_m={self.pos_ned_m} is beyond {MAX_ABS_POS_M:g} m")
        if self.pos_ned_m[2] >= 0.0:
            raise SpecError(f"initial state: pos_ned_m down={self.pos_ned_m[2]:g} m must be above the ground (< 0)")
        if math.hypot(*self.vel_ned_m_s) > MAX_SPEED_M_S:
            raise SpecError(f"initial state: |vel_ned_m_s| above {MAX_SPEED_M_S:g} m/s")
        if max(abs(x) for x in self.rates_frd_rad_s) > MAX_RATE_RAD_S:
            raise SpecError(f"initial state: rates_frd_rad_s above {MAX_RATE_RAD_S:g} rad/s")
        if abs(self.euler_rad[1]) >= math.pi / 2:
            raise SpecError(f"initial state: pitch {self.euler_rad[1]:g} rad must be within (-pi/2, pi/2)")

    def q_frd2ned(self) -> np.ndarray:
        from .frames import euler_to_quat

        return np.asarray(euler_to_quat(*self.euler_rad), dtype=float)

    def spec(self) -> str:
        """The spec string that parses back to this state."""
        return ",".join(f"{p.name}={p.format(getattr(self, p.name))}" for p in INITIAL_STATE_PARAMS)

    @classmethod
    def from_paper(cls, pos_m: tuple[float, float, float], origin_ned_m: tuple[float, float, float],
                   vel_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
                   euler_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
                   rates_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> InitialState:
        """A state given in a paper's z-up world, read as trajectories.py reads the papers' curves (ENU: x
        east, y north, z up; body FLU), with the paper's origin at ``origin_ned_m`` -- the same placement as
        a trajectory with ``origin_ned_m``, so a paper's initial state and reference agree."""
        from .frames import R_enu2ned, euler_enu_to_ned, flu_to_frd

        p = np.asarray(origin_ned_m, float) + R_enu2ned @ np.asarray(pos_m, float)
        v = R_enu2ned @ np.asarray(vel_m_s, float)
        rates = flu_to_frd(np.asarray(rates_rad_s, float))
        return cls(tuple(p), tuple(v), euler_enu_to_ned(euler_rad), tuple(rates))  # type: ignore[arg-type]


def parse_initial_state(spec: str | InitialState | None) -> InitialState | None:
    """``"pos_ned_m=3/-1/-2,euler_rad=..."`` (or an :class:`InitialState`, or None) -> InitialState;
    a bad key or value raises :class:`SpecError` (one line, naming it)."""
    if spec is None or isinstance(spec, InitialState):
        return spec
    if not isinstance(spec, str) or not spec.strip():
        raise SpecError(f"initial state: empty spec {spec!r}")
    _, raw = parse_spec("initial_state:" + spec.strip(), "initial state")
    vals = {}
    for k, v in raw.items():
        p = _BY_NAME.get(k)
        if p is None:
            raise SpecError(f"initial state: unknown key {k!r} (valid: {', '.join(_BY_NAME)})")
        vals[k] = p.parse(v, "initial state")
    return InitialState(**vals)
