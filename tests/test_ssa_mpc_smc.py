"""SSA-MPC-SMC (control/ssa_mpc_smc.py, control/smc.py, control/_kernels/ssa_mpc.py): the compiled batch cost
and optimizer loops equal the readable ones, the QP variant is the unconstrained closed form when no bound is
active, the sparrow search ends near the QP optimum, NED signs, and flights (memory link; one real UDP SITL).
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from firmware_profiles import load_profile
from flightsvc.analysis import analyze
from flightsvc.api import FlightService
from flightsvc.control import make_controller
from flightsvc.control._kernels.ssa_mpc import horizon_cost_compiled, solve_compiled
from flightsvc.control.base import Reference, ReferencePreview, VehicleState, sample_preview
from flightsvc.control.ssa_mpc_smc import QpSolver, horizon_cost, quadratic_form
from flightsvc.optimize import minimize
from flightsvc.trajectories import make_trajectory

PROFILE = load_profile("quad_1p44kg")


def problems(n: int, seed: int = 0, scale: float = 1.0):
    """MPC problems of ssa_mpc_smc at random states around points of the seed's spiral."""
    rng = np.random.default_rng(seed)
    tr = make_trajectory("ssa_spiral:ramp_s=0", np.zeros(3), 0.0, None)
    c = make_controller("ssa_mpc_smc", PROFILE)
    out = []
    for _ in range(n):
        t = float(rng.uniform(0.0, 60.0))
        ref = tr.sample(t)
        pos = ref.pos_ned_m + scale * rng.normal(0.0, 0.3, 3)
        c.reset(VehicleState.hover_at(pos), ref)
        c.vel_ref_ned_m_s = np.asarray(ref.vel_ned_m_s) + scale * rng.normal(0.0, 0.3, 3)
        c.rate_ref_frd_rad_s = scale * rng.normal(0.0, 0.1, 3)
        c.tilt_ref = scale * rng.normal(0.0, 0.05, 2)
        eta0 = np.concatenate((pos, scale * rng.normal(0.0, 0.05, 2), [ref.yaw_rad + scale * rng.normal(0, 0.1)]))
        out.append(c.problem(eta0, sample_preview(tr, t, c.preview)))
    return out


def test_batch_kernel_equals_readable_cost():
    rng = np.random.default_rng(1)
    for p in problems(5):
        lo, hi = p.box()
        X = lo + rng.random((40, lo.size)) * (hi - lo)  # many rows beyond the U / tilt bounds: penalties active
        a, b = horizon_cost(X, p), horizon_cost_compiled(X, p)
        np.testing.assert_allclose(b, a, rtol=1e-12)
        X[3, 4] = np.nan
        assert horizon_cost_compiled(X, p)[3] == np.inf  # a NaN cost never becomes the best


@pytest.mark.parametrize("method", ["ssa", "ga", "pso"])
def test_compiled_optimizers_equal_readable(method):
    for k, p in enumerate(problems(3, seed=2)):
        lo, hi = p.box()
        x0 = np.zeros(lo.size)
        r = minimize(method, lambda X, p=p: horizon_cost(X, p), lo, hi, population=20, iterations=50, seed=k, x0=x0)
        x, f, hist = solve_compiled(method, p, lo, hi, x0, 20, 50, k)
        np.testing.assert_allclose(x, r.x, rtol=0, atol=1e-12)
        assert f == pytest.approx(r.f, rel=1e-12)
        np.testing.assert_allclose(hist, r.history_best_f, rtol=1e-12)


def test_small_argsort_is_numpys_stable_argsort():
    from flightsvc.control._kernels.ssa_mpc import _argsort

    rng = np.random.default_rng(8)
    for n in (1, 2, 20, 33):
        a = rng.integers(0, 5, n).astype(float)   # many ties
        a[rng.random(n) < 0.2] = np.inf            # NaN costs count as inf
        np.testing.assert_array_equal(_argsort(a), np.argsort(a, kind="stable"))


