"""Time-parameterized reference trajectories with analytic derivatives (pure, no I/O).

``make_trajectory("circle:radius_m=0.5,period_s=8,altitude_m=1", start_pos_ned_m, start_yaw_rad)`` returns a
:class:`Trajectory`; ``traj.sample(t_s)`` gives a :class:`flightsvc.control.base.Reference` (NED, position,
velocity, acceleration, jerk, yaw, yaw rate), ``t_s`` counted from the trajectory start.

How every trajectory starts and ends (no jump in position or velocity):

* The curve ``c(s)`` is defined in the papers' z-up frame, taken as ENU, and converted to NED with
  ``firmware_profiles.frames.R_enu2ned``; it is **translated** so that ``c(0)`` is the vehicle's hover point
  ``start_pos_ned_m`` (curves are not rotated; the yaw of the paper curves that have one is applied relative
  to ``start_yaw_rad``).  With the common key ``origin_ned_m=N/E/D`` the curve keeps the paper's own
  placement instead: ``c(s)`` is drawn at ``origin_ned_m + c(s)`` (so the reference may start away from the
  vehicle, as the papers' initial offsets need) and a paper yaw is absolute (``frames.yaw_enu_to_ned``);
  the papers' initial states map the same way (``firmware_profiles.scenario.InitialState.from_paper``).
* The curve parameter is **time-warped**: ``s(t)`` has rate ``s'(t)`` rising from 0 to 1 over ``ramp_s``
  with the quintic smoothstep ``10 x^3 - 15 x^4 + 6 x^5`` (so ``s'``, ``s''`` are continuous and
  ``s''' `` bounded), runs at 1, and falls back to 0 over the last ``ramp_s``; the derivatives of the warp
  are carried analytically into velocity, acceleration and jerk (chain rule).  Each ramp costs half a ramp of
  curve time, so the default duration is ``curve time + ramp_s``: the whole curve is flown, starting and
  ending at rest.  ``duration_s`` (argument or key) overrides the total duration (the curve is then cut or
  continued).  After the end the reference holds the end point at rest.
* Curves with an ``altitude_m`` key (``hover``, ``circle``, ``helix``, ``lemniscate``) blend the altitude
  from the hover point's to ``altitude_m`` (above the NED origin, z = -altitude) with a quintic over
  ``max(ramp_s, 3 s/m * |change|, 2 s)``; without the key they stay at the hover altitude.

Spec syntax: ``NAME`` or ``NAME:key=value,key=value``; units are in the key names.  Sizes of the comparison
paper's ``line``, ``spiral`` and ``rose`` (the paper shows them only in figures) are chosen to match its text
(a 10 s 3D line, a 30 s climbing spiral, one full rose petal curve with sinusoidal z in 30 s) at speeds below
1 m/s and accelerations below 0.5 m/s^2, comfortable for its 1.25 kg quad.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from firmware_profiles.frames import R_enu2ned, wrap_pi, yaw_enu_to_ned
from firmware_profiles.specs import Param, PluginInfo, Registry, RegistryView, SpecError
from firmware_profiles.specs import parse_spec as parse_spec_text

from .control.base import Reference, ReferencePreview

__all__ = ["TRAJECTORIES", "TRAJECTORY_REGISTRY", "Trajectory", "TrajectoryError", "list_trajectories",
           "make_trajectory", "parse_spec", "trajectory_params"]


class TrajectoryError(SpecError):
    """Bad trajectory spec (unknown name or key, bad value); the message says which and what is valid."""


# --------------------------------------------------------------------------------------------- helpers
def _trig_d(a: float, s: float) -> tuple[list[float], list[float]]:
    """Derivatives 0..3 of cos(a s) and of sin(a s) w.r.t. s (two trig calls)."""
    c, sn = math.cos(a * s), math.sin(a * s)
    a2 = a * a
    return [c, -a * sn, -a2 * c, a2 * a * sn], [sn, a * c, -a2 * sn, -a2 * a * c]


_BINOM = ((1,), (1, 1), (1, 2, 1), (1, 3, 3, 1))


def _prod_d(f: list[float], g: list[float], n: int) -> float:
    """n-th derivative of f*g from the derivative lists (Leibniz)."""
    return sum(_BINOM[n][k] * f[k] * g[n - k] for k in range(n + 1))


def _smoothstep(x: float) -> tuple[float, float, float, float]:
    """Quintic smoothstep h(x) = 10x^3 - 15x^4 + 6x^5 and its first three derivatives (x in [0, 1])."""
    x2 = x * x
    return (x2 * x * (10.0 - 15.0 * x + 6.0 * x2), 30.0 * x2 * (1.0 - x) ** 2,
            60.0 * x - 180.0 * x2 + 120.0 * x2 * x, 60.0 - 360.0 * x + 360.0 * x2)


def _smoothstep_integral(x: float) -> float:
    """Integral of the smoothstep from 0 to x: 2.5x^4 - 3x^5 + x^6."""
    x4 = x**4
    return x4 * (2.5 - 3.0 * x + x * x)


def _zeros43() -> list[list[float]]:
    return [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]


_R_ENU2NED = [[float(x) for x in row] for row in R_enu2ned]
_ENU2NED_SWAPS = _R_ENU2NED == [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]
"""frames.R_enu2ned is the axis swap (north = y, east = x, down = -z): applied as one (the sample runs every
control tick; the matrix product cost a third of it).  Only a zero's sign can differ from the product."""


