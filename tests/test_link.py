"""Link layer: MAVSDK-style URLs, the per-datagram MAVLink 2 codec, UDP and serial (pty) transports."""

from __future__ import annotations

import asyncio
import os
import tty

import pytest

from flightsvc.errors import LinkError, LinkUrlError
from flightsvc.link import LinkSpec, MavCodec, StreamDecoder, mavlink, open_link, parse_url


@pytest.mark.parametrize(("url", "spec"), [
    ("udp://:14540", LinkSpec("udpin", "0.0.0.0", 14540)),
    ("udp://127.0.0.1:14540", LinkSpec("udpin", "127.0.0.1", 14540)),
    ("udpin://0.0.0.0:14550", LinkSpec("udpin", "0.0.0.0", 14550)),
    ("udpout://127.0.0.1:14580", LinkSpec("udpout", "127.0.0.1", 14580)),
    ("serial:///dev/ttyACM0:921600", LinkSpec("serial", device="/dev/ttyACM0", baud=921600)),
    ("serial:///dev/ttyUSB0", LinkSpec("serial", device="/dev/ttyUSB0", baud=57600)),
])
def test_parse_url(url: str, spec: LinkSpec) -> None:
    assert parse_url(url) == spec


@pytest.mark.parametrize(("url", "why"), [
    ("14540", "expected"), ("tcp://:5760", "unsupported scheme"), ("udp://:abc", "not a number"),
    ("udp://:70000", "out of range"), ("udpout://:14580", "needs a host"), ("udp://localhost", "missing ':port'"),
    ("serial://dev/ttyACM0", "serial:///dev"), ("serial:///dev/ttyACM0:fast", "baud rate"),
])
def test_bad_url_is_a_clear_error(url: str, why: str) -> None:
    with pytest.raises(LinkUrlError, match=why):
        parse_url(url)


def _heartbeat() -> mavlink.MAVLink_message:
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)


def test_codec_roundtrip_is_mavlink2_and_per_datagram() -> None:
    tx, rx = MavCodec(1, 1), MavCodec()
    a = tx.encode(_heartbeat())
    b = tx.encode(mavlink.MAVLink_system_time_message(0, 1234))
    assert a[0] == 0xFD and b[0] == 0xFD  # MAVLink 2
    msgs = rx.decode_datagram(a + b)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "SYSTEM_TIME"]
    assert msgs[1].time_boot_ms == 1234 and msgs[0].get_srcSystem() == 1
    # a frame cut at the end of one datagram is NOT completed by the next datagram (PX4's parser would)
    cut = a + b[:-1]
    assert [m.get_type() for m in rx.decode_datagram(cut)] == ["HEARTBEAT"]
    assert rx.decode_datagram(b[-1:] + a)[0].get_type() == "HEARTBEAT"
    assert len(rx.decode_datagram(b[-1:] + a)) == 1
    # garbage and a bad CRC are skipped, the good frame after them still decodes
    bad = bytearray(b)
    bad[-1] ^= 0xFF
    msgs = rx.decode_datagram(b"\x00\xfd\x01garbage" + bytes(bad) + a)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
    assert rx.rx_errors >= 2


def test_stream_decoder_joins_frames_across_reads() -> None:
    tx = MavCodec(1, 1)
    data = tx.encode(_heartbeat()) + tx.encode(mavlink.MAVLink_system_time_message(0, 99))
    dec = StreamDecoder(MavCodec())
    got = []
    for i in range(0, len(data), 5):  # 5-byte chunks, as a slow serial line delivers them
        got += dec.feed(data[i:i + 5])
    assert [m.get_type() for m in got] == ["HEARTBEAT", "SYSTEM_TIME"]


