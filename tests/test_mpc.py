"""``mpc`` / ``mpci`` (flightsvc/control/mpc.py): the linear MPC against the discrete LQR, its bounds, NED
directions, offset-free action, the retune's damping, solver failures, the compiled parameter kernel, the
``/prediction`` log channel, the paper's wind, and real SITL flights.

Figures behind the bounds (measured on this machine; the flights are lockstep, so deterministic):

* rose (15 s) in the paper's wind, seed 1, memory link: mpci 0.058 m, lqi 0.067 m (RMSE 3D, truth).
* test plant (tests/test_controllers.py, 50 ms lag), constant 0.5/0.5/0.3 m/s^2 push, 30 s: final horizontal
  offset mpci 0.000 m, mpc 0.58 m.
* SITL (UDP), quad_1p25kg seed 1, hover 4 s + spiral 10 s: mpc 0.020 / 0.022 m, mpci 0.016 / 0.009 m.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import orjson
import pytest
import scipy.linalg

from firmware_profiles.frames import R_frd2ned
from flightsvc.analysis import analyze
from flightsvc.api import FlightService
from flightsvc.control import make_controller
from flightsvc.control.base import Reference, VehicleState, sample_preview
from flightsvc.control.model import PAPER_VEHICLE, NominalVehicle, augment_integral, hover_linear_model
from flightsvc.control.mpc import (
    PAPER_MPC_Q_DIAG,
    PAPER_MPC_RDU_DIAG,
    PAPER_MPC_RU_DIAG,
    Mpc,
    Mpci,
    build_condensed,
    first_move_gain,
    zoh,
)
from flightsvc.telemetry.reader import read_raw
from flightsvc.trajectories import make_trajectory
from tests.test_controllers import _advance, _state, _x0

VEH = PAPER_VEHICLE
MPCS = ["mpc", "mpci"]


def fly(ctrl, traj, duration_s, x0, *, tau_s=0.05, ext_acc_ned=(0.0, 0.0, 0.0), veh=VEH):
    """tests/test_controllers.fly with the reference preview the runner gives (``traj``: a trajectory or a
    ``sample(t)`` function, which then gives no preview)."""
    J = np.diag(veh.inertia_diag_kg_m2).astype(float)
    x, act = np.array(x0, dtype=float), np.array([veh.hover_thrust_n, 0.0, 0.0, 0.0])
    sample = traj.sample if hasattr(traj, "sample") else traj
    errs, cmds = [], []
    ctrl.reset(_state(x, 0), sample(0.0))
    for k in range(round(duration_s * 100)):
        t = k * 0.01
        ref = sample(t)
        errs.append(x[0:3] - ref.pos_ned_m)
        kw = {"preview": sample_preview(traj, t, ctrl.preview)} if hasattr(traj, "sample") else {}
        cmd = ctrl.step(_state(x, round(t * 1e6)), ref, 0.01, **kw)
        cmds.append((cmd.thrust_n, *cmd.torque_frd_nm))
        u = np.array(cmds[-1])
        x = _advance(x, act, u, tau_s, veh.mass_kg, J, np.linalg.inv(J), np.asarray(ext_acc_ned, float), 0.001, 10)
        if not np.all(np.isfinite(x)) or np.linalg.norm(errs[-1]) > 20.0:
            return np.array(errs), False, np.array(cmds)
    return np.array(errs), True, np.array(cmds)


# ----------------------------------------------------------------------------------------- the law vs LQR
def _model(R_factor=(1.0, 1e5, 1e5, 1e3)):
    A, B = hover_linear_model(VEH.mass_kg, VEH.inertia_diag_kg_m2)
    Ad, Bd = zoh(A, B, 0.01)
    Q = np.diag(PAPER_MPC_Q_DIAG)
    R = np.diag(PAPER_MPC_RU_DIAG) * np.array(R_factor)
    return Ad, Bd, Q, R


def test_zoh_matches_python_control_c2d():
    control = pytest.importorskip("control")
    A, B = hover_linear_model(VEH.mass_kg, VEH.inertia_diag_kg_m2)
    Ad, Bd = zoh(A, B, 0.01)
    sysd = control.c2d(control.ss(A, B, np.eye(12), np.zeros((12, 4))), 0.01, method="zoh")
    np.testing.assert_allclose(Ad, sysd.A, atol=1e-12)
    np.testing.assert_allclose(Bd, sysd.B, atol=1e-12)


def test_unconstrained_long_horizon_is_the_discrete_lqr():
    """Nc = Np, no input-rate weight: the first move's linear map -> dlqr's K as the horizon grows (200 steps:
    6e-4 relative; 100: 8e-3), and exactly with the DARE terminal cost at the paper's Np = Nc = 12."""
    control = pytest.importorskip("control")
    Ad, Bd, Q, R = _model()
    K, P, _ = control.dlqr(Ad, Bd, Q, R)
    scale = np.max(np.abs(K))
    errs = []
    for N in (20, 100, 200):
        Km = first_move_gain(build_condensed(Ad, Bd, None, Q, R, np.zeros((4, 4)), N, N))[:, :12]
        errs.append(np.max(np.abs(Km - K)) / scale)
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-3, errs
    Km = first_move_gain(build_condensed(Ad, Bd, None, Q, R, np.zeros((4, 4)), 12, 12, P))[:, :12]
    np.testing.assert_allclose(Km, K, atol=1e-8 * scale)
    # the controller's own terminal cost is that DARE solution
    c = Mpc(VEH, rdu_diag=(0.0,) * 4, np_steps=12, nc_steps=12)
    np.testing.assert_allclose(c.first_move_gain()[:, :12], K, atol=1e-8 * scale)


