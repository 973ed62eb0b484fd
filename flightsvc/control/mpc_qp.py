"""The QPs of ``mpc`` / ``mpci`` (flightsvc/control/mpc.py, whose module doc writes the cost): the model's
zero-order-hold discretization, its integral augmentation, the condensed QP (the prediction matrices, the
Hessian ``H`` and the linear-term map ``q = G w``, built once), the same QP in OSQP's sparse form (states as
variables) and the thin OSQP wrapper the controller calls per step.  Plain NumPy / SciPy, built once per
controller; nothing here runs per step but :class:`OsqpQp`'s solves."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp

IPOS = (0, 2, 4)
"""x, y, z in the paper's 12-state vector ``[x, xd, y, yd, z, zd, phi, phid, theta, thetad, psi, psid]``."""


def zoh(A: np.ndarray, B: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization: ``expm([[A, B], [0, 0]] Ts) = [[Ad, Bd], [0, I]]``."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * Ts)
    return E[:n, :n], E[:n, n:]


def augment_integral_discrete(Ad: np.ndarray, Bd: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray,
                                                                                  np.ndarray]:
    """``X_I(i+1) = X_I(i) - Ts (C X(i) - r(i))`` with C picking x, y, z: (A_aug, B_aug, E) with
    ``X_aug(i+1) = A_aug X_aug(i) + B_aug U(i) + E r(i)`` (r = the reference position, 3)."""
    n, m = Bd.shape
    C = np.zeros((3, n))
    for k, i in enumerate(IPOS):
        C[k, i] = 1.0
    Aa = np.eye(n + 3)
    Aa[:n, :n] = Ad
    Aa[n:, :n] = -Ts * C
    Ba = np.zeros((n + 3, m))
    Ba[:n] = Bd
    E = np.zeros((n + 3, 3))
    E[n:] = Ts * np.eye(3)
    return Aa, Ba, E


@dataclasses.dataclass
class CondensedQp:
    """The condensed QP of the cost in the module doc: ``min 1/2 z' H z + q' z``, ``lb <= z <= ub`` with
    ``q = G w``, ``w = [X0; r (3 Np, integral only); X_ref (n Np); U_ref (4 Np); U_prev (4)]``, and the
    predicted states ``X = Sx X0 + Su z + Sr r``.  Built once."""

    H: np.ndarray
    G: np.ndarray
    Sx: np.ndarray
    Su: np.ndarray
    Sr: np.ndarray
    Mu: np.ndarray
    D: np.ndarray
    Qbar: np.ndarray
    Rbar: np.ndarray
    Rdbar: np.ndarray


def build_condensed(Ad: np.ndarray, Bd: np.ndarray, E: np.ndarray | None, Q: np.ndarray, R_U: np.ndarray,
                    R_dU: np.ndarray, Np: int, Nc: int, P_f: np.ndarray | None = None) -> CondensedQp:
    """Prediction matrices and the QP's Hessian / linear-term map (module doc's cost; ``P_f``, the
    cost-to-go of the remaining infinite horizon, replaces the last stage's Q)."""
    n, m = Bd.shape
    nr = 0 if E is None else E.shape[1]
    Apow = [np.eye(n)]
    for _ in range(Np):
        Apow.append(Ad @ Apow[-1])
    Sx = np.vstack([Apow[i] for i in range(1, Np + 1)])
    AB = np.array([Apow[j] @ Bd for j in range(Np)])  # A^j B
    cum = np.cumsum(AB, axis=0)  # sum_{j<=k} A^j B
    Su = np.zeros((n * Np, m * Nc))
    Sr = np.zeros((n * Np, nr * Np))
    for i in range(1, Np + 1):  # X_i = A^i X0 + sum_{j<i} A^(i-1-j) (B U_j + E r_j), U_j = z_min(j, Nc-1)
        rows = slice(n * (i - 1), n * i)
        for k in range(min(i, Nc - 1)):  # the free moves before the last one act once
            Su[rows, m * k:m * (k + 1)] = AB[i - 1 - k]
        if i >= Nc:  # the last move is held from Nc-1 to i-1: sum_{j=Nc-1}^{i-1} A^(i-1-j) B
            Su[rows, m * (Nc - 1):] = cum[i - Nc]
        if E is not None:
            for j in range(i):
                Sr[rows, nr * j:nr * (j + 1)] = Apow[i - 1 - j] @ E
    Mu = np.zeros((m * Np, m * Nc))  # the held inputs U_0..U_{Np-1} from the moves
    for j in range(Np):
        k = min(j, Nc - 1)
        Mu[m * j:m * (j + 1), m * k:m * (k + 1)] = np.eye(m)
    D = np.eye(m * Nc)  # dU_0 = z_0 - U_prev, dU_k = z_k - z_{k-1}
    for k in range(1, Nc):
        D[m * k:m * (k + 1), m * (k - 1):m * k] = -np.eye(m)
    Qs = np.array([Q] * Np)
    if P_f is not None:  # the cost-to-go from stage Np on (it includes that stage's Q)
        Qs[-1] = P_f
    Qbar = scipy.linalg.block_diag(*Qs)
    Rbar = scipy.linalg.block_diag(*([R_U] * Np))
    Rdbar = scipy.linalg.block_diag(*([R_dU] * Nc))
    QSu = np.einsum("iab,ibk->iak", Qs, Su.reshape(Np, n, -1)).reshape(n * Np, -1)  # Qbar Su (block diagonal)
    H = Su.T @ QSu + Mu.T @ Rbar @ Mu + D.T @ Rdbar @ D
    H = 0.5 * (H + H.T)
    E0 = np.zeros((m * Nc, m))
    E0[:m] = np.eye(m)
    SQ = QSu.T  # Su' Qbar
    # q = Su' Qbar (Sx X0 + Sr r - X_ref) - Mu' Rbar U_ref - D' Rdbar E0 U_prev
    G = np.hstack([SQ @ Sx, SQ @ Sr, -SQ, -Mu.T @ Rbar, -D.T @ Rdbar @ E0])
    return CondensedQp(H, G, Sx, Su, Sr, Mu, D, Qbar, Rbar, Rdbar)


def first_move_gain(qp: CondensedQp, m: int = 4) -> np.ndarray:
    """The unconstrained first move's linear map: ``U_0 = -K w`` (``K`` = the first ``m`` rows of
    ``H^-1 G``); its first ``n`` columns are the state feedback gain."""
    return np.linalg.solve(qp.H, qp.G)[:m]


def condensed_osqp_matrices(qp: CondensedQp) -> tuple[Any, np.ndarray, Any]:
    """OSQP's ``(P, q, A)`` of the condensed QP: P the upper triangle of ``H``, ``A = I`` (the box)."""
    nz = qp.H.shape[0]
    return sp.csc_matrix(np.triu(qp.H)), np.zeros(nz), sp.identity(nz, format="csc")


@dataclasses.dataclass
class SparseQp:
    """The condensed QP's problem with the predicted states as variables, ``v = [X_1..X_Np, z]``:
    ``min 1/2 v' P v + q' v`` s.t. ``lo <= A v <= hi`` with the dynamics as equalities
    ``X_{i+1} - A X_i - B U_m(i) = E r_i`` (the first ``n_eq`` rows; ``X_0`` enters their right side) and the
    move box below them.  ``q = [-Qbar X_ref; qz_ur U_ref + qz_up U_prev]``."""

    P: Any
    A: Any
    lo: np.ndarray
    hi: np.ndarray
    n_eq: int
    qz_ur: np.ndarray
    qz_up: np.ndarray


def sparse_qp(Ad: np.ndarray, Bd: np.ndarray, qp: CondensedQp, lb: np.ndarray, ub: np.ndarray) -> SparseQp:
    """The sparse form of ``qp`` (same cost and box ``lb <= z <= ub``); P is upper triangular (OSQP's)."""
    n = Ad.shape[0]
    Np = qp.Sx.shape[0] // n
    nz = qp.H.shape[0]
    Ab = sp.kron(sp.eye(Np), sp.eye(n)) - sp.kron(sp.eye(Np, k=-1), sp.csc_matrix(Ad))
    Bb = -sp.kron(sp.eye(Np), sp.csc_matrix(Bd)) @ sp.csc_matrix(qp.Mu)
    Acon = sp.vstack([sp.hstack([Ab, Bb]), sp.hstack([sp.csc_matrix((nz, n * Np)), sp.eye(nz)])],
                     format="csc")
    Pz = qp.Mu.T @ qp.Rbar @ qp.Mu + qp.D.T @ qp.Rdbar @ qp.D
    P = sp.block_diag([sp.csc_matrix(qp.Qbar), sp.csc_matrix(Pz)], format="csc")
    leq = np.zeros(n * Np)
    E0 = np.zeros((nz, 4))
    E0[:4] = np.eye(4)
    return SparseQp(sp.triu(P, format="csc"), Acon, np.concatenate([leq, lb]), np.concatenate([leq, ub]), n * Np,
                    -qp.Mu.T @ qp.Rbar, -qp.D.T @ qp.Rdbar @ E0)


class OsqpQp:
    """OSQP with the per-step calls only: ``update(q=[, l=, u=])`` then ``solve``.  With ``direct=True``
    (default) the extension's solver object is called without the Python wrapper's per-call namespace of
    results (the wrapper builds ~20 attributes per solve: ~half the cost of a warm-started solve of this
    size); ``direct=False`` uses the public API only (tested to give the same solution)."""

    def __init__(self, osqp_module: Any, P: Any, q: np.ndarray, A: Any, lo: np.ndarray, hi: np.ndarray,
                 direct: bool = True, **settings: Any) -> None:
        self.s = osqp_module.OSQP()
        self.s.setup(P=P, q=q, A=A, l=lo, u=hi, **settings)
        self.n, self.m = int(q.shape[0]), int(lo.shape[0])
        self._ext = getattr(self.s, "_solver", None) if direct else None

    def _result(self) -> tuple[np.ndarray, str, int]:
        ext = self._ext
        info = ext.info
        return ext.solution.x, str(info.status), int(info.iter)

    def solve_q(self, q: np.ndarray) -> tuple[np.ndarray, str, int]:
        if self._ext is None:
            self.s.update(q=q)
            res = self.s.solve(raise_error=False)
            return res.x, str(res.info.status), int(res.info.iter)
        self._ext.update_data_vec(q=q, l=None, u=None)
        self._ext.solve()
        return self._result()

    def solve_qlu(self, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, str, int]:
        if self._ext is None:
            self.s.update(q=q, l=lo, u=hi)
            res = self.s.solve(raise_error=False)
            return res.x, str(res.info.status), int(res.info.iter)
        self._ext.update_data_vec(q=q, l=lo, u=hi)
        self._ext.solve()
        return self._result()

    def reset_warm_start(self) -> None:
        self.s.warm_start(x=np.zeros(self.n), y=np.zeros(self.m))
