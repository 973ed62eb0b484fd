"""The cooperative planner (Sec. VI): Lemma 2's bounds, the E-P QP against its closed form, constraints
held, and CLIK (P-P and E-P) converging onto the desired end-effector with the kinematic model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.delta_arm import forward_kinematics
from firmware_profiles.frames import euler_to_quat, quat_to_dcm
from flightsvc.planning import TABLE_II, CooperativePlanner, ep_closed_form, velocity_bounds
from flightsvc.planning.cooperative import weight_matrix


@pytest.fixture(scope="module")
def arm():
    return load_profile("manipulator_base").arm


def test_lemma2_bounds() -> None:
    s = np.array([0.0, 0.0, -1.0, 0.0, 0.0, -0.22])
    lo, hi = velocity_bounds(s, 0.01)
    # the base mid-box: its speed limits bind; the arm 8 cm from its x/y edges and 7/8 cm from its z edges:
    # the viability lines (66), 2 |s''| / |s'| * distance = 5 * distance, bind
    assert np.allclose(lo[:3], TABLE_II["sd_min"][:3]) and np.allclose(hi[:3], TABLE_II["sd_max"][:3])
    assert np.allclose(lo[3:], [-0.4, -0.4, -0.4]) and np.allclose(hi[3:], [0.4, 0.4, 0.35])
    # at the upper edge of z_E^D (-0.15): no upward speed left; 1 cm below it the viability line gives
    # 2 |s''_min| / s'_max * 0.01 = 0.05 m/s
    lo, hi = velocity_bounds(np.array([0, 0, -1, 0, 0, -0.15]), 0.01)
    assert hi[5] == pytest.approx(0.0, abs=1e-12)
    lo, hi = velocity_bounds(np.array([0, 0, -1, 0, 0, -0.16]), 0.01)
    assert hi[5] == pytest.approx(2 * 2.0 / 0.8 * 0.01)
    # the position step (62): 0.5 mm from x_max with dt 0.01 allows 0.05 m/s ... the smaller of (62), (66)
    lo, hi = velocity_bounds(np.array([1.9995, 0, -1, 0, 0, -0.22]), 0.01)
    assert hi[0] == pytest.approx(min(0.0005 / 0.01, 2 * 1.0 / 0.5 * 0.0005))


def test_ep_qp_equals_the_closed_form_when_unconstrained(arm) -> None:
    pl = CooperativePlanner(arm, "ep")
    R = quat_to_dcm(euler_to_quat(0.05, -0.03, 0.4))
    J = pl.jacobian(R)
    s_c = np.array([0.05, -0.03, 0.02])  # small: no bound active
    lo, hi = velocity_bounds(np.array([0, 0, -1, 0, 0, -0.22]), 0.01)
    x, _ = pl._solve_qp(J, s_c, lo, hi)
    ref = ep_closed_form(weight_matrix(), J, s_c)
    assert np.allclose(x, ref, atol=1e-6), (x, ref)
    assert np.allclose(J @ x, s_c, atol=1e-6)
    # eq. (72) as printed: w_u = 0.2 scales the BASE's weights, so the base takes the larger share
    # (0.2 / 0.5^2 = 0.8 vs 1 / 0.8^2 = 1.56); the module says why the paper's sentence reads otherwise
    assert np.linalg.norm(x[:3]) > np.linalg.norm(x[3:])


def test_ep_constraints_are_respected(arm) -> None:
    pl = CooperativePlanner(arm, "ep")
    R = np.eye(3)
    s = np.array([0, 0, -1, 0.0, 0.0, -0.22])
    lo, hi = velocity_bounds(s, 0.01)
    x, _ = pl._solve_qp(pl.jacobian(R), np.array([2.0, 0.0, 0.0]), lo, hi)  # asks for 2 m/s: infeasible
    assert np.all(x >= lo - 1e-5) and np.all(x <= hi + 1e-5), x


def _kinematic_run(arm, mode: str, seconds: float = 6.0) -> tuple[np.ndarray, np.ndarray, CooperativePlanner]:
    """The base and arm track the plan perfectly (kinematic model): the end-effector goes to the target."""
    dt = 0.01
    pl = CooperativePlanner(arm, mode, origin_ned_m=(0, 0, -1))
    p = np.array([0.0, 0.0, -1.0])
    R = quat_to_dcm(euler_to_quat(0.0, 0.0, 0.3))
    q = arm.home_joint_rad
    pe_arm = forward_kinematics(arm, q)
    # E-P: 7 cm away; P-P: 3 cm below, the base circling about the start (the arm's box is +-8 cm)
    target = pl.p_ee_world(p, R, pe_arm) + (np.array([0.05, -0.04, -0.03]) if mode == "ep" else
                                            np.array([0.0, 0.0, -0.03]))
    for k in range(int(seconds / dt)):
        base_ref = None
        if mode == "pp":  # the base flies the 0.12 m circle of experiment 2
            w = 2 * math.pi / 4.0
            t = k * dt
            base_ref = (np.array([0.06 * math.cos(w * t), 0.06 * math.sin(w * t), -1.0]),
                        np.array([-0.06 * w * math.sin(w * t), 0.06 * w * math.cos(w * t), 0.0]))
        st = pl.step(dt, target, np.zeros(3), p, R, np.zeros(3), pe_arm, base_ref=base_ref,
                     v_ned_m_s=base_ref[1] if base_ref else None)
        p = st.p_d_ned_m
        pe_arm = forward_kinematics(arm, st.q_d_rad)
    return pl.p_ee_world(p, R, pe_arm), target, pl


@pytest.mark.parametrize("mode", ["ep", "pp"])
def test_clik_converges(arm, mode: str) -> None:
    pe, target, pl = _kinematic_run(arm, mode)
    # K_c = 1.2 1/s: after 6 s the error is exp(-7.2) of 7 cm, well under 1 mm (in P-P the base is moving)
    assert np.linalg.norm(pe - target) < 1e-3, (pe, target)
    s = pl.s_d
    assert np.all(s[3:] >= TABLE_II["s_min"][3:] - 1e-9) and np.all(s[3:] <= TABLE_II["s_max"][3:] + 1e-9)


def test_planner_refuses_an_arm_less_profile() -> None:
    with pytest.raises(ValueError, match="no arm"):
        CooperativePlanner(None)
    with pytest.raises(ValueError, match="mode"):
        CooperativePlanner(load_profile("manipulator_base").arm, "xx")


def test_compiled_qp_equals_osqp(arm) -> None:
    """The compiled E-P QP (dual active set on y = W^1/2 s') gives OSQP's solution (eps 1e-7) to 1e-5 over
    random attitudes, targets and planned states, with bounds active in many of them."""
    pc, po = CooperativePlanner(arm, "ep"), CooperativePlanner(arm, "ep", solver="osqp")
    rng = np.random.default_rng(2)
    active = 0
    for _ in range(200):
        R = quat_to_dcm(euler_to_quat(*(0.2 * rng.standard_normal(3))))
        J = pc.jacobian(R)
        s = np.array([0, 0, -1, *rng.uniform([-0.08, -0.08, -0.30], [0.08, 0.08, -0.15])])
        lo, hi = velocity_bounds(s, 0.01)
        s_c = 0.4 * rng.standard_normal(3)
        xc, stc = pc._solve_qp(J, s_c, lo, hi)
        xo, sto = po._solve_qp(J, s_c, lo, hi)
        assert (stc == "solved") == sto.startswith("solved"), (stc, sto)
        np.testing.assert_allclose(xc, xo, atol=1e-5)
        if stc == "solved":
            np.testing.assert_allclose(J @ xc, s_c, atol=1e-9)
            assert np.all(xc >= lo - 1e-9) and np.all(xc <= hi + 1e-9)
            active += int(np.any(np.isclose(xc, lo, atol=1e-9) | np.isclose(xc, hi, atol=1e-9)))
    assert active > 20
