#!/usr/bin/env python3
"""What MAVLink 2 signing costs per frame, on both sides, on the frames of a real lockstep flight.

Captures the datagrams of a short LQI hover over the memory link (crazyflie21, lockstep), once unsigned and
once signed (``signing_key=``), then times, each unsigned and signed (median of ``--repeats`` passes):

* service, send: ``MavCodec.encode_args`` of the SET_POSITION_TARGET_LOCAL_NED setpoint (the hot path);
* service, receive: ``MavCodec.scan_lazy`` (the lockstep scanner, signature checks included) per frame of
  the vehicle's datagrams, and ``decode_datagram`` (the plain decoder);
* vehicle, receive: ``parse_datagram`` per frame of the service's datagrams;
* vehicle, send: the endpoint's queue (``queue_frames`` + flush, where simplant signs) per frame;

and the whole-flight real-time factor of ``--duration`` s hovers, unsigned and signed.  Last, the headline
``signing_cost_per_lockstep_frame_us``: the added time per lockstep frame, both sides together (one setpoint
out and in, and the vehicle's frames of one lockstep frame signed and checked).
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time
from typing import Any

from firmware_profiles.mavlink_wire import dialect as mavlink
from firmware_profiles.mavlink_wire.signing import Signing, SigningKey

KEY = SigningKey(bytes(range(32)))


async def capture(signed: bool, duration_s: float) -> dict[str, Any]:
    """The service's and the vehicle's datagrams of one memory-link hover, and its real-time factor."""
    from flightsvc.api import FlightService

    async with FlightService.simulate("crazyflie21", link="memory", initial_state="pos_ned_m=0/0/-1",
                                      signing_key=KEY if signed else None) as svc:
        link = svc.vehicle.link
        out: list[bytes] = []
        inc: list[bytes] = []
        send, deliver = link.send_bytes, link._decode_deliver

        def cap_send(data: bytes) -> None:
            out.append(data)
            send(data)

        def cap_recv(data: bytes, peer: Any = None) -> None:
            inc.append(data)
            deliver(data)

        link.send_bytes = cap_send
        link._decode_deliver = cap_recv
        frames0 = svc.vehicle.frames
        r = await svc.follow("hover", "lqi", duration_s=duration_s)
        frames = svc.vehicle.frames - frames0
    sim_s = (r.t_end_us - r.t_start_us) / 1e6
    return {"out": out, "in": inc, "frames": frames, "rtf": sim_s / r.wall_s}


def timed(fn: Any, n: int, repeats: int) -> float:
    """Median over ``repeats`` passes of the seconds per call of ``fn()`` called ``n`` times."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t0) / n)
    return statistics.median(runs)


