#!/usr/bin/env python3
"""Replicate the SSA-MPC-SMC paper's simulation on the embedded simulator (quad_1p44kg, lockstep, memory link).

The seed's scenario: the spiral x = 20 sin 0.2t, y = 20 - 20 cos 0.2t, z = t, psi = 0.2t (``ssa_spiral``,
no ramp, placed with its own origin), the vehicle starting at eta(0) = (0, 5, 0, 0, 0, 0) (held there in the
air until OFFBOARD: the paper's z = 0 is placed ALTITUDE_M above the ground), 70 s at 0.01 s, the
time-varying disturbance F_d from 10 s to 60 s (``ssa_schedule``) and parameter uncertainty (the true m, Ix,
Iy, Iz scaled by 1 +- 10 % and 1 +- 20 % while the controllers keep the profile's: two of the 16 sign
combinations per level, all + and all -).

Flies SSA-MPC-SMC, SMC and the seed's NMPC baseline (``nmpc_full``) (and GA/PSO/QP-MPC-SMC under F_d) and compares the rolling optimizers on MPC problems
recorded in the first case's SSA flight: compute time per solve relative to SSA, final cost relative to OSQP's exact QP
optimum, best cost per iteration.  Writes a Markdown table, a JSON file and PNG plots into --out; prints one
``name: value`` line per figure.

    python scripts/replicate_ssa_paper.py [--duration 70] [--out DIR]
"""

# test-args: --duration 2 --quick
from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from firmware_profiles import load_profile
from flightsvc.analysis import analyze, load
from flightsvc.api import FlightService
from flightsvc.control.ssa_mpc_smc import MpcProblem, MpcSmc, QpSolver, horizon_cost
from flightsvc.trajectories import make_trajectory

PROFILE = "quad_1p44kg"
ALTITUDE_M = 5.0
ORIGIN = (0.0, 0.0, -ALTITUDE_M)
TRAJ = f"ssa_spiral:ramp_s=0,origin_ned_m={ORIGIN[0]:g}/{ORIGIN[1]:g}/{ORIGIN[2]:g}"
DIST = "ssa_schedule"
CASES = {  # name -> (disturbance, uncertainty)
    "nominal": (None, None),
    "fd": (DIST, None),
    "fd_unc+10": (DIST, "mass=1.1,inertia=1.1/1.1/1.1"),
    "fd_unc-10": (DIST, "mass=0.9,inertia=0.9/0.9/0.9"),
    "fd_unc+20": (DIST, "mass=1.2,inertia=1.2/1.2/1.2"),
    "fd_unc-20": (DIST, "mass=0.8,inertia=0.8/0.8/0.8"),
    # the seed's F_d with its torques at 40 %: quad_1p44kg's yaw authority is 0.23 N m, the seed's yaw
    # disturbance torque 0.5 N m (not rejectable by any controller on this airframe)
    "fd_t40": (DIST + ":torque_scale=0.4", None),
    "fd_t40_unc+20": (DIST + ":torque_scale=0.4", "mass=1.2,inertia=1.2/1.2/1.2"),
    "fd_t40_unc-20": (DIST + ":torque_scale=0.4", "mass=0.8,inertia=0.8/0.8/0.8"),
    # a scenario this airframe can reject: the seed's forces, its torques at 20 % (yaw 0.1 N m, 43 % of the
    # authority; roll/pitch 0.1 N m)
    "fd_t20": (DIST + ":torque_scale=0.2", None),
    "fd_t20_unc+20": (DIST + ":torque_scale=0.2", "mass=1.2,inertia=1.2/1.2/1.2"),
    "fd_t20_unc-20": (DIST + ":torque_scale=0.2", "mass=0.8,inertia=0.8/0.8/0.8"),
}
CONTROLLERS = ("ssa_mpc_smc", "smc", "nmpc_full")
"""The seed's comparison: the cascade, SMC alone, the full-model NMPC (control/nmpc_full.py)."""


def paper_offset_ned() -> np.ndarray:
    """The paper's (0, 5, 0) in our NED, through the trajectory's own frame mapping: the paper's y axis is
    where the spiral is at a half turn (x = 0, y = 40, z = 5 pi) minus its climb."""
    tr = make_trajectory(TRAJ, np.zeros(3), 0.0, None)
    t_half = math.pi / 0.2
    p0 = np.asarray(tr.sample(0.0).pos_ned_m, float)
    up = np.asarray(tr.sample(1.0).pos_ned_m, float) - np.asarray(tr.sample(0.0).pos_ned_m, float)
    up = np.array([0.0, 0.0, up[2]])  # the climb per second (1 m/s: z = t)
    y_axis = (np.asarray(tr.sample(t_half).pos_ned_m, float) - p0 - up * t_half) / 40.0
    return p0 + 5.0 * y_axis


