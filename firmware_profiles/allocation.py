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

from .schema import Geometry, Profile, effectiveness_of

__all__ = [
    "allocate",
    "allocate_kernel",
    "allocation_pinv",
    "effectiveness_matrix",
    "mix_normalized",
    "wrench_from_thrusts",
]


_effectiveness_cached = effectiveness_of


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
def _interval(a: np.ndarray, d: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    """The set of scalars k with lo <= a_i + k d_i <= hi for every i, as (k_min, k_max); empty when
    k_min > k_max."""
    k_min = -np.inf
    k_max = np.inf
    tol = 1e-12 * max(1.0, hi)
    for i in range(a.shape[0]):
        if abs(d[i]) < 1e-15:
            if a[i] < lo - tol or a[i] > hi + tol:
                return np.inf, -np.inf
            continue
        k1 = (lo - a[i]) / d[i]
        k2 = (hi - a[i]) / d[i]
        if k1 > k2:
            k1, k2 = k2, k1
        k_min = max(k_min, k1)
        k_max = min(k_max, k2)
    return k_min, k_max


@njit(cache=True)
def allocate_kernel(
    pinv: np.ndarray, thrust_n: float, tau_x: float, tau_y: float, tau_z: float, max_rotor_thrust_n: float
) -> np.ndarray:
    """Per-rotor thrust (N) in [0, max] for a wanted wrench, with strict priorities roll/pitch > thrust > yaw
    (the order of PX4's sequential desaturation, solved exactly along each direction):

    0. the full request if it fits; else thrust and roll/pitch as requested with the largest yaw fraction
       in [0, 1] that fits, if any;
    1. roll/pitch at the requested thrust; if some rotor leaves [0, max], shift the collective thrust
       (direction ``pinv[:, 0]``) by the smallest amount that fits (roll/pitch kept exactly);
    2. if no thrust shift can fit the roll/pitch torque, scale roll/pitch down to the largest fraction that
       fits (bisection), with the thrust shift closest to the request;
    3. add the largest fraction (<= 1) of the yaw torque that still fits: yaw is sacrificed first.

    A request that is feasible as a whole is returned unchanged (``B @ f == wrench``).
    """
    n = pinv.shape[0]
    hi = max_rotor_thrust_n
    d_t = np.empty(n)
    rp = np.empty(n)
    d_y = np.empty(n)
    base = np.empty(n)
    f = np.empty(n)
    for i in range(n):
        d_t[i] = pinv[i, 0]
        rp[i] = pinv[i, 1] * tau_x + pinv[i, 2] * tau_y
        d_y[i] = pinv[i, 3] * tau_z
        base[i] = pinv[i, 0] * thrust_n + rp[i]
        f[i] = base[i] + d_y[i]
    ok = True
    for i in range(n):
        if f[i] < 0.0 or f[i] > hi:
            ok = False
            break
    if ok:
        return f

    # Thrust and roll/pitch as requested, with the largest part of the yaw that fits (yaw may help).
    s_min, s_max = _interval(base, d_y, 0.0, hi)
    if s_min <= s_max and s_max >= 0.0 and s_min <= 1.0:
        s = min(1.0, s_max)
        for i in range(n):
            f[i] = min(max(base[i] + s * d_y[i], 0.0), hi)
        return f

    k_min, k_max = _interval(base, d_t, 0.0, hi)
    r = 1.0
    if k_min > k_max:
        # Roll/pitch alone do not fit at any thrust: largest fraction r that fits for some thrust.
        r_lo = 0.0
        r_hi = 1.0
        for _ in range(60):
            r_mid = 0.5 * (r_lo + r_hi)
            for i in range(n):
                base[i] = pinv[i, 0] * thrust_n + r_mid * rp[i]
            a, b = _interval(base, d_t, 0.0, hi)
            if a <= b:
                r_lo = r_mid
            else:
                r_hi = r_mid
        r = r_lo
        for i in range(n):
            base[i] = pinv[i, 0] * thrust_n + r * rp[i]
        k_min, k_max = _interval(base, d_t, 0.0, hi)
    if k_min <= k_max:
        k = min(max(0.0, k_min), k_max)
        for i in range(n):
            base[i] += k * d_t[i]
    s_min, s_max = _interval(base, d_y, 0.0, hi)
    s = 0.0
    if s_min <= s_max:
        s = min(1.0, max(0.0, s_max))
    for i in range(n):
        f[i] = min(max(base[i] + s * d_y[i], 0.0), hi)
    return f


def allocate(
    profile_or_geometry: Profile | Geometry,
    thrust_n: float,
    torque_frd_nm: np.ndarray | tuple[float, float, float],
    max_rotor_thrust_n: float | None = None,
) -> np.ndarray:
    """Per-rotor thrust (N, shape (n,)) for a total thrust (N, up) and a body torque (N m, FRD).

    Feasible requests are reproduced exactly (``B @ f == [thrust_n, *torque]``).  Others are desaturated
    PX4-like: roll/pitch kept, then thrust, yaw sacrificed first (see :func:`allocate_kernel`).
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
