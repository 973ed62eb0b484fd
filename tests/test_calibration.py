"""Thrust-stand identification (Crazyflie MPC paper): sweep, fit, R^2, and the inverse map."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_profiles import load_profile
from flightsvc.calibration import DEFAULT_SWEEP_U, Calibration, CalibrationError, fit_calibration
from simplant.stand import ThrustStand


def sweep(profile_name: str, n: int = 25, seed: int = 0):
    prof = load_profile(profile_name)
    stand = ThrustStand(prof, seed=seed)
    us = np.linspace(*DEFAULT_SWEEP_U, n)
    samples = [stand.measure(u) for u in us]
    raw = np.array([s.raw for s in samples])
    thrust = np.array([s.thrust_n for s in samples]) / stand.n_motors
    true = np.array([s.true_thrust_n for s in samples]) / stand.n_motors
    return prof, raw, thrust, true


def test_stand_reads_the_plant_curve_at_steady_state():
    prof, raw, _thrust, true = sweep("crazyflie21", n=8)
    u = prof.plant.command.raw_to_normalized(raw)
    assert np.allclose(true, prof.plant.command.thrust_n(u), rtol=1e-3)
    assert np.all(np.diff(true) > 0)


def test_crazyflie_linear_fit_r2_at_least_0p99_and_inverse_is_close(tmp_path):
    prof, raw, thrust, _true = sweep("crazyflie21")
    cal = fit_calibration(prof.name, prof.plant.command.raw_unit, prof.plant.command.raw_min,
                          prof.plant.command.raw_max, raw, thrust)
    assert cal.linear.r2 >= 0.99  # the paper: 0.9989
    assert cal.quadratic.r2 >= cal.linear.r2
    path = tmp_path / "cal.json"
    cal.save(path)
    back = Calibration.load(path)
    assert back == cal
    # the quadratic inverse (the default) recovers the hover command within 1 % of the range
    quad = cal
    assert cal.use == "quadratic"
    hover_per_motor = prof.hover_thrust_n / prof.geometry.n_rotors
    u_true = float(prof.plant.command.u_for_thrust(hover_per_motor))
    assert abs(float(quad.u_for_thrust(hover_per_motor)) - u_true) < 0.01


def test_calibration_errors_are_clear(tmp_path):
    with pytest.raises(CalibrationError, match="at least 4 samples"):
        fit_calibration("x", "normalized", 0, 1, np.array([0.1, 0.2]), np.array([0.0, 0.0]))
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(CalibrationError, match="not a flightsvc calibration"):
        Calibration.load(bad)
    with pytest.raises(CalibrationError, match="no such calibration"):
        Calibration.load(tmp_path / "missing.json")
