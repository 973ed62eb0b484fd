"""Estimator update cost and accuracy on a fixed seeded synthetic helix flight.

Prints a table, then `name: value unit` lines; the headline (worst p99 update cost) last.
Run: python bench/estimators.py
"""

from __future__ import annotations

import time

import numpy as np

from flightsvc.estimation import make_estimator
from flightsvc.estimation.synthetic import helix_flight

CASES = [
    ("vehicle", {}),
    ("kalman", {}),
    ("kalman_fd", {"velocity": "finite_difference"}),
    ("eso", {}),
]


STEP_US = 10_000  # the service's 100 Hz control step


def run(name: str, params: dict, drop: float = 0.0) -> dict:
    """Per control step (10 ms): feed every telemetry sample that arrived in the step, then ask for the
    estimate at the step time -- what the service's runner pays per step.  Telemetry as the service gets
    it from simplant: HIGHRES_IMU at 50 Hz, the position (LOCAL_POSITION_NED) at the 100 Hz control rate."""
    est = make_estimator("kalman" if name.startswith("kalman") else name, **params)
    events = list(helix_flight(duration_s=20.0, seed=7, drop=drop, imu_hz=50.0, pose_hz=100.0))
    cost_ns = []
    ep, ev = [], []
    i = 0
    t_step = STEP_US
    while i < len(events):
        t0 = time.perf_counter_ns()
        while i < len(events) and events[i].t_us <= t_step:
            e = events[i]
            if e.kind == "imu":
                est.on_imu(e.t_us, *e.data)
            else:
                est.on_pose(e.t_us, *e.data)
            i += 1
        s = est.estimate(t_step)
        cost_ns.append(time.perf_counter_ns() - t0)
        last = events[i - 1]  # truth is known at the sample times: compare when one falls on the step
        if s is not None and t_step > 2_000_000 and last.t_us == t_step:
            ep.append(s.pos_ned_m - last.truth_pos_ned_m)
            ev.append(s.vel_ned_m_s - last.truth_vel_ned_m_s)
        t_step += STEP_US
    c = np.array(cost_ns[100:]) / 1e3
    return {
        "p50_us": float(np.percentile(c, 50)),
        "p99_us": float(np.percentile(c, 99)),
        "pos_rmse_m": float(np.sqrt(np.mean(np.sum(np.square(ep), axis=1)))),
        "vel_rmse_m_s": float(np.sqrt(np.mean(np.sum(np.square(ev), axis=1)))),
    }


def main() -> None:
    rows = {}
    for name, params in CASES:
        rows[name] = run(name, params)
    rows["kalman_drop30"] = run("kalman", {}, drop=0.3)
    print("cost per 10 ms control step (50 Hz IMU + 100 Hz position fed, one estimate); error vs truth")
    print(f"{'estimator':<14} {'p50 us':>8} {'p99 us':>8} {'pos RMSE m':>11} {'vel RMSE m/s':>13}")
    for name, r in rows.items():
        print(f"{name:<14} {r['p50_us']:8.1f} {r['p99_us']:8.1f} {r['pos_rmse_m']:11.4f} {r['vel_rmse_m_s']:13.4f}")
    print("raw mocap position noise: 0.0173 m (3D RMSE of 0.010 m per axis)")
    for name, r in rows.items():
        print(f"{name}_step_p99_us: {r['p99_us']:.1f} us")
        print(f"{name}_pos_rmse_m: {r['pos_rmse_m']:.4f} m")
        print(f"{name}_vel_rmse_m_s: {r['vel_rmse_m_s']:.4f} m/s")
    worst = max(r["p99_us"] for n, r in rows.items() if n in ("vehicle", "kalman", "eso", "kalman_drop30"))
    print(f"estimator_step_p99_us: {worst:.1f} us")


if __name__ == "__main__":
    main()
