"""The shared MAVLink wire (firmware_profiles.mavlink_wire): PX4's dialect against real PX4 v1.17 traffic, and
the resynchronization rules of every decoder (service plain, compiled scanner, serial stream, simplant's
parse_datagram) against pymavlink's own parser on fuzzed packed datagrams."""

from __future__ import annotations

import io
from collections import Counter

import numpy as np
import pytest

from firmware_profiles.mavlink_wire import KNOWN_IDS, dialect, px4_custom_mode, px4_mode_name, px4_mode_parts
from flightsvc.link.codec import LazyMessage, MavCodec, StreamDecoder, message_record
from flightsvc.telemetry.mcap_log import McapLogWriter
from flightsvc.telemetry.reader import iter_messages
from flightsvc.telemetry.recorder import TelemetryRecorder
from simplant.autopilot import commander
from simplant.server.codec import RxStats, parse_datagram
from tests.px4_capture import PX4_PORT, captures, datagrams

# Captured from PX4 v1.17: CURRENT_MODE (436) then HEARTBEAT in one datagram.  CURRENT_MODE's payload holds a
# 0xFD whose length byte (0x85) runs past the end of the datagram.
CURRENT_MODE_THEN_HEARTBEAT = bytes.fromhex(
    "fd0800000e0101b401000000040300000403fd85fd0900000f010100000000000403020c9d0403c184")

PX4_ADDED = ("LINK_NODE_STATUS", "TIME_ESTIMATE_TO_TARGET", "EVENT", "CURRENT_EVENT_SEQUENCE")


def _service_all(data: bytes) -> tuple[list[str], MavCodec, MavCodec]:
    """Names from the plain decoder, and both codecs (plain, scanner) for their counters; asserts that the
    scanner finds the same."""
    plain, fast = MavCodec(), MavCodec()
    a = [m.get_type() for m in plain.decode_datagram(data)]
    first, later = fast.scan_lazy(data, frozenset())
    assert not first and [m.get_type() for m in later()] == a
    assert (plain.rx_errors, plain.rx_unknown) == (fast.rx_errors, fast.rx_unknown)
    return a, plain, fast


def test_captured_current_mode_then_heartbeat_decodes_on_both_sides() -> None:
    names, plain, _ = _service_all(CURRENT_MODE_THEN_HEARTBEAT)
    assert names == ["CURRENT_MODE", "HEARTBEAT"] and plain.rx_errors == 0 and plain.rx_unknown == 0
    st = RxStats()
    got = parse_datagram(CURRENT_MODE_THEN_HEARTBEAT, st)
    assert [m.name for m in got] == ["CURRENT_MODE", "HEARTBEAT"] and st.dropped == 0 and st.unknown_id == 0
    hb = got[1].f
    assert hb.autopilot == dialect.MAV_AUTOPILOT_PX4 and px4_mode_name(hb.custom_mode) == "AUTO_LOITER"
    assert got[0].f.custom_mode == hb.custom_mode  # CURRENT_MODE reports the same mode
    # a serial stream of the same bytes, split anywhere
    for cut in range(1, len(CURRENT_MODE_THEN_HEARTBEAT)):
        dec = StreamDecoder(MavCodec())
        out = dec.feed(CURRENT_MODE_THEN_HEARTBEAT[:cut]) + dec.feed(CURRENT_MODE_THEN_HEARTBEAT[cut:])
        assert [m.get_type() for m in out] == ["CURRENT_MODE", "HEARTBEAT"], cut


def test_an_unknown_frame_with_a_false_header_inside_costs_nothing_after_it() -> None:
    """The same datagram with CURRENT_MODE's id made unknown (as pymavlink's common dialect saw it): counted
    as unknown, never as an error, skipped whole (a marker follows it and no valid frame starts inside), and
    the HEARTBEAT after it is still found."""
    data = bytearray(CURRENT_MODE_THEN_HEARTBEAT)
    data[7:10] = (0xEE, 0xEE, 0x00)  # id 61166: not in the dialect
    assert 0xEEEE not in KNOWN_IDS
    names, plain, _ = _service_all(bytes(data))
    assert names == ["HEARTBEAT"] and plain.rx_unknown == 1 and plain.rx_errors == 0
    st = RxStats()
    assert [m.name for m in parse_datagram(bytes(data), st)] == ["HEARTBEAT"]
    assert st.unknown_id == 1 and st.dropped == 0