def test_input_rate_weight_is_the_lqr_of_the_rate_augmented_system():
    """With R_dU the long-horizon law is the dlqr of x_a = [X; U_prev], cost X'QX + U'R_U U + dU'R_dU dU
    (cross term N = [0; -R_dU]): both the state and the U_prev columns."""
    control = pytest.importorskip("control")
    Ad, Bd, Q, R = _model()
    Rd = np.diag(PAPER_MPC_RDU_DIAG) * np.array([1.0, 1e5, 1e5, 1e3])
    Aa = np.block([[Ad, np.zeros((12, 4))], [np.zeros((4, 16))]])
    Ba = np.vstack([Bd, np.eye(4)])
    Qa = scipy.linalg.block_diag(Q, Rd)
    Na = np.vstack([np.zeros((12, 4)), -Rd])
    Ka, _, _ = control.dlqr(Aa, Ba, Qa, R + Rd, Na)
    Km = first_move_gain(build_condensed(Ad, Bd, None, Q, R, Rd, 200, 200))
    Kc = np.hstack([Km[:, :12], Km[:, -4:]])
    assert np.max(np.abs(Kc - Ka)) / np.max(np.abs(Ka)) < 1e-3


@pytest.mark.parametrize("solver", ["active_set", "osqp"])
@pytest.mark.parametrize("cls", [Mpc, Mpci])
def test_osqp_step_is_the_unconstrained_map_away_from_the_bounds(cls, solver):
    """A small offset (no bound active): the command is U_eq - K w (the active set exactly, OSQP to its
    tolerance)."""
    c = cls(VEH, eps=1e-9, max_iter=4000, solver=solver)
    st = VehicleState(0, np.array([0.05, -0.03, -1.02]), np.array([0.02, 0.01, 0.0]),
                      np.array([0.9999, 0.005, -0.004, 0.01]) / np.linalg.norm([0.9999, 0.005, -0.004, 0.01]),
                      np.array([0.01, -0.02, 0.0]))
    ref = Reference(0, np.array([0.0, 0.0, -1.0]), np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.2, 0.0]), 0.02)
    c.reset(st, ref)
    cmd = c.step(st, ref, 0.01)
    w = c.law._w
    U = c.law.U_eq - c.first_move_gain() @ w
    got = np.array([cmd.thrust_n, cmd.torque_frd_nm[0], -cmd.torque_frd_nm[1], -cmd.torque_frd_nm[2]])
    np.testing.assert_allclose(got, U, rtol=1e-6, atol=1e-7)
    assert not any(c.internals()["sat_torque"]) and not c.internals()["sat_thrust"]


