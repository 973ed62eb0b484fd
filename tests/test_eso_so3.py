"""eso_so3: the ESO aerial-manipulator paper's controller (eq. 15-45): its ESO converges to a known constant
force in a rigid-body model, its SO(3) error quaternion is right, and it flies hover and a step on
manipulator_base over the memory link (Table III noises from the profile), NED signs."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import dcm_to_quat, euler_to_quat, quat_to_dcm
from flightsvc.analysis import load
from flightsvc.api import fly_once
from flightsvc.control.base import Reference, VehicleState
from flightsvc.control.eso_so3 import PAPER_GAINS, EsoSo3, desired_rotation, error_quaternion, hat

G = 9.80665


def _fly_model(ctrl: EsoSo3, ref: Reference, force_ned_n: np.ndarray, seconds: float, lag_s: float = 0.0,
               mass_kg: float = 4.6) -> tuple[np.ndarray, list[np.ndarray]]:
    """The base as a rigid body (eq. 6 without the arm), 500 Hz Euler, the controller at 100 Hz; a constant
    external force.  Returns the final position and the ESO's D^_v over time."""
    J = np.diag(ctrl.vehicle.inertia_diag_kg_m2)
    p, v, R, w = np.array([0.0, 0.0, -1.0]), np.zeros(3), np.eye(3), np.zeros(3)
    f_act, tau_act = mass_kg * G, np.zeros(3)
    dv = []
    for k in range(int(seconds * 100)):
        cmd = ctrl.step(VehicleState(k * 10_000, p.copy(), v.copy(), dcm_to_quat(R), w.copy()), ref, 0.01)
        for _ in range(5):
            h = 2e-3
            if lag_s > 0.0:
                f_act += (cmd.thrust_n - f_act) * h / lag_s
                tau_act = tau_act + (cmd.torque_frd_nm - tau_act) * h / lag_s
            else:
                f_act, tau_act = cmd.thrust_n, cmd.torque_frd_nm
            a = np.array([0.0, 0.0, G]) - f_act * R[:, 2] / mass_kg + force_ned_n / mass_kg
            p, v = p + v * h, v + a * h
            R = R @ (np.eye(3) + hat(w * h))
            w = w + np.linalg.solve(J, tau_act - np.cross(w, J @ w)) * h
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
        dv.append(np.array(ctrl.internals()["delta_v_hat_ned_m_s2"]))
    return p, dv


def test_position_eso_converges_to_a_known_constant_force() -> None:
    prof = load_profile("manipulator_base")
    F = np.array([1.0, -0.5, 0.3])  # N, NED
    ctrl = EsoSo3(prof)
    ref = Reference.hold([0.1, 0.0, -1.2])
    p, dv = _fly_model(ctrl, ref, F, 6.0, lag_s=prof.plant.motor.time_constant_s)
    # D_v = F / m (eq. 12: v' = u_v + D_v), within 2 % after the transient
    assert np.allclose(dv[-1], F / 4.6, rtol=0.0, atol=0.02 * np.linalg.norm(F / 4.6)), dv[-1]
    # and the base holds its reference against it (integral + ESO): 1 cm
    assert np.linalg.norm(p - ref.pos_ned_m) < 0.01, p


def test_paper_gains_and_the_error_quaternion() -> None:
    c = EsoSo3(load_profile("manipulator_base"), **{k: PAPER_GAINS[k] for k in ("k_omega", "k_q")})
    assert (c.Lambda_p[0, 0], c.K_v[0, 0], c.Lambda_q[0, 0], c.K_omega[0, 0], c.k_q) == (1.5, 2.0, 3.0, 3.4, 8.0)
    d = EsoSo3(load_profile("manipulator_base"))  # the defaults: K_omega, k_q halved (the module says why)
    assert (d.Lambda_p[0, 0], d.K_v[0, 0], d.Lambda_q[0, 0], d.K_omega[0, 0], d.k_q) == (1.5, 2.0, 3.0, 1.7, 4.0)
    # hover force in NED points down (body +z): R_d = I at yaw 0 (eq. 34); yaw 90 deg turns b1 east
    assert np.allclose(desired_rotation(np.array([0.0, 0.0, 45.0]), 0.0), np.eye(3))
    assert np.allclose(desired_rotation(np.array([0.0, 0.0, 45.0]), math.pi / 2)[:, 0], [0.0, 1.0, 0.0])
    # eq. (36): a 0.2 rad roll error gives beta0 = cos 0.1, beta_v = [sin 0.1, 0, 0]
    R_t = quat_to_dcm(euler_to_quat(0.2, 0.0, 0.0))
    b0, bv = error_quaternion(R_t)
    assert math.isclose(b0, math.cos(0.1)) and np.allclose(bv, [math.sin(0.1), 0.0, 0.0])


