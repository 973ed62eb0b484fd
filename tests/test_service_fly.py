"""The service flies the real simplant process over real UDP (lockstep, so every run is deterministic).

RMSE bounds come from measured runs (crazyflie21, seed 1, 1.0 m takeoff, position source = the vehicle's
LOCAL_POSITION_NED as logged, which carries the profile's ~1 cm position noise):

=========  =========================  ==================================
controller hover 3 s: rmse_3d / max    spiral (8 s cut): rmse_3d / max
=========  =========================  ==================================
px4        0.020 / 0.042 m             0.040 / 0.073 m
pid        0.017 / 0.042 m             0.019 / 0.042 m
lqr        0.016 / 0.041 m             0.055 / 0.090 m
lqi        0.017 / 0.042 m             0.035 / 0.072 m
geometric  0.031 / 0.074 m             0.021 / 0.074 m    (geometric_position; cascade the same)
=========  =========================  ==================================

Hover bound 0.04 m (2x the worst, and 4x the 1 cm sensor noise floor: a controller that drifts or
oscillates fails it); spiral bound 0.11 m = 2x the worst (lqr: no integrator, so the feed-forward-free
lag on the 2 m spiral shows) -- a wrong sign or frame would give errors of the order of the 2 m radius.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import orjson
import pytest

from flightsvc.analysis import analyze
from flightsvc.api import FlightService
from flightsvc.control import CONTROLLER_REGISTRY
from flightsvc.errors import UnsupportedCommandKind
from flightsvc.offboard import RunnerConfig
from flightsvc.telemetry.reader import read_raw

pytestmark = pytest.mark.sitl

HOVER_RMSE_BOUND_M = 0.04
SPIRAL_RMSE_BOUND_M = 0.11


async def _mission(log: Path, controller: str, trajectory: str, duration_s: float | None = None,
                   seed: int = 1, config: RunnerConfig | None = None, link: str = "udp",
                   profile: str = "crazyflie21") -> object:
    async with FlightService.simulate(profile=profile, log=log, seed=seed, link=link) as svc:
        await svc.takeoff(1.0)
        assert svc.vehicle is not None and svc.vehicle.is_simplant
        z = svc.vehicle.position().pos_ned_m[2]
        assert -1.1 < z < -0.85, f"takeoff should end ~1 m up (NED z < 0), got z={z}"
        result = await svc.follow(trajectory, controller=controller, duration_s=duration_s, config=config)
        if result.reason != "heartbeat_lost":
            await svc.land()
            assert not svc.vehicle.armed, "auto-disarm after landing"
        return result


UDP_CONTROLLERS = ("px4", "lqi")
"""Flown over UDP against the simplant process; every other controller over the memory link (the same vehicle
and bytes, tested identical in test_memory_link.py), so that each new controller costs no process start."""


LOOSER_BOUNDS_M = {"ga_mpc_smc": (0.12, 0.2), "pso_mpc_smc": (0.12, 0.2)}
"""(hover, spiral) RMSE bounds of the MPC cascades solved by GA and PSO: those optimizers end 4-8x above the
QP's optimal cost on the recorded problems (docs/replication_ssa_paper.md), so their velocity references
wander more than SSA's or the exact QP's; measured on crazyflie21: hover 0.080 / 0.049 m, spiral 0.119 /
0.057 m (GA / PSO)."""


PROFILE_FOR = {"eso_so3": "manipulator_base"}
"""Controllers flown on another profile than crazyflie21: eso_so3 with the ESO paper's gains and bandwidths is
the 4.6 kg manipulator base's controller; on crazyflie21 it holds no altitude (0.74 m z RMSE in the hover,
issue 15's note)."""


@pytest.mark.parametrize("controller", CONTROLLER_REGISTRY.names())  # every listed controller
def test_controller_hover_and_spiral(tmp_path: Path, controller: str) -> None:
    link = "udp" if controller in UDP_CONTROLLERS else "memory"
    hover_bound, spiral_bound = LOOSER_BOUNDS_M.get(controller, (HOVER_RMSE_BOUND_M, SPIRAL_RMSE_BOUND_M))

    async def main() -> None:
        for traj, dur, bound in (("hover:time_s=3", None, hover_bound), ("spiral", 8.0, spiral_bound)):
            log = tmp_path / f"{controller}_{traj[:5]}.mcap"
            result = await _mission(log, controller, traj, dur, link=link,
                                    profile=PROFILE_FOR.get(controller, "crazyflie21"))
            assert result.completed, result
            assert result.fallbacks == 0
            assert result.steps == pytest.approx((dur or 3.0) * 100, abs=2)  # 100 Hz on vehicle time
            m = analyze(log)
            assert m["completed"]
            assert m["rmse_3d_m"] < bound, (controller, traj, m)
            assert m["max_err_m"] < 3 * bound, (controller, traj, m)

    asyncio.run(main())