def test_outer_problem_kernel_equals_readable_problem():
    """The compiled set-up (``outer_problem``: linearization, references, tilt bounds) is ``MpcSmc.problem``."""
    from firmware_profiles.frames import euler_to_quat
    from flightsvc.control._kernels.ssa_mpc import outer_problem
    from flightsvc.control.ssa_mpc_smc import BIG

    rng = np.random.default_rng(5)
    tr = make_trajectory("ssa_spiral:ramp_s=0", np.zeros(3), 0.0, None)
    c = make_controller("ssa_mpc_smc", PROFILE)
    for _ in range(5):
        t = float(rng.uniform(0.0, 60.0))
        pv = sample_preview(tr, t, c.preview)
        c.vel_ref_ned_m_s, c.rate_ref_frd_rad_s = rng.normal(0.0, 1.0, 3), rng.normal(0.0, 0.3, 3)
        c.tilt_ref = rng.normal(0.0, 0.1, 2)
        pos, q = pv.pos_ned_m[0] + rng.normal(0.0, 0.5, 3), euler_to_quat(*rng.normal(0.0, 0.3, 3))
        theta_prev = np.concatenate((c.vel_ref_ned_m_s, c.rate_ref_frd_rad_s))
        eta0, A, B, ref, y_lo, y_hi = outer_problem(pos, q, theta_prev, c.ts_s, pv.pos_ned_m, pv.yaw_rad,
                                                    c.tilt_ref, c.max_tilt_rad, c.n_p, BIG)
        p = c.problem(eta0, pv)
        # A by central differences (h = 1e-6): the products' rounding is amplified by Ts / 2h = 1e5
        np.testing.assert_allclose(A, p.A, rtol=0, atol=1e-9)
        for got, want in ((B, p.B), (ref, p.ref), (y_lo, p.y_lo), (y_hi, p.y_hi)):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_qp_data_kernel_equals_readable_build():
    """``qp_data`` gives OSQP the matrices and bounds the readable build (Theta, H, G, dense_csc) gives."""
    for p in problems(3, seed=6):
        ref, comp = QpSolver(p.n_p, p.n_c).data(p), QpSolver(p.n_p, p.n_c, compiled=True).data(p)
        for a, b in zip(ref[:2], comp[:2]):
            np.testing.assert_array_equal(a.indices, b.indices)
            np.testing.assert_allclose(b.toarray(), a.toarray(), rtol=1e-12, atol=1e-12)
        for a, b in zip(ref[2:], comp[2:]):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("name", ["ssa_mpc_smc", "ga_mpc_smc", "pso_mpc_smc", "qp_mpc_smc"])
def test_compiled_step_equals_readable_step(name):
    """impl="compiled" (the set-up, solver and inner sliding-mode loop as kernels) flies the same commands and
    internals as impl="reference" (NumPy optimizers and laws) over 12 steps of noisy states on the spiral."""
    from firmware_profiles.frames import euler_to_quat

    rng = np.random.default_rng(7)
    tr = make_trajectory("ssa_spiral:ramp_s=6", np.array([0.0, 0.0, -2.0]))
    cs = [make_controller(name, PROFILE, impl=i) for i in ("reference", "compiled")]
    ref0 = tr.sample(0.0)
    for c in cs:
        c.reset(VehicleState.hover_at(ref0.pos_ned_m), ref0)
    for k in range(12):
        t = 0.5 + 0.01 * k
        r = tr.sample(t)
        st = VehicleState(r.t_us, r.pos_ned_m + rng.normal(0.0, 0.05, 3), r.vel_ned_m_s + rng.normal(0.0, 0.05, 3),
                          euler_to_quat(*rng.normal(0.0, 0.05, 2), r.yaw_rad + rng.normal(0.0, 0.05)),
                          rng.normal(0.0, 0.1, 3))
        pv = sample_preview(tr, t, cs[0].preview)
        a, b = (c.step(st, r, 0.01, preview=pv) for c in cs)
        assert b.thrust_n == pytest.approx(a.thrust_n, abs=1e-9)
        np.testing.assert_allclose(b.torque_frd_nm, a.torque_frd_nm, atol=1e-9)
        ia, ib = cs[0].internals(), cs[1].internals()
        for key, v in ia.items():
            if key != "solve_us" and not isinstance(v, str):
                np.testing.assert_allclose(ib[key], v, rtol=1e-9, atol=1e-9, err_msg=f"{name} {key} step {k}")


def test_qp_is_the_unconstrained_closed_form_when_no_bound_is_active():
    for p in problems(4, seed=3, scale=0.2):
        H, G, c0 = quadratic_form(p)
        x_cf = -np.linalg.solve(2.0 * H, G)
        lo, hi = p.box()
        assert np.all(x_cf > lo) and np.all(x_cf < hi)  # small errors: the closed form is inside every bound
        x_qp, status, _ = QpSolver(p.n_p, p.n_c).solve(p)
        assert status == "solved"
        np.testing.assert_allclose(x_qp, x_cf, atol=1e-6 * max(1.0, np.abs(x_cf).max()))
        # the QP's cost form is the horizon rollout's (no penalty active there)
        assert float(x_cf @ H @ x_cf + G @ x_cf + c0) == pytest.approx(float(horizon_cost(x_cf[None], p)[0]),
                                                                       rel=1e-9)