def _to_ned(v: list[float]) -> list[float]:
    if _ENU2NED_SWAPS:
        return [v[1], v[0], -v[2]]
    R = _R_ENU2NED
    return [R[0][0] * v[0] + R[0][1] * v[1] + R[0][2] * v[2], R[1][0] * v[0] + R[1][1] * v[1] + R[1][2] * v[2],
            R[2][0] * v[0] + R[2][1] * v[1] + R[2][2] * v[2]]


# --------------------------------------------------------------------------------------------- curves
# A curve maps curve time s to a (4, 3) array [pos, d/ds, d2/ds2, d3/ds3] in ENU (z up), and optionally a
# yaw (ENU, counter-clockwise) psi(s), psi'(s).

Vec4x3 = list[list[float]]
CurveFn = Callable[[float], Vec4x3]
YawFn = Callable[[float], tuple[float, float]]


def _helix(radius_m: float, omega_rad_s: float, climb_m_s: float) -> CurveFn:
    def c(s: float) -> Vec4x3:
        out = _zeros43()
        cd, sd = _trig_d(omega_rad_s, s)
        for n in range(4):
            out[n][0] = radius_m * cd[n]
            out[n][1] = radius_m * sd[n]
        out[0][2] = climb_m_s * s
        out[1][2] = climb_m_s
        return out

    return c


def _line(d_enu_m: tuple[float, float, float], time_s: float) -> CurveFn:
    v = [d / time_s for d in d_enu_m]

    def c(s: float) -> Vec4x3:
        out = _zeros43()
        out[0] = [vi * s for vi in v]
        out[1] = list(v)
        return out

    return c


def _rose(radius_m: float, k: int, period_s: float, z_amp_m: float, z_cycles: float) -> CurveFn:
    w = 2.0 * math.pi / period_s
    wz = 2.0 * math.pi * z_cycles / period_s

    def c(s: float) -> np.ndarray:
        fk, _ = _trig_d(k * w, s)
        f = [radius_m * x for x in fk]  # r(theta(s)) = R cos(k w s)
        gc, gs = _trig_d(w, s)
        _, zs = _trig_d(wz, s)
        out = _zeros43()
        for n in range(4):
            out[n][0] = _prod_d(f, gc, n)
            out[n][1] = _prod_d(f, gs, n)
            out[n][2] = z_amp_m * zs[n]
        return out

    return c


