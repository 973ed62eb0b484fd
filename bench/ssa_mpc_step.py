"""Step time of the SSA-MPC-SMC cascades (``control/ssa_mpc_smc.py``) and of the ``smc`` baseline, and
optionally one realtime flight per variant.

Run: ``python bench/ssa_mpc_step.py [--steps 1000] [--realtime [--realtime-s 20]] [--variants a,b]``.
States are the seed's spiral plus seeded noise (position 5 cm, velocity 5 cm/s, attitude 0.05 rad, rates
0.1 rad/s), the reference preview the controllers ask for, dt 0.01 s.  Prints ``name: value unit`` lines: the
p50 / p99 of ``step`` per controller (smc, qp, pso, ga, ssa), wall clock, and the p99 of the step's CPU time
(``time.thread_time_ns``: what the step costs without the time another process held the CPU, a figure that
survives a loaded machine); the headline (last line) is
``ssa_mpc_step_p99_us`` (target <= 2000 us on this machine: the population of 20 over 50 iterations, 1220
horizon evaluations per step).  ``--realtime``: one 100 Hz flight per variant with the realtime clock over UDP
(a simplant process) on the spiral, printing the missed deadlines (``FollowResult.missed_deadlines``) and the
steps; before the headline.  Timing uses ``time.perf_counter_ns`` (the controllers never read a clock).  The
1-minute load average is printed before and after (timings under load are upper bounds).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from firmware_profiles import load_profile
from firmware_profiles.frames import euler_to_quat
from flightsvc.control import make_controller
from flightsvc.control.base import VehicleState, sample_preview
from flightsvc.trajectories import make_trajectory

VARIANTS = ("smc", "qp_mpc_smc", "pso_mpc_smc", "ga_mpc_smc", "ssa_mpc_smc")


def _inputs(traj, steps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(steps):
        t = 0.01 * k
        ref = traj.sample(t)
        roll, pitch, dyaw = rng.normal(0.0, 0.05, 3)
        st = VehicleState(ref.t_us, ref.pos_ned_m + rng.normal(0.0, 0.05, 3), ref.vel_ned_m_s + rng.normal(0.0, 0.05, 3),
                          euler_to_quat(roll, pitch, ref.yaw_rad + dyaw), rng.normal(0.0, 0.1, 3))
        out.append((t, st, ref))
    return out


def step_times(name: str, profile, traj, inputs) -> tuple[float, float, float]:
    c = make_controller(name, profile)
    req = getattr(c, "preview", None)
    pv = [sample_preview(traj, t, req) if req else None for t, _, _ in inputs]

    def one(i: int) -> None:
        _, st, ref = inputs[i]
        if pv[i] is None:
            c.step(st, ref, 0.01)
        else:
            c.step(st, ref, 0.01, preview=pv[i])

    c.reset(inputs[0][1], inputs[0][2])
    for i in range(min(100, len(inputs))):  # warm-up (numba dispatch)
        one(i)
    c.reset(inputs[0][1], inputs[0][2])
    ns, cpu_ns = [], []
    clock, cpu = time.perf_counter_ns, time.thread_time_ns
    for i in range(len(inputs)):
        t0, c0 = clock(), cpu()
        one(i)
        cpu_ns.append(cpu() - c0)
        ns.append(clock() - t0)
    a = np.asarray(ns, dtype=float) / 1000.0
    return (float(np.percentile(a, 50)), float(np.percentile(a, 99)),
            float(np.percentile(np.asarray(cpu_ns, dtype=float) / 1000.0, 99)))


async def realtime_flight(name: str, seconds: float) -> tuple[int, int]:
    from flightsvc.api import FlightService

    log = Path(tempfile.mkdtemp(prefix="ssa_rt_")) / f"{name}.mcap"
    async with FlightService.simulate(profile="quad_1p44kg", clock="realtime", link="udp", log=log) as svc:
        await svc.takeoff(2.0)
        r = await svc.follow("ssa_spiral:ramp_s=6", controller=name, duration_s=seconds, rate_hz=100.0)
        await svc.land()
    return int(r.missed_deadlines), int(r.steps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--realtime", action="store_true", help="also one realtime UDP flight per variant")
    ap.add_argument("--realtime-s", type=float, default=20.0)
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help="comma-separated subset of " + ", ".join(VARIANTS) + " (the headline needs ssa_mpc_smc)")
    args = ap.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    bad = sorted(set(variants) - set(VARIANTS))
    if bad or not variants:
        raise SystemExit(f"ssa_mpc_step: unknown variant(s) {', '.join(bad) or '(none)'}; valid: {', '.join(VARIANTS)}")
    print(f"load_avg_1min_before: {os.getloadavg()[0]:.2f}")
    profile = load_profile("quad_1p44kg")
    traj = make_trajectory("ssa_spiral:ramp_s=6", [0.0, 0.0, -2.0])
    inputs = _inputs(traj, args.steps)
    res = {}
    for name in variants:
        res[name] = step_times(name, profile, traj, inputs)
        print(f"{name}_step_p50_us: {res[name][0]:.1f} us")
        print(f"{name}_step_p99_us: {res[name][1]:.1f} us")
        print(f"{name}_step_cpu_p99_us: {res[name][2]:.1f} us")
    for name in ("ga_mpc_smc", "pso_mpc_smc"):
        if name in res and "ssa_mpc_smc" in res:
            print(f"{name.split('_')[0]}_over_ssa_step_p50: {res[name][0] / res['ssa_mpc_smc'][0]:.3f}")
    if args.realtime:
        for name in variants:
            missed, steps = asyncio.run(realtime_flight(name, args.realtime_s))
            print(f"{name}_realtime_missed_deadlines: {missed} of {steps + missed}")
    print(f"load_avg_1min_after: {os.getloadavg()[0]:.2f}")
    if "ssa_mpc_smc" in res:
        print(f"ssa_mpc_step_p99_us: {res['ssa_mpc_smc'][1]:.1f} us")


if __name__ == "__main__":
    main()
