"""Engines that run a campaign's rows through :func:`flightsvc.campaign.task.run_row`.

* ``local`` (default): a process pool on this machine, one run per worker process (``--workers``, default
  one per CPU), forked from the driver when it runs one thread (see :func:`start_method`).  A worker process that dies mid-run breaks the pool: it is rebuilt and the runs that were
  in flight are submitted again (up to ``max_attempts``; then the run is recorded as ``error`` with the
  reason, never dropped).
* ``dask``: dask.distributed, the very same task function.  ``address=None`` starts a LocalCluster
  (``workers`` processes, one thread each); ``address="tcp://host:8786"`` uses an existing scheduler (a
  multi-node cluster).  A worker that dies mid-run has its task rescheduled on another worker by the
  scheduler (``distributed.scheduler.allowed-failures``, default 3); past that the run is recorded as
  ``error`` (KilledWorker).

Both call ``on_result(row, result, attempts)`` in the driver as runs finish.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import sys
import threading
from collections.abc import Callable, Mapping
from typing import Any

from flightsvc.campaign.task import run_row

ENGINES = ("local", "dask")
OnResult = Callable[[Mapping[str, Any], dict[str, Any], int], None]


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _error_row(row: Mapping[str, Any], reason: str) -> dict[str, Any]:
    out: dict[str, Any] = {"run_id": row["run_id"], "status": "error", "reason": reason[:500], "worker": "",
                           "duration_s": float("nan")}
    for m in str(row.get("metrics") or "").split(","):
        if m:
            out[m] = float("nan")
    return out


def start_method() -> str:
    """``fork`` on Linux while this process runs a single thread (the workers start at once and inherit
    the imported stack and numba's loaded kernels: no per-worker cache load, no concurrent compiling on a
    cold cache), else ``spawn`` (forking a multi-threaded process can deadlock the child)."""
    return "fork" if sys.platform.startswith("linux") and threading.active_count() == 1 else "spawn"


def _warm() -> int:
    """Pool initializer: import the flight stack once per worker (numba caches load here)."""
    import flightsvc.api  # noqa: F401
    import simplant.server.memory  # noqa: F401

    return os.getpid()


class LocalEngine:
    """The ``local`` engine (see the module doc).  ``on_pool`` is called with each new pool (tests)."""

    def __init__(self, *, workers: int | None = None, log_dir: str | None = None, max_attempts: int = 3,
                 on_pool: Callable[[cf.ProcessPoolExecutor], None] | None = None,
                 start_method: str | None = None) -> None:
        self.workers = workers or default_workers()
        self.start_method = start_method
        self._warmed = False
        self.log_dir = log_dir
        self.max_attempts = max_attempts
        self.on_pool = on_pool
        self._pool: cf.ProcessPoolExecutor | None = None

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        ctx = mp.get_context(self.start_method or start_method())
        pool = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_warm)
        if self.on_pool is not None:
            self.on_pool(pool)
        return pool

    def _warm_parent(self, row: Mapping[str, Any]) -> None:
        """Before the first fork: fly a shortened copy of a row here (result discarded), so the forked
        workers inherit the loaded kernels of exactly this campaign's stack."""
        if self._warmed or (self.start_method or start_method()) != "fork":
            return
        self._warmed = True
        run_row({**row, "duration_s": 0.2, "metrics": ""})

    def run(self, rows: list[Mapping[str, Any]], on_result: OnResult) -> None:
        n = self.workers
        if rows:
            self._warm_parent(rows[0])
        queue = list(rows)[::-1]  # pop() from the end = the plan's order
        attempts: dict[str, int] = {}
        while queue:
            if self._pool is None:
                self._pool = self._new_pool()
            pool = self._pool
            inflight: dict[cf.Future[dict[str, Any]], Mapping[str, Any]] = {}
            broken = False
            while queue or inflight:
                while queue and len(inflight) < n and not broken:
                    row = queue.pop()
                    attempts[row["run_id"]] = attempts.get(row["run_id"], 0) + 1
                    try:
                        inflight[pool.submit(run_row, row, self.log_dir)] = row
                    except cf.process.BrokenProcessPool:
                        queue.append(row)
                        attempts[row["run_id"]] -= 1
                        broken = True
                if not inflight:
                    break
                done, _ = cf.wait(inflight, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    row = inflight.pop(fut)
                    rid = row["run_id"]
                    try:
                        on_result(row, fut.result(), attempts[rid])
                    except cf.process.BrokenProcessPool:
                        broken = True
                        if attempts[rid] >= self.max_attempts:
                            on_result(row, _error_row(row, f"worker process died {attempts[rid]} times "
                                                           "running this run"), attempts[rid])
                        else:
                            queue.append(row)
                    except Exception as e:
                        on_result(row, _error_row(row, f"{type(e).__name__}: {e}"), attempts[rid])
            if broken:  # its workers are gone: joined at once (then the next pool can fork again)
                pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskEngine:
    """The ``dask`` engine (see the module doc); ``on_client`` is called with the connected client (tests)."""

    def __init__(self, *, workers: int | None = None, address: str | None = None, log_dir: str | None = None,
                 on_client: Callable[[Any], None] | None = None) -> None:
        self.workers = workers
        self.address = address
        self.log_dir = log_dir
        self.on_client = on_client
        self.client: Any = None
        self.cluster: Any = None

    def _connect(self) -> Any:
        try:
            from distributed import Client, LocalCluster
        except ImportError:  # pragma: no cover - dask is in the `cluster` extra
            from flightsvc.campaign.spec import CampaignError

            raise CampaignError("the dask engine needs dask[distributed]: pip install 'flightsvc[cluster]'") from None
        if self.address is None:
            self.cluster = LocalCluster(n_workers=self.workers or default_workers(), threads_per_worker=1,
                                        processes=True, dashboard_address=None)
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(self.address, timeout=30)
            except OSError as e:
                from flightsvc.campaign.spec import CampaignError

                raise CampaignError(f"cannot reach the Dask scheduler at {self.address}: {e}") from None
        if self.on_client is not None:
            self.on_client(self.client)
        return self.client

    def run(self, rows: list[Mapping[str, Any]], on_result: OnResult) -> None:
        from distributed import as_completed

        client = self.client or self._connect()
        by_key: dict[str, Mapping[str, Any]] = {}
        futures = []
        for row in rows:
            fut = client.submit(run_row, row, self.log_dir, key=f"run-{row['run_id']}-{os.getpid()}", pure=False)
            by_key[fut.key] = row
            futures.append(fut)
        for fut in as_completed(futures):
            row = by_key[fut.key]
            try:
                on_result(row, fut.result(), 1)
            except Exception as e:
                on_result(row, _error_row(row, f"{type(e).__name__}: {' '.join(str(e).split())}"), 1)
            fut.release()

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None


def make_engine(engine: str, *, workers: int | None = None, address: str | None = None,
                log_dir: str | None = None, **kw: Any) -> LocalEngine | DaskEngine:
    from flightsvc.campaign.spec import CampaignError

    if engine not in ENGINES:
        raise CampaignError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if workers is not None and workers < 1:
        raise CampaignError(f"--workers must be >= 1, got {workers}")
    if engine == "local":
        if address is not None:
            raise CampaignError("--address is for the dask engine (an existing scheduler)")
        return LocalEngine(workers=workers, log_dir=log_dir, **kw)
    return DaskEngine(workers=workers, address=address, log_dir=log_dir, **kw)
