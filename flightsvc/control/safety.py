"""Safety filters: a plug-in kind that wraps any controller whose command kind it understands.

A :class:`SafetyFilter` sees the controller's command and returns the command to send (the same object when
it does not act).  Optional stages a filter may add (``cbf`` does): ``bind(controller)`` (called once by
:class:`Filtered`; raise ValueError to refuse a controller), ``filter_reference(state, reference, dt_s)``
(the reference the controller then tracks) and ``filter_force(state, reference, force_ned_n, dt_s)``, used
with a controller that has a force stage (``nominal_force_ned_n`` + ``command_for_force``).  :func:`with_safety` composes a controller and a filter into one controller (the runner
needs no special case); the filter's internals are logged under ``safety`` in the controller's record.

``altitude_band``: keeps the altitude between ``min_alt_m`` and ``max_alt_m`` by clipping the collective
thrust, a second-order exponential control barrier function (Nguyen & Sreenath, "Exponential Control
Barrier Functions for Enforcing High Relative-Degree Safety-Critical Constraints", ACC 2016): for
``h = max_alt_m - alt`` the condition ``h'' + k_d h' + k_p h >= 0`` bounds the upward acceleration,
``a_up <= k_p (max_alt_m - alt) - k_d climb_m_s`` (and ``a_up >= k_p (min_alt_m - alt) - k_d climb_m_s`` for
the floor), and ``a_up = f R_33 / m - g`` turns that into a thrust interval.  The floor wins a conflict.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned
from firmware_profiles.specs import Param, PluginInfo

from .base import AttitudeThrust, Command, Reference, ThrustTorques, VehicleState
from .cascade import plain
from .model import nominal_vehicle


@runtime_checkable
class SafetyFilter(Protocol):
    """Constructed with the vehicle profile and keyword parameters; pure, no I/O."""

    name: str
    command_kinds: frozenset[str]
    """The command kinds it can filter (a controller of another kind is refused)."""

    def reset(self, state: VehicleState, reference: Reference) -> None: ...

    def filter(self, state: VehicleState, reference: Reference, command: Command, dt_s: float) -> Command:
        """The command to send instead of ``command`` (``command`` itself when it is safe)."""
        ...

    def internals(self) -> Mapping[str, Any]:
        """JSON-able: at least ``acted`` (bool, this step)."""
        ...

    def config(self) -> Mapping[str, Any]: ...


class Filtered:
    """A controller followed by a safety filter; itself a controller of the same command kind."""

    def __init__(self, controller: Any, safety: Any) -> None:
        if controller.command_kind not in safety.command_kinds:
            raise ValueError(f"safety filter {safety.name!r} understands {', '.join(sorted(safety.command_kinds))} "
                             f"commands; controller {controller.name!r} commands {controller.command_kind!r}")
        self.controller = controller
        self.safety = safety
        bind = getattr(safety, "bind", None)  # a filter that needs to know the controller (cbf: its mode)
        if callable(bind):
            bind(controller)
        # optional stages (cbf): a reference filter before the controller, a force filter between a force-stage
        # controller's nominal force and its command
        self._filter_reference = getattr(safety, "filter_reference", None)
        force = getattr(safety, "filter_force", None)
        self._filter_force = force if callable(force) and callable(getattr(controller, "nominal_force_ned_n", None)) \
            and callable(getattr(controller, "command_for_force", None)) else None
        self.name = f"{controller.name}+{safety.name}"
        self.command_kind = controller.command_kind
        for attr in ("rate_hz", "preview"):  # the controller's declarations hold for the pair
            if getattr(controller, attr, None) is not None:
                setattr(self, attr, getattr(controller, attr))

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.controller.reset(state, reference)
        self.safety.reset(state, reference)

    def step(self, state: VehicleState, reference: Reference, dt_s: float, **kw: Any) -> Command:
        if self._filter_reference is not None:
            reference = self._filter_reference(state, reference, dt_s)
        if self._filter_force is not None:
            c = self.controller
            force = self._filter_force(state, reference, c.nominal_force_ned_n(state, reference, dt_s, **kw), dt_s)
            cmd = c.command_for_force(state, reference, force, dt_s)
        else:
            cmd = self.controller.step(state, reference, dt_s, **kw)
        return self.safety.filter(state, reference, cmd, dt_s)

    def internals(self) -> Mapping[str, Any]:
        return {**self.controller.internals(), "safety": dict(self.safety.internals())}

    def config(self) -> Mapping[str, Any]:
        return {**self.controller.config(), "safety": dict(self.safety.config())}


def with_safety(controller: Any, safety: Any | None) -> Any:
    """``controller`` wrapped by ``safety`` (None: the controller itself)."""
    return controller if safety is None else Filtered(controller, safety)


class AltitudeBand:
    """Altitude band (exponential CBF on the collective thrust): keeps min_alt_m <= altitude <= max_alt_m."""

    name = "altitude_band"
    command_kinds = frozenset({ThrustTorques.kind, AttitudeThrust.kind})
    PARAMS = (
        Param("min_alt_m", float, None, "m", "floor, altitude above the NED origin (none: no floor)", optional=True),
        Param("max_alt_m", float, None, "m", "ceiling (none: no ceiling)", optional=True),
        Param("kp_s2", float, 4.0, "1/s^2", "barrier gain k_p", low=0.0),
        Param("kd_s", float, 4.0, "1/s", "barrier gain k_d", low=0.0),
        Param("min_cos_tilt", float, 0.3, "", "below this R_33 the thrust is left alone", low=0.0),
    )

    def __init__(self, profile: Any = None, *, min_alt_m: float | None = None, max_alt_m: float | None = None,
                 kp_s2: float = 4.0, kd_s: float = 4.0, min_cos_tilt: float = 0.3) -> None:
        if min_alt_m is None and max_alt_m is None:
            raise ValueError("altitude_band: give min_alt_m and/or max_alt_m")
        if min_alt_m is not None and max_alt_m is not None and not min_alt_m < max_alt_m:
            raise ValueError(f"altitude_band: min_alt_m={min_alt_m} must be below max_alt_m={max_alt_m}")
        self.mass_kg = nominal_vehicle(profile).mass_kg
        self.min_alt_m = None if min_alt_m is None else float(min_alt_m)
        self.max_alt_m = None if max_alt_m is None else float(max_alt_m)
        self.kp_s2, self.kd_s, self.min_cos_tilt = float(kp_s2), float(kd_s), float(min_cos_tilt)
        self.acted_steps = 0
        self._last: dict[str, Any] = {"acted": False}

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.acted_steps = 0
        self._last = {"acted": False}

    def thrust_interval_n(self, alt_m: float, climb_m_s: float, cos_tilt: float) -> tuple[float, float]:
        """(lowest, highest) collective thrust keeping the barrier conditions, N."""
        m, g = self.mass_kg, GRAVITY_M_S2
        lo, hi = 0.0, np.inf
        if self.max_alt_m is not None:
            a_up_max = self.kp_s2 * (self.max_alt_m - alt_m) - self.kd_s * climb_m_s
            hi = max(0.0, m * (g + a_up_max) / cos_tilt)
        if self.min_alt_m is not None:
            a_up_min = self.kp_s2 * (self.min_alt_m - alt_m) - self.kd_s * climb_m_s
            lo = max(0.0, m * (g + a_up_min) / cos_tilt)
        return lo, max(lo, hi)  # the floor wins a conflict

    def filter(self, state: VehicleState, reference: Reference, command: Command, dt_s: float) -> Command:
        assert isinstance(command, ThrustTorques | AttitudeThrust)
        q = command.q_frd2ned if isinstance(command, AttitudeThrust) else state.q_frd2ned
        cos_tilt = float(R_frd2ned(np.asarray(q, float))[2, 2])
        alt_m = -float(state.pos_ned_m[2])
        climb_m_s = -float(state.vel_ned_m_s[2])
        thrust = float(command.thrust_n)
        self._last = {"acted": False, "alt_m": alt_m, "thrust_in_n": thrust}
        if not (np.isfinite(cos_tilt) and np.isfinite(alt_m) and np.isfinite(climb_m_s) and np.isfinite(thrust)) \
                or cos_tilt < self.min_cos_tilt:
            return command  # nothing sensible to enforce (a non-finite command falls back in the runner)
        lo, hi = self.thrust_interval_n(alt_m, climb_m_s, cos_tilt)
        out = min(max(thrust, lo), hi)
        self._last.update({"thrust_lo_n": lo, "thrust_hi_n": hi if np.isfinite(hi) else None, "thrust_out_n": out})
        if out == thrust:
            return command
        self.acted_steps += 1
        self._last["acted"] = True
        return dataclasses.replace(command, thrust_n=out)

    def internals(self) -> Mapping[str, Any]:
        return plain({**self._last, "acted_steps": self.acted_steps})

    def config(self) -> Mapping[str, Any]:
        return {"safety_filter": self.name, "min_alt_m": self.min_alt_m, "max_alt_m": self.max_alt_m,
                "kp_s2": self.kp_s2, "kd_s": self.kd_s, "min_cos_tilt": self.min_cos_tilt}


PLUGINS = (PluginInfo("safety filter", AltitudeBand.name, AltitudeBand, AltitudeBand.PARAMS,
                      "altitude band (exponential CBF): clips the collective thrust of thrust + torques or "
                      "attitude + thrust commands", extra={"command_kinds": AltitudeBand.command_kinds}),)