def test_ssa_final_cost_is_near_the_qp_optimum():
    """Population 20, 50 iterations (the seed's), warm start 0, on 12 problems around the spiral: measured
    1.28-2.22 times the QP optimum, median 1.84 (30 decisions, 1220 evaluations: SSA gets the cost down by
    orders of magnitude from a random start but does not polish it); bounds 2.5 for the median, 3.5 for
    every problem.  (On problems recorded in flight: scripts/replicate_ssa_paper.py, docs.)"""
    ratios = []
    for k, p in enumerate(problems(12, seed=4)):
        x_qp, _, _ = QpSolver(p.n_p, p.n_c).solve(p)
        f_qp = float(horizon_cost(x_qp[None], p)[0])
        lo, hi = p.box()
        _, f, hist = solve_compiled("ssa", p, lo, hi, np.zeros(lo.size), 20, 50, k)
        assert f >= f_qp * (1 - 1e-6) - 1e-9  # never below the exact optimum
        assert np.all(np.diff(hist) <= 0.0)
        ratios.append(f / f_qp)
    assert np.median(ratios) < 2.5 and max(ratios) < 3.5, ratios


def test_ned_directions():
    """A reference 1 m north and 1 m above the vehicle (NED: z more negative): the velocity reference points
    north and up, the vehicle pitches nose down (negative pitch accelerates north) and thrusts above weight
    (the SSA's answer is not exactly the optimum, so east / roll are small, not 0)."""
    for name in ("ssa_mpc_smc", "qp_mpc_smc", "smc"):
        c = make_controller(name, PROFILE)
        st = VehicleState.hover_at([0.0, 0.0, -5.0])
        ref = Reference.hold([1.0, 0.0, -6.0])
        c.reset(st, ref)
        pv = ReferencePreview.stack([ref] * 6)
        for _ in range(10):
            cmd = c.step(st, ref, 0.01, preview=pv) if name != "smc" else c.step(st, ref, 0.01)
        i = c.internals()
        assert i["att_ref_rad"][1] < -0.01, (name, i["att_ref_rad"])        # pitch down
        assert abs(i["att_ref_rad"][0]) < 0.2 * abs(i["att_ref_rad"][1])   # (almost) no roll for a north move
        assert cmd.thrust_n > PROFILE.vehicle.mass_kg * 9.80665, name        # climb
        if name != "smc":
            v = i["vel_ref_ned_m_s"]
            assert v[0] > 0.0 and v[2] < 0.0 and abs(v[1]) < 0.2 * v[0], (name, v)  # SSA: not exactly 0 east


async def _fly(controller: str, log, link: str, duration_s: float):
    async with FlightService.simulate(profile="quad_1p44kg", clock="lockstep", link=link, log=log) as svc:
        await svc.takeoff(2.0)
        return await svc.follow("ssa_spiral:ramp_s=6", controller=controller, duration_s=duration_s)


def test_memory_link_flight_tracks_the_spiral(tmp_path):
    """10 s of the seed's spiral (ramped in over 6 s) on quad_1p44kg with the profile's sensor noise: measured
    RMSE 0.033 m for ssa_mpc_smc (docs/ssa_mpc_smc.md); bound 0.08 m (about 2.5x: sensor noise, seeds, VM)."""
    log = tmp_path / "f.mcap"
    r = asyncio.run(_fly("ssa_mpc_smc", log, "memory", 10.0))
    m = analyze(log)
    assert m["completed"] and r.reason == "completed", r.reason
    assert m["rmse_3d_m"] < 0.08, m["rmse_3d_m"]


@pytest.mark.sitl
def test_udp_sitl_flight_of_ssa_mpc_smc(tmp_path):
    log = tmp_path / "f.mcap"
    r = asyncio.run(_fly("ssa_mpc_smc", log, "udp", 6.0))
    m = analyze(log)
    assert m["completed"] and r.reason == "completed", r.reason
    assert m["rmse_3d_m"] < 0.15, m["rmse_3d_m"]  # 6 s over UDP (noise, no lockstep pacing slack): see docs
