#!/usr/bin/env python3
"""Mission script: take off, fly a circle with LQI, hold, land -- on the embedded simulator (lockstep) or on
a vehicle given by URL.

    python scripts/fly_circle.py [--connect udp://:14540] [--controller lqi] [--laps 1] [--log run.mcap]
"""

from __future__ import annotations

import argparse
import asyncio
import sys

from flightsvc.api import FlightService
from flightsvc.errors import FlightServiceError


async def main(args: argparse.Namespace) -> int:
    if args.connect:
        svc = FlightService.connect(args.connect, profile=args.profile, log=args.log)
    else:
        svc = FlightService.simulate(profile=args.profile, clock="lockstep", log=args.log)
    async with svc:
        await svc.takeoff(1.0)
        result = await svc.follow(f"circle:radius_m={args.radius},period_s=8,laps={args.laps}",
                                  controller=args.controller)
        print(f"follow: {result.reason} ({result.text}); {result.steps} steps, step p99 "
              f"{result.step_p99_us:.0f} us")
        await svc.land()
        print("landed")
    return 0 if result.completed else 1


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", default=None)
    p.add_argument("--profile", default="crazyflie21")
    p.add_argument("--controller", default="lqi")
    p.add_argument("--radius", type=float, default=0.5)
    p.add_argument("--laps", type=float, default=1.0)
    p.add_argument("--log", default=None)
    try:
        sys.exit(asyncio.run(main(p.parse_args())))
    except FlightServiceError as e:
        print(f"fly_circle: error: {e}", file=sys.stderr)
        sys.exit(2)
