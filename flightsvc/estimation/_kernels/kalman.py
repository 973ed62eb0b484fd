"""The Kalman filter's compiled machinery (the fast twin of :class:`flightsvc.estimation.kalman.ReferenceKalman`).

The whole input path (checks, event log, prediction, gated update, attitude pull, snapshots,
rewind-and-replay, pruning) is one compiled call per measurement on preallocated arrays, and the estimate
one more.  The arrays' layouts (the ``_X``, ``_P``, ``_C_*``, ``_M_*`` offsets) are known only to this
module: :class:`CompiledKalman` owns them and exposes named values.  Tested equal to the readable filter in
``estimation/kalman.py`` and (its update) to filterpy's ``KalmanFilter.update`` (``tests/test_estimation.py``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit, objmode

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned, quat_mul, quat_normalize
from flightsvc.control.base import VehicleState

from ..base import as_vec, make_state

SNAPSHOT_EVERY_US = 50_000
FD_MAX_WINDOW_S = 1.0


# W (float64): the filter state [0, STATE_LEN) -- what a snapshot saves -- then the pose's own rates and the
# configuration.  M (int64): counters and buffer lengths.  E: the event log, rows [t_us, seq, kind, d0..d6]
# sorted by (t_us, seq).  SN: snapshots, rows [t_us, seq, W[0:STATE_LEN]].  FD: mocap positions for the
# finite difference, rows [t_us, x, y, z, outlier], sorted by t_us.
_X, _P, _Q, _ACC, _GYR = 0, 6, 42, 46, 49
_HAVE_IMU, _T, _LAST_POSE, _HAVE_POSE = 52, 53, 54, 55
STATE_LEN = 56
_RATES, _HAVE_RATES = 56, 59
_C_R, _C_SIG_A, _C_SIG_0, _C_KATT, _C_GATE, _C_HIST, _C_STALE, _C_SNAP = 60, 61, 62, 63, 64, 65, 66, 67
_C_FD, _C_FD_WIN, _C_FD_GATE, _C_POS_NOISE, _C_FILTERPY, _C_G, _C_FD_AUTO, _C_FD_ACC = 68, 69, 70, 71, 72, 73, 74, 75
_FD_DT = 76  # running mean of the pose interval (us), for the automatic window
W_LEN = 77
_M_INIT, _M_NE, _M_NSN, _M_SEQ, _M_NOW, _M_NPOSE, _M_NIMU, _M_NLATE, _M_NREJ, _M_NFD, _M_FDFALL = range(11)
M_LEN = 11
E_COLS = 10
_IMU, _POSE = 0, 1
IMU_EVENT, POSE_EVENT = _IMU, _POSE
# codes returned by the input kernels
OK, LATE, REJECTED, GATED, IGNORED, BAD_SHAPE = 0, 1, 2, 3, 4, 5

E_CAP = 4096
SN_CAP = 64
FD_CAP = 512


@njit(cache=True)
def _predict(W: np.ndarray, dt: float) -> None:
    """In place: constant-acceleration prediction of x and P over dt (the last IMU acceleration as the
    input), and the attitude by the last gyro; without IMU a constant-velocity model."""
    have_imu = W[_HAVE_IMU] != 0.0
    sigma = W[_C_SIG_A] if have_imu else W[_C_SIG_0]
    h = 0.5 * dt * dt
    for i in range(3):
        a = W[_ACC + i] if have_imu else 0.0
        W[_X + i] += dt * W[_X + i + 3] + h * a
        W[_X + i + 3] += dt * a
    # P <- F P F' with F = [[I, dt I], [0, I]]
    for i in range(3):  # rows: top block gets dt * bottom rows
        for j in range(6):
            W[_P + 6 * i + j] += dt * W[_P + 6 * (i + 3) + j]
    for j in range(3):  # columns: left block gets dt * right columns
        for i in range(6):
            W[_P + 6 * i + j] += dt * W[_P + 6 * i + j + 3]
    s2 = sigma * sigma
    for i in range(3):
        W[_P + 7 * i] += s2 * h * h
        W[_P + 6 * i + i + 3] += s2 * h * dt
        W[_P + 6 * (i + 3) + i] += s2 * h * dt
        W[_P + 7 * (i + 3)] += s2 * dt * dt
    if have_imu:
        qn = quat_normalize(quat_mul(W[_Q:_Q + 4], _small_rotation(W[_GYR] * dt, W[_GYR + 1] * dt,
                                                                   W[_GYR + 2] * dt)))
        for i in range(4):
            W[_Q + i] = qn[i]


@njit(cache=True)
def _small_rotation(x: float, y: float, z: float) -> np.ndarray:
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


@njit(cache=True)
def _position_update(W: np.ndarray, z0: float, z1: float, z2: float, gate: float, force: bool) -> bool:
    """The gated Kalman update with a position measurement (H = [I 0], R = r I), Joseph form -- the
    arithmetic of filterpy's KalmanFilter.update for this H.  Kept when the innovation's Mahalanobis
    distance is within ``gate`` (or ``force``); returns whether it was."""
    r = W[_C_R]
    # S = H P H' + R and its inverse (adjugate / determinant of the 3x3)
    a, b, c = W[_P + 0] + r, W[_P + 1], W[_P + 2]
    d, e, f = W[_P + 6], W[_P + 7] + r, W[_P + 8]
    g, h, k = W[_P + 12], W[_P + 13], W[_P + 14] + r
    A, B, C = e * k - f * h, f * g - d * k, d * h - e * g
    det = a * A + b * B + c * C
    if not det > 0.0:
        return False
    idet = 1.0 / det
    SI = np.empty((3, 3))
    SI[0, 0], SI[0, 1], SI[0, 2] = A * idet, (c * h - b * k) * idet, (b * f - c * e) * idet
    SI[1, 0], SI[1, 1], SI[1, 2] = B * idet, (a * k - c * g) * idet, (c * d - a * f) * idet
    SI[2, 0], SI[2, 1], SI[2, 2] = C * idet, (b * g - a * h) * idet, (a * e - b * d) * idet
    y = np.empty(3)
    y[0], y[1], y[2] = z0 - W[_X], z1 - W[_X + 1], z2 - W[_X + 2]
    d2 = 0.0
    for i in range(3):
        for j in range(3):
            d2 += y[i] * SI[i, j] * y[j]
    if not (force or d2 <= gate):
        return False
    K = np.empty((6, 3))  # P H' S^-1
    for i in range(6):
        for j in range(3):
            acc = 0.0
            for m in range(3):
                acc += W[_P + 6 * i + m] * SI[m, j]
            K[i, j] = acc
    for i in range(6):
        W[_X + i] += K[i, 0] * y[0] + K[i, 1] * y[1] + K[i, 2] * y[2]
    # P <- (I - K H) P (I - K H)' + r K K'
    IKH = np.eye(6)
    for i in range(6):
        for j in range(3):
            IKH[i, j] -= K[i, j]
    T = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for m in range(6):
                acc += IKH[i, m] * W[_P + 6 * m + j]
            T[i, j] = acc
    Pn = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for m in range(6):
                acc += T[i, m] * IKH[j, m]
            Pn[i, j] = acc + r * (K[i, 0] * K[j, 0] + K[i, 1] * K[j, 1] + K[i, 2] * K[j, 2])
    for i in range(6):
        for j in range(6):
            W[_P + 6 * i + j] = 0.5 * (Pn[i, j] + Pn[j, i])
    return True


_KF: Any = None


def _filterpy_update(W: np.ndarray, z: np.ndarray, gate: float, force: bool) -> bool:
    """The reference update: filterpy's KalmanFilter.update on the state in W (in place)."""
    global _KF
    if _KF is None:
        from filterpy.kalman import KalmanFilter  # imported when used (filterpy -> scipy.stats is slow)

        _KF = KalmanFilter(dim_x=6, dim_z=3)
        _KF.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf = _KF  # one filter object for every estimator: x, P and R are set on each call
    kf.R = np.eye(3) * W[_C_R]
    kf.x = W[_X:_X + 6].copy().reshape(6, 1)
    kf.P = W[_P:_P + 36].copy().reshape(6, 6)
    kf.update(z.reshape(3, 1))
    d2 = float(kf.y[:, 0] @ (kf.SI @ kf.y[:, 0]))  # Mahalanobis distance of the innovation
    if not (force or d2 <= gate):
        return False
    W[_X:_X + 6] = kf.x[:, 0]
    W[_P:_P + 36] = kf.P.reshape(36)
    return True


