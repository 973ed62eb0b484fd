"""Compile (or load from numba's on-disk cache) every compiled kernel once: the vehicle core and physics for
both autopilot kinds, every controller, estimator and frame function.

The first run after a fresh checkout compiles for tens of seconds; later runs load the cache.  `.ci/run`
calls this before the tests so that no test (and no flight's heartbeat watchdog) waits on the compiler:

    python -m flightsvc.warmup
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

_CASADI = ("nmpc", "nmpc_full")
"""Controllers whose compiled solvers (CasADi C via gcc) build in a thread beside the numba compiles."""


def _build_casadi_solvers() -> None:
    # the NMPCs' RTIs as C compiled by gcc into the user cache (once, then loaded): nmpc with hpipm (what
    # flies) and qrqp (the tests' exact-QP oracle path), nmpc_full with hpipm.  gcc runs as a subprocess, so
    # on the CI's 2 cores this overlaps the numba compiles of the main thread.
    from firmware_profiles import load_profile
    from flightsvc.control.nmpc import prepare_solver
    from flightsvc.control.nmpc_full import FULL_MODEL, NmpcFull

    for qp in ("hpipm", "qrqp"):
        prepare_solver(qp=qp)
    c = NmpcFull(load_profile("quad_1p44kg"))
    prepare_solver(c.n, c.h_s, "hpipm", True, FULL_MODEL)


def warm_up(verbose: bool = True) -> float:
    t0 = time.monotonic()
    casadi = threading.Thread(target=_build_casadi_solvers, name="warmup-casadi", daemon=True)
    casadi.start()
    # kernels with fixed signatures compile (or load from the cache) at import: the allocation, the lockstep
    # frame scanner
    import flightsvc.actuation
    import flightsvc.link.codec  # noqa: F401
    from firmware_profiles import load_profile
    from flightsvc.control import CONTROLLERS, make_controller
    from flightsvc.control.base import Reference, VehicleState
    from flightsvc.estimation import ESTIMATORS, make_estimator
    from flightsvc.trajectories import make_trajectory
    from simplant.core import VehicleCore
    from simplant.server import warm_up as warm_streams
    from simplant.stand import ThrustStand

    warm_streams()
    for name in ("crazyflie21", "px4_sih_quadx"):
        prof = load_profile(name)
        core = VehicleCore(prof, seed=0, disturbance="paper_wind")
        core.set_position_target([0.0, 0.0, -1.0], None, None, 0.0)
        core.advance(20_000)
        core.telemetry_flat() if hasattr(core, "telemetry_flat") else core.estimate()
        state = VehicleState.hover_at([0.0, 0.0, -1.0])
        ref = Reference.hold([0.1, 0.0, -1.0])
        for c in CONTROLLERS:
            if c in _CASADI:
                continue  # below, once the thread has built them
            ctrl = make_controller(c, prof)
            ctrl.reset(state, ref)
            ctrl.step(state, ref, 0.01)
        for e in ESTIMATORS:
            est = make_estimator(e, prof)
            est.on_pose(0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
            est.on_imu(1000, np.array([0.0, 0.0, -9.8]), np.zeros(3))
            est.on_pose(2000, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
            est.estimate(3000)
        make_trajectory("spiral", np.array([0.0, 0.0, -1.0])).sample(1.0)
    # the estimators' entry kernels have fixed signatures (compiled, or loaded, at import); the generic ESO
    # kernels and the finite-difference / filterpy paths of the Kalman filter are exercised here
    from flightsvc.estimation import LinearESO

    eso = LinearESO(2, 10.0)
    eso.update(np.zeros(1), np.zeros(1), 0.01)
    eso.predict(np.zeros(1), 0.01)
    for params in ({"velocity": "finite_difference"}, {"update": "filterpy"}):
        est = make_estimator("kalman", **params)
        for k in range(3):
            est.on_pose(k * 10_000, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        est.estimate(30_000)
    ThrustStand(load_profile("crazyflie21")).measure(0.5)
    # the Delta arm's plant (manipulator_base), a safety filter near an obstacle, the HIL bridge's sensors
    arm_core = VehicleCore(load_profile("manipulator_base"), seed=0)
    arm_core.set_position_target([0.0, 0.0, -1.0], None, None, 0.0)
    arm_core.advance(20_000)
    # eso_so3's compiled step (the default impl) on the arm profile, and the E-P planner's compiled QP
    from flightsvc.planning import CooperativePlanner

    mb = load_profile("manipulator_base")
    eso_c = make_controller("eso_so3", mb)
    eso_c.set_arm_state(np.array([0.0, 0.0, 0.08]), np.eye(3) * 0.01)
    eso_c.step(VehicleState.hover_at([0.0, 0.0, -1.0]), Reference.hold([0.0, 0.0, -1.0]), 0.01)
    eso_c.internals()
    planner = CooperativePlanner(mb.arm, "ep")
    planner.step(0.01, np.array([0.0, 0.0, -0.8]), np.zeros(3), np.array([0.0, 0.0, -1.0]), np.eye(3), np.zeros(3),
                 np.asarray(mb.arm.home_pos_arm_m, float))
    from firmware_profiles.world import Sphere, World
    from flightsvc.control import make_safety_filter
    from flightsvc.control.safety import with_safety

    q1 = load_profile("quad_1kg")
    world = World((Sphere(0.6, 0.0, -1.0, 0.3), Sphere(0.0, 0.8, -1.0, 0.3)))
    near = VehicleState.hover_at([0.0, 0.0, -1.0])
    for c in ("smc_backstepping", "lqi"):
        ctrl = with_safety(make_controller(c, q1), make_safety_filter("cbf", q1, world=world))
        ctrl.reset(near, Reference.hold([1.0, 1.0, -1.0]))
        ctrl.step(near, Reference.hold([1.0, 1.0, -1.0]), 0.01)
    from simplant.hil.bridge import HilBridge, HilConfig

    bridge = HilBridge(HilConfig(profile="px4_sih_quadx"))
    bridge.sensor_frame()
    casadi.join()
    for name in ("crazyflie21", "px4_sih_quadx"):
        prof = load_profile(name)
        state = VehicleState.hover_at([0.0, 0.0, -1.0])
        ref = Reference.hold([0.1, 0.0, -1.0])
        for c in _CASADI:
            ctrl = make_controller(c, prof)
            ctrl.reset(state, ref)
            ctrl.step(state, ref, 0.01)
    dt = time.monotonic() - t0
    if verbose:
        print(f"warm-up: compiled kernels ready in {dt:.1f} s")
    return dt


if __name__ == "__main__":
    warm_up()
    sys.exit(0)
