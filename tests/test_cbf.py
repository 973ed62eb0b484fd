"""The cbf safety filter (issue 14): the seed's closed form, the QP (compiled active set and OSQP) equal to it
when one constraint is active, the compiled QP equal to OSQP, the QP's rows and bounds, the modes it wraps controllers in, and seeded random scenes flown with it
(zero collisions)."""

from __future__ import annotations

import asyncio
import importlib.util
from pathlib import Path

import numpy as np
import orjson
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import GRAVITY_M_S2
from firmware_profiles.world import Sphere, World
from flightsvc.analysis import analyze
from flightsvc.api import FlightService
from flightsvc.control import make_controller, make_safety_filter
from flightsvc.control.base import RatesThrust, Reference, ThrustTorques, VehicleState
from flightsvc.control.cbf import CbfFilter, barrier_rows, closed_form_force, ecbf_rows
from flightsvc.control.safety import with_safety
from flightsvc.telemetry.reader import read_raw

G = GRAVITY_M_S2
PROF = load_profile("quad_1kg")
REPO = Path(__file__).resolve().parents[1]
PAPER = {"mass_kg": 1.0, "gamma": 5.0, "c3": 5.0, "delta_0": 0.0, "d_bar": 0.35}


def _scenes():
    spec = importlib.util.spec_from_file_location("cbf_random_scenes", REPO / "scripts" / "cbf_random_scenes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _psi(p, v, pc, r, F):
    """The seed's constraint, written out: 2 v^T (p - p_c) - 2 v^T (F/m - g e3) - c3 |v|^2 - d^2/c3 + gamma h1,
    in NED (F/m - g e3 of the z-up world is F/m + g e_down)."""
    h1 = (p - pc) @ (p - pc) - r * r - 0.0 - v @ v
    return 2 * v @ (p - pc) - 2 * v @ (F / 1.0 + np.array([0, 0, G])) - 5 * (v @ v) - 0.35 ** 2 / 5 + 5 * h1


def test_closed_form_is_the_papers_correction() -> None:
    p, pc = np.array([0.0, 0.0, -2.0]), np.array([1.0, 0.0, -2.0])
    v = np.array([1.5, 0.2, 0.0])                     # flying at the sphere
    Fn = np.array([0.0, 0.0, -G])                     # hover force
    F, psi = closed_form_force(p, v, pc, 0.5, Fn, **PAPER)
    assert psi == pytest.approx(_psi(p, v, pc, 0.5, Fn)) and psi < 0.0
    np.testing.assert_allclose(F, Fn + 1.0 * v / (2 * v @ v) * psi)
    assert _psi(p, v, pc, 0.5, F) == pytest.approx(0.0, abs=1e-9)   # on the constraint's boundary
    assert (F - Fn) @ v < 0.0                                        # it brakes
    # flying away at 1.5 m/s, 1 m from the centre: still corrected (h1 >= 0 asks |v|^2 <= |p - p_c|^2 - r0^2)
    assert closed_form_force(p, -v, pc, 0.5, Fn, **PAPER)[1] < 0.0
    far = np.array([-3.0, 0.0, -2.0])                                # 4 m away, leaving slowly: untouched
    F2, psi2 = closed_form_force(far, np.array([-0.3, 0.0, 0.0]), pc, 0.5, Fn, **PAPER)
    assert psi2 >= 0.0 and np.array_equal(F2, Fn)


def test_qp_equals_the_closed_form_when_one_constraint_is_active() -> None:
    """Seeded random states near one sphere where Psi(F_norm) < 0 and the closed-form force is inside the
    input box: OSQP (polished) gives the closed form."""
    rng = np.random.default_rng(14)
    world = World((Sphere(0.0, 0.0, -2.0, 0.5),))
    cf_filter = CbfFilter(PROF, world=world, solver="closed_form", ecbf=False, margin_m=0.0)
    qp_filter = CbfFilter(PROF, world=world, solver="qp", ecbf=False, margin_m=0.0)
    osqp_filter = CbfFilter(PROF, world=world, solver="qp", ecbf=False, margin_m=0.0, qp_solver="osqp")
    n = 0
    while n < 25:
        p = np.array([0.0, 0.0, -2.0]) + rng.uniform(-2.5, 2.5, 3)
        v = rng.uniform(-1.5, 1.5, 3)
        Fn = np.array([0.0, 0.0, -G]) + rng.uniform(-4.0, 4.0, 3)
        a = cf_filter.safe_force(p, v, Fn)
        if not cf_filter.internals()["acted"] or not (np.all(a >= qp_filter.lo) and np.all(a <= qp_filter.hi)):
            continue
        np.testing.assert_allclose(a, closed_form_force(p, v, [0.0, 0.0, -2.0], 0.5, Fn, **PAPER)[0], atol=1e-12)
        b = qp_filter.safe_force(p, v, Fn)  # the compiled active set (default)
        assert qp_filter.internals()["solver"] == "qp"
        np.testing.assert_allclose(b, a, atol=1e-9)
        np.testing.assert_allclose(osqp_filter.safe_force(p, v, Fn), a, atol=1e-6)
        n += 1


def test_qp_with_several_obstacles_keeps_every_row_and_the_bounds_and_is_optimal() -> None:
    from scipy.optimize import minimize

    world = World((Sphere(1.0, 0.0, -2.0, 0.4), Sphere(0.8, 0.8, -2.2, 0.3), Sphere(-1.0, 1.0, -2.0, 0.5)))
    f = CbfFilter(PROF, world=world, margin_m=0.0)
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(40):
        p = np.array([0.0, 0.0, -2.0]) + rng.uniform(-0.3, 0.3, 3)
        v = np.array([1.0, 0.5, 0.0]) + rng.uniform(-0.3, 0.3, 3)
        Fn = np.array([2.0, 1.0, -G]) + rng.uniform(-2, 2, 3)
        F = f.safe_force(p, v, Fn)
        if not f.internals()["acted"]:
            continue
        _, g, b = barrier_rows(p, v, f.centres, f.radii, **PAPER)
        _, G2, b2 = ecbf_rows(p, v, f.centres, f.radii, mass_kg=1.0, kp_s2=f.ecbf_kp_s2, kd_s=f.ecbf_kd_s, d_bar=0.35)
        rows = np.vstack([np.broadcast_to(g, (3, 3)), G2])
        bs = np.concatenate([b, b2])
        assert np.all(rows @ F <= bs + 1e-6)
        assert np.all(f.lo - 1e-9 <= F) and np.all(f.hi + 1e-9 >= F)
        ref = minimize(lambda x, Fn=Fn: 0.5 * (x - Fn) @ (x - Fn), Fn, method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda x, bs=bs, rows=rows: bs - rows @ x}],
                       bounds=list(zip(f.lo, f.hi, strict=True)), options={"ftol": 1e-12, "maxiter": 500})
        if ref.success and np.all(rows @ ref.x <= bs + 1e-7):  # a converged, feasible reference point
            assert 0.5 * (F - Fn) @ (F - Fn) <= ref.fun + 1e-6
            checked += 1
    assert checked >= 10


