"""Flight metrics (pure numpy/scipy, no I/O): tracking RMSE, curvature peaks, timing.

Definitions (the PID/LQR/LQI/MPC comparison paper's, made precise):

* **Tracking error** on the *reference's time base*: the flown position is interpolated linearly onto
  each reference timestamp inside the segment (reference samples outside the flown position's time span
  are dropped, never extrapolated); ``e(i) = p(t_ref_i) - p_ref(i)`` in NED metres.
  ``rmse_x_m = sqrt(mean(e_x^2))`` etc., ``rmse_3d_m = sqrt(mean(e_x^2 + e_y^2 + e_z^2))``,
  ``mean_err_m`` / ``max_err_m`` = mean / max of ``|e(i)|``.
* **Curvature** ``kappa = |X' x X''| / |X'|^3`` (1/m) of the flown 3D path ``X(t)``: the path is
  resampled onto a uniform grid at its own median sample period, and ``X'``, ``X''`` are Savitzky-Golay
  derivatives (quintic), i.e. smoothed numerical derivatives; the first and last half window (one-sided
  fits) are left out.  The window is :data:`CURVATURE_WINDOW_S` (0.6 s) for a clean path and grows (up to
  :data:`CURVATURE_WINDOW_MAX_S`) with the path's white position noise, estimated from its second
  differences, until that noise alone (4 sigma, at the median speed) stays below the peak threshold --
  curvature is ``a_perp / v^2``, so a few mm of estimate noise at 0.4 m/s would otherwise count as
  dozens of "oscillations".  Where the speed ``|X'|`` is below :data:`CURVATURE_MIN_SPEED_M_S` or 40 % of
  the median speed, curvature is undefined (hover, the ramp-in) and left out (NaN); peaks are
  counted on each defined stretch.
* **Curvature peaks** (the paper's oscillation measure, MATLAB ``findpeaks`` with a threshold):
  ``scipy.signal.find_peaks(kappa, prominence=thr)`` with
  ``thr = max(CURVATURE_PROMINENCE_MIN_1_M, CURVATURE_PROMINENCE_REL * p95(kappa_ref))``, ``kappa_ref``
  being the reference path's own curvature over the segment.  So a bend must stand out from its
  surroundings by at least 0.5 1/m (a 2 m radius) and by half the reference's typical curvature: a
  smooth flight on a circle gives 0, every wobble of an oscillating controller gives one or two peaks,
  and bends that the reference itself has (rose petal tips) count as they do in the paper.
  ``curvature_peaks_ref`` (extra key) counts the reference's own peaks with the same threshold.
* **Control effort** (``thrust_rate_rms_n_s``, ``torque_rate_rms_nm_s``, ``motor_hf_share``, and
  ``effort_source``): from the motor outputs on a 50 Hz grid, see :mod:`.effort`.
* **Attitude and rate tracking** (``att_err_rms_deg``, per-axis angle and rate errors, :mod:`.attitude`): when
  the log has the inner loops' setpoints (PX4 ULog); a flight with no position reference (manual) gets only
  these (``tracking = "attitude"``, the position keys None) instead of an error.
* **Timing**: ``step_p50_us`` / ``step_p99_us`` = percentiles of the controller compute time per step;
  ``jitter_p99_us`` = p99 of ``|jitter|`` of the control loop period.  ``None`` when the source has none.
  Extra keys for what the jitter of the steps that ran cannot show: ``missed_deadlines`` (deadlines of the
  loop's fixed grid that passed without a step: a tick whose period is k nominal periods long missed k - 1;
  the nominal period is the median) and ``longest_gap_us`` (the longest period between two steps).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import find_peaks, savgol_coeffs, savgol_filter

from .attitude import ATTITUDE_KEYS, attitude_metrics
from .effort import effort_metrics
from .flightlog import FlightLog, MissingDataError, Series
from .obstacles import obstacle_metrics

__all__ = [
    "CURVATURE_MIN_SPEED_M_S",
    "CURVATURE_MIN_SPEED_REL",
    "CURVATURE_NOISE_SIGMAS",
    "CURVATURE_POLYORDER",
    "CURVATURE_PROMINENCE_MIN_1_M",
    "CURVATURE_PROMINENCE_REL",
    "CURVATURE_WINDOW_MAX_S",
    "CURVATURE_WINDOW_S",
    "METRIC_KEYS",
    "CurvatureResult",
    "TrackingErrors",
    "compute_metrics",
    "count_peaks",
    "curvature",
    "curvature_from_derivatives",
    "curvature_peaks",
    "interp_onto",
    "noise_window_s",
    "percentile_or_none",
    "position_noise_m",
    "rmse_metrics",
    "tracking_errors",
]

METRIC_KEYS: tuple[str, ...] = (
    "rmse_x_m",
    "rmse_y_m",
    "rmse_z_m",
    "rmse_3d_m",
    "mean_err_m",
    "max_err_m",
    "curvature_peaks",
    "step_p50_us",
    "step_p99_us",
    "jitter_p99_us",
    "thrust_rate_rms_n_s",
    "torque_rate_rms_nm_s",
    "motor_hf_share",
    "completed",
)
"""The JSON keys of ``flightsvc analyze`` (issue 4; the control effort of :mod:`.effort`, issue 12), in order."""

CURVATURE_WINDOW_S = 0.6
"""Savitzky-Golay window of the path derivatives, seconds (quintic fit: a wobble's curvature passes at
98 % at 1 Hz, 81 % at 2 Hz, 41 % at 3 Hz; 1 mm position noise at 0.5 m/s stays below the threshold)."""
CURVATURE_POLYORDER = 5
CURVATURE_WINDOW_MAX_S = 2.0
"""Longest window the noise adaptation may choose (passes ~0.6 Hz wobbles at 80 %)."""
CURVATURE_MIN_SPEED_REL = 0.4
"""Curvature is also undefined below this share of the path's median speed (ramp-in / ramp-out)."""
CURVATURE_NOISE_SIGMAS = 4.0
"""The adapted window keeps this many sigmas of noise-induced curvature below the peak threshold."""
CURVATURE_MIN_SPEED_M_S = 0.1
"""Below this speed the path curvature is undefined (left out)."""
CURVATURE_PROMINENCE_MIN_1_M = 0.5
"""Absolute floor of the peak prominence threshold, 1/m."""
CURVATURE_PROMINENCE_REL = 0.5
"""Threshold share of the reference's 95th-percentile curvature."""


