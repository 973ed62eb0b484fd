"""Nonlinear MPC outer loop of the Crazyflie SGC paper ("Model Predictive Control for Trajectory Tracking on
Crazyflie 2.1 Quadrotor", Separated Guidance and Control): attitude + thrust to the onboard attitude loop.

Model (the paper's z-up world, read as x = north, y = west, z = up with an FLU body; every flip through
:mod:`firmware_profiles.frames`: ``ned_rows_to_nwu``, ``euler_frd_ned_to_flu_nwu``), state and input

    x = [xi (3), xi_dot (3), eta = (phi, theta, psi)] in R^9,      u = [dT, phi_cmd, theta_cmd, psi_dot_cmd]

    xi_ddot   = -[0, 0, g] + R_IB(eta) [0, 0, dT + m g] / m                   (translational dynamics)
    phi_dot   = (phi_cmd - phi) / T_phi,   theta_dot = (theta_cmd - theta) / T_theta,   psi_dot = psi_dot_cmd

with ``R_IB = Rz(psi) Ry(theta) Rx(phi)`` (ZYX), ``T_phi = T_theta = 0.08 s`` (:func:`dynamics`).

OCP (the paper's "MPC Formulation"): horizon T_p = 1.5 s, 50 shooting nodes (h = 30 ms), multiple shooting
with one RK4 step per interval (:func:`rk4`), cost ``sum_k h (|x_k - x_ref,k|_Q^2 + |u_k|_R^2) +
|x_N - x_ref,N|_Q^2`` with ``Q = diag(12, 12, 12, 3, 3, 9, 0, 0, 1)``, ``R = diag(2, 2, 2, 5)``; the
reference ``x_ref`` is the trajectory's position, velocity and yaw over the horizon (the runner's preview),
roll/pitch references 0 with weight 0 (the paper: "handled via constraints instead").  Constraints:
``x_0 = x(t)``, ``|phi|, |theta| <= max_tilt_rad`` on nodes 1..N and on the commands, thrust ``dT + m g`` in
``[0, max_total_thrust_n]`` of the profile, ``|psi_dot_cmd| <= max_yaw_rate_rad_s``.

Solvers (``solver=``):

* ``rti`` (default): real-time iteration -- ONE Gauss-Newton SQP iteration per control step: the dynamics are
  linearized at the warm start (the previous solution shifted by the elapsed time), the structured QP in
  ``[x0 u0 x1 u1 ... xN]`` order is solved by a conic solver that ships with CasADi (``qp=hpipm``, a
  Riccati-based interior point method; ``qp=qrqp`` the fallback), and the step is taken in full.  The whole
  iteration (RK4 + Jacobians + QP) is one CasADi function, generated as C and compiled with gcc
  (``compile=true``) into the user cache (``$FLIGHTSVC_CACHE_DIR``, else ``$XDG_CACHE_HOME/flightsvc``,
  else ``~/.cache/flightsvc``; file name = hash of the generated source), at the first ``reset``/``step``
  or in :meth:`Nmpc.prepare` (``python -m flightsvc.warmup`` calls it) -- never in the constructor.
* ``ipopt``: the same NLP solved to convergence by IPOPT (slow; the test oracle).

Where the paper is vague or says two things, what is done here (and why):

* R's order: printed ``R = diag(2, 2, 2, 5)`` on ``u = [dT, phi, theta, psi_dot]`` puts 5 on the yaw rate,
  while the text says "the thrust command carries the highest input penalty".  The printed matrix is the
  default (``r_diag=2/2/2/5``); ``r_diag=5/2/2/2`` is the text's reading.
* Terminal cost: not given; ``Q`` on the last node (acados' usual ``W_e = W`` without the time scaling).
* Roll/pitch bound: not given; ``max_tilt_rad`` defaults to 30 deg (the crazyflie21 profile's
  ``MPC_TILTMAX_AIR``).  Yaw-rate bound 200 deg/s (PX4's ``MC_YAWRATE_MAX``; the QP needs finite boxes).
* Warm start: the previous solution shifted by the elapsed control period (10 ms, a third of a node) with
  linear interpolation between nodes (the last node held), not by one whole node (which would be 30 ms).
* Output: ``AttitudeThrust`` with the attitude ``(phi_cmd, theta_cmd, psi_sp)``, ``psi_sp`` the integrated
  yaw-rate command (started at the measured yaw on reset and kept within 0.5 rad of it, so a vehicle that
  cannot follow does not wind it up), thrust ``dT + m g`` N (the runner maps newtons to the vehicle's
  command through the thrust mapping or the identified ``--calibration`` fit: the paper's PWM fit) and
  the yaw-rate command as ``yaw_rate_ff_rad_s``.  The Crazyflie itself takes yaw as a rate.
* Attitude feedback: the paper feeds the measured roll/pitch into x0 (the Crazyflie's 500 Hz PID answers
  like the first-order model).  PX4's attitude loop answers later (an S-shaped response, ~60 % at 0.2 s on
  px4_sih_quadx): fed the measured angles, the RTI oscillates at ~3 Hz and diverges within seconds (with
  any T_phi); ``attitude_state=predicted`` uses the model's own response to the commands already sent
  (the usual SGC choice when the inner loop is slower than modelled), and ``auto`` (default) picks measured
  on a Crazyflie autopilot (the paper), predicted otherwise.
* A solver failure or non-finite solution raises (the runner falls back and logs it); ``time_budget_ms`` > 0
  also raises when a step took longer (off by default: in lockstep the wall clock is not the vehicle's, and
  this VM pauses 1-2 s every ~13 s).  A non-finite state or reference gives a non-finite command (the runner's
  rule for a broken estimate) and leaves the warm start alone.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from firmware_profiles.frames import (
    GRAVITY_M_S2,
    euler_flu_nwu_to_frd_ned,
    euler_frd_ned_to_flu_nwu,
    euler_to_quat,
    ned_rows_to_nwu,
    nwu_rows_to_ned,
    quat_to_euler,
)
from firmware_profiles.specs import Param, PluginInfo

from ._util import jsonable
from .base import AttitudeThrust, PreviewRequest, Reference, ReferencePreview, VehicleState
from .model import nominal_vehicle

NX, NU = 9, 4
"""State [x, y, z, vx, vy, vz, phi, theta, psi] and input [dT, phi_cmd, theta_cmd, psi_dot_cmd] sizes."""
IPHI, ITHETA, IPSI = 6, 7, 8
PAPER_Q = (12.0, 12.0, 12.0, 3.0, 3.0, 9.0, 0.0, 0.0, 1.0)
PAPER_R = (2.0, 2.0, 2.0, 5.0)
MAX_YAW_RATE_RAD_S = math.radians(200.0)
YAW_SP_LEAD_RAD = 0.5
"""The integrated yaw setpoint is kept within this of the measured yaw."""
HPIPM_OPTIONS = {"iter_max": 50, "mode": "speed_abs"}
"""hpipm's settings (the generated C carries them, so they are part of the cache key)."""
# finite boxes for the free variables (hpipm bounds every variable): far from any flight
_POS_BOX_M, _VEL_BOX_M_S, _YAW_BOX_RAD = 100.0, 50.0, 50.0


