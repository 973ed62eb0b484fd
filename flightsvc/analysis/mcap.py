"""Our MCAP flight logs read into a :class:`~flightsvc.analysis.flightlog.FlightLog` (the MCAP records come
from :mod:`flightsvc.telemetry.reader`).  Only JSON-encoded channels are decoded (ours are all JSON)."""

from __future__ import annotations

import os
from collections import defaultdict
from typing import IO, Any

import numpy as np
import orjson

from firmware_profiles.frames import euler_to_quat
from flightsvc.telemetry.reader import read_raw, source_name

from .flightlog import Event, FlightLog, Series

__all__ = ["ANALYSIS_TOPICS", "POSITION_SOURCES", "read_log"]


def _decode_metadata(md: dict[str, str]) -> dict[str, Any]:
    """Values were strings or JSON (see encode_metadata): decode what parses as JSON."""
    out: dict[str, Any] = {}
    for k, v in md.items():
        try:
            out[k] = orjson.loads(v)
        except orjson.JSONDecodeError:
            out[k] = v
    return out


def _mavlink_position(s: Series) -> Series | None:
    if all(k in s for k in ("x", "y", "z")):
        return Series(s.t_us, {"pos_ned_m": np.column_stack([s["x"], s["y"], s["z"]])})
    return None


def _mavlink_attitude(topics: dict[str, Series]) -> Series | None:
    s = topics.get("/mavlink/ATTITUDE_QUATERNION")
    if s is not None and all(k in s for k in ("q1", "q2", "q3", "q4")):
        return Series(s.t_us, {"q_frd2ned": np.column_stack([s["q1"], s["q2"], s["q3"], s["q4"]])})
    s = topics.get("/mavlink/ATTITUDE")
    if s is not None and all(k in s for k in ("roll", "pitch", "yaw")):
        q = np.array([euler_to_quat(r, p, y) for r, p, y in zip(s["roll"], s["pitch"], s["yaw"])])
        return Series(s.t_us, {"q_frd2ned": q.reshape(-1, 4)})
    return None


def _raw_to_norm(profile: object) -> Any:
    """The profile's raw-command -> [0, 1] map, when its raw range is an integer command (not 0-1)."""
    if not isinstance(profile, str) or not profile:
        return None
    try:
        from firmware_profiles import load_profile

        cmd = load_profile(profile).plant.command
    except Exception:
        return None
    return cmd.raw_to_normalized if cmd.raw_max - cmd.raw_min >= 100 else None


def _mavlink_actuators(topics: dict[str, Series], profile: object) -> Series | None:
    s = topics.get("/mavlink/ACTUATOR_OUTPUT_STATUS")
    if s is not None and "actuator" in s:
        u = s["actuator"]
        active = s.get("active")
        if active is not None and len(active) and np.all(np.isfinite(active)) and np.max(active) > 0:
            u = u[:, : max(1, min(int(np.max(active)), u.shape[1]))]
        return Series(s.t_us, {"u_norm": u})
    s = topics.get("/mavlink/SERVO_OUTPUT_RAW")
    if s is not None:
        cols = [s[f"servo{i}_raw"] for i in range(1, 17) if f"servo{i}_raw" in s]
        if cols:
            raw = np.column_stack(cols)
            used = np.nanmax(raw, axis=0) > 0
            if not np.any(used):
                return None
            raw = raw[:, used]
            to_norm = _raw_to_norm(profile)
            if to_norm is not None:  # the profile's raw command (e.g. Crazyflie 0-65535)
                return Series(s.t_us, {"u_norm": np.asarray(to_norm(raw), dtype=np.float64)})
            if 800.0 <= np.nanmax(raw) <= 2500.0:  # PWM microseconds
                return Series(s.t_us, {"u_norm": np.clip((raw - 1000.0) / 1000.0, 0.0, 1.0)})
    return None


POSITION_SOURCES = ("truth", "vehicle", "estimate")
"""Flown-position sources in ``auto`` priority: ``truth`` = simplant's /truth (the path really flown, when the
simulator logs it), ``vehicle`` = the vehicle's own LOCAL_POSITION_NED (what a ULog's vehicle_local_position
is), ``estimate`` = the service's /estimate."""


ANALYSIS_TOPICS = frozenset(
    {
        "/reference",
        "/estimate",
        "/setpoint",
        "/controller",
        "/loop",
        "/truth",
        "/events",
        "/mavlink/LOCAL_POSITION_NED",
        "/mavlink/ATTITUDE_QUATERNION",
        "/mavlink/ATTITUDE",
        "/mavlink/ACTUATOR_OUTPUT_STATUS",
        "/mavlink/SERVO_OUTPUT_RAW",
        "/mavlink/STATUSTEXT",
        "/arm",  # the service's arm link (flightsvc.arm): analysis.manipulator
        "/arm_truth",
    }
)
"""The topics the standard FlightLog series are built from (``read_log(..., all_topics=False)``)."""


