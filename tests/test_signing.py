"""MAVLink 2 message signing on both sides (firmware_profiles.mavlink_wire.signing, simplant --signing-key,
flightsvc signing_key=).

* the signature is pymavlink's, byte for byte, on the same frames (the oracle), both ways;
* the spec's replay rules (per stream, increasing; a new stream at most one minute old; a forged frame never
  touches the replay state) and its unsigned allow list (RADIO_STATUS only);
* a signed flight works end to end (memory link; one real simplant process over UDP) while an intruder
  without the key, with a wrong key, or replaying captured frames tries to arm/disarm, change mode, send
  setpoints, take the key over (SETUP_SIGNING) and inject telemetry: every one of its frames is refused and
  counted (exact counts), none is applied;
* a vehicle that does not sign, or signs with another key, is one clear SigningError;
* key files: wrong permissions or format are one line that never holds the key.
"""

from __future__ import annotations

import asyncio
import functools
import os
import re
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import development as pm

from firmware_profiles.mavlink_wire import dialect as mavlink
from firmware_profiles.mavlink_wire.signing import (
    ACCEPTED,
    BAD_SIGNATURE,
    NEW_STREAM_WINDOW,
    REPLAYED,
    UNSIGNED,
    UNSIGNED_ALLOWED,
    Signing,
    SigningKey,
    SigningKeyError,
    write_key_file,
)
from flightsvc.errors import ConfigError, SigningError
from flightsvc.link import MavCodec
from simplant.server.codec import Encoder, FrameBatch, RxStats, parse_datagram, spec
from simplant.server.endpoint import DatagramQueue

KEY = SigningKey(bytes(range(1, 33)))
IN_AIR = "pos_ned_m=0/0/-1"  # the vehicle boots armed, hovering 1 m up (no takeoff to wait for)
OTHER = SigningKey(bytes(range(101, 133)))


class Sink(DatagramQueue):
    """simplant's send queue (where it signs), its datagrams kept."""

    def __init__(self) -> None:
        super().__init__()
        self.sent: list[bytes] = []

    def _emit(self, data: bytes) -> None:
        self.sent.append(data)


def _pm(key: SigningKey | None = None, *, sysid: int = 255, compid: int = 190, link_id: int = 0,
        timestamp: int | None = None) -> pm.MAVLink:
    """A pymavlink encoder, signing with ``key`` when given."""
    m = pm.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        m.signing.secret_key = key.secret
        m.signing.sign_outgoing = True
        m.signing.link_id = link_id
        m.signing.timestamp = Signing(key).now() if timestamp is None else timestamp
    return m


def _hostile(m: pm.MAVLink, target: int = 1) -> list[bytes]:
    """What an intruder sends a vehicle: force arm and force disarm, a mode change (AUTO.LAND), a setpoint
    5 m away, an attitude setpoint, and a SETUP_SIGNING with its own key."""
    out = [
        mavlink.MAVLink_command_long_message(target, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196,
                                             0, 0, 0, 0, 0),
        mavlink.MAVLink_command_long_message(target, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196,
                                             0, 0, 0, 0, 0),
        mavlink.MAVLink_command_long_message(target, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6, 0, 0, 0, 0),
        mavlink.MAVLink_set_position_target_local_ned_message(0, target, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                                              0xFF8, 5.0, 5.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_set_attitude_target_message(0, target, 1, 0x07, [0.0, 1.0, 0.0, 0.0], 0, 0, 0, 1.0),
        mavlink.MAVLink_setup_signing_message(target, 1, list(OTHER.secret), 1),
    ]
    return [bytes(msg.pack(m)) for msg in out]


def _spoofed_telemetry(m: pm.MAVLink) -> list[bytes]:
    """What an intruder posing as the vehicle (sysid 1) sends the service: disarmed in POSCTL, a position
    50 m off, an end-of-frame marker far ahead, a COMMAND_ACK."""
    out = [
        mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                          mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16, 3, 3),
        mavlink.MAVLink_local_position_ned_message(1, 50.0, 50.0, -20.0, 0, 0, 0),
        mavlink.MAVLink_system_time_message(0, 10**9),
        mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 255, 190),
    ]
    return [bytes(msg.pack(m)) for msg in out]


