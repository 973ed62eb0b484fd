"""The PX4 airframe and parameters that go with a profile in HIL (``simplant hil --print-params``; pure).

* Airframe: the profile's ``[px4_hil]`` ``sys_autostart`` / ``sim_model`` (default 10016 ``none_iris``: PX4
  SITL's generic quad for an external simulator: simulator_mavlink connects to TCP 4560, no SIH; a
  SYS_AUTOSTART of 0 or a ``sihsim_*`` airframe would start SIH instead, px4-rc.simulator).
* Geometry, derived from the profile: ``CA_AIRFRAME 0`` (multirotor), ``CA_ROTOR_COUNT``, per PX4 output j
  ``CA_ROTORj_PX/PY/PZ`` (m, FRD) and ``CA_ROTORj_KM`` (yaw moment / thrust, positive for CCW, PX4's
  control_allocator convention) of the rotor that output drives, axes when not straight up, and
  ``PWM_MAIN_FUNC(j+1) = 101 + j`` (Motor j+1 on output j+1).
* Tuning: the profile's ``[autopilot.params]`` that PX4 has (MPC_*, MC_*, THR_MDL_FAC, COM_*, ...: the same
  values simplant's own PX4 emulation flies with), without those the SITL start-up sets itself
  (SYS_AUTOSTART, MAV_SYS_ID, CAL_*_ID, SYS_HITL, MAV_TYPE), then ``[px4_hil.params]``.

Formats: ``env`` = ``export PX4_PARAM_NAME=VALUE`` lines (PX4 v1.17's rcS sets every ``PX4_PARAM_*``
variable at start-up), ``nsh`` = ``param set NAME VALUE`` (a Pixhawk's MAVLink console, HITL).
"""

from __future__ import annotations

from firmware_profiles import load_profile
from firmware_profiles.schema import ParamValue, Profile

from .bridge import default_px4_hil

__all__ = ["EXCLUDED_PARAMS", "format_params", "px4_params"]

EXCLUDED_PARAMS = ("SYS_AUTOSTART", "MAV_SYS_ID", "MAV_TYPE", "SYS_HITL", "CAL_ACC0_ID", "CAL_GYRO0_ID",
                   "CAL_MAG0_ID")
"""Set by PX4's SITL start-up itself (rcS: MAV_SYS_ID per instance, the simulated sensors' CAL_* ids)."""


def _num(v: float, ptype: str) -> str:
    return str(int(v)) if ptype == "int32" else f"{v:.9g}"


def px4_params(profile: str | Profile) -> list[ParamValue]:
    """Every PX4 parameter for the profile's HIL airframe, in the order printed (later entries win)."""
    p = load_profile(profile)
    hil = p.px4_hil or default_px4_hil(p)
    out: list[ParamValue] = []

    def add(name: str, value: float, ptype: str, unit: str, source: str) -> None:
        out.append(ParamValue(name=name, value=float(value), type=ptype, unit=unit, source=source))  # type: ignore[arg-type]

    n = p.geometry.n_rotors
    add("CA_AIRFRAME", 0, "int32", "enum (0 multirotor)", "derived: multirotor")
    add("CA_ROTOR_COUNT", n, "int32", "-", "derived: profile geometry")
    rotor_of_output = {o - 1: i for i, o in enumerate(hil.motor_outputs)}
    for j in range(n):
        r = p.geometry.rotors[rotor_of_output[j]]
        src = f"derived: profile rotor {rotor_of_output[j] + 1} on PX4 output {j + 1}"
        for axis, v in zip("XYZ", r.pos_frd_m):
            add(f"CA_ROTOR{j}_P{axis}", v, "float", "m", src)
        add(f"CA_ROTOR{j}_KM", r.yaw_sign * p.geometry.moment_ratio_m, "float", "N m/N", src + " (+ = CCW)")
        if tuple(r.axis_frd) != (0.0, 0.0, -1.0):
            for axis, v in zip("XYZ", r.axis_frd):
                add(f"CA_ROTOR{j}_A{axis}", v, "float", "-", src)
        add(f"PWM_MAIN_FUNC{j + 1}", 101 + j, "int32", "enum (101 + j: Motor j + 1)", src)
    for name, pv in p.autopilot.params.items():
        if name not in EXCLUDED_PARAMS:
            out.append(pv)
    out.extend(hil.params.values())
    return out


def format_params(profile: str | Profile, fmt: str = "env") -> str:
    """The text ``simplant hil --print-params`` prints."""
    if fmt not in ("env", "nsh"):
        raise ValueError(f"unknown params format {fmt!r} (env or nsh)")
    p = load_profile(profile)
    hil = p.px4_hil or default_px4_hil(p)
    final: dict[str, ParamValue] = {}
    for pv in px4_params(p):
        final.pop(pv.name, None)
        final[pv.name] = pv
    lines = [
        f"# PX4 v1.17 parameters for simplant hil --profile {p.name}",
        f"# airframe: PX4_SYS_AUTOSTART={hil.sys_autostart} (PX4_SIM_MODEL={hil.sim_model}; simulator_mavlink on TCP 4560, "
        "SIH off)",
        "# motor outputs: " + ", ".join(f"rotor {i + 1} <- output {o}" for i, o in enumerate(hil.motor_outputs)),
    ]
    if fmt == "env":
        lines.append(f"export PX4_SYS_AUTOSTART={hil.sys_autostart}")
    for pv in final.values():
        v = _num(pv.value, pv.type)
        lines.append(f"export PX4_PARAM_{pv.name}={v}" if fmt == "env" else f"param set {pv.name} {v}")
    return "\n".join(lines) + "\n"
