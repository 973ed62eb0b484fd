"""Controllers: closed-form LQR/LQI checks, NED direction tests, saturation, and closed-loop flights on a
small pure-Python nonlinear rigid body (quaternion attitude, NED/FRD, 1.25 kg, RK4 at 1 kHz, 100 Hz
zero-order-hold controller, optional first-order actuator lag).

Measured here (RMSE 3D; spiral = make_trajectory("spiral"): radius 2 m, 15 s per turn, 0.1 m/s climb,
33 s; rose = make_trajectory("rose"): r = 2 cos(2 theta) m, 30 s, z +-0.5 m; hover from a 0.3 m /
0.05 rad / 0.3 rad yaw offset, after 2 s).  Vehicle: quad_1p25kg (1.25 kg, I = 0.0115/0.0115/0.0216).

==============================  =========  ===========  =========  ============  ==========
controller                      hover      hover, lag   spiral     spiral, lag   rose, lag
==============================  =========  ===========  =========  ============  ==========
pid  (retuned, default)         0.003 m    0.003 m      0.006 m    0.006 m       0.008 m
lqr  (retuned, default: acc_ff) 0.004 m    0.004 m      0.011 m    0.011 m       0.014 m
lqi  (retuned, default: acc_ff) 0.010 m    0.010 m      0.005 m    0.005 m       0.006 m
lqr  (retuned, acc_ff=False)    0.004 m    0.004 m      0.108 m    0.108 m       0.114 m
lqi  (retuned, acc_ff=False)    0.010 m    0.010 m      0.039 m    0.039 m       0.052 m
lqr  (paper weights)            0.036 m    diverges     0.052 m    diverges      diverges
lqi  (paper weights)            0.014 m    diverges     0.024 m    diverges      diverges
pid  (paper gains)              diverges   diverges     diverges   diverges      diverges
==============================  =========  ===========  =========  ============  ==========

These plants are noise-free: a lightly damped mode does not show here.  The first retune (torque R x 1000)
flew them at 0.02-0.06 m but diverged on the real stack, where the estimate noise excites its roll/pitch
mode (damping 0.011 / 0.056 behind the lag); test_retuned_lq_is_damped_behind_the_motor_lag checks the
damping directly, tests/test_stack_paper_vehicle.py flies the stack.

"lag" = 50 ms first-order lag on thrust and torques (the profiles' motor time constant).  The paper's PID
gains diverge already at hover (undamped attitude loops, no x damping); the paper reports its PID
diverging on the rose.  The same numbers come out of simplant's PlantSim (rotor-speed lag, allocation,
command curve) flown through firmware_profiles.allocation.mix_normalized; the paper sets crash there too.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.linalg
from numba import njit

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned, euler_to_quat
from flightsvc.control import make_controller
from flightsvc.control.base import Reference, VehicleState
from flightsvc.control.lqr import (
    PAPER_LQI_Q_DIAG,
    PAPER_LQI_R_DIAG,
    PAPER_LQR_Q_DIAG,
    PAPER_LQR_R_DIAG,
    Lqi,
    Lqr,
)
from flightsvc.control.model import (
    PAPER_VEHICLE,
    NominalVehicle,
    augment_integral,
    care_residual,
    hover_linear_model,
)
from flightsvc.trajectories import make_trajectory

VEH = PAPER_VEHICLE
G = GRAVITY_M_S2


# ----------------------------------------------------------------------------------------- test plant
@njit(cache=True)
def _deriv(x, thrust, tau, mass, J, Jinv, ext_acc):
    w, qx, qy, qz = x[6], x[7], x[8], x[9]
    R02 = 2.0 * (qx * qz + w * qy)
    R12 = 2.0 * (qy * qz - w * qx)
    R22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    d = np.empty(13)
    d[0:3] = x[3:6]
    d[3] = -thrust / mass * R02 + ext_acc[0]
    d[4] = -thrust / mass * R12 + ext_acc[1]
    d[5] = -thrust / mass * R22 + 9.80665 + ext_acc[2]
    p, q, r = x[10], x[11], x[12]
    d[6] = 0.5 * (-qx * p - qy * q - qz * r)
    d[7] = 0.5 * (w * p + qy * r - qz * q)
    d[8] = 0.5 * (w * q - qx * r + qz * p)
    d[9] = 0.5 * (w * r + qx * q - qy * p)
    om = x[10:13]
    Jw = J @ om
    c = np.array([om[1] * Jw[2] - om[2] * Jw[1], om[2] * Jw[0] - om[0] * Jw[2], om[0] * Jw[1] - om[1] * Jw[0]])
    d[10:13] = Jinv @ (tau - c)
    return d


@njit(cache=True)
def _advance(x, act, cmd, tau_s, mass, J, Jinv, ext_acc, h, n):
    """n RK4 steps of h with the actuators [thrust, tau_frd] lagging cmd by tau_s (0: ideal)."""
    for _ in range(n):
        if tau_s > 0.0:
            a = h / tau_s
            for i in range(4):
                act[i] += a * (cmd[i] - act[i])
        else:
            for i in range(4):
                act[i] = cmd[i]
        th = act[0]
        tq = act[1:4].copy()
        k1 = _deriv(x, th, tq, mass, J, Jinv, ext_acc)
        k2 = _deriv(x + 0.5 * h * k1, th, tq, mass, J, Jinv, ext_acc)
        k3 = _deriv(x + 0.5 * h * k2, th, tq, mass, J, Jinv, ext_acc)
        k4 = _deriv(x + h * k3, th, tq, mass, J, Jinv, ext_acc)
        x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        nq = math.sqrt(x[6] ** 2 + x[7] ** 2 + x[8] ** 2 + x[9] ** 2)
        x[6:10] = x[6:10] / nq
    return x


def fly(ctrl, sample, duration_s, x0, veh: NominalVehicle = VEH, *, tau_s=0.0, ext_acc_ned=(0.0, 0.0, 0.0),
        rate_hz=100, phys_hz=1000, diverge_m=20.0):
    """Closed loop: returns (pos errors (N,3), ok, states (N,13))."""
    J = np.diag(veh.inertia_diag_kg_m2).astype(float)
    Jinv = np.linalg.inv(J)
    x = np.array(x0, dtype=float)
    act = np.array([veh.hover_thrust_n, 0.0, 0.0, 0.0])
    n = phys_hz // rate_hz
    dt, h = 1.0 / rate_hz, 1.0 / phys_hz
    ext = np.asarray(ext_acc_ned, dtype=float)
    tmax, taumax = veh.max_total_thrust_n, np.asarray(veh.max_torque_nm, dtype=float)
    errs, xs = [], []
    ctrl.reset(_state(x, 0), sample(0.0))
    for k in range(round(duration_s * rate_hz)):
        t = k * dt
        ref = sample(t)
        errs.append(x[0:3] - ref.pos_ned_m)
        xs.append(x.copy())
        if not np.all(np.isfinite(x)) or np.linalg.norm(errs[-1]) > diverge_m:
            return np.array(errs), False, np.array(xs)
        cmd = ctrl.step(_state(x, round(t * 1e6)), ref, dt)
        if not cmd.is_finite():
            return np.array(errs), False, np.array(xs)
        u = np.empty(4)
        u[0] = min(max(float(cmd.thrust_n), 0.0), tmax)
        u[1:] = np.clip(np.asarray(cmd.torque_frd_nm, dtype=float), -taumax, taumax)
        x = _advance(x, act, u, tau_s, veh.mass_kg, J, Jinv, ext, h, n)
    return np.array(errs), True, np.array(xs)


def _state(x, t_us):
    return VehicleState(t_us, x[0:3].copy(), x[3:6].copy(), x[6:10].copy(), x[10:13].copy())


def _x0(pos=(0.0, 0.0, -1.0), roll=0.0, pitch=0.0, yaw=0.0):
    x = np.zeros(13)
    x[0:3] = pos
    x[6:10] = euler_to_quat(roll, pitch, yaw)
    return x


def rmse(e):
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


HOVER_X0 = _x0((0.3, 0.0, -1.0), 0.05, -0.03, 0.3)


def _hold(t):
    return Reference.hold([0.0, 0.0, -1.0], round(t * 1e6), 0.0)


# ----------------------------------------------------------------------------------------- model / LQR
def test_model_fixes_paper_typo_and_is_controllable():
    A, B = hover_linear_model(1.25, VEH.inertia_diag_kg_m2)
    assert A[1, 8] == pytest.approx(G)  # xdd = g theta
    assert A[3, 6] == pytest.approx(-G)  # ydd = -g phi
    assert A[1, 7] == 0.0 and A[3, 7] == 0.0  # not "mg" in the rate columns as printed
    assert B[5, 0] == pytest.approx(1 / 1.25)
    ctrb = np.hstack([np.linalg.matrix_power(A, i) @ B for i in range(12)])
    assert np.linalg.matrix_rank(ctrb) == 12


@pytest.mark.parametrize("weights", ["paper", "retuned"])
@pytest.mark.parametrize("cls", [Lqr, Lqi])
def test_lq_gain_matches_python_control_and_care(cls, weights):
    control = pytest.importorskip("control")
    c = cls(VEH, weights=weights)
    K_ref, P_ref, E_ref = control.lqr(c.A_design, c.B_design, c.Q, c.R)
    np.testing.assert_allclose(c.K, np.asarray(K_ref), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(c.P, np.asarray(P_ref), rtol=1e-6, atol=1e-8 * np.abs(c.P).max())
    np.testing.assert_allclose(np.sort_complex(c.closed_loop_eigenvalues()), np.sort_complex(np.asarray(E_ref)),
                               rtol=1e-6)
    assert care_residual(c.A_design, c.B_design, c.Q, c.R, c.P) < 1e-8
    # the Riccati solution is symmetric positive semi-definite, the closed loop is stable
    np.testing.assert_allclose(c.P, c.P.T, atol=1e-8 * np.abs(c.P).max())
    assert np.min(np.linalg.eigvalsh(0.5 * (c.P + c.P.T))) > -1e-9
    assert np.max(c.closed_loop_eigenvalues().real) < 0.0
    assert c.K.shape == ((4, 15) if cls is Lqi else (4, 12))


def test_paper_weights_are_the_papers():
    assert len(PAPER_LQR_Q_DIAG) == 12 and len(PAPER_LQI_Q_DIAG) == 15
    c = Lqr(VEH, weights="paper")
    np.testing.assert_allclose(np.diag(c.Q), PAPER_LQR_Q_DIAG)
    np.testing.assert_allclose(np.diag(c.R), PAPER_LQR_R_DIAG)  # identity scaling on the paper vehicle
    c = Lqi(VEH, weights="paper")
    np.testing.assert_allclose(np.diag(c.R), PAPER_LQI_R_DIAG)
    # retuned: same Q, slower torque channels -> fastest closed-loop pole well below the 100 Hz Nyquist
    assert np.max(np.abs(Lqr(VEH).closed_loop_eigenvalues())) < 30.0
    assert np.max(np.abs(Lqr(VEH, weights="paper").closed_loop_eigenvalues())) > 300.0


def test_weights_scale_to_vehicle_keep_the_closed_loop():
    """With scale_to_vehicle, a 30 g vehicle gets the same closed-loop poles as the paper's 1.25 kg one."""
    small = NominalVehicle(0.03, (1.66e-5, 1.67e-5, 2.93e-5), 0.64, (0.0104, 0.0104, 0.0019))
    for cls in (Lqr, Lqi):
        e_ref = np.sort_complex(cls(VEH).closed_loop_eigenvalues())
        e_small = np.sort_complex(cls(small).closed_loop_eigenvalues())
        np.testing.assert_allclose(e_small, e_ref, rtol=1e-6, atol=1e-6)


