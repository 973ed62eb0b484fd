"""The HIL bridge's hand-rolled wire code, byte for byte against pymavlink and against the readable versions.

The hot path of ``simplant hil`` encodes its frames (``simplant.hil._kernels.sensor_frame_kernel``) and decodes
PX4's HIL_ACTUATOR_CONTROLS (``actuator_kernel``) in compiled code, and the PX4 stand-in packs its answer
(``answer_frame``) and runs its flight code (``flight_step``) compiled: each is checked here against pymavlink's
encoding / decoding of the same MAVLink definitions and against the plain Python version it replaces.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_profiles.mavlink_wire import dialect as mavlink
from simplant.hil import HilBridge, HilConfig
from simplant.hil._kernels import actuator_kernel
from simplant.hil.wire import FramePacker
from simplant.server.codec import Encoder, spec
from tests.hil_standin import Px4StandIn, _fast_actuators, answer_frame, flight_step


def _pymavlink(sysid: int = 1, compid: int = 51) -> mavlink.MAVLink:
    m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.robust_parsing = True
    return m


def test_frame_packer_is_pymavlinks_encoding():
    """HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION packed by one struct each: pymavlink's bytes, sequence
    included, also when trailing zeros are truncated (an all-zero payload keeps one byte)."""
    rng = np.random.default_rng(1)
    enc = Encoder(1, 51)
    mav = _pymavlink()
    sensor, gps, state = (FramePacker(spec(n), enc) for n in ("HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"))

    def ref(msg) -> bytes:  # pymavlink's frame, the sequence moving on as MAVLink.send does
        out = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return out

    for k in range(40):
        f = rng.normal(size=13).tolist()
        fields = int(rng.integers(0, 1 << 13)) if k % 4 else 0
        t = int(rng.integers(1, 1 << 40)) if k % 5 else 0
        if fields == 0 and t == 0:
            f = [0.0] * 13  # an all-zero payload
        assert sensor.pack(t, *f, fields, 0) == ref(mav.hil_sensor_encode(t, *f, fields, 0))
        g = (t, int(rng.integers(-900_000_000, 900_000_000)), int(rng.integers(-1800_000_000, 1800_000_000)),
             int(rng.integers(-1000, 10**6)), 90, 178, int(rng.integers(0, 3000)), *rng.integers(-3000, 3000, 3).tolist(),
             int(rng.integers(0, 36000)), 3, 10, 0, 0)
        names = spec("HIL_GPS").fields  # wire order (pymavlink's arguments are in the XML order)
        assert gps.pack(*g) == ref(mav.hil_gps_encode(**dict(zip(names, g))))
        q = rng.normal(size=4).tolist()
        rest = (*rng.normal(size=3).tolist(), 473977420, 85455940, 488000, *rng.integers(-500, 500, 3).tolist(),
                12, 12, 3, -2, int(rng.integers(-1200, 0)))
        assert state.pack(t, *q, *rest) == ref(mav.hil_state_quaternion_encode(t, q, *rest))
    assert enc.seq == 120 % 256 and mav.seq == enc.seq


@pytest.mark.parametrize("profile, disturbance", [("crazyflie21", "constant_wind:north_m_s=2"), ("px4_sih_quadx", None)])
def test_compiled_sensor_frame_is_the_reference_python_path(profile, disturbance):
    """Two bridges of the same seed flown by the same actuator sequence: one encodes with the compiled kernel,
    one with the readable Python path; every step's bytes are equal (IMU each step, mag/baro/GPS at their
    rates, the truth at PX4's 200 Hz), and pymavlink decodes them with valid CRCs."""
    cfg = HilConfig(profile=profile, seed=5, disturbance=disturbance)
    a, b = HilBridge(cfg), HilBridge(cfg)
    mav = _pymavlink(1, 1)
    cmd = mav.command_long_encode(0, 0, 511, 0, 115, 5000, 0, 0, 0, 0, 0).pack(mav)
    a.receive(cmd)
    b.receive(cmd)
    parser = _pymavlink()
    kinds: set[str] = set()
    hover = a.plant.hover_command()
    for k in range(300):
        fa, fb = a.sensor_frame(), b.sensor_frame_reference()
        assert fa == fb, f"step {k}"
        msgs = parser.parse_buffer(fa)
        assert msgs and all(m.get_type() != "BAD_DATA" for m in msgs)
        kinds.update(m.get_type() for m in msgs)
        u = [hover * (1.0 + 0.05 * math.sin(0.03 * k + i)) for i in range(4)] + [0.0] * 12
        act = _fast_actuators(k & 0xFF, a.sensor_t_us, u, 129, 1)
        a.receive(act)
        b.receive(act)
        a.advance()
        b.advance()
    assert kinds == {"HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"}
    assert a.truth_bytes() == b.truth_bytes() and a.counters == b.counters