@pytest.mark.parametrize("ecbf", [True, False])
def test_compiled_active_set_qp_equals_osqp(ecbf: bool) -> None:
    """The default QP solver (compiled dual active set, ``_kernels/cbf.py``) against the readable form with
    OSQP (polished, 1e-6): ten spheres, seeded states around them, most with rows active; same force, same
    internals (acted, the tightest row, h1 / h0 minima)."""
    rng = np.random.default_rng(12)
    world = World(tuple(Sphere(*(np.array([0.0, 0.0, -2.0]) + rng.uniform(-2.0, 2.0, 3)), 0.3) for _ in range(10)))
    fast = CbfFilter(PROF, world=world, ecbf=ecbf)
    oracle = CbfFilter(PROF, world=world, ecbf=ecbf, qp_solver="osqp")
    acted = multi = 0
    for _ in range(300):
        p = np.array([0.0, 0.0, -2.0]) + rng.uniform(-2.5, 2.5, 3)
        v = rng.uniform(-2.0, 2.0, 3)
        Fn = np.array([0.0, 0.0, -G]) + rng.uniform(-6.0, 6.0, 3)
        a, b = fast.safe_force(p, v, Fn), oracle.safe_force(p, v, Fn)
        ia, ib = fast.internals(), oracle.internals()
        assert ia["acted"] == ib["acted"] and ia["tightest"] == ib["tightest"]
        assert ia["h1_min"] == pytest.approx(ib["h1_min"]) and ia.get("h0_min") == pytest.approx(ib.get("h0_min"))
        if ia["acted"] and ib["status"] == "solved" and ia["status"] == "solved":
            np.testing.assert_allclose(a, b, atol=1e-6)
            acted += 1
            multi += int(ia["qp_iterations"] >= 2)
        elif not ia["acted"]:
            assert np.array_equal(a, Fn) and np.array_equal(b, Fn)
    assert acted >= 100 and multi >= 10  # the comparison saw the QP work, with several rows active


