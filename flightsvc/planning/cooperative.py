"""The cooperative planner of the ESO aerial-manipulator paper (Sec. VI), NumPy + a compiled QP (or OSQP).

The actuated state is ``s = [p; p_E^D]`` (eq. 5): the base position (world NED, m) and the end-effector in
the arm frame Sigma_D (:mod:`firmware_profiles.delta_arm`, z up).  The end-effector in the world is
``p_E = p + R p_E^B`` with ``p_E^B = R_D^B p_E^D + p_F^B`` (eq. 1), and (eq. 5)
``p_E' = J s' - [R p_E^B]x w`` with ``J = [I_3, R R_D^B]``.

* **Lemma 2** (:func:`velocity_bounds`, eq. 60-66): the position box (57) and the acceleration box (59)
  become bounds on ``s'`` for the next step: ``(s_min - s) / dt <= s' <= (s_max - s) / dt`` (62) and the
  linearized viability condition (66), intersected with the velocity box (58).
* **E-P mode** (eq. 70-72): ``min 1/2 s'^T W s'`` s.t. ``J s' = s_c``, the Lemma 2 bounds, with
  ``s_c = p_E,d' - K_c (p_E - p_E,d) + [R p_E^B]x w`` (71) and
  ``W = diag(w_u / s'_M,1..3^2, 1 / s'_M,4..6^2)`` (72), ``s'_M`` = Table II's speed limits; solved by the
  compiled dual active-set QP of ``flightsvc.control._kernels.qp`` (exact; ``solver="osqp"``: OSQP, set up
  once, warm-started, the same sparsity every step, the oracle it is tested equal to); ``s_d`` integrates
  ``s'*``.
* **P-P mode** (eq. 67-69): the base follows its own reference; the arm's end-effector velocity is the CLIK
  law ``p_E,CLIK^D' = (R R_D^B)^T [p_E,d' - K_c (p_E - p_E,d) - p' + [R p_E^B]x w]`` (68), clipped to the
  Lemma 2 bounds of the arm's part (69), integrated to ``p_E,d^D``.

The joint targets ``q_d`` come from the arm's inverse kinematics (``delta_arm.inverse_kinematics``).

Where the paper is vague (said here): the constraint conversion uses the planned state ``s_d`` (the state
the integration continues from); where Lemma 2's bounds cross (``lo > hi``: the state is already outside a
box) both are set to their mean, so the QP stays feasible and the planned state is pulled back.  The
planned end-effector is kept in the workspace box of Table II by construction (62).  The paper's s_min/max
for the base are world positions; ``origin_ned_m`` shifts that box to where the flight is.

W (72) is implemented as printed: w_u multiplies the *base's* entries, so w_u = 0.2 makes the base the
cheaper (higher-priority, by the paper's own "smaller element = higher priority") DoF.  The paper's next
sentence ("w_u with a small value means the Delta arm has a higher priority") contradicts (72); we keep the
equation and its Sec. VII value (the arm's small workspace then stays near its centre, which the P-P/E-P
experiments need).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

TABLE_II: dict[str, np.ndarray] = {
    "s_min": np.array([-2.0, -2.0, -2.80, -0.08, -0.08, -0.30]),
    "s_max": np.array([2.0, 2.0, 0.0, 0.08, 0.08, -0.15]),
    "sd_min": np.array([-0.5, -0.5, -0.5, -0.8, -0.8, -0.8]),
    "sd_max": np.array([0.5, 0.5, 0.5, 0.8, 0.8, 0.8]),
    "sdd_min": np.array([-1.0, -1.0, -1.0, -2.0, -2.0, -2.0]),
    "sdd_max": np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0]),
}
"""The paper's Table II: bounds on s (m), s' (m/s), s'' (m/s^2); s = [p (NED), p_E^D (arm frame)]."""

K_C = 1.2
"""K_c = diag(1.2, 1.2, 1.2) (Sec. VII), 1/s."""
W_U = 0.2
"""w_u (Sec. VII): the base's weight in W (small: the arm moves first)."""


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def velocity_bounds(s: np.ndarray, dt_s: float, limits: dict[str, np.ndarray] = TABLE_II) -> tuple[np.ndarray,
                                                                                                  np.ndarray]:
    """Lemma 2, eq. (60): ``max{s_p_lo, s'_min, s'_v_lo} <= s' <= min{s_p_hi, s'_max, s'_v_hi}``."""
    s = np.asarray(s, dtype=float)
    s_min, s_max = limits["s_min"], limits["s_max"]
    sd_min, sd_max = limits["sd_min"], limits["sd_max"]
    sdd_min, sdd_max = limits["sdd_min"], limits["sdd_max"]
    s_p_lo = (s_min - s) / dt_s                                                     # (62)
    s_p_hi = (s_max - s) / dt_s
    s_v_lo = 2.0 * sdd_max / sd_min * s - 2.0 * sdd_max / sd_min * s_min            # (66)
    s_v_hi = 2.0 * sdd_min / sd_max * s - 2.0 * sdd_min / sd_max * s_max
    lo = np.maximum(np.maximum(s_p_lo, sd_min), s_v_lo)
    hi = np.minimum(np.minimum(s_p_hi, sd_max), s_v_hi)
    bad = lo > hi
    if np.any(bad):  # outside a box already: both to the mean (see the module)
        mid = 0.5 * (lo + hi)
        lo = np.where(bad, mid, lo)
        hi = np.where(bad, mid, hi)
    return lo, hi