def test_udp_listen_answers_the_sender_and_port_in_use_is_clear() -> None:
    async def main() -> None:
        got_a: list[str] = []
        got_b: list[str] = []
        a = await open_link("udpin://127.0.0.1:0", lambda m: got_a.append(m.get_type()))
        port = a.local_address[1]
        with pytest.raises(LinkError, match="already in use"):
            await open_link(f"udpin://127.0.0.1:{port}")
        b = await open_link(f"udpout://127.0.0.1:{port}", lambda m: got_b.append(m.get_type()))
        b.send(_heartbeat())
        for _ in range(100):
            if got_a:
                break
            await asyncio.sleep(0.01)
        a.send(mavlink.MAVLink_system_time_message(0, 5))  # back to whoever talked to us
        for _ in range(100):
            if got_b:
                break
            await asyncio.sleep(0.01)
        await a.close()
        await b.close()
        assert got_a == ["HEARTBEAT"] and got_b == ["SYSTEM_TIME"]

    asyncio.run(main())


def test_udp_listen_keeps_its_peer_against_junk_and_foreign_frames() -> None:
    """Unsigned listening link: the first sender of a valid frame is the peer; junk or non-heartbeat frames
    from another socket are dropped (not delivered, replies still go to the peer), and so is a HEARTBEAT while
    the peer is alive; after the peer fell silent a HEARTBEAT from another address (a restarted vehicle) takes
    the link over."""
    import socket

    async def main() -> None:
        got: list[str] = []
        a = await open_link("udpin://127.0.0.1:0", lambda m: got.append(m.get_type()))
        addr = ("127.0.0.1", a.local_address[1])
        enc = MavCodec()
        vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        vehicle.bind(("127.0.0.1", 0))
        rogue.bind(("127.0.0.1", 0))
        rogue.setblocking(False)

        async def settle(n: int) -> None:
            for _ in range(200):
                if len(got) >= n:
                    return
                await asyncio.sleep(0.01)

        rogue.sendto(b"\xfd\x09garbage" * 20, addr)  # junk first: not a peer
        vehicle.sendto(enc.encode(_heartbeat()), addr)
        await settle(1)
        assert a.peer == vehicle.getsockname()
        rogue.sendto(enc.encode(mavlink.MAVLink_system_time_message(0, 5)), addr)  # valid, not a heartbeat
        rogue.sendto(b"\x00" * 40, addr)
        vehicle.sendto(enc.encode(mavlink.MAVLink_system_time_message(0, 6)), addr)
        await settle(2)
        a.send(mavlink.MAVLink_system_time_message(0, 7))
        await asyncio.sleep(0.05)
        assert a.peer == vehicle.getsockname() and got == ["HEARTBEAT", "SYSTEM_TIME"]
        assert a.rx_foreign == 3
        with pytest.raises(BlockingIOError):
            rogue.recvfrom(4096)  # the rogue got nothing back
        rogue.sendto(enc.encode(_heartbeat()), addr)  # a forged heartbeat while the vehicle is alive: dropped
        await asyncio.sleep(0.1)
        assert a.peer == vehicle.getsockname() and a.rx_foreign == 4
        a.peer_takeover_s = 0.2
        await asyncio.sleep(0.3)  # the vehicle fell silent: a vehicle restarted on another port takes over
        rogue.sendto(enc.encode(_heartbeat()), addr)
        await settle(3)
        assert a.peer == rogue.getsockname() and a.peer_changes == 2
        await a.close()
        vehicle.close()
        rogue.close()

    asyncio.run(main())


def test_serial_link_over_a_pty() -> None:
    async def main() -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        got: list[str] = []
        link = await open_link(f"serial://{os.ttyname(slave)}:921600", lambda m: got.append(m.get_type()))
        tx = MavCodec(1, 1)
        frame = tx.encode(_heartbeat())
        os.write(master, frame[:7])  # split frame: the stream decoder must join it
        await asyncio.sleep(0.02)
        os.write(master, frame[7:])
        for _ in range(100):
            if got:
                break
            await asyncio.sleep(0.01)
        link.send(mavlink.MAVLink_system_time_message(0, 42))
        await asyncio.sleep(0.05)
        data = os.read(master, 1024)
        await link.close()
        os.close(master)
        os.close(slave)
        assert got == ["HEARTBEAT"]
        assert MavCodec().decode_datagram(data)[0].time_boot_ms == 42

    asyncio.run(main())


