"""``kalman``: mocap position + attitude fused with the IMU (a linear Kalman filter; filterpy's
``KalmanFilter.update`` is the reference implementation of its update).

Model (NED, SI units):

* Translation: a linear Kalman filter on ``x = [pos_ned_m, vel_ned_m_s]`` driven by the accelerometer:
  ``a_ned = R_frd2ned(q) f_frd + g e_down`` is the known input, white accelerometer noise is the
  process noise (``Q = sigma_a^2 G G^T`` with ``G = [dt^2/2 I; dt I]``).  Without IMU samples the filter
  falls back to a constant-velocity model with a larger process noise (``no_imu_accel_sigma_m_s2``).
* Position update from the mocap-like pose, ``H = [I 0]``, ``R = sigma_p^2 I``, Joseph form, with a
  chi-square gate (3 dof, 99.9 %) against outliers.
* Attitude: the gyro propagates the quaternion; each mocap attitude pulls it back with a complementary
  gain (``attitude_gain`` per update).  A full multiplicative EKF would couple attitude and velocity error;
  at the mocap rates used here (30-100 Hz) the complementary form is within noise and far cheaper.
* Late, out-of-order measurements: inputs of the last ``history_us`` are kept with filter snapshots (one per
  ``SNAPSHOT_EVERY_US``); a measurement older than the filter time rewinds to the snapshot before it and
  replays the inputs after it (fixed-lag rewind-and-replay).  Older than the history: rejected and counted.
* Missing measurements: prediction only; the covariance grows and ``health().ok`` turns False once the
  last fused position is older than ``stale_after_us``.

Implementation: the functions and :class:`ReferenceKalman` below are the filter as written here, in plain
NumPy (``impl="reference"``).  The default (``impl="compiled"``) is its compiled twin
:class:`._kernels.kalman.CompiledKalman`: the whole input path (checks, event log, prediction, gated update,
attitude pull, snapshots, rewind-and-replay, pruning) is one compiled call per measurement on preallocated
arrays, and ``estimate`` one more; tested equal to the reference (1e-12 relative).  ``update="filterpy"``
does every position update with filterpy's ``KalmanFilter.update`` instead (in either implementation; in
the compiled one through numba's object mode, its block compiled once per process on first use, ~1 s with
the filterpy import): the check that the update arithmetic is filterpy's, at ~10x the cost.

Velocity source (``velocity=``): ``filter`` (the KF velocity, the default) or ``finite_difference`` as in
the Crazyflie MPC paper ("velocity estimated via finite differences on the MoCap position signal, with the
onboard Kalman estimate used as a fallback for anomalous readings"):

* The finite difference is the least-squares slope of the mocap positions of the last ``fd_window_s``
  seconds (at least the two newest samples): a weighted mean of the two-point differences over the window
  (Savitzky-Golay first-derivative weights), i.e. differencing over a short window, the usual practice;
  ``fd_window_s=0`` is the plain two-point backward difference ``(p_k - p_{k-1}) / dt``.  Late positions
  are inserted in time order.
* Window: over a span ``T`` of positions with noise ``sigma`` every ``dt`` the slope's noise variance is
  ``12 sigma^2 dt / T^3`` per axis and it lags by ``T / 2`` (it is the velocity at the window's mean time,
  an error ``a T / 2`` under acceleration ``a``).  The default (``fd_window_s=None``) takes the ``T``
  minimizing the sum, ``T^5 = 72 sigma^2 dt / a^2``, with ``sigma = pos_noise_m``, ``dt`` the measured
  pose interval and ``a = fd_accel_m_s2`` (1 m/s^2): 24 ms at a motion-capture 0.1 mm and 100 Hz (two or
  three samples, what a mocap setup like the paper's differences over), 45 ms at 0.5 mm, 0.15 s at the ESO
  paper's 1 cm (where the two-point difference has sqrt(2) sigma / dt = 1.4 m/s of noise per axis).
* Fallback to the KF velocity when the reading is anomalous: a position of the window failed the filter's
  outlier gate, the slope disagrees with the filter's velocity at the window's mean time by more than
  ``fd_gate_sigma`` of their combined spread on an axis, or the newest position is older than
  ``stale_after_us``.  ``internals()`` counts the fallbacks and gives the window in use.

Both sources are measured in ``bench/estimators.py`` (the two-point difference too).  With the IMU the
filter is far better at the 1 cm noise (0.02 vs 0.11 m/s on the bench's helix); the finite difference is
the choice for comparing with the paper.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned, quat_mul, quat_normalize
from flightsvc.control.base import VehicleState

from ._kernels.kalman import (
    BAD_SHAPE,
    FD_CAP,
    FD_MAX_WINDOW_S,
    GATED,
    IGNORED,
    LATE,
    OK,
    REJECTED,
    SNAPSHOT_EVERY_US,
    CompiledKalman,
)
from ._kernels.kalman import IMU_EVENT as _IMU
from ._kernels.kalman import POSE_EVENT as _POSE
from .base import EstimatorHealth, as_vec, make_state

_CHI2_3DOF_999 = 16.266


@dataclass(frozen=True)
class KalmanConfig:
    pos_noise_m: float = 0.010
    accel_noise_m_s2: float = 0.35
    """Accelerometer white noise plus unmodelled acceleration (1 sigma)."""
    no_imu_accel_sigma_m_s2: float = 3.0
    attitude_gain: float = 0.15
    gate_chi2: float = _CHI2_3DOF_999
    history_us: int = 500_000
    stale_after_us: int = 200_000
    velocity: str = "filter"
    fd_window_s: float | None = None
    """Finite-difference velocity: span of the mocap positions the slope is fitted to (0: the two newest,
    the plain backward difference); None: sized from the noise and the pose rate (module docstring)."""
    fd_accel_m_s2: float = 1.0
    """The acceleration the automatic window is sized for (its lag error against its noise)."""
    fd_gate_sigma: float = 4.0
    update: str = "compiled"
    """``compiled``: the position update as compiled code (the same Joseph-form arithmetic as filterpy's,
    tested equal); ``filterpy``: ``KalmanFilter.update`` itself (the reference, several times the cost)."""
    impl: str = "compiled"
    """``compiled``: the whole filter as compiled calls (:class:`._kernels.kalman.CompiledKalman`);
    ``reference``: the readable NumPy filter (:class:`ReferenceKalman`), tested equal."""

    def __post_init__(self) -> None:
        if self.velocity not in ("filter", "finite_difference"):
            raise ValueError(f"kalman: velocity must be 'filter' or 'finite_difference', not {self.velocity!r}")
        for name in ("pos_noise_m", "accel_noise_m_s2", "no_imu_accel_sigma_m_s2", "gate_chi2", "fd_gate_sigma",
                     "fd_accel_m_s2"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"kalman: {name} must be a positive number, got {v!r}")
        if not 0.0 < self.attitude_gain <= 1.0:
            raise ValueError(f"kalman: attitude_gain must be in (0, 1], got {self.attitude_gain!r}")
        if self.impl not in ("compiled", "reference"):
            raise ValueError(f"kalman: impl must be 'compiled' or 'reference', not {self.impl!r}")
        if self.update not in ("compiled", "filterpy"):
            raise ValueError(f"kalman: update must be 'compiled' or 'filterpy', not {self.update!r}")
        if self.fd_window_s is not None and not (np.isfinite(self.fd_window_s)
                                                 and 0.0 <= self.fd_window_s <= FD_MAX_WINDOW_S):
            raise ValueError(f"kalman: fd_window_s must be None or in [0, {FD_MAX_WINDOW_S:g}] s, "
                             f"got {self.fd_window_s!r}")
        if self.history_us < 0 or self.stale_after_us <= 0:
            raise ValueError("kalman: history_us must be >= 0 and stale_after_us > 0")


# --- the readable filter (the reference) -------------------------------------------------------------------


@dataclass
class FilterState:
    """What the filter carries from one measurement to the next (and a snapshot saves)."""

    x: np.ndarray
    """[pos_ned_m (3), vel_ned_m_s (3)]."""
    P: np.ndarray
    """(6, 6) covariance of x."""
    q_frd2ned: np.ndarray
    acc_ned_m_s2: np.ndarray
    """The last IMU sample as an NED acceleration (specific force rotated, gravity added): the input u."""
    gyro_frd_rad_s: np.ndarray
    have_imu: bool
    t_us: float
    """The filter time (float, as the compiled filter keeps it)."""
    last_pose_us: float
    have_pose: bool

    def copy(self) -> FilterState:
        return FilterState(self.x.copy(), self.P.copy(), self.q_frd2ned.copy(), self.acc_ned_m_s2.copy(),
                           self.gyro_frd_rad_s.copy(), self.have_imu, self.t_us, self.last_pose_us, self.have_pose)


@dataclass
class _Event:
    t_us: float
    seq: int
    kind: int  # _IMU or _POSE
    a: np.ndarray  # IMU: specific force FRD; pose: pos_ned_m
    b: np.ndarray  # IMU: gyro FRD; pose: the normalized q_frd2ned


@dataclass
class _FdRow:
    t_us: float
    pos_ned_m: np.ndarray
    outlier: bool = False


_I3 = np.eye(3)
_H = np.hstack([_I3, np.zeros((3, 3))])
"""The measurement matrix of a position: ``z = H x``."""


def rotation_quat(rotvec: np.ndarray) -> np.ndarray:
    """The unit quaternion of the rotation vector ``rotvec`` (rad), ``[cos(|r|/2), sin(|r|/2) r/|r|]``
    (first order below 1e-12 rad)."""
    x, y, z = rotvec
    ang = math.sqrt(x * x + y * y + z * z)
    if ang < 1e-12:
        return np.array([1.0, 0.5 * x, 0.5 * y, 0.5 * z])
    s = math.sin(0.5 * ang) / ang
    return np.array([math.cos(0.5 * ang), x * s, y * s, z * s])


def kf_predict(f: FilterState, dt_s: float, sigma_a_m_s2: float) -> None:
    """Prediction over dt with the last IMU acceleration as the known input (none: constant velocity):

        x <- F x + G u,   P <- F P F' + sigma_a^2 G G',   F = [[I, dt I], [0, I]],  G = [dt^2/2 I; dt I]

    and the attitude by the last gyro: ``q <- q (x) exp(omega dt / 2)``."""
    u = f.acc_ned_m_s2 if f.have_imu else np.zeros(3)
    h = 0.5 * dt_s * dt_s
    F = np.block([[_I3, dt_s * _I3], [np.zeros((3, 3)), _I3]])
    G = np.vstack([h * _I3, dt_s * _I3])
    f.x[:3] += dt_s * f.x[3:] + h * u
    f.x[3:] += dt_s * u
    f.P = F @ f.P @ F.T + sigma_a_m_s2**2 * (G @ G.T)
    if f.have_imu:
        f.q_frd2ned = quat_normalize(quat_mul(f.q_frd2ned, rotation_quat(f.gyro_frd_rad_s * dt_s)))


def kf_update_position(f: FilterState, z_ned_m: np.ndarray, r_m2: float, gate_chi2: float, force: bool) -> bool:
    """The gated Kalman update with a position (``H = [I 0]``, ``R = r I``), Joseph form:

        y = z - H x,  S = H P H' + R,  d^2 = y' S^-1 y  (kept if d^2 <= gate, or ``force``)
        K = P H' S^-1,  x <- x + K y,  P <- (I - K H) P (I - K H)' + K R K'

    Returns whether it was kept."""
    R = r_m2 * _I3
    S = _H @ f.P @ _H.T + R
    if not np.linalg.det(S) > 0.0:
        return False
    S_inv = np.linalg.inv(S)
    y = z_ned_m - _H @ f.x
    if not (force or y @ S_inv @ y <= gate_chi2):
        return False
    K = f.P @ _H.T @ S_inv
    f.x = f.x + K @ y
    IKH = np.eye(6) - K @ _H
    P = IKH @ f.P @ IKH.T + K @ R @ K.T
    f.P = 0.5 * (P + P.T)
    return True


def filterpy_update_position(f: FilterState, z_ned_m: np.ndarray, r_m2: float, gate_chi2: float,
                             force: bool) -> bool:
    """:func:`kf_update_position` done by filterpy's ``KalmanFilter.update`` (``update="filterpy"``)."""
    from filterpy.kalman import KalmanFilter  # imported when used (filterpy -> scipy.stats is slow)

    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.H, kf.R = _H.copy(), r_m2 * _I3
    kf.x, kf.P = f.x.copy().reshape(6, 1), f.P.copy()
    kf.update(z_ned_m.reshape(3, 1))
    if not (force or float(kf.y[:, 0] @ (kf.SI @ kf.y[:, 0])) <= gate_chi2):
        return False
    f.x, f.P = kf.x[:, 0].copy(), kf.P.copy()
    return True


