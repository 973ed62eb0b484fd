"""firmware_profiles.frames: round trips, known rotations, NED/ENU and FRD/FLU, and the sign conventions
(positive yaw turns the nose clockwise seen from above; positive roll lowers the right side; positive pitch
raises the nose)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_profiles import frames as fr

angle = st.floats(-math.pi, math.pi, allow_nan=False)
small_pitch = st.floats(-1.5, 1.5, allow_nan=False)  # away from gimbal lock
component = st.floats(-1.0, 1.0, allow_nan=False)
vec3 = st.lists(st.floats(-100.0, 100.0, allow_nan=False), min_size=3, max_size=3).map(np.array)


@st.composite
def unit_quat(draw: st.DrawFn) -> np.ndarray:
    q = np.array([draw(component) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    return fr.quat_normalize(q)


def _same_rotation(q1: np.ndarray, q2: np.ndarray, tol: float = 1e-9) -> bool:
    return abs(abs(float(np.dot(q1, q2))) - 1.0) < tol


SETTINGS = settings(max_examples=200, deadline=None)

# ------------------------------------------------------------------------------------------ known rotations


def test_identity() -> None:
    q = fr.euler_to_quat(0.0, 0.0, 0.0)
    assert np.allclose(q, [1.0, 0.0, 0.0, 0.0])
    assert np.allclose(fr.R_frd2ned(q), np.eye(3))


def test_positive_yaw_turns_nose_clockwise_seen_from_above() -> None:
    """Yaw +90 deg: the nose (FRD x) points east.  Seen from above (north up, east right) north -> east is
    clockwise."""
    q = fr.euler_to_quat(0.0, 0.0, math.pi / 2)
    nose_ned = fr.rotate_frd2ned(q, np.array([1.0, 0.0, 0.0]))
    assert np.allclose(nose_ned, [0.0, 1.0, 0.0], atol=1e-12)
    # A small positive yaw rate about body z (down) moves the nose from north towards east.
    q_small = fr.euler_to_quat(0.0, 0.0, 0.01)
    nose = fr.rotate_frd2ned(q_small, np.array([1.0, 0.0, 0.0]))
    assert nose[0] > 0.99 and nose[1] > 0.0
    assert fr.yaw_from_quat(q) == pytest.approx(math.pi / 2)


def test_positive_roll_lowers_right_side_and_positive_pitch_raises_nose() -> None:
    q = fr.euler_to_quat(math.radians(30), 0.0, 0.0)
    right_wing_ned = fr.rotate_frd2ned(q, np.array([0.0, 1.0, 0.0]))
    assert right_wing_ned[2] > 0.0  # down is positive in NED: the right side went down
    q = fr.euler_to_quat(0.0, math.radians(30), 0.0)
    nose_ned = fr.rotate_frd2ned(q, np.array([1.0, 0.0, 0.0]))
    assert nose_ned[2] < 0.0  # the nose went up
    assert nose_ned[2] == pytest.approx(-0.5)


def test_known_quaternions() -> None:
    s = math.sqrt(0.5)
    assert np.allclose(fr.euler_to_quat(math.pi / 2, 0.0, 0.0), [s, s, 0.0, 0.0])
    assert np.allclose(fr.euler_to_quat(0.0, math.pi / 2, 0.0), [s, 0.0, s, 0.0])
    assert np.allclose(fr.euler_to_quat(0.0, 0.0, math.pi / 2), [s, 0.0, 0.0, s])
    # 180 deg about north: FRD down points up.
    q = np.array([0.0, 1.0, 0.0, 0.0])
    assert np.allclose(fr.R_frd2ned(q), np.diag([1.0, -1.0, -1.0]))
    assert np.allclose(fr.dcm_to_quat(np.diag([1.0, -1.0, -1.0])), q)


def test_zyx_order() -> None:
    """Euler angles are applied yaw first (about NED down), then pitch, then roll: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = 0.3, -0.4, 1.2

    def rx(a: float) -> np.ndarray:
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

    def ry(a: float) -> np.ndarray:
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    def rz(a: float) -> np.ndarray:
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    assert np.allclose(fr.R_frd2ned(fr.euler_to_quat(r, p, y)), rz(y) @ ry(p) @ rx(r))


