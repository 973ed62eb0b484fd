"""The Delta arm as real dynamics under the base (issue 15): servos, kinematics, coupling (numba kernels).

The arm adds its part in one place, through the declared layouts:

* state: :data:`ARM_STATE_FIELDS` after the rotor speeds (``STATE_LAYOUT.extend``): the joint angles q (3)
  and rates q' (3);
* parameters: :data:`ARM_PARAM_LAYOUT` after the rotor block (``PARAM_LAYOUT.extend``): geometry, the
  servo loop, the masses and the three servo setpoints ``arm_joint_cmd_rad`` (an input slot, written by
  :func:`set_joint_command` and held over the steps like the motor commands).
  :func:`rigid_body.rk4_step_ws` takes the arm path when the parameter vector is longer than the arm-less
  one (:func:`has_arm`); arm-less vehicles run exactly the code they ran before.

Model (SI, body FRD about the quadcopter's centre of gravity O, the paper's Sigma_B):

* servo i (the paper's Dynamixel under PID): a cascaded position -> velocity loop,
  ``v_ref = sat(w_p (q_cmd - q), max_speed)``, ``q'' = sat(w_v (v_ref - q'), a_max)``, with
  ``w_v = 2 zeta w_n``, ``w_p = w_n / (2 zeta)`` (unsaturated: the second-order loop of natural frequency
  w_n and damping zeta) and ``a_max = stall torque / the joint's inertia`` at the home pose
  (upper arm m_U l_U^2 / 3, half the lower arm and a third of platform + payload at the elbow).  The
  servo is stiff: the load of the base's motion on it does not slow it (position control rejects it).
* kinematics: eq. 2-3 (firmware_profiles.delta_arm; the same formulas compiled), p_E^D' and p_E^D'' from
  eq. 2 differentiated once and twice.
* mass model: thin rods as two point masses each (``delta_arm.ROD_S``: exact mass, centre of mass and
  inertia), the mounting base at p_F, platform + payload at p_E: 14 point masses r_k in FRD.
* the base is a rigid body (m_B, M = ``delta_arm.base_rigid_body``) carrying the points; Newton-Euler of
  the whole system about O with the points' prescribed motion (r_k, r_k', r_k'' relative to the body):

      m a_O - [c]x w'               = F + m g_B - w x (w x c) - 2 w x c' - c''
      [c]x a_O + (M + M_M) w'       = tau + c x g_B - w x ((M + M_M) w) - sum m_k r_k x (2 w x r_k' + r_k'')

  with ``c = sum m_k r_k = m p_C^B`` (the base's own centre is O), ``M_M = sum m_k S(r_k)`` the arm's
  inertia about O (the paper's M_M^B), F and tau the rotor, drag and external wrench in FRD, m the total
  mass, g_B gravity in FRD, a_O the inertial acceleration of O in FRD (``v' = R a_O``).  The first row is
  exactly the paper's eq. 6-7; the second is the exact form of eq. 8 for this mass model (the paper's
  eq. 8 has an extra ``(m_B + m_M)^2 / m_M`` term no derivation of a rigid base with moving point masses
  gives; see :func:`truth_terms`, which reports tau_c as the exact coupling torque).  Solved by its
  Schur complement (the 3 x 3 inertia about the combined centre of mass).

The arm does not touch the ground (the ground contact acts on O as for every vehicle).
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from firmware_profiles import delta_arm as da
from simplant.layout import Field, Layout

from . import rigid_body as rb

if TYPE_CHECKING:
    from firmware_profiles.schema import Profile

__all__ = [
    "ARM_PARAM_LAYOUT",
    "ARM_STATE_FIELDS",
    "ARM_WORK_N",
    "TRUTH_LAYOUT",
    "arm_param_offset",
    "arm_state_offset",
    "has_arm",
    "pack_arm_params",
    "set_joint_command",
    "truth_terms",
]

ARM_STATE_FIELDS = (
    Field("arm_joint_rad", 3, "Delta arm joint angles q (after the rotor speeds)"),
    Field("arm_joint_rate_rad_s", 3, "Delta arm joint rates q'"),
)
ARM_PARAM_LAYOUT = Layout("arm_params", [
    Field("arm_r_f_m", 1, "r_F"),
    Field("arm_r_m_m", 1, "r_M"),
    Field("arm_l_u_m", 1, "l_U"),
    Field("arm_l_l_m", 1, "l_L"),
    Field("arm_rotation_arm2frd", 9, "R_D^B row-major"),
    Field("arm_origin_frd_m", 3, "p_F^B"),
    Field("arm_joint_min_rad", 1, ""),
    Field("arm_joint_max_rad", 1, ""),
    Field("arm_servo_w_p_1_s", 1, "position-loop gain w_n / (2 zeta)"),
    Field("arm_servo_w_v_1_s", 1, "velocity-loop gain 2 zeta w_n"),
    Field("arm_servo_max_speed_rad_s", 1, ""),
    Field("arm_servo_max_accel_rad_s2", 1, "stall torque / joint inertia"),
    Field("arm_mass_base_kg", 1, "mounting base at p_F"),
    Field("arm_mass_upper_link_kg", 1, "each"),
    Field("arm_mass_lower_link_kg", 1, "each"),
    Field("arm_mass_platform_kg", 1, "platform + payload at p_E"),
    Field("arm_joint_cmd_rad", 3, "INPUT: the servo setpoints (held like the motor commands)"),
])
A_RF = ARM_PARAM_LAYOUT.offset("arm_r_f_m")
A_RM = ARM_PARAM_LAYOUT.offset("arm_r_m_m")
A_LU = ARM_PARAM_LAYOUT.offset("arm_l_u_m")
A_LL = ARM_PARAM_LAYOUT.offset("arm_l_l_m")
A_ROT = ARM_PARAM_LAYOUT.offset("arm_rotation_arm2frd")
A_PF = ARM_PARAM_LAYOUT.offset("arm_origin_frd_m")
A_QMIN = ARM_PARAM_LAYOUT.offset("arm_joint_min_rad")
A_QMAX = ARM_PARAM_LAYOUT.offset("arm_joint_max_rad")
A_WP = ARM_PARAM_LAYOUT.offset("arm_servo_w_p_1_s")
A_WV = ARM_PARAM_LAYOUT.offset("arm_servo_w_v_1_s")
A_VMAX = ARM_PARAM_LAYOUT.offset("arm_servo_max_speed_rad_s")
A_AMAX = ARM_PARAM_LAYOUT.offset("arm_servo_max_accel_rad_s2")
A_MB = ARM_PARAM_LAYOUT.offset("arm_mass_base_kg")
A_MU = ARM_PARAM_LAYOUT.offset("arm_mass_upper_link_kg")
A_ML = ARM_PARAM_LAYOUT.offset("arm_mass_lower_link_kg")
A_MP = ARM_PARAM_LAYOUT.offset("arm_mass_platform_kg")
A_CMD = ARM_PARAM_LAYOUT.offset("arm_joint_cmd_rad")
A_N = ARM_PARAM_LAYOUT.size()

# one evaluation of the arm's kinematics (a block: what the base's dynamics need from the arm at one time),
# then scratch; slices of the RK4 work array (rigid_body.work_size)
ARM_WORK = Layout("arm_work", [
    Field("qdd_rad_s2", 3), Field("p_arm_m", 3), Field("pd_arm_m_s", 3), Field("pdd_arm_m_s2", 3),
    Field("c_frd_kg_m", 3, "sum m r (FRD, from O)"), Field("c1_frd_kg_m_s", 3, "sum m r'"),
    Field("c2_frd_kg_m_s2", 3, "sum m r''"), Field("mm_frd_kg_m2", 9, "M_M^B"),
    Field("k_frd_nm", 3, "sum m r x r''"), Field("pm_frd_kg_m2_s", 9, "sum m r' r^T"),
    Field("wdot_frd_rad_s2", 3), Field("acc_frd_m_s2", 3),
    Field("h_arm_m", 9), Field("dh_arm_m", 9), Field("d2h_arm_m", 9), Field("a_rows_m", 9),
])
W_QDD = ARM_WORK.offset("qdd_rad_s2")
W_P = ARM_WORK.offset("p_arm_m")
W_PD = ARM_WORK.offset("pd_arm_m_s")
W_PDD = ARM_WORK.offset("pdd_arm_m_s2")
W_C = ARM_WORK.offset("c_frd_kg_m")
W_C1 = ARM_WORK.offset("c1_frd_kg_m_s")
W_C2 = ARM_WORK.offset("c2_frd_kg_m_s2")
W_MM = ARM_WORK.offset("mm_frd_kg_m2")
W_K = ARM_WORK.offset("k_frd_nm")
W_PM = ARM_WORK.offset("pm_frd_kg_m2_s")
W_WDOT = ARM_WORK.offset("wdot_frd_rad_s2")
W_ACC = ARM_WORK.offset("acc_frd_m_s2")
W_H = ARM_WORK.offset("h_arm_m")
W_DH = ARM_WORK.offset("dh_arm_m")
W_D2H = ARM_WORK.offset("d2h_arm_m")
W_A = ARM_WORK.offset("a_rows_m")
ARM_WORK_N = ARM_WORK.size()
BLOCK_N = W_WDOT
"""The kinematic block (q'' ... sum m r' r^T) at the start of ARM_WORK."""
# the RK4 of an arm vehicle: one evaluation scratch, the blocks at t, t + h/2, t + h, the cache key of the
# block at t (valid flag, q, q', q_cmd) and the arm's own RK4 stages
ARM_RK4_N = ARM_WORK_N + 3 * BLOCK_N + 10 + 36

TRUTH_LAYOUT = Layout("arm_truth", [
    Field("q_rad", 3, "joint angles"),
    Field("qd_rad_s", 3, "joint rates"),
    Field("qdd_rad_s2", 3, "joint accelerations"),
    Field("p_e_arm_m", 3, "end-effector p_E^D, arm frame"),
    Field("v_e_arm_m_s", 3, "its rate, arm frame"),
    Field("p_e_frd_m", 3, "p_E^B, body FRD"),
    Field("p_e_ned_m", 3, "p_E = p + R p_E^B, world NED"),
    Field("p_c_frd_m", 3, "p_C^B: centre of mass of the whole vehicle, FRD, from O"),
    Field("pd_c_frd_m_s", 3, "p_C^B'"),
    Field("pdd_c_frd_m_s2", 3, "p_C^B''"),
    Field("wdot_frd_rad_s2", 3, "omega'"),
    Field("delta_v_ned_m_s2", 3, "eq. 14: -R (w' x p_C + 2 w x p_C' + p_C'')"),
    Field("delta_w_frd_rad_s2", 3, "eq. 29: w' - M^-1 (tau - w x M w + tau_s), tau_s eq. 31"),
    Field("f_c_ned_n", 3, "eq. 7"),
    Field("tau_c_frd_nm", 3, "exact coupling torque: M w' - tau + w x M w"),
    Field("a_f_ned_m_s2", 3, "eq. 13: -R w x (w x p_C)"),
    Field("tau_s_frd_nm", 3, "eq. 31: m p_C x R^T g - w x (M_M w)"),
    Field("m_m_frd_kg_m2", 9, "M_M^B: the arm's inertia about O, FRD, row-major"),
    Field("mass_total_kg", 1, "m_B + m_M (with payload)"),
])
TRUTH_N = TRUTH_LAYOUT.size()
_T = {f.name: TRUTH_LAYOUT.offset(f.name) for f in TRUTH_LAYOUT.fields}
T_Q, T_QD, T_QDD = _T["q_rad"], _T["qd_rad_s"], _T["qdd_rad_s2"]
T_PE, T_VE, T_PEB, T_PEN = _T["p_e_arm_m"], _T["v_e_arm_m_s"], _T["p_e_frd_m"], _T["p_e_ned_m"]
T_PC, T_PCD, T_PCDD, T_WD = _T["p_c_frd_m"], _T["pd_c_frd_m_s"], _T["pdd_c_frd_m_s2"], _T["wdot_frd_rad_s2"]
T_DV, T_DW, T_FC, T_TC = _T["delta_v_ned_m_s2"], _T["delta_w_frd_rad_s2"], _T["f_c_ned_n"], _T["tau_c_frd_nm"]
T_AF, T_TS, T_MM, T_M = _T["a_f_ned_m_s2"], _T["tau_s_frd_nm"], _T["m_m_frd_kg_m2"], _T["mass_total_kg"]

_COS_PHI = np.array([math.cos(p) for p in da.PHI_RAD])
_SIN_PHI = np.array([math.sin(p) for p in da.PHI_RAD])
# unit vector towards joint i in the arm frame: u_i = (-cos phi_i, sin phi_i, 0)
UX0, UX1, UX2 = -math.cos(da.PHI_RAD[0]), -math.cos(da.PHI_RAD[1]), -math.cos(da.PHI_RAD[2])
UY0, UY1, UY2 = math.sin(da.PHI_RAD[0]), math.sin(da.PHI_RAD[1]), math.sin(da.PHI_RAD[2])
S1, S2 = da.ROD_S


@functools.lru_cache(maxsize=16)
def arm_param_offset(n_rotors: int) -> int:
    """First slot of the arm block in the parameter vector (``PARAM_LAYOUT.extend``, after the rotors)."""
    return rb.PARAM_LAYOUT.extend(*ARM_PARAM_LAYOUT.fields).offset("arm_r_f_m", n_rotors=n_rotors)


@functools.lru_cache(maxsize=16)
def arm_state_offset(n_rotors: int) -> int:
    """First slot of the arm's states (``STATE_LAYOUT.extend``, after the rotor speeds)."""
    return rb.STATE_LAYOUT.extend(*ARM_STATE_FIELDS).offset("arm_joint_rad", n_rotors=n_rotors)


def joint_inertia_kg_m2(arm: da.DeltaArm) -> float:
    """The inertia one servo moves at the home pose (see the module docstring), kg m^2."""
    return (arm.mass_upper_link_kg / 3.0 + 0.5 * arm.mass_lower_link_kg
            + (arm.mass_platform_kg + arm.payload_kg) / 3.0) * arm.l_u_m**2


def pack_arm_params(arm: da.DeltaArm) -> np.ndarray:
    """The arm block of the parameter vector (:data:`ARM_PARAM_LAYOUT`), setpoints at the home pose."""
    a = np.zeros(A_N)
    a[A_RF], a[A_RM], a[A_LU], a[A_LL] = arm.r_f_m, arm.r_m_m, arm.l_u_m, arm.l_l_m
    a[A_ROT : A_ROT + 9] = arm.R_arm2frd.ravel()
    a[A_PF : A_PF + 3] = arm.origin_frd_m
    a[A_QMIN], a[A_QMAX] = arm.joint_min_rad, arm.joint_max_rad
    s = arm.servo
    a[A_WP] = s.natural_freq_rad_s / (2.0 * s.damping)
    a[A_WV] = 2.0 * s.damping * s.natural_freq_rad_s
    a[A_VMAX] = s.max_speed_rad_s
    a[A_AMAX] = s.stall_torque_nm / joint_inertia_kg_m2(arm)
    a[A_MB], a[A_MU], a[A_ML] = arm.mass_base_kg, arm.mass_upper_link_kg, arm.mass_lower_link_kg
    a[A_MP] = arm.mass_platform_kg + arm.payload_kg
    a[A_CMD : A_CMD + 3] = arm.home_joint_rad
    return a


def pack_params_with_arm(profile: Profile, base: np.ndarray) -> np.ndarray:
    """``base`` (the arm-less vector of rb.pack_params, mass and inertia of the whole vehicle) turned into
    the arm vehicle's: P_MASS the total mass with payload, P_J/P_JINV the base's own inertia M, then the
    arm block."""
    arm = profile.arm
    assert arm is not None
    m_vehicle = float(base[rb.P_MASS])
    J_vehicle = base[rb.P_J : rb.P_J + 9].reshape(3, 3)
    m_b, J_b = da.base_rigid_body(m_vehicle, J_vehicle, arm)
    if not m_b > 0.0 or not np.linalg.eigvalsh(0.5 * (J_b + J_b.T)).min() > 0.0:
        raise ValueError(f"{profile.name}: the base left after the arm has no positive mass/inertia")
    p = np.concatenate([base, pack_arm_params(arm)])
    p[rb.P_MASS] = m_b + arm.mass_kg
    p[rb.P_J : rb.P_J + 9] = J_b.ravel()
    p[rb.P_JINV : rb.P_JINV + 9] = np.linalg.inv(J_b).ravel()
    return p


@njit(cache=True)
def has_arm(params: np.ndarray) -> bool:
    n = int(params[rb.P_N_ROTORS])
    return params.shape[0] > rb.P_ROTOR0 + rb.ROTOR_STRIDE * n


def set_joint_command(params: np.ndarray, q_cmd_rad) -> None:
    """Write the three servo setpoints (rad) into the parameter vector, clipped to the joint limits."""
    ab = arm_param_offset(int(params[rb.P_N_ROTORS]))
    lo = float(params[ab + A_QMIN])
    hi = float(params[ab + A_QMAX])
    for i in range(3):
        params[ab + A_CMD + i] = min(max(float(q_cmd_rad[i]), lo), hi)


@njit(cache=True)
def ik(params, p, out):
    """Elbow-out inverse kinematics of ``p`` (arm frame) into out (3,), compiled twin of
    ``delta_arm.inverse_kinematics`` without its checks; returns False when out of reach."""
    n = int(params[rb.P_N_ROTORS])
    ab = rb.P_ROTOR0 + rb.ROTOR_STRIDE * n
    r = params[ab + A_RF] - params[ab + A_RM]
    lu = params[ab + A_LU]
    ll = params[ab + A_LL]
    for i in range(3):
        ux = UX0 if i == 0 else (UX1 if i == 1 else UX2)
        uy = UY0 if i == 0 else (UY1 if i == 1 else UY2)
        a = p[0] * ux + p[1] * uy - r
        t = -p[0] * uy + p[1] * ux
        z = p[2]
        k = (a * a + t * t + z * z + lu * lu - ll * ll) / (2.0 * lu)
        rho = math.sqrt(a * a + z * z)
        if rho < 1e-12 or abs(k) > rho:
            return False
        qi = math.atan2(z, a) + math.acos(k / rho)
        out[i] = (qi + math.pi) % (2.0 * math.pi) - math.pi
    return True


# ------------------------------------------------------------------------------------------- kernels
@njit(cache=True, inline="always")
def _sat(v, lim):
    if v > lim:
        return lim
    if v < -lim:
        return -lim
    return v


@njit(cache=True)
def _solve3(A, b0, b1, b2, out, o):
    """Solve the 3x3 row-major A (9,) for b into out[o:o+3] (Cramer); returns det."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = A[0], A[1], A[2], A[3], A[4], A[5], A[6], A[7], A[8]
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    inv = 1.0 / det
    out[o] = (b0 * c00 + b1 * (a02 * a21 - a01 * a22) + b2 * (a01 * a12 - a02 * a11)) * inv
    out[o + 1] = (b0 * c01 + b1 * (a00 * a22 - a02 * a20) + b2 * (a02 * a10 - a00 * a12)) * inv
    out[o + 2] = (b0 * c02 + b1 * (a01 * a20 - a00 * a21) + b2 * (a00 * a11 - a01 * a10)) * inv
    return det


@njit(cache=True)
def _fk_into(h, lower, out, o):
    """Lower intersection of the spheres of radius ``lower`` about the rows of h (9,): out[o:o+3]."""
    ex0, ex1, ex2 = h[3] - h[0], h[4] - h[1], h[5] - h[2]
    d = math.sqrt(ex0 * ex0 + ex1 * ex1 + ex2 * ex2)
    ex0, ex1, ex2 = ex0 / d, ex1 / d, ex2 / d
    a0, a1, a2 = h[6] - h[0], h[7] - h[1], h[8] - h[2]
    i = ex0 * a0 + ex1 * a1 + ex2 * a2
    ey0, ey1, ey2 = a0 - i * ex0, a1 - i * ex1, a2 - i * ex2
    j = math.sqrt(ey0 * ey0 + ey1 * ey1 + ey2 * ey2)
    ey0, ey1, ey2 = ey0 / j, ey1 / j, ey2 / j
    ez0 = ex1 * ey2 - ex2 * ey1
    ez1 = ex2 * ey0 - ex0 * ey2
    ez2 = ex0 * ey1 - ex1 * ey0
    x = 0.5 * d
    y = (i * i + j * j - 2.0 * i * x) / (2.0 * j)
    z2 = lower * lower - x * x - y * y
    z = math.sqrt(z2) if z2 > 0.0 else 0.0
    if ez2 > 0.0:  # the lower solution
        z = -z
    out[o] = h[0] + x * ex0 + y * ey0 + z * ez0
    out[o + 1] = h[1] + x * ex1 + y * ey1 + z * ez1
    out[o + 2] = h[2] + x * ex2 + y * ey2 + z * ez2


@njit(cache=True)
def fk(params, q, out):
    """p_E^D of joint vector q (3,) into out (3,) (compiled eq. 2-3, tested equal to delta_arm)."""
    n = int(params[rb.P_N_ROTORS])
    ab = rb.P_ROTOR0 + rb.ROTOR_STRIDE * n
    r = params[ab + A_RF] - params[ab + A_RM]
    lu = params[ab + A_LU]
    h = np.empty(9)
    for i in range(3):
        ux = UX0 if i == 0 else (UX1 if i == 1 else UX2)
        uy = UY0 if i == 0 else (UY1 if i == 1 else UY2)
        rho = r + lu * math.cos(q[i])
        h[3 * i] = rho * ux
        h[3 * i + 1] = rho * uy
        h[3 * i + 2] = lu * math.sin(q[i])
    _fk_into(h, params[ab + A_LL], out, 0)


@njit(cache=True)
def _add_point(B, m, rx, ry, rz, vx, vy, vz, ax, ay, az):
    """Accumulate one point mass (arm-frame position, velocity, acceleration) into the arm-frame sums of
    block B: m r, m r', m r'', m r r^T (upper entries), m r x r'', m r' r^T."""
    B[W_C] += m * rx
    B[W_C + 1] += m * ry
    B[W_C + 2] += m * rz
    B[W_C1] += m * vx
    B[W_C1 + 1] += m * vy
    B[W_C1 + 2] += m * vz
    B[W_C2] += m * ax
    B[W_C2 + 1] += m * ay
    B[W_C2 + 2] += m * az
    mx = m * rx
    my = m * ry
    mz = m * rz
    B[W_MM] += mx * rx
    B[W_MM + 4] += my * ry
    B[W_MM + 8] += mz * rz
    B[W_MM + 1] += mx * ry
    B[W_MM + 2] += mx * rz
    B[W_MM + 5] += my * rz
    B[W_K] += my * az - mz * ay
    B[W_K + 1] += mz * ax - mx * az
    B[W_K + 2] += mx * ay - my * ax
    mvx = m * vx
    mvy = m * vy
    mvz = m * vz
    B[W_PM] += mvx * rx
    B[W_PM + 1] += mvx * ry
    B[W_PM + 2] += mvx * rz
    B[W_PM + 3] += mvy * rx
    B[W_PM + 4] += mvy * ry
    B[W_PM + 5] += mvy * rz
    B[W_PM + 6] += mvz * rx
    B[W_PM + 7] += mvz * ry
    B[W_PM + 8] += mvz * rz


@njit(cache=True)
def _rot_sym(B, o, Rd, Q):
    """Q (9,) = R B[o] R^T for the symmetric 3x3 stored as upper entries in B[o : o + 9]."""
    q00, q11, q22 = B[o], B[o + 4], B[o + 8]
    q01, q02, q12 = B[o + 1], B[o + 2], B[o + 5]
    for i in range(3):
        r0, r1, r2 = Rd[3 * i], Rd[3 * i + 1], Rd[3 * i + 2]
        t0 = q00 * r0 + q01 * r1 + q02 * r2
        t1 = q01 * r0 + q11 * r1 + q12 * r2
        t2 = q02 * r0 + q12 * r1 + q22 * r2
        for j in range(3):
            Q[3 * j + i] = Rd[3 * j] * t0 + Rd[3 * j + 1] * t1 + Rd[3 * j + 2] * t2


@njit(cache=True)
def _sums_to_frd(B, Rd, pf0, pf1, pf2, m_arm, Q):
    """The arm-frame sums of block B -> FRD about O (r = R_D^B r_D + p_F), in place:
    c = R c_D + m p_F, c' = R c'_D, c'' = R c''_D, M_M = tr(S) I - S with S = R S_D R^T + (R c_D) p_F^T +
    p_F (R c_D)^T + m p_F p_F^T, K = R K_D + p_F x c'', P = R P_D R^T + c' p_F^T.  Q (9,) scratch."""
    for o in (W_C, W_C1, W_C2, W_K):
        a0, a1, a2 = B[o], B[o + 1], B[o + 2]
        B[o] = Rd[0] * a0 + Rd[1] * a1 + Rd[2] * a2
        B[o + 1] = Rd[3] * a0 + Rd[4] * a1 + Rd[5] * a2
        B[o + 2] = Rd[6] * a0 + Rd[7] * a1 + Rd[8] * a2
    rc0, rc1, rc2 = B[W_C], B[W_C + 1], B[W_C + 2]  # R c_D
    B[W_C] = rc0 + m_arm * pf0
    B[W_C + 1] = rc1 + m_arm * pf1
    B[W_C + 2] = rc2 + m_arm * pf2
    e0, e1, e2 = B[W_C2], B[W_C2 + 1], B[W_C2 + 2]
    B[W_K] += pf1 * e2 - pf2 * e1
    B[W_K + 1] += pf2 * e0 - pf0 * e2
    B[W_K + 2] += pf0 * e1 - pf1 * e0
    pf = (pf0, pf1, pf2)
    rc = (rc0, rc1, rc2)
    _rot_sym(B, W_MM, Rd, Q)
    for i in range(3):
        for j in range(3):
            Q[3 * i + j] += rc[i] * pf[j] + pf[i] * rc[j] + m_arm * pf[i] * pf[j]
    tr = Q[0] + Q[4] + Q[8]
    for k in range(9):
        B[W_MM + k] = -Q[k]
    B[W_MM] += tr
    B[W_MM + 4] += tr
    B[W_MM + 8] += tr
    # P = R P_D R^T + c' p_F^T (P_D is a full 3x3)
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += (B[W_PM + 3 * k] * Rd[3 * j] + B[W_PM + 3 * k + 1] * Rd[3 * j + 1]
                        + B[W_PM + 3 * k + 2] * Rd[3 * j + 2]) * Rd[3 * i + k]
            Q[3 * i + j] = acc
    d = (B[W_C1], B[W_C1 + 1], B[W_C1 + 2])
    for i in range(3):
        for j in range(3):
            B[W_PM + 3 * i + j] = Q[3 * i + j] + d[i] * pf[j]


@njit(cache=True)
def arm_kin(q, qd, params, ab, B, S):
    """The arm at joint state (q, q') (3,) each: the servos' q'', the kinematics (eq. 2-3 and their
    derivatives) and the mass sums in FRD, into block B (:data:`BLOCK_N`); S: ARM_WORK scratch."""
    rf = params[ab + A_RF]
    rm = params[ab + A_RM]
    lu = params[ab + A_LU]
    wp = params[ab + A_WP]
    wv = params[ab + A_WV]
    vmax = params[ab + A_VMAX]
    amax = params[ab + A_AMAX]
    h = S[W_H : W_H + 9]
    dh = S[W_DH : W_DH + 9]
    d2h = S[W_D2H : W_D2H + 9]
    A = S[W_A : W_A + 9]
    # servos
    for i in range(3):
        vref = _sat(wp * (params[ab + A_CMD + i] - q[i]), vmax)
        B[W_QDD + i] = _sat(wv * (vref - qd[i]), amax)
    # eq. 3 and its derivatives in q
    r = rf - rm
    for i in range(3):
        ux = UX0 if i == 0 else (UX1 if i == 1 else UX2)
        uy = UY0 if i == 0 else (UY1 if i == 1 else UY2)
        c = math.cos(q[i])
        s = math.sin(q[i])
        rho = r + lu * c
        h[3 * i] = rho * ux
        h[3 * i + 1] = rho * uy
        h[3 * i + 2] = lu * s
        dh[3 * i] = -lu * s * ux
        dh[3 * i + 1] = -lu * s * uy
        dh[3 * i + 2] = lu * c
        d2h[3 * i] = -lu * c * ux
        d2h[3 * i + 1] = -lu * c * uy
        d2h[3 * i + 2] = -lu * s
    _fk_into(h, params[ab + A_LL], B, W_P)
    p0, p1, p2 = B[W_P], B[W_P + 1], B[W_P + 2]
    b = S[W_WDOT : W_WDOT + 3]  # temporary
    for i in range(3):
        A[3 * i] = p0 - h[3 * i]
        A[3 * i + 1] = p1 - h[3 * i + 1]
        A[3 * i + 2] = p2 - h[3 * i + 2]
        b[i] = (A[3 * i] * dh[3 * i] + A[3 * i + 1] * dh[3 * i + 1] + A[3 * i + 2] * dh[3 * i + 2]) * qd[i]
    _solve3(A, b[0], b[1], b[2], B, W_PD)
    for i in range(3):
        qdi = qd[i]
        qdd = B[W_QDD + i]
        e0 = B[W_PD] - dh[3 * i] * qdi
        e1 = B[W_PD + 1] - dh[3 * i + 1] * qdi
        e2 = B[W_PD + 2] - dh[3 * i + 2] * qdi
        hd0 = dh[3 * i] * qdd + d2h[3 * i] * qdi * qdi
        hd1 = dh[3 * i + 1] * qdd + d2h[3 * i + 1] * qdi * qdi
        hd2 = dh[3 * i + 2] * qdd + d2h[3 * i + 2] * qdi * qdi
        b[i] = A[3 * i] * hd0 + A[3 * i + 1] * hd1 + A[3 * i + 2] * hd2 - (e0 * e0 + e1 * e1 + e2 * e2)
    _solve3(A, b[0], b[1], b[2], B, W_PDD)
    # point masses -> arm-frame sums -> FRD about O
    for j in range(W_C, W_PM + 9):
        B[j] = 0.0
    mu = 0.5 * params[ab + A_MU]
    ml = 0.5 * params[ab + A_ML]
    mp = params[ab + A_MP]
    m_arm = params[ab + A_MB] + 6.0 * (mu + ml) + mp  # the mounting base sits at the arm frame's origin
    pd0, pd1, pd2 = B[W_PD], B[W_PD + 1], B[W_PD + 2]
    pa0, pa1, pa2 = B[W_PDD], B[W_PDD + 1], B[W_PDD + 2]
    for i in range(3):
        ux = UX0 if i == 0 else (UX1 if i == 1 else UX2)
        uy = UY0 if i == 0 else (UY1 if i == 1 else UY2)
        qdi = qd[i]
        qdd = B[W_QDD + i]
        j0, j1 = rf * ux, rf * uy
        # elbow E = h + r_M u (its rates are those of h)
        E0, E1, E2 = h[3 * i] + rm * ux, h[3 * i + 1] + rm * uy, h[3 * i + 2]
        Ed0, Ed1, Ed2 = dh[3 * i] * qdi, dh[3 * i + 1] * qdi, dh[3 * i + 2] * qdi
        Ea0 = dh[3 * i] * qdd + d2h[3 * i] * qdi * qdi
        Ea1 = dh[3 * i + 1] * qdd + d2h[3 * i + 1] * qdi * qdi
        Ea2 = dh[3 * i + 2] * qdd + d2h[3 * i + 2] * qdi * qdi
        # attachment on the platform T = p + r_M u
        T0, T1, T2 = p0 + rm * ux, p1 + rm * uy, p2
        for k in range(2):
            s = S1 if k == 0 else S2
            _add_point(B, mu, j0 + s * (E0 - j0), j1 + s * (E1 - j1), s * E2,
                       s * Ed0, s * Ed1, s * Ed2, s * Ea0, s * Ea1, s * Ea2)
            _add_point(B, ml, E0 + s * (T0 - E0), E1 + s * (T1 - E1), E2 + s * (T2 - E2),
                       Ed0 + s * (pd0 - Ed0), Ed1 + s * (pd1 - Ed1), Ed2 + s * (pd2 - Ed2),
                       Ea0 + s * (pa0 - Ea0), Ea1 + s * (pa1 - Ea1), Ea2 + s * (pa2 - Ea2))
    _add_point(B, mp, p0, p1, p2, pd0, pd1, pd2, pa0, pa1, pa2)
    Rd = params[ab + A_ROT : ab + A_ROT + 9]
    _sums_to_frd(B, Rd, params[ab + A_PF], params[ab + A_PF + 1], params[ab + A_PF + 2], m_arm, h)


@njit(cache=True)
def newton_euler(x, params, wrench, f_ext_ned, tau_ext_frd, R, B, S):
    """Base + arm points about O (module docstring) with the arm's block B at this time and the base's
    state x: w' into S[W_WDOT], a_O (FRD) into S[W_ACC].  ``wrench``: rotor + drag force and torque (FRD)."""
    m = params[rb.P_MASS]
    g = params[rb.P_G]
    w0, w1, w2 = x[rb.IX_RATES], x[rb.IX_RATES + 1], x[rb.IX_RATES + 2]
    gb0, gb1, gb2 = g * R[2, 0], g * R[2, 1], g * R[2, 2]
    c0, c1, c2 = B[W_C], B[W_C + 1], B[W_C + 2]
    fe0 = R[0, 0] * f_ext_ned[0] + R[1, 0] * f_ext_ned[1] + R[2, 0] * f_ext_ned[2]
    fe1 = R[0, 1] * f_ext_ned[0] + R[1, 1] * f_ext_ned[1] + R[2, 1] * f_ext_ned[2]
    fe2 = R[0, 2] * f_ext_ned[0] + R[1, 2] * f_ext_ned[1] + R[2, 2] * f_ext_ned[2]
    # w x c, w x (w x c)
    wc0, wc1, wc2 = w1 * c2 - w2 * c1, w2 * c0 - w0 * c2, w0 * c1 - w1 * c0
    wwc0, wwc1, wwc2 = w1 * wc2 - w2 * wc1, w2 * wc0 - w0 * wc2, w0 * wc1 - w1 * wc0
    d0, d1, d2 = B[W_C1], B[W_C1 + 1], B[W_C1 + 2]
    wd0, wd1, wd2 = w1 * d2 - w2 * d1, w2 * d0 - w0 * d2, w0 * d1 - w1 * d0
    rt0 = wrench[0] + fe0 + m * gb0 - wwc0 - 2.0 * wd0 - B[W_C2]
    rt1 = wrench[1] + fe1 + m * gb1 - wwc1 - 2.0 * wd1 - B[W_C2 + 1]
    rt2 = wrench[2] + fe2 + m * gb2 - wwc2 - 2.0 * wd2 - B[W_C2 + 2]
    # sum m r x (2 w x r' + r'') = K + 2 (w tr(P) - P w)
    P = B[W_PM : W_PM + 9]
    trp = P[0] + P[4] + P[8]
    k0 = B[W_K] + 2.0 * (w0 * trp - (P[0] * w0 + P[1] * w1 + P[2] * w2))
    k1 = B[W_K + 1] + 2.0 * (w1 * trp - (P[3] * w0 + P[4] * w1 + P[5] * w2))
    k2 = B[W_K + 2] + 2.0 * (w2 * trp - (P[6] * w0 + P[7] * w1 + P[8] * w2))
    # J_O = M + M_M
    J = S[W_A : W_A + 9]
    for k in range(9):
        J[k] = params[rb.P_J + k] + B[W_MM + k]
    jw0 = J[0] * w0 + J[1] * w1 + J[2] * w2
    jw1 = J[3] * w0 + J[4] * w1 + J[5] * w2
    jw2 = J[6] * w0 + J[7] * w1 + J[8] * w2
    rr0 = wrench[3] + tau_ext_frd[0] + (c1 * gb2 - c2 * gb1) - (w1 * jw2 - w2 * jw1) - k0
    rr1 = wrench[4] + tau_ext_frd[1] + (c2 * gb0 - c0 * gb2) - (w2 * jw0 - w0 * jw2) - k1
    rr2 = wrench[5] + tau_ext_frd[2] + (c0 * gb1 - c1 * gb0) - (w0 * jw1 - w1 * jw0) - k2
    # (J_O + [c]x[c]x / m) w' = rr - c x rt / m
    im = 1.0 / m
    cc = c0 * c0 + c1 * c1 + c2 * c2
    J[0] += (c0 * c0 - cc) * im
    J[4] += (c1 * c1 - cc) * im
    J[8] += (c2 * c2 - cc) * im
    J[1] += c0 * c1 * im
    J[3] += c0 * c1 * im
    J[2] += c0 * c2 * im
    J[6] += c0 * c2 * im
    J[5] += c1 * c2 * im
    J[7] += c1 * c2 * im
    _solve3(J, rr0 - (c1 * rt2 - c2 * rt1) * im, rr1 - (c2 * rt0 - c0 * rt2) * im,
            rr2 - (c0 * rt1 - c1 * rt0) * im, S, W_WDOT)
    a0, a1, a2 = S[W_WDOT], S[W_WDOT + 1], S[W_WDOT + 2]
    # a_O = (rt + c x w') / m
    S[W_ACC] = (rt0 + c1 * a2 - c2 * a1) * im
    S[W_ACC + 1] = (rt1 + c2 * a0 - c0 * a2) * im
    S[W_ACC + 2] = (rt2 + c0 * a1 - c1 * a0) * im


@njit(cache=True)
def arm_eval(x, params, n, wrench, f_ext_ned, tau_ext_frd, R, S):
    """One full evaluation at state x (the arm's block at the start of S, then w' and a_O)."""
    ab = rb.P_ROTOR0 + rb.ROTOR_STRIDE * n
    ia = rb.N_BASE + n
    arm_kin(x[ia : ia + 3], x[ia + 3 : ia + 6], params, ab, S, S)
    newton_euler(x, params, wrench, f_ext_ned, tau_ext_frd, R, S, S)


@njit(cache=True)
def _base_deriv(x, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, out, wrench, R, B, S, n):
    """d/dt of the base's part of x (position ... rotor speeds) with the arm's block B at this time."""
    quat_to_dcm_into_(x, R)
    rb._forces_frd(x, params, wind_ned, R, wrench)
    newton_euler(x, params, wrench, f_ext_ned, tau_ext_frd, R, B, S)
    out[0] = x[3]
    out[1] = x[4]
    out[2] = x[5]
    a0, a1, a2 = S[W_ACC], S[W_ACC + 1], S[W_ACC + 2]
    out[3] = R[0, 0] * a0 + R[0, 1] * a1 + R[0, 2] * a2
    out[4] = R[1, 0] * a0 + R[1, 1] * a1 + R[1, 2] * a2
    out[5] = R[2, 0] * a0 + R[2, 1] * a1 + R[2, 2] * a2
    q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
    wx, wy, wz = x[10], x[11], x[12]
    out[6] = 0.5 * (-q1 * wx - q2 * wy - q3 * wz)
    out[7] = 0.5 * (q0 * wx + q2 * wz - q3 * wy)
    out[8] = 0.5 * (q0 * wy - q1 * wz + q3 * wx)
    out[9] = 0.5 * (q0 * wz + q1 * wy - q2 * wx)
    out[10] = S[W_WDOT]
    out[11] = S[W_WDOT + 1]
    out[12] = S[W_WDOT + 2]
    inv_tau = 1.0 / params[rb.P_TAU]
    for i in range(n):
        out[rb.IX_ROTOR + i] = (w_cmd[i] - x[rb.IX_ROTOR + i]) * inv_tau


@njit(cache=True)
def deriv_arm(x, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, out, wrench, R, S):
    """dx/dt of an arm vehicle into ``out`` (rigid_body._deriv_r's arm twin), arm states included."""
    n = int(params[rb.P_N_ROTORS])
    ab = rb.P_ROTOR0 + rb.ROTOR_STRIDE * n
    ia = rb.N_BASE + n
    arm_kin(x[ia : ia + 3], x[ia + 3 : ia + 6], params, ab, S, S)
    _base_deriv(x, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, out, wrench, R, S, S, n)
    for i in range(3):
        out[ia + i] = x[ia + 3 + i]
        out[ia + 3 + i] = S[W_QDD + i]


@njit(cache=True)
def _servo_qdd(params, ab, q, qd, i):
    vref = _sat(params[ab + A_WP] * (params[ab + A_CMD + i] - q), params[ab + A_VMAX])
    return _sat(params[ab + A_WV] * (vref - qd), params[ab + A_AMAX])


@njit(cache=True)
def rk4_arm(x, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, dt_s, work):
    """One RK4 step of an arm vehicle in place (``work``: rigid_body.work_size).

    The arm's own states (q, q') do not depend on the base (stiff servos), so they take their own RK4
    step first; the base's RK4 then sees the arm as a known motion evaluated at t, t + h/2 and t + h (the
    midpoint state by cubic Hermite interpolation from the ends, O(h^4)): two kinematic evaluations per
    step (the one at t is the previous step's end, kept with its key) instead of four, none for an arm at
    rest on its setpoint."""
    nx = x.shape[0]
    n = int(params[rb.P_N_ROTORS])
    ab = rb.P_ROTOR0 + rb.ROTOR_STRIDE * n
    ia = rb.N_BASE + n
    k1 = work[0:nx]
    k2 = work[nx : 2 * nx]
    k3 = work[2 * nx : 3 * nx]
    k4 = work[3 * nx : 4 * nx]
    xt = work[4 * nx : 5 * nx]
    wr = work[6 * nx : 6 * nx + 6]
    R = work[6 * nx + 6 : 6 * nx + 15].reshape((3, 3))
    o = 6 * nx + 15
    S = work[o : o + ARM_WORK_N]
    o += ARM_WORK_N
    B0 = work[o : o + BLOCK_N]
    BM = work[o + BLOCK_N : o + 2 * BLOCK_N]
    B1 = work[o + 2 * BLOCK_N : o + 3 * BLOCK_N]
    o += 3 * BLOCK_N
    key = work[o : o + 10]
    y = work[o + 10 : o + 46]  # 6 stages of the arm's 6 states
    # the block at t: the previous step's end if it was computed for this very arm state and setpoint
    fresh = key[0] == 1.0
    for i in range(3):
        if key[1 + i] != x[ia + i] or key[4 + i] != x[ia + 3 + i] or key[7 + i] != params[ab + A_CMD + i]:
            fresh = False
    if fresh:
        for j in range(BLOCK_N):
            B0[j] = B1[j]
    else:
        arm_kin(x[ia : ia + 3], x[ia + 3 : ia + 6], params, ab, B0, S)
    h = 0.5 * dt_s
    # an arm at rest on its setpoint (q' = 0 and the servo's q'' = 0) stays exactly where it is over the
    # step: its block is the same at t, t + h/2 and t + h (no kinematics to evaluate)
    rest = True
    for i in range(3):
        if x[ia + 3 + i] != 0.0 or B0[W_QDD + i] != 0.0:
            rest = False
    if rest:
        for j in range(BLOCK_N):
            BM[j] = B0[j]
            B1[j] = B0[j]
        for i in range(3):
            y[30 + i] = x[ia + i]
            y[33 + i] = 0.0
    else:  # the arm's RK4 (servo only): y[0:6] start, y[6:12] .. y[24:30] stages, y[30:36] the end
        for i in range(3):
            q = x[ia + i]
            qd = x[ia + 3 + i]
            a1 = B0[W_QDD + i]
            q2 = q + h * qd
            qd2 = qd + h * a1
            a2 = _servo_qdd(params, ab, q2, qd2, i)
            q3 = q + h * qd2
            qd3 = qd + h * a2
            a3 = _servo_qdd(params, ab, q3, qd3, i)
            q4 = q + dt_s * qd3
            qd4 = qd + dt_s * a3
            a4 = _servo_qdd(params, ab, q4, qd4, i)
            y[30 + i] = q + dt_s / 6.0 * (qd + 2.0 * qd2 + 2.0 * qd3 + qd4)
            y[33 + i] = qd + dt_s / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        arm_kin(y[30:33], y[33:36], params, ab, B1, S)
        for i in range(3):  # the midpoint by cubic Hermite (q with q', q' with q'')
            q0, q1 = x[ia + i], y[30 + i]
            v0, v1 = x[ia + 3 + i], y[33 + i]
            y[i] = 0.5 * (q0 + q1) + 0.125 * dt_s * (v0 - v1)
            y[3 + i] = 0.5 * (v0 + v1) + 0.125 * dt_s * (B0[W_QDD + i] - B1[W_QDD + i])
        arm_kin(y[0:3], y[3:6], params, ab, BM, S)
    # the base's RK4 with the arm's blocks at t, t + h/2, t + h
    nb = ia
    _base_deriv(x, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, k1, wr, R, B0, S, n)
    for j in range(nb):
        xt[j] = x[j] + h * k1[j]
    _base_deriv(xt, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, k2, wr, R, BM, S, n)
    for j in range(nb):
        xt[j] = x[j] + h * k2[j]
    _base_deriv(xt, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, k3, wr, R, BM, S, n)
    for j in range(nb):
        xt[j] = x[j] + dt_s * k3[j]
    _base_deriv(xt, w_cmd, params, f_ext_ned, tau_ext_frd, wind_ned, k4, wr, R, B1, S, n)
    s = dt_s / 6.0
    for j in range(nb):
        x[j] += s * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    for i in range(6):
        x[ia + i] = y[30 + i]
    key[0] = 1.0
    for i in range(3):
        key[1 + i] = x[ia + i]
        key[4 + i] = x[ia + 3 + i]
        key[7 + i] = params[ab + A_CMD + i]


@njit(cache=True, inline="always")
def quat_to_dcm_into_(x, R):
    rb.quat_to_dcm_into(x[rb.IX_Q], x[rb.IX_Q + 1], x[rb.IX_Q + 2], x[rb.IX_Q + 3], R)


@njit(cache=True)
def specific_force_arm(x, params, f_ext_ned, out):
    """Accelerometer at O (FRD): a_O - g_B, with the arm's coupling (no external torque)."""
    n = int(params[rb.P_N_ROTORS])
    R = np.empty((3, 3))
    wrench = np.empty(6)
    S = np.empty(ARM_WORK_N)
    quat_to_dcm_into_(x, R)
    rb._forces_frd(x, params, np.zeros(3), R, wrench)
    arm_eval(x, params, n, wrench, f_ext_ned, np.zeros(3), R, S)
    g = params[rb.P_G]
    for i in range(3):
        out[i] = S[W_ACC + i] - g * R[2, i]


@njit(cache=True)
def truth_terms(x, params, f_ext_ned, tau_ext_frd, wind_ned, out):
    """The arm's true state and coupling terms at state x (:data:`TRUTH_LAYOUT`) into out (TRUTH_N,)."""
    n = int(params[rb.P_N_ROTORS])
    ia = rb.N_BASE + n
    R = np.empty((3, 3))
    wrench = np.empty(6)
    S = np.empty(ARM_WORK_N)
    quat_to_dcm_into_(x, R)
    rb._forces_frd(x, params, wind_ned, R, wrench)
    arm_eval(x, params, n, wrench, f_ext_ned, tau_ext_frd, R, S)
    ab = rb.P_ROTOR0 + rb.ROTOR_STRIDE * n
    Rd = params[ab + A_ROT : ab + A_ROT + 9]
    m = params[rb.P_MASS]
    g = params[rb.P_G]
    w = x[rb.IX_RATES : rb.IX_RATES + 3]
    for i in range(3):
        out[T_Q + i] = x[ia + i]
        out[T_QD + i] = x[ia + 3 + i]
        out[T_QDD + i] = S[W_QDD + i]
        out[T_PE + i] = S[W_P + i]
        out[T_VE + i] = S[W_PD + i]
        out[T_PC + i] = S[W_C + i] / m
        out[T_PCD + i] = S[W_C1 + i] / m
        out[T_PCDD + i] = S[W_C2 + i] / m
        out[T_WD + i] = S[W_WDOT + i]
    for i in range(3):
        out[T_PEB + i] = (Rd[3 * i] * S[W_P] + Rd[3 * i + 1] * S[W_P + 1] + Rd[3 * i + 2] * S[W_P + 2]
                          + params[ab + A_PF + i])
    for i in range(3):
        out[T_PEN + i] = x[rb.IX_POS + i] + (R[i, 0] * out[T_PEB] + R[i, 1] * out[T_PEB + 1]
                                             + R[i, 2] * out[T_PEB + 2])
    pc = out[T_PC : T_PC + 3]
    pcd = out[T_PCD : T_PCD + 3]
    pcdd = out[T_PCDD : T_PCDD + 3]
    wd = out[T_WD : T_WD + 3]
    wpc = np.cross(w, pc)
    wwpc = np.cross(w, wpc)
    inner = np.cross(wd, pc) + 2.0 * np.cross(w, pcd) + pcdd
    af = -(R @ wwpc)
    dv = -(R @ inner)
    for i in range(3):
        out[T_AF + i] = af[i]
        out[T_DV + i] = dv[i]
        out[T_FC + i] = -m * (R[i, 0] * (wwpc[0] + inner[0]) + R[i, 1] * (wwpc[1] + inner[1])
                              + R[i, 2] * (wwpc[2] + inner[2]))
    M = params[rb.P_J : rb.P_J + 9].reshape((3, 3))
    Minv = params[rb.P_JINV : rb.P_JINV + 9].reshape((3, 3))
    MM = S[W_MM : W_MM + 9].reshape((3, 3))
    for k in range(9):
        out[T_MM + k] = S[W_MM + k]
    tau = np.empty(3)
    for i in range(3):
        tau[i] = wrench[3 + i] + tau_ext_frd[i]
    g_b = np.array([g * R[2, 0], g * R[2, 1], g * R[2, 2]])
    tau_s = m * np.cross(pc, g_b) - np.cross(w, MM @ w)
    tau_c = M @ wd - tau + np.cross(w, M @ w)
    dw = wd - Minv @ (tau - np.cross(w, M @ w) + tau_s)
    for i in range(3):
        out[T_TS + i] = tau_s[i]
        out[T_TC + i] = tau_c[i]
        out[T_DW + i] = dw[i]
    out[T_M] = m
