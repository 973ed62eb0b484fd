"""``smc_backstepping``: the CBF-QP paper's nominal tracking controller (sliding-mode backstepping), thrust +
torques.  Seed: ``smc-backstepping-cbf-qp.txt``.

The paper's model (z-up world, Euler angles eta = [phi, theta, psi], ``eta' = omega``)::

    p' = v,   v' = F/m - g e3 + d_p,   eta' = omega,   omega' = -J^-1 omega x J omega + J^-1 tau + d_eta

Position loop (virtual force ``F = u R e3``)::

    z_p = p - p_d,            s_p = A_p1 z_p + z_p'
    F_norm = m [ -z_p - A_p1 (-A_p1 z_p + s_p) + g e3 - c1/4 s_p + p_d'' - A_p2 s_p - tanh(s_p / eps) ]

Attitude loop::

    z_eta = eta - eta_d,      s_eta = A_eta1 z_eta + z_eta'
    tau = J [ -z_eta - c2/4 s_eta + eta_d'' - A_eta1 (-A_eta1 z_eta + s_eta) - A_eta2 s_eta
              - tanh(s_eta / eps) ] + omega x J omega

Table 1: ``A_p1 = diag(1, 3, 7)``, ``A_p2 = diag(2, 4, 5)``, ``A_eta1 = diag(10, 15, 7)``, ``A_eta2 =
diag(15, 10, 7)``, ``c1 = 10``, ``c2 = 5``, ``eps = 0.1``.

Where the paper is silent, what the field does (said here):

* **Frames.**  The paper's z-up world is read as the project reads the papers' trajectories (``cbf_helix``
  is defined there): ENU world, FLU body, ZYX Euler angles of FLU -> ENU, all from
  :func:`.model.paper_state` / :func:`.model.paper_reference` (frames.py does every flip); the torque goes
  back with ``flu_to_frd``, the force to NED with ``enu_to_ned``.  The per-axis gains therefore act on the
  paper's x (east), y (north), z (up), as its scenario is flown.
* **Force -> thrust + attitude** (the paper only says "F = u R e3"): ``u = |F|``, ``phi_d = asin((F_x sin
  psi - F_y cos psi) / u)``, ``theta_d = atan2(F_x cos psi + F_y sin psi, F_z)`` (``R e3`` of ``R = Rz Ry
  Rx``), and the yaw set point psi_d from the reference.  The paper splits F with psi = psi_d
  (``tilt_yaw="desired"``); the default splits it with the current yaw (``"current"``, as geometric and PX4
  attitude generation do), so a yaw error never turns the thrust the wrong way: with the profile's sensor
  noise the yaw torque saturates now and then, and with psi_d the helix then diverged (measured, docs/
  replication_cbf_paper.md); with the exact state both give the same flight.  The tilt of ``F`` is limited
  to ``max_tilt_rad`` (keeping its vertical part; not in the paper) and ``u`` to the thrust range.
* **eta_d', eta_d''** (the paper uses them without saying how they are obtained): a second-order command
  filter on eta_d (natural frequency ``filter_rad_s``, damping 1; Farrell et al., "Command filtered
  backstepping", IEEE TAC 2009), whose states give eta_d, eta_d' and eta_d''; psi_d is unwrapped into it.
* ``eta' = omega`` as written (the paper's model): ``z_eta' = omega - eta_d'`` with the body rates; exact at
  level attitude, the usual near-hover reading.
* Torques are clipped to the vehicle's torque limits (the paper has none).

Force stage: :meth:`SmcBackstepping.nominal_force_ned_n` gives F_norm (NED, N) and
:meth:`SmcBackstepping.command_for_force` turns any force into the thrust + torques command, so the ``cbf``
safety filter can correct the force between them (the paper's CBF-QP acts on F).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, enu_to_ned, flu_to_frd, ned_to_enu
from firmware_profiles.specs import Param, PluginInfo

from .base import Reference, ThrustTorques, VehicleState
from .cascade import plain
from .model import NominalVehicle, nominal_vehicle, paper_reference, paper_state, wrap_pi

TABLE1: dict[str, Any] = {"A_p1": (1.0, 3.0, 7.0), "A_p2": (2.0, 4.0, 5.0), "A_eta1": (10.0, 15.0, 7.0),
                          "A_eta2": (15.0, 10.0, 7.0), "c1": 10.0, "c2": 5.0, "epsilon": 0.1}
"""The paper's Table 1 (controller part; c3, gamma, delta_0 belong to the ``cbf`` filter)."""

