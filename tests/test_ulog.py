"""PX4 ULog path on the real logs in ../shared/data/px4-ulog/ (read in place, never copied)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flightsvc.analysis import analyze, load
from flightsvc.analysis.cli import main
from flightsvc.analysis.flightlog import LogFormatError
from flightsvc.analysis.report import compare
from flightsvc.analysis.ulog import read_ulog

REPO = Path(__file__).resolve().parents[1]
ULOG_DIR = REPO / ".." / "shared" / "data" / "px4-ulog"
WITH_SETPOINTS = ULOG_DIR / "sample_px4_events.ulg"  # PX4 SITL: takeoff, RTL, land (v1.15-ish)
WITHOUT_SETPOINTS = ULOG_DIR / "sample_log_small.ulg"  # CubeOrange v1.11 VTOL, no position setpoints logged

pytestmark = pytest.mark.skipif(
    not (WITH_SETPOINTS.exists() and WITHOUT_SETPOINTS.exists()),
    reason=f"shared PX4 ULog files not found in {ULOG_DIR.resolve()}",
)


def test_ulog_maps_topics_into_flightlog() -> None:
    log = read_ulog(WITH_SETPOINTS)
    assert log.source == "ulog" and log.position_source == "vehicle"
    assert log.metadata["reference_topic"] in ("trajectory_setpoint", "vehicle_local_position_setpoint")
    pos = log.position["pos_ned_m"]
    # the flight climbs to the 2.5 m default takeoff altitude: NED z goes negative
    assert -3.0 < np.nanmin(pos[:, 2]) < -1.5
    assert np.all(np.isfinite(log.reference["pos_ned_m"]))
    q = log.attitude["q_frd2ned"]
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-3)
    assert log.actuators is not None and log.actuators["u_norm"].shape[1] == 4
    assert 0.3 < np.nanmax(log.actuators["u_norm"]) <= 1.0  # hovering takes ~half throttle
    assert any(e.kind == "mode_change" for e in log.events) and log.completed
    t0, t1 = log.segment()
    assert log.reference.t_us[0] <= t0 < t1 <= log.reference.t_us[-1] and (t1 - t0) > 5e6


def test_ulog_metrics_finite_and_plausible() -> None:
    m = analyze(WITH_SETPOINTS)
    for k in ("rmse_x_m", "rmse_y_m", "rmse_z_m", "rmse_3d_m", "mean_err_m", "max_err_m"):
        assert math.isfinite(m[k]) and m[k] >= 0.0, k
    # PX4 tracks its own takeoff/RTL setpoints closely horizontally; vertically the land setpoint runs ahead
    assert m["rmse_x_m"] < 0.2 and m["rmse_y_m"] < 0.2 and m["rmse_3d_m"] < 1.0
    assert m["rmse_3d_m"] <= m["max_err_m"] < 3.0
    assert m["rmse_3d_m"] ** 2 == pytest.approx(m["rmse_x_m"] ** 2 + m["rmse_y_m"] ** 2 + m["rmse_z_m"] ** 2)
    assert 0 <= m["curvature_peaks"] < 20
    assert m["step_p50_us"] is None and m["jitter_p99_us"] is None  # not in a ULog
    assert m["completed"] is True


def test_ulog_without_position_setpoints_is_judged_on_attitude_and_rates(capsys: pytest.CaptureFixture[str]) -> None:
    """A manual flight (no position setpoint) reports attitude and rate tracking instead of refusing."""
    log = load(WITHOUT_SETPOINTS)
    assert log.reference is None and log.position is not None
    m = analyze(WITHOUT_SETPOINTS)
    assert m["tracking"] == "attitude" and m["rmse_3d_m"] is None
    # a small VTOL log flown by hand: a few degrees of attitude error, tens of deg/s of rate error at most
    assert 0.1 < m["att_err_rms_deg"] < 15.0 and m["att_err_rms_deg"] <= m["att_err_max_deg"] < 45.0
    for k in ("roll_rate_err_rms_deg_s", "pitch_rate_err_rms_deg_s", "yaw_rate_err_rms_deg_s"):
        assert 0.0 < m[k] < 60.0, k
    assert m["attitude_samples"] > 20 and m["rate_samples"] > 100
    assert "attitude and rate tracking while armed" in m["segment_note"]
    assert main(["analyze", str(WITHOUT_SETPOINTS)]) == 0
    assert "att_err_rms_deg" in capsys.readouterr().out
    # the position flight also carries them (PX4 tracks its own attitude setpoints within a degree here)
    m2 = analyze(WITH_SETPOINTS)
    assert m2["tracking"] == "position" and m2["att_err_rms_deg"] < 2.0


def test_attitude_metrics_closed_form() -> None:
    """A constant 5 deg roll error and a 10 deg/s yaw-rate error give exactly those figures."""
    from firmware_profiles.frames import euler_to_quat
    from flightsvc.analysis.attitude import attitude_metrics
    from flightsvc.analysis.flightlog import FlightLog, Series

    t_att = np.arange(0, 10_000_000, 4_000, dtype=np.int64)
    t_sp = np.arange(0, 10_000_000, 20_000, dtype=np.int64)
    yaw = 0.3 * np.sin(t_att * 1e-6)
    q = np.array([euler_to_quat(math.radians(5.0), 0.1, y) for y in yaw])
    yaw_sp = 0.3 * np.sin(t_sp * 1e-6)
    q_sp = np.array([euler_to_quat(0.0, 0.1, y) for y in yaw_sp])
    w = np.column_stack([np.zeros(len(t_att)), np.zeros(len(t_att)), np.full(len(t_att), math.radians(12.0))])
    w_sp = np.column_stack([np.zeros(len(t_sp)), np.zeros(len(t_sp)), np.full(len(t_sp), math.radians(2.0))])
    log = FlightLog(source="test", attitude=Series(t_att, {"q_frd2ned": q}),
                    attitude_setpoint=Series(t_sp, {"q_frd2ned": q_sp}), rates=Series(t_att, {"rates_frd_rad_s": w}),
                    rates_setpoint=Series(t_sp, {"rates_frd_rad_s": w_sp}))
    m = attitude_metrics(log, 0, 10_000_000)
    assert m["roll_err_rms_deg"] == pytest.approx(5.0, abs=1e-9)
    assert m["pitch_err_rms_deg"] < 1e-9 and m["yaw_err_rms_deg"] < 1e-9
    assert m["att_err_rms_deg"] == pytest.approx(5.0, abs=1e-6)
    assert m["yaw_rate_err_rms_deg_s"] == pytest.approx(10.0, abs=1e-9) and m["roll_rate_err_rms_deg_s"] == 0.0


def test_ulog_compare_renders_plots(tmp_path: Path) -> None:
    res = compare([WITH_SETPOINTS, WITHOUT_SETPOINTS], out_dir=tmp_path, progress=False)
    assert not res.runs[0].error and not res.runs[1].error
    assert res.runs[1].metrics["tracking"] == "attitude"
    for name in ("paths_3d.png", "position_error.png", "control_inputs.png", "curvature.png", "step_time_hist.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    assert (tmp_path / "compare.html").read_text().count("data:image/png;base64,") == 5


def test_corrupt_ulog_is_a_format_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(b"ULog\x01\x12\x35" + b"\x00" * 3)
    with pytest.raises(LogFormatError):
        read_ulog(bad)
