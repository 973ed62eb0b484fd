"""6-DoF multirotor rigid body: state layout, flat parameter vector, RK4 kernel, motors, drag, ground contact.

Everything here is pure (no I/O, no clock) and the kernels are numba ``@njit(cache=True)`` functions with
scalar loops, so other compiled loops (the autopilot's rate controller interleaved with physics steps) can
call them directly.  Why numba: one RK4 step of this model costs ~70-140 us with numpy (per-call overhead
of many tiny array operations), ~25 us as plain-Python math and ~1 us compiled; the project needs
>= 50,000 steps/s for one vehicle, which only the compiled form reaches with margin.

State vector ``x`` (float64, :data:`STATE_LAYOUT`, length ``N_BASE + n_rotors``)::

    x[0:3]   pos_ned_m          position of the centre of mass, world NED (ground at z = 0, z down)
    x[3:6]   vel_ned_m_s        velocity, world NED
    x[6:10]  q_frd2ned          attitude quaternion [w, x, y, z] (Hamilton), v_ned = R(q) v_frd
    x[10:13] rates_frd_rad_s    body angular rates, FRD
    x[13:]   rotor_speed_rad_s  one per rotor, in the profile's rotor order

The quaternion is renormalized after every step but its sign is left continuous (w may become negative).

Model (all in SI units):

* motors: first-order lag of the rotor speed ``w`` toward ``w_cmd(u)``, the speed whose thrust
  ``k_f w^2`` equals the profile's static command curve at normalized command ``u`` (zero at or below
  the idle command, saturated at ``max_speed_rad_s``); ``dw/dt = (w_cmd - w) / tau``.  ``u`` is held
  constant over a step (zero-order hold).
* rotor ``i``: thrust ``T_i = k_f w_i^2`` along its unit axis ``a_i`` (FRD, usually (0, 0, -1)); moment
  ``r_i x (T_i a_i)`` plus reaction torque ``yaw_sign_i * moment_ratio * T_i * (-a_i)`` (a CCW rotor,
  yaw_sign +1, yaws the body clockwise seen from above = positive FRD yaw).
* drag on the air-relative velocity ``v_air = R^T (v - wind)`` (FRD):
  ``F_i = -(c_lin_i + c_quad_i |v_air|) v_air_i`` per body axis (``|v_air|`` is the norm), angular damping
  ``-c_ang_i w_i``.
* ``m dv/dt = R (F_rotors + F_drag) + F_ext_ned + m g e_down``;
  ``J dw/dt = tau - w x J w`` with ``tau = tau_rotors + tau_damping + tau_ext_frd``;
  ``dq/dt = 1/2 q * (0, w)``.
* ground: :func:`ground_contact` after each step (z clamped at 0, no sinking, static friction while the
  rotor thrust's upward component does not exceed the weight).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned, euler_to_quat, quat_to_dcm_into, yaw_from_quat
from simplant.layout import Field, Layout

if TYPE_CHECKING:
    from firmware_profiles.schema import Profile

    from .disturbances import Uncertainty

__all__ = [
    "IX_POS",
    "IX_Q",
    "IX_RATES",
    "IX_ROTOR",
    "IX_VEL",
    "MAX_POLY",
    "N_BASE",
    "PARAM_LAYOUT",
    "P_ANG_DAMP",
    "P_G",
    "P_J",
    "P_JINV",
    "P_KF",
    "P_LIN_DRAG",
    "P_MASS",
    "P_MAX_SPEED",
    "P_MOMENT_RATIO",
    "P_N_POLY",
    "P_N_ROTORS",
    "P_POLY",
    "P_QUAD_DRAG",
    "P_ROTOR0",
    "P_TAU",
    "P_U_IDLE",
    "ROTOR_STRIDE",
    "STATE",
    "STATE_LAYOUT",
    "advance",
    "advance_batch",
    "command_for_thrust",
    "ground_contact",
    "initial_state",
    "pack_params",
    "rk4_step",
    "rk4_step_ws",
    "rotor_speed_for_command",
    "rotor_thrusts",
    "specific_force_frd",
    "thrust_for_command",
]

# ---------------------------------------------------------------------------------------------------------
# State layout (a model part adds its states with STATE_LAYOUT.extend: they follow the rotor speeds)
# ---------------------------------------------------------------------------------------------------------
STATE_LAYOUT = Layout("state", [
    Field("pos_ned_m", 3, "position of the centre of mass, world NED"),
    Field("vel_ned_m_s", 3, "velocity, world NED"),
    Field("q_frd2ned", 4, "attitude quaternion [w, x, y, z]"),
    Field("rates_frd_rad_s", 3, "body angular rates, FRD"),
    Field("rotor_speed_rad_s", "n_rotors", "one per rotor, in the profile's rotor order"),
])
IX_POS = STATE_LAYOUT.offset("pos_ned_m")
IX_VEL = STATE_LAYOUT.offset("vel_ned_m_s")
IX_Q = STATE_LAYOUT.offset("q_frd2ned")
IX_RATES = STATE_LAYOUT.offset("rates_frd_rad_s")
IX_ROTOR = STATE_LAYOUT.offset("rotor_speed_rad_s")
N_BASE = IX_ROTOR
STATE = {
    "pos_ned_m": STATE_LAYOUT.slice("pos_ned_m"),
    "vel_ned_m_s": STATE_LAYOUT.slice("vel_ned_m_s"),
    "q_frd2ned": STATE_LAYOUT.slice("q_frd2ned"),
    "rates_frd_rad_s": STATE_LAYOUT.slice("rates_frd_rad_s"),
    "rotor_speed_rad_s": slice(IX_ROTOR, None),
}
"""Names -> slices of the state vector (the rotor slice runs to the end)."""

# ---------------------------------------------------------------------------------------------------------
# Parameter vector layout (float64, see pack_params)
# ---------------------------------------------------------------------------------------------------------
MAX_POLY = 8
ROTOR_STRIDE = 7  # per rotor: pos_frd_m(3), axis_frd(3), yaw_sign(1)
PARAM_LAYOUT = Layout("plant_params", [
    Field("mass_kg", 1, "true mass"),
    Field("inertia_frd_kg_m2", 9, "true inertia, row-major 3x3"),
    Field("inertia_inv_frd", 9, "its inverse, row-major"),
    Field("gravity_m_s2", 1, "acts along +z NED"),
    Field("lin_drag_frd_n_s_m", 3, "linear drag per body axis, N/(m/s)"),
    Field("quad_drag_frd_n_s2_m2", 3, "quadratic drag per body axis, N/(m/s)^2"),
    Field("ang_damp_frd_nm_s_rad", 3, "angular damping per body axis, N m/(rad/s)"),
    Field("thrust_coeff_n_s2", 1, "thrust coefficient k_f, N/(rad/s)^2"),
    Field("moment_ratio_m", 1, "yaw reaction moment per newton of thrust"),
    Field("motor_tau_s", 1, "motor time constant"),
    Field("max_speed_rad_s", 1, "rotor speed limit"),
    Field("u_idle", 1, "normalized command at or below which the motor stops"),
    Field("n_rotors", 1, "number of rotors (stored as float)"),
    Field("n_poly", 1, "number of curve coefficients used (<= MAX_POLY)"),
    Field("thrust_poly_n", MAX_POLY, "per-rotor static thrust N as polynomial in normalized u, ascending powers"),
    Field("rotors", f"{ROTOR_STRIDE}*n_rotors", "per rotor: pos_frd_m (3), axis_frd (3), yaw_sign (1)"),
])
P_MASS = PARAM_LAYOUT.offset("mass_kg")
P_J = PARAM_LAYOUT.offset("inertia_frd_kg_m2")
P_JINV = PARAM_LAYOUT.offset("inertia_inv_frd")
P_G = PARAM_LAYOUT.offset("gravity_m_s2")
P_LIN_DRAG = PARAM_LAYOUT.offset("lin_drag_frd_n_s_m")
P_QUAD_DRAG = PARAM_LAYOUT.offset("quad_drag_frd_n_s2_m2")
P_ANG_DAMP = PARAM_LAYOUT.offset("ang_damp_frd_nm_s_rad")
P_KF = PARAM_LAYOUT.offset("thrust_coeff_n_s2")
P_MOMENT_RATIO = PARAM_LAYOUT.offset("moment_ratio_m")
P_TAU = PARAM_LAYOUT.offset("motor_tau_s")
P_MAX_SPEED = PARAM_LAYOUT.offset("max_speed_rad_s")
P_U_IDLE = PARAM_LAYOUT.offset("u_idle")
P_N_ROTORS = PARAM_LAYOUT.offset("n_rotors")
P_N_POLY = PARAM_LAYOUT.offset("n_poly")
P_POLY = PARAM_LAYOUT.offset("thrust_poly_n")
P_ROTOR0 = PARAM_LAYOUT.offset("rotors")


def _raw_poly_to_normalized(raw_min: float, raw_max: float, coeffs_raw: tuple[float, ...]) -> np.ndarray:
    """Coefficients of T(u) = sum c_k raw^k with raw = raw_min + u (raw_max - raw_min), ascending in u."""
    P = np.polynomial.polynomial
    lin = np.array([raw_min, raw_max - raw_min])
    out = np.zeros(1)
    power = np.ones(1)
    for c in coeffs_raw:
        out = P.polyadd(out, c * power)
        power = P.polymul(power, lin)
    return np.asarray(out, dtype=float)


def pack_params(profile: Profile, uncertainty: Uncertainty | None = None) -> np.ndarray:
    """Flat float64 parameter vector of the *true* plant described by ``profile``.

    Layout: the ``P_*`` offsets of this module.  ``uncertainty`` scales the true mass and inertia (the
    plant then differs from the nominal profile the controllers know).  A profile with an arm gets the
    arm block after the rotors (``simplant.physics.arm.pack_params_with_arm``: P_MASS is then the total
    mass with payload, P_J the base's own inertia).
    """
    if profile.geometry.n_rotors < 1:
        raise ValueError("profile has no rotors")
    m_scale = 1.0
    j_scale = np.ones(3)
    if uncertainty is not None:
        m_scale = float(uncertainty.mass_scale)
        j_scale = np.broadcast_to(np.asarray(uncertainty.inertia_scale, dtype=float), (3,)).copy()
        if m_scale <= 0.0 or np.any(j_scale <= 0.0):
            raise ValueError(f"uncertainty scales must be > 0, got {uncertainty}")
    mass = profile.vehicle.mass_kg * m_scale
    J = np.array(profile.vehicle.inertia, dtype=float)
    # scale each principal axis (for a diagonal inertia: I_xx, I_yy, I_zz); off-diagonals by sqrt products
    S = np.sqrt(np.outer(j_scale, j_scale))
    J = J * S
    if mass <= 0.0:
        raise ValueError(f"mass must be > 0, got {mass}")
    Jinv = np.linalg.inv(J)
    plant = profile.plant
    cmd = plant.command
    poly = _raw_poly_to_normalized(cmd.raw_min, cmd.raw_max, tuple(cmd.thrust_poly_raw_n))
    poly = np.trim_zeros(poly, "b") if np.any(poly) else np.zeros(1)
    if len(poly) > MAX_POLY:
        raise ValueError(f"command curve has degree {len(poly) - 1}, at most {MAX_POLY - 1} supported")
    n = profile.geometry.n_rotors
    p = np.zeros(PARAM_LAYOUT.size(n_rotors=n))
    p[P_MASS] = mass
    p[P_J : P_J + 9] = J.ravel()
    p[P_JINV : P_JINV + 9] = Jinv.ravel()
    p[P_G] = GRAVITY_M_S2
    p[P_LIN_DRAG : P_LIN_DRAG + 3] = plant.drag.linear_n_per_m_s
    p[P_QUAD_DRAG : P_QUAD_DRAG + 3] = plant.drag.quadratic_n_per_m2_s2
    p[P_ANG_DAMP : P_ANG_DAMP + 3] = plant.drag.angular_damping_nm_per_rad_s
    p[P_KF] = plant.motor.thrust_coefficient_n_s2
    p[P_MOMENT_RATIO] = profile.geometry.moment_ratio_m
    p[P_TAU] = plant.motor.time_constant_s
    p[P_MAX_SPEED] = plant.motor.max_speed_rad_s
    p[P_U_IDLE] = (cmd.idle_raw - cmd.raw_min) / (cmd.raw_max - cmd.raw_min)
    p[P_N_ROTORS] = n
    p[P_N_POLY] = len(poly)
    p[P_POLY : P_POLY + len(poly)] = poly
    if p[P_KF] <= 0.0 or p[P_TAU] <= 0.0 or p[P_MAX_SPEED] <= 0.0:
        raise ValueError("plant.motor: thrust coefficient, time constant and max speed must be > 0")
    for i, r in enumerate(profile.geometry.rotors):
        b = P_ROTOR0 + ROTOR_STRIDE * i
        axis = np.asarray(r.axis_frd, dtype=float)
        axis = axis / np.linalg.norm(axis)
        p[b : b + 3] = r.pos_frd_m
        p[b + 3 : b + 6] = axis
        p[b + 6] = r.yaw_sign
    if profile.arm is not None:
        return _arm.pack_params_with_arm(profile, p)
    return p


def initial_state(n_rotors: int, params: np.ndarray | None = None) -> np.ndarray:
    """At rest on the ground at the origin, level, facing north, motors stopped (and, with an arm's
    ``params``, the arm's states after the rotors: at its setpoints, at rest)."""
    x = np.zeros(STATE_LAYOUT.size(n_rotors=n_rotors))
    x[IX_Q] = 1.0
    if params is not None and _arm.has_arm(params):
        xa = np.zeros(len(_arm.ARM_STATE_FIELDS) * 3)
        ab = _arm.arm_param_offset(n_rotors)
        xa[0:3] = params[ab + _arm.A_CMD : ab + _arm.A_CMD + 3]
        x = np.concatenate([x, xa])
    return x


# ---------------------------------------------------------------------------------------------------------
# Motors and command curve
# ---------------------------------------------------------------------------------------------------------
@njit(cache=True)
def thrust_for_command(u: float, params: np.ndarray) -> float:
    """Static thrust (N) of one rotor at normalized command ``u`` (clipped to [0, 1]), the true curve."""
    if u > 1.0:
        u = 1.0
    if u <= params[P_U_IDLE] or u <= 0.0:
        return 0.0
    n = int(params[P_N_POLY])
    t = 0.0
    for k in range(n - 1, -1, -1):
        t = t * u + params[P_POLY + k]
    return t if t > 0.0 else 0.0


@njit(cache=True)
def rotor_speed_for_command(u: float, params: np.ndarray) -> float:
    """Steady-state rotor speed (rad/s) the motor settles to at normalized command ``u``."""
    t = thrust_for_command(u, params)
    w = math.sqrt(t / params[P_KF])
    wmax = params[P_MAX_SPEED]
    return w if w < wmax else wmax


@njit(cache=True)
def command_for_thrust(thrust_n: float, params: np.ndarray) -> float:
    """Exact inverse of the (monotonic) true curve: smallest u with thrust_for_command(u) >= thrust_n.

    Bisection to machine precision (used for exact hover commands in tests; saturates at 0 and 1).
    """
    if thrust_n <= 0.0:
        return 0.0
    if thrust_for_command(1.0, params) <= thrust_n:
        return 1.0
    lo = 0.0
    hi = 1.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if thrust_for_command(mid, params) < thrust_n:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-17:
            break
    return hi


@njit(cache=True)
def rotor_thrusts(x: np.ndarray, params: np.ndarray, out: np.ndarray) -> None:
    """Per-rotor thrust (N) from the rotor speeds in ``x`` into ``out`` (n,)."""
    kf = params[P_KF]
    n = int(params[P_N_ROTORS])
    for i in range(n):
        w = x[IX_ROTOR + i]
        out[i] = kf * w * w


# ---------------------------------------------------------------------------------------------------------
# Dynamics
# ---------------------------------------------------------------------------------------------------------
@njit(cache=True)
def _forces_frd(x, params, wind_ned_m_s, R, out):
    """Body force (rotors + drag) in FRD into out[0:3], rotor + damping torque FRD into out[3:6]."""
    kf = params[P_KF]
    km = params[P_MOMENT_RATIO]
    n = int(params[P_N_ROTORS])
    fx = 0.0
    fy = 0.0
    fz = 0.0
    tx = 0.0
    ty = 0.0
    tz = 0.0
    for i in range(n):
        w = x[IX_ROTOR + i]
        T = kf * w * w
        b = P_ROTOR0 + ROTOR_STRIDE * i
        rx = params[b]
        ry = params[b + 1]
        rz = params[b + 2]
        ax = params[b + 3] * T
        ay = params[b + 4] * T
        az = params[b + 5] * T
        ys = params[b + 6] * km
        fx += ax
        fy += ay
        fz += az
        tx += ry * az - rz * ay - ys * ax
        ty += rz * ax - rx * az - ys * ay
        tz += rx * ay - ry * ax - ys * az
    # air-relative velocity in FRD: R^T (v - wind)
    vax = x[IX_VEL] - wind_ned_m_s[0]
    vay = x[IX_VEL + 1] - wind_ned_m_s[1]
    vaz = x[IX_VEL + 2] - wind_ned_m_s[2]
    bx = R[0, 0] * vax + R[1, 0] * vay + R[2, 0] * vaz
    by = R[0, 1] * vax + R[1, 1] * vay + R[2, 1] * vaz
    bz = R[0, 2] * vax + R[1, 2] * vay + R[2, 2] * vaz
    sp = math.sqrt(bx * bx + by * by + bz * bz)
    fx -= (params[P_LIN_DRAG] + params[P_QUAD_DRAG] * sp) * bx
    fy -= (params[P_LIN_DRAG + 1] + params[P_QUAD_DRAG + 1] * sp) * by
    fz -= (params[P_LIN_DRAG + 2] + params[P_QUAD_DRAG + 2] * sp) * bz
    tx -= params[P_ANG_DAMP] * x[IX_RATES]
    ty -= params[P_ANG_DAMP + 1] * x[IX_RATES + 1]
    tz -= params[P_ANG_DAMP + 2] * x[IX_RATES + 2]
    out[0] = fx
    out[1] = fy
    out[2] = fz
    out[3] = tx
    out[4] = ty
    out[5] = tz


@njit(cache=True)
def _deriv(x, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, out, wrench):
    """dx/dt into ``out``; ``w_cmd`` (n,) are the commanded steady-state rotor speeds; ``wrench`` (6,)
    scratch."""
    R = np.empty((3, 3))
    _deriv_r(x, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, out, wrench, R)


@njit(cache=True)
def _deriv_r(x, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, out, wrench, R):
    """:func:`_deriv` with the rotation matrix scratch ``R`` (3, 3) given (allocation free)."""
    quat_to_dcm_into(x[IX_Q], x[IX_Q + 1], x[IX_Q + 2], x[IX_Q + 3], R)
    _forces_frd(x, params, wind_ned, R, wrench)
    fx = wrench[0]
    fy = wrench[1]
    fz = wrench[2]
    inv_m = 1.0 / params[P_MASS]
    out[0] = x[3]
    out[1] = x[4]
    out[2] = x[5]
    out[3] = (R[0, 0] * fx + R[0, 1] * fy + R[0, 2] * fz + f_ext_ned[0]) * inv_m
    out[4] = (R[1, 0] * fx + R[1, 1] * fy + R[1, 2] * fz + f_ext_ned[1]) * inv_m
    out[5] = (R[2, 0] * fx + R[2, 1] * fy + R[2, 2] * fz + f_ext_ned[2]) * inv_m + params[P_G]
    # quaternion kinematics dq/dt = 1/2 q * (0, w)
    q0 = x[6]
    q1 = x[7]
    q2 = x[8]
    q3 = x[9]
    wx = x[10]
    wy = x[11]
    wz = x[12]
    out[6] = 0.5 * (-q1 * wx - q2 * wy - q3 * wz)
    out[7] = 0.5 * (q0 * wx + q2 * wz - q3 * wy)
    out[8] = 0.5 * (q0 * wy - q1 * wz + q3 * wx)
    out[9] = 0.5 * (q0 * wz + q1 * wy - q2 * wx)
    # Euler's equation J dw/dt = tau - w x J w
    J = params
    jwx = J[P_J] * wx + J[P_J + 1] * wy + J[P_J + 2] * wz
    jwy = J[P_J + 3] * wx + J[P_J + 4] * wy + J[P_J + 5] * wz
    jwz = J[P_J + 6] * wx + J[P_J + 7] * wy + J[P_J + 8] * wz
    mx = wrench[3] + tau_ext_frd[0] - (wy * jwz - wz * jwy)
    my = wrench[4] + tau_ext_frd[1] - (wz * jwx - wx * jwz)
    mz = wrench[5] + tau_ext_frd[2] - (wx * jwy - wy * jwx)
    out[10] = J[P_JINV] * mx + J[P_JINV + 1] * my + J[P_JINV + 2] * mz
    out[11] = J[P_JINV + 3] * mx + J[P_JINV + 4] * my + J[P_JINV + 5] * mz
    out[12] = J[P_JINV + 6] * mx + J[P_JINV + 7] * my + J[P_JINV + 8] * mz
    n = int(params[P_N_ROTORS])
    inv_tau = 1.0 / params[P_TAU]
    for i in range(n):
        out[IX_ROTOR + i] = (w_cmd[i] - x[IX_ROTOR + i]) * inv_tau


@njit(cache=True)
def work_size(nx: int) -> int:
    """Length of an allocation-free :func:`rk4_step_ws` scratch for a state of length ``nx`` (with room for
    the arm's scratch, used only by arm vehicles)."""
    return 6 * nx + 15 + _arm.ARM_RK4_N


@njit(cache=True)
def rk4_step_ws(x, u_cmd, params, ext_force_ned_n, ext_torque_frd_nm, wind_ned_m_s, dt_s, work):
    """One classical RK4 step of ``dt_s`` in place, without allocation apart from rotation matrices.

    ``work`` is a scratch array of at least ``6 * len(x) + 6`` float64 (reuse it between calls; with
    :func:`work_size` ``(len(x))`` = ``6 * len(x) + 15`` elements the step allocates nothing at all).
    Inputs are held constant over the step.  Ground contact is *not* applied (call
    :func:`ground_contact` afterwards).
    """
    nx = x.shape[0]
    n = int(params[P_N_ROTORS])
    if _arm.has_arm(params):
        _rk4_arm(x, u_cmd, params, ext_force_ned_n, ext_torque_frd_nm, wind_ned_m_s, dt_s, work)
        return
    k1 = work[0:nx]
    k2 = work[nx : 2 * nx]
    k3 = work[2 * nx : 3 * nx]
    k4 = work[3 * nx : 4 * nx]
    xt = work[4 * nx : 5 * nx]
    wc = work[5 * nx : 5 * nx + n]
    wr = work[6 * nx : 6 * nx + 6]
    if work.shape[0] >= 6 * nx + 15:
        R = work[6 * nx + 6 : 6 * nx + 15].reshape((3, 3))
    else:
        R = np.empty((3, 3))
    for i in range(n):
        wc[i] = rotor_speed_for_command(u_cmd[i], params)
    _deriv_r(x, wc, params, ext_force_ned_n, ext_torque_frd_nm, wind_ned_m_s, k1, wr, R)
    h = 0.5 * dt_s
    for j in range(nx):
        xt[j] = x[j] + h * k1[j]
    _deriv_r(xt, wc, params, ext_force_ned_n, ext_torque_frd_nm, wind_ned_m_s, k2, wr, R)
    for j in range(nx):
        xt[j] = x[j] + h * k2[j]
    _deriv_r(xt, wc, params, ext_force_ned_n, ext_torque_frd_nm, wind_ned_m_s, k3, wr, R)
    for j in range(nx):
        xt[j] = x[j] + dt_s * k3[j]
    _deriv_r(xt, wc, params, ext_force_ned_n, ext_torque_frd_nm, wind_ned_m_s, k4, wr, R)
    s = dt_s / 6.0
    for j in range(nx):
        x[j] += s * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    qn = math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])
    for j in range(6, 10):
        x[j] /= qn
    for i in range(n):
        if x[IX_ROTOR + i] < 0.0:
            x[IX_ROTOR + i] = 0.0


