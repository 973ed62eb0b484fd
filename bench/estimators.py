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


def run(name: str, params: dict, drop: float = 0.0) -> dict:
    est = make_estimator("kalman" if name.startswith("kalman") else name, **params)
    events = list(helix_flight(duration_s=20.0, seed=7, drop=drop))
    cost_ns = []
    ep, ev = [], []
    for e in events:
        t0 = time.perf_counter_ns()
        if e.kind == "imu":
            est.on_imu(e.t_us, *e.data)
        else:
            est.on_pose(e.t_us, *e.data)
        s = est.estimate(e.t_us)
        cost_ns.append(time.perf_counter_ns() - t0)
        if s is not None and e.t_us > 2_000_000 and e.kind == "imu":
            ep.append(s.pos_ned_m - e.truth_pos_ned_m)
            ev.append(s.vel_ned_m_s - e.truth_vel_ned_m_s)
    c = np.array(cost_ns[200:]) / 1e3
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
    print(f"{'estimator':<14} {'p50 us':>8} {'p99 us':>8} {'pos RMSE m':>11} {'vel RMSE m/s':>13}")
    for name, r in rows.items():
        print(f"{name:<14} {r['p50_us']:8.1f} {r['p99_us']:8.1f} {r['pos_rmse_m']:11.4f} {r['vel_rmse_m_s']:13.4f}")
    print("raw mocap position noise: 0.0173 m (3D RMSE of 0.010 m per axis)")
    for name, r in rows.items():
        print(f"{name}_update_p99_us: {r['p99_us']:.1f} us")
        print(f"{name}_pos_rmse_m: {r['pos_rmse_m']:.4f} m")
        print(f"{name}_vel_rmse_m_s: {r['vel_rmse_m_s']:.4f} m/s")
    worst = max(r["p99_us"] for r in rows.values())
    print(f"estimator_update_p99_us: {worst:.1f} us")


if __name__ == "__main__":
    main()
