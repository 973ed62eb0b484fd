"""``run_campaign``: plan, resume, run on an engine, record as runs finish, show progress."""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TextIO

from flightsvc.campaign.engines import make_engine
from flightsvc.campaign.spec import Campaign, expand
from flightsvc.campaign.store import ResultStore, merge


def _hms(s: float) -> str:
    if not s < 1e9:
        return "?"
    s = round(s)
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """Plain progress lines: ``done/total, rate, ETA, failures`` at most every ``every_s`` and at the end."""

    def __init__(self, name: str, total: int, done: int, stream: TextIO | None = sys.stderr,
                 every_s: float = 2.0) -> None:
        self.name, self.total, self.done0, self.done = name, total, done, done
        self.failures = 0
        self.stream = stream
        self.every_s = every_s
        self.t0 = time.monotonic()
        self._last = 0.0

    def update(self, status: str) -> None:
        self.done += 1
        if status != "ok":
            self.failures += 1
        now = time.monotonic()
        if now - self._last >= self.every_s or self.done == self.total:
            self._last = now
            self.show()

    def rate_per_min(self) -> float:
        dt = time.monotonic() - self.t0
        return (self.done - self.done0) / dt * 60.0 if dt > 0 else 0.0

    def show(self) -> None:
        if self.stream is None:
            return
        rate = self.rate_per_min()
        eta = (self.total - self.done) / rate * 60.0 if rate > 0 else float("inf")
        pct = 100.0 * self.done / max(self.total, 1)
        print(f"campaign {self.name}: {self.done}/{self.total} ({pct:.0f} %), {rate:.1f} runs/min, "
              f"ETA {_hms(eta)}, {self.failures} not ok", file=self.stream, flush=True)


def run_campaign(campaign: Campaign, out: str | Path, *, engine: str | Any = "local", workers: int | None = None,
                 address: str | None = None, progress: TextIO | None = sys.stderr,
                 rows: list[dict[str, Any]] | None = None, **engine_kw: Any) -> dict[str, Any]:
    """Fly every run of ``campaign`` not yet finished in ``out`` and record it; returns counts and timing.

    ``engine``: ``local`` / ``dask`` (started and closed here) or an engine object (kept open: ``tune``
    reuses one pool over its generations); ``rows`` replaces the campaign's own plan."""
    own = isinstance(engine, str)
    eng = make_engine(engine, workers=workers, address=address,
                      log_dir=str(Path(out) / "logs") if campaign.keep_logs else None, **engine_kw) if own else engine
    plan = expand(campaign) if rows is None else rows
    store = ResultStore(out)
    store.open(campaign, plan)
    finished = store.finished_ids()
    # one flight per run_id (a population may hold the same candidate twice: flown once, read by both)
    todo = list({r["run_id"]: r for r in plan if r["run_id"] not in finished}.values())
    n_plan = len({r["run_id"] for r in plan})
    prog = Progress(campaign.name, n_plan, n_plan - len(todo), progress)
    if progress is not None and finished:
        print(f"campaign {campaign.name}: resuming, {n_plan - len(todo)} of {n_plan} runs already done",
              file=progress, flush=True)
    counts: dict[str, int] = {}

    def on_result(row: Mapping[str, Any], result: dict[str, Any], attempts: int) -> None:
        store.add(merge(row, result, attempts))
        counts[result["status"]] = counts.get(result["status"], 0) + 1
        prog.update(result["status"])

    t0 = time.monotonic()
    try:
        if todo:
            eng.run(todo, on_result)
    finally:
        store.flush()
        if own:
            eng.close()
    wall = time.monotonic() - t0
    return {"total": n_plan, "flown": sum(counts.values()), "skipped": n_plan - len(todo), "counts": counts,
            "wall_s": wall, "runs_per_min": (sum(counts.values()) / wall * 60.0) if wall > 0 and counts else 0.0}