def test_serial_missing_device_is_a_link_error() -> None:
    async def main() -> None:
        with pytest.raises(LinkError, match="cannot open serial port"):
            await open_link("serial:///dev/does-not-exist:57600")

    asyncio.run(main())


# -- the lean decoder/encoder agrees with pymavlink ------------------------------------------------------
def _random_message(cls, rng):
    import struct as _struct

    args = []
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths[name]
        def one(t=ftype):
            if t in ("float", "double"):
                v = float(rng.normal(0.0, 100.0))
                return _struct.unpack("<f", _struct.pack("<f", v))[0] if t == "float" else v
            bits = int(t.replace("uint", "").replace("int", "").replace("_t", ""))
            lo, hi = (0, 2**bits - 1) if t.startswith("u") else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
            return int(rng.integers(0, 2**62)) % (hi - lo + 1) + lo
        args.append([one() for _ in range(n)] if n else one())
    return cls(*args)


def test_lean_codec_agrees_with_pymavlink_on_every_message_it_handles() -> None:
    import numpy as np

    from flightsvc.link.codec import LEAN, message_fields, message_record

    rng = np.random.default_rng(1)
    assert {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_HEARTBEAT,
            mavlink.MAVLINK_MSG_ID_ODOMETRY, mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET} <= set(LEAN)
    ref = MavCodec(7, 1, lean=False)
    fast = MavCodec(7, 1)
    sender_ref, sender_fast = MavCodec(1, 1, lean=False), MavCodec(1, 1)
    for sp in LEAN.values():
        for k in range(3):
            msg = _random_message(sp.cls, rng)
            if k == 2:  # all zero: the MAVLink 2 payload shrinks to one byte
                lengths = dict(zip(sp.cls.ordered_fieldnames, sp.cls.array_lengths))
                msg = sp.cls(*[[0] * lengths[f] if lengths[f] else 0 for f in sp.cls.fieldnames])
            frame = sender_ref.encode(msg)
            assert sender_fast.encode(msg) == frame, sp.name  # byte-identical encoding
            a, b = ref.decode_datagram(frame), fast.decode_datagram(frame)
            assert len(a) == len(b) == 1, sp.name
            va, vb = dict(vars(a[0])), dict(vars(b[0]))
            assert type(a[0]) is type(b[0])
            assert vars(va.pop("_header")) == vars(vb.pop("_header"))
            assert va == vb, sp.name
            assert b[0].get_type() == sp.name and b[0].get_srcSystem() == 1 and b[0].to_dict() == a[0].to_dict()
            assert message_fields(b[0]) == {f: getattr(a[0], f) for f in a[0].get_fieldnames()}
            assert message_record(b[0], 42) == {"t_us": 42, **message_fields(b[0])}
            if sp.args is not None:  # the setpoint hot path: constructor args -> the same bytes
                args = [getattr(msg, f) for f in sp.cls.fieldnames]
                assert MavCodec(1, 1).encode_args(sp.cls, *args) == MavCodec(1, 1, lean=False).encode(msg), sp.name
    # a longer payload than the message (newer dialect) is cut, a MAVLink 1 frame is read, as pymavlink does
    m = mavlink.MAVLink_attitude_quaternion_message(5, 1, 0, 0, 0, 0.1, 0.2, 0.3, [1, 2, 3, 4])
    v1 = bytes(m.pack(mavlink.MAVLink(None, 1, 1), force_mavlink1=True))
    (x,), (y,) = ref.decode_datagram(v1), fast.decode_datagram(v1)
    assert x.to_dict() == y.to_dict() and x.get_header().mlen == y.get_header().mlen


