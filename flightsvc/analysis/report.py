"""Compare flights: one metrics table (Markdown + HTML with embedded plots) and PNG plots.

``compare(["lqi.mcap", "pid.mcap"], baseline="px4.mcap", out_dir="cmp")`` writes into ``out_dir``:

* ``compare.md`` -- every metric of ``analyze`` per run (columns) and, with a baseline, the ratio
  run / baseline in brackets;
* ``compare.html`` -- the same table and every plot embedded (base64 PNG), one self-contained page;
* ``paths_3d.png`` (3D paths against the reference), ``position_error.png`` (per-axis position and error
  over time), ``control_inputs.png``, ``curvature.png`` (curvature with its counted peaks marked),
  ``step_time_hist.png`` (controller step-time histogram); plus ``compare.json``.

Plots follow the comparison paper's appendix (3D position for trajectory tracking, states and control
inputs over time) and show the analysed segment, time in seconds from its start.  NED is shown as
north / east / altitude (= -down) so "up" is up.  matplotlib's object API with the Agg canvas (no
pyplot state, no display needed).
"""

from __future__ import annotations

import base64
import html
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from firmware_profiles.frames import ned_rows_to_enu, quat_to_euler

from . import analyze_log, load
from .flightlog import FlightLog, FlightLogError, Series
from .metrics import METRIC_KEYS, _reference_curvature, curvature_peaks

__all__ = ["CompareResult", "Run", "compare", "plot_all", "progress_bar"]

_COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"]
_LOWER_IS_BETTER = {k for k in METRIC_KEYS if k != "completed"}


@dataclass
class Run:
    label: str
    path: str
    log: FlightLog | None
    metrics: dict[str, Any] = field(default_factory=dict)
    error: str = ""
    baseline: bool = False


@dataclass
class CompareResult:
    runs: list[Run]
    baseline: Run | None
    files: list[Path] = field(default_factory=list)

    def ratio(self, run: Run, key: str) -> float | None:
        if key not in METRIC_KEYS or self.baseline is None or run is self.baseline or run.error or self.baseline.error:
            return None
        a, b = run.metrics.get(key), self.baseline.metrics.get(key)
        if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, int | float) or not isinstance(b, int | float):
            return None
        if not (math.isfinite(a) and math.isfinite(b)) or b == 0:
            return None
        return a / b

    def keys(self) -> list[str]:
        keys = list(METRIC_KEYS)
        for r in self.runs:
            keys += [k for k, v in r.metrics.items() if k not in keys and isinstance(v, int | float | bool | None)]
        return keys

    def to_json(self) -> dict[str, Any]:
        return {
            "baseline": self.baseline.label if self.baseline else None,
            "runs": [
                {
                    "label": r.label,
                    "path": r.path,
                    "baseline": r.baseline,
                    "error": r.error or None,
                    "metrics": r.metrics,
                    "ratio_to_baseline": {k: self.ratio(r, k) for k in METRIC_KEYS} if self.baseline and not r.baseline else None,
                }
                for r in self.runs
            ],
        }

    def _cells(self) -> tuple[list[str], list[list[str]]]:
        header = ["metric", *[r.label + (" (baseline)" if r.baseline else "") for r in self.runs]]
        rows = []
        for k in self.keys():
            row = [k]
            for r in self.runs:
                if r.error:
                    row.append("error" if k == METRIC_KEYS[0] else "")
                    continue
                cell = _fmt(r.metrics.get(k))
                q = self.ratio(r, k)
                if q is not None:
                    cell += f" ({q:.2f}x)"
                row.append(cell)
            rows.append(row)
        return header, rows

    def markdown_table(self) -> str:
        header, rows = self._cells()
        widths = [max(len(header[i]), *(len(r[i]) for r in rows)) for i in range(len(header))]

        def line(cells: list[str]) -> str:
            return "| " + " | ".join(c.ljust(widths[i]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(cells)) + " |"

        out = [line(header), "|" + "|".join(("-" * (w + 2)) if i == 0 else ("-" * (w + 1) + ":") for i, w in enumerate(widths)) + "|"]
        out += [line(r) for r in rows]
        return "\n".join(out)

    def html_table(self) -> str:
        header, rows = self._cells()
        best: dict[str, set[int]] = {}
        for k in METRIC_KEYS:
            vals = [(i, r.metrics.get(k)) for i, r in enumerate(self.runs) if not r.error]
            vals = [(i, v) for i, v in vals if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)]
            if len(vals) > 1 and k in _LOWER_IS_BETTER:
                lo = min(v for _, v in vals)
                winners = {i for i, v in vals if v == lo}
                if len(winners) < len(vals):  # no highlight when all are equal
                    best[k] = winners
        h = ["<table>", "<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in header) + "</tr>"]
        for row in rows:
            k = row[0]
            tds = [f"<td class='k'>{html.escape(k)}</td>"]
            for i, c in enumerate(row[1:]):
                cls = " class='best'" if i in best.get(k, ()) else ""
                tds.append(f"<td{cls}>{html.escape(c)}</td>")
            h.append("<tr>" + "".join(tds) + "</tr>")
        h.append("</table>")
        return "\n".join(h)


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.4f}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def progress_bar(i: int, n: int, label: str = "", stream: IO[str] | None = None, width: int = 30) -> None:
    """A one-line stderr progress bar (redrawn in place; newline when done)."""
    s = stream if stream is not None else sys.stderr
    fill = int(width * i / max(n, 1))
    s.write(f"\r[{'#' * fill}{'-' * (width - fill)}] {i}/{n} {label[:40]:<40}")
    if i >= n:
        s.write("\n")
    s.flush()