def interp_onto(t_src_us: np.ndarray, values: np.ndarray, t_dst_us: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` (N,) / (N, k) from ``t_src_us`` onto ``t_dst_us``; NaN outside
    the source's span (no extrapolation) and where a bracketing source sample is NaN."""
    t_src = np.asarray(t_src_us, dtype=np.float64)
    t_dst = np.asarray(t_dst_us, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    one_d = v.ndim == 1
    v2 = v[:, None] if one_d else v
    out = np.full((len(t_dst), v2.shape[1]), np.nan)
    if len(t_src) == 0:
        return out[:, 0] if one_d else out
    inside = (t_dst >= t_src[0]) & (t_dst <= t_src[-1])
    for j in range(v2.shape[1]):
        out[inside, j] = np.interp(t_dst[inside], t_src, v2[:, j])
        bad = ~np.isfinite(v2[:, j])
        if np.any(bad):
            # a NaN source sample poisons the intervals around it
            idx = np.searchsorted(t_src, t_dst[inside], side="right")
            lo = np.clip(idx - 1, 0, len(t_src) - 1)
            hi = np.clip(idx, 0, len(t_src) - 1)
            col = out[inside, j]
            col[bad[lo] | bad[hi]] = np.nan
            out[inside, j] = col
    return out[:, 0] if one_d else out


@dataclass(frozen=True)
class TrackingErrors:
    t_us: np.ndarray  # reference timestamps used (N,)
    ref_ned_m: np.ndarray  # (N, 3)
    pos_ned_m: np.ndarray  # flown position interpolated onto t_us (N, 3)

    @property
    def err_ned_m(self) -> np.ndarray:
        return self.pos_ned_m - self.ref_ned_m


def tracking_errors(
    ref_t_us: np.ndarray, ref_pos_ned_m: np.ndarray, pos_t_us: np.ndarray, pos_ned_m: np.ndarray
) -> TrackingErrors:
    """Flown position on the reference's time base (rows where either side is not finite are dropped)."""
    ref = np.asarray(ref_pos_ned_m, dtype=np.float64).reshape(-1, 3)
    rt = np.asarray(ref_t_us, dtype=np.int64)
    p = interp_onto(pos_t_us, np.asarray(pos_ned_m, dtype=np.float64).reshape(-1, 3), rt)
    ok = np.all(np.isfinite(ref), axis=1) & np.all(np.isfinite(p), axis=1)
    return TrackingErrors(rt[ok], ref[ok], p[ok])


def rmse_metrics(err_ned_m: np.ndarray) -> dict[str, float]:
    """rmse_x/y/z/3d, mean and max |e| of (N, 3) errors (metres)."""
    e = np.asarray(err_ned_m, dtype=np.float64).reshape(-1, 3)
    if len(e) == 0:
        raise MissingDataError("no samples where both the reference and the flown position exist")
    sq = e * e
    norm = np.sqrt(sq.sum(axis=1))
    return {
        "rmse_x_m": float(math.sqrt(sq[:, 0].mean())),
        "rmse_y_m": float(math.sqrt(sq[:, 1].mean())),
        "rmse_z_m": float(math.sqrt(sq[:, 2].mean())),
        "rmse_3d_m": float(math.sqrt(sq.sum(axis=1).mean())),
        "mean_err_m": float(norm.mean()),
        "max_err_m": float(norm.max()),
    }


def curvature_from_derivatives(d1: np.ndarray, d2: np.ndarray, min_speed_m_s: float = CURVATURE_MIN_SPEED_M_S) -> np.ndarray:
    """``|d1 x d2| / |d1|^3`` row-wise (1/m); NaN where ``|d1| < min_speed_m_s``."""
    d1 = np.asarray(d1, dtype=np.float64).reshape(-1, 3)
    d2 = np.asarray(d2, dtype=np.float64).reshape(-1, 3)
    speed = np.linalg.norm(d1, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.linalg.norm(np.cross(d1, d2), axis=1) / speed**3
    k[~(speed >= min_speed_m_s)] = np.nan
    return k


@dataclass(frozen=True)
class CurvatureResult:
    t_s: np.ndarray  # uniform grid (M,)
    kappa_1_m: np.ndarray  # (M,), NaN where undefined
    speed_m_s: np.ndarray  # (M,)
    window_s: float = CURVATURE_WINDOW_S  # Savitzky-Golay window used
    noise_m: float = 0.0  # white position noise estimated from second differences


def _uniform(t_s: np.ndarray, pos_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The path on a uniform grid at its median sample period (finite samples, increasing time)."""
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(pos_m, dtype=np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(p), axis=1)
    t, p = t[ok], p[ok]
    if len(t) < 2:
        return t, p, 0.0
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, p = t[keep], p[keep]
    dt = float(np.median(np.diff(t)))
    grid = np.arange(t[0], t[-1] + 0.5 * dt, dt)
    return grid, np.column_stack([np.interp(grid, t, p[:, j]) for j in range(3)]), dt


def position_noise_m(pos_grid_m: np.ndarray) -> float:
    """White position noise (m, per axis) of a uniformly sampled path, from its second differences
    (robust MAD; a smooth flight's own acceleration contributes only a*dt^2)."""
    p = np.asarray(pos_grid_m, dtype=np.float64).reshape(-1, 3)
    if len(p) < 5:
        return 0.0
    d2 = p[2:] - 2.0 * p[1:-1] + p[:-2]
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return float(np.mean(1.4826 * mad / math.sqrt(6.0)))


def noise_window_s(noise_m: float, dt_s: float, speed_m_s: float, threshold_1_m: float) -> float:
    """Shortest Savitzky-Golay window in [CURVATURE_WINDOW_S, CURVATURE_WINDOW_MAX_S] for which white
    position noise ``noise_m`` makes curvature noise (:data:`CURVATURE_NOISE_SIGMAS` sigma) below ``threshold_1_m`` at ``speed_m_s``:
    ``kappa_noise = sqrt(2) * noise * |c2| / v^2`` with ``c2`` the second-derivative filter coefficients."""
    n_min = max(CURVATURE_POLYORDER + 2, round(CURVATURE_WINDOW_S / dt_s) | 1)
    n_max = max(n_min, round(CURVATURE_WINDOW_MAX_S / dt_s) | 1)
    if noise_m <= 0.0 or speed_m_s <= 0.0:
        return n_min * dt_s
    n = n_min
    while n <= n_max:
        g2 = float(np.linalg.norm(savgol_coeffs(n, CURVATURE_POLYORDER, deriv=2, delta=dt_s)))
        if CURVATURE_NOISE_SIGMAS * math.sqrt(2.0) * noise_m * g2 / speed_m_s**2 <= threshold_1_m:
            return n * dt_s
        n += 2
    return n_max * dt_s


def curvature(
    t_s: np.ndarray,
    pos_m: np.ndarray,
    window_s: float = CURVATURE_WINDOW_S,
    min_speed_m_s: float = CURVATURE_MIN_SPEED_M_S,
) -> CurvatureResult:
    """Curvature of a sampled 3D path from Savitzky-Golay derivatives on a uniform grid.  Undefined
    (NaN) in the first / last half window and where the speed is below ``min_speed_m_s`` or below
    :data:`CURVATURE_MIN_SPEED_REL` of the median speed."""
    grid, pg, dt = _uniform(t_s, pos_m)
    if len(grid) < CURVATURE_POLYORDER + 2:
        return CurvatureResult(grid, np.full(len(grid), np.nan), np.zeros(len(grid)), window_s)
    w = max(CURVATURE_POLYORDER + 2, round(window_s / dt) | 1)
    if w > len(grid):
        w = len(grid) if len(grid) % 2 else len(grid) - 1
    if w < CURVATURE_POLYORDER + 2:
        return CurvatureResult(grid, np.full(len(grid), np.nan), np.zeros(len(grid)), window_s)
    d1 = savgol_filter(pg, w, CURVATURE_POLYORDER, deriv=1, delta=dt, axis=0, mode="interp")
    d2 = savgol_filter(pg, w, CURVATURE_POLYORDER, deriv=2, delta=dt, axis=0, mode="interp")
    speed = np.linalg.norm(d1, axis=1)
    moving = speed[speed >= min_speed_m_s]
    v_min = max(min_speed_m_s, CURVATURE_MIN_SPEED_REL * float(np.median(moving))) if len(moving) else min_speed_m_s
    kappa = curvature_from_derivatives(d1, d2, v_min)
    half = w // 2  # the fit is one-sided there: derivatives unreliable
    kappa[:half] = np.nan
    kappa[len(kappa) - half :] = np.nan
    return CurvatureResult(grid, kappa, speed, w * dt, position_noise_m(pg))


def count_peaks(kappa: np.ndarray, prominence: float) -> np.ndarray:
    """Indices of peaks with at least ``prominence``, found separately on every finite stretch."""
    k = np.asarray(kappa, dtype=np.float64)
    finite = np.isfinite(k)
    peaks: list[np.ndarray] = []
    i, n = 0, len(k)
    while i < n:
        if not finite[i]:
            i += 1
            continue
        j = i
        while j < n and finite[j]:
            j += 1
        if j - i >= 3:
            idx, _ = find_peaks(k[i:j], prominence=prominence)
            peaks.append(idx + i)
        i = j
    return np.concatenate(peaks) if peaks else np.zeros(0, dtype=np.int64)


def curvature_peaks(
    t_s: np.ndarray,
    pos_m: np.ndarray,
    ref_kappa_1_m: np.ndarray | None = None,
    *,
    window_s: float | None = None,
    min_speed_m_s: float = CURVATURE_MIN_SPEED_M_S,
    prominence_min_1_m: float = CURVATURE_PROMINENCE_MIN_1_M,
    prominence_rel: float = CURVATURE_PROMINENCE_REL,
) -> tuple[int, CurvatureResult, np.ndarray, float]:
    """(number of peaks, curvature signal, peak indices into it, threshold used) of a flown path.

    ``window_s=None``: the smoothing window adapts to the path's position noise (:func:`noise_window_s`
    at the median speed), from :data:`CURVATURE_WINDOW_S` up to :data:`CURVATURE_WINDOW_MAX_S`."""
    thr = prominence_min_1_m
    if ref_kappa_1_m is not None:
        rk = np.asarray(ref_kappa_1_m, dtype=np.float64)
        rk = rk[np.isfinite(rk)]
        if len(rk):
            thr = max(thr, prominence_rel * float(np.percentile(rk, 95)))
    if window_s is None:
        grid, pg, dt = _uniform(t_s, pos_m)
        window_s = CURVATURE_WINDOW_S
        if len(grid) > 2 * (CURVATURE_POLYORDER + 2) and dt > 0:
            n = min(len(grid) - (1 - len(grid) % 2), round(CURVATURE_WINDOW_MAX_S / dt) | 1)
            speed = np.linalg.norm(savgol_filter(pg, n, 3, deriv=1, delta=dt, axis=0, mode="interp"), axis=1)
            moving = speed[speed >= min_speed_m_s]
            if len(moving):
                window_s = noise_window_s(position_noise_m(pg), dt, float(np.median(moving)), thr)
    c = curvature(t_s, pos_m, window_s, min_speed_m_s)
    idx = count_peaks(c.kappa_1_m, thr)
    return len(idx), c, idx, thr


def percentile_or_none(x: np.ndarray | None, q: float) -> float | None:
    if x is None:
        return None
    a = np.asarray(x, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if len(a) else None


def _reference_curvature(ref: Series, t0: int, t1: int) -> np.ndarray:
    r = ref.window(t0, t1)
    v, a = r.get("vel_ned_m_s"), r.get("acc_ned_m_s2")
    if v is not None and a is not None and v.shape[1:] == (3,) and a.shape[1:] == (3,) and np.isfinite(v).all() and np.isfinite(a).all():
        return curvature_from_derivatives(v, a)
    return curvature(r.t_s, r["pos_ned_m"]).kappa_1_m


def _loop_jitter(log: FlightLog, t0: int, t1: int) -> np.ndarray | None:
    if log.loop is not None and "jitter_us" in log.loop:
        return np.abs(log.loop.window(t0, t1)["jitter_us"])
    if log.loop is not None and "period_us" in log.loop:
        per = log.loop.window(t0, t1)["period_us"]
        per = per[np.isfinite(per)]
        return np.abs(per - np.median(per)) if len(per) else None
    return None


def loop_gaps(period_us: np.ndarray) -> tuple[int, float]:
    """(missed deadlines, longest period) of a fixed-rate loop from its step-to-step periods: a period of k
    nominal periods (the median, rounded) missed k - 1 deadlines."""
    per = period_us[np.isfinite(period_us)]
    if len(per) == 0:
        return 0, float("nan")
    nominal = float(np.median(per))
    if not nominal > 0:
        return 0, float(per.max())
    k = np.rint(per / nominal)
    return int(np.maximum(k - 1, 0).sum()), float(per.max())


def _step_times(log: FlightLog, t0: int, t1: int) -> np.ndarray | None:
    for s in (log.controller, log.loop):
        if s is not None and "step_us" in s:
            return s.window(t0, t1)["step_us"]
    return None


def compute_metrics(log: FlightLog, segment: str = "trajectory") -> dict[str, Any]:
    """Every metric of ``flightsvc analyze`` (:data:`METRIC_KEYS` first, then extra keys)."""
    where = log.path or log.source
    if log.reference is None or len(log.reference) == 0 or "pos_ned_m" not in log.reference:
        why = log.segment_note or "no /reference messages"
        att = _attitude_only(log, segment)
        if att is not None:
            return att
        raise MissingDataError(f"{where}: log has no position reference to compare the flight with ({why}), "
                               "nor attitude / rate setpoints to judge the inner loops on")
    if log.position is None or len(log.position) == 0:
        raise MissingDataError(f"{where}: log has no flown position")
    t0, t1 = log.segment(segment)
    ref = log.reference.window(t0, t1)
    if len(ref) == 0:
        raise MissingDataError(f"{where}: no reference samples in the {segment} segment [{t0}, {t1}] us")
    te = tracking_errors(ref.t_us, ref["pos_ned_m"], log.position.t_us, log.position["pos_ned_m"])
    out: dict[str, Any] = dict(rmse_metrics(te.err_ned_m))

    pos = log.position.window(t0, t1)
    ref_kappa = _reference_curvature(log.reference, t0, t1)
    n_peaks, _c, _idx, thr = curvature_peaks(pos.t_s, pos["pos_ned_m"], ref_kappa)
    out["curvature_peaks"] = int(n_peaks)
    steps = _step_times(log, t0, t1)
    out["step_p50_us"] = percentile_or_none(steps, 50)
    out["step_p99_us"] = percentile_or_none(steps, 99)
    out["jitter_p99_us"] = percentile_or_none(_loop_jitter(log, t0, t1), 99)
    out.update(effort_metrics(log, t0, t1))
    out["completed"] = bool(log.completed)
    if log.loop is not None and "period_us" in log.loop:
        win = log.loop.window(t0, t1)["period_us"]
        out["missed_deadlines"], out["longest_gap_us"] = loop_gaps(np.asarray(win[1:], dtype=float))
    else:
        out["missed_deadlines"], out["longest_gap_us"] = None, None
    # extras
    out["curvature_threshold_1_m"] = float(thr)
    out["curvature_window_s"] = float(_c.window_s)
    out["position_noise_m"] = float(_c.noise_m)
    out["curvature_peaks_ref"] = len(count_peaks(ref_kappa, thr))
    out["duration_s"] = (t1 - t0) * 1e-6
    out["samples"] = len(te.t_us)
    out["segment"] = segment
    out["position_source"] = log.position_source
    out["truncated"] = bool(log.truncated)
    if log.loop is not None and "fallback" in log.loop:
        fb = log.loop.window(t0, t1)["fallback"]
        out["fallback_steps"] = int(np.sum(fb.astype(bool))) if fb.dtype != object else 0
    out.update(obstacle_metrics(log))  # min_clearance_m, collisions (logs with a world)
    from .manipulator import manipulator_metrics

    out.update(manipulator_metrics(log, t0, t1))  # base/ee errors of an aerial-manipulator flight (issue 15)
    out["tracking"] = "position"
    out.update(attitude_metrics(log, t0, t1))
    return out


def _attitude_only(log: FlightLog, segment: str) -> dict[str, Any] | None:
    """The metrics of a flight without a position reference (a manual flight): the position keys None, the
    attitude and rate tracking of :mod:`.attitude` over the segment (None if there is none either)."""
    if log.attitude is None or (log.attitude_setpoint is None and log.rates_setpoint is None):
        return None
    t0, t1 = log.segment(segment) if log.default_segment is not None or segment == "all" else log.span()
    att = attitude_metrics(log, t0, t1)
    if all(att[k] is None for k in ATTITUDE_KEYS):
        return None
    out: dict[str, Any] = dict.fromkeys(METRIC_KEYS)
    steps = _step_times(log, t0, t1)
    out["step_p50_us"] = percentile_or_none(steps, 50)
    out["step_p99_us"] = percentile_or_none(steps, 99)
    out.update(effort_metrics(log, t0, t1))
    out["completed"] = bool(log.completed)
    out["tracking"] = "attitude"
    out.update(att)
    out["duration_s"] = (t1 - t0) * 1e-6
    out["segment"] = segment
    out["segment_note"] = log.segment_note
    out["truncated"] = bool(log.truncated)
    return out


def ordered(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """Metric keys in the documented order, then the rest."""
    out = {k: metrics[k] for k in METRIC_KEYS if k in metrics}
    out.update({k: v for k, v in metrics.items() if k not in out})
    return out
