"""Benchmark: `simplant serve --clock lockstep` driven by a minimal 100 Hz setpoint client over UDP.

The vehicle (Crazyflie profile, 1 kHz physics, default streams) runs in its own process; this client
waits for each frame's end-of-frame SYSTEM_TIME marker and checks the CRC of and decodes every message of the
frame into a flat value tuple (one header ``unpack_from``, the CRC and one payload ``unpack`` per message).
``--client grant-first`` (the default) answers as soon as the marker is found and checked and decodes the
frame after (the order the service uses in lockstep: the step's inputs first, the rest after the grant, so
the vehicle computes the next frame meanwhile); ``--client lean`` decodes it all before answering;
``--client codec`` decodes into simplant's ``Rx`` records with named fields,
``--client pymavlink`` with pymavlink, ``--client marker`` only the marker) and answers with one
SET_POSITION_TARGET_LOCAL_NED stamped with the frame time (the grant).  The vehicle is armed in OFFBOARD
and hovers at 1 m, so the whole cascade runs.  Prints ``name: value unit`` lines, the headline last:

    vehicle_lockstep_rtf: X
"""

from __future__ import annotations

import argparse
import os
import socket
import struct
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from simplant.server.codec import SPECS, Encoder, RxStats, crc_mcrf4xx, parse_datagram, spec
from tests.sitl import SimplantProcess

SP_POS = spec("SET_POSITION_TARGET_LOCAL_NED")
SP_CMD = spec("COMMAND_LONG")
SP_TIME = spec("SYSTEM_TIME")
MASK = 0b110111111000
_HDR = struct.Struct("<BBBBBBBHB")  # MAVLink 2 header: magic, len, incompat, compat, seq, sysid, compid, msgid


def lean_decode(data: bytes, stats: RxStats) -> tuple[int, int | None]:
    """(number of messages, marker time_boot_ms or None) of one datagram: every MAVLink 2 frame CRC-checked
    and unpacked into its flat wire-order tuple.  Anything unusual (junk, MAVLink 1, signed, unknown id,
    bad CRC) falls back to :func:`parse_datagram` for the whole datagram."""
    n_msgs = 0
    marker = None
    i = 0
    n = len(data)
    hdr = _HDR.unpack_from
    specs = SPECS
    while i < n:
        if n - i < 12:
            break
        magic, plen, incompat, _c, _s, _sy, _co, mlo, mhi = hdr(data, i)
        sp = specs.get(mlo | (mhi << 16))
        end = i + 10 + plen
        if magic != 0xFD or incompat or sp is None or end + 2 > n or not 0 < plen <= sp.size:
            break
        if crc_mcrf4xx(data[i + 1 : end] + sp.extra) != data[end] | (data[end + 1] << 8):
            break
        payload = data[i + 10 : end]
        if plen < sp.size:
            payload += bytes(sp.size - plen)
        vals = sp.st.unpack(payload)
        if sp.msgid == 2 and vals[0] == 0:
            marker = vals[1]
        n_msgs += 1
        i = end + 2
    else:
        return n_msgs, marker
    msgs = parse_datagram(data, stats)
    for m in msgs:
        if m.msgid == 2 and m.f.time_unix_usec == 0:
            return len(msgs), m.f.time_boot_ms
    return len(msgs), None


def find_marker(data: bytes) -> int | None:
    """The end-of-frame marker's time_boot_ms (its frame CRC-checked), skipping the other frames by their
    headers only; None if there is none or the datagram is unusual (the caller then decodes it all first)."""
    i = 0
    n = len(data)
    hdr = _HDR.unpack_from
    while n - i >= 12:
        magic, plen, incompat, _c, _s, _sy, _co, mlo, mhi = hdr(data, i)
        end = i + 10 + plen
        if magic != 0xFD or incompat or end + 2 > n:
            return None
        if mlo == 2 and mhi == 0:
            if crc_mcrf4xx(data[i + 1 : end] + SP_TIME.extra) != data[end] | (data[end + 1] << 8):
                return None
            payload = data[i + 10 : end]
            vals = SP_TIME.st.unpack(payload + bytes(SP_TIME.size - plen)) if plen < SP_TIME.size else \
                SP_TIME.st.unpack(payload)
            return vals[1] if vals[0] == 0 else None
        i = end + 2
    return None