E3 = np.array([0.0, 0.0, 1.0])


def _diag3(v: Sequence[float], what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).ravel()
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a <= 0.0):
        raise ValueError(f"smc_backstepping: {what} needs 3 positive numbers (a diagonal), got {list(a)}")
    return np.diag(a)


class CommandFilter:
    """Second-order command filter ``x1'' = w^2 (r - x1) - 2 zeta w x1'`` per component: (eta_d, eta_d',
    eta_d'') of a raw command r; exact zero-order-hold discretization over each step (matrix exponential
    of the 2x2 block), so any step is stable; eta_d'' is the filter's own x1'' at the step's end (the mean over the step,
    (x2_k+1 - x2_k) / dt, is smoother on a ramp but one step late: 3.6 vs 1.5 cm RMSE on cbf_helix)."""

    def __init__(self, omega_rad_s: float, zeta: float = 1.0) -> None:
        self.omega = float(omega_rad_s)
        self.zeta = float(zeta)
        self.x1 = np.zeros(3)
        self.x2 = np.zeros(3)
        self._dt = -1.0
        self._Ad = np.eye(2)
        self._Bd = np.zeros(2)
        self.started = False

    def reset(self, value: np.ndarray) -> None:
        self.x1 = np.array(value, dtype=float)
        self.x2 = np.zeros(3)
        self.started = True

    def _discretize(self, dt: float) -> None:
        import scipy.linalg

        w, z = self.omega, self.zeta
        A = np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]])
        M = np.zeros((3, 3))
        M[:2, :2] = A * dt
        M[1, 2] = w * w * dt
        E = scipy.linalg.expm(M)
        self._Ad, self._Bd, self._dt = E[:2, :2], E[:2, 2], dt

    def step(self, r: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.started:
            self.reset(r)
        if dt > 0.0:
            if dt != self._dt:
                self._discretize(dt)
            Ad, Bd = self._Ad, self._Bd
            x1 = Ad[0, 0] * self.x1 + Ad[0, 1] * self.x2 + Bd[0] * r
            x2 = Ad[1, 0] * self.x1 + Ad[1, 1] * self.x2 + Bd[1] * r
            self.x1, self.x2 = x1, x2
        acc = self.omega ** 2 * (r - self.x1) - 2.0 * self.zeta * self.omega * self.x2
        return self.x1.copy(), self.x2.copy(), acc


class SmcBackstepping:
    """Sliding-mode backstepping (the CBF-QP paper's nominal controller), thrust + torques; see the module."""

    name = "smc_backstepping"
    command_kind = ThrustTorques.kind

    def __init__(self, profile: Any = None, *, a_p1: Sequence[float] = TABLE1["A_p1"],
                 a_p2: Sequence[float] = TABLE1["A_p2"], a_eta1: Sequence[float] = TABLE1["A_eta1"],
                 a_eta2: Sequence[float] = TABLE1["A_eta2"], c1: float = TABLE1["c1"], c2: float = TABLE1["c2"],
                 epsilon: float = TABLE1["epsilon"], filter_rad_s: float = 40.0, max_tilt_rad: float = 1.0,
                 tilt_yaw: str = "current", **vehicle: Any) -> None:
        bad = set(vehicle) - {"mass_kg", "inertia_diag_kg_m2", "max_total_thrust_n", "max_torque_nm"}
        if bad:
            raise ValueError(f"smc_backstepping: unknown parameter(s) {sorted(bad)}")
        self.vehicle: NominalVehicle = nominal_vehicle(profile, **vehicle)
        self.m = self.vehicle.mass_kg
        self.J = np.diag(self.vehicle.inertia_diag_kg_m2)
        self.A_p1, self.A_p2 = _diag3(a_p1, "a_p1"), _diag3(a_p2, "a_p2")
        self.A_eta1, self.A_eta2 = _diag3(a_eta1, "a_eta1"), _diag3(a_eta2, "a_eta2")
        for key, v in (("c1", c1), ("c2", c2), ("epsilon", epsilon), ("filter_rad_s", filter_rad_s),
                       ("max_tilt_rad", max_tilt_rad)):
            if not (math.isfinite(float(v)) and float(v) > 0.0):
                raise ValueError(f"smc_backstepping: {key}={v} must be a positive number")
        if not max_tilt_rad < 0.5 * math.pi:
            raise ValueError(f"smc_backstepping: max_tilt_rad={max_tilt_rad} must be below pi/2")
        self.c1, self.c2, self.eps = float(c1), float(c2), float(epsilon)
        self.filter_rad_s = float(filter_rad_s)
        self.max_tilt_rad = float(max_tilt_rad)
        if tilt_yaw not in ("desired", "current"):
            raise ValueError(f"smc_backstepping: tilt_yaw={tilt_yaw!r} must be 'desired' or 'current'")
        self.tilt_yaw = tilt_yaw
        self.u_max = self.vehicle.max_total_thrust_n
        self.tau_max = np.asarray(self.vehicle.max_torque_nm, dtype=float)
        self.cmd_filter = CommandFilter(self.filter_rad_s)
        self._internals: dict[str, Any] = {}

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.cmd_filter = CommandFilter(self.filter_rad_s)
        self._internals = {}

    # ------------------------------------------------------------------ the position loop: F_norm
    def nominal_force_enu_n(self, state: VehicleState, reference: Reference) -> np.ndarray:
        """F_norm in the paper's world (ENU, N)."""
        X, r = paper_state(state), paper_reference(reference)
        m, g = self.m, GRAVITY_M_S2
        z_p = X.pos_enu_m - r.pos_enu_m
        z_p_dot = X.vel_enu_m_s - r.vel_enu_m_s
        s_p = self.A_p1 @ z_p + z_p_dot
        F = m * (-z_p - self.A_p1 @ (-self.A_p1 @ z_p + s_p) + g * E3 - self.c1 / 4.0 * s_p + r.acc_enu_m_s2
                 - self.A_p2 @ s_p - np.tanh(s_p / self.eps))
        self._internals = {"z_p_enu_m": z_p, "s_p": s_p, "F_norm_enu_n": F}
        return F

    def nominal_force_ned_n(self, state: VehicleState, reference: Reference, dt_s: float = 0.0,
                            **kw: Any) -> np.ndarray:
        """F_norm in NED (N): the thrust vector the position loop asks for (gravity not included)."""
        return enu_to_ned(self.nominal_force_enu_n(state, reference))

    # ------------------------------------------------------------------ F -> thrust + attitude -> torques
    def limit_force_enu(self, F: np.ndarray) -> np.ndarray:
        """F with its tilt from the vertical limited to max_tilt_rad (the vertical part kept, at least 10 %
        of the hover force) and its norm to the thrust range."""
        F = np.array(F, dtype=float)
        F[2] = max(F[2], 0.1 * self.m * GRAVITY_M_S2)
        h = math.hypot(F[0], F[1])
        h_max = F[2] * math.tan(self.max_tilt_rad)
        if h > h_max:
            F[:2] *= h_max / h
        n = float(np.linalg.norm(F))
        if n > self.u_max:
            F *= self.u_max / n
        return F

    def command_for_force(self, state: VehicleState, reference: Reference, force_ned_n: np.ndarray,
                          dt_s: float) -> ThrustTorques:
        """The thrust + torques that produce the force ``force_ned_n`` (the attitude loop)."""
        X, r = paper_state(state), paper_reference(reference)
        F_in = ned_to_enu(np.asarray(force_ned_n, dtype=float))
        F = self.limit_force_enu(F_in) if np.all(np.isfinite(F_in)) else F_in
        u = float(np.linalg.norm(F))
        psi_d = r.yaw_rad
        psi = psi_d if self.tilt_yaw == "desired" else X.yaw_rad
        with np.errstate(invalid="ignore"):
            phi_d = math.asin(max(-1.0, min(1.0, (F[0] * math.sin(psi) - F[1] * math.cos(psi)) / u))) \
                if u > 0.0 and math.isfinite(u) else math.nan
            theta_d = math.atan2(F[0] * math.cos(psi) + F[1] * math.sin(psi), F[2]) if math.isfinite(u) \
                else math.nan
        eta = np.array([X.roll_rad, X.pitch_rad, X.yaw_rad])
        raw = np.array([phi_d, theta_d, psi_d])
        cf = self.cmd_filter
        if np.all(np.isfinite(raw)):
            if cf.started:  # unwrap psi_d next to the filter's state
                raw[2] = cf.x1[2] + wrap_pi(raw[2] - cf.x1[2])
            eta_d, eta_d_dot, eta_d_ddot = cf.step(raw, float(dt_s))
        else:
            eta_d = eta_d_dot = eta_d_ddot = np.full(3, math.nan)
        omega = X.rates_flu_rad_s
        z_eta = eta - eta_d
        z_eta[2] = wrap_pi(z_eta[2])
        z_eta_dot = omega - eta_d_dot
        s_eta = self.A_eta1 @ z_eta + z_eta_dot
        tau = self.J @ (-z_eta - self.c2 / 4.0 * s_eta + eta_d_ddot - self.A_eta1 @ (-self.A_eta1 @ z_eta + s_eta)
                        - self.A_eta2 @ s_eta - np.tanh(s_eta / self.eps)) + np.cross(omega, self.J @ omega)
        u_cmd = min(max(u, 0.0), self.u_max) if math.isfinite(u) else math.nan
        with np.errstate(invalid="ignore"):
            tau_cmd = np.clip(tau, -self.tau_max, self.tau_max)
        tau_cmd = np.where(np.isnan(tau), np.nan, tau_cmd)
        d = self._internals
        d.update({"F_enu_n": F, "eta_d_rad": eta_d, "z_eta_rad": z_eta, "s_eta": s_eta, "u_n": u_cmd,
                  "tau_flu_nm": tau_cmd, "sat_torque": [bool(a != b) for a, b in zip(tau, tau_cmd, strict=True)]})
        self._internals = plain(d)
        return ThrustTorques(float(u_cmd), flu_to_frd(tau_cmd))

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        return self.command_for_force(state, reference, self.nominal_force_ned_n(state, reference), dt_s)

    def internals(self) -> Mapping[str, Any]:
        return self._internals

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "A_p1": np.diag(self.A_p1).tolist(), "A_p2": np.diag(self.A_p2).tolist(),
                "A_eta1": np.diag(self.A_eta1).tolist(), "A_eta2": np.diag(self.A_eta2).tolist(), "c1": self.c1,
                "c2": self.c2, "epsilon": self.eps, "filter_rad_s": self.filter_rad_s,
                "max_tilt_rad": self.max_tilt_rad, "tilt_yaw": self.tilt_yaw, "mass_kg": self.m,
                "inertia_diag_kg_m2": list(self.vehicle.inertia_diag_kg_m2)}