@pytest.mark.skipif(not captures(), reason="PX4 captures not available")
def test_every_frame_of_the_px4_captures_decodes_on_both_sides() -> None:
    """Both captures (PX4 -> service and service -> PX4): every datagram is one CRC-valid frame of the
    dialect, on the service's plain decoder, its compiled scanner and simplant's parser: zero unknown ids,
    zero errors; the messages pymavlink's common dialect lacked are there by the hundred."""
    for path in captures():
        plain, fast, st = MavCodec(), MavCodec(), RxStats()
        names: Counter[str] = Counter()
        n = 0
        for _t, _src, _dst, data in datagrams(path):
            n += 1
            got = plain.decode_datagram(data)
            first, later = fast.scan_lazy(data, frozenset())
            rx = parse_datagram(data, st)
            assert len(got) == 1 and len(later()) == 1 and not first and len(rx) == 1, (path.name, data.hex())
            assert got[0].get_type() == rx[0].name
            names[rx[0].name] += 1
        assert n > 20_000 and plain.rx_messages == fast.rx_messages == st.frames_ok == n, path.name
        assert (plain.rx_errors, plain.rx_unknown, fast.rx_errors, fast.rx_unknown) == (0, 0, 0, 0), path.name
        assert st.dropped == 0 and st.unknown_id == 0 and st.junk_bytes == 0, path.name
        for name in (*PX4_ADDED, "CURRENT_MODE", "GNSS_INTEGRITY"):
            assert names[name] >= 17, (path.name, name, names[name])


@pytest.mark.skipif(not captures(), reason="PX4 captures not available")
def test_px4_event_and_current_mode_frames_become_log_records() -> None:
    """EVENT / CURRENT_MODE / CURRENT_EVENT_SEQUENCE frames from the capture, through the service codec (the
    lockstep scanner's LazyMessage and the plain decoder) into ``/mavlink/<NAME>`` log records, written to
    an MCAP file and read back with their fields."""
    path = next(p for p in captures() if p.name.startswith("offboard_helix"))
    wanted = {"EVENT", "CURRENT_MODE", "CURRENT_EVENT_SEQUENCE"}
    codec = MavCodec()
    batch: list[tuple[object, int]] = []
    for _t, src, _dst, data in datagrams(path):
        if src != PX4_PORT:
            continue
        _, later = codec.scan_lazy(data, frozenset())
        for m in later():
            if m.get_type() in wanted:
                batch.append((m, 1000 * len(batch)))
    kinds = Counter(m.get_type() for m, _ in batch)
    assert kinds["EVENT"] >= 40 and kinds["CURRENT_MODE"] >= 40 and kinds["CURRENT_EVENT_SEQUENCE"] >= 20
    assert all(type(m) is LazyMessage for m, _ in batch)
    records = TelemetryRecorder().records(batch)
    for (m, t), (topic, t_rec, rec) in zip(batch, records, strict=True):
        assert topic == "/mavlink/" + m.get_type() and t_rec == t
        assert rec == message_record(m.decoded(), t)  # the lazy record is the plain decoder's record
    ev = next(r for tp, _, r in records if tp == "/mavlink/EVENT")
    assert len(ev["arguments"]) == 40 and ev["event_time_boot_ms"] > 0 and ev["id"] > 0
    cm = [r for tp, _, r in records if tp == "/mavlink/CURRENT_MODE"]
    assert {px4_mode_name(r["custom_mode"]) for r in cm} >= {"AUTO_LOITER", "OFFBOARD"}  # the flight's modes
    buf = io.BytesIO()
    with McapLogWriter(buf) as w:
        w.write_many(records)
    back = [(topic, payload) for topic, _seq, _t, payload in iter_messages(buf.getvalue())]
    assert [tp for tp, _ in back] == [tp for tp, _, _ in records]
    assert back[0][1] == records[0][2] and any(p == ev for tp, p in back if tp == "/mavlink/EVENT")


# ---------------------------------------------------------------------------------------------- fuzzing
_V2_POOL = [
    dialect.MAVLink_attitude_message(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0),
    dialect.MAVLink_local_position_ned_message(10, 1.0, -2.0, -3.0, 0.1, 0.2, 0.3),
    dialect.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
    dialect.MAVLink_statustext_message(4, b"hello \xfd\xfe", 7, 0),
    dialect.MAVLink_highres_imu_message(10_000, *([0.5] * 13), 0, 0),
    dialect.MAVLink_event_message(0, 0, 1234567, 99, 7, 0x66, list(range(0xD8, 0x100))),  # 0xFD, 0xFE inside
    dialect.MAVLink_current_mode_message(0, px4_custom_mode(4, 3), px4_custom_mode(4, 3)),
    dialect.MAVLink_command_ack_message(400, 0, 0, 0, 1, 1),
    dialect.MAVLink_system_time_message(0, 1_000_000),
]
_V1_POOL = [m for m in _V2_POOL if type(m).id in (0, 2, 30, 32)]  # no extension fields: their exact v1 length
_UNKNOWN_V2 = sorted(set(range(300, 2000)) - KNOWN_IDS)
_UNKNOWN_V1 = sorted(set(range(256)) - KNOWN_IDS)