def _proc_cpu_s(pid: int) -> tuple[float, float]:
    """(user, system) CPU seconds of a process (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        tck = os.sysconf("SC_CLK_TCK")
        return int(fields[11]) / tck, int(fields[12]) / tck
    except (OSError, IndexError, ValueError):
        return float("nan"), float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profile", default="crazyflie21")
    ap.add_argument("--sim-s", type=float, default=30.0, help="simulated seconds measured")
    ap.add_argument("--client", choices=("grant-first", "lean", "codec", "pymavlink", "marker"), default="grant-first",
                    help="grant-first: check the marker, answer, then CRC-check and unpack every message (default); "
                         "lean: CRC-check and unpack every message into a flat tuple, then answer; codec: decode "
                         "every message into simplant's Rx records; pymavlink: decode with pymavlink; marker: "
                         "decode only the end-of-frame marker (vehicle-bound ceiling)")
    ap.add_argument("--period-ms", type=int, default=10)
    ap.add_argument("--pin", action="store_true", help="pin the vehicle to CPU 0 and this client to CPU 1")
    ap.add_argument("--profile-vehicle", default=None, metavar="FILE",
                    help="run the vehicle under cProfile, stats written to FILE")
    args = ap.parse_args()

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    # blocking socket with a kernel receive timeout: one recvfrom per wait (no poll)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", 10, 0))
    enc = Encoder(255, 190)
    stats = RxStats()
    mav = None
    if args.client == "pymavlink":
        from firmware_profiles.mavlink_wire import dialect

        mav = dialect.MAVLink(None, 255, 190)
        mav.robust_parsing = True

    command = None
    if args.profile_vehicle:
        command = [sys.executable, "-m", "cProfile", "-o", args.profile_vehicle, "-m", "simplant"]
    with SimplantProcess(profile=args.profile, clock="lockstep", client_port=port, command=command,
                         extra_args=["--lockstep-period-ms", str(args.period_ms)]) as sp:
        vehicle = ("127.0.0.1", sp.vehicle_port)
        if args.pin and len(os.sched_getaffinity(0)) >= 2:
            os.sched_setaffinity(sp.proc.pid, {0})
            os.sched_setaffinity(0, {1})
        n_msgs = 0
        frames = 0

        recvfrom = sock.recvfrom
        lean = args.client in ("lean", "grant-first")

        def next_frame() -> int:
            nonlocal n_msgs
            while True:
                data, _ = recvfrom(65536)
                if lean:
                    k, marker = lean_decode(data, stats)
                    n_msgs += k
                    if marker is not None:
                        return marker * 1000
                elif mav is not None:
                    msgs = mav.parse_buffer(data) or []
                    n_msgs += len(msgs)
                    for m in msgs:
                        if m.get_msgId() == 2 and m.time_unix_usec == 0:
                            return m.time_boot_ms * 1000
                else:
                    # the marker is the datagram's last frame (<= 24 bytes); the parser resyncs on the tail
                    msgs = parse_datagram(data if args.client == "codec" else data[-24:], stats)
                    n_msgs += len(msgs)
                    for m in msgs:
                        if m.msgid == 2 and m.f.time_unix_usec == 0:
                            return m.f.time_boot_ms * 1000

        sendto = sock.sendto
        encode = enc.encode

        def setpoint(t_us: int) -> None:
            sendto(encode(SP_POS, (t_us // 1000, 0.0, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0, MASK, 1, 1, 1)), vehicle)

        def command(cmd: int, *p: float) -> None:
            pp = [*p, 0, 0, 0, 0, 0, 0, 0][:7]
            sock.sendto(enc.encode(SP_CMD, (*pp, cmd, 1, 1, 0)), vehicle)

        # boot: stream setpoints, OFFBOARD, arm after the preflight delay, climb
        t = next_frame()
        t_arm = None
        while t < 5_000_000:
            if t >= 2_500_000 and t_arm is None:
                command(176, 1, 6, 0)
                command(400, 1)
                t_arm = t
            setpoint(t)
            t = next_frame()
        n_msgs = 0
        t0_sim = t
        vcpu0 = _proc_cpu_s(sp.proc.pid)
        ccpu0 = _proc_cpu_s(os.getpid())
        w0 = time.perf_counter()
        c0 = time.process_time()
        if args.client == "grant-first":
            # answer each frame as soon as its marker is found and checked, then decode all of it (the
            # service's lockstep order: the step's inputs first, the rest after the grant)
            setpoint(t)
            while t - t0_sim < args.sim_s * 1e6:
                while True:
                    data, _ = recvfrom(65536)
                    marker = find_marker(data)
                    if marker is not None:
                        setpoint(marker * 1000)
                    k, m2 = lean_decode(data, stats)
                    n_msgs += k
                    if marker is None and m2 is not None:
                        marker = m2
                        setpoint(marker * 1000)
                    if marker is not None:
                        break
                t = marker * 1000
                frames += 1
        else:
            while t - t0_sim < args.sim_s * 1e6:
                setpoint(t)
                t = next_frame()
                frames += 1
        wall = time.perf_counter() - w0
        cpu = time.process_time() - c0
        sim = (t - t0_sim) / 1e6
        vu1, vs1 = _proc_cpu_s(sp.proc.pid)
        cu1, cs1 = _proc_cpu_s(os.getpid())
    vu0, vs0 = vcpu0
    nf = max(frames, 1)
    print(f"vehicle_lockstep_vehicle_user_cpu_per_frame_us: {(vu1 - vu0) / nf * 1e6:.1f} us")
    print(f"vehicle_lockstep_vehicle_sys_cpu_per_frame_us: {(vs1 - vs0) / nf * 1e6:.1f} us")
    rtf = sim / wall
    print(f"vehicle_lockstep_frames: {frames}")
    print(f"vehicle_lockstep_sim_s: {sim:.2f} s")
    print(f"vehicle_lockstep_wall_s: {wall:.3f} s")
    print(f"vehicle_lockstep_msgs_per_frame: {n_msgs / max(frames, 1):.2f}")
    print(f"vehicle_lockstep_frame_us: {wall / max(frames, 1) * 1e6:.1f} us")
    print(f"vehicle_lockstep_client_cpu_per_frame_us: {cpu / max(frames, 1) * 1e6:.1f} us")
    cu0, cs0 = ccpu0
    print(f"vehicle_lockstep_client_user_cpu_per_frame_us: {(cu1 - cu0) / nf * 1e6:.1f} us")
    print(f"vehicle_lockstep_client_sys_cpu_per_frame_us: {(cs1 - cs0) / nf * 1e6:.1f} us")
    print(f"vehicle_lockstep_client: {args.client}")
    print(f"vehicle_lockstep_rtf: {rtf:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