def _lemniscate(a_m: float, period_s: float) -> CurveFn:
    """Lemniscate of Gerono: x = a sin(w s), y = a/2 sin(2 w s) (a figure eight a wide, a/2 high)."""
    w = 2.0 * math.pi / period_s

    def c(s: float) -> Vec4x3:
        out = _zeros43()
        _, s1 = _trig_d(w, s)
        _, s2 = _trig_d(2.0 * w, s)
        for n in range(4):
            out[n][0] = a_m * s1[n]
            out[n][1] = 0.5 * a_m * s2[n]
        return out

    return c


def _flower(amp_m: float, period_s: float, petals: int) -> CurveFn:
    """ESO paper eq. 73: r = A (1 - cos(p W s)), x = r cos(W s), y = r sin(W s), W = 2 pi / period
    (the paper: A = 0.3 m, W = 0.02 pi rad/s, p W = 0.08 pi rad/s, i.e. four petals in 100 s)."""
    W = 2.0 * math.pi / period_s

    def c(s: float) -> np.ndarray:
        fp, _ = _trig_d(petals * W, s)
        f = [amp_m * ((1.0 if n == 0 else 0.0) - fp[n]) for n in range(4)]
        gc, gs = _trig_d(W, s)
        out = _zeros43()
        for n in range(4):
            out[n][0] = _prod_d(f, gc, n)
            out[n][1] = _prod_d(f, gs, n)
        return out

    return c


def _ssa_spiral(radius_m: float, omega_rad_s: float, climb_m_s: float) -> tuple[CurveFn, YawFn]:
    """SSA-MPC-SMC paper: x = 20 sin(0.2 t), y = 20 - 20 cos(0.2 t), z = t, psi = 0.2 t."""

    def c(s: float) -> Vec4x3:
        out = _zeros43()
        cd, sd = _trig_d(omega_rad_s, s)
        for n in range(4):
            out[n][0] = radius_m * sd[n]
            out[n][1] = (radius_m if n == 0 else 0.0) - radius_m * cd[n]
        out[0][2] = climb_m_s * s
        out[1][2] = climb_m_s
        return out

    def yaw(s: float) -> tuple[float, float]:
        return omega_rad_s * s, omega_rad_s

    return c, yaw


def _cbf_helix(radius_m: float, omega_rad_s: float, climb_m_s: float) -> tuple[CurveFn, YawFn]:
    """CBF paper: p_d = [2 cos t + 1, 2 sin t + 1, 0.2 t + 0.1], psi_d = sin(cos 0.5 t)."""
    helix = _helix(radius_m, omega_rad_s, climb_m_s)

    def c(s: float) -> Vec4x3:  # the paper's offsets (+1, +1, +0.1): they matter with origin_ned_m
        out = helix(s)
        out[0][0] += 1.0
        out[0][1] += 1.0
        out[0][2] += 0.1
        return out

    def yaw(s: float) -> tuple[float, float]:
        u = math.cos(0.5 * s)
        return math.sin(u), math.cos(u) * (-0.5 * math.sin(0.5 * s))

    return c, yaw


# --------------------------------------------------------------------------------------------- registry
# A trajectory plug-in's factory is ``build(params) -> (curve or None for hover, yaw or None, curve time s)``
# (curves as above); its declared parameters come on top of the common ones (ramp_s, duration_s).
TRAJECTORY_REGISTRY = Registry("trajectory", "flightsvc.trajectories")

