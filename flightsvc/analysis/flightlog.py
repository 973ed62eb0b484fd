"""A source-independent, in-memory flight record.

:class:`FlightLog` is what every analysis works on, whatever the log came from (our MCAP logs via
:func:`flightsvc.analysis.mcap.read_log`, PX4 ULog files via :func:`flightsvc.analysis.ulog.read_ulog`;
:func:`flightsvc.analysis.load` tells them apart).
Time series are :class:`Series`: a sorted ``t_us`` (int64, vehicle microseconds) and named numpy fields,
``(N,)`` or ``(N, k)``, missing numbers as NaN.  Frames and units as everywhere: NED world, FRD body,
``q_frd2ned = [w, x, y, z]``.

Standard series (``None`` when the source has none):

============  ==================================================================================
position      flown position ``pos_ned_m`` (N, 3); where it came from is ``position_source``
reference     trajectory reference ``pos_ned_m`` (+ ``vel_ned_m_s``, ``acc_ned_m_s2``, ``yaw_rad``)
estimate      state estimate used by the controller (``pos_ned_m``, ``vel_ned_m_s``, ``q_frd2ned``, ...)
attitude      ``q_frd2ned`` (N, 4)
setpoints     control inputs sent (``kind`` + numeric fields such as ``thrust_norm``, ``rates_frd_rad_s``)
actuators     motor outputs ``u_norm`` (N, n) in [0, 1]
controller    ``step_us`` per controller step (+ internals)
loop          ``period_us``, ``jitter_us``, ``step_us``, ``fallback``
truth         simulator truth (``pos_ned_m``, ...)
attitude_setpoint / rates / rates_setpoint   the inner loops' setpoints and body rates (attitude tracking)
============  ==================================================================================
"""

from __future__ import annotations

import itertools
import operator
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flightsvc.errors import FlightLogError, LogFormatError, MissingDataError

__all__ = [
    "Event",
    "FlightLog",
    "FlightLogError",
    "LogFormatError",
    "MissingDataError",
    "Series",
]

ULOG_MAGIC = b"ULog\x01\x12\x35"
MCAP_MAGIC = b"\x89MCAP0\r\n"

# events that end the trajectory segment when no trajectory_end was logged
_SEGMENT_END_KINDS = ("trajectory_end", "completed", "failsafe", "error", "land_start", "landed")


@dataclass(frozen=True)
class Event:
    t_us: int
    kind: str
    text: str = ""


def _to_array(values: list[Any]) -> np.ndarray | None:
    """Column of a Series from per-record values (None / missing -> NaN); None if not numeric."""
    kinds = set(map(type, values))
    kinds.discard(type(None))
    if not kinds:
        return None
    if kinds <= {str}:
        return np.array(["" if v is None else v for v in values], dtype=object)
    if kinds <= {bool}:
        return np.array([bool(v) for v in values], dtype=bool)
    if kinds <= {int, float, bool}:
        return np.array([np.nan if v is None else v for v in values], dtype=np.float64)
    if kinds <= {list, tuple}:
        fast = _rows_array(values)
        if fast is not None:
            return fast
        n = max(len(v) for v in values if v is not None)
        out = np.full((len(values), n), np.nan)
        for i, v in enumerate(values):
            if v is None:
                continue
            try:
                out[i, : len(v)] = [np.nan if x is None else x for x in v]
            except (TypeError, ValueError):
                return None
        return out
    return None


def _rows_array(values: list[Any]) -> np.ndarray | None:
    """The (N, n) float array of ``values`` when every one is a flat numeric row of the same length n (one
    conversion in numpy, the same floats as the general per-row fill of :func:`_to_array`); else None."""
    n = len(values[0]) if values[0] is not None else -1
    if n <= 0:
        return None
    try:
        arr = np.array(values, dtype=np.float64)  # None inside a row -> NaN, as in the per-row fill
    except (TypeError, ValueError):  # ragged rows, a missing row, strings
        return None
    return arr if arr.shape == (len(values), n) else None


