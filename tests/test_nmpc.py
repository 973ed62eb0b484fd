"""The Crazyflie SGC NMPC (flightsvc/control/nmpc.py): the RTI against the IPOPT oracle, NED directions,
the roll/pitch and thrust bounds, failures, and flights (memory link; the real UDP crazyflie21 hover and
spiral of every listed controller, nmpc included, are tests/test_service_fly.py's).

Tolerances are measured (crazyflie21, this machine):

* RTI at a fixed state (no shift between steps) is Gauss-Newton SQP with full steps; its fixed point is the
  NLP's KKT point.  After 12 iterations from a cold start the inputs agree with IPOPT (tol 1e-10) to
  2e-8 (rad, N) with qrqp (bound 1e-6); with hpipm to 3.2e-3 (its early stop, bound 1e-2).
* Along a helix in closed loop on the model (one RTI iteration per 10 ms step, warm start shifted), the RTI's
  first input stays close to IPOPT's for the same state and reference (measured max
  8e-6 rad, 1e-6 N); bounds 0.01 rad and 2 mN (1 % of the 0.29 N hover thrust): the one-iteration error is
  small because the warm start is already near the solution.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import (
    GRAVITY_M_S2,
    R_frd2ned,
    euler_flu_nwu_to_frd_ned,
    euler_frd_ned_to_flu_nwu,
    euler_to_quat,
    ned_rows_to_nwu,
    nwu_rows_to_ned,
    quat_to_dcm,
    quat_to_euler,
)
from flightsvc.control import make_controller
from flightsvc.control.base import PreviewRequest, Reference, VehicleState, sample_preview
from flightsvc.control.nmpc import Nmpc, dynamics, rk4
from flightsvc.trajectories import make_trajectory

CF = load_profile("crazyflie21")
S = np.diag([1.0, -1.0, -1.0])


def test_nwu_frames_are_the_flu_flip_of_ned():
    rng = np.random.default_rng(0)
    for _ in range(20):
        roll, pitch, yaw = rng.uniform(-1.0, 1.0, 3)
        R_ned = R_frd2ned(euler_to_quat(roll, pitch, yaw))
        a = euler_frd_ned_to_flu_nwu(roll, pitch, yaw)
        R_nwu = quat_to_dcm(euler_to_quat(*a))  # the same ZYX composition, in the NWU/FLU pair
        np.testing.assert_allclose(R_nwu, S @ R_ned @ S, atol=1e-12)
        np.testing.assert_allclose(euler_flu_nwu_to_frd_ned(*a), (roll, pitch, yaw), atol=1e-15)
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(ned_rows_to_nwu(p), p @ S)
    np.testing.assert_allclose(nwu_rows_to_ned(ned_rows_to_nwu(p)), p)


def test_model_hovers_and_tilts_towards_plus_x():
    """At dT = 0 and level the model hovers; positive paper pitch accelerates towards +x (north)."""
    x = np.zeros(9)
    np.testing.assert_allclose(dynamics(x, np.zeros(4), 0.03, 0.08, 0.08), 0.0, atol=1e-12)
    x[7] = 0.1
    xd = dynamics(x, np.array([0.0, 0.0, 0.1, 0.0]), 0.03, 0.08, 0.08)
    assert xd[3] == pytest.approx(GRAVITY_M_S2 * math.sin(0.1)) and abs(xd[4]) < 1e-12
    # RK4 of the first-order attitude: the closed form exp(-h/T) to RK4's order
    x = np.zeros(9)
    x1 = rk4(x, np.array([0.0, 0.2, 0.0, 0.0]), 0.03, 0.03, 0.08, 0.08)
    assert x1[6] == pytest.approx(0.2 * (1.0 - math.exp(-0.03 / 0.08)), rel=1e-3)


def _steady(ctrl: Nmpc, st: VehicleState, ref: Reference, n: int, dt_s: float = 0.0):
    ctrl.reset(st, ref)
    cmd = None
    for _ in range(n):
        cmd = ctrl.step(st, ref, dt_s)
    return cmd


@pytest.mark.parametrize("ref_ned, axis, sign", [([1.0, 0.0, -1.0], "pitch", -1), ([0.0, 1.0, -1.0], "roll", 1)])
def test_reference_north_or_east_tilts_the_vehicle_that_way(ref_ned, axis, sign):
    """1 m north: nose down (FRD pitch < 0), the thrust vector -body z leans north; 1 m east: right side
    down (roll > 0).  Checked on the commanded attitude's thrust direction in NED too."""
    c = make_controller("nmpc", CF)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    cmd = _steady(c, st, Reference.hold(ref_ned), 3, dt_s=0.01)
    roll, pitch, _ = quat_to_euler(cmd.q_frd2ned)
    angle = pitch if axis == "pitch" else roll
    assert sign * angle > math.radians(5.0), (roll, pitch)
    up_thrust_ned = R_frd2ned(cmd.q_frd2ned) @ np.array([0.0, 0.0, -1.0])
    k = 0 if axis == "pitch" else 1
    assert up_thrust_ned[k] > 0.05 and up_thrust_ned[2] < -0.8