def test_lqi_integral_rejects_constant_disturbance_linear_model():
    """Constant unmeasured accelerations on x, y, z: LQI steady-state position error is zero, LQR's not."""
    A, B = hover_linear_model(VEH.mass_kg, VEH.inertia_diag_kg_m2)
    d = np.zeros(12)
    d[1], d[3], d[5] = 0.8, -0.5, 0.3  # m/s^2 on xdd, ydd, zdd
    lqi = Lqi(VEH)
    Ab, Bb = augment_integral(A, B)
    Acl = Ab - Bb @ lqi.K
    x_ss = np.linalg.solve(Acl, -np.concatenate([d, np.zeros(3)]))
    np.testing.assert_allclose(x_ss[[0, 2, 4]], 0.0, atol=1e-9)
    lqr = Lqr(VEH)
    x_ss_lqr = np.linalg.solve(A - B @ lqr.K, -d)
    assert np.max(np.abs(x_ss_lqr[[0, 2, 4]])) > 1e-3
    # and a transient simulation of the linear closed loop converges to it
    Phi = scipy.linalg.expm(Acl * 60.0)
    x60 = Phi @ np.zeros(15) + (Phi - np.eye(15)) @ x_ss
    assert np.max(np.abs(x60[[0, 2, 4]])) < 0.02