def test_actuator_kernel_decodes_what_pymavlink_encodes():
    """Full-length frames: controls, time, flags and mode as pymavlink encodes them, motor outputs clipped
    to [0, 1] in the profile's rotor order; a bad CRC, a truncated (mode 0) or a signed frame, or two frames
    in one read are not its case (-1: the stream decoder takes them, with the same result); a non-finite
    motor output applies nothing."""
    mav = _pymavlink(1, 1)
    rng = np.random.default_rng(2)
    outputs = np.array([2, 0, 3, 1], dtype=np.int64)
    for _ in range(30):
        c = rng.uniform(-0.5, 1.5, 16).astype(np.float32).tolist()
        t = int(rng.integers(0, 1 << 62))
        frame = mav.hil_actuator_controls_encode(t, c, 129, 1).pack(mav)
        u, controls = np.full(4, -1.0), np.zeros(16)
        assert actuator_kernel(frame, outputs, u, controls) == (1, t, 1, 129)
        assert controls.tolist() == c
        assert u.tolist() == [min(1.0, max(0.0, c[o])) for o in outputs]
    good = mav.hil_actuator_controls_encode(5, [0.5] * 16, 129, 1).pack(mav)
    bad_crc = good[:-1] + bytes((good[-1] ^ 1,))
    truncated = mav.hil_actuator_controls_encode(5, [0.5] * 4 + [0.0] * 12, 0, 0).pack(mav)
    assert len(truncated) < len(good)
    u = np.full(4, 0.25)
    for data in (bad_crc, truncated, good + good, good[:-3], b""):
        assert actuator_kernel(data, outputs, u, np.zeros(16))[0] == -1
    nan = mav.hil_actuator_controls_encode(7, [0.5, float("nan")] + [0.5] * 14, 129, 1).pack(mav)
    assert actuator_kernel(nan, outputs, u, np.zeros(16))[0] == 0 and np.all(u == 0.25)
    # through the bridge: the compiled path and the decoder's path leave the same state
    fast, slow = HilBridge(HilConfig(profile="crazyflie21")), HilBridge(HilConfig(profile="crazyflie21"))
    for br in (fast, slow):
        br.sensor_frame()
    frame = mav.hil_actuator_controls_encode(fast.sensor_t_us, [0.1, 0.2, 0.3, 0.4] + [0.0] * 12, 129, 1).pack(mav)
    fast.receive(frame)
    slow.receive(frame[:40])  # split: the stream decoder's path
    slow.receive(frame[40:])
    assert fast.u.tolist() == slow.u.tolist() and fast.last_controls == slow.last_controls
    assert fast.granted and slow.granted and fast.counters == slow.counters


def test_standin_answer_and_flight_code_against_pymavlink_and_python():
    """The stand-in's compiled answer is pymavlink's HIL_ACTUATOR_CONTROLS; its compiled flight code gives the
    readable version's (``py_func``) outputs on a bridge's sensor stream."""
    mav = _pymavlink(1, 1)
    out = np.zeros(93, dtype=np.uint8)
    for seq, u in ((0, [0.3, 0.0, 1.0, 0.77]), (255, [0.0] * 4), (17, [1e-3, 0.5, 0.25, 0.125])):
        mav.seq = seq
        ref = mav.hil_actuator_controls_encode(123456789, u + [0.0] * 12, 129, 1).pack(mav)
        assert out[:answer_frame(np.array(u), 4, 123456789, 1, 129, seq, out)].tobytes() == ref
        assert _fast_actuators(seq, 123456789, u + [0.0] * 12, 129, 1) == ref
    s = Px4StandIn("crazyflie21", record=False)
    S_py, u_py = s.S.copy(), np.zeros(s.n)
    b = HilBridge(HilConfig(profile="crazyflie21", seed=1))
    parser = _pymavlink()
    for k in range(120):  # the 0.2 s initialization, then control
        frame = b.sensor_frame()
        (m,) = [m for m in parser.parse_buffer(frame) if m.get_type() == "HIL_SENSOR"]
        args = (m.time_usec, m.fields_updated, m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro, m.xmag, m.ymag,
                m.zmag, m.abs_pressure, 1.0)
        flight_step(s.S, s.C, s.pinv, *args, s.u)
        flight_step.py_func(S_py, s.C, s.pinv, *args, u_py)
        assert s.S.tolist() == S_py.tolist() and s.u.tolist() == u_py.tolist(), f"step {k}"
        b.receive(_fast_actuators(k & 0xFF, b.sensor_t_us, s.u.tolist() + [0.0] * 12, 129, 1))
        b.advance()
    assert np.all(s.u > 0.0)  # flying
