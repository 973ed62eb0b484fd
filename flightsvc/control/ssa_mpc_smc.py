"""SSA-MPC-SMC (the seed "Quadcopter trajectory tracking control based on SSA-MPC-SMC"): an outer MPC on the
kinematic model gives the velocity reference, solved each step by a population optimizer (the sparrow search
algorithm; GA and PSO as the seed's comparisons; OSQP's exact QP beyond the seed), over the sliding-mode
dynamics loop of :mod:`flightsvc.control.smc` -> thrust + torques.

Outer loop (the seed's MPC).  eta = (X, delta) = (x, y, z, phi, theta, psi), vartheta = (v, omega) (velocity
and body rates); the kinematics delta_dot = R(delta) omega (the seed's R, :func:`smc.euler_rate_matrix`, the
same matrix in NED/FRD) and X_dot = v.  Linearized at the current eta_0 and the last reference vartheta(k-1)
(Taylor, higher orders dropped), in deviations from eta_0 and sampled at Ts::

    eta(k+1) = A eta(k) + B vartheta(k),    A = I + Ts d(J(eta) vartheta_0)/d eta,  B = Ts J(eta_0)
    xi = [eta; vartheta(k-1)],  xi(k+1) = [[A, B], [0, I]] xi(k) + [[B], [I]] Delta vartheta(k),  O = [I 0] xi

    J(Delta U) = sum_{i=1}^{Np} ||eta(k+i) - eta_d(k+i)||_Q^2 + sum_{i=0}^{Nc-1} ||Delta vartheta(k+i)||_R^2

subject to Delta U_min <= Delta vartheta <= Delta U_max, U_min <= vartheta(k-1) + sum Delta vartheta <= U_max
(k = t .. t+Nc-1) and output bounds on the tilt |phi|, |theta| <= max_tilt over the horizon.  Np = Nc = 5
(the seed's).  The first increment gives the reference vartheta_d(t) = vartheta_d(t-1) + Delta vartheta*.

Where we depart from the seed, and why (measured in docs/ssa_mpc_smc.md):

* The velocity is the world-frame one (X_dot = v, the seed's T v with v re-expressed in the world).  With the
  seed's body velocity the Jacobian's d(T v)/d delta term lets the MPC steer the position by rotating the body
  (a quadcopter's velocity does not turn with its body), and every tuning we tried diverged.
* eta_d: the trajectory's position and yaw at t + i Ts (the reference preview), and the tilt the
  translational sliding-mode law asked for at the previous tick (the seed's eta_d has no tilt; a quadcopter
  tilts to move, so its tilt reference is the force direction).
* The seed's R sum starts at i = 1: read as the usual i = 0 .. Nc-1 (an unweighted first increment would let
  the applied move jump to its bound each step).
* Ts: the seed samples the MPC at 0.01 s, so Np = 5 sees 50 ms, shorter than the inner loops' own time
  constants; with that horizon every Q/R gives a lightly damped loop (hover double integrator: zeta <= 0.22
  at the bandwidths the inner loop can follow).  We keep Np = Nc = 5 and predict at ``pred_step_s`` = 0.2 s
  (a 1 s horizon), re-solve every control tick (0.01 s) and apply the first increment spread over the tick:
  vartheta_d += (dt / Ts) Delta vartheta*.  ``pred_step_s=0.01`` is the seed's literal sampling.
* The population optimizers search the box of Delta U (30 numbers) and see the U and output bounds as an
  exterior quadratic penalty (``w_pen`` times the squared excess); ``qp`` solves the same cost as the QP the
  seed writes (``Delta U' H Delta U + G' Delta U``, H and G from Psi and Theta) with every bound hard (OSQP).

Inner loop (the seed's SMC).  Translation, on the velocity error e_v = v - v_d (world): the seed writes
s = e_v_dot + 2 Lambda e_v + Lambda^2 int e_v, whose input appears only in its derivative (the force sets
v_dot); we slide on its integral, sigma = e_v + 2 Lambda int e_v + Lambda^2 int int e_v (sigma_dot is the
seed's s, so sigma = 0 gives s = 0 too; relative degree one in the force)::

    a_cmd = a_d - 2 Lambda_v e_v - Lambda_v^2 int e_v - k_v sat(sigma_v / phi_v)   -> thrust, tilt (smc)

Rotation: the :mod:`smc` attitude surface on e = delta - delta_d (delta_d: the tilt of a_cmd and the
reference yaw), its rate error against the MPC's omega_d (the seed's omega_e) and the MPC's omega_d_dot as
feed-forward: omega_dot_cmd = omega_d_dot + R^-1 (-2 Lambda_a e_dot - Lambda_a^2 e - k_a sat(s_a / phi_a)),
M = J omega_dot_cmd + omega x J omega.  (Sliding on the rate error alone, the seed's literal reading, left the
attitude to the MPC's slow rotational rows and limit-cycled in our runs.)

Q, R, Lambda, k_sw, phi' are not in the seed: chosen and derived in ``docs/ssa_mpc_smc.md`` (MPC bandwidths
from the hover closed form, the inner loops faster than the outer ones, k_sw above the disturbance, phi' =
k_sw / (2 Lambda); the attitude layer phi_a = 4.5 rad/s from the chattering measured in flight).

This module is the readable reference (``impl="reference"``: the optimizers of :mod:`flightsvc.optimize`
with the NumPy :func:`horizon_cost`); ``impl="compiled"`` (default) runs the same optimizer loops and
horizon cost as numba kernels (``_kernels/ssa_mpc.py``) on the same random draws, tested equal.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_profiles.frames import R_frd2ned, quat_to_euler, wrap_pi
from firmware_profiles.specs import Param, PluginInfo
from flightsvc.optimize import ga as ga_mod
from flightsvc.optimize import minimize
from flightsvc.optimize import pso as pso_mod
from flightsvc.optimize import ssa as ssa_mod

from ._util import jsonable
from .base import PreviewRequest, Reference, ReferencePreview, ThrustTorques, VehicleState
from .model import nominal_vehicle
from .smc import NAN_COMMAND, SlidingSurface, cross3, euler_rate_matrix, finite_inputs, thrust_and_tilt

NX = 6  # eta and vartheta sizes
BIG = 1e9  # "no bound" (finite: the penalty and OSQP both take it)


def kinematic_jacobian(eta: np.ndarray) -> np.ndarray:
    """J(eta) = blockdiag(I, R(delta)): eta_dot = J(eta) vartheta, the velocity in the world frame (the seed's
    T v with v re-expressed in the world; see the module docstring)."""
    Jm = np.zeros((NX, NX))
    Jm[:3, :3] = np.eye(3)
    Jm[3:, 3:] = euler_rate_matrix(eta[3], eta[4])
    return Jm


def linearize(eta0: np.ndarray, theta0: np.ndarray, ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the sampled linearization at (eta_0, vartheta_0): A = I + Ts d(J vartheta_0)/d eta
    (central differences over the three angles; the position does not enter J), B = Ts J(eta_0)."""
    A = np.eye(NX)
    h = 1e-6
    for j in range(3, 6):
        ep, em = eta0.copy(), eta0.copy()
        ep[j] += h
        em[j] -= h
        A[:, j] += ts_s * (kinematic_jacobian(ep) @ theta0 - kinematic_jacobian(em) @ theta0) / (2.0 * h)
    return A, ts_s * kinematic_jacobian(eta0)


