"""ParamStore: the vehicle's PX4 parameters (from the profile, plus PX4 defaults it lacks), typed and
validated, with change listeners so that a set changes the controller at once.  Pure (no I/O)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

from firmware_profiles.schema import ParamValue

__all__ = ["PX4_DEFAULTS", "InvalidParamValueError", "ParamError", "ParamStore", "UnknownParamError"]


class ParamError(Exception):
    """Base class of parameter errors."""


class UnknownParamError(ParamError, KeyError):
    """No parameter of that name (a KeyError, so ``except KeyError`` works too)."""

    def __str__(self) -> str:
        return f"unknown parameter {self.args[0]!r}"


class InvalidParamValueError(ParamError, ValueError):
    """The value is not acceptable for the parameter (NaN/Inf, non-integer for an int32, out of range)."""


_F = "float"
_I = "int32"

PX4_DEFAULTS: dict[str, tuple[float, str, str]] = {
    # name: (PX4 v1.17 default, type, unit).  Used where the profile does not give the parameter.
    "MPC_XY_P": (0.95, _F, "(m/s)/m"),
    "MPC_Z_P": (1.0, _F, "(m/s)/m"),
    "MPC_XY_VEL_P_ACC": (1.8, _F, "(m/s^2)/(m/s)"),
    "MPC_XY_VEL_I_ACC": (0.4, _F, "(m/s^2)/m"),
    "MPC_XY_VEL_D_ACC": (0.2, _F, "(m/s^2)/(m/s^2)"),
    "MPC_Z_VEL_P_ACC": (4.0, _F, "(m/s^2)/(m/s)"),
    "MPC_Z_VEL_I_ACC": (2.0, _F, "(m/s^2)/m"),
    "MPC_Z_VEL_D_ACC": (0.0, _F, "(m/s^2)/(m/s^2)"),
    "MPC_THR_HOVER": (0.5, _F, "norm"),
    "MPC_THR_MIN": (0.12, _F, "norm"),
    "MPC_THR_MAX": (1.0, _F, "norm"),
    "MPC_THR_XY_MARG": (0.3, _F, "norm"),
    "MPC_TILTMAX_AIR": (45.0, _F, "deg"),
    "MPC_XY_VEL_MAX": (12.0, _F, "m/s"),
    "MPC_XY_CRUISE": (5.0, _F, "m/s"),
    "MPC_Z_VEL_MAX_UP": (3.0, _F, "m/s"),
    "MPC_Z_VEL_MAX_DN": (1.5, _F, "m/s"),
    "MPC_LAND_SPEED": (0.7, _F, "m/s"),
    "MPC_TKO_SPEED": (1.5, _F, "m/s"),
    "MPC_TKO_RAMP_T": (3.0, _F, "s"),
    "MPC_SPOOLUP_TIME": (1.0, _F, "s"),
    "MPC_VELD_LP": (5.0, _F, "Hz"),
    "MC_ROLL_P": (6.5, _F, "(rad/s)/rad"),
    "MC_PITCH_P": (6.5, _F, "(rad/s)/rad"),
    "MC_YAW_P": (2.8, _F, "(rad/s)/rad"),
    "MC_YAW_WEIGHT": (0.4, _F, "norm"),
    "MC_ROLLRATE_MAX": (220.0, _F, "deg/s"),
    "MC_PITCHRATE_MAX": (220.0, _F, "deg/s"),
    "MC_YAWRATE_MAX": (200.0, _F, "deg/s"),
    "MC_ROLLRATE_P": (0.15, _F, "norm"),
    "MC_ROLLRATE_I": (0.2, _F, "norm"),
    "MC_ROLLRATE_D": (0.003, _F, "norm"),
    "MC_ROLLRATE_FF": (0.0, _F, "norm"),
    "MC_ROLLRATE_K": (1.0, _F, "-"),
    "MC_PITCHRATE_P": (0.15, _F, "norm"),
    "MC_PITCHRATE_I": (0.2, _F, "norm"),
    "MC_PITCHRATE_D": (0.003, _F, "norm"),
    "MC_PITCHRATE_FF": (0.0, _F, "norm"),
    "MC_PITCHRATE_K": (1.0, _F, "-"),
    "MC_YAWRATE_P": (0.2, _F, "norm"),
    "MC_YAWRATE_I": (0.1, _F, "norm"),
    "MC_YAWRATE_D": (0.0, _F, "norm"),
    "MC_YAWRATE_FF": (0.0, _F, "norm"),
    "MC_YAWRATE_K": (1.0, _F, "-"),
    "MC_RR_INT_LIM": (0.3, _F, "norm"),
    "MC_PR_INT_LIM": (0.3, _F, "norm"),
    "MC_YR_INT_LIM": (0.3, _F, "norm"),
    "IMU_GYRO_CUTOFF": (40.0, _F, "Hz"),
    "IMU_DGYRO_CUTOFF": (30.0, _F, "Hz"),
    "THR_MDL_FAC": (0.0, _F, "norm"),
    "COM_OF_LOSS_T": (1.0, _F, "s"),
    "COM_OBL_RC_ACT": (0, _I, "enum"),
    "COM_DISARM_LAND": (2.0, _F, "s"),
    "COM_DISARM_PRFLT": (10.0, _F, "s"),
    "COM_RC_IN_MODE": (3, _I, "enum"),
    "NAV_RCL_ACT": (2, _I, "enum"),
    "NAV_DLL_ACT": (0, _I, "enum"),
    "LNDMC_Z_VEL_MAX": (0.5, _F, "m/s"),
    "LNDMC_XY_VEL_MAX": (1.5, _F, "m/s"),
    "LNDMC_LOW_T_THR": (0.3, _F, "norm"),
    "MIS_TAKEOFF_ALT": (2.5, _F, "m"),
    "RTL_RETURN_ALT": (60.0, _F, "m"),
    "RTL_DESCEND_ALT": (30.0, _F, "m"),
    "RTL_CONE_ANG": (45, _I, "deg"),
    "CAL_ACC0_ID": (1310988, _I, "device id"),
    "CAL_GYRO0_ID": (1310988, _I, "device id"),
    "CAL_MAG0_ID": (197388, _I, "device id"),
    "SYS_HITL": (0, _I, "enum"),
    "MAV_SYS_ID": (1, _I, "-"),
    "MAV_TYPE": (2, _I, "enum"),
}

_INT32_MIN = -(2**31)
_INT32_MAX = 2**31 - 1


class ParamStore:
    """Typed PX4 parameters in a stable order (sorted by name: the PARAM_VALUE index).

    ``get(name) -> ParamValue``; ``set(name, value) -> ParamValue`` validates (unknown name ->
    :class:`UnknownParamError`; NaN/Inf or a non-integer for an int32 -> :class:`InvalidParamValueError`)
    and notifies the listeners (the controller re-reads its gains); ``value(name)`` is the bare float.
    """

    def __init__(self, profile_params: Mapping[str, ParamValue] | None = None) -> None:
        merged: dict[str, ParamValue] = {
            name: ParamValue(name=name, value=float(v), type=t, unit=u, source="PX4 v1.17 default (simplant)")  # type: ignore[arg-type]
            for name, (v, t, u) in PX4_DEFAULTS.items()
        }
        for name, pv in (profile_params or {}).items():
            merged[name] = pv
        self._names: tuple[str, ...] = tuple(sorted(merged))
        self._index = {n: i for i, n in enumerate(self._names)}
        self._params = merged
        self._values: dict[str, float] = {n: float(p.value) for n, p in merged.items()}
        self._listeners: list[Callable[[str], None]] = []

    def names(self) -> tuple[str, ...]:
        return self._names

    def index(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise UnknownParamError(name) from None

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._params

    def get(self, name: str) -> ParamValue:
        try:
            return self._params[name]
        except KeyError:
            raise UnknownParamError(name) from None

    def value(self, name: str) -> float:
        try:
            return self._values[name]
        except KeyError:
            raise UnknownParamError(name) from None

    @property
    def values(self) -> Mapping[str, float]:
        """Live read-only view name -> float value (fast access for the control loops; do not mutate)."""
        return self._values

    def set(self, name: str, value: float) -> ParamValue:
        old = self.get(name)
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise InvalidParamValueError(f"{name}: value {value!r} is not a number") from None
        if not math.isfinite(v):
            raise InvalidParamValueError(f"{name}: value must be finite, got {value!r}")
        if old.type == "int32":
            if v != round(v) or not (_INT32_MIN <= v <= _INT32_MAX):
                raise InvalidParamValueError(f"{name}: int32 parameter needs an integer, got {value!r}")
            v = float(round(v))
        new = ParamValue(name=name, value=v, type=old.type, unit=old.unit, source=old.source)
        self._params[name] = new
        self._values[name] = v
        for cb in self._listeners:
            cb(name)
        return new

    def add_listener(self, callback: Callable[[str], None]) -> None:
        """``callback(name)`` after every successful set."""
        self._listeners.append(callback)
