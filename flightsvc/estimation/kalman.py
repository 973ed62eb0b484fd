"""``kalman``: mocap position + attitude fused with the IMU (filterpy ``KalmanFilter``).

Model (NED, SI units):

* Translation: a linear Kalman filter on ``x = [pos_ned_m, vel_ned_m_s]`` driven by the accelerometer:
  ``a_ned = R_frd2ned(q) (f_frd - b_a) + g e_down`` is the known input, white accelerometer noise is the
  process noise (``Q = sigma_a^2 G G^T`` with ``G = [dt^2/2 I; dt I]``).  Without IMU samples the filter
  falls back to a constant-velocity model with a larger process noise (``no_imu_accel_sigma_m_s2``).
* Position update from the mocap-like pose, ``R = sigma_p^2 I``, with a chi-square gate (3 dof, 99.9 %)
  against outliers.
* Attitude: the gyro propagates the quaternion; each mocap attitude pulls it back with a complementary
  gain (``attitude_gain`` per update).  A full multiplicative EKF would couple attitude and velocity error;
  at the mocap rates used here (30-100 Hz) the complementary form is within noise and far cheaper.
* Late, out-of-order measurements: inputs of the last ``history_us`` are kept with filter snapshots; a
  measurement older than the filter time rewinds to the snapshot before it and replays the inputs after it
  (fixed-lag rewind-and-replay).  Older than the history: rejected and counted.
* Missing measurements: prediction only; the covariance grows and ``health().ok`` turns False once the
  last fused position is older than ``stale_after_us``.

Velocity source (``velocity=``): ``filter`` (the KF velocity) or ``finite_difference`` as in the Crazyflie
MPC paper: the slope of a least-squares line through the last ``fd_window`` mocap positions, with the KF
velocity used whenever the difference is an outlier (beyond ``fd_gate_sigma`` of the combined spread).
With the ESO paper's 1 cm position noise the finite difference is much noisier than the filter; it is a
choice so that both can be measured (``bench/estimators.py``).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter
from numba import njit

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned, quat_mul, quat_normalize
from flightsvc.control.base import VehicleState

from .base import EstimatorHealth, finite

_CHI2_3DOF_999 = 16.266
_G_NED = np.array([0.0, 0.0, GRAVITY_M_S2])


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
    fd_window: int = 5
    fd_gate_sigma: float = 4.0
    update: str = "compiled"
    """``compiled``: the position update as one numba kernel (same Joseph-form arithmetic as filterpy's,
    tested equal); ``filterpy``: ``KalmanFilter.update`` itself (~3x the cost)."""

    def __post_init__(self) -> None:
        if self.velocity not in ("filter", "finite_difference"):
            raise ValueError(f"kalman: velocity must be 'filter' or 'finite_difference', not {self.velocity!r}")
        for name in ("pos_noise_m", "accel_noise_m_s2", "no_imu_accel_sigma_m_s2", "gate_chi2"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"kalman: {name} must be a positive number, got {v!r}")
        if not 0.0 < self.attitude_gain <= 1.0:
            raise ValueError(f"kalman: attitude_gain must be in (0, 1], got {self.attitude_gain!r}")
        if self.update not in ("compiled", "filterpy"):
            raise ValueError(f"kalman: update must be 'compiled' or 'filterpy', not {self.update!r}")
        if self.fd_window < 2:
            raise ValueError("kalman: fd_window must be >= 2")


@njit(cache=True)
def _slerp_toward(q: np.ndarray, q_target: np.ndarray, k: float) -> np.ndarray:
    """Normalized linear interpolation of q toward q_target by k (the shorter way): for the small steps
    of a complementary filter it equals slerp to first order."""
    d = q[0] * q_target[0] + q[1] * q_target[1] + q[2] * q_target[2] + q[3] * q_target[3]
    sgn = -1.0 if d < 0.0 else 1.0
    out = np.empty(4)
    for i in range(4):
        out[i] = (1.0 - k) * q[i] + k * sgn * q_target[i]
    return quat_normalize(out)


_ZERO3 = np.zeros(3)
SNAPSHOT_EVERY_US = 50_000


@njit(cache=True)
def _predict_kernel(x: np.ndarray, P: np.ndarray, q: np.ndarray, a: np.ndarray, gyro: np.ndarray, dt: float,
                    sigma: float, rotate: bool) -> None:
    """In place: constant-acceleration prediction of x (6, 1) and P (6, 6) over dt, and the attitude
    quaternion q by the gyro (when ``rotate``)."""
    h = 0.5 * dt * dt
    for i in range(3):
        x[i, 0] += dt * x[i + 3, 0] + h * a[i]
        x[i + 3, 0] += dt * a[i]
    # P <- F P F' with F = [[I, dt I], [0, I]]
    for i in range(3):  # rows: top block gets dt * bottom rows
        for j in range(6):
            P[i, j] += dt * P[i + 3, j]
    for j in range(3):  # columns: left block gets dt * right columns
        for i in range(6):
            P[i, j] += dt * P[i, j + 3]
    s2 = sigma * sigma
    for i in range(3):
        P[i, i] += s2 * h * h
        P[i, i + 3] += s2 * h * dt
        P[i + 3, i] += s2 * h * dt
        P[i + 3, i + 3] += s2 * dt * dt
    if rotate:
        qn = quat_mul(q, _small_rotation_nb(gyro[0] * dt, gyro[1] * dt, gyro[2] * dt))
        qn = quat_normalize(qn)
        for i in range(4):
            q[i] = qn[i]


@njit(cache=True)
def _position_update_kernel(x: np.ndarray, P: np.ndarray, z: np.ndarray, r: float) -> float:
    """In place: the Kalman update of x (6, 1), P (6, 6) with a position measurement z (H = [I 0],
    R = r I), Joseph form -- the same arithmetic as filterpy's KalmanFilter.update for this H.  Returns
    the innovation's Mahalanobis distance (for the gate; the caller discards x, P when it rejects)."""
    S = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            S[i, j] = P[i, j] + (r if i == j else 0.0)
    SI = np.linalg.inv(S)
    y = np.empty(3)
    for i in range(3):
        y[i] = z[i] - x[i, 0]
    d2 = 0.0
    for i in range(3):
        for j in range(3):
            d2 += y[i] * SI[i, j] * y[j]
    K = np.ascontiguousarray(P[:, 0:3]) @ SI  # (6, 3) = P H' S^-1
    for i in range(6):
        acc = 0.0
        for j in range(3):
            acc += K[i, j] * y[j]
        x[i, 0] += acc
    IKH = np.eye(6)
    for i in range(6):
        for j in range(3):
            IKH[i, j] -= K[i, j]
    Pn = IKH @ P @ IKH.T + r * (K @ K.T)
    for i in range(6):
        for j in range(6):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
    return d2


