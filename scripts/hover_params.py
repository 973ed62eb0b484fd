#!/usr/bin/env python3
"""Mission script: read and change a parameter, take off, hover with the PX4 baseline, land.

    python scripts/hover_params.py [--connect udp://:14540]
"""

from __future__ import annotations

import argparse
import asyncio
import sys

from flightsvc.api import FlightService
from flightsvc.errors import FlightServiceError


async def main(args: argparse.Namespace) -> int:
    svc = (FlightService.connect(args.connect, profile=args.profile) if args.connect
           else FlightService.simulate(profile=args.profile, clock="lockstep"))
    async with svc:
        v = svc.vehicle
        assert v is not None
        xy_p = await v.get_param("MPC_XY_P")
        print(f"MPC_XY_P = {xy_p:.3f}")
        await v.set_param("MPC_XY_P", xy_p)
        await svc.takeoff(1.0)
        result = await svc.follow("hover:time_s=2", controller="px4")
        pos = v.position()
        print(f"hover: {result.reason}; position NED {pos.pos_ned_m.round(3) if pos else None}")
        await svc.land()
    return 0 if result.completed else 1


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", default=None)
    p.add_argument("--profile", default="crazyflie21")
    try:
        sys.exit(asyncio.run(main(p.parse_args())))
    except FlightServiceError as e:
        print(f"hover_params: error: {e}", file=sys.stderr)
        sys.exit(2)
