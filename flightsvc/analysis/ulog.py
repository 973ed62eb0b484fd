"""PX4 ULog files into a :class:`FlightLog` (read with pyulog).

Mapping (PX4 uORB topics, all already NED / FRD with ``q = [w, x, y, z]``, timestamps in microseconds
since boot, like our ``t_us``):

=============  ==============================================================================
position       ``vehicle_local_position`` x, y, z (the EKF estimate; ``position_source = "vehicle"``)
reference      ``trajectory_setpoint`` position/velocity/acceleration/yaw where its position is finite;
               if it has fewer than 10 such samples, ``vehicle_local_position_setpoint`` x, y, z, ...
attitude       ``vehicle_attitude`` q
setpoints      ``vehicle_attitude_setpoint`` q_d -> ``q_frd2ned``, -thrust_body[2] -> ``thrust_norm`` (also
               ``attitude_setpoint``)
rates          ``vehicle_angular_velocity`` xyz -> ``rates_frd_rad_s``; ``vehicle_rates_setpoint`` roll, pitch,
               yaw -> ``rates_setpoint``
actuators      ``actuator_motors`` control[i] (PX4 >= 1.13), else ``actuator_outputs`` PWM mapped 1000-2000 us -> 0-1
events         ``vehicle_status``: nav_state changes -> ``mode_change``, failsafe rising -> ``failsafe``;
               ``vehicle_land_detected`` landed -> ``landed``; disarmed at the end after flying with no failsafe
               -> ``completed``
=============  ==============================================================================

**Segment**: a ULog has no trajectory_start / trajectory_end events.  The "trajectory" segment is the
time in OFFBOARD mode (``nav_state`` 14, first entry to last exit) when the flight used it; otherwise
*while a position setpoint exists* -- from the first to the last reference sample -- restricted to the
armed time.  A flight with no position setpoint at all (a manual flight) is judged on attitude and rate
tracking only (:mod:`.attitude`), over the armed time.  For an auto mission / takeoff-land flight this includes takeoff and landing (PX4 tracks
setpoints there too).  ``segment="all"`` is always the whole reference.  No controller step time or
loop jitter exists in a ULog: those metrics are ``None``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import IO, Any

import numpy as np

from .flightlog import Event, FlightLog, LogFormatError, Series

__all__ = ["NAV_STATE_OFFBOARD", "read_ulog"]

NAV_STATE_OFFBOARD = 14
ARMING_STATE_ARMED = 2
_TOPICS = [
    "vehicle_local_position",
    "trajectory_setpoint",
    "vehicle_local_position_setpoint",
    "vehicle_attitude",
    "vehicle_attitude_setpoint",
    "actuator_motors",
    "actuator_outputs",
    "vehicle_status",
    "vehicle_land_detected",
    "vehicle_angular_velocity",
    "vehicle_rates_setpoint",
]
_MIN_REFERENCE_SAMPLES = 10


def _dataset(ulog: Any, name: str) -> dict[str, np.ndarray] | None:
    """Data of instance 0 of a topic (None when absent or empty)."""
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0 and len(d.data.get("timestamp", ())):
            return d.data
    return None


def _cols(d: dict[str, np.ndarray], names: list[str]) -> np.ndarray | None:
    if not all(n in d for n in names):
        return None
    return np.column_stack([np.asarray(d[n], dtype=np.float64) for n in names])


def _first(d: dict[str, np.ndarray], *options: list[str]) -> np.ndarray | None:
    for names in options:
        c = _cols(d, names)
        if c is not None:
            return c
    return None


def _setpoint_series(d: Any, pos: np.ndarray, vel: np.ndarray | None, acc: np.ndarray | None) -> Series:
    """A reference Series from one ULog setpoint topic's columns (velocity, acceleration, yaw if present)."""
    f: dict[str, np.ndarray] = {"pos_ned_m": pos}
    if vel is not None:
        f["vel_ned_m_s"] = vel
    if acc is not None:
        f["acc_ned_m_s2"] = acc
    if "yaw" in d:
        f["yaw_rad"] = np.asarray(d["yaw"], dtype=np.float64)
    return Series(np.asarray(d["timestamp"], dtype=np.int64), f)


