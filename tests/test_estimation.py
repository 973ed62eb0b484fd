"""Estimators on a known truth: a helix flown by an ideal multirotor (attitude from the specific force),
measured with the ESO paper's noise levels (0.010 m, 0.0175 rad, gyro 0.0175 rad/s)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from firmware_profiles.frames import GRAVITY_M_S2
from flightsvc.estimation import ESTIMATOR_REGISTRY, Estimator, LinearESO, make_estimator
from flightsvc.estimation.synthetic import helix_flight

ESTIMATORS = ESTIMATOR_REGISTRY.names(include_hidden=True)  # built-ins, entry points, the template


def run_filter(est: Estimator, drop: float = 0.0, seed: int = 1, duration_s: float = 12.0):
    errs_p, errs_v, raw_p, health_bad = [], [], [], 0
    for ev in helix_flight(duration_s=duration_s, seed=seed, drop=drop):
        if ev.kind == "imu":
            est.on_imu(ev.t_us, *ev.data)
        else:
            est.on_pose(ev.t_us, *ev.data)
            raw_p.append(ev.data[0] - ev.truth_pos_ned_m)
        s = est.estimate(ev.t_us)
        if s is not None and ev.t_us > 2_000_000 and ev.kind == "imu":
            errs_p.append(s.pos_ned_m - ev.truth_pos_ned_m)
            errs_v.append(s.vel_ned_m_s - ev.truth_vel_ned_m_s)
            if not est.health().ok:
                health_bad += 1
    rmse = lambda e: float(np.sqrt(np.mean(np.sum(np.square(e), axis=1))))  # noqa: E731
    return rmse(np.array(errs_p)), rmse(np.array(errs_v)), rmse(np.array(raw_p)), health_bad


def test_kalman_beats_raw_position_by_2x_and_velocity_below_5cm_s():
    est = make_estimator("kalman")
    pos_rmse, vel_rmse, raw_rmse, _ = run_filter(est)
    assert pos_rmse < raw_rmse / 2.0, (pos_rmse, raw_rmse)
    assert vel_rmse < 0.05, vel_rmse


def test_kalman_finite_difference_velocity_is_a_choice_and_noisier_at_1cm_noise():
    fd = make_estimator("kalman", velocity="finite_difference")
    kf = make_estimator("kalman")
    _, vel_fd, _, _ = run_filter(fd)
    _, vel_kf, _, _ = run_filter(kf)
    assert np.isfinite(vel_fd) and vel_fd > vel_kf  # 1 cm noise at 30 Hz: differences are noisy
    assert vel_fd < 0.5  # but the outlier fallback keeps it bounded


def test_kalman_degrades_gracefully_with_30_percent_dropped_poses():
    est = make_estimator("kalman")
    pos_rmse, vel_rmse, raw_rmse, _ = run_filter(est, drop=0.3)
    assert pos_rmse < raw_rmse  # still better than the raw measurement
    assert vel_rmse < 0.08


def test_kalman_prediction_only_sets_health_flag_and_grows_covariance():
    est = make_estimator("kalman")
    est.on_pose(0, np.zeros(3), np.array([1.0, 0, 0, 0]))
    for k in range(1, 10):
        est.on_imu(k * 4000, np.array([0.0, 0.0, -GRAVITY_M_S2]), np.zeros(3))
        est.on_pose(k * 33_000, np.zeros(3), np.array([1.0, 0, 0, 0]))
    assert est.health().ok
    sig0 = est.internals()["pos_sigma_m"][0]
    for k in range(1, 150):  # 0.6 s of IMU only
        est.on_imu(330_000 + k * 4000, np.array([0.0, 0.0, -GRAVITY_M_S2]), np.zeros(3))
    s = est.estimate(330_000 + 150 * 4000)
    assert not est.health().ok
    assert est.internals()["pos_sigma_m"][0] > 2 * sig0
    assert np.all(np.abs(s.pos_ned_m) < 0.05)  # hovering IMU: stays put


def test_kalman_late_out_of_order_pose_is_fused_by_replay():
    rng = np.random.default_rng(0)
    a, b = make_estimator("kalman"), make_estimator("kalman")
    poses = [(k * 33_000, np.array([0.1 * k * 0.033, 0.0, -1.0]) + rng.normal(0, 0.01, 3)) for k in range(40)]
    q = np.array([1.0, 0, 0, 0])
    for e in (a, b):
        e.on_pose(*poses[0], q)
    for k in range(1, 40):
        a.on_pose(poses[k][0], poses[k][1], q)
    # b receives every 5th pose late: after the next one
    pending = None
    for k in range(1, 40):
        if k % 5 == 0:
            pending = poses[k]
            continue
        b.on_pose(poses[k][0], poses[k][1], q)
        if pending is not None:
            b.on_pose(pending[0], pending[1], q)
            pending = None
    sa, sb = a.estimate(poses[-1][0]), b.estimate(poses[-1][0])
    assert b.health().n_late >= 6
    assert np.allclose(sa.pos_ned_m, sb.pos_ned_m, atol=1e-9)
    assert np.allclose(sa.vel_ned_m_s, sb.vel_ned_m_s, atol=1e-9)


def test_nonfinite_measurements_are_rejected_not_fused():
    for name in ESTIMATORS:
        est = make_estimator(name)
        est.on_pose(0, np.zeros(3), np.array([1.0, 0, 0, 0]))
        est.on_pose(10_000, np.array([np.nan, 0, 0]), np.array([1.0, 0, 0, 0]))
        s = est.estimate(10_000)
        assert np.all(np.isfinite(s.pos_ned_m)), name
        assert est.health().n_rejected == 1, name


@pytest.mark.parametrize("name", ESTIMATORS)
def test_estimator_contract(name):
    est = make_estimator(name)
    assert isinstance(est, Estimator)
    assert est.estimate(0) is None
    assert not est.health().ok
    est.on_pose(0, np.array([1.0, 2.0, -3.0]), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3))
    est.on_imu(1000, np.array([0.0, 0.0, -GRAVITY_M_S2]), np.zeros(3))
    est.on_command(1000, np.zeros(3), np.zeros(3))
    s = est.estimate(2000)
    assert s is not None
    assert s.t_us == 2000 or name == "vehicle"
    assert np.allclose(s.pos_ned_m, [1.0, 2.0, -3.0], atol=1e-3)
    json.dumps(est.internals())
    json.dumps(est.config())
    est.reset()
    assert est.estimate(0) is None


def test_linear_eso_gains_follow_bandwidth_parameterization():
    eso = LinearESO(2, 10.0)
    assert np.allclose(eso.gains[0], [30.0, 300.0, 1000.0])  # 3w, 3w^2, w^3 -> eq. (15)
    eso1 = LinearESO(1, 4.0)
    assert np.allclose(eso1.gains[0], [8.0, 16.0])  # 2w, w^2 -> eq. (33)


def _eso_track(force_fn, w_o=15.0, duration_s=8.0, noise_m=0.0, seed=0):
    """Double integrator p'' = u + d(t) with u = 0; the ESO sees p at 100 Hz."""
    rng = np.random.default_rng(seed)
    dt = 0.001
    est = make_estimator("eso", pos_bandwidth_rad_s=w_o)
    p, v = np.zeros(3), np.zeros(3)
    ts, d_true, d_hat = [], [], []
    q = np.array([1.0, 0, 0, 0])
    for k in range(int(duration_s / dt)):
        t = k * dt
        d = force_fn(t)
        v = v + d * dt
        p = p + v * dt
        if k % 10 == 0:
            est.on_command(int(t * 1e6), np.zeros(3), None)
            est.on_pose(int(t * 1e6), p + rng.normal(0, noise_m, 3) if noise_m else p, q)
            ts.append(t)
            d_true.append(d[0])
            d_hat.append(est.disturbance_acc_ned_m_s2[0])
    return np.array(ts), np.array(d_true), np.array(d_hat)


def test_position_eso_tracks_a_step_force_after_settling():
    ts, d, dh = _eso_track(lambda t: np.array([1.0 if t >= 1.0 else 0.0, 0.0, 0.0]))
    settled = ts > 1.0 + 8.0 / 15.0  # ~8/w_o for a triple pole
    assert np.max(np.abs(dh[settled] - d[settled])) < 0.02


def test_position_eso_tracks_half_hertz_sinusoid_with_expected_phase_delay():
    w = 2 * np.pi * 0.5
    ts, d, dh = _eso_track(lambda t: np.array([np.sin(w * t), 0.0, 0.0]), duration_s=10.0)
    m = ts > 3.0
    lags = np.arange(0, 0.5, 0.01)
    errs = [np.mean((np.interp(ts[m] - lag, ts, d) - dh[m]) ** 2) for lag in lags]
    delay = lags[int(np.argmin(errs))]
    # third-order observer: phase 3 atan(w / w_o) -> 0.18 s at 0.5 Hz and w_o = 15 rad/s (paper: ~0.18 s)
    expected = 3 * np.arctan(w / 15.0) / w
    assert abs(delay - expected) <= 0.02, (delay, expected)
    assert np.max(np.abs(np.interp(ts[m] - delay, ts, d) - dh[m])) < 0.1


def test_kalman_compiled_update_equals_filterpy_update():
    a, b = make_estimator("kalman"), make_estimator("kalman", update="filterpy")
    for e in (a, b):
        run_filter(e, duration_s=4.0)
    sa, sb = a.estimate(4_000_000), b.estimate(4_000_000)
    assert np.allclose(sa.pos_ned_m, sb.pos_ned_m, atol=1e-10)
    assert np.allclose(sa.vel_ned_m_s, sb.vel_ned_m_s, atol=1e-10)
    assert np.allclose(a.P, b.P, atol=1e-12)
    assert a.health().n_rejected == b.health().n_rejected


def _events(seed: int = 2, duration_s: float = 4.0, **kw):
    return list(helix_flight(duration_s=duration_s, seed=seed, **kw))


def _feed(est, events):
    for ev in events:
        (est.on_imu if ev.kind == "imu" else est.on_pose)(ev.t_us, *ev.data)


def _disordered(events, every: int = 7, outlier_at: int = 40):
    """Every ``every``-th pose delivered after the next event (late, out of order), pose ``outlier_at``
    moved by 0.5 m (a mocap outlier)."""
    out, pending, k = [], None, 0
    for ev in events:
        if ev.kind == "pose":
            k += 1
            if k == outlier_at:
                ev = type(ev)(ev.t_us, "pose", (ev.data[0] + np.array([0.5, 0.0, 0.0]), ev.data[1]),
                              ev.truth_pos_ned_m, ev.truth_vel_ned_m_s)
            if k % every == 0:
                pending = ev
                continue
        out.append(ev)
        if pending is not None and ev is not pending:
            out.append(pending)
            pending = None
    return out


@pytest.mark.parametrize("velocity", ["filter", "finite_difference"])
def test_kalman_compiled_equals_filterpy_with_late_poses_and_an_outlier(velocity):
    """The compiled update is filterpy's KalmanFilter.update arithmetic: the same numbers through
    rewind-and-replay of late poses and the outlier gate."""
    evs = _disordered(_events())
    a = make_estimator("kalman", velocity=velocity)
    b = make_estimator("kalman", velocity=velocity, update="filterpy")
    for e in (a, b):
        _feed(e, evs)
    ha, hb = a.health(), b.health()
    assert ha.n_late >= 10 and ha.n_rejected >= 1  # the late poses were replayed, the outlier gated
    assert (ha.n_pose, ha.n_imu, ha.n_late, ha.n_rejected) == (hb.n_pose, hb.n_imu, hb.n_late, hb.n_rejected)
    assert np.allclose(a.x, b.x, atol=1e-10)
    assert np.allclose(a.P, b.P, atol=1e-12)
    sa, sb = a.estimate(4_010_000), b.estimate(4_010_000)
    assert np.allclose(sa.vel_ned_m_s, sb.vel_ned_m_s, atol=1e-10)
    assert np.allclose(sa.q_frd2ned, sb.q_frd2ned, atol=1e-12)


def test_kalman_late_poses_give_the_in_order_result():
    """Fixed-lag rewind-and-replay: late arrivals (within the history) end in the state the in-order
    sequence gives -- filter and finite-difference buffer alike."""
    evs = _events()
    late = _disordered(evs, outlier_at=-1)
    for velocity in ("filter", "finite_difference"):
        a, b = make_estimator("kalman", velocity=velocity), make_estimator("kalman", velocity=velocity)
        _feed(a, evs)
        _feed(b, late)
        assert b.health().n_late >= 10 and b.health().n_rejected == 0
        sa, sb = a.estimate(4_000_000), b.estimate(4_000_000)
        assert np.allclose(sa.pos_ned_m, sb.pos_ned_m, atol=1e-9)
        assert np.allclose(sa.vel_ned_m_s, sb.vel_ned_m_s, atol=1e-9)
        assert np.allclose(a.P, b.P, atol=1e-12)


def test_make_state_equals_the_constructor():
    from flightsvc.control.base import VehicleState
    from flightsvc.estimation.base import make_state

    v = [np.arange(3.0) + i for i in range(6)]
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for extra in ((), (v[4], v[5])):
        fast = make_state(7, v[0], v[1], q, v[2], v[3], *extra)
        slow = VehicleState(7, v[0], v[1], q, v[2], v[3], *extra)
        assert type(fast) is VehicleState and repr(fast) == repr(slow)
        with pytest.raises(AttributeError):  # still frozen
            fast.t_us = 3  # type: ignore[misc]


def test_kalman_two_point_finite_difference_is_the_backward_difference():
    """fd_window_s=0: the paper's finite difference taken literally, (p_k - p_{k-1}) / dt."""
    rng = np.random.default_rng(4)
    est = make_estimator("kalman", velocity="finite_difference", fd_window_s=0.0, pos_noise_m=0.001)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    v_true = np.array([0.5, -0.2, 0.1])
    prev = None
    for k in range(200):
        t = k * 10_000
        z = v_true * t * 1e-6 + rng.normal(0, 0.001, 3)
        est.on_pose(t, z, q)
        s = est.estimate(t)
        if k == 20:  # the filter has converged (before, its velocity may still disagree: fallbacks)
            n_fallbacks = est.internals()["fd_fallbacks"]
        if k > 20:
            assert np.allclose(s.vel_ned_m_s, (z - prev) / 0.01, atol=1e-9)
        prev = z
    assert est.internals()["fd_fallbacks"] == n_fallbacks


