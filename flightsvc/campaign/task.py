"""One campaign run: a pure task function, row in, result row out (the same function for every engine).

``run_row(row)`` flies the row's mission (takeoff to ``altitude_m``, then the trajectory with the
controller and estimator, no landing) on the in-process vehicle over the memory link in lockstep, with
the true plant scaled by the row's mass/inertia factors and its sensor sigmas (simplant ``--uncertainty``
/ ``--sensor-noise``), logs into memory (:mod:`flightsvc.campaign.memlog`; or an MCAP file in ``log_dir``),
runs the project's one analysis on it and returns the row's result: ``run_id``, ``status`` (``ok`` / ``diverged`` / ``failed``
/ ``error``), ``reason``, ``duration_s`` (wall), ``worker`` and one column per metric.  It never raises:
every failure is a result row with its one-line reason.  Same row -> same result, bit for bit (lockstep:
the vehicle's time only moves when the service grants it, every random stream is seeded from the row).
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

STATUSES = ("ok", "diverged", "failed", "error")


def _uncertainty_spec(row: Mapping[str, Any]) -> str:
    m = float(row.get("mass_scale", 1.0))
    j = [float(row.get(f"inertia_scale_{a}", 1.0)) for a in "xyz"]
    if m == 1.0 and j == [1.0, 1.0, 1.0]:
        return ""
    return f"mass={m!r},inertia={j[0]!r}/{j[1]!r}/{j[2]!r}"


def simplant_args(row: Mapping[str, Any]) -> tuple[str, ...]:
    """The ``simplant serve`` options the row's plant needs beyond the profile and the service's own
    (``uncertainty=`` and ``initial_state=`` go through ``FlightService.simulate``)."""
    return ("--sensor-noise", str(row["sensor_noise"])) if row.get("sensor_noise") else ()


async def fly_row(row: Mapping[str, Any], log: Path | Any) -> Any:
    """The row's mission into ``log`` (an MCAP file path, or a :class:`~flightsvc.campaign.memlog.MemoryLog`);
    returns the FollowResult (raises FlightServiceError)."""
    from flightsvc.api import FlightService

    kw: dict[str, Any] = {}
    unc = _uncertainty_spec(row)
    if unc:
        kw["uncertainty"] = unc
    if row.get("initial_state"):
        kw["initial_state"] = row["initial_state"]
    if row.get("world"):
        kw["world"] = row["world"]
    md = {"campaign": row.get("campaign"), "run_id": row.get("run_id"), "group": row.get("group"),
          "trajectory": row["trajectory"], "controller": row["controller"], "seed": int(row["seed"]),
          "disturbance": row.get("disturbance") or "none"}
    file_log = isinstance(log, (str, os.PathLike))
    svc = FlightService.simulate(str(row["profile"]), clock="lockstep", seed=int(row["seed"]),
                                 log=log if file_log else None, metadata=md,
                                 disturbance=row.get("disturbance") or None, simplant_args=simplant_args(row),
                                 link="memory", log_writer="inline", **kw)
    if not file_log:
        from flightsvc.campaign.memlog import AnalysisRecorder

        svc.log = log  # the in-memory log: the service writes to it as to its MCAP writer
        svc._recorder = AnalysisRecorder()
    async with svc:
        if not row.get("initial_state"):
            await svc.takeoff(float(row.get("altitude_m") or 1.0))
        dur = row.get("duration_s")
        dur = None if dur is None or (isinstance(dur, float) and math.isnan(dur)) else float(dur)
        return await svc.follow(str(row["trajectory"]), str(row["controller"]), duration_s=dur,
                                estimator=str(row.get("estimator") or "vehicle"), safety=row.get("safety") or None)


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return f"{type(e).__name__}: {text}"[:500]


def run_row(row: Mapping[str, Any], log_dir: str | None = None) -> dict[str, Any]:
    """Fly one row; the result row (see the module doc).  Never raises for a flight's own failure."""
    from flightsvc.analysis import analyze, analyze_log

    t0 = time.perf_counter()
    metrics = [m for m in str(row.get("metrics") or "rmse_3d_m").split(",") if m]
    out: dict[str, Any] = {"run_id": row["run_id"], "status": "error", "reason": "",
                           "worker": f"{socket.gethostname()}:{os.getpid()}"}
    out.update(dict.fromkeys(metrics, float("nan")))
    log: Any
    if log_dir:
        Path(log_dir).mkdir(parents=True, exist_ok=True)
        log = Path(log_dir) / f"{row['run_id']}.mcap"
    else:
        from flightsvc.campaign.memlog import MemoryLog

        log = MemoryLog()
    try:
        result = asyncio.run(fly_row(row, log))
        status, reason = ("ok", "") if result.completed else ("failed", f"{result.reason}: {result.text}")
    except Exception as e:
        status, reason = "error", _one_line(e)
    written = log.messages if not log_dir else log.exists() and log.stat().st_size > 0
    if written:
        try:
            m = analyze(log) if log_dir else analyze_log(log.flight_log())
            for k in metrics:
                v = m.get(k)
                out[k] = float(v) if isinstance(v, (int, float)) and v is not None else float("nan")
            max_err = m.get("max_err_m")
            limit = float(row.get("diverged_m") or math.inf)
            if status == "ok" and isinstance(max_err, (int, float)) and not max_err <= limit:
                status, reason = "diverged", f"max_err_m {max_err:.3f} m > {limit:g} m"
            if status == "ok" and any(math.isnan(out[k]) for k in metrics):
                bad = [k for k in metrics if math.isnan(out[k])]
                status, reason = "failed", f"no value for {', '.join(bad)}"
        except Exception as e:
            if status == "ok":
                status, reason = "error", "analysis: " + _one_line(e)
    out["status"], out["reason"] = status, reason
    out["duration_s"] = time.perf_counter() - t0
    return out


def run_rows(rows: list[Mapping[str, Any]], log_dir: str | None = None) -> list[dict[str, Any]]:
    """Several rows in this process, one after the other (a batch for an engine)."""
    return [run_row(r, log_dir) for r in rows]
