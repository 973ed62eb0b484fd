"""Campaign results on disk: one Parquet part file per batch of finished runs, in ``OUT/results/``.

Why Parquet part files rather than SQLite: the results are a table read whole by column (the report, a
notebook, ``dask.dataframe.read_parquet(OUT/results)`` on a cluster), and one writer (the driver) appends
batches; a part is written to a temporary name and renamed into place, so a driver killed mid-write leaves
no half file, and at most the batch not yet flushed is flown again on resume (never lost: a run counts as
finished only once its row is in a part).  SQLite would give the same safety but a row store that every
reader has to convert.

Layout of ``OUT``::

    campaign.json        the campaign description (dataclass as JSON)
    plan.parquet         every run's row (what to fly)
    results/part-*.parquet   one row per finished run: the plan row + status, reason, duration_s, worker,
                         attempts, the metrics
    logs/RUN_ID.mcap     per-run flight logs (campaign.keep_logs)
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq


def _clean(row: Mapping[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in row.items():
        if v is None and k in ("duration_s",):
            v = float("nan")
        out[k] = v
    return out


def write_table(path: Path, rows: list[Mapping[str, Any]]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(pa.Table.from_pylist([_clean(r) for r in rows]), tmp)
    os.replace(tmp, path)


def read_dir(path: Path) -> pa.Table | None:
    parts = sorted(path.glob("part-*.parquet"))
    if not parts:
        return None
    return pa.concat_tables([pq.read_table(p) for p in parts], promote_options="permissive")


class ResultStore:
    """Appends finished runs to ``OUT/results`` (see the module doc)."""

    def __init__(self, out: str | os.PathLike[str], *, flush_rows: int = 16, flush_s: float = 5.0) -> None:
        self.out = Path(out)
        self.results_dir = self.out / "results"
        self.flush_rows = flush_rows
        self.flush_s = flush_s
        self._pending: list[dict[str, Any]] = []
        self._last_flush = time.monotonic()
        self._seq = 0

    def open(self, campaign: Any, plan: list[dict[str, Any]]) -> None:
        self.results_dir.mkdir(parents=True, exist_ok=True)
        (self.out / "campaign.json").write_text(json.dumps(campaign.to_dict(), indent=2, default=str) + "\n")
        write_table(self.out / "plan.parquet", plan)
        self._seq = len(list(self.results_dir.glob("part-*.parquet")))

    def finished_ids(self) -> set[str]:
        t = read_dir(self.results_dir)
        return set() if t is None else set(t.column("run_id").to_pylist())

    def add(self, row: dict[str, Any]) -> None:
        self._pending.append(row)
        if len(self._pending) >= self.flush_rows or time.monotonic() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        self._last_flush = time.monotonic()
        if not self._pending:
            return
        self._seq += 1
        name = f"part-{self._seq:06d}-{os.getpid()}-{time.monotonic_ns() % 10**9:09d}.parquet"
        write_table(self.results_dir / name, self._pending)
        self._pending = []


def load_results(out: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Every finished run's row (the last one recorded per run_id)."""
    t = read_dir(Path(out) / "results")
    if t is None:
        return []
    rows: dict[str, dict[str, Any]] = {}
    for r in t.to_pylist():
        rows[r["run_id"]] = r
    return list(rows.values())


def load_plan(out: str | os.PathLike[str]) -> list[dict[str, Any]]:
    p = Path(out) / "plan.parquet"
    return pq.read_table(p).to_pylist() if p.exists() else []


def finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def merge(plan_row: Mapping[str, Any], result: Mapping[str, Any], attempts: int) -> dict[str, Any]:
    return {**plan_row, **result, "attempts": int(attempts)}


def rows_by(rows: Iterable[Mapping[str, Any]], key: str) -> dict[Any, list[Mapping[str, Any]]]:
    out: dict[Any, list[Mapping[str, Any]]] = {}
    for r in rows:
        out.setdefault(r.get(key), []).append(r)
    return out