@njit(cache=True)
def _apply(W: np.ndarray, ev: np.ndarray) -> bool:
    """Apply one logged event (row of E) to the filter; returns False for a pose the gate rejected."""
    t = ev[0]
    if ev[2] == _IMU:
        dt = (t - W[_T]) * 1e-6
        if dt > 0.0:
            _predict(W, dt)
            W[_T] = t
        W[_GYR], W[_GYR + 1], W[_GYR + 2] = ev[6], ev[7], ev[8]
        R = R_frd2ned(W[_Q:_Q + 4])  # specific force FRD -> acceleration NED (adds gravity)
        for i in range(3):
            W[_ACC + i] = R[i, 0] * ev[3] + R[i, 1] * ev[4] + R[i, 2] * ev[5]
        W[_ACC + 2] += W[_C_G]
        W[_HAVE_IMU] = 1.0
        return True
    dt = (t - W[_T]) * 1e-6
    if dt > 0.0:
        _predict(W, dt)
        W[_T] = t
    # after a long gap the filter is uncertain anyway: the measurement that re-anchors it is not gated
    force = not (W[_HAVE_POSE] != 0.0 and t - W[_LAST_POSE] < W[_C_STALE])
    if W[_C_FILTERPY] != 0.0:
        z = ev[3:6].copy()
        gate = W[_C_GATE]
        with objmode(ok="boolean"):
            ok = _filterpy_update(W, z, gate, force)
    else:
        ok = _position_update(W, ev[3], ev[4], ev[5], W[_C_GATE], force)
    if ok:
        W[_LAST_POSE] = t
        W[_HAVE_POSE] = 1.0
    # attitude: normalized linear interpolation toward the measurement by the complementary gain (equals
    # slerp to first order for these small steps), the shorter way
    k = W[_C_KATT]
    dq = W[_Q] * ev[6] + W[_Q + 1] * ev[7] + W[_Q + 2] * ev[8] + W[_Q + 3] * ev[9]
    sgn = -1.0 if dq < 0.0 else 1.0
    qi = np.empty(4)
    for i in range(4):
        qi[i] = (1.0 - k) * W[_Q + i] + k * sgn * ev[6 + i]
    qn = quat_normalize(qi)
    for i in range(4):
        W[_Q + i] = qn[i]
    return ok