def _fd_rmse(noise_m: float, **params):
    est = make_estimator("kalman", velocity="finite_difference", pos_noise_m=noise_m, **params)
    err = []
    for ev in helix_flight(duration_s=12.0, seed=7, imu_hz=50.0, pose_hz=100.0, pos_noise_m=noise_m):
        (est.on_imu if ev.kind == "imu" else est.on_pose)(ev.t_us, *ev.data)
        if ev.kind == "pose" and ev.t_us > 2_000_000:
            err.append(est.estimate(ev.t_us).vel_ned_m_s - ev.truth_vel_ned_m_s)
    return float(np.sqrt(np.mean(np.sum(np.square(err), axis=1)))), est


def test_kalman_finite_difference_window_is_sized_from_the_noise():
    """The default window minimizes noise (12 sigma^2 dt / T^3 per axis) plus lag (a T / 2): T^5 = 72 sigma^2
    dt / a^2.  At the ESO paper's 1 cm noise and 100 Hz that is 0.15 s and an error ~20x below the two-point
    difference's (sqrt(6) sigma / dt = 2.4 m/s); at a motion-capture 0.5 mm, the paper's setting, a 45 ms
    window and a few cm/s."""
    rmse_auto, est = _fd_rmse(0.010)
    assert est.internals()["fd_window_s"] == pytest.approx((72 * 0.010**2 * 0.01) ** 0.2, rel=0.02)
    rmse_two, _ = _fd_rmse(0.010, fd_window_s=0.0)
    assert rmse_two == pytest.approx(np.sqrt(6) * 0.010 / 0.01, rel=0.1)
    assert rmse_auto < rmse_two / 15 and rmse_auto < 0.15
    rmse_mocap, est = _fd_rmse(0.0005)
    assert est.internals()["fd_window_s"] == pytest.approx(0.045, abs=0.005)
    assert rmse_mocap < 0.04


