"""Control allocation: the effectiveness matrix follows PX4's / the Crazyflie firmware's sign conventions,
unsaturated requests round-trip exactly, saturation keeps roll/pitch first and sacrifices yaw first, and
the hover command from the curve gives m g."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_profiles import Profile, list_profiles, load_profile
from firmware_profiles.allocation import (
    allocate,
    allocation_pinv,
    effectiveness_matrix,
    mix_normalized,
    wrench_from_thrusts,
)

PROFILES = {name: load_profile(name) for name in list_profiles()}


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_matrix_shape_rank_and_thrust_row(name: str) -> None:
    p = PROFILES[name]
    B = effectiveness_matrix(p)
    assert B.shape == (4, p.geometry.n_rotors)
    assert np.linalg.matrix_rank(B) == 4
    assert np.allclose(B[0], 1.0)  # every rotor pushes straight up with its thrust
    assert not B.flags.writeable  # the single shared matrix cannot be altered by a user
    assert B is p.geometry.effectiveness  # one matrix per geometry, never copied


def test_sih_matrix_matches_px4_sih_moments() -> None:
    """sih.cpp: Mt = (L_ROLL T (-u0 + u1 + u2 - u3), L_PITCH T (u0 - u1 + u2 - u3), Q (u0 + u1 - u2 - u3))."""
    p = PROFILES["px4_sih_quadx"]
    u = np.array([0.3, 0.5, 0.7, 0.2])
    w = wrench_from_thrusts(p, 5.0 * u)
    expected = [
        5.0 * u.sum(),
        0.2 * 5.0 * (-u[0] + u[1] + u[2] - u[3]),
        0.2 * 5.0 * (u[0] - u[1] + u[2] - u[3]),
        0.1 * (u[0] + u[1] - u[2] - u[3]),
    ]
    assert np.allclose(w, expected)


def test_crazyflie_mixing_signs_match_firmware() -> None:
    """power_distribution_quadrotor.c (force-torque mode, Crazyflie FLU torques):
    m1 = T - r - p - y, m2 = T - r + p + y, m3 = T + r + p - y, m4 = T + r - p + y.
    FRD: tau_x same, tau_y and tau_z flip sign."""
    P = allocation_pinv(PROFILES["crazyflie21"])
    flu_signs = np.array([[-1, -1, -1], [-1, 1, 1], [1, 1, -1], [1, -1, 1]], dtype=float)
    frd_signs = flu_signs * np.array([1.0, -1.0, -1.0])
    assert np.array_equal(np.sign(P[:, 1:]), frd_signs)
    assert np.allclose(P[:, 0], 0.25)


def test_positive_yaw_torque_speeds_up_ccw_rotors() -> None:
    """A CCW rotor's reaction torque is positive FRD yaw (nose right, clockwise seen from above)."""
    for p in PROFILES.values():
        f = allocate(p, p.hover_thrust_n, [0.0, 0.0, 0.2 * p.hover_thrust_n * p.geometry.moment_ratio_m])
        hover = p.hover_thrust_n / 4
        for r, fi in zip(p.geometry.rotors, f):
            assert (fi > hover) == (r.direction == "ccw"), p.name


def test_positive_roll_and_pitch_torques() -> None:
    """Positive roll (right side down) pushes the left rotors up; positive pitch (nose up) the front ones."""
    for p in PROFILES.values():
        hover = p.hover_thrust_n / 4
        f = allocate(p, p.hover_thrust_n, [0.01 * p.hover_thrust_n * 0.05, 0.0, 0.0])
        for r, fi in zip(p.geometry.rotors, f):
            y = r.pos_frd_m[1]
            if abs(y) > 1e-9:
                assert (fi > hover) == (y < 0), p.name
        f = allocate(p, p.hover_thrust_n, [0.0, 0.01 * p.hover_thrust_n * 0.05, 0.0])
        for r, fi in zip(p.geometry.rotors, f):
            x = r.pos_frd_m[0]
            if abs(x) > 1e-9:
                assert (fi > hover) == (x > 0), p.name


@settings(max_examples=60, deadline=None)
@given(
    name=st.sampled_from(sorted(PROFILES)),
    frac=st.lists(st.floats(0.05, 0.95), min_size=4, max_size=4),
)
def test_round_trip_when_not_saturated(name: str, frac: list[float]) -> None:
    """Any wrench produced by rotor thrusts inside the limits is reproduced exactly by allocate."""
    p = PROFILES[name]
    f_max = p.plant.command.max_thrust_n
    f_true = np.array(frac) * f_max
    w = wrench_from_thrusts(p, f_true)
    f = allocate(p, w[0], w[1:])
    assert np.allclose(wrench_from_thrusts(p, f), w, rtol=0.0, atol=1e-9 * max(1.0, f_max))
    assert np.allclose(f, f_true, atol=1e-9 * max(1.0, f_max))


@settings(max_examples=60, deadline=None)
@given(
    name=st.sampled_from(sorted(PROFILES)),
    thrust_frac=st.floats(0.0, 1.2),
    tau_frac=st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3),
)
def test_output_always_within_limits(name: str, thrust_frac: float, tau_frac: list[float]) -> None:
    p = PROFILES[name]
    f_max = p.plant.command.max_thrust_n
    arm = max(abs(c) for r in p.geometry.rotors for c in r.pos_frd_m[:2])
    scale = np.array([arm, arm, p.geometry.moment_ratio_m]) * 2 * f_max
    f = allocate(p, thrust_frac * 4 * f_max, np.array(tau_frac) * scale)
    assert f.shape == (4,)
    assert np.all(f >= 0.0) and np.all(f <= f_max)


