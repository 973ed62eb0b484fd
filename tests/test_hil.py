"""simplant hil: the bridge to real PX4 firmware (PX4's simulator MAVLink API), flown by a PX4 stand-in.

No PX4 build here: ``tests/hil_standin.py`` plays PX4's side of the protocol (pymavlink on the wire, its own
estimator and controller from the printed PX4 parameters).  The real-PX4 check is manual (docs/hil.md).
"""

from __future__ import annotations

import io
import math
import socket
import threading
import time

import numpy as np
import pytest

from firmware_profiles import ProfileError, load_profile
from firmware_profiles.frames import geodetic_to_ned, ned_to_geodetic
from firmware_profiles.loader import parse_profile, profile_path
from firmware_profiles.mavlink_wire import dialect as mavlink
from simplant.hil import HilBridge, HilConfig, LockstepError
from simplant.hil import io as hil_io
from simplant.hil.bridge import FIELDS_ACCEL, FIELDS_BARO, FIELDS_GYRO, FIELDS_MAG
from simplant.hil.params import format_params, px4_params
from simplant.hil.sensors import Home, isa_pressure_pa, isa_temperature_k
from simplant.hil.wire import StreamDecoder
from tests.hil_standin import Px4StandIn, fly

HOME = Home()
CLIMB_AT_S = 2.5
FLIGHT_S = 4.2


def _setpoint(t_s: float) -> float:
    return 1.0 if t_s < CLIMB_AT_S else 1.5


@pytest.fixture(scope="module")
def flights():
    """One 4.2 s lockstep flight per profile (hover at 1 m, climb to 1.5 m at 2.5 s); crazyflie21's first
    1.5 s flown again."""
    out = {name: fly(name, FLIGHT_S, _setpoint, seed=3) for name in ("crazyflie21", "px4_sih_quadx")}
    out["crazyflie21_again"] = fly("crazyflie21", 1.5, _setpoint, seed=3)
    return out


def _states(flight) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([t for t, _ in flight.truth]) * 1e-6
    x = np.array([np.frombuffer(b) for _, b in flight.truth])
    return t, x


@pytest.mark.parametrize("name", ["crazyflie21", "px4_sih_quadx"])
def test_standin_holds_hover_and_climbs_in_lockstep(flights, name):
    f = flights[name]
    b = f.bridge
    assert f.result.sim_time_s == pytest.approx(FLIGHT_S)
    assert f.result.freewheel_steps == 0  # the stand-in answered every step, the first one included
    # lockstep: exactly one actuator answer per sensor step, none stale
    assert b.counters.actuator_msgs == b.counters.sensor_msgs == f.result.steps == 1050
    assert b.counters.stale_actuator_msgs == 0 and b.peer_lockstep_flag and b.peer_armed
    t, x = _states(f)
    alt = -x[:, 2]
    hover = (t > 1.8) & (t < CLIMB_AT_S)
    assert abs(alt[hover].mean() - 1.0) < 0.2, alt[hover].mean()
    assert alt[hover].std() < 0.05
    end = t > 3.7
    assert abs(alt[end].mean() - 1.5) < 0.2, alt[end].mean()
    assert np.max(np.hypot(x[:, 0], x[:, 1])) < 0.2  # GPS position hold
    tilt = np.degrees(2 * np.arcsin(np.clip(np.hypot(x[:, 7], x[:, 8]), 0, 1)))
    assert tilt.max() < 10.0


def test_lockstep_is_deterministic(flights):
    """The same seed flies the same flight: the rerun's truth is byte-identical to the first 1.5 s."""
    a, b = flights["crazyflie21"], flights["crazyflie21_again"]
    assert len(b.truth) == 375 and len(a.truth) > len(b.truth)
    assert all(ta == tb and xa == xb for (ta, xa), (tb, xb) in zip(a.truth, b.truth))
    sa, sb = a.standin.rx.sensors, b.standin.rx.sensors
    assert [m.get_msgbuf() for m in sa[:len(sb)]] == [m.get_msgbuf() for m in sb]  # the same sensor bytes


