#!/usr/bin/env python3
"""The whole stack in lockstep: simplant process + service + MCAP log, LQI at 100 Hz on crazyflie21.

Prints the controller step time and, last, ``stack_lockstep_rtf`` (simulated seconds of the trajectory per
wall second, measured over the OFFBOARD trajectory segment only).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import tempfile

from flightsvc.api import FlightService


async def main(args: argparse.Namespace) -> None:
    with tempfile.TemporaryDirectory() as d:
        log = os.path.join(d, "bench.mcap") if not args.no_log else None
        async with FlightService.simulate(profile=args.profile, clock="lockstep", log=log) as svc:
            await svc.takeoff(1.0)
            result = await svc.follow(args.trajectory, controller=args.controller, duration_s=args.duration)
            await svc.land()
        sim_s = (result.t_end_us - result.t_start_us) / 1e6 if result.t_end_us and result.t_start_us else 0.0
        wall = result.wall_s  # wall time of the same segment (trajectory start to the end)
        print(f"result: {result.reason}")
        print(f"steps: {result.steps}")
        print(f"step_p50_us: {result.step_us_p50:.1f} us")
        print(f"step_p99_us: {result.step_us_p99:.1f} us")
        print(f"wall_s: {wall:.3f} s")
        print(f"stack_lockstep_rtf: {sim_s / wall:.1f}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="crazyflie21")
    p.add_argument("--controller", default="lqi")
    p.add_argument("--trajectory", default="circle")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--no-log", action="store_true")
    asyncio.run(main(p.parse_args()))
