"""Control effort: how hard a controller works the motors (pure numpy/scipy, no I/O).

RMSE and curvature peaks do not see a controller that shakes its motors: a law that amplifies the pose noise
into 11-14 N thrust swings at 100 Hz around a 12.3 N hover tracks as well as one whose motor outputs stay
within a few percent.  These metrics measure it the same way for every controller, from what the airframe
gets -- the motor outputs -- so a thrust + torques law, an attitude law over the onboard loops and the PX4
baseline compare on one footing:

* **Source** (``effort_source``): the vehicle's motor outputs when the log has them at
  >= :data:`EFFORT_GRID_HZ` (``SERVO_OUTPUT_RAW`` / ``ACTUATOR_OUTPUT_STATUS``; a simulated flight of a
  controller that does not command the motors itself asks simplant for them at 50 Hz), else the service's
  direct motor commands (``/setpoint`` ``u_norm`` of thrust + torques controllers: what simplant applies to
  the motors), else none (the keys are None).
* **Grid**: the normalized outputs ``u`` are held and sampled every ``1 / EFFORT_GRID_HZ`` (20 ms) over the
  segment, as a motor-output telemetry stream samples them, so a 100 Hz command and a 50 Hz stream read alike.
* **Wrench**: per-rotor thrust ``f_i = curve.thrust_n(u_i)`` (the profile's command curve) and
  ``[T, tau_x, tau_y, tau_z] = B f`` (the profile's effectiveness matrix, :mod:`firmware_profiles.allocation`).
* ``thrust_rate_rms_n_s`` = RMS of ``dT/dt`` (first differences on the grid), ``torque_rate_rms_nm_s`` =
  RMS of ``|d tau/dt|`` (the 3-vector's norm).
* ``motor_hf_share`` = the motor outputs' fluctuation above :data:`EFFORT_HF_CUTOFF_HZ` (5 Hz: above a
  trajectory's content and a position loop's bandwidth, below the grid's 25 Hz Nyquist) as a share of their
  operating point: per motor, the RMS of ``u`` above the cutoff (Welch power spectral density, linear
  detrend, 5.12 s segments, integrated above 5 Hz) over the mean ``u``, averaged over the motors.  0.02 =
  the motors shake by 2 % of their command.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .flightlog import FlightLog, Series

__all__ = ["EFFORT_GRID_HZ", "EFFORT_HF_CUTOFF_HZ", "EFFORT_KEYS", "effort_metrics", "motor_hf_share",
           "motor_source", "wrench_from_motors"]

EFFORT_GRID_HZ = 50.0
"""Bin rate of the motor outputs, Hz (20 ms bins)."""
EFFORT_HF_CUTOFF_HZ = 5.0
"""Above this, motor output variance counts as high-frequency, Hz."""
EFFORT_KEYS = ("thrust_rate_rms_n_s", "torque_rate_rms_nm_s", "motor_hf_share")


def motor_source(log: FlightLog, t0: int, t1: int) -> tuple[str, Series] | None:
    """The motor outputs to measure (see the module docstring): ("motors", ...) or ("setpoint", ...)."""
    need = EFFORT_GRID_HZ * 0.9
    a = log.actuators
    if a is not None and len(a) > 2 and "u_norm" in a:
        w = a.window(t0, t1)
        if len(w) > 2 and _rate_hz(w.t_us) >= need:
            src = "setpoint" if log.setpoints is not None and a.t_us is log.setpoints.t_us else "motors"
            return src, w
    sp = log.setpoints
    if sp is not None and "u_norm" in sp:
        w = sp.window(t0, t1)
        u = _u_matrix(w["u_norm"])
        if u is not None:
            ok = np.all(np.isfinite(u), axis=1)
            if ok.sum() > 2:
                s = Series(w.t_us[ok], {"u_norm": u[ok]})
                if _rate_hz(s.t_us) >= need:
                    return "setpoint", s
    return None


def _rate_hz(t_us: np.ndarray) -> float:
    d = np.diff(np.asarray(t_us, dtype=np.float64))
    d = d[d > 0]
    return float(1e6 / np.median(d)) if len(d) else 0.0


def _u_matrix(u: Any) -> np.ndarray | None:
    """(N, n) float array of the per-motor outputs (rows of unequal length -- other setpoint kinds -- NaN)."""
    arr = np.asarray(u)
    if arr.dtype != object and arr.ndim == 2:
        return arr.astype(np.float64)
    rows = [np.asarray(r, dtype=np.float64) if r is not None else None for r in arr]
    n = max((len(r) for r in rows if r is not None and r.ndim == 1), default=0)
    if n == 0:
        return None
    out = np.full((len(rows), n), np.nan)
    for i, r in enumerate(rows):
        if r is not None and r.ndim == 1 and len(r) == n:
            out[i] = r
    return out


def _sampled(t_us: np.ndarray, u: np.ndarray, t0: int, t1: int) -> np.ndarray:
    """The rows of ``u`` held (zero-order) and sampled on the ``EFFORT_GRID_HZ`` grid over [t0, t1]: what a
    motor-output telemetry stream at that rate samples, so a 100 Hz command and a 50 Hz stream are read alike."""
    dt_us = 1e6 / EFFORT_GRID_HZ
    keep = np.all(np.isfinite(u), axis=1)
    t, u = np.asarray(t_us, dtype=np.float64)[keep], u[keep]
    if len(t) == 0:
        return np.zeros((0, u.shape[1]))
    grid = np.arange(max(float(t0), t[0]), float(t1), dt_us)
    idx = np.searchsorted(t, grid, side="right") - 1
    return u[idx[idx >= 0]]


def wrench_from_motors(u_norm: np.ndarray, profile: Any) -> np.ndarray:
    """(N, n) normalized motor outputs -> (N, 4) ``[thrust_n, tau_x, tau_y, tau_z]`` (FRD, N m) through the
    profile's command curve and effectiveness matrix."""
    from firmware_profiles.allocation import effectiveness_matrix

    B = np.asarray(effectiveness_matrix(profile.geometry), dtype=np.float64)
    f = np.asarray(profile.plant.command.thrust_n(np.clip(u_norm, 0.0, 1.0)), dtype=np.float64)
    if f.shape[1] != B.shape[1]:
        raise ValueError(f"{f.shape[1]} motor outputs for a {B.shape[1]}-rotor profile")
    return f @ B.T