def test_kalman_finite_difference_falls_back_to_the_filter_on_an_outlier_reading():
    """A 0.5 m mocap outlier would throw the slope by metres per second: the filter's velocity stands in
    while the outlier is in the window."""
    evs = _disordered(_events(pose_hz=100.0, imu_hz=50.0), every=10**9, outlier_at=200)
    t_out = [e.t_us for e in evs if e.kind == "pose"][199]
    est = make_estimator("kalman", velocity="finite_difference")
    worst = 0.0
    for ev in evs:
        (est.on_imu if ev.kind == "imu" else est.on_pose)(ev.t_us, *ev.data)
        if ev.kind == "pose" and t_out <= ev.t_us <= t_out + 200_000:
            worst = max(worst, float(np.linalg.norm(est.estimate(ev.t_us).vel_ned_m_s - ev.truth_vel_ned_m_s)))
    assert est.internals()["fd_fallbacks"] >= 10
    assert worst < 0.5  # the slope through the outlier would be off by ~1 m/s


@pytest.mark.parametrize("impl", ["compiled", "reference"])
def test_kalman_long_flight_with_fast_imu_keeps_its_buffers_bounded(impl):
    """1 kHz IMU and 100 Hz poses for 30 s: the event log and snapshots are pruned to the history, a late
    pose is still replayed at the end, and the estimate stays on the truth."""
    est = make_estimator("kalman", impl=impl)
    evs = list(helix_flight(duration_s=30.0, seed=5, imu_hz=1000.0, pose_hz=100.0))
    _feed(est, evs)
    assert est.filter.n_events < 1200 and est.filter.n_snapshots < 20  # ~0.55 s of history
    last = evs[-1]
    est.on_pose(last.t_us - 100_000, *[e for e in evs if e.kind == "pose"][-11].data)
    h = est.health()
    assert h.ok and h.n_late == 1
    s = est.estimate(last.t_us)
    assert np.linalg.norm(s.pos_ned_m - last.truth_pos_ned_m) < 0.02