@dataclass(frozen=True)
class Series:
    """Time series of one topic: sorted ``t_us`` (N,) int64 and named fields (N,) / (N, k)."""

    t_us: np.ndarray
    fields: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.t_us)
        for k, v in self.fields.items():
            if len(v) != n:
                raise ValueError(f"field {k!r} has {len(v)} samples, t_us has {n}")

    def __len__(self) -> int:
        return len(self.t_us)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]

    def __contains__(self, name: object) -> bool:
        return name in self.fields

    def get(self, name: str, default: np.ndarray | None = None) -> np.ndarray | None:
        return self.fields.get(name, default)

    @property
    def t_s(self) -> np.ndarray:
        return self.t_us.astype(np.float64) * 1e-6

    def window(self, t0_us: int, t1_us: int) -> Series:
        """Samples with ``t0_us <= t_us <= t1_us``."""
        i0 = int(np.searchsorted(self.t_us, t0_us, side="left"))
        i1 = int(np.searchsorted(self.t_us, t1_us, side="right"))
        return Series(self.t_us[i0:i1], {k: v[i0:i1] for k, v in self.fields.items()})

    @staticmethod
    def from_records(records: Iterable[Mapping[str, Any]], t_us: Iterable[int] | None = None) -> Series:
        """Build from JSON-like dicts (a record's ``t_us`` key, or the ``t_us`` given alongside)."""
        recs = list(records)
        ts = np.array(list(t_us) if t_us is not None else [r["t_us"] for r in recs], dtype=np.int64)
        keys = dict.fromkeys(itertools.chain.from_iterable(recs))  # every key, in order of first appearance
        cols: dict[str, np.ndarray] = {}
        for k in keys:
            if k == "t_us":
                continue
            arr = _to_array(list(map(operator.methodcaller("get", k), recs)))
            if arr is not None:
                cols[k] = arr
        order = np.argsort(ts, kind="stable")
        if np.any(order != np.arange(len(ts))):
            ts = ts[order]
            cols = {k: v[order] for k, v in cols.items()}
        return Series(ts, cols)


@dataclass(frozen=True)
class FlightLog:
    """One flight, source independent (see the module docstring for the standard series)."""

    source: str
    path: str = ""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    position: Series | None = None
    position_source: str = ""
    reference: Series | None = None
    estimate: Series | None = None
    attitude: Series | None = None
    setpoints: Series | None = None
    actuators: Series | None = None
    controller: Series | None = None
    loop: Series | None = None
    truth: Series | None = None
    attitude_setpoint: Series | None = None
    """The inner loop's attitude setpoint ``q_frd2ned`` (ULog vehicle_attitude_setpoint)."""
    rates: Series | None = None
    """Body rates ``rates_frd_rad_s`` (ULog vehicle_angular_velocity)."""
    rates_setpoint: Series | None = None
    """The rate loop's setpoint ``rates_frd_rad_s`` (ULog vehicle_rates_setpoint)."""
    events: tuple[Event, ...] = ()
    topics: Mapping[str, Series] = field(default_factory=dict)
    truncated: bool = False
    default_segment: tuple[int, int] | None = None
    """Segment to use when the log has no trajectory_start event (ULog: while a setpoint exists)."""
    segment_note: str = ""

    @property
    def name(self) -> str:
        """A short label: the controller from the metadata, else the file name."""
        stem = Path(self.path).stem if self.path else self.source
        ctrl = self.metadata.get("controller")
        if isinstance(ctrl, str) and ctrl and ctrl != stem:
            return f"{stem} ({ctrl})"
        return stem

    def events_of(self, kind: str) -> list[Event]:
        return [e for e in self.events if e.kind == kind]

    @property
    def completed(self) -> bool:
        """True when the service logged ``completed`` (MCAP) / the source's equivalent."""
        return any(e.kind == "completed" for e in self.events)

    def span(self) -> tuple[int, int]:
        """Time span covered by the reference (else the position)."""
        for s in (self.reference, self.position, self.attitude):
            if s is not None and len(s):
                return int(s.t_us[0]), int(s.t_us[-1])
        raise MissingDataError(f"{self.path or self.source}: log has neither a reference nor a position")

    def segment(self, which: str = "trajectory") -> tuple[int, int]:
        """``(t0_us, t1_us)`` of the analysed part of the flight.

        ``"all"``: the whole reference.  ``"trajectory"``: from the first ``trajectory_start`` event to
        the first following ``trajectory_end`` (else ``completed``/``failsafe``/``error``/``land_start``/
        ``landed``, else the end of the reference), so takeoff and landing are excluded; without a
        ``trajectory_start`` event the source's default segment (:attr:`default_segment`), else all.
        """
        if which == "all":
            return self.span()
        if which != "trajectory":
            raise ValueError(f"segment must be 'trajectory' or 'all', got {which!r}")
        starts = self.events_of("trajectory_start")
        if starts:
            t0 = starts[0].t_us
            t1 = None
            for kind in _SEGMENT_END_KINDS:
                ends = [e.t_us for e in self.events if e.kind == kind and e.t_us > t0]
                if ends:
                    t1 = min(ends)
                    break
            if t1 is None:
                t1 = self.span()[1]
            return int(t0), int(t1)
        if self.default_segment is not None:
            return self.default_segment
        return self.span()
