"""Golden bytes: every datagram the real ``simplant serve --clock lockstep`` process sends over UDP, flown by a
scripted pymavlink client, hashed (SHA-256) and compared with values recorded before a refactor.

Each run (2 profiles x 2 seeds, paper wind, truth channel on) flies, one setpoint per 10 ms frame (each one the
grant): position setpoints while it boots, OFFBOARD + arm at 2.5 s, a climb to 1 m, then attitude, rates and
direct actuator setpoints, then position again.  Simulated time is exact, so the vehicle's output is a pure
function of the profile, the seed and the client's messages: a change in physics, controllers, noise, streams
or encoding changes the digest.

Two things in the bytes depend on wall time, not on the simulation, and are left out: the presence re-sends
(HEARTBEAT + the frame marker again, once per wall second while the vehicle waits, e.g. during a VM freeze) are
skipped, and each frame's sequence byte is zeroed (those re-sends advance it).

``python tests/test_lockstep_golden.py`` prints the digests of the current tree (to record new golden values).
"""

from __future__ import annotations

import hashlib
import socket
import struct
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.sitl import SimplantProcess

GOLDEN = {
    # (profile, seed): (datagrams, sha256 over each datagram's sha256 in order) of fly(): every datagram simplant
    # sends in the scripted 8.5 s lockstep flight (paper wind, truth channel; presence re-sends skipped and
    # sequence bytes zeroed, see the module doc)
    ("crazyflie21", 0): (853, "17ff85df077af07264d29fda83a7de32ce503b84e66cc5735ac2296bbe2dd9ea"),
    ("crazyflie21", 7): (853, "e5f3c294ee7e16350b59e4d99e2c77815dd9be8d1e65658db8979529b51adfb5"),
    ("px4_sih_quadx", 0): (853, "0c79aa9835dd0ee4b9ffbfa8ea5fc5f60a711c0d104cda6819257662bcaedefb"),
    ("px4_sih_quadx", 7): (853, "143555d310df7f7db513ed77086040bfea76a67ec066be85283e344910aae7ec"),
}

PROFILES = ("crazyflie21", "px4_sih_quadx")
SEEDS = (0, 7)
END_US = 8_500_000
_HDR = struct.Struct("<BBBBBBBHB")


def _frames(data: bytes) -> list[tuple[int, int, int]]:
    """(start, end, msgid) of each MAVLink 2 frame of a datagram (unsigned frames, as simplant sends)."""
    out = []
    i = 0
    n = len(data)
    while n - i >= 12:
        magic, plen, incompat, _c, _s, _sy, _co, mlo, mhi = _HDR.unpack_from(data, i)
        if magic != 0xFD or incompat:
            raise AssertionError(f"unexpected bytes at {i} of a {n}-byte datagram")
        end = i + 12 + plen
        out.append((i, end, mlo | (mhi << 16)))
        i = end
    if i != n:
        raise AssertionError(f"{n - i} trailing bytes in a datagram")
    return out


def _marker_ms(data: bytes, frames: list[tuple[int, int, int]]) -> int | None:
    for a, b, msgid in frames:
        if msgid == 2:
            payload = data[a + 10 : b - 2] + bytes(12)
            t_unix, t_boot = struct.unpack_from("<QI", payload)
            if t_unix == 0:
                return t_boot
    return None


def fly(profile: str, seed: int) -> tuple[int, str]:
    """(datagrams hashed, sha256 hex) of one scripted lockstep flight."""
    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))  # bound before the vehicle starts: its first frame is not lost
    sock.settimeout(30.0)
    with SimplantProcess(profile=profile, clock="lockstep", seed=seed, client_port=sock.getsockname()[1],
                         extra_args=["--wind", "paper_wind", "--truth"]) as sp:
        vehicle = sp.vehicle_addr
        total = hashlib.sha256()
        count = 0
        last_marker = -1

        def send(msg: object) -> None:
            sock.sendto(msg.pack(mav), vehicle)  # type: ignore[attr-defined]

        def next_frame() -> int:
            nonlocal count, last_marker
            while True:
                data, _ = sock.recvfrom(65536)
                frames = _frames(data)
                marker = _marker_ms(data, frames)
                if marker is not None and marker == last_marker:
                    continue  # a presence re-send (wall clock), not part of the simulation's output
                buf = bytearray(data)
                for a, _b, _m in frames:
                    buf[a + 4] = 0  # sequence byte
                total.update(hashlib.sha256(bytes(buf)).digest())
                count += 1
                if marker is not None:
                    last_marker = marker
                    return marker * 1000

        mask_pos = 0b110111111000
        q_tilt = (0.9998477, 0.0174524, 0.0, 0.0)  # 2 deg roll
        t = next_frame()
        armed = False
        while t < END_US:
            ms = t // 1000
            if t >= 2_500_000 and not armed:
                send(mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))  # OFFBOARD
                send(mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))  # arm
                armed = True
            if t < 5_000_000 or t >= 7_500_000:
                y = 0.2 if t >= 7_500_000 else 0.0
                send(mav.set_position_target_local_ned_encode(ms, 1, 1, 1, mask_pos, 0.0, y, -1.0, 0, 0, 0, 0, 0, 0,
                                                              0.1, 0))
            elif t < 6_000_000:
                send(mav.set_attitude_target_encode(ms, 1, 1, 0b00000111, q_tilt, 0.0, 0.0, 0.3, 0.55))
            elif t < 7_000_000:
                send(mav.set_attitude_target_encode(ms, 1, 1, 0b10000000, (1, 0, 0, 0), 0.05, -0.05, 0.1, 0.55))
            else:
                send(mav.set_actuator_control_target_encode(t, 0, 1, 1, [0.6, 0.55, 0.6, 0.55, 0, 0, 0, 0]))
            t = next_frame()
    sock.close()
    return count, total.hexdigest()


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("seed", SEEDS)
def test_lockstep_output_bytes_unchanged(profile: str, seed: int) -> None:
    if (profile, seed) not in GOLDEN:
        pytest.skip("no golden value recorded")
    assert fly(profile, seed) == GOLDEN[(profile, seed)]


if __name__ == "__main__":
    for p in PROFILES:
        for s in SEEDS:
            print(f"    ({p!r}, {s}): {fly(p, s)!r},")