def _reference(ulog: Any) -> tuple[Series | None, str]:
    d = _dataset(ulog, "trajectory_setpoint")
    candidates: list[tuple[str, Series]] = []
    if d is not None:
        pos = _first(d, [f"position[{i}]" for i in range(3)], ["x", "y", "z"])
        if pos is not None:
            vel = _first(d, [f"velocity[{i}]" for i in range(3)], ["vx", "vy", "vz"])
            acc = _first(d, [f"acceleration[{i}]" for i in range(3)])
            candidates.append(("trajectory_setpoint", _setpoint_series(d, pos, vel, acc)))
    d = _dataset(ulog, "vehicle_local_position_setpoint")
    if d is not None:
        pos = _cols(d, ["x", "y", "z"])
        if pos is not None:
            vel = _cols(d, ["vx", "vy", "vz"])
            acc = _cols(d, [f"acceleration[{i}]" for i in range(3)])
            candidates.append(("vehicle_local_position_setpoint", _setpoint_series(d, pos, vel, acc)))
    for name, s in candidates:
        ok = np.all(np.isfinite(s["pos_ned_m"]), axis=1)
        if int(ok.sum()) >= _MIN_REFERENCE_SAMPLES:
            return Series(s.t_us[ok], {k: v[ok] for k, v in s.fields.items()}), name
    return None, ""


def _actuators(ulog: Any) -> Series | None:
    d = _dataset(ulog, "actuator_motors")
    if d is not None:
        cols = [f"control[{i}]" for i in range(16) if f"control[{i}]" in d]
        u = np.column_stack([np.asarray(d[c], dtype=np.float64) for c in cols]) if cols else None
        if u is not None:
            used = np.isfinite(u).any(axis=0) & (np.nanmax(np.abs(np.nan_to_num(u)), axis=0) > 0)
            if used.any():
                return Series(np.asarray(d["timestamp"], dtype=np.int64), {"u_norm": u[:, used]})
    d = _dataset(ulog, "actuator_outputs")
    if d is not None:
        n = int(np.max(d["noutputs"])) if "noutputs" in d else 8
        cols = [f"output[{i}]" for i in range(max(n, 1)) if f"output[{i}]" in d]
        if cols:
            pwm = np.column_stack([np.asarray(d[c], dtype=np.float64) for c in cols])
            used = np.nanmax(pwm, axis=0) > 900
            if used.any():
                return Series(np.asarray(d["timestamp"], dtype=np.int64), {"u_norm": np.clip((pwm[:, used] - 1000.0) / 1000.0, 0.0, 1.0)})
    return None


def _events(ulog: Any) -> tuple[list[Event], list[tuple[int, int]], list[tuple[int, int]]]:
    """Events, offboard intervals and armed intervals (t_us)."""
    events: list[Event] = []
    offboard: list[tuple[int, int]] = []
    armed: list[tuple[int, int]] = []
    st = _dataset(ulog, "vehicle_status")
    end = int(ulog.last_timestamp)
    if st is not None:
        t = np.asarray(st["timestamp"], dtype=np.int64)
        nav = np.asarray(st.get("nav_state", np.zeros(len(t))), dtype=np.int64)
        arm = np.asarray(st.get("arming_state", np.zeros(len(t))), dtype=np.int64)
        fs = np.asarray(st.get("failsafe", np.zeros(len(t))), dtype=bool)
        for i in range(len(t)):
            if i > 0 and nav[i] != nav[i - 1]:
                events.append(Event(int(t[i]), "mode_change", f"nav_state {nav[i - 1]} -> {nav[i]}"))
            if fs[i] and (i == 0 or not fs[i - 1]):
                events.append(Event(int(t[i]), "failsafe", "vehicle_status.failsafe"))

        def intervals(mask: np.ndarray) -> list[tuple[int, int]]:
            out, start = [], None
            for i in range(len(t)):
                if mask[i] and start is None:
                    start = int(t[i])
                elif not mask[i] and start is not None:
                    out.append((start, int(t[i])))
                    start = None
            if start is not None:
                out.append((start, end))
            return out

        offboard = intervals(nav == NAV_STATE_OFFBOARD)
        armed = intervals(arm == ARMING_STATE_ARMED)
        if armed and arm[-1] != ARMING_STATE_ARMED and not fs.any():
            events.append(Event(int(armed[-1][1]), "completed", "disarmed after the flight, no failsafe"))
    ld = _dataset(ulog, "vehicle_land_detected")
    if ld is not None and "landed" in ld:
        t = np.asarray(ld["timestamp"], dtype=np.int64)
        landed = np.asarray(ld["landed"], dtype=bool)
        for i in range(1, len(t)):
            if landed[i] and not landed[i - 1]:
                events.append(Event(int(t[i]), "landed", ""))
    events.sort(key=lambda e: e.t_us)
    return events, offboard, armed