def test_modes_and_refusal() -> None:
    world = World((Sphere(5.0, 0.0, -2.0, 0.5),))
    smc = with_safety(make_controller("smc_backstepping", PROF), make_safety_filter("cbf", PROF, world=world))
    assert smc.safety.mode == "force" and smc.safety.margin_m == 0.2
    lqi = with_safety(make_controller("lqi", PROF), make_safety_filter("cbf", PROF, world=world))
    px4 = with_safety(make_controller("px4", PROF), make_safety_filter("cbf", PROF, world=world))
    assert lqi.safety.mode == px4.safety.mode == "acceleration" and lqi.safety.margin_m == 0.15

    class Rates:
        name, command_kind = "rates_only", RatesThrust.kind

    with pytest.raises(ValueError, match="safety filter 'cbf' understands"):
        with_safety(Rates(), make_safety_filter("cbf", PROF, world=world))
    # far from the obstacle at hover: nothing changes (the same command as the bare controller)
    st, ref = VehicleState.hover_at([0.0, 0.0, -2.0]), Reference.hold([0.0, 0.0, -2.0])
    bare = make_controller("smc_backstepping", PROF)
    for c in (smc, bare):
        c.reset(st, ref)
    a, b = smc.step(st, ref, 0.01), bare.step(st, ref, 0.01)
    assert a.thrust_n == b.thrust_n and np.array_equal(a.torque_frd_nm, b.torque_frd_nm)
    assert smc.internals()["safety"]["acted"] is False
    lqi.reset(st, ref)
    lqi.step(st, ref, 0.01)
    assert lqi.internals()["safety"]["acted"] is False


def test_acceleration_mode_brakes_the_virtual_reference_before_the_obstacle() -> None:
    """A reference running straight at a sphere at 1 m/s: the virtual point the controller tracks stops short of
    the inflated sphere (its true clearance stays above the margin), the raw reference goes through."""
    world = World((Sphere(3.0, 0.0, -2.0, 0.5),))
    f = make_safety_filter("cbf", PROF, world=world)
    f.bind(make_controller("lqi", PROF))
    st = VehicleState.hover_at([0.0, 0.0, -2.0])
    f.reset(st, Reference.hold([0.0, 0.0, -2.0]))
    clear = []
    for k in range(800):
        t = k * 0.01
        ref = Reference(int(t * 1e6), np.array([min(t, 6.0), 0.0, -2.0]), np.array([1.0 if t < 6 else 0.0, 0, 0]),
                        np.zeros(3))
        out = f.filter_reference(st, ref, 0.01)
        clear.append(world.min_clearance_m(out.pos_ned_m))
    assert min(clear) > 0.1 and np.isfinite(clear).all()
    assert world.min_clearance_m([3.0, 0.0, -2.0]) < 0.0


@pytest.mark.parametrize("controller", ["smc_backstepping", "lqi"])
def test_random_scenes_pure_lockstep_loop_zero_collisions(controller: str) -> None:
    """Two seeded random scenes (1-5 spheres on or near the trajectory, the paper's bounded disturbance,
    sensor noise on) in the pure lockstep loop (VehicleCore + controller + filter, no MAVLink): no collision,
    the true clearance positive (the full 200: docs/replication_cbf_paper.md)."""
    mod = _scenes()
    for seed in range(2):
        row = mod.fly_scene_pure(mod.make_scene(seed, duration_s=6.0), controller, seed=seed)
        assert row["collisions"] == 0 and row["min_clearance_m"] > 0.0, row


@pytest.mark.sitl
def test_random_scene_over_the_memory_link_zero_collisions(tmp_path: Path) -> None:
    """One seeded scene flown by the service in lockstep over the memory link (MAVLink bytes, the vehicle's
    estimate at its stream rates) with smc_backstepping and lqi under the filter: no collision in simplant's
    truth (analyze: collisions 0, min_clearance_m > 0)."""
    mod = _scenes()
    scene = mod.make_scene(0, duration_s=4.0)
    for ctrl in ("smc_backstepping", "lqi"):
        row = asyncio.run(mod.fly_scene(scene, ctrl, tmp_path / f"{ctrl}.mcap", seed=0))
        assert row["collisions"] == 0 and row["min_clearance_m"] > 0.0 and row["reason"] == "completed", row