# ----------------------------------------------------------------------------------------- implementations
@pytest.mark.parametrize("name", MPCS)
def test_compiled_kernel_equals_the_readable_law_and_public_osqp_api(name):
    """Random states and a spiral's preview, 60 steps: the fused compiled step (default: parameter kernel,
    active-set QP, post step in one call) gives the readable NumPy law's commands, internals and integrals
    (1e-9), and so does OSQP to a tight tolerance; the direct OSQP calls give the public API's."""
    rng = np.random.default_rng(3)
    traj = make_trajectory("spiral", [0.0, 0.0, -1.0])
    tight = {"solver": "osqp", "eps": 1e-10, "max_iter": 20000}
    ctrls = [make_controller(name, VEH), make_controller(name, VEH, impl="reference"),
             make_controller(name, VEH, **tight), make_controller(name, VEH, osqp_api="public", **tight)]
    st0 = VehicleState.hover_at([0.0, 0.0, -1.0])
    for c in ctrls:
        c.reset(st0, traj.sample(0.0))
    for k in range(60):
        t = 5.0 + 0.01 * k
        q = rng.normal(size=4) * np.array([1.0, 0.05, 0.05, 0.5]) + np.array([1.0, 0.0, 0.0, 0.0])
        st = VehicleState(k, traj.sample(t).pos_ned_m + rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.2,
                          q / np.linalg.norm(q), rng.normal(size=3) * 0.1)
        ref = traj.sample(t)
        pv = sample_preview(traj, t, ctrls[0].preview)
        out = [c.step(st, ref, 0.01, preview=pv) for c in ctrls]
        for o, tol in zip(out[1:], (1e-9, 1e-6, 1e-6), strict=True):
            assert o.thrust_n == pytest.approx(out[0].thrust_n, abs=tol)
            np.testing.assert_allclose(o.torque_frd_nm, out[0].torque_frd_nm, atol=tol)
        assert out[3].thrust_n == pytest.approx(out[2].thrust_n, abs=1e-12)  # public == direct OSQP
        i0 = ctrls[0].internals()
        for c, tol in zip(ctrls[1:], (1e-9, 1e-6, 1e-6), strict=True):
            np.testing.assert_allclose(c.internals()["predicted_pos_ned_m"], i0["predicted_pos_ned_m"], atol=tol)
            if name == "mpci":
                np.testing.assert_allclose(c.internals()["integral_enu_m_s"], i0["integral_enu_m_s"], atol=tol)
    assert i0["solver_status"] == "solved" and len(i0["predicted_pos_ned_m"]) == 13


@pytest.mark.parametrize("name", MPCS)
def test_active_set_equals_tight_osqp_with_bounds_active(name):
    """Far, moving references from random states (thrust and torques at their bounds, several bounds active):
    the compiled active-set solution of each step's QP equals OSQP's at a tight tolerance (1e-6 of the
    input range), on the tight-limit vehicle where torques saturate too."""
    veh = NominalVehicle(1.25, VEH.inertia_diag_kg_m2, 18.0, (0.5, 0.6, 0.1))
    rng = np.random.default_rng(8)
    fast = make_controller(name, veh)
    oracle = make_controller(name, veh, solver="osqp", eps=1e-11, max_iter=50000)
    active = 0
    for c in (fast, oracle):
        c.reset(VehicleState.hover_at([0.0, 0.0, -1.0]), Reference.hold([0.0, 0.0, -1.0]))
    for k in range(80):
        q = rng.normal(size=4) * np.array([1.0, 0.2, 0.2, 0.5]) + np.array([1.0, 0.0, 0.0, 0.0])
        st = VehicleState(k, rng.normal(size=3) * 2.0, rng.normal(size=3), q / np.linalg.norm(q),
                          rng.normal(size=3) * 0.5)
        ref = Reference(k, rng.normal(size=3) * 5.0, rng.normal(size=3) * 2.0, rng.normal(size=3) * 3.0,
                        float(rng.uniform(-3.0, 3.0)))
        a, b = fast.step(st, ref, 0.01), oracle.step(st, ref, 0.01)
        np.testing.assert_allclose(fast.law._z, oracle.law._z, atol=1e-6 * 18.0)
        assert a.thrust_n == pytest.approx(b.thrust_n, abs=1e-5)
        active += int(np.count_nonzero(fast.law._act))
        assert fast.internals()["solver_status"] == "solved"
    assert active >= 80  # bounds were active (on average one or more per step)


