"""MPC step time over a real trajectory's sequence of problems: each case flies a lockstep flight over the
memory link (the whole stack: the runner's preview, warm starts as in flight, its raised GC threshold) and
the runner's own timing of ``controller.step`` (``/loop`` ``step_us``) gives p50 / p99.

Run: ``python bench/mpc_step.py [--runs 3] [--duration 15] [--cases mpc_sparse,mpc_osqp,mpc,mpci,nmpc]``.
Prints ``name: value unit`` lines, medians over the runs; the headline (last line) is ``nmpc_step_p99_us``
(``nan`` with a skip line when ``nmpc`` is not registered).  Targets on this machine (issue 12): linear MPC
p99 <= 150 us, NMPC p99 <= 1000 us.  ``mpc_sparse`` is the same QP in OSQP's sparse form (the measurement
behind the condensed default; docs/mpc.md), ``mpc_osqp`` the condensed QP with OSQP (the oracle path)
instead of the default compiled active set.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
from pathlib import Path

from flightsvc.analysis import analyze
from flightsvc.api import FlightService
from flightsvc.control import CONTROLLER_REGISTRY

# name -> (controller spec, profile, trajectory); the registry name is the spec's part before ':'
CASES: dict[str, tuple[str, str, str]] = {
    "mpc_sparse": ("mpc:form=sparse,max_iter=4000", "quad_1p25kg", "spiral"),
    "mpc_osqp": ("mpc:solver=osqp", "quad_1p25kg", "spiral"),
    "mpc": ("mpc", "quad_1p25kg", "spiral"),
    "mpci": ("mpci", "quad_1p25kg", "spiral"),
    "nmpc": ("nmpc", "crazyflie21", "helix"),  # the Crazyflie paper's MPC (nmpc helper), last: the headline
}


async def _fly(spec: str, profile: str, trajectory: str, duration_s: float, log: Path) -> dict:
    async with FlightService.simulate(profile=profile, log=log, seed=1, link="memory") as svc:
        await svc.takeoff(1.0)
        result = await svc.follow(trajectory, controller=spec, duration_s=duration_s)
        await svc.land()
    if not result.completed or result.fallbacks:
        raise RuntimeError(f"{spec}: flight {result.reason}, {result.fallbacks} fallback(s)")
    return analyze(log)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=15.0, help="trajectory seconds per run")
    ap.add_argument("--cases", default=",".join(CASES))
    args = ap.parse_args()
    names = [n.strip() for n in args.cases.split(",") if n.strip()]
    registered = set(CONTROLLER_REGISTRY.names(include_hidden=True))
    out = Path(tempfile.mkdtemp(prefix="mpc_step_"))
    for name in names:
        spec, profile, traj = CASES[name]
        if spec.split(":")[0] not in registered:
            print(f"# {name}: controller {spec.split(':')[0]!r} is not registered in this tree: skipped")
            print(f"{name}_step_p99_us: nan us")
            continue
        p50s, p99s = [], []
        for run in range(args.runs):
            m = asyncio.run(_fly(spec, profile, traj, args.duration, out / f"{name}_{run}.mcap"))
            p50s.append(float(m["step_p50_us"]))
            p99s.append(float(m["step_p99_us"]))
        print(f"# {name}: {spec} on {profile}, {traj} {args.duration:g} s x {args.runs}; p99 of the runs: "
              + ", ".join(f"{x:.0f}" for x in p99s), flush=True)
        print(f"{name}_step_p50_us: {statistics.median(p50s):.1f} us")
        print(f"{name}_step_p99_us: {statistics.median(p99s):.1f} us", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