def read_ulog(src: str | os.PathLike[str] | IO[bytes]) -> FlightLog:
    """Read a PX4 ULog file (see the module docstring for the mapping and the segment)."""
    from pyulog import ULog

    name = str(src) if isinstance(src, str | os.PathLike) else ""
    if name and not Path(name).exists():
        raise LogFormatError(f"{name}: no such file")
    try:
        ulog = ULog(str(src) if name else src, message_name_filter_list=_TOPICS)
    except Exception as e:  # pyulog raises assorted exceptions on bad files
        raise LogFormatError(f"{name or 'ULog'}: not a readable PX4 ULog file ({type(e).__name__}: {e})") from None

    position = None
    d = _dataset(ulog, "vehicle_local_position")
    if d is not None:
        p = _cols(d, ["x", "y", "z"])
        if p is not None:
            position = Series(np.asarray(d["timestamp"], dtype=np.int64), {"pos_ned_m": p})
    reference, ref_topic = _reference(ulog)
    attitude = None
    d = _dataset(ulog, "vehicle_attitude")
    if d is not None:
        q = _cols(d, [f"q[{i}]" for i in range(4)])
        if q is not None:
            attitude = Series(np.asarray(d["timestamp"], dtype=np.int64), {"q_frd2ned": q})
    setpoints = None
    d = _dataset(ulog, "vehicle_attitude_setpoint")
    if d is not None:
        f: dict[str, np.ndarray] = {}
        q = _cols(d, [f"q_d[{i}]" for i in range(4)])
        if q is not None:
            f["q_frd2ned"] = q
        if "thrust_body[2]" in d:
            f["thrust_norm"] = -np.asarray(d["thrust_body[2]"], dtype=np.float64)
        if f:
            t = np.asarray(d["timestamp"], dtype=np.int64)
            f["kind"] = np.array(["attitude"] * len(t), dtype=object)
            setpoints = Series(t, f)
    events, offboard, armed = _events(ulog)
    rates = rates_sp = None
    d = _dataset(ulog, "vehicle_angular_velocity")
    if d is not None and (w := _cols(d, [f"xyz[{i}]" for i in range(3)])) is not None:
        rates = Series(np.asarray(d["timestamp"], dtype=np.int64), {"rates_frd_rad_s": w})
    d = _dataset(ulog, "vehicle_rates_setpoint")
    if d is not None and (w := _cols(d, ["roll", "pitch", "yaw"])) is not None:
        rates_sp = Series(np.asarray(d["timestamp"], dtype=np.int64), {"rates_frd_rad_s": w})

    default_segment = None
    note = ""
    if reference is not None:
        if offboard:
            default_segment = (offboard[0][0], offboard[-1][1])
            note = "OFFBOARD mode"
        else:
            t0, t1 = int(reference.t_us[0]), int(reference.t_us[-1])
            if armed:
                t0, t1 = max(t0, armed[0][0]), min(t1, armed[-1][1])
            default_segment = (t0, t1) if t1 > t0 else (int(reference.t_us[0]), int(reference.t_us[-1]))
            note = f"while a {ref_topic} position exists (armed)"
    else:
        note = "no trajectory_setpoint / vehicle_local_position_setpoint with a position in this ULog"
        if armed:  # attitude and rate tracking only (analysis.attitude): the armed time
            default_segment = (armed[0][0], armed[-1][1])
            note += "; attitude and rate tracking while armed"

    info = dict(ulog.msg_info_dict)
    md: dict[str, Any] = {k: info[k] for k in ("sys_name", "ver_hw", "ver_sw", "ver_sw_branch", "sys_os_name") if k in info}
    md["source"] = "ulog"
    md["reference_topic"] = ref_topic
    return FlightLog(
        source="ulog",
        path=name,
        metadata=md,
        position=position,
        position_source="vehicle" if position is not None else "",
        reference=reference,
        attitude=attitude,
        setpoints=setpoints,
        attitude_setpoint=setpoints,
        rates=rates,
        rates_setpoint=rates_sp,
        actuators=_actuators(ulog),
        events=tuple(events),
        topics={},
        truncated=bool(getattr(ulog, "file_corruption", False)),
        default_segment=default_segment,
        segment_note=note,
    )