@njit(cache=True)
def _rk4_arm(x, u_cmd, params, ext_force_ned_n, ext_torque_frd_nm, wind_ned_m_s, dt_s, work):
    """:func:`rk4_step_ws` of an arm vehicle (simplant.physics.arm.rk4_arm)."""
    nx = x.shape[0]
    n = int(params[P_N_ROTORS])
    if work.shape[0] < 6 * nx + 15 + _arm.ARM_RK4_N:
        work = np.zeros(6 * nx + 15 + _arm.ARM_RK4_N)
    wc = work[5 * nx : 5 * nx + n]
    for i in range(n):
        wc[i] = rotor_speed_for_command(u_cmd[i], params)
    _arm.rk4_arm(x, wc, params, ext_force_ned_n, ext_torque_frd_nm, wind_ned_m_s, dt_s, work)
    qn = math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])
    for j in range(6, 10):
        x[j] /= qn
    for i in range(n):
        if x[IX_ROTOR + i] < 0.0:
            x[IX_ROTOR + i] = 0.0


@njit(cache=True)
def rk4_step(x, u_cmd, params, ext_force_ned_n, ext_torque_frd_nm, wind_ned_m_s, dt_s):
    """One RK4 step of ``dt_s`` in place (allocates its scratch; see :func:`rk4_step_ws`).

    ``u_cmd`` (n,) normalized motor commands, ``ext_force_ned_n`` (3,), ``ext_torque_frd_nm`` (3,),
    ``wind_ned_m_s`` (3,) air velocity for the drag model.  Ground contact not applied.
    """
    work = np.empty(6 * x.shape[0] + 6)
    rk4_step_ws(x, u_cmd, params, ext_force_ned_n, ext_torque_frd_nm, wind_ned_m_s, dt_s, work)


