"""Load and validate vehicle profiles from TOML (pure apart from reading the file with :mod:`tomllib`).

``load_profile(name_or_path)`` takes a profile name (``"crazyflie21"``, a file in
``firmware_profiles/data/``) or a path to a TOML file, and returns a frozen :class:`~.schema.Profile`.
Every problem is a :class:`ProfileError` (a ``ValueError``) whose message names the file, the dotted key
and what was expected, e.g.::

    crazyflie21.toml: vehicle.mass_kg: expected a number > 0, got -1.0

TOML format (schema_version 1)
------------------------------

* Units: every numeric key carries its unit in its name (``mass_kg``, ``time_constant_s``,
  ``linear_n_per_m_s``); where the name cannot (controller gains, PX4 parameters, raw commands) the
  value table has a ``unit`` string beside it.
* Values and sources: a numeric parameter is an inline table
  ``mass_kg = { value = 0.027, source = "Foerster 2015, Table 2" }`` (optional ``unit``); a bare number
  is accepted and recorded without a source.  Sources of values chosen without a paper start with
  ``"chosen: <reason>"``; values derived by the loader get ``"derived: <how>"``.  All sources end up in
  ``Profile.sources`` keyed by dotted key.
* Any table may hold ``note = "..."`` (free text, ignored).  Every other unknown key is an error.
* Tables::

    schema_version = 1
    [vehicle]            name, description, mass_kg, inertia_kg_m2 (3x3, FRD, about the CoM),
                         [max_total_thrust_n (checked against the curve)], [max_torque_nm (3)]
    [geometry]           frame = "quad_x" | "quad_plus" | "custom", moment_ratio_m (yaw N m per N),
                         for quad_x/quad_plus: arm_length_m (hub to centre) or arm_x_m + arm_y_m
                         (quad_x only: half distance front-rear / left-right), [rotor_z_m],
                         for custom: [[geometry.rotor]] entries with pos_frd_m, direction ("cw"/"ccw"),
                         [axis_frd]; rotors in the autopilot's motor order.
    [plant.motor]        time_constant_s, max_speed_rad_s, [thrust_coefficient_n_s2]
                         (k_f is derived from the curve as T_max / w_max^2; when given it must agree)
    [plant.command]      raw_unit ("crazyflie_u16" | "pwm_us" | "normalized"), raw_min, raw_max,
                         idle_raw, thrust_poly_raw_n (ascending powers of raw, thrust in N)
    [plant.drag]         linear_n_per_m_s (3), quadratic_n_per_m2_s2 (3), angular_damping_nm_per_rad_s (3)
    [plant]              [battery_cells] (int, 0 = no battery model)
    [sensors]            pos_noise_m, vel_noise_m_s, att_noise_rad, gyro_noise_rad_s, accel_noise_m_s2,
                         [gyro_bias_rad_s (3)], [accel_bias_m_s2 (3)]
    [autopilot]          kind ("px4" | "crazyflie"), [position_rate_hz], [attitude_rate_hz], [rate_rate_hz]
    [autopilot.params]   NAME = { value, type = "float" | "int32", unit, source }
    [autopilot.crazyflie]  (kind = "crazyflie" only) rate_hz and the firmware's PID gains,
                         each { value, unit, source }
    [sim]                [physics_rate_hz]
    [px4_hil]            (optional; ``simplant hil``) sim_model, sys_autostart, motor_outputs (the PX4
                         output 1..n driving each rotor, profile order), [imu_rate_hz], [gps_rate_hz],
                         [mag_rate_hz], [baro_rate_hz]
    [px4_hil.params]     NAME = { value, type, unit, source } (extra PX4 parameters for the HIL airframe)
    [arm]                (optional, the Delta arm of firmware_profiles.delta_arm) r_f_m, r_m_m, l_u_m,
                         l_l_m, origin_frd_m (3), rotation_arm2frd (3x3), joint_min_rad, joint_max_rad,
                         home_pos_arm_m (3), mass_base_kg, mass_upper_link_kg, mass_lower_link_kg,
                         mass_platform_kg, [payload_kg]; [arm.servo] model, natural_freq_rad_s, damping,
                         max_speed_rad_s, stall_torque_nm.  vehicle.mass_kg/inertia_kg_m2 then describe
                         the whole vehicle (arm at home, no payload); the base must keep a positive mass and
                         a positive definite inertia.

Geometry generation (PX4 motor order, FRD, thrust along -z):

* ``quad_x``: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW (PX4 4001 / SIH).
* ``quad_plus``: 1 right CCW, 2 left CCW, 3 front CW, 4 rear CW (PX4 quad +).

Validation: missing keys, wrong types, out-of-range values (mass > 0, inertia symmetric positive
definite with I1 + I2 >= I3, time constants > 0, raw_max > raw_min, idle_raw in [raw_min, raw_max),
thrust curve monotonic increasing on [idle, raw_max], total thrust above the weight, k_f consistent with
T_max = k_f w_max^2, rotors non-empty, unit axes, effectiveness matrix of full rank 4, loop rates that
divide the physics rate, PX4 parameter names and types (int32 values integral), non-negative noises and
drag), unknown keys.
"""

