"""The Delta arm of the ESO aerial-manipulator paper: geometry, masses, servos and kinematics (pure NumPy).

Shared truth for simplant (the arm's dynamics, ``simplant/physics/arm.py``) and flightsvc (the cooperative
planner's inverse kinematics, the known coupling terms a_f and tau_s).  Loaded from the ``[arm]`` section of
a profile (``profile.arm`` is ``None`` on profiles without one); nothing here does I/O.

Frames (paper Sec. II-B, Table I):

* arm frame Sigma_D ("arm"): origin at the centre p_F of the arm's mounting base, x along the arm base's
  forward axis, **z up** (away from the end-effector), y = z x x.  The paper's workspace (Table II) has
  ``z_E^D`` in [-0.30, -0.15] m, i.e. the end-effector hangs below the base at negative z.
* body frame Sigma_B: the project's FRD body frame, origin at the quadcopter's centre of gravity.
  ``p^B = R_D^B p^D + p_F^B`` (eq. 1); the bundled profile mounts the arm with ``R_D^B = diag(1, -1, -1)``
  (FLU -> FRD) a few cm below the quadcopter.  The conversions are in :mod:`firmware_profiles.frames`
  (``point_child_to_parent`` / ``point_parent_to_child``).

Kinematics (eq. 2-3): ``||p_E^D - h_i(q_i)||^2 = l_L^2`` for the three arms, with
``h_i = [-(r_F - r_M + l_U cos q_i) cos phi_i, (r_F - r_M + l_U cos q_i) sin phi_i, l_U sin q_i]``.
The paper prints ``phi_i = (i - 1) pi / 3``; that puts the arms 60 deg apart, which is no Delta arm (and
gives a degenerate workspace), so this module uses ``phi_i = (i - 1) 2 pi / 3`` (arms at 180, 60 and -60 deg
from the arm frame's x axis; the paper's figure shows three arms 120 deg apart).  ``q_i = 0`` is the upper
arm horizontal, pointing outwards; ``q_i > 0`` lifts the elbow (towards +z_D).  Of the two forward-kinematics
solutions the lower one (smaller z_D, end-effector below the elbows' plane) is the arm's; of the two
inverse-kinematics solutions the elbow-out one.

The four-bar linkages that drive the paper's joints (Sec. II-B, [28]) are not modelled: the paper gives no
link lengths, and a four-bar near its design point only rescales the servo's angle and speed.  The servo is
taken to drive the joint directly (its limits are the joint's).

Units: metres, radians, seconds, kilograms, newton metres; names carry them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ROD_S",
    "ArmError",
    "ArmWorkspaceError",
    "DeltaArm",
    "Servo",
    "arm_to_body_frd",
    "base_rigid_body",
    "body_frd_to_arm",
    "check_workspace",
    "ee_acceleration_arm",
    "ee_velocity_arm",
    "elbows_arm",
    "forward_kinematics",
    "in_workspace",
    "inverse_kinematics",
    "jacobian",
    "mass_points_arm",
    "mass_points_frd",
    "phi_rad",
]

PHI_RAD = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)
"""Azimuth parameter phi_i of arm i in eq. 3 (see the module docstring for the paper's pi/3)."""

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


class ArmError(ValueError):
    """Bad arm input (one line: what and the allowed range)."""


class ArmWorkspaceError(ArmError):
    """An end-effector position the arm cannot reach or a joint vector outside the joint limits."""


@dataclass(frozen=True)
class Servo:
    """One joint actuator: a position-controlled servo (the paper's Dynamixel under its PID), modelled as a
    second-order closed loop ``q'' = w_n^2 (q_cmd - q) - 2 zeta w_n q'`` with the speed saturated at
    ``max_speed_rad_s`` and the acceleration at ``stall_torque_nm / joint inertia`` (simplant/physics/arm.py).
    """

    model: str
    """Informative (e.g. ``Dynamixel MX-28``)."""
    natural_freq_rad_s: float
    """Closed-loop natural frequency w_n of the position loop."""
    damping: float
    """Closed-loop damping ratio zeta."""
    max_speed_rad_s: float
    """No-load speed of the servo at its supply voltage."""
    stall_torque_nm: float
    """Stall torque: bounds the joint's acceleration (with the joint's inertia)."""


@dataclass(frozen=True)
class DeltaArm:
    """The arm of one profile (``profile.arm``), validated by the loader; all positions in metres."""

    r_f_m: float
    """r_F: circumradius of the top (mounting) base: joint axes at this distance from p_F."""
    r_m_m: float
    """r_M: circumradius of the moving platform (lower-arm attachment points)."""
    l_u_m: float
    """l_U: upper-arm length (joint to elbow)."""
    l_l_m: float
    """l_L: lower-arm (parallelogram) length (elbow to platform)."""
    origin_frd_m: Vec3
    """p_F^B: the arm frame's origin (centre of the mounting base) in the body frame FRD."""
    rotation_arm2frd: Mat3
    """R_D^B: rotates an arm-frame vector into FRD (orthonormal, det +1)."""
    joint_min_rad: float
    joint_max_rad: float
    """Joint limits, the same for the three joints."""
    home_pos_arm_m: Vec3
    """End-effector position at rest (start of every run), arm frame; inside the workspace."""
    servo: Servo
    mass_base_kg: float
    """The mounting base with the three servos, rigidly fixed under the quadcopter at p_F."""
    mass_upper_link_kg: float
    """Each of the three upper arms (a thin rod from joint to elbow)."""
    mass_lower_link_kg: float
    """Each of the three lower arms (a parallelogram of two thin rods, elbow to platform; this is both)."""
    mass_platform_kg: float
    """The moving platform (end-effector), a point mass at p_E."""
    payload_kg: float = 0.0
    """Payload at the end-effector (a point mass at p_E; the paper's experiment 1 uses 1.2 kg)."""

    @property
    def mass_moving_kg(self) -> float:
        """The moving part without payload: 3 upper + 3 lower links + platform (paper: 0.44 kg)."""
        return 3.0 * (self.mass_upper_link_kg + self.mass_lower_link_kg) + self.mass_platform_kg

    @property
    def mass_kg(self) -> float:
        """m_M: mounting base + moving part + payload."""
        return self.mass_base_kg + self.mass_moving_kg + self.payload_kg

    @property
    def R_arm2frd(self) -> np.ndarray:
        return np.array(self.rotation_arm2frd, dtype=float)

    @property
    def p_f_frd_m(self) -> np.ndarray:
        return np.array(self.origin_frd_m, dtype=float)

    @property
    def home_joint_rad(self) -> np.ndarray:
        return inverse_kinematics(self, np.asarray(self.home_pos_arm_m, dtype=float))


def phi_rad(i: int) -> float:
    """phi_i of eq. 3 for arm ``i`` in 0, 1, 2 (see the module docstring)."""
    return PHI_RAD[i]


def _u(i: int) -> np.ndarray:
    """Unit vector from p_F towards joint i in the arm frame (the radial direction of eq. 3)."""
    return np.array([-math.cos(PHI_RAD[i]), math.sin(PHI_RAD[i]), 0.0])


def _check_q(q_rad: np.ndarray) -> np.ndarray:
    q = np.asarray(q_rad, dtype=float)
    if q.shape != (3,) or not np.all(np.isfinite(q)):
        raise ArmError(f"joint vector must be 3 finite angles in rad, got {q_rad!r}")
    return q


def _check_p(p: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(p, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ArmError(f"{what} must be 3 finite coordinates in m, got {p!r}")
    return v


def elbows_arm(arm: DeltaArm, q_rad: np.ndarray) -> np.ndarray:
    """(3, 3) rows h_i(q_i) of eq. 3 (elbow positions shifted by -r_M towards the centre), arm frame."""
    q = _check_q(q_rad)
    r = arm.r_f_m - arm.r_m_m
    h = np.empty((3, 3))
    for i in range(3):
        rho = r + arm.l_u_m * math.cos(q[i])
        h[i] = rho * _u(i)
        h[i, 2] = arm.l_u_m * math.sin(q[i])
    return h


def _trilaterate(h: np.ndarray, radius: float) -> np.ndarray | None:
    """Lower intersection (smaller z) of the three spheres of radius ``radius`` about the rows of ``h``."""
    ex = h[1] - h[0]
    d = float(np.linalg.norm(ex))
    if d < 1e-12:
        return None
    ex = ex / d
    a = h[2] - h[0]
    i = float(ex @ a)
    ey = a - i * ex
    j = float(np.linalg.norm(ey))
    if j < 1e-12:
        return None
    ey = ey / j
    ez = np.cross(ex, ey)
    x = d / 2.0  # equal radii
    y = (i * i + j * j - 2.0 * i * x) / (2.0 * j)
    z2 = radius * radius - x * x - y * y
    if z2 < 0.0:
        return None
    z = math.sqrt(z2)
    base = h[0] + x * ex + y * ey
    p1 = base + z * ez
    p2 = base - z * ez
    return p1 if p1[2] < p2[2] else p2


def forward_kinematics(arm: DeltaArm, q_rad: np.ndarray) -> np.ndarray:
    """p_E^D (m, arm frame) of joint vector ``q_rad`` (eq. 2-3); raises ArmWorkspaceError when the three
    lower arms cannot meet or a joint is outside its limits."""
    q = _check_q(q_rad)
    _check_joint_limits(arm, q)
    p = _trilaterate(elbows_arm(arm, q), arm.l_l_m)
    if p is None:
        raise ArmWorkspaceError(f"joint vector {np.round(q, 4).tolist()} rad: the lower arms cannot meet")
    return p


def _check_joint_limits(arm: DeltaArm, q: np.ndarray) -> None:
    lo, hi = arm.joint_min_rad, arm.joint_max_rad
    if np.any(q < lo - 1e-12) or np.any(q > hi + 1e-12):
        raise ArmWorkspaceError(
            f"joint vector {np.round(q, 4).tolist()} rad outside the joint limits [{lo:g}, {hi:g}] rad"
        )


def _ik(arm: DeltaArm, p: np.ndarray) -> tuple[np.ndarray, str]:
    """Elbow-out inverse kinematics without the limit check; returns (q, reason-if-unreachable)."""
    r = arm.r_f_m - arm.r_m_m
    q = np.empty(3)
    for i in range(3):
        u = _u(i)
        w = np.array([-u[1], u[0], 0.0])  # e_z x u: the joint axis direction
        a = float(p @ u) - r
        t = float(p @ w)
        z = float(p[2])
        # eq. 2 in arm i's plane: 2 l_U (a cos q + z sin q) = a^2 + t^2 + z^2 + l_U^2 - l_L^2
        k = (a * a + t * t + z * z + arm.l_u_m**2 - arm.l_l_m**2) / (2.0 * arm.l_u_m)
        rho = math.hypot(a, z)
        if rho < 1e-12 or abs(k) > rho:
            return q, f"end-effector {np.round(p, 4).tolist()} m (arm frame) out of reach of arm {i + 1}"
        q[i] = math.atan2(z, a) + math.acos(k / rho)
        q[i] = (q[i] + math.pi) % (2.0 * math.pi) - math.pi
    return q, ""


def inverse_kinematics(arm: DeltaArm, p_arm_m: np.ndarray) -> np.ndarray:
    """Joint vector q (rad) putting the end-effector at ``p_arm_m`` (arm frame), elbows out.

    Raises :class:`ArmWorkspaceError` (one line) when the point is out of reach or needs a joint outside
    its limits."""
    p = _check_p(p_arm_m, "end-effector position")
    q, why = _ik(arm, p)
    if why:
        raise ArmWorkspaceError(why)
    _check_joint_limits(arm, q)
    return q


def in_workspace(arm: DeltaArm, p_arm_m: np.ndarray) -> bool:
    """True when ``p_arm_m`` (arm frame) is reachable with every joint inside its limits."""
    p = np.asarray(p_arm_m, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        return False
    q, why = _ik(arm, p)
    return not why and bool(np.all(q >= arm.joint_min_rad) and np.all(q <= arm.joint_max_rad))


def check_workspace(arm: DeltaArm, p_arm_m: np.ndarray) -> None:
    """Raise :class:`ArmWorkspaceError` with the reason when ``p_arm_m`` is outside the workspace."""
    inverse_kinematics(arm, p_arm_m)


def _constraint_rows(arm: DeltaArm, q: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A (rows p - h_i), dh_i/dq_i (rows) and h_i for the differentiated eq. 2."""
    h = elbows_arm(arm, q)
    dh = np.empty((3, 3))
    for i in range(3):
        dh[i] = -arm.l_u_m * math.sin(q[i]) * _u(i)
        dh[i, 2] = arm.l_u_m * math.cos(q[i])
    return p - h, dh, h


def jacobian(arm: DeltaArm, q_rad: np.ndarray) -> np.ndarray:
    """(3, 3) d p_E^D / d q (m/rad, arm frame) at ``q_rad``: from d/dt of eq. 2,
    ``(p - h_i) . (p' - h_i' q_i') = 0``, so ``J = A^-1 diag((p - h_i) . dh_i/dq_i)`` with rows
    ``A_i = (p - h_i)^T``.  Raises ArmWorkspaceError at a singular pose."""
    q = _check_q(q_rad)
    p = forward_kinematics(arm, q)
    A, dh, _ = _constraint_rows(arm, q, p)
    b = np.einsum("ij,ij->i", A, dh)
    if abs(np.linalg.det(A)) < 1e-12:
        raise ArmWorkspaceError(f"joint vector {np.round(q, 4).tolist()} rad is a singular pose")
    return np.linalg.solve(A, np.diag(b))


def ee_velocity_arm(arm: DeltaArm, q_rad: np.ndarray, qd_rad_s: np.ndarray) -> np.ndarray:
    """p_E^D' (m/s, arm frame) = J q'."""
    return jacobian(arm, q_rad) @ np.asarray(qd_rad_s, dtype=float)


def ee_acceleration_arm(
    arm: DeltaArm, q_rad: np.ndarray, qd_rad_s: np.ndarray, qdd_rad_s2: np.ndarray
) -> np.ndarray:
    """p_E^D'' (m/s^2, arm frame): eq. 2 differentiated twice,
    ``A p'' = [(p - h_i) . h_i'' - ||p' - h_i'||^2]``."""
    q = _check_q(q_rad)
    qd = np.asarray(qd_rad_s, dtype=float)
    qdd = np.asarray(qdd_rad_s2, dtype=float)
    p = forward_kinematics(arm, q)
    A, dh, _ = _constraint_rows(arm, q, p)
    pd = np.linalg.solve(A, np.einsum("ij,ij->i", A, dh) * qd)
    rhs = np.empty(3)
    for i in range(3):
        hd = dh[i] * qd[i]
        # h_i'' = dh/dq q'' + d2h/dq2 q'^2, d2h/dq2 = -l_U (cos q u_i + sin q e_z)
        d2h = -arm.l_u_m * math.cos(q[i]) * _u(i)
        d2h[2] = -arm.l_u_m * math.sin(q[i])
        hdd = dh[i] * qdd[i] + d2h * qd[i] ** 2
        e = pd - hd
        rhs[i] = A[i] @ hdd - e @ e
    return np.linalg.solve(A, rhs)


def arm_to_body_frd(arm: DeltaArm, p_arm_m: np.ndarray) -> np.ndarray:
    """p^B = R_D^B p^D + p_F^B (eq. 1): an arm-frame point in body FRD (m)."""
    from .frames import point_child_to_parent

    return point_child_to_parent(arm.R_arm2frd, arm.p_f_frd_m, _check_p(p_arm_m, "arm-frame point"))


def body_frd_to_arm(arm: DeltaArm, p_frd_m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`arm_to_body_frd`: p^D = R_D^B^T (p^B - p_F^B)."""
    from .frames import point_parent_to_child

    return point_parent_to_child(arm.R_arm2frd, arm.p_f_frd_m, _check_p(p_frd_m, "body-frame point"))


# ------------------------------------------------------------------------------------------ mass model
ROD_S = (0.5 - 0.5 / math.sqrt(3.0), 0.5 + 0.5 / math.sqrt(3.0))
"""A thin uniform rod of mass m from P to Q has the same mass, centre of mass and inertia tensor (about any
point) as two point masses m/2 at P + s (Q - P), s in ROD_S: the lumping the arm's dynamics use, exact for
thin rods (a parallelogram's two rods are one rod of both masses on their centre line; the constant
sideways offset of the pair is neglected, a few 1e-5 kg m^2)."""


def mass_points_arm(arm: DeltaArm, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point masses of the arm at joint vector ``q_rad``: positions (K, 3) in the ARM frame and masses (K,).

    Order: the mounting base at p_F (the arm frame's origin), then per arm i two upper-rod points and two
    lower-rod points (:data:`ROD_S`), then the platform with the payload at p_E.  Readable reference of
    simplant's compiled mass model (simplant/physics/arm.py, tested equal)."""
    q = _check_q(q_rad)
    p = forward_kinematics(arm, q)
    pos = [np.zeros(3)]
    m = [arm.mass_base_kg]
    for i in range(3):
        u = _u(i)
        joint = arm.r_f_m * u
        elbow = joint + arm.l_u_m * (math.cos(q[i]) * u + math.sin(q[i]) * np.array([0.0, 0.0, 1.0]))
        attach = p + arm.r_m_m * u
        for s in ROD_S:
            pos.append(joint + s * (elbow - joint))
            m.append(0.5 * arm.mass_upper_link_kg)
        for s in ROD_S:
            pos.append(elbow + s * (attach - elbow))
            m.append(0.5 * arm.mass_lower_link_kg)
    pos.append(p)
    m.append(arm.mass_platform_kg + arm.payload_kg)
    return np.array(pos), np.array(m)


def mass_points_frd(arm: DeltaArm, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`mass_points_arm` in body FRD (eq. 1 applied to every point)."""
    pos, m = mass_points_arm(arm, q_rad)
    return pos @ arm.R_arm2frd.T + arm.p_f_frd_m, m


def _point_inertia(pos: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Inertia (kg m^2) of point masses about the origin: sum m (|r|^2 I - r r^T)."""
    r2 = np.einsum("ij,ij->i", pos, pos)
    return np.einsum("i,i->", m, r2) * np.eye(3) - np.einsum("i,ij,ik->jk", m, pos, pos)


def base_rigid_body(
    vehicle_mass_kg: float, vehicle_inertia_kg_m2: np.ndarray, arm: DeltaArm
) -> tuple[float, np.ndarray]:
    """(m_B, M): the quadcopter base's own mass and inertia about its centre of gravity (the paper's m_B
    and M in eq. 6), from the profile's vehicle mass and inertia, which describe the whole vehicle with the
    arm at ``home_pos_arm_m`` and no payload (inertia about the combined centre of mass):
    ``m_B = m - m_M``, ``M = J - (M_M^B(home) - m S(p_C^B))`` with ``S(p) = |p|^2 I - p p^T``."""
    pos, m = mass_points_frd(arm, arm.home_joint_rad)
    m = m.copy()
    m[-1] -= arm.payload_kg  # the profile's vehicle figures carry no payload
    m_total = float(vehicle_mass_kg)
    m_b = m_total - float(m.sum())
    p_c = (m @ pos) / m_total  # the base's own centre of gravity is the origin
    J_arm_o = _point_inertia(pos, m)
    J = np.asarray(vehicle_inertia_kg_m2, dtype=float) - (J_arm_o - m_total * _point_inertia(p_c[None, :], np.ones(1)))
    return m_b, J