@njit(cache=True)
def _pose_kernel(x: np.ndarray, P: np.ndarray, q: np.ndarray, a: np.ndarray, gyro: np.ndarray, dt: float,
                 sigma: float, rotate: bool, z: np.ndarray, r: float, q_meas: np.ndarray, k_att: float,
                 gate: float, force: bool) -> bool:
    """In place: predict by dt, gated position update (kept when d2 <= gate or ``force``), attitude pulled
    toward the measured quaternion.  Returns whether the position was fused."""
    if dt > 0.0:
        _predict_kernel(x, P, q, a, gyro, dt, sigma, rotate)
    xn = x.copy()
    Pn = P.copy()
    d2 = _position_update_kernel(xn, Pn, z, r)
    ok = force or d2 <= gate
    if ok:
        x[:, :] = xn
        P[:, :] = Pn
    qn = _slerp_toward(q, q_meas, k_att)
    for i in range(4):
        q[i] = qn[i]
    return ok


@njit(cache=True)
def _accel_ned_kernel(q: np.ndarray, f_frd: np.ndarray, g: float, out: np.ndarray) -> None:
    """Specific force FRD -> acceleration NED (adds gravity)."""
    v = R_frd2ned(q) @ f_frd
    out[0] = v[0]
    out[1] = v[1]
    out[2] = v[2] + g


@njit(cache=True)
def _extrapolate_kernel(x: np.ndarray, q: np.ndarray, a: np.ndarray, gyro: np.ndarray, dt: float,
                        rotate: bool) -> np.ndarray:
    """[pos(3), vel(3), q(4)] predicted dt ahead without changing the filter."""
    out = np.empty(10)
    h = 0.5 * dt * dt
    for i in range(3):
        out[i] = x[i, 0] + dt * x[i + 3, 0] + h * a[i]
        out[i + 3] = x[i + 3, 0] + dt * a[i]
    if rotate and dt > 0.0:
        qn = quat_normalize(quat_mul(q, _small_rotation_nb(gyro[0] * dt, gyro[1] * dt, gyro[2] * dt)))
    else:
        qn = q
    for i in range(4):
        out[6 + i] = qn[i]
    return out