def test_kalman_inputs_are_converted_or_refused():
    est = make_estimator("kalman")
    est.on_pose(0, [0.0, 0.0, -1.0], (1, 0, 0, 0))  # lists / tuples / ints are converted
    est.on_imu(1000, np.zeros(6)[::2], np.zeros(3, np.float32))
    assert est.health().n_imu == 1
    with pytest.raises(ValueError):
        est.on_pose(2000, np.zeros(2), np.array([1.0, 0, 0, 0]))


def test_vehicle_pass_through_float_entry_equals_on_pose() -> None:
    """The runner's lockstep entry (plain floats) gives the state on_pose gives; NaN and late poses are
    rejected the same way."""
    from flightsvc.estimation.vehicle import VehicleEstimator

    rng = np.random.default_rng(4)
    a, b = VehicleEstimator(), VehicleEstimator()
    for k in range(50):
        vals = tuple(float(np.float32(x)) for x in rng.normal(size=13))
        t = 10_000 * k if k != 30 else 10_000 * 28  # one late pose
        if k == 40:
            vals = (*vals[:5], float("nan"), *vals[6:])
        a.on_pose(t, np.array(vals[0:3]), np.array(vals[6:10]), np.array(vals[3:6]), np.array(vals[10:13]))
        b.on_pose_values(t, vals)
        sa, sb = a.estimate(t), b.estimate(t)
        for f in ("t_us", "pos_ned_m", "vel_ned_m_s", "q_frd2ned", "rates_frd_rad_s", "acc_ned_m_s2"):
            assert np.array_equal(getattr(sa, f), getattr(sb, f)), (k, f)
        assert a.health() == b.health()
    assert b.health().n_late == 1 and b._n_rej == 1


