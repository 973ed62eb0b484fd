"""analyze / compare CLI and the report (table, HTML with embedded plots, PNGs)."""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightsvc.analysis import METRIC_KEYS
from flightsvc.analysis.cli import main, register
from flightsvc.analysis.report import compare, progress_bar
from flightsvc.telemetry.mcap_log import write_synthetic_log

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("logs")
    out = {}
    for name, kw in {
        "px4": {"offset_ned_m": (0.05, 0.0, 0.02), "step_us": 5.0},
        "lqi": {"offset_ned_m": (0.01, 0.01, 0.0), "step_us": 20.0},
        "pid": {"osc_amp_m": 0.03, "osc_hz": 1.5, "step_us": 8.0, "completed": False},
    }.items():
        p = d / f"{name}.mcap"
        with open(p, "wb") as f:
            write_synthetic_log(f, duration_s=4.0, controller=name, background_flush=False, **kw)
        out[name] = p
    return out


def test_analyze_json_has_exactly_the_issue_keys(logs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", str(logs["px4"]), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert list(m)[: len(METRIC_KEYS)] == list(METRIC_KEYS)
    assert m["rmse_x_m"] == pytest.approx(0.05, abs=1e-9) and m["rmse_z_m"] == pytest.approx(0.02, abs=1e-9)
    assert m["completed"] is True and m["curvature_peaks"] == 0


def test_analyze_table_is_aligned(logs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", str(logs["pid"])]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("rmse_x_m") and lines[0].endswith(" m")
    values_at = {line.index(line.split()[1]) + len(line.split()[1]) for line in lines}
    assert len(values_at) == 1  # right-aligned value column
    assert any(line.split()[:2] == ["completed", "no"] for line in lines)


def test_analyze_errors_are_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", str(tmp_path / "missing.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no such file" in err and "Traceback" not in err
    junk = tmp_path / "junk.mcap"
    junk.write_text("not a log")
    assert main(["analyze", str(junk)]) == 2
    assert "not a flight log" in capsys.readouterr().err


def test_cli_subprocess_no_traceback(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "flightsvc.analysis.cli", "analyze", str(tmp_path / "nope.mcap")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.startswith("flightsvc analyze: error:")


def test_register_on_a_foreign_parser() -> None:
    p = argparse.ArgumentParser(prog="flightsvc")
    sub = p.add_subparsers(dest="command")
    register(sub)
    a = p.parse_args(["compare", "a.mcap", "b.mcap", "--baseline", "px4.mcap", "--out", "o", "--json"])
    assert a.logs == ["a.mcap", "b.mcap"] and a.baseline == "px4.mcap" and callable(a.func)


def test_compare_writes_table_html_and_plots(logs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    res = compare([logs["lqi"], logs["pid"]], baseline=logs["px4"], out_dir=out, progress=False)
    assert [r.label for r in res.runs] == ["px4", "lqi", "pid"] and res.baseline is res.runs[0]
    lqi = res.runs[1]
    assert res.ratio(lqi, "rmse_x_m") == pytest.approx(0.01 / 0.05, rel=1e-6)
    assert res.runs[2].metrics["curvature_peaks"] > 5  # the oscillating run
    md = (out / "compare.md").read_text()
    assert "(0.20x)" in md and "| rmse_3d_m" in md
    html = (out / "compare.html").read_text()
    assert html.count("data:image/png;base64,") == 5 and "<table>" in html
    for name in ("paths_3d.png", "position_error.png", "control_inputs.png", "curvature.png", "step_time_hist.png"):
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000, name
    js = json.loads((out / "compare.json").read_text())
    assert js["baseline"] == "px4" and len(js["runs"]) == 3


def test_compare_cli_json_and_bad_run(logs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n")  # magic only: a log with nothing in it
    rc = main(["compare", str(logs["lqi"]), str(junk), "--out", str(tmp_path / "o"), "--json", "--no-plots", "--no-progress"])
    assert rc == 0
    cap = capsys.readouterr()
    js = json.loads(cap.out)
    assert js["runs"][0]["error"] is None and "no position reference" in js["runs"][1]["error"]
    assert "warning" in cap.err
    assert main(["compare", str(junk), "--out", str(tmp_path / "o2")]) == 2


def test_progress_bar() -> None:
    s = io.StringIO()
    progress_bar(1, 4, "a.mcap", stream=s)
    progress_bar(4, 4, "done", stream=s)
    text = s.getvalue()
    assert "1/4" in text and "4/4" in text and text.endswith("\n") and "#" * 30 in text


@pytest.mark.sitl
def test_compare_two_short_real_flights(tmp_path: Path) -> None:
    """Fly the PX4 baseline and LQI for 3 s of the Crazyflie circle on the real stack, then compare."""
    logs = {}
    for ctrl in ("px4", "lqi"):
        log = tmp_path / f"{ctrl}.mcap"
        r = subprocess.run(
            [sys.executable, "-m", "flightsvc", "fly", "--profile", "crazyflie21", "--controller", ctrl,
             "--trajectory", "circle", "--duration", "3", "--log", str(log)],
            capture_output=True, text=True, timeout=240,
        )
        assert r.returncode == 0, r.stderr[-2000:]
        logs[ctrl] = log
    res = compare([logs["lqi"]], baseline=logs["px4"], out_dir=tmp_path / "cmp", progress=False)
    for run in res.runs:
        m = run.metrics
        assert not run.error and m["completed"] is True and not m["truncated"]
        assert m["duration_s"] == pytest.approx(3.0, abs=0.05)
        assert 0.0 < m["rmse_3d_m"] < 0.15 and m["max_err_m"] < 0.3  # a 0.5 m circle, tracked to cm
        assert m["step_p50_us"] is not None and 0 < m["step_p50_us"] <= m["step_p99_us"]
        assert m["position_source"] == "truth"  # companions stream simplant's truth channel (--truth)
        assert run.log is not None and run.log.actuators is not None
        u = run.log.actuators["u_norm"]
        assert 0.3 < float(np.median(u)) < 0.9  # Crazyflie hovers near 60 % command
    assert res.ratio(res.runs[1], "rmse_3d_m") is not None
    assert (tmp_path / "cmp" / "compare.html").read_text().count("data:image/png;base64,") == 5