def test_lean_codec_drops_bad_crc_truncated_and_junk() -> None:
    from flightsvc.link.codec import LEAN

    tx = MavCodec(1, 1)
    good = tx.encode(mavlink.MAVLink_local_position_ned_message(100, 1.0, -2.0, -3.0, 0.1, 0.2, 0.3))
    assert good[7] in LEAN
    hb = tx.encode(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
    for lean in (True, False):
        rx = MavCodec(lean=lean)
        bad = bytearray(good)
        bad[12] ^= 0x40  # payload bit flip -> CRC mismatch
        assert rx.decode_datagram(bytes(bad)) == []
        assert rx.decode_datagram(good[:-1]) == []  # truncated at the end of the datagram
        assert rx.rx_errors >= 2
        # junk, a corrupted frame and a truncated one around good frames: only the good ones survive
        got = rx.decode_datagram(b"\x00\x01junk" + bytes(bad) + good + b"\xfe\x03" + hb + good[:20])
        assert [m.get_type() for m in got] == ["LOCAL_POSITION_NED", "HEARTBEAT"]
        assert got[0].z == -3.0 and got[0].time_boot_ms == 100
        # a serial stream: the truncated tail is completed by the next read
        sd = StreamDecoder(rx)
        assert sd.feed(good[:15]) == []
        (m,) = sd.feed(good[15:])
        assert m.x == 1.0


def test_priority_decoding_defers_other_messages_but_loses_none() -> None:
    """The lockstep fast path: the hot ids first, the rest after, each exactly as a plain decode gives it;
    a deferred frame with a bad CRC is still dropped."""
    tx = MavCodec(1, 1)
    frames = [tx.encode(mavlink.MAVLink_attitude_message(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)),
              tx.encode(mavlink.MAVLink_local_position_ned_message(10, 1.0, -2.0, -3.0, 0.1, 0.2, 0.3)),
              tx.encode(mavlink.MAVLink_highres_imu_message(10_000, *([0.5] * 13), 0, 0)),
              tx.encode(mavlink.MAVLink_system_time_message(0, 10))]
    bad = bytearray(frames[2])
    bad[15] ^= 0x01
    for data, n_cold in ((b"".join(frames), 2), (frames[0] + frames[1] + bytes(bad) + frames[3], 1)):
        rx = MavCodec()
        plain = MavCodec().decode_datagram(data)
        hot = frozenset((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME))
        first, rest = rx.scan_lazy(data, hot)
        assert [m.get_type() for m in first] == ["LOCAL_POSITION_NED", "SYSTEM_TIME"]
        later = rest()
        assert len(later) == n_cold
        got = {m.get_type(): m.to_dict() for m in first + later}
        assert got == {m.get_type(): m.to_dict() for m in plain}


def test_lazy_messages_read_like_the_decoded_ones_and_log_the_same_record() -> None:
    """The lockstep path's LazyMessage: for every lean message type, its attributes, stamp, log record and
    decoded object equal a plain decode of the same frame; a bad CRC is dropped, a short payload zero-extended,
    a full-decode id and a MAVLink 1 frame come back as pymavlink objects."""
    import numpy as np
    import orjson

    from flightsvc.link.codec import LEAN, LazyMessage, lazy_record, message_record
    from flightsvc.vehicle_messages import message_time_us

    rng = np.random.default_rng(7)
    tx = MavCodec(3, 1)
    for sp in LEAN.values():
        for k in range(2):
            msg = _random_message(sp.cls, rng)
            if k == 1:  # all zero: the payload shrinks to one byte (zero-extended on receive)
                lengths = dict(zip(sp.cls.ordered_fieldnames, sp.cls.array_lengths))
                msg = sp.cls(*[[0] * lengths[f] if lengths[f] else 0 for f in sp.cls.fieldnames])
            frame = tx.encode(msg)
            (plain,) = MavCodec().decode_datagram(frame)
            rx = MavCodec()
            first, rest = rx.scan_lazy(frame, frozenset())
            assert first == []
            (lazy,) = rest()
            assert type(lazy) is LazyMessage and rx.rx_messages == 1
            assert lazy.get_type() == lazy._type == sp.name and lazy.get_srcSystem() == 3
            assert lazy.get_msgId() == sp.msgid and lazy.get_msgbuf() == bytes(plain.get_msgbuf())
            assert lazy.stamp_us() == message_time_us(plain), sp.name
            assert orjson.dumps(lazy_record(lazy, 9)) == orjson.dumps(message_record(plain, 9)), sp.name
            for f in sp.cls.fieldnames:  # attribute reads decode once, then agree with pymavlink
                a, b = getattr(lazy, f), getattr(plain, f)
                assert orjson.dumps(a) == orjson.dumps(b), (sp.name, f)
            d = lazy.decoded()
            assert type(d) is type(plain) and d.to_dict() == plain.to_dict() and lazy.decoded() is d
            assert lazy.get_seq() == plain.get_seq()  # anything else pymavlink has: through the object
    hb = tx.encode(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
    lp = tx.encode(mavlink.MAVLink_local_position_ned_message(100, 1.0, -2.0, -3.0, 0.1, 0.2, 0.3))
    bad = bytearray(lp)
    bad[12] ^= 0x40
    v1 = bytes(mavlink.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0, 0, 0).pack(mavlink.MAVLink(None, 1, 1),
                                                                                 force_mavlink1=True))
    data = hb + bytes(bad) + lp + v1
    rx = MavCodec()
    got, later = rx.scan_lazy(data, frozenset((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,)),
                              full=frozenset((mavlink.MAVLINK_MSG_ID_HEARTBEAT,)))
    rest = later()
    assert [type(m).__name__ for m in rest] == ["MAVLink_heartbeat_message", "MAVLink_attitude_message"]
    assert [m.get_type() for m in got] == ["LOCAL_POSITION_NED"] and rx.rx_errors == 1  # the flipped bit
    assert got[0].z == -3.0 and got[0].stamp_us() == 100_000


def test_udp_drain_handles_the_following_datagrams_in_the_same_callback() -> None:
    """The lockstep drain: datagrams that are already there (or come within the spin) are handled inside
    the first one's callback, in order; the loop gets control back when none comes."""
    import socket

    async def main() -> None:
        got: list[tuple[int, int]] = []  # (time_boot_ms, datagrams drained so far)
        link = await open_link("udp://127.0.0.1:0")
        try:
            arrived = asyncio.Event()

            def receive(m: object) -> None:
                got.append((m.time_boot_ms, link.drained))  # type: ignore[attr-defined]
                if len(got) in (5, 6):
                    arrived.set()

            link.set_receiver(receive)
            link.drain_max, link.drain_spin_s = 8, 0.002
            port = link.local_address[1]
            tx = MavCodec(1, 1)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # one sender: the link's peer
                for k in range(5):
                    s.sendto(tx.encode(mavlink.MAVLink_system_time_message(0, k)), ("127.0.0.1", port))
                await asyncio.wait_for(arrived.wait(), 2.0)
                assert [t for t, _ in got] == [0, 1, 2, 3, 4]
                assert link.drained == 4  # one wake-up of the loop, four read by the drain
                link.drain_max = 0  # off: the next datagram is the loop's again
                arrived.clear()
                s.sendto(tx.encode(mavlink.MAVLink_system_time_message(0, 9)), ("127.0.0.1", port))
                await asyncio.wait_for(arrived.wait(), 2.0)
            assert got[-1] == (9, 4)
        finally:
            await link.close()

    asyncio.run(main())


def test_lockstep_scanner_finds_the_same_messages_and_errors_as_the_plain_decoder() -> None:
    """scan_lazy (one compiled pass: frames, CRCs) against decode_datagram on datagrams of random frames
    (MAVLink 2 and 1, lean and char[] messages, PX4's EVENT) with junk, bit flips, unknown ids (a known frame's
    id changed, and whole frames of ids the dialect lacks), false headers with long lengths and a truncated
    tail: the same messages, the same errors and the same unknown counts."""
    import numpy as np

    from flightsvc.link.codec import LazyMessage

    rng = np.random.default_rng(11)
    tx = MavCodec(1, 1)
    mav1 = mavlink.MAVLink(None, 1, 1)
    pool = [mavlink.MAVLink_attitude_message(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0),
            mavlink.MAVLink_local_position_ned_message(10, 1.0, -2.0, -3.0, 0.1, 0.2, 0.3),
            mavlink.MAVLink_system_time_message(0, 10),
            mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
            mavlink.MAVLink_statustext_message(4, b"hello"),
            mavlink.MAVLink_highres_imu_message(10_000, *([0.5] * 13), 0, 0),
            mavlink.MAVLink_event_message(0, 0, 7, 99, 3, 0x66, [0xFD, 0xFF] * 20)]
    first = frozenset((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
                       mavlink.MAVLINK_MSG_ID_HEARTBEAT))
    full = frozenset((mavlink.MAVLINK_MSG_ID_HEARTBEAT,))
    unknown = 0
    for trial in range(400):
        parts = []
        for _ in range(int(rng.integers(1, 8))):
            m = pool[int(rng.integers(len(pool)))]
            v1 = rng.random() < 0.15 and type(m).id < 256
            f = bytearray(bytes(m.pack(mav1, force_mavlink1=True)) if v1 else tx.encode(m))
            r = rng.random()
            if r < 0.1:
                f[int(rng.integers(1, len(f)))] ^= 1 << int(rng.integers(8))  # a flipped bit
            elif r < 0.15 and f[0] == 0xFD:
                f[7] = 0xFF  # an unknown message id
            elif r < 0.2:
                parts.append(bytes(rng.integers(0, 256, int(rng.integers(1, 6)), dtype=np.uint8)))  # junk
            elif r < 0.25:  # a false header: a marker and a long length
                parts.append(bytes((int(rng.choice([0xFD, 0xFE])), int(rng.integers(100, 256)))))
            elif r < 0.35:  # a whole frame of an id the dialect lacks (0xEE00 + k)
                body = bytes(rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8))
                parts.append(bytes((0xFD, len(body), 0, 0, 0, 9, 9, int(rng.integers(0, 256)), 0xEE, 0)) + body
                             + b"\x00\x00")
            parts.append(bytes(f))
        data = b"".join(parts)
        if trial % 5 == 0:
            data = data[:-int(rng.integers(1, 10))]  # truncated at the end
        ref, fast = MavCodec(), MavCodec()
        plain = ref.decode_datagram(data)
        a, later = fast.scan_lazy(data, first, full)
        b = later()
        want = [m for m in plain if m.get_msgId() in first] + [m for m in plain if m.get_msgId() not in first]
        got = [m.decoded() if type(m) is LazyMessage else m for m in a + b]
        assert [m.to_dict() for m in got] == [m.to_dict() for m in want], trial
        assert all(type(m) is not LazyMessage for m in a + b if m.get_msgId() in full)
        assert (fast.rx_errors, fast.rx_unknown, fast.rx_messages) == (ref.rx_errors, ref.rx_unknown,
                                                                        ref.rx_messages), trial
        unknown += ref.rx_unknown
    assert unknown > 100
    # more frames in one datagram than the scanner's table holds: it grows, nothing is dropped
    many = b"".join(tx.encode(mavlink.MAVLink_system_time_message(0, k)) for k in range(200))
    rx = MavCodec()
    _, later = rx.scan_lazy(many, frozenset())
    assert [m.stamp_us() for m in later()] == [k * 1000 for k in range(200)] and rx.rx_errors == 0