_COMMON = (
    Param("ramp_s", float, 3.0, "s", "speed ramp at each end (quintic time warp)", low=0.0, low_inclusive=True),
    Param("duration_s", float, None, "s", "total time (default: curve time + ramp_s)", optional=True, low=0.0),
    Param("origin_ned_m", tuple, None, "m", "place the curve's own origin here (N/E/D; yaw absolute) instead of "
          "starting it at the vehicle", optional=True),
)
_KEYS: dict[str, tuple[str, str]] = {
    "time_s": ("s", "curve time"), "altitude_m": ("m", "blend to this altitude above the origin"),
    "radius_m": ("m", "radius"), "period_s": ("s", "one turn"), "climb_m_s": ("m/s", "climb rate"),
    "laps": ("", "turns flown"), "north_m": ("m", "north travel"), "east_m": ("m", "east travel"),
    "up_m": ("m", "climb"), "k": ("", "rose parameter"), "z_amp_m": ("m", "z amplitude"),
    "z_cycles": ("", "z periods per curve period"), "omega_rad_s": ("rad/s", "angular rate"),
    "paper_yaw": ("", "fly the paper's yaw"), "amp_m": ("m", "petal amplitude A"), "petals": ("", "petals p"),
    "a_m": ("m", "width"),
}
_POSITIVE = {"radius_m", "a_m", "period_s", "time_s", "laps", "amp_m", "omega_rad_s", "altitude_m"}
_INTEGER = {"k", "petals"}


def trajectory_params(defaults: Mapping[str, Any]) -> tuple[Param, ...]:
    """Declared parameters from ``{key: default}`` (type from the default, unit/help from the key)."""
    out = []
    for key, d in defaults.items():
        unit, text = _KEYS.get(key, ("", ""))
        typ = bool if isinstance(d, bool) else int if key in _INTEGER else float
        low = 0.0 if key in _POSITIVE or key in _INTEGER else None
        if key == "ramp_s":
            out.append(dataclasses.replace(_COMMON[0], default=d))
            continue
        out.append(Param(key, typ, d, unit, text, optional=d is None, low=low))
    return tuple(out)


def _register(name: str, summary: str, defaults: Mapping[str, Any],
              build: Callable[[Mapping[str, Any]], tuple[CurveFn | None, YawFn | None, float]]) -> None:
    TRAJECTORY_REGISTRY.register(name, build, params=trajectory_params(defaults), summary=summary)


def _w(period_s: float) -> float:
    return 2.0 * math.pi / period_s


_register("hover", "hold the hover point (optionally move to altitude_m)",
          {"time_s": 10.0, "altitude_m": None, "ramp_s": 0.0},
          lambda p: (None, None, p["time_s"]))
_register("line", "comparison paper's 3D line: a straight climb-and-translate over time_s",
          {"north_m": 3.0, "east_m": 2.0, "up_m": 1.0, "time_s": 10.0},
          lambda p: (_line((p["east_m"], p["north_m"], p["up_m"]), p["time_s"]), None, p["time_s"]))
_register("spiral", "comparison paper's upwards spiral (helix radius_m, one turn per period_s, climbing)",
          {"radius_m": 2.0, "period_s": 15.0, "climb_m_s": 0.1, "time_s": 30.0},
          lambda p: (_helix(p["radius_m"], _w(p["period_s"]), p["climb_m_s"]), None, p["time_s"]))
_register("rose", "comparison paper's rose petal curve r = R cos(k theta) (2k petals for even k) in one period, "
          "with sinusoidal z",
          {"radius_m": 2.0, "k": 2, "period_s": 30.0, "z_amp_m": 0.5, "z_cycles": 2.0},
          lambda p: (_rose(p["radius_m"], p["k"], p["period_s"], p["z_amp_m"], p["z_cycles"]), None,
                     p["period_s"] * (1.0 if p["k"] % 2 == 0 else 0.5)))
_register("ssa_spiral", "SSA-MPC-SMC paper's spiral x = 20 sin(0.2t), y = 20 - 20 cos(0.2t), z = t, psi = 0.2t",
          {"radius_m": 20.0, "omega_rad_s": 0.2, "climb_m_s": 1.0, "time_s": 70.0, "paper_yaw": True,
           "ramp_s": 6.0},
          lambda p: (*_ssa_spiral(p["radius_m"], p["omega_rad_s"], p["climb_m_s"]), p["time_s"]))
