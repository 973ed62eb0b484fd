#!/usr/bin/env python3
"""Fuzz soak: mutated MAVLink packets into the vehicle and the service during an offboard hover, unsigned and
with MAVLink 2 signing on.

``python bench/fuzz_soak.py --packets 1000000`` (a soak, not a CI test; tests/test_signing.py runs a short one).
The whole stack runs in one process over the memory link (lockstep, crazyflie21 booted hovering 1 m up, LQI
hover flown in 5 s legs until the packets are sent).  At every lockstep frame ``--per-frame`` packets go to
each side, sent straight into its receive path:

* (a) the vehicle (``MavServer.receive_datagram``), half from a rogue address and half from the service's own
  address (its peer): tests/test_fuzz.py's mutations of the service's messages -- bit flips, truncations,
  frames cut across two datagrams, random bytes, garbage after a header, valid-CRC messages of every id of the
  dialect with random fields, valid-CRC setpoints and commands with NaN / Inf / huge / wrong values; with
  signing on in the service's own ids (255/190), unsigned from system 254 (the vehicle acks a command to
  the requester's ids, and without signing a DENIED answer to a fuzzed DO_SET_MODE in the service's name is
  indistinguishable from the answer to the service's own: it ended a leg "offboard_refused");
* (b) the service (the link's datagram path, i.e. from the vehicle's own address): the same mutations of the
  vehicle's telemetry (heartbeat, position, attitude, the lockstep marker), valid-CRC messages of every id
  from the vehicle's ids with random fields, and hostile fields (NaN / Inf / huge positions and times,
  unknown modes); with signing on also well-formed lies (a heartbeat saying disarmed or another mode, a
  position 50 m away, a lockstep marker far ahead), which without signing are by definition accepted (that is
  what signing is for), so the unsigned soak leaves them out.  (The service's UDP rule that only a validly
  signed sender becomes its peer, i.e. the rogue-socket case, is tested in tests/test_signing.py.)

Printed per mode (``unsigned_`` / ``signed_`` in front): packets, crashes (exceptions out of a receive path,
or a leg that did not complete), arm/disarm and mode changes nobody asked for (vehicle truth and service view),
the hover's largest deviation from where it was held, fuzz messages that reached a handler (with signing:
``wrongly_accepted``, target 0) and legs ending with a wrong result.  Then, over both modes: ``packets``,
``crashes`` and, last, the headline ``unintended_changes``.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import random
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from firmware_profiles.mavlink_wire import dialect as mavlink
from firmware_profiles.mavlink_wire import px4_custom_mode
from firmware_profiles.mavlink_wire.signing import MSG_ID_RADIO_STATUS, SigningKey
from simplant.server.codec import SPECS, Encoder, spec
from tests.test_fuzz import GARBAGE_FLOATS, Fuzzer

KEY = SigningKey(bytes(range(7, 39)))
ROGUE = ("203.0.113.66", 6666)
HOLD = "pos_ned_m=0/0/-1"
LEG_WALL_S = 120.0


class TelemetryFuzzer:
    """Mutations of what a vehicle (sysid 1, component 1) sends, for the service's receive path."""

    def __init__(self, seed: int, *, lies: bool) -> None:
        self.rng = random.Random(seed)
        self.enc = Encoder(1, 1)
        self.specs = list(SPECS.values())
        self.lies = lies
        self._others = [Encoder(i, 1) for i in range(2, 250)]
        self.sent = 0
        self._tail: bytes | None = None

    def _bases(self, t_ms: int) -> list[bytes]:
        e = self.enc
        return [
            e.encode(spec("HEARTBEAT"), (6 << 16, 2, 12, 0x81 | 0x08, 4, 3)),
            e.encode(spec("LOCAL_POSITION_NED"), (t_ms, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)),
            e.encode(spec("ATTITUDE_QUATERNION"), spec("ATTITUDE_QUATERNION").flat(time_boot_ms=t_ms, q1=1.0)),
            e.encode(spec("SYSTEM_TIME"), (0, t_ms)),
        ]

    def _hostile(self, t_ms: int) -> bytes:
        """Valid CRC, the vehicle's ids, fields no vehicle sends (NaN / Inf / huge), or another system."""
        r = self.rng
        e = self.enc
        k = r.randrange(3)
        if k == 0:
            f = [0.0, 0.0, -1.0, 0.0, 0.0, 0.0]
            f[r.randrange(6)] = r.choice(GARBAGE_FLOATS)
            return e.encode(spec("LOCAL_POSITION_NED"), (t_ms, *f))
        if k == 1:
            q = {"q1": 1.0, "q2": 0.0, "q3": 0.0, "q4": 0.0, "rollspeed": 0.0}
            q[r.choice(list(q))] = r.choice(GARBAGE_FLOATS)
            return e.encode(spec("ATTITUDE_QUATERNION"), spec("ATTITUDE_QUATERNION").flat(time_boot_ms=t_ms, **q))
        other = Encoder(r.randrange(2, 250), 1)  # another vehicle: disarmed, in another mode
        return other.encode(spec("HEARTBEAT"), (3 << 16, 2, 12, 0x01, 3, 3))

    def _lie(self, t_ms: int) -> bytes:
        """Well-formed lies in the vehicle's name: another mode or disarmed, a position 50 m off, a lockstep
        marker far ahead or behind, an unknown mode (signed soak only)."""
        r = self.rng
        e = self.enc
        k = r.randrange(4)
        if k == 0:
            return e.encode(spec("HEARTBEAT"), (r.choice((3 << 16, (4 << 16) | (6 << 24))), 2, 12,
                                                r.choice((0x01, 0x81)), 3, 3))
        if k == 1:
            return e.encode(spec("LOCAL_POSITION_NED"), (t_ms, 50.0, -50.0, -20.0, 0.0, 0.0, 0.0))
        if k == 2:
            return e.encode(spec("SYSTEM_TIME"), (0, r.choice((t_ms + 10**6, max(t_ms - 5000, 0), 2**32 - 1))))
        return e.encode(spec("HEARTBEAT"), (r.randrange(2**32), 2, 12, 0x81 | 0x08, 4, 3))

    def _random_valid_crc(self) -> bytes:
        """Any message of the dialect with random fields: in the vehicle's name when lies are on (signed
        soak: all must be refused), else from another system (a well-formed random HEARTBEAT from the
        vehicle's ids would be a lie)."""
        sp = self.rng.choice(self.specs)
        enc = self.enc if self.lies else self._others[self.rng.randrange(len(self._others))]
        return enc.encode_payload(sp, self.rng.randbytes(sp.size))

    def packets(self, t_ms: int, n: int) -> list[bytes]:
        r = self.rng
        out: list[bytes] = []
        while len(out) < n:
            if self._tail is not None:
                out.append(self._tail)
                self._tail = None
                continue
            base = r.choice(self._bases(t_ms))
            k = r.random()
            if k < 0.25:
                b = bytearray(base)
                for _ in range(r.randrange(1, 4)):
                    b[r.randrange(len(b))] ^= 1 << r.randrange(8)
                out.append(bytes(b))
            elif k < 0.40:
                out.append(base[:r.randrange(1, len(base))])
            elif k < 0.45:
                out.append(base[:-1])
                self._tail = base[-1:]
            elif k < 0.60:
                out.append(r.randbytes(r.randrange(1, 300)))
            elif k < 0.65:
                out.append(base[:10] + r.randbytes(r.randrange(0, 60)))
            elif k < 0.80:
                out.append(self._random_valid_crc())
            elif k < 0.92 or not self.lies:
                out.append(self._hostile(t_ms))
            else:
                out.append(self._lie(t_ms))
        self.sent += len(out)
        return out


