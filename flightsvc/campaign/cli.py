"""``flightsvc campaign run|report|tune`` (docs/campaigns.md)."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def cmd_run(args: argparse.Namespace) -> int:
    from flightsvc.campaign.runner import run_campaign
    from flightsvc.campaign.spec import load_campaign

    c = load_campaign(args.file)
    res = run_campaign(c, args.out, engine=args.engine, workers=args.workers, address=args.address)
    counts = ", ".join(f"{k} {v}" for k, v in sorted(res["counts"].items())) or "nothing to fly"
    print(f"campaign {c.name}: {res['total']} runs, {res['flown']} flown ({counts}), {res['skipped']} already "
          f"done; {res['runs_per_min']:.1f} runs/min; results in {args.out}/results")
    if not args.no_report:
        from flightsvc.campaign.report import report

        _, md, _pngs = report(args.out)
        print(md)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from flightsvc.campaign.report import report
    from flightsvc.campaign.spec import CampaignError

    if not (Path(args.dir) / "results").is_dir():
        raise CampaignError(f"{args.dir}: no campaign results here (expected {args.dir}/results/)")
    _summary, md, pngs = report(args.dir, plot=not args.no_plots)
    print(md)
    for p in pngs:
        print(f"written: {p}")
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from flightsvc.campaign.tune import tune_file

    res = tune_file(args.file, out=args.out, engine=args.engine, workers=args.workers, address=args.address,
                    method=args.method, population=args.population, iterations=args.iterations,
                    metric=args.metric, seed=args.seed)
    print(f"best {res.metric}: {res.f:.6g} ({res.method}, {res.evaluations} candidates, {res.flights} flights)")
    print(f"best controller: {res.spec}")
    return 0


def register(sub: Any) -> None:
    """Add ``campaign`` to the ``flightsvc`` subcommands."""
    c = sub.add_parser("campaign", help="Monte Carlo runs, sweeps and gain tuning over many flights")
    csub = c.add_subparsers(dest="campaign_command", required=True)

    def engine_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--engine", choices=["local", "dask"], default="local",
                       help="local process pool (default) or dask.distributed")
        p.add_argument("--workers", type=int, default=None,
                       help="worker processes (local, or a started LocalCluster; default: one per CPU)")
        p.add_argument("--address", default=None,
                       help="an existing Dask scheduler, e.g. tcp://head:8786 (dask engine)")

    r = csub.add_parser("run", help="fly every run of a campaign file into DIR (resumes an existing DIR)")
    r.add_argument("file", help="campaign TOML file")
    r.add_argument("--out", required=True, help="results directory (Parquet parts; rerun to resume)")
    engine_args(r)
    r.add_argument("--no-report", action="store_true", help="do not print the summary table at the end")
    r.set_defaults(func=cmd_run)
    p = csub.add_parser("report", help="summary table per group and PNG histograms / box plots")
    p.add_argument("dir", help="a campaign results directory (campaign run --out DIR)")
    p.add_argument("--no-plots", action="store_true", help="table only")
    p.set_defaults(func=cmd_report)
    t = csub.add_parser("tune", help="minimize a metric over controller parameters (GA / PSO / SSA)")
    t.add_argument("file", help="campaign TOML file with a [tune] table")
    t.add_argument("--out", default=None, help="directory for the evaluated flights (default: temporary)")
    engine_args(t)
    t.add_argument("--method", default=None, help="ga (default), pso or ssa")
    t.add_argument("--population", type=int, default=None)
    t.add_argument("--iterations", type=int, default=None)
    t.add_argument("--metric", default=None, help="metric to minimize (default rmse_3d_m)")
    t.add_argument("--seed", type=int, default=None, help="optimizer seed")
    t.set_defaults(func=cmd_tune)


if __name__ == "__main__":  # pragma: no cover
    from flightsvc.cli import main

    sys.exit(main(["campaign", *sys.argv[1:]]))
