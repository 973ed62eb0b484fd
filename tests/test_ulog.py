"""PX4 ULog path on the real logs in ../shared/data/px4-ulog/ (read in place, never copied)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flightsvc.analysis import analyze, load
from flightsvc.analysis.cli import main
from flightsvc.analysis.flightlog import LogFormatError, MissingDataError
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


def test_ulog_without_setpoints_gives_clear_message(capsys: pytest.CaptureFixture[str]) -> None:
    log = load(WITHOUT_SETPOINTS)
    assert log.reference is None and log.position is not None
    with pytest.raises(MissingDataError, match=r"no position reference.*trajectory_setpoint"):
        analyze(WITHOUT_SETPOINTS)
    assert main(["analyze", str(WITHOUT_SETPOINTS)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "trajectory_setpoint" in err


def test_ulog_compare_renders_plots(tmp_path: Path) -> None:
    res = compare([WITH_SETPOINTS, WITHOUT_SETPOINTS], out_dir=tmp_path, progress=False)
    assert not res.runs[0].error and res.runs[1].error
    for name in ("paths_3d.png", "position_error.png", "control_inputs.png", "curvature.png", "step_time_hist.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    assert (tmp_path / "compare.html").read_text().count("data:image/png;base64,") == 5


def test_corrupt_ulog_is_a_format_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(b"ULog\x01\x12\x35" + b"\x00" * 3)
    with pytest.raises(LogFormatError):
        read_ulog(bad)