def per_frame(fn: Any, datagrams: list[bytes], frames: int, repeats: int) -> float:
    """Median seconds per frame of ``fn(datagram)`` over all ``datagrams`` (``frames`` frames in all)."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for d in datagrams:
            fn(d)
        runs.append((time.perf_counter() - t0) / frames)
    return statistics.median(runs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=5.0, help="hover seconds per captured flight (default 5)")
    p.add_argument("--repeats", type=int, default=5, help="timed passes per figure; medians (default 5)")
    args = p.parse_args()
    from flightsvc.link import MavCodec
    from simplant.server.codec import RxStats, parse_datagram
    from simplant.server.endpoint import DatagramQueue

    plain = asyncio.run(capture(False, args.duration))
    signed = asyncio.run(capture(True, args.duration))
    reps = args.repeats
    us = 1e6

    def n_frames(datagrams: list[bytes]) -> int:
        st = RxStats()
        return sum(len(parse_datagram(d, st)) for d in datagrams)

    veh_frames = n_frames(plain["in"])
    veh_frames_s = n_frames(signed["in"])
    per_lockstep = veh_frames / max(plain["frames"], 1)
    print(f"vehicle_frames_per_lockstep_frame: {per_lockstep:.1f}")

    # service, send: the setpoint hot path
    cls = mavlink.MAVLink_set_position_target_local_ned_message
    sp = (1000, 1, 1, 1, 0xDF8, 0.0, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0.0, 0)
    c0 = MavCodec()
    c1 = MavCodec(signing=Signing(KEY))
    enc0 = timed(lambda: c0.encode_args(cls, *sp), 20000, reps) * us
    enc1 = timed(lambda: c1.encode_args(cls, *sp), 20000, reps) * us
    print(f"service_encode_args_us: {enc0:.2f} us")
    print(f"service_encode_args_signed_us: {enc1:.2f} us")

    # service, receive: the lockstep scanner and the plain decoder, per vehicle frame
    first = frozenset({mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_HEARTBEAT})

    def scan(codec: MavCodec) -> Any:
        def f(d: bytes) -> None:
            later = codec.scan_lazy(d, first)[1]
            later()
        return f

    def fresh_verifier() -> Signing:  # a receiver that has not seen the flight: every frame is new to it
        return Signing(KEY, initial_timestamp=0)

    scan0 = per_frame(scan(MavCodec()), plain["in"], veh_frames, reps) * us
    scan1 = statistics.median(
        per_frame(scan(MavCodec(signing=fresh_verifier())), signed["in"], veh_frames_s, 1) for _ in range(reps)) * us
    dec0 = per_frame(MavCodec().decode_datagram, plain["in"], veh_frames, reps) * us
    dec1 = statistics.median(
        per_frame(MavCodec(signing=fresh_verifier()).decode_datagram, signed["in"], veh_frames_s, 1)
        for _ in range(reps)) * us
    print(f"service_scan_lazy_per_frame_us: {scan0:.2f} us")
    print(f"service_scan_lazy_signed_per_frame_us: {scan1:.2f} us")
    print(f"service_decode_datagram_per_frame_us: {dec0:.2f} us")
    print(f"service_decode_datagram_signed_per_frame_us: {dec1:.2f} us")

    # vehicle, receive: the service's datagrams
    svc_frames = n_frames(plain["out"])
    svc_frames_s = n_frames(signed["out"])
    par0 = per_frame(lambda d: parse_datagram(d, RxStats()), plain["out"], svc_frames, reps) * us
    def parse_with(s: Signing) -> Any:
        return lambda d: parse_datagram(d, RxStats(), s)

    par1 = statistics.median(
        per_frame(parse_with(fresh_verifier()), signed["out"], svc_frames_s, 1) for _ in range(reps)) * us
    print(f"vehicle_parse_per_frame_us: {par0:.2f} us")
    print(f"vehicle_parse_signed_per_frame_us: {par1:.2f} us")

    # vehicle, send: the endpoint queue (simplant signs there), on the unsigned flight's frames
    class Sink(DatagramQueue):
        def _emit(self, data: bytes) -> None:
            pass

    def split(d: bytes) -> list[int]:
        ends, i = [], 0
        while i < len(d):
            i += 12 + d[i + 1] + (13 if d[i + 2] & 1 else 0)
            ends.append(i)
        return ends

    batches = [(d, split(d)) for d in plain["in"]]

    def queue_all(q: DatagramQueue) -> Any:
        def f(b: tuple[bytes, list[int]]) -> None:
            q.queue_frames(b[0], lambda: b[1])
            q.flush()
        return f

    q0, q1 = Sink(), Sink()
    q1.signing = Signing(KEY)
    que0 = per_frame(queue_all(q0), batches, veh_frames, reps) * us  # type: ignore[arg-type]
    que1 = per_frame(queue_all(q1), batches, veh_frames, reps) * us  # type: ignore[arg-type]
    print(f"vehicle_queue_per_frame_us: {que0:.2f} us")
    print(f"vehicle_queue_signed_per_frame_us: {que1:.2f} us")

    print(f"memory_lockstep_rtf_unsigned: {plain['rtf']:.1f}")
    print(f"memory_lockstep_rtf_signed: {signed['rtf']:.1f}")
    cost = (enc1 - enc0) + (par1 - par0) + per_lockstep * ((que1 - que0) + (scan1 - scan0))
    print(f"signing_cost_per_lockstep_frame_us: {cost:.1f} us")


if __name__ == "__main__":
    main()