def record_asked_modes(v: Any, asked: set[int]) -> None:
    """Add to ``asked`` the PX4 mode of every DO_SET_MODE the session ``v`` sends from now on."""
    start_command = v.start_command

    def recording_start_command(command: int, params: Any, *a: Any, **k: Any) -> Any:
        params = tuple(params)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            asked.add(px4_custom_mode(int(params[1]), int(params[2])))
        return start_command(command, params, *a, **k)

    v.start_command = recording_start_command


async def fly_legs(svc: Any, st: dict[str, float], packets: int, inject: Callable[[], Awaitable[None]],
                   done: list[bool], start_leg: Callable[[], None], judge: Callable[[Any], bool]) -> None:
    """Hover legs until ``packets`` are sent: per leg ``start_leg()``, then a 5 s LQI hover under ``wait_for``
    beside the ``inject()`` task (a leg that raises, or does not end within LEG_WALL_S wall seconds, has
    hung: a crash, result None), then the injector stopped (``done``) and ``judge(result)`` counts what the
    mode counts as wrong; it returns False to stop the soak."""
    while st["packets"] < packets:
        st["legs"] += 1
        start_leg()
        task = asyncio.create_task(inject())
        try:
            result = await asyncio.wait_for(svc.follow("hover", "lqi", duration_s=5.0), LEG_WALL_S)
        except Exception as e:  # (TimeoutError included)
            st["crashes"] += 1
            if os.environ.get("FUZZ_DEBUG"):
                print(f"# leg {st['legs']}: {type(e).__name__}: {e}", file=sys.stderr)
            result = None
        done[0] = True
        await task
        done[0] = False
        if not judge(result):
            break