@njit(cache=True)
def _small_rotation_nb(x: float, y: float, z: float) -> np.ndarray:
    out = np.empty(4)
    ang = math.sqrt(x * x + y * y + z * z)
    if ang < 1e-12:
        out[0] = 1.0
        out[1] = 0.5 * x
        out[2] = 0.5 * y
        out[3] = 0.5 * z
        return out
    s = math.sin(0.5 * ang) / ang
    out[0] = math.cos(0.5 * ang)
    out[1] = x * s
    out[2] = y * s
    out[3] = z * s
    return out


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
        self.kf = KalmanFilter(dim_x=6, dim_z=3)
        self.kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self.kf.R = np.eye(3) * self.cfg.pos_noise_m**2
        self.kf.P = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._t_us: int | None = None  # filter time
        self._initialized = False
        self._last_accel_ned = np.zeros(3)
        self._last_gyro = np.zeros(3)
        self._have_imu = False
        self._events: list[tuple[int, int, str, tuple]] = []  # (t_us, seq, kind, data), time-ordered
        self._snapshots: list[tuple[int, int, tuple]] = []  # (t_us, seq, state) after pose event seq
        self._seq = 0
        self._fd_buf: list[tuple[int, np.ndarray]] = []
        self._fd_cache: tuple[int, np.ndarray, float] | None = None
        self._last_pose_t_us: int | None = None
        self._now_us = 0
        self._n_pose = self._n_imu = self._n_late = self._n_rej = 0
        self._fd_fallbacks = 0
        self._v_out = np.zeros(3)
        self._rates_ext: np.ndarray | None = None

    # --- inputs ----------------------------------------------------------------------------------------
    def on_pose(self, t_us: int, pos_ned_m: np.ndarray, q_frd2ned: np.ndarray,
                vel_ned_m_s: np.ndarray | None = None, rates_frd_rad_s: np.ndarray | None = None) -> None:
        if not finite(pos_ned_m, q_frd2ned):
            self._n_rej += 1
            return
        if rates_frd_rad_s is not None and finite(rates_frd_rad_s):
            self._rates_ext = np.asarray(rates_frd_rad_s, float).copy()
        self._input(int(t_us), "pose", (np.asarray(pos_ned_m, float).copy(),
                                        quat_normalize(np.asarray(q_frd2ned, float))))

    def on_imu(self, t_us: int, accel_frd_m_s2: np.ndarray, gyro_frd_rad_s: np.ndarray) -> None:
        if not finite(accel_frd_m_s2, gyro_frd_rad_s):
            self._n_rej += 1
            return
        self._input(int(t_us), "imu", (np.asarray(accel_frd_m_s2, float).copy(),
                                       np.asarray(gyro_frd_rad_s, float).copy()))

    def on_command(self, t_us: int, acc_cmd_ned_m_s2: np.ndarray | None,
                   ang_acc_cmd_frd_rad_s2: np.ndarray | None) -> None:
        return None

    # --- core ------------------------------------------------------------------------------------------
    def _input(self, t_us: int, kind: str, data: tuple) -> None:
        self._now_us = max(self._now_us, t_us)
        if not self._initialized:
            if kind != "pose":
                return  # nothing to propagate yet
            self._initialize(t_us, data)
            return
        assert self._t_us is not None
        horizon = self._t_us - self.cfg.history_us
        if t_us < horizon:
            self._n_rej += 1
            return
        self._seq += 1
        ev = (t_us, self._seq, kind, data)
        if t_us >= self._t_us:
            self._events.append(ev)
            self._apply(ev)
            if kind == "pose":
                self._snapshot(t_us)
        else:
            self._n_late += 1
            idx = bisect.bisect_right([(e[0], e[1]) for e in self._events], (t_us, self._seq))
            self._events.insert(idx, ev)
            # restore the newest snapshot strictly before the late event, then replay
            snap_idx = bisect.bisect_left([s[0] for s in self._snapshots], t_us) - 1
            if snap_idx < 0:
                self._n_rej += 1
                self._events.pop(idx)
                return
            s_t, s_seq, s_state = self._snapshots[snap_idx]
            self._restore(s_t, s_state)
            del self._snapshots[snap_idx + 1:]
            for e in self._events:
                if (e[0], e[1]) > (s_t, s_seq) and e[0] >= s_t:
                    self._apply(e)
                    if e[2] == "pose":
                        self._snapshot(e[0], e[1])
        if len(self._events) > 64 and self._seq % 16 == 0:
            self._prune()

    def _initialize(self, t_us: int, data: tuple) -> None:
        pos, q = data
        self.kf.x = np.concatenate([pos, np.zeros(3)]).reshape(6, 1)
        self.kf.P = np.diag([self.cfg.pos_noise_m**2] * 3 + [0.5**2] * 3)
        self._q = q.copy()
        self._t_us = t_us
        self._initialized = True
        self._last_pose_t_us = t_us
        self._n_pose += 1
        self._fd_buf = [(t_us, pos.copy())]
        self._seq += 1
        self._events = [(t_us, self._seq, "pose", data)]
        self._snapshots = []
        self._snapshot(t_us)

    def _snapshot(self, t_us: int, seq: int | None = None) -> None:
        # one snapshot per SNAPSHOT_EVERY_US is enough: a late measurement rewinds to the one before it and
        # replays at most that much of the event log
        if self._snapshots and t_us - self._snapshots[-1][0] < SNAPSHOT_EVERY_US:
            return
        state = (self.kf.x.copy(), self.kf.P.copy(), self._q.copy(), self._last_accel_ned.copy(),
                 self._last_gyro.copy(), self._have_imu, self._last_pose_t_us)
        self._snapshots.append((t_us, self._seq if seq is None else seq, state))

    def _restore(self, t_us: int, state: tuple) -> None:
        x, P, q, acc, gyro, have_imu, last_pose = state
        self.kf.x = x.copy()
        self.kf.P = P.copy()
        self._q = q.copy()
        self._last_accel_ned = acc.copy()
        self._last_gyro = gyro.copy()
        self._have_imu = have_imu
        self._last_pose_t_us = last_pose
        self._t_us = t_us

    def _prune(self) -> None:
        assert self._t_us is not None
        horizon = self._t_us - self.cfg.history_us
        # keep at least one snapshot at or before the horizon
        k = bisect.bisect_right([s[0] for s in self._snapshots], horizon) - 1
        if k > 0:
            cut_t, cut_seq, _ = self._snapshots[k]
            del self._snapshots[:k]
            self._events = [e for e in self._events if (e[0], e[1]) > (cut_t, cut_seq)]

    def _predict_to(self, t_us: int) -> None:
        assert self._t_us is not None
        dt = (t_us - self._t_us) * 1e-6
        if dt <= 0.0:
            return
        # the prediction (x = F x + G a, P = F P F' + sigma^2 G G', attitude by the gyro) is one compiled
        # call: filterpy's predict() costs ~3x as much for this 6-state filter; the update is filterpy's
        if self._have_imu:
            _predict_kernel(self.kf.x, self.kf.P, self._q, self._last_accel_ned, self._last_gyro, dt,
                            self.cfg.accel_noise_m_s2, True)
        else:
            _predict_kernel(self.kf.x, self.kf.P, self._q, _ZERO3, _ZERO3, dt, self.cfg.no_imu_accel_sigma_m_s2,
                            False)
        self._t_us = t_us

    def _apply(self, ev: tuple) -> None:
        t_us, _seq, kind, data = ev
        if kind == "imu":
            self._predict_to(t_us)
            f_frd, gyro = data
            self._last_gyro = gyro
            acc = np.empty(3)
            _accel_ned_kernel(self._q, f_frd, GRAVITY_M_S2, acc)
            self._last_accel_ned = acc
            self._have_imu = True
            self._n_imu += 1
            return
        pos, q = data
        if self.cfg.update == "compiled":
            # prediction, gated update and the attitude pull in one compiled call (the hot path)
            assert self._t_us is not None
            dt = max(0.0, (t_us - self._t_us) * 1e-6)
            hi = self._have_imu
            accepted = _pose_kernel(
                self.kf.x, self.kf.P, self._q, self._last_accel_ned if hi else _ZERO3,
                self._last_gyro if hi else _ZERO3, dt,
                self.cfg.accel_noise_m_s2 if hi else self.cfg.no_imu_accel_sigma_m_s2, hi, pos,
                self.cfg.pos_noise_m**2, q, self.cfg.attitude_gain, self.cfg.gate_chi2,
                not self._pose_recent(t_us))
            self._t_us = max(self._t_us, t_us)
            if accepted:
                self._last_pose_t_us = t_us
                self._n_pose += 1
            else:
                self._n_rej += 1
            if self.cfg.velocity == "finite_difference":
                self._fd_update(t_us, pos)
            return
        self._predict_to(t_us)
        # the reference path: filterpy's own KalmanFilter.update (tested equal to the compiled one)
        kf = self.kf
        x0, P0 = kf.x, kf.P  # filterpy's update rebinds x and P: keeping the references is the undo
        kf.update(pos.reshape(3, 1))
        d2 = float(kf.y[:, 0] @ (kf.SI @ kf.y[:, 0]))  # Mahalanobis distance of the innovation
        if d2 > self.cfg.gate_chi2 and self._pose_recent(t_us):
            kf.x, kf.P = x0, P0
            self._n_rej += 1
        else:
            self._last_pose_t_us = t_us
            self._n_pose += 1
        self._q = _slerp_toward(self._q, q, self.cfg.attitude_gain)
        if self.cfg.velocity == "finite_difference":
            self._fd_update(t_us, pos)

    def _pose_recent(self, t_us: int) -> bool:
        # after a long gap the filter is uncertain anyway; do not gate out the measurement that re-anchors it
        return self._last_pose_t_us is not None and t_us - self._last_pose_t_us < self.cfg.stale_after_us

    def _fd_update(self, t_us: int, pos: np.ndarray) -> None:
        self._fd_buf.append((t_us, pos.copy()))
        if len(self._fd_buf) > self.cfg.fd_window:
            del self._fd_buf[: len(self._fd_buf) - self.cfg.fd_window]

    def _fd_velocity(self, v_kf: np.ndarray) -> np.ndarray:
        if len(self._fd_buf) < 2:
            return v_kf
        key = self._fd_buf[-1][0]
        if self._fd_cache is not None and self._fd_cache[0] == key:
            v_fd, gate_base = self._fd_cache[1], self._fd_cache[2]
            sigma_kf = np.sqrt(np.maximum(np.diag(self.kf.P)[3:], 0.0))
            gate = self.cfg.fd_gate_sigma * np.sqrt(gate_base + sigma_kf**2)
            if np.any(np.abs(v_fd - v_kf) > gate):
                self._fd_fallbacks += 1
                return v_kf
            return v_fd
        t = np.array([b[0] for b in self._fd_buf], float) * 1e-6
        P = np.array([b[1] for b in self._fd_buf])
        tc = t - t.mean()
        denom = float(tc @ tc)
        if denom <= 0.0:
            return v_kf
        v_fd = (tc @ (P - P.mean(axis=0))) / denom
        sigma_fd = self.cfg.pos_noise_m / np.sqrt(denom)
        self._fd_cache = (key, v_fd, sigma_fd**2)
        sigma_kf = np.sqrt(np.maximum(np.diag(self.kf.P)[3:], 0.0))
        gate = self.cfg.fd_gate_sigma * np.sqrt(sigma_fd**2 + sigma_kf**2)
        if np.any(np.abs(v_fd - v_kf) > gate):
            self._fd_fallbacks += 1
            return v_kf
        return v_fd

    # --- outputs ---------------------------------------------------------------------------------------
    def estimate(self, t_us: int) -> VehicleState | None:
        if not self._initialized:
            return None
        assert self._t_us is not None
        self._now_us = max(self._now_us, int(t_us))
        dt = max(0.0, (int(t_us) - self._t_us) * 1e-6)
        a = self._last_accel_ned if self._have_imu else _ZERO3
        out = _extrapolate_kernel(self.kf.x, self._q, a, self._last_gyro, dt, self._have_imu)
        pos, v_kf, q = out[0:3], out[3:6], out[6:10]
        vel = v_kf if self.cfg.velocity == "filter" else self._fd_velocity(v_kf)
        rates = self._last_gyro if self._have_imu else (self._rates_ext if self._rates_ext is not None
                                                        else _ZERO3)
        self._v_out = vel
        return VehicleState(int(t_us), pos, vel, q, rates.copy(), acc_ned_m_s2=a.copy())

    def health(self) -> EstimatorHealth:
        if not self._initialized or self._last_pose_t_us is None:
            return EstimatorHealth(False, 0, self._n_pose, self._n_imu, self._n_late, self._n_rej, "no pose yet")
        age = max(0, self._now_us - self._last_pose_t_us)
        ok = age <= self.cfg.stale_after_us
        return EstimatorHealth(ok, age, self._n_pose, self._n_imu, self._n_late, self._n_rej,
                               "" if ok else f"prediction only for {age / 1e3:.0f} ms")

    def internals(self) -> Mapping[str, Any]:
        P = np.diag(self.kf.P)
        h = self.health()
        return {"pos_sigma_m": np.sqrt(P[:3]).tolist(), "vel_sigma_m_s": np.sqrt(P[3:]).tolist(),
                "healthy": h.ok, "pose_age_us": h.pose_age_us, "n_late": h.n_late, "n_rejected": h.n_rejected,
                "fd_fallbacks": self._fd_fallbacks}

    def config(self) -> Mapping[str, Any]:
        return {"name": self.name, **self.cfg.__dict__}
