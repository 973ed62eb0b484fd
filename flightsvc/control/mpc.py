"""``mpc`` and ``mpci``: the comparison paper's linear MPC (section "MPC") and MPC with integral action (the
paper's "future work": its conclusion asks for an MPC with integral action as a fifth controller).

Model: the 12-state hover linearization ``lqr`` uses (:func:`.model.hover_linear_model`, the paper's A with
its typo fixed), discretized by zero-order hold at the control period ``Ts = 1 / rate_hz`` (declared:
the runner runs the loop at it).  ``X = [x, xd, y, yd, z, zd, phi, phid, theta, thetad, psi, psid]``,
``U = [U1, U2, U3, U4]`` (thrust N, FLU roll / pitch / yaw torque N m), the same paper frames (ENU world,
FLU body, horizontal errors in the heading frame) as ``lqr``; torques go back to FRD.

Cost (paper, "MPC"; its symbols), over the prediction horizon ``Np = 12`` with ``Nc = 4`` free moves
(``U(k+i|k) = U(k+Nc-1|k)`` for ``i >= Nc``, MATLAB's move blocking):

    J(z_k) = sum_{i=1}^{Np} e_X(i)' Q e_X(i) + sum_{i=0}^{Np-1} e_U(i)' R_U e_U(i)
             + sum_{i=0}^{Nc-1} dU(i)' R_dU dU(i)     [terminal="dare": P_f in place of Q at i = Np]
    e_X(i) = X(k+i|k) - X_ref(k+i|k),  e_U(i) = U(k+i|k) - U_ref(k+i|k),  dU(i) = U(k+i|k) - U(k+i-1|k)
    z_k = [U(k|k); ...; U(k+Nc-1|k)],   0 <= U1 <= U1_max,   |U2..4| <= tau_max      (hard bounds)

The paper writes the state and input sums to ``h_c - 1`` (the control horizon) and says it predicts to the
prediction horizon; MATLAB's ``mpc``, which it used, sums the outputs over the prediction horizon ``p`` and
the rate only over the free moves: that is what is done here.  (MATLAB also squares its ``Weights``: the
paper prints ``e' Q e`` and we follow the print.)  ``X_ref`` comes from the reference preview
(``preview = PreviewRequest(step_s=Ts, count=Np + 1)``): position and velocity, and with ``acc_ff`` (the
default, as ``lqr``) the equilibrium angles ``theta = a_x / g``, ``phi = -a_y / g`` and
``U_ref = [m (g + a_z), 0, 0, 0]`` along it; without it the paper's hover ``U_ref = [m g, 0, 0, 0]`` and
zero angles.  Called without a preview (tests, the contract), the reference is extrapolated at constant
acceleration.

Bounds: the profile's limits (:class:`.model.NominalVehicle`: total thrust and the torques the rotors can
give, or the profile's ``max_torque_nm`` when smaller).  On ``quad_1p25kg`` that is the paper's 25 N but
1.56 / 1.56 / 0.2 N m instead of its 7 N m (which the rotors cannot give); on any profile whose limits are
looser than the paper's 25 N / 7 N m the paper's apply.

``mpci`` (offset-free MPC): the prediction model is augmented with the integrals of the position error on
x, y, z, as the paper's LQI does (``X_I' = -(X - X_ref)_{x,y,z}``, here the discrete form
``X_I(i+1) = X_I(i) - Ts (p(i) - p_ref(i))``), weighted by ``Q_I`` in the cost; the runtime integral is the
LQI's (world frame, clamped) with per-channel anti-windup (z held while the thrust saturates, x and y
while the roll or pitch torque does: the thrust saturates on a step in altitude, which must not stop the
horizontal integrals).  Chosen over a disturbance model +
observer because it is what the paper asks for ("adding integral action to the MPC"), it needs no observer
tuned against the pose noise, and the comparison with ``lqi`` is then of like with like: the same integral
states, the predictive law instead of the fixed gain.

Weights.  ``weights="paper"``: the paper's GA weights (its printed Q has a spurious zero row; its 12 diagonal
entries in order are kept, as for the LQI) and no terminal cost.  They do not fly our plant: see
:data:`RETUNED_MPC_R_FACTOR` for the measurement and the retune (``weights="retuned"``, the default).

Solver: the condensed QP (the 4 Nc = 16 moves, box bounds only; built once by :mod:`.mpc_qp`: the Hessian and
the map ``q = G w``; each step only the linear term ``q`` changes). ``solver="active_set"`` (default): an
exact primal active-set method on the bounds (``_kernels/qp.py``), warm-started from the previous step's
working set and fused with the parameter vector and the first move into one compiled call (``_kernels/mpc.py``
``mpc_step_box``); ``solver="osqp"``: OSQP (``update(q=)``, warm-started), the readable / oracle path, tested
equal. ``form="sparse"`` solves the same QP with OSQP in the sparse (states as variables) form, where ``q``,
``l`` and ``u`` change per step; the condensed form was chosen by measurement (docs/mpc.md:
``bench/mpc_step.py``). A solver failure, a status other than solved (OSQP; the active set at ``max_iter``),
or a solve over ``time_budget_us`` raises from ``step`` (the runner logs the fallback and holds position).
Internals: ``solver_status``, ``solver_iterations``, ``solve_us``, ``predicted_pos_ned_m`` (the Np + 1
predicted positions, NED; the runner logs them as the Foxglove path ``/prediction``), plus ``u_paper``,
``sat_thrust``, ``sat_torque`` (and ``integral_enu_m_s``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import scipy.linalg

from firmware_profiles.frames import GRAVITY_M_S2, enu_rows_to_ned, flu_to_frd, ned_rows_to_enu
from firmware_profiles.specs import Param, PluginInfo

from ._kernels.mpc import (
    MEM_HAVE_U_PREV,
    MEM_N,
    MEM_U_PREV,
    MEM_X_I,
    PACK_FIELDS,
    PAR_ACC_FF,
    PAR_DT,
    PAR_ILIM,
    PAR_INTEGRAL,
    PAR_MASS,
    PAR_MAX_ITER,
    PAR_N,
    PAR_NP,
    mpc_post,
    mpc_pre,
    mpc_step_box,
)
from ._kernels.qp import box_qp
from ._util import check_impl, f64c, jsonable
from .base import PreviewRequest, Reference, ReferencePreview, ThrustTorques, VehicleState
from .model import (
    PAPER_VEHICLE,
    NominalVehicle,
    hover_linear_model,
    nominal_vehicle,
    paper_state,
    wrap_pi,
)
from .mpc_qp import (
    IPOS,
    OsqpQp,
    augment_integral_discrete,
    build_condensed,
    condensed_osqp_matrices,
    first_move_gain,
    sparse_qp,
    zoh,
)

PAPER_MPC_Q_DIAG: tuple[float, ...] = (42.15, 200.0, 147.0, 115.0, 200.0, 22.0, 0.5, 8.1, 0.2, 5.125, 149.0,
                                       189.0)
"""The paper's MPC state weights Q (x, xd, y, yd, z, zd, phi, phid, theta, thetad, psi, psid).  The printed
matrix has a spurious all-zero 10th row and its last entries shifted right; its 12 non-zero entries in order
are the diagonal (the paper: "the MPC controller has twenty weights" = 12 + 4 + 4)."""
PAPER_MPC_RU_DIAG: tuple[float, ...] = (0.192, 0.09, 0.16, 4.25)
PAPER_MPC_RDU_DIAG: tuple[float, ...] = (0.1, 0.077, 0.2, 0.83)
PAPER_NP, PAPER_NC = 12, 4

RETUNED_MPC_R_FACTOR = (1.0, 1.0e5, 1.0e5, 1.0e3)
RETUNED_MPC_RDU_FACTOR = (100.0, 1.0e5, 1.0e5, 1.0e3)
"""Retuned weights (``weights="retuned"``, the default): the paper's Q; R_U x (1, 1e5, 1e5, 1e3) on (thrust,
roll, pitch, yaw torque), the factors ``lqr`` uses, R_dU x (100, 1e5, 1e5, 1e3); and the DARE terminal cost
(``terminal="dare"``).