async def soak(packets: int, per_frame: int, *, signed: bool, seed: int,
               sides: tuple[str, ...] = ("vehicle", "service")) -> dict[str, float]:
    """One mode's soak (see the module doc); its figures."""
    from flightsvc.api import FlightService

    st: dict[str, float] = {"packets": 0, "crashes": 0, "unintended_changes": 0, "max_deviation_m": 0.0,
                            "vehicle_reached_handlers": 0, "service_reached_handlers": 0, "wrong_results": 0,
                            "legs": 0}
    async with FlightService.simulate("crazyflie21", link="memory", initial_state=HOLD, seed=seed,
                                      signing_key=KEY if signed else None) as svc:
        v, sim = svc.vehicle, svc.sim
        server, core, link = sim.server, sim.server.core, v.link
        to_vehicle, to_service = Fuzzer(seed), TelemetryFuzzer(seed + 1, lies=signed)
        if not signed:  # in the service's own name (255/190) the vehicle's answers are the service's: a lie
            to_vehicle.enc = Encoder(254, 190)
        n_half = max(1, per_frame // 2)
        state = {"veh": None, "svc": None}
        # the modes somebody asked for: the boot mode and every DO_SET_MODE the service sends
        asked = {core.custom_mode}
        record_asked_modes(v, asked)
        hold: list[Any] = [None]
        done = [False]

        def observe() -> None:
            veh = (core.armed, core.custom_mode)
            ses = (v.armed, v.custom_mode)
            for k, now in (("veh", veh), ("svc", ses)):
                if state[k] is not None and state[k] != now and (not now[0] or now[1] not in asked):
                    st["unintended_changes"] += 1  # disarmed (nobody disarms here) or a mode nobody asked for
                    if os.environ.get("FUZZ_DEBUG"):
                        print(f"# {k} {state[k]} -> {now} t={core.t_us / 1e6:.2f}", file=sys.stderr)
                state[k] = now
            pos = core.truth()["pos_ned_m"]
            if hold[0] is not None:
                st["max_deviation_m"] = max(st["max_deviation_m"], math.dist(pos, hold[0]))

        async def inject() -> None:
            last = -1
            while not done[0] and st["packets"] < packets:
                await asyncio.sleep(0)
                f = sim.frames
                if f == last:
                    continue
                last = f
                t_ms = core.t_us // 1000
                for addr in (ROGUE, ("memory", 0)) if "vehicle" in sides else ():
                    for pkt in to_vehicle.packets(t_ms, n_half):
                        before = len(server.pending)
                        try:
                            server.receive_datagram(pkt, addr)
                        except Exception:
                            st["crashes"] += 1
                        for i in range(before, len(server.pending)):  # RADIO_STATUS: the spec's one unsigned
                            if server.pending[i][0].msgid != MSG_ID_RADIO_STATUS or not signed:
                                st["vehicle_reached_handlers"] += 1
                for pkt in to_service.packets(t_ms, per_frame) if "service" in sides else ():
                    before = v.signing.accepted if v.signing is not None else v.link.codec.rx_messages
                    try:
                        link._decode_deliver(pkt)
                    except Exception:
                        st["crashes"] += 1
                    after = v.signing.accepted if v.signing is not None else v.link.codec.rx_messages
                    st["service_reached_handlers"] += after - before
                st["packets"] += 2 * n_half + per_frame
                observe()

        def start_leg() -> None:
            hold[0] = core.truth()["pos_ned_m"]

        def judge(result: Any) -> bool:
            end_dev = math.dist(core.truth()["pos_ned_m"], hold[0])
            if result is None or result.reason != "completed" or end_dev > 0.1:
                st["wrong_results"] += 1
            if result is not None and result.reason != "completed":
                st["crashes"] += 1
                if os.environ.get("FUZZ_DEBUG"):
                    print(f"# leg {st['legs']}: {result.reason}: {result.text}", file=sys.stderr)
            return result is not None and result.reason == "completed"

        await fly_legs(svc, st, packets, inject, done, start_leg, judge)
    return st


def _raw_socket() -> Any:
    """A raw IPv4 socket that sends UDP datagrams with any source address (root only; loopback here)."""
    import socket

    try:
        return socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
    except PermissionError:
        return None


def _spoofed(raw: Any, src: tuple[str, int], dst: tuple[str, int], payload: bytes) -> None:
    """One UDP datagram ``src -> dst`` (both on 127.0.0.0/8) through the raw socket: IPv4 header (the kernel
    fills id and checksum), UDP header with checksum 0 (none, allowed in IPv4)."""
    import socket
    import struct

    udp = struct.pack("!HHHH", src[1], dst[1], 8 + len(payload), 0)
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 28 + len(payload), 0, 0, 64, socket.IPPROTO_UDP, 0,
                     socket.inet_aton(src[0]), socket.inet_aton(dst[0]))
    raw.sendto(ip + udp + payload, (dst[0], 0))


