"""Aerial-manipulator benchmarks (issue 15): physics with the Delta arm vs arm-less, the cooperative
planner's E-P QP step, and the eso_so3 controller step.

Run: ``python bench/manipulator.py [--seconds 10] [--steps 3000]``.  Prints ``name: value unit`` lines, the
headline last: ``eso_so3_step_p99_us``.  Targets (issue 15): physics with the arm >= 50 % of arm-less, the
E-P QP step p99 <= 200 us (``planner_ep_qp_p99_us``: the QP solve of eq. 70; the planner's whole step, with
Lemma 2 and the inverse kinematics, is ``planner_ep_step_*``; OSQP beside it for comparison), the eso_so3
step p99 <= 50 us.  The load average is printed first (every figure under load is an upper bound).  Timing uses ``time.perf_counter`` (benchmark
only); on a loaded machine every figure is an upper bound.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from firmware_profiles import load_profile
from firmware_profiles.frames import euler_to_quat, quat_to_dcm
from flightsvc.control.base import Reference, VehicleState
from flightsvc.control.eso_so3 import EsoSo3
from flightsvc.planning import CooperativePlanner
from simplant.physics import rigid_body as rb
from simplant.physics.plant import PlantSim

FRAME_STEPS = 10


def physics_steps_per_s(profile, arm: bool, seconds: float) -> float:
    sim = PlantSim(profile, arm=arm, seed=1)
    u = sim.hover_command() * 1.001
    w = rb.rotor_speed_for_command(u, sim.params)
    sim.set_state(pos_ned_m=[0.0, 0.0, -50.0], rotor_speed_rad_s=[w] * sim.n_rotors)
    sim.set_motor_commands([u] * sim.n_rotors)
    sim.step(FRAME_STEPS)  # compile / load the cache
    frames = int(seconds * 1000 / FRAME_STEPS)
    times = []
    for _ in range(3):  # the median of three (the VM pauses now and then)
        t0 = time.perf_counter()
        for _ in range(frames):
            sim.step(FRAME_STEPS)
        times.append(time.perf_counter() - t0)
    return frames * FRAME_STEPS / float(np.median(times))


def planner_steps_us(profile, n: int, solver: str = "compiled", qp_only: bool = False) -> np.ndarray:
    """The E-P planner's whole step (qp_only: its QP solve, eq. 70, alone) along a moving target, us."""
    pl = CooperativePlanner(profile.arm, "ep", origin_ned_m=(0, 0, -1), solver=solver)
    if qp_only:
        solve = pl._solve_qp

        def timed(*a):
            t0 = time.perf_counter_ns()
            r = solve(*a)
            qp_us.append((time.perf_counter_ns() - t0) / 1000.0)
            return r

        qp_us: list[float] = []
        pl._solve_qp = timed
    p_ee = np.asarray(profile.arm.home_pos_arm_m, float)
    p = np.array([0.0, 0.0, -1.0])
    out = np.empty(n)
    for k in range(n):
        t = k * 0.01
        R = quat_to_dcm(euler_to_quat(0.02 * math.sin(t), 0.02 * math.cos(t), 0.1))
        target = pl.p_ee_world(p, R, p_ee) + 0.05 * np.array([math.sin(0.5 * t), math.cos(0.5 * t) - 1, 0.0])
        t0 = time.perf_counter_ns()
        st = pl.step(0.01, target, np.zeros(3), p, R, np.array([0.01, -0.02, 0.0]), p_ee)
        out[k] = (time.perf_counter_ns() - t0) / 1000.0
        p, p_ee = st.p_d_ned_m, st.p_ee_d_arm_m
    return np.asarray(qp_us) if qp_only else out


def eso_so3_steps_us(profile, n: int) -> np.ndarray:
    c = EsoSo3(profile)
    rng = np.random.default_rng(1)
    ref = Reference.hold([0.0, 0.0, -1.0])
    out = np.empty(n)
    for k in range(n):
        s = VehicleState(k * 10_000, np.array([0.0, 0.0, -1.0]) + 0.01 * rng.standard_normal(3),
                         0.01 * rng.standard_normal(3), euler_to_quat(*(0.01 * rng.standard_normal(3))),
                         0.02 * rng.standard_normal(3))
        t0 = time.perf_counter_ns()
        c.step(s, ref, 0.01)
        out[k] = (time.perf_counter_ns() - t0) / 1000.0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="sim seconds per physics run")
    ap.add_argument("--steps", type=int, default=3000, help="planner / controller steps")
    args = ap.parse_args()
    prof = load_profile("manipulator_base")
    print(f"load_average_1min: {os.getloadavg()[0]:.1f}")
    with_arm = physics_steps_per_s(prof, True, args.seconds)
    without = physics_steps_per_s(prof, False, args.seconds)
    print(f"physics_steps_per_s_arm: {with_arm:.0f} steps/s")
    print(f"physics_steps_per_s_armless: {without:.0f} steps/s")
    print(f"physics_arm_share_pct: {100.0 * with_arm / without:.1f} %")
    pl = planner_steps_us(prof, args.steps)[50:]
    print(f"planner_ep_step_p50_us: {np.percentile(pl, 50):.1f} us")
    print(f"planner_ep_step_p99_us: {np.percentile(pl, 99):.1f} us")
    qo = planner_steps_us(prof, args.steps, "osqp", qp_only=True)[50:]
    print(f"planner_ep_qp_osqp_p50_us: {np.percentile(qo, 50):.1f} us")
    print(f"planner_ep_qp_osqp_p99_us: {np.percentile(qo, 99):.1f} us")
    qp = planner_steps_us(prof, args.steps, qp_only=True)[50:]
    print(f"planner_ep_qp_p50_us: {np.percentile(qp, 50):.1f} us")
    print(f"planner_ep_qp_p99_us: {np.percentile(qp, 99):.1f} us")
    es = eso_so3_steps_us(prof, args.steps)[50:]
    print(f"eso_so3_step_p50_us: {np.percentile(es, 50):.1f} us")
    print(f"eso_so3_step_p99_us: {np.percentile(es, 99):.1f} us")


if __name__ == "__main__":
    main()
