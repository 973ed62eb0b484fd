"""Thrust (N) <-> normalized command, and thrust + torques -> per-motor commands (pure).

The mapping is the profile's nominal command curve (``CommandCurve.u_for_thrust`` per rotor) until an
identified calibration (:class:`flightsvc.calibration.Calibration`, issue 5) replaces it.

* Collective thrust ``T`` (N) -> per-motor ``T / n`` -> ``u`` in [0, 1] -> the vehicle's normalized thrust:
  ``u`` itself for PX4 profiles, and the 16-bit thrust command / 65535 for the Crazyflie (``crazyflie_u16``),
  which is what SET_ATTITUDE_TARGET's ``thrust`` means there.
* Thrust + body torques -> per-rotor thrusts through :func:`firmware_profiles.allocation.allocate` (PX4-like
  desaturation) -> per-motor ``u`` (SET_ACTUATOR_CONTROL_TARGET, simplant's extension).

Every control step runs this, so the two curve kinds there are (the profile's :class:`CommandCurve`, an
inverse table read by ``np.interp``, and a :class:`~flightsvc.calibration.Calibration`, a clipped polynomial)
are each one compiled call with a fixed signature (compiled or loaded from numba's cache at import): allocation,
thrust -> u and the clipping together, bit-identical to the numpy formulas (``tests/test_actuation.py``).
Any other curve object (anything with ``u_for_thrust``), and arguments that are not C-contiguous float64
arrays, take the generic numpy path (:meth:`ThrustMapping._motors_generic`, :meth:`ThrustMapping._motor_u_generic`).
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
from numba import njit

from firmware_profiles.allocation import allocate_kernel, allocation_pinv
from firmware_profiles.schema import CommandCurve, Profile
from flightsvc.control._util import clip_keep_nan


class _Curve(Protocol):
    def u_for_thrust(self, thrust_n: Any) -> Any: ...


# ------------------------------------------------------------------------------------------ compiled path

_TABLE = 0
"""Curve kind: ``np.interp(thrust, t, u)`` on a table (``CommandCurve._inverse_table``)."""
_POLY = 1
"""Curve kind: :meth:`flightsvc.calibration.Calibration.u_for_thrust` (raw = clipped polynomial of thrust)."""
_GENERIC = -1
"""Anything else: the numpy path."""

# params layout (float64): [max rotor thrust N, curve kind, n rotors, pad (u slots before f), u16 flag,
#                           nominal raw_min, nominal raw_max]
_P_MAX, _P_KIND, _P_N, _P_PAD, _P_U16, _P_RAW_MIN, _P_RAW_MAX = range(7)

_F, _F2 = "float64[::1]", "float64[:, ::1]"


@njit(cache=True)
def _interp_one(x: float, xp: np.ndarray, fp: np.ndarray) -> float:
    """``np.interp(x, xp, fp)`` for one value and a non-decreasing ``xp`` of at least 2 points, operation for
    operation as numpy's C implementation (``arr_interp``): the interval is the last ``j`` with
    ``xp[j] <= x``; an exact hit returns ``fp[j]``; ``slope * (x - xp[j]) + fp[j]`` otherwise, with numpy's
    NaN fallbacks."""
    if x != x:
        return x
    n = xp.shape[0]
    if x > xp[n - 1]:
        return fp[n - 1]
    if x < xp[0]:
        return fp[0]
    lo = 0  # xp[lo] <= x
    hi = n  # xp[hi] > x (hi == n: past the end)
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    j = lo
    if j == n - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    r = slope * (x - xp[j]) + fp[j]
    if r != r:
        r = slope * (x - xp[j + 1]) + fp[j + 1]
        if r != r and fp[j] == fp[j + 1]:
            r = fp[j]
    return r


@njit(cache=True)
def _poly_one(x: float, coeffs: np.ndarray, raw_min: float, raw_max: float) -> float:
    """``Calibration.u_for_thrust`` for one value: numpy's ``polyval`` (Horner from ``c[-1] + x * 0``),
    clipped to the raw range, normalized, clipped to [0, 1], 0 at or below zero thrust."""
    k = coeffs.shape[0]
    c0 = coeffs[k - 1] + x * 0.0
    for i in range(2, k + 1):
        c0 = coeffs[k - i] + c0 * x
    raw = clip_keep_nan(c0, raw_min, raw_max)
    u = clip_keep_nan((raw - raw_min) / (raw_max - raw_min), 0.0, 1.0)
    if x <= 0.0:
        return 0.0
    return u


@njit(cache=True)
def _motor_u_one(x: float, curve_a: np.ndarray, curve_b: np.ndarray, kind: float) -> float:
    """:meth:`ThrustMapping.motor_u` for one value (the curve, then ``np.minimum(np.maximum(u, 0), 1)``).
    ``curve_a``/``curve_b``: the table's thrusts / commands, or the polynomial / ``[raw_min, raw_max]``."""
    if kind == 0.0:
        u = _interp_one(x, curve_a, curve_b)
    else:
        u = _poly_one(x, curve_a, curve_b[0], curve_b[1])
    return clip_keep_nan(u, 0.0, 1.0)