def read_log(
    src: str | os.PathLike[str] | IO[bytes] | bytes, position_source: str = "auto", all_topics: bool = True
) -> FlightLog:
    """Read one of our MCAP logs into a :class:`FlightLog` (truncated files included).

    ``position_source``: ``auto`` (truth, else vehicle, else estimate), or one of :data:`POSITION_SOURCES`.
    ``all_topics=False`` decodes only :data:`ANALYSIS_TOPICS` (faster; ``FlightLog.topics`` then holds
    only those).
    """
    if position_source != "auto" and position_source not in POSITION_SOURCES:
        raise ValueError(f"position_source must be auto or one of {POSITION_SOURCES}, got {position_source!r}")
    raw = read_raw(src, None if all_topics else ANALYSIS_TOPICS)
    return from_raw(raw, position_source, source_name(src) if isinstance(src, str | os.PathLike) else "")


def _decode_topic(ms: list[Any]) -> tuple[list[dict[str, Any]], list[int], list[int]]:
    """One topic's records (JSON objects; undecodable and non-object payloads skipped), their times (the
    record's ``t_us``, else the log time) and publish times.  The common case (every payload an object
    with an integer ``t_us``) in a few whole-list calls, else record by record."""
    loads = orjson.loads
    try:
        rs = list(map(loads, [m.data for m in ms]))
    except orjson.JSONDecodeError:
        rs = None
    if rs is not None and all(type(r) is dict for r in rs):
        ts = [r.get("t_us") for r in rs]
        if all(type(t) is int for t in ts):
            return rs, ts, [m.publish_time_ns for m in ms]
    rs, ts, ps = [], [], []
    for m in ms:
        try:
            payload = loads(m.data)
        except orjson.JSONDecodeError:
            continue
        if not isinstance(payload, dict):
            continue
        t = payload.get("t_us")
        rs.append(payload)
        ts.append(int(t) if isinstance(t, int | float) else m.log_time_ns // 1000)
        ps.append(m.publish_time_ns)
    return rs, ts, ps


def from_raw(raw: Any, position_source: str = "auto", path: str = "") -> FlightLog:
    """The :class:`FlightLog` of a log's records (``raw.messages``: ``topic``, JSON ``data``,
    ``log_time_ns``, ``publish_time_ns``; ``raw.metadata``; ``raw.complete``) -- read from a file by
    :func:`read_log`, or kept in memory (``flightsvc.campaign.memlog``)."""
    recs: dict[str, list[dict[str, Any]]] = {}
    times: dict[str, list[int]] = {}
    pubs: dict[str, list[int]] = {}
    by_topic: dict[str, list[Any]] = defaultdict(list)
    for m in raw.messages:
        by_topic[m.topic].append(m)
    for topic, ms in by_topic.items():
        rs, ts, ps = _decode_topic(ms)
        if rs:
            recs[topic], times[topic], pubs[topic] = rs, ts, ps
    topics: dict[str, Series] = {}
    for topic, rs in recs.items():
        if topic in ("/pose", "/tf", "/events"):
            continue
        s = Series.from_records(rs, times[topic])
        fields = dict(s.fields)
        order = np.argsort(np.asarray(times[topic], dtype=np.int64), kind="stable")
        fields["publish_time_ns"] = np.asarray(pubs[topic], dtype=np.int64)[order]
        topics[topic] = Series(s.t_us, fields)

    events = tuple(
        sorted(
            (Event(int(t), str(r.get("kind", "")), str(r.get("text", ""))) for r, t in zip(recs.get("/events", []), times.get("/events", []))),
            key=lambda e: e.t_us,
        )
    )

    candidates: dict[str, Series | None] = {
        "vehicle": _mavlink_position(topics["/mavlink/LOCAL_POSITION_NED"]) if "/mavlink/LOCAL_POSITION_NED" in topics else None,
        "estimate": topics.get("/estimate") if "pos_ned_m" in topics.get("/estimate", Series(np.zeros(0, np.int64))) else None,
        "truth": topics.get("/truth") if "pos_ned_m" in topics.get("/truth", Series(np.zeros(0, np.int64))) else None,
    }
    order = POSITION_SOURCES if position_source == "auto" else (position_source,)
    position, pos_src = None, ""
    for name in order:
        c = candidates.get(name)
        if c is not None and len(c):
            position, pos_src = Series(c.t_us, {"pos_ned_m": c["pos_ned_m"]}), name
            break

    attitude = None
    est = topics.get("/estimate")
    if est is not None and "q_frd2ned" in est:
        attitude = Series(est.t_us, {"q_frd2ned": est["q_frd2ned"]})
    else:
        attitude = _mavlink_attitude(topics)

    md = _decode_metadata(raw.metadata.get("run", {}))
    actuators = _mavlink_actuators(topics, md.get("profile"))
    sp = topics.get("/setpoint")
    if actuators is None and sp is not None and "u_norm" in sp:
        actuators = Series(sp.t_us, {"u_norm": sp["u_norm"]})

    return FlightLog(
        source="mcap",
        path=path,
        metadata=md,
        position=position,
        position_source=pos_src,
        reference=topics.get("/reference"),
        estimate=topics.get("/estimate"),
        attitude=attitude,
        setpoints=sp,
        actuators=actuators,
        controller=topics.get("/controller"),
        loop=topics.get("/loop"),
        truth=topics.get("/truth"),
        events=events,
        topics=topics,
        truncated=not raw.complete,
    )