Why.  (1) Our control period is 10 ms, so the paper's 12-step horizon spans 0.12 s, in which a torque barely
moves the position (four integrators): without a terminal cost the position error hardly enters the cost,
and the paper's weights leave the position loop marginal (unconstrained closed loop: largest |z| = 1.000,
a 0.3 m hover offset still 0.28 m after 10 s on the test plant of tests/test_controllers.py).  The paper's
MATLAB sample time is not given; at 100 Hz the field's fix is the terminal cost of the unconstrained
infinite-horizon problem (the DARE of the same Q, R_U; Rawlings & Mayne), which also makes the long-horizon
limit exact (tested against ``control.dlqr``).  (2) With the terminal cost the paper's torque weights put the
attitude modes at hundreds of rad/s: behind the profiles' 50 ms rotor lag the closed loop is unstable
(largest |z| 1.009, damping -0.02), the same finding as ``lqr``'s.  The factors above give damping >= 0.55
for every mode behind the lag (tests/test_mpc.py checks it); mpci's are :data:`RETUNED_MPCI_RU_FACTOR`.  The paper's Q weighs
velocity (200) above position (42): its position loop is slow (hover offset halves in ~2 s), kept as the
paper's.  (3) The thrust rate weight x100 (0.1 -> 10): the commanded thrust's RMS rate on an 8 s spiral
(memory link, seed 1) drops from 19.5 N/s to 3.8 N/s (lqr: 62, lqi: 41) at the same RMSE (0.025 m): the
estimate noise no longer reaches the thrust."""
RETUNED_MPC_TERMINAL = "dare"
PAPER_QI_DIAG: tuple[float, ...] = (500.0, 443.0, 0.002)
"""The paper's LQI integral weights (x, y, z): the paper has no MPC-I, so ``mpci:weights=paper`` takes them."""
RETUNED_QI_DIAG: tuple[float, ...] = (20000.0, 20000.0, 2000.0)
RETUNED_MPCI_RU_FACTOR = (1.0, 3.0e4, 3.0e4, 1.0e3)
RETUNED_MPCI_RDU_FACTOR = (100.0, 1.0e4, 1.0e4, 1.0e3)
"""mpci's retune: Q_I = (2e4, 2e4, 2e3) on x, y, z; R_U x (1, 3e4, 3e4, 1e3) (the factors ``lqi`` uses) and
R_dU x (100, 1e4, 1e4, 1e3); the DARE terminal cost.

Why.  With mpc's factors (1e5) and Q_I from 500 to 5e3, mpci flew the rose in the paper's wind no better
than lqi (memory-link lockstep, seed 1, 33 s: 0.064-0.077 m vs lqi 0.063 m): the paper's Q weighs velocity
above position, and the slow position loop lets the gusts (std ~1 N, ~0.1 s correlation) through.  A
linear analysis (the unconstrained first-move law, 100 Hz ZOH, 50 ms rotor lag, colored gust) trades
damping against rejection along one curve; these weights fly the rose in wind (15 s) at 0.058 m (lqi
0.067 m) with the smallest damping of any mode behind the lag 0.25 at 14 rad/s (lqi's retune: >= 0.35;
mpc's: 0.54).  The z integral is 10x lighter and the thrust rate weight 100x the paper's: with Q_I,z = 2e4
the thrust's RMS rate was 70 N/s (lqi 41) for a 0.005 m better RMSE; now 8 N/s.  Under a constant
0.5/0.5/0.3 m/s^2 push the offset goes to zero on all three axes."""

