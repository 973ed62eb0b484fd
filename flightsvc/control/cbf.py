"""``cbf``: the CBF-QP paper's safety filter (seed ``smc-backstepping-cbf-qp.txt``): keeps the vehicle out of
the world's obstacles (``firmware_profiles.world``) by correcting the force a controller asks for.

Barrier of one spherical obstacle (centre ``p_c``, radius ``r_0``), with the velocity for relative degree one::

    h1(p, v) = |p - p_c|^2 - r_0^2 - delta_0^2 - v^T v

and the condition ``h1' + gamma h1 >= 0``, with the disturbance bounded by Young's inequality
(``-2 v^T d_p >= -c3 |v|^2 - |d_p|^2 / c3``)::

    Psi(F) = 2 v^T (p - p_c) - 2 v^T (F/m - g e3) - c3 |v|^2 - d_bar^2 / c3 + gamma h1  >=  0

``F* = argmin 1/2 |F - F_norm|^2`` subject to it; for one obstacle the closed form (the paper's)::

    F_safe = m v / (2 |v|^2) Psi(F_norm)   if Psi(F_norm) < 0,   else 0;     F = F_norm + F_safe

Several obstacles and input bounds: the same objective with one row ``(2 v / m)^T F <= b_i`` per obstacle
and the box ``F_lo <= F <= F_hi`` (horizontal ``|F_n|, |F_e| <= max_force_n sin(max_tilt_rad)``, vertical
thrust in ``[0, max_force_n]``), solved by a compiled dual active-set method (``qp_solver="active_set"``,
default: Goldfarb-Idnani, ``_kernels/qp.py``; rows and solve in one call, ``_kernels/cbf.py``) or by OSQP
(``qp_solver="osqp"``, the readable form: set up once per obstacle count, then updated; polished).  Both
end on the optimal active set, so they equal the closed form when one obstacle row is the only active
constraint (tested), and each other (tested, 1e-6).
``solver="auto"`` (default) takes the closed form when there is one obstacle, no ECBF row and its result is
inside the box, the QP otherwise; ``"closed_form"`` / ``"qp"`` force one.

Beyond the paper (``ecbf=true``, the default; ``ecbf=false`` is the paper's filter): h1 constrains F only
through ``v`` (``g = 2 v / m``), so when the nominal controller pushes the vehicle slowly into an obstacle
(the reference lies beyond it) the correction ``m v Psi / (2 |v|^2)`` grows without bound along a vanishing
``v``, is cut by the input box, and the vehicle creeps in (random scenes, smc_backstepping: 2 collisions in
3, measured).  The QP then also takes the exponential CBF of ``h0 = |p - p_c|^2 - r^2`` (relative degree two,
``h0'' + kd h0' + kp h0 >= 0``; Nguyen & Sreenath, ACC 2016), whose row ``-(2/m) (p - p_c)^T F <= b`` never
vanishes.  Its gains: k_p 1 /s^2, k_d 2 /s in force mode, 2 and 3 in acceleration mode (overdamped, slower than
the attitude loop and rotors the CBF ignores; with 4 and 4 a random scene still came 0.002 m into a sphere,
and in force mode with 2 and 3 one of 200 still did with the thrust stage below; measured,
docs/replication_cbf_paper.md); the thrust bound (0.8 x the vehicle's maximum, leaving the attitude loop
torque) is the default.

Realized force (``realized=true``, the default; force mode; not in the paper): the CBF assumes the force F*
acts at once, but the vehicle realizes ``T t`` -- the commanded thrust along its *current* thrust axis t,
while the attitude loop turns t towards F*.  In the random scenes that lag was the collisions: a large
sideways F_norm had tilted the vehicle towards a sphere, the filter's F* pointed away, and for the steps the
attitude needed to turn (torques and motors saturated) the full thrust pushed the vehicle in.  So after the
controller's thrust + torques, the thrust is clipped to the interval for which ``T t`` keeps the same rows
(:func:`realized_thrust_interval_n`; the ECBF rows alone when h1's disagree with them), the attitude being a
state within the step as in the altitude band's ECBF (``safety.py``).  ``realized=false`` is the paper's
filter, which only corrects F.

Frames: the paper writes ``F/m - g e3`` in its z-up world; here everything is NED (``F/m + g e_down``), the
same inequality (it only involves inner products of world vectors, so no frame conversion is needed).

Choices where the paper is silent (said here):

* ``d_bar`` (not in Table 1): 0.35 m/s^2, the norm bound of the paper's ``d_p`` (components <= 0.2).
* At ``|v| -> 0`` the condition does not depend on F (``h1`` has relative degree one only through v): below
  ``1e-6 m/s`` the row is dropped (nothing the force can do; ``h1 >= 0`` there anyway unless the vehicle is
  within ``d_bar^2 / (c3 gamma)`` of the surface).  An infeasible QP (the box and a row disagree) keeps the
  force of the tightest row alone, clipped to the box, and says so in the internals (``status``).
* Boxes and cylinders enter as their bounding spheres (the paper's barrier is a sphere's); ``margin_m``
  inflates every radius: by default 0.2 m in force mode (the paper's F acts at once; the vehicle's force
  follows the attitude loop and the rotors, and the state is an estimate that reaches the service over
  MAVLink: smaller margins let random scenes with sensor noise on come into spheres, see
  docs/replication_cbf_paper.md) and 0.15 m in acceleration mode.
  ``margin_m=0`` is the paper's filter as written (the replication uses it, with the exact state).

Which controllers (``Filtered`` calls :meth:`CbfFilter.bind`):

* **force mode** -- a controller with a force stage (``nominal_force_ned_n`` + ``command_for_force``:
  ``smc_backstepping``): its F_norm is corrected on the vehicle's estimated state, as in the paper.
* **acceleration-setpoint mode** -- any other controller of a thrust + torques, attitude or position command
  (``lqi``, ``lqr``, ``mpc``, the PX4 baseline, ...): the filter runs the CBF on a *virtual* point mass that
  follows the trajectory (``a_n = a_ref + kp (p_ref - p_s) + kd (v_ref - v_s)``, integrated exactly), and the
  controller tracks that safe reference (its position, velocity and acceleration feed-forward; the PX4
  baseline sends them as the position target).  The barrier then holds for the virtual point exactly; the
  vehicle keeps its own tracking error from it, which ``margin_m`` (default 0.15 m in this mode) covers.
  A body-rates controller is refused (the kinds check).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned
from firmware_profiles.specs import Param, PluginInfo

from ._kernels import cbf as _k
from .base import AttitudeThrust, Command, PositionTarget, Reference, ThrustTorques, VehicleState
from .cascade import plain
from .model import nominal_vehicle

TABLE1_CBF = {"gamma": 5.0, "c3": 5.0, "delta_0": 0.0}
"""The paper's Table 1 (filter part)."""
D_BAR_M_S2 = 0.35
"""|d_p| <= sqrt(3) * 0.2 = 0.346 m/s^2 for the paper's d_p."""
E_DOWN = np.array([0.0, 0.0, 1.0])
V_MIN_M_S = 1e-6
QP_SOLVERS = ("active_set", "osqp")
ECBF_GAINS_FORCE = (1.0, 2.0)
"""(k_p 1/s^2, k_d 1/s) of the ECBF rows in force mode (module doc: why not 2 / 3)."""
ECBF_GAINS_ACCELERATION = (2.0, 3.0)


