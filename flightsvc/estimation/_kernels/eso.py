"""The ESO's compiled kernels (the fast twin of the readable updates in :mod:`flightsvc.estimation.eso`).

The observers' states are the (m, n+1) matrices ``[y_1 .. y_n, Delta]`` per channel of ``LinearESO.x``; the
one packed vector, the estimate's output row, is filled and unpacked here (:func:`estimate_state`).  The entry
kernels have fixed signatures (C-contiguous float64): nothing compiles at run time, other argument types
raise TypeError and are converted by the caller.  Tested equal to the reference
(``tests/test_estimation.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_profiles.frames import quat_normalize
from flightsvc.control.base import VehicleState

from ..base import make_state


@njit(cache=True)
def _eso_update_kernel(x: np.ndarray, Phi: np.ndarray, Gamma: np.ndarray, L: np.ndarray, y: np.ndarray,
                       u: np.ndarray) -> None:
    """In place, per channel k: xbar = Phi x_k + Gamma u_k; x_k = xbar + L_k (y_k - xbar_0)."""
    m, n1 = x.shape
    xbar = np.empty(n1)
    for k in range(m):
        for i in range(n1):
            acc = Gamma[i] * u[k]
            for j in range(n1):
                acc += Phi[i, j] * x[k, j]
            xbar[i] = acc
        e = y[k] - xbar[0]
        for i in range(n1):
            x[k, i] = xbar[i] + L[k, i] * e


eso_update = _eso_update_kernel  # public: eso_so3's compiled step calls it


@njit(cache=True)
def _eso_predict_kernel(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """The chain of integrators y_i' = y_{i+1}, y_n' = Delta + u advanced exactly by dt (Delta held)."""
    m, n1 = x.shape
    n = n1 - 1
    out = x.copy()
    for k in range(m):
        for i in range(n):
            acc = 0.0
            f = 1.0
            for j in range(i, n):
                acc += x[k, j] * dt ** (j - i) / f
                f *= j - i + 1
            acc += (x[k, n] + u[k]) * dt ** (n - i) / f
            out[k, i] = acc
    return out


# entry points with fixed signatures (C-contiguous float64): nothing compiles at run time, other argument
# types raise TypeError and are converted by the caller
_F, _F2 = "float64[::1]", "float64[:, ::1]"


@njit(f"boolean({_F2}, {_F2}, {_F}, {_F2}, {_F}, {_F})", cache=True)
def _eso_measure_kernel(x: np.ndarray, Phi: np.ndarray, Gamma: np.ndarray, L: np.ndarray, y: np.ndarray,
                        u: np.ndarray) -> bool:
    """``_eso_update_kernel`` after checking that every measured value is finite (False: nothing done)."""
    m = x.shape[0]
    if y.shape[0] != m:
        return False
    for k in range(m):
        if not math.isfinite(y[k]):
            return False
    _eso_update_kernel(x, Phi, Gamma, L, y, u)
    return True


@njit(f"boolean({_F2}, {_F2}, {_F}, {_F2}, {_F}, {_F}, {_F}, {_F})", cache=True)
def _eso_pose_kernel(x: np.ndarray, Phi: np.ndarray, Gamma: np.ndarray, L: np.ndarray, pos: np.ndarray,
                     u: np.ndarray, q: np.ndarray, q_out: np.ndarray) -> bool:
    """A pose for the position ESO: both checked finite (False: nothing done), the observer updated with
    the position, q_out = the normalized attitude."""
    if q.shape[0] != 4:
        return False
    for i in range(4):
        if not math.isfinite(q[i]):
            return False
    if not _eso_measure_kernel(x, Phi, Gamma, L, pos, u):
        return False
    qn = quat_normalize(q)
    for i in range(4):
        q_out[i] = qn[i]
    return True


@njit(f"void({_F2}, {_F2}, {_F}, {_F}, float64, {_F})", cache=True)
def _eso_estimate_kernel(xp: np.ndarray, xw: np.ndarray, u: np.ndarray, q: np.ndarray, dt: float,
                         out: np.ndarray) -> None:
    """out = [pos(3), vel(3), q(4), rates(3), acc(3), Delta_v(3), Delta_omega(3)]: the position ESO's chain
    of integrators advanced exactly by dt (Delta_v and u_v held), the attitude ESO as it is."""
    h = 0.5 * dt * dt
    for i in range(3):
        a = xp[i, 2] + u[i]
        out[i] = xp[i, 0] + dt * xp[i, 1] + h * a
        out[3 + i] = xp[i, 1] + dt * a
        out[10 + i] = xw[i, 0]
        out[13 + i] = a
        out[16 + i] = xp[i, 2]
        out[19 + i] = xw[i, 1]
    for i in range(4):
        out[6 + i] = q[i]


@njit(cache=True)
def _quat_into(q: np.ndarray, out: np.ndarray) -> bool:
    """out = quat_normalize(q) when q is a finite 4-vector (else False, out unchanged)."""
    if q.shape[0] != 4:
        return False
    for i in range(4):
        if not math.isfinite(q[i]):
            return False
    qn = quat_normalize(q)
    for i in range(4):
        out[i] = qn[i]
    return True


class CompiledEsoOps:
    """The ESO's arithmetic as compiled calls (see :class:`flightsvc.estimation.eso.ReferenceEsoOps`, the
    same interface in plain NumPy)."""

    update = staticmethod(_eso_update_kernel)
    predict = staticmethod(_eso_predict_kernel)
    measure = staticmethod(_eso_measure_kernel)
    pose = staticmethod(_eso_pose_kernel)
    quat_into = staticmethod(_quat_into)

    @staticmethod
    def estimate(t_us: int, xp: np.ndarray, xw: np.ndarray, u_v: np.ndarray, q: np.ndarray,
                 dt_s: float) -> VehicleState:
        out = np.empty(22)
        _eso_estimate_kernel(xp, xw, u_v, q, dt_s, out)
        return make_state(t_us, out[0:3], out[3:6], out[6:10], out[10:13], out[13:16], out[16:19], out[19:22])