from __future__ import annotations

import marshal
import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .delta_arm import DeltaArm
from .schema import (
    GRAVITY_M_S2,
    Autopilot,
    CommandCurve,
    CrazyflieGains,
    Drag,
    Geometry,
    MotorModel,
    ParamValue,
    Plant,
    Profile,
    Px4Hil,
    Rotor,
    SensorNoise,
    Sim,
    VehicleInfo,
)

__all__ = ["DATA_DIR", "ProfileError", "list_profiles", "load_profile", "profile_path"]

DATA_DIR = Path(__file__).resolve().parent / "data"
SCHEMA_VERSION = 1

RAW_UNITS = ("crazyflie_u16", "pwm_us", "normalized")
_PARAM_NAME = re.compile(r"[A-Z][A-Z0-9_]*")
FRAMES = ("quad_x", "quad_plus", "custom")

# (x sign, y sign, direction) in PX4's motor order, FRD.
_QUAD_X = ((1.0, 1.0, "ccw"), (-1.0, -1.0, "ccw"), (1.0, -1.0, "cw"), (-1.0, 1.0, "cw"))
_QUAD_PLUS = ((0.0, 1.0, "ccw"), (0.0, -1.0, "ccw"), (1.0, 0.0, "cw"), (-1.0, 0.0, "cw"))

CRAZYFLIE_GAIN_KEYS = tuple(
    f"{axis}_{term}"
    for axis in ("roll", "pitch", "yaw", "rollrate", "pitchrate", "yawrate")
    for term in ("kp", "ki", "kd")
)


class ProfileError(ValueError):
    """A profile file is missing, unreadable or invalid.  The message names the file and the dotted key."""

    def __init__(self, file: str, key: str, expected: str) -> None:
        self.file = file
        self.key = key
        self.expected = expected
        where = f"{file}: {key}: " if key else f"{file}: "
        super().__init__(where + expected)


_MISSING: Any = object()


def _describe(v: Any) -> str:
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, list):
        return f"an array of length {len(v)}"
    return f"{type(v).__name__} {v!r}"


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