def test_hil_sensor_rate_units_and_fields(flights):
    f = flights["px4_sih_quadx"]
    s = f.standin.rx.sensors
    stamps = np.array([m.time_usec for m in s])
    assert stamps[0] == 4000  # never 0: PX4 reads a zero clock as unset
    assert np.all(np.diff(stamps) == 4000)  # 250 Hz, simulation time
    fields = np.array([m.fields_updated for m in s])
    assert np.all(fields & (FIELDS_ACCEL | FIELDS_GYRO) == 0x3F)
    mag = (fields & FIELDS_MAG) == FIELDS_MAG
    baro = (fields & FIELDS_BARO) == FIELDS_BARO
    assert FIELDS_MAG == 0x1C0 and FIELDS_BARO == 0x1A00  # PX4's SensorSource::MAG / ::BARO
    assert np.all(mag[::5]) and not np.any(mag[np.arange(len(s)) % 5 != 0])  # 50 Hz
    assert np.all(baro[::5]) and not np.any(baro[np.arange(len(s)) % 5 != 0])
    assert not np.any(fields & mavlink.HIL_SENSOR_UPDATED_DIFF_PRESSURE) and all(m.id == 0 for m in s)
    rest = s[:45]  # the stand-in keeps the motors off for its first 0.2 s: at rest, level, facing north
    acc = np.array([(m.xacc, m.yacc, m.zacc) for m in rest])
    assert np.allclose(acc.mean(axis=0), (0, 0, -9.80665), atol=0.1)  # FRD specific force, m/s^2
    magv = np.array([(m.xmag, m.ymag, m.zmag) for m in rest if m.fields_updated & FIELDS_MAG])
    assert np.allclose(magv.mean(axis=0), HOME.mag_ned_gauss, atol=0.03)  # gauss, FRD = NED when level north
    assert 0.44 < np.linalg.norm(magv.mean(axis=0)) < 0.52
    p = [m.abs_pressure for m in rest if m.fields_updated & FIELDS_BARO]
    assert np.mean(p) == pytest.approx(isa_pressure_pa(488.0) / 100.0, abs=0.02)  # hPa (~955.9)
    assert rest[0].temperature == pytest.approx(isa_temperature_k(488.0) - 273.0, abs=1e-3)  # deg C
    assert rest[0].pressure_alt == pytest.approx(488.0, abs=0.5)
    # in flight the accelerometer reads the thrust: about -g along body z in hover
    hover = [m for m in s if 1.8e6 < m.time_usec < CLIMB_AT_S * 1e6]
    assert np.mean([m.zacc for m in hover]) == pytest.approx(-9.81, abs=0.5)


def test_hil_gps_and_state_quaternion_against_truth(flights):
    f = flights["crazyflie21"]
    t, x = _states(f)
    truth_at = {round(ti * 1e6): xi for ti, xi in zip(t, x)}
    truth_at[4000] = np.frombuffer(f.truth[0][1])  # (the first record is after step 1; at rest anyway)
    gps = f.standin.rx.gps
    gt = np.array([m.time_usec for m in gps])
    assert np.all(np.diff(gt) == 100_000)  # 10 Hz
    for m in gps:
        assert m.fix_type == 3 and m.satellites_visible == 10 and m.eph == 90 and m.epv == 178  # cm
        xi = truth_at.get(m.time_usec)
        if xi is None:
            continue
        n, e, d = geodetic_to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m)
        assert np.hypot(n - xi[0], e - xi[1]) < 0.3 and abs(d - xi[2]) < 0.3  # degE7 / mm, GPS noise
        assert abs(m.vd * 0.01 - xi[5]) < 0.2  # cm/s, NED
    climbing = [m for m in gps if CLIMB_AT_S * 1e6 < m.time_usec < CLIMB_AT_S * 1e6 + 6e5]
    assert min(m.vd for m in climbing) < -20  # climbing = negative down velocity
    st = f.standin.rx.states
    stamps = np.array([m.time_usec for m in st])
    later = stamps[stamps > 1e5]
    assert np.mean(np.diff(later)) == pytest.approx(5000, rel=0.02)  # the 200 Hz the stand-in asked for, like PX4
    checked = 0
    for m in st:
        xi = truth_at.get(m.time_usec)
        if xi is None:
            continue
        q = np.array(m.attitude_quaternion)
        assert np.allclose(q, xi[6:10], atol=1e-6)  # q_frd2ned [w, x, y, z], float32
        assert np.allclose((m.rollspeed, m.pitchspeed, m.yawspeed), xi[10:13], atol=1e-5)
        n, e, d = geodetic_to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m)
        assert abs(n - xi[0]) < 0.012 and abs(e - xi[1]) < 0.012 and abs(d - xi[2]) < 0.0011  # degE7, mm
        assert np.allclose(np.array((m.vx, m.vy, m.vz)) * 0.01, xi[3:6], atol=0.006)  # cm/s
        checked += 1
    assert checked > 500