_register("cbf_helix", "CBF paper's helix p = [2 cos t + 1, 2 sin t + 1, 0.2 t + 0.1], psi = sin(cos 0.5t)",
          {"radius_m": 2.0, "omega_rad_s": 1.0, "climb_m_s": 0.2, "time_s": 20.0, "paper_yaw": True,
           "ramp_s": 4.0},
          lambda p: (*_cbf_helix(p["radius_m"], p["omega_rad_s"], p["climb_m_s"]), p["time_s"]))
_register("flower", "ESO paper eq. 73 four-petal flower, r = 0.3 (1 - cos 0.08 pi t), angle 0.02 pi t",
          {"amp_m": 0.3, "period_s": 100.0, "petals": 4},
          lambda p: (_flower(p["amp_m"], p["period_s"], p["petals"]), None, p["period_s"]))
_register("eso_circle", "ESO paper's circle of diameter 0.12 m (period not given in the paper: chosen 10 s)",
          {"radius_m": 0.06, "period_s": 10.0, "laps": 2.0},
          lambda p: (_helix(p["radius_m"], _w(p["period_s"]), 0.0), None, p["laps"] * p["period_s"]))
_register("circle", "horizontal circle (defaults sized for the Crazyflie)",
          {"radius_m": 0.5, "period_s": 8.0, "laps": 2.0, "altitude_m": None},
          lambda p: (_helix(p["radius_m"], _w(p["period_s"]), 0.0), None, p["laps"] * p["period_s"]))
_register("helix", "climbing circle (defaults sized for the Crazyflie)",
          {"radius_m": 0.5, "period_s": 8.0, "climb_m_s": 0.05, "laps": 2.0, "altitude_m": None},
          lambda p: (_helix(p["radius_m"], _w(p["period_s"]), p["climb_m_s"]), None, p["laps"] * p["period_s"]))
_register("lemniscate", "figure eight (lemniscate of Gerono, a_m wide; defaults sized for the Crazyflie)",
          {"a_m": 0.5, "period_s": 10.0, "laps": 2.0, "altitude_m": None},
          lambda p: (_lemniscate(p["a_m"], p["period_s"]), None, p["laps"] * p["period_s"]))

TRAJECTORIES = RegistryView(TRAJECTORY_REGISTRY)
"""name -> PluginInfo of every listed trajectory (built-in and entry points)."""


def all_params(info: PluginInfo) -> tuple[Param, ...]:
    """A trajectory's parameters: the common ones (in front, overridden by a declaration of the same key),
    then its own."""
    own = info.param_map()
    return tuple(own.get(c.name, c) for c in _COMMON) + tuple(p for p in info.params if p.name not in
                                                               {c.name for c in _COMMON})


def list_trajectories() -> dict[str, dict[str, Any]]:
    """name -> {"doc": ..., "keys": {key: default}} (for CLI help)."""
    return {i.name: {"doc": i.summary, "keys": {p.name: p.default for p in all_params(i)}}
            for i in TRAJECTORY_REGISTRY.infos()}


def parse_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """``"NAME:k=v,..."`` -> (name, full parameter dict with defaults); raises :class:`TrajectoryError`."""
    try:
        name, raw = parse_spec_text(spec, "trajectory")
        info = TRAJECTORY_REGISTRY.get(name)
        full = PluginInfo(info.kind, name, info.factory, all_params(info))
        params: dict[str, Any] = full.defaults()
        params.update(full.parse_params(raw))
    except SpecError as e:
        raise TrajectoryError(str(e)) from None
    return name, params


