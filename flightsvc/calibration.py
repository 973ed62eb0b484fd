"""Identified thrust -> motor command mapping (the Crazyflie MPC paper's procedure), pure code.

The paper fits a *linear* map between the vehicle's command and the measured thrust (R^2 = 0.9989) and
applies its inverse at every control step to turn the controller's newtons into commands.  Here a sweep of
(raw command, measured thrust per motor) pairs is fitted two ways, both as ``raw = f(thrust_n)``:

* ``linear``:    raw = c0 + c1 T
* ``quadratic``: raw = c0 + c1 T + c2 T^2

and R^2 is reported for each (of the command, as the paper's fit direction is thrust -> command).  The
sweep covers the flight envelope around hover (normalized command 0.25 .. 0.85 by default): over it the
linear fit of the Crazyflie reaches R^2 ~0.992 (the paper: 0.9989), while over the full range it drops to
~0.98 because Foerster's curve is quadratic in the command.  Even in the envelope the linear map is ~4 %
off in thrust at hover, which a controller without an integrator turns into an altitude offset, so the
calibration *uses* the quadratic fit by default; ``use="linear"`` follows the paper exactly.  The
calibration is saved as JSON and loaded by ``flightsvc fly --calibration FILE``; the service then knows
only this calibration, never the plant's true curve.  A battery voltage recorded with the sweep (if any) is
kept in the file for reference.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


class CalibrationError(ValueError):
    pass


@dataclass(frozen=True)
class Fit:
    kind: str
    coeffs_raw: tuple[float, ...]
    """raw command as a polynomial of per-motor thrust (N), ascending powers."""
    r2: float
    rmse_raw: float


@dataclass(frozen=True)
class Calibration:
    profile: str
    raw_unit: str
    raw_min: float
    raw_max: float
    linear: Fit
    quadratic: Fit
    use: str = "quadratic"
    n_samples: int = 0
    thrust_range_n: tuple[float, float] = (0.0, 0.0)
    battery_v: float | None = None
    notes: Mapping[str, Any] = field(default_factory=dict)

    @property
    def fit(self) -> Fit:
        return self.linear if self.use == "linear" else self.quadratic

    def raw_for_thrust(self, thrust_n: float | np.ndarray) -> float | np.ndarray:
        raw = np.polynomial.polynomial.polyval(np.asarray(thrust_n, float), self.fit.coeffs_raw)
        return np.clip(raw, self.raw_min, self.raw_max)

    def u_for_thrust(self, thrust_n: float | np.ndarray) -> float | np.ndarray:
        """Normalized command in [0, 1] for a per-motor thrust (the service's actuation interface)."""
        raw = self.raw_for_thrust(thrust_n)
        u = (raw - self.raw_min) / (self.raw_max - self.raw_min)
        return np.where(np.asarray(thrust_n) <= 0.0, 0.0, np.clip(u, 0.0, 1.0))

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json())

    @staticmethod
    def load(path: str | Path) -> Calibration:
        p = Path(path)
        try:
            d = json.loads(p.read_text())
            fits = {k: Fit(d[k]["kind"], tuple(d[k]["coeffs_raw"]), d[k]["r2"], d[k]["rmse_raw"])
                    for k in ("linear", "quadratic")}
            cal = Calibration(d["profile"], d["raw_unit"], float(d["raw_min"]), float(d["raw_max"]),
                              fits["linear"], fits["quadratic"], d.get("use", "quadratic"), int(d.get("n_samples", 0)),
                              tuple(d.get("thrust_range_n", (0.0, 0.0))), d.get("battery_v"), d.get("notes", {}))
        except FileNotFoundError:
            raise CalibrationError(f"{p}: no such calibration file") from None
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
            raise CalibrationError(f"{p}: not a flightsvc calibration file ({e})") from None
        if cal.use not in ("linear", "quadratic"):
            raise CalibrationError(f"{p}: 'use' must be 'linear' or 'quadratic', not {cal.use!r}")
        return cal


DEFAULT_SWEEP_U = (0.25, 0.85)
"""Normalized command range of the identification sweep (the flight envelope around hover)."""


def _polyfit(x: np.ndarray, y: np.ndarray, deg: int, kind: str) -> Fit:
    c = np.polynomial.polynomial.polyfit(x, y, deg)
    pred = np.polynomial.polynomial.polyval(x, c)
    ss_res = float(np.sum((y - pred) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan")
    return Fit(kind, tuple(float(v) for v in c), r2, float(np.sqrt(ss_res / len(y))))


def fit_calibration(profile_name: str, raw_unit: str, raw_min: float, raw_max: float, raw: np.ndarray,
                    thrust_per_motor_n: np.ndarray, use: str = "quadratic", battery_v: float | None = None,
                    min_thrust_n: float = 1e-9) -> Calibration:
    """Fit raw command as a function of measured per-motor thrust.  Samples with (near) zero thrust (motor
    stopped below its idle command) are excluded: the map is only valid where the motor spins."""
    raw = np.asarray(raw, float)
    T = np.asarray(thrust_per_motor_n, float)
    if raw.shape != T.shape or raw.ndim != 1:
        raise CalibrationError("raw commands and thrusts must be 1-D arrays of the same length")
    ok = np.isfinite(raw) & np.isfinite(T) & (min_thrust_n < T)
    if int(ok.sum()) < 4:
        raise CalibrationError(f"need at least 4 samples with thrust > 0 to fit, got {int(ok.sum())}")
    if use not in ("linear", "quadratic"):
        raise CalibrationError(f"use must be 'linear' or 'quadratic', not {use!r}")
    lin = _polyfit(T[ok], raw[ok], 1, "linear")
    quad = _polyfit(T[ok], raw[ok], 2, "quadratic")
    return Calibration(profile_name, raw_unit, float(raw_min), float(raw_max), lin, quad, use, int(ok.sum()),
                       (float(T[ok].min()), float(T[ok].max())), battery_v)