@dataclass
class MpcProblem:
    """One step's MPC in deviations from eta_0: everything :func:`horizon_cost` and the QP need."""

    A: np.ndarray            # (6, 6)
    B: np.ndarray            # (6, 6)
    theta_prev: np.ndarray   # (6,) vartheta(k-1)
    ref: np.ndarray          # (Np, 6) eta_d(k+i) - eta_0, i = 1 .. Np (yaw wrapped)
    q: np.ndarray            # (6,) diag Q
    r: np.ndarray            # (6,) diag R
    u_lo: np.ndarray         # (6,) U_min
    u_hi: np.ndarray
    du_lo: np.ndarray        # (6,) Delta U_min per prediction step
    du_hi: np.ndarray
    y_lo: np.ndarray         # (6,) output bounds in deviations (eta bound - eta_0)
    y_hi: np.ndarray
    n_c: int
    w_pen: float

    @property
    def n_p(self) -> int:
        return int(self.ref.shape[0])

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """The decision box (Nc * 6,) of Delta U."""
        return np.tile(self.du_lo, self.n_c), np.tile(self.du_hi, self.n_c)


def horizon_cost(X: np.ndarray, p: MpcProblem) -> np.ndarray:
    """J for every row of X (P, Nc * 6) -- the whole population at once -- by rolling the model over the
    horizon, plus ``w_pen`` times the squared excess over the U and output bounds."""
    P = X.shape[0]
    dU = X.reshape(P, p.n_c, NX)
    theta = np.broadcast_to(p.theta_prev, (P, NX)).copy()
    eta = np.zeros((P, NX))
    cost = np.sum(p.r * dU ** 2, axis=(1, 2))
    for i in range(p.n_p):
        if i < p.n_c:
            theta = theta + dU[:, i]
            cost += p.w_pen * np.sum(np.maximum(theta - p.u_hi, 0.0) ** 2 + np.maximum(p.u_lo - theta, 0.0) ** 2,
                                     axis=1)
        eta = eta @ p.A.T + theta @ p.B.T
        cost += np.sum(p.q * (eta - p.ref[i]) ** 2, axis=1)
        cost += p.w_pen * np.sum(np.maximum(eta - p.y_hi, 0.0) ** 2 + np.maximum(p.y_lo - eta, 0.0) ** 2, axis=1)
    return cost