# ------------------------------------------------------------------------------------------ the paper's model

def dynamics(x: Any, u: Any, mass_kg: Any, t_phi_s: Any, t_theta_s: Any, lib: Any = np) -> Any:
    """The paper's continuous model ``x_dot = f(x, u)`` (z-up world).  ``lib`` is numpy (numbers) or casadi
    (symbols): the solvers use this very function."""
    phi, theta, psi = x[6], x[7], x[8]
    # third column of R_IB = Rz(psi) Ry(theta) Rx(phi): the body z axis in the world
    b3 = (lib.cos(psi) * lib.sin(theta) * lib.cos(phi) + lib.sin(psi) * lib.sin(phi),
          lib.sin(psi) * lib.sin(theta) * lib.cos(phi) - lib.cos(psi) * lib.sin(phi),
          lib.cos(theta) * lib.cos(phi))
    a = (u[0] + mass_kg * GRAVITY_M_S2) / mass_kg
    rows = (x[3], x[4], x[5], b3[0] * a, b3[1] * a, b3[2] * a - GRAVITY_M_S2,
            (u[1] - phi) / t_phi_s, (u[2] - theta) / t_theta_s, u[3])
    if lib is np:
        return np.array([float(r) for r in rows])
    return lib.vertcat(*rows)


def rk4(x: Any, u: Any, h_s: float, mass_kg: Any, t_phi_s: Any, t_theta_s: Any, lib: Any = np) -> Any:
    """One classical Runge-Kutta step of :func:`dynamics` over ``h_s`` (the paper's ERK4), input held."""
    k1 = dynamics(x, u, mass_kg, t_phi_s, t_theta_s, lib)
    k2 = dynamics(x + 0.5 * h_s * k1, u, mass_kg, t_phi_s, t_theta_s, lib)
    k3 = dynamics(x + 0.5 * h_s * k2, u, mass_kg, t_phi_s, t_theta_s, lib)
    k4 = dynamics(x + h_s * k3, u, mass_kg, t_phi_s, t_theta_s, lib)
    return x + (h_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# ------------------------------------------------------------------------------------------ the OCP in CasADi

@dataclass(frozen=True)
class OcpModel:
    """A discrete model for :class:`_Ocp`: ``step(x, u, h_s, p, lib)`` is one RK4 interval (numpy or casadi),
    ``p`` the ``n_par`` physical parameters (sent at every call, so one compiled solver serves any vehicle)."""

    name: str
    nx: int
    nu: int
    n_par: int
    step: Callable[..., Any]


def _sgc_step(x: Any, u: Any, h_s: float, p: Any, lib: Any = np) -> Any:
    return rk4(x, u, h_s, p[0], p[1], p[2], lib=lib)


SGC_MODEL = OcpModel("sgc", NX, NU, 3, _sgc_step)
"""The paper's 9-state model, p = [m, T_phi, T_theta]."""


def stage_slices(n: int, nx: int = NX, nu: int = NU) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the states (n + 1, nx) and inputs (n, nu) in ``w = [x0 u0 x1 u1 ... xN]``."""
    ns = nx + nu
    xi = np.array([[k * ns + i for i in range(nx)] for k in range(n + 1)])
    ui = np.array([[k * ns + nx + i for i in range(nu)] for k in range(n)])
    return xi, ui


class _Ocp:
    """The symbolic problem (built once per process, model and shape, see :func:`ocp_problem`).  Inputs of every
    function: ``w`` (the iterate), ``p`` (the model's parameters), ``wd`` (the cost's diagonal over ``w``),
    ``wref``, ``lbw``, ``ubw`` (absolute bounds, ``x0`` as ``lbw = ubw``)."""

    def __init__(self, n: int, h_s: float, qp: str, model: OcpModel = SGC_MODEL) -> None:
        import casadi as ca

        self.n, self.h_s, self.qp_name, self.model = n, h_s, qp, model
        nx, nu = model.nx, model.nu
        ns = nx + nu
        self.nw = nx * (n + 1) + nu * n
        x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", model.n_par)
        xn = model.step(x, u, h_s, p, lib=ca)
        self.F = ca.Function("F", [x, u, p], [xn])
        Fj = ca.Function("Fj", [x, u, p], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)]).map(n, "serial")
        W, P = ca.MX.sym("w", self.nw), ca.MX.sym("p", model.n_par)
        WD, WR = ca.MX.sym("wd", self.nw), ca.MX.sym("wref", self.nw)
        LB, UB = ca.MX.sym("lbw", self.nw), ca.MX.sym("ubw", self.nw)
        Wk = ca.reshape(W[: n * ns], ns, n)
        Xn, Ak, Bk = Fj(Wk[:nx, :], Wk[nx:, :], ca.repmat(P, 1, n))
        Xnext = ca.horzcat(*[W[(k + 1) * ns:(k + 1) * ns + nx] for k in range(n)])
        gap = ca.vec(Xn - Xnext)  # F(x_k, u_k) - x_{k+1}
        # the QP in hpipm's order: rows k = [0 .. A_k B_k -I .. 0]
        eye = -ca.DM.eye(nx)
        rows = [ca.horzcat(ca.MX(nx, k * ns), Ak[:, k * nx:(k + 1) * nx], Bk[:, k * nu:(k + 1) * nu], eye,
                           ca.MX(nx, self.nw - k * ns - ns - nx)) for k in range(n)]
        # x0 is the measured state (the guess is clipped to it), so its step is 0: the QP's variables are
        # [u0 x1 u1 ... xN] (hpipm with nx[0] = 0; an equality kept as lb = ub bounds slows an interior point)
        A = ca.vertcat(*rows)[:, nx:]
        H = ca.diag(WD[nx:])
        if qp == "hpipm":
            opts: dict[str, Any] = {"N": n, "nx": [0] + [nx] * n, "nu": [nu] * n + [0], "ng": [0] * (n + 1),
                                    "hpipm": dict(HPIPM_OPTIONS)}
        elif qp == "qrqp":
            opts = {"print_iter": False, "print_header": False, "max_iter": 200}
        else:  # pragma: no cover - the Param's choices
            raise ValueError(f"nmpc: qp must be hpipm or qrqp, got {qp!r}")
        opts["error_on_fail"] = True
        solver = ca.conic("nmpc_qp", qp, {"h": H.sparsity(), "a": A.sparsity()}, opts)
        z = ca.DM.zeros
        nq = self.nw - nx
        Wq = W[nx:]
        # every output requested (casadi's hpipm writes them all)
        sol = solver(h=H, g=(WD * (W - WR))[nx:], a=A, lba=-gap, uba=-gap, lbx=LB[nx:] - Wq, ubx=UB[nx:] - Wq,
                     x0=z(nq), lam_x0=z(nq), lam_a0=z(n * nx))
        self.rti = ca.Function("nmpc_rti", [W, P, WD, WR, LB, UB],
                               [W + ca.vertcat(ca.DM.zeros(nx), sol["x"]), sol["cost"], sol["lam_a"],
                                sol["lam_x"]])
        self._ca = ca
        self._nlp: Any = None

    def nlp(self) -> Any:
        """IPOPT on the same NLP (built on first use)."""
        if self._nlp is None:
            ca = self._ca
            n, nx, nu = self.n, self.model.nx, self.model.nu
            ns = nx + nu
            W, P = ca.MX.sym("w", self.nw), ca.MX.sym("p", self.model.n_par)
            WD, WR = ca.MX.sym("wd", self.nw), ca.MX.sym("wref", self.nw)
            Wk = ca.reshape(W[: n * ns], ns, n)
            Xn = self.F.map(n, "serial")(Wk[:nx, :], Wk[nx:, :], ca.repmat(P, 1, n))
            Xnext = ca.horzcat(*[W[(k + 1) * ns:(k + 1) * ns + nx] for k in range(n)])
            d = W - WR
            f = 0.5 * ca.dot(WD * d, d)
            prob = {"x": W, "p": ca.vertcat(P, WD, WR), "f": f, "g": ca.vec(Xn - Xnext)}
            self._nlp = ca.nlpsol("nmpc_ipopt", "ipopt", prob, {
                "print_time": False, "ipopt": {"print_level": 0, "tol": 1e-10, "acceptable_tol": 1e-8,
                                               "max_iter": 500, "sb": "yes"}})
        return self._nlp


_OCPS: dict[tuple[Any, ...], _Ocp] = {}
_COMPILED: dict[tuple[Any, ...], Any] = {}
_BUILD_LOCK = threading.RLock()


def solve_once(ctrl: Any, w: np.ndarray, wref: np.ndarray, lbw: np.ndarray, ubw: np.ndarray,
               qp: str) -> tuple[np.ndarray, str, int]:
    """One solve of an NMPC controller's problem (``nmpc``, ``nmpc_full``): with ``ctrl.solver == "rti"`` the
    compiled real-time iteration through its zero-copy buffers (``ctrl._args`` / ``_ev`` / ``_buf`` / ``_res``,
    set up by :func:`prepare_solver`), else IPOPT (``ctrl._fun``) to convergence.  Returns the new primal
    vector, a status and the iteration count; RuntimeError when the QP or IPOPT fails."""
    if ctrl.solver == "rti":
        for a, v in zip(ctrl._args, (w, ctrl.p, ctrl._wd, wref, lbw, ubw), strict=True):
            a[:] = v  # in place: CasADi holds these buffers
        ctrl._ev()
        if ctrl._buf.ret() != 0:
            raise RuntimeError(f"{qp} returned {ctrl._buf.ret()} (QP not solved)")
        return ctrl._res[0].copy(), "ok", 1
    r = ctrl._fun(x0=w, p=np.concatenate([ctrl.p, ctrl._wd, wref]), lbx=lbw, ubx=ubw, lbg=0.0, ubg=0.0)
    w_new = np.asarray(r["x"], dtype=float).ravel()
    st = ctrl._fun.stats()
    status, iters = str(st.get("return_status", "")), int(st.get("iter_count", 0))
    if not st.get("success", False):
        raise RuntimeError(f"IPOPT: {status}")
    return w_new, status, iters


def ocp_problem(n: int, h_s: float, qp: str, model: OcpModel = SGC_MODEL) -> _Ocp:
    key = (model.name, n, round(h_s, 9), qp)
    if key not in _OCPS:
        _OCPS[key] = _Ocp(n, h_s, qp, model)
    return _OCPS[key]


def cache_dir() -> Path:
    """Where compiled solvers are kept (created on first compile)."""
    env = os.environ.get("FLIGHTSVC_CACHE_DIR")
    if env:
        return Path(env) / "nmpc"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "flightsvc" / "nmpc"


_HPIPM_UNSET = ("  p.hpipm_options.dual_gap_max = 1e15;\n  p.hpipm_options.t_min = 1e-16;\n"
                "  p.hpipm_options.tau_min = 1e-16;\n  p.hpipm_options.lam0_min = 1.0;\n"
                "  p.hpipm_options.t0_min = 1.0;\n  p.hpipm_options.t0_init = 2;\n"
                "  p.hpipm_options.update_fact_exit = 0;\n")


def _patch_hpipm_options(src: str) -> str:
    """CasADi 3.8's generated hpipm call fills ``struct d_ocp_qp_ipm_arg`` field by field but leaves
    ``dual_gap_max``, ``t_min``, ``tau_min``, ``lam0_min``, ``t0_min``, ``t0_init`` and ``update_fact_exit``
    uninitialized (stack garbage: the QP failed or not depending on the heap, e.g. with
    ``MALLOC_PERTURB_=165``).  Zero the struct where it is declared and set those after CasADi's own
    assignments: hpipm's minima (1e-16), no duality-gap exit, ``t0_init=2`` (slacks from primal
    feasibility; the sqrt(mu0) start, 0, failed on a 7 m step in 50 iterations).  A source without the
    known lines is returned unchanged."""
    decl = "  struct casadi_hpipm_prob p;\n"
    i = src.find(decl)
    j = src.find("  p.hpipm_options.lam_min = ")
    if i < 0 or j < i:
        return src
    k = src.index("\n", j) + 1
    return (src[:i + len(decl)] + "  memset(&p, 0, sizeof(p));\n" + src[i + len(decl):k] + _HPIPM_UNSET
            + src[k:])


def _compile(fun: Any, qp: str) -> tuple[Any, str]:
    """``fun`` generated as C, compiled with gcc into the cache (or loaded from it): (external, path)."""
    import casadi as ca

    cg = ca.CodeGenerator("nmpc_rti.c", {"with_header": False})
    cg.add(fun)
    src = _patch_hpipm_options(cg.dump()) if qp == "hpipm" else cg.dump()
    inc = os.path.dirname(ca.__file__)
    flags = ["-O2", "-fPIC", "-shared"]
    libs = (["-I" + os.path.join(inc, "include"), "-L" + inc, "-lhpipm", "-lblasfeo", "-Wl,-rpath," + inc]
            if qp == "hpipm" else [])
    digest = hashlib.sha256("\0".join([src, ca.__version__, *flags, *libs]).encode()).hexdigest()[:20]
    d = cache_dir()
    so = d / f"nmpc_rti_{digest}.so"
    if not so.exists():
        cc = shutil.which("gcc") or shutil.which("cc")
        if cc is None:
            raise RuntimeError("no C compiler (gcc) on PATH")
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=d) as tmp:
            c_file = Path(tmp) / "nmpc_rti.c"
            c_file.write_text(src)
            out = Path(tmp) / so.name
            r = subprocess.run([cc, *flags, str(c_file), "-o", str(out), *libs, "-lm"], capture_output=True,
                               text=True)
            if r.returncode != 0:
                raise RuntimeError(f"gcc failed: {r.stderr.strip().splitlines()[-1:]}")
            os.replace(out, so)  # atomic: a concurrent process sees the whole file or none
    return ca.external("nmpc_rti", str(so)), str(so)


def prepare_solver(n: int = 50, h_s: float = 0.03, qp: str = "hpipm", compiled: bool = True,
                   model: OcpModel = SGC_MODEL) -> tuple[Any, str]:
    """The RTI function for this model and shape (compiled and cached when possible): (function, where).
    ``where`` is the shared library's path, or ``"interpreted"`` when compiling failed or was not asked for."""
    key = (model.name, n, round(h_s, 9), qp + ("+cc" if compiled else ""))
    with _BUILD_LOCK:  # one build per key, also when the warm-up builds in a thread
        return _prepare_locked(key, n, h_s, qp, compiled, model)


