"""PX4's custom mode encoding (``px4_custom_mode.h``): HEARTBEAT ``custom_mode = main << 16 | sub << 24``."""

from __future__ import annotations

MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7
MAIN_RATTITUDE = 8

SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6

SUB_POSCTL_ORBIT = 1

MAIN_NAMES = {MAIN_MANUAL: "MANUAL", MAIN_ALTCTL: "ALTCTL", MAIN_POSCTL: "POSCTL", MAIN_AUTO: "AUTO",
              MAIN_ACRO: "ACRO", MAIN_OFFBOARD: "OFFBOARD", MAIN_STABILIZED: "STABILIZED",
              MAIN_RATTITUDE: "RATTITUDE"}
AUTO_NAMES = {SUB_AUTO_READY: "READY", SUB_AUTO_TAKEOFF: "TAKEOFF", SUB_AUTO_LOITER: "LOITER",
              SUB_AUTO_MISSION: "MISSION", SUB_AUTO_RTL: "RTL", SUB_AUTO_LAND: "LAND", 7: "RTGS",
              8: "FOLLOW_TARGET", 9: "PRECLAND"}
POSCTL_NAMES = {SUB_POSCTL_ORBIT: "ORBIT"}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT ``custom_mode`` of a PX4 main / sub mode."""
    return (int(main_mode) << 16) | (int(sub_mode) << 24)


def px4_mode_parts(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a HEARTBEAT ``custom_mode``."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode_label(main_mode: int, sub_mode: int) -> str:
    """PX4's name of a main / sub mode: ``OFFBOARD``, ``AUTO_LOITER``, ``POSCTL_ORBIT``; ``MAIN9``,
    ``AUTO_SUB12`` for numbers PX4 does not define (the sub mode counts only under AUTO and POSCTL)."""
    name = MAIN_NAMES.get(main_mode, f"MAIN{main_mode}")
    if main_mode == MAIN_AUTO:
        return name + "_" + AUTO_NAMES.get(sub_mode, f"SUB{sub_mode}")
    if main_mode == MAIN_POSCTL and sub_mode:
        return name + "_" + POSCTL_NAMES.get(sub_mode, f"SUB{sub_mode}")
    return name


def px4_mode_name(custom_mode: int | None) -> str:
    """:func:`px4_mode_label` of a HEARTBEAT ``custom_mode`` (``UNKNOWN`` for None)."""
    if custom_mode is None:
        return "UNKNOWN"
    return px4_mode_label(*px4_mode_parts(custom_mode))


def px4_same_mode(custom_mode: int, main_mode: int, sub_mode: int) -> bool:
    """Whether ``custom_mode`` is that main mode (and that sub mode, under AUTO)."""
    main, sub = px4_mode_parts(custom_mode)
    return main == main_mode and (main_mode != MAIN_AUTO or sub == sub_mode)
