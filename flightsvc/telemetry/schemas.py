"""JSON Schemas of the MCAP log channels (see docs/architecture.md, "MCAP log").

Every channel is JSON-encoded (``message_encoding = "json"``) with a JSON Schema (``schema encoding =
"jsonschema"``).  The fixed topics have hand-written schemas; ``/mavlink/<MSGNAME>`` gets a permissive
schema built from the first message's fields (:func:`mavlink_schema`); ``/pose`` and ``/tf`` use
Foxglove's well-known ``foxglove.PoseInFrame`` / ``foxglove.FrameTransform`` so a log opens in
Foxglove's 3D panel; ``/prediction`` (a controller's predicted path) is a ``foxglove.PosesInFrame``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = [
    "EVENT_KINDS",
    "FOXGLOVE_FRAME_TRANSFORM",
    "FOXGLOVE_POSES_IN_FRAME",
    "FOXGLOVE_POSE_IN_FRAME",
    "TOPIC_SCHEMAS",
    "generic_schema",
    "mavlink_schema",
    "schema_for_topic",
]

EVENT_KINDS: tuple[str, ...] = (
    "takeoff_start",
    "trajectory_start",
    "trajectory_end",
    "land_start",
    "landed",
    "fallback",
    "failsafe",
    "mode_change",
    "error",
    "completed",
)
"""Kinds of ``/events`` messages (architecture.md)."""

_NUM: dict[str, Any] = {"type": ["number", "null"]}  # orjson writes NaN as null
_INT: dict[str, Any] = {"type": "integer"}


def _vec(n: int, desc: str) -> dict[str, Any]:
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n, "description": desc}


_T_US = {"type": "integer", "description": "vehicle time, microseconds since boot"}


def _obj(title: str, desc: str, props: Mapping[str, Any], required: tuple[str, ...]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": desc,
        "type": "object",
        "properties": dict(props),
        "required": list(required),
        "additionalProperties": True,
    }


SETPOINT = _obj(
    "flightsvc.Setpoint",
    "A setpoint sent to the vehicle; the fields depend on kind (position/velocity/acceleration target, "
    "attitude + thrust, body rates + thrust, actuators).",
    {
        "t_us": _T_US,
        "kind": {"type": "string"},
        "pos_ned_m": _vec(3, "position setpoint NED, m"),
        "vel_ned_m_s": _vec(3, "velocity setpoint NED, m/s"),
        "acc_ned_m_s2": _vec(3, "acceleration setpoint NED, m/s^2"),
        "yaw_rad": _NUM,
        "q_frd2ned": _vec(4, "attitude setpoint [w, x, y, z]"),
        "rates_frd_rad_s": _vec(3, "body-rate setpoint FRD, rad/s"),
        "thrust_norm": _NUM,
        "thrust_n": _NUM,
        "torque_frd_nm": _vec(3, "torque FRD, N m"),
        "u_norm": {"type": "array", "items": _NUM, "description": "normalized motor commands [0, 1]"},
    },
    ("t_us", "kind"),
)

REFERENCE = _obj(
    "flightsvc.Reference",
    "The trajectory reference at t_us.",
    {
        "t_us": _T_US,
        "pos_ned_m": _vec(3, "reference position NED, m"),
        "vel_ned_m_s": _vec(3, "reference velocity NED, m/s"),
        "acc_ned_m_s2": _vec(3, "reference acceleration NED, m/s^2"),
        "yaw_rad": _NUM,
    },
    ("t_us", "pos_ned_m"),
)

ESTIMATE = _obj(
    "flightsvc.Estimate",
    "The state estimate the controller used (plus optional disturbance estimates).",
    {
        "t_us": _T_US,
        "pos_ned_m": _vec(3, "position NED, m"),
        "vel_ned_m_s": _vec(3, "velocity NED, m/s"),
        "q_frd2ned": _vec(4, "attitude [w, x, y, z]"),
        "rates_frd_rad_s": _vec(3, "body rates FRD, rad/s"),
        "disturbance_acc_ned_m_s2": _vec(3, "ESO lumped disturbance Delta_v, NED, m/s^2"),
        "disturbance_ang_acc_frd_rad_s2": _vec(3, "ESO lumped angular disturbance Delta_omega, FRD, rad/s^2"),
        "healthy": {"type": "boolean", "description": "estimator health (False: prediction only)"},
        "pose_age_us": {"type": "integer", "description": "vehicle time since the last fused position"},
    },
    ("t_us", "pos_ned_m"),
)

CONTROLLER = _obj(
    "flightsvc.Controller",
    "One controller step: its compute time and internals.",
    {"t_us": _T_US, "step_us": _NUM},
    ("t_us",),
)

LOOP = _obj(
    "flightsvc.Loop",
    "Control-loop timing of one step.",
    {
        "t_us": _T_US,
        "period_us": _NUM,
        "jitter_us": _NUM,
        "step_us": _NUM,
        "fallback": {"type": "boolean"},
    },
    ("t_us",),
)

EVENTS = _obj(
    "flightsvc.Event",
    "A mission event.",
    {"t_us": _T_US, "kind": {"type": "string", "enum": list(EVENT_KINDS)}, "text": {"type": "string"}},
    ("t_us", "kind"),
)

TRUTH = _obj(
    "flightsvc.Truth",
    "simplant debug truth (exact state).",
    {
        "t_us": _T_US,
        "pos_ned_m": _vec(3, "position NED, m"),
        "vel_ned_m_s": _vec(3, "velocity NED, m/s"),
        "q_frd2ned": _vec(4, "attitude [w, x, y, z]"),
        "rates_frd_rad_s": _vec(3, "body rates FRD, rad/s"),
    },
    ("t_us",),
)

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_VECTOR3 = {
    "title": "foxglove.Vector3",
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}
_QUATERNION = {
    "title": "foxglove.Quaternion",
    "type": "object",
    "properties": {
        "x": {"type": "number", "default": 0},
        "y": {"type": "number", "default": 0},
        "z": {"type": "number", "default": 0},
        "w": {"type": "number", "default": 1},
    },
}

FOXGLOVE_POSE_IN_FRAME: dict[str, Any] = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of pose"},
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
        "pose": {
            "title": "foxglove.Pose",
            "type": "object",
            "description": "Pose in 3D space",
            "properties": {"position": _VECTOR3, "orientation": _QUATERNION},
        },
    },
}
"""Foxglove's well-known ``foxglove.PoseInFrame`` (JSON encoding)."""