def test_lockstep_runs_repeat_bit_identically(tmp_path: Path) -> None:
    async def run(i: int) -> tuple[list[bytes], dict]:
        log = tmp_path / f"rep{i}.mcap"
        await _mission(log, "lqi", "circle", 4.0, seed=7)
        raw = read_raw(str(log))
        sps = [m.data for m in raw.messages if m.topic == "/setpoint"]
        return sps, analyze(log)

    async def main() -> None:
        a, ma = await run(0)
        b, mb = await run(1)
        assert len(a) > 400
        assert a == b, "same seed + lockstep -> the same setpoint bytes"
        for k in ("rmse_x_m", "rmse_y_m", "rmse_z_m", "rmse_3d_m", "max_err_m"):
            assert ma[k] == mb[k]

    asyncio.run(main())


def test_offboard_loss_ends_in_the_vehicles_failsafe(tmp_path: Path) -> None:
    async def main() -> None:
        log = tmp_path / "loss.mcap"
        cfg = RunnerConfig(rate_hz=100.0, duration_s=8.0, stream_cutoff_s=1.0)
        async with FlightService.simulate(profile="crazyflie21", log=log, seed=2) as svc:
            await svc.takeoff(1.0)
            result = await svc.follow("hover", controller="lqi", config=cfg)
            v = svc.vehicle
            assert result.reason == "failsafe", result
            assert result.t_end_us is not None and result.t_start_us is not None
            # COM_OF_LOSS_T (1 s) after the last setpoint, seen at the next heartbeat (1 Hz)
            lost_s = (result.t_end_us - result.t_start_us) / 1e6 - 1.0
            assert 0.9 <= lost_s <= 2.6, lost_s
            assert not v.in_mode(6)  # not OFFBOARD any more
        raw = read_raw(str(log))
        kinds = [orjson.loads(m.data)["kind"] for m in raw.messages if m.topic == "/events"]
        assert "failsafe" in kinds and "completed" not in kinds

    asyncio.run(main())


def test_against_a_stock_px4_the_service_uses_the_px4_path(tmp_path: Path) -> None:
    """simplant ``--as-px4`` answers as stock PX4 SITL (no simplant identity, actuator setpoints ignored):
    the service must recognise it is not simplant, refuse a thrust + torques controller with a clear error
    before streaming anything, and still fly the PX4 baseline through the position setpoints."""

    async def main() -> None:
        async with FlightService.simulate(profile="crazyflie21", simplant_args=("--as-px4",)) as svc:
            assert svc.vehicle is not None
            assert not svc.vehicle.is_simplant  # detection, not a flag set by the test
            assert svc.vehicle.autopilot == 12  # MAV_AUTOPILOT_PX4
            from flightsvc.control import make_controller

            ctrl = make_controller("lqi", svc.profile)
            assert ctrl.command_kind == "thrust_torques"
            await svc.takeoff(1.0)
            with pytest.raises(UnsupportedCommandKind, match="PX4 takes no actuator setpoints"):
                await svc.follow("hover:time_s=1", controller="lqi")
            assert svc.vehicle.in_mode(4, 3)  # still holding after takeoff: nothing was streamed
            start = svc.vehicle.position()
            assert start is not None and start.pos_ned_m[2] < -0.85  # up after takeoff (NED z < 0)
            result = await svc.follow("hover:time_s=2", controller="px4")
            assert result.reason == "completed", result.text
            pos = svc.vehicle.position()
            assert pos is not None  # the hover is held where it started, through position setpoints
            assert float(np.linalg.norm(pos.pos_ned_m - start.pos_ned_m)) < 0.05
            await svc.land()

    asyncio.run(main())


class _FailingController:
    """A controller plug-in that goes bad after ``fail_at`` steps (NaN thrust), to exercise the fallback."""

    name = "failing"
    command_kind = "position"

    def __init__(self, fail_at: int) -> None:
        self.fail_at = fail_at
        self.n = 0
        self.resets = 0

    def reset(self, state, reference) -> None:
        self.resets += 1

    def step(self, state, reference, dt_s):
        import numpy as np

        from flightsvc.control.base import PositionTarget

        self.n += 1
        if self.n == self.fail_at:
            raise RuntimeError("boom")
        if self.n > self.fail_at:
            return PositionTarget(np.array([np.nan, 0.0, -1.0]))
        return PositionTarget(reference.pos_ned_m, reference.vel_ned_m_s, reference.acc_ned_m_s2, reference.yaw_rad)

    def internals(self) -> dict:
        return {"n": self.n}

    def config(self) -> dict:
        return {"fail_at": self.fail_at}


