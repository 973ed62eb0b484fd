"""MAVLink 2 message signing, shared by the service and the vehicle (https://mavlink.io/en/guide/message_signing.html).

A signed frame has the 0x01 incompatibility flag set in its header (covered by the CRC) and 13 more bytes
after the CRC: link id (1), timestamp (6, little endian, 10 us units since 2015-01-01 00:00 UTC) and the
signature (6) = the first 6 bytes of SHA-256(secret_key + header + payload + CRC + link id + timestamp).

:class:`Signing` is one link's state (as pymavlink's ``MAVLinkSigning`` and the C library's
``mavlink_signing_t``):

* signing: every frame gets a timestamp at least one more than the last one sent or accepted;
* verifying (:meth:`Signing.check`, per frame, after the decoder's CRC check): the signature first (a forged
  frame never touches the replay state -- pymavlink records a new stream's timestamp before it checks the
  signature), then replay protection per logical stream (system id, component id, link id): a stream's
  timestamp must increase; a new stream's may be at most one minute older than the newest timestamp this link
  has (its own clock or what it accepted); an accepted timestamp above the local one advances it (spec);
* unsigned frames are refused except the ids of ``accept_unsigned`` (default: RADIO_STATUS, which radios
  inject unsigned: the spec's example and PX4's list).

Time: the spec's timestamps are wall time.  The project reads no wall clock for data or timeouts; this
module reads it ONCE, when a :class:`Signing` is made (link set-up: the only way to start near the peer's
idea of "now", which the one-minute rule for new streams compares against), and from then on advances
with ``time.monotonic_ns`` (never backwards, whatever the wall clock does).

Keys: 32 bytes; a key file holds them as 64 hexadecimal characters on one line and must not be readable
by group or others (0600, as PX4 stores its key).  The key is never logged, printed or put in a repr.
"""

from __future__ import annotations

import hashlib
import os
import stat
import struct
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from .framing import CRC_EXTRAS, IFLAG_SIGNED, MAGIC_V2, SIGNATURE_LEN, crc_raw

SIGNING_EPOCH_UNIX_S = 1_420_070_400
"""2015-01-01T00:00:00Z in Unix seconds: the origin of MAVLink signing timestamps."""
TIMESTAMP_UNIT_NS = 10_000
"""One timestamp unit: 10 us."""
NEW_STREAM_WINDOW = 6_000_000
"""A new stream's first timestamp may be this much (one minute, in 10 us units) older than the link's."""
KEY_LEN = 32
MSG_ID_RADIO_STATUS = 109
MSG_ID_SETUP_SIGNING = 256
ACCEPT_UNSIGNED_DEFAULT: frozenset[int] = frozenset({MSG_ID_RADIO_STATUS})
"""Unsigned messages a signing link still accepts (the spec's example; PX4's ``unsigned_messages``)."""

# Signing.check results
ACCEPTED = 0
"""A signed frame with a good signature and a fresh timestamp."""
UNSIGNED_ALLOWED = 1
"""An unsigned frame of an id in ``accept_unsigned``: accepted."""
UNSIGNED = 2
BAD_SIGNATURE = 3
REPLAYED = 4
"""Signature good, timestamp not newer than its stream's (or a new stream more than a minute old)."""
REFUSED = frozenset({UNSIGNED, BAD_SIGNATURE, REPLAYED})

_sha256 = hashlib.sha256
_LINK_TS = struct.Struct("<BIH")  # link id, timestamp low 32 bits, high 16 bits
_EXTRA = {i: bytes((c,)) for i, c in CRC_EXTRAS.items()}


class SigningKeyError(ValueError):
    """A key or key file that cannot be used (one line; never contains the key)."""