# ----------------------------------------------------------------------------------------- directions
THRUST_TORQUE = ["pid", "lqr", "lqi"]


@pytest.mark.parametrize("name", THRUST_TORQUE)
def test_reference_north_pitches_nose_down(name):
    c = make_controller(name, VEH)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    ref = Reference.hold([1.0, 0.0, -1.0])
    c.reset(st, ref)
    cmd = c.step(st, ref, 0.01)
    assert cmd.torque_frd_nm[1] < 0.0  # FRD pitch torque negative = nose down = thrust tilts north
    assert abs(cmd.torque_frd_nm[0]) < 1e-9 and abs(cmd.torque_frd_nm[2]) < 1e-9


@pytest.mark.parametrize("name", THRUST_TORQUE)
def test_reference_north_when_facing_east_rolls_left(name):
    c = make_controller(name, VEH)
    st = VehicleState.hover_at([0.0, 0.0, -1.0], yaw_rad=math.pi / 2)
    ref = Reference.hold([1.0, 0.0, -1.0], yaw_rad=math.pi / 2)
    c.reset(st, ref)
    cmd = c.step(st, ref, 0.01)
    assert cmd.torque_frd_nm[0] < 0.0  # north is on the left: roll left (negative FRD roll)
    assert abs(cmd.torque_frd_nm[1]) < 1e-6 * max(1.0, abs(cmd.torque_frd_nm[0])) + 1e-9


