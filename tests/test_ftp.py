"""MAVLink FTP of simplant (``simplant/server/ftp.py``) driven by pymavlink-level client code over the
in-process vehicle: directory listing, the packed parameter file (its values equal the PARAM_VALUE ones,
read with MAVProxy's own decoder when it is installed), sessions and PX4's error codes; and the SYS_STATUS
geofence bits."""

from __future__ import annotations

import struct

import pytest
from pymavlink.dialects.v20 import development as pm

from simplant.server import ServeConfig, build
from simplant.server import ftp as F
from simplant.server.memory import PEER, MemoryEndpoint

HDR = struct.Struct("<HBBBBBBI")


class Client:
    """A ground station's FTP requests (sysid 255) into the real server, replies decoded by pymavlink."""

    def __init__(self, profile: str = "px4_sih_quadx") -> None:
        self.out: list[bytes] = []
        self.server, _ = build(ServeConfig(profile=profile, clock="lockstep"), endpoint=MemoryEndpoint(self.out.append))
        self.mav = pm.MAVLink(None, srcSystem=255, srcComponent=190)
        self.seq = 0

    def send(self, msg) -> list:
        self.out.clear()
        self.server.receive_datagram(bytes(msg.pack(self.mav)), PEER)
        self.server.pump()
        self.server.ep.flush()
        parser = pm.MAVLink(None)
        parser.robust_parsing = True
        got = []
        for d in self.out:
            got += parser.parse_buffer(d) or []
        return got

    def ftp(self, opcode: int, data: bytes = b"", offset: int = 0, session: int = 0, size: int | None = None,
            target: int = 1) -> list[tuple]:
        """One request; the FTP replies as (seq, session, opcode, size, req_opcode, burst_complete, offset, data)."""
        self.seq += 1
        payload = HDR.pack(self.seq, session, opcode, len(data) if size is None else size, 0, 0, 0, offset) + data
        payload += b"\0" * (251 - len(payload))
        msgs = self.send(pm.MAVLink_file_transfer_protocol_message(0, target, 0, list(payload)))
        out = []
        for m in msgs:
            if m.get_type() == "FILE_TRANSFER_PROTOCOL":
                raw = bytes(m.payload)
                h = HDR.unpack_from(raw)
                assert m.target_system == 255
                out.append((h[0], h[1], h[2], h[3], h[4], h[5], h[7], raw[12 : 12 + h[3]]))
        return out


def _nak(rep: tuple) -> int:
    assert rep[2] == F.OP_NAK and rep[3] >= 1
    return rep[7][0]


def test_list_directories_as_px4() -> None:
    c = Client()
    (r,) = c.ftp(F.OP_LIST_DIRECTORY, b"/")
    assert r[2] == F.OP_ACK and r[4] == F.OP_LIST_DIRECTORY and r[0] == c.seq + 1
    assert r[7].split(b"\0")[:-1] == [b"D@PARAM", b"Detc"]
    (r,) = c.ftp(F.OP_LIST_DIRECTORY, b"/@PARAM")
    name, size = r[7].rstrip(b"\0").split(b"\t")
    assert name == b"Fparam.pck" and int(size) == len(F.pack_params(c.server.core.params))
    (r,) = c.ftp(F.OP_LIST_DIRECTORY, b"/", offset=2)  # past the last entry
    assert _nak(r) == F.ERR_EOF
    (r,) = c.ftp(F.OP_LIST_DIRECTORY, b"/no/such/dir")
    assert _nak(r) == F.ERR_FILE_NOT_FOUND


def _fetch_param_file(c: Client, burst: bool) -> bytes:
    (r,) = c.ftp(F.OP_OPEN_FILE_RO, b"@PARAM/param.pck?withdefaults=1")
    assert r[2] == F.OP_ACK and r[3] == 4
    total = struct.unpack("<I", r[7])[0]
    buf = bytearray(total)
    if burst:
        reps = c.ftp(F.OP_BURST_READ_FILE, size=80)  # MAVProxy's burst read, in 80-byte chunks
        assert all(x[4] == F.OP_BURST_READ_FILE for x in reps)
        acks = [x for x in reps if x[2] == F.OP_ACK]
        assert [x[5] for x in acks] == [0] * (len(acks) - 1) + [1]  # the last chunk closes the burst
        assert all(len(x[7]) == 80 for x in acks[:-1])
        for x in acks:
            buf[x[6] : x[6] + len(x[7])] = x[7]
    else:
        off = 0
        while True:
            (r,) = c.ftp(F.OP_READ_FILE, offset=off, size=239)
            if r[2] == F.OP_NAK:
                assert _nak(r) == F.ERR_EOF and off == total
                break
            buf[off : off + len(r[7])] = r[7]
            off += len(r[7])
    (r,) = c.ftp(F.OP_TERMINATE_SESSION)
    assert r[2] == F.OP_ACK
    return bytes(buf)


def _decode_pck(data: bytes) -> dict[str, float]:
    """The packed file decoded by MAVProxy's own decoder if installed, else by the same format read here."""
    try:
        from MAVProxy.modules.lib import param_ftp
    except ImportError:
        param_ftp = None
    if param_ftp is not None:
        pdata = param_ftp.ftp_param_decode(data)
        assert pdata is not None
        return {n.decode(): v for n, v, _ in pdata.params}
    magic, n, total = struct.unpack_from("<HHH", data)
    assert magic == F.PARAM_PCK_MAGIC and n == total
    out, i, last = {}, 6, b""
    while i < len(data):
        t, nl = data[i], data[i + 1]
        ln, common = (nl >> 4) + 1, nl & 15
        name = last[:common] + data[i + 2 : i + 2 + ln]
        v = struct.unpack_from("<i" if t == 3 else "<f", data, i + 2 + ln)[0]
        out[name.decode()] = v
        last, i = name, i + 2 + ln + 4
    assert len(out) == total
    return out