def _sync(fn):  # type: ignore[no-untyped-def]
    """An ``async def`` test run in its own event loop (the pytest signature kept for fixtures)."""
    @functools.wraps(fn)
    def run(*args, **kwargs):  # type: ignore[no-untyped-def]
        return asyncio.run(fn(*args, **kwargs))
    return run


def _frames(datagrams: list[bytes]) -> int:
    st = RxStats()
    return sum(len(parse_datagram(d, st)) for d in datagrams)


# ============================================================================ the wire, against pymavlink
def test_signature_is_pymavlinks_on_the_same_bytes() -> None:
    """Oracle: for every encoder of ours (the service's MavCodec lean and pymavlink paths, simplant's Encoder
    re-signed at its queue) the signed frame equals pymavlink's own signing of the same message, link id and
    timestamp, byte for byte; pymavlink's verifier accepts ours and ours accepts pymavlink's."""
    msgs = [mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
            mavlink.MAVLink_set_position_target_local_ned_message(1234, 1, 1, 1, 0xDF8, 1.0, -2.0, -3.5, 0, 0,
                                                                  0, 0, 0, 0, 0.3, 0),
            mavlink.MAVLink_statustext_message(4, b"signed text", 0, 0),  # char[]: pymavlink's pack path
            mavlink.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 3.0, 9)]
    for link_id, t0 in ((0, 1), (7, 345_678_901_234), (255, 2**47)):
        ref = _pm(KEY, link_id=link_id, timestamp=t0)
        codec = MavCodec(signing=Signing(KEY, link_id=link_id, initial_timestamp=t0, monotonic_ns=lambda: 0))
        for k, msg in enumerate(msgs):
            ref.seq = k  # (pymavlink moves its sequence in send(), ours in encode())
            want = bytes(msg.pack(ref))
            assert want[2] & 1 and len(want) == 12 + want[1] + 13
            got = codec.encode(msg)
            assert got == want, (msg.get_type(), link_id)
            assert got[-13] == link_id and int.from_bytes(got[-12:-6], "little") == t0 + k
            # pymavlink's verifier (a fresh receiver with the key) accepts ours; a flipped byte it rejects
            rx = pm.MAVLink(None)
            rx.signing.secret_key = KEY.secret
            assert rx.decode(bytearray(got)).get_type() == msg.get_type()
            assert rx.signing.goodsig_count == 1
        # simplant's encoder + the endpoint's sign_frame (flag set, CRC recomputed): pymavlink's bytes too
        enc = Encoder(255, 190)
        s = Signing(KEY, link_id=link_id, initial_timestamp=t0, monotonic_ns=lambda: 0)
        ref = _pm(KEY, link_id=link_id, timestamp=t0)
        hb = spec("HEARTBEAT")
        assert s.sign_frame(enc.encode(hb, hb.flat(type=6, autopilot=8, mavlink_version=3))) == \
            bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(ref))
        # ... and with the flag set by the encoders themselves (the server's signing path): Encoder and the
        # compiled FrameBatch, the endpoint only appending the signatures
        enc.iflags = 1
        att = spec("ATTITUDE")
        vals = att.flat(time_boot_ms=77, roll=0.1, pitch=-0.2, yaw=3.0)
        batch = FrameBatch(Encoder(255, 190))
        batch.enc.seq, batch.enc.iflags = enc.seq, 1
        data = batch.encode([att, hb], [*vals, *hb.flat(type=6, autopilot=8, mavlink_version=3)])
        q = Sink()
        q.signing = s
        q.queue_frames(data, batch.ends)
        q.queue(enc.encode(att, vals))
        q.flush()
        want = b""
        for seq, msg in ((1, mavlink.MAVLink_attitude_message(77, 0.1, -0.2, 3.0, 0, 0, 0)),
                         (2, mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)),
                         (1, mavlink.MAVLink_attitude_message(77, 0.1, -0.2, 3.0, 0, 0, 0))):
            ref.seq = seq  # the batch's own sequence, then the encoder's (not moved by the batch)
            want += bytes(msg.pack(ref))
        assert q.sent == [want]
    # ours accepts pymavlink's, and the setpoint hot path (encode_args) signs the same bytes as encode
    theirs = bytes(msgs[1].pack(_pm(KEY, timestamp=Signing(KEY).now())))
    assert Signing(KEY).check(theirs, 0, len(theirs)) == ACCEPTED
    a = MavCodec(signing=Signing(KEY, initial_timestamp=5, monotonic_ns=lambda: 0))
    b = MavCodec(signing=Signing(KEY, initial_timestamp=5, monotonic_ns=lambda: 0))
    cls = mavlink.MAVLink_set_position_target_local_ned_message
    args = (1234, 1, 1, 1, 0xDF8, 1.0, -2.0, -3.5, 0, 0, 0, 0, 0, 0, 0.3, 0)
    assert a.encode_args(cls, *args) == b.encode(cls(*args))