def prediction_matrices(p: MpcProblem) -> tuple[np.ndarray, np.ndarray]:
    """(y_free (Np * 6,), Theta (Np * 6, Nc * 6)): Y = y_free + Theta Delta U (the seed's Psi xi + Theta
    Delta U), built from the same rollout as :func:`horizon_cost`."""
    n_p, n_c = p.n_p, p.n_c
    y_free = np.zeros((n_p, NX))
    eta, theta = np.zeros(NX), p.theta_prev.copy()
    for i in range(n_p):
        eta = p.A @ eta + p.B @ theta
        y_free[i] = eta
    Theta = np.zeros((n_p * NX, n_c * NX))
    powers = [np.eye(NX)]
    for _ in range(n_p):
        powers.append(p.A @ powers[-1])
    for i in range(n_p):  # eta(k+i+1) = sum_{m<=i} A^{i-m} B vartheta(k+m), vartheta(k+m) = sum Delta_j, j<=m
        for j in range(min(i + 1, n_c)):
            blk = sum(powers[i - m] @ p.B for m in range(j, i + 1))
            Theta[i * NX:(i + 1) * NX, j * NX:(j + 1) * NX] = blk
    return y_free.reshape(-1), Theta


def quadratic_form(p: MpcProblem) -> tuple[np.ndarray, np.ndarray, float]:
    """(H, G, c) with J = Delta U' H Delta U + G' Delta U + c (no penalty: the bounds inactive)."""
    y_free, Theta = prediction_matrices(p)
    Qd = np.tile(p.q, p.n_p)
    e0 = y_free - p.ref.reshape(-1)
    H = Theta.T @ (Qd[:, None] * Theta) + np.diag(np.tile(p.r, p.n_c))
    G = 2.0 * Theta.T @ (Qd * e0)
    return H, G, float(e0 @ (Qd * e0))


def dense_csc(M: np.ndarray, upper: bool = False) -> Any:
    """M as a CSC matrix that stores every entry (or every upper-triangular one), zeros included, so the
    sparsity pattern never changes and OSQP's ``update`` can take new values."""
    import scipy.sparse as sp

    n_r, n_col = M.shape
    rows, ptr, data = [], [0], []
    for j in range(n_col):
        r = np.arange(min(j + 1, n_r)) if upper else np.arange(n_r)
        rows.append(r)
        data.append(M[r, j])
        ptr.append(ptr[-1] + r.size)
    return sp.csc_matrix((np.concatenate(data), np.concatenate(rows), np.array(ptr)), shape=M.shape)


def rollout(p: MpcProblem, du: np.ndarray) -> np.ndarray:
    """eta(k+i) - eta_0, i = 1 .. Np (Np, 6), under the increments du (Nc * 6,)."""
    theta, eta = p.theta_prev.copy(), np.zeros(NX)
    out = np.zeros((p.n_p, NX))
    for i in range(p.n_p):
        if i < p.n_c:
            theta = theta + du[i * NX:(i + 1) * NX]
        eta = p.A @ eta + p.B @ theta
        out[i] = eta
    return out


