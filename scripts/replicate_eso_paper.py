#!/usr/bin/env python3
"""ESO aerial-manipulator paper, Sec. VII: its three experiments in simplant (manipulator_base with the Delta
arm as real dynamics), with Table III's measurement noises, over the in-process memory link.

1. Disturbance rejection: the base holds its position while the arm swings the 1.2 kg payload
   (x_E^D = A sin(4 t): period 0.5 pi s; A = 0.06 m, inside Table II's +-0.08 m); ``eso_so3`` (told the
   payload) against the PX4 baseline (``px4``: simplant's onboard PX4 cascade flown with position
   setpoints).  Paper: 0.02 m mean / 0.04 m max (real), 0.002 m mean (sim) vs PX4 0.09 / 0.20 m; the ESO's
   D^_v against the true Delta_v (truth channel) with its phase delay (paper ~0.18 s).
2. End-effector stabilization (P-P): the end-effector holds its start point while the base flies the 0.12 m
   circle (``eso_circle``).  Paper: end-effector 0.011 m mean (sd 0.004), base 0.018 m.
3. End-effector tracking (E-P): the end-effector flies the four-petal flower (eq. 73, ``flower``).  Paper:
   0.01 m mean.

Errors are the true positions (truth channel) against the planned base / desired end-effector paths
(analysis/manipulator.py), over the trajectory after ``--settle`` s (each run starts released in hover at 1 m;
the release transient is left out).  Writes ``results.json`` and figures (base and end-effector paths,
errors over time, ESO estimate vs truth) into ``--out``.

    python scripts/replicate_eso_paper.py --out eso_paper            # full: 20 s, 20 s, 100 s
    python scripts/replicate_eso_paper.py --short --out /tmp/eso     # the test's run
"""

# test-args: --short
from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

TABLE_III_NOISE = "pos_m=0.01,vel_m_s=0.01,att_rad=0.0175,gyro_rad_s=0.0175"
PAPER = {"exp1_eso_mean_m": 0.02, "exp1_eso_max_m": 0.04, "exp1_eso_sim_mean_m": 0.002, "exp1_px4_mean_m": 0.09,
         "exp1_px4_max_m": 0.20, "exp1_eso_delay_s": 0.18, "exp2_ee_mean_m": 0.011, "exp2_base_mean_m": 0.018,
         "exp3_ee_mean_m": 0.01}
SWING_AMP_M = 0.06
SWING_W_RAD_S = 4.0  # period 0.5 pi s


async def _fly(log: Path, controller: str, trajectory: str, duration_s: float, payload_kg: float,
               **follow: Any) -> Any:
    from flightsvc.api import FlightService

    svc = FlightService.simulate("manipulator_base", link="memory", log=log, initial_state="pos_ned_m=0/0/-1",
                                 simplant_args=("--arm-payload-kg", str(payload_kg), "--sensor-noise",
                                                TABLE_III_NOISE))
    async with svc:
        return await svc.follow(trajectory, controller, duration_s=duration_s, **follow)


def _errors(log: Path, settle_s: float) -> dict[str, Any]:
    from flightsvc.analysis import load
    from flightsvc.analysis.manipulator import manipulator_errors

    fl = load(str(log), all_topics=True)
    t0, t1 = fl.segment("trajectory")
    e = manipulator_errors(fl, t0 + int(settle_s * 1e6), t1)
    assert e is not None, f"{log}: no /arm records"
    e["log"] = fl
    return e