@pytest.mark.parametrize("name", THRUST_TORQUE)
@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_thrust_vector_tilts_towards_the_reference_in_closed_loop(name, yaw):
    """Fly 0.3 s towards a reference 1 m north-east: the body thrust axis (-z FRD) leans that way."""
    c = make_controller(name, VEH)
    target = np.array([1.0, 1.0, -1.0]) / 1.0
    e, ok, xs = fly(c, lambda t: Reference.hold(target, round(t * 1e6), yaw), 0.3, _x0(yaw=yaw))
    assert ok
    thrust_dir_ned = R_frd2ned(xs[-1, 6:10]) @ np.array([0.0, 0.0, -1.0])
    assert thrust_dir_ned[0] > 0.02 and thrust_dir_ned[1] > 0.02
    assert np.linalg.norm(e[-1]) < np.linalg.norm(e[0])


@pytest.mark.parametrize("name", THRUST_TORQUE)
def test_reference_above_gives_thrust_above_hover(name):
    c = make_controller(name, VEH)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    for dz, sign in ((-0.5, 1.0), (0.5, -1.0)):  # above: more negative z
        c.reset(st, Reference.hold([0.0, 0.0, -1.0 + dz]))
        cmd = c.step(st, Reference.hold([0.0, 0.0, -1.0 + dz]), 0.01)
        assert sign * (cmd.thrust_n - VEH.hover_thrust_n) > 0.1


