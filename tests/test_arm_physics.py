"""The Delta arm as real dynamics in simplant (simplant/physics/arm.py): momentum, reaction signs, servo
limits, the truth terms against the paper's eq. 12-14 / 29, the compiled kinematics against delta_arm."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_profiles import delta_arm as da
from firmware_profiles import load_profile
from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned
from simplant.physics import arm as am
from simplant.physics import rigid_body as rb
from simplant.physics.plant import PlantSim

PROFILE = load_profile("manipulator_base")
G = np.array([0.0, 0.0, GRAVITY_M_S2])


def _no_drag(sim: PlantSim) -> None:
    sim.params[rb.P_LIN_DRAG : rb.P_LIN_DRAG + 9] = 0.0  # linear, quadratic drag and angular damping


def _com(sim: PlantSim) -> tuple[np.ndarray, np.ndarray]:
    """Combined centre of mass and its velocity, world NED."""
    t = sim.arm_truth()
    R = R_frd2ned(sim.q_frd2ned)
    w = sim.rates_frd_rad_s
    pc = t["p_c_frd_m"]
    return sim.pos_ned_m + R @ pc, sim.vel_ned_m_s + R @ (t["pd_c_frd_m_s"] + np.cross(w, pc))


def test_free_fall_moving_arm_keeps_the_centre_of_mass_ballistic() -> None:
    """Rotors off, no drag, tumbling: the arm swings between two far points (servos saturated), the combined
    centre of mass still falls as a free particle (momentum) to 1e-5 (measured ~1e-6 m, ~2e-6 m/s: the base's
    RK4 sees the arm at its Hermite midpoint), while the base itself is thrown about by centimetres."""
    sim = PlantSim(PROFILE, arm_payload_kg=1.2)
    _no_drag(sim)
    sim.set_state(pos_ned_m=[0.0, 0.0, -50.0], rates_frd_rad_s=[0.3, -0.2, 0.5])
    c0, v0 = _com(sim)
    base0 = sim.pos_ned_m
    sim.set_arm_ee_target([0.07, -0.07, -0.29])
    sim.step(300)
    sim.set_arm_ee_target([-0.08, 0.06, -0.16])
    sim.step(300)
    t = sim.t_s
    c, v = _com(sim)
    np.testing.assert_allclose(c, c0 + v0 * t + 0.5 * G * t * t, atol=1e-5)
    np.testing.assert_allclose(v, v0 + G * t, atol=1e-5)
    # the base did not fall ballistically: the arm pushed it around by centimetres
    moved = sim.pos_ned_m - (base0 + 0.5 * G * t * t)
    assert np.linalg.norm(moved) > 0.01
    assert np.allclose(sim.arm_truth()["p_e_arm_m"], [-0.08, 0.06, -0.16], atol=2e-3)


def test_hover_base_reacts_with_the_right_sign() -> None:
    """At the hover command the arm reaches forward (+x body): while it accelerates forward the base is
    pushed back (v_north < 0), and the centre of mass now ahead of the thrust line pitches the nose down."""
    sim = PlantSim(PROFILE, arm_payload_kg=1.2)
    _no_drag(sim)
    u = sim.hover_command()
    sim.set_state(pos_ned_m=[0.0, 0.0, -5.0], rotor_speed_rad_s=np.full(4, rb.rotor_speed_for_command(u, sim.params)))
    sim.set_motor_commands(np.full(4, u))
    sim.step(50)
    assert np.allclose(sim.vel_ned_m_s, 0.0, atol=1e-9) and np.allclose(sim.rates_frd_rad_s, 0.0, atol=1e-9)
    sim.set_arm_ee_target([0.08, 0.0, -0.22])
    sim.step(40)  # the servo accelerates the arm forward
    assert sim.vel_ned_m_s[0] < -1e-3
    sim.step(400)
    assert sim.rates_frd_rad_s[1] < -0.05  # nose down (negative pitch rate, FRD)
    assert abs(sim.rates_frd_rad_s[0]) < 1e-6  # a symmetric reach: no roll


def test_truth_terms_close_the_papers_model() -> None:
    """The truth channel's Delta_v (eq. 14) and Delta_omega (eq. 29) complete the paper's split: the base's
    actual accelerations equal the known part (eq. 13 / 30 with a_f, tau_s) plus these terms."""
    sim = PlantSim(PROFILE, arm_payload_kg=1.2)
    _no_drag(sim)
    u = sim.hover_command()
    sim.set_state(pos_ned_m=[0.0, 0.0, -5.0], rates_frd_rad_s=[0.2, -0.4, 0.3],
                  rotor_speed_rad_s=np.full(4, rb.rotor_speed_for_command(u, sim.params)))
    sim.set_motor_commands(np.full(4, u))
    sim.set_arm_ee_target([0.06, -0.05, -0.27])
    sim.step(60)
    t = sim.arm_truth()
    m = t["mass_total_kg"][0]
    R = R_frd2ned(sim.q_frd2ned)
    w = sim.rates_frd_rad_s
    thrust = R @ np.array([0.0, 0.0, -sim.rotor_thrust_n.sum()])
    M = sim.params[rb.P_J : rb.P_J + 9].reshape(3, 3)
    B = PROFILE.geometry.effectiveness
    tau = B[1:] @ sim.rotor_thrust_n
    # the accelerations the integrator uses at this state (the kernel's derivative, inputs as held)
    x = sim.state.copy()
    dx = np.empty_like(x)
    wc = np.array([rb.rotor_speed_for_command(c, sim.params) for c in sim.motor_commands])
    z = np.zeros(3)
    am.deriv_arm(x, wc, sim.params, z, z, z, dx, np.empty(6), np.empty((3, 3)), np.empty(am.ARM_WORK_N))
    vdot, wdot = dx[3:6], dx[10:13]
    u_v = G + t["a_f_ned_m_s2"] + thrust / m  # eq. 13 with f along -z body
    np.testing.assert_allclose(vdot, u_v + t["delta_v_ned_m_s2"], atol=1e-10)
    u_w = np.linalg.solve(M, tau - np.cross(w, M @ w) + t["tau_s_frd_nm"])  # eq. 30
    np.testing.assert_allclose(wdot, u_w + t["delta_w_frd_rad_s2"], atol=1e-9)
    np.testing.assert_allclose(wdot, t["wdot_frd_rad_s2"], atol=1e-12)
    # eq. 7 and 13-14: f_c = m (a_f + Delta_v)
    np.testing.assert_allclose(t["f_c_ned_n"], m * (t["a_f_ned_m_s2"] + t["delta_v_ned_m_s2"]), atol=1e-9)
    assert np.linalg.norm(t["delta_v_ned_m_s2"]) > 0.05  # the arm is really moving


def test_servo_speed_and_acceleration_limits() -> None:
    sim = PlantSim(PROFILE, arm_payload_kg=1.2)
    sim.set_arm_joint_target([0.8, -1.4, 0.3])  # a large step
    qd_max = 0.0
    for _ in range(400):
        sim.step(1)
        qd_max = max(qd_max, float(np.abs(sim.arm_joint_rate_rad_s).max()))
        assert np.all(np.abs(sim.arm_truth()["qdd_rad_s2"]) <= sim.params[am.arm_param_offset(4) + am.A_AMAX] + 1e-9)
    s = PROFILE.arm.servo
    assert s.max_speed_rad_s * 0.98 < qd_max <= s.max_speed_rad_s * (1 + 1e-6)
    np.testing.assert_allclose(sim.arm_joint_rad, [0.8, -1.4, 0.3], atol=1e-3)
    with pytest.raises(da.ArmWorkspaceError, match="out of reach"):
        sim.set_arm_ee_target([0.0, 0.0, -0.7])


def test_compiled_kinematics_and_mass_model_equal_the_readable_ones() -> None:
    sim = PlantSim(PROFILE, arm_payload_kg=0.7)
    arm = sim.profile.arm
    rng = np.random.default_rng(3)
    for _ in range(20):
        p = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), rng.uniform(-0.3, -0.15)])
        q = da.inverse_kinematics(arm, p)
        out = np.empty(3)
        am.fk(sim.params, q, out)
        np.testing.assert_allclose(out, p, atol=1e-12)
        assert am.ik(sim.params, p, out)
        np.testing.assert_allclose(out, q, atol=1e-12)
        sim.set_arm_state(q)
        t = sim.arm_truth()
        pos, m = da.mass_points_frd(arm, q)
        m_total = t["mass_total_kg"][0]
        np.testing.assert_allclose(t["p_c_frd_m"], m @ pos / m_total, atol=1e-12)
        r2 = np.einsum("ij,ij->i", pos, pos)
        MM = (m @ r2) * np.eye(3) - np.einsum("i,ij,ik->jk", m, pos, pos)
        np.testing.assert_allclose(t["m_m_frd_kg_m2"].reshape(3, 3), MM, atol=1e-12)
        np.testing.assert_allclose(t["p_e_frd_m"], da.arm_to_body_frd(arm, p), atol=1e-12)
    assert m_total == pytest.approx(4.6 + 0.7)
    assert not am.ik(sim.params, np.array([0.0, 0.0, -0.7]), out)


def test_arm_off_is_the_fixed_mass_vehicle() -> None:
    """``PlantSim(profile, arm=False)``: the arm carried as fixed mass (the vehicle before issue 15)."""
    a = PlantSim(PROFILE, arm=False)
    assert not a.has_arm and a.state.shape == (13 + 4,) and a.mass_kg == pytest.approx(4.6)
    np.testing.assert_array_equal(a.params, rb.pack_params(load_profile("manipulator_base").__class__(
        **{**PROFILE.__dict__, "arm": None})))
    with pytest.raises(ValueError, match="has no arm"):
        a.set_arm_joint_target([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="cannot carry an arm payload"):
        PlantSim(load_profile("crazyflie21"), arm_payload_kg=1.0)


def test_coupling_torque_is_the_reaction_of_a_point_mass_on_a_held_base() -> None:
    """Closed form for the sign of tau_c: the arm reduced to its platform + payload (a point mass m_p at r
    in FRD, every other arm mass zero), the base held fixed (w = 0, rotors stopped, an external wrench that
    keeps w' = 0 and a_O = 0).  The mass pushes the base with m_p (g - r''), so the truth channel's tau_c
    must be r x m_p (g - r''), with r'' from finite differences of the readable forward kinematics."""
    sim = PlantSim(PROFILE, arm_payload_kg=1.2)
    _no_drag(sim)
    arm = sim.profile.arm
    p = sim.params
    ab = am.arm_param_offset(4)
    m_p = p[ab + am.A_MP]
    m_b = p[rb.P_MASS] - arm.mass_kg - arm.payload_kg
    p[ab + am.A_MB] = p[ab + am.A_MU] = p[ab + am.A_ML] = 0.0
    p[rb.P_MASS] = m_b + m_p
    q0 = da.inverse_kinematics(arm, np.array([0.05, -0.03, -0.24]))
    qd0 = np.array([1.5, -2.0, 0.7])
    sim.set_state(pos_ned_m=[0.0, 0.0, -5.0], q_frd2ned=[np.cos(0.15), 0.0, np.sin(0.15), 0.0],
                  rotor_speed_rad_s=np.zeros(4))
    sim.set_arm_state(q0, qd0)
    sim.set_arm_joint_target(q0 + np.array([0.4, 0.3, -0.5]))  # the servos accelerate the joints
    x = sim.state.copy()
    out = np.empty(am.TRUTH_N)
    z = np.zeros(3)
    am.truth_terms(x, p, z, z, z, out)
    qdd = out[am.T_QDD : am.T_QDD + 3].copy()
    assert np.abs(qdd).max() > 1.0
    h = 1e-4

    def r_frd(t: float) -> np.ndarray:
        return da.arm_to_body_frd(arm, da.forward_kinematics(arm, q0 + qd0 * t + 0.5 * qdd * t * t))

    r = r_frd(0.0)
    r_dd = (r_frd(h) - 2.0 * r + r_frd(-h)) / (h * h)
    R = R_frd2ned(x[rb.IX_Q : rb.IX_Q + 4])
    g_b = R.T @ G
    reaction_force = m_p * (g_b - r_dd)          # what the point mass does to the base (FRD)
    reaction_torque = np.cross(r, reaction_force)
    f_hold_ned = R @ (-m_b * g_b - reaction_force)
    am.truth_terms(x, p, f_hold_ned, -reaction_torque, z, out)
    np.testing.assert_allclose(out[am.T_WD : am.T_WD + 3], 0.0, atol=1e-5)   # the base is held
    np.testing.assert_allclose(out[am.T_TC : am.T_TC + 3], reaction_torque, rtol=1e-5, atol=1e-6)
    # the swing's reaction (-r x m_p r'') is of the size of the weight's moment: the test sees its sign
    assert np.linalg.norm(np.cross(r, m_p * r_dd)) > 0.3 * np.linalg.norm(np.cross(r, m_p * g_b))
