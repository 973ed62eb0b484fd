"""The comparison paper's 12-state hover-linearized quadcopter model and the frame boundary.

Paper (PID/LQR/LQI/MPC comparison, "System Modeling"): world z-up (x, y, z up), body FLU-like,
ZYX Euler angles ``R = Rz(psi) Ry(theta) Rx(phi)``, state

    X = [x, xd, y, yd, z, zd, phi, phid, theta, thetad, psi, psid],   U = [U1, U2, U3, U4]

(total thrust N, roll / pitch / yaw torque N m).  Hover linearization (phi = theta = psi = 0, body rates =
Euler rates):

    xdd = g * theta,   ydd = -g * phi,   zdd = U1 / m (- g, handled by u_des = m g),
    phidd = U2 / Ixx,  thetadd = U3 / Iyy,  psidd = U4 / Izz.

**Typo in the paper's A matrix**: it prints ``mg`` / ``-mg`` in the x/y acceleration rows, in the
columns of the angle *rates*.  Linearizing its own nonlinear model
``xdd = U1/m (cos phi sin theta cos psi + sin phi sin psi)`` at hover (U1 = m g) gives ``g * theta`` and
``-g * phi`` (acceleration, not force, and on the angles).  :func:`hover_linear_model` uses the physically
right entries.

Our world is NED and our body FRD.  The paper's z-up world is taken as **ENU** and its body as **FLU**; the
conversion happens once, here, with :mod:`firmware_profiles.frames` (``ned_to_enu``, ``frd_to_flu``,
``q_frd2ned_to_q_flu2enu``).  Torques go back with ``flu_to_frd``.  The hover model is linearized at
``psi = 0``; to use it at any heading the controllers express horizontal errors in the *heading frame*
(world ENU rotated by the current yaw), where the linearization holds exactly for the yaw part.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from firmware_profiles.frames import (
    GRAVITY_M_S2,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    q_frd2ned_to_q_flu2enu,
    quat_to_euler,
)

from ._kernels.paper_frames import (
    paper_inputs_kernel,
    paper_inputs_list,
    paper_reference_list,
    paper_state_list,
)
from ._util import f64
from .base import Reference, VehicleState

__all__ = [
    "PAPER_VEHICLE",
    "NominalVehicle",
    "PaperReference",
    "PaperState",
    "augment_integral",
    "care_residual",
    "hover_input_matrix",
    "hover_linear_model",
    "lqr_gain",
    "nominal_vehicle",
    "paper_inputs_kernel",
    "paper_inputs_list",
    "paper_reference",
    "paper_reference_list",
    "paper_state",
    "paper_state_list",
    "to_heading_frame",
    "torque_flu_to_frd",
    "wrap_pi",
]

N_STATES = 12
N_INPUTS = 4
# Indices into the paper's state vector.
IX, IXD, IY, IYD, IZ, IZD, IPHI, IPHID, ITHETA, ITHETAD, IPSI, IPSID = range(12)


@dataclass(frozen=True)
class NominalVehicle:
    """What a controller may know about the vehicle: nominal mass, diagonal inertia, limits."""

    mass_kg: float
    inertia_diag_kg_m2: tuple[float, float, float]
    max_total_thrust_n: float
    max_torque_nm: tuple[float, float, float]
    name: str = ""

    def __post_init__(self) -> None:
        if not (self.mass_kg > 0.0 and all(i > 0.0 for i in self.inertia_diag_kg_m2)):
            raise ValueError(f"NominalVehicle: mass and inertia must be > 0, got {self.mass_kg}, "
                             f"{self.inertia_diag_kg_m2}")
        if not (self.max_total_thrust_n > self.mass_kg * GRAVITY_M_S2):
            raise ValueError(f"NominalVehicle: max_total_thrust_n {self.max_total_thrust_n} N cannot hover "
                             f"{self.mass_kg} kg")

    @property
    def hover_thrust_n(self) -> float:
        return self.mass_kg * GRAVITY_M_S2

    @staticmethod
    def from_profile(profile: Any) -> NominalVehicle:
        """From a :class:`firmware_profiles.schema.Profile` (uses ``vehicle.*``).  The torque limit is what
        the rotors can give (one side of rotors at full thrust, the other off; yaw: half the rotors at full
        thrust times the moment ratio), or the profile's ``max_torque_nm`` where that is smaller: a
        controller-side limit above the physical one (quad_1p25kg: the paper's 7 N m vs 1.56 / 0.2 N m)
        would let the controller believe in torque the allocation then cuts, with its integrators running."""
        v = profile.vehicle
        inertia = np.asarray(v.inertia, dtype=float)
        max_t = float(v.max_total_thrust_n)
        rotors = profile.geometry.rotors
        n = len(rotors)
        per = max_t / n
        tx = sum(abs(r.pos_frd_m[1]) for r in rotors if r.pos_frd_m[1] > 0.0) * per
        ty = sum(abs(r.pos_frd_m[0]) for r in rotors if r.pos_frd_m[0] > 0.0) * per
        tz = profile.geometry.moment_ratio_m * per * max(1, n // 2)
        tau = (max(tx, 1e-6), max(ty, 1e-6), max(tz, 1e-6))
        if v.max_torque_nm is not None:
            tau = tuple(min(float(a), b) for a, b in zip(v.max_torque_nm, tau, strict=True))
        return NominalVehicle(float(v.mass_kg), (float(inertia[0, 0]), float(inertia[1, 1]),
                                                 float(inertia[2, 2])), max_t, tau, str(v.name))  # type: ignore[arg-type]


PAPER_VEHICLE = NominalVehicle(1.25, (0.0115, 0.0115, 0.0216), 25.0, (7.0, 7.0, 7.0), "quad_1p25kg")
"""The comparison paper's vehicle: 1.25 kg, total thrust <= 25 N, torques <= 7 N m.  The paper does not print
its inertia; the quad_1p25kg profile's 0.0115/0.0115/0.0216 kg m^2 is used (so scaling is the identity
there).  Gains and weights are *specified* for this vehicle; controllers with ``scale_to_vehicle=True`` rescale them to the profile's
mass and inertia so the closed loop (in accelerations) is the same on every vehicle."""


def nominal_vehicle(profile: Any = None, **overrides: Any) -> NominalVehicle:
    """Accept a Profile, a NominalVehicle, or keyword ``mass_kg=..., inertia_diag_kg_m2=...`` overrides."""
    if isinstance(profile, NominalVehicle):
        base = profile
    elif profile is not None and hasattr(profile, "vehicle"):
        base = NominalVehicle.from_profile(profile)
    elif profile is None:
        if "mass_kg" not in overrides:
            raise TypeError("controller needs a profile (firmware_profiles Profile or NominalVehicle) "
                            "or mass_kg=, inertia_diag_kg_m2=, max_total_thrust_n=, max_torque_nm=")
        m = float(overrides["mass_kg"])
        base = NominalVehicle(m, tuple(overrides.get("inertia_diag_kg_m2", PAPER_VEHICLE.inertia_diag_kg_m2)),
                              float(overrides.get("max_total_thrust_n", 2.0 * m * GRAVITY_M_S2)),
                              tuple(overrides.get("max_torque_nm", (7.0, 7.0, 7.0))))
        return base
    else:
        raise TypeError(f"not a profile: {profile!r}")
    fields = {k: overrides[k] for k in ("mass_kg", "inertia_diag_kg_m2", "max_total_thrust_n",
                                        "max_torque_nm") if k in overrides}
    if fields:
        d = {"mass_kg": base.mass_kg, "inertia_diag_kg_m2": base.inertia_diag_kg_m2,
             "max_total_thrust_n": base.max_total_thrust_n, "max_torque_nm": base.max_torque_nm,
             "name": base.name}
        d.update(fields)
        d["inertia_diag_kg_m2"] = tuple(float(x) for x in d["inertia_diag_kg_m2"])
        d["max_torque_nm"] = tuple(float(x) for x in d["max_torque_nm"])
        base = NominalVehicle(**d)
    return base


def hover_linear_model(mass_kg: float, inertia_diag_kg_m2: tuple[float, float, float],
                       g_m_s2: float = GRAVITY_M_S2) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the paper's 12-state model, with the x/y acceleration entries corrected to
    ``g * theta`` and ``-g * phi`` (the paper prints ``mg`` in the rate columns; see the module doc)."""
    A = np.zeros((N_STATES, N_STATES))
    for pos, vel in ((IX, IXD), (IY, IYD), (IZ, IZD), (IPHI, IPHID), (ITHETA, ITHETAD), (IPSI, IPSID)):
        A[pos, vel] = 1.0
    A[IXD, ITHETA] = g_m_s2
    A[IYD, IPHI] = -g_m_s2
    return A, hover_input_matrix(mass_kg, inertia_diag_kg_m2)


