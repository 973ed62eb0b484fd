"""Compiled solvers for the two small dense QPs of the control stack, exact active-set methods (they end on
the optimal active set to floating-point accuracy, no iteration tolerance like OSQP's ADMM):

* :func:`box_qp` -- ``min 1/2 x' H x + q' x`` s.t. ``lb <= x <= ub`` (the condensed linear MPC: H fixed,
  16 variables): a primal active-set method on the bounds (Nocedal & Wright, Numerical Optimization, 2nd ed.,
  Algorithm 16.3, specialised to bound constraints), warm-started from the previous solution's active set,
  so a step whose active set did not change is one Cholesky solve of the free block.
* :func:`dual_qp_identity` -- ``min 1/2 |x - x0|^2`` s.t. ``A x <= b`` (the CBF force filter: 3 variables,
  a few dozen rows): the dual active-set method of Goldfarb & Idnani (Math. Programming 27, 1983) for an
  identity Hessian, which starts at the unconstrained optimum ``x0`` and adds the most violated row until
  none is, so the common case (no row violated) costs one pass over the rows.

Why our own and not a library (the project's rule is a well-kept library first): DAQP (a dual active-set
solver built for exactly these problems) solves the MPC's QP in ~1 us, but its Python call (``Model.update``
+ ``solve``, the result tuple and info dict) costs ~10 us, and the issues' targets are about that overhead;
compiled here, the solve fuses into the same numba call as the parameter vector (``_kernels/mpc.py``,
``cbf`` rows), so the step is one compiled call.  Both are tested equal (1e-6) to OSQP with tight
tolerances, which stays the readable / oracle path (``solver=osqp``) of both controllers.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._util import F64

M2 = "float64[:, ::1]"
I64 = "int64[::1]"


@njit(cache=True)
def _chol_solve_sub(H: np.ndarray, idx: np.ndarray, nf: int, rhs: np.ndarray, L: np.ndarray) -> bool:
    """Solve ``H[idx, idx] y = rhs`` (first nf entries) in place in rhs by Cholesky into L; False if the
    block is not positive definite."""
    for i in range(nf):
        for j in range(i + 1):
            s = H[idx[i], idx[j]]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    for i in range(nf):  # L y' = rhs
        s = rhs[i]
        for k in range(i):
            s -= L[i, k] * rhs[k]
        rhs[i] = s / L[i, i]
    for i in range(nf - 1, -1, -1):  # L' y = y'
        s = rhs[i]
        for k in range(i + 1, nf):
            s -= L[k, i] * rhs[k]
        rhs[i] = s / L[i, i]
    return True


@njit(f"int64({M2}, {F64}, {F64}, {F64}, {F64}, {I64}, {I64}, {F64}, {M2}, int64)", cache=True)
def box_qp(H: np.ndarray, q: np.ndarray, lb: np.ndarray, ub: np.ndarray, x: np.ndarray, act: np.ndarray,
           idx: np.ndarray, rhs: np.ndarray, L: np.ndarray, max_iter: int) -> int:
    """``min 1/2 x' H x + q' x``, ``lb <= x <= ub`` (H symmetric positive definite), primal active set.

    ``x`` (in: the warm start, out: the solution) and ``act`` (in / out: per variable 0 free, -1 at its
    lower bound, +1 at its upper bound: the working set) carry the warm start between calls; ``idx``
    (int64), ``rhs`` (n) and ``L`` (n, n) are work arrays.  Returns the iteration count, or -1 when
    ``max_iter`` is reached or a free block is not positive definite (x is then feasible, not optimal)."""
    n = q.shape[0]
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(H[i, i]))
    tol = 1e-12 * (1.0 + scale)
    for i in range(n):  # a feasible start on the working set
        if act[i] < 0:
            x[i] = lb[i]
        elif act[i] > 0:
            x[i] = ub[i]
        else:
            x[i] = min(max(x[i], lb[i]), ub[i])
    for it in range(max_iter):
        nf = 0
        for i in range(n):
            if act[i] == 0:
                idx[nf] = i
                nf += 1
        # the minimiser on the working set's face: H_FF y = -(q_F + H_FW x_W)
        for a in range(nf):
            i = idx[a]
            s = -q[i]
            for j in range(n):
                if act[j] != 0:
                    s -= H[i, j] * x[j]
            rhs[a] = s
        if nf > 0 and not _chol_solve_sub(H, idx, nf, rhs, L):
            return -1
        alpha, block, side = 1.0, -1, 0
        for a in range(nf):  # the longest step towards it that stays feasible
            i = idx[a]
            d = rhs[a] - x[i]
            if d < 0.0 and rhs[a] < lb[i]:
                t = (lb[i] - x[i]) / d
                if t < alpha:
                    alpha, block, side = t, i, -1
            elif d > 0.0 and rhs[a] > ub[i]:
                t = (ub[i] - x[i]) / d
                if t < alpha:
                    alpha, block, side = t, i, 1
        for a in range(nf):
            i = idx[a]
            x[i] += max(alpha, 0.0) * (rhs[a] - x[i])
        if block >= 0:
            act[block] = side
            x[block] = lb[block] if side < 0 else ub[block]
            continue
        # on the face's minimiser: the bounds' multipliers (gradient sign) decide
        worst, worst_mu = -1, -tol
        for i in range(n):
            if act[i] == 0:
                continue
            g = q[i]
            for j in range(n):
                g += H[i, j] * x[j]
            mu = g if act[i] < 0 else -g
            if mu < worst_mu:
                worst, worst_mu = i, mu
        if worst < 0:
            return it + 1
        act[worst] = 0
    return -1


@njit(f"int64({F64}, {M2}, {F64}, int64, {F64}, {F64}, {I64}, int64)", cache=True)
def dual_qp_identity(x0: np.ndarray, A: np.ndarray, b: np.ndarray, m: int, x: np.ndarray, lam: np.ndarray,
                     W: np.ndarray, max_iter: int) -> int:
    """``min 1/2 |x - x0|^2`` s.t. ``A[i] x <= b[i]``, i < m (A (>= m, n), n small): Goldfarb-Idnani's dual
    active set for an identity Hessian.  ``x`` (n) gets the solution, ``lam`` (>= m) the rows'
    multipliers (>= 0, zero off the active set), ``W`` (int64, >= n) is work.  Returns the iteration count,
    -1 if infeasible (x then holds the last dual iterate), -2 at ``max_iter``.

    Each iteration: the most violated row p (``A_p x - b_p > tol``) enters with a multiplier t rising from
    0; the primal moves along ``z = -(I - N (N'N)^-1 N') a_p`` (N: the active rows), the active
    multipliers along ``-t r``, ``r = (N'N)^-1 N' a_p``; a multiplier reaching 0 first drops its row
    (partial step), else p becomes active (full step); z = 0 with no multiplier to drop is infeasibility."""
    n = x0.shape[0]
    for k in range(n):
        x[k] = x0[k]
    for i in range(m):
        lam[i] = 0.0
    na = 0
    NtN = np.empty((n, n))
    r = np.empty(n)
    z = np.empty(n)
    Lc = np.empty((n, n))
    idx = np.empty(n, dtype=np.int64)
    bscale = 1.0
    for i in range(m):
        bscale = max(bscale, abs(b[i]))
    tol = 1e-12 * bscale
    for it in range(max_iter):
        # the most violated row (scaled by its norm)
        p, worst = -1, tol
        for i in range(m):
            s = -b[i]
            nrm = 0.0
            for k in range(n):
                s += A[i, k] * x[k]
                nrm += A[i, k] * A[i, k]
            if nrm > 0.0:
                s /= math.sqrt(nrm)
            elif s > 0.0:
                return -1  # 0 <= b violated: no x satisfies it
            if s > worst:
                p, worst = i, s
        if p < 0:
            return it + 1
        while True:
            # r = (N'N)^-1 N' a_p and z = -(a_p - N r)
            for a in range(na):
                s = 0.0
                for k in range(n):
                    s += A[W[a], k] * A[p, k]
                r[a] = s
                for c in range(na):
                    s2 = 0.0
                    for k in range(n):
                        s2 += A[W[a], k] * A[W[c], k]
                    NtN[a, c] = s2
                idx[a] = a
            if na > 0 and not _chol_solve_sub(NtN, idx, na, r, Lc):
                return -1
            zz = 0.0
            for k in range(n):
                s = A[p, k]
                for a in range(na):
                    s -= A[W[a], k] * r[a]
                z[k] = -s
                zz += s * s
            ap2 = 0.0
            for k in range(n):
                ap2 += A[p, k] * A[p, k]
            # partial step: the first active multiplier to reach zero
            t1, drop = math.inf, -1
            for a in range(na):
                if r[a] > 1e-14:
                    t = lam[W[a]] / r[a]
                    if t < t1:
                        t1, drop = t, a
            viol = -b[p]
            for k in range(n):
                viol += A[p, k] * x[k]
            full = zz > 1e-20 * ap2
            t2 = viol / zz if full else math.inf  # a_p' z = -|z|^2 (z is a_p's part off span N)
            if not full and drop < 0:
                return -1
            t = min(t1, t2)
            for k in range(n):
                x[k] += t * z[k]
            for a in range(na):
                lam[W[a]] -= t * r[a]
            lam[p] += t
            if t2 <= t1:
                W[na] = p
                na += 1
                break
            # drop the row whose multiplier reached zero, then go on with the same p
            lam[W[drop]] = 0.0
            for a in range(drop, na - 1):
                W[a] = W[a + 1]
            na -= 1
    return -2
