"""Metric functions against closed forms (issue 6) and analyze() on synthetic logs."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from flightsvc.analysis import METRIC_KEYS, analyze
from flightsvc.analysis.flightlog import MissingDataError
from flightsvc.analysis.metrics import (
    CURVATURE_PROMINENCE_MIN_1_M,
    curvature,
    curvature_peaks,
    interp_onto,
    rmse_metrics,
    tracking_errors,
)
from flightsvc.telemetry.mcap_log import McapLogWriter, write_synthetic_log


def _line(t: np.ndarray) -> np.ndarray:
    return np.column_stack([0.5 * t, -0.2 * t, -1.0 - 0.1 * t])


def test_constant_offset_gives_that_rmse() -> None:
    t_us = np.arange(0, 5_000_000, 10_000)
    ref = _line(t_us * 1e-6)
    off = np.array([0.3, -0.4, 0.12])
    te = tracking_errors(t_us, ref, t_us, ref + off)
    m = rmse_metrics(te.err_ned_m)
    assert m["rmse_x_m"] == pytest.approx(0.3, abs=1e-12)
    assert m["rmse_y_m"] == pytest.approx(0.4, abs=1e-12)
    assert m["rmse_z_m"] == pytest.approx(0.12, abs=1e-12)
    assert m["rmse_3d_m"] == pytest.approx(math.sqrt(0.09 + 0.16 + 0.0144), abs=1e-12)
    assert m["mean_err_m"] == pytest.approx(m["rmse_3d_m"]) and m["max_err_m"] == pytest.approx(m["rmse_3d_m"])


def test_sinusoidal_error_rmse_is_amplitude_over_sqrt2() -> None:
    t_us = np.arange(0, 10_000_000, 5_000)
    ref = _line(t_us * 1e-6)
    err = np.zeros_like(ref)
    err[:, 2] = 0.2 * np.sin(2 * np.pi * 1.0 * t_us * 1e-6)
    m = rmse_metrics(tracking_errors(t_us, ref, t_us, ref + err).err_ned_m)
    assert m["rmse_z_m"] == pytest.approx(0.2 / math.sqrt(2), rel=1e-3)
    assert m["max_err_m"] == pytest.approx(0.2, rel=1e-4)


def test_errors_are_on_the_reference_time_base() -> None:
    # reference at 100 Hz, flown position at 30 Hz on other instants, moving linearly: exact interpolation
    t_ref = np.arange(1_000_000, 3_000_000, 10_000)
    t_pos = np.arange(0, 2_500_000, 33_333)
    ref = _line(t_ref * 1e-6)
    pos = _line(t_pos * 1e-6) + np.array([0.1, 0.0, 0.0])
    te = tracking_errors(t_ref, ref, t_pos, pos)
    # reference samples after the last flown sample are dropped, not extrapolated
    assert te.t_us[0] == t_ref[0] and te.t_us[-1] <= t_pos[-1]
    assert len(te.t_us) == np.sum(t_ref <= t_pos[-1])
    assert np.allclose(te.err_ned_m, [0.1, 0.0, 0.0], atol=1e-12)


def test_interp_onto_nan_and_outside() -> None:
    t = np.array([0, 10, 20, 30])
    v = np.array([0.0, 1.0, np.nan, 3.0])
    out = interp_onto(t, v, np.array([-5, 5, 12, 25, 30, 40]))
    assert np.isnan(out[0]) and out[1] == pytest.approx(0.5) and np.isnan(out[2]) and np.isnan(out[3])
    assert out[4] == pytest.approx(3.0) and np.isnan(out[5])


def test_circle_has_constant_curvature_and_no_peaks() -> None:
    r_m, period_s = 1.5, 8.0
    t = np.arange(0.0, 16.0, 0.01)
    w = 2 * np.pi / period_s
    p = np.column_stack([r_m * np.cos(w * t), r_m * np.sin(w * t), np.full_like(t, -1.0)])
    c = curvature(t, p)
    inner = c.kappa_1_m[60:-60]
    assert np.allclose(inner, 1.0 / r_m, rtol=1e-2)  # smoothing bias < 1 %
    n, *_ = curvature_peaks(t, p, ref_kappa_1_m=np.full(len(t), 1 / r_m))
    assert n == 0
    # a helix: kappa = r / (r^2 + c^2) with c the climb per radian
    climb = 0.3  # m/s
    ph = p.copy()
    ph[:, 2] = -1.0 - climb * t
    c_rad = climb / w
    assert np.allclose(curvature(t, ph).kappa_1_m[60:-60], r_m / (r_m**2 + c_rad**2), rtol=1e-2)


@pytest.mark.parametrize(("f_hz", "duration_s"), [(1.0, 5.0), (0.5, 8.0), (2.0, 3.0)])
def test_known_oscillation_gives_its_number_of_peaks(f_hz: float, duration_s: float) -> None:
    # straight line at 1 m/s with a lateral wobble: one curvature peak at every crest and trough
    t = np.arange(0.0, duration_s, 0.01)
    amp = 2.0 / (2 * np.pi * f_hz) ** 2  # crest curvature 2 1/m, above the 0.5 1/m threshold
    p = np.column_stack([1.0 * t, amp * np.sin(2 * np.pi * f_hz * t), np.full_like(t, -1.0)])
    n, c, idx, thr = curvature_peaks(t, p, ref_kappa_1_m=np.zeros(len(t)))
    assert thr == CURVATURE_PROMINENCE_MIN_1_M
    # crests at (k + 1/2) / (2 f); the first and last half window (0.3 s) are not analysed
    crests = (np.arange(0, 2 * f_hz * duration_s) + 0.5) / (2 * f_hz)
    expected = int(np.sum((crests > 0.3 + 0.01) & (crests < t[-1] - 0.3 - 0.01)))
    assert expected >= 4 and n == expected
    # peaks sit at the crests, where the curvature is amp (2 pi f)^2 / v^2
    assert np.allclose(np.abs(np.sin(2 * np.pi * f_hz * c.t_s[idx])), 1.0, atol=0.02)
    assert 0.75 * 2.0 < np.median(c.kappa_1_m[idx]) < 2.05  # smoothing passes 81 % at 2 Hz


def test_straight_line_and_hover_have_no_peaks() -> None:
    t = np.arange(0.0, 10.0, 0.01)
    rng = np.random.default_rng(1)
    p = _line(t) + rng.normal(0, 0.0005, (len(t), 3))
    assert curvature_peaks(t, p, np.zeros(len(t)))[0] == 0
    hover = np.tile([0.0, 0.0, -1.0], (len(t), 1)) + rng.normal(0, 0.002, (len(t), 3))
    n, c, _, _ = curvature_peaks(t, hover, np.zeros(len(t)))
    assert n == 0 and np.all(np.isnan(c.kappa_1_m))  # undefined below the minimum speed


def _synthetic(**kw: object) -> io.BytesIO:
    buf = io.BytesIO()
    write_synthetic_log(buf, background_flush=False, **kw)
    buf.seek(0)
    return buf


def test_analyze_synthetic_offset_and_keys() -> None:
    m = analyze(_synthetic(duration_s=4.0, offset_ned_m=(0.1, -0.05, 0.02), step_us=25.0))
    assert list(m)[: len(METRIC_KEYS)] == list(METRIC_KEYS)
    assert m["rmse_x_m"] == pytest.approx(0.1, abs=1e-9)
    assert m["rmse_y_m"] == pytest.approx(0.05, abs=1e-9)
    assert m["rmse_z_m"] == pytest.approx(0.02, abs=1e-9)
    assert m["curvature_peaks"] == 0
    assert m["duration_s"] == pytest.approx(4.0)
    assert 25.0 <= m["step_p50_us"] <= m["step_p99_us"] < 40.0
    assert 0 < m["jitter_p99_us"] < 30.0
    assert m["completed"] is True


def test_analyze_oscillating_run_counts_wobbles_and_excludes_takeoff() -> None:
    m = analyze(_synthetic(duration_s=6.0, radius_m=2.0, period_s=12.0, osc_amp_m=0.03, osc_hz=1.5))
    # radial wobble on a circle: crests and troughs of the wobble, 2 per period
    assert abs(m["curvature_peaks"] - 2 * 1.5 * 6.0) <= 2
    assert m["rmse_3d_m"] == pytest.approx(0.03 / math.sqrt(2), rel=0.05)
    m_all = analyze(_synthetic(duration_s=6.0, radius_m=2.0, period_s=12.0, osc_amp_m=0.03, osc_hz=1.5), segment="all")
    assert m_all["duration_s"] == pytest.approx(8.0)  # hover before and after included


def test_missing_reference_is_a_clear_error() -> None:
    buf = io.BytesIO()
    with McapLogWriter(buf, {}, background_flush=False) as w:
        w.write("/mavlink/LOCAL_POSITION_NED", 0, {"x": 0.0, "y": 0.0, "z": -1.0})
    buf.seek(0)
    with pytest.raises(MissingDataError, match="no position reference"):
        analyze(buf)


def test_noise_estimate_and_adaptive_window() -> None:
    from flightsvc.analysis.metrics import CURVATURE_WINDOW_MAX_S, CURVATURE_WINDOW_S, position_noise_m

    rng = np.random.default_rng(3)
    t = np.arange(0.0, 20.0, 0.01)
    r_m, w = 0.5, 2 * np.pi / 8.0  # the Crazyflie circle: 0.39 m/s
    clean = np.column_stack([r_m * np.cos(w * t), r_m * np.sin(w * t), np.full_like(t, -1.0)])
    noisy = clean + rng.normal(0.0, 0.005, clean.shape)
    assert position_noise_m(noisy) == pytest.approx(0.005, rel=0.1)
    assert position_noise_m(clean) < 1e-4
    ref_k = np.full(len(t), 1.0 / r_m)
    n_clean, c_clean, _, _ = curvature_peaks(t, clean, ref_k)
    assert n_clean == 0 and c_clean.window_s == pytest.approx(CURVATURE_WINDOW_S, abs=0.011)
    # 5 mm of estimate noise at 0.39 m/s: a fixed 0.6 s window sees dozens of "peaks", the adapted one none
    n_fixed, *_ = curvature_peaks(t, noisy, ref_k, window_s=CURVATURE_WINDOW_S)
    n_adapt, c_adapt, _, _ = curvature_peaks(t, noisy, ref_k)
    assert n_fixed > 20
    assert n_adapt <= 2 and CURVATURE_WINDOW_S < c_adapt.window_s <= CURVATURE_WINDOW_MAX_S + 0.011
    # a real 0.5 Hz radial wobble of 2 cm on top of the noise is still counted: it modulates the curvature
    # (1/R +- a (2 pi f)^2 / v^2 = 2 +- 1.3 1/m) once per period, 10 periods minus the trimmed ends
    wob = noisy + 0.02 * np.sin(2 * np.pi * 0.5 * t)[:, None] * np.column_stack([np.cos(w * t), np.sin(w * t), 0 * t])
    n_wob, *_ = curvature_peaks(t, wob, ref_k)
    assert 8 <= n_wob <= 10
