"""smc_backstepping (issue 14): the seed's F_norm and tau as written, the frame mapping, force -> attitude."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import GRAVITY_M_S2, euler_to_quat
from flightsvc.control import make_controller
from flightsvc.control.base import Reference, VehicleState
from flightsvc.control.smc_backstepping import TABLE1, CommandFilter, SmcBackstepping

G = GRAVITY_M_S2


def _ctrl() -> SmcBackstepping:
    return make_controller("smc_backstepping", load_profile("quad_1kg"))


def test_table1_is_the_default() -> None:
    c = _ctrl()
    cfg = c.config()
    assert cfg["A_p1"] == [1, 3, 7] and cfg["A_p2"] == [2, 4, 5] and cfg["A_eta1"] == [10, 15, 7]
    assert cfg["A_eta2"] == [15, 10, 7] and (cfg["c1"], cfg["c2"], cfg["epsilon"]) == (10, 5, 0.1)
    assert cfg["mass_kg"] == 1.0 and cfg["inertia_diag_kg_m2"] == [0.02, 0.08, 0.07]
    assert TABLE1["c1"] == 10.0


def test_f_norm_is_the_papers_formula_in_the_papers_axes() -> None:
    """0.1 m east of the reference, at rest: the paper's x axis (east, A_p1 = 1, A_p2 = 2):
    s = 0.1, F_x = m(-z - A1(-A1 z + s) - c1/4 s - A2 s - tanh(s/eps)) = -(0.1 + 0 + 0.25 + 0.2 + tanh 1);
    the y (north) and z rows are the hover force; in NED the correction points west... i.e. -east."""
    c = _ctrl()
    st = VehicleState(0, np.array([0.0, 0.1, -2.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    ref = Reference.hold([0.0, 0.0, -2.0])
    F_ned = c.nominal_force_ned_n(st, ref)
    fx = -(0.1 + 0.25 + 0.2 + math.tanh(1.0))
    np.testing.assert_allclose(F_ned, [0.0, fx, -G], atol=1e-12)
    # 0.2 m above (z up): A_p1 = 7, A_p2 = 5: s = 1.4, F_z = m(g - 0.2 - 7(-1.4 + 1.4) - 3.5 - 7 - tanh 14)
    st2 = VehicleState(0, np.array([0.0, 0.0, -2.2]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    F2 = c.nominal_force_ned_n(st2, ref)
    assert -F2[2] == pytest.approx(G - 0.2 - 2.5 * 1.4 - 5 * 1.4 - math.tanh(14.0), abs=1e-12)


def test_force_to_thrust_attitude_and_torque() -> None:
    """A force tilted towards +east (ENU x) at yaw psi: u = |F|, theta_d = atan2(F_x cos psi, F_z),
    phi_d = asin(F_x sin psi / u); on the desired attitude at rest the torque is omega x J omega = 0."""
    c = make_controller("smc_backstepping", load_profile("quad_1kg"), filter_rad_s=1000.0)
    yaw_ned = 0.3
    st = VehicleState(0, np.array([0.0, 0.0, -2.0]), np.zeros(3), euler_to_quat(0, 0, yaw_ned), np.zeros(3))
    ref = Reference.hold([0.0, 0.0, -2.0], yaw_rad=yaw_ned)
    c.reset(st, ref)
    F_ned = np.array([0.0, 2.0, -G])  # east 2 N
    cmd = c.command_for_force(st, ref, F_ned, 0.01)
    psi = 0.5 * math.pi - yaw_ned
    assert cmd.thrust_n == pytest.approx(math.hypot(2.0, G))
    eta_d = c.internals()["eta_d_rad"]
    assert eta_d[1] == pytest.approx(math.atan2(2.0 * math.cos(psi), G), abs=1e-9)
    assert eta_d[0] == pytest.approx(math.asin(2.0 * math.sin(psi) / math.hypot(2.0, G)), abs=1e-9)
    # standing on the desired attitude (rebuilt from eta_d in FLU/ENU = roll, -pitch... via frames): no torque
    from firmware_profiles.frames import q_flu2enu_to_q_frd2ned

    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    def ry(a):
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    def rx(a):
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

    from firmware_profiles.frames import dcm_to_quat

    R = rz(eta_d[2]) @ ry(eta_d[1]) @ rx(eta_d[0])
    np.testing.assert_allclose(R @ [0, 0, 1], [2.0 / cmd.thrust_n, 0.0, G / cmd.thrust_n], atol=1e-9)
    q = q_flu2enu_to_q_frd2ned(dcm_to_quat(R))
    st_d = VehicleState(0, st.pos_ned_m, np.zeros(3), q, np.zeros(3))
    cmd2 = c.command_for_force(st_d, ref, F_ned, 0.01)
    np.testing.assert_allclose(cmd2.torque_frd_nm, 0.0, atol=1e-6)


def test_command_filter_tracks_a_ramp_with_its_derivative() -> None:
    f = CommandFilter(40.0)
    dt = 0.01
    for k in range(300):
        x1, x2, acc = f.step(np.array([0.5 * k * dt, 0.0, 1.0]), dt)
    # the input is held over each step (a staircase): the sampled rate is the slope within 2 %, and the
    # end-of-step x1'' = w^2 (r - x1) - 2 zeta w x1' of a held input is bounded by w^2 * slope * dt / 2 = 4
    assert x2[0] == pytest.approx(0.5, rel=2e-2) and abs(acc[0]) < 4.0
    assert x1[0] == pytest.approx(0.5 * 299 * dt - 0.5 * 2.0 / 40.0, abs=5e-3)  # lag 2 zeta / omega
    assert x1[2] == 1.0


def test_bad_gains_are_one_line_errors() -> None:
    with pytest.raises(ValueError, match="a_p1"):
        SmcBackstepping(load_profile("quad_1kg"), a_p1=(1.0, -3.0, 7.0))
    with pytest.raises(ValueError, match="tilt_yaw"):
        SmcBackstepping(load_profile("quad_1kg"), tilt_yaw="sideways")
