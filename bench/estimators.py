"""Estimator update cost and accuracy on a fixed seeded synthetic helix flight.

Prints a table, then `name: value unit` lines; the headline (worst p99 update cost over every case) last.
Run: python bench/estimators.py [--repeat N] [--reference]  (--reference: also filterpy's update and the
readable impl="reference" filters; not targets)

Each case is flown N times (default 3) on a fresh estimator; the table gives the median of the runs' p50
and p99 and the best run's p99 (the machine is shared: the best run is the least disturbed one).  The
`*_step_p99_us` lines and the headline are the medians.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from flightsvc.estimation import make_estimator
from flightsvc.estimation.synthetic import helix_flight

CASES: list[tuple[str, str, dict[str, Any], float]] = [
    ("vehicle", "vehicle", {}, 0.0),
    ("kalman", "kalman", {}, 0.0),
    ("kalman_fd", "kalman", {"velocity": "finite_difference"}, 0.0),  # window sized from the noise
    ("kalman_fd2", "kalman", {"velocity": "finite_difference", "fd_window_s": 0.0}, 0.0),  # two-point
    ("eso", "eso", {}, 0.0),
    ("kalman_drop30", "kalman", {}, 0.3),
]
# --reference adds filterpy's own update and the readable filters (impl="reference"; what the compiled ones are
# tested equal to): not targets, not in the headline
REFERENCES = [("kalman_filterpy", "kalman", {"update": "filterpy"}, 0.0),
              ("kalman_reference", "kalman", {"impl": "reference"}, 0.0),
              ("eso_reference", "eso", {"impl": "reference"}, 0.0)]

STEP_US = 10_000  # the service's 100 Hz control step


def run(kind: str, params: dict[str, Any], drop: float = 0.0) -> dict[str, float]:
    """Per control step (10 ms): feed every telemetry sample that arrived in the step, then ask for the
    estimate at the step time -- what the service's runner pays per step.  Telemetry as the service gets
    it from simplant: HIGHRES_IMU at 50 Hz, the position (LOCAL_POSITION_NED) at the 100 Hz control rate."""
    est = make_estimator(kind, **params)
    flight = list(helix_flight(duration_s=20.0, seed=7, drop=drop, imu_hz=50.0, pose_hz=100.0))
    # the events as plain tuples and the estimator's methods bound once: the timer sees the estimator
    on_imu, on_pose, estimate = est.on_imu, est.on_pose, est.estimate
    events = [(e.t_us, on_imu if e.kind == "imu" else on_pose, e.data[0], e.data[1]) for e in flight]
    clock = time.perf_counter_ns
    cost_ns = []
    ep, ev = [], []
    i = 0
    n = len(events)
    t_step = STEP_US
    while i < n:
        t0 = clock()
        while i < n and events[i][0] <= t_step:
            t_us, feed, a, b = events[i]
            feed(t_us, a, b)
            i += 1
        s = estimate(t_step)
        cost_ns.append(clock() - t0)
        last = flight[i - 1]  # truth is known at the sample times: compare when one falls on the step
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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per case (median and best reported)")
    ap.add_argument("--reference", action="store_true",
                    help="also time kalman update=filterpy and the impl=reference filters (not targets)")
    args = ap.parse_args()
    cases = CASES + (REFERENCES if args.reference else [])
    runs: dict[str, list[dict[str, float]]] = {name: [] for name, *_ in cases}
    for _ in range(max(1, args.repeat)):  # interleaved, so that a noisy spell hits every case alike
        for name, kind, params, drop in cases:
            runs[name].append(run(kind, params, drop))
    rows = {}
    for name, rs in runs.items():
        rows[name] = {
            "p50_us": statistics.median(r["p50_us"] for r in rs),
            "p99_us": statistics.median(r["p99_us"] for r in rs),
            "p99_best_us": min(r["p99_us"] for r in rs),
            "pos_rmse_m": rs[0]["pos_rmse_m"],  # deterministic: the same in every run
            "vel_rmse_m_s": rs[0]["vel_rmse_m_s"],
        }
    print(f"cost per 10 ms control step (50 Hz IMU + 100 Hz position fed, one estimate), median of "
          f"{len(next(iter(runs.values())))} runs; error vs truth")
    print(f"{'estimator':<16} {'p50 us':>8} {'p99 us':>8} {'best p99':>9} {'pos RMSE m':>11} {'vel RMSE m/s':>13}")
    for name, r in rows.items():
        print(f"{name:<16} {r['p50_us']:8.1f} {r['p99_us']:8.1f} {r['p99_best_us']:9.1f} {r['pos_rmse_m']:11.4f} "
              f"{r['vel_rmse_m_s']:13.4f}")
    print("raw mocap position noise: 0.0173 m (3D RMSE of 0.010 m per axis)")
    for name, r in rows.items():
        print(f"{name}_step_p99_us: {r['p99_us']:.1f} us")
        print(f"{name}_pos_rmse_m: {r['pos_rmse_m']:.4f} m")
        print(f"{name}_vel_rmse_m_s: {r['vel_rmse_m_s']:.4f} m/s")
    worst = max(r["p99_us"] for n, r in rows.items() if n not in {c[0] for c in REFERENCES})
    print(f"estimator_step_p99_us: {worst:.1f} us")


if __name__ == "__main__":
    main()