class SigningKey:
    """A 32-byte MAVLink signing secret; its repr and str never show it."""

    __slots__ = ("_secret",)

    def __init__(self, secret: bytes | bytearray) -> None:
        if not isinstance(secret, (bytes, bytearray)) or len(secret) != KEY_LEN:
            n = len(secret) if isinstance(secret, (bytes, bytearray)) else type(secret).__name__
            raise SigningKeyError(f"a MAVLink signing key is {KEY_LEN} bytes, got {n}")
        self._secret = bytes(secret)

    @property
    def secret(self) -> bytes:
        return self._secret

    def __repr__(self) -> str:
        return "SigningKey(<secret>)"

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SigningKey) and other._secret == self._secret

    def __hash__(self) -> int:
        return hash(("SigningKey", self._secret))

    def is_blank(self) -> bool:
        """All zero (SETUP_SIGNING with a blank key and timestamp 0 disables signing)."""
        return not any(self._secret)

    def hex(self) -> str:
        """The key file's line (for :func:`write_key_file`; do not log it)."""
        return self._secret.hex()

    @classmethod
    def from_hex(cls, text: str, *, source: str = "signing key") -> SigningKey:
        """From 64 hexadecimal characters (surrounding whitespace and one trailing newline allowed)."""
        s = text.strip()
        if "\n" in s or len(s) != 2 * KEY_LEN or any(c not in "0123456789abcdefABCDEF" for c in s):
            lines = len(s.splitlines()) if s else 0
            raise SigningKeyError(f"{source}: expected {2 * KEY_LEN} hexadecimal characters on one line "
                                  f"(got {len(s)} characters on {lines} line(s))")
        return cls(bytes.fromhex(s))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SigningKey:
        """Read a key file; refused when group or others may read or write it (one-line error)."""
        p = Path(path)
        try:
            st = p.stat()
        except OSError as e:
            raise SigningKeyError(f"signing key file {p}: {e.strerror or e}") from None
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"signing key file {p}: not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise SigningKeyError(f"signing key file {p}: permissions {mode:04o} let group/others access it "
                                  f"(chmod 600 {p})")
        try:
            text = p.read_text("ascii")
        except (OSError, UnicodeDecodeError) as e:
            raise SigningKeyError(f"signing key file {p}: cannot read it as text "
                                  f"({type(e).__name__})") from None
        return cls.from_hex(text, source=f"signing key file {p}")

    @classmethod
    def coerce(cls, value: Any) -> SigningKey:
        """A :class:`SigningKey` from itself, 32 raw bytes, or a key file path (str / PathLike)."""
        if isinstance(value, SigningKey):
            return value
        if isinstance(value, (bytes, bytearray)):
            return cls(value)
        if isinstance(value, (str, os.PathLike)):
            return cls.load(value)
        raise SigningKeyError(f"a signing key is a key file path or {KEY_LEN} bytes, not {type(value).__name__}")

    @classmethod
    def generate(cls) -> SigningKey:
        return cls(os.urandom(KEY_LEN))


def write_key_file(path: str | os.PathLike[str], key: SigningKey) -> Path:
    """Write ``key`` as a key file created with permissions 0600."""
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (key.hex() + "\n").encode("ascii"))
    finally:
        os.close(fd)
    return p