class Recorder(MpcSmc):
    """ssa_mpc_smc that keeps every ``every``-th MPC problem (for the optimizer comparison)."""

    every = 50

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.problems: list[MpcProblem] = []
        self._n = 0

    def solve(self, p: MpcProblem):  # type: ignore[override]
        self._n += 1
        if self._n % self.every == 0:
            self.problems.append(p)
        return super().solve(p)


def series(log_path: Path) -> dict[str, np.ndarray]:
    """Truth and reference on the reference's time base: t, pos, ref pos, yaw, ref yaw."""
    lg = load(log_path)
    ref, tru = lg.reference, lg.truth if lg.truth is not None else lg.position
    t = ref.t_s
    tt = tru.t_s
    pos = np.column_stack([np.interp(t, tt, tru["pos_ned_m"][:, i]) for i in range(3)])
    out = {"t": t, "pos": pos, "ref": ref["pos_ned_m"]}
    if "q_frd2ned" in tru and "yaw_rad" in ref:
        q = tru["q_frd2ned"]
        yaw = np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))
        out["yaw_err"] = np.angle(np.exp(1j * (np.interp(t, tt, np.unwrap(yaw)) - ref["yaw_rad"])))
    return out


async def fly(controller: Any, case: str, duration_s: float, out: Path) -> dict[str, Any]:
    dist, unc = CASES[case]
    name = controller if isinstance(controller, str) else controller.name
    log = out / f"{name}_{case}.mcap"
    start = paper_offset_ned()
    yaw0 = float(make_trajectory(TRAJ, np.zeros(3), 0.0, None).sample(0.0).yaw_rad)  # the paper's psi(0) = psi_d(0)
    init = f"pos_ned_m={start[0]:.6f}/{start[1]:.6f}/{start[2]:.6f},euler_rad=0/0/{yaw0:.6f}"
    t0 = time.monotonic()
    async with FlightService.simulate(profile=PROFILE, clock="lockstep", link="memory", log=log, disturbance=dist,
                                      uncertainty=unc, initial_state=init) as svc:
        result = await svc.follow(TRAJ, controller=controller, duration_s=duration_s)
    m = analyze(log)
    s = series(log)
    row = {"controller": name, "case": case, "rmse_3d_m": m["rmse_3d_m"], "max_err_m": m["max_err_m"],
           "step_p50_us": m.get("step_p50_us"), "step_p99_us": m.get("step_p99_us"), "result": result.reason,
           "wall_s": time.monotonic() - t0}
    if "yaw_err" in s:
        row["yaw_rmse_rad"] = float(np.sqrt(np.mean(s["yaw_err"] ** 2)))
    row["_series"] = s
    return row


def compare_optimizers(problems: list[MpcProblem], population: int, iterations: int) -> dict[str, Any]:
    from flightsvc.control._kernels.ssa_mpc import solve_compiled

    qp = QpSolver(problems[0].n_p, problems[0].n_c)
    res: dict[str, Any] = {m: {"t_us": [], "ratio": [], "hist": []} for m in ("ssa", "ga", "pso")}
    for k, p in enumerate(problems):
        x_qp, _, _ = qp.solve(p)
        f_qp = float(horizon_cost(x_qp[None, :], p)[0])
        lo, hi = p.box()
        for m in res:
            solve_compiled(m, p, lo, hi, np.zeros(lo.shape), population, iterations, k)  # compiled, warm
            t = time.perf_counter()
            _x, f, hist = solve_compiled(m, p, lo, hi, np.zeros(lo.shape), population, iterations, k)
            res[m]["t_us"].append((time.perf_counter() - t) * 1e6)
            res[m]["ratio"].append(f / max(f_qp, 1e-12))
            res[m]["hist"].append(np.asarray(hist) / max(f_qp, 1e-12))
    summary: dict[str, Any] = {}
    for m, r in res.items():
        summary[m] = {"solve_median_us": statistics.median(r["t_us"]), "cost_ratio_median": statistics.median(r["ratio"]),
                      "cost_ratio_p90": float(np.percentile(r["ratio"], 90)),
                      "history_median": np.median(np.array(r["hist"]), axis=0).tolist()}
    return summary


