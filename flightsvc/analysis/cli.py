"""CLI hooks of the analysis: ``flightsvc analyze`` and ``flightsvc compare``.

The service's ``flightsvc/cli.py`` calls :func:`register` on its subparsers; each subcommand sets
``args.func`` to a handler ``func(args) -> int`` (the exit code).  Standalone:
``python -m flightsvc.analysis.cli analyze run.mcap [--json]``.

Errors a user can make (missing file, not a log, no reference / position) print one line
``flightsvc <cmd>: error: ...`` on stderr and exit with code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from typing import Any

import orjson

from .flightlog import FlightLogError

__all__ = ["format_metrics_table", "main", "register"]

_UNITS = {
    "rmse_x_m": "m",
    "rmse_y_m": "m",
    "rmse_z_m": "m",
    "rmse_3d_m": "m",
    "mean_err_m": "m",
    "max_err_m": "m",
    "step_p50_us": "us",
    "step_p99_us": "us",
    "jitter_p99_us": "us",
    "longest_gap_us": "us",
    "curvature_threshold_1_m": "1/m",
    "duration_s": "s",
    "thrust_rate_rms_n_s": "N/s",
    "torque_rate_rms_nm_s": "N m/s",
    "att_err_rms_deg": "deg",
    "att_err_max_deg": "deg",
    "roll_err_rms_deg": "deg",
    "pitch_err_rms_deg": "deg",
    "yaw_err_rms_deg": "deg",
    "roll_rate_err_rms_deg_s": "deg/s",
    "pitch_rate_err_rms_deg_s": "deg/s",
    "yaw_rate_err_rms_deg_s": "deg/s",
}
_TEXT_WIDTH = 24
"""Longer text values (notes) are printed after the column instead of widening it."""


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.4f}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def format_metrics_table(metrics: dict[str, Any]) -> str:
    """An aligned ``metric  value  unit`` table."""
    w = max(len(k) for k in metrics)
    vals = {k: _fmt(v) for k, v in metrics.items()}
    vw = max((len(v) for v in vals.values() if len(v) <= _TEXT_WIDTH), default=1)
    return "\n".join(f"{k:<{w}}  {vals[k]:>{vw}}  {_UNITS.get(k, '')}".rstrip() for k in metrics)


def _dumps(obj: Any) -> str:
    return orjson.dumps(obj, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY).decode()


def _cmd_analyze(args: argparse.Namespace) -> int:
    from . import analyze

    m = analyze(args.log, segment=args.segment, position_source=args.position)
    print(_dumps(m) if args.json else format_metrics_table(m))
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from .report import compare

    res = compare(
        args.logs,
        baseline=args.baseline,
        out_dir=args.out,
        segment=args.segment,
        position_source=args.position,
        progress=False if args.no_progress else None,
        plots=not args.no_plots,
    )
    if args.json:
        print(_dumps(res.to_json()))
    else:
        print(res.markdown_table())
        print(f"\nwritten: {', '.join(str(p) for p in res.files)}")
    return 0


def _guard(name: str, func: Any) -> Any:
    def run(args: argparse.Namespace) -> int:
        try:
            return int(func(args))
        except BrokenPipeError:  # output piped into head & co.
            return 0
        except (FlightLogError, OSError, ValueError) as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            print(f"flightsvc {name}: error: {msg}", file=sys.stderr)
            return 2

    return run


def register(subparsers: Any) -> None:
    """Add ``analyze`` and ``compare`` to an argparse subparsers object."""
    pos_choices = ["auto", "truth", "vehicle", "estimate"]
    a = subparsers.add_parser(
        "analyze",
        help="metrics of one flight log (MCAP or PX4 ULog)",
        description="Tracking RMSE (per axis, 3D), mean/max error, curvature peaks, controller step time and "
        "loop jitter over the trajectory segment, against the reference on its own time base.",
    )
    a.add_argument("log", help="flight log: .mcap (flightsvc) or .ulg (PX4)")
    a.add_argument("--json", action="store_true", help="print the metrics as JSON")
    a.add_argument("--segment", choices=["trajectory", "all"], default="trajectory", help="trajectory (default): takeoff and landing excluded")
    a.add_argument("--position", choices=pos_choices, default="auto", help="flown-position source of an MCAP log (default auto: truth, vehicle, estimate)")
    a.set_defaults(func=_guard("analyze", _cmd_analyze))

    c = subparsers.add_parser(
        "compare",
        help="compare flight logs: table (Markdown, HTML) and plots",
        description="One table of every analyze metric per run (ratio to the baseline when given), as Markdown "
        "and an HTML page with the plots embedded, plus PNG plots.",
    )
    c.add_argument("logs", nargs="+", help="flight logs (.mcap / .ulg)")
    c.add_argument("--baseline", help="baseline log (e.g. the px4 controller's run); ratios are run / baseline")
    c.add_argument("--out", required=True, help="output directory")
    c.add_argument("--json", action="store_true", help="print the table as JSON")
    c.add_argument("--segment", choices=["trajectory", "all"], default="trajectory")
    c.add_argument("--position", choices=pos_choices, default="auto")
    c.add_argument("--no-plots", action="store_true", help="table only")
    c.add_argument("--no-progress", action="store_true", help="no progress bar (default: shown on a terminal)")
    c.set_defaults(func=_guard("compare", _cmd_compare))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="flightsvc", description="flightsvc post-flight analysis")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
