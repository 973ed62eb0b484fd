"""Control allocation: rotor thrusts <-> (total thrust, body torque), with PX4-like desaturation.

Conventions (the same as PX4's ``ActuatorEffectivenessRotors``): body FRD, rotor ``i`` at ``r_i`` with
unit thrust axis ``a_i`` (``(0, 0, -1)`` is straight up) produces the force ``T_i a_i`` and the moment

    M_i = r_i x (T_i a_i) - T_i km_i a_i,     km_i = yaw_sign_i * moment_ratio_m

where ``yaw_sign = +1`` for a CCW rotor (PX4's positive ``CA_ROTORn_KM``): a CCW rotor's reaction torque is
positive yaw in FRD (nose to the right, clockwise seen from above).

The effectiveness matrix ``B`` (4 x n) maps per-rotor thrust (N) to ``[thrust_n (up, = -F_z), tau_x,
tau_y, tau_z]`` (N, N m, FRD).  It is computed once per geometry (cached) and is the single allocation
matrix of a profile: the physics, the onboard autopilot and the service all use it from here.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numba import njit

from .schema import Geometry, Profile

__all__ = [
    "allocate",
    "allocate_kernel",
    "allocation_pinv",
    "effectiveness_matrix",
    "mix_normalized",
    "wrench_from_thrusts",
]


@lru_cache(maxsize=64)
def _effectiveness_cached(geometry: Geometry) -> np.ndarray:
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


def effectiveness_matrix(geometry: Geometry | Profile) -> np.ndarray:
    """(4, n) read-only matrix: rows ``[thrust_n up, tau_x, tau_y, tau_z]`` (FRD), columns per-rotor thrust N."""
    if isinstance(geometry, Profile):
        geometry = geometry.geometry
    return _effectiveness_cached(geometry)


@lru_cache(maxsize=64)
def _pinv_cached(geometry: Geometry) -> np.ndarray:
    P = np.linalg.pinv(_effectiveness_cached(geometry))
    P.setflags(write=False)
    return P


def allocation_pinv(geometry: Geometry | Profile) -> np.ndarray:
    """(n, 4) read-only Moore-Penrose pseudo-inverse of :func:`effectiveness_matrix`."""
    if isinstance(geometry, Profile):
        geometry = geometry.geometry
    return _pinv_cached(geometry)


def wrench_from_thrusts(geometry: Geometry | Profile, rotor_thrust_n: np.ndarray) -> np.ndarray:
    """``B @ f``: ``[thrust_n up, tau_x, tau_y, tau_z]`` produced by per-rotor thrusts."""
    return effectiveness_matrix(geometry) @ np.asarray(rotor_thrust_n, dtype=float)


# ------------------------------------------------------------------------------------ desaturation kernel


@njit(cache=True)
def _desat_gain(d: np.ndarray, f: np.ndarray, lo: float, hi: float) -> float:
    """Gain k such that f + k d brings the saturated entries back to [lo, hi] (PX4's
    computeDesaturationGain: the largest correction needed in each direction, summed, so that a vector
    saturated on both sides ends up balanced)."""
    k_min = 0.0
    k_max = 0.0
    for i in range(f.shape[0]):
        if abs(d[i]) < 1e-9:
            continue
        k = 0.0
        if f[i] < lo:
            k = (lo - f[i]) / d[i]
        elif f[i] > hi:
            k = (hi - f[i]) / d[i]
        else:
            continue
        k_min = min(k_min, k)
        k_max = max(k_max, k)
    return k_min + k_max


@njit(cache=True)
def _desaturate(f: np.ndarray, d: np.ndarray, lo: float, hi: float, k_lo: float, k_hi: float) -> None:
    """Move f along d (in place) to reduce saturation, with the total gain clamped to [k_lo, k_hi]."""
    k1 = min(max(_desat_gain(d, f, lo, hi), k_lo), k_hi)
    for i in range(f.shape[0]):
        f[i] += k1 * d[i]
    # Second, half-step pass (as PX4): balances the residual when both bounds are hit.
    k2 = min(max(0.5 * _desat_gain(d, f, lo, hi), k_lo - k1), k_hi - k1)
    for i in range(f.shape[0]):
        f[i] += k2 * d[i]


@njit(cache=True)
def allocate_kernel(
    pinv: np.ndarray, thrust_n: float, tau_x: float, tau_y: float, tau_z: float, max_rotor_thrust_n: float
) -> np.ndarray:
    """Per-rotor thrust (N) in [0, max] for a wanted wrench, with priorities roll/pitch > thrust > yaw.

    1. roll, pitch and thrust through the pseudo-inverse;
    2. desaturate by moving the collective thrust (up or down): roll/pitch are kept exactly;
    3. if roll/pitch alone cannot fit, scale them down (then re-centre the thrust);
    4. add yaw and scale only the yaw part down until everything fits (yaw is sacrificed first);
    5. clip to [0, max] (only bites when step 3 could not fully fit).
    """
    n = pinv.shape[0]
    hi = max_rotor_thrust_n
    f = np.empty(n)
    d_t = np.empty(n)
    d_rp = np.empty(n)
    d_y = np.empty(n)
    for i in range(n):
        d_t[i] = pinv[i, 0]
        d_rp[i] = pinv[i, 1] * tau_x + pinv[i, 2] * tau_y
        d_y[i] = pinv[i, 3] * tau_z
        f[i] = pinv[i, 0] * thrust_n + d_rp[i]
    _desaturate(f, d_t, 0.0, hi, -1e30, 1e30)
    _desaturate(f, d_rp, 0.0, hi, -1.0, 0.0)
    _desaturate(f, d_t, 0.0, hi, -1e30, 1e30)
    for i in range(n):
        f[i] += d_y[i]
    _desaturate(f, d_y, 0.0, hi, -1.0, 0.0)
    for i in range(n):
        f[i] = min(max(f[i], 0.0), hi)
    return f


def allocate(
    profile_or_geometry: Profile | Geometry,
    thrust_n: float,
    torque_frd_nm: np.ndarray | tuple[float, float, float],
    max_rotor_thrust_n: float | None = None,
) -> np.ndarray:
    """Per-rotor thrust (N, shape (n,)) for a total thrust (N, up) and a body torque (N m, FRD).

    Unsaturated requests are reproduced exactly (``B @ f == [thrust_n, *torque]``).  Saturated ones are
    desaturated PX4-like: roll/pitch kept, then thrust, yaw sacrificed first (see :func:`allocate_kernel`).
    ``max_rotor_thrust_n`` defaults to the profile's curve at full command (required for a bare geometry).
    """
    if isinstance(profile_or_geometry, Profile):
        geometry = profile_or_geometry.geometry
        if max_rotor_thrust_n is None:
            max_rotor_thrust_n = profile_or_geometry.plant.command.max_thrust_n
    else:
        geometry = profile_or_geometry
        if max_rotor_thrust_n is None:
            raise TypeError("allocate(geometry, ...) needs max_rotor_thrust_n (or pass a Profile)")
    if not max_rotor_thrust_n > 0.0:
        raise ValueError(f"max_rotor_thrust_n must be > 0, got {max_rotor_thrust_n}")
    tau = np.asarray(torque_frd_nm, dtype=float)
    if tau.shape != (3,):
        raise ValueError(f"torque_frd_nm must have shape (3,), got {tau.shape}")
    if not (np.isfinite(thrust_n) and np.all(np.isfinite(tau))):
        raise ValueError("thrust_n and torque_frd_nm must be finite")
    return allocate_kernel(
        allocation_pinv(geometry), float(thrust_n), tau[0], tau[1], tau[2], float(max_rotor_thrust_n)
    )


def mix_normalized(
    profile: Profile, thrust_n: float, torque_frd_nm: np.ndarray | tuple[float, float, float]
) -> np.ndarray:
    """Normalized motor commands ``u`` in [0, 1] (shape (n,)) for a wrench, through :func:`allocate` and the
    inverse of the profile's command curve (``CommandCurve.u_for_thrust``)."""
    f = allocate(profile, thrust_n, torque_frd_nm)
    return np.asarray(profile.plant.command.u_for_thrust(f), dtype=float)