def test_motor_order_maps_px4_outputs_onto_the_profile_rotors():
    """Output j (PX4 Motor j) drives the rotor at the printed CA_ROTOR(j-1) position, with the printed spin."""
    mav = mavlink.MAVLink(None)
    for name in ("crazyflie21", "px4_sih_quadx"):
        p = load_profile(name)
        params = {pv.name: pv.value for pv in px4_params(p)}
        b = HilBridge(HilConfig(profile=name))
        b.sensor_frame()
        for j in range(4):
            controls = [0.0] * 16
            controls[j] = 0.8
            b.receive(mav.hil_actuator_controls_encode(b.sensor_t_us, controls, 129, 1).pack(mav))
            (i,) = np.flatnonzero(b.u)
            rotor = p.geometry.rotors[i]
            assert b.u[i] == pytest.approx(0.8)
            assert rotor.pos_frd_m[:2] == pytest.approx((params[f"CA_ROTOR{j}_PX"], params[f"CA_ROTOR{j}_PY"]))
            assert math.copysign(1, params[f"CA_ROTOR{j}_KM"]) == rotor.yaw_sign  # + = CCW
            assert params[f"PWM_MAIN_FUNC{j + 1}"] == 101 + j
    # PX4 quad X: Motor1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW
    cf = {pv.name: pv.value for pv in px4_params("crazyflie21")}
    signs = [(np.sign(cf[f"CA_ROTOR{j}_PX"]), np.sign(cf[f"CA_ROTOR{j}_PY"]), np.sign(cf[f"CA_ROTOR{j}_KM"]))
             for j in range(4)]
    assert signs == [(1, 1, 1), (-1, -1, 1), (1, -1, -1), (-1, 1, -1)]


def test_actuator_messages_grant_only_the_last_sensor_step():
    mav = mavlink.MAVLink(None)
    b = HilBridge(HilConfig(profile="px4_sih_quadx"))
    b.sensor_frame()
    t0 = b.sensor_t_us
    b.receive(mav.hil_actuator_controls_encode(t0, [0.5] * 16, 129, 1).pack(mav))
    assert b.granted
    b.advance()
    b.sensor_frame()
    with pytest.raises(LockstepError, match="no HIL_ACTUATOR_CONTROLS"):
        b.advance()  # never on its own once PX4 has answered
    b.receive(mav.hil_actuator_controls_encode(t0, [0.6] * 16, 129, 1).pack(mav))  # stale: applied, no grant
    assert not b.granted and b.counters.stale_actuator_msgs == 1 and b.u[0] == pytest.approx(0.6)
    nan = [float("nan")] * 16
    b.receive(mav.hil_actuator_controls_encode(b.sensor_t_us, nan, 129, 1).pack(mav))
    assert not b.granted and b.counters.bad_actuator_msgs == 1 and b.u[0] == pytest.approx(0.6)
    b.receive(mav.hil_actuator_controls_encode(b.sensor_t_us, [1.7] * 16, 129, 1).pack(mav))
    assert b.granted and np.all(b.u == 1.0)  # clipped to PX4's motor range [0, 1]


def _standin_thread(standin):
    th = threading.Thread(target=standin.run, kwargs={"timeout_s": 60.0}, daemon=True)
    th.start()
    return th


def _bridge_thread(bridge, duration_s, log, out):
    q: list = []

    def serve():
        link = hil_io.open_link(hil_io.LinkSpec("listen", "127.0.0.1", 0), on_listening=lambda h, p: q.append(p),
                                timeout_s=30.0)
        try:
            out["result"] = hil_io.run(bridge, link, duration_s=duration_s, freewheel_wait_s=30.0, log=log)
        finally:
            link.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    while not q:
        time.sleep(0.01)
    return th, q[0]