def test_reference_above_raises_the_thrust_and_hold_gives_hover():
    c = make_controller("nmpc", CF)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    hover = CF.vehicle.mass_kg * GRAVITY_M_S2
    cmd = _steady(c, st, Reference.hold([0.0, 0.0, -1.5]), 3, dt_s=0.01)
    assert cmd.thrust_n > 1.1 * hover
    cmd = _steady(c, st, Reference.hold([0.0, 0.0, -1.0]), 3, dt_s=0.01)
    assert cmd.thrust_n == pytest.approx(hover, rel=1e-6)
    np.testing.assert_allclose(quat_to_euler(cmd.q_frd2ned), 0.0, atol=1e-6)


@pytest.mark.parametrize("qp, tol", [("qrqp", 1e-6), ("hpipm", 1e-2)])
def test_rti_at_a_fixed_state_converges_to_the_ipopt_solution(qp, tol):
    """qrqp solves each QP exactly: the SQP fixed point is IPOPT's to 2e-8.  hpipm in its ``speed_abs``
    mode (what flies; ``mode=speed`` gives 4e-7 but costs ~40 % more per step) stops its interior point on
    its complementarity measure: 3.2e-3 N on the first thrust (1 % of hover) with the pitch bound active."""
    st = VehicleState(0, np.array([0.1, -0.2, -1.0]), np.array([0.3, 0.1, 0.0]), euler_to_quat(0.05, -0.1, 0.3),
                      np.zeros(3))
    ref = Reference(0, np.array([0.6, 0.2, -1.3]), np.array([0.2, 0.0, -0.1]), np.zeros(3), 0.5, 0.0)
    rti = make_controller("nmpc", CF, qp=qp)
    oracle = make_controller("nmpc", CF, solver="ipopt")
    _steady(rti, st, ref, 12)  # dt 0: the same problem every step, plain SQP iterations
    _steady(oracle, st, ref, 1)
    assert oracle.internals()["solver_status"] == "Solve_Succeeded"
    (X1, U1), (X2, U2) = rti.solution(), oracle.solution()
    assert np.max(np.abs(U1 - U2)) < tol
    assert np.max(np.abs(X1 - X2)) < tol


def test_rti_along_a_trajectory_stays_at_the_ipopt_solution_and_within_the_bounds():
    """Closed loop on the model along the Crazyflie helix: each RTI step's first input vs IPOPT's on the
    same problem; the commanded and predicted roll/pitch never leave the bound, the thrust its range."""
    rti = make_controller("nmpc", CF)
    oracle = make_controller("nmpc", CF, solver="ipopt")
    traj = make_trajectory("helix:ramp_s=0.5", np.array([0.0, 0.0, -1.0]))
    req: PreviewRequest = rti.preview
    x = np.zeros(9)
    x[2] = 1.0
    m, tmax = CF.vehicle.mass_kg, rti.vehicle.max_total_thrust_n
    worst_angle = worst_thrust = 0.0
    for k in range(120):
        t_s = 0.01 * k
        e = euler_flu_nwu_to_frd_ned(*x[6:9])
        st = VehicleState(int(t_s * 1e6), nwu_rows_to_ned(x[None, 0:3])[0], nwu_rows_to_ned(x[None, 3:6])[0],
                          euler_to_quat(*e), np.zeros(3))
        ref, pv = traj.sample(t_s), sample_preview(traj, t_s, req)
        if k == 0:
            rti.reset(st, ref)
        cmd = rti.step(st, ref, 0.01, preview=pv)
        X, U = rti.solution()
        assert np.all(np.abs(U[:, 1:3]) <= rti.max_tilt_rad + 1e-9)
        assert np.all(np.abs(X[1:, 6:8]) <= rti.max_tilt_rad + 1e-9)
        assert 0.0 <= cmd.thrust_n <= tmax + 1e-9
        if k % 30 == 29:  # the oracle on the very same problem
            oracle.reset(st, ref)
            oracle.step(st, ref, 0.01, preview=pv)
            U2 = oracle.solution()[1]
            worst_angle = max(worst_angle, float(np.max(np.abs(U[0, 1:4] - U2[0, 1:4]))))
            worst_thrust = max(worst_thrust, abs(float(U[0, 0] - U2[0, 0])))
        for _ in range(10):
            x = rk4(x, U[0], 0.001, m, 0.08, 0.08)
    print("rti vs ipopt along the helix: angle/rate", worst_angle, "thrust", worst_thrust)
    assert worst_angle < 0.01 and worst_thrust < 0.002, (worst_angle, worst_thrust)


