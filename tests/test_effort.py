"""Control-effort metrics (``flightsvc.analysis.effort``) against closed forms, and on real flights.

* thrust rate: motors driven so that the collective thrust is ``T0 + A sin(w t)`` -> RMS of dT/dt is
  ``A w / sqrt(2)``; equal motors -> no torque;
* high-frequency share: a 10 Hz ripple of amplitude ``a`` on ``u0`` -> ``a / (sqrt(2) u0)``; a 1 Hz one
  (below the 5 Hz cutoff) -> ~0;
* on the same trajectory the PX4 baseline works its motors far more gently than LQI (the pose noise that
  the LQI gains amplify: issue 12's "11-14 N at 100 Hz"), and the metrics are in ``analyze``.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_profiles import load_profile
from flightsvc.analysis import analyze
from flightsvc.analysis.effort import EFFORT_GRID_HZ, effort_metrics, wrench_from_motors
from flightsvc.analysis.flightlog import FlightLog, Series
from flightsvc.api import fly_once

PROFILE = "quad_1p25kg"


def _log(t_us: np.ndarray, u: np.ndarray) -> FlightLog:
    return FlightLog(source="test", metadata={"profile": PROFILE}, actuators=Series(t_us, {"u_norm": u}))


def test_thrust_rate_is_the_closed_form() -> None:
    p = load_profile(PROFILE)
    n = p.geometry.n_rotors
    t_s = np.arange(0.0, 20.0, 1.0 / EFFORT_GRID_HZ)
    t0_n, a_n, w = p.vehicle.mass_kg * 9.80665, 1.5, 2.0 * math.pi * 0.5
    thrust = t0_n + a_n * np.sin(w * t_s)
    u = np.repeat(np.asarray(p.plant.command.u_for_thrust(thrust / n))[:, None], n, axis=1)
    assert np.allclose(wrench_from_motors(u, p)[:, 0], thrust, rtol=1e-4)
    t_us = np.round(t_s * 1e6).astype(np.int64)
    m = effort_metrics(_log(t_us, u), int(t_us[0]), int(t_us[-1]) + 1)
    assert m["effort_source"] == "motors"
    assert m["thrust_rate_rms_n_s"] == pytest.approx(a_n * w / math.sqrt(2.0), rel=0.01)
    assert m["torque_rate_rms_nm_s"] < 1e-3
    assert m["motor_hf_share"] < 1e-3  # a 0.5 Hz swing is not high-frequency


@pytest.mark.parametrize(("freq_hz", "expect_share"), [(10.0, 0.03 / (math.sqrt(2.0) * 0.5)), (1.0, 0.0)])
def test_hf_share_of_a_ripple(freq_hz: float, expect_share: float) -> None:
    t_s = np.arange(0.0, 20.0, 1.0 / EFFORT_GRID_HZ)
    u = 0.5 + 0.03 * np.sin(2.0 * math.pi * freq_hz * t_s + 0.3)
    U = np.repeat(u[:, None], 4, axis=1)
    t_us = np.round(t_s * 1e6).astype(np.int64)
    m = effort_metrics(_log(t_us, U), int(t_us[0]), int(t_us[-1]) + 1)
    assert m["motor_hf_share"] == pytest.approx(expect_share, abs=0.002)


def test_no_motor_data_gives_none() -> None:
    t_us = np.arange(0, 10_000_000, 100_000, dtype=np.int64)  # 10 Hz telemetry only: too slow
    m = effort_metrics(_log(t_us, np.full((len(t_us), 4), 0.5)), 0, 10_000_000)
    assert m["effort_source"] is None and m["thrust_rate_rms_n_s"] is None


@pytest.mark.sitl
def test_px4_baseline_works_its_motors_more_gently_than_lqi(tmp_path: Path) -> None:
    out = {}
    for ctrl in ("lqi", "px4"):
        log = tmp_path / f"{ctrl}.mcap"
        asyncio.run(fly_once(profile=PROFILE, controller=ctrl, trajectory="circle:radius_m=1,period_s=8,laps=1",
                             log=log, link="memory"))
        out[ctrl] = analyze(str(log))
    lqi, px4 = out["lqi"], out["px4"]
    # LQI's own motor commands (what simplant applies), the PX4 baseline's motor outputs (50 Hz telemetry)
    assert (lqi["effort_source"], px4["effort_source"]) == ("setpoint", "motors")
    # measured (rose, this profile): thrust rate 35 vs 4.9 N/s, HF share 3.0 % vs 0.5 % (docs/architecture.md)
    assert lqi["thrust_rate_rms_n_s"] > 3.0 * px4["thrust_rate_rms_n_s"], (lqi, px4)
    assert lqi["motor_hf_share"] > 2.0 * px4["motor_hf_share"], (lqi, px4)
    assert 0.0 < px4["motor_hf_share"] < 0.02