def test_failing_controller_falls_back_to_position_hold(tmp_path: Path) -> None:
    async def main() -> None:
        log = tmp_path / "fallback.mcap"
        ctrl = _FailingController(fail_at=150)
        async with FlightService.simulate(profile="crazyflie21", log=log, seed=3) as svc:
            await svc.takeoff(1.0)
            result = await svc.follow("circle", controller=ctrl, duration_s=4.0)
            assert result.completed and result.fallbacks == 1, result
            held = svc.vehicle.position().pos_ned_m
        raw = read_raw(str(log))
        events = [orjson.loads(m.data) for m in raw.messages if m.topic == "/events"]
        fb = [e for e in events if e["kind"] == "fallback"]
        assert len(fb) == 1 and "boom" in fb[0]["text"]
        sps = [orjson.loads(m.data) for m in raw.messages if m.topic == "/setpoint"]
        after = [s for s in sps if s["t_us"] > fb[0]["t_us"]]
        # after the failure every setpoint is the same finite hold point, and the vehicle is near it
        holds = {tuple(s["pos_ned_m"]) for s in after}
        assert len(holds) == 2  # the hold at the failure point, then the end-of-trajectory hold into LOITER
        hold0 = np.array(after[0]["pos_ned_m"])
        assert np.all(np.isfinite(hold0))
        assert ctrl.n == 150  # the controller is not stepped again while holding (no resume configured)
        assert np.linalg.norm(held[:2] - hold0[:2]) < 1.0

    asyncio.run(main())


def test_logged_reference_is_the_trajectory_at_each_tick(tmp_path: Path) -> None:
    """Every /reference record equals ``trajectory.sample(t - t_start)`` at its own tick, bit for bit: the
    runner's reference (prefetched after the previous grant in lockstep) is the one the tick's time gives."""
    from flightsvc.trajectories import make_trajectory

    log = tmp_path / "ref.mcap"

    async def main() -> object:
        async with FlightService.simulate(profile="crazyflie21", seed=5, log=log) as svc:
            await svc.takeoff(1.0)
            assert svc.vehicle is not None
            pos = svc.vehicle.position()
            assert pos is not None
            traj = make_trajectory("circle", pos.pos_ned_m, 0.0, 2.0)
            result = await svc.follow(traj, controller="lqi")
            assert result.reason == "completed", result.text
            await svc.land()
            return traj

    traj = asyncio.run(main())
    raw = read_raw(str(log))
    t0 = next(orjson.loads(m.data)["t_us"] for m in raw.messages
              if m.topic == "/events" and orjson.loads(m.data)["kind"] == "trajectory_start")
    refs = [orjson.loads(m.data) for m in raw.messages if m.topic == "/reference"]
    assert len(refs) >= 190  # 2 s at 100 Hz
    for r in refs:
        want = traj.sample((r["t_us"] - t0) / 1e6)
        assert r["pos_ned_m"] == want.pos_ned_m.tolist(), r["t_us"]
        assert r["vel_ned_m_s"] == want.vel_ned_m_s.tolist() and r["acc_ned_m_s2"] == want.acc_ned_m_s2.tolist()


