"""Controller template: copy this file to add a controller (then add its test; nothing else to edit).

A controller is a plain class with the :class:`flightsvc.control.base.Controller` shape and a module-level
``PLUGINS`` tuple; every module of ``flightsvc/control`` with one is registered (a package of your own
registers through the ``flightsvc.controllers`` entry-point group instead, naming the class or its
PluginInfo).  The spec string ``controller_template:kp_s2=5`` then builds it, the CLI lists it, and the
contract test (tests/test_controller_contract.py) runs over it.

This one is the smallest law that flies: a near-hover linear PD (small angles, FRD body, NED world).

* position:  a_d = acc_ref + kp (p_ref - p) + kd (v_ref - v)          (desired acceleration, NED)
* thrust:    f = m (g - a_d,z) / cos(roll) cos(pitch)                 (NED: up is -z)
* attitude:  pitch_d = -a_d,n / g, roll_d = a_d,e / g in the yaw-rotated frame (hover linearization)
* torques:   tau = J (k_att (angles_d - angles) - k_rate omega)        (per axis, N m)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, quat_to_euler, wrap_pi
from firmware_profiles.specs import Param, PluginInfo
from flightsvc.control.base import Reference, ThrustTorques, VehicleState  # absolute: the copy works anywhere
from flightsvc.control.model import nominal_vehicle


class TemplateController:
    """Near-hover PD position + attitude loop (the controller template), thrust + torques."""

    name = "controller_template"
    command_kind = ThrustTorques.kind  # what step() returns; see base.COMMAND_KINDS
    # rate_hz = 100.0                  # declare a rate if the law needs one (the runner then keeps it)
    # preview = PreviewRequest(step_s=0.1, count=10)   # ask for the reference ahead: step(..., preview=)
    PARAMS = (  # the spec keys: name (unit in the name), type, default, unit, help
        Param("kp_s2", float, 4.0, "1/s^2", "position gain", low=0.0),
        Param("kd_s", float, 3.0, "1/s", "velocity gain", low=0.0),
        Param("k_att_s2", float, 120.0, "1/s^2", "attitude gain", low=0.0),
        Param("k_rate_s", float, 20.0, "1/s", "body rate gain", low=0.0),
    )

    def __init__(self, profile: Any = None, *, kp_s2: float = 4.0, kd_s: float = 3.0, k_att_s2: float = 120.0,
                 k_rate_s: float = 20.0) -> None:
        # no I/O here: the profile gives the nominal vehicle (mass, inertia)
        self.vehicle = nominal_vehicle(profile)
        self.kp_s2, self.kd_s, self.k_att_s2, self.k_rate_s = float(kp_s2), float(kd_s), float(k_att_s2), \
            float(k_rate_s)
        self._last: dict[str, Any] = {}

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self._last = {}  # no integrators here; a law with some clears them now

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        m, J = self.vehicle.mass_kg, np.asarray(self.vehicle.inertia_diag_kg_m2, float)
        e_p = np.asarray(reference.pos_ned_m, float) - np.asarray(state.pos_ned_m, float)
        e_v = np.asarray(reference.vel_ned_m_s, float) - np.asarray(state.vel_ned_m_s, float)
        a_d = np.asarray(reference.acc_ned_m_s2, float) + self.kp_s2 * e_p + self.kd_s * e_v
        roll, pitch, yaw = quat_to_euler(np.asarray(state.q_frd2ned, float))
        thrust_n = m * (GRAVITY_M_S2 - a_d[2]) / (math.cos(roll) * math.cos(pitch))
        c, s = math.cos(yaw), math.sin(yaw)
        a_fwd, a_right = c * a_d[0] + s * a_d[1], -s * a_d[0] + c * a_d[1]  # NED -> heading frame
        att_d = np.array([a_right / GRAVITY_M_S2, -a_fwd / GRAVITY_M_S2, float(reference.yaw_rad)])
        e_att = np.array([att_d[0] - roll, att_d[1] - pitch, wrap_pi(att_d[2] - yaw)])
        torque = J * (self.k_att_s2 * e_att - self.k_rate_s * np.asarray(state.rates_frd_rad_s, float))
        self._last = {"pos_err_ned_m": e_p.tolist(), "att_err_rad": e_att.tolist(), "thrust_n": float(thrust_n)}
        return ThrustTorques(float(thrust_n), torque)

    def internals(self) -> Mapping[str, Any]:
        # JSON-able, NaN-free (the log refuses NaN): map non-finite numbers to None
        return {k: ([x if math.isfinite(x) else None for x in v] if isinstance(v, list)
                    else (v if math.isfinite(v) else None)) for k, v in self._last.items()}

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "kp_s2": self.kp_s2, "kd_s": self.kd_s, "k_att_s2": self.k_att_s2,
                "k_rate_s": self.k_rate_s, "mass_kg": self.vehicle.mass_kg}


# hidden: resolvable by name and run by the contract test, not listed (drop hidden=True in your copy)
PLUGINS = (PluginInfo("controller", TemplateController.name, TemplateController, TemplateController.PARAMS,
                      "near-hover PD (the controller template), thrust + torques", hidden=True),)