def _eso_vs_truth(fl: Any, t0_us: int) -> dict[str, Any]:
    """The controller's D^_v (north) against the truth channel's Delta_v: correlation and delay."""
    c, tr = fl.topics.get("/controller"), fl.topics.get("/arm_truth")
    if c is None or tr is None or "delta_v_hat_ned_m_s2" not in c:
        return {}
    m = c.t_us >= t0_us
    t = c.t_us[m]
    est = np.asarray(c["delta_v_hat_ned_m_s2"], float)[m]
    true = np.column_stack([np.interp(t, tr.t_us, np.asarray(tr["delta_v_ned_m_s2"], float)[:, i]) for i in range(3)])
    x, y = est[:, 0] - est[:, 0].mean(), true[:, 0] - true[:, 0].mean()
    dt = float(np.median(np.diff(t))) * 1e-6
    lags = np.arange(0, min(60, len(x) // 2))
    cc = [float(np.dot(x[k:], y[: len(y) - k])) for k in lags]
    k = int(lags[int(np.argmax(cc))])
    corr = float(np.corrcoef(x, y)[0, 1]) if np.std(x) > 0 and np.std(y) > 0 else float("nan")
    return {"t_us": t, "est": est, "true": true, "delay_s": k * dt, "corr_north": corr,
            "true_rms_m_s2": float(np.sqrt(np.mean(y * y))), "est_rms_m_s2": float(np.sqrt(np.mean(x * x)))}


def _plots(out: Path, runs: dict[str, dict[str, Any]], eso: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(2, 3, figsize=(15, 8))
    for j, (key, title) in enumerate((("exp1_eso", "exp. 1: base, eso_so3 vs px4"), ("exp2", "exp. 2 (P-P)"),
                                      ("exp3", "exp. 3 (E-P flower)"))):
        e = runs[key]
        ax = axs[0, j]
        ax.plot(e["p_base_ned_m"][:, 1], e["p_base_ned_m"][:, 0], label="base")
        ax.plot(e["p_base_d_ned_m"][:, 1], e["p_base_d_ned_m"][:, 0], "--", label="base planned")
        if key != "exp1_eso":
            ax.plot(e["p_ee_ned_m"][:, 1], e["p_ee_ned_m"][:, 0], label="end-effector")
            ax.plot(e["p_ee_d_ned_m"][:, 1], e["p_ee_d_ned_m"][:, 0], ":", label="end-effector desired")
        else:
            p = runs["exp1_px4"]
            ax.plot(p["p_base_ned_m"][:, 1], p["p_base_ned_m"][:, 0], label="base (px4)")
        ax.set_title(title)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.axis("equal")
        ax.legend(fontsize=7)
        ax = axs[1, j]
        t = (e["t_us"] - e["t_us"][0]) * 1e-6
        ax.plot(t, e["base_err_m"], label="base error")
        if key == "exp1_eso":
            p = runs["exp1_px4"]
            ax.plot((p["t_us"] - p["t_us"][0]) * 1e-6, p["base_err_m"], label="base error (px4)")
        else:
            ax.plot(t, e["ee_err_m"], label="end-effector error")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("m")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "eso_paper_paths_errors.png", dpi=90)
    plt.close(fig)
    if eso:
        fig, ax = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
        t = (eso["t_us"] - eso["t_us"][0]) * 1e-6
        for i, n in enumerate("NED"):
            ax[i].plot(t, eso["true"][:, i], label=f"Delta_v {n} (truth)")
            ax[i].plot(t, eso["est"][:, i], label=f"ESO estimate {n}")
            ax[i].set_ylabel("m/s^2")
            ax[i].legend(fontsize=7)
        ax[2].set_xlabel("t (s)")
        fig.suptitle(f"exp. 1: position ESO vs the true coupling (delay {eso['delay_s']:.2f} s)")
        fig.savefig(out / "eso_paper_eso_vs_truth.png", dpi=90)
        plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=None, help="output directory (default: a temporary one)")
    ap.add_argument("--short", action="store_true", help="2.5 s flights (the test's run)")
    ap.add_argument("--flower-s", type=float, default=100.0, help="experiment 3's duration (the flower: 100 s)")
    ap.add_argument("--settle", type=float, default=None, help="seconds left out after the start (default 3, short 0.5)")
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="eso_paper_"))
    out.mkdir(parents=True, exist_ok=True)
    d1, d2, d3 = (2.5, 2.5, 2.5) if args.short else (20.0, 20.0, args.flower_s)
    settle = args.settle if args.settle is not None else (0.5 if args.short else 3.0)

    def swing(t_s: float) -> np.ndarray:
        return np.array([SWING_AMP_M * math.sin(SWING_W_RAD_S * t_s), 0.0, -0.22])

    flights = {
        "exp1_eso": ("eso_so3:payload_kg=1.2", f"hover:time_s={d1}", d1, 1.2, {"arm_path": swing}),
        "exp1_px4": ("px4", f"hover:time_s={d1}", d1, 1.2, {"arm_path": swing}),
        "exp2": ("eso_so3", "eso_circle", d2, 0.0, {"planner": "pp"}),
        "exp3": ("eso_so3", f"hover:time_s={d3}", d3, 0.0, {"end_effector": "flower", "planner": "ep"}),
    }
    runs: dict[str, dict[str, Any]] = {}
    for key, (ctrl, traj, dur, payload, kw) in flights.items():
        log = out / f"{key}.mcap"
        res = asyncio.run(_fly(log, ctrl, traj, dur, payload, **kw))
        if not res.completed:
            print(f"{key}: flight did not complete: {res.reason} {res.detail}", file=sys.stderr)
            return 1
        runs[key] = _errors(log, settle)
    fl = runs["exp1_eso"]["log"]
    t0, _ = fl.segment("trajectory")
    eso = _eso_vs_truth(fl, t0 + int(settle * 1e6))
    r: dict[str, Any] = {}
    for key in ("exp1_eso", "exp1_px4"):
        r[f"{key}_mean_m"] = float(np.mean(runs[key]["base_err_m"]))
        r[f"{key}_max_m"] = float(np.max(runs[key]["base_err_m"]))
    r["exp1_ratio_px4_over_eso"] = r["exp1_px4_mean_m"] / r["exp1_eso_mean_m"]
    if eso:
        r.update({"exp1_eso_delay_s": eso["delay_s"], "exp1_eso_corr_north": eso["corr_north"],
                  "exp1_delta_v_true_rms_m_s2": eso["true_rms_m_s2"]})
    for key in ("exp2", "exp3"):
        e = runs[key]
        r[f"{key}_ee_mean_m"] = float(np.mean(e["ee_err_m"]))
        r[f"{key}_ee_sd_m"] = float(np.std(e["ee_err_m"]))
        r[f"{key}_ee_max_m"] = float(np.max(e["ee_err_m"]))
        r[f"{key}_base_mean_m"] = float(np.mean(e["base_err_m"]))
    r["durations_s"] = [d1, d2, d3]
    r["settle_s"] = settle
    r["paper"] = PAPER
    _plots(out, runs, eso)
    (out / "results.json").write_text(json.dumps(r, indent=2))
    for k, v in r.items():
        if isinstance(v, float):
            print(f"{k}: {v:.4f}")
    print(f"figures and results.json in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
