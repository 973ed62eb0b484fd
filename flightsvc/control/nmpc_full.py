"""The SSA-MPC-SMC seed's NMPC baseline ("Quadcopter trajectory tracking control based on SSA-MPC-SMC", its
comparison "SSA-MPC-SMC is compared with nonlinear MPC (NMPC) and pure SMC"): one nonlinear MPC on the seed's
full 6-DOF model giving thrust + torques directly (no inner loop), at 100 Hz.

Model (the seed's equations in our NED world / FRD body: its T and R matrices are the ZYX DCM and Euler
kinematics, unchanged in NED/FRD, see :mod:`flightsvc.control.smc`)::

    x = [X (3), v (3), delta = (phi, theta, psi), omega (3)] in R^12,     u = [f, M_x, M_y, M_z]

    X_dot = v,   m v_dot = m g e3 - f T(delta) e3       (the seed's m X_ddot = F_U + G, F_d unknown to the MPC)
    delta_dot = R(delta) omega                          (the seed's R)
    J omega_dot = M - omega x J omega                   (the seed's N(delta), C(delta, delta_dot) form is the
                                                         same rigid body in Euler coordinates)

with ``p = [m, I_x, I_y, I_z]`` (the controller's nominal model: under the seed's parameter uncertainty the
plant differs from it).

The seed gives the NMPC no horizon, weights or solver.  Chosen (the field's usual choices, and ours):

* multiple shooting with one RK4 step per interval, ``nodes=20`` over ``horizon_s=1.0`` (50 ms intervals:
  the rotational double integrator at the torque bounds and the position loop's ~1 s time scale both fit);
* cost ``sum_k h |x_k - x_ref,k|_Q^2 + h |u_k - u_hover|_R^2 + |x_N - x_ref,N|_Q^2``, x_ref the trajectory's
  position, velocity and yaw over the horizon (roll/pitch/rates referenced at 0 with small weights), u_hover
  = (m g, 0, 0, 0);  Q = diag(20, 20, 20, 2, 2, 2, 0.5, 0.5, 5, 0.05, 0.05, 0.05), R = diag(0.05, 20, 20, 20)
  (position at about 2 rad/s like the cascade's, torques weighted so that the roll/pitch loop stays below the
  0.05 s motor lag the model does not have);
* bounds: thrust in ``[0, max_total_thrust_n]``, ``|M_i| <= max_torque_nm`` of the profile; no tilt bound by
  default (the seed gives none; ``max_tilt_rad`` > 0 bounds |phi|, |theta| on nodes 1..N, a hard state bound
  that makes the QP infeasible when a fast roll cannot be stopped within one 50 ms interval: hpipm failed at
  the 5 m start of the seed's scenario with 0.6 rad);
* the solver machinery of :mod:`flightsvc.control.nmpc`: one Gauss-Newton SQP iteration per step (RTI) with
  hpipm, generated as C and compiled with gcc into the same cache; ``solver=ipopt`` the converged oracle.

No integral action or disturbance model (the seed's NMPC has none): a constant F_d leaves an offset, which
is what the seed's comparison shows ("NMPC highest under disturbance").
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, quat_to_euler
from firmware_profiles.specs import Param, PluginInfo

from ._util import jsonable
from .base import PreviewRequest, Reference, ReferencePreview, ThrustTorques, VehicleState
from .model import nominal_vehicle
from .nmpc import OcpModel, ocp_problem, prepare_solver, solve_once, stage_slices

NX, NU = 12, 4
IPHI, ITHETA, IPSI = 6, 7, 8
DEFAULT_Q = (20.0, 20.0, 20.0, 2.0, 2.0, 2.0, 0.5, 0.5, 5.0, 0.05, 0.05, 0.05)
DEFAULT_R = (0.05, 20.0, 20.0, 20.0)
_POS_BOX_M, _VEL_BOX_M_S, _YAW_BOX_RAD, _RATE_BOX_RAD_S = 200.0, 50.0, 100.0, 20.0


def dynamics(x: Any, u: Any, p: Any, lib: Any = np) -> Any:
    """The seed's full model ``x_dot = f(x, u)`` in NED/FRD; ``lib`` numpy or casadi."""
    m, jx, jy, jz = p[0], p[1], p[2], p[3]
    phi, theta, psi = x[6], x[7], x[8]
    w1, w2, w3 = x[9], x[10], x[11]
    sf, cf, st, ct = lib.sin(phi), lib.cos(phi), lib.sin(theta), lib.cos(theta)
    ss, cs = lib.sin(psi), lib.cos(psi)
    # T(delta) e3: the body z axis in the world; thrust f along body -z
    b3 = (cs * st * cf + ss * sf, ss * st * cf - cs * sf, ct * cf)
    a = u[0] / m
    tt = st / ct
    rows = (x[3], x[4], x[5],
            -a * b3[0], -a * b3[1], GRAVITY_M_S2 - a * b3[2],
            w1 + sf * tt * w2 + cf * tt * w3, cf * w2 - sf * w3, (sf * w2 + cf * w3) / ct,
            (u[1] + (jy - jz) * w2 * w3) / jx, (u[2] + (jz - jx) * w3 * w1) / jy, (u[3] + (jx - jy) * w1 * w2) / jz)
    if lib is np:
        return np.array([float(r) for r in rows])
    return lib.vertcat(*rows)