def weight_matrix(w_u: float = W_U, limits: dict[str, np.ndarray] = TABLE_II) -> np.ndarray:
    """Eq. (72): W = diag(w_u s'_M,1..3^-2, s'_M,4..6^-2), s'_M the speed limits."""
    sM = np.maximum(np.abs(limits["sd_min"]), np.abs(limits["sd_max"]))
    return np.diag(np.concatenate([w_u * sM[:3] ** -2, sM[3:] ** -2]))


def ep_closed_form(W: np.ndarray, J: np.ndarray, s_c: np.ndarray) -> np.ndarray:
    """The E-P QP without its bounds: ``s' = W^-1 J^T (J W^-1 J^T)^-1 s_c`` (the weighted minimum norm)."""
    Wi = np.linalg.inv(W)
    return Wi @ J.T @ np.linalg.solve(J @ Wi @ J.T, s_c)


@dataclass
class PlanStep:
    """One planner step: the base reference (NED), the end-effector target (arm frame) and its joints."""

    p_d_ned_m: np.ndarray
    v_d_ned_m_s: np.ndarray
    p_ee_d_arm_m: np.ndarray
    q_d_rad: np.ndarray
    s_dot: np.ndarray
    lo: np.ndarray = field(default_factory=lambda: np.zeros(6))
    hi: np.ndarray = field(default_factory=lambda: np.zeros(6))
    solver_status: str = ""


