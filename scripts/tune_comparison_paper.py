#!/usr/bin/env python3
"""PID / LQR / LQI comparison paper: GA tuning of each controller on the paper's line + spiral fitness
(``flightsvc campaign tune``), then the paper's four tables flown with the tuned parameters beside the
hand-tuned ones.

Tuning, per the paper ("Controller Tuning"): MATLAB's ``ga`` on an RMSE cost, from a random initial
population, the best gains reintroduced as a seed candidate; the controllers "were defined on the 3D line
trajectory, then further tuned on the spiral".  Here: one GA run per controller whose fitness is the mean
RMSE 3D over the line and the spiral (``flightsvc.campaign.tune``: the paper's GA settings -- crossover
fraction 0.8, the hand-tuned parameters as the seed candidate; its default search spaces), each population
flown as parallel lockstep flights.  The paper gives no population size or generation count; ours are
``--population`` x ``--iterations`` (default 16 x 8).  The paper's fitness also weighs the attitude error
(a 6-DoF RMSE); ours is the position RMSE 3D its tables report.

The tables reuse ``scripts/replicate_comparison_paper.py`` (its cases, the paper's numbers and its table
layout); the flights here run on the in-process memory link through ``flightsvc.campaign`` (the same stack
as its UDP flights, in lockstep), ``--runs`` seeds each (the rose with wind: the paper averaged 5).

    python scripts/tune_comparison_paper.py --runs 5 --out tune_out [--controllers pid,lqr,lqi] [--workers 2]
"""

# test-args: --runs 1 --quick --controllers lqi --population 3 --iterations 1 --cases line --workers 2
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

from flightsvc.campaign import Campaign, Fly, load_results, run_campaign
from flightsvc.campaign.engines import make_engine
from flightsvc.campaign.tune import TuneSpec, tune

HERE = Path(__file__).resolve().parent


def _replication() -> Any:
    spec = importlib.util.spec_from_file_location("replicate_comparison_paper", HERE / "replicate_comparison_paper.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


rep = _replication()
PROFILE = rep.PROFILE
QUICK_START = "pos_ned_m=0/0/-1.5"
"""--quick (the tests): start hovering at 1.5 m instead of the replication's takeoff to 1.5 m (cheaper)."""
METRICS = ("rmse_x_m", "rmse_y_m", "rmse_z_m", "rmse_3d_m", "curvature_peaks", "step_p50_us", "step_p99_us",
           "max_err_m")


def fly_case(case: str, controller: str, runs: int, quick: bool, out: Path, engine: Any) -> dict[str, Any]:
    """One table cell: ``runs`` seeds of ``case`` with ``controller``, averaged as the replication does."""
    dur = rep.QUICK_DURATION_S[case] if quick else None
    c = Campaign(name=f"{case}", runs=runs, seed=1,
                 metrics=METRICS, diverged_m=10.0,
                 fly=Fly(profile=PROFILE, controller=controller, trajectory=rep.CASES[case], duration_s=dur,
                         altitude_m=1.5, disturbance="paper_wind" if case == "rose_wind" else "",
                         initial_state=QUICK_START if quick else ""))
    run_campaign(c, out, engine=engine, progress=None)
    from flightsvc.campaign.spec import expand

    ids = {r["run_id"] for r in expand(c)}
    rows = [r for r in load_results(out) if r["run_id"] in ids]
    per = []
    for r in rows:
        ok = r["status"] == "ok"
        per.append({**{k: (r[k] if ok else None) for k in rep.KEYS}, "peaks": r["curvature_peaks"] if ok else None,
                    "completed": ok, "step_p50_us": r["step_p50_us"], "step_p99_us": r["step_p99_us"],
                    "compute_s": (r["step_p50_us"] * 1e-6 * 100.0 * (dur or 30.0)
                                  if ok and math.isfinite(r["step_p50_us"]) else None),
                    "wall_s": r["duration_s"], "result": r["status"]})
    return rep._mean(per) if per else {}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5, help="seeds per table cell (the paper averaged 5 with wind)")
    p.add_argument("--out", default=None, help="output directory (default: temporary; rerun to resume)")
    p.add_argument("--controllers", default="pid,lqr,lqi")
    p.add_argument("--population", type=int, default=None, help="GA population (default 16)")
    p.add_argument("--iterations", type=int, default=None, help="GA generations (default 8)")
    p.add_argument("--seed", type=int, default=0, help="GA seed")
    p.add_argument("--quick", action="store_true", help="shortened flights (the tests)")
    p.add_argument("--cases", default=",".join(rep.CASES), help="tables to fly (default: all four)")
    p.add_argument("--engine", choices=["local", "dask"], default="local")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--address", default=None)
    a = p.parse_args()
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="tune_paper_"))
    out.mkdir(parents=True, exist_ok=True)
    controllers = [c.strip() for c in a.controllers.split(",") if c.strip()]
    cases = [c.strip() for c in a.cases.split(",") if c.strip()]
    bad = [c for c in cases if c not in rep.CASES]
    if bad:
        p.error(f"unknown case(s) {bad}; expected {', '.join(rep.CASES)}")
    line_t, spiral_t = ("line:time_s=2", "spiral:time_s=2") if a.quick else ("line", "spiral")
    tuned: dict[str, Any] = {}
    for ctrl in controllers:
        c = Campaign(name=f"tune_{ctrl}", runs=1, seed=a.seed, metrics=("rmse_3d_m", "max_err_m"), diverged_m=10.0,
                     fly=Fly(profile=PROFILE, controller=ctrl, trajectory=line_t, altitude_m=1.5,
                             duration_s=None, initial_state=QUICK_START if a.quick else ""))
        t = TuneSpec(method="ga", metric="rmse_3d_m", seed=a.seed, trajectories=(line_t, spiral_t))
        t = dataclasses.replace(t, **{k: v for k, v in (("population", a.population),
                                                        ("iterations", a.iterations)) if v is not None})
        res = tune(c, t, out / f"tune_{ctrl}", engine=a.engine, workers=a.workers, address=a.address)
        tuned[ctrl] = res
        print(f"{ctrl}_fitness_hand_m: {res.x0_f:.4f}")
        print(f"{ctrl}_fitness_tuned_m: {res.f:.4f}")
        print(f"{ctrl}_tuned_flights: {res.flights}")
        print(f"{ctrl}_tuned_spec: {res.spec}")
    engine = make_engine(a.engine, workers=a.workers, address=a.address)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    try:
        for case in cases:
            results[case] = {}
            for ctrl in controllers:
                for label, spec in ((ctrl, ctrl), (f"{ctrl}_tuned", tuned[ctrl].spec)):
                    results[case][label] = fly_case(case, spec, a.runs, a.quick, out / "tables", engine)
                    v = results[case][label].get("rmse_3d_m")
                    print(f"{case}_{label}_rmse_3d_m: {v:.4f}" if isinstance(v, float) else f"{case}_{label}_rmse_3d_m: N/A")
    finally:
        engine.close()
    cols = [x for c in controllers for x in (c, f"{c}_tuned")]
    md = rep.table(results, cols, a.runs)
    (out / "tuned_tables.md").write_text(md + "\n")
    (out / "tuned_tables.json").write_text(json.dumps({"ours": results, "paper": rep.PAPER,
                                                       "tuned": {c: tuned[c].spec for c in controllers}},
                                                      indent=2, default=str))
    print(md, file=sys.stderr)
    print(f"written: {out / 'tuned_tables.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
