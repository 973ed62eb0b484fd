"""Post-flight analysis: source-independent flight records, metrics, compare/report, PX4 ULog.

``analyze(path)`` -> the metrics dict of ``flightsvc analyze`` (keys :data:`METRIC_KEYS` first).
"""

from __future__ import annotations

import os
from typing import IO, Any

from .flightlog import (
    MCAP_MAGIC,
    ULOG_MAGIC,
    Event,
    FlightLog,
    FlightLogError,
    LogFormatError,
    MissingDataError,
    Series,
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
]


def load(src: str | os.PathLike[str] | IO[bytes], position_source: str = "auto", all_topics: bool = False) -> FlightLog:
    """Read a flight log for analysis, whatever it is: one of our MCAP logs (``position_source`` and
    ``all_topics`` apply, see :func:`flightsvc.analysis.mcap.read_log`; default: only the topics analysis
    needs) or a PX4 ULog.  The one log loader: everything that reads a log for analysis goes through it."""
    head = _head(src)
    if head.startswith(MCAP_MAGIC[:6]):
        from .mcap import read_log

        return read_log(src, position_source=position_source, all_topics=all_topics)
    if head.startswith(ULOG_MAGIC[:4]):
        from .ulog import read_ulog

        return read_ulog(src)
    raise LogFormatError(f"{src}: not a flight log (neither MCAP nor PX4 ULog)")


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
