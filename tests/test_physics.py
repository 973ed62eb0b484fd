"""simplant rigid-body physics: each test checks a physical law or a sign convention."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware_profiles import list_profiles, load_profile
from firmware_profiles.allocation import allocate
from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned, quat_to_euler, yaw_from_quat
from firmware_profiles.schema import Drag, Profile
from simplant.physics import rigid_body as rb
from simplant.physics.disturbances import Uncertainty
from simplant.physics.plant import PlantSim

G = GRAVITY_M_S2
_AVAILABLE = set(list_profiles())
HOVER_PROFILES = sorted(_AVAILABLE)


def cf() -> Profile:
    return load_profile("crazyflie21")


def with_drag(p: Profile, lin=(0.0, 0.0, 0.0), quad=(0.0, 0.0, 0.0), ang=(0.0, 0.0, 0.0)) -> Profile:
    plant = dataclasses.replace(p.plant, drag=Drag(lin, quad, ang))
    return dataclasses.replace(p, plant=plant)


def with_inertia(p: Profile, J) -> Profile:
    J = tuple(tuple(float(v) for v in row) for row in np.asarray(J))
    return dataclasses.replace(p, vehicle=dataclasses.replace(p.vehicle, inertia_kg_m2=J))


def exact_commands(sim: PlantSim, thrusts_n: np.ndarray) -> np.ndarray:
    return np.array([rb.command_for_thrust(float(f), sim.params) for f in thrusts_n])


def airborne_at(sim: PlantSim, u: np.ndarray, z_m: float = -10.0) -> None:
    """Put the vehicle in the air with the motors already at the steady speed of ``u``."""
    w = [rb.rotor_speed_for_command(float(ui), sim.params) for ui in u]
    sim.set_state(pos_ned_m=[0.0, 0.0, z_m], rotor_speed_rad_s=w)
    sim.set_motor_commands(u)


# ------------------------------------------------------------------------------------------------- layout
def test_state_layout_and_initial_state_on_ground():
    p = cf()
    sim = PlantSim(p)
    assert rb.N_BASE == 13
    assert sim.state.shape == (13 + p.geometry.n_rotors,)
    assert sim.state[rb.STATE["q_frd2ned"]].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert sim.t_us == 0 and sim.landed
    assert np.all(sim.rotor_speed_rad_s == 0.0)
    with pytest.raises(ValueError):
        sim.state[0] = 1.0  # read-only view
    sim.step(1000)
    assert sim.t_us == 1_000_000 and isinstance(sim.t_us, int)


def test_pack_params_layout_matches_profile():
    p = cf()
    params = rb.pack_params(p)
    assert params[rb.P_MASS] == p.vehicle.mass_kg
    J = params[rb.P_J : rb.P_J + 9].reshape(3, 3)
    Jinv = params[rb.P_JINV : rb.P_JINV + 9].reshape(3, 3)
    np.testing.assert_allclose(J @ Jinv, np.eye(3), atol=1e-9)
    # the normalized curve polynomial reproduces the profile's raw curve
    for u in (0.1, 0.37, 0.8, 1.0):
        assert rb.thrust_for_command(u, params) == pytest.approx(
            float(p.plant.command.thrust_n(u)), rel=1e-12
        )
    assert rb.thrust_for_command(0.0, params) == 0.0


# ------------------------------------------------------------------------------------------------- hover
@pytest.mark.parametrize("name", HOVER_PROFILES)
def test_hover_at_allocation_command_holds_position(name):
    p = load_profile(name)
    sim = PlantSim(p)
    f = allocate(p, p.vehicle.mass_kg * G, np.zeros(3))
    u = exact_commands(sim, f)
    airborne_at(sim, u, z_m=-1.0)
    x0 = sim.state.copy()
    sim.step(10_000)  # 10 s at 1 kHz
    assert sim.t_us == 10_000_000
    assert np.max(np.abs(sim.pos_ned_m - x0[0:3])) < 1e-6
    assert np.max(np.abs(sim.vel_ned_m_s)) < 1e-6
    assert np.max(np.abs(quat_to_euler(sim.q_frd2ned))) < 1e-6
    assert not sim.landed
    # in hover the accelerometer reads -g along body z
    np.testing.assert_allclose(sim.specific_force_frd_m_s2, [0.0, 0.0, -G], atol=1e-6)


# ------------------------------------------------------------------------------------------------- free fall
def test_free_fall_matches_g_t2_over_2():
    p = with_drag(cf())
    sim = PlantSim(p)
    sim.set_state(pos_ned_m=[0.0, 0.0, -100.0])
    for t_s in (0.5, 1.0, 2.0):
        sim.step(round(t_s * 1000) - round(sim.t_s * 1000))
        assert sim.pos_ned_m[2] == pytest.approx(-100.0 + 0.5 * G * t_s**2, abs=1e-9)
        assert sim.vel_ned_m_s[2] == pytest.approx(G * t_s, abs=1e-9)
    np.testing.assert_allclose(sim.specific_force_frd_m_s2, 0.0, atol=1e-12)  # weightless


# ------------------------------------------------------------------------------------------------- yaw sign
def test_positive_yaw_torque_turns_nose_clockwise_seen_from_above():
    p = cf()
    sim = PlantSim(p)
    hover = p.vehicle.mass_kg * G
    tau_z = 2e-5  # N m
    f = allocate(p, hover, np.array([0.0, 0.0, tau_z]))
    # differential commands: CCW rotors (yaw_sign +1) speed up
    ys = np.array([r.yaw_sign for r in p.geometry.rotors])
    assert np.all((f - f.mean()) * ys > 0.0)
    u = exact_commands(sim, f)
    airborne_at(sim, u)
    sim.step(300)
    yaw = yaw_from_quat(sim.q_frd2ned)
    assert sim.rates_frd_rad_s[2] > 0.0
    assert yaw > 0.0
    nose_ned = R_frd2ned(sim.q_frd2ned) @ np.array([1.0, 0.0, 0.0])
    assert nose_ned[1] > 0.0  # nose north -> east: clockwise seen from above (z down)
    # early yaw angle follows tau_z / J_zz * t^2 / 2 (motors pre-spun, small damping)
    assert yaw == pytest.approx(0.5 * tau_z / p.vehicle.inertia[2, 2] * 0.3**2, rel=0.05)


# ------------------------------------------------------------------------------------------------- spin
def test_torque_free_spin_conserves_world_angular_momentum():
    J = np.array([[0.02, 0.001, -0.002], [0.001, 0.08, 0.003], [-0.002, 0.003, 0.07]])
    p = with_inertia(with_drag(cf()), J)
    sim = PlantSim(p)
    w0 = np.array([3.0, 0.4, -2.0])
    sim.set_state(pos_ned_m=[0.0, 0.0, -1e4], rates_frd_rad_s=w0)

    def L_world():
        return R_frd2ned(sim.q_frd2ned) @ (J @ sim.rates_frd_rad_s)

    def energy():
        w = sim.rates_frd_rad_s
        return 0.5 * w @ J @ w

    L0, E0 = L_world(), energy()
    max_dw = 0.0
    for _ in range(20):
        sim.step(250)  # 5 s in all
        np.testing.assert_allclose(L_world(), L0, rtol=0, atol=1e-7 * np.linalg.norm(L0))
        assert energy() == pytest.approx(E0, rel=1e-7)
        max_dw = max(max_dw, float(np.linalg.norm(sim.rates_frd_rad_s - w0)))
    assert max_dw > 0.1  # the body rates do change (nutation): a real gyroscopic test


# ------------------------------------------------------------------------------------------------- motor
@pytest.mark.parametrize("name", sorted(_AVAILABLE))
def test_motor_step_response_shows_time_constant(name):
    p = load_profile(name)
    sim = PlantSim(p)
    tau = p.plant.motor.time_constant_s
    sim.set_state(pos_ned_m=[0.0, 0.0, -100.0])
    u = 0.6
    w_ss = rb.rotor_speed_for_command(u, sim.params)
    sim.set_motor_commands([u] * p.geometry.n_rotors)
    n_tau = round(tau / sim.dt_s)
    assert n_tau * sim.dt_s == pytest.approx(tau)
    sim.step(n_tau)
    frac = sim.rotor_speed_rad_s / w_ss
    np.testing.assert_allclose(frac, 1.0 - math.exp(-1.0), atol=1e-6)  # 63.2 % at tau
    sim.step(9 * n_tau)
    np.testing.assert_allclose(sim.rotor_speed_rad_s / w_ss, 1.0 - math.exp(-10.0), atol=1e-6)
    # thrust = k_f w^2, steady state equals the curve's thrust
    np.testing.assert_allclose(
        sim.rotor_thrust_n,
        p.plant.motor.thrust_coefficient_n_s2 * sim.rotor_speed_rad_s**2,
        rtol=1e-12,
    )


# ------------------------------------------------------------------------------------------------- ground
def test_idle_vehicle_rests_on_ground_and_never_sinks():
    p = cf()
    sim = PlantSim(p)
    for _ in range(200):
        sim.step(10)
        assert sim.pos_ned_m[2] == 0.0
        assert sim.landed
    np.testing.assert_allclose(sim.vel_ned_m_s, 0.0)
    np.testing.assert_allclose(sim.specific_force_frd_m_s2, [0.0, 0.0, -G], atol=1e-12)
    # below-weight thrust: still resting
    n = p.geometry.n_rotors
    u_low = rb.command_for_thrust(0.9 * p.vehicle.mass_kg * G / n, sim.params)
    sim.set_motor_commands([u_low] * n)
    sim.step(500)
    assert sim.landed and sim.pos_ned_m[2] == 0.0


def test_drop_lands_without_sinking_and_tilt_is_levelled():
    p = cf()
    sim = PlantSim(p)
    sim.set_state(pos_ned_m=[0.0, 0.0, -1.0], q_frd2ned=[math.cos(0.1), math.sin(0.1), 0.0, 0.0])
    zmax = -1.0
    for _ in range(100):
        sim.step(10)
        zmax = max(zmax, float(sim.pos_ned_m[2]))
    assert zmax == 0.0 and sim.landed
    roll, pitch, _ = quat_to_euler(sim.q_frd2ned)
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12


def test_more_than_weight_lifts_off():
    p = cf()
    sim = PlantSim(p)
    sim.set_motor_commands([1.0] * p.geometry.n_rotors)
    sim.step(300)
    assert not sim.landed
    assert sim.pos_ned_m[2] < -0.05
    assert sim.vel_ned_m_s[2] < 0.0


# ------------------------------------------------------------------------------------------------- drag
def test_terminal_velocity_linear_drag_closed_form():
    c = 0.03  # N/(m/s): time constant m/c = 1 s
    p = with_drag(cf(), lin=(c, c, c))
    sim = PlantSim(p)
    m = p.vehicle.mass_kg
    sim.set_state(pos_ned_m=[0.0, 0.0, -1e5])
    v_t = m * G / c
    for t_s in (0.5, 2.0, 10.0):
        sim.step(round(t_s * 1000) - round(sim.t_s * 1000))
        assert sim.vel_ned_m_s[2] == pytest.approx(v_t * (1.0 - math.exp(-c * t_s / m)), rel=1e-9)
    assert sim.vel_ned_m_s[2] == pytest.approx(v_t, rel=1e-3)


def test_terminal_velocity_quadratic_drag_closed_form():
    cq = 0.002  # N/(m/s)^2
    p = with_drag(cf(), quad=(cq, cq, cq))
    sim = PlantSim(p)
    m = p.vehicle.mass_kg
    sim.set_state(pos_ned_m=[0.0, 0.0, -1e5])
    v_t = math.sqrt(m * G / cq)
    for t_s in (0.5, 2.0, 10.0):
        sim.step(round(t_s * 1000) - round(sim.t_s * 1000))
        assert sim.vel_ned_m_s[2] == pytest.approx(v_t * math.tanh(G * t_s / v_t), rel=1e-9)
    assert sim.vel_ned_m_s[2] == pytest.approx(v_t, rel=1e-6)


def test_constant_wind_drifts_vehicle_to_wind_speed():
    c = 0.02
    p = with_drag(cf(), lin=(c, c, c))
    sim = PlantSim(p, disturbance="constant_wind:north_m_s=2,east_m_s=-1")
    sim.set_state(pos_ned_m=[0.0, 0.0, -1e4])
    sim.step(20_000)
    np.testing.assert_allclose(sim.vel_ned_m_s[:2], [2.0, -1.0], rtol=1e-4)


# ------------------------------------------------------------------------------------------------- uncertainty
def test_uncertainty_heavier_plant_sinks_at_nominal_hover_command():
    p = with_drag(cf())
    nominal = PlantSim(p)
    u = nominal.hover_command()
    heavy = PlantSim(p, uncertainty=Uncertainty(mass_scale=1.2))
    light = PlantSim(p, uncertainty=Uncertainty.percent(mass_pct=-20))
    assert heavy.mass_kg == pytest.approx(1.2 * p.vehicle.mass_kg)
    for sim, sign in ((nominal, 0.0), (heavy, 1.0), (light, -1.0)):
        airborne_at(sim, np.full(4, u))
        sim.step(1000)
        dz = sim.pos_ned_m[2] + 10.0
        m_true = sim.mass_kg
        expected = 0.5 * (G - p.vehicle.mass_kg * G / m_true) * 1.0**2
        assert dz == pytest.approx(expected, abs=1e-6)
        assert np.sign(round(dz, 6)) == sign


def test_uncertainty_scales_inertia_response():
    p = with_drag(cf())
    tau = np.array([1e-6, 0.0, 0.0])
    out = []
    for unc in (None, Uncertainty(inertia_scale=1.2)):
        sim = PlantSim(p, uncertainty=unc)
        sim.set_state(pos_ned_m=[0.0, 0.0, -100.0])
        sim.set_external_wrench(torque_frd_nm=tau)
        sim.step(1)
        out.append(sim.rates_frd_rad_s)
    np.testing.assert_allclose(out[1], out[0] / 1.2, rtol=1e-6)


def test_external_wrench_hook_force_accelerates_in_ned():
    p = with_drag(cf())
    sim = PlantSim(p)
    sim.set_state(pos_ned_m=[0.0, 0.0, -100.0])
    F = np.array([0.01, -0.02, 0.0])
    sim.set_external_wrench(force_ned_n=F)
    sim.step(1000)
    np.testing.assert_allclose(sim.vel_ned_m_s[:2], F[:2] / p.vehicle.mass_kg * 1.0, rtol=1e-9)


def test_bad_inputs_raise():
    p = cf()
    sim = PlantSim(p)
    with pytest.raises(ValueError):
        sim.set_motor_commands([0.5, 0.5])
    with pytest.raises(ValueError):
        sim.set_motor_commands([np.nan, 0.5, 0.5, 0.5])
    with pytest.raises(ValueError):
        sim.step(-1)
    sim.set_motor_commands([2.0, -1.0, 0.5, 0.5])
    np.testing.assert_array_equal(sim.motor_commands, [1.0, 0.0, 0.5, 0.5])


def test_kernels_callable_directly():
    """rk4_step + ground_contact + specific_force_frd: the seam the autopilot's njit loop uses."""
    p = with_drag(cf())
    params = rb.pack_params(p)
    x = rb.initial_state(4)
    x[2] = -1.0
    z3 = np.zeros(3)
    u = np.zeros(4)
    rb.rk4_step(x, u, params, z3, z3, z3, 0.001)
    assert not rb.ground_contact(x, params)
    assert x[5] == pytest.approx(G * 0.001, rel=1e-12)
    sf = np.empty(3)
    rb.specific_force_frd(x, params, z3, z3, False, sf)
    np.testing.assert_allclose(sf, 0.0, atol=1e-15)
    x2 = x.copy()
    z = np.zeros((5, 3))
    rb.advance(x2, u, params, z, z, z, 0.001, 5)
    for _ in range(5):
        rb.rk4_step(x, u, params, z3, z3, z3, 0.001)
        rb.ground_contact(x, params)
    np.testing.assert_array_equal(x, x2)


