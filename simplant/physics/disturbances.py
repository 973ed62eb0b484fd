"""External disturbances and parameter uncertainty for the simulated vehicle (pure, seeded).

A :class:`Disturbance` is evaluated in Python once per batch of ``k`` physics steps (typically one 10 ms
frame) and returns arrays that the compiled physics loop consumes row by row: an external force (world
NED, N), an external torque (body FRD, N m) and the air velocity (world NED, m/s) seen by the drag model.
Row ``i`` holds the value at ``t_i = (t0_us + i * dt_us) * 1e-6`` s (start of step ``i``; integer
microseconds, so the times do not depend on how a run is split into batches) and is held during that step.
Stochastic disturbances keep their random state between calls, so splitting a run into batches of any
size gives bit-identical results.

Paper frames.  The papers use a z-up world frame.  The PID/LQR/LQI/MPC comparison paper states it: x
forward, y left, z up.  We read "forward" as north, i.e. the paper's world is north-west-up (NWU), and map
it to NED with :func:`firmware_profiles.frames.flu_to_frd` (x -> x, y -> -y, z -> -z), which is exactly the
NWU -> NED permutation.  Body torques of the papers are about FLU body axes and map to FRD the same way
(roll kept, pitch and yaw negated).  The SSA-MPC-SMC and CBF papers only say "z up"; we apply the same
mapping by default (``frame="nwu"``); ``frame="enu"`` uses :func:`firmware_profiles.frames.enu_to_ned`
for the world vectors instead.

Registry: :func:`make_disturbance` takes ``"name"`` or ``"name:key=value,key=value"`` (or keyword
parameters) and builds one of :data:`DISTURBANCES`.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numba import njit

from firmware_profiles.frames import enu_to_ned, flu_to_frd
from firmware_profiles.specs import Registry, RegistryView, SpecError, params_from_signature
from firmware_profiles.specs import parse_spec as parse_spec_text

__all__ = [
    "DISTURBANCES",
    "DISTURBANCE_REGISTRY",
    "CbfDisturbance",
    "ConstantWind",
    "Disturbance",
    "DisturbanceError",
    "ForceSine",
    "ForceStep",
    "NoDisturbance",
    "PaperWind",
    "SsaSchedule",
    "Uncertainty",
    "make_disturbance",
    "parse_spec",
]

AIR_DENSITY_KG_M3 = 1.225


class DisturbanceError(SpecError):
    """Bad disturbance name, key or value."""


@runtime_checkable
class Disturbance(Protocol):
    """External force / torque / wind for the next ``k`` physics steps."""

    name: str

    def sample(
        self, t0_us: int, dt_us: int, k: int, state: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(force_ned_n (k,3), torque_frd_nm (k,3), wind_ned_m_s (k,3))`` for the ``k`` steps
        starting at ``t0_us + i*dt_us``; ``state`` is the plant state at ``t0_us`` (read only).  Calls
        must follow each other in time (stochastic models carry their state, one update per step)."""
        ...


@dataclass(frozen=True)
class Uncertainty:
    """True plant parameters = nominal profile x these factors (e.g. 1.2 for +20 %)."""

    mass_scale: float = 1.0
    inertia_scale: float | tuple[float, float, float] = 1.0
    """One factor for all axes, or (I_xx, I_yy, I_zz) factors."""

    def __post_init__(self) -> None:
        scales = np.atleast_1d(np.asarray(self.inertia_scale, dtype=float))
        if scales.shape not in ((1,), (3,)):
            raise DisturbanceError(f"inertia_scale must be a number or 3 numbers, got {self.inertia_scale!r}")
        if not (self.mass_scale > 0.0 and np.all(scales > 0.0) and np.all(np.isfinite(scales))):
            raise DisturbanceError(f"uncertainty scales must be finite and > 0, got {self}")

    @classmethod
    def percent(cls, mass_pct: float = 0.0, inertia_pct: float = 0.0) -> Uncertainty:
        """``Uncertainty.percent(20, -10)``: mass +20 %, inertia -10 %."""
        return cls(1.0 + mass_pct / 100.0, 1.0 + inertia_pct / 100.0)

    @classmethod
    def parse(cls, spec: str) -> Uncertainty:
        """``"mass=1.2,inertia=0.9"`` or ``"mass=1.2,inertia=0.9/0.9/1.1"`` (scale factors)."""
        kv = _parse_kv(spec, "uncertainty")
        unknown = set(kv) - {"mass", "inertia"}
        if unknown:
            raise DisturbanceError(f"uncertainty: unknown key(s) {sorted(unknown)}; expected mass, inertia")
        try:
            mass = float(kv.get("mass", "1.0"))
            parts = [float(s) for s in kv.get("inertia", "1.0").split("/")]
        except ValueError as e:
            raise DisturbanceError(f"uncertainty {spec!r}: {e}") from None
        inertia: float | tuple[float, float, float]
        if len(parts) == 1:
            inertia = parts[0]
        elif len(parts) == 3:
            inertia = (parts[0], parts[1], parts[2])
        else:
            raise DisturbanceError(f"uncertainty inertia must be 1 or 3 factors, got {kv['inertia']!r}")
        return cls(mass, inertia)


