"""Composition and the runner's declared rate / preview, flown for real: simplant over UDP in lockstep
(crazyflie21, seed 1, 1 m takeoff), positions from simplant's exact ``/truth``.

Measured (lockstep, so the same on any machine): lqi on ``hover:altitude_m=1.6`` climbs to 1.606 m; with
``altitude_band:max_alt_m=1.3`` it stops at 1.301 m (cascade under the same filter: 1.300 m); the cascade
on the helix (8 s): rmse_3d 0.021 m, max 0.074 m.  Bounds: the ceiling + 2 cm (the barrier holds it to
millimetres; 2 cm is the position noise the loop sees), the unfiltered climb at least 20 cm past the ceiling,
the cascade 2x its measured rmse and max.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import orjson
import pytest

from flightsvc.analysis import analyze
from flightsvc.analysis import load as load_flight_log
from flightsvc.api import FlightService
from flightsvc.control import make_controller
from flightsvc.control.base import PreviewRequest
from flightsvc.control.px4 import Px4Baseline
from flightsvc.telemetry.reader import read_raw

pytestmark = pytest.mark.sitl

CEILING_M = 1.3
CLIMB = "hover:time_s=5,altitude_m=1.6"


async def _fly(log: Path, controller, trajectory: str, *, safety: str | None = None,
               duration_s: float | None = None):
    async with FlightService.simulate(profile="crazyflie21", log=log, seed=1) as svc:
        await svc.takeoff(1.0)
        result = await svc.follow(trajectory, controller=controller, safety=safety, duration_s=duration_s)
        await svc.land()
    return result


def _max_alt_m(log: Path) -> float:
    fl = load_flight_log(log)
    t0, t1 = fl.segment()
    return float(np.max(-fl.truth.window(t0, t1)["pos_ned_m"][:, 2]))


def _records(log: Path, topic: str) -> list[dict]:
    return [orjson.loads(bytes(m.data)) for m in read_raw(str(log)).messages if m.topic == topic]


def test_altitude_band_keeps_the_vehicle_under_its_ceiling(tmp_path: Path) -> None:
    async def main() -> None:
        free = await _fly(tmp_path / "free.mcap", "lqi", CLIMB)
        assert free.completed, free
        assert _max_alt_m(tmp_path / "free.mcap") > CEILING_M + 0.2  # the unfiltered controller crosses it
        for ctrl in ("lqi", "cascade"):
            log = tmp_path / f"{ctrl}_band.mcap"
            r = await _fly(log, ctrl, CLIMB, safety=f"altitude_band:max_alt_m={CEILING_M}")
            assert r.completed and r.fallbacks == 0, r
            assert _max_alt_m(log) <= CEILING_M + 0.02, ctrl
            recs = _records(log, "/controller")
            assert any(rec["safety"]["acted"] for rec in recs) and not recs[0]["safety"]["acted"]
            md = load_flight_log(log).metadata
            assert md["controller"] == f"{ctrl}+altitude_band"
            assert md["controller_config"]["safety"]["max_alt_m"] == CEILING_M

    asyncio.run(main())


def test_cascade_tracks_a_helix(tmp_path: Path) -> None:
    async def main() -> None:
        log = tmp_path / "cascade.mcap"
        r = await _fly(log, "cascade:outer_rate_hz=50", "helix", duration_s=8.0)
        assert r.completed and r.fallbacks == 0, r
        assert r.steps == pytest.approx(800, abs=2)  # its declared 100 Hz
        m = analyze(log)
        assert m["rmse_3d_m"] < 0.045 and m["max_err_m"] < 0.15, m
        recs = _records(log, "/controller")
        assert "att_err_frd" in recs[-1] and "integ_pos_err_ned_m_s" in recs[-1]  # inner and outer internals

    asyncio.run(main())


class _Previewing(Px4Baseline):
    """The PX4 baseline asking for 1 s of reference ahead (records what it gets)."""

    preview = PreviewRequest(step_s=0.1, count=11)

    def __init__(self, profile=None, **kw):
        super().__init__(profile, **kw)
        self.seen: list = []

    def step(self, state, reference, dt_s, preview=None):
        self.seen.append((reference, preview))
        return super().step(state, reference, dt_s)


class _AtRate(Px4Baseline):
    def __init__(self, rate_hz: float) -> None:
        super().__init__()
        self.rate_hz = rate_hz


def test_runner_honours_declared_preview_and_rate(tmp_path: Path) -> None:
    async def main() -> None:
        async with FlightService.simulate(profile="crazyflie21", log=tmp_path / "r.mcap", seed=1) as svc:
            await svc.takeoff(1.0)
            ctrl = _Previewing()
            r = await svc.follow("circle", controller=ctrl, duration_s=2.0)
            assert r.completed and len(ctrl.seen) == r.steps > 150
            for ref, pv in ctrl.seen:
                assert len(pv) == 11
                assert pv.t_us[0] == ref.t_us and np.all(np.diff(pv.t_us) == 100_000)
                np.testing.assert_array_equal(pv.pos_ned_m[0], ref.pos_ned_m)  # row 0: this tick's reference
                np.testing.assert_array_equal(pv.vel_ned_m_s[0], ref.vel_ned_m_s)
            moved = [np.linalg.norm(pv.pos_ned_m[-1] - pv.pos_ned_m[0]) for _, pv in ctrl.seen[20:80]]
            assert min(moved) > 0.1  # 1 s ahead on the circle is elsewhere (the 2 s cut ramps down after)
            r = await svc.follow("hover:time_s=2", controller=_AtRate(50.0))
            assert r.completed and r.steps == pytest.approx(100, abs=2)
            r = await svc.follow("hover:time_s=1", controller=_AtRate(200.0))  # frames come every 10 ms
            assert r.reason == "error" and "faster than the vehicle's lockstep frames" in r.text, r
            with pytest.raises(Exception, match="declared 50 Hz"):
                await svc.follow("hover:time_s=1", controller=_AtRate(50.0), rate_hz=100.0)
            assert make_controller("cascade", svc.profile).rate_hz == 100.0
            await svc.land()

    asyncio.run(main())


class _YawFeedForward:
    """Level attitude at the start yaw, hover thrust, and a constant yaw-rate feed-forward (attitude + thrust)."""

    name = "yaw_ff_probe"
    command_kind = "attitude"

    def __init__(self, profile: object, yaw_rate_ff_rad_s: float) -> None:
        self.m_g = profile.vehicle.mass_kg * 9.80665
        self.ff = yaw_rate_ff_rad_s
        self.q0 = None

    def reset(self, state: object, reference: object) -> None:
        self.q0 = np.asarray(state.q_frd2ned, float).copy()

    def step(self, state: object, reference: object, dt_s: float) -> object:
        from flightsvc.control.base import AttitudeThrust

        return AttitudeThrust(self.q0, self.m_g, self.ff)

    def internals(self) -> dict:
        return {}

    def config(self) -> dict:
        return {"yaw_rate_ff_rad_s": self.ff}


def test_attitude_commands_carry_the_yaw_rate_feed_forward(tmp_path: Path) -> None:
    """The runner sends AttitudeThrust.yaw_rate_ff_rad_s as SET_ATTITUDE_TARGET body_yaw_rate: on PX4's attitude
    loop a constant feed-forward w with the yaw setpoint held settles the yaw w / MC_YAW_P ahead of it
    (clockwise in NED for w > 0); without it the yaw stays on the setpoint."""
    from firmware_profiles import load_profile
    from firmware_profiles.frames import yaw_from_quat

    profile = load_profile("px4_sih_quadx")
    offsets = {}
    async def fly(ff: float) -> float:
        async with FlightService.simulate(profile, link="memory", log=tmp_path / f"ff{ff}.mcap") as svc:
            await svc.takeoff(1.0)
            yaw0 = yaw_from_quat(svc.vehicle.position().q_frd2ned)
            await svc.follow("hover:time_s=3", controller=_YawFeedForward(profile, ff))
            return float(np.angle(np.exp(1j * (yaw_from_quat(svc.vehicle.position().q_frd2ned) - yaw0))))

    for ff in (0.0, 0.4):
        offsets[ff] = asyncio.run(fly(ff))
    k_yaw = 2.8  # PX4's MC_YAW_P default (simplant's px4 parameters)
    assert abs(offsets[0.0]) < 0.03, offsets
    assert offsets[0.4] == pytest.approx(0.4 / k_yaw, abs=0.05), offsets
