"""PX4 events (the MAVLink EVENT message): naming the ones that explain what the vehicle did or refused.

PX4 reports most of what it decides (arming refusals, failsafes, takeoff and landing detection, mode
changes it denies) as EVENT messages; the human text comes from the firmware's event metadata (a JSON file
served over MAVLink FTP, which ground stations download).  Without that file an event still has its name:
PX4 builds the id as ``(component << 24) | (FNV-1a-32(name) & 0xFFFFFF)`` with component 1 for PX4's own
events, so a list of known names is enough to recognize them (checked against a real PX4 v1.17 capture,
tests/test_px4_events.py).  The descriptions below are ours, short, for the user; anything not listed is
shown by its id.
"""

from __future__ import annotations

from dataclasses import dataclass

_PX4_COMPONENT = 1

KNOWN_EVENTS: dict[str, str] = {
    "commander_arming_check_summary": "arming-check summary",
    "commander_health_summary": "health summary",
    "commander_armed_by": "armed",
    "commander_disarmed_by": "disarmed",
    "commander_takeoff_detected": "takeoff detected",
    "commander_landing_detected": "landing detected",
    "commander_transition_denied": "arming state transition denied",
    "commander_arm_denied_throttle_center": "arming denied: throttle above centre",
    "commander_arm_denied_pack_auth": "arming denied: battery pack not authenticated",
    "commander_failsafe_enter_generic_hold": "failsafe activated: switching to hold",
    "commander_rc_override": "pilot took over with the sticks",
    "navigator_takeoff_default_alt": "takeoff to the default altitude",
}
"""PX4 event name -> a short description (ours)."""

LOG_LEVELS = ("emergency", "alert", "critical", "error", "warning", "notice", "info", "debug", "protocol",
              "disabled")


def _fnv1a_32(name: str) -> int:
    h = 0x811C9DC5
    for c in name.encode():
        h = ((h ^ c) * 0x01000193) & 0xFFFFFFFF
    return h


def event_id(name: str, component: int = _PX4_COMPONENT) -> int:
    """The EVENT id PX4 gives the event ``name``."""
    return ((component & 0xFF) << 24) | (_fnv1a_32(name) & 0xFFFFFF)


_BY_ID: dict[int, str] = {event_id(n): n for n in KNOWN_EVENTS}


@dataclass(frozen=True)
class VehicleEvent:
    """One EVENT, decoded as far as the firmware's metadata is not needed."""

    t_us: int
    """The vehicle's boot time of the event (``event_time_boot_ms``)."""
    id: int
    name: str | None
    level: str
    """The external log level (what a user is meant to see)."""
    sequence: int
    arguments: bytes

    @property
    def text(self) -> str:
        if self.name is None:
            return f"PX4 event {self.id:#010x} ({self.level})"
        return f"{KNOWN_EVENTS[self.name]} [{self.name}] ({self.level})"

    @property
    def severe(self) -> bool:
        """Warning or worse: the kind of event that explains a refusal."""
        return self.level in LOG_LEVELS[:5]


def decode_event(msg: object) -> VehicleEvent:
    """A :class:`VehicleEvent` from a pymavlink EVENT message."""
    levels = int(msg.log_levels)  # type: ignore[attr-defined]
    ext = levels & 0x0F
    return VehicleEvent(int(msg.event_time_boot_ms) * 1000, int(msg.id),  # type: ignore[attr-defined]
                        _BY_ID.get(int(msg.id)), LOG_LEVELS[ext] if ext < len(LOG_LEVELS) else f"level {ext}",  # type: ignore[attr-defined]
                        int(msg.sequence), bytes(bytearray(msg.arguments)))  # type: ignore[attr-defined]