def test_replay_rules_and_unsigned_allow_list() -> None:
    """The spec's acceptance rules: a stream's timestamps must increase; a new stream may be at most one
    minute older than the link's newest timestamp; a bad signature is refused before it can touch the
    replay state; a different link id or component is a new stream; unsigned frames only for RADIO_STATUS
    (MAVLink 1 too); every verdict counted.  Our own timestamps increase by at least one per frame."""
    now = 10**12
    clock = [0]
    v = Signing(KEY, initial_timestamp=now, monotonic_ns=lambda: clock[0])

    def frame(ts: int, *, key: SigningKey = KEY, link_id: int = 0, compid: int = 190,
              msg: object = None) -> bytes:
        m = _pm(key, compid=compid, link_id=link_id, timestamp=ts)
        return bytes((msg or mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)).pack(m))

    def check(f: bytes) -> int:
        return v.check(f, 0, len(f))

    old = now - NEW_STREAM_WINDOW - 1
    assert check(frame(old)) == REPLAYED  # a new stream more than a minute old
    assert check(frame(now + 50, key=OTHER)) == BAD_SIGNATURE
    assert not v.streams  # neither touched the replay state
    assert check(frame(now - NEW_STREAM_WINDOW + 1)) == ACCEPTED  # within the minute
    f = frame(now + 100)
    assert check(f) == ACCEPTED
    assert check(f) == REPLAYED  # the same frame again
    assert check(frame(now + 100)) == REPLAYED  # equal timestamp: must increase
    assert check(frame(now + 99)) == REPLAYED
    assert check(frame(now + 101)) == ACCEPTED
    assert check(frame(now + 5, link_id=3)) == ACCEPTED  # another link id: its own stream
    assert check(frame(now + 5, compid=191)) == ACCEPTED
    # unsigned: only RADIO_STATUS
    plain = pm.MAVLink(None, srcSystem=3, srcComponent=68)
    radio = bytes(mavlink.MAVLink_radio_status_message(200, 180, 90, 10, 20, 0, 0).pack(plain))
    assert check(radio) == UNSIGNED_ALLOWED
    hb = bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(plain))
    assert check(hb) == UNSIGNED
    v1 = pm.MAVLink(None, srcSystem=3, srcComponent=68)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    assert check(bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(v1, force_mavlink1=True))) == UNSIGNED
    assert (v.accepted, v.replayed, v.bad_signature, v.unsigned, v.unsigned_allowed) == (5, 4, 1, 2, 1)
    # the accepted newest timestamp advanced the link's clock; ours never repeat or go back
    s = Signing(KEY, initial_timestamp=now, monotonic_ns=lambda: clock[0])
    a = s.next_timestamp()
    b = s.next_timestamp()  # the clock did not move: last + 1
    clock[0] = 50_000  # +5 units
    c = s.next_timestamp()
    assert (a, b, c) == (now, now + 1, now + 5)
    assert v.now() == now + 101