class QpSolver:
    """The MPC as the seed's QP with hard bounds, solved by OSQP (set up once, matrices updated per step)."""

    def __init__(self, n_p: int, n_c: int, compiled: bool = False) -> None:
        self.n_p, self.n_c = n_p, n_c
        self.compiled = compiled  # the matrices from the kernel ``qp_data`` (tested equal to the build below)
        self._osqp: Any = None
        self._shape: tuple[int, int] | None = None

    def constraint_matrix(self, p: MpcProblem, Theta: np.ndarray) -> np.ndarray:
        nu = p.n_c * NX
        S = np.kron(np.tril(np.ones((p.n_c, p.n_c))), np.eye(NX))    # vartheta(k+l) - vartheta(k-1)
        return np.vstack((np.eye(nu), S, Theta))

    def data(self, p: MpcProblem) -> tuple[Any, Any, np.ndarray, np.ndarray, np.ndarray]:
        """(P upper CSC, A CSC, G, l, u): OSQP's form of the QP."""
        if self.compiled:
            import scipy.sparse as sp

            P_data, A_data, G, lo, hi = self._compiled_data(p)
            nu = p.n_c * NX
            Pz, Az = dense_csc(np.zeros((nu, nu)), upper=True), dense_csc(np.zeros((lo.shape[0], nu)))
            return (sp.csc_matrix((P_data, Pz.indices, Pz.indptr), shape=Pz.shape),
                    sp.csc_matrix((A_data, Az.indices, Az.indptr), shape=Az.shape), G, lo, hi)
        y_free, Theta = prediction_matrices(p)
        H, G, _ = quadratic_form(p)
        Am = self.constraint_matrix(p, Theta)
        lo = np.concatenate((np.tile(p.du_lo, p.n_c), np.tile(p.u_lo - p.theta_prev, p.n_c),
                             np.tile(p.y_lo, p.n_p) - y_free))
        hi = np.concatenate((np.tile(p.du_hi, p.n_c), np.tile(p.u_hi - p.theta_prev, p.n_c),
                             np.tile(p.y_hi, p.n_p) - y_free))
        return dense_csc(np.triu(2.0 * H), upper=True), dense_csc(Am), G, lo, hi

    @staticmethod
    def _compiled_data(p: MpcProblem) -> tuple[np.ndarray, ...]:
        from ._kernels.ssa_mpc import qp_data

        return qp_data(p.A, p.B, p.theta_prev, p.ref, p.q, p.r, p.u_lo, p.u_hi, p.du_lo, p.du_hi, p.y_lo, p.y_hi,
                       p.n_c)

    def solve(self, p: MpcProblem) -> tuple[np.ndarray, str, int]:
        import osqp

        shape = (2 * p.n_c * NX + p.n_p * NX, p.n_c * NX)
        if self._osqp is None or self._shape != shape:
            Pm, Ad, G, lo, hi = self.data(p)
            self._osqp = osqp.OSQP()
            self._osqp.setup(P=Pm, q=G, A=Ad, l=lo, u=hi, verbose=False, eps_abs=1e-8, eps_rel=1e-8,
                             polishing=False, max_iter=20000)
            self._shape = shape
        else:
            if self.compiled:   # the values only (the pattern is fixed): no sparse matrix built per step
                P_data, A_data, G, lo, hi = self._compiled_data(p)
            else:
                Pm, Ad, G, lo, hi = self.data(p)
                P_data, A_data = Pm.data, Ad.data
            self._osqp.update(Px=P_data, Ax=A_data, q=G, l=lo, u=hi)
        res = self._osqp.solve(raise_error=False)
        status = str(res.info.status)
        if res.x is None or not np.all(np.isfinite(res.x)):
            raise RuntimeError(f"qp_mpc_smc: OSQP {status}")
        return np.asarray(res.x, float), status, int(res.info.iter)


