"""NMPC step time over a real trajectory's sequence of problems (warm starts as in flight).

Run: ``python bench/nmpc_step.py [--profile crazyflie21] [--trajectory helix] [--seconds 20] [--runs 3]
[--qp hpipm]``.  The ``nmpc`` controller (RTI, compiled) flies the trajectory in closed loop on its own
model (the paper's equations, RK4 at 1 ms, plus seeded pose noise of 1 mm / 0.5 deg), stepped at 100 Hz
with the runner's preview, so each step solves the problem the flight would.  The timed call is the whole
``controller.step`` (frames, warm-start shift, the compiled RTI, the command).  Per run: p50/p99 of the wall
time (``perf_counter``) and p99 of the thread's CPU time (``thread_time``: what the step costs when the two
CPUs are shared with other work); the headline (last line) is the median over runs of the wall p99.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from firmware_profiles import load_profile
from firmware_profiles.frames import euler_flu_nwu_to_frd_ned, euler_to_quat, nwu_rows_to_ned
from flightsvc.control import make_controller
from flightsvc.control.base import PreviewRequest, VehicleState, sample_preview
from flightsvc.control.nmpc import rk4
from flightsvc.trajectories import make_trajectory


def run(profile_name: str, trajectory: str, seconds: float, qp: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    profile = load_profile(profile_name)
    ctrl = make_controller("nmpc", profile, qp=qp)
    traj = make_trajectory(trajectory, np.array([0.0, 0.0, -1.0]))
    rng = np.random.default_rng(seed)
    m = ctrl.vehicle.mass_kg
    x = np.zeros(9)
    x[2] = 1.0  # NWU: 1 m up
    req: PreviewRequest = ctrl.preview
    wall, cpu = [], []
    steps = round(seconds * 100)
    for k in range(steps):
        t_s = 0.01 * k
        pos = nwu_rows_to_ned(x[None, 0:3])[0] + rng.normal(0.0, 0.001, 3)
        vel = nwu_rows_to_ned(x[None, 3:6])[0] + rng.normal(0.0, 0.005, 3)
        e = np.array(euler_flu_nwu_to_frd_ned(x[6], x[7], x[8])) + rng.normal(0.0, 0.009, 3)
        st = VehicleState(int(t_s * 1e6), pos, vel, euler_to_quat(*e), np.zeros(3))
        ref = traj.sample(t_s)
        pv = sample_preview(traj, t_s, req)
        if k == 0:
            ctrl.reset(st, ref)
        c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
        ctrl.step(st, ref, 0.01, preview=pv)
        wall.append(time.perf_counter_ns() - t0)
        cpu.append(time.thread_time_ns() - c0)
        u = np.asarray(ctrl.solution()[1][0])
        for _ in range(10):
            x = rk4(x, u, 0.001, m, ctrl.t_phi_s, ctrl.t_theta_s)
    return np.asarray(wall[10:], float) / 1000.0, np.asarray(cpu[10:], float) / 1000.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profile", default="crazyflie21")
    ap.add_argument("--trajectory", default="helix")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--qp", default="hpipm", choices=("hpipm", "qrqp"))
    args = ap.parse_args()
    make_controller("nmpc", load_profile(args.profile), qp=args.qp).prepare()  # compile / load outside the timing
    p99s = []
    for r in range(args.runs):
        wall, cpu = run(args.profile, args.trajectory, args.seconds, args.qp, seed=r)
        p99s.append(float(np.percentile(wall, 99)))
        print(f"nmpc_step_run{r}_p50_us: {np.percentile(wall, 50):.0f} us")
        print(f"nmpc_step_run{r}_cpu_p99_us: {np.percentile(cpu, 99):.0f} us")
        print(f"nmpc_step_run{r}_p99_us: {p99s[-1]:.0f} us")
    print(f"nmpc_step_p99_us: {float(np.median(p99s)):.0f} us")


if __name__ == "__main__":
    main()