def _world_to_ned(frame: str) -> Callable[[np.ndarray], np.ndarray]:
    if frame == "nwu":
        return lambda v: flu_to_frd(np.ascontiguousarray(v, dtype=float))
    if frame == "enu":
        return lambda v: enu_to_ned(np.ascontiguousarray(v, dtype=float))
    raise DisturbanceError(f"frame must be 'nwu' or 'enu', got {frame!r}")


def _times(t0_us: int, dt_us: int, k: int) -> np.ndarray:
    """Step start times in seconds, from exact integer microseconds."""
    return (int(t0_us) + int(dt_us) * np.arange(k, dtype=np.int64)) * 1e-6


# Frame maps applied to (k, 3) arrays at once: these are the frames.py permutations as sign/index maps,
# checked against the njit functions at construction time.
def _map_rows(fn: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Express a linear permutation-with-signs 3-vector map as (index, sign) for row-wise use."""
    M = np.column_stack([fn(e) for e in np.eye(3)])
    idx = np.argmax(np.abs(M), axis=1)
    sign = M[np.arange(3), idx]
    if not np.allclose(np.abs(M).sum(axis=1), 1.0):
        raise AssertionError("frame map is not a signed permutation")
    return idx, sign


class NoDisturbance:
    """No external force, torque or wind."""

    name = "none"

    def sample(self, t0_us: int, dt_us: int, k: int, state: np.ndarray):
        z = np.zeros((k, 3))
        return z, z.copy(), z.copy()


class ConstantWind:
    """Constant air velocity (NED, m/s) feeding the plant's drag model; no direct force."""

    name = "constant_wind"

    def __init__(self, *, north_m_s: float = 0.0, east_m_s: float = 0.0, down_m_s: float = 0.0) -> None:
        self.wind_ned_m_s = np.array([north_m_s, east_m_s, down_m_s], dtype=float)

    def sample(self, t0_us: int, dt_us: int, k: int, state: np.ndarray):
        z = np.zeros((k, 3))
        return z, z.copy(), np.tile(self.wind_ned_m_s, (k, 1))


class PaperWind:
    """The PID/LQR/LQI/MPC comparison paper's gusting side wind.

    Speed and direction are Gaussian with autoregressive smoothing, one AR update per physics step::

        y_i = alpha * y_{i-1} + sigma * r_i * sqrt(1 - alpha^2),   r_i ~ N(0, 1)
        speed = mean_m_s + y_speed   (sigma = std_m_s)
        direction = direction_deg + y_dir   (sigma = direction_std_deg), from the paper's x axis toward +y

    The AR state starts from its stationary distribution (``y_0 ~ N(0, sigma^2)``), so the statistics hold
    from the first step.  With ``alpha = 0.99`` at 1 kHz the correlation time is 0.1 s.

    ``mode="force"`` (the paper): the force ``1/2 rho A Cd v |v|`` acts horizontally along the wind
    direction, independent of the vehicle's own velocity, and no wind is fed to the drag model.
    ``mode="air"``: the wind velocity is fed to the plant's drag model instead (no direct force).

    Frames: the paper's world is x forward (north), y left (west), z up; its wind at angle ``d`` from x
    toward y is ``(cos d, sin d, 0)`` NWU, i.e. ``(cos d, -sin d, 0)`` NED after ``frames.flu_to_frd``
    (default 25 deg: blowing toward north-north-west).
    """

    name = "paper_wind"

    def __init__(
        self,
        *,
        seed: int = 0,
        mean_m_s: float = 5.0,
        std_m_s: float = 2.0,
        direction_deg: float = 25.0,
        direction_std_deg: float = 5.0,
        smoothing: float = 0.99,
        rho_kg_m3: float = AIR_DENSITY_KG_M3,
        area_m2: float = 0.1,
        cd: float = 0.75,
        mode: str = "force",
    ) -> None:
        if not 0.0 <= smoothing < 1.0:
            raise DisturbanceError(f"paper_wind: smoothing must be in [0, 1), got {smoothing}")
        if std_m_s < 0.0 or direction_std_deg < 0.0 or rho_kg_m3 < 0.0 or area_m2 < 0.0 or cd < 0.0:
            raise DisturbanceError("paper_wind: std, rho, area and cd must be >= 0")
        if mode not in ("force", "air"):
            raise DisturbanceError(f"paper_wind: mode must be 'force' or 'air', got {mode!r}")
        self.seed = int(seed)
        self.mean_m_s = float(mean_m_s)
        self.std_m_s = float(std_m_s)
        self.direction_rad = math.radians(direction_deg)
        self.direction_std_rad = math.radians(direction_std_deg)
        self.alpha = float(smoothing)
        self.q_coef = 0.5 * rho_kg_m3 * area_m2 * cd
        self.mode = mode
        ss_speed, ss_dir = np.random.SeedSequence(self.seed).spawn(2)
        self._rng_speed = np.random.default_rng(ss_speed)
        self._rng_dir = np.random.default_rng(ss_dir)
        self._y_speed = float(self._rng_speed.standard_normal()) * self.std_m_s
        self._y_dir = float(self._rng_dir.standard_normal()) * self.direction_std_rad
        self._gain = math.sqrt(1.0 - self.alpha * self.alpha)
        idx, sign = _map_rows(flu_to_frd)
        self._idx, self._sign = idx, sign
        self.speed_m_s = np.zeros(0)
        """Wind speed of each step of the last :meth:`sample` call (for logging and tests)."""
        self.direction_paper_rad = np.zeros(0)
        """Wind direction (paper frame, from x toward y) of each step of the last call."""

    def sample(self, t0_us: int, dt_us: int, k: int, state: np.ndarray):
        r_speed = self._rng_speed.standard_normal(k)
        r_dir = self._rng_dir.standard_normal(k)
        force = np.zeros((k, 3))
        wind = np.zeros((k, 3))
        speed = np.empty(k)
        ang = np.empty(k)
        self._y_speed, self._y_dir = _paper_wind_fill(
            self._y_speed,
            self._y_dir,
            self.alpha,
            self.std_m_s * self._gain,
            self.direction_std_rad * self._gain,
            r_speed,
            r_dir,
            self.mean_m_s,
            self.direction_rad,
            self.q_coef,
            self.mode == "air",
            self._idx,
            self._sign,
            force,
            wind,
            speed,
            ang,
        )
        self.speed_m_s = speed
        self.direction_paper_rad = ang
        return force, np.zeros((k, 3)), wind


@njit(cache=True)
def _paper_wind_fill(
    y_speed,
    y_dir,
    a,
    b_speed,
    b_dir,
    r_speed,
    r_dir,
    mean,
    dir0,
    q_coef,
    air,
    idx,
    sign,
    force,
    wind,
    speed,
    ang,
):
    """AR(1) speed and direction per step, then the paper's force (or the air velocity) in NED."""
    v = np.zeros(3)
    for i in range(r_speed.shape[0]):
        y_speed = a * y_speed + b_speed * r_speed[i]
        y_dir = a * y_dir + b_dir * r_dir[i]
        sp = mean + y_speed
        d = dir0 + y_dir
        speed[i] = sp
        ang[i] = d
        v[0] = math.cos(d)
        v[1] = math.sin(d)
        mag = sp if air else q_coef * sp * abs(sp)
        for j in range(3):
            val = v[idx[j]] * sign[j] * mag
            if air:
                wind[i, j] = val
            else:
                force[i, j] = val
    return y_speed, y_dir


class SsaSchedule:
    """The SSA-MPC-SMC paper's time-varying disturbance F_d(t), active for ``10 <= t < 60`` s where
    ``t = t_sim - start_s``::

        F_dx = 0.5 N (10 <= t < 35), -0.5 N (35 <= t < 60)
        F_dy = 0.2 cos 5t - 0.2 sin 5t     F_dz = 0.2 sin 5t          (N, paper world, z up)
        M_dphi = 0.5 cos 2t   M_dtheta = 0.5 sin 3t - 0.1 cos 2t   M_dpsi = 0.5 sin 2t   (N m)

    The paper adds the torques to its Euler-angle dynamics; we apply them as body torques about the
    (FLU) roll/pitch/yaw axes, converted to FRD -- exact at level attitude, the usual near-hover reading.
    World force converted with ``frame`` (module docstring).  ``force_scale``/``torque_scale`` scale the
    components (e.g. for a lighter vehicle than the paper's 1.44 kg).
    """

    name = "ssa_schedule"

    def __init__(
        self,
        *,
        start_s: float = 0.0,
        t_on_s: float = 10.0,
        t_switch_s: float = 35.0,
        t_off_s: float = 60.0,
        force_scale: float = 1.0,
        torque_scale: float = 1.0,
        frame: str = "nwu",
    ) -> None:
        self.start_s = float(start_s)
        self.t_on_s = float(t_on_s)
        self.t_switch_s = float(t_switch_s)
        self.t_off_s = float(t_off_s)
        self.force_scale = float(force_scale)
        self.torque_scale = float(torque_scale)
        self._world = _map_rows(_world_to_ned(frame))
        self._body = _map_rows(flu_to_frd)

    def paper_values(self, t_paper_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(force (k,3) N, torque (k,3) N m) in the paper's frames at paper times ``t`` (s)."""
        t = np.asarray(t_paper_s, dtype=float)
        on = (t >= self.t_on_s) & (t < self.t_off_s)
        f = np.zeros((t.size, 3))
        m = np.zeros((t.size, 3))
        f[:, 0] = np.where(t < self.t_switch_s, 0.5, -0.5)
        f[:, 1] = 0.2 * np.cos(5.0 * t) - 0.2 * np.sin(5.0 * t)
        f[:, 2] = 0.2 * np.sin(5.0 * t)
        m[:, 0] = 0.5 * np.cos(2.0 * t)
        m[:, 1] = 0.5 * np.sin(3.0 * t) - 0.1 * np.cos(2.0 * t)
        m[:, 2] = 0.5 * np.sin(2.0 * t)
        f[~on] = 0.0
        m[~on] = 0.0
        return f * self.force_scale, m * self.torque_scale

    def sample(self, t0_us: int, dt_us: int, k: int, state: np.ndarray):
        f, m = self.paper_values(_times(t0_us, dt_us, k) - self.start_s)
        (wi, ws), (bi, bs) = self._world, self._body
        return f[:, wi] * ws, m[:, bi] * bs, np.zeros((k, 3))


class CbfDisturbance:
    """The CBF-QP paper's bounded disturbances, active for ``t = t_sim - start_s >= 0``::

        d_p(t)   = [0.2 sin(0.1 pi t), 0.2 cos(0.1 pi t), 0.2 sin(0.1 pi t)]              (m/s^2)
        d_eta(t) = [0.2 sin(0.1 pi t) + 0.1, 0.2 cos(0.1 pi t) + 0.1, 0.2 sin(0.1 pi t) + 0.2]  (rad/s^2)

    In the paper these enter ``dv/dt`` and ``dw/dt`` directly, i.e. they are accelerations; the plant
    takes a wrench, so the force is ``mass_kg * d_p`` (paper world -> NED with ``frame``) and the torque
    ``inertia_kg_m2 @ d_eta`` (body FLU -> FRD).  Pass the *true* plant mass and inertia (the registry
    does this for :class:`~simplant.physics.plant.PlantSim`) so the vehicle sees exactly the paper's
    accelerations.
    """

    name = "cbf"

    def __init__(
        self,
        *,
        mass_kg: float,
        inertia_kg_m2: Any = None,
        start_s: float = 0.0,
        scale: float = 1.0,
        frame: str = "nwu",
    ) -> None:
        if not mass_kg > 0.0:
            raise DisturbanceError(f"cbf: mass_kg must be > 0, got {mass_kg}")
        self.mass_kg = float(mass_kg)
        J = np.eye(3) if inertia_kg_m2 is None else np.asarray(inertia_kg_m2, dtype=float)
        if J.shape != (3, 3):
            raise DisturbanceError(f"cbf: inertia_kg_m2 must be 3x3, got shape {J.shape}")
        self.inertia_kg_m2 = J
        self.start_s = float(start_s)
        self.scale = float(scale)
        self._world = _map_rows(_world_to_ned(frame))
        self._body = _map_rows(flu_to_frd)

    def paper_values(self, t_paper_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(d_p (k,3) m/s^2, d_eta (k,3) rad/s^2) in the paper's frames at paper times ``t``."""
        t = np.asarray(t_paper_s, dtype=float)
        s = 0.2 * np.sin(0.1 * np.pi * t)
        c = 0.2 * np.cos(0.1 * np.pi * t)
        dp = np.column_stack([s, c, s])
        de = np.column_stack([s + 0.1, c + 0.1, s + 0.2])
        off = t < 0.0
        dp[off] = 0.0
        de[off] = 0.0
        return dp * self.scale, de * self.scale

    def sample(self, t0_us: int, dt_us: int, k: int, state: np.ndarray):
        dp, de = self.paper_values(_times(t0_us, dt_us, k) - self.start_s)
        (wi, ws), (bi, bs) = self._world, self._body
        # the inertia is expressed in FRD: convert the angular acceleration to FRD first, then J @ .
        de_frd = de[:, bi] * bs
        return self.mass_kg * dp[:, wi] * ws, de_frd @ self.inertia_kg_m2.T, np.zeros((k, 3))


class ForceStep:
    """A known external force step (world NED, N), for observer tests: zero before ``start_s``, then
    ``[north_n, east_n, down_n]`` until ``end_s`` (never ends when ``end_s`` <= ``start_s``)."""

    name = "force_step"

    def __init__(self, *, north_n: float = 0.0, east_n: float = 0.0, down_n: float = 0.0, start_s: float = 0.0,
                 end_s: float = 0.0) -> None:
        self.force_ned_n = np.array([north_n, east_n, down_n], dtype=float)
        if not np.all(np.isfinite(self.force_ned_n)):
            raise DisturbanceError("force_step: force components must be finite")
        self.start_s = float(start_s)
        self.end_s = float(end_s)

    def sample(self, t0_us: int, dt_us: int, k: int, state: np.ndarray):
        t = _times(t0_us, dt_us, k)
        on = t >= self.start_s
        if self.end_s > self.start_s:
            on &= t < self.end_s
        f = np.outer(on.astype(float), self.force_ned_n)
        z = np.zeros((k, 3))
        return f, z, z.copy()


class ForceSine:
    """A known sinusoidal external force (world NED, N): ``amp * sin(2 pi freq (t - start))`` for
    ``t >= start_s`` along ``[north, east, down]`` amplitudes; for observer phase-delay tests."""

    name = "force_sine"

    def __init__(self, *, north_n: float = 0.0, east_n: float = 0.0, down_n: float = 0.0, freq_hz: float = 0.5,
                 start_s: float = 0.0) -> None:
        self.amp_ned_n = np.array([north_n, east_n, down_n], dtype=float)
        if not np.all(np.isfinite(self.amp_ned_n)) or not (math.isfinite(freq_hz) and freq_hz > 0):
            raise DisturbanceError("force_sine: amplitudes must be finite and freq_hz > 0")
        self.freq_hz = float(freq_hz)
        self.start_s = float(start_s)

    def sample(self, t0_us: int, dt_us: int, k: int, state: np.ndarray):
        t = _times(t0_us, dt_us, k) - self.start_s
        s = np.where(t >= 0.0, np.sin(2.0 * np.pi * self.freq_hz * t), 0.0)
        z = np.zeros((k, 3))
        return np.outer(s, self.amp_ned_n), z, z.copy()


DISTURBANCE_REGISTRY = Registry("disturbance", "flightsvc.disturbances")
"""Registered disturbances: a class per name; its keyword parameters (read off its constructor, the plant's
``mass_kg`` / ``inertia_kg_m2`` excepted: the registry passes those) are its spec keys."""
_CONTEXT_KEYS = ("mass_kg", "inertia_kg_m2")

for _cls, _summary in (
        (NoDisturbance, "no external force, torque or wind"),
        (PaperWind, "comparison paper's gusting side wind (AR(1) speed and direction; force or air velocity)"),
        (SsaSchedule, "SSA-MPC-SMC paper's scheduled force and torque F_d(t), 10 s <= t < 60 s"),
        (CbfDisturbance, "CBF-QP paper's bounded sinusoidal accelerations (uses the plant's mass and inertia)"),
        (ConstantWind, "constant air velocity (NED) through the drag model"),
        (ForceStep, "external force step (NED) from start_s to end_s"),
        (ForceSine, "sinusoidal external force (NED) from start_s")):
    DISTURBANCE_REGISTRY.register(_cls.name, _cls, params=params_from_signature(_cls.__init__, _CONTEXT_KEYS),
                                  summary=_summary)

DISTURBANCES = RegistryView(DISTURBANCE_REGISTRY, lambda info: info.factory)
"""Registered disturbances by name (name -> class)."""


def _parse_kv(text: str, what: str) -> dict[str, str]:
    try:
        return parse_spec_text(f"{what}:{text}", what)[1]
    except SpecError as e:
        raise DisturbanceError(str(e)) from None


def parse_spec(spec: str) -> tuple[str, dict[str, str]]:
    """``"paper_wind:seed=3,mean_m_s=5"`` -> ``("paper_wind", {"seed": "3", "mean_m_s": "5"})``."""
    try:
        return parse_spec_text(spec, "disturbance")
    except SpecError as e:
        raise DisturbanceError(str(e)) from None


def make_disturbance(
    spec: str | Disturbance | None,
    *,
    mass_kg: float | None = None,
    inertia_kg_m2: Any = None,
    default_seed: int | None = None,
    **params: Any,
) -> Disturbance:
    """Build a registered disturbance.

    ``spec``: a name (``"paper_wind"``), a spec string (``"paper_wind:seed=3,mean_m_s=5"``), an existing
    :class:`Disturbance` (returned as is) or None (``none``).  ``params`` override the spec's values.
    ``mass_kg``/``inertia_kg_m2`` describe the true plant and are passed to the models that need them
    (``cbf``); ``default_seed`` seeds stochastic models whose spec gives no ``seed``.  Unknown names or keys and unparsable values raise :class:`DisturbanceError`.
    """
    if spec is None:
        spec = "none"
    if not isinstance(spec, str):
        if isinstance(spec, Disturbance):
            return spec
        raise DisturbanceError(f"expected a disturbance name, spec string or Disturbance, got {spec!r}")
    try:
        info, kwargs = DISTURBANCE_REGISTRY.resolve(spec)
        declared = info.param_map()
        unknown = [k for k in params if k not in declared]
        if unknown:
            raise SpecError(f"{info.where}: unknown key(s) {unknown} (known: {', '.join(declared) or 'none'})")
        kwargs.update(info.coerce_params(params))
    except SpecError as e:
        raise DisturbanceError(str(e)) from None
    accepted = inspect.signature(info.factory).parameters
    if default_seed is not None and "seed" in accepted and "seed" not in kwargs:
        kwargs["seed"] = int(default_seed)
    if "mass_kg" in accepted:
        if mass_kg is None:
            raise DisturbanceError(f"{info.name}: needs the plant's mass_kg (pass mass_kg=...)")
        kwargs["mass_kg"] = mass_kg
    if "inertia_kg_m2" in accepted:
        kwargs["inertia_kg_m2"] = inertia_kg_m2
    return info.factory(**kwargs)


def _register_template() -> None:
    from .disturbance_template import HalfSineGust

    DISTURBANCE_REGISTRY.register(HalfSineGust.name, HalfSineGust, params=params_from_signature(HalfSineGust.__init__),
                                  summary="half-sine gust along north (the disturbance template)", hidden=True)


_register_template()