# ----------------------------------------------------------------------------------------- bounds, directions
@pytest.mark.parametrize("name", MPCS)
@pytest.mark.parametrize("weights", ["retuned", "paper"])
@pytest.mark.parametrize("veh", [VEH, NominalVehicle(1.25, VEH.inertia_diag_kg_m2, 18.0, (0.5, 0.6, 0.1))],
                         ids=["paper_vehicle", "tight"])
def test_input_bounds_never_exceeded_while_saturated(name, weights, veh):
    """Far references saturate the thrust (and with the tight limits the torques): every command within the hard bounds (the profile's when tighter than the paper's 25 N /
    7 N m), the saturation flagged."""
    c = make_controller(name, veh, weights=weights)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    tau = np.asarray(veh.max_torque_nm)
    for target in ([100.0, -80.0, -60.0], [-50.0, 40.0, 30.0]):
        ref = Reference.hold(target, yaw_rad=2.0)
        c.reset(st, ref)
        for _ in range(20):
            cmd = c.step(st, ref, 0.01)
            assert 0.0 <= cmd.thrust_n <= veh.max_total_thrust_n
            assert np.all(np.abs(cmd.torque_frd_nm) <= tau)
        it = c.internals()
        assert it["sat_thrust"]
        if veh is not VEH:  # at the paper vehicle's 7 N m the torques stay inside (its R, or its short horizon)
            axes = np.array(it["sat_torque"])
            assert axes.any()
            np.testing.assert_allclose(np.abs(cmd.torque_frd_nm)[axes], tau[axes], rtol=2e-3)
    cfg = c.config()["input_bounds"]
    assert cfg["thrust_n"] == [0.0, veh.max_total_thrust_n] and cfg["torque_nm"] == list(veh.max_torque_nm)


def test_bounds_are_the_profiles_on_quad_1p25kg():
    from firmware_profiles import load_profile

    cfg = make_controller("mpc", load_profile("quad_1p25kg")).config()["input_bounds"]
    assert cfg["thrust_n"] == [0.0, 25.0]  # the paper's 25 N
    np.testing.assert_allclose(cfg["torque_nm"], (1.5625, 1.5625, 0.2))  # not its 7 N m: the rotors' limit


@pytest.mark.parametrize("name", MPCS)
def test_directions_in_ned(name):
    """A reference 1 m north pitches nose down (FRD pitch torque < 0, no roll); facing east it rolls left;
    above: more thrust; a clockwise yaw reference: positive FRD yaw torque; closed loop the thrust axis
    leans towards a north-east reference."""
    c = make_controller(name, VEH)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    ref = Reference.hold([1.0, 0.0, -1.0])
    c.reset(st, ref)
    cmd = c.step(st, ref, 0.01)
    assert cmd.torque_frd_nm[1] < 0.0 and abs(cmd.torque_frd_nm[0]) < 1e-6 * abs(cmd.torque_frd_nm[1])
    st_e = VehicleState.hover_at([0.0, 0.0, -1.0], yaw_rad=math.pi / 2)
    ref_e = Reference.hold([1.0, 0.0, -1.0], yaw_rad=math.pi / 2)
    c.reset(st_e, ref_e)
    cmd = c.step(st_e, ref_e, 0.01)
    assert cmd.torque_frd_nm[0] < 0.0 and abs(cmd.torque_frd_nm[1]) < 1e-6 * abs(cmd.torque_frd_nm[0])
    up = Reference.hold([0.0, 0.0, -1.5])
    c.reset(st, up)
    assert c.step(st, up, 0.01).thrust_n > VEH.hover_thrust_n + 0.1
    yaw = Reference.hold([0.0, 0.0, -1.0], yaw_rad=0.3)
    c.reset(st, yaw)
    assert c.step(st, yaw, 0.01).torque_frd_nm[2] > 0.0
    target = np.array([1.0, 1.0, -1.0])
    _, ok, _ = fly(c, lambda t: Reference.hold(target, round(t * 1e6)), 0.3, _x0())
    c2 = make_controller(name, VEH)
    x = _x0()
    J = np.diag(VEH.inertia_diag_kg_m2)
    act = np.array([VEH.hover_thrust_n, 0.0, 0.0, 0.0])
    c2.reset(_state(x, 0), Reference.hold(target))
    for k in range(30):
        cmd = c2.step(_state(x, k * 10_000), Reference.hold(target, k * 10_000), 0.01)
        x = _advance(x, act, np.array([cmd.thrust_n, *cmd.torque_frd_nm]), 0.05, VEH.mass_kg, J,
                     np.linalg.inv(J), np.zeros(3), 0.001, 10)
    thrust_dir_ned = R_frd2ned(x[6:10]) @ np.array([0.0, 0.0, -1.0])
    assert ok and thrust_dir_ned[0] > 0.02 and thrust_dir_ned[1] > 0.02