_VEH_KEYS = {"mass_kg", "inertia_diag_kg_m2", "max_total_thrust_n", "max_torque_nm"}
OK_STATUSES = ("solved",)
QP_SOLVERS = ("active_set", "osqp")


def _diag(values: Sequence[float], n: int, what: str, positive: bool = False) -> np.ndarray:
    v = np.asarray(values, dtype=float).ravel()
    if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < 0.0) or (positive and np.any(v <= 0.0)):
        raise ValueError(f"{what}: need {n} finite {'positive' if positive else 'non-negative'} diagonal "
                         f"entries, got {list(v)}")
    return np.diag(v)


class ReferenceMpc:
    """The law as the module doc writes it, in plain NumPy around OSQP (the one implementation)."""

    def __init__(self, *, vehicle: NominalVehicle, Q: np.ndarray, R_U: np.ndarray, R_dU: np.ndarray,
                 Q_I: np.ndarray | None, Np: int, Nc: int, Ts: float, terminal: str, acc_ff: bool,
                 integral_limit: float, form: str, eps: float, max_iter: int,
                 time_budget_us: float | None, impl: str = "compiled", direct: bool = True,
                 solver: str | None = None) -> None:
        import osqp  # imported here: only the MPCs need it

        self._osqp = osqp
        if solver is None:
            solver = "active_set" if form == "condensed" else "osqp"
        if solver not in QP_SOLVERS or (solver == "active_set" and form != "condensed"):
            raise ValueError(f"solver must be one of {', '.join(QP_SOLVERS)} (active_set: condensed form only), "
                             f"not {solver!r} with form={form!r}")
        self.solver_kind = solver
        self.vehicle = vehicle
        self.m_kg = vehicle.mass_kg
        self.Np, self.Nc, self.Ts = int(Np), int(Nc), float(Ts)
        self.integral = Q_I is not None
        self.acc_ff = bool(acc_ff)
        self.integral_limit = float(integral_limit)
        self.form = form
        self.eps, self.max_iter = float(eps), int(max_iter)
        self.time_budget_us = None if time_budget_us is None else float(time_budget_us)
        self.impl = check_impl("mpci" if self.integral else "mpc", impl)
        self.direct = bool(direct)
        A, B = hover_linear_model(vehicle.mass_kg, vehicle.inertia_diag_kg_m2)
        Ad, Bd = zoh(A, B, self.Ts)
        self.n_model = 12
        if self.integral:
            Ad, Bd, E = augment_integral_discrete(Ad, Bd, self.Ts)
            Qx = scipy.linalg.block_diag(Q, Q_I)
        else:
            E, Qx = None, Q
        self.Ad, self.Bd, self.E, self.Qx = Ad, Bd, E, Qx
        self.n = Ad.shape[0]
        self.R_U, self.R_dU = R_U, R_dU
        self.P_f = None
        if terminal == "dare":  # the infinite-horizon cost-to-go of the unconstrained law (rate weight aside)
            self.P_f = scipy.linalg.solve_discrete_are(Ad, Bd, Qx, R_U)
        self.qp = build_condensed(Ad, Bd, E, Qx, R_U, R_dU, self.Np, self.Nc, self.P_f)
        hover = np.array([vehicle.hover_thrust_n, 0.0, 0.0, 0.0])
        self.U_eq = hover  # the model's input origin: U = U_eq + u
        tau = np.asarray(vehicle.max_torque_nm, dtype=float)
        self.U_min = np.array([0.0, *(-tau)])
        self.U_max = np.array([vehicle.max_total_thrust_n, *tau])
        self.lb = np.tile(self.U_min - hover, self.Nc)
        self.ub = np.tile(self.U_max - hover, self.Nc)
        # the predicted positions (rows x, y, z of each stage): X_pos = Px X0 + Pu z + Pr r
        pos_rows = np.array([self.n * i + j for i in range(self.Np) for j in IPOS])
        self._Px, self._Pu, self._Pr = self.qp.Sx[pos_rows], self.qp.Su[pos_rows], self.qp.Sr[pos_rows]
        self._sat_tol = 1e-3 * np.maximum(1.0, np.abs(self.U_max))  # "at the bound" (OSQP's eps is 1e-4)
        nw, nz = self.qp.G.shape[1], 4 * self.Nc
        # every per-step vector is a view into one packed array (the compiled step's few-argument form)
        sizes = {"mem": MEM_N, "w": nw, "aux": 8, "q": nz, "lb": nz, "ub": nz, "z": nz, "rhs": nz, "U_eq": 4,
                 "U_min": 4, "U_max": 4, "sat_tol": 4, "U": 4, "tq": 3, "sat": 4, "par": PAR_N}
        self._lay = np.cumsum([0] + [sizes[k] for k in PACK_FIELDS]).astype(np.int64)
        self._ws = np.zeros(int(self._lay[-1]))
        v = {k: self._ws[self._lay[i]:self._lay[i + 1]] for i, k in enumerate(PACK_FIELDS)}
        for k in ("lb", "ub", "U_eq", "U_min", "U_max", "sat_tol"):
            v[k][:] = getattr(self, k if k in ("lb", "ub") else ("_sat_tol" if k == "sat_tol" else k))
        self.lb, self.ub, self.U_eq, self.U_min, self.U_max = v["lb"], v["ub"], v["U_eq"], v["U_min"], v["U_max"]
        self._sat_tol = v["sat_tol"]
        self._w, self._aux, self._q, self._z = v["w"], v["aux"], v["q"], v["z"]
        self._U_fused, self._tq_fused, self._satf, self._par = v["U"], v["tq"], v["sat"], v["par"]
        self._par[[PAR_MASS, PAR_NP, PAR_MAX_ITER, PAR_INTEGRAL, PAR_ACC_FF, PAR_ILIM]] = (
            self.m_kg, self.Np, self.max_iter, float(self.integral), float(self.acc_ff), self.integral_limit)
        self.name = "mpci" if self.integral else "mpc"
        self._H = np.ascontiguousarray(self.qp.H)
        self._GT = np.ascontiguousarray(self.qp.G.T)  # q = G w in the kernels, as sum_k w_k G[:, k]
        self._iw = np.zeros(2 * nz, dtype=np.int64)
        self._act, self._qp_idx = self._iw[:nz], self._iw[nz:]  # the working set (warm start), work
        self._qp_rhs, self._qp_L = v["rhs"], np.zeros((nz, nz))
        self._setup_solver()
        self.mem = v["mem"]
        """The law's state (``_kernels.mpc`` layout): the world-ENU integral X_I of (reference - position)
        (3), the last applied input minus U_eq (4), whether there is one (after a reset: U_ref(0) is used)."""
        self.X_I_enu_m_s = self.mem[MEM_X_I:MEM_X_I + 3]
        self.u_prev = self.mem[MEM_U_PREV:MEM_U_PREV + 4]
        self._U, self._tq, self._sat = np.zeros(4), np.zeros(3), np.zeros(4, dtype=bool)
        self._last: tuple[Any, ...] | None = None
        self._fused_last = False

    # -- the QP -----------------------------------------------------------------------------------
    def _setup_solver(self) -> None:
        self._z[:] = 0.0
        self._act[:] = 0
        if self.solver_kind == "active_set":
            self.solver = None
            return
        settings = dict(verbose=False, warm_starting=True, polishing=False, eps_abs=self.eps, eps_rel=self.eps,
                        max_iter=self.max_iter, check_termination=5, adaptive_rho=True,
                        adaptive_rho_interval=25)  # fixed, not OSQP's setup-time-based default: deterministic
        if self.time_budget_us is not None:
            settings["time_limit"] = self.time_budget_us * 1e-6
        if self.form == "condensed":
            self.solver = OsqpQp(self._osqp, *condensed_osqp_matrices(self.qp), self.lb, self.ub,
                                 self.direct, **settings)
            return
        # sparse: the states as variables (mpc_qp.sparse_qp)
        sq = sparse_qp(self.Ad, self.Bd, self.qp, self.lb, self.ub)
        self._eq_n, self._l, self._u = sq.n_eq, sq.lo, sq.hi
        self._qz_ur, self._qz_up = sq.qz_ur, sq.qz_up
        self.solver = OsqpQp(self._osqp, sq.P, np.zeros(sq.P.shape[0]), sq.A, self._l.copy(), self._u.copy(),
                             self.direct, **settings)

    def reset(self) -> None:
        self.mem[:] = 0.0
        self._last = None
        self._setup_solver()  # a fresh solver: no warm start or rho carried over (reset == new controller)

    @property
    def integral_enu_m_s(self) -> np.ndarray:
        return self.X_I_enu_m_s.copy()

    # -- one step ---------------------------------------------------------------------------------
    def preview_rows(self, reference: Reference, preview: ReferencePreview | None) -> tuple[np.ndarray, ...]:
        """(pos, vel, acc) NED (Np + 1, 3), yaw and yaw rate NED (Np + 1,) of the reference over the
        horizon: the preview's rows, or without one (or a short one) a constant-acceleration extrapolation
        of ``reference``."""
        N = self.Np + 1
        if preview is not None and len(preview) >= N:
            return (preview.pos_ned_m[:N], preview.vel_ned_m_s[:N], preview.acc_ned_m_s2[:N],
                    preview.yaw_rad[:N], preview.yaw_rate_rad_s[:N])
        t = (np.arange(N) * self.Ts)[:, None]
        p, v, a = (np.asarray(x, dtype=float) for x in (reference.pos_ned_m, reference.vel_ned_m_s,
                                                         reference.acc_ned_m_s2))
        yr = float(reference.yaw_rate_rad_s)
        return (p + v * t + 0.5 * a * t * t, v + a * t, np.ascontiguousarray(np.broadcast_to(a, (N, 3))),
                float(reference.yaw_rad) + yr * t[:, 0], np.full(N, yr))

    def linear_inputs(self, state: VehicleState, rows: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The QP's parameter vector ``w = [X0 (n); r (3 Np, mpci only); X_ref(1..Np) (n Np);
        U_ref(0..Np-1) - U_eq (4 Np); U_prev (4)]`` and ``aux = [dp_enu (3), cos psi, sin psi,
        p_ref(0)_enu (3)]``, in plain NumPy (the readable form of ``_kernels.mpc.mpc_linear_inputs``).
        Everything is relative to the reference's current point, horizontal parts in the heading frame
        (the world rotated by the vehicle's yaw psi), angles in the paper's frames; ``U_prev`` is
        ``U_ref(0)`` on the first step after a reset."""
        g, m, Np = GRAVITY_M_S2, self.m_kg, self.Np
        p_ned, v_ned, a_ned, yaw_ned, yaw_rate_ned = rows
        X = paper_state(state)  # ENU world, FLU body, ZYX Euler angles (model.py)
        p_enu, v_enu, a_enu = ned_rows_to_enu(p_ned), ned_rows_to_enu(v_ned), ned_rows_to_enu(a_ned)
        psi = X.yaw_rad
        c, s = math.cos(psi), math.sin(psi)
        Rh = np.array([[c, s], [-s, c]])  # world ENU -> heading frame (horizontal)
        dp_ref = p_enu - p_enu[0]
        ph, vh, ah = dp_ref[:, :2] @ Rh.T, v_enu[:, :2] @ Rh.T, a_enu[:, :2] @ Rh.T
        psi_r = 0.5 * math.pi - np.asarray(yaw_ned, dtype=float)  # paper yaw (ENU, counter-clockwise from east)
        psi_rel = np.concatenate([[0.0], np.cumsum([wrap_pi(d) for d in np.diff(psi_r)])])
        Xr = np.zeros((Np + 1, 12))  # X_ref(i)
        Xr[:, 0], Xr[:, 1], Xr[:, 2], Xr[:, 3] = ph[:, 0], vh[:, 0], ph[:, 1], vh[:, 1]
        Xr[:, 4], Xr[:, 5] = dp_ref[:, 2], v_enu[:, 2]
        Xr[:, 10], Xr[:, 11] = psi_rel, -np.asarray(yaw_rate_ned, dtype=float)
        Ur = np.zeros((Np + 1, 4))  # U_ref(i) - U_eq
        if self.acc_ff:
            Xr[:, 8], Xr[:, 6] = ah[:, 0] / g, -ah[:, 1] / g  # theta = a_x / g, phi = -a_y / g (hover model)
            Ur[:, 0] = m * a_enu[:, 2]
        dp = X.pos_enu_m - p_enu[0]
        x_h, y_h = Rh @ dp[:2]
        xd_h, yd_h = Rh @ X.vel_enu_m_s[:2]
        pr, qr, rr = X.rates_flu_rad_s
        X0 = np.array([x_h, xd_h, y_h, yd_h, dp[2], X.vel_enu_m_s[2], X.roll_rad, pr, X.pitch_rad, qr,
                       wrap_pi(psi - psi_r[0]), rr])
        if self.integral:
            X0 = np.concatenate([X0, Rh @ self.X_I_enu_m_s[:2], self.X_I_enu_m_s[2:]])
            Xr_stages = np.hstack([Xr[1:], np.zeros((Np, 3))])  # the integrals' reference is 0
            r = Xr[:Np][:, list(IPOS)].ravel()  # the reference positions the integrals see, stages 0..Np-1
        else:
            Xr_stages, r = Xr[1:], np.zeros(0)
        u_prev = self.u_prev if self.mem[MEM_HAVE_U_PREV] else Ur[0]
        w = np.concatenate([X0, r, Xr_stages.ravel(), Ur[:Np].ravel(), u_prev])
        aux = np.array([dp[0], dp[1], dp[2], c, s, *p_enu[0]])
        return w, aux

    def step(self, state: VehicleState, reference: Reference, dt_s: float,
             preview: ReferencePreview | None = None) -> ThrustTorques:
        rows = self.preview_rows(reference, preview)
        w, aux, q = self._w, self._aux, self._q
        if self.impl == "compiled" and self.solver_kind == "active_set":
            return self._step_fused(state, rows, float(dt_s))
        if self.impl == "compiled":
            try:
                ok = mpc_pre(state.pos_ned_m, state.vel_ned_m_s, state.q_frd2ned, state.rates_frd_rad_s, *rows,
                             self.mem, self.integral, self.acc_ff, self.m_kg, self.Np, self._GT, w, aux, q)
            except TypeError:  # not C-contiguous float64 (lists, views): converted, nothing was updated
                ok = mpc_pre(f64c(state.pos_ned_m), f64c(state.vel_ned_m_s), f64c(state.q_frd2ned),
                             f64c(state.rates_frd_rad_s), *(f64c(x) for x in rows), self.mem, self.integral,
                             self.acc_ff, self.m_kg, self.Np, self._GT, w, aux, q)
        else:
            w[:], aux[:] = self.linear_inputs(state, rows)
            ok = bool(np.isfinite(w).all())
            if ok:
                self.u_prev[:] = w[-4:]
                self.mem[MEM_HAVE_U_PREV] = 1.0
                q[:] = self.qp.G @ w
        if not ok:
            # a broken estimate or reference: a non-finite command (the runner falls back), solver untouched
            self._last = ("skipped: non-finite input", 0, 0.0, False)
            return ThrustTorques(math.nan, np.full(3, math.nan))
        t0 = time.perf_counter()
        if self.solver_kind == "active_set":
            iters = box_qp(self._H, q, self.lb, self.ub, self._z, self._act, self._qp_idx, self._qp_rhs,
                           self._qp_L, self.max_iter)
            z, status = self._z, "solved" if iters >= 0 else "active set: iteration limit"
        elif self.form == "condensed":
            z, status, iters = self.solver.solve_q(q)
        else:
            z, status, iters = self._solve_sparse(w)
        solve_us = (time.perf_counter() - t0) * 1e6
        if status not in OK_STATUSES:
            self._fail(status, iters)
        if self.time_budget_us is not None and solve_us > self.time_budget_us:
            raise RuntimeError(f"{self.name}: solve took {solve_us:.0f} us, over the time budget "
                               f"{self.time_budget_us:.0f} us")
        self._z[:] = z
        U, sat, tq = self._U, self._sat, self._tq
        if self.impl == "compiled":
            mpc_post(self._z, self.mem, self.U_eq, self.U_min, self.U_max, self._sat_tol, aux, float(dt_s),
                     self.integral, self.integral_limit, U, tq, sat)
        else:
            U[:] = np.minimum(np.maximum(self.U_eq + z[:4], self.U_min), self.U_max)  # OSQP meets them to eps
            sat[:] = (self.U_min + self._sat_tol >= U) | (self.U_max - self._sat_tol <= U)
            self.u_prev[:] = U - self.U_eq
            # integral of (reference - position), world frame; anti-windup per channel: z held while the
            # thrust saturates, x and y while the roll or pitch torque does
            if self.integral and math.isfinite(float(dt_s)) and float(dt_s) > 0.0:
                lim = self.integral_limit
                new = np.clip(self.X_I_enu_m_s - aux[:3] * float(dt_s), -lim, lim)
                hold = np.array([sat[1] or sat[2], sat[1] or sat[2], sat[0]])
                self.X_I_enu_m_s[:] = np.where(hold, self.X_I_enu_m_s, new)
            tq[:] = flu_to_frd(U[1:4].copy())
        self._last = (status, iters, solve_us, True)
        self._fused_last = False
        return ThrustTorques(float(U[0]), tq.copy())

    def _fail(self, status: str, iters: int) -> None:
        if self.solver is not None:
            self.solver.reset_warm_start()
        self._z[:] = 0.0
        self._act[:] = 0
        raise RuntimeError(f"{self.name}: {'OSQP ' if self.solver is not None else ''}{status} after "
                           f"{iters} iterations")

    def _step_fused(self, state: VehicleState, rows: tuple[np.ndarray, ...], dt_s: float) -> ThrustTorques:
        """The compiled step: parameter vector, box QP (active set, warm-started) and first move in one call
        (``_kernels.mpc.mpc_step_box``); ``solve_us`` is that whole call."""
        self._par[PAR_DT] = dt_s
        args = (self._ws, self._lay, self._iw, self._GT, self._H, self._qp_L)
        t0 = time.perf_counter()
        try:
            it = mpc_step_box(state.pos_ned_m, state.vel_ned_m_s, state.q_frd2ned, state.rates_frd_rad_s, *rows,
                              *args)
        except TypeError:  # not float64 arrays (lists, ints): converted, nothing was updated
            it = mpc_step_box(f64c(state.pos_ned_m), f64c(state.vel_ned_m_s), f64c(state.q_frd2ned),
                              f64c(state.rates_frd_rad_s), *(f64c(x) for x in rows), *args)
        solve_us = (time.perf_counter() - t0) * 1e6
        if it == -2:
            self._last = ("skipped: non-finite input", 0, 0.0, False)
            return ThrustTorques(math.nan, np.full(3, math.nan))
        if it < 0:
            self._fail("active set: iteration limit", self.max_iter)
        if self.time_budget_us is not None and solve_us > self.time_budget_us:
            raise RuntimeError(f"{self.name}: solve took {solve_us:.0f} us, over the time budget "
                               f"{self.time_budget_us:.0f} us")
        self._last = ("solved", it, solve_us, True)
        self._fused_last = True
        return ThrustTorques(float(self._U_fused[0]), self._tq_fused.copy())

    def _solve_sparse(self, w: np.ndarray) -> tuple[np.ndarray, str, int]:
        n, Np, neq = self.n, self.Np, self._eq_n
        o_r = n
        o_x = n + (3 * Np if self.integral else 0)
        o_u = o_x + n * Np
        X0, Xr, Ur, up = w[:n], w[o_x:o_u], w[o_u:o_u + 4 * Np], w[o_u + 4 * Np:]
        q = np.concatenate([-(self.qp.Qbar @ Xr), self._qz_ur @ Ur + self._qz_up @ up])
        eq = (w[o_r:o_x].reshape(Np, 3) @ self.E.T).ravel() if self.integral else np.zeros(neq)
        eq[:n] += self.Ad @ X0
        self._l[:neq] = eq
        self._u[:neq] = eq
        x, status, iters = self.solver.solve_qlu(q, self._l, self._u)
        return x[neq:], status, iters

    def predicted_pos_ned_m(self) -> np.ndarray | None:
        """The last step's predicted positions X(k+i|k), i = 0..Np, NED (Np + 1, 3); None before a solve."""
        if self._last is None or not self._last[3]:
            return None
        z, w, aux = self._z, self._w, self._aux
        n, Np = self.n, self.Np
        X0 = w[:n]
        pos = self._Px @ X0 + self._Pu @ z
        if self.integral:
            pos = pos + self._Pr @ w[n:n + 3 * Np]
        pos = np.vstack([[X0[0], X0[2], X0[4]], pos.reshape(Np, 3)])
        c, s = aux[3], aux[4]
        world = np.empty_like(pos)
        world[:, 0] = c * pos[:, 0] - s * pos[:, 1]  # heading frame -> ENU
        world[:, 1] = s * pos[:, 0] + c * pos[:, 1]
        world[:, 2] = pos[:, 2]
        return enu_rows_to_ned(world + aux[5:8])

    @property
    def solver_n(self) -> int:
        return 4 * self.Nc + (self.n * self.Np if self.form == "sparse" else 0)

    def internals(self) -> Mapping[str, Any]:
        """Built when asked (the runner logs it after the setpoint is out), not in the step."""
        if self._last is None:
            return {}
        status, iters, solve_us, solved = self._last
        pred = self.predicted_pos_ned_m()
        fused = self._fused_last
        U = (self._U_fused if fused else self._U) if solved else np.full(4, math.nan)
        sat = ((self._satf > 0.5) if fused else self._sat) if solved else np.zeros(4, dtype=bool)
        d: dict[str, Any] = {"solver_status": status, "solver_iterations": int(iters), "solve_us": float(solve_us),
                             "predicted_pos_ned_m": [] if pred is None else pred.tolist(),
                             "u_paper": U.tolist(), "sat_thrust": bool(sat[0]),
                             "sat_torque": [bool(b) for b in sat[1:]]}
        if self.integral:
            d["integral_enu_m_s"] = self.X_I_enu_m_s.tolist()
        return jsonable(d)


WEIGHT_SETS = ("retuned", "paper")


class _MpcBase:
    name = ""
    command_kind = ThrustTorques.kind
    _integral = False

    def __init__(self, profile: Any = None, *, weights: str = "retuned", q_diag: Sequence[float] | None = None,
                 ru_diag: Sequence[float] | None = None, rdu_diag: Sequence[float] | None = None,
                 qi_diag: Sequence[float] | None = None, np_steps: int = PAPER_NP, nc_steps: int = PAPER_NC,
                 rate_hz: float = 100.0, terminal: str | None = None, acc_ff: bool = True,
                 integral_limit: float = 5.0, scale_to_vehicle: bool = True, form: str = "condensed",
                 eps: float = 1e-4, max_iter: int = 200, time_budget_us: float | None = None,
                 impl: str = "compiled", osqp_api: str = "direct", solver: str | None = None,
                 **vehicle: Any) -> None:
        bad = set(vehicle) - _VEH_KEYS
        if bad:
            raise ValueError(f"{self.name}: unknown parameter(s) {sorted(bad)}")
        if weights not in WEIGHT_SETS:
            raise ValueError(f"{self.name}: unknown weight set {weights!r} (known: {', '.join(WEIGHT_SETS)})")
        if osqp_api not in ("direct", "public"):
            raise ValueError(f"{self.name}: osqp_api must be direct or public, not {osqp_api!r}")
        if form not in ("condensed", "sparse"):
            raise ValueError(f"{self.name}: form must be condensed or sparse, not {form!r}")
        if solver is None:
            solver = "active_set" if form == "condensed" else "osqp"
        if solver not in QP_SOLVERS or (solver == "active_set" and form != "condensed"):
            raise ValueError(f"{self.name}: solver must be one of {', '.join(QP_SOLVERS)} (active_set with "
                             f"form=condensed only), not {solver!r} with form={form!r}")
        if not (int(np_steps) == np_steps and int(nc_steps) == nc_steps and 1 <= nc_steps <= np_steps):
            raise ValueError(f"{self.name}: need 1 <= nc_steps <= np_steps, got {nc_steps}, {np_steps}")
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"{self.name}: rate_hz must be > 0, got {rate_hz}")
        self.weight_set = weights
        paper = weights == "paper"
        fu = fdu = (1.0,) * 4
        if not paper:
            fu, fdu = ((RETUNED_MPCI_RU_FACTOR, RETUNED_MPCI_RDU_FACTOR) if self._integral
                       else (RETUNED_MPC_R_FACTOR, RETUNED_MPC_RDU_FACTOR))
        ru0 = tuple(r * f for r, f in zip(PAPER_MPC_RU_DIAG, fu, strict=True))
        rdu0 = tuple(r * f for r, f in zip(PAPER_MPC_RDU_DIAG, fdu, strict=True))
        qi0 = PAPER_QI_DIAG if paper else RETUNED_QI_DIAG
        if terminal is None:
            terminal = "none" if paper else RETUNED_MPC_TERMINAL
        if terminal not in ("none", "dare"):
            raise ValueError(f"{self.name}: terminal must be none or dare, not {terminal!r}")
        if any(x is not None for x in (q_diag, ru_diag, rdu_diag, qi_diag)):
            self.weight_set += "+overrides"
        self.vehicle: NominalVehicle = nominal_vehicle(profile, **vehicle)
        self.Q = _diag(PAPER_MPC_Q_DIAG if q_diag is None else q_diag, 12, f"{self.name} q_diag")
        self.Q_I = _diag(qi0 if qi_diag is None else qi_diag, 3, f"{self.name} qi_diag") if self._integral \
            else None
        self.R_U_paper_vehicle = _diag(ru0 if ru_diag is None else ru_diag, 4, f"{self.name} ru_diag", True)
        self.R_dU_paper_vehicle = _diag(rdu0 if rdu_diag is None else rdu_diag, 4, f"{self.name} rdu_diag")
        self.scale_to_vehicle = bool(scale_to_vehicle)
        s = np.ones(4)
        if self.scale_to_vehicle:  # same closed loop in accelerations on another vehicle (as lqr)
            ref = PAPER_VEHICLE
            s[0] = (ref.mass_kg / self.vehicle.mass_kg) ** 2
            for i in range(3):
                s[i + 1] = (ref.inertia_diag_kg_m2[i] / self.vehicle.inertia_diag_kg_m2[i]) ** 2
        self.R_U = self.R_U_paper_vehicle * s
        self.R_dU = self.R_dU_paper_vehicle * s
        self.Np, self.Nc = int(np_steps), int(nc_steps)
        self.rate_hz = float(rate_hz)
        self.preview = PreviewRequest(step_s=1.0 / self.rate_hz, count=self.Np + 1)
        self.terminal, self.acc_ff, self.form = terminal, bool(acc_ff), form
        self.integral_limit = float(integral_limit)
        self.eps, self.max_iter = float(eps), int(max_iter)
        self.time_budget_us = None if time_budget_us is None else float(time_budget_us)
        self.law = ReferenceMpc(vehicle=self.vehicle, Q=self.Q, R_U=self.R_U, R_dU=self.R_dU, Q_I=self.Q_I,
                                Np=self.Np, Nc=self.Nc, Ts=1.0 / self.rate_hz, terminal=terminal,
                                acc_ff=self.acc_ff, integral_limit=self.integral_limit, form=form,
                                eps=self.eps, max_iter=self.max_iter, time_budget_us=self.time_budget_us,
                                impl=impl, direct=osqp_api == "direct", solver=solver)
        self.impl, self.osqp_api, self.solver = impl, osqp_api, solver

    @property
    def integral_enu_m_s(self) -> np.ndarray:
        return self.law.integral_enu_m_s

    def first_move_gain(self) -> np.ndarray:
        """The unconstrained law's first move ``U_0 - U_eq = -K w`` (module doc's ``w``)."""
        return first_move_gain(self.law.qp)

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.law.reset()

    def step(self, state: VehicleState, reference: Reference, dt_s: float,
             preview: ReferencePreview | None = None) -> ThrustTorques:
        return self.law.step(state, reference, dt_s, preview)

    def internals(self) -> Mapping[str, Any]:
        return self.law.internals()

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "weight_set": self.weight_set, "np_steps": self.Np,
                "nc_steps": self.Nc, "rate_hz": self.rate_hz, "terminal": self.terminal, "form": self.form,
                "q_diag": [float(x) for x in np.diag(self.Q)],
                "qi_diag": None if self.Q_I is None else [float(x) for x in np.diag(self.Q_I)],
                "ru_diag": [float(x) for x in np.diag(self.R_U)],
                "rdu_diag": [float(x) for x in np.diag(self.R_dU)],
                "scale_to_vehicle": self.scale_to_vehicle, "acc_ff": self.acc_ff,
                "integral_limit": self.integral_limit if self._integral else None, "eps": self.eps,
                "max_iter": self.max_iter, "time_budget_us": self.time_budget_us, "impl": self.impl,
                "osqp_api": self.osqp_api, "solver": self.solver,
                "input_bounds": {"thrust_n": [float(self.law.U_min[0]), float(self.law.U_max[0])],
                                 "torque_nm": [float(x) for x in self.law.U_max[1:]]},
                "vehicle": dataclasses.asdict(self.vehicle)}