@njit(cache=True)
def _thrust_up_n(x, params):
    """Upward (-z NED) component of the total rotor force at the rotor speeds in ``x``."""
    R = R_frd2ned(x[IX_Q : IX_Q + 4])
    kf = params[P_KF]
    n = int(params[P_N_ROTORS])
    fx = 0.0
    fy = 0.0
    fz = 0.0
    for i in range(n):
        w = x[IX_ROTOR + i]
        T = kf * w * w
        b = P_ROTOR0 + ROTOR_STRIDE * i
        fx += params[b + 3] * T
        fy += params[b + 4] * T
        fz += params[b + 5] * T
    return -(R[2, 0] * fx + R[2, 1] * fy + R[2, 2] * fz)


@njit(cache=True)
def ground_contact(x, params):
    """Apply the ground at z = 0 (NED) in place; returns ``landed``.

    When the vehicle is at or below the ground it is put back on it (z = 0) and cannot move down.  While
    the rotors' upward thrust does not exceed the weight it rests: velocity and rates are zeroed (static
    friction) and it stands level on its legs (roll and pitch 0, yaw kept).  With more thrust than weight
    it keeps its upward motion and leaves the ground.
    """
    if x[2] < 0.0:
        return False
    x[2] = 0.0
    if x[5] > 0.0:
        x[5] = 0.0
    if _thrust_up_n(x, params) > params[P_MASS] * params[P_G]:
        return False
    for j in range(3, 6):
        x[j] = 0.0
    for j in range(10, 13):
        x[j] = 0.0
    if x[7] != 0.0 or x[8] != 0.0:
        q = euler_to_quat(0.0, 0.0, yaw_from_quat(x[IX_Q : IX_Q + 4]))
        for j in range(4):
            x[IX_Q + j] = q[j]
    return True