def test_lockstep_fast_path_hands_every_message_to_taps_subscribers_and_the_log(tmp_path: Path) -> None:
    """During a lockstep flight the telemetry the step does not read arrives as LazyMessage (decoded on
    first read) and the next frames are drained inside one callback: a user's tap, a telemetry subscriber
    and the log still see every message, with the values a plain decode gives; the GC threshold the flight
    raises is restored after it."""
    import gc

    from flightsvc.link.codec import LazyMessage
    from flightsvc.offboard import GC_GEN0_THRESHOLD

    log = tmp_path / "fast.mcap"
    seen: list[tuple[int, float]] = []
    kinds: set[str] = set()
    checks: list[bool] = []  # (a tap must not raise: the receive path would swallow it)
    gen0: set[int] = set()  # the GC's young-generation threshold seen during the flight
    sub: list[tuple[int, float]] = []

    async def main() -> None:
        async with FlightService.simulate(profile="crazyflie21", seed=3, log=log) as svc:
            await svc.takeoff(1.0)
            v = svc.vehicle
            assert v is not None

            def tap(msg: object, t_us: int | None) -> None:
                if msg.get_type() == "ATTITUDE":  # type: ignore[attr-defined]
                    kinds.add(type(msg).__name__)
                    gen0.add(gc.get_threshold()[0])
                    if type(msg) is LazyMessage:  # the cache holds it; it reads as the decoded message
                        checks.append(v.cache["ATTITUDE"].msg is msg and msg.decoded().roll == msg.roll
                                      and msg.decoded().to_dict() == msg.to_dict())
                    seen.append((int(t_us or 0), float(msg.roll)))  # type: ignore[attr-defined]

            async def listen() -> None:
                async for s in v.messages("ATTITUDE"):
                    sub.append((int(s.t_us or 0), float(s.msg.roll)))

            v.add_tap(tap)
            task = asyncio.create_task(listen())
            before = gc.get_threshold()
            result = await svc.follow("circle", controller="lqi", duration_s=1.0)
            assert gc.get_threshold() == before
            assert result.reason == "completed", result.text
            await asyncio.sleep(0.05)
            task.cancel()
            v.remove_tap(tap)
            assert v.link.drained > 50  # most frames came through the drain, not a loop wake-up
            await svc.land()

    asyncio.run(main())
    assert "LazyMessage" in kinds and len(checks) > 50 and all(checks)  # the fast path was taken
    assert GC_GEN0_THRESHOLD in gen0  # raised while the trajectory is flown (and restored after, above)
    raw = read_raw(str(log))
    logged = [(d["t_us"], d["roll"]) for d in (orjson.loads(m.data) for m in raw.messages
                                               if m.topic == "/mavlink/ATTITUDE")]
    for got in (seen, sub):  # each an unbroken run of the logged messages: none lost, none changed
        assert len(got) > 100
        i = logged.index(got[0])
        assert logged[i:i + len(got)] == got


class _AltitudeHoldController:
    """A plug-in commanding attitude + thrust or body rates + thrust (level, PD on altitude): the service's
    SET_ATTITUDE_TARGET paths, flown for real."""

    name = "alt_hold"

    def __init__(self, kind: str, mass_kg: float) -> None:
        self.command_kind = kind
        self.mass_kg = mass_kg

    def reset(self, state, reference) -> None:
        return None

    def step(self, state, reference, dt_s):
        import numpy as np

        from firmware_profiles.frames import GRAVITY_M_S2
        from flightsvc.control.base import AttitudeThrust, RatesThrust

        dz = float(state.pos_ned_m[2] - reference.pos_ned_m[2])  # > 0: below the reference (NED)
        thrust = self.mass_kg * (GRAVITY_M_S2 + 4.0 * dz + 2.5 * float(state.vel_ned_m_s[2]))
        if self.command_kind == "attitude":
            return AttitudeThrust(np.array([1.0, 0.0, 0.0, 0.0]), thrust)
        w, x, y, _z = (float(v) for v in state.q_frd2ned)
        return RatesThrust(np.array([-8.0 * w * x, -8.0 * w * y, 0.0]), thrust)  # ~ -4 * (roll, pitch)

    def internals(self) -> dict:
        return {}

    def config(self) -> dict:
        return {"kind": self.command_kind}


@pytest.mark.parametrize("kind", ["attitude", "rates"])
def test_attitude_and_rate_setpoints_hold_altitude(tmp_path: Path, kind: str) -> None:
    """SET_ATTITUDE_TARGET from the runner (thrust in newtons through the thrust mapping): a level PD
    altitude hold keeps the hover point within 0.1 m for 2 s, and the log has the setpoints of that kind."""
    from firmware_profiles import load_profile

    log = tmp_path / f"{kind}.mcap"

    async def main() -> None:
        ctrl = _AltitudeHoldController(kind, load_profile("crazyflie21").vehicle.mass_kg)
        async with FlightService.simulate(profile="crazyflie21", log=log, seed=4) as svc:
            await svc.takeoff(1.0)
            z0 = svc.vehicle.position().pos_ned_m[2]
            result = await svc.follow("hover:time_s=2", controller=ctrl)
            assert result.completed and result.fallbacks == 0, result
            z1 = svc.vehicle.position().pos_ned_m[2]
            assert abs(z1 - z0) < 0.1, (z0, z1)
            await svc.land()

    asyncio.run(main())
    sps = [orjson.loads(m.data) for m in read_raw(str(log)).messages if m.topic == "/setpoint"]
    mine = [s for s in sps if s["kind"] == kind]
    assert len(mine) >= 190
    field = "q_frd2ned" if kind == "attitude" else "rates_frd_rad_s"
    assert all(len(s[field]) == (4 if kind == "attitude" else 3) and s["thrust_n"] > 0
               and 0.0 < s["thrust_norm"] < 1.0 for s in mine)