# ----------------------------------------------------------------------------------------- offset, damping
def test_constant_force_offset_goes_to_zero_with_mpci_not_mpc():
    """A constant unmeasured 0.5/0.5/0.3 m/s^2 push (0.6 N north and east on 1.25 kg) for 30 s behind the
    50 ms lag: mpci returns to the hover point on all axes (measured 0.000 m), mpc keeps an offset
    (measured 0.58 m horizontal)."""
    hold = lambda t: Reference.hold([0.0, 0.0, -1.0], round(t * 1e6))  # noqa: E731
    out = {}
    for name in MPCS:
        e, ok, _ = fly(make_controller(name, VEH), hold, 30.0, _x0(), ext_acc_ned=(0.5, 0.5, 0.3))
        assert ok, name
        out[name] = (np.linalg.norm(e[-100:, :2], axis=1).mean(), np.abs(e[-100:, 2]).mean())
    print(f"constant push, final offset (horizontal, vertical): {out}")
    assert out["mpci"][0] < 0.005 and out["mpci"][1] < 0.005
    assert out["mpc"][0] > 0.1  # = the push over the proportional action: the offset the paper reports


def _lag_closed_loop(c, tau_s=0.05, dt_s=0.01):
    """The unconstrained first-move law in closed loop with the hover model behind a first-order lag tau_s on
    all inputs (100 Hz ZOH) and its U_prev state: (largest |z|, smallest damping of the modes above 1 rad/s)."""
    law = c.law
    n = law.n
    K = c.first_move_gain()
    Kx, Ku = K[:, :n], K[:, -4:]
    A, B = hover_linear_model(VEH.mass_kg, VEH.inertia_diag_kg_m2)
    if law.integral:
        A, B = augment_integral(A, B)
    Aa = np.zeros((n + 4, n + 4))
    Aa[:n, :n], Aa[:n, n:], Aa[n:, n:] = A, B, -np.eye(4) / tau_s
    Ba = np.zeros((n + 4, 4))
    Ba[n:] = np.eye(4) / tau_s
    Ad, Bd = zoh(Aa, Ba, dt_s)
    Kf = np.hstack([Kx, np.zeros((4, 4))])
    M = np.block([[Ad - Bd @ Kf, -Bd @ Ku], [-Kf, -Ku]])
    z = np.linalg.eigvals(M).astype(complex)
    s = np.log(z) / dt_s
    fast = np.abs(s) > 1.0
    return float(np.max(np.abs(z))), float(np.min(-s.real[fast] / np.abs(s[fast])))


def test_paper_weights_do_not_fly_the_retune_is_damped_behind_the_lag():
    """Why the retune (flightsvc/control/mpc.py RETUNED_*): the paper's weights at 100 Hz (12 steps = 0.12 s,
    no terminal cost) leave the loop marginal (|z| = 1.000 to 4 digits) and do not bring a hover offset back;
    with the DARE terminal cost they are unstable behind the 50 ms rotor lag; the retuned mpc is damped >=
    0.5 behind it, mpci >= 0.22 (its wind-rejection trade-off, see RETUNED_MPCI_RU_FACTOR)."""
    zmax, _ = _lag_closed_loop(Mpc(VEH, weights="paper"))
    assert 0.9995 < zmax <= 1.0 + 1e-9
    e, ok, _ = fly(Mpc(VEH, weights="paper"), lambda t: Reference.hold([0.0, 0.0, -1.0], round(t * 1e6)), 5.0,
                   _x0((0.3, 0.0, -1.0)))
    assert ok and np.linalg.norm(e[-1]) > 0.2  # a 0.3 m offset still > 0.2 m after 5 s
    zmax, _ = _lag_closed_loop(Mpc(VEH, weights="paper", terminal="dare"))
    assert zmax > 1.0
    zmax, zeta = _lag_closed_loop(Mpc(VEH))
    assert zmax < 1.0 and zeta > 0.5
    zmax, zeta = _lag_closed_loop(Mpci(VEH))
    assert zmax < 1.0 and zeta > 0.22