def attitude_pull(f: FilterState, q_meas: np.ndarray, gain: float) -> None:
    """The complementary attitude correction: normalized linear interpolation toward the measured attitude
    by ``gain`` (slerp to first order for these small steps), the shorter way round."""
    sgn = -1.0 if float(f.q_frd2ned @ q_meas) < 0.0 else 1.0
    f.q_frd2ned = quat_normalize((1.0 - gain) * f.q_frd2ned + gain * sgn * q_meas)


class ReferenceKalman:
    """The filter of the module doc in plain NumPy (``impl="reference"``): the equations above, with the
    event log, snapshots and rewind-and-replay as Python lists.  :class:`._kernels.kalman.CompiledKalman`
    (the default) is its compiled twin, tested equal (within 1e-12 relative: its matrix products sum in
    another order).  ``cfg`` is a :class:`KalmanConfig`."""

    def __init__(self, cfg: KalmanConfig) -> None:
        self.cfg = cfg
        self.f = FilterState(np.zeros(6), np.zeros((6, 6)), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3),
                             np.zeros(3), False, 0.0, 0.0, False)
        self.initialized = False
        self.events: list[_Event] = []  # sorted by (t_us, seq)
        self.snapshots: list[tuple[float, int, FilterState]] = []  # (t_us, seq, state after that event)
        self.fd_rows: list[_FdRow] = []  # sorted by t_us
        self.fd_dt_us = 0.0  # running mean of the pose interval (for the automatic window)
        self.rates_frd_rad_s: np.ndarray | None = None  # the vehicle's own rates, used without IMU
        self.seq = 0
        self.n_pose = self.n_imu = self.n_late = self.n_rej = 0
        self.now_us = 0
        self.fd_fallbacks = 0

    # --- inputs ---------------------------------------------------------------------------------------
    def on_pose(self, t_us: int, pos_ned_m: Any, q_frd2ned: Any, rates_frd_rad_s: Any | None) -> int:
        pos, q = as_vec(pos_ned_m), as_vec(q_frd2ned)
        rates = np.empty(0) if rates_frd_rad_s is None else as_vec(rates_frd_rad_s)
        if pos.shape != (3,) or q.shape != (4,) or rates.shape not in ((0,), (3,)):
            return BAD_SHAPE
        self.now_us = max(self.now_us, t_us)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(q))):
            self.n_rej += 1
            return REJECTED
        if rates.shape == (3,) and np.all(np.isfinite(rates)):
            self.rates_frd_rad_s = rates.copy()
        return self._ingest(float(t_us), _POSE, pos.copy(), quat_normalize(q))

    def on_imu(self, t_us: int, accel_frd_m_s2: Any, gyro_frd_rad_s: Any) -> int:
        accel, gyro = as_vec(accel_frd_m_s2), as_vec(gyro_frd_rad_s)
        if accel.shape != (3,) or gyro.shape != (3,):
            return BAD_SHAPE
        self.now_us = max(self.now_us, t_us)
        if not (np.all(np.isfinite(accel)) and np.all(np.isfinite(gyro))):
            self.n_rej += 1
            return REJECTED
        return self._ingest(float(t_us), _IMU, accel.copy(), gyro.copy())

    # --- the filter -----------------------------------------------------------------------------------
    def _apply(self, ev: _Event) -> bool:
        """One event into the filter: predict to its time, then the IMU sample becomes the input, or the
        position updates (gated) and the attitude is pulled.  False for a position the gate rejected."""
        f, c = self.f, self.cfg
        dt_s = (ev.t_us - f.t_us) * 1e-6
        if dt_s > 0.0:
            kf_predict(f, dt_s, c.accel_noise_m_s2 if f.have_imu else c.no_imu_accel_sigma_m_s2)
            f.t_us = ev.t_us
        if ev.kind == _IMU:
            f.gyro_frd_rad_s = ev.b.copy()
            f.acc_ned_m_s2 = R_frd2ned(f.q_frd2ned) @ ev.a + np.array([0.0, 0.0, GRAVITY_M_S2])
            f.have_imu = True
            return True
        # after a long gap the filter is uncertain anyway: the measurement that re-anchors it is not gated
        force = not (f.have_pose and ev.t_us - f.last_pose_us < c.stale_after_us)
        update = filterpy_update_position if c.update == "filterpy" else kf_update_position
        ok = update(f, ev.a, c.pos_noise_m**2, c.gate_chi2, force)
        if ok:
            f.last_pose_us, f.have_pose = ev.t_us, True
        attitude_pull(f, ev.b, c.attitude_gain)
        return ok

    def _snapshot(self, t_us: float, seq: int) -> None:
        # one per snapshot interval: a late measurement replays at most that much of the log
        if self.snapshots and t_us - self.snapshots[-1][0] < SNAPSHOT_EVERY_US:
            return
        self.snapshots.append((t_us, seq, self.f.copy()))

    def _ingest(self, t_us: float, kind: int, a: np.ndarray, b: np.ndarray) -> int:
        if not self.initialized:
            if kind != _POSE:
                return IGNORED  # nothing to propagate yet
            sig_p2 = self.cfg.pos_noise_m**2
            self.f = FilterState(np.r_[a, 0.0, 0.0, 0.0], np.diag([sig_p2] * 3 + [0.5**2] * 3), b.copy(),
                                 np.zeros(3), np.zeros(3), False, t_us, t_us, True)
            self.initialized = True
            self.n_pose += 1
            self.seq += 1
            self.events = [_Event(t_us, self.seq, kind, a, b)]
            self.snapshots, self.fd_rows = [], []
            if self.cfg.velocity == "finite_difference":
                self._fd_insert(t_us, a)
            self._snapshot(t_us, self.seq)
            return OK
        if t_us < self.f.t_us - self.cfg.history_us:
            self.n_rej += 1
            return REJECTED
        self.seq += 1
        ev = _Event(t_us, self.seq, kind, a, b)
        fd_row = self._fd_insert(t_us, a) if kind == _POSE and self.cfg.velocity == "finite_difference" else None
        code = OK
        if t_us >= self.f.t_us:
            self.events.append(ev)
            ok = self._apply(ev)
            if kind == _POSE:
                self._snapshot(t_us, ev.seq)
        else:  # late: rewind to the newest snapshot before it, replay the log from there
            self.n_late += 1
            code = LATE
            before = [i for i, s in enumerate(self.snapshots) if s[0] < t_us]
            if not before:
                self.n_rej += 1
                if fd_row is not None:
                    self.fd_rows.remove(fd_row)  # not fused, not differenced
                return REJECTED
            s = before[-1]
            i = len(self.events)
            while i > 0 and (t_us, ev.seq) < (self.events[i - 1].t_us, self.events[i - 1].seq):
                i -= 1
            self.events.insert(i, ev)
            s_t, s_seq, state = self.snapshots[s]
            self.f = state.copy()
            del self.snapshots[s + 1:]
            ok = True
            for e in self.events:
                if (e.t_us, e.seq) <= (s_t, s_seq):
                    continue
                res = self._apply(e)
                if e.seq == ev.seq:
                    ok = res
                if e.kind == _POSE:
                    self._snapshot(e.t_us, e.seq)
        if kind == _IMU:
            self.n_imu += 1
        elif ok:
            self.n_pose += 1
        else:
            self.n_rej += 1
            if fd_row is not None:
                fd_row.outlier = True  # an outlier reading: the finite difference through it is anomalous
            code = GATED
        self._prune()
        return code

    def _prune(self) -> None:
        """Forget what is older than the history: keep the newest snapshot at or before the horizon and the
        events after it."""
        horizon = self.f.t_us - self.cfg.history_us
        old = [i for i, s in enumerate(self.snapshots) if s[0] <= horizon]
        if old and old[-1] > 0:
            del self.snapshots[:old[-1]]
            t0, seq0, _ = self.snapshots[0]
            self.events = [e for e in self.events if (e.t_us, e.seq) > (t0, seq0)]

    # --- finite-difference velocity -------------------------------------------------------------------
    def fd_window_us(self) -> float:
        """Fixed, or the span T minimizing a least-squares slope's error: ``T^5 = 72 sigma^2 dt / a^2``."""
        c = self.cfg
        if c.fd_window_s is not None:
            return c.fd_window_s * 1e6
        dt_s = self.fd_dt_us * 1e-6
        if not dt_s > 0.0:
            return 0.0
        T = (72.0 * c.pos_noise_m**2 * dt_s / c.fd_accel_m_s2**2) ** 0.2
        return min(T, FD_MAX_WINDOW_S) * 1e6

    def _fd_insert(self, t_us: float, pos: np.ndarray) -> _FdRow | None:
        """Insert a position into the time-sorted buffer (None: older than any window can use)."""
        rows, win = self.fd_rows, self.fd_window_us()
        if len(rows) >= 2 and t_us < rows[-1].t_us - win and t_us < rows[-2].t_us:
            return None
        if rows and t_us > rows[-1].t_us:  # the pose interval, averaged (in order only)
            dt = t_us - rows[-1].t_us
            self.fd_dt_us = dt if self.fd_dt_us <= 0.0 else self.fd_dt_us + 0.05 * (dt - self.fd_dt_us)
        if len(rows) == FD_CAP:
            del rows[0]
        i = len(rows)
        while i > 0 and rows[i - 1].t_us > t_us:
            i -= 1
        row = _FdRow(t_us, pos.copy())
        rows.insert(i, row)
        # keep only what a window can need (at least the two newest)
        keep = win if self.cfg.fd_window_s is not None else 2.0 * win  # the automatic window changes slowly
        lo = 0
        while lo < len(rows) - 2 and rows[lo].t_us < rows[-1].t_us - keep:
            lo += 1
        del rows[:lo]
        return row if i >= lo else None

    def _fd_velocity(self, t_us: float, vel: np.ndarray, acc: np.ndarray) -> bool:
        """The least-squares slope of the window's positions into ``vel``, or False (``vel`` untouched) when
        the reading is anomalous: too few or stale positions, an outlier in the window, or a slope off the
        filter's velocity (carried back to the window's mean time) by more than the gate."""
        rows, c = self.fd_rows, self.cfg
        if len(rows) < 2 or t_us - rows[-1].t_us > c.stale_after_us:
            return False
        win = self.fd_window_us()
        lo = len(rows) - 2
        while lo > 0 and rows[lo - 1].t_us >= rows[-1].t_us - win:
            lo -= 1
        w = rows[lo:]
        if any(r.outlier for r in w):
            return False
        t_c = sum(r.t_us for r in w) / len(w)
        tau_s = np.array([(r.t_us - t_c) * 1e-6 for r in w])
        denom = float(tau_s @ tau_s)
        if not denom > 0.0:
            return False
        p = np.array([r.pos_ned_m for r in w])
        slope = tau_s @ (p - p.mean(axis=0)) / denom
        v_c = vel - acc * (t_us - t_c) * 1e-6
        gate = c.fd_gate_sigma * np.sqrt(c.pos_noise_m**2 / denom + np.maximum(np.diag(self.f.P)[3:], 0.0))
        if np.any(np.abs(slope - v_c) > gate):
            return False
        vel[:] = slope
        return True

    # --- outputs --------------------------------------------------------------------------------------
    def estimate(self, t_us: int) -> VehicleState:
        """The state predicted to ``t_us`` (the filter unchanged)."""
        self.now_us = max(self.now_us, t_us)
        f = self.f
        dt_s = max(0.0, (float(t_us) - f.t_us) * 1e-6)
        acc = f.acc_ned_m_s2.copy() if f.have_imu else np.zeros(3)
        pos = f.x[:3] + dt_s * f.x[3:] + 0.5 * dt_s * dt_s * acc
        vel = f.x[3:] + dt_s * acc
        q = f.q_frd2ned.copy()
        if f.have_imu and dt_s > 0.0:
            q = quat_normalize(quat_mul(q, rotation_quat(f.gyro_frd_rad_s * dt_s)))
        if f.have_imu:
            rates = f.gyro_frd_rad_s.copy()
        else:
            rates = self.rates_frd_rad_s.copy() if self.rates_frd_rad_s is not None else np.zeros(3)
        if self.cfg.velocity == "finite_difference" and not self._fd_velocity(float(t_us), vel, acc):
            self.fd_fallbacks += 1
        return make_state(t_us, pos, vel, q, rates, acc)

    @property
    def x(self) -> np.ndarray:
        return self.f.x.copy()

    @property
    def P(self) -> np.ndarray:
        return self.f.P.copy()

    @property
    def counts(self) -> tuple[int, int, int, int]:
        """(poses fused, IMU samples, late measurements, rejected measurements)."""
        return self.n_pose, self.n_imu, self.n_late, self.n_rej

    @property
    def last_pose_us(self) -> int:
        return int(self.f.last_pose_us)

    @property
    def n_events(self) -> int:
        """Measurements kept in the event log (for replay)."""
        return len(self.events)

    @property
    def n_snapshots(self) -> int:
        return len(self.snapshots)

    @property
    def fd_window_s(self) -> float:
        return self.fd_window_us() * 1e-6


