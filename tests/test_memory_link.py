"""The in-memory link: simplant's real server and core in the service's process, the same MAVLink datagrams.

A lockstep flight over the memory link must be the flight over UDP, bit for bit (the same vehicle code, the
same frame/marker/grant rule, the same bytes each way): the same setpoint records, the same telemetry and
truth records, the same metrics.  The vehicle's timeouts run on its sim time there too (offboard loss).
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import orjson
import pytest

from flightsvc.analysis import analyze
from flightsvc.api import FlightService
from flightsvc.cli import main as cli_main
from flightsvc.errors import ConfigError
from flightsvc.link import mavlink
from flightsvc.offboard import RunnerConfig
from flightsvc.telemetry.reader import read_raw

pytestmark = pytest.mark.sitl

# records with vehicle data only (/loop and /controller carry the service's wall-clock step times)
_SAME_TOPICS = ("/setpoint", "/reference", "/estimate", "/truth", "/mavlink/LOCAL_POSITION_NED",
                "/mavlink/ATTITUDE_QUATERNION", "/mavlink/HIGHRES_IMU")
_METRICS = ("rmse_x_m", "rmse_y_m", "rmse_z_m", "rmse_3d_m", "max_err_m", "mean_err_m")


async def _fly(log: Path, link: str, controller: str, trajectory: str, duration_s: float, seed: int,
               disturbance: str | None = None) -> object:
    async with FlightService.simulate(profile="crazyflie21", log=log, seed=seed, link=link,
                                      disturbance=disturbance) as svc:
        await svc.takeoff(1.0)
        assert svc.vehicle is not None and svc.vehicle.is_simplant
        result = await svc.follow(trajectory, controller=controller, duration_s=duration_s)
        await svc.land()
        assert not svc.vehicle.armed, "auto-disarm after landing"
        return result


def _records(log: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {t: [] for t in _SAME_TOPICS}
    for m in read_raw(str(log)).messages:
        if m.topic in out:
            out[m.topic].append(m.data)
    return out


def _same_flight(tmp_path: Path, controller: str, trajectory: str, duration_s: float, seed: int,
                 disturbance: str | None = None) -> dict:
    async def main() -> tuple[object, object]:
        a = await _fly(tmp_path / "memory.mcap", "memory", controller, trajectory, duration_s, seed, disturbance)
        b = await _fly(tmp_path / "udp.mcap", "udp", controller, trajectory, duration_s, seed, disturbance)
        return a, b

    ra, rb = asyncio.run(main())
    assert ra.completed and rb.completed, (ra, rb)
    assert (ra.t_start_us, ra.t_end_us, ra.steps, ra.setpoints) == (rb.t_start_us, rb.t_end_us, rb.steps, rb.setpoints)
    mem, udp = _records(tmp_path / "memory.mcap"), _records(tmp_path / "udp.mcap")
    assert len(mem["/setpoint"]) >= duration_s * 100
    assert len(mem["/truth"]) >= duration_s * 50
    for topic in _SAME_TOPICS:
        assert mem[topic] == udp[topic], f"{topic}: the memory link's records differ from UDP's"
    ma, mb = analyze(tmp_path / "memory.mcap"), analyze(tmp_path / "udp.mcap")
    assert ma["position_source"] == mb["position_source"] == "truth"
    for k in _METRICS:
        assert ma[k] == mb[k], k
    return ma


def test_lqi_helix_over_memory_is_the_udp_flight_bit_for_bit(tmp_path: Path) -> None:
    m = _same_flight(tmp_path, "lqi", "helix", 5.0, seed=3)
    assert m["rmse_3d_m"] < 0.11  # the helix really flown (a wrong frame would be metres off)


def test_pid_spiral_with_a_disturbance_over_memory_is_the_udp_flight(tmp_path: Path) -> None:
    # a 0.02 N northward push (0.7 m/s^2 on the 27 g vehicle) from 2 s of sim time, through takeoff and the
    # spiral: the same push on both links; tracked to ~0.12 m (a lost vehicle would be off by the 2 m radius)
    m = _same_flight(tmp_path, "pid", "spiral", 5.0, seed=4, disturbance="force_step:north_n=0.02,start_s=2")
    assert m["rmse_3d_m"] < 0.2


def test_memory_vehicle_enters_its_failsafe_on_offboard_loss(tmp_path: Path) -> None:
    """The service stops sending setpoints 1 s in but keeps granting frames: the in-process vehicle's
    commander sees COM_OF_LOSS_T (1 s of sim time) pass and leaves OFFBOARD by itself."""

    async def main() -> None:
        log = tmp_path / "loss.mcap"
        cfg = RunnerConfig(rate_hz=100.0, duration_s=8.0, stream_cutoff_s=1.0)
        async with FlightService.simulate(profile="crazyflie21", log=log, seed=2, link="memory") as svc:
            await svc.takeoff(1.0)
            result = await svc.follow("hover", controller="lqi", config=cfg)
            assert result.reason == "failsafe", result
            lost_s = (result.t_end_us - result.t_start_us) / 1e6 - 1.0
            assert 0.9 <= lost_s <= 2.6, lost_s  # COM_OF_LOSS_T, seen at the next 1 Hz heartbeat
            assert not svc.vehicle.in_mode(6)
            assert svc.sim is not None and svc.sim.server.core.main_mode != 6  # the vehicle's own verdict
        kinds = [orjson.loads(m.data)["kind"] for m in read_raw(str(log)).messages if m.topic == "/events"]
        assert "failsafe" in kinds and "completed" not in kinds

    asyncio.run(main())


def test_memory_vehicle_obeys_the_lockstep_grant_rule() -> None:
    """Time in the in-process vehicle moves only on a grant for the frame it waits on, one frame each."""
    from flightsvc.link import MavCodec
    from simplant.cli import memory_vehicle

    got: list[bytes] = []
    sim = memory_vehicle(["--clock", "lockstep", "--seed", "1"])
    sim.start(got.append)
    codec = MavCodec(255, 190)
    core = sim.server.core
    assert got and core.t_us == 0
    first = codec.decode_datagram(b"".join(got))
    assert any(m.get_type() == "HEARTBEAT" for m in first)
    markers = [m for m in first if m.get_type() == "SYSTEM_TIME"]
    assert markers and markers[-1].time_boot_ms == 0  # the end-of-frame marker of t = 0
    sim.receive(codec.encode(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
    assert core.t_us == 0 and sim.frames == 0  # not a grant
    sim.receive(codec.encode(mavlink.MAVLink_system_time_message(0, 0)))
    assert core.t_us == 10_000 and sim.frames == 1
    sim.receive(codec.encode(mavlink.MAVLink_system_time_message(0, 5)))  # a stamp before t_k = 10 ms
    assert core.t_us == 10_000
    got.clear()
    sim.receive(codec.encode(mavlink.MAVLink_system_time_message(0, 10)))
    assert core.t_us == 20_000 and sim.frames == 2
    assert [m.time_boot_ms for m in codec.decode_datagram(b"".join(got)) if m.get_type() == "SYSTEM_TIME"] == [20]


def test_memory_link_options_and_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="lockstep clock only"):
        FlightService.simulate(clock="realtime", link="memory")
    with pytest.raises(ConfigError, match="link must be"):
        FlightService.simulate(link="pipe")

    async def main() -> None:
        with pytest.raises(ConfigError, match="pose-loss"):
            async with FlightService.simulate(link="memory", simplant_args=("--pose-loss", "2")):
                pass
        async with FlightService.simulate(link="memory", simplant_args=("--as-px4",)) as svc:
            assert svc.vehicle is not None and not svc.vehicle.is_simplant  # the option reaches the vehicle

    asyncio.run(main())


def test_cli_fly_over_memory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["fly", "--link", "memory", "--clock", "realtime"]) == 2
    assert "lockstep clock only" in capsys.readouterr().err
    log = tmp_path / "fly.mcap"
    rc = cli_main(["fly", "--link", "memory", "--trajectory", "hover:time_s=2", "--log", str(log), "--seed", "1"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "result: completed" in out
    rmse = float(out.split("3d ")[1].split()[0])
    assert rmse < 0.04  # a hover held to centimetres