@njit(f"int64({_F2}, float64, {_F}, {_F}, {_F}, {_F}, {_F})", cache=True)
def _motors_kernel(pinv: np.ndarray, thrust_n: float, torque_frd_nm: np.ndarray, curve_a: np.ndarray,
                   curve_b: np.ndarray, params: np.ndarray, out: np.ndarray) -> int:
    """:meth:`ThrustMapping.motors_for` in one call: ``out[:n]`` = per-motor u, ``out[n:pad]`` untouched (the
    caller's zero padding), ``out[pad:pad + n]`` = per-rotor thrust N.  Returns 0, 1 for a non-finite input
    (nothing written) or 2 for a torque that is not 3 long (the caller's generic path reports it)."""
    if torque_frd_nm.shape[0] != 3:
        return 2
    x = torque_frd_nm[0]
    y = torque_frd_nm[1]
    z = torque_frd_nm[2]
    if not (math.isfinite(thrust_n) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return 1
    f = allocate_kernel(pinv, thrust_n, x, y, z, params[_P_MAX])
    n = f.shape[0]
    pad = int(params[_P_PAD])
    kind = params[_P_KIND]
    for i in range(n):
        out[i] = _motor_u_one(f[i], curve_a, curve_b, kind)
        out[pad + i] = f[i]
    return 0


@njit(f"void({_F}, {_F}, {_F}, {_F}, {_F})", cache=True)
def _motor_u_kernel(rotor_thrust_n: np.ndarray, curve_a: np.ndarray, curve_b: np.ndarray, params: np.ndarray,
                    out: np.ndarray) -> None:
    """:meth:`ThrustMapping.motor_u` for a 1-D array."""
    kind = params[_P_KIND]
    for i in range(rotor_thrust_n.shape[0]):
        out[i] = _motor_u_one(rotor_thrust_n[i], curve_a, curve_b, kind)


@njit(f"float64(float64, {_F}, {_F}, {_F})", cache=True)
def _thrust_normalized_kernel(collective_thrust_n: float, curve_a: np.ndarray, curve_b: np.ndarray,
                              params: np.ndarray) -> float:
    """:meth:`ThrustMapping.thrust_normalized`: ``max(0, T) / n`` -> u -> (Crazyflie) raw / 65535."""
    t = collective_thrust_n if collective_thrust_n > 0.0 else 0.0  # Python's max(0.0, t), NaN -> 0
    u = _motor_u_one(t / params[_P_N], curve_a, curve_b, params[_P_KIND])
    if params[_P_U16] != 0.0:
        lo = params[_P_RAW_MIN]
        return (lo + clip_keep_nan(u, 0.0, 1.0) * (params[_P_RAW_MAX] - lo)) / 65535.0
    return u


def _curve_kind(curve: Any) -> tuple[int, np.ndarray, np.ndarray]:
    """(kind, curve_a, curve_b) of a curve object the kernels reproduce exactly, else ``_GENERIC``."""
    if type(curve) is CommandCurve:
        t, u = curve._inverse_table
        t = np.array(t, dtype=np.float64)
        u = np.array(u, dtype=np.float64)
        if t.ndim == 1 and t.shape == u.shape and t.shape[0] >= 2:
            return _TABLE, t, u
    else:
        from flightsvc.calibration import Calibration

        if type(curve) is Calibration:
            c = np.array(curve.fit.coeffs_raw, dtype=np.float64)
            if c.ndim == 1 and c.shape[0] >= 1:
                return _POLY, c, np.array([float(curve.raw_min), float(curve.raw_max)])
    empty = np.zeros(2)
    return _GENERIC, empty, empty


# ------------------------------------------------------------------------------------------ the mapping


class ThrustMapping:
    """Maps newtons to the vehicle's normalized commands for one profile."""

    def __init__(self, profile: Profile, calibration: _Curve | None = None) -> None:
        self.profile = profile
        self.curve = profile.plant.command
        self._inverse: _Curve = calibration if calibration is not None else self.curve
        self.n_rotors = profile.geometry.n_rotors
        self.max_rotor_thrust_n = float(self.curve.max_thrust_n)
        c = self.curve
        self._u16 = c.raw_unit == "crazyflie_u16"
        self.source = "calibration" if calibration is not None else "profile"
        self._pinv = allocation_pinv(profile)
        # compiled path: a writable C-contiguous copy of the pseudo-inverse, the curve as arrays, the params
        self._kind, self._curve_a, self._curve_b = _curve_kind(self._inverse)
        n = self.n_rotors
        self._pad = max(8, n)
        self._kpinv = np.array(self._pinv, dtype=np.float64, order="C")
        self._params = np.array([self.max_rotor_thrust_n, float(self._kind), float(n), float(self._pad),
                                 1.0 if self._u16 else 0.0, float(c.raw_min), float(c.raw_max)])
        self._buf = np.zeros(self._pad + n)  # [u (n), zeros (pad - n), f (n)] for motors_controls

    # ---------------------------------------------------------------- thrust -> u

    def _motor_u_generic(self, rotor_thrust_n: float | np.ndarray) -> np.ndarray:
        u = np.asarray(self._inverse.u_for_thrust(np.asarray(rotor_thrust_n, float)), float)
        return np.minimum(np.maximum(u, 0.0), 1.0)  # np.clip's result, at half its call cost

    def motor_u(self, rotor_thrust_n: float | np.ndarray) -> np.ndarray:
        """Per-motor normalized command for per-rotor thrusts (N)."""
        if self._kind >= 0 and type(rotor_thrust_n) is np.ndarray:
            out = np.empty(rotor_thrust_n.shape)
            try:
                _motor_u_kernel(rotor_thrust_n, self._curve_a, self._curve_b, self._params, out)
                return out
            except TypeError:  # not a 1-D C-contiguous float64 array
                pass
        return self._motor_u_generic(rotor_thrust_n)

    def thrust_normalized(self, collective_thrust_n: float) -> float:
        """SET_ATTITUDE_TARGET's normalized thrust for a collective thrust (N)."""
        if self._kind >= 0:
            return _thrust_normalized_kernel(float(collective_thrust_n), self._curve_a, self._curve_b,
                                             self._params)
        return self._thrust_normalized_generic(collective_thrust_n)

    def _thrust_normalized_generic(self, collective_thrust_n: float) -> float:
        u = float(self._motor_u_generic(max(0.0, float(collective_thrust_n)) / self.n_rotors))
        if self._u16:
            return float(self.curve.normalized_to_raw(u)) / 65535.0
        return u

    def collective_thrust_n(self, thrust_normalized: float) -> float:
        """Inverse of :meth:`thrust_normalized` with the profile's (nominal) curve."""
        u = float(thrust_normalized)
        if self._u16:
            u = float(self.curve.raw_to_normalized(u * 65535.0))
        return float(self.n_rotors * self.curve.thrust_n(u))

    # ---------------------------------------------------------------- thrust + torques -> motors

    def motors_for(self, thrust_n: float, torque_frd_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(per-rotor thrust N, per-motor u) for a collective thrust and body torques (what
        :func:`~firmware_profiles.allocation.allocate` gives, then :meth:`motor_u`): one compiled call for
        the profile's curve or a calibration, as this runs every control step.  ValueError on a non-finite
        input."""
        t = float(thrust_n)
        if self._kind >= 0:
            buf = np.empty(self._pad + self.n_rotors)
            try:
                status = _motors_kernel(self._kpinv, t, torque_frd_nm, self._curve_a, self._curve_b,
                                        self._params, buf)
            except TypeError:  # torque not a C-contiguous float64 array: the generic path converts it
                status = 2
            if status == 0:
                return buf[self._pad:], buf[: self.n_rotors]
            if status == 1:
                raise ValueError("thrust_n and torque_frd_nm must be finite")
        return self._motors_generic(t, torque_frd_nm)

    def motors_controls(self, thrust_n: float, torque_frd_nm: np.ndarray) -> tuple[list[float], list[float]]:
        """``(u, controls)`` as Python lists: the per-motor u (``n_rotors`` long, = ``motors_for(...)[1]``)
        and SET_ACTUATOR_CONTROL_TARGET's 8 controls (u then 0.0; ``max(8, n_rotors)`` long), each a new
        list.  ValueError on a non-finite input."""
        n = self.n_rotors
        if self._kind >= 0:
            buf = self._buf  # u slots rewritten, the padding stays 0.0, f ignored
            try:
                status = _motors_kernel(self._kpinv, float(thrust_n), torque_frd_nm, self._curve_a,
                                        self._curve_b, self._params, buf)
            except TypeError:
                status = 2
            if status == 0:
                v = buf.tolist()
                return v[:n], v[: self._pad]
            if status == 1:
                raise ValueError("thrust_n and torque_frd_nm must be finite")
        _f, u = self._motors_generic(float(thrust_n), torque_frd_nm)
        ul = u.tolist()
        controls = [0.0] * 8
        controls[:n] = ul
        return ul, controls

    def _motors_generic(self, thrust_n: float, torque_frd_nm: Any) -> tuple[np.ndarray, np.ndarray]:
        """The numpy path (any curve object, any torque sequence): the reference the kernel is tested on."""
        t = float(thrust_n)
        x, y, z = (float(v) for v in torque_frd_nm)
        if not (math.isfinite(t) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise ValueError("thrust_n and torque_frd_nm must be finite")
        f = allocate_kernel(self._pinv, t, x, y, z, self.max_rotor_thrust_n)
        return f, self._motor_u_generic(f)