class CooperativePlanner:
    """P-P (``mode="pp"``) or E-P (``mode="ep"``) cooperative planner (Sec. VI); see the module."""

    def __init__(self, arm: Any, mode: str = "ep", *, k_c: float = K_C, w_u: float = W_U,
                 limits: dict[str, np.ndarray] | None = None, origin_ned_m: Any = (0.0, 0.0, 0.0),
                 solver: str = "compiled") -> None:
        if arm is None:
            raise ValueError("cooperative planner: the profile has no arm ([arm] section)")
        if mode not in ("ep", "pp"):
            raise ValueError(f"cooperative planner: mode must be 'ep' or 'pp', not {mode!r}")
        if not (np.isfinite(k_c) and k_c > 0.0 and np.isfinite(w_u) and w_u > 0.0):
            raise ValueError(f"cooperative planner: K_c={k_c} and w_u={w_u} must be positive")
        if solver not in ("compiled", "osqp"):
            raise ValueError(f"cooperative planner: solver must be 'compiled' or 'osqp', not {solver!r}")
        self.solver = solver
        self.arm = arm
        self.mode = mode
        self.K_c = float(k_c) * np.eye(3)
        self.w_u = float(w_u)
        lim = {k: np.array(v, dtype=float) for k, v in (limits or TABLE_II).items()}
        o = np.asarray(origin_ned_m, dtype=float).reshape(3)
        lim["s_min"][:3] += o
        lim["s_max"][:3] += o
        self.limits = lim
        self.W = weight_matrix(self.w_u, lim)
        self._D = np.sqrt(np.diag(self.W))  # the compiled QP's scaling y = W^1/2 s'
        self._qa = np.zeros((18, 6))
        self._qa[6:12, :] = np.diag(1.0 / self._D)
        self._qa[12:18, :] = -np.diag(1.0 / self._D)
        self._qb = np.zeros(18)
        self._qwork = (np.zeros(6), np.zeros(6), np.zeros(18), np.zeros(6, dtype=np.int64))
        self.R_D_B = np.asarray(arm.R_arm2frd, dtype=float)
        self.p_F_B = np.asarray(arm.p_f_frd_m, dtype=float)
        self.s_d: np.ndarray | None = None
        self._qp: Any = None
        self.q_d = np.asarray(arm.home_joint_rad, dtype=float)

    # ------------------------------------------------------------------ geometry
    def p_ee_body(self, p_ee_arm: np.ndarray) -> np.ndarray:
        """p_E^B = R_D^B p_E^D + p_F^B (eq. 1)."""
        return self.R_D_B @ np.asarray(p_ee_arm, dtype=float) + self.p_F_B

    def p_ee_world(self, p_ned: np.ndarray, R: np.ndarray, p_ee_arm: np.ndarray) -> np.ndarray:
        """p_E = p + R p_E^B."""
        return np.asarray(p_ned, dtype=float) + R @ self.p_ee_body(p_ee_arm)

    def jacobian(self, R: np.ndarray) -> np.ndarray:
        """J = [I_3, R R_D^B] (eq. 5)."""
        return np.hstack([np.eye(3), R @ self.R_D_B])

    # ------------------------------------------------------------------ steps
    def reset(self, p_base_ned_m: Any, p_ee_arm_m: Any) -> None:
        self.s_d = np.concatenate([np.asarray(p_base_ned_m, float), np.asarray(p_ee_arm_m, float)])
        self._qp = None

    def _solve_qp(self, J: np.ndarray, s_c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, str]:
        """Eq. (70): OSQP (``solver="osqp"``, the readable / oracle path) or the compiled dual active set."""
        if self.solver == "compiled":
            return self._solve_qp_compiled(J, s_c, lo, hi)
        return self._solve_qp_osqp(J, s_c, lo, hi)

    def _solve_qp_compiled(self, J: np.ndarray, s_c: np.ndarray, lo: np.ndarray,
                           hi: np.ndarray) -> tuple[np.ndarray, str]:
        """Eq. (70) by ``_kernels.qp.dual_qp_identity`` (Goldfarb-Idnani, exact): with ``y = W^1/2 s'`` (W is
        diagonal) it is ``min 1/2 |y|^2`` s.t. ``J W^-1/2 y = s_c`` (two opposite rows) and the bounds
        ``lo <= W^-1/2 y <= hi``; tested equal to OSQP in tests/test_planner.py."""
        from flightsvc.control._kernels.qp import dual_qp_identity

        A, b = self._qa, self._qb
        Jy = J / self._D
        A[0:3] = Jy
        A[3:6] = -Jy
        b[0:3] = s_c
        b[3:6] = -s_c
        b[6:12] = hi
        b[12:18] = -lo
        x0, y, lam, work = self._qwork
        it = dual_qp_identity(x0, A, b, 18, y, lam, work, 100)
        if it < 0:
            return np.clip(ep_closed_form(self.W, J, s_c), lo, hi), "infeasible" if it == -1 else "max_iter"
        return y / self._D, "solved"

    def _solve_qp_osqp(self, J: np.ndarray, s_c: np.ndarray, lo: np.ndarray,
                       hi: np.ndarray) -> tuple[np.ndarray, str]:
        """Eq. (70) on OSQP: constraints [J; I] s' in [s_c; lo] .. [s_c; hi]."""
        import osqp
        import scipy.sparse as sp

        A = np.vstack([J, np.eye(6)])
        l_ = np.concatenate([s_c, lo])
        u_ = np.concatenate([s_c, hi])
        if self._qp is None:
            self._A_pattern = sp.csc_matrix(np.vstack([np.ones((3, 6)), np.eye(6)]))
            Acsc = self._A_pattern.copy()
            Acsc.data = self._vals(A)
            prob = osqp.OSQP()
            prob.setup(P=sp.csc_matrix(self.W), q=np.zeros(6), A=Acsc, l=l_, u=u_, verbose=False,
                       eps_abs=1e-7, eps_rel=1e-7, polishing=True, warm_starting=True, max_iter=4000)
            self._qp = prob
        else:
            self._qp.update(Ax=self._vals(A), l=l_, u=u_)
        res = self._qp.solve(raise_error=False)
        status = str(res.info.status)
        if res.x is None or not np.all(np.isfinite(res.x)) or not status.startswith("solved"):
            # infeasible (s_c beyond what the bounds allow): the unconstrained optimum clipped to the bounds
            return np.clip(ep_closed_form(self.W, J, s_c), lo, hi), status
        return np.asarray(res.x, dtype=float), status

    def _vals(self, A: np.ndarray) -> np.ndarray:
        """A's values in the CSC order of the fixed pattern (column-major over the nonzeros)."""
        pat = self._A_pattern
        rows = pat.indices
        cols = np.repeat(np.arange(pat.shape[1]), np.diff(pat.indptr))
        return A[rows, cols]

    def step(self, dt_s: float, p_ee_d_ned_m: Any, v_ee_d_ned_m_s: Any, p_ned_m: Any, R_frd2ned: np.ndarray,
             omega_frd_rad_s: Any, p_ee_arm_m: Any, v_ned_m_s: Any = None, base_ref: Any = None) -> PlanStep:
        """One planner step of ``dt_s``: the desired end-effector (world NED position and velocity), the
        measured base (position, attitude, body rates, velocity) and the measured end-effector in the arm
        frame.  P-P mode: ``base_ref = (p_d, v_d)`` is the base's own reference."""
        dt = float(dt_s)
        p = np.asarray(p_ned_m, dtype=float)
        R = np.asarray(R_frd2ned, dtype=float)
        w = np.asarray(omega_frd_rad_s, dtype=float)
        pe_d = np.asarray(p_ee_d_ned_m, dtype=float)
        ve_d = np.asarray(v_ee_d_ned_m_s, dtype=float)
        p_ee_arm = np.asarray(p_ee_arm_m, dtype=float)
        if self.s_d is None:
            self.reset(p if base_ref is None else base_ref[0], p_ee_arm)
        assert self.s_d is not None
        p_E_B = self.p_ee_body(p_ee_arm)
        p_E = p + R @ p_E_B
        rot_term = _hat(R @ p_E_B) @ w                                  # [R p_E^B]x w
        lo, hi = velocity_bounds(self.s_d, dt, self.limits)
        status = ""
        if self.mode == "ep":
            J = self.jacobian(R)
            s_c = ve_d - self.K_c @ (p_E - pe_d) + rot_term             # (71)
            s_dot, status = self._solve_qp(J, s_c, lo, hi)             # (70)
            self.s_d = self.s_d + dt * s_dot
            p_d, v_d = self.s_d[:3].copy(), s_dot[:3].copy()
        else:
            if base_ref is None:
                raise ValueError("cooperative planner: P-P mode needs the base's reference")
            p_d, v_d = np.asarray(base_ref[0], float), np.asarray(base_ref[1], float)
            v = np.asarray(v_ned_m_s if v_ned_m_s is not None else v_d, dtype=float)
            RR = R @ self.R_D_B
            pe_dot_clik = RR.T @ (ve_d - self.K_c @ (p_E - pe_d) - v + rot_term)   # (68)
            pe_dot = np.clip(pe_dot_clik, lo[3:], hi[3:])                          # (69)
            s_dot = np.concatenate([v_d, pe_dot])
            self.s_d = np.concatenate([p_d, self.s_d[3:] + dt * pe_dot])
        from firmware_profiles.delta_arm import ArmWorkspaceError, inverse_kinematics

        with contextlib.suppress(ArmWorkspaceError):  # else the last reachable joints (Table II's box is
            self.q_d = inverse_kinematics(self.arm, self.s_d[3:])  # inside the workspace)
        return PlanStep(p_d, v_d, self.s_d[3:].copy(), self.q_d.copy(), s_dot, lo, hi, status)
