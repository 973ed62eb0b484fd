#!/usr/bin/env python3
"""Replicate the PID / LQR / LQI / MPC comparison paper on the embedded simulator (quad_1p25kg, lockstep).

Flies the paper's three trajectories (3D line, upward spiral, rose petal) without wind, and the rose petal
with the paper's wind (Gaussian speed and direction with AR(1) smoothing) averaged over 5 seeds, with the
PID, LQR, LQI, MPC and MPC-I (the paper's proposed fifth controller: MPC with integral action) controllers;
prints our table beside the paper's (RMSE x, y, z, 3D; curvature peaks; computation time per step; control
effort: RMS rate of the commanded thrust and torques) and writes it as Markdown and JSON.
``docs/replication_comparison_paper.md`` explains the differences.

    python scripts/replicate_comparison_paper.py [--out DIR] [--seeds 5] [--controllers pid,lqr,lqi,mpc,mpci]
    python scripts/replicate_comparison_paper.py --quick     # shortened flights, one seed (the tests)
"""

# test-args: --quick --controllers lqi,mpci
from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from flightsvc.analysis import analyze
from flightsvc.api import FlightService
from flightsvc.errors import FlightServiceError

PROFILE = "quad_1p25kg"

# The paper's tables (RMSE in m, "time" = whole MATLAB simulation run time in s, peaks = curvature peaks).
# MPC-I (mpci) is the paper's future work: no paper values.
PAPER: dict[str, dict[str, dict[str, float | None]]] = {
    "line": {
        "pid": {"rmse_3d_m": 0.360, "rmse_x_m": 0.330, "rmse_y_m": 0.143, "rmse_z_m": 0.014, "peaks": 20, "time_s": 0.013},
        "lqr": {"rmse_3d_m": 0.702, "rmse_x_m": 0.041, "rmse_y_m": 0.034, "rmse_z_m": 0.700, "peaks": 1, "time_s": 0.012},
        "lqi": {"rmse_3d_m": 0.704, "rmse_x_m": 0.022, "rmse_y_m": 0.033, "rmse_z_m": 0.702, "peaks": 2, "time_s": 0.023},
        "mpc": {"rmse_3d_m": 0.716, "rmse_x_m": 0.106, "rmse_y_m": 0.096, "rmse_z_m": 0.702, "peaks": 2, "time_s": 0.470},
    },
    "spiral": {
        "pid": {"rmse_3d_m": 0.301, "rmse_x_m": 0.106, "rmse_y_m": 0.282, "rmse_z_m": 0.006, "peaks": 43, "time_s": 0.017},
        "lqr": {"rmse_3d_m": 0.307, "rmse_x_m": 0.177, "rmse_y_m": 0.156, "rmse_z_m": 0.198, "peaks": 1, "time_s": 0.015},
        "lqi": {"rmse_3d_m": 0.234, "rmse_x_m": 0.044, "rmse_y_m": 0.115, "rmse_z_m": 0.199, "peaks": 2, "time_s": 0.021},
        "mpc": {"rmse_3d_m": 0.343, "rmse_x_m": 0.181, "rmse_y_m": 0.209, "rmse_z_m": 0.203, "peaks": 1, "time_s": 1.183},
    },
    "rose": {
        "pid": {"rmse_3d_m": None, "rmse_x_m": None, "rmse_y_m": None, "rmse_z_m": None, "peaks": 48, "time_s": None},
        "lqr": {"rmse_3d_m": 0.114, "rmse_x_m": 0.088, "rmse_y_m": 0.071, "rmse_z_m": 0.014, "peaks": 6, "time_s": 0.021},
        "lqi": {"rmse_3d_m": 0.056, "rmse_x_m": 0.022, "rmse_y_m": 0.050, "rmse_z_m": 0.015, "peaks": 5, "time_s": 0.022},
        "mpc": {"rmse_3d_m": 0.147, "rmse_x_m": 0.101, "rmse_y_m": 0.105, "rmse_z_m": 0.019, "peaks": 3, "time_s": 1.193},
    },
    "rose_wind": {
        "pid": {"rmse_3d_m": None, "rmse_x_m": None, "rmse_y_m": None, "rmse_z_m": None, "peaks": None, "time_s": None},
        "lqr": {"rmse_3d_m": 0.816, "rmse_x_m": 0.797, "rmse_y_m": 0.170, "rmse_z_m": 0.17, "peaks": None, "time_s": None},
        "lqi": {"rmse_3d_m": 0.167, "rmse_x_m": 0.149, "rmse_y_m": 0.073, "rmse_z_m": 0.015, "peaks": None, "time_s": None},
        "mpc": {"rmse_3d_m": 0.330, "rmse_x_m": 0.311, "rmse_y_m": 0.110, "rmse_z_m": 0.019, "peaks": None, "time_s": None},
    },
}
CASES = {"line": "line", "spiral": "spiral", "rose": "rose", "rose_wind": "rose"}
QUICK_DURATION_S = {"line": 4.0, "spiral": 6.0, "rose": 6.0, "rose_wind": 6.0}
KEYS = ("rmse_x_m", "rmse_y_m", "rmse_z_m", "rmse_3d_m")