def wall_timestamp() -> int:
    """Now on the signing time scale (10 us units since 2015-01-01 UTC): the wall clock, read once per link."""
    return max(0, (time.time_ns() - SIGNING_EPOCH_UNIX_S * 1_000_000_000) // TIMESTAMP_UNIT_NS)


class Signing:
    """One link's signing state: sign outgoing frames, check incoming ones (see the module doc).

    ``initial_timestamp`` (default: the wall clock, read now) and ``monotonic_ns`` (default
    ``time.monotonic_ns``) define the local clock: ``initial + (monotonic_ns() - monotonic at set-up) /
    10 us``.  Counters: ``accepted``, ``unsigned_allowed``, ``unsigned``, ``bad_signature``, ``replayed``."""

    __slots__ = (
        "_key",
        "_last",
        "_m0",
        "_mono",
        "_secret",
        "_t0",
        "accept_unsigned",
        "accepted",
        "bad_signature",
        "link_id",
        "replayed",
        "streams",
        "unsigned",
        "unsigned_allowed",
    )

    def __init__(self, key: SigningKey | bytes, *, link_id: int = 0,
                 accept_unsigned: Iterable[int] = ACCEPT_UNSIGNED_DEFAULT, initial_timestamp: int | None = None,
                 monotonic_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self._key = SigningKey.coerce(key) if not isinstance(key, SigningKey) else key
        if not 0 <= int(link_id) <= 255:
            raise SigningKeyError(f"signing link id {link_id} outside 0..255")
        self.link_id = int(link_id)
        self.accept_unsigned = frozenset(int(i) for i in accept_unsigned)
        self._secret = self._key.secret
        self._mono = monotonic_ns
        self._m0 = monotonic_ns()
        self._t0 = wall_timestamp() if initial_timestamp is None else int(initial_timestamp)
        self._last = -1  # newest timestamp sent or accepted
        self.streams: dict[tuple[int, int, int], int] = {}
        """(system id, component id, link id) -> newest accepted timestamp."""
        self.accepted = 0
        self.unsigned_allowed = 0
        self.unsigned = 0
        self.bad_signature = 0
        self.replayed = 0

    def __repr__(self) -> str:
        return (f"Signing(link_id={self.link_id}, accepted={self.accepted}, unsigned={self.unsigned}, "
                f"bad_signature={self.bad_signature}, replayed={self.replayed})")

    @property
    def key(self) -> SigningKey:
        return self._key

    @property
    def refused(self) -> int:
        return self.unsigned + self.bad_signature + self.replayed

    def stats(self) -> dict[str, int]:
        return {"rx_signed_ok": self.accepted, "rx_unsigned_allowed": self.unsigned_allowed,
                "rx_unsigned": self.unsigned, "rx_bad_signature": self.bad_signature, "rx_replayed": self.replayed}

    # ------------------------------------------------------------------ time
    def now(self) -> int:
        """The link's current timestamp (its clock, or the newest it sent or accepted if later)."""
        t = self._t0 + (self._mono() - self._m0) // TIMESTAMP_UNIT_NS
        return t if t > self._last else self._last

    def next_timestamp(self) -> int:
        """The timestamp of the next frame sent: the clock, and at least one more than the last one."""
        t = self._t0 + (self._mono() - self._m0) // TIMESTAMP_UNIT_NS
        last = self._last
        if t <= last:
            t = last + 1
        self._last = t
        return t

    # ------------------------------------------------------------------ signing
    def sign(self, body: bytes | bytearray) -> bytes:
        """``body`` = a MAVLink 2 frame with the signed flag already in its header (before its CRC was
        computed), CRC included; returns it with link id, timestamp and signature appended."""
        t = self._t0 + (self._mono() - self._m0) // TIMESTAMP_UNIT_NS  # next_timestamp, inline (hot path)
        if t <= self._last:
            t = self._last + 1
        self._last = t
        signed = bytes(body) + _LINK_TS.pack(self.link_id, t & 0xFFFFFFFF, t >> 32)
        return signed + _sha256(self._secret + signed).digest()[:6]

    def sign_frame(self, frame: bytes | bytearray) -> bytes:
        """A MAVLink 2 frame (any encoder's) signed: with the signed flag already in its header (and CRC),
        the signature appended (:meth:`sign`); without, the flag set, the CRC recomputed, the signature
        appended.  A frame with its signature is returned unchanged; MAVLink 1 cannot be signed (ValueError)."""
        if frame[0] != MAGIC_V2:
            raise ValueError("MAVLink 1 frames cannot be signed")
        if frame[2] & IFLAG_SIGNED:
            if len(frame) == 12 + frame[1]:  # flagged by its encoder, no signature yet
                return self.sign(frame)
            return bytes(frame)
        msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        n = len(frame)
        head = bytes(frame[:n - 2])
        head = head[:2] + bytes((frame[2] | IFLAG_SIGNED,)) + head[3:]
        crc = crc_raw(head[1:] + _EXTRA[msgid], 0xFFFF)
        return self.sign(head + bytes((crc & 0xFF, crc >> 8)))

    def sign_frames(self, data: bytes, ends: Iterable[int]) -> list[bytes]:
        """The consecutive unsigned frames of ``data`` (``ends``: where each ends), each signed."""
        out = []
        a = 0
        sign, sign_frame = self.sign, self.sign_frame
        for b in ends:
            f = data[a:b]
            out.append(sign(f) if f[2] & IFLAG_SIGNED and b - a == 12 + f[1] else sign_frame(f))
            a = b
        return out

    # ------------------------------------------------------------------ verifying
    def check(self, data: bytes | bytearray, i: int, length: int) -> int:
        """Verdict on the complete, CRC-valid frame ``data[i:i + length]`` (MAVLink 1 or 2): one of
        :data:`ACCEPTED`, :data:`UNSIGNED_ALLOWED` (both: use it), :data:`UNSIGNED`, :data:`BAD_SIGNATURE`,
        :data:`REPLAYED` (refuse it).  Counted; an accepted timestamp updates its stream and the clock."""
        if data[i] != MAGIC_V2 or not data[i + 2] & IFLAG_SIGNED:
            msgid = (data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)) if data[i] == MAGIC_V2 else data[i + 5]
            if msgid in self.accept_unsigned:
                self.unsigned_allowed += 1
                return UNSIGNED_ALLOWED
            self.unsigned += 1
            return UNSIGNED
        e = i + length
        if _sha256(self._secret + data[i:e - 6]).digest()[:6] != data[e - 6:e]:
            self.bad_signature += 1
            return BAD_SIGNATURE
        ts = int.from_bytes(data[e - 12:e - 6], "little")
        stream = (data[i + 5], data[i + 6], data[e - SIGNATURE_LEN])
        last = self.streams.get(stream)
        if (ts <= last) if last is not None else (ts + NEW_STREAM_WINDOW < self.now()):
            self.replayed += 1
            return REPLAYED
        self.streams[stream] = ts
        if ts > self._last:
            self._last = ts
        self.accepted += 1
        return ACCEPTED

    def accepts(self, data: bytes | bytearray, i: int = 0, length: int | None = None) -> bool:
        """:meth:`check` as a yes/no."""
        return self.check(data, i, len(data) - i if length is None else length) < UNSIGNED


__all__ = [
    "ACCEPTED",
    "ACCEPT_UNSIGNED_DEFAULT",
    "BAD_SIGNATURE",
    "KEY_LEN",
    "MSG_ID_RADIO_STATUS",
    "MSG_ID_SETUP_SIGNING",
    "NEW_STREAM_WINDOW",
    "REFUSED",
    "REPLAYED",
    "SIGNING_EPOCH_UNIX_S",
    "TIMESTAMP_UNIT_NS",
    "UNSIGNED",
    "UNSIGNED_ALLOWED",
    "Signing",
    "SigningKey",
    "SigningKeyError",
    "wall_timestamp",
    "write_key_file",
]
