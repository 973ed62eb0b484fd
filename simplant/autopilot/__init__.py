"""simplant's onboard autopilot: the PX4 cascade (px4_control), the Crazyflie PID (crazyflie_pid), the
commander with its land detector (commander) and the parameter store (params).  Pure: no I/O."""

from .commander import Commander, Directive, LandDetector, OffboardSetpoint, custom_mode, mode_name
from .params import InvalidParamValueError, ParamError, ParamStore, UnknownParamError

__all__ = [
    "Commander",
    "Directive",
    "InvalidParamValueError",
    "LandDetector",
    "OffboardSetpoint",
    "ParamError",
    "ParamStore",
    "UnknownParamError",
    "custom_mode",
    "mode_name",
]
