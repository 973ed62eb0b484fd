"""The MAVLink dialect PX4 v1.17 speaks, as one namespace: pymavlink's ``development`` dialect (a superset of
``common``) plus the messages PX4 sends that it lacks (LINK_NODE_STATUS 8, TIME_ESTIMATE_TO_TARGET 380, EVENT
410, CURRENT_EVENT_SEQUENCE 411, REQUEST_EVENT 412, RESPONSE_EVENT_ERROR 413), generated once by mavgen from
``px4_extra.xml`` into ``_px4_extra.py`` (committed; nothing is generated at import).

Use it where pymavlink's ``common`` module was used: ``from firmware_profiles.mavlink_wire import dialect as
mavlink``; ``mavlink.MAVLink``, ``mavlink.MAVLink_event_message``, ``mavlink.MAV_RESULT_ACCEPTED``, ...

pymavlink's ``MAVLink.decode`` looks message classes up in its own module's ``mavlink_map``, so the added
classes are entered there (ids ``development`` does not define; none is replaced): ``mavlink_map`` here is
that same dict.  The added classes derive from the generated module's ``MAVLink_message`` (the same code as
``development``'s, a different class object).
"""

from pymavlink.dialects.v20 import development as _development
from pymavlink.dialects.v20.development import *  # noqa: F403  (the dialect's whole namespace)

from . import _px4_extra
from ._px4_extra import (  # noqa: F401  (re-exported)
    MAV_EVENT_CURRENT_SEQUENCE_FLAGS_RESET,
    MAV_EVENT_ERROR_REASON_UNAVAILABLE,
    MAVLINK_MSG_ID_CURRENT_EVENT_SEQUENCE,
    MAVLINK_MSG_ID_EVENT,
    MAVLINK_MSG_ID_LINK_NODE_STATUS,
    MAVLINK_MSG_ID_REQUEST_EVENT,
    MAVLINK_MSG_ID_RESPONSE_EVENT_ERROR,
    MAVLINK_MSG_ID_TIME_ESTIMATE_TO_TARGET,
    MAVLink_current_event_sequence_message,
    MAVLink_event_message,
    MAVLink_link_node_status_message,
    MAVLink_request_event_message,
    MAVLink_response_event_error_message,
    MAVLink_time_estimate_to_target_message,
)

PX4_EXTRA_IDS: frozenset[int] = frozenset(_px4_extra.mavlink_map)
"""The ids added to ``development``."""

for _id, _cls in _px4_extra.mavlink_map.items():
    if _development.mavlink_map.setdefault(_id, _cls).msgname != _cls.msgname:  # pragma: no cover
        raise ImportError(f"pymavlink's development dialect defines message {_id} differently")
for _name, _enum in _px4_extra.enums.items():
    _development.enums.setdefault(_name, _enum)

mavlink_map = _development.mavlink_map
enums = _development.enums
