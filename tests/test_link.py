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