# --- the compiled estimators against their readable references (impl="reference") --------------------------


def _messy_events(seed: int, late: bool, outliers: bool, drop: float, duration_s: float = 6.0):
    """A seeded helix flight as (t_us, kind, a, b) tuples; with ``outliers`` ~3 % of the poses moved by 2 m
    (sigma) and ~1 % with a NaN; with ``late`` ~5 % of the events delivered up to 7 events late and every
    97th one 60 events late (beyond the history for some)."""
    fl = list(helix_flight(duration_s=duration_s, seed=seed, drop=drop, imu_hz=50.0, pose_hz=100.0))
    rng = np.random.default_rng(seed + 100)
    ev = [(e.t_us, e.kind, np.array(e.data[0], float), np.array(e.data[1], float)) for e in fl]
    if outliers:
        for i in range(len(ev)):
            if ev[i][1] != "imu" and rng.random() < 0.03:
                ev[i] = (ev[i][0], ev[i][1], ev[i][2] + rng.normal(0, 2.0, 3), ev[i][3])
            if ev[i][1] != "imu" and rng.random() < 0.01:
                p = ev[i][2].copy()
                p[1] = np.nan
                ev[i] = (ev[i][0], ev[i][1], p, ev[i][3])
    if late:
        for i in range(len(ev) - 8):
            if rng.random() < 0.05:
                j = i + int(rng.integers(1, 8))
                ev[i], ev[j] = ev[j], ev[i]
        for i in range(0, len(ev), 97):  # some very late
            if i + 60 < len(ev):
                ev.insert(i + 60, ev.pop(i))
    return ev