def hover_input_matrix(mass_kg: float, inertia_diag_kg_m2: tuple[float, float, float]) -> np.ndarray:
    B = np.zeros((N_STATES, N_INPUTS))
    B[IZD, 0] = 1.0 / mass_kg
    B[IPHID, 1] = 1.0 / inertia_diag_kg_m2[0]
    B[ITHETAD, 2] = 1.0 / inertia_diag_kg_m2[1]
    B[IPSID, 3] = 1.0 / inertia_diag_kg_m2[2]
    return B


def augment_integral(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's LQI augmentation: ``X_I' = -C X~`` with ``C`` picking x, y, z;
    ``A_bar = [[A, 0], [-C, 0]]``, ``B_bar = [[B], [0]]``."""
    n, m = B.shape
    C = np.zeros((3, n))
    C[0, IX] = C[1, IY] = C[2, IZ] = 1.0
    Ab = np.zeros((n + 3, n + 3))
    Ab[:n, :n] = A
    Ab[n:, :n] = -C
    Bb = np.zeros((n + 3, m))
    Bb[:n, :] = B
    return Ab, Bb


_GAINS: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
"""Solved LQR problems by their matrices' bytes: a campaign builds the same controller for every run."""


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time LQR: P from the CARE ``A'P + PA - PBR^-1B'P + Q = 0`` (scipy), ``K = R^-1 B' P``.
    Each call returns new arrays (a repeated problem is solved once per process)."""
    mats = [np.ascontiguousarray(m, dtype=np.float64) for m in (A, B, Q, R)]
    key = b"|".join(repr(m.shape).encode() + m.tobytes() for m in mats)
    hit = _GAINS.get(key)
    if hit is None:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
        K = np.linalg.solve(R, B.T @ P)
        if len(_GAINS) >= 64:
            _GAINS.clear()
        hit = _GAINS[key] = (K.copy(), P.copy())
    return hit[0].copy(), hit[1].copy()


def care_residual(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray) -> float:
    """Max-abs residual of the CARE, relative to max(|Q|, 1)."""
    res = A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T @ P) + Q
    return float(np.max(np.abs(res)) / max(1.0, float(np.max(np.abs(Q)))))


@dataclass
class PaperState:
    """A VehicleState seen in the paper's frames (ENU world, FLU body, ZYX Euler of FLU -> ENU)."""

    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    roll_rad: float
    pitch_rad: float
    """Paper pitch: positive tilts the thrust towards +x (nose down in FLU; = -FRD pitch)."""
    yaw_rad: float
    """ENU yaw, counter-clockwise from east (= pi/2 - NED yaw)."""
    rates_flu_rad_s: np.ndarray


@dataclass
class PaperReference:
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    acc_enu_m_s2: np.ndarray
    yaw_rad: float
    yaw_rate_rad_s: float


def paper_state(state: VehicleState) -> PaperState:
    """``state`` in the paper's frames: ENU position/velocity, the ZYX Euler angles of FLU -> ENU, FLU rates
    (every conversion is frames.py's; :func:`paper_state_list` is the one-call compiled form)."""
    roll, pitch, yaw = quat_to_euler(q_frd2ned_to_q_flu2enu(f64(state.q_frd2ned)))
    return PaperState(ned_to_enu(f64(state.pos_ned_m)), ned_to_enu(f64(state.vel_ned_m_s)), float(roll),
                      float(pitch), float(yaw), frd_to_flu(f64(state.rates_frd_rad_s)))


def paper_reference(ref: Reference) -> PaperReference:
    """``ref`` in the paper's frames (ENU; yaw counter-clockwise from east, ``psi = pi/2 - yaw_ned``)."""
    return PaperReference(ned_to_enu(f64(ref.pos_ned_m)), ned_to_enu(f64(ref.vel_ned_m_s)),
                          ned_to_enu(f64(ref.acc_ned_m_s2)), 0.5 * math.pi - float(ref.yaw_rad),
                          -float(ref.yaw_rate_rad_s))


def torque_flu_to_frd(torque_flu_nm: np.ndarray) -> np.ndarray:
    return flu_to_frd(np.asarray(torque_flu_nm, dtype=float))



def to_heading_frame(cos_psi: float, sin_psi: float, v_x: float, v_y: float) -> tuple[float, float]:
    """A horizontal world-ENU vector in the heading frame (the world rotated by the yaw psi):
    ``Rz(psi)^T [v_x, v_y]``, given ``cos psi`` and ``sin psi``."""
    return cos_psi * v_x + sin_psi * v_y, -sin_psi * v_x + cos_psi * v_y


def wrap_pi(a: float) -> float:
    """``a`` wrapped to [-pi, pi) (NaN stays NaN)."""
    return a - 2.0 * math.pi * np.floor((a + math.pi) / (2.0 * math.pi))