# ---------------------------------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------------------------------


def _fig(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _seg(run: Run, segment: str) -> tuple[int, int]:
    assert run.log is not None
    return run.log.segment(segment)


def _own_reference(runs: list[Run], i: int, segment: str) -> bool:
    """Whether run i's reference differs (> 5 mm) from the first run's, so it needs its own line."""
    if i == 0:
        return True
    a, b = runs[0], runs[i]
    assert a.log is not None and b.log is not None and a.log.reference is not None and b.log.reference is not None
    ra = a.log.reference.window(*_seg(a, segment))
    rb = b.log.reference.window(*_seg(b, segment))
    if len(ra) == 0 or len(rb) == 0:
        return True
    ta, tb = ra.t_us - ra.t_us[0], rb.t_us - rb.t_us[0]
    from .metrics import interp_onto

    d = interp_onto(ta, ra["pos_ned_m"], tb) - rb["pos_ned_m"]
    d = d[np.all(np.isfinite(d), axis=1)]
    return len(d) == 0 or float(np.max(np.abs(d))) > 0.005


def _nea(pos_ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """North, east, altitude (= up) columns for the plots (via frames.ned_rows_to_enu)."""
    enu = ned_rows_to_enu(pos_ned_m)
    return enu[:, 1], enu[:, 0], enu[:, 2]


def _plot_paths_3d(runs: list[Run], segment: str, path: Path) -> None:
    fig = _fig(7.5, 6.5)
    ax = fig.add_subplot(projection="3d")
    for i, r in enumerate(runs):
        assert r.log is not None and r.log.position is not None and r.log.reference is not None
        t0, t1 = _seg(r, segment)
        if _own_reference(runs, i, segment):
            ref = r.log.reference.window(t0, t1)["pos_ned_m"]
            n, e, a = _nea(ref)
            if i == 0:
                ax.plot(n, e, a, "k--", lw=1.5, label="reference")
            else:
                ax.plot(n, e, a, "--", color=_COLORS[i % len(_COLORS)], lw=0.8, alpha=0.7, label=f"{r.label} reference")
        p = r.log.position.window(t0, t1)["pos_ned_m"]
        n, e, a = _nea(p)
        ax.plot(n, e, a, color=_COLORS[i % len(_COLORS)], lw=1.2, label=r.label)
        ax.scatter([n[0]], [e[0]], [a[0]], color=_COLORS[i % len(_COLORS)], marker="o", s=15)
    # equal scale on the three axes, so the path's shape is true
    lims = np.array([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()])
    half = max(0.5 * float(np.max(lims[:, 1] - lims[:, 0])), 0.05)
    mid = lims.mean(axis=1)
    ax.set_xlim3d(mid[0] - half, mid[0] + half)
    ax.set_ylim3d(mid[1] - half, mid[1] + half)
    ax.set_zlim3d(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("north x [m]")
    ax.set_ylabel("east y [m]")
    ax.set_zlabel("altitude -z [m]")
    ax.set_title("3D position for trajectory tracking")
    ax.legend(loc="upper left", fontsize=8)
    fig.savefig(path)


def _plot_position_error(runs: list[Run], segment: str, path: Path) -> None:
    fig = _fig(11, 8.5)
    axes = fig.subplots(3, 2, sharex=True)
    names = ["north x [m]", "east y [m]", "altitude -z [m]"]
    enames = ["error x [m]", "error y [m]", "error z [m]"]
    sign = np.array([1.0, 1.0, -1.0])
    for i, r in enumerate(runs):
        assert r.log is not None and r.log.position is not None and r.log.reference is not None
        t0, t1 = _seg(r, segment)
        ref = r.log.reference.window(t0, t1)
        own_ref = _own_reference(runs, i, segment)
        pos = r.log.position.window(t0, t1)
        c = _COLORS[i % len(_COLORS)]
        from .metrics import tracking_errors

        te = tracking_errors(ref.t_us, ref["pos_ned_m"], r.log.position.t_us, r.log.position["pos_ned_m"])
        for j in range(3):
            if own_ref:
                rc, rl = ("k", "reference") if i == 0 else (c, f"{r.label} reference")
                axes[j, 0].plot((ref.t_us - t0) * 1e-6, sign[j] * ref["pos_ned_m"][:, j], "--", color=rc, lw=1.2 if i == 0 else 0.8, label=rl)
            axes[j, 0].plot((pos.t_us - t0) * 1e-6, sign[j] * pos["pos_ned_m"][:, j], color=c, lw=1.0, label=r.label)
            axes[j, 1].plot((te.t_us - t0) * 1e-6, sign[j] * te.err_ned_m[:, j], color=c, lw=1.0, label=r.label)
            axes[j, 0].set_ylabel(names[j])
            axes[j, 1].set_ylabel(enames[j] + (" (up +)" if j == 2 else ""))
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=4, fontsize=8)
    axes[0, 0].set_title("position vs reference")
    axes[0, 1].set_title("error = flown - reference (reference time base)")
    axes[2, 0].set_xlabel("time since segment start [s]")
    axes[2, 1].set_xlabel("time since segment start [s]")
    fig.savefig(path)


def _control_groups(log: FlightLog) -> list[tuple[str, Series, np.ndarray, list[str]]]:
    """(axis label, series, values (N, k), component names) of the control inputs a log has."""
    out: list[tuple[str, Series, np.ndarray, list[str]]] = []
    sp = log.setpoints
    if sp is not None and len(sp):
        for key, label, comps, scale in (
            ("thrust_norm", "thrust setpoint [0-1]", ["thrust"], 1.0),
            ("thrust_n", "thrust setpoint [N]", ["thrust"], 1.0),
            ("torque_frd_nm", "torque setpoint FRD [N m]", ["x", "y", "z"], 1.0),
            ("rates_frd_rad_s", "body-rate setpoint FRD [deg/s]", ["roll", "pitch", "yaw"], 180 / math.pi),
            ("acc_ned_m_s2", "acceleration setpoint NED [m/s^2]", ["x", "y", "z"], 1.0),
        ):
            v = sp.get(key)
            if v is not None and np.isfinite(v).any():
                vv = v.reshape(len(v), -1) * scale
                out.append((label, sp, vv, comps[: vv.shape[1]]))
        q = sp.get("q_frd2ned")
        if q is not None and q.ndim == 2 and q.shape[1] == 4 and np.isfinite(q).any():
            ok = np.all(np.isfinite(q), axis=1)
            eul = np.full((len(q), 3), np.nan)
            eul[ok] = np.array([quat_to_euler(np.ascontiguousarray(x)) for x in q[ok]]) * 180 / math.pi
            out.append(("attitude setpoint [deg]", sp, eul, ["roll", "pitch", "yaw"]))
    if log.actuators is not None and len(log.actuators):
        u = log.actuators["u_norm"]
        out.append(("motor outputs [0-1]", log.actuators, u, [f"m{i + 1}" for i in range(u.shape[1])]))
    return out


def _plot_controls(runs: list[Run], segment: str, path: Path) -> None:
    groups_by_run = [(r, _control_groups(r.log)) for r in runs if r.log is not None]
    labels: list[str] = []
    for _, gs in groups_by_run:
        labels += [g[0] for g in gs if g[0] not in labels]
    fig = _fig(10, max(2.2, 2.0 * max(1, len(labels))))
    if not labels:
        ax = fig.add_subplot()
        ax.text(0.5, 0.5, "no control inputs logged", ha="center", va="center")
        ax.set_axis_off()
        fig.savefig(path)
        return
    axes = np.atleast_1d(fig.subplots(len(labels), 1, sharex=True))
    styles = ["-", "--", ":", "-."]
    comp_names: dict[str, list[str]] = {}
    for i, (r, gs) in enumerate(groups_by_run):
        t0, t1 = _seg(r, segment)
        c = _COLORS[i % len(_COLORS)]
        for label, s, v, comps in gs:
            ax = axes[labels.index(label)]
            m = (s.t_us >= t0) & (s.t_us <= t1)
            tt = (s.t_us[m] - t0) * 1e-6
            for j in range(v.shape[1]):
                ax.plot(tt, v[m, j], color=c, ls=styles[j % len(styles)], lw=0.9, label=r.label if j == 0 else None)
            comp_names[label] = comps
    for ax, label in zip(axes, labels):
        comps = comp_names.get(label, [])
        key = ", ".join(f"{st} {cn}" for st, cn in zip(["solid", "dashed", "dotted", "dash-dot"], comps)) if len(comps) > 1 else ""
        ax.set_ylabel(label, fontsize=8)
        if key and len(comps) <= 4:
            ax.text(0.01, 0.96, key, transform=ax.transAxes, fontsize=7, va="top", color="0.3")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6, ncol=4, loc="upper right")
    axes[0].set_title("control inputs")
    axes[-1].set_xlabel("time since segment start [s]")
    fig.savefig(path)


def _plot_curvature(runs: list[Run], segment: str, path: Path) -> None:
    fig = _fig(10, 2.3 * len(runs) + 0.5)
    axes = np.atleast_1d(fig.subplots(len(runs), 1, sharex=True))
    for i, (ax, r) in enumerate(zip(axes, runs)):
        assert r.log is not None and r.log.position is not None and r.log.reference is not None
        t0, t1 = _seg(r, segment)
        pos = r.log.position.window(t0, t1)
        rk = _reference_curvature(r.log.reference, t0, t1)
        n, c, idx, thr = curvature_peaks(pos.t_s, pos["pos_ned_m"], rk)
        tt = c.t_s - t0 * 1e-6
        ref = r.log.reference.window(t0, t1)
        ax.plot((ref.t_us - t0) * 1e-6, rk, "k--", lw=1.0, label="reference")
        ax.plot(tt, c.kappa_1_m, color=_COLORS[i % len(_COLORS)], lw=1.0, label=r.label)
        ax.plot(tt[idx], c.kappa_1_m[idx], "rx", ms=6, label=f"{n} peaks (prominence >= {thr:.2f} 1/m)")
        ax.set_ylabel("curvature [1/m]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        finite = c.kappa_1_m[np.isfinite(c.kappa_1_m)]
        if len(finite):
            top = max(float(np.percentile(finite, 99.5)) * 1.2, float(np.nanmax(rk)) * 1.2 if np.isfinite(rk).any() else 0.0, thr * 2)
            ax.set_ylim(0, top)
    axes[0].set_title("path curvature |X' x X''| / |X'|^3 and its peaks")
    axes[-1].set_xlabel("time since segment start [s]")
    fig.savefig(path)


def _plot_step_hist(runs: list[Run], segment: str, path: Path) -> None:
    fig = _fig(8, 4.5)
    ax = fig.add_subplot()
    any_data = False
    data = []
    for i, r in enumerate(runs):
        assert r.log is not None
        t0, t1 = _seg(r, segment)
        st = None
        for s in (r.log.controller, r.log.loop):
            if s is not None and "step_us" in s:
                st = s.window(t0, t1)["step_us"]
                break
        if st is None:
            continue
        st = st[np.isfinite(st) & (st > 0)]
        if len(st):
            data.append((i, r, st))
    if data:
        lo = min(float(np.min(st)) for _, _, st in data)
        hi = max(float(np.max(st)) for _, _, st in data)
        bins = np.geomspace(max(lo * 0.9, 0.1), hi * 1.1, 60) if hi > lo else 30
        for i, r, st in data:
            ax.hist(st, bins=bins, histtype="step", lw=1.5, color=_COLORS[i % len(_COLORS)], label=f"{r.label}: p50 {np.median(st):.1f} us, p99 {np.percentile(st, 99):.1f} us")
            any_data = True
        if hi > lo:
            from matplotlib.ticker import ScalarFormatter

            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(ScalarFormatter())
    if not any_data:
        ax.text(0.5, 0.5, "no controller step times in these logs", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("controller step time [us]")
    ax.set_ylabel("steps")
    ax.set_title("controller step-time histogram")
    ax.grid(True, alpha=0.3)
    if any_data:
        ax.legend(fontsize=8)
    fig.savefig(path)


PLOTS = (
    ("paths_3d.png", "3D paths against the reference", _plot_paths_3d),
    ("position_error.png", "Per-axis position and error over time", _plot_position_error),
    ("control_inputs.png", "Control inputs over time", _plot_controls),
    ("curvature.png", "Curvature with its peaks", _plot_curvature),
    ("step_time_hist.png", "Controller step-time histogram", _plot_step_hist),
)


def plot_all(runs: Sequence[Run], out_dir: str | os.PathLike[str], segment: str = "trajectory") -> list[tuple[Path, str]]:
    """Write every plot of the runs that analysed without error and have a position reference (a run judged
    on attitude tracking only is in the table, not in the position plots); returns (path, caption)."""
    ok = [r for r in runs if r.log is not None and not r.error and r.log.reference is not None
          and r.log.position is not None]
    out = Path(out_dir)
    files = []
    if not ok:
        return files
    for name, caption, fn in PLOTS:
        p = out / name
        fn(ok, segment, p)
        files.append((p, caption))
    return files


def _html_page(res: CompareResult, plots: list[tuple[Path, str]], segment: str) -> str:
    imgs = []
    for p, caption in plots:
        b64 = base64.b64encode(p.read_bytes()).decode()
        imgs.append(f"<figure><img alt='{html.escape(caption)}' src='data:image/png;base64,{b64}'/><figcaption>{html.escape(caption)}</figcaption></figure>")
    errors = "".join(f"<p class='err'>{html.escape(r.label)}: {html.escape(r.error)}</p>" for r in res.runs if r.error)
    base = f"Ratios in brackets are run / baseline ({html.escape(res.baseline.label)})." if res.baseline else ""
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>flightsvc compare</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1200px; }}
table {{ border-collapse: collapse; }} th, td {{ border: 1px solid #ccc; padding: 4px 8px; text-align: right; }}
td.k {{ text-align: left; font-family: monospace; }} td.best {{ background: #d8f5d0; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; }} .err {{ color: #b00; }}
</style></head><body>
<h1>Flight comparison</h1>
<p>Segment: {html.escape(segment)}. Metrics on the reference's time base. {base} Best value per metric in green.</p>
{errors}
{res.html_table()}
{"".join(imgs)}
</body></html>
"""


def compare(
    logs: Sequence[str | os.PathLike[str]],
    baseline: str | os.PathLike[str] | None = None,
    out_dir: str | os.PathLike[str] = ".",
    *,
    segment: str = "trajectory",
    position_source: str = "auto",
    progress: bool | None = None,
    plots: bool = True,
) -> CompareResult:
    """Analyse every log (and the baseline), write the table, HTML page and plots into ``out_dir``.

    A run that cannot be analysed is reported in the table (and on stderr) and left out of the plots;
    if the baseline or every run fails, the error is raised (:class:`FlightLogError`).  ``progress``:
    a stderr progress bar over the logs (``None``: when stderr is a terminal and there are several logs)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[tuple[str, bool]] = [(str(p), False) for p in logs]
    if baseline is not None:
        paths = [(str(baseline), True)] + [(p, False) for p, _ in paths if os.path.abspath(p) != os.path.abspath(str(baseline))]
    runs: list[Run] = []
    if progress is None:
        progress = sys.stderr.isatty()
    show = progress and len(paths) > 1
    labels_seen: dict[str, int] = {}
    for i, (p, is_base) in enumerate(paths):
        if show:
            progress_bar(i, len(paths), Path(p).name)
        try:
            log = load(p, position_source)
            m = analyze_log(log, segment=segment)
            label = log.name
            run = Run(label, p, log, m, baseline=is_base)
        except FlightLogError as e:
            if is_base:
                raise
            run = Run(Path(p).stem, p, None, {}, error=str(e))
            print(f"flightsvc compare: warning: {e}", file=sys.stderr)
        n = labels_seen.get(run.label, 0)
        labels_seen[run.label] = n + 1
        if n:
            run.label = f"{run.label} #{n + 1}"
        runs.append(run)
    if show:
        progress_bar(len(paths), len(paths), "done")
    if all(r.error for r in runs):
        raise FlightLogError(f"no log could be analysed: {runs[0].error}")
    res = CompareResult(runs, next((r for r in runs if r.baseline), None))
    plot_files = plot_all(runs, out, segment) if plots else []
    md = out / "compare.md"
    notes = f"\n\nRatios in brackets: run / baseline ({res.baseline.label}).\n" if res.baseline else "\n"
    md.write_text(f"# Flight comparison ({segment} segment)\n\n{res.markdown_table()}{notes}" + "".join(f"\n![{c}]({p.name})\n" for p, c in plot_files))
    page = out / "compare.html"
    page.write_text(_html_page(res, plot_files, segment))
    js = out / "compare.json"
    js.write_bytes(orjson.dumps(res.to_json(), option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY))
    res.files = [md, page, js, *[p for p, _ in plot_files]]
    return res