# --------------------------------------------------------------------------------------------- trajectory
class Trajectory:
    """A named trajectory anchored at a start pose.  ``sample(t_s)`` is pure and cheap (~10 us)."""

    def __init__(self, name: str, params: Mapping[str, Any], start_pos_ned_m: Any, start_yaw_rad: float,
                 duration_s: float | None = None) -> None:
        self.name = name
        p = dict(params)
        curve, yaw, curve_time_s = TRAJECTORY_REGISTRY.get(name).factory(p)
        if yaw is not None and not p.get("paper_yaw", True):
            yaw = None
        self._curve = curve
        self._yaw = yaw
        start = np.asarray(start_pos_ned_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(start)) or not math.isfinite(start_yaw_rad):
            raise TrajectoryError(f"trajectory {name!r}: start pose must be finite, got {start}, {start_yaw_rad}")
        self._yaw0 = float(start_yaw_rad)
        self._c0 = list(curve(0.0)[0]) if curve is not None else [0.0, 0.0, 0.0]
        self._psi0 = yaw(0.0)[0] if yaw is not None else 0.0
        origin = p.get("origin_ned_m")
        if origin is not None:  # the paper's own placement: c(s) at origin + c(s), its yaw absolute
            if len(origin) != 3:
                raise TrajectoryError(f"trajectory {name!r}: origin_ned_m needs 3 numbers N/E/D, got {origin!r}")
            start = np.asarray(origin, dtype=float) + np.asarray(_to_ned(self._c0))
            if yaw is not None:
                self._yaw0 = yaw_enu_to_ned(self._psi0)
        self._start = start
        ramp = float(p["ramp_s"]) if curve is not None else 0.0
        total = duration_s if duration_s is not None else p.get("duration_s")
        if total is None:
            total = curve_time_s + ramp
        total = float(total)
        if not total > 0.0:
            raise TrajectoryError(f"trajectory {name!r}: duration_s={total} must be > 0")
        self._ramp = min(ramp, 0.5 * total)
        self.duration_s = total
        self._s_end = total - self._ramp
        alt = p.get("altitude_m")
        self._dz = 0.0 if alt is None else (-float(alt) - float(start[2]))
        self._t_blend = min(max(float(p["ramp_s"]), 3.0 * abs(self._dz), 2.0), total) if self._dz != 0.0 else 0.0
        self.params: dict[str, Any] = {"name": name, **p, "curve_time_s": float(curve_time_s),
                                       "duration_s": total, "ramp_s": self._ramp,
                                       "start_pos_ned_m": [float(x) for x in start],
                                       "start_yaw_rad": self._yaw0}

    def __repr__(self) -> str:
        return f"Trajectory({self.name!r}, duration_s={self.duration_s:.3f})"

    def _warp(self, t: float) -> tuple[float, float, float, float]:
        """Curve time s(t) and its first three time derivatives."""
        T, tr = self.duration_s, self._ramp
        if t <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        if t >= T:
            return self._s_end, 0.0, 0.0, 0.0
        if tr <= 0.0:
            return t, 1.0, 0.0, 0.0
        if t < tr:
            x = t / tr
            h, h1, h2, _ = _smoothstep(x)
            return tr * _smoothstep_integral(x), h, h1 / tr, h2 / (tr * tr)
        if t > T - tr:
            x = (T - t) / tr
            h, h1, h2, _ = _smoothstep(x)
            return self._s_end - tr * _smoothstep_integral(x), h, -h1 / tr, h2 / (tr * tr)
        return t - 0.5 * tr, 1.0, 0.0, 0.0

    def sample(self, t_s: float, t0_us: int = 0) -> Reference:
        """Reference at ``t_s`` seconds after the start (``t_us = t0_us + round(t_s * 1e6)``)."""
        t = float(t_s)
        p = [0.0, 0.0, 0.0]
        v = [0.0, 0.0, 0.0]
        a = [0.0, 0.0, 0.0]
        j = [0.0, 0.0, 0.0]
        yaw = self._yaw0
        yaw_rate = 0.0
        if self._curve is not None:
            s, sd, sdd, sddd = self._warp(t)
            c = self._curve(s)
            c0 = self._c0
            p = _to_ned([c[0][0] - c0[0], c[0][1] - c0[1], c[0][2] - c0[2]])
            c1, c2, c3 = _to_ned(c[1]), _to_ned(c[2]), _to_ned(c[3])
            sd2 = sd * sd
            sd3, sdsdd = sd2 * sd, sd * sdd
            v = [c1[0] * sd, c1[1] * sd, c1[2] * sd]
            a = [c2[0] * sd2 + c1[0] * sdd, c2[1] * sd2 + c1[1] * sdd, c2[2] * sd2 + c1[2] * sdd]
            j = [c3[0] * sd3 + 3.0 * c2[0] * sdsdd + c1[0] * sddd, c3[1] * sd3 + 3.0 * c2[1] * sdsdd + c1[1] * sddd,
                 c3[2] * sd3 + 3.0 * c2[2] * sdsdd + c1[2] * sddd]
            if self._yaw is not None:
                psi, psid = self._yaw(s)
                yaw = wrap_pi(self._yaw0 - (psi - self._psi0))  # ENU ccw -> NED cw
                yaw_rate = -psid * sd
        if self._dz != 0.0:
            tb = self._t_blend
            x = min(max(t / tb, 0.0), 1.0)
            h, h1, h2, h3 = _smoothstep(x)
            p[2] += self._dz * h
            if 0.0 < t < tb:
                v[2] += self._dz * h1 / tb
                a[2] += self._dz * h2 / tb**2
                j[2] += self._dz * h3 / tb**3
        st = self._start
        return _reference(int(t0_us) + round(t * 1e6), np.array((st[0] + p[0], st[1] + p[1], st[2] + p[2])),
                          np.array(v), np.array(a), float(yaw), float(yaw_rate), np.array(j))

    def preview(self, times_s: Any) -> ReferencePreview:
        """The reference at each of ``times_s`` (s after the start), stacked: row ``i`` is
        ``sample(times_s[i])``."""
        return ReferencePreview.stack([self.sample(float(t)) for t in np.asarray(times_s, dtype=float).ravel()])