class KalmanEstimator:
    name = "kalman"

    def __init__(self, config: KalmanConfig | None = None, **overrides: Any) -> None:
        base = config or KalmanConfig()
        if overrides:
            unknown = set(overrides) - set(KalmanConfig.__dataclass_fields__)
            if unknown:
                raise ValueError(f"kalman: unknown parameter(s) {sorted(unknown)}; "
                                 f"known: {sorted(KalmanConfig.__dataclass_fields__)}")
            base = KalmanConfig(**{**base.__dict__, **overrides})
        self.cfg = base
        self.reset()

    # --- lifecycle -------------------------------------------------------------------------------------
    def reset(self) -> None:
        self.filter: CompiledKalman | ReferenceKalman = (
            CompiledKalman(self.cfg) if self.cfg.impl == "compiled" else ReferenceKalman(self.cfg))
        self._ready = False  # a first pose has initialized the filter
        self._n_in = 0  # inputs so far (the estimate cache's key)
        self._last: tuple[int, int, VehicleState] | None = None

    # --- inputs ----------------------------------------------------------------------------------------
    def on_pose(self, t_us: int, pos_ned_m: np.ndarray, q_frd2ned: np.ndarray,
                vel_ned_m_s: np.ndarray | None = None, rates_frd_rad_s: np.ndarray | None = None) -> None:
        self._n_in += 1
        code = self.filter.on_pose(int(t_us), pos_ned_m, q_frd2ned, rates_frd_rad_s)
        if code == OK:
            self._ready = True
        elif code == BAD_SHAPE:
            raise ValueError("kalman.on_pose: pos_ned_m must have 3 elements, q_frd2ned 4, rates 3")

    def on_imu(self, t_us: int, accel_frd_m_s2: np.ndarray, gyro_frd_rad_s: np.ndarray) -> None:
        self._n_in += 1
        if self.filter.on_imu(int(t_us), accel_frd_m_s2, gyro_frd_rad_s) == BAD_SHAPE:
            raise ValueError("kalman.on_imu: accel_frd_m_s2 and gyro_frd_rad_s must have 3 elements")

    def on_command(self, t_us: int, acc_cmd_ned_m_s2: np.ndarray | None,
                   ang_acc_cmd_frd_rad_s2: np.ndarray | None) -> None:
        return None

    # --- outputs ---------------------------------------------------------------------------------------
    def estimate(self, t_us: int) -> VehicleState | None:
        if not self._ready:
            return None
        t_us = int(t_us)
        last = self._last
        if last is not None and last[0] == t_us and last[1] == self._n_in:
            return last[2]  # asked again for the same instant with no new input (the runner does)
        s = self.filter.estimate(t_us)
        self._last = (t_us, self._n_in, s)
        return s

    @property
    def x(self) -> np.ndarray:
        """The filter state [pos_ned_m, vel_ned_m_s] at the filter time (a copy)."""
        return self.filter.x

    @property
    def P(self) -> np.ndarray:
        """The state covariance (6, 6) at the filter time (a copy)."""
        return self.filter.P

    def health(self) -> EstimatorHealth:
        f = self.filter
        n_pose, n_imu, n_late, n_rej = f.counts
        if not f.initialized:
            return EstimatorHealth(False, 0, n_pose, n_imu, n_late, n_rej, "no pose yet")
        age = max(0, f.now_us - f.last_pose_us)
        ok = age <= self.cfg.stale_after_us
        return EstimatorHealth(ok, age, n_pose, n_imu, n_late, n_rej,
                               "" if ok else f"prediction only for {age / 1e3:.0f} ms")

    def internals(self) -> Mapping[str, Any]:
        P = np.diag(self.P)
        h = self.health()
        return {"pos_sigma_m": np.sqrt(P[:3]).tolist(), "vel_sigma_m_s": np.sqrt(P[3:]).tolist(),
                "healthy": h.ok, "pose_age_us": h.pose_age_us, "n_late": h.n_late, "n_rejected": h.n_rejected,
                "fd_fallbacks": self.filter.fd_fallbacks, "fd_window_s": self.filter.fd_window_s}

    def config(self) -> Mapping[str, Any]:
        d = dict(self.cfg.__dict__)
        if d["impl"] == "compiled":
            del d["impl"]  # the default's record as it was
        return {"name": self.name, **d}