async def soak_udp(packets: int, per_frame: int, *, signed: bool, seed: int, source: str) -> dict[str, float]:
    """The soak over real UDP sockets: simplant as its own process (lockstep), the service on its UDP link;
    every ~2 ms ``per_frame`` mutated packets to each side, from ``source``: ``rogue`` (a socket of its own
    on 127.0.0.1) or ``spoofed`` (the other side's own address, forged with a raw socket: to the service as
    the vehicle, to the vehicle as the service).  Observed from the service: its view of arming and mode,
    the hover's deviation (the truth channel), fuzz messages its codec accepted, legs ending wrong; the
    vehicle process staying alive."""
    import socket

    from flightsvc.api import FlightService

    st: dict[str, float] = {"packets": 0, "crashes": 0, "unintended_changes": 0, "max_deviation_m": 0.0,
                            "wrong_results": 0, "legs": 0, "peer_hijacks": 0}
    raw = _raw_socket() if source == "spoofed" else None
    if source == "spoofed" and raw is None:
        raise SystemExit("fuzz_soak: --udp spoofed needs a raw socket (root)")
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rogue.bind(("127.0.0.1", 0))
    rogue.setblocking(False)
    async with FlightService.simulate("crazyflie21", link="udp", initial_state=HOLD, seed=seed,
                                      signing_key=KEY if signed else None) as svc:
        v = svc.vehicle
        link = v.link
        svc_addr = ("127.0.0.1", link.local_address[1])
        veh_addr = link.peer
        assert veh_addr is not None
        to_vehicle, to_service = Fuzzer(seed), TelemetryFuzzer(seed + 1, lies=signed)
        if not signed:
            to_vehicle.enc = Encoder(254, 190)
        asked = {v.custom_mode}
        record_asked_modes(v, asked)
        state: list[Any] = [None]
        hold: list[Any] = [None]
        done = [False]

        def truth_pos() -> Any:
            smp = v.cache.get("LOCAL_POSITION_NED_COV") or v.cache.get("LOCAL_POSITION_NED")
            return None if smp is None else (smp.msg.x, smp.msg.y, smp.msg.z)

        def send(pkt: bytes, dst: tuple[str, int], as_src: tuple[str, int]) -> None:
            try:
                if raw is not None:
                    _spoofed(raw, as_src, dst, pkt)
                else:
                    rogue.sendto(pkt, dst)
            except OSError:
                pass

        async def inject() -> None:
            t_end = time.monotonic() + LEG_WALL_S
            while not done[0] and st["packets"] < packets and time.monotonic() < t_end:
                await asyncio.sleep(0.002)
                t_ms = int(v.t_us // 1000) if getattr(v, "t_us", None) else 0
                for pkt in to_service.packets(t_ms, per_frame):
                    send(pkt, svc_addr, veh_addr)
                for pkt in to_vehicle.packets(t_ms, per_frame):
                    send(pkt, veh_addr, svc_addr)
                st["packets"] += 2 * per_frame
                await asyncio.sleep(0)
                link_peer = link.peer
                if link_peer is not None and link_peer != veh_addr:
                    st["peer_hijacks"] += 1
                now = (v.armed, v.custom_mode)
                if state[0] is not None and state[0] != now and (not now[0] or now[1] not in asked):
                    st["unintended_changes"] += 1
                state[0] = now
                p = truth_pos()
                if p is not None and hold[0] is not None:
                    st["max_deviation_m"] = max(st["max_deviation_m"], math.dist(p, hold[0]))

        def start_leg() -> None:
            hold[0] = truth_pos()

        def judge(result: Any) -> bool:
            if svc.companion is not None and svc.companion.failure() is not None:
                st["crashes"] += 1  # the vehicle process died
                return False
            if result is None or result.reason != "completed":
                st["wrong_results"] += 1
                if os.environ.get("FUZZ_DEBUG") and result is not None:
                    print(f"# leg {st['legs']}: {result.reason}: {result.text}", file=sys.stderr)
                return False
            return True

        await fly_legs(svc, st, packets, inject, done, start_leg, judge)
        if signed:  # what the service's signature check refused (the fuzz frames that had a valid CRC)
            st["service_refused"] = v.rx_unsigned + v.rx_bad_signature + v.rx_replayed
    rogue.close()
    if raw is not None:
        raw.close()
    return st


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--packets", type=int, default=1_000_000, help="packets per mode, both sides (default 1e6)")
    p.add_argument("--per-frame", type=int, default=50, help="packets per lockstep frame to each side (default 50)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--mode", choices=("both", "unsigned", "signed"), default="both")
    p.add_argument("--sides", nargs="+", choices=("vehicle", "service"), default=["vehicle", "service"],
                   help="which side(s) to fuzz (default both)")
    p.add_argument("--udp", nargs="+", choices=("rogue", "spoofed"),
                   help="over real UDP sockets instead (simplant as its own process): from a rogue socket and/or "
                        "from the other side's own address (raw socket, root)")
    args = p.parse_args()
    modes = {"both": (False, True), "unsigned": (False,), "signed": (True,)}[args.mode]
    total = {"packets": 0.0, "crashes": 0.0, "unintended_changes": 0.0}
    runs = [(signed, src) for src in (args.udp or [None]) for signed in modes]
    for signed, src in runs:
        t0 = time.monotonic()
        if src is None:
            st = asyncio.run(soak(args.packets, args.per_frame, signed=signed, seed=args.seed,
                                  sides=tuple(args.sides)))
        else:
            st = asyncio.run(soak_udp(args.packets, args.per_frame, signed=signed, seed=args.seed, source=src))
        name = ("signed" if signed else "unsigned") + (f"_udp_{src}" if src else "")
        for k, val in st.items():
            key = k
            if signed and k.endswith("reached_handlers"):
                key = k.replace("reached_handlers", "wrongly_accepted")
            unit = " m" if k.endswith("_m") else ""
            print(f"{name}_{key}: {val:.3f}{unit}" if isinstance(val, float) and k.endswith("_m")
                  else f"{name}_{key}: {int(val)}{unit}", flush=True)
        print(f"{name}_wall_s: {time.monotonic() - t0:.1f} s", flush=True)
        for k in total:
            total[k] += st[k]
    print(f"packets: {int(total['packets'])}")
    print(f"crashes: {int(total['crashes'])}")
    print(f"unintended_changes: {int(total['unintended_changes'])}")


if __name__ == "__main__":
    main()