def _prepare_locked(key: tuple[Any, ...], n: int, h_s: float, qp: str, compiled: bool,
                    model: OcpModel) -> tuple[Any, str]:
    if key not in _COMPILED:
        ocp = ocp_problem(n, h_s, qp, model)
        where = "interpreted"
        fun = ocp.rti
        if compiled:
            try:
                fun, where = _compile(ocp.rti, qp)
            except (RuntimeError, OSError) as exc:  # no compiler: the same function, interpreted by CasADi
                where = f"interpreted ({str(exc).splitlines()[0][:120]})"
        _COMPILED[key] = (fun, where)
    return _COMPILED[key]


# ------------------------------------------------------------------------------------------ the controller

class Nmpc:
    """Crazyflie SGC NMPC (RTI or IPOPT) at 100 Hz: attitude + thrust to the onboard attitude loop."""

    name = "nmpc"
    command_kind = AttitudeThrust.kind
    rate_hz = 100.0
    PARAMS = (
        Param("solver", str, "rti", "", "rti: one SQP iteration per step; ipopt: solved to convergence (slow)",
              choices=("rti", "ipopt")),
        Param("qp", str, "hpipm", "", "QP solver of the RTI (shipped with casadi)", choices=("hpipm", "qrqp")),
        Param("compile", bool, True, "", "generate C and compile the RTI with gcc (cached on disk)"),
        Param("horizon_s", float, 1.5, "s", "prediction horizon T_p", low=0.0),
        Param("nodes", int, 50, "", "shooting nodes", low=0.0),
        Param("t_phi_s", float, 0.08, "s", "roll response time constant T_phi", low=0.0),
        Param("t_theta_s", float, 0.08, "s", "pitch response time constant T_theta", low=0.0),
        Param("q_diag", tuple, PAPER_Q, "", "state weights x,y,z,vx,vy,vz,phi,theta,psi"),
        Param("r_diag", tuple, PAPER_R, "", "input weights dT,phi_cmd,theta_cmd,psi_dot_cmd"),
        Param("max_tilt_rad", float, math.radians(30.0), "rad", "roll/pitch bound (states and commands)",
              low=0.0),
        Param("attitude_state", str, "auto", "", "roll/pitch of x0: measured (the paper), predicted (the "
              "model's response to the last commands) or auto (measured on a Crazyflie autopilot, else predicted)",
              choices=("auto", "measured", "predicted")),
        Param("time_budget_ms", float, 0.0, "ms", "raise when a step takes longer (0: no budget)", low=0.0,
              low_inclusive=True),
    )

    def __init__(self, profile: Any = None, *, solver: str = "rti", qp: str = "hpipm", compile: bool = True,
                 horizon_s: float = 1.5, nodes: int = 50, t_phi_s: float = 0.08, t_theta_s: float = 0.08,
                 q_diag: Any = PAPER_Q, r_diag: Any = PAPER_R, max_tilt_rad: float = math.radians(30.0),
                 attitude_state: str = "auto", time_budget_ms: float = 0.0) -> None:
        self.vehicle = nominal_vehicle(profile)
        if solver not in ("rti", "ipopt") or qp not in ("hpipm", "qrqp"):
            raise ValueError(f"nmpc: solver must be rti or ipopt and qp hpipm or qrqp, got {solver!r}, {qp!r}")
        self.solver, self.qp, self.compiled = str(solver), str(qp), bool(compile)
        self.n = int(nodes)
        if self.n < 2 or not (horizon_s > 0.0):
            raise ValueError(f"nmpc: nodes must be >= 2 and horizon_s > 0, got {nodes}, {horizon_s}")
        self.horizon_s = float(horizon_s)
        self.h_s = self.horizon_s / self.n
        self.t_phi_s, self.t_theta_s = float(t_phi_s), float(t_theta_s)
        q, r = np.asarray(q_diag, float).ravel(), np.asarray(r_diag, float).ravel()
        if q.shape != (NX,) or r.shape != (NU,) or np.any(q < 0) or np.any(r <= 0):
            raise ValueError(f"nmpc: q_diag needs 9 weights >= 0 and r_diag 4 weights > 0, got {q_diag!r}, "
                             f"{r_diag!r}")
        self.q_diag, self.r_diag = q, r
        self.max_tilt_rad = float(max_tilt_rad)
        self.time_budget_ms = float(time_budget_ms)
        if attitude_state not in ("auto", "measured", "predicted"):
            raise ValueError(f"nmpc: attitude_state must be auto, measured or predicted, got {attitude_state!r}")
        if attitude_state == "auto":
            kind = getattr(getattr(profile, "autopilot", None), "kind", "crazyflie")
            attitude_state = "measured" if kind == "crazyflie" else "predicted"
        self.attitude_state = str(attitude_state)
        self.preview = PreviewRequest(step_s=self.h_s, count=self.n + 1)
        m = self.vehicle.mass_kg
        self.p = np.array([m, self.t_phi_s, self.t_theta_s])
        self._xi, self._ui = stage_slices(self.n)
        self._box = np.array([_POS_BOX_M] * 3 + [_VEL_BOX_M_S] * 3 + [self.max_tilt_rad] * 2 + [_YAW_BOX_RAD])
        # the cost's diagonal over w: h (Q, R) per stage, Q on the last node
        self._wd = np.concatenate([np.tile(np.concatenate([q * self.h_s, r * self.h_s]), self.n), q])
        lbu = np.array([-m * GRAVITY_M_S2, -self.max_tilt_rad, -self.max_tilt_rad, -MAX_YAW_RATE_RAD_S])
        ubu = np.array([self.vehicle.max_total_thrust_n - m * GRAVITY_M_S2, self.max_tilt_rad, self.max_tilt_rad,
                        MAX_YAW_RATE_RAD_S])
        self._lbw, self._ubw = np.zeros(len(self._wd)), np.zeros(len(self._wd))
        self._lbw[self._ui], self._ubw[self._ui] = lbu, ubu
        # The iterate, reference, bounds and solution as (n + 1, 13) stage rows [x_k u_k] (the last row's
        # inputs are padding): w = the first nw entries of each, read and written in place by the compiled
        # RTI (zero-copy buffers, see prepare) and sliced per node without gathering.
        self._nw = len(self._wd)
        rows = (self.n + 1, NX + NU)
        self._W, self._WR, self._LB, self._UB, self._WS, self._WD = (np.zeros(rows) for _ in range(6))
        self._wd_flat = self._WD.reshape(-1)[:self._nw]
        self._wd_flat[:] = self._wd
        self._LB.reshape(-1)[:self._nw] = self._lbw
        self._UB.reshape(-1)[:self._nw] = self._ubw
        self._LB[1:, IPHI:IPSI] = -self.max_tilt_rad
        self._UB[1:, IPHI:IPSI] = self.max_tilt_rad
        self._pred_nwu: np.ndarray | None = None
        self._fun: Any = None
        self._buf: Any = None
        self._ev: Any = None
        self._args: list[np.ndarray] = []
        self._res: list[np.ndarray] = []
        self._where = ""
        self._w: np.ndarray | None = None
        self._yaw_sp = 0.0
        self._last: dict[str, Any] = {}

    # -- preparation (the only place that may compile or read the disk cache)
    def prepare(self) -> None:
        """Build (and for ``rti`` compile or load) the solver; the first reset/step does it when not done."""
        if self._fun is not None:
            return
        if self.solver == "rti":
            self._fun, self._where = prepare_solver(self.n, self.h_s, self.qp, self.compiled)
            # zero-copy calls: CasADi reads and writes these arrays in place (converting numpy arguments
            # costs several times the solve)
            self._buf, self._ev = self._fun.buffer()
            nw = self._nw
            self._args = [self._W.reshape(-1)[:nw], self.p, self._wd_flat, self._WR.reshape(-1)[:nw],
                          self._LB.reshape(-1)[:nw], self._UB.reshape(-1)[:nw]]
            self._res = [self._WS.reshape(-1)[:nw]] + [np.zeros(self._fun.nnz_out(i))
                                                       for i in range(1, self._fun.n_out())]
            for i, a in enumerate(self._args):
                self._buf.set_arg(i, memoryview(a))
            for i, a in enumerate(self._res):
                self._buf.set_res(i, memoryview(a))
        else:
            self._fun, self._where = ocp_problem(self.n, self.h_s, self.qp).nlp(), "ipopt"

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.prepare()
        self._w = None
        self._pred_nwu = None
        yaw = float(quat_to_euler(np.asarray(state.q_frd2ned, float))[2])
        self._yaw_sp = -yaw if math.isfinite(yaw) else 0.0  # NWU yaw
        self._last = {}

    # -- frames
    @staticmethod
    def paper_state(state: VehicleState) -> np.ndarray:
        """The measured state in the paper's frames (NWU position/velocity, FLU -> NWU ZYX angles)."""
        x = np.empty(NX)
        x[0:3] = state.pos_ned_m
        x[3:6] = state.vel_ned_m_s
        x[0:6] = ned_rows_to_nwu(x[0:6].reshape(2, 3)).ravel()
        x[6:9] = euler_frd_ned_to_flu_nwu(*quat_to_euler(np.asarray(state.q_frd2ned, float)))
        return x

    def _reference_rows(self, reference: Reference, preview: ReferencePreview | None, psi0: float) -> np.ndarray:
        """x_ref over the n + 1 nodes (9 columns, paper frames), yaw unwrapped around ``psi0``."""
        n1 = self.n + 1
        if preview is not None and len(preview) == n1:
            pos, vel, yaw = preview.pos_ned_m, preview.vel_ned_m_s, np.asarray(preview.yaw_rad, float)
        else:  # no preview: the reference moved on at its velocity
            t = np.arange(n1)[:, None] * self.h_s
            vel = np.tile(np.asarray(reference.vel_ned_m_s, float), (n1, 1))
            pos = np.asarray(reference.pos_ned_m, float) + t * vel
            yaw = np.full(n1, float(reference.yaw_rad)) + t[:, 0] * float(reference.yaw_rate_rad_s)
        ref = np.zeros((n1, NX))
        ref[:, 0:3] = pos
        ref[:, 3:6] = vel
        ref[:, 0:6] = ned_rows_to_nwu(ref[:, 0:6].reshape(2 * n1, 3)).reshape(n1, 6)
        psi = -yaw  # NWU yaw (euler_frd_ned_to_flu_nwu on yaw alone)
        ref[:, IPSI] = psi0 + np.remainder(psi - psi0 + math.pi, 2.0 * math.pi) - math.pi
        return ref

    def _warm_start(self, x0: np.ndarray, dt_s: float) -> None:
        """The previous solution shifted by ``dt_s`` (linear interpolation between nodes, the end held) into
        the iterate ``_W``; the measured state on every node and zero inputs when there is none."""
        W, n = self._W, self.n
        if self._w is None:
            W[:] = 0.0
            W[:, :NX] = x0
            return
        X, U = self._WS[:, :NX], self._WS[:n, NX:]
        s = min(max(dt_s / self.h_s, 0.0), 1.0) if math.isfinite(dt_s) else 0.0
        W[:n, :NX] = (1.0 - s) * X[:-1] + s * X[1:]
        W[n, :NX] = X[n]
        W[:n - 1, NX:] = (1.0 - s) * U[:-1] + s * U[1:]
        W[n - 1, NX:] = U[n - 1]

    def step(self, state: VehicleState, reference: Reference, dt_s: float,
             preview: ReferencePreview | None = None) -> AttitudeThrust:
        self.prepare()
        x0 = self.paper_state(state)
        ref = self._reference_rows(reference, preview, x0[IPSI] if math.isfinite(x0[IPSI]) else 0.0)
        # one sum: a NaN or inf anywhere propagates
        if not math.isfinite(float(x0.sum() + ref.sum() + np.sum(state.rates_frd_rad_s))):
            self._last = {"solver_status": "bad_input", "solver_iterations": 0, "solve_us": 0.0}
            nan = float("nan")
            return AttitudeThrust(np.full(4, nan), nan, nan)
        self._warm_start(x0, dt_s)
        W, LB, UB = self._W, self._LB, self._UB
        if self.attitude_state == "predicted" and self._w is not None:
            x0[IPHI:IPSI] = W[0, IPHI:IPSI]  # roll/pitch from the model's own response
        self._WR[:, :NX] = ref
        # boxes: the free states within a far box around x0, roll/pitch within the bound (set once), x0 fixed
        LB[:, 0:IPHI] = x0[0:IPHI] - self._box[0:IPHI]
        UB[:, 0:IPHI] = x0[0:IPHI] + self._box[0:IPHI]
        LB[:, IPSI] = x0[IPSI] - self._box[IPSI]
        UB[:, IPSI] = x0[IPSI] + self._box[IPSI]
        LB[0, :NX] = x0  # node 0 comes first in w
        UB[0, :NX] = x0
        # the guess inside the box (a measured tilt above the bound stays only on node 0)
        np.minimum(np.maximum(W, LB, out=W), UB, out=W)
        t0 = time.perf_counter()
        try:
            status, iters = self._solve()
        except RuntimeError as exc:
            self._w = None  # the next step starts cold
            raise RuntimeError(f"nmpc: {self.solver}/{self.qp} solver failed: "
                               f"{str(exc).strip().splitlines()[-1][:200]}") from None
        solve_us = (time.perf_counter() - t0) * 1e6
        w_new = self._WS.reshape(-1)[:self._nw]
        if not math.isfinite(float(w_new.sum())):
            self._w = None
            raise RuntimeError(f"nmpc: {self.solver}/{self.qp} solver returned a non-finite solution")
        self._w = w_new
        u0 = self._WS[0, NX:]
        m = self.vehicle.mass_kg
        thrust_n = float(u0[0] + m * GRAVITY_M_S2)
        psi_rate = float(u0[3])
        if math.isfinite(dt_s) and dt_s > 0.0:
            self._yaw_sp += psi_rate * dt_s
        lead = (self._yaw_sp - x0[IPSI] + math.pi) % (2.0 * math.pi) - math.pi
        self._yaw_sp = x0[IPSI] + min(max(lead, -YAW_SP_LEAD_RAD), YAW_SP_LEAD_RAD)
        roll, pitch, yaw = euler_flu_nwu_to_frd_ned(float(u0[1]), float(u0[2]), self._yaw_sp)
        q = euler_to_quat(roll, pitch, yaw)
        # the log's entries are built when asked (internals: the runner calls it after the setpoint is out)
        self._pred_nwu = self._WS[:, 0:3].copy()
        self._last = {
            "solver_status": status, "solver_iterations": iters, "solve_us": solve_us,
            "u_paper": u0.copy(), "thrust_n": thrust_n, "pos_err_ned_m": (
                np.asarray(reference.pos_ned_m, float) - np.asarray(state.pos_ned_m, float)),
        }
        if self.time_budget_ms > 0.0 and solve_us > 1000.0 * self.time_budget_ms:
            raise RuntimeError(f"nmpc: step took {solve_us / 1000.0:.1f} ms, over its {self.time_budget_ms:g} ms "
                               "budget")
        return AttitudeThrust(q, thrust_n, -psi_rate)

    def _solve(self) -> tuple[str, int]:
        """One solve on ``_W`` / ``_WR`` / ``_LB`` / ``_UB`` into ``_WS``: the compiled RTI through its
        zero-copy buffers, or IPOPT to convergence; (status, iterations), RuntimeError on a failure."""
        if self.solver == "rti":
            self._ev()
            if self._buf.ret() != 0:
                raise RuntimeError(f"{self.qp} returned {self._buf.ret()} (QP not solved)")
            return "ok", 1
        nw = self._nw
        w_new, status, iters = solve_once(self, self._W.reshape(-1)[:nw].copy(), self._WR.reshape(-1)[:nw].copy(),
                                          self._LB.reshape(-1)[:nw].copy(), self._UB.reshape(-1)[:nw].copy(),
                                          self.qp)
        self._WS.reshape(-1)[:nw] = w_new
        return status, iters

    def solution(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The last solution in the paper's frames: states (n + 1, 9) and inputs (n, 4)."""
        if self._w is None:
            return None
        return self._w[self._xi].copy(), self._w[self._ui].copy()

    def internals(self) -> Mapping[str, Any]:
        d = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in self._last.items()}
        if self._pred_nwu is not None and "u_paper" in d:
            d["predicted_pos_ned_m"] = nwu_rows_to_ned(self._pred_nwu).tolist()
        return jsonable(d)

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "solver": self.solver, "qp": self.qp, "compile": self.compiled,
                "horizon_s": self.horizon_s, "nodes": self.n, "t_phi_s": self.t_phi_s, "t_theta_s": self.t_theta_s,
                "q_diag": self.q_diag.tolist(), "r_diag": self.r_diag.tolist(), "max_tilt_rad": self.max_tilt_rad,
                "time_budget_ms": self.time_budget_ms, "attitude_state": self.attitude_state, "mass_kg": self.vehicle.mass_kg,
                "max_total_thrust_n": self.vehicle.max_total_thrust_n, "solver_build": self._where}


PLUGINS = (PluginInfo("controller", Nmpc.name, Nmpc, Nmpc.PARAMS,
                      "Crazyflie SGC nonlinear MPC (CasADi RTI, hpipm), attitude + thrust at 100 Hz"),)