# ----------------------------------------------------------------------------------------- failures
def test_solver_failure_and_time_budget_raise_from_step():
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    ref = Reference.hold([1.0, 0.5, -1.5])
    c = make_controller("mpc", VEH, max_iter=1, eps=1e-12, solver="osqp")
    c.reset(st, ref)
    with pytest.raises(RuntimeError, match="mpc: OSQP maximum iterations reached"):
        c.step(st, ref, 0.01)
    far = Reference.hold([100.0, -80.0, -60.0], yaw_rad=2.0)  # several bounds to find: > 1 active-set iteration
    c = make_controller("mpc", VEH, max_iter=1)
    c.reset(st, far)
    with pytest.raises(RuntimeError, match="mpc: active set: iteration limit"):
        c.step(st, far, 0.01)
    c = make_controller("mpci", VEH, time_budget_us=0.001)
    c.reset(st, ref)
    with pytest.raises(RuntimeError, match=r"mpci: (OSQP run time limit reached|solve took .* over the time budget)"):
        c.step(st, ref, 0.01)
    # not poisoned: a sane controller after a failed one steps normally
    c = make_controller("mpc", VEH)
    c.reset(st, ref)
    assert c.step(st, ref, 0.01).is_finite() and c.internals()["solver_status"] == "solved"


def _records(log: Path, topic: str) -> list[dict]:
    return [orjson.loads(m.data) for m in read_raw(str(log)).messages if m.topic == topic]