def test_far_reference_saturates_at_the_tilt_bound_and_never_beyond():
    c = make_controller("nmpc", CF, max_tilt_rad=0.3)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    ref = Reference.hold([5.0, -5.0, -1.0])
    c.reset(st, ref)
    for _ in range(5):
        cmd = c.step(st, ref, 0.01)
        X, U = c.solution()
        assert np.max(np.abs(U[:, 1:3])) <= 0.3 + 1e-9
        assert np.max(np.abs(X[1:, 6:8])) <= 0.3 + 1e-9
    assert np.max(np.abs(U[0, 1:3])) == pytest.approx(0.3, abs=1e-6)  # saturated
    roll, pitch, _ = quat_to_euler(cmd.q_frd2ned)
    assert abs(roll) <= 0.3 + 1e-6 and abs(pitch) <= 0.3 + 1e-6


def test_internals_carry_the_prediction_and_a_budget_overrun_raises():
    c = make_controller("nmpc", CF)
    st = VehicleState.hover_at([0.2, 0.1, -1.0])
    ref = Reference.hold([0.5, 0.1, -1.0])
    c.reset(st, ref)
    c.step(st, ref, 0.01)
    ints = c.internals()
    assert ints["solver_status"] == "ok" and ints["solver_iterations"] == 1 and ints["solve_us"] > 0.0
    pred = np.array(ints["predicted_pos_ned_m"])
    assert pred.shape == (51, 3)
    np.testing.assert_allclose(pred[0], st.pos_ned_m, atol=1e-12)  # node 0 is the measured state, NED
    assert pred[-1, 0] > 0.35  # heading for the reference, north
    slow = make_controller("nmpc", CF, time_budget_ms=1e-6)
    slow.reset(st, ref)
    with pytest.raises(RuntimeError, match="budget"):
        slow.step(st, ref, 0.01)
    assert c.config()["solver_build"] not in ("", None)


async def _fly(profile: str, controller: str, trajectory: str, duration_s: float, log: Path,
               simplant_args: tuple[str, ...] = ()) -> object:
    from flightsvc.api import FlightService

    async with FlightService.simulate(profile=profile, log=log, seed=1, link="memory",
                                      simplant_args=simplant_args) as svc:
        await svc.takeoff(1.0)
        result = await svc.follow(trajectory, controller=controller, duration_s=duration_s)
        await svc.land()
    return result


def test_nmpc_flies_px4s_attitude_loop_as_px4(tmp_path: Path):
    """simplant --as-px4 (stock PX4 v1.17 behaviour, px4_sih_quadx): SET_ATTITUDE_TARGET to PX4's attitude
    controller.  Measured on the 2 m spiral (lockstep, seed 1): 8 s rmse_3d 0.075 m, max 0.099 m; 12 s
    0.081 / 0.106 m (geometric_position 12 s: 0.10 / 0.13 m); fed the measured attitude instead
    (attitude_state=measured) it oscillates at ~3 Hz and diverges (12 s: rmse 2.2 m).  Bound 0.15 m = 2x."""
    from flightsvc.analysis import analyze

    log = tmp_path / "px4.mcap"
    r = asyncio.run(_fly("px4_sih_quadx", "nmpc", "spiral", 8.0, log, ("--as-px4",)))
    assert r.completed and r.fallbacks == 0
    m = analyze(log)
    assert m["rmse_3d_m"] < 0.15 and m["max_err_m"] < 0.3, m