@njit(cache=True)
def specific_force_frd(x, params, ext_force_ned_n, wind_ned_m_s, landed, out):
    """What an ideal accelerometer measures (m/s^2, FRD) in state ``x``: non-gravitational force / mass.

    In flight: (rotor thrust + drag + R^T F_ext) / m.  Resting on the ground (``landed``): the ground's
    reaction cancels gravity, so the reading is -R^T g (``(0, 0, -g)`` when level).
    Written into ``out`` (3,).
    """
    R = R_frd2ned(x[IX_Q : IX_Q + 4])
    if not landed and _arm.has_arm(params):
        _arm.specific_force_arm(x, params, ext_force_ned_n, out)
        return
    if landed:
        g = params[P_G]
        out[0] = -R[2, 0] * g
        out[1] = -R[2, 1] * g
        out[2] = -R[2, 2] * g
        return
    wr = np.empty(6)
    _forces_frd(x, params, wind_ned_m_s, R, wr)
    inv_m = 1.0 / params[P_MASS]
    for i in range(3):
        fe = R[0, i] * ext_force_ned_n[0] + R[1, i] * ext_force_ned_n[1] + R[2, i] * ext_force_ned_n[2]
        out[i] = (wr[i] + fe) * inv_m


@njit(cache=True)
def advance(x, u_cmd, params, forces_ned_n, torques_frd_nm, winds_ned_m_s, dt_s, k):
    """Run ``k`` RK4 steps (each followed by ground contact) in place; row ``i`` of the (k, 3) input
    arrays is held during step ``i``.  Returns ``landed`` after the last step."""
    work = np.zeros(work_size(x.shape[0]))
    landed = False
    for i in range(k):
        rk4_step_ws(x, u_cmd, params, forces_ned_n[i], torques_frd_nm[i], winds_ned_m_s[i], dt_s, work)
        landed = ground_contact(x, params)
    return landed


@njit(cache=True)
def advance_batch(X, U, P, forces_ned_n, torques_frd_nm, winds_ned_m_s, dt_s, k, landed_out):
    """Batched form: ``N`` independent vehicles of the same rotor count, ``k`` steps each, in place.

    ``X`` (N, nx) states, ``U`` (N, n) commands, ``P`` (N, n_params) parameter vectors (vehicles may
    differ, e.g. Monte-Carlo uncertainty), ``forces_ned_n``/``torques_frd_nm``/``winds_ned_m_s`` (N, k, 3);
    ``landed_out`` (N,) bool receives each vehicle's ``landed`` after its last step.  Serial over vehicles
    (the machine's cores are shared); one Python call for the whole batch.
    """
    nv = X.shape[0]
    work = np.zeros(work_size(X.shape[1]))
    for v in range(nv):
        x = X[v]
        landed = False
        for i in range(k):
            rk4_step_ws(
                x, U[v], P[v], forces_ned_n[v, i], torques_frd_nm[v, i], winds_ned_m_s[v, i], dt_s, work
            )
            landed = ground_contact(x, P[v])
        landed_out[v] = landed


from . import arm as _arm  # noqa: E402  (the arm's kernels use this module's layout and forces)