class _Table:
    """One TOML table being read: tracks the keys consumed (for the unknown-key check), the dotted path,
    and collects sources."""

    def __init__(self, file: str, data: Mapping[str, Any], prefix: str, sources: dict[str, str]) -> None:
        self.file = file
        self.data = data
        self.prefix = prefix
        self.sources = sources
        self.used: set[str] = {"note"}
        if "note" in data and not isinstance(data["note"], str):
            raise self.error("note", f"expected a string, got {_describe(data['note'])}")

    def key(self, k: str) -> str:
        return f"{self.prefix}.{k}" if self.prefix else k

    def error(self, k: str, expected: str) -> ProfileError:
        return ProfileError(self.file, self.key(k), expected)

    def has(self, k: str) -> bool:
        return k in self.data

    def raw(self, k: str, default: Any = _MISSING) -> Any:
        self.used.add(k)
        if k not in self.data:
            if default is _MISSING:
                raise self.error(k, "missing required key")
            return default
        return self.data[k]

    def sub(self, k: str, *, required: bool = True) -> _Table | None:
        v = self.raw(k, _MISSING if required else None)
        if v is None:
            return None
        if not isinstance(v, dict):
            raise self.error(k, f"expected a table, got {_describe(v)}")
        return _Table(self.file, v, self.key(k), self.sources)

    def string(self, k: str, *, choices: tuple[str, ...] | None = None, default: Any = _MISSING) -> str:
        v = self.raw(k, default)
        if not isinstance(v, str):
            raise self.error(k, f"expected a string, got {_describe(v)}")
        if choices is not None and v not in choices:
            raise self.error(k, f"expected one of {', '.join(choices)}, got {v!r}")
        return v

    def integer(self, k: str, *, ge: int | None = None, default: Any = _MISSING) -> int:
        v = self._unwrap(k, self.raw(k, default))
        if not isinstance(v, int) or isinstance(v, bool):
            raise self.error(k, f"expected an integer, got {_describe(v)}")
        if ge is not None and v < ge:
            raise self.error(k, f"expected an integer >= {ge}, got {v}")
        return v

    def _unwrap(self, k: str, v: Any, *, need_unit: bool = False) -> Any:
        """Value of a bare value or of ``{ value, source, unit }``; records the source."""
        if isinstance(v, dict):
            allowed = {"value", "source", "unit", "note"}
            extra = sorted(set(v) - allowed)
            if extra:
                raise self.error(f"{k}.{extra[0]}", "unknown key (a value table holds value, source, unit)")
            if "value" not in v:
                raise self.error(f"{k}.value", "missing required key")
            src = v.get("source", "")
            if not isinstance(src, str):
                raise self.error(f"{k}.source", f"expected a string, got {_describe(src)}")
            unit = v.get("unit", None)
            if unit is not None and not isinstance(unit, str):
                raise self.error(f"{k}.unit", f"expected a string, got {_describe(unit)}")
            if need_unit and not unit:
                raise self.error(f"{k}.unit", "missing required key (the key name carries no unit)")
            if src:
                self.sources[self.key(k)] = src
            return v["value"]
        if need_unit:
            raise self.error(k, "expected a table { value, unit, source } (the key name carries no unit)")
        return v

    def unit_of(self, k: str) -> str:
        v = self.data.get(k)
        return v.get("unit", "") if isinstance(v, dict) else ""

    def number(
        self,
        k: str,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
        default: Any = _MISSING,
        need_unit: bool = False,
    ) -> float:
        raw = self.raw(k, default)
        if raw is default and default is not _MISSING:
            return raw
        v = self._unwrap(k, raw, need_unit=need_unit)
        if not _is_number(v):
            raise self.error(k, f"expected a number, got {_describe(v)}")
        v = float(v)
        if not math.isfinite(v):
            raise self.error(k, f"expected a finite number, got {v}")
        if gt is not None and not v > gt:
            raise self.error(k, f"expected a number > {gt:g}, got {v:g}")
        if ge is not None and not v >= ge:
            raise self.error(k, f"expected a number >= {ge:g}, got {v:g}")
        if le is not None and not v <= le:
            raise self.error(k, f"expected a number <= {le:g}, got {v:g}")
        return v

    def vector(self, k: str, n: int | None = 3, *, ge: float | None = None, default: Any = _MISSING) -> tuple:
        raw = self.raw(k, default)
        if raw is default and default is not _MISSING:
            return raw
        v = self._unwrap(k, raw)
        if not isinstance(v, list) or (n is not None and len(v) != n) or (n is None and len(v) == 0):
            want = f"an array of {n} numbers" if n is not None else "a non-empty array of numbers"
            raise self.error(k, f"expected {want}, got {_describe(v)}")
        out = []
        for i, x in enumerate(v):
            if not _is_number(x) or not math.isfinite(float(x)):
                raise self.error(f"{k}[{i}]", f"expected a finite number, got {_describe(x)}")
            if ge is not None and float(x) < ge:
                raise self.error(f"{k}[{i}]", f"expected a number >= {ge:g}, got {float(x):g}")
            out.append(float(x))
        return tuple(out)

    def matrix3(self, k: str) -> tuple[tuple[float, float, float], ...]:
        v = self._unwrap(k, self.raw(k))
        if not isinstance(v, list) or len(v) != 3:
            raise self.error(k, f"expected a 3x3 array of numbers, got {_describe(v)}")
        rows = []
        for i, row in enumerate(v):
            if not isinstance(row, list) or len(row) != 3:
                raise self.error(f"{k}[{i}]", f"expected an array of 3 numbers, got {_describe(row)}")
            r = []
            for j, x in enumerate(row):
                if not _is_number(x) or not math.isfinite(float(x)):
                    raise self.error(f"{k}[{i}][{j}]", f"expected a finite number, got {_describe(x)}")
                r.append(float(x))
            rows.append(tuple(r))
        return tuple(rows)

    def finish(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.error(extra[0], "unknown key")


def profile_path(name_or_path: str | Path) -> Path:
    """Path of a profile given by name (a file in ``data/``) or by path."""
    s = str(name_or_path)
    if isinstance(name_or_path, Path) or s.endswith(".toml") or "/" in s or "\\" in s:
        return Path(name_or_path)
    return DATA_DIR / f"{s}.toml"


def list_profiles() -> list[str]:
    """Names of the bundled profiles, sorted."""
    return sorted(p.stem for p in DATA_DIR.glob("*.toml"))


def load_profile(name_or_path: str | Path | Profile) -> Profile:
    """Load, validate and return one profile (see the module docstring for the format).  An already
    loaded :class:`Profile` is returned as is."""
    if isinstance(name_or_path, Profile):
        return name_or_path
    path = profile_path(name_or_path)
    file = path.name
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        known = ", ".join(list_profiles())
        raise ProfileError(str(path), "", f"no such profile file (bundled profiles: {known})") from None
    except OSError as e:
        raise ProfileError(str(path), "", f"cannot read the file: {e}") from None
    return parse_profile(_parse_toml(text, file), file=file, path=str(path))


_TOML_CACHE: dict[bytes, bytes] = {}
"""File bytes -> its parsed TOML document, marshalled: a campaign loads the same profile two or three times
per run (service, vehicle), and unmarshalling is ~30x cheaper than parsing; each call gets fresh objects."""


def _parse_toml(text: bytes, file: str) -> dict[str, Any]:
    blob = _TOML_CACHE.get(text)
    if blob is not None:
        return marshal.loads(blob)  # type: ignore[no-any-return]
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ProfileError(file, "", f"not valid TOML: {e}") from None
    try:
        blob = marshal.dumps(data)
    except ValueError:  # a TOML date or time: not marshallable, parsed every time
        return data
    if len(_TOML_CACHE) >= 64:
        _TOML_CACHE.clear()
    _TOML_CACHE[text] = blob
    return data


def parse_profile(data: Mapping[str, Any], *, file: str = "<memory>", path: str = "") -> Profile:
    """Build a :class:`Profile` from an already parsed TOML document (pure)."""
    sources: dict[str, str] = {}
    root = _Table(file, data, "", sources)
    version = root.integer("schema_version")
    if version != SCHEMA_VERSION:
        raise root.error("schema_version", f"expected {SCHEMA_VERSION}, got {version}")

    plant_t = _req(root.sub("plant"))
    command = _command(_req(plant_t.sub("command")))
    geometry = _geometry(_req(root.sub("geometry")))
    vehicle = _vehicle(_req(root.sub("vehicle")), geometry, command)
    plant = _plant(plant_t, command)
    sensors = _sensors(_req(root.sub("sensors")))
    autopilot = _autopilot(_req(root.sub("autopilot")))
    arm_t = root.sub("arm", required=False)
    arm = _arm(arm_t, vehicle) if arm_t is not None else None
    sim_t = root.sub("sim", required=False)
    sim = Sim()
    if sim_t is not None:
        sim = Sim(physics_rate_hz=sim_t.number("physics_rate_hz", gt=0.0, default=1000.0))
        sim_t.finish()
    hil_t = root.sub("px4_hil", required=False)
    px4_hil = _px4_hil(hil_t, geometry, sim) if hil_t is not None else None
    root.finish()

    _check_allocation(file, geometry)
    _check_hover(file, vehicle, geometry, command)
    _check_rates(file, sim, autopilot)
    return Profile(
        vehicle=vehicle,
        geometry=geometry,
        plant=plant,
        sensors=sensors,
        autopilot=autopilot,
        sim=sim,
        sources=dict(sorted(sources.items())),
        path=path,
        px4_hil=px4_hil,
        arm=arm,
    )


# ---------------------------------------------------------------------------------------------- sections


def _req(t: _Table | None) -> _Table:
    assert t is not None  # sub(required=True) raises instead of returning None
    return t


def _command(t: _Table) -> CommandCurve:
    raw_unit = t.string("raw_unit", choices=RAW_UNITS)
    raw_min = t.number("raw_min")
    raw_max = t.number("raw_max")
    if not raw_max > raw_min:
        raise t.error("raw_max", f"expected raw_max > raw_min ({raw_min:g}), got {raw_max:g}")
    idle_raw = t.number("idle_raw")
    if not raw_min <= idle_raw < raw_max:
        raise t.error(
            "idle_raw", f"expected raw_min <= idle_raw < raw_max ({raw_min:g}..{raw_max:g}), got {idle_raw:g}"
        )
    poly = t.vector("thrust_poly_raw_n", None)
    t.finish()
    # Monotonic increasing on [idle, raw_max] and positive thrust at the top.
    raw = np.linspace(idle_raw, raw_max, 2049)
    thrust = np.polynomial.polynomial.polyval(raw, poly)
    if not np.all(np.diff(thrust) > 0.0):
        bad = raw[1:][np.diff(thrust) <= 0.0][0]
        raise t.error(
            "thrust_poly_raw_n",
            f"expected thrust increasing monotonically on [idle_raw, raw_max] = [{idle_raw:g}, {raw_max:g}], "
            f"it does not at raw = {bad:g}",
        )
    if not thrust[-1] > 0.0:
        raise t.error("thrust_poly_raw_n", f"expected positive thrust at raw_max, got {thrust[-1]:g} N")
    return CommandCurve(
        raw_unit=raw_unit, raw_min=raw_min, raw_max=raw_max, thrust_poly_raw_n=poly, idle_raw=idle_raw
    )


def _geometry(t: _Table) -> Geometry:
    frame = t.string("frame", choices=FRAMES)
    moment_ratio_m = t.number("moment_ratio_m", gt=0.0)
    rotors: list[Rotor] = []
    if frame == "custom":
        entries = t.raw("rotor")
        if not isinstance(entries, list) or not entries:
            raise t.error(
                "rotor", f"expected a non-empty array of [[geometry.rotor]] tables, got {_describe(entries)}"
            )
        for i, e in enumerate(entries):
            if not isinstance(e, dict):
                raise t.error(f"rotor[{i}]", f"expected a table, got {_describe(e)}")
            r = _Table(t.file, e, t.key(f"rotor[{i}]"), t.sources)
            pos = r.vector("pos_frd_m")
            direction = r.string("direction", choices=("cw", "ccw"))
            axis = r.vector("axis_frd", default=(0.0, 0.0, -1.0))
            n = math.sqrt(sum(a * a for a in axis))
            if abs(n - 1.0) > 1e-6:
                raise r.error("axis_frd", f"expected a unit vector, got norm {n:g}")
            r.finish()
            rotors.append(Rotor(pos_frd_m=pos, direction=direction, axis_frd=axis))  # type: ignore[arg-type]
    else:
        if t.has("rotor"):
            t.raw("rotor")
            raise t.error("rotor", f'explicit rotors need frame = "custom", got frame = {frame!r}')
        z = t.number("rotor_z_m", default=0.0)
        if t.has("arm_length_m"):
            if t.has("arm_x_m") or t.has("arm_y_m"):
                t.raw("arm_x_m", None)
                raise t.error("arm_x_m", "give either arm_length_m or arm_x_m + arm_y_m, not both")
            arm = t.number("arm_length_m", gt=0.0)
            ax = ay = arm / math.sqrt(2.0) if frame == "quad_x" else arm
        elif frame == "quad_x" and (t.has("arm_x_m") or t.has("arm_y_m")):
            ax = t.number("arm_x_m", gt=0.0)
            ay = t.number("arm_y_m", gt=0.0)
        else:
            alt = " (or arm_x_m + arm_y_m for quad_x)" if frame == "quad_x" else ""
            raise t.error("arm_length_m", f"missing required key{alt}")
        layout = _QUAD_X if frame == "quad_x" else _QUAD_PLUS
        for sx, sy, direction in layout:
            rotors.append(Rotor(pos_frd_m=(sx * ax + 0.0, sy * ay + 0.0, z), direction=direction))  # type: ignore[arg-type]
    t.finish()
    return Geometry(frame=frame, rotors=tuple(rotors), moment_ratio_m=moment_ratio_m)


def _vehicle(t: _Table, geometry: Geometry, command: CommandCurve) -> VehicleInfo:
    name = t.string("name")
    if not name:
        raise t.error("name", "expected a non-empty string")
    description = t.string("description")
    mass_kg = t.number("mass_kg", gt=0.0)
    inertia = t.matrix3("inertia_kg_m2")
    J = np.array(inertia)
    if not np.allclose(J, J.T, rtol=0.0, atol=1e-12 * max(1.0, float(np.abs(J).max()))):
        raise t.error("inertia_kg_m2", "expected a symmetric matrix")
    eig = np.linalg.eigvalsh(J)
    if not eig.min() > 0.0:
        raise t.error("inertia_kg_m2", f"expected a positive definite matrix, eigenvalues {eig.tolist()}")
    # Triangle inequality of principal moments (physically realizable body).
    e = np.sort(eig)
    if e[0] + e[1] < e[2] * (1.0 - 1e-9):
        raise t.error(
            "inertia_kg_m2", f"expected principal moments satisfying I1 + I2 >= I3, got {e.tolist()}"
        )
    derived_total = geometry.n_rotors * command.max_thrust_n
    if t.has("max_total_thrust_n"):
        max_total = t.number("max_total_thrust_n", gt=0.0)
        if abs(max_total - derived_total) > 0.01 * derived_total:
            raise t.error(
                "max_total_thrust_n",
                f"expected the rotors' total thrust at full command from plant.command "
                f"({derived_total:.4g} N, within 1 %), got {max_total:g}",
            )
    else:
        max_total = derived_total
        t.sources[t.key("max_total_thrust_n")] = "derived: n_rotors x plant.command thrust at u = 1"
    max_torque = t.vector("max_torque_nm", default=None) if t.has("max_torque_nm") else None
    if max_torque is not None and min(max_torque) <= 0.0:
        raise t.error("max_torque_nm", f"expected positive torque limits, got {list(max_torque)}")
    t.finish()
    return VehicleInfo(
        name=name,
        description=description,
        mass_kg=mass_kg,
        inertia_kg_m2=inertia,  # type: ignore[arg-type]
        max_total_thrust_n=float(max_total),
        max_torque_nm=max_torque,  # type: ignore[arg-type]
    )


def _arm(t: _Table, vehicle: VehicleInfo) -> DeltaArm:
    from . import delta_arm as da

    r_f = t.number("r_f_m", gt=0.0)
    r_m = t.number("r_m_m", gt=0.0)
    if not r_m < r_f:
        raise t.error("r_m_m", f"expected a platform radius below r_f_m ({r_f:g} m), got {r_m:g}")
    l_u = t.number("l_u_m", gt=0.0)
    l_l = t.number("l_l_m", gt=0.0)
    origin = t.vector("origin_frd_m")
    rot = t.matrix3("rotation_arm2frd")
    R = np.array(rot)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or not np.linalg.det(R) > 0.0:
        raise t.error("rotation_arm2frd", "expected a rotation matrix (orthonormal, determinant +1)")
    qmin = t.number("joint_min_rad", ge=-math.pi)
    qmax = t.number("joint_max_rad", le=math.pi)
    if not qmin < qmax:
        raise t.error("joint_max_rad", f"expected a limit above joint_min_rad ({qmin:g}), got {qmax:g}")
    home = t.vector("home_pos_arm_m")
    masses = {k: t.number(k, ge=0.0) for k in ("mass_base_kg", "mass_upper_link_kg", "mass_lower_link_kg",
                                                "mass_platform_kg")}
    payload = t.number("payload_kg", ge=0.0, default=0.0)
    st = _req(t.sub("servo"))
    servo = da.Servo(
        model=st.string("model"),
        natural_freq_rad_s=st.number("natural_freq_rad_s", gt=0.0),
        damping=st.number("damping", gt=0.0),
        max_speed_rad_s=st.number("max_speed_rad_s", gt=0.0),
        stall_torque_nm=st.number("stall_torque_nm", gt=0.0),
    )
    st.finish()
    t.finish()
    arm = da.DeltaArm(
        r_f_m=r_f, r_m_m=r_m, l_u_m=l_u, l_l_m=l_l, origin_frd_m=origin, rotation_arm2frd=rot,  # type: ignore[arg-type]
        joint_min_rad=qmin, joint_max_rad=qmax, home_pos_arm_m=home, servo=servo,  # type: ignore[arg-type]
        payload_kg=payload, **masses,
    )
    try:
        da.check_workspace(arm, np.array(home))
    except da.ArmError as e:
        raise t.error("home_pos_arm_m", f"expected a point in the arm's workspace: {e}") from None
    m_b, J_b = da.base_rigid_body(vehicle.mass_kg, vehicle.inertia, arm)
    if not m_b > 0.0:
        raise t.error("mass_base_kg", f"the arm ({vehicle.mass_kg - m_b:g} kg) must weigh less than "
                      f"vehicle.mass_kg ({vehicle.mass_kg:g} kg), which includes it")
    eig = np.linalg.eigvalsh(0.5 * (J_b + J_b.T))
    if not eig.min() > 0.0:
        raise t.error("mass_base_kg", "vehicle.inertia_kg_m2 minus the arm's share leaves the base a "
                      f"non-positive-definite inertia (eigenvalues {np.round(eig, 5).tolist()})")
    return arm


def _plant(p: _Table, command: CommandCurve) -> Plant:
    m = _req(p.sub("motor"))
    tau = m.number("time_constant_s", gt=0.0)
    w_max = m.number("max_speed_rad_s", gt=0.0)
    k_f_derived = command.max_thrust_n / (w_max * w_max)
    if m.has("thrust_coefficient_n_s2"):
        k_f = m.number("thrust_coefficient_n_s2", gt=0.0)
        if abs(k_f - k_f_derived) > 0.01 * k_f_derived:
            raise m.error(
                "thrust_coefficient_n_s2",
                f"expected T_max / max_speed_rad_s^2 = {k_f_derived:.6g} N/(rad/s)^2 (within 1 %), got {k_f:g}",
            )
    else:
        k_f = k_f_derived
        m.sources[m.key("thrust_coefficient_n_s2")] = (
            "derived: plant.command thrust at u = 1 / max_speed_rad_s^2"
        )
    m.finish()
    d = _req(p.sub("drag"))
    drag = Drag(
        linear_n_per_m_s=d.vector("linear_n_per_m_s", ge=0.0),  # type: ignore[arg-type]
        quadratic_n_per_m2_s2=d.vector("quadratic_n_per_m2_s2", ge=0.0),  # type: ignore[arg-type]
        angular_damping_nm_per_rad_s=d.vector("angular_damping_nm_per_rad_s", ge=0.0),  # type: ignore[arg-type]
    )
    d.finish()
    cells = p.integer("battery_cells", ge=0, default=0)
    p.finish()
    return Plant(
        motor=MotorModel(time_constant_s=tau, thrust_coefficient_n_s2=k_f, max_speed_rad_s=w_max),
        command=command,
        drag=drag,
        battery_cells=cells,
    )


def _sensors(t: _Table) -> SensorNoise:
    s = SensorNoise(
        pos_noise_m=t.number("pos_noise_m", ge=0.0),
        vel_noise_m_s=t.number("vel_noise_m_s", ge=0.0),
        att_noise_rad=t.number("att_noise_rad", ge=0.0),
        gyro_noise_rad_s=t.number("gyro_noise_rad_s", ge=0.0),
        accel_noise_m_s2=t.number("accel_noise_m_s2", ge=0.0),
        gyro_bias_rad_s=t.vector("gyro_bias_rad_s", default=(0.0, 0.0, 0.0)),  # type: ignore[arg-type]
        accel_bias_m_s2=t.vector("accel_bias_m_s2", default=(0.0, 0.0, 0.0)),  # type: ignore[arg-type]
    )
    t.finish()
    return s


def _autopilot(t: _Table) -> Autopilot:
    kind = t.string("kind", choices=("px4", "crazyflie"))
    pos_hz = t.number("position_rate_hz", gt=0.0, default=50.0)
    att_hz = t.number("attitude_rate_hz", gt=0.0, default=250.0)
    rate_hz = t.number("rate_rate_hz", gt=0.0, default=1000.0)
    ptab = _req(t.sub("params"))
    params: dict[str, ParamValue] = {}
    for name in ptab.data:
        if name == "note":
            continue
        params[name] = _param(ptab, name)
    ptab.finish()
    cf_t = t.sub("crazyflie", required=False)
    cf: CrazyflieGains | None = None
    if kind == "crazyflie":
        if cf_t is None:
            raise t.error("crazyflie", 'missing required table (kind = "crazyflie")')
        cf = _crazyflie(cf_t)
    elif cf_t is not None:
        raise t.error("crazyflie", 'unexpected table (only for kind = "crazyflie")')
    t.finish()
    return Autopilot(
        kind=kind,  # type: ignore[arg-type]
        params=params,
        position_rate_hz=pos_hz,
        attitude_rate_hz=att_hz,
        rate_rate_hz=rate_hz,
        crazyflie=cf,
    )


def _param(ptab: _Table, name: str) -> ParamValue:
    key = ptab.key(name)
    if not _PARAM_NAME.fullmatch(name) or len(name) > 16:
        raise ptab.error(
            name, "expected a PX4 parameter name: A-Z, 0-9 and _, at most 16 characters (MAVLink param_id)"
        )
    v = ptab.raw(name)
    if not isinstance(v, dict):
        raise ptab.error(name, f"expected a table {{ value, type, unit, source }}, got {_describe(v)}")
    t = _Table(ptab.file, v, key, ptab.sources)
    ptype = t.string("type", choices=("float", "int32"))
    unit = t.string("unit")
    source = t.string("source")
    value = t.raw("value")
    if ptype == "int32":
        if not isinstance(value, int) or isinstance(value, bool):
            raise t.error("value", f'expected an integer (type = "int32"), got {_describe(value)}')
        if not -(2**31) <= value < 2**31:
            raise t.error("value", f"expected a 32-bit signed integer, got {value}")
    elif not _is_number(value) or not math.isfinite(float(value)):
        raise t.error("value", f'expected a finite number (type = "float"), got {_describe(value)}')
    t.finish()
    if source:
        ptab.sources[key] = source
    return ParamValue(name=name, value=float(value), type=ptype, unit=unit, source=source)  # type: ignore[arg-type]


def _px4_hil(t: _Table, geometry: Geometry, sim: Sim) -> Px4Hil:
    sim_model = t.string("sim_model")
    autostart = t.integer("sys_autostart", ge=1)
    outs = t.raw("motor_outputs")
    n = geometry.n_rotors
    if (not isinstance(outs, list) or sorted(outs) != list(range(1, n + 1))
            or not all(isinstance(o, int) and not isinstance(o, bool) for o in outs)):
        raise t.error("motor_outputs", f"expected a permutation of 1..{n} (one PX4 output per rotor), got "
                      f"{_describe(outs)}")
    rates = {}
    for k, default in (("imu_rate_hz", 250.0), ("gps_rate_hz", 10.0), ("mag_rate_hz", 50.0), ("baro_rate_hz", 50.0)):
        hz = t.number(k, gt=0.0, default=default)
        steps = sim.physics_rate_hz / hz
        if abs(steps - round(steps)) > 1e-9 or steps < 1.0 - 1e-9:
            raise t.error(k, f"expected sim.physics_rate_hz ({sim.physics_rate_hz:g} Hz) / rate to be an integer >= 1, "
                          f"got {hz:g} Hz")
        rates[k] = hz
    for k in ("gps_rate_hz", "mag_rate_hz", "baro_rate_hz"):
        ratio = rates["imu_rate_hz"] / rates[k]
        if abs(ratio - round(ratio)) > 1e-9 or ratio < 1.0 - 1e-9:
            raise t.error(k, f"expected imu_rate_hz ({rates['imu_rate_hz']:g} Hz) / rate to be an integer >= 1, "
                          f"got {rates[k]:g} Hz")
    params: dict[str, ParamValue] = {}
    ptab = t.sub("params", required=False)
    if ptab is not None:
        for name in ptab.data:
            if name != "note":
                params[name] = _param(ptab, name)
        ptab.finish()
    t.finish()
    return Px4Hil(sim_model=sim_model, sys_autostart=autostart, motor_outputs=tuple(outs), params=params, **rates)


def _crazyflie(t: _Table) -> CrazyflieGains:
    rate = t.number("rate_hz", gt=0.0)
    gains = {k: t.number(k, ge=0.0, need_unit=True) for k in CRAZYFLIE_GAIN_KEYS}
    extra: dict[str, float] = {}
    for k in CrazyflieGains.__dataclass_fields__:
        if k not in gains and k != "rate_hz" and t.has(k):
            extra[k] = t.number(k, ge=0.0, need_unit=True)
    t.finish()
    return CrazyflieGains(rate_hz=rate, **gains, **extra)


# ---------------------------------------------------------------------------------------------- checks


def _check_allocation(file: str, geometry: Geometry) -> None:
    B = geometry.effectiveness
    rank = int(np.linalg.matrix_rank(B))
    if rank < 4:
        raise ProfileError(
            file,
            "geometry",
            f"expected an effectiveness matrix of full rank 4 (thrust, roll, pitch, yaw), got rank {rank}",
        )


def _check_hover(file: str, vehicle: VehicleInfo, geometry: Geometry, command: CommandCurve) -> None:
    weight = vehicle.mass_kg * GRAVITY_M_S2
    if not vehicle.max_total_thrust_n > weight:
        raise ProfileError(
            file,
            "plant.command.thrust_poly_raw_n",
            f"expected a total thrust at full command above the weight ({weight:.4g} N), "
            f"got {vehicle.max_total_thrust_n:.4g} N",
        )


def _check_rates(file: str, sim: Sim, autopilot: Autopilot) -> None:
    """Every onboard loop runs every k-th physics step (k integer >= 1)."""
    rates = {
        "autopilot.position_rate_hz": autopilot.position_rate_hz,
        "autopilot.attitude_rate_hz": autopilot.attitude_rate_hz,
        "autopilot.rate_rate_hz": autopilot.rate_rate_hz,
    }
    if autopilot.crazyflie is not None:
        rates["autopilot.crazyflie.rate_hz"] = autopilot.crazyflie.rate_hz
    for key, hz in rates.items():
        k = sim.physics_rate_hz / hz
        if k < 1.0 - 1e-9 or abs(k - round(k)) > 1e-9:
            raise ProfileError(
                file,
                key,
                f"expected sim.physics_rate_hz ({sim.physics_rate_hz:g} Hz) / rate to be an integer >= 1, got {hz:g} Hz",
            )
