"""Fuzz `simplant serve` over real UDP during an offboard hover: >= 100,000 mutated packets.

Mutations (all sent from the client's own socket, i.e. by the vehicle's peer, interleaved with the real
setpoint stream, in lockstep so the run is reproducible): bit flips of valid frames, truncations
(including a frame cut by one byte whose last byte follows as the next datagram: PX4's parser joins the
two), random bytes, garbage behind a valid header, and valid-CRC messages of every common-dialect message
with random fields plus targeted garbage (NaN / Inf / out-of-range setpoints and command parameters for
this vehicle).  The flight must end holding position, armed, in OFFBOARD, and the drops must be counted.
"""

from __future__ import annotations

import math
import random
import struct

import pytest
from pymavlink import mavutil

from simplant.server.codec import SPECS, Encoder, spec
from tests.sitl import (
    LockstepDriver,
    SimplantProcess,
    command_long,
    lockstep_takeoff_offboard,
    pymavlink_connection,
)

M = mavutil.mavlink
pytestmark = [pytest.mark.sitl, pytest.mark.slow]

N_PACKETS = 100_000
PER_FRAME = 50
OFFBOARD_MODE = 6 << 16
GARBAGE_FLOATS = (math.nan, math.inf, -math.inf, 1e30, -1e30, 3.4e38, 1e9, -7e6)


class Fuzzer:
    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)
        self.enc = Encoder(255, 190)
        self.specs = list(SPECS.values())
        self.sent = 0
        self.kinds: dict[str, int] = {}
        self._pending_tail: bytes | None = None

    def _valid_bases(self, t_ms: int) -> list[bytes]:
        e = self.enc
        return [
            e.encode(spec("SET_POSITION_TARGET_LOCAL_NED"),
                     (t_ms, 0.0, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0b110111111000, 1, 1, 1)),
            e.encode(spec("HEARTBEAT"), (0, 6, 8, 0, 0, 3)),
            e.encode(spec("PARAM_REQUEST_READ"), (-1, 1, 1, b"MPC_XY_P")),
            e.encode(spec("COMMAND_LONG"), (0, 0, 0, 0, 0, 0, 0, 512, 1, 1, 0)),  # REQUEST_MESSAGE HEARTBEAT
            e.encode(spec("SET_ATTITUDE_TARGET"), (t_ms, 1.0, 0.0, 0.0, 0.0, 0, 0, 0, 0.5, 1, 1, 0x07)),
        ]

    def _garbage_float(self) -> float:
        return self.rng.choice(GARBAGE_FLOATS)

    def _targeted_garbage(self, t_ms: int) -> bytes:
        """Valid CRC, addressed to this vehicle, with fields that must be refused."""
        r = self.rng
        e = self.enc
        k = r.randrange(7)
        g = self._garbage_float
        if k == 0:
            f = [0.0] * 9
            f[r.randrange(9)] = g()
            return e.encode(spec("SET_POSITION_TARGET_LOCAL_NED"), (t_ms, *f, g(), 0.0, 0, 1, 1, 1))
        if k == 1:
            return e.encode(spec("SET_ATTITUDE_TARGET"), (t_ms, g(), 0.0, 0.0, 0.0, g(), g(), g(), g(), 1, 1, 0))
        if k == 2:
            c = [0.5] * 8
            c[r.randrange(4)] = r.choice((*GARBAGE_FLOATS, -0.5, 1.5))
            return e.encode(spec("SET_ACTUATOR_CONTROL_TARGET"), (t_ms * 1000, *c, 0, 1, 1))
        if k == 3:  # arm/disarm with an action that is neither 0 nor 1
            return e.encode(spec("COMMAND_LONG"), (r.choice((0.5, 0.3, -1.0, 2.0, *GARBAGE_FLOATS)), 21196.0,
                                                   0, 0, 0, 0, 0, 400, 1, 1, 0))
        if k == 4:  # DO_SET_MODE with non-integral / non-finite / unflagged modes
            p = r.choice(((1.0, 4.5, 3.0), (1.0, math.nan, 0.0), (0.0, 4.0, 6.0), (1.0, 6.0, math.inf), (1.0, 1e9, 0.0)))
            return e.encode(spec("COMMAND_LONG"), (*p, 0, 0, 0, 0, 176, 1, 1, 0))
        if k == 5:  # takeoff to an impossible altitude, unknown commands
            if r.random() < 0.5:
                return e.encode(spec("COMMAND_LONG"), (0, 0, 0, 0, 0, 0, r.choice((math.inf, 1e30, -1e9)), 22, 1, 1, 0))
            return e.encode(spec("COMMAND_INT"), (0, 0, 0, 0, 0, 0, 0.0, r.randrange(30000, 40000), 1, 1, 0, 0, 0))
        name = bytes(r.randrange(65, 91) for _ in range(r.randrange(1, 17)))
        return e.encode(spec("PARAM_SET"), (g(), 1, 1, name, 9))

    def _random_valid_crc(self) -> bytes:
        """Any message of the dialect, random payload bytes, addressed to another system when it has a
        target (random fields addressed to us could be a legitimate command)."""
        r = self.rng
        sp = r.choice(self.specs)
        payload = bytearray(r.randbytes(sp.size))
        try:
            f = list(sp.st.unpack(bytes(payload)))
        except struct.error:  # pragma: no cover
            return b""
        if "target_system" in sp.fields:
            i = _flat_index(sp, "target_system")
            f[i] = r.randrange(2, 255)
        return self.enc.encode_payload(sp, sp.st.pack(*f))

    def packets(self, t_ms: int, n: int) -> list[bytes]:
        r = self.rng
        out: list[bytes] = []
        while len(out) < n:
            if self._pending_tail is not None:
                out.append(self._pending_tail)
                self._pending_tail = None
                self._count("split_tail")
                continue
            base = r.choice(self._valid_bases(t_ms))
            k = r.random()
            if k < 0.25:
                b = bytearray(base)
                for _ in range(r.randrange(1, 4)):
                    i = r.randrange(len(b))
                    b[i] ^= 1 << r.randrange(8)
                out.append(bytes(b))
                self._count("bitflip")
            elif k < 0.40:
                cut = r.randrange(1, len(base))
                out.append(base[:cut])
                self._count("truncated")
            elif k < 0.45:
                out.append(base[:-1])  # one byte short; its last byte arrives as the next datagram
                self._pending_tail = base[-1:]
                self._count("split")
            elif k < 0.60:
                out.append(r.randbytes(r.randrange(1, 300)))
                self._count("random")
            elif k < 0.65:
                out.append(base[:10] + r.randbytes(r.randrange(0, 60)))
                self._count("garbage_after_header")
            elif k < 0.85:
                out.append(self._random_valid_crc())
                self._count("valid_crc_random")
            else:
                out.append(self._targeted_garbage(t_ms))
                self._count("valid_crc_targeted")
        self.sent += len(out)
        return out

    def _count(self, k: str) -> None:
        self.kinds[k] = self.kinds.get(k, 0) + 1


