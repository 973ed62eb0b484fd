"""Pure controllers (no I/O, no clock) and their registry.

``make_controller(name, profile, **params)`` builds one; ``CONTROLLERS`` maps names to classes.  Every
controller implements :class:`flightsvc.control.base.Controller`.
"""

from __future__ import annotations

from typing import Any

from .base import (
    AttitudeThrust,
    Command,
    Controller,
    PositionTarget,
    RatesThrust,
    Reference,
    ThrustTorques,
    VehicleState,
)
from .lqr import Lqi, Lqr
from .model import PAPER_VEHICLE, NominalVehicle
from .pid import CascadedPid
from .px4 import Px4Baseline

CONTROLLERS: dict[str, type] = {
    "px4": Px4Baseline,
    "pid": CascadedPid,
    "lqr": Lqr,
    "lqi": Lqi,
}


class UnknownControllerError(ValueError):
    """Unknown controller name (the message lists the known ones)."""


def make_controller(name: str, profile: Any = None, **params: Any) -> Controller:
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise UnknownControllerError(
            f"unknown controller {name!r} (known: {', '.join(sorted(CONTROLLERS))})") from None
    return cls(profile, **params)


__all__ = [
    "CONTROLLERS",
    "PAPER_VEHICLE",
    "AttitudeThrust",
    "CascadedPid",
    "Command",
    "Controller",
    "Lqi",
    "Lqr",
    "NominalVehicle",
    "PositionTarget",
    "Px4Baseline",
    "RatesThrust",
    "Reference",
    "ThrustTorques",
    "UnknownControllerError",
    "VehicleState",
    "make_controller",
]
