#!/usr/bin/env python3
"""The whole stack in lockstep: simplant process + service + MCAP log, LQI at 100 Hz on crazyflie21.

Flies ``--runs`` missions (default 3) of ``--duration`` seconds (default 60) of trajectory each and prints,
per run, the controller step time (``controller.step`` only), the runner's tick (state, reference, step,
setpoint sent, log records built; writing them and the frame's telemetry to the log follows the grant, while
the vehicle computes the next frame), the service's and the vehicle's CPU time per lockstep frame during
``follow()`` and the run's real-time factor (simulated seconds of the trajectory per wall second, measured
over the OFFBOARD trajectory segment only); last, ``stack_lockstep_rtf``: the median of the runs.

``bench/fly_memory.py`` flies the same missions over the in-memory link (one process).  With ``--parts``
(memory link only) each run also prints the CPU time per lockstep frame of the vehicle's and the service's
parts (``parts_*_us``: thread CPU time inside each part, nested parts included in their callers; the
timers cost a few microseconds per call, so those runs are slower than untimed ones).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import resource
import statistics
import tempfile
import time
from typing import Any


def _proc_cpu_s(pid: int) -> float:
    """user + system CPU seconds of a process (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            parts = f.read().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


class _VehicleTimer:
    """In-process vehicle (memory link): the wall time spent inside its ``receive`` (grant -> next frame)."""

    def __init__(self, sim: Any) -> None:
        self.total_s = 0.0
        inner = sim.receive
        clock = time.perf_counter

        def receive(data: bytes) -> None:
            t0 = clock()
            inner(data)
            self.total_s += clock() - t0

        sim.receive = receive  # the link looks the method up at every send


PARTS: tuple[tuple[str, str, str], ...] = (
    # (module, class, method): the vehicle, then the service, roughly in the order of a frame
    ("simplant.server.memory", "MemoryVehicle", "receive"),
    ("simplant.server.mavserver", "MavServer", "receive_datagram"),
    ("simplant.core.vehicle", "VehicleCore", "advance"),
    ("simplant.core.vehicle", "VehicleCore", "_commander_tick"),
    ("simplant.core.vehicle", "VehicleCore", "_run_period"),
    ("simplant.server.mavserver", "MavServer", "begin_frame"),
    ("simplant.server.streams", "Streams", "due_into"),
    ("simplant.server.codec", "FrameBatch", "encode"),
    ("flightsvc.link.transport", "Link", "_decode_deliver"),
    ("flightsvc.link.codec", "MavCodec", "scan_lazy"),
    ("flightsvc.offboard", "OffboardSession", "_on_frame"),
    ("flightsvc.offboard", "OffboardSession", "_tick"),
    ("flightsvc.runner", "ControlRunner", "state"),
    ("flightsvc.runner", "ControlRunner", "step"),
    ("flightsvc.runner", "ControlRunner", "send"),
    ("flightsvc.vehicle", "VehicleSession", "send_args"),
    ("flightsvc.runner", "ControlRunner", "log_tick"),
    ("flightsvc.runner", "ControlRunner", "flush_log"),
    ("flightsvc.trajectories", "Trajectory", "sample"),
    ("flightsvc.vehicle", "VehicleSession", "_run_late_taps"),
    ("flightsvc.api", "FlightService", "_log_messages"),
    ("flightsvc.telemetry.recorder", "TelemetryRecorder", "records"),
    ("flightsvc.telemetry.mcap_log", "McapLogWriter", "write_many"),
)


class _PartTimers:
    """Thread CPU time inside each of :data:`PARTS` (class attributes wrapped while the context is open)."""

    def __init__(self) -> None:
        self.ns: dict[str, int] = {}
        self._saved: list[tuple[type, str, Any]] = []

    def __enter__(self) -> _PartTimers:
        import importlib

        clock = time.thread_time_ns
        for mod, cls_name, meth in PARTS:
            cls = getattr(importlib.import_module(mod), cls_name)
            inner = cls.__dict__[meth]
            key = f"{cls_name}.{meth}"
            self.ns[key] = 0

            def timed(*a: Any, _f: Any = inner, _k: str = key, ns: dict[str, int] = self.ns, **kw: Any) -> Any:
                t0 = clock()
                try:
                    return _f(*a, **kw)
                finally:
                    ns[_k] += clock() - t0

            self._saved.append((cls, meth, inner))
            setattr(cls, meth, timed)
        return self

    def reset(self) -> None:
        for k in self.ns:
            self.ns[k] = 0

    def __exit__(self, *exc: object) -> None:
        for cls, meth, inner in reversed(self._saved):
            setattr(cls, meth, inner)
        self._saved.clear()


async def fly(args: argparse.Namespace, *, link: str, log_on: bool) -> dict[str, float | str]:
    parts = _PartTimers() if getattr(args, "parts", False) and link == "memory" else None
    if parts is None:
        return await _fly(args, link=link, log_on=log_on, parts=None)
    with parts:
        return await _fly(args, link=link, log_on=log_on, parts=parts)


async def _fly(args: argparse.Namespace, *, link: str, log_on: bool, parts: _PartTimers | None
               ) -> dict[str, float | str]:
    """One mission (takeoff, ``--duration`` s of trajectory, land); the figures of its trajectory segment."""
    import flightsvc.estimation
    import flightsvc.trajectories  # noqa: F401
    from flightsvc.api import FlightService

    with tempfile.TemporaryDirectory() as d:
        log = os.path.join(d, "bench.mcap") if log_on else None
        async with FlightService.simulate(profile=args.profile, clock="lockstep", log=log, link=link,
                                          log_writer=args.log_writer) as svc:
            await svc.takeoff(1.0)
            comp = getattr(svc, "companion", None)
            pid = comp.proc.pid if comp is not None and comp.proc is not None else None
            timer = _VehicleTimer(svc.sim) if svc.sim is not None else None
            frames0 = svc.vehicle.frames
            if parts is not None:
                parts.reset()
            ru0 = resource.getrusage(resource.RUSAGE_SELF)
            cpu0, veh0, wall0 = time.process_time(), _proc_cpu_s(pid) if pid else float("nan"), time.monotonic()
            result = await svc.follow(args.trajectory, controller=args.controller, duration_s=args.duration)
            ru1 = resource.getrusage(resource.RUSAGE_SELF)
            cpu1, veh1, wall1 = time.process_time(), _proc_cpu_s(pid) if pid else float("nan"), time.monotonic()
            frames = max(svc.vehicle.frames - frames0, 1)
            part_ns = dict(parts.ns) if parts is not None else {}
            await svc.land()
    sim_s = (result.t_end_us - result.t_start_us) / 1e6 if result.t_end_us and result.t_start_us else 0.0
    wall = result.wall_s  # wall time of the same segment (trajectory start to the end)
    out: dict[str, float | str] = {
        "result": result.reason,
        "steps": result.steps,
        "step_p50_us": result.step_p50_us,
        "step_p99_us": result.step_p99_us,
        "tick_p50_us": result.tick_p50_us,
        "tick_p99_us": result.tick_p99_us,
        "frame_wall_us": (wall1 - wall0) / frames * 1e6,
        "service_cpu_per_frame_us": (cpu1 - cpu0) / frames * 1e6,
        "service_user_per_frame_us": (ru1.ru_utime - ru0.ru_utime) / frames * 1e6,
        "service_sys_per_frame_us": (ru1.ru_stime - ru0.ru_stime) / frames * 1e6,
        "service_ctx_switches_per_frame": (ru1.ru_nvcsw + ru1.ru_nivcsw - ru0.ru_nvcsw - ru0.ru_nivcsw) / frames,
    }
    if timer is not None:  # one process: the vehicle's share of it
        out["vehicle_wall_per_frame_us"] = timer.total_s / frames * 1e6
    else:
        out["vehicle_cpu_per_frame_us"] = (veh1 - veh0) / frames * 1e6
    if parts is not None:
        for k, v in part_ns.items():
            out[f"parts_{k.replace('.', '_')}_us"] = v / frames / 1e3
    out["wall_s"] = wall
    out["rtf"] = sim_s / wall if wall > 0 else float("nan")
    return out


def _unit(key: str) -> str:
    return " us" if key.endswith("_us") else (" s" if key.endswith("_s") else "")


async def runs(args: argparse.Namespace, *, link: str, log_on: bool, label: str) -> float:
    """``args.runs`` missions; prints each run's figures (``label`` in front) and returns the median RTF."""
    rtfs = []
    for i in range(args.runs):
        r = await fly(args, link=link, log_on=log_on)
        for k, v in r.items():
            text = f"{v:.1f}" if isinstance(v, float) else str(v)
            print(f"{label}run{i + 1}_{k}: {text}{_unit(k)}", flush=True)
        rtfs.append(float(r["rtf"]))
    return statistics.median(rtfs)


def parser(doc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--profile", default="crazyflie21")
    p.add_argument("--controller", default="lqi")
    p.add_argument("--trajectory", default="circle")
    p.add_argument("--duration", type=float, default=60.0, help="trajectory seconds per run (default 60)")
    p.add_argument("--runs", type=int, default=3, help="missions flown; the headline is their median (default 3)")
    p.add_argument("--log-writer", choices=("auto", "inline", "process"), default="auto",
                   help="FlightService(log_writer=...): auto = inline below 4 CPUs (default auto)")
    p.add_argument("--parts", action="store_true",
                   help="memory link: CPU time per frame of each part of the vehicle and the service (slower)")
    return p


async def main(args: argparse.Namespace) -> None:
    rtf = await runs(args, link="udp", log_on=not args.no_log, label="")
    print(f"stack_lockstep_rtf: {rtf:.1f}")


if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--no-log", action="store_true")
    asyncio.run(main(p.parse_args()))