def test_saturation_sacrifices_yaw_first_keeps_roll_pitch_and_thrust() -> None:
    p = PROFILES["px4_sih_quadx"]
    B = effectiveness_matrix(p)
    thrust = p.hover_thrust_n
    tau = np.array([0.5, -0.3, 1.0])  # yaw far beyond the 0.2 N m the rotors can give at hover
    f = allocate(p, thrust, tau)
    w = B @ f
    assert w[0] == pytest.approx(thrust, abs=1e-9)
    assert w[1] == pytest.approx(0.5, abs=1e-9)
    assert w[2] == pytest.approx(-0.3, abs=1e-9)
    assert 0.0 < w[3] < 1.0  # yaw reduced, same sign
    assert np.any(np.isclose(f, 0.0)) or np.any(np.isclose(f, 5.0))  # yaw used all the room left


def test_yaw_that_relieves_saturation_is_kept() -> None:
    """Roll/pitch alone would push rotor 3 (front-left CW) past its limit; the requested positive yaw
    lowers the CW rotors, so the request fits as a whole and is reproduced (no thrust change, no yaw loss)."""
    p = PROFILES["px4_sih_quadx"]
    B = effectiveness_matrix(p)
    f_true = np.array([2.0, 4.5, 4.9, 0.4])  # without its yaw, rotor 3 would need 5.2 N > 5 N
    w = B @ f_true
    f = allocate(p, w[0], w[1:])
    assert np.allclose(f, f_true)
    # Same roll/pitch with only part of that yaw: thrust and roll/pitch kept, the largest yaw that fits.
    f = allocate(p, w[0], [w[1], w[2], 4.0 * w[3]])
    w2 = B @ f
    assert np.allclose(w2[:3], w[:3])
    assert np.sign(w2[3]) == np.sign(w[3])
    assert abs(w[3]) - 1e-12 <= abs(w2[3]) < 4.0 * abs(w[3])
    assert np.any(np.isclose(f, 0.0)) or np.any(np.isclose(f, 5.0))


def test_desaturation_is_continuous_in_the_request() -> None:
    """A tiny change of a saturated request gives a tiny change of the rotor thrusts."""
    p = PROFILES["quad_1kg"]
    rng = np.random.default_rng(3)
    f_max = p.plant.command.max_thrust_n
    for _ in range(200):
        thrust = rng.uniform(0.0, 4.0 * f_max)
        tau = rng.uniform(-1.0, 1.0, 3) * np.array([1.5, 2.5, 0.16])
        f1 = allocate(p, thrust, tau)
        f2 = allocate(p, thrust + 1e-7, tau + 1e-7)
        assert np.max(np.abs(f1 - f2)) < 1e-4 * f_max


def test_saturation_raises_thrust_to_keep_roll_at_low_thrust() -> None:
    """At low collective thrust a large roll torque would need negative rotor thrust: thrust is raised
    (lower priority) so that the roll torque is kept."""
    p = PROFILES["px4_sih_quadx"]
    B = effectiveness_matrix(p)
    f = allocate(p, 2.0, [1.5, 0.0, 0.0])
    w = B @ f
    assert w[1] == pytest.approx(1.5, abs=1e-9)
    assert w[0] > 2.0
    assert np.all(f >= 0.0)


def test_saturation_lowers_thrust_to_keep_pitch_near_full_thrust() -> None:
    p = PROFILES["quad_1p44kg"]
    B = effectiveness_matrix(p)
    f_max = p.plant.command.max_thrust_n
    f = allocate(p, 0.95 * 4 * f_max, [0.0, 0.8, 0.0])
    w = B @ f
    assert w[2] == pytest.approx(0.8, abs=1e-9)
    assert w[0] < 0.95 * 4 * f_max
    assert np.all(f <= f_max + 1e-12)


def test_infeasible_roll_is_scaled_not_flipped() -> None:
    p = PROFILES["crazyflie21"]
    B = effectiveness_matrix(p)
    f = allocate(p, p.hover_thrust_n, [1.0, 0.0, 0.0])  # 100x what the Crazyflie can do
    w = B @ f
    assert w[1] > 0.0
    # Maximum possible roll: left rotors full, right rotors off.
    assert w[1] == pytest.approx(2 * 0.046 / np.sqrt(2) * p.plant.command.max_thrust_n, rel=1e-6)


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_hover_command_from_curve_gives_weight(name: str) -> None:
    p: Profile = PROFILES[name]
    u = mix_normalized(p, p.hover_thrust_n, [0.0, 0.0, 0.0])
    assert u.shape == (4,) and np.all((u > 0.0) & (u < 1.0))
    total = float(np.sum(p.plant.command.thrust_n(u)))
    assert total == pytest.approx(p.vehicle.mass_kg * 9.80665, rel=1e-4)


def test_allocate_arguments() -> None:
    g = PROFILES["px4_sih_quadx"].geometry
    with pytest.raises(TypeError, match="max_rotor_thrust_n"):
        allocate(g, 10.0, [0.0, 0.0, 0.0])
    f = allocate(g, 10.0, [0.0, 0.0, 0.0], max_rotor_thrust_n=5.0)
    assert np.allclose(f, 2.5)
    with pytest.raises(ValueError, match="shape"):
        allocate(g, 10.0, [0.0, 0.0], max_rotor_thrust_n=5.0)
    with pytest.raises(ValueError, match="finite"):
        allocate(g, float("nan"), [0.0, 0.0, 0.0], max_rotor_thrust_n=5.0)
