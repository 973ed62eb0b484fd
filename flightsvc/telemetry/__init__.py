"""MCAP flight logs: writer (:class:`McapLogWriter`), reader (:func:`read_log`) and channel schemas."""

from .mcap_log import BODY_FRAME, WORLD_FRAME, McapLogError, McapLogWriter, encode_metadata
from .schemas import EVENT_KINDS, TOPIC_SCHEMAS

__all__ = [
    "BODY_FRAME",
    "EVENT_KINDS",
    "TOPIC_SCHEMAS",
    "WORLD_FRAME",
    "McapLogError",
    "McapLogWriter",
    "encode_metadata",
]
