"""Disturbances: paper formulas at sample times, wind statistics, frames, determinism, registry errors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import GRAVITY_M_S2
from firmware_profiles.schema import Drag
from simplant.physics.disturbances import (
    DISTURBANCE_REGISTRY,
    CbfDisturbance,
    Disturbance,
    DisturbanceError,
    PaperWind,
    SsaSchedule,
    Uncertainty,
    make_disturbance,
)
from simplant.physics.plant import PlantSim

DT_US = 1000


def collect(d: Disturbance, t_end_s: float, frame: int = 10):
    fs, ts, ws = [], [], []
    n = round(t_end_s * 1e6 / DT_US)
    state = np.zeros(17)
    for i in range(0, n, frame):
        f, t, w = d.sample(i * DT_US, DT_US, frame, state)
        fs.append(f)
        ts.append(t)
        ws.append(w)
    return np.concatenate(fs), np.concatenate(ts), np.concatenate(ws)


# ------------------------------------------------------------------------------------------------- contract
@pytest.mark.parametrize("name", DISTURBANCE_REGISTRY.names(include_hidden=True))
def test_every_registered_disturbance_honours_the_contract(name):
    d = make_disturbance(name, mass_kg=1.0)
    assert isinstance(d, Disturbance)
    assert d.name == name
    f, t, w = d.sample(12_000_000, DT_US, 7, np.zeros(17))
    for a in (f, t, w):
        assert a.shape == (7, 3) and a.dtype == np.float64 and np.all(np.isfinite(a))
    # batching does not matter: one call of 40 steps == four calls of 10 (same seed)
    a = make_disturbance(name, mass_kg=1.0)
    b = make_disturbance(name, mass_kg=1.0)
    one = a.sample(11_000_000, DT_US, 40, np.zeros(17))
    four = [b.sample(11_000_000 + 10 * i * DT_US, DT_US, 10, np.zeros(17)) for i in range(4)]
    for j in range(3):
        np.testing.assert_array_equal(one[j], np.concatenate([q[j] for q in four]))


# ------------------------------------------------------------------------------------------------- paper wind
def test_paper_wind_statistics_match_mean_and_std_within_5_percent():
    d = PaperWind(seed=1)
    speeds, dirs = [], []
    state = np.zeros(17)
    force = []
    for i in range(50_000):  # 500 s at 1 kHz, 10 ms frames
        f, _, w = d.sample(i * 10_000, DT_US, 10, state)
        speeds.append(d.speed_m_s)
        dirs.append(d.direction_paper_rad)
        force.append(f)
        assert not np.any(w)  # force mode feeds no air velocity to the drag model
    v = np.concatenate(speeds)
    ang = np.degrees(np.concatenate(dirs))
    F = np.concatenate(force)
    assert v.size == 500_000
    assert v.mean() == pytest.approx(5.0, rel=0.05)
    assert v.std() == pytest.approx(2.0, rel=0.05)
    assert ang.mean() == pytest.approx(25.0, rel=0.05)
    assert ang.std() == pytest.approx(5.0, rel=0.05)
    # AR(1) smoothing per physics step: lag-1 autocorrelation = alpha
    y = v - v.mean()
    assert np.dot(y[1:], y[:-1]) / np.dot(y, y) == pytest.approx(0.99, abs=0.002)
    # force = 1/2 rho A Cd v^2 along the wind, horizontal; paper x forward / y left -> NED north / -east
    q = 0.5 * 1.225 * 0.1 * 0.75
    np.testing.assert_allclose(np.linalg.norm(F, axis=1), q * v**2, rtol=1e-12)
    rad = np.radians(ang)
    np.testing.assert_allclose(F[:, 0], q * v * np.abs(v) * np.cos(rad), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(F[:, 1], -q * v * np.abs(v) * np.sin(rad), rtol=1e-9, atol=1e-12)
    assert np.all(F[:, 2] == 0.0)
    # mean force points north-north-west in NED: north > 0, east < 0
    assert F[:, 0].mean() > 0.0 and F[:, 1].mean() < 0.0


def test_paper_wind_air_mode_feeds_drag_model():
    d = make_disturbance("paper_wind:seed=2,mode=air,std_m_s=0,direction_std_deg=0")
    f, t, w = d.sample(0, DT_US, 5, np.zeros(17))
    assert not np.any(f) and not np.any(t)
    a = math.radians(25.0)
    np.testing.assert_allclose(w, np.tile([5 * math.cos(a), -5 * math.sin(a), 0.0], (5, 1)), atol=1e-12)


def test_paper_wind_determinism_and_seed_dependence():
    a = collect(make_disturbance("paper_wind:seed=3"), 2.0)
    b = collect(make_disturbance("paper_wind", seed=3), 2.0)
    c = collect(make_disturbance("paper_wind:seed=4"), 2.0)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])


def test_plantsim_with_wind_is_bit_identical_for_same_seed():
    p = load_profile("crazyflie21")
    runs = []
    for seed in (7, 7, 8):
        sim = PlantSim(p, disturbance="paper_wind:area_m2=0.001", seed=seed)
        sim.set_motor_commands([0.7, 0.72, 0.7, 0.71])
        traj = []
        for _ in range(100):
            sim.step(10)
            traj.append(sim.state.copy())
        runs.append(np.array(traj))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


# ------------------------------------------------------------------------------------------------- SSA
def test_ssa_schedule_matches_formula_at_sample_times():
    d = SsaSchedule()
    for t in (0.0, 9.999, 10.0, 12.345, 34.999, 35.0, 47.1, 59.999, 60.0, 65.0):
        f, m, w = d.sample(round(t * 1e6), DT_US, 1, np.zeros(17))
        on = 10.0 <= t < 60.0
        fx = (0.5 if t < 35.0 else -0.5) if on else 0.0
        fy = 0.2 * math.cos(5 * t) - 0.2 * math.sin(5 * t) if on else 0.0
        fz = 0.2 * math.sin(5 * t) if on else 0.0
        mp = 0.5 * math.cos(2 * t) if on else 0.0
        mt = 0.5 * math.sin(3 * t) - 0.1 * math.cos(2 * t) if on else 0.0
        my = 0.5 * math.sin(2 * t) if on else 0.0
        # paper world x fwd / y left / z up -> NED; body FLU -> FRD
        np.testing.assert_allclose(f[0], [fx, -fy, -fz], atol=1e-12)
        np.testing.assert_allclose(m[0], [mp, -mt, -my], atol=1e-12)
        assert not np.any(w)


def test_ssa_schedule_start_offset_and_enu_frame():
    d = make_disturbance("ssa_schedule:start_s=5,frame=enu")
    f, _, _ = d.sample(17_000_000, DT_US, 1, np.zeros(17))
    t = 12.0
    fy = 0.2 * math.cos(5 * t) - 0.2 * math.sin(5 * t)
    np.testing.assert_allclose(f[0], [fy, 0.5, -0.2 * math.sin(5 * t)], atol=1e-12)  # ENU -> NED
    f, _, _ = d.sample(14_000_000, DT_US, 1, np.zeros(17))  # paper t = 9 s: not yet on
    assert not np.any(f)


# ------------------------------------------------------------------------------------------------- CBF
def test_cbf_disturbance_matches_formula_times_mass_and_inertia():
    J = np.diag([0.02, 0.08, 0.07])
    d = CbfDisturbance(mass_kg=1.0, inertia_kg_m2=J)
    ts = np.array([0.0, 1.3, 5.0, 7.77, 20.0])
    for t in ts:
        f, m, _ = d.sample(round(t * 1e6), DT_US, 1, np.zeros(17))
        s = 0.2 * math.sin(0.1 * math.pi * t)
        c = 0.2 * math.cos(0.1 * math.pi * t)
        np.testing.assert_allclose(f[0], [s, -c, -s], atol=1e-12)  # m * d_p, z up -> NED
        np.testing.assert_allclose(m[0], J @ np.array([s + 0.1, -(c + 0.1), -(s + 0.2)]), atol=1e-12)


def test_cbf_in_plant_produces_the_papers_accelerations():
    """In the plant (no drag, motors off, at rest) dv/dt = g + d_p and dw/dt = d_eta exactly."""
    p = load_profile("crazyflie21")
    p = dataclasses.replace(p, plant=dataclasses.replace(p.plant, drag=Drag((0, 0, 0), (0, 0, 0), (0, 0, 0))))
    unc = Uncertainty(1.2, (0.9, 1.1, 1.0))
    sim = PlantSim(p, disturbance="cbf:start_s=0", uncertainty=unc)
    assert sim.disturbance.mass_kg == pytest.approx(1.2 * p.vehicle.mass_kg)  # the true mass
    sim.set_state(pos_ned_m=[0.0, 0.0, -100.0])
    sim.step(1)
    a = sim.vel_ned_m_s / sim.dt_s
    # t = 0: d_p = (0, 0.2, 0) paper -> (0, -0.2, 0) NED (constant to first order over 1 ms)
    np.testing.assert_allclose(a, [0.0, -0.2, GRAVITY_M_S2], atol=2e-3)
    wdot = sim.rates_frd_rad_s / sim.dt_s
    np.testing.assert_allclose(wdot, [0.1, -0.3, -0.2], atol=2e-3)


# ------------------------------------------------------------------------------------------------- registry
def test_registry_errors_are_clear():
    with pytest.raises(DisturbanceError, match=r"unknown disturbance 'gale'.*paper_wind"):
        make_disturbance("gale")
    with pytest.raises(DisturbanceError, match=r"paper_wind'?: unknown key 'speed'.*mean_m_s"):
        make_disturbance("paper_wind:speed=3")
    with pytest.raises(DisturbanceError, match="seed='x' is not an integer"):
        make_disturbance("paper_wind:seed=x")
    with pytest.raises(DisturbanceError, match="is not key=value"):
        make_disturbance("paper_wind:seed")
    with pytest.raises(DisturbanceError, match="needs the plant's mass_kg"):
        make_disturbance("cbf")
    with pytest.raises(DisturbanceError, match="frame"):
        make_disturbance("ssa_schedule:frame=xyz")
    with pytest.raises(DisturbanceError, match="smoothing"):
        make_disturbance("paper_wind:smoothing=1.5")
    assert make_disturbance(None).name == "none"
    d = PaperWind()
    assert make_disturbance(d) is d


def test_uncertainty_construction_and_parse():
    assert Uncertainty.percent(20, -10) == Uncertainty(1.2, 0.9)
    u = Uncertainty.parse("mass=1.1,inertia=0.8/0.9/1.2")
    assert u.mass_scale == 1.1 and u.inertia_scale == (0.8, 0.9, 1.2)
    with pytest.raises(DisturbanceError):
        Uncertainty(0.0)
    with pytest.raises(DisturbanceError):
        Uncertainty.parse("mass=1.1,volume=2")
    with pytest.raises(DisturbanceError):
        Uncertainty(1.0, (1.0, 2.0))
