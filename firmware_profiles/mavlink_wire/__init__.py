"""The MAVLink wire shared by flightsvc (the service) and simplant (the vehicle): the dialect PX4 speaks
(:mod:`.dialect`), framing constants, CRC, per-id metadata and the resynchronization rules (:mod:`.framing`),
PX4's custom mode encoding (:mod:`.px4_modes`) and MAVLink 2 message signing (:mod:`.signing`).  Each side keeps its own fast codec; both follow these
rules and tables."""

from . import dialect, signing
from .framing import (
    CRC_EXTRA_TABLE,
    CRC_EXTRAS,
    HEADER_V1,
    HEADER_V2,
    IFLAG_SIGNED,
    KNOWN_ID_TABLE,
    KNOWN_IDS,
    MAGIC_V1,
    MAGIC_V2,
    SIGNATURE_LEN,
    crc_mcrf4xx,
    crc_raw,
    frame_length,
    frame_msgid,
    unknown_frame_skippable,
    valid_frame_length,
)
from .px4_modes import px4_custom_mode, px4_mode_label, px4_mode_name, px4_mode_parts, px4_same_mode

__all__ = [
    "CRC_EXTRAS",
    "CRC_EXTRA_TABLE",
    "HEADER_V1",
    "HEADER_V2",
    "IFLAG_SIGNED",
    "KNOWN_IDS",
    "KNOWN_ID_TABLE",
    "MAGIC_V1",
    "MAGIC_V2",
    "SIGNATURE_LEN",
    "crc_mcrf4xx",
    "crc_raw",
    "dialect",
    "frame_length",
    "frame_msgid",
    "px4_custom_mode",
    "px4_mode_label",
    "px4_mode_name",
    "px4_mode_parts",
    "px4_same_mode",
    "signing",
    "unknown_frame_skippable",
    "valid_frame_length",
]