@pytest.mark.wallclock
def test_lockstep_waits_for_a_silent_peer_and_never_advances(monkeypatch):
    monkeypatch.setattr(hil_io, "STALL_WARN_S", 0.3)
    bridge = HilBridge(HilConfig(profile="px4_sih_quadx"))
    log, out = io.StringIO(), {}
    th, port = _bridge_thread(bridge, 3.0, log, out)
    standin = Px4StandIn("px4_sih_quadx", stop_answering_after_s=0.5, record=False)
    standin.connect("127.0.0.1", port)
    sth = _standin_thread(standin)
    deadline = time.monotonic() + 60
    while "waiting" not in log.getvalue() and time.monotonic() < deadline:
        time.sleep(0.05)
    t_stalled = bridge.t_us
    time.sleep(0.5)
    assert bridge.t_us == t_stalled == 500_000  # the sensors of 0.5 s went out; no answer, no time
    assert "lockstep: waiting" in log.getvalue() and "simulation time holds" in log.getvalue()
    standin.sock.shutdown(socket.SHUT_RDWR)  # PX4 goes away
    th.join(30)
    sth.join(30)
    assert out["result"].reason.startswith("PX4 closed the connection at t=0.500")
    assert bridge.t_us == 500_000 and out["result"].stalls >= 1


@pytest.mark.wallclock
def test_realtime_holds_the_last_actuator_values(monkeypatch):
    monkeypatch.setattr(hil_io, "HOLD_WARN_S", 0.2)
    bridge = HilBridge(HilConfig(profile="px4_sih_quadx", lockstep=False))
    log, out = io.StringIO(), {}
    th, port = _bridge_thread(bridge, 1.0, log, out)
    standin = Px4StandIn("px4_sih_quadx", stop_answering_after_s=0.4, record=False)
    standin.connect("127.0.0.1", port)
    sth = _standin_thread(standin)
    th.join(30)
    u_held = bridge.u.copy()
    sth.join(30)  # the bridge closed the link at the end: the stand-in's read ends
    assert out["result"].sim_time_s == pytest.approx(1.0)  # realtime: time goes on without PX4
    assert "holding the last actuator values" in log.getvalue()
    assert bridge.last_actuator_t_us < 0.45e6 and np.all(u_held > 0.2)  # motors kept at PX4's last command


def test_freewheels_until_px4_answers_then_locks():
    """PX4 boots on the first sensors without answering: those steps run unanswered (after a short wait
    each); from its first actuator message on, every step waits for its answer."""
    bridge = HilBridge(HilConfig(profile="px4_sih_quadx"))
    log, out = io.StringIO(), {}
    q: list = []

    def serve():
        link = hil_io.open_link(hil_io.LinkSpec("listen", "127.0.0.1", 0), on_listening=lambda h, p: q.append(p),
                                timeout_s=30.0)
        try:
            out["result"] = hil_io.run(bridge, link, duration_s=0.6, freewheel_wait_s=0.002, log=log)
        finally:
            link.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    while not q:
        time.sleep(0.01)
    standin = Px4StandIn("px4_sih_quadx", answer_from_s=0.2, record=False)
    standin.connect("127.0.0.1", q[0])
    _standin_thread(standin).join(60)
    th.join(30)
    res = out["result"]
    assert res.sim_time_s == pytest.approx(0.6) and res.steps == 150
    assert res.freewheel_steps >= 49  # every step before 0.2 s: nothing answered them
    assert bridge.peer_answered and bridge.counters.actuator_msgs >= 150 - res.freewheel_steps


def test_serve_hil_prints_ready_and_done_lines():
    out = io.StringIO()
    res: dict = {}
    cfg = HilConfig(profile="crazyflie21", seed=1)
    th = threading.Thread(target=lambda: res.update(r=hil_io.serve_hil(
        cfg, hil_io.LinkSpec("listen", "127.0.0.1", 0), duration_s=0.4, freewheel_wait_s=30.0, accept_timeout_s=30.0,
        out=out)), daemon=True)
    th.start()
    deadline = time.monotonic() + 60
    while "ready" not in out.getvalue() and time.monotonic() < deadline:
        time.sleep(0.01)
    ready = out.getvalue().splitlines()[0]
    assert ready.startswith("simplant hil ready listen=tcp://127.0.0.1:") and "clock=lockstep imu_hz=250" in ready
    standin = Px4StandIn("crazyflie21", record=False)
    standin.connect("127.0.0.1", int(ready.split("listen=tcp://127.0.0.1:")[1].split()[0]))
    _standin_thread(standin).join(60)
    th.join(30)
    done = out.getvalue().splitlines()[-1]
    assert done.startswith("simplant hil done sim_s=0.400 ") and "steps=100 freewheel=0 actuator_msgs=100" in done