def spheres_of(world: Any, margin_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(centres (n, 3) NED m, radii (n,) m) of the world's obstacles (bounding spheres), + margin_m."""
    obs = tuple(getattr(world, "obstacles", ()) or ())
    if not obs:
        return np.zeros((0, 3)), np.zeros(0)
    c = np.array([o.center_ned_m for o in obs], dtype=float)
    r = np.array([o.bounding_radius_m() for o in obs], dtype=float) + float(margin_m)
    return c, r


def barrier_rows(p: np.ndarray, v: np.ndarray, centres: np.ndarray, radii: np.ndarray, *, mass_kg: float,
                 gamma: float, c3: float, delta_0: float, d_bar: float) -> tuple[np.ndarray, np.ndarray,
                                                                                np.ndarray]:
    """For each obstacle: ``h1``, and the row ``g^T F <= b`` of ``Psi(F) >= 0`` (``g = 2 v / m`` for all).
    Returns (h1 (n,), g (3,), b (n,)), with ``Psi(F) = b - g^T F``."""
    d = p - centres                                        # (n, 3)
    vv = float(v @ v)
    h1 = np.einsum("ij,ij->i", d, d) - radii * radii - delta_0 * delta_0 - vv
    b = 2.0 * (d @ v) - 2.0 * GRAVITY_M_S2 * float(v[2]) - c3 * vv - d_bar * d_bar / c3 + gamma * h1
    return h1, (2.0 / mass_kg) * v, b


def ecbf_rows(p: np.ndarray, v: np.ndarray, centres: np.ndarray, radii: np.ndarray, *, mass_kg: float,
              kp_s2: float, kd_s: float, d_bar: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exponential CBF of ``h0 = |p - p_c|^2 - r^2`` (relative degree two; Nguyen & Sreenath, ACC 2016):
    ``h0'' + kd h0' + kp h0 >= 0`` with ``h0'' = 2|v|^2 + 2 (p - p_c)^T (F/m + g e_down + d)`` and
    ``2 (p - p_c)^T d >= -2 |p - p_c| d_bar``, as rows ``G_i^T F <= b_i``.  Returns (h0, G (n, 3), b)."""
    d = p - centres
    h0 = np.einsum("ij,ij->i", d, d) - radii * radii
    G = (-2.0 / mass_kg) * d
    b = (2.0 * float(v @ v) + 2.0 * GRAVITY_M_S2 * d[:, 2] + 2.0 * kd_s * (d @ v) + kp_s2 * h0
         - 2.0 * d_bar * np.linalg.norm(d, axis=1))
    return h0, G, b


def realized_thrust_interval_n(p: np.ndarray, v: np.ndarray, thrust_dir_ned: np.ndarray, centres: np.ndarray,
                               radii: np.ndarray, *, mass_kg: float, gamma: float, c3: float, delta_0: float,
                               d_bar: float, ecbf: bool, kp_s2: float, kd_s: float, max_thrust_n: float
                               ) -> tuple[float, float, bool]:
    """The collective thrusts T for which the force the vehicle *realizes* now, ``T t`` (``t`` the unit
    thrust direction of the current attitude, NED), keeps every barrier row (h1's, and the ECBF rows with
    ``ecbf``): each row ``A_i^T (T t) <= b_i`` bounds T from one side.  Returns (lo, hi, feasible); when the
    rows disagree, the interval of the ECBF rows alone (the position barrier first), and if that is empty
    too, its midpoint as both ends (feasible False)."""
    G1 = np.zeros((0, 3))
    b1 = np.zeros(0)
    if float(v @ v) >= V_MIN_M_S * V_MIN_M_S:
        _, g, b = barrier_rows(p, v, centres, radii, mass_kg=mass_kg, gamma=gamma, c3=c3, delta_0=delta_0,
                               d_bar=d_bar)
        G1, b1 = g[None, :], np.array([float(b.min())])
    G2, b2 = np.zeros((0, 3)), np.zeros(0)
    if ecbf:
        _, G2, b2 = ecbf_rows(p, v, centres, radii, mass_kg=mass_kg, kp_s2=kp_s2, kd_s=kd_s, d_bar=d_bar)

    def interval(G: np.ndarray, b: np.ndarray) -> tuple[float, float]:
        a = G @ thrust_dir_ned
        up = a > 1e-12
        dn = a < -1e-12
        hi = float(np.min(b[up] / a[up])) if up.any() else max_thrust_n
        lo = float(np.max(b[dn] / a[dn])) if dn.any() else 0.0
        return max(lo, 0.0), min(hi, max_thrust_n)

    lo, hi = interval(np.vstack([G1, G2]), np.concatenate([b1, b2]))
    if lo <= hi:
        return lo, hi, True
    lo, hi = interval(G2, b2)
    if lo <= hi:
        return lo, hi, False
    mid = min(max(0.5 * (lo + hi), 0.0), max_thrust_n)
    return mid, mid, False


def closed_form_force(p: Any, v: Any, centre: Any, radius: float, force_norm_ned_n: Any, *, mass_kg: float,
                      gamma: float, c3: float, delta_0: float, d_bar: float) -> tuple[np.ndarray, float]:
    """The paper's F = F_norm + F_safe for one sphere: ``F_safe = m v Psi / (2 |v|^2)`` when ``Psi < 0``.
    Returns (F (3,), Psi(F_norm))."""
    p, v, pc, Fn = (np.asarray(x, dtype=float) for x in (p, v, centre, force_norm_ned_n))
    m, g = mass_kg, GRAVITY_M_S2
    h1 = float((p - pc) @ (p - pc)) - radius * radius - delta_0 * delta_0 - float(v @ v)
    a = Fn / m + g * E_DOWN                                # the paper's F/m - g e3, in NED
    Psi = 2.0 * float(v @ (p - pc)) - 2.0 * float(v @ a) - c3 * float(v @ v) - d_bar * d_bar / c3 + gamma * h1
    vv = float(v @ v)
    if Psi >= 0.0 or vv < V_MIN_M_S * V_MIN_M_S:
        return Fn.copy(), Psi
    return Fn + (m * Psi / (2.0 * vv)) * v, Psi


class ForceQp:
    """``min 1/2 |F - F_n|^2`` s.t. ``G_i^T F <= b_i`` (n rows) and ``lo <= F <= hi``, with OSQP (one
    problem per row count, updated in place)."""

    def __init__(self, n_rows: int, lo: np.ndarray, hi: np.ndarray) -> None:
        import osqp
        import scipy.sparse as sp

        self.n = int(n_rows)
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        # A = [[G (n x 3, dense)], [I3]], column-major with every entry of G structural
        rows, cols, vals = [], [], []
        for j in range(3):
            for i in range(self.n):
                rows.append(i)
                cols.append(j)
                vals.append(1.0)
            rows.append(self.n + j)
            cols.append(j)
            vals.append(1.0)
        A = sp.csc_matrix((vals, (rows, cols)), shape=(self.n + 3, 3))
        A.sort_indices()
        self._A_data = np.array(A.data, dtype=float)
        # positions of G's entries in A.data: column j holds rows 0..n-1 then the identity row
        self._g_pos = np.array([[j * (self.n + 1) + i for j in range(3)] for i in range(self.n)], dtype=int)
        self._l = np.concatenate([np.full(self.n, -np.inf), self.lo])
        self._u = np.concatenate([np.zeros(self.n), self.hi])
        self.prob = osqp.OSQP()
        self.prob.setup(sp.csc_matrix(np.eye(3)), np.zeros(3), A, self._l, self._u, verbose=False,
                        eps_abs=1e-6, eps_rel=1e-6, polishing=True, max_iter=4000, warm_starting=True)
        self.last_status = ""
        self.last_iterations = 0

    def solve(self, G: np.ndarray, b: np.ndarray, force_norm: np.ndarray) -> np.ndarray | None:
        """``G``: (n, 3) rows (or one (3,) row for all), ``b``: (n,)."""
        data = self._A_data
        G = np.broadcast_to(np.asarray(G, dtype=float), (self.n, 3))
        for i in range(self.n):
            data[self._g_pos[i]] = G[i]
        self._u[: self.n] = b
        self.prob.update(q=-force_norm, u=self._u, Ax=data)
        res = self.prob.solve(raise_error=False)
        self.last_status = str(res.info.status)
        self.last_iterations = int(res.info.iter)
        if res.x is None or not np.all(np.isfinite(res.x)) or "solved" not in self.last_status.lower() \
                or "inaccurate" in self.last_status.lower():
            return None
        return np.asarray(res.x, dtype=float)


class CbfFilter:
    """The CBF-QP paper's obstacle filter (see the module doc): force mode or acceleration-setpoint mode."""

    name = "cbf"
    command_kinds = frozenset({ThrustTorques.kind, AttitudeThrust.kind, PositionTarget.kind})

    def __init__(self, profile: Any = None, *, gamma: float = TABLE1_CBF["gamma"], c3: float = TABLE1_CBF["c3"],
                 delta_0: float = TABLE1_CBF["delta_0"], d_bar: float = D_BAR_M_S2, solver: str = "auto",
                 margin_m: float | None = None, max_force_n: float | None = None, max_tilt_rad: float = 1.0,
                 kp_s2: float = 4.0, kd_s: float = 4.0, ecbf: bool = True, ecbf_kp_s2: float | None = None,
                 ecbf_kd_s: float | None = None, qp_solver: str = "active_set", realized: bool = True,
                 world: Any = None) -> None:
        if solver not in ("auto", "closed_form", "qp"):
            raise ValueError(f"cbf: solver={solver!r} must be auto, closed_form or qp")
        if qp_solver not in QP_SOLVERS:
            raise ValueError(f"cbf: qp_solver={qp_solver!r} must be one of {', '.join(QP_SOLVERS)}")
        self.qp_solver = qp_solver
        self.realized = bool(realized)
        for key, val in (("gamma", gamma), ("c3", c3), ("kp_s2", kp_s2), ("kd_s", kd_s)):
            if not (math.isfinite(float(val)) and float(val) > 0.0):
                raise ValueError(f"cbf: {key}={val} must be a positive number")
        veh = nominal_vehicle(profile)
        self.mass_kg = veh.mass_kg
        self.gamma, self.c3, self.delta_0, self.d_bar = float(gamma), float(c3), float(delta_0), float(d_bar)
        self.solver = solver
        self.margin_arg = margin_m
        self.max_force_n = float(0.8 * veh.max_total_thrust_n if max_force_n is None else max_force_n)
        self.ecbf = bool(ecbf)
        self.ecbf_args = (ecbf_kp_s2, ecbf_kd_s)
        self._set_ecbf_gains(force_mode=True)
        self.max_tilt_rad = float(max_tilt_rad)
        h = self.max_force_n * math.sin(self.max_tilt_rad)
        self.max_thrust_n = float(veh.max_total_thrust_n)
        self.lo = np.array([-h, -h, -self.max_force_n])
        self.hi = np.array([h, h, 0.0])
        self.kp_s2, self.kd_s = float(kp_s2), float(kd_s)
        self.world = world
        self.mode = "force"
        self.margin_m = 0.0 if margin_m is None else float(margin_m)
        self._set_world()
        self._qp: ForceQp | None = None
        self._p_s = np.zeros(3)
        self._v_s = np.zeros(3)
        self._virtual_started = False
        self.acted_steps = 0
        self._last: dict[str, Any] = {"acted": False}

    def _set_ecbf_gains(self, force_mode: bool) -> None:
        kp0, kd0 = ECBF_GAINS_FORCE if force_mode else ECBF_GAINS_ACCELERATION
        kp, kd = self.ecbf_args
        self.ecbf_kp_s2 = float(kp0 if kp is None else kp)
        self.ecbf_kd_s = float(kd0 if kd is None else kd)

    def _set_world(self) -> None:
        self.centres, self.radii = spheres_of(self.world, self.margin_m)
        self.centres = np.ascontiguousarray(self.centres, dtype=float)
        self._par = np.zeros(_k.PAR_N)
        self._par[[_k.PAR_MASS, _k.PAR_GAMMA, _k.PAR_C3, _k.PAR_DELTA0, _k.PAR_DBAR, _k.PAR_ECBF, _k.PAR_EKP,
                   _k.PAR_EKD]] = (self.mass_kg, self.gamma, self.c3, self.delta_0, self.d_bar, float(self.ecbf),
                                   self.ecbf_kp_s2, self.ecbf_kd_s)
        self._par_h1 = self._par.copy()  # the closed form's box fallback: h1 rows only
        self._par_h1[_k.PAR_ECBF] = 0.0
        self._out, self._info = np.zeros(3), np.zeros(_k.INFO_N)

    # ------------------------------------------------------------------ composition
    def bind(self, controller: Any) -> None:
        """Choose the mode for ``controller`` (``Filtered`` calls this once)."""
        has_force = callable(getattr(controller, "nominal_force_ned_n", None)) and \
            callable(getattr(controller, "command_for_force", None))
        self.mode = "force" if has_force else "acceleration"
        self.margin_m = (0.2 if has_force else 0.15) if self.margin_arg is None else float(self.margin_arg)
        self._set_ecbf_gains(has_force)
        self._set_world()

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.acted_steps = 0
        self._last = {"acted": False}
        self._virtual_started = False
        if reference is not None:
            self._p_s = np.array(reference.pos_ned_m, dtype=float)
            self._v_s = np.array(reference.vel_ned_m_s, dtype=float)
            self._virtual_started = True

    # ------------------------------------------------------------------ the CBF itself
    def safe_force(self, p: np.ndarray, v: np.ndarray, force_norm: np.ndarray) -> np.ndarray:
        """F* for the state (p, v) and the nominal force (NED, N); records the internals."""
        t0 = time.perf_counter()
        n = len(self.radii)
        if n == 0:
            self._last = {"acted": False, "mode": self.mode}
            return force_norm
        if n == 1 and not self.ecbf and self.solver != "qp":
            return self._closed_form_one(p, v, force_norm, t0)
        if self.qp_solver == "active_set" and self.solver != "closed_form":
            return self._qp_compiled(p, v, force_norm, t0, self._par)
        info: dict[str, Any] = {"acted": False, "mode": self.mode}
        h1, g, b = barrier_rows(p, v, self.centres, self.radii, mass_kg=self.mass_kg, gamma=self.gamma,
                                c3=self.c3, delta_0=self.delta_0, d_bar=self.d_bar)
        psi = b - float(g @ force_norm)
        k = int(np.argmin(psi))
        info.update({"h1_min": float(h1.min()), "psi_min": float(psi[k]), "tightest": k})
        vv = float(v @ v)
        moving = vv >= V_MIN_M_S * V_MIN_M_S
        G, B = (np.broadcast_to(g, (n, 3)), b) if moving else (np.zeros((0, 3)), np.zeros(0))
        if self.ecbf:
            h0, G2, b2 = ecbf_rows(p, v, self.centres, self.radii, mass_kg=self.mass_kg, kp_s2=self.ecbf_kp_s2,
                                   kd_s=self.ecbf_kd_s, d_bar=self.d_bar)
            G, B = np.vstack([G, G2]), np.concatenate([B, b2])
            info["h0_min"] = float(h0.min())
        out = force_norm
        if len(B) and float(np.min(B - G @ force_norm)) < 0.0:
            cf = force_norm + (self.mass_kg * float(psi[k]) / (2.0 * vv)) * v if moving and psi[k] < 0.0 \
                else force_norm  # the paper's correction for the tightest h1 row alone
            use_cf = self.solver == "closed_form" or (
                self.solver == "auto" and n == 1 and not self.ecbf and bool(np.all(cf >= self.lo))
                and bool(np.all(cf <= self.hi)))
            if use_cf:
                out, info["solver"] = cf, "closed_form"
            else:
                if self._qp is None or self._qp.n != len(B):
                    self._qp = ForceQp(len(B), self.lo, self.hi)
                x = self._qp.solve(G, B, force_norm)
                info["solver"], info["status"] = "qp", self._qp.last_status
                info["qp_iterations"] = self._qp.last_iterations
                out = x if x is not None else np.clip(cf, self.lo, self.hi)
            info["acted"] = True
            self.acted_steps += 1
        info["solve_us"] = (time.perf_counter() - t0) * 1e6
        info["acted_steps"] = self.acted_steps
        self._last = info
        return out

    def _qp_compiled(self, p: np.ndarray, v: np.ndarray, Fn: np.ndarray, t0: float, par: np.ndarray,
                     info: dict[str, Any] | None = None) -> np.ndarray:
        """The QP path above (same rows, box, fallback) in one compiled call (``_kernels.cbf``)."""
        try:
            st = _k.cbf_force_qp(p, v, Fn, self.centres, self.radii, par, self.lo, self.hi, self._out, self._info)
        except TypeError:  # not C-contiguous float64: converted
            p, v, Fn = (np.ascontiguousarray(x, dtype=float) for x in (p, v, Fn))
            st = _k.cbf_force_qp(p, v, Fn, self.centres, self.radii, par, self.lo, self.hi, self._out, self._info)
        fi = self._info
        if info is None:
            info = {"acted": False, "mode": self.mode, "h1_min": float(fi[_k.INFO_H1_MIN]),
                    "psi_min": float(fi[_k.INFO_PSI_MIN]), "tightest": int(fi[_k.INFO_TIGHTEST])}
            if par[_k.PAR_ECBF]:
                info["h0_min"] = float(fi[_k.INFO_H0_MIN])
        out = Fn
        if st != _k.ST_UNTOUCHED:
            out = self._out.copy()
            info["solver"] = "qp"
            info["status"] = "solved" if st == _k.ST_SOLVED else "infeasible: tightest h1 row, clipped"
            info["qp_iterations"] = int(fi[_k.INFO_ITERS])
            info["acted"] = True
            self.acted_steps += 1
        info["solve_us"] = (time.perf_counter() - t0) * 1e6
        info["acted_steps"] = self.acted_steps
        self._last = info
        return out

    def _closed_form_one(self, p: np.ndarray, v: np.ndarray, Fn: np.ndarray, t0: float) -> np.ndarray:
        """The paper's closed form for one sphere in plain floats (the same numbers as
        :func:`closed_form_force`; ``auto`` falls back to the QP when the result leaves the input box)."""
        m, g = self.mass_kg, GRAVITY_M_S2
        cx, cy, cz = self.centres[0].tolist()
        r = float(self.radii[0])
        px, py, pz = p.tolist()
        vx, vy, vz = v.tolist()
        fx, fy, fz = Fn.tolist()
        dx, dy, dz = px - cx, py - cy, pz - cz
        vv = vx * vx + vy * vy + vz * vz
        h1 = dx * dx + dy * dy + dz * dz - r * r - self.delta_0 * self.delta_0 - vv
        psi = (2.0 * (vx * dx + vy * dy + vz * dz) - 2.0 * (vx * fx / m + vy * fy / m + vz * (fz / m + g))
               - self.c3 * vv - self.d_bar * self.d_bar / self.c3 + self.gamma * h1)
        info: dict[str, Any] = {"acted": False, "mode": self.mode, "h1_min": h1, "psi_min": psi, "tightest": 0}
        out = Fn
        if psi < 0.0 and vv >= V_MIN_M_S * V_MIN_M_S:
            k = m * psi / (2.0 * vv)
            out = np.array([fx + k * vx, fy + k * vy, fz + k * vz])
            lo, hi = self.lo, self.hi
            outside = self.solver == "auto" and not (lo[0] <= out[0] <= hi[0] and lo[1] <= out[1] <= hi[1]
                                                     and lo[2] <= out[2] <= hi[2])
            if outside and self.qp_solver == "active_set":
                return self._qp_compiled(p, v, Fn, t0, self._par_h1, info)
            if outside:
                if self._qp is None or self._qp.n != 1:
                    self._qp = ForceQp(1, lo, hi)
                x = self._qp.solve((2.0 / m) * v, np.array([psi + (2.0 / m) * (vx * fx + vy * fy + vz * fz)]), Fn)
                info["solver"], info["status"] = "qp", self._qp.last_status
                out = x if x is not None else np.clip(out, lo, hi)
            else:
                info["solver"] = "closed_form"
            info["acted"] = True
            self.acted_steps += 1
        info["solve_us"] = (time.perf_counter() - t0) * 1e6
        info["acted_steps"] = self.acted_steps
        self._last = info
        return out

    # ------------------------------------------------------------------ force mode
    def filter_force(self, state: VehicleState, reference: Reference, force_ned_n: np.ndarray,
                     dt_s: float) -> np.ndarray:
        p = np.asarray(state.pos_ned_m, dtype=float)
        v = np.asarray(state.vel_ned_m_s, dtype=float)
        Fn = np.asarray(force_ned_n, dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.all(np.isfinite(Fn))):
            self._last = {"acted": False, "mode": self.mode}
            return Fn  # a non-finite command falls back in the runner
        out = self.safe_force(p, v, Fn)
        if self._last.get("acted"):
            self._last["force_norm_ned_n"] = Fn.tolist()
            self._last["force_safe_ned_n"] = (out - Fn).tolist()
        return out

    # ------------------------------------------------------------------ acceleration-setpoint mode
    def filter_reference(self, state: VehicleState, reference: Reference, dt_s: float) -> Reference:
        if self.mode != "acceleration" or len(self.radii) == 0:
            return reference
        if not self._virtual_started:
            self.reset(state, reference)
        m, g = self.mass_kg, GRAVITY_M_S2
        p_r = np.asarray(reference.pos_ned_m, dtype=float)
        v_r = np.asarray(reference.vel_ned_m_s, dtype=float)
        a_r = np.asarray(reference.acc_ned_m_s2, dtype=float)
        p_s, v_s = self._p_s, self._v_s
        a_n = a_r + self.kp_s2 * (p_r - p_s) + self.kd_s * (v_r - v_s)
        F = self.safe_force(p_s, v_s, m * (a_n - g * E_DOWN))
        a = F / m + g * E_DOWN
        out = dataclasses.replace(reference, pos_ned_m=p_s.copy(), vel_ned_m_s=v_s.copy(), acc_ned_m_s2=a,
                                  jerk_ned_m_s3=np.zeros(3))
        if self._last.get("acted"):
            self._last["virtual_offset_m"] = float(np.linalg.norm(p_s - p_r))
        dt = max(float(dt_s), 0.0)
        self._p_s = p_s + v_s * dt + 0.5 * a * dt * dt
        self._v_s = v_s + a * dt
        return out

    def filter(self, state: VehicleState, reference: Reference, command: Command, dt_s: float) -> Command:
        """Force mode with ``realized=true``: the thrust stage (module doc).  Otherwise the command as it is."""
        if not (self.realized and self.mode == "force" and len(self.radii) and isinstance(command, ThrustTorques)):
            return command
        p = np.asarray(state.pos_ned_m, dtype=float)
        v = np.asarray(state.vel_ned_m_s, dtype=float)
        T = float(command.thrust_n)
        t_dir = -R_frd2ned(np.asarray(state.q_frd2ned, dtype=float))[:, 2]  # thrust along -z body (FRD)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.all(np.isfinite(t_dir))
                and np.isfinite(T)):
            return command
        lo, hi, ok = realized_thrust_interval_n(
            p, v, t_dir, self.centres, self.radii, mass_kg=self.mass_kg, gamma=self.gamma, c3=self.c3,
            delta_0=self.delta_0, d_bar=self.d_bar, ecbf=self.ecbf, kp_s2=self.ecbf_kp_s2, kd_s=self.ecbf_kd_s,
            max_thrust_n=self.max_thrust_n)
        out = min(max(T, lo), hi)
        if out == T:
            return command
        info = dict(self._last)
        info.update({"acted": True, "thrust_in_n": T, "thrust_out_n": out, "thrust_rows_feasible": ok})
        if not self._last.get("acted"):
            self.acted_steps += 1
            info["acted_steps"] = self.acted_steps
        self._last = info
        return dataclasses.replace(command, thrust_n=out)

    def internals(self) -> Mapping[str, Any]:
        return plain(self._last)

    def config(self) -> Mapping[str, Any]:
        return {"safety_filter": self.name, "mode": self.mode, "gamma": self.gamma, "c3": self.c3,
                "delta_0": self.delta_0, "d_bar": self.d_bar, "solver": self.solver, "margin_m": self.margin_m,
                "max_force_n": self.max_force_n, "max_tilt_rad": self.max_tilt_rad, "kp_s2": self.kp_s2,
                "kd_s": self.kd_s, "ecbf": self.ecbf, "qp_solver": self.qp_solver, "realized": self.realized,
                "ecbf_kp_s2": self.ecbf_kp_s2, "ecbf_kd_s": self.ecbf_kd_s,
                "obstacles": len(self.radii)}


PLUGINS = (PluginInfo("safety filter", CbfFilter.name, CbfFilter, (
    Param("gamma", float, TABLE1_CBF["gamma"], "1/s", "class-K gain, alpha(h) = gamma h (Table 1)", low=0.0),
    Param("c3", float, TABLE1_CBF["c3"], "1/s", "Young's-inequality constant (Table 1)", low=0.0),
    Param("delta_0", float, TABLE1_CBF["delta_0"], "m", "barrier offset delta_0 (Table 1)"),
    Param("d_bar", float, D_BAR_M_S2, "m/s^2", "disturbance bound (not in Table 1)", low=0.0, low_inclusive=True),
    Param("solver", str, "auto", "", "closed form (one obstacle), OSQP QP, or auto", choices=("auto", "closed_form", "qp")),
    Param("margin_m", float, None, "m", "added to every radius (none: 0.2 m in force, 0.15 m in acceleration mode)",
          optional=True, low=0.0, low_inclusive=True),
    Param("max_force_n", float, None, "N", "QP input bound on the thrust (none: 0.8 x the vehicle's maximum)",
          optional=True, low=0.0),
    Param("max_tilt_rad", float, 1.0, "rad", "QP input bound on the horizontal force, max_force_n sin(.)", low=0.0),
    Param("kp_s2", float, 4.0, "1/s^2", "acceleration mode: the virtual point's position gain", low=0.0),
    Param("kd_s", float, 4.0, "1/s", "acceleration mode: the virtual point's velocity gain", low=0.0),
    Param("ecbf", bool, True, "", "add the exponential CBF of |p - p_c|^2 - r^2 to the QP (not in the paper)"),
    Param("ecbf_kp_s2", float, None, "1/s^2", "ECBF gain k_p (none: 1 in force, 2 in acceleration mode)",
          optional=True, low=0.0),
    Param("ecbf_kd_s", float, None, "1/s", "ECBF gain k_d (none: 2 in force, 3 in acceleration mode)",
          optional=True, low=0.0),
    Param("realized", bool, True, "", "force mode: the thrust keeps the barrier rows with the force the current "
          "attitude realizes (not in the paper)"),
    Param("qp_solver", str, "active_set", "", "the QP's solver: active_set (compiled dual active set, exact) or "
          "osqp (the readable form, the oracle)", choices=QP_SOLVERS),
), "CBF-QP paper's obstacle filter (h1 with velocity; closed form or a QP): corrects the force, or the "
   "acceleration setpoint of other controllers", extra={"command_kinds": CbfFilter.command_kinds}),)
