"""Telemetry messages -> flight-log records (``/mavlink/<TYPE>`` and the joined ``/truth``).

One place for what the log stores for a received MAVLink message, used by the service's in-process log tap
and by the log-writer process (:mod:`flightsvc.telemetry.log_process`), so both write the same records.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from flightsvc.link.codec import LazyMessage, lazy_record, message_record

TRUTH_TYPES = frozenset(("LOCAL_POSITION_NED_COV", "ATTITUDE_QUATERNION_COV"))
_MAV_ESTIMATOR_TYPE_NAIVE = 1

Record = tuple[str, int, Any]


class TelemetryRecorder:
    """Turns ``(msg, t_us)`` pairs into log records; joins simplant's ``--truth`` pair into ``/truth``."""

    def __init__(self) -> None:
        self._truth_parts: dict[int, dict[str, Any]] = {}

    def records(self, batch: Iterable[tuple[Any, int]]) -> list[Record]:
        """``/mavlink/<TYPE>`` records (``t_us`` + the decoded fields) for a batch, in order, with a
        ``/truth`` record after the second half of each truth pair (a :class:`LazyMessage` from its unpacked
        values: the same record)."""
        out: list[Record] = []
        for msg, t in batch:
            d = lazy_record(msg, t) if type(msg) is LazyMessage else message_record(msg, t)
            typ = msg._type
            out.append(("/mavlink/" + typ, t, d))
            if typ in TRUTH_TYPES:
                self._join_truth(typ, d, out)
        return out

    def _join_truth(self, typ: str, d: dict[str, Any], out: list[Record]) -> None:
        """simplant's --truth channel: LOCAL_POSITION_NED_COV (estimator_type NAIVE: true pos/vel NED) and
        ATTITUDE_QUATERNION_COV (true attitude and rates) with the same time_usec -> one /truth record."""
        if typ == "LOCAL_POSITION_NED_COV" and d.get("estimator_type") != _MAV_ESTIMATOR_TYPE_NAIVE:
            return  # a real vehicle's covariance message, not simplant's truth
        t = int(d["time_usec"])
        part = self._truth_parts.setdefault(t, {})
        if typ == "LOCAL_POSITION_NED_COV":
            part["pos_ned_m"] = [d["x"], d["y"], d["z"]]
            part["vel_ned_m_s"] = [d["vx"], d["vy"], d["vz"]]
        else:
            part["q_frd2ned"] = list(d["q"])
            part["rates_frd_rad_s"] = [d["rollspeed"], d["pitchspeed"], d["yawspeed"]]
        if len(part) == 4:
            del self._truth_parts[t]
            out.append(("/truth", t, {"t_us": t, **part}))
        if len(self._truth_parts) > 8:  # unmatched halves (a dropped datagram): forget the oldest
            for k in sorted(self._truth_parts)[:-8]:
                del self._truth_parts[k]