@pytest.mark.parametrize("name", THRUST_TORQUE)
def test_yaw_error_sign(name):
    """Reference yaw clockwise of the vehicle (positive NED yaw) -> positive FRD yaw torque."""
    c = make_controller(name, VEH)
    st = VehicleState.hover_at([0.0, 0.0, -1.0], yaw_rad=0.0)
    for yaw_ref, sign in ((0.3, 1.0), (-0.3, -1.0), (math.pi - 0.1, 1.0)):
        ref = Reference.hold([0.0, 0.0, -1.0], yaw_rad=yaw_ref)
        c.reset(st, ref)
        cmd = c.step(st, ref, 0.01)
        assert sign * cmd.torque_frd_nm[2] > 0.0
    # across the +-pi wrap: vehicle at 3.0 rad, reference at -3.0 rad is 0.28 rad clockwise
    st = VehicleState.hover_at([0.0, 0.0, -1.0], yaw_rad=3.0)
    ref = Reference.hold([0.0, 0.0, -1.0], yaw_rad=-3.0)
    c.reset(st, ref)
    assert c.step(st, ref, 0.01).torque_frd_nm[2] > 0.0


def test_px4_baseline_passes_reference_through():
    c = make_controller("px4", VEH)
    ref = Reference(5, np.array([1.0, 2.0, -3.0]), np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.5, 0.0]), 0.7,
                    0.1)
    cmd = c.step(VehicleState.hover_at([0.0, 0.0, -1.0]), ref, 0.01)
    np.testing.assert_array_equal(cmd.pos_ned_m, ref.pos_ned_m)
    np.testing.assert_array_equal(cmd.vel_ned_m_s, ref.vel_ned_m_s)
    np.testing.assert_array_equal(cmd.acc_ned_m_s2, ref.acc_ned_m_s2)
    assert cmd.yaw_rad == 0.7 and cmd.yaw_rate_rad_s == 0.1


@pytest.mark.parametrize("name", THRUST_TORQUE)
def test_saturation_respected(name):
    c = make_controller(name, VEH)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    for target in ([100.0, -80.0, -60.0], [-50.0, 40.0, 30.0]):
        ref = Reference.hold(target, yaw_rad=2.0)
        c.reset(st, ref)
        for _ in range(5):
            cmd = c.step(st, ref, 0.01)
            assert 0.0 <= cmd.thrust_n <= VEH.max_total_thrust_n + 1e-12
            assert np.all(np.abs(cmd.torque_frd_nm) <= np.asarray(VEH.max_torque_nm) + 1e-12)
        it = c.internals()
        assert it["sat_thrust"] or any(it["sat_torque"]) or it.get("sat_tilt", False)


def test_saturation_limits_come_from_the_profile():
    veh = NominalVehicle(1.25, VEH.inertia_diag_kg_m2, 18.0, (0.5, 0.6, 0.1))
    for name in THRUST_TORQUE:
        c = make_controller(name, veh)
        st = VehicleState.hover_at([0.0, 0.0, -1.0])
        ref = Reference.hold([30.0, 30.0, -30.0], yaw_rad=2.0)
        c.reset(st, ref)
        cmd = c.step(st, ref, 0.01)
        assert cmd.thrust_n <= 18.0 + 1e-12
        assert np.all(np.abs(cmd.torque_frd_nm) <= np.array([0.5, 0.6, 0.1]) + 1e-12)