def plots(rows: list[dict[str, Any]], opt: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fd = [r for r in rows if r["case"] == "fd"]
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    if fd:
        s = fd[0]["_series"]
        ax.plot(s["ref"][:, 0], -s["ref"][:, 1], -s["ref"][:, 2], "k--", label="reference")
    for r in fd:
        s = r["_series"]
        ax.plot(s["pos"][:, 0], -s["pos"][:, 1], -s["pos"][:, 2], label=r["controller"])
    ax.set_xlabel("north (m)")
    ax.set_ylabel("west (m)")
    ax.set_zlabel("up (m)")
    ax.legend()
    fig.savefig(out / "paths_3d.png", dpi=90)
    plt.close(fig)
    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for r in fd:
        s = r["_series"]
        axs[0].plot(s["t"] - s["t"][0], np.linalg.norm(s["pos"] - s["ref"], axis=1), label=r["controller"])
        if "yaw_err" in s:
            axs[1].plot(s["t"] - s["t"][0], s["yaw_err"], label=r["controller"])
    axs[0].set_ylabel("|position error| (m)")
    axs[1].set_ylabel("yaw error (rad)")
    axs[1].set_xlabel("t (s)")
    axs[0].legend()
    fig.savefig(out / "errors_fd.png", dpi=90)
    plt.close(fig)
    if opt:
        fig, ax = plt.subplots(figsize=(6, 4))
        for m, r in opt.items():
            ax.semilogy(np.arange(1, len(r["history_median"]) + 1), r["history_median"], label=m)
        ax.set_xlabel("iteration")
        ax.set_ylabel("best cost / QP optimum (median)")
        ax.legend()
        fig.savefig(out / "optimizer_convergence.png", dpi=90)
        plt.close(fig)


def table(rows: list[dict[str, Any]], opt: dict[str, Any]) -> str:
    lines = [f"# SSA-MPC-SMC paper replication on `{PROFILE}` (simplant, lockstep, memory link)", "",
             "| controller | case | RMSE 3D (m) | max (m) | yaw RMSE (rad) | step p99 (us) |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['controller']} | {r['case']} | {r['rmse_3d_m']:.3f} | {r['max_err_m']:.3f} | "
                     f"{r.get('yaw_rmse_rad', float('nan')):.3f} | {r.get('step_p99_us') or float('nan'):.0f} |")
    if opt:
        lines += ["", "| optimizer | solve median (us) | time / SSA | final cost / QP (median, p90) |", "|---|---|---|---|"]
        for m, r in opt.items():
            lines.append(f"| {m} | {r['solve_median_us']:.0f} | {r['solve_median_us'] / opt['ssa']['solve_median_us']:.2f} "
                         f"| {r['cost_ratio_median']:.3f}, {r['cost_ratio_p90']:.3f} |")
    return "\n".join(lines) + "\n"


async def main_async(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="ssa_paper_"))
    out.mkdir(parents=True, exist_ok=True)
    prof = load_profile(PROFILE)
    cases = ["fd"] if args.quick else (args.cases.split(",") if args.cases else list(CASES))
    bad = sorted(set(cases) - set(CASES))
    if bad:
        raise SystemExit(f"unknown case(s) {', '.join(bad)}; valid: {', '.join(CASES)}")
    rows: list[dict[str, Any]] = []
    rec = Recorder(prof)
    if args.quick:
        rec.every = 20
    for case in cases:
        for ctrl in CONTROLLERS:
            c: Any = rec if (ctrl == "ssa_mpc_smc" and case == cases[0]) else ctrl
            rows.append(await fly(c, case, args.duration, out))
    if not args.quick and not args.no_variants:
        for ctrl in ("ga_mpc_smc", "pso_mpc_smc", "qp_mpc_smc"):
            rows.append(await fly(ctrl, "fd", args.duration, out))
    opt = compare_optimizers(rec.problems, 20, 50) if rec.problems else {}
    (out / "replication_ssa_paper.md").write_text(table(rows, opt))
    (out / "replication_ssa_paper.json").write_text(json.dumps(
        {"rows": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows], "optimizers": opt}, indent=1))
    plots(rows, opt, out)
    print(table(rows, opt))
    by = {(r["controller"], r["case"]): r for r in rows}
    for ctrl in ("ssa_mpc_smc", "smc", "ga_mpc_smc", "pso_mpc_smc", "qp_mpc_smc"):
        if (ctrl, "fd") in by:
            print(f"{ctrl}_rmse_3d_m: {by[(ctrl, 'fd')]['rmse_3d_m']:.4f}")
    if ("nmpc_full", "fd") in by:
        print(f"nmpc_rmse_3d_m: {by[('nmpc_full', 'fd')]['rmse_3d_m']:.4f}")
    for case in cases:
        if ("ssa_mpc_smc", case) in by and ("smc", case) in by:
            print(f"ssa_below_smc_{case}: {by[('ssa_mpc_smc', case)]['rmse_3d_m'] < by[('smc', case)]['rmse_3d_m']}")
    if opt:
        for m in ("ga", "pso"):
            print(f"{m}_time_ratio: {opt[m]['solve_median_us'] / opt['ssa']['solve_median_us']:.3f}")
        for m in ("ssa", "ga", "pso"):
            print(f"{m}_cost_over_qp: {opt[m]['cost_ratio_median']:.4f}")
    print(f"out: {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=70.0, help="flight length, s (the seed: 70)")
    ap.add_argument("--out", default=None, help="output directory (default: a temporary one)")
    ap.add_argument("--cases", default=None, help=f"comma-separated subset of {', '.join(CASES)}")
    ap.add_argument("--no-variants", action="store_true", help="skip the GA/PSO/QP-MPC-SMC flights under F_d")
    ap.add_argument("--quick", action="store_true", help="F_d only, SSA-MPC-SMC, SMC and NMPC (the tests)")
    return asyncio.run(main_async(ap.parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
