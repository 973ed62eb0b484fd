#!/usr/bin/env python3
"""ESO aerial-manipulator paper, Table IV: Monte Carlo of the base position error under Table III noises and
low / middle / high inertia uncertainty (+-5 / 10 / 20 %), as a campaign (flightsvc.campaign).

MARKED AS A STAND-IN: the paper's experiment 1 flies its ESO-based controller on the quadcopter + moving
Delta arm with a 1.2 kg swinging payload.  Until that arm and controller land (the aerial-manipulator issue),
this flies the same protocol on the FIXED-arm ``manipulator_base`` profile (4.6 kg, arm carried as fixed
mass) with the ``eso`` estimator feeding the controller (default ``lqi``; ``--controller`` takes any spec):
each run starts hovering at 1 m (``initial_state``: the vehicle is released at the nominal hover thrust, so
the drawn mass shows as a small initial sag the controller removes) and holds the base there for
``--duration`` s (the paper's experiment length is not given: 20 s).

Protocol, per the paper:

* Table III measurement noises, zero-mean Gaussian: position 0.010 m, velocity 0.010 m/s, attitude
  0.0175 rad, angular velocity 0.0175 rad/s (simplant ``--sensor-noise``; the profile's values too);
* inertia uncertainty, uniform within +-5 / 10 / 20 % of the nominal values: the true plant's mass and
  each principal moment of inertia drawn independently per run (the paper says "inertia uncertainties"
  without listing the parameters; mass and I_xx, I_yy, I_zz are what its model has); the controller and
  estimator keep the nominal profile;
* ``--runs`` stochastic runs per level (paper: 1000).

e_B is the base position error |p - p_d| (truth).  The paper does not say how its mean and sd pool time and
runs; we print both readings: ``*_mean_err_m`` = mean over all samples (= the mean of the per-run means,
equal lengths), ``*_sd_err_m`` = sd over all samples pooled (from each run's mean and RMS error), and
``*_sd_run_mean_m`` = sd of the per-run mean errors across runs.

    python scripts/replicate_eso_montecarlo.py --runs 1000 --out eso_mc [--workers 2] [--engine dask ...]
"""

# test-args: --runs 1 --duration 3 --workers 2
from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from flightsvc.campaign import Campaign, Draw, Fly, Group, Vary, load_results, run_campaign

PAPER = {"low": (0.009, 0.004), "middle": (0.016, 0.008), "high": (0.024, 0.018)}
LEVEL_PCT = {"low": 5.0, "middle": 10.0, "high": 20.0}
TABLE_III_NOISE = {"pos_m": 0.010, "vel_m_s": 0.010, "att_rad": 0.0175, "gyro_rad_s": 0.0175}


def campaign(runs: int, duration_s: float, controller: str, seed: int = 0) -> Campaign:
    groups = tuple(Group(level, Vary(mass=Draw("uniform", pct), inertia=Draw("uniform", pct),
                                     sensor_noise=TABLE_III_NOISE))
                   for level, pct in LEVEL_PCT.items())
    return Campaign(name="eso_table4_fixed_arm", runs=runs, seed=seed,
                    metrics=("mean_err_m", "rmse_3d_m", "max_err_m"), diverged_m=2.0,
                    fly=Fly(profile="manipulator_base", controller=controller, estimator="eso",
                            trajectory="hover", duration_s=duration_s, initial_state="pos_ned_m=0/0/-1"),
                    groups=groups)


def level_stats(rows: list[dict]) -> dict[str, float]:
    ok = [r for r in rows if r["status"] == "ok"]
    means = np.array([r["mean_err_m"] for r in ok])
    rms = np.array([r["rmse_3d_m"] for r in ok])
    if not len(ok):
        return {"mean": math.nan, "sd": math.nan, "sd_run": math.nan, "n": 0, "not_ok": len(rows)}
    m = float(means.mean())
    pooled = float(math.sqrt(max(float(np.mean(rms ** 2)) - m * m, 0.0)))
    sd_run = float(means.std(ddof=1)) if len(ok) > 1 else math.nan
    return {"mean": m, "sd": pooled, "sd_run": sd_run, "n": len(ok), "not_ok": len(rows) - len(ok)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=1000, help="stochastic runs per uncertainty level (paper: 1000)")
    p.add_argument("--out", default=None, help="campaign directory (default: temporary; rerun to resume)")
    p.add_argument("--duration", type=float, default=20.0, help="hover seconds per run (default 20)")
    p.add_argument("--controller", default="lqi", help="controller spec fed by the eso estimator (default lqi)")
    p.add_argument("--engine", choices=["local", "dask"], default="local")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--address", default=None, help="existing Dask scheduler (dask engine)")
    a = p.parse_args()
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="eso_mc_"))
    c = campaign(a.runs, a.duration, a.controller)
    res = run_campaign(c, out, engine=a.engine, workers=a.workers, address=a.address)
    rows = load_results(out)
    print("setup: fixed-arm manipulator_base + eso estimator (stand-in for the paper's moving arm)")
    print(f"controller: {a.controller}")
    print(f"runs_per_level: {a.runs}")
    for level in LEVEL_PCT:
        s = level_stats([r for r in rows if r["group"] == level])
        pm, psd = PAPER[level]
        print(f"{level}_mean_err_m: {s['mean']:.4f}")
        print(f"{level}_sd_err_m: {s['sd']:.4f}")
        print(f"{level}_sd_run_mean_m: {s['sd_run']:.4f}")
        print(f"{level}_not_ok: {s['not_ok']}")
        print(f"paper_{level}_mean_err_m: {pm:.3f}")
        print(f"paper_{level}_sd_err_m: {psd:.3f}")
    print(f"campaign_runs_per_min: {res['runs_per_min']:.1f}")
    print(f"results: {out}")
    return 0 if all(r["status"] == "ok" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