def _fuzz_datagram(rng: np.random.Generator, tx: MavCodec, mav1: dialect.MAVLink, *, junk: bool
                   ) -> tuple[bytes, list[tuple[int, int, int]], int]:
    """A datagram of valid frames (MAVLink 2 and 1, known and unknown ids) laid end to end, with junk and
    false headers (a marker and a long length) between them when ``junk``; returns it, the planted known
    frames as (msgid, sysid, seq) in order, and the number of planted unknown frames."""
    parts: list[bytes] = []
    planted: list[tuple[int, int, int]] = []
    unknown = 0
    for _ in range(int(rng.integers(1, 10))):
        r = rng.random()
        if r < 0.2:  # a frame of an id the dialect lacks: right structure, payload and CRC arbitrary
            v2 = rng.random() < 0.8
            body = bytes(rng.integers(0, 256, int(rng.integers(1, 60)), dtype=np.uint8))
            if v2:
                mid = int(rng.choice(_UNKNOWN_V2))
                f = bytes((0xFD, len(body), 0, 0, 0, 9, 9, mid & 0xFF, mid >> 8, 0)) + body
            else:
                f = bytes((0xFE, len(body), 0, 9, 9, int(rng.choice(_UNKNOWN_V1)))) + body
            parts.append(f + bytes(rng.integers(0, 256, 2, dtype=np.uint8)))
            unknown += 1
        elif r < 0.35 and _V1_POOL:
            m = _V1_POOL[int(rng.integers(len(_V1_POOL)))]
            f = bytes(m.pack(mav1, force_mavlink1=True))
            mav1.seq = (mav1.seq + 1) % 256  # (MAVLink.send moves it on, pack does not)
            planted.append((type(m).id, 2, f[2]))
            parts.append(f)
        else:
            m = _V2_POOL[int(rng.integers(len(_V2_POOL)))]
            f = tx.encode(m)
            planted.append((type(m).id, 1, f[4]))
            parts.append(f)
        if junk and rng.random() < 0.6:
            j = bytearray(rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8))
            for _ in range(int(rng.integers(0, 3))):  # false headers: a marker, a long length
                k = int(rng.integers(len(j)))
                j[k:k + 2] = bytes((int(rng.choice([0xFD, 0xFE])), int(rng.integers(100, 256))))
            parts.append(bytes(j))
    return b"".join(parts), planted, unknown


def _pymavlink_frames(data: bytes) -> list[tuple[int, int, int]]:
    """What pymavlink's own parser (robust parsing, the same dialect) finds in one datagram."""
    mav = dialect.MAVLink(None)
    mav.robust_parsing = True
    out = []
    for m in mav.parse_buffer(data) or []:
        if m.get_type() == "BAD_DATA" or m.get_type().startswith("UNKNOWN"):
            continue
        h = m.get_header()
        out.append((m.get_msgId(), h.srcSystem, h.seq))
    return out


def _is_subsequence(small: list, big: list) -> bool:
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


