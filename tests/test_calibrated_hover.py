"""Issue 5: with the identified calibration, a commanded hover thrust holds altitude within 2 cm without
an integrator.  Identify on simplant's thrust stand (lockstep), then fly LQR (no integral action; thrust +
torques mapped to per-motor commands only through the calibration) and measure the steady altitude offset
against simplant's truth channel.

Measured (crazyflie21, seed 0, 6 s of hover against truth): quadratic calibration (r2 0.9998) mean altitude
offset -0.06 mm, max 3.3 mm; with the linear fit (r2 0.992, ~4 % off in thrust at hover) the vehicle sags
7.6 mm (max 10.8 mm); with the profile's true curve 0.3 mm (max 3.4 mm).
"""

from __future__ import annotations

import asyncio
import io
from pathlib import Path

import numpy as np
import pytest

from flightsvc.analysis import load
from flightsvc.api import fly_once
from flightsvc.calibration import Calibration
from flightsvc.identify import main as identify_main

pytestmark = pytest.mark.sitl


def _hover_offset(log: Path) -> tuple[float, float]:
    fl = load(log)
    t0, t1 = fl.segment("trajectory")
    tr = fl.truth
    assert tr is not None and len(tr.t_us) > 100, "the companion's truth channel is logged as /truth"
    t = np.asarray(tr.t_us)
    z = np.asarray(tr["pos_ned_m"])[:, 2]
    ref = fl.reference
    zr = np.interp(t, np.asarray(ref.t_us), np.asarray(ref["pos_ned_m"])[:, 2])
    m = (t > t0 + 2_000_000) & (t < t1)  # after the switch transient
    e = z[m] - zr[m]
    return float(np.mean(e)), float(np.max(np.abs(e)))


def test_calibrated_hover_thrust_holds_altitude_within_2cm_without_integrator(tmp_path: Path) -> None:
    cal_path = tmp_path / "cal.json"
    out = io.StringIO()
    assert identify_main(["--profile", "crazyflie21", "--out", str(cal_path)], out=out) == 0
    assert out.getvalue().splitlines()[-1].startswith("r2_linear: ")
    cal = Calibration.load(cal_path)
    assert cal.linear.r2 >= 0.99

    log = tmp_path / "hover.mcap"
    result = asyncio.run(fly_once(profile="crazyflie21", controller="lqr", trajectory="hover:time_s=8", log=log,
                                  calibration=cal_path))
    assert result.completed
    md = load(log).metadata
    assert "calibration" in str(md.get("thrust_mapping", md))  # the runner really used the calibration
    mean, worst = _hover_offset(log)
    assert abs(mean) < 0.02, mean
    assert worst < 0.04, worst