# ----------------------------------------------------------------------------------------- closed loop
@pytest.mark.parametrize("tau_s", [0.0, 0.05])
@pytest.mark.parametrize("name,bound_m", [("pid", 0.01), ("lqr", 0.01), ("lqi", 0.02)])
def test_hover_closed_loop(name, bound_m, tau_s):
    e, ok, _ = fly(make_controller(name, VEH), _hold, 10.0, HOVER_X0, tau_s=tau_s)
    assert ok
    r = rmse(e[200:])
    print(f"{name} hover tau={tau_s}: rmse_3d {r:.4f} m, final {np.linalg.norm(e[-1]):.4f} m")
    assert r < bound_m
    assert np.linalg.norm(e[-1]) < 0.02


@pytest.mark.parametrize("tau_s", [0.0, 0.05])
@pytest.mark.parametrize("name,bound_m", [("pid", 0.02), ("lqr", 0.1), ("lqi", 0.05)])
def test_spiral_closed_loop(name, bound_m, tau_s):
    traj = make_trajectory("spiral", [0.0, 0.0, -1.0])
    e, ok, _ = fly(make_controller(name, VEH), traj.sample, traj.duration_s, _x0(), tau_s=tau_s)
    assert ok
    r = rmse(e)
    print(f"{name} spiral tau={tau_s}: rmse_3d {r:.4f} m, max {np.max(np.linalg.norm(e, axis=1)):.4f} m")
    assert r < bound_m


def test_lqr_acc_feedforward_improves_spiral():
    traj = make_trajectory("spiral", [0.0, 0.0, -1.0])
    e0, ok0, _ = fly(Lqr(VEH, acc_ff=False), traj.sample, traj.duration_s, _x0())
    e1, ok1, _ = fly(Lqr(VEH), traj.sample, traj.duration_s, _x0())  # acc_ff is the default
    assert ok0 and ok1
    print(f"lqr spiral rmse: {rmse(e0):.4f} m, with acc_ff {rmse(e1):.4f} m")
    assert rmse(e1) < 0.5 * rmse(e0)


def _min_damping_behind_lag(ctrl, tau_s=0.05, dt_s=0.01):
    """Smallest damping ratio (and its |s|, rad/s) of the 100 Hz ZOH closed loop of the design model with a
    first-order lag tau_s on all four inputs (the profiles' rotor lag), ignoring the near-integrator poles."""
    A, B, K = ctrl.A_design, ctrl.B_design, ctrl.K
    n = A.shape[0]
    Aa = np.zeros((n + 4, n + 4))
    Aa[:n, :n], Aa[:n, n:], Aa[n:, n:] = A, B, -np.eye(4) / tau_s
    Ba = np.zeros((n + 4, 4))
    Ba[n:, :] = np.eye(4) / tau_s
    M = scipy.linalg.expm(np.block([[Aa, Ba], [np.zeros((4, n + 8))]]) * dt_s)
    Ad, Bd = M[: n + 4, : n + 4], M[: n + 4, n + 4 :]
    z = np.linalg.eigvals(Ad - Bd @ np.hstack([K, np.zeros((4, 4))])).astype(complex)
    s = np.log(z) / dt_s
    fast = np.abs(s) > 1.0
    zeta = np.where(fast, -s.real / np.abs(s), np.inf)
    j = int(np.argmin(zeta))
    return float(zeta[j]), float(abs(s[j])), float(np.max(np.abs(z)))