def test_ned_enu_and_frd_flu_are_the_documented_flips() -> None:
    v = np.array([1.0, 2.0, 3.0])
    assert np.array_equal(fr.ned_to_enu(v), [2.0, 1.0, -3.0])
    assert np.array_equal(fr.enu_to_ned(v), [2.0, 1.0, -3.0])
    assert np.array_equal(fr.frd_to_flu(v), [1.0, -2.0, -3.0])
    assert np.array_equal(fr.flu_to_frd(v), [1.0, -2.0, -3.0])
    # 1 m altitude: NED z = -1, ENU z = +1.
    assert fr.ned_to_enu(np.array([0.0, 0.0, -1.0]))[2] == 1.0
    assert np.allclose(fr.R_enu2ned @ v, fr.enu_to_ned(v))
    assert np.allclose(fr.R_flu2frd @ v, fr.flu_to_frd(v))


def test_level_attitude_in_flu_enu() -> None:
    """Level, nose north: in ROS terms (FLU body, ENU world) the body x points along ENU y (north), i.e. a
    +90 deg yaw in ENU."""
    q_enu = fr.q_frd2ned_to_q_flu2enu(np.array([1.0, 0.0, 0.0, 0.0]))
    s = math.sqrt(0.5)
    assert _same_rotation(q_enu, np.array([s, 0.0, 0.0, s]))
    # Nose east in NED (yaw +90) is ENU yaw 0 (body x along ENU x).
    q_enu = fr.q_frd2ned_to_q_flu2enu(fr.euler_to_quat(0.0, 0.0, math.pi / 2))
    assert _same_rotation(q_enu, np.array([1.0, 0.0, 0.0, 0.0]))


