"""``eso_so3``: the ESO aerial-manipulator paper's flight controller (Sections IV-V), thrust + torques.
Seed: ``eso-aerial-manipulator.txt``.

The paper's frames are the project's: Sigma_I has z along gravity (NED here), Sigma_B is the body (FRD), the
rotor force is ``f = R [0, 0, f]^T`` with ``v' = g - (f - f_c) / (m_B + m_M)`` (eq. 6), so ``g = [0, 0, g]``
and the thrust pushes along body -z: no frame flip anywhere.

Position loop (Sec. IV), per step of ``dt``::

    u_v   = g + a_f - f / m,  a_f = -R w x (w x p_C^B)                        (13)
    ESO   : p^' = v^ + 3 w_p (p - p^),  v^' = u_v + D^_v + 3 w_p^2 (p - p^),  D^_v' = w_p^3 (p - p^)   (15)
    v_r   = p_d' - 2 Lambda_p p~ - Lambda_p^2 int p~                           (18)
    r_v   = v - v_r                                                            (19)
    f     = m (g + a_f + K_v r_v - v_r' + D^_v)                                (24)

Attitude loop (Sec. V)::

    b3 = f / |f|, b2 = b3 x a / |b3 x a|, b1 = b2 x b3, a = [cos psi, sin psi, 0]    (34)
    w_d = [R_d^T R_d']^v                                                        (35)
    R~ = R_d^T R, beta0 = sqrt(1 + tr R~) / 2, beta_v = [R~ - R~^T]^v / (4 beta0)     (36)
    w_r = R~^T w_d - 2 Lambda_q beta_v,  r_w = w - w_r                          (40, 41)
    w_r' = (R~')^T w_d + R~^T w_d' - 2 Lambda_q beta_v',
    beta_v' = 1/2 (beta0 I + [beta_v]x) (w - R~^T w_d),  R~' = R~ [w - R~^T w_d]x   (43, 37)
    tau = M (w_r' - D^_w) + w x (M w) - K_w r_w - k_q beta_v - tau_s            (45)
    tau_s = m p_C^B x R^T g - w x (M_M^B w)                                     (31)
            (default: p_C^B x (f e3 - m R^T a_f) - w x (M_M^B w), see below)
    ESO   : w^' = u_w + D^_w + 2 w_w (w - w^),  D^_w' = w_w^2 (w - w^)          (33)
    u_w   = M^-1 (tau - w x (M w) + tau_s)                                      (30)

Gains (Sec. VII): Lambda_p = 1.5, K_v = 2.0, Lambda_q = 3.0, K_omega = 3.4, k_q = 8 (the paper's k_beta of
eq. 39-45 is printed as k_q in Sec. VII; the same gain).  **K_omega and k_q default to half the paper's
(1.7, 4.0)**: the torque gains are in N m units, i.e. tied to the paper's (unpublished) inertia M; on this
base (the arm as real dynamics, the profile's 0.08 s rotor lag) the paper's values put the rate loop at
K_omega / M ~ 36 rad/s, three times the rotors' bandwidth, and the base fell out of a 4 s hover with the
torques saturating (measured in simplant, memory link, Table III noises); half flies (1.4 cm mean error).
``eso_so3:k_omega=3.4,k_q=8`` gives the paper's.  Lambda_p, K_v and Lambda_q are the paper's.

Where the paper is vague or wrong, what the field does (said here):

* **(34) b3 = u_v / |u_v|** is a typo: ``u_v`` is an acceleration *command* without gravity; the body z axis
  must point along the force vector of eq. (24) (``f = R [0, 0, f]^T`` gives ``R e3 = f / |f|``), so
  ``b3 = f / |f|`` and ``f = |f|`` as (34) writes.
* **(35) w_d = [R^T R_d']^v**: read as ``[R_d^T R_d']^v`` (the desired body rate in the desired frame; the
  error dynamics (37) and (40) use it so).  R_d' and w_d' are not given: they come from differentiating R_d
  (the log map of ``R_d,k-1^T R_d,k`` over ``dt``) and w_d, each through a first-order low-pass of
  ``deriv_filter_rad_s`` (a "dirty derivative": R_d holds D^_v and the sensor noise of Table III).  With
  Table III's noises the differentiated w_d' is mostly noise (M w_d' reached several N m): it is left out
  by default (``omega_d_dot=False``, w_d' = 0 in (43), the common practice) and w_d is filtered at 5 rad/s.
* **ESO bandwidths**: the paper gives no numbers.  Its ~0.18 s phase delay of D^_v on the payload swing
  (period 0.5 pi s, w = 4 rad/s) is ``3 atan(w / w_p)`` for a third-order ESO: w_p ~= 16 rad/s; the
  position ESO defaults to 15 rad/s.  The attitude ESO defaults to 10 rad/s: with the paper's K_omega
  (K_omega / M = 36 rad/s on this base) and the profile's 0.08 s rotor lag, 20-40 rad/s limit-cycled the
  torques (in simplant and in a lagged rigid-body model); 10 rad/s flies.  Both ESOs are eq. (9) discretized exactly (zero-order hold of
  u, current-estimator gain placing every pole at exp(-w dt)) by :class:`flightsvc.estimation.eso.LinearESO`.
* **u_v and u_w fed to the ESOs** are the applied ones: ``g + a_f - f R e3 / m`` with the measured attitude
  and the thrust after its limits, and (30) with the torque after its limits, both through a first-order
  model of the rotors' lag (``actuator_lag_s``, default the profile's motor time constant); an attitude
  lag, a saturated torque or the rotors' lag is then not mistaken for coupling (without the lag model the
  ESO's estimate of it fed back and the torques limit-cycled).
* **Limits** (not in the paper): the force's tilt is limited to ``max_tilt_rad`` keeping its vertical part,
  the thrust to the vehicle's range, the torques to what the rotors give.
* **Known terms a_f, tau_s**: from the arm state the service has (:meth:`EsoSo3.set_arm_state`, fed by
  :mod:`flightsvc.arm` from the arm's telemetry); without arm telemetry the arm is the profile's fixed mass:
  ``p_C^B = 0``, ``M_M^B = 0`` (the profile's inertia already holds it), a_f = 0, tau_s = 0.
* **tau_s (31) with the thrust, not gravity** (``tau_s_form="thrust"``, the default): eq. (8) has the
  moment ``(m_B + m_M) p_C^B x R^-1 (g - v')`` about the base's centre O; eq. (31) keeps only its gravity
  half ``m p_C^B x R^-1 g`` as the known term and moves ``-m p_C^B x R^-1 v'`` into Delta_omega (32).  For
  a base carried by its thrust the two halves nearly cancel: ``v' ~ g - f R e3 / m``, so
  ``R^-1 (g - v') ~ f e3 / m``.  With the arm's centre of mass 8.7 cm below O (payload 1.2 kg), eq. (31)
  as printed holds a pendulum torque ``m g p_C,z x tilt`` that the plant does not have: in experiment 1 it
  was anti-correlated with the true coupling torque (-0.8, roll and pitch) and the base diverged
  (0.69 m mean error).  Here v' in eq. (8)'s moment is replaced by its known part u_v of (13):
  ``tau_s = p_C^B x (f e3 - m R^T a_f) - w x (M_M^B w)`` (f the applied thrust of the rotor-lag model),
  the rest staying in Delta_omega as the paper intends.  simplant's true tau_c was checked against the
  closed form of a point mass on a held base (tests/test_arm_physics.py), so the plant side is right;
  ``tau_s_form=paper`` gives (31) as printed.  a_f (13) is the paper's.
* **Arm feed-forward** (``arm_feedforward=True``, off by default; not in the paper, which treats Delta_v and
  Delta_omega as unmeasurable): :mod:`flightsvc.arm` differentiates the arm's point masses
  (``delta_arm.mass_points_frd`` of the encoders' q, noise-free) twice over the control ticks and passes
  ``-R c'' / m`` (the main term of eq. 14) and ``-sum m r x r'' + c x c'' / m`` (the reaction torque of
  the moving masses about O, the main part of Delta_omega) here; they are added to a_f and tau_s, so
  the ESOs estimate only the rest; a first-order lead ``x + (lag + h) x'`` over the rotors' lag and the
  centred difference's one-sample delay.
* **Known terms on** (``known_terms=True``, the paper's design): a_f and tau_s from the arm telemetry;
  ``known_terms=false`` leaves the whole coupling to the ESOs.
* ``m = m_B + m_M`` is the profile's mass plus ``payload_kg`` (the paper's 1.2 kg payload of experiment 1).

Implementation: :meth:`EsoSo3.step` below is the readable law (``impl="reference"``); the default
``impl="compiled"`` runs its numba twin (``_kernels/eso_so3.py``: one call per step, internals built only
when asked), tested equal to 1e-9 in tests/test_eso_so3.py.

Rate: 100 Hz (the paper's ground station commands the vehicle at 100 Hz; simplant's default lockstep frame).
The fastest loop it closes is the rate loop ``M r_w' = -K_w r_w`` with K_w / M = 36 rad/s on the 0.095 kg m^2
base: 100 Hz is 17 samples per time constant, and each step is exact in the ESOs.  ``rate_hz`` may be raised
(the vehicle's lockstep frame must then be at least as fast).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned
from firmware_profiles.specs import Param, PluginInfo

from .base import Reference, ThrustTorques, VehicleState
from .cascade import plain
from .model import NominalVehicle, nominal_vehicle

PAPER_GAINS: dict[str, float] = {"lambda_p": 1.5, "k_v": 2.0, "lambda_q": 3.0, "k_omega": 3.4, "k_q": 8.0}
"""Sec. VII: Lambda_p, K_v, Lambda_q, K_omega (diagonals, the same on each axis) and k_q (= k_beta)."""
DEFAULT_GAINS: dict[str, float] = {**PAPER_GAINS, "k_omega": 1.7, "k_q": 4.0}
"""The defaults: the paper's, with K_omega and k_q halved (see the module: the paper's diverge here)."""

G_NED = np.array([0.0, 0.0, GRAVITY_M_S2])
E3 = np.array([0.0, 0.0, 1.0])


def _f64(a: Any) -> np.ndarray:
    """A float64 array (no copy when it is one already)."""
    return a if isinstance(a, np.ndarray) and a.dtype == np.float64 else np.asarray(a, dtype=np.float64)


def hat(w: np.ndarray) -> np.ndarray:
    """[w]x, the skew-symmetric matrix of w."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def vee(S: np.ndarray) -> np.ndarray:
    """[S]^v, the inverse of :func:`hat`."""
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def so3_log(R: np.ndarray) -> np.ndarray:
    """The rotation vector of R (log map, vee'd)."""
    c = max(-1.0, min(1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
    th = math.acos(c)
    v = vee(R - R.T)
    if th < 1e-6:
        return 0.5 * v
    return th / (2.0 * math.sin(th)) * v


def desired_rotation(f: np.ndarray, psi: float) -> np.ndarray:
    """Eq. (34) with b3 = f / |f| (see the module): R_d = [b1, b2, b3]."""
    b3 = f / np.linalg.norm(f)
    a = np.array([math.cos(psi), math.sin(psi), 0.0])
    b2 = np.cross(b3, a)
    b2 = b2 / np.linalg.norm(b2)
    b1 = np.cross(b2, b3)
    return np.column_stack((b1, b2, b3))


def error_quaternion(R_tilde: np.ndarray) -> tuple[float, np.ndarray]:
    """Eq. (36): (beta0 >= 0, beta_v) of R~ (beta0 kept above a small floor at 180 degrees)."""
    beta0 = 0.5 * math.sqrt(max(1.0 + R_tilde[0, 0] + R_tilde[1, 1] + R_tilde[2, 2], 1e-12))
    beta_v = vee(R_tilde - R_tilde.T) / (4.0 * beta0)
    return beta0, beta_v


class EsoSo3:
    """ESO-based position law (eq. 15, 18-24) over the SO(3) attitude law (eq. 33-45); see the module."""

    name = "eso_so3"
    command_kind = ThrustTorques.kind

    def __init__(self, profile: Any = None, *, lambda_p: float = PAPER_GAINS["lambda_p"],
                 k_v: float = PAPER_GAINS["k_v"], lambda_q: float = PAPER_GAINS["lambda_q"],
                 k_omega: float = DEFAULT_GAINS["k_omega"], k_q: float = DEFAULT_GAINS["k_q"],
                 w_p_rad_s: float = 15.0, w_omega_rad_s: float = 10.0, deriv_filter_rad_s: float = 5.0,
                 max_tilt_rad: float = 0.6, payload_kg: float = 0.0, actuator_lag_s: float | None = None,
                 omega_d_dot: bool = False, known_terms: bool = True, tau_s_form: str = "thrust",
                 arm_feedforward: bool = False,
                 rate_hz: float = 100.0,
                 impl: str = "compiled", **vehicle: Any) -> None:
        from flightsvc.estimation.eso import LinearESO

        bad = set(vehicle) - {"mass_kg", "inertia_diag_kg_m2", "max_total_thrust_n", "max_torque_nm"}
        if bad:
            raise ValueError(f"eso_so3: unknown parameter(s) {sorted(bad)}")
        for key, val in (("lambda_p", lambda_p), ("k_v", k_v), ("lambda_q", lambda_q), ("k_omega", k_omega),
                         ("k_q", k_q), ("w_p_rad_s", w_p_rad_s), ("w_omega_rad_s", w_omega_rad_s),
                         ("deriv_filter_rad_s", deriv_filter_rad_s), ("max_tilt_rad", max_tilt_rad),
                         ("rate_hz", rate_hz)):
            if not (math.isfinite(float(val)) and float(val) > 0.0):
                raise ValueError(f"eso_so3: {key}={val} must be a positive number")
        if not (math.isfinite(float(payload_kg)) and float(payload_kg) >= 0.0):
            raise ValueError(f"eso_so3: payload_kg={payload_kg} must be >= 0")
        if not max_tilt_rad < 0.5 * math.pi:
            raise ValueError(f"eso_so3: max_tilt_rad={max_tilt_rad} must be below pi/2")
        if impl not in ("reference", "compiled"):
            raise ValueError(f"eso_so3: impl must be 'reference' or 'compiled', not {impl!r}")
        self.impl = impl
        if tau_s_form not in ("thrust", "paper"):
            raise ValueError(f"eso_so3: tau_s_form must be 'thrust' or 'paper', not {tau_s_form!r}")
        self.tau_s_form = tau_s_form
        self.vehicle: NominalVehicle = nominal_vehicle(profile, **vehicle)
        self.payload_kg = float(payload_kg)
        if actuator_lag_s is None:  # the profile's rotor-speed time constant (the small-signal thrust lag)
            mot = getattr(getattr(profile, "plant", None), "motor", None)
            actuator_lag_s = float(getattr(mot, "time_constant_s", 0.0) or 0.0)
        if not (math.isfinite(float(actuator_lag_s)) and float(actuator_lag_s) >= 0.0):
            raise ValueError(f"eso_so3: actuator_lag_s={actuator_lag_s} must be >= 0")
        self.actuator_lag_s = float(actuator_lag_s)
        self.use_omega_d_dot = bool(omega_d_dot)
        self.known_terms = bool(known_terms)
        self.m = self.vehicle.mass_kg + self.payload_kg  # m_B + m_M
        self.M = np.diag(self.vehicle.inertia_diag_kg_m2)
        self.M_inv = np.linalg.inv(self.M)
        self.Lambda_p = float(lambda_p) * np.eye(3)
        self.K_v = float(k_v) * np.eye(3)
        self.Lambda_q = float(lambda_q) * np.eye(3)
        self.K_omega = float(k_omega) * np.eye(3)
        self.k_q = float(k_q)
        self.w_p = float(w_p_rad_s)
        self.w_omega = float(w_omega_rad_s)
        self.deriv_filter_rad_s = float(deriv_filter_rad_s)
        self.max_tilt_rad = float(max_tilt_rad)
        self.rate_hz = float(rate_hz)
        self.f_max = self.vehicle.max_total_thrust_n
        self.tau_max = np.asarray(self.vehicle.max_torque_nm, dtype=float)
        self._LinearESO = LinearESO
        # the arm state (set_arm_state); the fixed-mass arm until telemetry comes
        self.p_C_B = np.zeros(3)
        self.M_M_B = np.zeros((3, 3))
        self.arm_feedforward = bool(arm_feedforward)
        self.ff_acc_ned = np.zeros(3)
        self.ff_torque_frd = np.zeros(3)
        self._internals: dict[str, Any] | None = {}
        self._started = False
        self._kernel: Any = None
        self._P: np.ndarray | None = None
        self._X: np.ndarray | None = None
        self._dt_key: float | None = None
        self._mats: Any = None
        if impl == "compiled":
            from ._kernels import eso_so3 as K

            self._kernel = K
            self._P = self._pack_params()
            self._X = np.zeros(K.X_N)
            self._out = np.zeros(K.O_N)
        self.reset(None, None)

    def _pack_params(self) -> np.ndarray:
        """The parameters in the compiled step's layout (_kernels/eso_so3.py ``P``)."""
        from ._kernels import eso_so3 as K

        P = np.zeros(K.P_N)
        P[K.P_LP], P[K.P_KV], P[K.P_LQ] = self.Lambda_p[0, 0], self.K_v[0, 0], self.Lambda_q[0, 0]
        P[K.P_KW], P[K.P_KQ], P[K.P_M] = self.K_omega[0, 0], self.k_q, self.m
        P[K.P_J : K.P_J + 9] = self.M.ravel()
        P[K.P_JINV : K.P_JINV + 9] = self.M_inv.ravel()
        P[K.P_FMAX] = self.f_max
        P[K.P_TMAX : K.P_TMAX + 3] = self.tau_max
        P[K.P_TILT], P[K.P_DFILT], P[K.P_LAG] = self.max_tilt_rad, self.deriv_filter_rad_s, self.actuator_lag_s
        P[K.P_WDD], P[K.P_KNOWN] = float(self.use_omega_d_dot), float(self.known_terms)
        P[K.P_TSFORM], P[K.P_G] = float(self.tau_s_form == "thrust"), GRAVITY_M_S2
        P[K.P_PC : K.P_PC + 3] = self.p_C_B
        P[K.P_MM : K.P_MM + 9] = self.M_M_B.ravel()
        return P

    def _sync_state(self) -> None:
        """The readable state (reset / _start) into the compiled step's ``X``."""
        K, X = self._kernel, self._X
        X[:] = 0.0
        X[K.X_XP : K.X_XP + 9] = self.eso_p.x.ravel()
        X[K.X_XW : K.X_XW + 6] = self.eso_w.x.ravel()
        X[K.X_UV : K.X_UV + 3] = self.u_v
        X[K.X_UW : K.X_UW + 3] = self.u_omega
        X[K.X_FACT] = self.f_act

    # ------------------------------------------------------------------ the arm's known terms
    def set_arm_feedforward(self, acc_ned_m_s2: Any, torque_frd_nm: Any) -> None:
        """The arm's coupling measured from its telemetry (``arm_feedforward``, not in the paper; see the
        module): added to a_f (13) and tau_s (31) as known terms, the ESOs estimate what is left."""
        a = np.asarray(acc_ned_m_s2, dtype=float).reshape(3)
        t = np.asarray(torque_frd_nm, dtype=float).reshape(3)
        if not (self.arm_feedforward and np.all(np.isfinite(a)) and np.all(np.isfinite(t))):
            return
        self.ff_acc_ned = a
        self.ff_torque_frd = t
        if self._P is not None:
            from ._kernels import eso_so3 as K

            self._P[K.P_FFA : K.P_FFA + 3] = a
            self._P[K.P_FFT : K.P_FFT + 3] = t

    def set_arm_state(self, p_c_frd_m: Any, inertia_arm_frd_kg_m2: Any = None) -> None:
        """The arm state the service has: ``p_C^B`` the centre of mass of the aerial manipulator in the body
        frame (FRD, m) and ``M_M^B`` the arm's inertia about the base's centre (FRD, kg m^2); they give a_f
        (13) and tau_s (31)."""
        p = np.asarray(p_c_frd_m, dtype=float).reshape(3)
        if np.all(np.isfinite(p)):
            self.p_C_B = p
        if inertia_arm_frd_kg_m2 is not None:
            Mm = np.asarray(inertia_arm_frd_kg_m2, dtype=float)
            Mm = np.diag(Mm) if Mm.shape == (3,) else Mm.reshape(3, 3)
            if np.all(np.isfinite(Mm)):
                self.M_M_B = Mm
        if self._P is not None:
            from ._kernels import eso_so3 as K

            self._P[K.P_PC : K.P_PC + 3] = self.p_C_B
            self._P[K.P_MM : K.P_MM + 9] = self.M_M_B.ravel()

    # ------------------------------------------------------------------ contract
    def reset(self, state: VehicleState | None, reference: Reference | None) -> None:
        self.eso_p = self._LinearESO(2, np.full(3, self.w_p), impl="reference")   # eq. (15): [p^, v^, D^_v]
        self.eso_w = self._LinearESO(1, np.full(3, self.w_omega), impl="reference")  # eq. (33): [w^, D^_w]
        self.int_p_tilde = np.zeros(3)
        self.u_v = np.zeros(3)      # the last applied u_v (13), the ESO's input over the next step
        self.u_omega = np.zeros(3)  # the last applied u_w (30)
        self.R_d_prev: np.ndarray | None = None
        self.f_act = self.m * GRAVITY_M_S2
        self.tau_act = np.zeros(3)
        self.omega_d = np.zeros(3)
        self.omega_d_dot = np.zeros(3)
        self._started = False
        if self._X is not None:
            self._sync_state()
        if state is not None:
            self._start(state)

    def _start(self, state: VehicleState) -> None:
        self.eso_p.reset(np.asarray(state.pos_ned_m, float))
        self.eso_p.x[:, 1] = np.asarray(state.vel_ned_m_s, float)
        self.eso_w.reset(np.asarray(state.rates_frd_rad_s, float))
        R = R_frd2ned(np.asarray(state.q_frd2ned, float))
        self.u_v = G_NED - self.m * GRAVITY_M_S2 * (R @ E3) / self.m  # hover thrust: u_v ~ 0
        self._started = True
        if self._X is not None:
            self._sync_state()

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        if not self._started:
            self._start(state)
        if self._kernel is not None:
            return self._step_compiled(state, reference, dt_s)
        m, M = self.m, self.M
        p = np.asarray(state.pos_ned_m, float)
        v = np.asarray(state.vel_ned_m_s, float)
        R = R_frd2ned(np.asarray(state.q_frd2ned, float))
        omega = np.asarray(state.rates_frd_rad_s, float)
        p_d = np.asarray(reference.pos_ned_m, float)
        p_d_dot = np.asarray(reference.vel_ned_m_s, float)
        p_d_ddot = np.asarray(reference.acc_ned_m_s2, float)
        psi = float(reference.yaw_rad)
        dt = float(dt_s)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.all(np.isfinite(R))
                and np.all(np.isfinite(omega)) and np.all(np.isfinite(p_d)) and np.all(np.isfinite(p_d_dot))
                and np.all(np.isfinite(p_d_ddot)) and math.isfinite(psi) and math.isfinite(dt)):
            # a broken input: a non-finite command (the runner holds), the observers and integrators untouched
            self._internals = {"invalid_input": True}
            return ThrustTorques(math.nan, np.full(3, math.nan))

        # ---- ESOs: eq. (15) with the measured p and the last u_v; eq. (33) with the measured w, last u_w
        xp = self.eso_p.update(p, self.u_v, dt)
        xw = self.eso_w.update(omega, self.u_omega, dt)
        Delta_v_hat = xp[:, 2].copy()
        Delta_omega_hat = xw[:, 1].copy()

        # ---- position law, eq. (18)-(24)
        p_tilde = p - p_d
        self.int_p_tilde += p_tilde * dt
        Lp = self.Lambda_p
        v_r = p_d_dot - 2.0 * Lp @ p_tilde - Lp @ Lp @ self.int_p_tilde                  # (18)
        v_r_dot = p_d_ddot - 2.0 * Lp @ (v - p_d_dot) - Lp @ Lp @ p_tilde
        r_v = v - v_r                                                                     # (19)
        a_f = -R @ np.cross(omega, np.cross(omega, self.p_C_B)) + self.ff_acc_ned         # (13)
        if not self.known_terms:
            a_f = np.zeros(3)
        f_vec = m * (G_NED + a_f + self.K_v @ r_v - v_r_dot + Delta_v_hat)                # (24)
        f_vec = self._limit_force(f_vec)
        f = float(np.linalg.norm(f_vec))                                                  # (34)

        # ---- desired attitude, eq. (34)-(35)
        R_d = desired_rotation(f_vec, psi)
        a = 1.0 - math.exp(-self.deriv_filter_rad_s * dt) if dt > 0.0 else 0.0
        if self.R_d_prev is not None and dt > 0.0:
            omega_d_raw = so3_log(self.R_d_prev.T @ R_d) / dt                             # [R_d^T R_d']^v
            omega_d_new = self.omega_d + a * (omega_d_raw - self.omega_d)
            self.omega_d_dot += a * ((omega_d_new - self.omega_d) / dt - self.omega_d_dot)
            self.omega_d = omega_d_new
        self.R_d_prev = R_d
        omega_d = self.omega_d
        omega_d_dot = self.omega_d_dot if self.use_omega_d_dot else np.zeros(3)

        # ---- attitude law, eq. (36)-(45)
        R_tilde = R_d.T @ R
        beta0, beta_v = error_quaternion(R_tilde)                                         # (36)
        e_omega = omega - R_tilde.T @ omega_d
        R_tilde_dot = R_tilde @ hat(e_omega)                                              # (37)
        Lq = self.Lambda_q
        omega_r = R_tilde.T @ omega_d - 2.0 * Lq @ beta_v                                 # (40)
        r_omega = omega - omega_r                                                         # (41)
        beta_v_dot = 0.5 * (beta0 * np.eye(3) + hat(beta_v)) @ e_omega                    # (43)
        omega_r_dot = R_tilde_dot.T @ omega_d + R_tilde.T @ omega_d_dot - 2.0 * Lq @ beta_v_dot
        if self.tau_s_form == "paper":
            tau_s = m * np.cross(self.p_C_B, R.T @ G_NED) - np.cross(omega, self.M_M_B @ omega)  # (31)
        else:  # (31) with eq. 8's R^-1 (g - v'), v' its known part u_v (13): see the module
            tau_s = np.cross(self.p_C_B, self.f_act * E3 - m * (R.T @ a_f)) - np.cross(omega, self.M_M_B @ omega)
        tau_s = tau_s + self.ff_torque_frd  # zero unless arm_feedforward
        if not self.known_terms:
            tau_s = np.zeros(3)
        tau = (M @ (omega_r_dot - Delta_omega_hat) + np.cross(omega, M @ omega) - self.K_omega @ r_omega
               - self.k_q * beta_v - tau_s)                                               # (45)
        tau_cmd = np.clip(tau, -self.tau_max, self.tau_max)

        # ---- the applied inputs, for the ESOs' next step: (13) and (30)
        if self.actuator_lag_s > 0.0 and dt > 0.0:  # the rotors' lag (see the module)
            b = 1.0 - math.exp(-dt / self.actuator_lag_s)
            self.f_act += b * (f - self.f_act)
            self.tau_act += b * (tau_cmd - self.tau_act)
        else:
            self.f_act, self.tau_act = f, tau_cmd.copy()
        self.u_v = G_NED + a_f - self.f_act * (R @ E3) / m
        self.u_omega = self.M_inv @ (self.tau_act - np.cross(omega, M @ omega) + tau_s)

        self._internals = plain({
            "p_tilde_ned_m": p_tilde, "r_v_ned_m_s": r_v, "delta_v_hat_ned_m_s2": Delta_v_hat,
            "delta_omega_hat_frd_rad_s2": Delta_omega_hat, "beta_v": beta_v, "r_omega_frd_rad_s": r_omega,
            "omega_d_frd_rad_s": omega_d, "a_f_ned_m_s2": a_f, "tau_s_frd_nm": tau_s, "thrust_n": f,
            "torque_frd_nm": tau_cmd, "sat_torque": [bool(x != y) for x, y in zip(tau, tau_cmd, strict=True)]})
        return ThrustTorques(f, tau_cmd)

    def _step_compiled(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        """:meth:`step` by its compiled twin (_kernels/eso_so3.py, tested equal); internals on demand."""
        K = self._kernel
        dt = float(dt_s)
        if dt != self._dt_key and dt > 0.0:
            Pp, Gp, Lp = self.eso_p._discrete(dt)
            Pw, Gw, Lw = self.eso_w._discrete(dt)
            self._mats = K.pack_eso_matrices(Pp, Gp, Lp, Pw, Gw, Lw)
            self._dt_key = dt
        mats = self._mats if self._mats is not None else np.zeros(K.E_N)  # dt <= 0: the ESOs not stepped
        out = self._out
        ok = K.eso_so3_step(_f64(state.pos_ned_m), _f64(state.vel_ned_m_s), _f64(state.q_frd2ned),
                            _f64(state.rates_frd_rad_s), _f64(reference.pos_ned_m), _f64(reference.vel_ned_m_s),
                            _f64(reference.acc_ned_m_s2), float(reference.yaw_rad), dt, self._P, self._X, mats, out)
        if not ok:
            self._internals = {"invalid_input": True}
            return ThrustTorques(math.nan, np.full(3, math.nan))
        self._internals = None  # built from out when asked (internals())
        return ThrustTorques(float(out[K.O_F]), out[K.O_TAU : K.O_TAU + 3].copy())

    def _limit_force(self, f_vec: np.ndarray) -> np.ndarray:
        """The force's tilt limited to max_tilt_rad (its vertical part kept, at least 10 % of hover) and its
        norm to the thrust range (not in the paper)."""
        F = np.array(f_vec, dtype=float)
        F[2] = max(F[2], 0.1 * self.m * GRAVITY_M_S2)   # NED: the force points down in the body's +z (up thrust)
        h = math.hypot(F[0], F[1])
        h_max = F[2] * math.tan(self.max_tilt_rad)
        if h > h_max:
            F[:2] *= h_max / h
        n = float(np.linalg.norm(F))
        if n > self.f_max:
            F *= self.f_max / n
        return F

    def internals(self) -> Mapping[str, Any]:
        if self._internals is None:  # the compiled step's, from its out vector
            K, o = self._kernel, self._out

            def v(i: int) -> list[float]:
                return [float(x) for x in o[i : i + 3]]

            self._internals = {
                "p_tilde_ned_m": v(K.O_PT), "r_v_ned_m_s": v(K.O_RV), "delta_v_hat_ned_m_s2": v(K.O_DV),
                "delta_omega_hat_frd_rad_s2": v(K.O_DW), "beta_v": v(K.O_BV), "r_omega_frd_rad_s": v(K.O_RW),
                "omega_d_frd_rad_s": v(K.O_WD), "a_f_ned_m_s2": v(K.O_AF), "tau_s_frd_nm": v(K.O_TS),
                "thrust_n": float(o[K.O_F]), "torque_frd_nm": v(K.O_TAU),
                "sat_torque": [bool(x) for x in o[K.O_SAT : K.O_SAT + 3]]}
        return self._internals

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "lambda_p": float(self.Lambda_p[0, 0]), "k_v": float(self.K_v[0, 0]),
                "lambda_q": float(self.Lambda_q[0, 0]), "k_omega": float(self.K_omega[0, 0]), "k_q": self.k_q,
                "w_p_rad_s": self.w_p, "w_omega_rad_s": self.w_omega,
                "deriv_filter_rad_s": self.deriv_filter_rad_s, "max_tilt_rad": self.max_tilt_rad,
                "payload_kg": self.payload_kg, "actuator_lag_s": self.actuator_lag_s,
                "omega_d_dot": self.use_omega_d_dot, "known_terms": self.known_terms,
                "tau_s_form": self.tau_s_form, "arm_feedforward": self.arm_feedforward, "mass_kg": self.m, "rate_hz": self.rate_hz, "impl": self.impl,
                "inertia_diag_kg_m2": list(self.vehicle.inertia_diag_kg_m2)}


PLUGINS = (
    PluginInfo("controller", EsoSo3.name, EsoSo3, (
        Param("lambda_p", float, PAPER_GAINS["lambda_p"], "1/s", "Lambda_p (Sec. VII)", low=0.0),
        Param("k_v", float, PAPER_GAINS["k_v"], "1/s", "K_v (Sec. VII)", low=0.0),
        Param("lambda_q", float, PAPER_GAINS["lambda_q"], "1/s", "Lambda_q (Sec. VII)", low=0.0),
        Param("k_omega", float, DEFAULT_GAINS["k_omega"], "N m s", "K_omega (half the paper's 3.4, see the doc)",
              low=0.0),
        Param("k_q", float, DEFAULT_GAINS["k_q"], "N m", "k_q = k_beta (half the paper's 8, see the doc)", low=0.0),
        Param("w_p_rad_s", float, 15.0, "rad/s", "position ESO bandwidth (eq. 15; not in the paper)", low=0.0),
        Param("w_omega_rad_s", float, 10.0, "rad/s", "attitude ESO bandwidth (eq. 33; not in the paper)",
              low=0.0),
        Param("deriv_filter_rad_s", float, 5.0, "rad/s", "low-pass of the R_d, w_d derivatives (not in the paper)",
              low=0.0),
        Param("max_tilt_rad", float, 0.6, "rad", "tilt limit of the force (not in the paper)", low=0.0),
        Param("payload_kg", float, 0.0, "kg", "payload at the end-effector, added to m_B + m_M", low=0.0,
              low_inclusive=True),
        Param("actuator_lag_s", float, None, "s", "rotor lag modelled in the ESOs' input (default: the profile's "
              "motor time constant)", low=0.0, low_inclusive=True),
        Param("omega_d_dot", bool, False, "", "use the differentiated w_d' in (43) (False: w_d' = 0)"),
        Param("known_terms", bool, True, "", "use a_f (13) and tau_s (31) from the arm state (False: the ESOs "
              "take all the coupling)"),
        Param("tau_s_form", str, "thrust", "", "tau_s: eq. 31 with R^-1 (g - u_v) (thrust, see the doc) or as "
              "printed (paper)", choices=("thrust", "paper")),
        Param("arm_feedforward", bool, False, "", "add the arm's coupling measured from its telemetry (mass points "
              "differentiated) to a_f and tau_s (not in the paper)"),
        Param("rate_hz", float, 100.0, "Hz", "control rate (the vehicle's lockstep frame must keep it)", low=0.0),
        Param("impl", str, "compiled", "", "the numba twin (compiled, tested equal) or plain NumPy (reference)",
              choices=("reference", "compiled")),
    ), "ESO aerial-manipulator paper's ESO-based SO(3) controller (Sec. VII gains), thrust + torques"),
)