_STATE_FIELDS = ("pos_ned_m", "vel_ned_m_s", "q_frd2ned", "rates_frd_rad_s", "acc_ned_m_s2",
                 "disturbance_acc_ned_m_s2", "disturbance_ang_acc_frd_rad_s2")
_ESO_COMMAND = (np.array([0.1, -0.2, -9.7]), np.array([0.01, 0.0, -0.02]))


def _assert_states_close(sa, sb, rtol: float) -> None:
    assert (sa is None) == (sb is None)
    if sa is None:
        return
    assert sa.t_us == sb.t_us
    for f in _STATE_FIELDS:
        va, vb = getattr(sa, f), getattr(sb, f)
        assert (va is None) == (vb is None), f
        if va is not None:
            np.testing.assert_allclose(va, vb, rtol=0, atol=rtol * max(1.0, float(np.max(np.abs(va)))), err_msg=f)


KALMAN_VARIANTS = [{}, {"velocity": "finite_difference"}, {"velocity": "finite_difference", "fd_window_s": 0.0},
                   {"history_us": 100_000}, {"update": "filterpy"}]


@pytest.mark.parametrize("messy", [False, True], ids=["in_order", "late_outliers_nan_drops"])
@pytest.mark.parametrize("params", KALMAN_VARIANTS, ids=lambda p: ",".join(f"{k}={v}" for k, v in p.items()) or "default")
def test_kalman_compiled_equals_the_readable_reference(params, messy):
    """CompiledKalman == ReferenceKalman within 1e-12 (relative to max(1, |value|); the matrix products sum in
    another order), after every measurement: the estimate, x, P, the counters (fused, late, rejected), the
    finite-difference fallbacks -- through late poses, rewind-and-replay, poses older than the history, gated
    outliers, NaN poses and dropped poses."""
    a = make_estimator("kalman", **params)
    b = make_estimator("kalman", impl="reference", **params)
    assert type(a.filter).__name__ == "CompiledKalman" and type(b.filter).__name__ == "ReferenceKalman"
    for n, (t, kind, x, y) in enumerate(_messy_events(3, messy, messy, 0.2 if messy else 0.0)):
        for e in (a, b):
            (e.on_imu if kind == "imu" else e.on_pose)(t, x, y)
        _assert_states_close(a.estimate(t + 3000), b.estimate(t + 3000), 1e-12)
        assert a.health() == b.health(), n
        assert a.internals()["fd_fallbacks"] == b.internals()["fd_fallbacks"], n
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-12 * max(1.0, float(np.max(np.abs(a.x)))))
        np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-12 * float(np.max(np.abs(a.P))))
    h = a.health()
    if messy:  # the sequence exercised what it is meant to
        assert h.n_late > 100 and h.n_rejected > 10
        if params.get("velocity") == "finite_difference":
            assert a.internals()["fd_fallbacks"] > 10


