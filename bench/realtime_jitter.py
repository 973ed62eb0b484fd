#!/usr/bin/env python3
"""60 s of realtime offboard flight against simplant (realtime clock): the 100 Hz setpoint loop's period
jitter (actual tick time minus its absolute deadline, time.monotonic) of the steps that ran, and the
deadlines that passed without a step (VM freezes, overruns) with the longest gap between two steps.  Prints
``jitter_p99_us`` last."""

from __future__ import annotations

import argparse
import asyncio

from flightsvc.api import FlightService


async def main(args: argparse.Namespace) -> None:
    async with FlightService.simulate(profile=args.profile, clock="realtime") as svc:
        await svc.takeoff(1.0)
        result = await svc.follow("hover", controller=args.controller, duration_s=args.duration)
        await svc.land()
    print(f"result: {result.reason}")
    print(f"steps: {result.steps}")
    print(f"deadlines_due: {result.steps + result.missed_deadlines}")
    print(f"missed_deadlines: {result.missed_deadlines}")
    print(f"longest_gap_us: {result.longest_gap_us:.0f} us")
    print(f"step_p99_us: {result.step_p99_us:.1f} us")
    print(f"jitter_p99_us: {result.jitter_p99_us:.1f} us")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="crazyflie21")
    p.add_argument("--controller", default="px4")
    p.add_argument("--duration", type=float, default=60.0)
    asyncio.run(main(p.parse_args()))