PLUGINS = (
    PluginInfo("controller", SmcBackstepping.name, SmcBackstepping, (
        Param("a_p1", tuple, TABLE1["A_p1"], "1/s", "A_p1 diagonal (Table 1)"),
        Param("a_p2", tuple, TABLE1["A_p2"], "1/s", "A_p2 diagonal (Table 1)"),
        Param("a_eta1", tuple, TABLE1["A_eta1"], "1/s", "A_eta1 diagonal (Table 1)"),
        Param("a_eta2", tuple, TABLE1["A_eta2"], "1/s", "A_eta2 diagonal (Table 1)"),
        Param("c1", float, TABLE1["c1"], "1/s", "c1 (Table 1)", low=0.0),
        Param("c2", float, TABLE1["c2"], "1/s", "c2 (Table 1)", low=0.0),
        Param("epsilon", float, TABLE1["epsilon"], "", "tanh(s/epsilon) boundary layer (Table 1)", low=0.0),
        Param("filter_rad_s", float, 40.0, "rad/s", "command filter of eta_d (not in the paper)", low=0.0),
        Param("max_tilt_rad", float, 1.0, "rad", "tilt limit of the force (not in the paper)", low=0.0),
        Param("tilt_yaw", str, "current", "", "yaw used to split F into roll/pitch: psi_d (paper) or the current",
              choices=("desired", "current")),
    ), "CBF-QP paper's sliding-mode backstepping (Table 1 gains), thrust + torques; force stage for cbf"),
)
