"""An in-memory stand-in for the MCAP log writer: a campaign run's metrics without writing a file.

``MemoryLog`` takes what the service writes (``write_many``, ``event``, ``add_metadata``) and keeps only the
records analysis reads (:data:`flightsvc.analysis.mcap.ANALYSIS_TOPICS`), JSON-encoded exactly as
:class:`~flightsvc.telemetry.McapLogWriter` encodes them; :meth:`flight_log` hands them to the same
assembly ``read_log`` uses (``analysis.mcap.from_raw``), so the metrics equal those of the written file
(tested) at a fraction of the cost (no chunking, compression, file, or reading back; the telemetry the
analysis does not read is not even recorded: :class:`AnalysisRecorder`).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import orjson

from flightsvc.analysis.mcap import ANALYSIS_TOPICS, from_raw
from flightsvc.telemetry.mcap_log import _OPTS, _default, encode_metadata
from flightsvc.telemetry.reader import McapMessage, RawLog
from flightsvc.telemetry.recorder import TRUTH_TYPES, TelemetryRecorder
from flightsvc.telemetry.schemas import EVENT_KINDS

# the MAVLink messages the analysis topics come from (the others are never recorded: cheaper per frame)
ANALYSIS_MESSAGES = frozenset(t.removeprefix("/mavlink/") for t in ANALYSIS_TOPICS if t.startswith("/mavlink/")) \
    | TRUTH_TYPES


class AnalysisRecorder(TelemetryRecorder):
    """The service's telemetry recorder restricted to :data:`ANALYSIS_MESSAGES`."""

    def records(self, batch: Iterable[tuple[Any, int]]) -> list[Any]:
        keep = ANALYSIS_MESSAGES
        return super().records([(m, t) for m, t in batch if m._type in keep])


class MemoryLog:
    @staticmethod
    def pose_records(t_us: int, pos_ned_m: Any, q_frd2ned: Any) -> tuple[()]:
        return ()  # /pose and /tf are for viewers, not analysis: not even encoded

    def __init__(self, metadata: Mapping[str, Any] | None = None) -> None:
        self.messages: list[McapMessage] = []
        self.metadata: dict[str, dict[str, str]] = {}
        self.closed = False
        self.message_count = 0
        if metadata is not None:
            self.add_metadata("run", metadata)

    def write_many(self, records: Sequence[tuple[str, int, Mapping[str, Any] | bytes]]) -> None:
        keep, now = ANALYSIS_TOPICS, time.monotonic_ns()
        out = self.messages
        for topic, t_us, payload in records:
            if topic not in keep:
                continue
            if type(payload) is bytes:
                data = payload
            else:
                data = orjson.dumps(payload, default=_default, option=_OPTS)
                if "t_us" not in payload:
                    head = b'{"t_us":%d' % int(t_us)
                    data = head + b"}" if len(data) == 2 else head + b"," + data[1:]
            out.append(McapMessage(topic, int(t_us) * 1000, now, data))
        self.message_count += len(records)

    def write(self, topic: str, t_us: int, payload: Mapping[str, Any]) -> None:
        self.write_many(((topic, t_us, payload),))

    def write_raw(self, topic: str, t_us: int, data: bytes, sample: Mapping[str, Any] | None = None) -> None:
        self.write_many(((topic, t_us, bytes(data)),))

    def write_pose(self, t_us: int, pos_ned_m: Any, q_frd2ned: Any) -> None:
        pass  # /pose and /tf are for viewers, not analysis

    def event(self, t_us: int, kind: str, text: str = "") -> None:
        if kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {kind!r}; expected one of {', '.join(EVENT_KINDS)}")
        self.write("/events", t_us, {"t_us": int(t_us), "kind": kind, "text": str(text)})

    def add_metadata(self, name: str, metadata: Mapping[str, Any]) -> None:
        self.metadata[name] = encode_metadata(metadata)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.closed = True

    def flight_log(self) -> Any:
        """The :class:`~flightsvc.analysis.FlightLog` of what was written (as ``analysis.load`` reads it)."""
        return from_raw(RawLog(self.messages, self.metadata, True), "auto", "memory")