def _flat_index(sp, name: str) -> int:
    i = 0
    for fname, (kind, count) in zip(sp.fields, sp._kinds):
        if fname == name:
            return i
        i += count if (count and kind != "c") else 1
    raise KeyError(name)


def test_fuzz_100k_packets_during_offboard_hover():
    with SimplantProcess(profile="crazyflie21", clock="lockstep", seed=7) as sp:
        conn = pymavlink_connection(sp.client_url)
        conn.target_system, conn.target_component = 1, 1
        drv = LockstepDriver(conn)
        drv.step()
        assert command_long(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 100000)[0].result == 0
        send = lockstep_takeoff_offboard(conn, drv, z_m=-1.0, settle_s=5.0)
        fz = Fuzzer(seed=12345)
        sock, vehicle = conn.port, sp.vehicle_addr
        modes: set[int] = set()
        armed: set[bool] = set()
        max_dev = 0.0

        def send_fuzzed(t_us: int) -> None:
            for pkt in fz.packets(t_us // 1000, PER_FRAME):
                if pkt:
                    sock.sendto(pkt, vehicle)
            send(t_us)

        def watch(t_us: int, msgs: list) -> None:
            nonlocal max_dev
            for m in msgs:
                if m.get_type() == "HEARTBEAT":
                    modes.add(m.custom_mode)
                    armed.add(bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED))
                elif m.get_type() == "LOCAL_POSITION_NED":
                    max_dev = max(max_dev, math.dist((m.x, m.y, m.z), (0.0, 0.0, -1.0)))

        while fz.sent < N_PACKETS:
            watch(*drv.step(send_fuzzed))
        assert sp.alive(), sp.stderr_text()
        # settle without fuzz, then check the hover
        last: dict[str, object] = {}

        def keep(t_us: int, msgs: list) -> None:
            watch(t_us, msgs)
            for m in msgs:
                last[m.get_type()] = m

        drv.run(2.0, send, keep)
        assert fz.sent >= N_PACKETS
        assert modes == {OFFBOARD_MODE}, f"mode changed during the fuzz: {sorted(modes)}"
        assert armed == {True}, "disarmed during the fuzz"
        lp = last["LOCAL_POSITION_NED"]
        assert math.dist((lp.x, lp.y, lp.z), (0.0, 0.0, -1.0)) < 0.1, lp
        assert max_dev < 0.5, f"the fuzz moved the vehicle by {max_dev:.2f} m"
        # what was dropped or refused is counted (SYS_STATUS.errors_comm saturates at 65535)
        expected_min = fz.kinds["bitflip"] // 2 + fz.kinds["random"] // 2
        assert last["SYS_STATUS"].errors_comm >= min(expected_min, 65535)
        print("fuzz kinds:", fz.kinds)
        log = sp.stderr_text()
        assert "Traceback" not in log, log
        assert "suppressed" in log  # logging is rate limited
        assert len(log.splitlines()) < 2000, "stderr logging is not rate limited"