@pytest.mark.parametrize("cls", [Lqr, Lqi])
def test_retuned_lq_is_damped_behind_the_motor_lag(cls):
    """The real stack's failure: the first retune (torque R x 1000) left a roll/pitch mode with damping
    0.011 (LQR) / 0.056 (LQI) behind the 50 ms rotor lag, which the vehicle's estimate noise excited into
    divergence.  The retuned weights keep every mode damped >= 0.3 with the lag and the 100 Hz hold."""
    zeta, w, zmax = _min_damping_behind_lag(cls(VEH))
    print(f"{cls.name}: min damping {zeta:.3f} at {w:.1f} rad/s behind a 50 ms lag")
    assert zeta > 0.3 and zmax <= 1.0 + 1e-9
    r0 = PAPER_LQR_R_DIAG if cls is Lqr else PAPER_LQI_R_DIAG
    first_retune = (r0[0], *(r * 1000.0 for r in r0[1:]))
    assert _min_damping_behind_lag(cls(VEH, r_diag=first_retune))[0] < 0.06


def test_paper_pid_gains_diverge_retuned_fly_the_rose():
    """The paper's PID diverges (the paper: on the rose; here already at hover); the retuned one flies."""
    e, ok, _ = fly(make_controller("pid", VEH, gains="paper"), _hold, 10.0, HOVER_X0)
    assert not ok
    traj = make_trajectory("rose", [0.0, 0.0, -1.0])
    e, ok, _ = fly(make_controller("pid", VEH, gains="paper"), traj.sample, traj.duration_s, _x0())
    assert not ok
    e, ok, _ = fly(make_controller("pid", VEH), traj.sample, traj.duration_s, _x0(), tau_s=0.05)
    assert ok
    print(f"pid (retuned) rose tau=0.05: rmse_3d {rmse(e):.4f} m")
    assert rmse(e) < 0.05


@pytest.mark.parametrize("name", ["lqr", "lqi"])
def test_paper_lq_weights_fly_ideal_actuators_only(name):
    """Why the weights are retuned: the paper's fly with ideal actuators but not behind a 50 ms lag."""
    e, ok, _ = fly(make_controller(name, VEH, weights="paper"), _hold, 10.0, HOVER_X0)
    assert ok and rmse(e[200:]) < 0.05
    e, ok, _ = fly(make_controller(name, VEH, weights="paper"), _hold, 10.0, HOVER_X0, tau_s=0.05)
    assert not ok


def test_lqi_rejects_constant_wind_nonlinear():
    """A constant 0.5 m/s^2 push north-east (about 0.6 N on 1.25 kg) and 0.3 m/s^2 down: LQI returns to
    the hover point, LQR keeps an offset."""
    ext = (0.5, 0.5, 0.3)
    e_lqi, ok1, _ = fly(make_controller("lqi", VEH), _hold, 40.0, _x0(), ext_acc_ned=ext, tau_s=0.05)
    e_lqr, ok2, _ = fly(make_controller("lqr", VEH), _hold, 40.0, _x0(), ext_acc_ned=ext, tau_s=0.05)
    assert ok1 and ok2
    hor_lqi = np.linalg.norm(e_lqi[-100:, :2], axis=1).mean()
    hor_lqr = np.linalg.norm(e_lqr[-100:, :2], axis=1).mean()
    print(f"wind: final horizontal offset lqi {hor_lqi:.4f} m, lqr {hor_lqr:.4f} m")
    assert hor_lqi < 0.01
    assert hor_lqr > 3.0 * hor_lqi


def test_crazyflie_profile_flies_with_scaled_gains():
    """The same (scaled) controllers fly the 30 g Crazyflie profile behind its motor lag."""
    load_profile = pytest.importorskip("firmware_profiles").load_profile
    p = load_profile("crazyflie21")
    veh = NominalVehicle.from_profile(p)
    tau = p.plant.motor.time_constant_s
    traj = make_trajectory("circle", [0.0, 0.0, -1.0])
    for name, bound in (("pid", 0.02), ("lqr", 0.05), ("lqi", 0.03)):
        e, ok, _ = fly(make_controller(name, p), traj.sample, traj.duration_s, _x0(), veh, tau_s=tau)
        assert ok, name
        print(f"crazyflie21 {name} circle: rmse_3d {rmse(e):.4f} m")
        assert rmse(e) < bound, name


