"""The realtime loop counts what pauses do (issue 18): deadlines of the fixed grid that passed without a
step, and the longest gap between two steps, in FollowResult and in ``analyze`` -- beside the jitter of the
steps that ran.  A real simplant process in realtime over UDP; the service's event loop is blocked once
for 0.5 s in the middle of the trajectory (as a VM freeze would)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

from flightsvc.analysis import analyze
from flightsvc.analysis.metrics import loop_gaps
from flightsvc.api import FlightService
from flightsvc.vehicle import PX4_MAIN_OFFBOARD

pytestmark = [pytest.mark.sitl, pytest.mark.wallclock]


def test_loop_gaps_closed_form() -> None:
    per = np.array([10_000.0] * 50 + [30_000.0, 10_000.0, 520_000.0] + [10_000.0] * 50)
    missed, longest = loop_gaps(per)
    assert missed == 2 + 51 and longest == 520_000.0
    assert loop_gaps(np.array([10_000.0, 10_400.0, 9_700.0])) == (0, 10_400.0)


def test_blocked_loop_is_counted_as_missed_deadlines(tmp_path: Path) -> None:
    log = tmp_path / "rt.mcap"
    block_s = 0.5

    async def main() -> object:
        async with FlightService.simulate("crazyflie21", clock="realtime", log=log) as svc:
            await svc.takeoff(1.0)
            v = svc.vehicle
            assert v is not None
            t_offboard: list[float] = []
            done = []

            def freeze(msg: object, t_us: int | None) -> None:
                if not t_offboard and v.in_mode(PX4_MAIN_OFFBOARD):
                    t_offboard.append(time.monotonic())
                if not done and t_offboard and time.monotonic() > t_offboard[0] + 1.0:  # 1 s into the trajectory
                    done.append(1)
                    time.sleep(block_s)  # blocks the whole event loop

            follow = asyncio.ensure_future(svc.follow("hover", controller="lqi", duration_s=3.0))
            v.add_tap(freeze)
            result = await follow
            v.remove_tap(freeze)
            assert done
            await svc.land()
            return result

    r = asyncio.run(main())
    assert r.completed  # type: ignore[attr-defined]
    missed = r.missed_deadlines  # type: ignore[attr-defined]
    # 0.5 s at 100 Hz: ~49 deadlines skipped (+ a few for the VM's own freezes, if one fell in the run)
    assert 45 <= missed <= 49 + 250
    assert r.longest_gap_us >= block_s * 1e6  # type: ignore[attr-defined]
    due = r.steps + missed  # type: ignore[attr-defined]
    assert due == pytest.approx(300, abs=3)  # 3 s of a 100 Hz grid were due
    m = analyze(log)
    assert m["longest_gap_us"] >= block_s * 1e6
    assert abs(m["missed_deadlines"] - missed) <= 2