def test_batch_advance_equals_single_vehicle_runs():
    p = with_drag(cf(), quad=(0.002, 0.002, 0.004))
    unc = [None, Uncertainty(1.1), Uncertainty(0.9, 1.2)]
    P = np.array([rb.pack_params(p, u) for u in unc])
    X = np.tile(rb.initial_state(4), (3, 1))
    X[:, 2] = -5.0
    U = np.array([[0.6, 0.61, 0.6, 0.59], [0.7, 0.7, 0.7, 0.7], [0.0, 0.0, 0.0, 0.0]])
    rng = np.random.default_rng(0)
    F = rng.normal(0.0, 0.01, (3, 50, 3))
    T = rng.normal(0.0, 1e-6, (3, 50, 3))
    W = rng.normal(0.0, 1.0, (3, 50, 3))
    singles = X.copy()
    landed = np.zeros(3, dtype=np.bool_)
    rb.advance_batch(X, U, P, F, T, W, 0.001, 50, landed)
    for v in range(3):
        rb.advance(singles[v], U[v], P[v], F[v], T[v], W[v], 0.001, 50)
    np.testing.assert_array_equal(X, singles)
    assert not landed.any()


def test_external_compiled_loop_seam_matches_step():
    """A caller advancing state_buffer with the kernels (like the autopilot loop) == PlantSim.step."""
    p = cf()
    a = PlantSim(p, disturbance="paper_wind:seed=5,area_m2=0.001")
    b = PlantSim(p, disturbance="paper_wind:seed=5,area_m2=0.001")
    u = np.array([0.8, 0.81, 0.8, 0.79])
    a.set_motor_commands(u)
    b.set_motor_commands(u)
    work = np.empty(6 * len(b.state) + 6)
    for _ in range(30):
        a.step(10)
        f, t, w = inp = b.inputs(10)
        x = b.state_buffer
        landed = False
        for i in range(10):
            rb.rk4_step_ws(x, b.motor_commands, b.params, f[i], t[i], w[i], b.dt_s, work)
            landed = rb.ground_contact(x, b.params)
        b.commit_external_steps(10, landed, inp)
    np.testing.assert_array_equal(a.state, b.state)
    assert a.t_us == b.t_us == 300_000 and a.landed == b.landed
    np.testing.assert_array_equal(a.specific_force_frd_m_s2, b.specific_force_frd_m_s2)


@pytest.mark.parametrize("axis", [0, 1])
def test_positive_roll_and_pitch_torque_signs(axis):
    """+roll lowers the right side (body y points down-ish), +pitch raises the nose (FRD)."""
    p = cf()
    sim = PlantSim(p)
    tau = np.zeros(3)
    tau[axis] = 1e-5
    u = exact_commands(sim, allocate(p, p.vehicle.mass_kg * G, tau))
    airborne_at(sim, u)
    sim.step(100)
    euler = quat_to_euler(sim.q_frd2ned)
    assert euler[axis] > 0.0
    R = R_frd2ned(sim.q_frd2ned)
    if axis == 0:
        assert (R @ np.array([0.0, 1.0, 0.0]))[2] > 0.0  # right side goes down (NED z grows)
    else:
        assert (R @ np.array([1.0, 0.0, 0.0]))[2] < 0.0  # nose goes up