def test_internals_and_config_json_after_flight():
    traj = make_trajectory("spiral", [0.0, 0.0, -1.0])
    for name in THRUST_TORQUE:
        c = make_controller(name, VEH)
        fly(c, traj.sample, 2.0, _x0())
        json.dumps(c.internals())
        json.dumps(c.config())


@pytest.mark.parametrize("profile_name", ["quad_1p25kg", "crazyflie21"])
def test_flies_simplant_physics(profile_name):
    """The retuned controllers on simplant's own plant (PlantSim: rotor-speed lag, command curve, PX4-like
    allocation with desaturation), 100 Hz, spiral: same RMSE as the test plant above."""
    from firmware_profiles import load_profile
    from firmware_profiles.allocation import mix_normalized
    from simplant.physics import rigid_body as rb
    from simplant.physics.plant import PlantSim

    p = load_profile(profile_name)
    traj = make_trajectory("spiral", [0.0, 0.0, -1.0])
    for name, bound in (("pid", 0.02), ("lqi", 0.05)):
        sim = PlantSim(p, seed=0)
        u = sim.hover_command()
        sim.set_state(pos_ned_m=[0.0, 0.0, -1.0],
                      rotor_speed_rad_s=[rb.rotor_speed_for_command(u, sim.params)] * sim.n_rotors)
        sim.set_motor_commands([u] * sim.n_rotors)
        c = make_controller(name, p)
        n = round(0.01 / sim.dt_s)
        errs = []
        for k in range(round(traj.duration_s * 100)):
            ref = traj.sample(k * 0.01)
            st = VehicleState(sim.t_us, sim.pos_ned_m.copy(), sim.vel_ned_m_s.copy(), sim.q_frd2ned.copy(),
                              sim.rates_frd_rad_s.copy())
            if k == 0:
                c.reset(st, ref)
            errs.append(st.pos_ned_m - ref.pos_ned_m)
            cmd = c.step(st, ref, 0.01)
            sim.set_motor_commands(mix_normalized(p, cmd.thrust_n, cmd.torque_frd_nm))
            sim.step(n)
        r = rmse(np.array(errs))
        print(f"simplant {profile_name} {name} spiral: rmse_3d {r:.4f} m")
        assert r < bound, name


@pytest.mark.parametrize("name", THRUST_TORQUE)
def test_yaw_rate_feedforward_sign(name):
    """A clockwise (positive NED) yaw-rate reference at zero yaw error gives a positive FRD yaw torque."""
    c = make_controller(name, VEH)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    ref = Reference(0, np.array([0.0, 0.0, -1.0]), np.zeros(3), np.zeros(3), 0.0, 0.5)
    c.reset(st, ref)
    assert c.step(st, ref, 0.01).torque_frd_nm[2] > 0.0


@pytest.mark.parametrize("name,bound_m", [("pid", 0.1), ("lqr", 0.5), ("lqi", 0.35)])
def test_cbf_helix_with_changing_yaw(name, bound_m):
    """The CBF paper's helix (2 m/s, psi = sin(cos 0.5t)): heading-frame errors keep tracking while the
    yaw swings by 1.7 rad; measured rmse_3d pid 0.049, lqr 0.24, lqi 0.17 m; yaw error < 0.08 rad."""
    traj = make_trajectory("cbf_helix", [0.0, 0.0, -1.0])
    e, ok, xs = fly(make_controller(name, VEH), traj.sample, traj.duration_s, _x0(), tau_s=0.05)
    assert ok
    assert rmse(e) < bound_m
    from firmware_profiles.frames import yaw_from_quat

    yaw_err = [abs(math.remainder(yaw_from_quat(x[6:10]) - traj.sample(k * 0.01).yaw_rad, 2 * math.pi))
               for k, x in enumerate(xs)]
    assert max(yaw_err) < 0.15
