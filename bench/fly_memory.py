#!/usr/bin/env python3
"""The whole stack in lockstep in ONE process: simplant's server and core + the service over the in-memory link.

The missions of ``bench/fly_lockstep.py`` (crazyflie21, LQI at 100 Hz, ``--duration`` s of trajectory,
default 60), flown ``--runs`` times (default 3) without the MCAP log, then as many times with it; each run's
figures are printed (``vehicle_wall_per_frame_us``: the time inside the vehicle's ``receive``, grant to
next frame; the service's CPU figures include it).  ``memory_lockstep_rtf_no_log`` is the median without the
log, and last, the headline ``memory_lockstep_rtf``: the median with the log on.  ``--parts`` adds each
run's CPU time per frame of the vehicle's and the service's parts (``parts_*_us``; timed runs are slower).
"""

from __future__ import annotations

import asyncio
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from fly_lockstep import parser, runs


async def main() -> None:
    args = parser(__doc__).parse_args()
    no_log = await runs(args, link="memory", log_on=False, label="no_log_")
    print(f"memory_lockstep_rtf_no_log: {no_log:.1f}", flush=True)
    with_log = await runs(args, link="memory", log_on=True, label="")
    print(f"memory_lockstep_rtf: {with_log:.1f}")


if __name__ == "__main__":
    asyncio.run(main())
