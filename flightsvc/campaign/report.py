"""``campaign report DIR``: a summary table per group (n, not-ok, mean, sd, percentiles of each metric) and
PNG histograms and box plots per group (matplotlib, Agg)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flightsvc.campaign.store import load_plan, load_results

PERCENTILES = (5, 50, 95)


def metric_names(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    names: list[str] = []
    for r in rows:
        for m in str(r.get("metrics") or "").split(","):
            if m and m not in names:
                names.append(m)
    return names


def group_key(r: Mapping[str, Any]) -> str:
    """The group a run is summarized in: its group name, and its grid point's parameters if any."""
    params = r.get("params") or "{}"
    return str(r.get("group")) + ("" if params == "{}" else f" {params}")


def summarize(rows: Sequence[Mapping[str, Any]], metrics: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """One dict per (group, metric): n runs, n not ok, and mean / sd / percentiles over the ok runs."""
    metrics = list(metrics) if metrics else metric_names(rows)
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(group_key(r), []).append(r)
    out = []
    for g, rs in groups.items():
        ok = [r for r in rs if r.get("status") == "ok"]
        for m in metrics:
            v = np.array([float(r[m]) for r in ok if isinstance(r.get(m), (int, float)) and math.isfinite(r[m])])
            d: dict[str, Any] = {"group": g, "metric": m, "n": len(rs), "not_ok": len(rs) - len(ok),
                                 "mean": float(v.mean()) if v.size else float("nan"),
                                 "sd": float(v.std(ddof=1)) if v.size > 1 else float("nan")}
            for p in PERCENTILES:
                d[f"p{p}"] = float(np.percentile(v, p)) if v.size else float("nan")
            out.append(d)
    return out


def table(summary: Sequence[Mapping[str, Any]]) -> str:
    cols = ["group", "metric", "n", "not_ok", "mean", "sd", *(f"p{p}" for p in PERCENTILES)]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for s in summary:
        cells = [f"{s[c]:.4g}" if isinstance(s[c], float) else str(s[c]) for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plots(rows: Sequence[Mapping[str, Any]], out: Path, metrics: Sequence[str] | None = None) -> list[Path]:
    """Per metric: one PNG with a histogram per group and one box plot of the groups side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = list(metrics) if metrics else metric_names(rows)
    groups: dict[str, list[float]] = {}
    written = []
    out.mkdir(parents=True, exist_ok=True)
    for m in metrics:
        groups = {}
        for r in rows:
            v = r.get(m)
            if r.get("status") == "ok" and isinstance(v, (int, float)) and math.isfinite(v):
                groups.setdefault(group_key(r), []).append(float(v))
        if not groups:
            continue
        fig, ax = plt.subplots(figsize=(7, 4))
        for g, vals in groups.items():
            ax.hist(vals, bins=min(30, max(5, len(vals) // 5)), alpha=0.5, label=f"{g} (n={len(vals)})")
        ax.set_xlabel(m)
        ax.set_ylabel("runs")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / f"hist_{m}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
        fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(groups) + 2), 4))
        ax.boxplot(list(groups.values()))
        ax.set_xticks(range(1, len(groups) + 1), list(groups), rotation=20, fontsize=7)
        ax.set_ylabel(m)
        fig.tight_layout()
        p = out / f"box_{m}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    return written


def report(out_dir: str | Path, *, plot: bool = True) -> tuple[list[dict[str, Any]], str, list[Path]]:
    rows = load_results(out_dir)
    plan = {r["run_id"] for r in load_plan(out_dir)}
    if plan:  # the runs of the campaign last run into DIR (results of an older plan stay on disk, unreported)
        rows = [r for r in rows if r["run_id"] in plan]
    summary = summarize(rows)
    md = table(summary)
    pngs = plots(rows, Path(out_dir) / "report") if plot and rows else []
    (Path(out_dir) / "report").mkdir(exist_ok=True)
    (Path(out_dir) / "report" / "summary.md").write_text(md + "\n")
    return summary, md, pngs
