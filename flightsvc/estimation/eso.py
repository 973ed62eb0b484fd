"""Extended state observers of the ESO paper (aerial manipulator, ESO-based control).

* :class:`LinearESO` -- the general n-th order ESO with bandwidth parameterization, the paper's eq. (9):
  for ``y^(n) = Delta + u`` it estimates ``y, y', ..., y^(n-1)`` and the lumped term ``Delta`` with gains
  ``a_i = w_o^i * C(n+1, i)`` (all observer poles at ``-w_o``).
* :class:`PositionESO` -- eq. (15): third order per axis (n = 2), estimating ``p``, ``v`` and the
  disturbance acceleration ``Delta_v`` from the measured position and the commanded acceleration
  ``u_v`` (here ``u_v = g e_down + R_frd2ned (-T/m e_z)`` in NED: the specific force the controller asked
  for, plus gravity).  ``Delta_v`` is everything else: drag, wind, the arm's coupling, model error.
* :class:`AttitudeESO` -- eq. (33): second order per axis (n = 1), estimating ``omega`` and
  ``Delta_omega`` from the measured body rates and ``u_omega = M^-1 (tau - omega x M omega)``.

Discretization: the paper writes continuous-time observers.  They run here at the measurement rate
(30-100 Hz) where forward Euler is unstable for useful bandwidths (``w_o dt`` near 1), so each update is the
field's standard discrete ESO (Miklosovic, Radke & Gao 2006, "current estimator" form): the exact chain of
integrators predicts to the sample time, then the innovation corrects with a gain that puts every error
pole at ``exp(-w_o dt)`` -- the discrete image of the paper's bandwidth parameterization (gains cached per
distinct ``dt``).  ``gains`` keeps the paper's continuous ``a_i`` for reference.

Bandwidths: the paper gives no numbers.  With a third-order observer the disturbance estimate lags a
sinusoid of angular frequency ``w`` by ``3 atan(w / w_o)``; the paper's ~0.18 s delay at 0.5 Hz matches
``w_o`` of about 16 rad/s, so the position ESO defaults to 15 rad/s (a 1 cm position noise then gives a
disturbance noise of a few 0.1 m/s^2).  The attitude ESO defaults to 40 rad/s.

Implementation: :func:`eso_update`, :func:`eso_predict` and :class:`ReferenceEsoOps` are the updates in plain
NumPy (``impl="reference"``); the default runs their compiled twins (:class:`._kernels.eso.CompiledEsoOps`),
tested equal within 1e-12 relative.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from math import comb
from typing import Any

import numpy as np

from firmware_profiles.frames import quat_normalize
from flightsvc.control.base import VehicleState

from ._kernels.eso import CompiledEsoOps
from .base import EstimatorHealth, as_vec, finite, make_state


class LinearESO:
    """Eq. (9), vectorized over ``m`` independent channels with per-channel bandwidth.

    State per channel: ``[y_1 .. y_n, Delta]`` (n + 1 values).  ``update(y_meas, u, dt_s)`` advances the
    observer by ``dt_s`` holding ``y_meas`` and ``u`` constant (exact ZOH) and returns the state (m, n+1).
    """

    def __init__(self, order: int, bandwidth_rad_s: Any, x0: np.ndarray | None = None,
                 impl: str = "compiled") -> None:
        if impl not in _OPS:
            raise ValueError(f"LinearESO: impl must be one of {', '.join(_OPS)}, not {impl!r}")
        self.impl = impl
        self.ops = _OPS[impl]
        if order < 1:
            raise ValueError("LinearESO: order n must be >= 1")
        w = np.atleast_1d(np.asarray(bandwidth_rad_s, dtype=float))
        if not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise ValueError(f"LinearESO: bandwidths must be positive, got {w.tolist()}")
        self.n = int(order)
        self.w = w
        self.m = w.size
        self.gains = np.array([[wi**i * comb(self.n + 1, i) for i in range(1, self.n + 2)] for wi in w])
        self.x = np.zeros((self.m, self.n + 1)) if x0 is None else np.array(x0, float).reshape(self.m, self.n + 1)
        self._cache: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}

    def _discrete(self, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Phi, Gamma, L (m, n+1)) for a step of dt_s: the exact chain of integrators and the
        current-estimator gain placing every error pole at exp(-w_o dt) (Ackermann)."""
        key = round(dt_s * 1e7)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        n1 = self.n + 1
        Phi = np.eye(n1)
        for i in range(n1):
            for j in range(i + 1, n1):
                Phi[i, j] = dt_s ** (j - i) / _fact(j - i)
        Gamma = np.array([dt_s ** (self.n - i) / _fact(self.n - i) if i < self.n else 0.0 for i in range(n1)])
        C = np.zeros(n1)
        C[0] = 1.0
        Cp = C @ Phi
        obs = np.vstack([Cp @ np.linalg.matrix_power(Phi, k) for k in range(n1)])
        e_last = np.zeros(n1)
        e_last[-1] = 1.0
        Oinv_e = np.linalg.solve(obs, e_last)
        L = np.empty((self.m, n1))
        for k in range(self.m):
            beta = np.exp(-self.w[k] * dt_s)
            coeffs = np.poly(np.full(n1, beta))  # (z - beta)^(n+1)
            pPhi = sum(c * np.linalg.matrix_power(Phi, n1 - i) for i, c in enumerate(coeffs))
            L[k] = pPhi @ Oinv_e
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = (Phi, Gamma, L)
        return Phi, Gamma, L

    def reset(self, y0: np.ndarray | None = None) -> None:
        self.x[:] = 0.0
        if y0 is not None:
            self.x[:, 0] = np.asarray(y0, float)

    def _vec(self, v: Any) -> np.ndarray:
        a = np.asarray(v, dtype=float)
        return a if a.shape == (self.m,) else np.full(self.m, float(a))

    def update(self, y_meas: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
        if dt_s <= 0.0:
            return self.x
        Phi, Gamma, L = self._discrete(dt_s)
        self.ops.update(self.x, Phi, Gamma, L, self._vec(y_meas), self._vec(u))
        return self.x

    def predict(self, u: np.ndarray, dt_s: float) -> np.ndarray:
        """Open-loop prediction (no measurement) through the chain of integrators, state unchanged."""
        if dt_s <= 0.0:
            return self.x.copy()
        return self.ops.predict(self.x, self._vec(u), dt_s)


def eso_update(x: np.ndarray, Phi: np.ndarray, Gamma: np.ndarray, L: np.ndarray, y: np.ndarray,
               u: np.ndarray) -> None:
    """One step of the discrete ESO (current-estimator form), in place, every channel at once:

        x_bar_k = Phi x_{k-1} + Gamma u_{k-1}          (predict: the chain of integrators over dt)
        x_k     = x_bar_k + L (y_k - C x_bar_k)        (correct; C picks y_1)

    -- the discrete image of eq. (9)'s ``x_i' = x_{i+1} + a_i (y - x_1)``."""
    x_bar = x @ Phi.T + np.outer(u, Gamma)
    x[:] = x_bar + L * (y - x_bar[:, 0])[:, None]


def eso_predict(x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """The chain of integrators ``y_i' = y_{i+1}``, ``y_n' = Delta + u`` advanced exactly by dt (Delta
    held): ``y_i(dt) = sum_{j >= i} y_j dt^(j-i) / (j-i)! + (Delta + u) dt^(n+1-i) / (n+1-i)!``."""
    n = x.shape[1] - 1
    out = x.copy()
    for i in range(n):
        out[:, i] = sum(x[:, j] * dt_s ** (j - i) / math.factorial(j - i) for j in range(i, n))
        out[:, i] += (x[:, n] + u) * dt_s ** (n - i) / math.factorial(n - i)
    return out


class ReferenceEsoOps:
    """The ESO's arithmetic in plain NumPy (``impl="reference"``); :class:`._kernels.eso.CompiledEsoOps` is
    the compiled twin with the same interface, tested equal (within 1e-12 relative: the matrix products sum
    in another order)."""

    update = staticmethod(eso_update)
    predict = staticmethod(eso_predict)

    @staticmethod
    def measure(x: np.ndarray, Phi: np.ndarray, Gamma: np.ndarray, L: np.ndarray, y: Any, u: np.ndarray) -> bool:
        """:func:`eso_update` if ``y`` is a finite vector of one value per channel (else False, unchanged)."""
        y = np.asarray(y, dtype=np.float64)
        if y.shape != (x.shape[0],) or not np.all(np.isfinite(y)):
            return False
        eso_update(x, Phi, Gamma, L, y, u)
        return True

    @staticmethod
    def quat_into(q: Any, out: np.ndarray) -> bool:
        """out = the normalized attitude when ``q`` is a finite 4-vector (else False, out unchanged)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            return False
        out[:] = quat_normalize(q)
        return True

    @staticmethod
    def pose(x: np.ndarray, Phi: np.ndarray, Gamma: np.ndarray, L: np.ndarray, pos: Any, u: np.ndarray,
             q: Any, q_out: np.ndarray) -> bool:
        """A pose for the position ESO: both finite (else False, nothing done), the observer updated with
        the position, ``q_out`` = the normalized attitude."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            return False
        if not ReferenceEsoOps.measure(x, Phi, Gamma, L, pos, u):
            return False
        q_out[:] = quat_normalize(q)
        return True

    @staticmethod
    def estimate(t_us: int, xp: np.ndarray, xw: np.ndarray, u_v: np.ndarray, q: np.ndarray,
                 dt_s: float) -> VehicleState:
        """Eq. (15)'s chain of integrators advanced by dt from the last update (Delta_v and u_v held):
        ``p + dt v + dt^2/2 (Delta_v + u_v)``, ``v + dt (Delta_v + u_v)``; the attitude ESO (eq. 33) as it
        is: ``omega`` and ``Delta_omega``."""
        acc = xp[:, 2] + u_v
        pos = xp[:, 0] + dt_s * xp[:, 1] + 0.5 * dt_s * dt_s * acc
        vel = xp[:, 1] + dt_s * acc
        return make_state(t_us, pos, vel, q.copy(), xw[:, 0].copy(), acc, xp[:, 2].copy(), xw[:, 1].copy())


_OPS = {"compiled": CompiledEsoOps, "reference": ReferenceEsoOps}


def _fact(k: int) -> float:
    r = 1.0
    for i in range(2, k + 1):
        r *= i
    return float(r)


class PositionESO:
    """Eq. (15) on the three NED axes, plus an attitude ESO (eq. 33) when IMU rates are available."""

    name = "eso"

    def __init__(self, mass_kg: float = 1.0, inertia_kg_m2: Any = None, pos_bandwidth_rad_s: Any = 15.0,
                 att_bandwidth_rad_s: Any = 40.0, stale_after_us: int = 200_000, impl: str = "compiled") -> None:
        """``impl``: ``"compiled"`` (default, :class:`._kernels.eso.CompiledEsoOps`) or ``"reference"``
        (:class:`ReferenceEsoOps`, the readable updates, tested equal)."""
        if impl not in _OPS:
            raise ValueError(f"eso: impl must be one of {', '.join(_OPS)}, not {impl!r}")
        self.impl = impl
        self._ops = _OPS[impl]
        self.mass_kg = float(mass_kg)
        J = np.eye(3) if inertia_kg_m2 is None else np.asarray(inertia_kg_m2, float)
        self.J = J if J.shape == (3, 3) else np.diag(J)
        self.pos_w = np.broadcast_to(np.asarray(pos_bandwidth_rad_s, float), (3,)).copy()
        self.att_w = np.broadcast_to(np.asarray(att_bandwidth_rad_s, float), (3,)).copy()
        self.stale_after_us = int(stale_after_us)
        self.reset()

    def reset(self) -> None:
        self.pos = LinearESO(2, self.pos_w, impl=self.impl)
        self.att = LinearESO(1, self.att_w, impl=self.impl)
        self._t_pos: int | None = None
        self._t_att: int | None = None
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._u_v = np.array([0.0, 0.0, 0.0])
        self._u_w = np.zeros(3)
        self._now_us = 0
        self._n_pose = self._n_imu = self._n_late = self._n_rej = 0
        self._n_in = 0  # inputs so far (the estimate cache's key)
        self._last: tuple[int, int, VehicleState] | None = None

    def on_pose(self, t_us: int, pos_ned_m: np.ndarray, q_frd2ned: np.ndarray,
                vel_ned_m_s: np.ndarray | None = None, rates_frd_rad_s: np.ndarray | None = None) -> None:
        t_us = int(t_us)
        if self._t_pos is not None and t_us > self._t_pos:
            # the hot path: finiteness checked, the observer updated and the attitude kept, compiled
            Phi, Gamma, L = self.pos._discrete((t_us - self._t_pos) * 1e-6)
            try:
                ok = self._ops.pose(self.pos.x, Phi, Gamma, L, pos_ned_m, self._u_v, q_frd2ned, self._q)
            except TypeError:  # not C-contiguous float64 vectors
                ok = self._ops.pose(self.pos.x, Phi, Gamma, L, as_vec(pos_ned_m), self._u_v,
                                      as_vec(q_frd2ned), self._q)
            self._n_in += 1
            if not ok:
                self._n_rej += 1
                return
            self._t_pos = t_us
            self._now_us = max(self._now_us, t_us)
            self._n_pose += 1
            return
        pos, q = as_vec(pos_ned_m), as_vec(q_frd2ned)
        if not finite(pos, q):
            self._n_rej += 1
            return
        self._n_in += 1
        self._now_us = max(self._now_us, t_us)
        if self._t_pos is not None:
            self._n_late += 1  # an observer has no use for the past: dropped
            return
        self.pos.reset(pos)
        if vel_ned_m_s is not None and finite(vel_ned_m_s):
            self.pos.x[:, 1] = vel_ned_m_s
        self._t_pos = t_us
        self._ops.quat_into(q, self._q)
        self._n_pose += 1
        if rates_frd_rad_s is not None and finite(rates_frd_rad_s) and self._t_att is None:
            self.att.reset(rates_frd_rad_s)

    def on_imu(self, t_us: int, accel_frd_m_s2: np.ndarray, gyro_frd_rad_s: np.ndarray) -> None:
        t_us = int(t_us)
        self._n_in += 1
        if self._t_att is not None and t_us > self._t_att:
            Phi, Gamma, L = self.att._discrete((t_us - self._t_att) * 1e-6)
            try:
                ok = self._ops.measure(self.att.x, Phi, Gamma, L, gyro_frd_rad_s, self._u_w)
            except TypeError:
                ok = self._ops.measure(self.att.x, Phi, Gamma, L, as_vec(gyro_frd_rad_s), self._u_w)
            if not ok:
                self._n_rej += 1
                return
            self._t_att = t_us
            self._n_imu += 1
            return
        gyro = as_vec(gyro_frd_rad_s)
        if not finite(gyro):
            self._n_rej += 1
            return
        if self._t_att is not None:
            self._n_late += 1
            return
        self.att.reset(gyro)
        self._t_att = t_us
        self._n_imu += 1

    def on_command(self, t_us: int, acc_cmd_ned_m_s2: np.ndarray | None,
                   ang_acc_cmd_frd_rad_s2: np.ndarray | None) -> None:
        self._n_in += 1
        if acc_cmd_ned_m_s2 is not None and finite(acc_cmd_ned_m_s2):
            self._u_v = as_vec(acc_cmd_ned_m_s2).copy()
        if ang_acc_cmd_frd_rad_s2 is not None and finite(ang_acc_cmd_frd_rad_s2):
            self._u_w = as_vec(ang_acc_cmd_frd_rad_s2).copy()

    def estimate(self, t_us: int) -> VehicleState | None:
        if self._t_pos is None:
            return None
        t_us = int(t_us)
        if t_us > self._now_us:
            self._now_us = t_us
        last = self._last
        if last is not None and last[0] == t_us and last[1] == self._n_in:
            return last[2]  # asked again for the same instant with no new input (the runner does)
        dt = (t_us - self._t_pos) * 1e-6
        s = self._ops.estimate(t_us, self.pos.x, self.att.x, self._u_v, self._q, dt if dt > 0.0 else 0.0)
        self._last = (t_us, self._n_in, s)
        return s

    @property
    def disturbance_acc_ned_m_s2(self) -> np.ndarray:
        return self.pos.x[:, 2].copy()

    @property
    def disturbance_ang_acc_frd_rad_s2(self) -> np.ndarray:
        return self.att.x[:, 1].copy()

    def health(self) -> EstimatorHealth:
        if self._t_pos is None:
            return EstimatorHealth(False, 0, 0, self._n_imu, self._n_late, self._n_rej, "no pose yet")
        age = max(0, self._now_us - self._t_pos)
        return EstimatorHealth(age <= self.stale_after_us, age, self._n_pose, self._n_imu, self._n_late,
                               self._n_rej)

    def internals(self) -> Mapping[str, Any]:
        return {"delta_v_ned_m_s2": self.pos.x[:, 2].tolist(), "delta_omega_frd_rad_s2": self.att.x[:, 1].tolist(),
                "u_v_ned_m_s2": self._u_v.tolist()}

    def config(self) -> Mapping[str, Any]:
        impl = {} if self.impl == "compiled" else {"impl": self.impl}  # the default's record as it was
        return {"name": self.name, "pos_bandwidth_rad_s": self.pos_w.tolist(),
                "att_bandwidth_rad_s": self.att_w.tolist(), "mass_kg": self.mass_kg, **impl}
