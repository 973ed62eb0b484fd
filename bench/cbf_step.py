"""Step time of the ``cbf`` safety filter (issue 14) and of smc_backstepping + cbf.

Run: ``python bench/cbf_step.py [--steps 3000] [--runs 3]``.

Cases (seeded states around the obstacles, most of them with the barrier active, so the correction or the QP
runs): the filter alone (``CbfFilter.safe_force``) with one sphere and the paper's closed form
(``solver=closed_form,ecbf=false``; target <= 30 us), with ten spheres and the default QP (OSQP: ten h1 rows
+ ten ECBF rows + the input box; target <= 300 us), then the controller + filter step
(``Filtered(smc_backstepping, cbf)``, one sphere, default filter) as the headline ``smc_cbf_step_p99_us``
(last line).  Each case: p99 of each run, the median over the runs.  Prints ``name: value unit`` lines.
Timing uses ``time.perf_counter_ns`` (benchmark only).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from firmware_profiles import load_profile
from firmware_profiles.frames import GRAVITY_M_S2, euler_to_quat
from firmware_profiles.world import Sphere, World
from flightsvc.control import make_controller, make_safety_filter
from flightsvc.control.base import Reference, VehicleState
from flightsvc.control.safety import with_safety


def _states(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(p, v, F_norm): 1.0-1.6 m from the origin sphere's centre, flying at it at 0.5-1.5 m/s."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        p = np.array([0.0, 0.0, -2.0]) + d * rng.uniform(1.0, 1.6)
        v = -d * rng.uniform(0.5, 1.5) + rng.normal(0.0, 0.2, 3)
        F = np.array([0.0, 0.0, -GRAVITY_M_S2]) + rng.normal(0.0, 2.0, 3)
        out.append((p, v, F))
    return out


def _p99(f, args_list) -> tuple[float, float]:
    ns = []
    for a in args_list:
        t0 = time.perf_counter_ns()
        f(*a)
        ns.append(time.perf_counter_ns() - t0)
    us = np.asarray(ns, dtype=float) / 1000.0
    return float(np.percentile(us, 50)), float(np.percentile(us, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    prof = load_profile("quad_1kg")
    one = World((Sphere(0.0, 0.0, -2.0, 0.5),))
    rng = np.random.default_rng(7)
    others = [Sphere(*(np.array([0.0, 0.0, -2.0]) + rng.uniform(-3.0, 3.0, 3)), 0.3) for _ in range(9)]
    ten = World((Sphere(0.0, 0.0, -2.0, 0.5), *others))
    results: dict[str, list[tuple[float, float]]] = {"cbf_closed_form_1": [], "cbf_qp_10": [], "smc_step": [],
                                                     "smc_cbf_step": []}
    active = {}
    for run in range(args.runs):
        states = _states(args.steps, seed=run)
        f1 = make_safety_filter("cbf:solver=closed_form,ecbf=false,margin_m=0", prof, world=one)
        results["cbf_closed_form_1"].append(_p99(f1.safe_force, states))
        active["cbf_closed_form_1"] = f1.acted_steps / args.steps
        f10 = make_safety_filter("cbf", prof, world=ten)
        f10.bind(make_controller("smc_backstepping", prof))
        f10.safe_force(*states[0])  # the QP set up once (per row count), outside the timing
        f10.acted_steps = 0
        results["cbf_qp_10"].append(_p99(f10.safe_force, states))
        active["cbf_qp_10"] = f10.acted_steps / args.steps
        # controller (+ filter) steps on states near the sphere with a reference beyond it
        steps = []
        for p, v, _ in states:
            st = VehicleState(0, p, v, euler_to_quat(*rng.normal(0.0, 0.05, 3)), rng.normal(0.0, 0.1, 3))
            ref = Reference(0, -p * np.array([1.0, 1.0, 0.0]) + np.array([0, 0, -2.0]), -v, np.zeros(3))
            steps.append((st, ref, 0.01))
        bare = make_controller("smc_backstepping", prof)
        bare.reset(*steps[0][:2])
        results["smc_step"].append(_p99(bare.step, steps))
        pair = with_safety(make_controller("smc_backstepping", prof), make_safety_filter("cbf", prof, world=one))
        pair.reset(*steps[0][:2])
        pair.step(*steps[0])
        pair.safety.acted_steps = 0
        results["smc_cbf_step"].append(_p99(pair.step, steps))
        active["smc_cbf_step"] = pair.safety.acted_steps / args.steps
    for key, unit_name in (("cbf_closed_form_1", "cbf_closed_form_1_obstacle"), ("cbf_qp_10", "cbf_qp_10_obstacles"),
                           ("smc_step", "smc_step"), ("smc_cbf_step", "smc_cbf_step")):
        p50 = float(np.median([r[0] for r in results[key]]))
        p99 = float(np.median([r[1] for r in results[key]]))
        if key in active:
            print(f"{unit_name}_active_share: {active[key]:.2f}")
        print(f"{unit_name}_p50_us: {p50:.1f} us")
        if key != "smc_cbf_step":
            print(f"{unit_name}_p99_us: {p99:.1f} us")
    print(f"smc_cbf_step_p99_us: {float(np.median([r[1] for r in results['smc_cbf_step']])):.1f} us")


if __name__ == "__main__":
    main()