@pytest.mark.parametrize("messy", [False, True], ids=["in_order", "late_outliers_nan_drops"])
@pytest.mark.parametrize("params", [{}, {"pos_bandwidth_rad_s": 25.0, "att_bandwidth_rad_s": 60.0}])
def test_eso_compiled_equals_the_readable_reference(params, messy):
    """The ESO's compiled kernels == its NumPy updates (eso_update, eso_predict, ReferenceEsoOps) within 1e-12
    (relative to max(1, |value|)) after every input, with late, NaN and dropped poses."""
    a = make_estimator("eso", **params)
    b = make_estimator("eso", impl="reference", **params)
    for t, kind, x, y in _messy_events(3, messy, messy, 0.2 if messy else 0.0):
        for e in (a, b):
            (e.on_imu if kind == "imu" else e.on_pose)(t, x, y)
            if kind != "imu":
                e.on_command(t, *_ESO_COMMAND)
        _assert_states_close(a.estimate(t + 3000), b.estimate(t + 3000), 1e-12)
        assert a.health() == b.health()
    if messy:
        assert a.health().n_late > 10 and a.health().n_rejected > 0
    eso_a, eso_b = LinearESO(3, [5.0, 9.0]), LinearESO(3, [5.0, 9.0], impl="reference")
    rng = np.random.default_rng(0)
    for _ in range(200):
        y, u, dt = rng.normal(size=2), rng.normal(size=2), float(rng.choice([0.004, 0.01, 0.03]))
        np.testing.assert_allclose(eso_a.predict(u, dt), eso_b.predict(u, dt), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(eso_a.update(y, u, dt), eso_b.update(y, u, dt), rtol=1e-12, atol=1e-12)


def test_estimator_impl_is_checked():
    with pytest.raises(ValueError, match="impl must be"):
        make_estimator("kalman", impl="fast")
    with pytest.raises(ValueError, match="impl must be"):
        make_estimator("eso", impl="fast")


# sha256 (first 16 hex digits) of the estimates, health and internals over the sequences of
# _estimator_digest, recorded from the code before the readable filters were split from the kernels
ESTIMATOR_PINNED = {
    "0-0": "f2523c50bc472637",
    "0-1": "744800fe1e49602d",
    "1-0": "6c0fb726ac3a8958",
    "1-1": "a4fa252728bfe329",
    "2-0": "104a125f81f510e7",
    "2-1": "6e148e19eebc467b",
    "3-0": "43bc719e88a5b32b",
    "3-1": "3ae2cdc421fa1d0d",
    "4-0": "0fec22d061028b15",
    "4-1": "2249b6d844a7529c",
    "5-0": "d5826df0f4d99b09",
    "5-1": "07a6c30839fede41",
    "6-0": "bbc2334d46a9c988",
    "6-1": "8ee84d246bb4c8b4",
}
_PINNED_CASES = [("vehicle", {}), ("kalman", {}), ("kalman", {"velocity": "finite_difference"}),
                 ("kalman", {"velocity": "finite_difference", "fd_window_s": 0.0}), ("eso", {}),
                 ("kalman", {"history_us": 100_000}),
                 ("eso", {"pos_bandwidth_rad_s": 25.0, "att_bandwidth_rad_s": 60.0})]


def _estimator_digest(kind, params, seed, late, outliers, drop):
    import hashlib

    est = make_estimator(kind, **params)
    h = hashlib.sha256()
    t_step = 10_000
    ev = _messy_events(seed, late, outliers, drop)
    i = 0
    while i < len(ev):
        while i < len(ev) and (ev[i][0] <= t_step or (late and i % 5 == 0)):
            t, k, a, b = ev[i]
            (est.on_imu if k == "imu" else est.on_pose)(t, a, b)
            if kind == "eso" and k != "imu":
                est.on_command(t, *_ESO_COMMAND)
            i += 1
        s = est.estimate(t_step)
        if s is not None:
            for f in _STATE_FIELDS:
                v = getattr(s, f)
                if v is not None:
                    h.update(np.asarray(v, np.float64).tobytes())
        hh = est.health()
        h.update(repr((hh.ok, hh.pose_age_us, hh.n_pose, hh.n_imu, hh.n_late, hh.n_rejected)).encode())
        h.update(json.dumps(est.internals()).encode())
        t_step += 10_000
    return h.hexdigest()[:16]


@pytest.mark.parametrize("case", range(len(_PINNED_CASES)))
def test_estimators_compiled_path_is_bit_identical_to_before(case):
    kind, params = _PINNED_CASES[case]
    for late, outliers, drop in ((False, False, 0.0), (True, True, 0.2)):
        assert _estimator_digest(kind, params, 7 + case, late, outliers, drop) == ESTIMATOR_PINNED[f"{case}-{int(late)}"]