async def fly_one(case: str, controller: str, seed: int, log: Path, duration_s: float | None) -> dict[str, Any]:
    wind = f"paper_wind:seed={seed}" if case == "rose_wind" else None
    t0 = time.monotonic()
    async with FlightService.simulate(profile=PROFILE, clock="lockstep", wind=wind, seed=seed, log=log) as svc:
        await svc.takeoff(1.5)
        result = await svc.follow(CASES[case], controller=controller, duration_s=duration_s)
        await svc.land()
    m = analyze(log)
    steps = max(int(result.steps), 1)
    return {**{k: m[k] for k in KEYS}, "peaks": m["curvature_peaks"], "completed": bool(m["completed"]),
            "step_p50_us": m["step_p50_us"], "step_p99_us": m["step_p99_us"],
            "compute_s": float(m["step_p50_us"] or 0.0) * 1e-6 * steps, "wall_s": time.monotonic() - t0,
            "thrust_rate_rms_n_s": m.get("thrust_rate_rms_n_s"), "torque_rate_rms_nm_s": m.get("torque_rate_rms_nm_s"),
            "result": result.reason}


def _mean(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k in rows[0]:
        vals = [r[k] for r in rows]
        if all(isinstance(v, bool) for v in vals):
            out[k] = all(vals)
        elif all(isinstance(v, (int, float)) and v is not None for v in vals):
            out[k] = sum(vals) / len(vals)
        else:
            out[k] = vals[0]
    return out


def _f(v: Any, nd: int = 3) -> str:
    if v is None:
        return "N/A"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.1f}" if nd == 0 else f"{v:.{nd}f}"
    return str(v)


def table(results: dict[str, dict[str, dict[str, Any]]], controllers: list[str], seeds: int) -> str:
    lines = [f"# Comparison paper replication on `{PROFILE}` (simplant, lockstep)", "",
             "Ours vs the paper's (in parentheses).  RMSE in m over the trajectory segment; peaks = curvature "
             "peaks of the flown path; compute = controller time over the run (ours: p50 step x steps) vs the "
             "paper's whole MATLAB simulation time; step p50 / p99 = the controller's compute time per 10 ms "
             "step; thrust / torque rate = RMS rate of change of the commanded thrust (N/s) and torques (N m/s), "
             f"the control effort.  Rose with wind: mean of {seeds} seed(s).", ""]
    for case, per_ctrl in results.items():
        lines += [f"## {case}", "", "| metric | " + " | ".join(controllers) + " |",
                  "|---|" + "---|" * len(controllers)]
        for k, label in (("rmse_3d_m", "RMSE 3D (m)"), ("rmse_x_m", "RMSE x (m)"), ("rmse_y_m", "RMSE y (m)"),
                         ("rmse_z_m", "RMSE z (m)"), ("peaks", "curvature peaks"), ("compute_s", "compute (s)"),
                         ("step_p50_us", "step p50 (us)"), ("step_p99_us", "step p99 (us)"),
                         ("thrust_rate_rms_n_s", "thrust rate RMS (N/s)"),
                         ("torque_rate_rms_nm_s", "torque rate RMS (N m/s)"), ("completed", "completed")):
            row = []
            for c in controllers:
                ours = per_ctrl.get(c, {}).get(k)
                pk = {"compute_s": "time_s"}.get(k, k)
                paper = PAPER[case].get(c, {}).get(pk, "") if pk in ("rmse_3d_m", "rmse_x_m", "rmse_y_m", "rmse_z_m",
                                                                     "peaks", "time_s") else ""
                nd = 0 if k == "peaks" else 1 if k in ("step_p50_us", "step_p99_us", "thrust_rate_rms_n_s") else 3
                ours_s = str(int(ours)) if k == "peaks" and isinstance(ours, (int, float)) and float(ours).is_integer() \
                    else _f(ours, nd)
                row.append(ours_s + (f" ({_f(paper)})" if paper != "" else ""))
            lines.append(f"| {label} | " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


async def main(args: argparse.Namespace) -> int:
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    seeds = 1 if args.quick else args.seeds
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="replication_"))
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for case in CASES:
        results[case] = {}
        for c in controllers:
            runs = []
            for seed in range(1, (seeds if case == "rose_wind" else 1) + 1):
                log = out / f"{case}_{c}_s{seed}.mcap"
                duration = QUICK_DURATION_S[case] if args.quick else None
                try:
                    runs.append(await fly_one(case, c, seed, log, duration))
                except FlightServiceError as e:
                    print(f"{case}/{c}/seed {seed}: {e}", file=sys.stderr)
                    runs.append({**dict.fromkeys(KEYS), "peaks": None, "completed": False, "step_p50_us": None,
                                 "step_p99_us": None, "compute_s": None, "wall_s": None,
                                 "thrust_rate_rms_n_s": None, "torque_rate_rms_nm_s": None, "result": str(e)})
                r = runs[-1]
                print(f"{case:<10} {c:<4} seed {seed}: rmse_3d {_f(r['rmse_3d_m'])} m, peaks {_f(r['peaks'])}, "
                      f"step p50 {_f(r['step_p50_us'], 1)} us, thrust rate {_f(r['thrust_rate_rms_n_s'], 1)} N/s, "
                      f"{r['result']}", flush=True)
            results[case][c] = _mean(runs)
    md = table(results, controllers, seeds)
    (out / "replication.md").write_text(md + "\n")
    (out / "replication.json").write_text(json.dumps({"ours": results, "paper": PAPER}, indent=2))
    print(md)
    print(f"written: {out / 'replication.md'}")
    ok = all(r.get("completed") for case in results.values() for r in case.values())
    return 0 if ok else 1


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None, help="output directory (default: a new temporary directory)")
    p.add_argument("--seeds", type=int, default=5, help="wind seeds for the rose with wind (paper: 5)")
    p.add_argument("--controllers", default="pid,lqr,lqi,mpc,mpci")
    p.add_argument("--quick", action="store_true", help="shortened flights and one seed (for the tests)")
    try:
        sys.exit(asyncio.run(main(p.parse_args())))
    except FlightServiceError as e:
        print(f"replicate_comparison_paper: error: {e}", file=sys.stderr)
        sys.exit(2)
