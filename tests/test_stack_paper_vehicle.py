"""The comparison paper's vehicle (quad_1p25kg) on the real stack: the simplant process + the service over
UDP in lockstep, thrust + torques through SET_ACTUATOR_CONTROL_TARGET, with the vehicle's estimate noise
(1 cm, 0.0175 rad, 0.0175 rad/s), the 50 ms rotor lag and the allocation's desaturation.

Why this test exists: the LQR/LQI weights first retuned on noise-free test plants flew those at a few cm
but diverged here (rose: LQI 0.56-1.19 m RMSE, LQR 2.0 m; thrust saturated at 25 N, yaw lost): behind the
rotor lag their roll/pitch mode had damping 0.011 (LQR) / 0.056 (LQI), and the estimate noise drove it
into rotor saturation.  See flightsvc/control/lqr.py (RETUNED_*_R_DIAG).

Measured (seed 1, 1 m takeoff, spiral cut to 10 s; RMSE from the logged estimate, which carries the
~1.7 cm 3D position-noise floor):

==========================  =========  =========  =================  =====================
controller                  rmse_3d    max_err    pitch torque rms   thrust saturated
==========================  =========  =========  =================  =====================
lqi (retuned, acc_ff)       0.025 m    0.074 m    0.029 N m          0 steps
lqr (retuned, acc_ff)       0.028 m    0.072 m    0.023 N m          0 steps
lqi (first retune, no ff)   0.033 m    0.074 m    0.379 N m          0 steps in 10 s
==========================  =========  =========  =================  =====================

RMSE bound 0.04 m (1.4-1.6x the measured values, ~2x the noise floor; a sign or frame error gives errors
of the order of the 2 m radius), max error 0.12 m.  The first retune still tracks in the first 10 s but
its pitch torque is 13x noisier: the lightly damped mode at work, which on the full rose/spiral grows
into rotor saturation after ~11 s (thrust at 25 N, the vehicle falls).  Bound 0.1 N m on the pitch
torque RMS: 3.5x the retuned values, with the first retune 3.8x above it.
Full-length numbers (rose/spiral/line) are in the report of the retune.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import orjson
import pytest

from flightsvc.analysis import analyze
from flightsvc.api import FlightService
from flightsvc.control.lqr import PAPER_LQI_R_DIAG
from flightsvc.telemetry.reader import read_raw

pytestmark = pytest.mark.sitl

SPIRAL_S = 10.0
RMSE_BOUND_M = 0.04
PITCH_TORQUE_RMS_BOUND_NM = 0.1


async def _fly(log: Path, controller: str, params: dict | None = None) -> object:
    async with FlightService.simulate(profile="quad_1p25kg", log=log, seed=1) as svc:
        await svc.takeoff(1.0)
        assert svc.vehicle is not None
        z = svc.vehicle.position().pos_ned_m[2]
        assert -1.15 < z < -0.85, f"takeoff should end ~1 m up (NED z < 0), got z={z}"
        result = await svc.follow("spiral", controller=controller, duration_s=SPIRAL_S,
                                  controller_params=params)
        await svc.land()
        return result


def _controller_records(log: Path) -> list[dict]:
    return [orjson.loads(m.data) for m in read_raw(str(log)).messages if m.topic == "/controller"]


def _pitch_torque_rms_nm(recs: list[dict]) -> float:
    """RMS of the commanded pitch torque (paper U3, N m): the noise-excited attitude mode shows here."""
    u3 = [r["u_paper"][2] for r in recs]
    return (sum(x * x for x in u3) / len(u3)) ** 0.5


@pytest.mark.parametrize("controller", ["lqi", "lqr"])
def test_paper_vehicle_flies_the_spiral_on_the_stack(tmp_path: Path, controller: str) -> None:
    log = tmp_path / f"{controller}.mcap"
    result = asyncio.run(_fly(log, controller))
    assert result.completed, result
    assert result.fallbacks == 0
    m = analyze(log)
    print(f"{controller} quad_1p25kg spiral {SPIRAL_S} s: rmse_3d {m['rmse_3d_m']:.4f} m, "
          f"max {m['max_err_m']:.4f} m")
    assert m["completed"]
    assert m["rmse_3d_m"] < RMSE_BOUND_M, m
    assert m["max_err_m"] < 3 * RMSE_BOUND_M, m
    recs = _controller_records(log)
    assert len(recs) >= SPIRAL_S * 100 - 2
    # a gentle 2 m spiral (<= 0.5 m/s^2) needs ~hover thrust: no step may hit the 25 N limit
    assert not any(r["sat_thrust"] for r in recs)
    assert max(r["u_paper"][0] for r in recs) < 0.7 * 25.0
    rms = _pitch_torque_rms_nm(recs)
    print(f"  pitch torque rms {rms:.3f} N m")
    assert rms < PITCH_TORQUE_RMS_BOUND_NM


def test_first_retune_diverges_on_the_stack(tmp_path: Path) -> None:
    """The cause, reproduced where it was seen: torque R x 1000 without feed-forward (the first retune)
    saturates the thrust and leaves the spiral by far more than the bound."""
    log = tmp_path / "old.mcap"
    r_old = (PAPER_LQI_R_DIAG[0], *(r * 1000.0 for r in PAPER_LQI_R_DIAG[1:]))
    asyncio.run(_fly(log, "lqi", {"r_diag": r_old, "acc_ff": False}))
    m = analyze(log)
    print(f"lqi first retune spiral: rmse_3d {m['rmse_3d_m']:.4f} m, max {m['max_err_m']:.4f} m")
    rms = _pitch_torque_rms_nm(_controller_records(log))
    print(f"  pitch torque rms {rms:.3f} N m")
    assert rms > 2.0 * PITCH_TORQUE_RMS_BOUND_NM