class Mpc(_MpcBase):
    """The paper's linear MPC (module doc)."""

    name = "mpc"
    _integral = False


class Mpci(_MpcBase):
    """Linear MPC with integral states on x, y, z (module doc)."""

    name = "mpci"
    _integral = True


def _params(name: str) -> tuple[Param, ...]:
    out = [
        Param("weights", str, "retuned", "", "weight set", choices=WEIGHT_SETS),
        Param("q_diag", tuple, None, "", "Q diagonal override (12 numbers a/b/...)", optional=True),
        Param("ru_diag", tuple, None, "", "R_U diagonal override (4 numbers)", optional=True),
        Param("rdu_diag", tuple, None, "", "R_dU diagonal override (4 numbers)", optional=True),
    ]
    if name == "mpci":
        out.append(Param("qi_diag", tuple, None, "", "Q_I (integral) diagonal override (3 numbers)",
                         optional=True))
    out += [
        Param("np_steps", int, PAPER_NP, "", "prediction horizon, steps", low=1, low_inclusive=True),
        Param("nc_steps", int, PAPER_NC, "", "control horizon (free moves), steps", low=1,
              low_inclusive=True),
        Param("rate_hz", float, 100.0, "Hz", "control rate = the model's discretization rate", low=0.0),
        Param("terminal", str, None, "", "terminal cost: none or dare (default: dare retuned, none paper)",
              optional=True, choices=("none", "dare")),
        Param("acc_ff", bool, True, "", "reference acceleration along the horizon (equilibrium angles, thrust)"),
        Param("integral_limit", float, 5.0, "m s", "integrator clamp (mpci)", low=0.0, low_inclusive=True),
        Param("scale_to_vehicle", bool, True, "", "rescale R_U, R_dU from the paper's vehicle to the profile's"),
        Param("form", str, "condensed", "", "QP form (sparse: OSQP only)", choices=("condensed", "sparse")),
        Param("solver", str, None, "", "QP solver: active_set (compiled, exact; default for the condensed form) "
              "or osqp (the oracle; default for sparse)", optional=True, choices=QP_SOLVERS),
        Param("eps", float, 1e-4, "", "OSQP eps_abs = eps_rel", low=0.0),
        Param("max_iter", int, 200, "", "QP iteration limit (reached: the step raises)", low=1,
              low_inclusive=True),
        Param("time_budget_us", float, None, "us", "solve time budget (over: the step raises); none = off",
              optional=True, low=0.0),
        Param("impl", str, "compiled", "", "compiled parameter kernel or the readable NumPy form (reference)",
              choices=("compiled", "reference")),
        Param("osqp_api", str, "direct", "", "OSQP calls: the extension's solver object directly or the "
              "public wrapper (same solution)", choices=("direct", "public")),
    ]
    return tuple(out)


PLUGINS = (
    PluginInfo("controller", "mpc", Mpc, _params("mpc"),
               "linear MPC (comparison paper; compiled active set or OSQP, Np 12, Nc 4), thrust + torques"),
    PluginInfo("controller", "mpci", Mpci, _params("mpci"),
               "linear MPC with integral action on x, y, z (offset-free; active set or OSQP), thrust + torques"),
)
