"""Per-controller step time (the pure ``controller.step`` call) and trajectory sampling time.

Run: ``python bench/controller_step.py [--profile quad_1p25kg] [--steps 20000] [--trajectory spiral]
[--reference]``.
States are the reference plus seeded noise (position 5 cm, velocity 5 cm/s, attitude 0.05 rad, rates
0.1 rad/s), so every branch of the controllers runs with realistic numbers.  Prints ``name: value unit``
lines; the headline (last line) is the worst p99 of pid/lqr/lqi (target <= 50 us).  ``--reference`` also times
the readable laws (``impl="reference"``, what the compiled kernels are tested equal to): not a target, not in
the headline.
Timing uses ``time.perf_counter_ns`` (benchmark only; the controllers never read a clock).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from firmware_profiles import load_profile
from firmware_profiles.frames import euler_to_quat
from flightsvc.control import CONTROLLERS, make_controller
from flightsvc.control.base import VehicleState
from flightsvc.trajectories import make_trajectory


def _inputs(traj, steps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    dt = traj.duration_s / steps
    out = []
    for k in range(steps):
        ref = traj.sample(k * dt)
        roll, pitch, dyaw = rng.normal(0.0, 0.05, 3)
        st = VehicleState(ref.t_us, ref.pos_ned_m + rng.normal(0.0, 0.05, 3),
                          ref.vel_ned_m_s + rng.normal(0.0, 0.05, 3),
                          euler_to_quat(roll, pitch, ref.yaw_rad + dyaw), rng.normal(0.0, 0.1, 3))
        out.append((st, ref))
    return out


def _percentiles(ns: list[int]) -> tuple[float, float]:
    a = np.asarray(ns, dtype=float) / 1000.0
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profile", default="quad_1p25kg")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--trajectory", default="spiral")
    ap.add_argument("--reference", action="store_true", help="also time impl=reference (not a target)")
    args = ap.parse_args()
    profile = load_profile(args.profile)
    traj = make_trajectory(args.trajectory, [0.0, 0.0, -1.0])
    inputs = _inputs(traj, args.steps)
    dt_s = 0.01
    worst = 0.0
    # laws that ask for a reference preview (the MPCs) are timed over a flight's problems by their own benches
    # (bench/mpc_step.py, bench/nmpc_step.py, bench/ssa_mpc_step.py)
    cases = [(name, {}) for name in CONTROLLERS if getattr(CONTROLLERS[name], "preview", None) is None]
    if args.reference:
        cases += [(name, {"impl": "reference"}) for name in ("pid", "lqr", "lqi")]
    for name, params in cases:
        c = make_controller(name, profile, **params)
        c.reset(*inputs[0])
        for st, ref in inputs[:500]:  # warm-up (numba dispatch, caches)
            c.step(st, ref, dt_s)
        c.reset(*inputs[0])
        ns = []
        clock = time.perf_counter_ns
        for st, ref in inputs:
            t0 = clock()
            c.step(st, ref, dt_s)
            ns.append(clock() - t0)
        p50, p99 = _percentiles(ns)
        label = name + ("_reference" if params else "")
        print(f"{label}_step_p50_us: {p50:.1f} us")
        print(f"{label}_step_p99_us: {p99:.1f} us")
        if name in ("pid", "lqr", "lqi") and not params:
            worst = max(worst, p99)
    ns = []
    clock = time.perf_counter_ns
    for k in range(args.steps):
        t = k * traj.duration_s / args.steps
        t0 = clock()
        traj.sample(t)
        ns.append(clock() - t0)
    p50, p99 = _percentiles(ns)
    print(f"trajectory_{args.trajectory}_sample_p50_us: {p50:.1f} us")
    print(f"trajectory_{args.trajectory}_sample_p99_us: {p99:.1f} us")
    print(f"controller_step_p99_us_worst_pid_lqr_lqi: {worst:.1f} us")


if __name__ == "__main__":
    main()