@njit(cache=True)
def _move_rows(A: np.ndarray, dst: int, src: int, n: int) -> None:
    """A[dst:dst + n] = A[src:src + n] for rows of a 2-D array, overlapping allowed (explicit loops: they
    compile in a fraction of the time of numba's general slice assignment)."""
    m = A.shape[1]
    if dst < src:
        for r in range(n):
            for c in range(m):
                A[dst + r, c] = A[src + r, c]
    elif dst > src:
        for r in range(n - 1, -1, -1):
            for c in range(m):
                A[dst + r, c] = A[src + r, c]


@njit(cache=True)
def _copy(dst: np.ndarray, d0: int, src: np.ndarray, s0: int, n: int) -> None:
    """dst[d0:d0 + n] = src[s0:s0 + n] for 1-D arrays."""
    for i in range(n):
        dst[d0 + i] = src[s0 + i]


@njit(cache=True)
def _before(ta: float, sa: float, tb: float, sb: float) -> bool:
    return ta < tb or (ta == tb and sa < sb)


@njit(cache=True)
def _snapshot(W: np.ndarray, M: np.ndarray, SN: np.ndarray, t: float, seq: float) -> None:
    # one snapshot per snapshot interval is enough: a late measurement rewinds to the one before it and
    # replays at most that much of the event log
    n = M[_M_NSN]
    if n > 0 and t - SN[n - 1, 0] < W[_C_SNAP]:
        return
    if n == SN.shape[0]:  # full (a history far longer than the buffer): forget the oldest
        _move_rows(SN, 0, 1, n - 1)
        n -= 1
    SN[n, 0] = t
    SN[n, 1] = seq
    for i in range(STATE_LEN):
        SN[n, 2 + i] = W[i]
    M[_M_NSN] = n + 1