def test_fuzzed_datagrams_every_decoder_finds_every_planted_frame_and_what_pymavlink_finds() -> None:
    """3000 seeded datagrams of valid frames (known and unknown ids, MAVLink 2 and 1), half of them with junk
    and false headers with long lengths between the frames: every decoder (service plain, compiled scanner,
    serial stream, simplant) finds exactly the planted known frames, in order; every frame pymavlink's parser
    finds, ours find too, in order.  Ours find more where pymavlink swallows bytes: after a false header
    pymavlink waits for the length it announces and drops all of it (the valid frames inside with it), and
    after an unknown id it trusts the length.  Packed without junk, each unknown frame is counted once as
    unknown and nothing as an error; with a truncated tail only the frames before the cut are found."""
    rng = np.random.default_rng(2026)
    tx = MavCodec(1, 1)
    mav1 = dialect.MAVLink(None, 2, 1)
    more_than_pymavlink = 0
    for trial in range(3000):
        junk = trial % 2 == 1
        data, planted, unknown = _fuzz_datagram(rng, tx, mav1, junk=junk)
        plain, fast, st = MavCodec(), MavCodec(), RxStats()
        ours = [(m.get_msgId(), m.get_srcSystem(), m.get_seq()) for m in plain.decode_datagram(data)]
        first, later = fast.scan_lazy(data, frozenset())
        assert not first
        scanned = [(m.get_msgId(), m.get_srcSystem(), m.get_header().seq) for m in later()]
        vehicle = [(m.msgid, m.sysid, m.seq) for m in parse_datagram(data, st)]
        dec = StreamDecoder(MavCodec())
        cuts = sorted(int(c) for c in rng.integers(0, len(data) + 1, 3))
        stream = []
        for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True):
            stream += dec.feed(data[a:b])
        stream += dec.feed(bytes(300))  # what follows on the wire: pending false headers complete and fail
        streamed = [(m.get_msgId(), m.get_srcSystem(), m.get_seq()) for m in stream]
        assert ours == scanned == vehicle == streamed == planted, trial
        assert (plain.rx_errors, plain.rx_unknown) == (fast.rx_errors, fast.rx_unknown), trial
        reference = _pymavlink_frames(data)
        assert _is_subsequence(reference, ours), trial
        more_than_pymavlink += len(ours) > len(reference)
        if not junk:
            assert plain.rx_unknown == fast.rx_unknown == st.unknown_id == unknown, trial
            assert plain.rx_errors == fast.rx_errors == st.dropped == 0, trial
            # a truncated tail: the frames that end before the cut, nothing else
            cut = int(rng.integers(1, len(data)))
            ends = [data.find(bytes(m.get_msgbuf())) + len(m.get_msgbuf()) for m in MavCodec().decode_datagram(data)]
            want = [p for p, e in zip(planted, ends, strict=True) if e <= cut]
            cut_codec = MavCodec()
            got = [(m.get_msgId(), m.get_srcSystem(), m.get_seq()) for m in cut_codec.decode_datagram(data[:cut])]
            assert got == want, trial
            assert [(m.msgid, m.sysid, m.seq) for m in parse_datagram(data[:cut], RxStats())] == want, trial
    assert more_than_pymavlink > 100  # the false headers really cost pymavlink frames


def test_simplant_parser_mavlink1_then_mavlink2_in_one_datagram() -> None:
    """A MAVLink 1 frame before a MAVLink 2 frame in one datagram (the general scan): both decode."""
    v1 = bytes(dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(dialect.MAVLink(None, 9, 9),
                                                                         force_mavlink1=True))
    v2 = MavCodec(1, 1).encode(dialect.MAVLink_system_time_message(0, 5))
    st = RxStats()
    assert [(m.name, m.v2) for m in parse_datagram(v1 + v2, st)] == [("HEARTBEAT", False), ("SYSTEM_TIME", True)]
    assert st.dropped == 0


def test_px4_mode_encoding_is_one_table_for_both_sides() -> None:
    """The service's and the vehicle's mode helpers are the wire module's: same numbers, same names."""
    from flightsvc import vehicle

    assert vehicle.px4_custom_mode is px4_custom_mode and vehicle.px4_mode_parts is px4_mode_parts
    assert commander.custom_mode(4, 3) == px4_custom_mode(4, 3) == 0x03040000  # AUTO_LOITER as PX4 sends it
    assert px4_mode_parts(0x03040000) == (4, 3)
    assert (vehicle.PX4_MAIN_OFFBOARD, vehicle.PX4_AUTO_LOITER) == (commander.MAIN_OFFBOARD,
                                                                    commander.AUTO_LOITER[1]) == (6, 3)
    for main, sub in ((6, 0), (4, 2), (4, 6), (3, 1), (7, 0)):
        assert commander.mode_name(main, sub) == px4_mode_name(px4_custom_mode(main, sub))
    assert px4_mode_name(px4_custom_mode(3, 1)) == "POSCTL_ORBIT" and px4_mode_name(None) == "UNKNOWN"


def test_the_committed_generated_module_is_what_mavgen_makes_of_the_xml(tmp_path) -> None:
    """_px4_extra.py is mavgen's output for px4_extra.xml, unedited (regenerated here and compared)."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    src = Path(dialect.__file__).parent
    shutil.copy(src / "px4_extra.xml", tmp_path / "px4_extra.xml")
    subprocess.run([sys.executable, "-m", "pymavlink.tools.mavgen", "--lang=Python3", "--wire-protocol=2.0",
                    "--output=_px4_extra.py", "px4_extra.xml"], cwd=tmp_path, check=True, capture_output=True)
    assert (tmp_path / "_px4_extra.py").read_text() == (src / "_px4_extra.py").read_text()