def test_stream_decoder_resyncs_and_waits_for_split_frames():
    mav = mavlink.MAVLink(None)
    a = mav.hil_actuator_controls_encode(5, [0.25] * 16, 129, 1).pack(mav)
    hb = mav.heartbeat_encode(2, 12, 0, 0, 0).pack(mav)
    bad = bytearray(a)
    bad[20] ^= 0xFF  # CRC fails
    stream = b"junk\xfd\x03" + bytes(bad) + a + hb
    d = StreamDecoder()
    got = []
    for i in range(len(stream)):  # one byte per read
        got += d.feed(stream[i:i + 1])
    assert [r.name for r in got] == ["HIL_ACTUATOR_CONTROLS", "HEARTBEAT"]
    assert got[0].f.time_usec == 5 and got[0].f.controls[3] == 0.25
    assert d.stats.bad_crc >= 1 and d.stats.junk_bytes >= 4


def test_print_params_and_cli_errors(capsys):
    from simplant.cli import main

    assert main(["hil", "--profile", "crazyflie21", "--print-params"]) == 0
    text = capsys.readouterr().out
    assert "export PX4_SYS_AUTOSTART=10016" in text and "export PX4_PARAM_CA_ROTOR_COUNT=4" in text
    assert "export PX4_PARAM_MPC_THR_HOVER=0.46" in text and "PX4_PARAM_CAL_ACC0_ID" not in text
    assert "rotor 2 <- output 4" in text
    nsh = format_params("px4_sih_quadx", "nsh")
    assert "param set CA_ROTOR0_PX 0.2" in nsh and "param set COM_RC_IN_MODE 4" in nsh
    for argv, msg in ((["--listen", "udp://127.0.0.1:4560"], "expects tcp://"),
                      (["--serial", "/dev/ttyACM0"], "expects DEVICE:BAUD"),
                      (["--listen", "tcp://:1", "--connect", "tcp://a:2"], "give one of"),
                      (["--profile", "nope", "--print-params"], "no such profile")):
        assert main(["hil", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("simplant: error: ") and msg in err and err.count("\n") == 1


def test_px4_hil_profile_section_is_validated():
    import tomllib

    data = tomllib.loads(profile_path("crazyflie21").read_text())
    data["px4_hil"]["motor_outputs"] = [1, 2, 2, 3]
    with pytest.raises(ProfileError, match=r"px4_hil\.motor_outputs: expected a permutation of 1\.\.4"):
        parse_profile(data, file="x.toml")
    data["px4_hil"]["motor_outputs"] = [1, 2, 3, 4]
    data["px4_hil"]["gps_rate_hz"] = 7.0
    with pytest.raises(ProfileError, match=r"px4_hil\.gps_rate_hz"):
        parse_profile(data, file="x.toml")
    assert load_profile("quad_1kg").px4_hil is None  # optional: the default airframe and identity order then


def test_ned_to_geodetic_is_pxs_map_projection():
    lat, lon, alt = ned_to_geodetic(1000.0, 0.0, -2.0, 47.0, 8.0, 400.0)
    assert lat - 47.0 == pytest.approx(math.degrees(1000.0 / 6371000.0), rel=1e-9)  # along the meridian
    assert lon == pytest.approx(8.0) and alt == 402.0
    for n, e, d in ((0.0, 0.0, 0.0), (123.4, -567.8, -9.0), (-2500.0, 3100.0, 4.0)):
        back = geodetic_to_ned(*ned_to_geodetic(n, e, d, 47.397742, 8.545594, 488.0), 47.397742, 8.545594, 488.0)
        assert back == pytest.approx((n, e, d), abs=1e-6)