@njit(cache=True)
def _prune(W: np.ndarray, M: np.ndarray, E: np.ndarray, SN: np.ndarray, drop_events: int) -> None:
    """Forget what is older than the history (keeping the newest snapshot at or before the horizon and the
    events after it); ``drop_events`` > 0 also forgets that many oldest events (a full log)."""
    horizon = W[_T] - W[_C_HIST]
    nsn = M[_M_NSN]
    k = -1
    for i in range(nsn):
        if SN[i, 0] <= horizon:
            k = i
    ne = M[_M_NE]
    cut = 0
    if k > 0:
        ct, cs = SN[k, 0], SN[k, 1]
        _move_rows(SN, 0, k, nsn - k)
        nsn -= k
        while cut < ne and not _before(ct, cs, E[cut, 0], E[cut, 1]):
            cut += 1
    if drop_events > cut:
        cut = min(drop_events, ne)
        # snapshots before the last forgotten event can no longer be replayed from
        if cut > 0:
            lt, ls = E[cut - 1, 0], E[cut - 1, 1]
            j = 0
            while j < nsn and _before(SN[j, 0], SN[j, 1], lt, ls):
                j += 1
            if j > 0:
                _move_rows(SN, 0, j, nsn - j)
                nsn -= j
    if cut > 0:
        _move_rows(E, 0, cut, ne - cut)
        ne -= cut
    M[_M_NE] = ne
    M[_M_NSN] = nsn


@njit(cache=True)
def _fd_window_us(W: np.ndarray) -> float:
    """The differencing window: fixed, or the span minimizing the expected error of a least-squares slope
    over positions of noise sigma arriving every dt against a constant acceleration a: per axis the noise
    variance is 12 sigma^2 dt / T^3 and the lag error a T / 2, so T^5 = 72 sigma^2 dt / a^2."""
    if W[_C_FD_AUTO] == 0.0:
        return W[_C_FD_WIN]
    dt = W[_FD_DT] * 1e-6
    if not dt > 0.0:
        return 0.0
    T = (72.0 * W[_C_POS_NOISE] ** 2 * dt / W[_C_FD_ACC] ** 2) ** 0.2
    return min(T, FD_MAX_WINDOW_S) * 1e6


@njit(cache=True)
def _fd_insert(W: np.ndarray, M: np.ndarray, FD: np.ndarray, t: float, ev: np.ndarray) -> int:
    """Insert a mocap position into the (time-sorted) finite-difference buffer; returns its row."""
    n = M[_M_NFD]
    win = _fd_window_us(W)
    if n >= 2 and t < FD[n - 1, 0] - win and t < FD[n - 2, 0]:
        return -1  # older than the window: no use
    if n >= 1 and t > FD[n - 1, 0]:  # the pose interval, averaged (in order only)
        dt = t - FD[n - 1, 0]
        W[_FD_DT] = dt if W[_FD_DT] <= 0.0 else W[_FD_DT] + 0.05 * (dt - W[_FD_DT])
    if n == FD.shape[0]:
        _move_rows(FD, 0, 1, n - 1)
        n -= 1
    i = n
    while i > 0 and FD[i - 1, 0] > t:
        i -= 1
    if i < n:
        _move_rows(FD, i + 1, i, n - i)
    FD[i, 0] = t
    FD[i, 1], FD[i, 2], FD[i, 3] = ev[3], ev[4], ev[5]
    FD[i, 4] = 0.0
    n += 1
    # keep only what a window can need (at least the two newest)
    lo = 0
    newest = FD[n - 1, 0]
    keep = win if W[_C_FD_AUTO] == 0.0 else 2.0 * win  # the automatic window changes slowly
    while lo < n - 2 and FD[lo, 0] < newest - keep:
        lo += 1
    if lo > 0:
        _move_rows(FD, 0, lo, n - lo)
        n -= lo
        i -= lo
    M[_M_NFD] = n
    return i if i >= 0 else -1


