"""Post-flight analysis: source-independent flight records, metrics, compare/report, PX4 ULog.

``analyze(path)`` -> the metrics dict of ``flightsvc analyze`` (keys :data:`METRIC_KEYS` first).
"""

from __future__ import annotations

import os
from typing import IO, Any

from .flightlog import (
    Event,
    FlightLog,
    FlightLogError,
    LogFormatError,
    MissingDataError,
    Series,
    load_flight_log,
)
from .metrics import METRIC_KEYS, compute_metrics, ordered

__all__ = [
    "METRIC_KEYS",
    "Event",
    "FlightLog",
    "FlightLogError",
    "LogFormatError",
    "MissingDataError",
    "Series",
    "analyze",
    "analyze_log",
    "load",
    "load_flight_log",
]


def load(src: str | os.PathLike[str] | IO[bytes], position_source: str = "auto", all_topics: bool = False) -> FlightLog:
    """Read an MCAP or ULog file for analysis; ``position_source`` applies to MCAP logs (see
    telemetry.reader.read_log), ``all_topics`` too (default: only the topics analysis needs)."""
    if _head(src).startswith(b"\x89MCAP"):
        from flightsvc.telemetry.reader import read_log

        return read_log(src, position_source=position_source, all_topics=all_topics)
    return load_flight_log(src)


def _head(src: str | os.PathLike[str] | IO[bytes]) -> bytes:
    if isinstance(src, str | os.PathLike):
        if not os.path.exists(src):
            raise LogFormatError(f"{src}: no such file")
        if os.path.isdir(src):
            raise LogFormatError(f"{src}: is a directory, not a log file")
        try:
            with open(src, "rb") as f:
                return f.read(8)
        except OSError as e:
            raise LogFormatError(f"{src}: {e.strerror or e}") from None
    pos = src.tell()
    h = src.read(8)
    src.seek(pos)
    return h


def analyze_log(log: FlightLog, segment: str = "trajectory") -> dict[str, Any]:
    return ordered(compute_metrics(log, segment=segment))


def analyze(src: str | os.PathLike[str] | IO[bytes], segment: str = "trajectory", position_source: str = "auto") -> dict[str, Any]:
    """Metrics of one log over ``segment`` (``trajectory`` or ``all``)."""
    return analyze_log(load(src, position_source), segment=segment)