class VelocitySurface(SlidingSurface):
    """The inner channel on a velocity error e: sigma = e + 2 Lambda int e + Lambda^2 int int e (the
    integral of the seed's s); ``feedback(e, dt)`` = -2 Lambda e - Lambda^2 int e - k_sw sat(sigma / phi')."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.integ1 = np.zeros(self.lam.shape)

    def reset(self) -> None:
        super().reset()
        self.integ1 = np.zeros(self.lam.shape)

    def feedback(self, e: np.ndarray, dt_s: float) -> np.ndarray:
        if math.isfinite(dt_s) and dt_s > 0.0 and np.all(np.isfinite(e)):
            self.integ1 = np.clip(self.integ1 + e * dt_s, -self.integral_limit, self.integral_limit)
        return self.law(self.integ1, e, dt_s)


SOLVERS = ("ssa", "ga", "pso", "qp")
_NO_PV_POS, _NO_PV_YAW = np.zeros((0, 3)), np.zeros(0)


class MpcSmc:
    """The cascade: MPC velocity loop (solved by ``solver``) over the sliding-mode dynamics loop."""

    name = "ssa_mpc_smc"
    solver = "ssa"
    command_kind = ThrustTorques.kind
    rate_hz = 100.0
    PARAMS = (
        Param("pred_step_s", float, 0.2, "s", "MPC sampling time Ts (the seed: 0.01)", low=0.0),
        Param("np_steps", int, 5, "", "prediction horizon Np (the seed: 5)", low=0),
        Param("nc_steps", int, 5, "", "control horizon Nc <= Np (the seed: 5)", low=0),
        Param("q_pos", float, 1.0, "1/m^2", "Q on the position error", low=0.0),
        Param("q_att", float, 1.0, "1/rad^2", "Q on the attitude error", low=0.0),
        Param("r_vel", float, 0.1, "s^2/m^2", "R on the velocity increments", low=0.0),
        Param("r_rate", float, 1.0, "s^2/rad^2", "R on the body-rate increments", low=0.0),
        Param("max_vel_m_s", float, 6.0, "m/s", "U bound on the body velocity", low=0.0),
        Param("max_rate_rad_s", float, 3.0, "rad/s", "U bound on the body rates", low=0.0),
        Param("max_acc_m_s2", float, 4.0, "m/s^2", "Delta U bound: velocity increment / Ts", low=0.0),
        Param("max_ang_acc_rad_s2", float, 40.0, "rad/s^2", "Delta U bound: rate increment / Ts", low=0.0),
        Param("max_tilt_rad", float, 0.6, "rad", "output bound on |roll|, |pitch| (and the thrust tilt)", low=0.0),
        Param("w_pen", float, 1e4, "", "penalty weight of the U / output bounds (population solvers)", low=0.0),
        Param("population", int, 20, "", "optimizer population (the seed: 20)", low=0),
        Param("iterations", int, 50, "", "optimizer iterations (the seed: 50)", low=0),
        Param("seed", int, 0, "", "optimizer random seed (re-seeded at reset)"),
        Param("lambda_vel_rad_s", float, 1.5, "rad/s", "inner velocity surface Lambda_v", low=0.0),
        Param("k_sw_vel_m_s2", float, 1.5, "m/s^2", "velocity switching gain k_v", low=0.0, low_inclusive=True),
        Param("phi_vel_m_s", float, 0.5, "m/s", "velocity boundary layer phi_v", low=0.0),
        Param("lambda_att_rad_s", float, 8.0, "rad/s", "inner attitude surface Lambda_a", low=0.0),
        Param("k_sw_att_rad_s2", float, 25.0, "rad/s^2", "attitude switching gain k_a", low=0.0, low_inclusive=True),
        Param("phi_att_rad_s", float, 4.5, "rad/s", "attitude boundary layer phi_a", low=0.0),
        Param("lambda_yaw_rad_s", float, 2.0, "rad/s", "yaw surface Lambda (the yaw torque authority is small)",
              low=0.0),
        Param("k_sw_yaw_rad_s2", float, 2.0, "rad/s^2", "yaw switching gain", low=0.0, low_inclusive=True),
        Param("phi_yaw_rad_s", float, 0.5, "rad/s", "yaw boundary layer", low=0.0),
        Param("integral_limit", float, 5.0, "", "clamp of each inner integral", low=0.0),
        Param("impl", str, "compiled", "", "compiled (numba kernels) or reference (NumPy)",
              choices=("compiled", "reference")),
    )

    def __init__(self, profile: Any = None, *, pred_step_s: float = 0.2, np_steps: int = 5, nc_steps: int = 5,
                 q_pos: float = 1.0, q_att: float = 1.0, r_vel: float = 0.1, r_rate: float = 1.0,
                 max_vel_m_s: float = 6.0, max_rate_rad_s: float = 3.0, max_acc_m_s2: float = 4.0,
                 max_ang_acc_rad_s2: float = 40.0, max_tilt_rad: float = 0.6, w_pen: float = 1e4,
                 population: int = 20, iterations: int = 50, seed: int = 0, lambda_vel_rad_s: float = 1.5,
                 k_sw_vel_m_s2: float = 1.5, phi_vel_m_s: float = 0.5, lambda_att_rad_s: float = 8.0,
                 k_sw_att_rad_s2: float = 25.0, phi_att_rad_s: float = 4.5, lambda_yaw_rad_s: float = 2.0,
                 k_sw_yaw_rad_s2: float = 2.0, phi_yaw_rad_s: float = 0.5, integral_limit: float = 5.0,
                 impl: str = "compiled") -> None:
        if not 1 <= int(nc_steps) <= int(np_steps):
            raise ValueError(f"{self.name}: need 1 <= nc_steps <= np_steps, got {nc_steps}, {np_steps}")
        if self.solver == "ga" and int(population) < 3:
            raise ValueError(f"{self.name}: the GA needs population >= 3, got {population}")
        self.vehicle = nominal_vehicle(profile)
        self.J = np.asarray(self.vehicle.inertia_diag_kg_m2, float)
        self.ts_s = float(pred_step_s)
        self.n_p, self.n_c = int(np_steps), int(nc_steps)
        self.q = np.array([q_pos] * 3 + [q_att] * 3, float)
        self.r = np.array([r_vel] * 3 + [r_rate] * 3, float)
        self.u_hi = np.array([max_vel_m_s] * 3 + [max_rate_rad_s] * 3, float)
        self.du_hi = self.ts_s * np.array([max_acc_m_s2] * 3 + [max_ang_acc_rad_s2] * 3, float)
        self._box = (np.tile(-self.du_hi, self.n_c), np.tile(self.du_hi, self.n_c))  # MpcProblem.box(), fixed
        self.max_tilt_rad = float(max_tilt_rad)
        self._max_torque = np.asarray(self.vehicle.max_torque_nm, dtype=np.float64)
        self.w_pen = float(w_pen)
        self.population, self.iterations, self.seed = int(population), int(iterations), int(seed)
        self.impl = str(impl)
        self.preview = PreviewRequest(times_s=tuple(self.ts_s * i for i in range(self.n_p + 1)))
        self.vel = VelocitySurface(np.full(3, lambda_vel_rad_s), np.full(3, k_sw_vel_m_s2), np.full(3, phi_vel_m_s),
                                   integral_limit)
        self.att = SlidingSurface(np.array([lambda_att_rad_s] * 2 + [lambda_yaw_rad_s]),
                                  np.array([k_sw_att_rad_s2] * 2 + [k_sw_yaw_rad_s2]),
                                  np.array([phi_att_rad_s] * 2 + [phi_yaw_rad_s]), integral_limit)
        self._cfg = {k: v for k, v in dict(
            pred_step_s=self.ts_s, np_steps=self.n_p, nc_steps=self.n_c, q_pos=q_pos, q_att=q_att, r_vel=r_vel,
            r_rate=r_rate, max_vel_m_s=max_vel_m_s, max_rate_rad_s=max_rate_rad_s, max_acc_m_s2=max_acc_m_s2,
            max_ang_acc_rad_s2=max_ang_acc_rad_s2, max_tilt_rad=max_tilt_rad, w_pen=w_pen,
            population=population, iterations=iterations, seed=seed, lambda_vel_rad_s=lambda_vel_rad_s,
            k_sw_vel_m_s2=k_sw_vel_m_s2, phi_vel_m_s=phi_vel_m_s, lambda_att_rad_s=lambda_att_rad_s,
            k_sw_att_rad_s2=k_sw_att_rad_s2, phi_att_rad_s=phi_att_rad_s,
            lambda_yaw_rad_s=lambda_yaw_rad_s, k_sw_yaw_rad_s2=k_sw_yaw_rad_s2, phi_yaw_rad_s=phi_yaw_rad_s,
            integral_limit=integral_limit).items()}
        if self.impl != "compiled":
            self._cfg["impl"] = self.impl
        self._state_reset()

    # ------------------------------------------------------------------ state
    def _state_reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self._qp = QpSolver(self.n_p, self.n_c, self.impl != "reference") if self.solver == "qp" else None  # no warm start across resets
        self.vel_ref_ned_m_s = np.zeros(3)    # vartheta_d(t-1): the velocity reference, kept in the world frame
        self.rate_ref_frd_rad_s = np.zeros(3)  # and the body-rate reference
        self.tilt_ref = np.zeros(2)          # phi_d, theta_d from the last translational step
        self.du_prev = np.zeros(self.n_c * NX)
        self.vel.reset()
        self.att.reset()
        self.last_history: np.ndarray | None = None
        self.last_problem: MpcProblem | None = None
        self._last: dict[str, Any] = {}

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self._state_reset()
        if np.all(np.isfinite(state.vel_ned_m_s)) and np.all(np.isfinite(state.q_frd2ned)) \
                and np.all(np.isfinite(state.rates_frd_rad_s)):
            self.vel_ref_ned_m_s = np.asarray(state.vel_ned_m_s, float).copy()  # bumpless start
            self.rate_ref_frd_rad_s = np.asarray(state.rates_frd_rad_s, float).copy()

    # ------------------------------------------------------------------ outer loop
    def problem(self, eta0: np.ndarray, preview: ReferencePreview) -> MpcProblem:
        # vartheta(k-1) in the seed's body coordinates at eta_0 (the reference is stored in the world frame:
        # re-expressing it at each solve keeps the vehicle's own rotation out of the velocity reference)
        theta_prev = np.concatenate((self.vel_ref_ned_m_s, self.rate_ref_frd_rad_s))
        A, B = linearize(eta0, theta_prev, self.ts_s)
        ref = np.zeros((self.n_p, NX))
        for i in range(self.n_p):
            ref[i, :3] = preview.pos_ned_m[i + 1] - eta0[:3]
            ref[i, 3:5] = self.tilt_ref - eta0[3:5]
            ref[i, 5] = wrap_pi(float(preview.yaw_rad[i + 1]) - eta0[5])
        y_hi = np.full(NX, BIG)
        y_lo = -y_hi
        y_hi[3:5] = self.max_tilt_rad - eta0[3:5]
        y_lo[3:5] = -self.max_tilt_rad - eta0[3:5]
        return MpcProblem(A, B, theta_prev, ref, self.q, self.r, -self.u_hi, self.u_hi.copy(),
                          -self.du_hi, self.du_hi.copy(), y_lo, y_hi, self.n_c, self.w_pen)

    def solve(self, p: MpcProblem) -> tuple[np.ndarray, float, str, int]:
        """(Delta U* (Nc * 6,), its cost J, status, iterations)."""
        if self.solver == "qp":
            x, status, it = self._qp.solve(p)  # type: ignore[union-attr]
            self.last_history = None
            if self.impl == "reference":
                return x, float(horizon_cost(x[None, :], p)[0]), status, it
            from ._kernels.ssa_mpc import horizon_cost_compiled

            return x, float(horizon_cost_compiled(x[None, :], p, check=False)[0]), status, it
        if self.impl == "reference":
            lo, hi = p.box()
            x0 = np.clip(self.du_prev, lo, hi)
            res = minimize(self.solver, lambda X: horizon_cost(X, p), lo, hi, population=self.population,
                           iterations=self.iterations, seed=int(self.rng.integers(2 ** 31)), x0=x0)
            self.last_history = res.history_best_f
            return res.x, res.f, "ok", self.iterations
        from ._kernels.ssa_mpc import solve_compiled

        lo, hi = self._box
        x, f, hist = solve_compiled(self.solver, p, lo, hi, self.du_prev, self.population, self.iterations,
                                    int(self.rng.integers(2 ** 31)), check=False)
        self.last_history = hist
        return x, f, "ok", self.iterations

    # ------------------------------------------------------------------ step
    def step(self, state: VehicleState, reference: Reference, dt_s: float,
             preview: ReferencePreview | None = None) -> ThrustTorques:
        if self.impl != "reference":
            return self._step_compiled(state, reference, dt_s, preview)
        if not finite_inputs(state, reference) or (preview is not None and not (
                np.all(np.isfinite(preview.pos_ned_m)) and np.all(np.isfinite(preview.yaw_rad)))):
            return NAN_COMMAND
        if preview is None or len(preview) < self.n_p + 1:
            preview = ReferencePreview.stack([reference] * (self.n_p + 1))  # no preview: hold the reference
        t0 = time.perf_counter()
        q = np.asarray(state.q_frd2ned, float)
        euler = quat_to_euler(q)
        eta0 = np.concatenate((np.asarray(state.pos_ned_m, float), euler))
        p = self.problem(eta0, preview)
        du, cost, status, iters = self.solve(p)
        self.last_problem = p
        self.du_prev = du
        d0 = du[:NX]
        tick = dt_s if math.isfinite(dt_s) and dt_s > 0.0 else 0.0
        acc_ref = d0[:3] / self.ts_s                     # world, the planned velocity's rate of change
        self.vel_ref_ned_m_s = np.clip(self.vel_ref_ned_m_s + tick * acc_ref, -self.u_hi[:3], self.u_hi[:3])
        self.rate_ref_frd_rad_s = np.clip(self.rate_ref_frd_rad_s + (tick / self.ts_s) * d0[3:], -self.u_hi[3:],
                                          self.u_hi[3:])
        theta_dot = d0 / self.ts_s
        solve_us = (time.perf_counter() - t0) * 1e6
        # inner translational SMC on the world velocity reference
        w = np.asarray(state.rates_frd_rad_s, float)
        v_ref = self.vel_ref_ned_m_s
        e_v = np.asarray(state.vel_ned_m_s, float) - v_ref
        a_cmd = acc_ref + self.vel.feedback(e_v, dt_s)
        R = R_frd2ned(q)
        thrust_n, delta_d = thrust_and_tilt(a_cmd, R, float(preview.yaw_rad[0]), self.vehicle.mass_kg,
                                            self.max_tilt_rad)
        thrust_n = min(max(thrust_n, 0.0), self.vehicle.max_total_thrust_n)
        self.tilt_ref = delta_d[:2]
        # inner rotational SMC: attitude error to delta_d, its rate against the MPC's omega_d (feed-forward)
        Rm = euler_rate_matrix(euler[0], euler[1])
        e_att = np.array([euler[0] - delta_d[0], euler[1] - delta_d[1], wrap_pi(euler[2] - delta_d[2])])
        e_w = w - self.rate_ref_frd_rad_s
        w_dot = theta_dot[3:] + np.linalg.solve(Rm, self.att.law(e_att, Rm @ e_w, dt_s))
        M = self.J * w_dot + cross3(w, self.J * w)
        lim = np.asarray(self.vehicle.max_torque_nm, float)
        M = np.clip(M, -lim, lim)
        pred = (eta0[:3] + rollout(p, du)[:, :3]).tolist()
        self._last = {"solver_status": status, "solver_iterations": iters, "solve_us": solve_us, "cost": cost,
                      "vel_ref_ned_m_s": v_ref, "rate_ref_frd_rad_s": self.rate_ref_frd_rad_s,
                      "att_ref_rad": delta_d, "vel_err_ned_m_s": e_v, "s_vel": self.vel.s, "s_att": self.att.s, "att_err_rad": e_att,
                      "integ_vel_err_ned_m": self.vel.integ1, "integ_att_err_rad_s": self.att.integ,
                      "thrust_n": thrust_n, "predicted_pos_ned_m": pred}
        return ThrustTorques(thrust_n, M)

    def _step_compiled(self, state: VehicleState, reference: Reference, dt_s: float,
                       preview: ReferencePreview | None) -> ThrustTorques:
        """:meth:`step` with the input checks, the problem set-up and the inner loop as the kernels
        ``inputs_finite``, ``outer_problem`` and ``cascade_inner`` (``_kernels/ssa_mpc.py``, tested equal to
        the readable step above)."""
        from ._kernels import ssa_mpc as K

        f = np.ascontiguousarray
        q = f(state.q_frd2ned, dtype=np.float64)
        have = preview is not None
        if not K.inputs_finite(f(state.pos_ned_m, dtype=np.float64), f(state.vel_ned_m_s, dtype=np.float64), q,
                               f(state.rates_frd_rad_s, dtype=np.float64), f(reference.pos_ned_m, dtype=np.float64),
                               f(reference.vel_ned_m_s, dtype=np.float64),
                               f(reference.acc_ned_m_s2, dtype=np.float64), float(reference.yaw_rad),
                               float(reference.yaw_rate_rad_s),
                               f(preview.pos_ned_m, dtype=np.float64) if have else _NO_PV_POS,
                               f(preview.yaw_rad, dtype=np.float64) if have else _NO_PV_YAW):
            return NAN_COMMAND
        if preview is None or len(preview) < self.n_p + 1:
            preview = ReferencePreview.stack([reference] * (self.n_p + 1))  # no preview: hold the reference
        t0 = time.perf_counter()
        theta_prev = np.concatenate((self.vel_ref_ned_m_s, self.rate_ref_frd_rad_s))
        eta0, A, B, ref, y_lo, y_hi = K.outer_problem(
            f(state.pos_ned_m, dtype=np.float64), q, theta_prev, self.ts_s, f(preview.pos_ned_m, dtype=np.float64),
            f(preview.yaw_rad, dtype=np.float64), self.tilt_ref, self.max_tilt_rad, self.n_p, BIG)
        p = MpcProblem(A, B, theta_prev, ref, self.q, self.r, -self.u_hi, self.u_hi, -self.du_hi, self.du_hi,
                       y_lo, y_hi, self.n_c, self.w_pen)
        du, cost, status, iters = self.solve(p)
        self.last_problem = p
        self.du_prev = du
        solve_us = (time.perf_counter() - t0) * 1e6
        v, a, veh = self.vel, self.att, self.vehicle
        (thrust_n, M, self.vel_ref_ned_m_s, self.rate_ref_frd_rad_s, delta_d, e_v, e_att, v.s, a.s, v.integ1,
         v.integ, a.integ) = K.cascade_inner(
            du[:NX], self.ts_s, float(dt_s), self.vel_ref_ned_m_s, self.rate_ref_frd_rad_s, self.u_hi,
            f(state.vel_ned_m_s, dtype=np.float64), f(state.rates_frd_rad_s, dtype=np.float64), q, eta0[3:],
            float(preview.yaw_rad[0]), v.lam, v.k_sw, v.phi, v.integ1, v.integ, a.lam, a.k_sw, a.phi, a.integ,
            v.integral_limit, float(veh.mass_kg), self.max_tilt_rad, float(veh.max_total_thrust_n), self.J,
            self._max_torque)
        self.tilt_ref = delta_d[:2]
        pred = K.predicted_positions(eta0, A, B, theta_prev, du, self.n_c, self.n_p).tolist()
        self._last = {"solver_status": status, "solver_iterations": iters, "solve_us": solve_us, "cost": cost,
                      "vel_ref_ned_m_s": self.vel_ref_ned_m_s, "rate_ref_frd_rad_s": self.rate_ref_frd_rad_s,
                      "att_ref_rad": delta_d, "vel_err_ned_m_s": e_v, "s_vel": v.s, "s_att": a.s,
                      "att_err_rad": e_att, "integ_vel_err_ned_m": v.integ1, "integ_att_err_rad_s": a.integ,
                      "thrust_n": thrust_n, "predicted_pos_ned_m": pred}
        return ThrustTorques(thrust_n, M)

    def internals(self) -> Mapping[str, Any]:
        return jsonable({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self._last.items()})

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "solver": self.solver, **self._cfg, "mass_kg": self.vehicle.mass_kg}


class GaMpcSmc(MpcSmc):
    name, solver = "ga_mpc_smc", "ga"


class PsoMpcSmc(MpcSmc):
    name, solver = "pso_mpc_smc", "pso"


class QpMpcSmc(MpcSmc):
    name, solver = "qp_mpc_smc", "qp"


_WHAT = "MPC velocity loop ({}) over sliding-mode dynamics (SSA-MPC-SMC paper), thrust + torques"
PLUGINS = tuple(PluginInfo("controller", c.name, c, c.PARAMS, _WHAT.format(d)) for c, d in (
    (MpcSmc, "sparrow search"), (GaMpcSmc, "genetic algorithm"), (PsoMpcSmc, "particle swarm"),
    (QpMpcSmc, "exact QP, OSQP")))

# the draws each population solver consumes per step (the compiled twin takes the same arrays)
DRAWS = {"ssa": ssa_mod.draws, "ga": ga_mod.draws, "pso": pso_mod.draws}