def test_bad_parameters_are_clear_errors() -> None:
    prof = load_profile("manipulator_base")
    with pytest.raises(ValueError, match="lambda_p"):
        EsoSo3(prof, lambda_p=-1.0)
    with pytest.raises(ValueError, match="unknown"):
        EsoSo3(prof, gain=3.0)


def _errors(log: Path, after_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    fl = load(str(log))
    tr, ref = fl.truth, fl.reference
    t0 = fl.events_of("trajectory_start")[0].t_us
    m = (tr.t_us >= t0 + after_s * 1e6) & (tr.t_us <= ref.t_us[-1])
    p = tr["pos_ned_m"][m]
    rp = np.column_stack([np.interp(tr.t_us[m], ref.t_us, ref["pos_ned_m"][:, i]) for i in range(3)])
    return p, rp, np.linalg.norm(p - rp, axis=1)


@pytest.mark.sitl
def test_hover_and_a_step_on_manipulator_base(tmp_path: Path) -> None:
    """Released in hover at 1 m (Table III noises on every sensor), then a 0.3 m north / 0.2 m up step:
    the base goes north (+x) and up (-z, NED), and holds the new point within 3 cm (truth)."""
    log = tmp_path / "eso_step.mcap"
    res = asyncio.run(fly_once(profile="manipulator_base", controller="eso_so3", link="memory", log=log,
                               trajectory="hover:origin_ned_m=0.3/0/-1.2,time_s=7", initial_state="pos_ned_m=0/0/-1",
                               land=False))
    assert res.completed, res
    p, rp, e = _errors(log, 4.5)
    assert np.allclose(rp[-1], (0.3, 0.0, -1.2))
    assert p[:, 0].mean() > 0.25 and p[:, 2].mean() < -1.15, p.mean(axis=0)
    assert e.mean() < 0.03, e.mean()


@pytest.mark.parametrize("opts", [{"arm_feedforward": True}, {"tau_s_form": "paper", "omega_d_dot": True},
                                  {"known_terms": False}])
def test_compiled_step_equals_the_readable_law(opts: dict) -> None:
    """impl="compiled" (flightsvc/control/_kernels/eso_so3.py) gives the readable step's thrust, torques and
    internals to 1e-9 over 150 noisy steps with a moving arm state (known terms, both tau_s forms)."""
    prof = load_profile("manipulator_base")
    ref_c, cmp_c = (EsoSo3(prof, payload_kg=1.2, impl=i, **opts) for i in ("reference", "compiled"))
    rng = np.random.default_rng(5)
    for k in range(150):
        t = 0.01 * k
        pc = np.array([0.01 * math.sin(4 * t), 0.002, 0.087])
        MM = np.diag([0.05, 0.05, 0.01]) + 0.003 * math.sin(4 * t)
        s = VehicleState(k * 10_000, np.array([0.0, 0.0, -1.0]) + 0.02 * rng.standard_normal(3),
                         0.05 * rng.standard_normal(3), euler_to_quat(*(0.05 * rng.standard_normal(3))),
                         0.1 * rng.standard_normal(3))
        r = Reference(k * 10_000, np.array([0.1 * math.sin(t), 0.0, -1.0]), np.array([0.1 * math.cos(t), 0, 0]),
                      np.array([-0.1 * math.sin(t), 0, 0]), 0.3, 0.0)
        outs = []
        for c in (ref_c, cmp_c):
            c.set_arm_state(pc, MM)
            c.set_arm_feedforward([0.3 * math.sin(4 * t), 0.0, 0.1], [0.0, 0.5 * math.cos(4 * t), 0.0])
            outs.append((c.step(s, r, 0.01), c.internals()))
        (a, ia), (b, ib) = outs
        assert b.thrust_n == pytest.approx(a.thrust_n, rel=1e-9)
        np.testing.assert_allclose(b.torque_frd_nm, a.torque_frd_nm, rtol=1e-9, atol=1e-9)
        for key in ("delta_v_hat_ned_m_s2", "delta_omega_hat_frd_rad_s2", "beta_v", "tau_s_frd_nm", "a_f_ned_m_s2",
                    "omega_d_frd_rad_s", "r_omega_frd_rad_s", "sat_torque"):
            np.testing.assert_allclose(ib[key], ia[key], rtol=1e-9, atol=1e-9, err_msg=key)
    bad = VehicleState(0, np.array([math.nan, 0.0, 0.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    assert math.isnan(cmp_c.step(bad, r, 0.01).thrust_n) and cmp_c.internals()["invalid_input"]