def rk4(x: Any, u: Any, h_s: float, p: Any, lib: Any = np) -> Any:
    """One classical Runge-Kutta step of :func:`dynamics` over ``h_s``, input held."""
    k1 = dynamics(x, u, p, lib)
    k2 = dynamics(x + 0.5 * h_s * k1, u, p, lib)
    k3 = dynamics(x + 0.5 * h_s * k2, u, p, lib)
    k4 = dynamics(x + h_s * k3, u, p, lib)
    return x + (h_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


FULL_MODEL = OcpModel("full6dof", NX, NU, 4, rk4)


class NmpcFull:
    """The seed's NMPC baseline: nonlinear MPC on the full model, thrust + torques at 100 Hz."""

    name = "nmpc_full"
    command_kind = ThrustTorques.kind
    rate_hz = 100.0
    PARAMS = (
        Param("solver", str, "rti", "", "rti: one SQP iteration per step; ipopt: solved to convergence (slow)",
              choices=("rti", "ipopt")),
        Param("compile", bool, True, "", "generate C and compile the RTI with gcc (cached on disk)"),
        Param("horizon_s", float, 1.0, "s", "prediction horizon", low=0.0),
        Param("nodes", int, 20, "", "shooting nodes", low=0.0),
        Param("q_diag", tuple, DEFAULT_Q, "", "state weights X(3), v(3), phi, theta, psi, omega(3)"),
        Param("r_diag", tuple, DEFAULT_R, "", "input weights f, M_x, M_y, M_z (about hover)"),
        Param("max_tilt_rad", float, 0.0, "rad", "roll/pitch bound on the predicted states (0: none)", low=0.0,
              low_inclusive=True),
    )

    def __init__(self, profile: Any = None, *, solver: str = "rti", compile: bool = True, horizon_s: float = 1.0,
                 nodes: int = 20, q_diag: Any = DEFAULT_Q, r_diag: Any = DEFAULT_R,
                 max_tilt_rad: float = 0.0) -> None:
        self.vehicle = nominal_vehicle(profile)
        if solver not in ("rti", "ipopt"):
            raise ValueError(f"nmpc_full: solver must be rti or ipopt, got {solver!r}")
        self.solver, self.compiled = str(solver), bool(compile)
        self.n = int(nodes)
        if self.n < 2 or not (horizon_s > 0.0):
            raise ValueError(f"nmpc_full: nodes must be >= 2 and horizon_s > 0, got {nodes}, {horizon_s}")
        self.horizon_s = float(horizon_s)
        self.h_s = self.horizon_s / self.n
        q, r = np.asarray(q_diag, float).ravel(), np.asarray(r_diag, float).ravel()
        if q.shape != (NX,) or r.shape != (NU,) or np.any(q < 0) or np.any(r <= 0):
            raise ValueError(f"nmpc_full: q_diag needs 12 weights >= 0 and r_diag 4 weights > 0, got {q_diag!r}, "
                             f"{r_diag!r}")
        self.q_diag, self.r_diag = q, r
        self.max_tilt_rad = float(max_tilt_rad)
        self.preview = PreviewRequest(step_s=self.h_s, count=self.n + 1)
        v = self.vehicle
        self.p = np.array([v.mass_kg, *v.inertia_diag_kg_m2], float)
        self._xi, self._ui = stage_slices(self.n, NX, NU)
        self._xi_tilt = self._xi[1:, IPHI:IPSI].ravel()
        self._box = np.array([_POS_BOX_M] * 3 + [_VEL_BOX_M_S] * 3 + [math.pi / 2] * 2 + [_YAW_BOX_RAD]
                             + [_RATE_BOX_RAD_S] * 3)
        self._wd = np.concatenate([np.tile(np.concatenate([q * self.h_s, r * self.h_s]), self.n), q])
        tau = np.asarray(v.max_torque_nm, float)
        self._u_hover = np.array([v.mass_kg * GRAVITY_M_S2, 0.0, 0.0, 0.0])
        nw = len(self._wd)
        self._lbw, self._ubw = np.zeros(nw), np.zeros(nw)
        self._lbw[self._ui], self._ubw[self._ui] = np.array([0.0, *(-tau)]), np.array([v.max_total_thrust_n, *tau])
        self._wref = np.zeros(nw)
        self._wref[self._ui] = self._u_hover
        self._fun: Any = None
        self._buf: Any = None
        self._ev: Any = None
        self._args: list[np.ndarray] = []
        self._res: list[np.ndarray] = []
        self._where = ""
        self._w: np.ndarray | None = None
        self._last: dict[str, Any] = {}

    def prepare(self) -> None:
        """Build (and for ``rti`` compile or load) the solver; the first reset/step does it when not done."""
        if self._fun is not None:
            return
        if self.solver == "rti":
            self._fun, self._where = prepare_solver(self.n, self.h_s, "hpipm", self.compiled, FULL_MODEL)
            self._buf, self._ev = self._fun.buffer()  # zero-copy calls, as nmpc
            self._args = [np.zeros(self._fun.nnz_in(i)) for i in range(self._fun.n_in())]
            self._res = [np.zeros(self._fun.nnz_out(i)) for i in range(self._fun.n_out())]
            for i, a in enumerate(self._args):
                self._buf.set_arg(i, memoryview(a))
            for i, a in enumerate(self._res):
                self._buf.set_res(i, memoryview(a))
        else:
            self._fun, self._where = ocp_problem(self.n, self.h_s, "hpipm", FULL_MODEL).nlp(), "ipopt"

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.prepare()
        self._w = None
        self._last = {}

    @staticmethod
    def model_state(state: VehicleState) -> np.ndarray:
        x = np.empty(NX)
        x[0:3] = state.pos_ned_m
        x[3:6] = state.vel_ned_m_s
        x[6:9] = quat_to_euler(np.asarray(state.q_frd2ned, float))
        x[9:12] = state.rates_frd_rad_s
        return x

    def _warm_start(self, x0: np.ndarray, dt_s: float) -> np.ndarray:
        """The previous solution shifted by ``dt_s`` (linear interpolation, the end held); else x0 everywhere
        and hover inputs."""
        w = self._wref.copy()
        if self._w is None:
            w[self._xi] = x0
            return w
        X, U = self._w[self._xi], self._w[self._ui]
        s = min(max(dt_s / self.h_s, 0.0), 1.0) if math.isfinite(dt_s) else 0.0
        Xs, Us = X.copy(), U.copy()
        Xs[:-1] = (1.0 - s) * X[:-1] + s * X[1:]
        Us[:-1] = (1.0 - s) * U[:-1] + s * U[1:]
        # the measured yaw wraps at +-pi: move the guess by the whole turns that bring it next to x0
        Xs[:, IPSI] += 2.0 * math.pi * round((x0[IPSI] - Xs[0, IPSI]) / (2.0 * math.pi))
        w[self._xi], w[self._ui] = Xs, Us
        return w

    def step(self, state: VehicleState, reference: Reference, dt_s: float,
             preview: ReferencePreview | None = None) -> ThrustTorques:
        self.prepare()
        x0 = self.model_state(state)
        n1 = self.n + 1
        if preview is not None and len(preview) == n1:
            pos, vel, yaw = preview.pos_ned_m, preview.vel_ned_m_s, np.asarray(preview.yaw_rad, float)
        else:
            t = np.arange(n1)[:, None] * self.h_s
            vel = np.tile(np.asarray(reference.vel_ned_m_s, float), (n1, 1))
            pos = np.asarray(reference.pos_ned_m, float) + t * vel
            yaw = np.full(n1, float(reference.yaw_rad)) + t[:, 0] * float(reference.yaw_rate_rad_s)
        if not math.isfinite(float(x0.sum() + np.sum(pos) + np.sum(vel) + np.sum(yaw))):
            self._last = {"solver_status": "bad_input", "solver_iterations": 0, "solve_us": 0.0}
            return ThrustTorques(math.nan, np.full(3, math.nan))
        wref = self._wref.copy()
        ref = np.zeros((n1, NX))
        ref[:, 0:3], ref[:, 3:6] = pos, vel
        ref[:, IPSI] = x0[IPSI] + np.remainder(yaw - x0[IPSI] + math.pi, 2.0 * math.pi) - math.pi
        wref[self._xi] = ref
        w = self._warm_start(x0, dt_s)
        lbw, ubw = self._lbw.copy(), self._ubw.copy()
        lbw[self._xi], ubw[self._xi] = x0 - self._box, x0 + self._box
        if self.max_tilt_rad > 0.0:
            lbw[self._xi_tilt] = np.maximum(lbw[self._xi_tilt], -self.max_tilt_rad)
            ubw[self._xi_tilt] = np.minimum(ubw[self._xi_tilt], self.max_tilt_rad)
        lbw[0:NX], ubw[0:NX] = x0, x0
        w = np.minimum(np.maximum(w, lbw), ubw)
        t0 = time.perf_counter()
        try:
            w_new, status, iters = solve_once(self, w, wref, lbw, ubw, "hpipm")
        except RuntimeError as exc:
            self._w = None
            raise RuntimeError(f"nmpc_full: {self.solver} solver failed: "
                               f"{str(exc).strip().splitlines()[-1][:200]}") from None
        solve_us = (time.perf_counter() - t0) * 1e6
        if not math.isfinite(float(w_new.sum())):
            self._w = None
            raise RuntimeError(f"nmpc_full: {self.solver} solver returned a non-finite solution")
        self._w = w_new
        u0 = w_new[self._ui[0]]
        self._last = {"solver_status": status, "solver_iterations": iters, "solve_us": solve_us,
                      "predicted_pos_ned_m": w_new[self._xi[:, 0:3]].tolist(), "u0": u0.tolist()}
        return ThrustTorques(float(u0[0]), np.array(u0[1:4], float))

    def solution(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The last solution: states (n + 1, 12) and inputs (n, 4)."""
        if self._w is None:
            return None
        return self._w[self._xi].copy(), self._w[self._ui].copy()

    def internals(self) -> Mapping[str, Any]:
        return jsonable(self._last)

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "solver": self.solver, "compile": self.compiled,
                "horizon_s": self.horizon_s, "nodes": self.n, "q_diag": self.q_diag.tolist(),
                "r_diag": self.r_diag.tolist(), "max_tilt_rad": self.max_tilt_rad,
                "mass_kg": self.vehicle.mass_kg, "inertia_diag_kg_m2": list(self.vehicle.inertia_diag_kg_m2),
                "solver_build": self._where}


PLUGINS = (PluginInfo("controller", NmpcFull.name, NmpcFull, NmpcFull.PARAMS,
                      "the SSA-MPC-SMC seed's NMPC baseline: full-model nonlinear MPC (CasADi RTI, hpipm), "
                      "thrust + torques"),)
