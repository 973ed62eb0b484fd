"""The Delta arm's geometry and kinematics (firmware_profiles.delta_arm, eq. 1-3 of the ESO paper)."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_profiles import ProfileError, load_profile
from firmware_profiles import delta_arm as da
from firmware_profiles.frames import point_child_to_parent, point_parent_to_child
from firmware_profiles.loader import DATA_DIR, parse_profile

ARM = load_profile("manipulator_base").arm
assert ARM is not None

# Table II's end-effector box (arm frame)
box = st.tuples(st.floats(-0.08, 0.08), st.floats(-0.08, 0.08), st.floats(-0.30, -0.15))


def test_profile_arm_and_masses() -> None:
    p = load_profile("manipulator_base")
    a = p.arm
    assert a is not None
    assert a.mass_base_kg == 0.56 and a.mass_moving_kg == pytest.approx(0.44) and a.payload_kg == 0.0
    m_b, J_b = da.base_rigid_body(p.vehicle.mass_kg, p.vehicle.inertia, a)
    assert m_b == pytest.approx(3.60)  # the paper's quadcopter with battery
    assert np.all(np.linalg.eigvalsh(J_b) > 0.0)
    # the arm hangs below: the base's own inertia about its CoG is smaller than the whole vehicle's (x, y)
    assert J_b[0, 0] < p.vehicle.inertia[0, 0] and J_b[1, 1] < p.vehicle.inertia[1, 1]
    assert load_profile("crazyflie21").arm is None and load_profile("quad_1kg").arm is None
    assert p.sources["arm.mass_base_kg"].startswith("ESO aerial-manipulator paper")


@settings(max_examples=300, deadline=None)
@given(box)
def test_fk_of_ik_is_identity_over_the_workspace(p: tuple[float, float, float]) -> None:
    q = da.inverse_kinematics(ARM, np.array(p))
    assert np.all(q >= ARM.joint_min_rad) and np.all(q <= ARM.joint_max_rad)
    assert np.allclose(da.forward_kinematics(ARM, q), p, atol=1e-10)
    # eq. 2 holds for every lower arm
    h = da.elbows_arm(ARM, q)
    assert np.allclose(np.linalg.norm(np.array(p) - h, axis=1), ARM.l_l_m, atol=1e-10)


@settings(max_examples=60, deadline=None)
@given(box)
def test_jacobian_matches_finite_differences(p: tuple[float, float, float]) -> None:
    q = da.inverse_kinematics(ARM, np.array(p))
    J = da.jacobian(ARM, q)
    eps = 1e-6
    Jfd = np.empty((3, 3))
    for k in range(3):
        dq = np.zeros(3)
        dq[k] = eps
        Jfd[:, k] = (da.forward_kinematics(ARM, q + dq) - da.forward_kinematics(ARM, q - dq)) / (2 * eps)
    assert np.allclose(J, Jfd, atol=1e-7)


def test_ee_acceleration_matches_finite_differences() -> None:
    # a smooth joint path q(t); p'' from the twice-differentiated eq. 2 against central differences
    q0 = ARM.home_joint_rad

    def q_of(t: float) -> np.ndarray:
        return q0 + np.array([0.3 * math.sin(2 * t), 0.2 * math.sin(3 * t + 1), -0.25 * math.sin(t + 2)])

    t, h = 0.7, 1e-4
    qd = (q_of(t + h) - q_of(t - h)) / (2 * h)
    qdd = (q_of(t + h) - 2 * q_of(t) + q_of(t - h)) / h**2
    p = [da.forward_kinematics(ARM, q_of(s)) for s in (t - h, t, t + h)]
    assert np.allclose(da.ee_velocity_arm(ARM, q_of(t), qd), (p[2] - p[0]) / (2 * h), atol=1e-7)
    assert np.allclose(da.ee_acceleration_arm(ARM, q_of(t), qd, qdd), (p[2] - 2 * p[1] + p[0]) / h**2, atol=1e-4)


def test_workspace_limits_and_errors() -> None:
    assert da.in_workspace(ARM, np.array([0.0, 0.0, -0.22]))
    assert not da.in_workspace(ARM, np.array([0.0, 0.0, -0.60]))  # beyond l_U + l_L
    assert not da.in_workspace(ARM, np.array([0.0, 0.0, 0.05]))  # above the base: elbow past its limit
    assert not da.in_workspace(ARM, np.array([np.nan, 0.0, -0.2]))
    with pytest.raises(da.ArmWorkspaceError, match="out of reach of arm"):
        da.inverse_kinematics(ARM, np.array([0.0, 0.0, -0.60]))
    with pytest.raises(da.ArmWorkspaceError, match="outside the joint limits"):
        da.forward_kinematics(ARM, np.array([0.0, 0.0, 2.0]))
    with pytest.raises(da.ArmError, match="3 finite"):
        da.inverse_kinematics(ARM, np.array([0.0, 0.0]))
    # the arms are 120 deg apart (the paper's pi/3 is read as 2 pi/3): the home pose is symmetric
    assert np.allclose(ARM.home_joint_rad, ARM.home_joint_rad[0])


def test_arm_frame_to_body_frd() -> None:
    # arm frame z up, mounted 8 cm below the CoG: the home end-effector is 0.30 m below the CoG, FRD
    p_b = da.arm_to_body_frd(ARM, np.array([0.05, 0.02, -0.22]))
    assert np.allclose(p_b, [0.05, -0.02, 0.08 + 0.22])
    assert np.allclose(da.body_frd_to_arm(ARM, p_b), [0.05, 0.02, -0.22])
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    o = np.array([1.0, 2.0, 3.0])
    v = np.array([0.3, -0.1, 0.2])
    assert np.allclose(point_child_to_parent(R, o, v), [1.1, 2.3, 3.2])
    assert np.allclose(point_parent_to_child(R, o, point_child_to_parent(R, o, v)), v)


def test_mass_points_reproduce_the_masses() -> None:
    pos, m = da.mass_points_frd(ARM, ARM.home_joint_rad)
    assert m.sum() == pytest.approx(1.0)
    # symmetric home pose: the arm's centre of mass is on the body z axis, below the mounting base
    c = m @ pos / m.sum()
    assert abs(c[0]) < 1e-12 and abs(c[1]) < 1e-12 and c[2] > ARM.origin_frd_m[2]


def _arm_doc(**changes: object) -> dict:
    data = tomllib.loads((DATA_DIR / "manipulator_base.toml").read_text())
    data["arm"].update(changes)
    return data


@pytest.mark.parametrize("changes, key, msg", [
    ({"r_m_m": 0.2}, "arm.r_m_m", "platform radius below r_f_m"),
    ({"home_pos_arm_m": [0.0, 0.0, -0.9]}, "arm.home_pos_arm_m", "workspace"),
    ({"rotation_arm2frd": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]]}, "arm.rotation_arm2frd", "rotation matrix"),
    ({"mass_base_kg": 9.0}, "arm.mass_base_kg", "must weigh less"),
    ({"joint_max_rad": -2.0}, "arm.joint_max_rad", "above joint_min_rad"),
    ({"colour": "red"}, "arm.colour", "unknown key"),
])
def test_bad_arm_sections_give_one_line_errors(changes: dict, key: str, msg: str) -> None:
    with pytest.raises(ProfileError, match=msg) as e:
        parse_profile(_arm_doc(**changes), file="m.toml")
    assert e.value.key == key and "\n" not in str(e.value)