def test_memory_flight_logs_prediction_and_a_failing_solver_falls_back(tmp_path: Path) -> None:
    """Lockstep over the memory link (quad_1p25kg): mpc on a 4 s spiral writes one ``/prediction``
    (foxglove.PosesInFrame, world_enu, Np + 1 poses) per step, its first pose the logged ``/pose``; the
    ``/controller`` record carries solver_status, solver_iterations, solve_us.  Then a solver limited to one
    iteration raises: the runner logs a ``fallback`` event with the reason and holds position."""
    log = tmp_path / "mpc.mcap"

    async def run() -> tuple:
        async with FlightService.simulate(profile="quad_1p25kg", log=log, seed=1, link="memory") as svc:
            await svc.takeoff(1.0)
            r1 = await svc.follow("spiral", controller="mpc", duration_s=4.0)
            r2 = await svc.follow("hover", controller="mpc:solver=osqp,max_iter=1,eps=1e-12", duration_s=0.3)
            await svc.land()
        return r1, r2

    r1, r2 = asyncio.run(run())
    assert r1.completed and r1.fallbacks == 0
    assert r2.fallbacks == 1  # then the runner holds position (no resume by default)
    raw = read_raw(str(log))
    chans = {m.topic for m in raw.messages}
    assert "/prediction" in chans
    preds = [(m.log_time_ns, orjson.loads(m.data)) for m in raw.messages if m.topic == "/prediction"]
    poses = {m.log_time_ns: orjson.loads(m.data) for m in raw.messages if m.topic == "/pose"}
    assert len(preds) >= 398
    t, p = preds[len(preds) // 2]
    assert p["frame_id"] == "world_enu" and len(p["poses"]) == 13
    first, mine = p["poses"][0]["position"], poses[t]["pose"]["position"]
    assert (first["x"], first["y"], first["z"]) == pytest.approx((mine["x"], mine["y"], mine["z"]), abs=1e-6)
    assert mine["z"] > 0.5  # ENU: up is +z (1 m takeoff)
    ctrl = _records(log, "/controller")
    solved = [r for r in ctrl if r.get("solver_status") == "solved"]
    assert len(solved) >= 398 and all(r["solver_iterations"] >= 1 and r["solve_us"] > 0 for r in solved)
    events = [e for e in _records(log, "/events") if e["kind"] == "fallback"]
    assert events and "OSQP maximum iterations reached" in events[0]["text"]
    from mcap.reader import make_reader

    with open(log, "rb") as f:
        summary = make_reader(f).get_summary()
    chan = next(c for c in summary.channels.values() if c.topic == "/prediction")
    assert summary.schemas[chan.schema_id].name == "foxglove.PosesInFrame"


def test_mpci_rejects_the_paper_wind_better_than_lqi(tmp_path: Path) -> None:
    """The paper's rose in its gusting side wind (paper_wind seed 1, 15 s, memory-link lockstep): RMSE 3D
    (truth) mpci 0.058 m vs lqi 0.067 m measured (lockstep: the same every run).  Bound: mpci below 0.92 x
    lqi, and below 0.065 m.  The thrust's RMS rate (the control effort): mpci below lqi's (8 vs 37 N/s)."""
    out = {}
    for name in ("mpci", "lqi"):
        log = tmp_path / f"{name}.mcap"

        async def run(name: str = name, log: Path = log):
            async with FlightService.simulate(profile="quad_1p25kg", log=log, seed=1, link="memory",
                                              wind="paper_wind:seed=1") as svc:
                await svc.takeoff(1.5)
                r = await svc.follow("rose", controller=name, duration_s=15.0)
                await svc.land()
            return r

        r = asyncio.run(run())
        assert r.completed and r.fallbacks == 0
        m = analyze(log)
        out[name] = (m["rmse_3d_m"], m["thrust_rate_rms_n_s"])
    print(f"rose + paper wind, 15 s: (rmse_3d, thrust rate rms) {out}")
    assert out["mpci"][0] < 0.92 * out["lqi"][0] and out["mpci"][0] < 0.065
    assert out["mpci"][1] < out["lqi"][1]


# ----------------------------------------------------------------------------------------- real SITL
def _second_segment_rmse_m(log: Path) -> float:
    """RMSE 3D of the truth against the reference over the second ``trajectory_start`` .. ``trajectory_end``
    of a log (analyze measures the first)."""
    ev = _records(log, "/events")
    starts = [e["t_us"] for e in ev if e["kind"] == "trajectory_start"]
    ends = [e["t_us"] for e in ev if e["kind"] == "trajectory_end"]
    t0 = starts[1]
    t1 = min(t for t in ends if t > t0)
    ref = {r["t_us"]: r["pos_ned_m"] for r in _records(log, "/reference") if t0 <= r["t_us"] <= t1}
    err = [np.subtract(r["pos_ned_m"], ref[r["t_us"]]) for r in _records(log, "/truth") if r["t_us"] in ref]
    assert len(err) > 100
    return float(np.sqrt(np.mean(np.sum(np.square(err), axis=1))))


@pytest.mark.sitl
@pytest.mark.parametrize("name", MPCS)
def test_sitl_mpc_and_mpci_hover_and_spiral(tmp_path: Path, name: str) -> None:
    """The simplant process over UDP, lockstep, quad_1p25kg (estimate noise 1 cm / 0.0175 rad, 50 ms rotor
    lag), one session: hover 4 s then the spiral 10 s.  Measured (RMSE 3D, truth): mpc hover 0.020 m, spiral
    0.022 m; mpci hover 0.016 m, spiral 0.009 m.  Bounds: hover < 0.03 m, spiral < 0.04 m (1.8x mpc's; a
    sign or frame error is of the order of the 2 m radius), no fallback, no thrust saturation."""
    log = tmp_path / f"{name}.mcap"

    async def run() -> list:
        async with FlightService.simulate(profile="quad_1p25kg", log=log, seed=1) as svc:
            await svc.takeoff(1.0)
            res = [await svc.follow("hover", controller=name, duration_s=4.0),
                   await svc.follow("spiral", controller=name, duration_s=10.0)]
            await svc.land()
        return res

    for r in asyncio.run(run()):
        assert r.completed and r.fallbacks == 0, r
    hover = analyze(log)
    spiral = _second_segment_rmse_m(log)
    print(f"SITL {name}: hover rmse_3d {hover['rmse_3d_m']:.4f} m (step p50 {hover['step_p50_us']:.0f} us), "
          f"spiral rmse_3d {spiral:.4f} m")
    assert hover["rmse_3d_m"] < 0.03, hover
    assert spiral < 0.04
    recs = _records(log, "/controller")
    assert len(recs) >= 1390 and not any(rec["sat_thrust"] for rec in recs)