@pytest.mark.parametrize("burst", [False, True])
def test_param_file_equals_param_values(burst: bool) -> None:
    c = Client()
    c.server.core.params.set("MPC_XY_CRUISE", 3.25)  # a changed value is in the file too
    params = _decode_pck(_fetch_param_file(c, burst))
    msgs = c.send(pm.MAVLink_param_request_list_message(1, 1))
    values = {}
    for m in msgs:
        if m.get_type() == "PARAM_VALUE":
            v = m.param_value
            if m.param_type == pm.MAV_PARAM_TYPE_INT32:  # bytewise, as PX4
                v = struct.unpack("<i", struct.pack("<f", v))[0]
            values[m.param_id] = (v, m.param_index)
    assert len(values) == len(params) == len(c.server.core.params) >= 60
    assert list(params) == sorted(values, key=lambda n: values[n][1])  # the PARAM_VALUE index order
    for name, v in params.items():
        assert v == pytest.approx(values[name][0], rel=0, abs=0), name  # float32 / int32, bit for bit
    assert params["MPC_XY_CRUISE"] == pytest.approx(3.25)


def test_sessions_and_error_codes() -> None:
    c = Client()
    (r,) = c.ftp(F.OP_READ_FILE, offset=0)
    assert _nak(r) == F.ERR_INVALID_SESSION  # nothing open
    (r,) = c.ftp(F.OP_OPEN_FILE_RO, b"/no_such_file")
    assert _nak(r) == F.ERR_FILE_NOT_FOUND and r[4] == F.OP_OPEN_FILE_RO
    (r,) = c.ftp(F.OP_OPEN_FILE_RO, b"@PARAM/param.pck")
    assert r[2] == F.OP_ACK and r[1] == 0
    (r,) = c.ftp(F.OP_OPEN_FILE_RO, b"@PARAM/param.pck")
    assert _nak(r) == F.ERR_FAIL  # that session is open
    for s in range(1, F.MAX_SESSIONS):  # the client's session ids (MAVProxy picks its own)
        (r,) = c.ftp(F.OP_OPEN_FILE_RO, b"@PARAM/param.pck", session=s)
        assert r[2] == F.OP_ACK and r[1] == s
    (r,) = c.ftp(F.OP_OPEN_FILE_RO, b"@PARAM/param.pck", session=F.MAX_SESSIONS)
    assert _nak(r) == F.ERR_NO_SESSIONS_AVAILABLE
    (r,) = c.ftp(F.OP_TERMINATE_SESSION, session=3)
    assert r[2] == F.OP_ACK
    (r,) = c.ftp(F.OP_READ_FILE, offset=10**6)
    assert _nak(r) == F.ERR_EOF
    (r,) = c.ftp(F.OP_READ_FILE, offset=0, session=3)
    assert _nak(r) == F.ERR_INVALID_SESSION
    (r,) = c.ftp(F.OP_TERMINATE_SESSION, session=3)
    assert _nak(r) == F.ERR_INVALID_SESSION
    (r,) = c.ftp(F.OP_RESET_SESSIONS)
    assert r[2] == F.OP_ACK
    (r,) = c.ftp(F.OP_READ_FILE, offset=0)
    assert _nak(r) == F.ERR_INVALID_SESSION  # reset closed it
    (r,) = c.ftp(F.OP_CREATE_FILE, b"/etc/x")
    assert _nak(r) == F.ERR_FILE_PROTECTED
    (r,) = c.ftp(99)
    assert _nak(r) == F.ERR_UNKNOWN_COMMAND
    (r,) = c.ftp(F.OP_LIST_DIRECTORY, b"/", size=240)
    assert _nak(r) == F.ERR_INVALID_DATA_SIZE
    assert c.ftp(F.OP_LIST_DIRECTORY, b"/", target=7) == []  # another vehicle's request: no answer


def test_sys_status_geofence_bits_and_ftp_capability() -> None:
    """Geofence: not present, not enabled, healthy (no breach to report; see SENSORS_HEALTH); the other
    health bits as before; AUTOPILOT_VERSION announces FTP and MISSION_INT."""
    c = Client()
    msgs = c.send(pm.MAVLink_command_long_message(1, 1, pm.MAV_CMD_REQUEST_MESSAGE, 0, 1, 0, 0, 0, 0, 0, 0))
    msgs += c.send(pm.MAVLink_command_long_message(1, 1, pm.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
    st = next(m for m in msgs if m.get_type() == "SYS_STATUS")
    g = pm.MAV_SYS_STATUS_GEOFENCE
    assert not st.onboard_control_sensors_present & g and not st.onboard_control_sensors_enabled & g
    assert st.onboard_control_sensors_health & g
    assert st.onboard_control_sensors_health & ~g == st.onboard_control_sensors_present
    ver = next(m for m in msgs if m.get_type() == "AUTOPILOT_VERSION")
    assert ver.capabilities & pm.MAV_PROTOCOL_CAPABILITY_FTP and ver.capabilities & pm.MAV_PROTOCOL_CAPABILITY_MISSION_INT