def motor_hf_share(u_grid: np.ndarray, fs_hz: float = EFFORT_GRID_HZ,
                   cutoff_hz: float = EFFORT_HF_CUTOFF_HZ) -> float | None:
    """RMS of each column's content above ``cutoff_hz`` (Welch PSD integrated) over the column's mean,
    averaged over the columns: the high-frequency fluctuation as a share of the operating point."""
    from scipy.signal import welch

    n = u_grid.shape[0]
    if n < 16:
        return None
    nper = min(256, n)
    shares = []
    for k in range(u_grid.shape[1]):
        col = u_grid[:, k]
        mean = float(np.mean(col))
        if not mean > 0.0:
            continue
        f, p = welch(col, fs=fs_hz, nperseg=nper, detrend="linear")
        df = float(f[1] - f[0])
        shares.append(math.sqrt(float(np.sum(p[f > cutoff_hz])) * df) / mean)
    return float(np.mean(shares)) if shares else None


def effort_metrics(log: FlightLog, t0: int, t1: int, profile: Any = None) -> dict[str, Any]:
    """The :data:`EFFORT_KEYS` (None where the log cannot give them) and ``effort_source``."""
    out: dict[str, Any] = dict.fromkeys(EFFORT_KEYS)
    out["effort_source"] = None
    src = motor_source(log, t0, t1)
    if src is None:
        return out
    name, s = src
    u = _u_matrix(s["u_norm"])
    if u is None:
        return out
    grid = _sampled(s.t_us, u, t0, t1)
    if len(grid) < 3:
        return out
    out["effort_source"] = name
    out["motor_hf_share"] = motor_hf_share(grid)
    if profile is None:
        from firmware_profiles import ProfileError, load_profile

        try:
            profile = load_profile(str(log.metadata.get("profile", "")))
        except (ProfileError, OSError, ValueError):
            return out
    try:
        w = wrench_from_motors(grid, profile)
    except ValueError:
        return out
    dt = 1.0 / EFFORT_GRID_HZ
    dw = np.diff(w, axis=0) / dt
    out["thrust_rate_rms_n_s"] = float(np.sqrt(np.mean(dw[:, 0] ** 2)))
    out["torque_rate_rms_nm_s"] = float(np.sqrt(np.mean(np.sum(dw[:, 1:] ** 2, axis=1))))
    return out