def test_wrap_pi() -> None:
    assert fr.wrap_pi(math.pi) == pytest.approx(-math.pi)
    assert fr.wrap_pi(-math.pi) == pytest.approx(-math.pi)
    assert fr.wrap_pi(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert fr.wrap_pi(0.25) == pytest.approx(0.25)
    assert fr.wrap_pi(-7.0) == pytest.approx(-7.0 + 2 * math.pi)


def test_quat_normalize_zero_and_sign() -> None:
    assert np.array_equal(fr.quat_normalize(np.zeros(4)), [1.0, 0.0, 0.0, 0.0])
    q = fr.quat_normalize(np.array([-2.0, 0.0, 0.0, 0.0]))
    assert np.array_equal(q, [1.0, 0.0, 0.0, 0.0])  # canonical w >= 0


def test_quat_error_known() -> None:
    q = fr.euler_to_quat(0.0, 0.0, 0.0)
    q_sp = fr.euler_to_quat(0.0, 0.0, 0.5)
    assert np.allclose(fr.quat_error_frd(q, q_sp), [0.0, 0.0, 0.5])
    assert np.allclose(fr.quat_error_frd(q_sp, q_sp), 0.0)
    # Shortest way: +350 deg yaw setpoint is a -10 deg error.
    q_sp = fr.euler_to_quat(0.0, 0.0, math.radians(350))
    assert np.allclose(fr.quat_error_frd(q, q_sp), [0.0, 0.0, math.radians(-10)])


# ------------------------------------------------------------------------------------------ property tests


@SETTINGS
@given(roll=angle, pitch=small_pitch, yaw=angle)
def test_euler_round_trip(roll: float, pitch: float, yaw: float) -> None:
    e = fr.quat_to_euler(fr.euler_to_quat(roll, pitch, yaw))
    assert e[0] == pytest.approx(fr.wrap_pi(roll), abs=1e-9) or abs(abs(e[0]) - math.pi) < 1e-9
    assert e[1] == pytest.approx(pitch, abs=1e-9)
    assert math.cos(e[2] - yaw) == pytest.approx(1.0, abs=1e-12)


@SETTINGS
@given(q=unit_quat())
def test_quat_dcm_round_trip_and_orthonormal(q: np.ndarray) -> None:
    R = fr.quat_to_dcm(q)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    q2 = fr.dcm_to_quat(R)
    assert q2[0] >= 0.0
    assert _same_rotation(q, q2)
    assert np.allclose(fr.quat_to_dcm(q2), R, atol=1e-12)


@SETTINGS
@given(q=unit_quat())
def test_euler_of_quat_rebuilds_quat(q: np.ndarray) -> None:
    e = fr.quat_to_euler(q)
    if abs(abs(e[1]) - math.pi / 2) < 1e-4:
        return  # gimbal lock: roll and yaw are not separable
    assert _same_rotation(fr.euler_to_quat(e[0], e[1], e[2]), q, tol=1e-8)
    assert fr.yaw_from_quat(q) == pytest.approx(e[2], abs=1e-12)


@SETTINGS
@given(a=unit_quat(), b=unit_quat(), v=vec3)
def test_quat_mul_composes_rotations(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> None:
    ab = fr.quat_mul(a, b)
    assert np.allclose(fr.quat_to_dcm(ab), fr.quat_to_dcm(a) @ fr.quat_to_dcm(b), atol=1e-12)
    assert np.allclose(fr.quat_rotate(ab, v), fr.quat_rotate(a, fr.quat_rotate(b, v)), atol=1e-9)
    # Conjugate is the inverse.
    assert _same_rotation(fr.quat_mul(a, fr.quat_conj(a)), np.array([1.0, 0.0, 0.0, 0.0]))


@SETTINGS
@given(q=unit_quat(), v=vec3)
def test_rotate_frd2ned_inverse(q: np.ndarray, v: np.ndarray) -> None:
    assert np.allclose(fr.rotate_ned2frd(q, fr.rotate_frd2ned(q, v)), v, atol=1e-9)
    assert np.linalg.norm(fr.rotate_frd2ned(q, v)) == pytest.approx(np.linalg.norm(v), rel=1e-12, abs=1e-12)


@SETTINGS
@given(v=vec3)
def test_flips_are_involutions(v: np.ndarray) -> None:
    assert np.array_equal(fr.enu_to_ned(fr.ned_to_enu(v)), v)
    assert np.array_equal(fr.flu_to_frd(fr.frd_to_flu(v)), v)


@SETTINGS
@given(q=unit_quat(), v=vec3)
def test_flu_enu_quaternion_describes_the_same_physical_rotation(q: np.ndarray, v: np.ndarray) -> None:
    """Rotating a body vector in FRD->NED and converting to ENU equals converting to FLU first and
    rotating with the FLU->ENU quaternion."""
    q_enu = fr.q_frd2ned_to_q_flu2enu(q)
    lhs = fr.ned_to_enu(fr.rotate_frd2ned(q, v))
    rhs = fr.quat_rotate(q_enu, fr.frd_to_flu(v))
    assert np.allclose(lhs, rhs, atol=1e-9)
    assert _same_rotation(fr.q_flu2enu_to_q_frd2ned(q_enu), q)


@SETTINGS
@given(q=unit_quat(), e=st.lists(st.floats(-2.0, 2.0, allow_nan=False), min_size=3, max_size=3))
def test_quat_error_is_body_rotation_vector(q: np.ndarray, e: list[float]) -> None:
    """q_sp = q * exp(e/2) (a rotation e in the body frame) gives back e (for |e| < pi)."""
    e = np.array(e)
    ang = float(np.linalg.norm(e))
    if ang > 3.0:  # beyond pi the shortest rotation is the other way round
        e *= 3.0 / ang
        ang = 3.0
    if ang < 1e-9:
        dq = np.array([1.0, 0.0, 0.0, 0.0])
    else:
        dq = np.concatenate([[math.cos(ang / 2)], math.sin(ang / 2) * e / ang])
    q_sp = fr.quat_mul(q, dq)
    assert np.allclose(fr.quat_error_frd(q, q_sp), e, atol=1e-8)


@SETTINGS
@given(a=st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_pi_range_and_equivalence(a: float) -> None:
    w = fr.wrap_pi(a)
    assert -math.pi <= w < math.pi
    assert math.cos(w - a) == pytest.approx(1.0, abs=1e-9)


def test_ned_rows_to_enu_matches_the_vector_conversion():
    from firmware_profiles.frames import ned_rows_to_enu, ned_to_enu

    rows = np.array([[1.0, 2.0, -3.0], [0.5, -0.25, 4.0]])
    out = ned_rows_to_enu(rows)
    for r, o in zip(rows, out):
        np.testing.assert_allclose(o, ned_to_enu(r))
    assert out[0, 2] == 3.0  # 3 m above ground is up = +3


def test_pose_ned_frd_to_enu_flu_is_the_two_conversions_in_one_call() -> None:
    """The log's per-tick Foxglove pose: the same numbers, bit for bit, as ned_to_enu + q_frd2ned_to_q_flu2enu."""
    from firmware_profiles.frames import ned_to_enu, pose_ned_frd_to_enu_flu, q_frd2ned_to_q_flu2enu

    rng = np.random.default_rng(3)
    for _ in range(500):
        p = rng.normal(0.0, 10.0, 3)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        got = pose_ned_frd_to_enu_flu(*p.tolist(), *q.tolist())
        assert list(got) == ned_to_enu(p).tolist() + q_frd2ned_to_q_flu2enu(q).tolist()
    e, n, u, *_ = pose_ned_frd_to_enu_flu(1.0, 2.0, -3.0, 1.0, 0.0, 0.0, 0.0)
    assert (e, n, u) == (2.0, 1.0, 3.0)  # 1 m north, 2 m east, 3 m up
