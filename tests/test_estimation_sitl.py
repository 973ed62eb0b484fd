"""Estimators on the real stack (issue 5): the service flies simplant (lockstep, ``--truth``) and the logged
``/estimate`` is compared with simplant's truth channel, logged by the service as
``/mavlink/LOCAL_POSITION_NED_COV`` (true pos/vel NED, ``time_usec`` = simulation time).

Measured (seed 3, lqi, ESO paper noise: 1 cm position, 1 deg attitude):

=================  ===================  =================  ==============
profile            kalman pos RMSE 3D   raw LOCAL_POS RMSE  kalman vel RMSE
=================  ===================  =================  ==============
crazyflie21 helix  0.0048 m             0.0176 m            0.026 m/s
manipulator_base   0.0048 m             0.0176 m            0.030 m/s
=================  ===================  =================  ==============

Position ESO (15 rad/s) on crazyflie21 hovering, 1 m/s^2 north force (0.03 N): step estimate 0.995 m/s^2
after settling (0.5 s), noise ~0.4 m/s^2 per sample; 0.5 Hz sinusoid: gain 0.93, phase delay 0.215 s
(theory 3 atan(w / w_o) / w = 0.197 s; the ESO paper saw ~0.18 s); manipulator_base: gain 0.98, 0.211 s.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from firmware_profiles import load_profile
from flightsvc.api import FlightService
from flightsvc.telemetry.reader import iter_messages

pytestmark = pytest.mark.sitl

SEED = 3


async def _fly(profile: str, estimator: str, log: Path, trajectory: str, disturbance: str | None = None,
               extra: tuple[str, ...] = ()) -> None:
    args: tuple[str, ...] = ("--truth",) + (("--disturbance", disturbance) if disturbance else ()) + extra
    async with FlightService.simulate(profile=profile, log=log, seed=SEED, simplant_args=args) as svc:
        await svc.takeoff(1.0)
        result = await svc.follow(trajectory, controller="lqi", estimator=estimator)
        assert result.completed and result.fallbacks == 0, result
        await svc.land()


def _load(log: Path) -> dict[str, dict[int, dict]]:
    out: dict[str, dict[int, dict]] = {"est": {}, "truth": {}, "raw": {}, "events": {}}
    for topic, _lt, _pt, d in iter_messages(str(log)):
        if topic == "/estimate":
            out["est"][int(d["t_us"])] = d
        elif topic == "/mavlink/LOCAL_POSITION_NED_COV":
            out["truth"][int(d["time_usec"])] = d
        elif topic == "/mavlink/LOCAL_POSITION_NED":
            out["raw"][int(d["time_boot_ms"]) * 1000] = d
        elif topic == "/events":
            out["events"].setdefault(d["kind"], d)
    return out


def _xyz(d: dict, v: bool = False) -> list[float]:
    return [d["vx"], d["vy"], d["vz"]] if v else [d["x"], d["y"], d["z"]]


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


@pytest.mark.parametrize("profile", ["crazyflie21", "manipulator_base"])
def test_kalman_beats_raw_position_on_the_helix(tmp_path: Path, profile: str) -> None:
    log = tmp_path / "kalman.mcap"
    asyncio.run(_fly(profile, "kalman", log, "helix"))
    L = _load(log)
    assert L["truth"], "the service must log simplant's truth channel (/mavlink/LOCAL_POSITION_NED_COV)"
    ts = [t for t in sorted(L["est"]) if t in L["truth"] and t in L["raw"]]
    assert len(ts) > 500  # the estimate at 100 Hz meets the 50 Hz truth every other tick
    est_p = np.array([L["est"][t]["pos_ned_m"] for t in ts])
    est_v = np.array([L["est"][t]["vel_ned_m_s"] for t in ts])
    tru_p = np.array([_xyz(L["truth"][t]) for t in ts])
    tru_v = np.array([_xyz(L["truth"][t], v=True) for t in ts])
    raw_p = np.array([_xyz(L["raw"][t]) for t in ts])
    assert np.ptp(tru_p[:, 0]) > 0.9 and np.ptp(tru_p[:, 2]) > 0.5  # it flew the helix (1 m wide, climbing)
    kf, raw = _rmse(est_p, tru_p), _rmse(raw_p, tru_p)
    sig = load_profile(profile).sensors.pos_noise_m
    assert raw == pytest.approx(np.sqrt(3) * sig, rel=0.2)  # the measurement is truth + the profile's noise
    assert 2.0 * kf <= raw, (kf, raw)
    assert _rmse(est_v, tru_v) < 0.05


def test_kalman_degrades_gracefully_with_30_percent_of_positions_dropped(tmp_path: Path) -> None:
    """simplant drops each frame's position messages with probability 0.3 (--pose-loss); the Kalman filter
    predicts through the gaps on the IMU: the error stays bounded and below the raw measurement's.
    Measured (seed 3): 68.9 Hz of positions arrived; position RMSE 6.6 mm (4.9 mm without loss), max
    20 mm, velocity RMSE 0.029 m/s.  (Prediction-only health flagging is tested on the pure filter in
    tests/test_estimation.py: random 30 % loss rarely leaves a 200 ms gap.)"""
    log = tmp_path / "kalman_loss.mcap"
    asyncio.run(_fly("crazyflie21", "kalman", log, "helix", extra=("--pose-loss", "0.3")))
    L = _load(log)
    seg = [t for t in sorted(L["est"]) if t in L["truth"]]
    span = (seg[-1] - seg[0]) * 1e-6
    got = sum(1 for t in L["raw"] if seg[0] <= t <= seg[-1])
    rate = got / span
    assert 55.0 < rate < 85.0, rate  # ~70 % of the 100 Hz position stream the service asks for arrived
    est_p = np.array([L["est"][t]["pos_ned_m"] for t in seg])
    tru_p = np.array([_xyz(L["truth"][t]) for t in seg])
    est_v = np.array([L["est"][t]["vel_ned_m_s"] for t in seg])
    tru_v = np.array([_xyz(L["truth"][t], v=True) for t in seg])
    kf = _rmse(est_p, tru_p)
    assert kf < load_profile("crazyflie21").sensors.pos_noise_m  # still well below the 1.7 cm raw noise
    assert np.max(np.linalg.norm(est_p - tru_p, axis=1)) < 0.05  # bounded
    assert _rmse(est_v, tru_v) < 0.08


def _eso_run(tmp_path: Path, disturbance: str, hover_s: float) -> tuple[np.ndarray, np.ndarray]:
    log = tmp_path / "eso.mcap"
    asyncio.run(_fly("crazyflie21", "eso", log, f"hover:time_s={hover_s:g}", disturbance))
    L = _load(log)
    ts = sorted(L["est"])
    assert "disturbance_acc_ned_m_s2" in L["est"][ts[0]], "the ESO's disturbance estimate is logged in /estimate"
    assert "disturbance_ang_acc_frd_rad_s2" in L["est"][ts[0]]  # and the attitude ESO's Delta_omega
    assert np.mean([L["est"][t]["healthy"] for t in ts]) > 0.99  # the health flag is logged, and healthy
    t0 = L["events"]["trajectory_start"]["t_us"] * 1e-6
    assert t0 < START_S - 1.0  # the force starts during the hover, after the observer has converged
    D = np.array([L["est"][t]["disturbance_acc_ned_m_s2"] for t in ts])
    return np.array(ts) * 1e-6, D


START_S = 11.0
ACC_M_S2 = 1.0  # force / mass: 0.03 N on the 0.03 kg Crazyflie


def test_position_eso_tracks_a_force_step(tmp_path: Path) -> None:
    m = load_profile("crazyflie21").vehicle.mass_kg
    t, D = _eso_run(tmp_path, f"force_step:north_n={ACC_M_S2 * m:g},start_s={START_S:g}", 8.0)
    before = (t > START_S - 2.0) & (t < START_S)
    settled = (t >= START_S + 0.5) & (t < START_S + 5.0)
    assert before.sum() > 150 and settled.sum() > 400
    assert np.all(np.abs(D[before].mean(axis=0)[:2]) < 0.1)  # nothing before the step
    mean = D[settled].mean(axis=0)
    assert mean[0] == pytest.approx(ACC_M_S2, abs=0.1)  # north: F / m within 10 % after 0.5 s
    assert abs(mean[1]) < 0.1  # no cross-talk east
    # bounded error after settling: 1 s windows all within 0.2 m/s^2 (sample noise ~0.4 m/s^2 at 100 Hz)
    for a in np.arange(START_S + 0.5, START_S + 4.5, 1.0):
        w = (t >= a) & (t < a + 1.0)
        assert abs(D[w, 0].mean() - ACC_M_S2) < 0.2, a


def test_position_eso_phase_delay_on_a_half_hertz_sine(tmp_path: Path) -> None:
    m = load_profile("crazyflie21").vehicle.mass_kg
    t, D = _eso_run(tmp_path, f"force_sine:north_n={ACC_M_S2 * m:g},freq_hz=0.5,start_s={START_S:g}", 12.0)
    w = 2.0 * np.pi * 0.5
    sel = (t >= START_S + 2.0) & (t < START_S + 10.0)  # 4 periods after the transient
    tau = t[sel] - START_S
    X = np.column_stack([np.sin(w * tau), np.cos(w * tau), np.ones(sel.sum())])
    c, *_ = np.linalg.lstsq(X, D[sel, 0], rcond=None)
    gain = float(np.hypot(c[0], c[1])) / ACC_M_S2
    delay_s = float(np.arctan2(-c[1], c[0])) / w
    print(f"eso_sine_gain: {gain:.3f}\neso_sine_delay: {delay_s:.3f} s")
    assert 0.8 < gain < 1.1
    # theory for the 15 rad/s third-order observer: 3 atan(w / w_o) / w = 0.197 s; the paper: ~0.18 s
    assert 0.12 < delay_s < 0.30
    assert abs(c[2]) < 0.1