FOXGLOVE_FRAME_TRANSFORM: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of transform"},
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": {**_VECTOR3, "description": "Translation component of the transform"},
        "rotation": {**_QUATERNION, "description": "Rotation component of the transform"},
    },
}
"""Foxglove's well-known ``foxglove.FrameTransform`` (JSON encoding)."""

FOXGLOVE_POSES_IN_FRAME: dict[str, Any] = {
    "title": "foxglove.PosesInFrame",
    "description": "An array of timestamped poses for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of pose"},
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
        "poses": {
            "type": "array",
            "items": {
                "title": "foxglove.Pose",
                "type": "object",
                "description": "Pose in 3D space",
                "properties": {"position": _VECTOR3, "orientation": _QUATERNION},
            },
            "description": "Poses in 3D space",
        },
    },
}
"""Foxglove's well-known ``foxglove.PosesInFrame`` (JSON encoding): ``/prediction``, a controller's predicted
path (Foxglove's 3D panel draws it as a line)."""

TOPIC_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "/setpoint": ("flightsvc.Setpoint", SETPOINT),
    "/reference": ("flightsvc.Reference", REFERENCE),
    "/estimate": ("flightsvc.Estimate", ESTIMATE),
    "/controller": ("flightsvc.Controller", CONTROLLER),
    "/loop": ("flightsvc.Loop", LOOP),
    "/events": ("flightsvc.Event", EVENTS),
    "/truth": ("flightsvc.Truth", TRUTH),
    "/pose": ("foxglove.PoseInFrame", FOXGLOVE_POSE_IN_FRAME),
    "/tf": ("foxglove.FrameTransform", FOXGLOVE_FRAME_TRANSFORM),
    "/prediction": ("foxglove.PosesInFrame", FOXGLOVE_POSES_IN_FRAME),
}
"""topic -> (schema name, JSON Schema) for the fixed topics."""


def _json_type(value: Any) -> dict[str, Any]:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float):
        return _NUM
    if isinstance(value, str | bytes):
        return {"type": "string"}
    if isinstance(value, Mapping):
        return {"type": "object"}
    if value is None:
        return {}
    try:
        len(value)
    except TypeError:
        return {}
    return {"type": "array"}


def generic_schema(title: str, sample: Mapping[str, Any]) -> dict[str, Any]:
    """A permissive schema (no required field, extra fields allowed) listing ``sample``'s fields."""
    return _obj(title, f"{title} (fields from the first message)", {k: _json_type(v) for k, v in sample.items()}, ())


def mavlink_schema(msg_name: str, sample: Mapping[str, Any]) -> dict[str, Any]:
    """Permissive schema of ``/mavlink/<msg_name>`` built from a decoded message's fields."""
    s = generic_schema(f"mavlink.{msg_name}", sample)
    s["properties"]["t_us"] = {"type": "integer", "description": "vehicle time when known, microseconds"}
    return s


def schema_for_topic(topic: str, sample: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    """(schema name, JSON Schema) for a topic, given its first message."""
    if topic in TOPIC_SCHEMAS:
        return TOPIC_SCHEMAS[topic]
    if topic.startswith("/mavlink/"):
        name = topic[len("/mavlink/") :]
        return f"mavlink.{name}", mavlink_schema(name, sample)
    name = topic.strip("/").replace("/", ".") or "root"
    return f"flightsvc.{name}", generic_schema(f"flightsvc.{name}", sample)