def _records(log: Path, topic: str) -> list[dict]:
    return [orjson.loads(m.data) for m in read_raw(str(log)).messages if m.topic == topic]


@pytest.mark.sitl
def test_sitl_smc_backstepping_with_cbf_goes_around_a_sphere(tmp_path: Path) -> None:
    """The simplant process over UDP (lockstep, quad_1kg, sensor noise on): smc_backstepping + cbf flies a line
    3 m north in 3 s through a sphere (r 0.4 m at 1.5 m north, on the line), then 1 s of hover: simplant's truth
    has no collision and a positive clearance, the filter acted, the flight completed without fallback."""
    log = tmp_path / "smc_cbf.mcap"
    sphere = "sphere:north_m=1.5,east_m=0.05,down_m=-2.0,radius_m=0.4"

    async def run():
        async with FlightService.simulate(profile="quad_1kg", log=log, seed=3, world=[sphere],
                                          initial_state="pos_ned_m=0/0/-2") as svc:
            r = await svc.follow("line:north_m=3,east_m=0,up_m=0,time_s=3", controller="smc_backstepping",
                                 safety="cbf", duration_s=3.0)
            await svc.follow("hover:time_s=1", controller="smc_backstepping", safety="cbf")
        return r

    r = asyncio.run(run())
    assert r.completed and r.fallbacks == 0, r
    m = analyze(log)
    print(f"SITL smc_backstepping+cbf: min_clearance_m {m['min_clearance_m']:.3f}, collisions {m['collisions']}")
    assert m["collisions"] == 0 and m["min_clearance_m"] > 0.0, m
    acted = [rec for rec in _records(log, "/controller") if rec.get("safety", {}).get("acted")]
    assert len(acted) > 10


def test_realized_force_stage_cuts_the_thrust_that_pushes_into_a_sphere() -> None:
    """Force mode, ``realized=true``: a vehicle 0.15 m from a sphere's (inflated) surface, drifting at it at
    0.3 m/s and tilted 0.6 rad towards it, asks 15 N: every thrust along that axis pushes it in (the ECBF row
    written out is violated even at zero thrust), so the stage cuts the thrust to the least violation, 0,
    for the steps the attitude loop needs to turn; tilted away, the 15 N are kept; ``realized=false`` (the
    paper's filter) never changes the thrust."""
    from firmware_profiles.frames import euler_to_quat

    world = World((Sphere(1.0, 0.0, -2.0, 0.4),))
    f = make_safety_filter("cbf", PROF, world=world)
    f.bind(make_controller("smc_backstepping", PROF))
    paper = make_safety_filter("cbf:realized=false", PROF, world=world)
    paper.bind(make_controller("smc_backstepping", PROF))
    r = 0.4 + f.margin_m
    p = np.array([1.0 - r - 0.15, 0.0, -2.0])
    v = np.array([0.3, 0.0, 0.0])
    cmd = ThrustTorques(15.0, np.zeros(3))
    ref = Reference.hold([3.0, 0.0, -2.0])
    toward = VehicleState(0, p, v, euler_to_quat(0.0, -0.6, 0.0), np.zeros(3))  # nose down: thrust tilts north
    f.reset(toward, ref)
    out = f.filter(toward, ref, cmd, 0.01)
    t_dir = np.array([np.sin(0.6), 0.0, -np.cos(0.6)])
    d = p - world.obstacles[0].center_ned_m

    def ecbf(T: float) -> float:  # h0'' + kd h0' + kp h0 - 2 d_bar |d| with the realized force T t_dir
        h0_dd = 2 * v @ v + 2 * d @ (T * t_dir / 1.0 + np.array([0, 0, G]))
        return h0_dd + f.ecbf_kd_s * 2 * d @ v + f.ecbf_kp_s2 * (d @ d - r * r) - 2 * 0.35 * np.linalg.norm(d)

    assert ecbf(0.0) < 0.0 and ecbf(15.0) < ecbf(0.0)  # thrust along this axis only makes it worse
    assert out.thrust_n == 0.0 and f.internals()["acted"] and not f.internals()["thrust_rows_feasible"]
    away = VehicleState(0, p, v, euler_to_quat(0.0, 0.6, 0.0), np.zeros(3))
    assert f.filter(away, ref, cmd, 0.01).thrust_n == cmd.thrust_n
    assert paper.filter(toward, ref, cmd, 0.01) is cmd