# ============================================================================ key files
def test_key_files_errors_are_one_line_and_never_show_the_key(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    """A key file is 64 hex characters on one line, mode 0600: anything else is refused with one line that
    names the file and never holds the key, by the shared loader, simplant serve and flightsvc fly."""
    good = write_key_file(tmp_path / "k", KEY)
    assert os.stat(good).st_mode & 0o777 == 0o600
    assert SigningKey.load(good) == KEY
    secret_hex = KEY.hex()
    assert secret_hex not in repr(KEY) + str(KEY) + repr(Signing(KEY))
    loose = tmp_path / "loose"
    loose.write_text(secret_hex + "\n")
    os.chmod(loose, 0o644)
    bad_cases = {loose: "permissions 0644"}
    for name, text in (("short", secret_hex[:-1]), ("nothex", "zz" + secret_hex[2:]),
                       ("twolines", secret_hex[:32] + "\n" + secret_hex[32:])):
        p = tmp_path / name
        p.write_text(text)
        os.chmod(p, 0o600)
        bad_cases[p] = "64 hexadecimal characters on one line"
    bad_cases[tmp_path / "missing"] = "No such file"
    for p, why in bad_cases.items():
        with pytest.raises(SigningKeyError) as ei:
            SigningKey.load(p)
        msg = str(ei.value)
        assert "\n" not in msg and why in msg and str(p) in msg
        assert secret_hex[:16] not in msg and secret_hex[-16:] not in msg
    from flightsvc.cli import main as fly_main
    from simplant.cli import main as serve_main

    for p in (loose, tmp_path / "twolines"):
        assert serve_main(["serve", "--signing-key", str(p), "--bind", "127.0.0.1:0"]) == 2
        assert fly_main(["fly", "--signing-key", str(p), "--link", "memory"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 2 and all("signing key file" in ln and str(p) in ln for ln in err), err
        assert secret_hex[:16] not in "".join(err)
    with pytest.raises(ConfigError, match="permissions 0644"):
        from flightsvc.api import FlightService

        FlightService.simulate(link="memory", signing_key=loose)


# ============================================================================ flights with an intruder
def _inject_vehicle(server, datagrams: list[bytes]) -> int:
    """Hand ``datagrams`` to the vehicle as from an intruder's address; returns how many of their messages
    reached the vehicle's queue (must be 0)."""
    before = len(server.pending)
    for d in datagrams:
        server.receive_datagram(d, ("10.6.6.6", 6666))
    return len(server.pending) - before


@_sync
async def test_signed_memory_flight_refuses_every_intruder_frame() -> None:
    """A signed lockstep hover over the memory link, while an intruder (pymavlink frames) sends the vehicle
    force arm/disarm, AUTO.LAND, setpoints 5 m away and SETUP_SIGNING -- unsigned, signed with a wrong key,
    and the service's own captured frames replayed -- and sends the service spoofed vehicle telemetry
    (disarmed/POSCTL heartbeat, a position 50 m off, a lockstep marker, an ack) unsigned, wrongly signed and
    replayed from the vehicle's captured datagrams.  Every intruder frame is refused and counted exactly
    (unsigned / bad signature / replayed), none reaches a handler; the vehicle keeps its key, stays armed in
    OFFBOARD and holds the hover (true position within 0.1 m of where it was when the intrusion began); the service's view never shows the
    spoofed position or state; the flight completes."""
    from flightsvc.api import FlightService

    async with FlightService.simulate("crazyflie21", link="memory", signing_key=KEY, seed=1,
                                      initial_state=IN_AIR) as svc:
        v = svc.vehicle
        server = svc.sim.server
        assert server.signing is not None and server.signing.key == KEY
        sent: list[bytes] = []  # the service's datagrams, captured for the replays
        got: list[bytes] = []  # the vehicle's
        link = v.link
        send, deliver = link.send_bytes, link._decode_deliver

        def capture_send(data: bytes) -> None:
            sent.append(data)
            send(data)

        def capture_recv(data: bytes, peer: object = None) -> None:
            if len(got) < 200:
                got.append(data)
            deliver(data)

        link.send_bytes = capture_send
        link._decode_deliver = capture_recv
        positions: list[float] = []
        v.add_tap(lambda m, t: positions.append(abs(m.x) + abs(m.y)), names=("LOCAL_POSITION_NED",))
        veh0 = (server.rx_stats.unsigned, server.rx_stats.bad_signature, server.rx_stats.replayed)
        svc0 = (v.rx_unsigned, v.rx_bad_signature, v.rx_replayed)
        want_v = [0, 0, 0]
        want_s = [0, 0, 0]
        leaked: list[int] = []
        errors: list[float] = []
        done = asyncio.Event()

        async def intruder() -> None:
            hold = None
            rounds = 0
            while not done.is_set() and rounds < 6:
                await asyncio.sleep(0.05)
                rounds += 1
                no_key, wrong = _hostile(_pm()), _hostile(_pm(OTHER))
                replay = sent[:: max(1, len(sent) // 20)][:20]
                for i, batch in enumerate((no_key, wrong, replay)):
                    leaked.append(_inject_vehicle(server, batch))
                    want_v[i] += _frames(batch)
                for i, batch in enumerate((_spoofed_telemetry(_pm(sysid=1, compid=1)),
                                           _spoofed_telemetry(_pm(OTHER, sysid=1, compid=1)), got[:30])):
                    for d in batch:
                        deliver(d)
                    want_s[i] += _frames(batch)
                pos = server.core.truth()["pos_ned_m"]
                if hold is None:
                    hold = pos
                errors.append(float(((pos - hold) ** 2).sum() ** 0.5))

        task = asyncio.create_task(intruder())
        result = await svc.follow("hover", "lqi", duration_s=2.0)
        done.set()
        await task
        assert result.reason == "completed", result.text
        assert leaked and not any(leaked)
        st = server.rx_stats
        assert (st.unsigned - veh0[0], st.bad_signature - veh0[1], st.replayed - veh0[2]) == tuple(want_v)
        assert (v.rx_unsigned - svc0[0], v.rx_bad_signature - svc0[1], v.rx_replayed - svc0[2]) == tuple(want_s)
        assert min(want_v) > 0 and min(want_s) > 0
        assert server.signing.key == KEY and server.counters["signing_setups"] == 0
        assert server.core.armed and v.armed and v.mode_name == "OFFBOARD"
        assert max(errors) < 0.1, errors  # the hover held where it was (a tuned LQI hover: cm-level)
        assert positions and max(positions) < 1.0  # no spoofed 50 m position ever reached the session


@_sync
async def test_vehicle_without_our_key_is_one_clear_error(tmp_path: Path) -> None:
    """A session with a key facing a vehicle that does not sign, or signs with another key: connecting
    fails with one SigningError line that says which (and the refused counts), not a bare timeout -- and
    well before the connect timeout."""
    from flightsvc.link.memory import MemoryLink
    from flightsvc.vehicle import VehicleSession
    from simplant.cli import memory_vehicle

    other = write_key_file(tmp_path / "other.key", OTHER)
    for args, why in (([], "does not sign"), (["--signing-key", str(other)], "another key")):
        sim = memory_vehicle(["--clock", "lockstep", *args])
        session = VehicleSession(MemoryLink(sim, MavCodec()), clock="lockstep", connect_timeout_s=60.0,
                                 signing_key=KEY)
        t0 = asyncio.get_running_loop().time()
        with pytest.raises(SigningError) as ei:
            await session.open()
        msg = str(ei.value)
        assert "\n" not in msg and why in msg and "refused" in msg, msg
        assert asyncio.get_running_loop().time() - t0 < 55.0  # gave up on the refusals, not on the timeout
        assert session.rx_signed == 0 and session.rx_unsigned + session.rx_bad_signature >= 3
        await session.close()


@pytest.mark.sitl
@_sync
async def test_signed_udp_flight_with_a_pymavlink_intruder(tmp_path: Path) -> None:
    """One real `simplant serve --signing-key` process over UDP and the service with the same key (file):
    a hover (booted in the air) while a pymavlink socket on loopback sends the vehicle's port the hostile commands
    (no key, wrong key, and the service's captured datagrams replayed) and the service's port spoofed
    telemetry.  The flight completes; the vehicle refused exactly the intruder's frames (its exit line's
    counts) and stayed armed in OFFBOARD; the service refused exactly the spoofed frames; the intruder never
    became either side's peer."""
    import socket

    from flightsvc.api import FlightService
    from tests.sitl import SimplantProcess

    key_file = write_key_file(tmp_path / "vehicle.key", KEY)
    with SimplantProcess(extra_args=["--signing-key", str(key_file), "--initial-state", IN_AIR]) as sp:
        svc = FlightService.connect(sp.service_url, "crazyflie21", clock="lockstep", signing_key=key_file,
                                    connect_timeout_s=90.0)
        async with svc:
            v = svc.vehicle
            link = v.link
            sent: list[bytes] = []
            send = link.send_bytes

            def capture(data: bytes) -> None:
                if len(sent) < 400:
                    sent.append(data)
                send(data)

            link.send_bytes = capture
            await v.sleep_vehicle(0.2)  # some frames to capture
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            to_vehicle = to_service = 0
            svc0 = (v.rx_unsigned, v.rx_bad_signature)
            n_spoof = [0, 0]

            async def intruder() -> None:
                nonlocal to_vehicle, to_service
                for _ in range(5):
                    await asyncio.sleep(0.1)
                    for batch in (_hostile(_pm()), _hostile(_pm(OTHER)), sent[-10:]):
                        for d in batch:
                            sock.sendto(d, sp.vehicle_addr)
                        to_vehicle += _frames(batch)
                    for i, batch in enumerate((_spoofed_telemetry(_pm(sysid=1, compid=1)),
                                               _spoofed_telemetry(_pm(OTHER, sysid=1, compid=1)))):
                        for d in batch:
                            sock.sendto(d, link.local_address)
                        n_spoof[i] += _frames(batch)
                        to_service += _frames(batch)

            task = asyncio.create_task(intruder())
            result = await svc.follow("hover", "lqi", duration_s=2.0)
            await task
            await v.sleep_vehicle(0.3)  # both sides read what is still in their sockets
            link.read_pending()
            assert result.reason == "completed", result.text
            assert v.armed and v.mode_name == "OFFBOARD"
            assert link.peer == sp.vehicle_addr
            assert (v.rx_unsigned - svc0[0], v.rx_bad_signature - svc0[1]) == tuple(n_spoof)
            sock.close()
        sp.stop()
        text = sp.stderr_text()
    m = re.search(r"rx_refused=(\d+)", text)
    assert m, text
    assert int(m.group(1)) == to_vehicle and to_vehicle > 0 and to_service > 0
    assert "'signing_setups': 0" in text and KEY.hex()[:16] not in text


def test_fuzz_soak_short_with_signing_accepts_nothing() -> None:
    """The CI version of ``bench/fuzz_soak.py`` with signing on: a few thousand mutated and hostile packets
    (unsigned, random, well-formed lies in either side's name) into the vehicle and the service during a
    hover: no crash, no arm/disarm or mode change nobody asked for, nothing reaches a handler, the hover
    holds within 0.1 m and the leg completes."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "bench" / "fuzz_soak.py"
    sp = importlib.util.spec_from_file_location("fuzz_soak", path)
    assert sp is not None and sp.loader is not None
    mod = importlib.util.module_from_spec(sp)
    sp.loader.exec_module(mod)
    st = asyncio.run(mod.soak(3000, 50, signed=True, seed=3))
    assert st["packets"] >= 3000
    assert st["crashes"] == 0 and st["unintended_changes"] == 0 and st["wrong_results"] == 0
    assert st["vehicle_reached_handlers"] == 0 and st["service_reached_handlers"] == 0
    assert st["max_deviation_m"] < 0.1


def test_session_drops_implausible_pose_telemetry() -> None:
    """Found by the fuzz soak (one NaN or 1e30 LOCAL_POSITION_NED from the vehicle's ids stalled a lockstep
    flight): pose messages with non-finite values, values beyond POSE_LIMIT or a quaternion far from unit
    norm never reach the session's cache (plain and lockstep-lazy decoding alike) and are counted."""
    import math

    from flightsvc.vehicle import VehicleSession
    from flightsvc.vehicle_messages import POSE_LIMIT

    v = VehicleSession("udp://127.0.0.1:0")
    m = _pm(sysid=1, compid=1)
    good = [mavlink.MAVLink_local_position_ned_message(5, 1.0, 2.0, -3.0, 0.1, 0, 0),
            mavlink.MAVLink_attitude_quaternion_message(5, 1.0, 0, 0, 0, 0.1, 0, 0, [0, 0, 0, 0])]
    bad = [mavlink.MAVLink_local_position_ned_message(6, math.nan, 0, -1, 0, 0, 0),
           mavlink.MAVLink_local_position_ned_message(6, 0, 0, -1, 0, math.inf, 0),
           mavlink.MAVLink_local_position_ned_message(6, 0, 2 * POSE_LIMIT, -1, 0, 0, 0),
           mavlink.MAVLink_attitude_quaternion_message(6, math.nan, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0]),
           mavlink.MAVLink_attitude_quaternion_message(6, 0.5, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0]),
           mavlink.MAVLink_attitude_quaternion_message(6, 1.0, 0, 0, 0, 1e30, 0, 0, [0, 0, 0, 0])]
    codec = MavCodec()
    for lazy in (False, True):
        for msg in good + bad:
            data = bytes(msg.pack(m))
            got = codec.scan_lazy(data, frozenset())[1]() if lazy else codec.decode_datagram(data)
            v._publish(got[0], msg.get_type(), 1000, 0.0)
        assert v.cache["LOCAL_POSITION_NED"].msg.x == 1.0 and v.cache["ATTITUDE_QUATERNION"].msg.q1 == 1.0
    assert v.rx_implausible == 2 * len(bad)


def test_session_ignores_heartbeats_of_another_vehicle_type() -> None:
    """Found by the UDP fuzz soak (spoofed, unsigned: one CRC-valid HEARTBEAT in 210,000 forged packets said
    "disarmed" in the vehicle's ids): a vehicle never changes its MAV_TYPE or autopilot, so a heartbeat in its
    ids that does is dropped and counted, and arming and mode stay as the vehicle's own heartbeats said."""
    from flightsvc.vehicle import VehicleSession

    v = VehicleSession("udp://127.0.0.1:0")
    codec = MavCodec()
    m = _pm(sysid=1, compid=1)
    armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

    def heartbeat(mav_type: int, autopilot: int, base_mode: int, custom_mode: int) -> None:
        msg = mavlink.MAVLink_heartbeat_message(mav_type, autopilot, base_mode, custom_mode, 4, 3)
        v._on_message(codec.decode_datagram(bytes(msg.pack(m)))[0])

    quad, px4 = mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4
    heartbeat(quad, px4, armed, 6 << 16)  # identifies the vehicle: armed, offboard
    assert (v.vehicle_type, v.autopilot, v.armed, v.custom_mode) == (quad, px4, True, 6 << 16)
    heartbeat(mavlink.MAV_TYPE_GENERIC, px4, 0, 0)  # forged: another type, disarmed
    heartbeat(quad, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0)  # forged: another autopilot
    assert (v.armed, v.custom_mode, v.heartbeats, v.rx_implausible) == (True, 6 << 16, 1, 2)
    heartbeat(quad, px4, 0, 6 << 16)  # the vehicle itself disarms
    assert (v.armed, v.heartbeats, v.rx_implausible) == (False, 2, 2)


def test_setup_signing_as_px4() -> None:
    """SETUP_SIGNING (PX4's MavlinkSignControl): with no key the first one sets it (trust on first contact)
    and the vehicle signs with it from then on; then an unsigned SETUP_SIGNING (an intruder's) is refused
    and counted, one signed with the current key changes the key, one while armed is refused, and a signed
    blank key (timestamp 0) turns signing off."""
    from simplant.server import ServeConfig, build
    from simplant.server.memory import PEER, MemoryEndpoint

    out: list[bytes] = []
    server, _ = build(ServeConfig(clock="lockstep"), endpoint=MemoryEndpoint(out.append))

    def send(msg: object, m: pm.MAVLink) -> None:
        server.receive_datagram(bytes(msg.pack(m)), PEER)  # type: ignore[attr-defined]
        server.pump()

    def setup(key: SigningKey, ts: int = 1) -> object:
        return mavlink.MAVLink_setup_signing_message(1, 1, list(key.secret), ts)

    def signed_by(key: SigningKey) -> bool:  # the vehicle's next frame carries a good signature by ``key``
        out.clear()
        server.resend_presence()
        f = out[-1]  # (HEARTBEAT + the lockstep marker: the first frame checked)
        return bool(f[2] & 1) and Signing(key, initial_timestamp=0).check(f, 0, 25 + f[1]) == ACCEPTED

    assert server.signing is None
    send(setup(KEY, Signing(KEY).now()), _pm())  # unsigned, first contact: accepted
    assert server.signing is not None and server.signing.key == KEY and signed_by(KEY)
    send(setup(OTHER), _pm())  # an intruder's unsigned takeover: refused
    assert server.signing.key == KEY and server.rx_stats.unsigned == 1
    send(setup(OTHER, Signing(KEY).now()), _pm(KEY))  # signed by the key holder: the key changes
    assert server.signing.key == OTHER and signed_by(OTHER)
    server.core.arm(force=True)
    send(setup(KEY), _pm(OTHER))
    assert server.signing.key == OTHER and server.counters["signing_setups_refused"] == 1
    server.core.disarm(force=True)
    send(mavlink.MAVLink_setup_signing_message(1, 1, [0] * 32, 0), _pm(OTHER))  # signed blank key: off
    assert server.signing is None and server.counters["signing_setups"] == 3
    out.clear()
    server.resend_presence()
    assert not out[-1][2] & 1