_REF_FIELDS = ("t_us", "pos_ned_m", "vel_ned_m_s", "acc_ned_m_s2", "yaw_rad", "yaw_rate_rad_s", "jerk_ned_m_s3")
_FAST_REF = (tuple(f.name for f in dataclasses.fields(Reference)) == _REF_FIELDS
             and not hasattr(Reference, "__post_init__") and not hasattr(Reference, "__slots__"))


def _reference(t_us: int, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, yaw: float, yaw_rate: float,
               jerk: np.ndarray) -> Reference:
    """``Reference(...)``: a frozen dataclass sets each field through ``object.__setattr__``; when the class
    is exactly the plain dataclass known here its instance dict is filled at once (the same object)."""
    if not _FAST_REF:
        return Reference(t_us, pos, vel, acc, yaw, yaw_rate, jerk)
    r = object.__new__(Reference)
    object.__setattr__(r, "__dict__", {"t_us": t_us, "pos_ned_m": pos, "vel_ned_m_s": vel, "acc_ned_m_s2": acc,
                                       "yaw_rad": yaw, "yaw_rate_rad_s": yaw_rate, "jerk_ned_m_s3": jerk})
    return r


def make_trajectory(spec: str, start_pos_ned_m: Any, start_yaw_rad: float = 0.0,
                    duration_s: float | None = None) -> Trajectory:
    """Build a trajectory from ``NAME[:key=value,...]`` anchored at the hover point.  ``duration_s``
    overrides the trajectory's own duration (e.g. the CLI's ``--duration``)."""
    name, params = parse_spec(spec)
    if duration_s is not None and not (isinstance(duration_s, int | float) and duration_s > 0
                                       and math.isfinite(duration_s)):
        raise TrajectoryError(f"duration_s={duration_s!r} must be a positive number")
    return Trajectory(name, params, start_pos_ned_m, float(start_yaw_rad), duration_s)



def _register_template() -> None:
    from .trajectory_template import PLUGIN

    TRAJECTORY_REGISTRY.add(PLUGIN)


_register_template()
