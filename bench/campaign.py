#!/usr/bin/env python3
"""Campaign throughput: a fixed campaign of 20 s hover-to-helix runs (crazyflie21, LQI; each run starts
hovering at 1 m -- ``initial_state``, no takeoff -- and flies the 20 s helix, lockstep over the memory link,
metrics from the in-memory log) on the local engine with 1 and with 2 worker processes.

Prints ``name: value unit`` lines, the headline last:

* ``campaign_run_s_1w``: wall seconds per run with one worker (the per-run cost);
* ``campaign_runs_per_min_1w``; ``campaign_scaling_2w`` = runs/min with 2 workers / with 1 (target >= 1.8);
* ``campaign_table4_minutes``: the full ESO Table IV (3000 runs) at the 2-worker rate (target <= 30);
* ``campaign_runs_per_min`` (2 workers; target >= 100).

Each measurement starts from a warmed pool (the driver flies one short run first, the workers fork from
it), so pool start-up is not counted; the median of ``--repeat`` measurements is printed.  The machine's
load average is printed beside (other processes share the 2 CPUs: the figures are only comparable at the
same load).

    python bench/campaign.py [--runs 12] [--repeat 1]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightsvc.campaign import Campaign, Fly, expand
from flightsvc.campaign.engines import LocalEngine

CAMPAIGN = Campaign(name="bench", runs=1, seed=0, metrics=("rmse_3d_m", "max_err_m"),
                    fly=Fly(profile="crazyflie21", controller="lqi", trajectory="helix", duration_s=20.0,
                            initial_state="pos_ned_m=0/0/-1"))


def measure(workers: int, runs: int) -> tuple[float, int]:
    """(wall seconds for ``runs`` runs on a warmed pool of ``workers``, runs not ok)."""
    import dataclasses

    rows = expand(dataclasses.replace(CAMPAIGN, runs=runs + workers, seed=workers))
    warm, rows = rows[:workers], rows[workers:]
    eng = LocalEngine(workers=workers)
    bad = []
    try:
        eng.run(warm, lambda r, res, a: None)  # parent warm-up, pool forked, each worker's first run
        t0 = time.perf_counter()
        eng.run(rows, lambda r, res, a: bad.append(res) if res["status"] != "ok" else None)
        return time.perf_counter() - t0, len(bad)
    finally:
        eng.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=12, help="runs per measurement (default 12)")
    p.add_argument("--repeat", type=int, default=1, help="measurements per worker count (median; default 1)")
    a = p.parse_args()
    load0 = os.getloadavg()[0]
    res: dict[int, list[float]] = {1: [], 2: []}
    bad = 0
    for _ in range(a.repeat):
        for w in (1, 2):
            wall, nb = measure(w, a.runs)
            res[w].append(wall)
            bad += nb
    s1, s2 = statistics.median(res[1]), statistics.median(res[2])
    rpm1, rpm2 = a.runs / s1 * 60.0, a.runs / s2 * 60.0
    print(f"load_avg_1min_start: {load0:.2f}")
    print(f"load_avg_1min_end: {os.getloadavg()[0]:.2f}")
    print(f"runs_not_ok: {bad}")
    print(f"campaign_run_s_1w: {s1 / a.runs:.3f} s")
    print(f"campaign_runs_per_min_1w: {rpm1:.1f} runs/min")
    print(f"campaign_scaling_2w: {rpm2 / rpm1:.2f}")
    print(f"campaign_table4_minutes: {3000 / rpm2:.1f} min")
    print(f"campaign_runs_per_min: {rpm2:.1f} runs/min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