@njit(cache=True)
def _ingest(W: np.ndarray, M: np.ndarray, E: np.ndarray, SN: np.ndarray, FD: np.ndarray, t_us: int,
            kind: int, ev: np.ndarray) -> int:
    """One measurement in (ev: a filled E row without t/seq): log, fuse (or rewind and replay), snapshot,
    prune.  Returns OK, LATE (fused by replay), REJECTED (too old) or GATED (an outlier)."""
    t = float(t_us)
    if not M[_M_INIT]:
        if kind != _POSE:
            return IGNORED  # nothing to propagate yet
        _copy(W, _X, ev, 3, 3)
        for i in range(3):
            W[_X + 3 + i] = 0.0
        for i in range(36):
            W[_P + i] = 0.0
        for i in range(3):
            W[_P + 7 * i] = W[_C_POS_NOISE] ** 2
            W[_P + 7 * (i + 3)] = 0.5**2
        _copy(W, _Q, ev, 6, 4)
        W[_T] = t
        W[_LAST_POSE] = t
        W[_HAVE_POSE] = 1.0
        M[_M_INIT] = 1
        M[_M_NPOSE] += 1
        M[_M_SEQ] += 1
        ev[0], ev[1], ev[2] = t, M[_M_SEQ], kind
        _copy(E[0], 0, ev, 0, E_COLS)
        M[_M_NE] = 1
        M[_M_NSN] = 0
        M[_M_NFD] = 0
        if W[_C_FD] != 0.0:
            _fd_insert(W, M, FD, t, ev)
        _snapshot(W, M, SN, t, ev[1])
        return OK
    if t < W[_T] - W[_C_HIST]:
        M[_M_NREJ] += 1
        return REJECTED
    M[_M_SEQ] += 1
    seq = float(M[_M_SEQ])
    ev[0], ev[1], ev[2] = t, seq, kind
    fd_row = -1
    if kind == _POSE and W[_C_FD] != 0.0:
        fd_row = _fd_insert(W, M, FD, t, ev)
    if M[_M_NE] == E.shape[0]:
        _prune(W, M, E, SN, E.shape[0] // 4)
    ne = M[_M_NE]
    code = OK
    if t >= W[_T]:
        _copy(E[ne], 0, ev, 0, E_COLS)
        M[_M_NE] = ne + 1
        ok = _apply(W, ev)
        if kind == _POSE:
            _snapshot(W, M, SN, t, seq)
    else:
        M[_M_NLATE] += 1
        code = LATE
        # the newest snapshot strictly before the late event
        s = M[_M_NSN] - 1
        while s >= 0 and SN[s, 0] >= t:
            s -= 1
        if s < 0:
            M[_M_NREJ] += 1
            if fd_row >= 0:  # keep the buffers consistent: not fused, not differenced
                n = M[_M_NFD]
                _move_rows(FD, fd_row, fd_row + 1, n - 1 - fd_row)
                M[_M_NFD] = n - 1
            return REJECTED
        i = ne
        while i > 0 and _before(t, seq, E[i - 1, 0], E[i - 1, 1]):
            i -= 1
        _move_rows(E, i + 1, i, ne - i)
        _copy(E[i], 0, ev, 0, E_COLS)
        ne += 1
        M[_M_NE] = ne
        st, ss = SN[s, 0], SN[s, 1]
        _copy(W, 0, SN[s], 2, STATE_LEN)
        M[_M_NSN] = s + 1
        j = 0
        while j < ne and not _before(st, ss, E[j, 0], E[j, 1]):
            j += 1
        ok = True
        for r in range(j, ne):
            res = _apply(W, E[r])
            if E[r, 1] == seq:
                ok = res
            if E[r, 2] == _POSE:
                _snapshot(W, M, SN, E[r, 0], E[r, 1])
    if kind == _IMU:
        M[_M_NIMU] += 1
    elif ok:
        M[_M_NPOSE] += 1
    else:
        M[_M_NREJ] += 1
        if fd_row >= 0:
            FD[fd_row, 4] = 1.0  # an outlier reading: the finite difference through it is anomalous
        code = GATED
    if M[_M_NE] > 64 and M[_M_SEQ] % 16 == 0:
        _prune(W, M, E, SN, 0)
    return code


# The entry points (_on_pose_kernel, _on_imu_kernel, _estimate_kernel) get fixed signatures (C-contiguous
# float64 vectors) when the first filter is made (``_entry_kernels``; not at import, so that importing the
# package stays cheap on a cold cache): numba then compiles nothing at run time, and any other argument
# type raises TypeError, which the caller answers by converting (``as_vec``).
_F = "float64[::1]"
_F2 = "float64[:, ::1]"
_ENTRY_ARGS = f"{_F}, int64[::1], {_F2}, {_F2}, {_F2}, int64"
_SIGNATURES = {
    "_on_pose_kernel": f"int64({_ENTRY_ARGS}, {_F}, {_F}, {_F})",
    "_on_imu_kernel": f"int64({_ENTRY_ARGS}, {_F}, {_F})",
    "_estimate_kernel": f"void({_F}, int64[::1], {_F2}, int64, {_F})",
}
_ENTRY: dict[str, Any] = {}


def _entry_kernels() -> dict[str, Any]:
    if not _ENTRY:
        for name, sig in _SIGNATURES.items():
            _ENTRY[name] = njit(sig, cache=True)(globals()[name])
    return _ENTRY


def _on_pose_kernel(W: np.ndarray, M: np.ndarray, E: np.ndarray, SN: np.ndarray, FD: np.ndarray, t_us: int,
                    pos: np.ndarray, q: np.ndarray, rates: np.ndarray) -> int:
    if pos.shape[0] != 3 or q.shape[0] != 4 or (rates.shape[0] != 0 and rates.shape[0] != 3):
        return BAD_SHAPE
    if t_us > M[_M_NOW]:
        M[_M_NOW] = t_us
    fin = True
    for i in range(3):
        fin = fin and math.isfinite(pos[i])
    for i in range(4):
        fin = fin and math.isfinite(q[i])
    if not fin:
        M[_M_NREJ] += 1
        return REJECTED
    if rates.shape[0] == 3 and math.isfinite(rates[0]) and math.isfinite(rates[1]) and math.isfinite(rates[2]):
        W[_RATES], W[_RATES + 1], W[_RATES + 2] = rates[0], rates[1], rates[2]
        W[_HAVE_RATES] = 1.0
    ev = np.empty(E_COLS)
    ev[3], ev[4], ev[5] = pos[0], pos[1], pos[2]
    qn = quat_normalize(q)
    for i in range(4):
        ev[6 + i] = qn[i]
    return _ingest(W, M, E, SN, FD, t_us, _POSE, ev)


def _on_imu_kernel(W: np.ndarray, M: np.ndarray, E: np.ndarray, SN: np.ndarray, FD: np.ndarray, t_us: int,
                   accel: np.ndarray, gyro: np.ndarray) -> int:
    if accel.shape[0] != 3 or gyro.shape[0] != 3:
        return BAD_SHAPE
    if t_us > M[_M_NOW]:
        M[_M_NOW] = t_us
    ev = np.empty(E_COLS)
    for i in range(3):
        if not (math.isfinite(accel[i]) and math.isfinite(gyro[i])):
            M[_M_NREJ] += 1
            return REJECTED
        ev[3 + i] = accel[i]
        ev[6 + i] = gyro[i]
    ev[9] = 0.0
    return _ingest(W, M, E, SN, FD, t_us, _IMU, ev)


@njit(cache=True)
def _fd_velocity(W: np.ndarray, M: np.ndarray, FD: np.ndarray, t: float, v: np.ndarray, a_ned: np.ndarray) -> bool:
    """The finite-difference velocity into v (the filter's velocity at t), or False (v untouched) when the
    reading is anomalous and the filter's velocity stands.  The slope is the mean velocity of the window,
    i.e. the velocity at its mean time t_c: the gate compares it with the filter's velocity carried back to
    t_c by the filter's acceleration, so that it catches outliers, not the window's lag."""
    n = M[_M_NFD]
    if n < 2:
        return False
    newest = FD[n - 1, 0]
    if t - newest > W[_C_STALE]:
        return False
    lo = n - 2
    win = _fd_window_us(W)
    while lo > 0 and FD[lo - 1, 0] >= newest - win:
        lo -= 1
    m = n - lo
    tm = 0.0
    for i in range(lo, n):
        if FD[i, 4] != 0.0:
            return False  # an outlier in the window
        tm += FD[i, 0]
    tm /= m
    denom = 0.0
    for i in range(lo, n):
        dt = (FD[i, 0] - tm) * 1e-6
        denom += dt * dt
    if not denom > 0.0:
        return False
    sig2_fd = W[_C_POS_NOISE] ** 2 / denom
    vf = np.empty(3)
    for a in range(3):
        pm = 0.0
        for i in range(lo, n):
            pm += FD[i, 1 + a]
        pm /= m
        acc = 0.0
        for i in range(lo, n):
            acc += (FD[i, 0] - tm) * 1e-6 * (FD[i, 1 + a] - pm)
        vf[a] = acc / denom
        v_c = v[a] - a_ned[a] * (t - tm) * 1e-6
        gate = W[_C_FD_GATE] * math.sqrt(sig2_fd + max(W[_P + 7 * (a + 3)], 0.0))
        if abs(vf[a] - v_c) > gate:
            return False
    v[0], v[1], v[2] = vf[0], vf[1], vf[2]
    return True


def _estimate_kernel(W: np.ndarray, M: np.ndarray, FD: np.ndarray, t_us: int, out: np.ndarray) -> None:
    """out = [pos(3), vel(3), q(4), rates(3), acc(3)] predicted to t_us without changing the filter."""
    if t_us > M[_M_NOW]:
        M[_M_NOW] = t_us
    t = float(t_us)
    dt = max(0.0, (t - W[_T]) * 1e-6)
    have_imu = W[_HAVE_IMU] != 0.0
    h = 0.5 * dt * dt
    for i in range(3):
        a = W[_ACC + i] if have_imu else 0.0
        out[i] = W[_X + i] + dt * W[_X + i + 3] + h * a
        out[3 + i] = W[_X + i + 3] + dt * a
        out[13 + i] = a
        out[10 + i] = W[_GYR + i] if have_imu else (W[_RATES + i] if W[_HAVE_RATES] != 0.0 else 0.0)
    if have_imu and dt > 0.0:
        qn = quat_normalize(quat_mul(W[_Q:_Q + 4], _small_rotation(W[_GYR] * dt, W[_GYR + 1] * dt,
                                                                   W[_GYR + 2] * dt)))
        for i in range(4):
            out[6 + i] = qn[i]
    else:
        for i in range(4):
            out[6 + i] = W[_Q + i]
    if W[_C_FD] != 0.0 and not _fd_velocity(W, M, FD, t, out[3:6], out[13:16]):
        M[_M_FDFALL] += 1


_NO_RATES = np.empty(0)


class CompiledKalman:
    """The compiled filter: owns its arrays (filter state and configuration ``W``, counters ``M``, the event
    log ``E``, snapshots ``SN``, the finite-difference positions ``FD``).  ``cfg`` is a
    :class:`flightsvc.estimation.kalman.KalmanConfig`.  The same interface as ``ReferenceKalman``."""

    def __init__(self, cfg: Any) -> None:
        W = np.zeros(W_LEN)
        W[_Q] = 1.0
        W[_C_R] = cfg.pos_noise_m**2
        W[_C_SIG_A] = cfg.accel_noise_m_s2
        W[_C_SIG_0] = cfg.no_imu_accel_sigma_m_s2
        W[_C_KATT] = cfg.attitude_gain
        W[_C_GATE] = cfg.gate_chi2
        W[_C_HIST] = cfg.history_us
        W[_C_STALE] = cfg.stale_after_us
        W[_C_SNAP] = SNAPSHOT_EVERY_US
        W[_C_FD] = 1.0 if cfg.velocity == "finite_difference" else 0.0
        W[_C_FD_WIN] = 0.0 if cfg.fd_window_s is None else cfg.fd_window_s * 1e6
        W[_C_FD_AUTO] = 1.0 if cfg.fd_window_s is None else 0.0
        W[_C_FD_ACC] = cfg.fd_accel_m_s2
        W[_C_FD_GATE] = cfg.fd_gate_sigma
        W[_C_POS_NOISE] = cfg.pos_noise_m
        W[_C_FILTERPY] = 1.0 if cfg.update == "filterpy" else 0.0
        W[_C_G] = GRAVITY_M_S2
        self._W = W
        k = _entry_kernels()
        self._k_pose, self._k_imu, self._k_est = k["_on_pose_kernel"], k["_on_imu_kernel"], k["_estimate_kernel"]
        self._M = np.zeros(M_LEN, np.int64)
        self._E = np.zeros((E_CAP, E_COLS))
        self._SN = np.zeros((SN_CAP, 2 + STATE_LEN))
        self._FD = np.zeros((FD_CAP, 5))

    def on_pose(self, t_us: int, pos_ned_m: Any, q_frd2ned: Any, rates_frd_rad_s: Any | None) -> int:
        """A pose in: OK, LATE, REJECTED, GATED, IGNORED or BAD_SHAPE."""
        rates = _NO_RATES if rates_frd_rad_s is None else rates_frd_rad_s
        try:
            return self._k_pose(self._W, self._M, self._E, self._SN, self._FD, t_us, pos_ned_m, q_frd2ned, rates)
        except TypeError:  # not C-contiguous float64 vectors: convert (an error if that is impossible)
            return self._k_pose(self._W, self._M, self._E, self._SN, self._FD, t_us, as_vec(pos_ned_m),
                                as_vec(q_frd2ned), as_vec(rates))

    def on_imu(self, t_us: int, accel_frd_m_s2: Any, gyro_frd_rad_s: Any) -> int:
        try:
            return self._k_imu(self._W, self._M, self._E, self._SN, self._FD, t_us, accel_frd_m_s2, gyro_frd_rad_s)
        except TypeError:
            return self._k_imu(self._W, self._M, self._E, self._SN, self._FD, t_us, as_vec(accel_frd_m_s2),
                               as_vec(gyro_frd_rad_s))

    def estimate(self, t_us: int) -> VehicleState:
        out = np.empty(16)
        self._k_est(self._W, self._M, self._FD, t_us, out)
        return make_state(t_us, out[0:3], out[3:6], out[6:10], out[10:13], out[13:16])

    @property
    def x(self) -> np.ndarray:
        """[pos_ned_m, vel_ned_m_s] at the filter time (a copy)."""
        return self._W[_X:_X + 6].copy()

    @property
    def P(self) -> np.ndarray:
        """The state covariance (6, 6) at the filter time (a copy)."""
        return self._W[_P:_P + 36].reshape(6, 6).copy()

    @property
    def initialized(self) -> bool:
        return bool(self._M[_M_INIT])

    @property
    def counts(self) -> tuple[int, int, int, int]:
        """(poses fused, IMU samples, late measurements, rejected measurements)."""
        M = self._M
        return int(M[_M_NPOSE]), int(M[_M_NIMU]), int(M[_M_NLATE]), int(M[_M_NREJ])

    @property
    def now_us(self) -> int:
        """The newest time seen (inputs and estimates)."""
        return int(self._M[_M_NOW])

    @property
    def last_pose_us(self) -> int:
        """The time of the last fused position."""
        return int(self._W[_LAST_POSE])

    @property
    def fd_fallbacks(self) -> int:
        return int(self._M[_M_FDFALL])

    @property
    def n_events(self) -> int:
        """Measurements kept in the event log (for replay)."""
        return int(self._M[_M_NE])

    @property
    def n_snapshots(self) -> int:
        return int(self._M[_M_NSN])

    @property
    def fd_window_s(self) -> float:
        return float(_fd_window_us(self._W)) * 1e-6
