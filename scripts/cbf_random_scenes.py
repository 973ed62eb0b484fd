#!/usr/bin/env python3
"""Seeded random obstacle scenes flown with the ``cbf`` safety filter (issue 14, beyond the seed).

Each scene (``make_scene(seed)``): a random trajectory sized for ``quad_1kg`` (circle, helix, lemniscate or
line), 1 to 5 spheres placed on or near it (at random times along the reference, offset by up to 0.3 m,
radius 0.2-0.5 m; none within 0.5 m of the take-off column or the start), the paper's bounded disturbance
(``cbf:frame=enu``) on.  Each scene is flown in lockstep over the memory link (simplant in this process, the
same MAVLink bytes as over UDP) with the filter on every controller asked for; the true clearance and the
collisions come from the log (``flightsvc analyze``: ``min_clearance_m`` from /truth, ``collisions``).

    python scripts/cbf_random_scenes.py [--scenes 200] [--controllers smc_backstepping,lqi] [--loop pure|memory]
    python scripts/cbf_random_scenes.py --scenes 1 --controllers lqi --duration 4 --loop memory  # the script test

Prints ``name: value`` lines (collisions, clearance and tracking statistics per controller) and writes the
per-flight rows as JSON into ``--out``.  The figures of the full 200 are in docs/replication_cbf_paper.md.
"""

# test-args: --scenes 1 --controllers lqi --duration 2
from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

PROFILE = "quad_1kg"
ALTITUDE_M = 2.0
DISTURBANCE = "cbf:frame=enu"
START_NED_M = np.array([0.0, 0.0, -ALTITUDE_M])


def _trajectory_spec(rng: np.random.Generator) -> str:
    kind = rng.choice(["circle", "helix", "lemniscate", "line"])
    if kind == "circle":
        return f"circle:radius_m={rng.uniform(1.0, 2.0):.2f},period_s={rng.uniform(8.0, 12.0):.2f},laps=1"
    if kind == "helix":
        return (f"helix:radius_m={rng.uniform(1.0, 2.0):.2f},period_s={rng.uniform(8.0, 12.0):.2f},"
                f"climb_m_s={rng.uniform(0.0, 0.15):.3f},laps=1")
    if kind == "lemniscate":
        return f"lemniscate:a_m={rng.uniform(1.5, 2.5):.2f},period_s={rng.uniform(10.0, 14.0):.2f},laps=1"
    ang = rng.uniform(0.0, 2.0 * math.pi)
    d = rng.uniform(2.5, 4.0)
    return (f"line:north_m={d * math.cos(ang):.2f},east_m={d * math.sin(ang):.2f},up_m={rng.uniform(-0.3, 0.5):.2f},"
            f"time_s={rng.uniform(5.0, 8.0):.2f}")


def _clear_of_takeoff(c: np.ndarray, r: float) -> bool:
    """More than r + 0.5 m from the take-off column (0, 0, 0)-(0, 0, -ALTITUDE_M) and from the start."""
    down = min(max(c[2], -ALTITUDE_M), 0.0)
    return float(np.linalg.norm(c - np.array([0.0, 0.0, down]))) > r + 0.5


def make_scene(seed: int, duration_s: float | None = None) -> dict[str, Any]:
    """A seeded scene: ``{"seed", "trajectory", "duration_s", "obstacles": [spec, ...]}``."""
    from flightsvc.trajectories import make_trajectory

    rng = np.random.default_rng([14, int(seed)])
    for _ in range(50):
        spec = _trajectory_spec(rng)
        traj = make_trajectory(spec, START_NED_M, 0.0, duration_s)
        n = int(rng.integers(1, 6))
        obstacles = []
        for _ in range(20 * n):
            if len(obstacles) == n:
                break
            t = rng.uniform(0.25, 0.85) * traj.duration_s
            r = float(rng.uniform(0.2, 0.5))
            c = traj.sample(t).pos_ned_m + rng.normal(0.0, 0.15, 3).clip(-0.3, 0.3)
            if _clear_of_takeoff(c, r):
                obstacles.append(f"sphere:north_m={c[0]:.3f},east_m={c[1]:.3f},down_m={c[2]:.3f},radius_m={r:.3f}")
        if obstacles:
            return {"seed": int(seed), "trajectory": spec, "duration_s": traj.duration_s, "obstacles": obstacles}
    raise RuntimeError(f"scene {seed}: no obstacle could be placed")  # pragma: no cover


SETTLE_S = 3.0
"""After the trajectory the filtered controller keeps flying (a hover where the vehicle is) for this long:
the filter only acts while a controller flies, and the service's hold at the end is PX4's, unfiltered (a
vehicle still moving past an obstacle then drifted into it: two of the first nine memory-link scenes)."""


async def fly_scene(scene: dict[str, Any], controller: str, log: Path, safety: str | None = "cbf",
                    seed: int = 0) -> dict[str, Any]:
    """Fly one scene over the memory link (from a hover at 2 m: simplant's initial state, no takeoff; the
    trajectory with ``controller`` + ``safety``, then SETTLE_S of filtered hover); its metrics from the log."""
    from flightsvc.analysis import analyze
    from flightsvc.api import FlightService

    t0 = time.perf_counter()
    async with FlightService.simulate(profile=PROFILE, log=log, link="memory", seed=seed, world=scene["obstacles"],
                                      disturbance=DISTURBANCE,
                                      initial_state=f"pos_ned_m={START_NED_M[0]:g}/{START_NED_M[1]:g}/{START_NED_M[2]:g}"
                                      ) as svc:
        result = await svc.follow(scene["trajectory"], controller=controller, safety=safety,
                                  duration_s=scene["duration_s"])
        if result.completed:
            await svc.follow(f"hover:time_s={SETTLE_S}", controller=controller, safety=safety)
    m = analyze(log)
    return {"seed": scene["seed"], "controller": controller, "safety": safety, "trajectory": scene["trajectory"],
            "obstacles": len(scene["obstacles"]), "reason": result.reason, "fallbacks": result.fallbacks,
            "collisions": m.get("collisions"), "min_clearance_m": m.get("min_clearance_m"),
            "rmse_3d_m": m.get("rmse_3d_m"), "max_err_m": m.get("max_err_m"),
            "wall_s": time.perf_counter() - t0}


def fly_scene_pure(scene: dict[str, Any], controller: str, safety: str | None = "cbf",
                   seed: int = 0) -> dict[str, Any]:
    """The same scene in a pure lockstep loop, without MAVLink: simplant's VehicleCore (physics, sensors
    with the profile's noise, disturbance), started held at the hover point (``initial_state``) and released
    by OFFBOARD, and the controller + filter stepped with it at 100 Hz on the core's estimate (every frame;
    over MAVLink the pose comes at 30 Hz), thrust + torques -> motors through the service's ThrustMapping.
    A collision (true position inside an obstacle) ends the flight, as simplant's crash rule does."""
    from firmware_profiles import load_profile
    from firmware_profiles.scenario import InitialState
    from firmware_profiles.world import make_world
    from flightsvc.actuation import ThrustMapping
    from flightsvc.api import make_controller_or_error
    from flightsvc.control.base import VehicleState
    from flightsvc.trajectories import make_trajectory
    from simplant.core import VehicleCore
    from simplant.physics.disturbances import make_disturbance

    t_wall = time.perf_counter()
    prof = load_profile(PROFILE)
    world = make_world(scene["obstacles"])
    dist = make_disturbance(DISTURBANCE, mass_kg=prof.vehicle.mass_kg, inertia_kg_m2=prof.vehicle.inertia)
    core = VehicleCore(prof, seed=seed, disturbance=dist,
                       initial_state=InitialState(pos_ned_m=tuple(START_NED_M)))  # type: ignore[arg-type]
    ctrl = make_controller_or_error(controller, prof, safety=safety, world=world)
    mapping = ThrustMapping(prof)
    traj = make_trajectory(scene["trajectory"], START_NED_M, 0.0, scene["duration_s"])
    dt_us = 10_000
    u_hover, _ = mapping.motors_controls(prof.vehicle.mass_kg * 9.80665, np.zeros(3))
    core.set_actuator_target(u_hover)
    core.set_mode(6, 0)  # OFFBOARD: released from the hold
    t_start = core.t_us
    n = round((traj.duration_s + SETTLE_S) * 1e6 / dt_us)
    min_c, collisions, errs = math.inf, 0, []
    reason = "completed"
    for k in range(n):
        p, v, q, w = core.estimate()
        st = VehicleState(core.t_us, p, v, q, w)
        t = min(k * dt_us * 1e-6, traj.duration_s)
        ref = traj.sample(t, t_start)
        if k == 0:
            ctrl.reset(st, ref)
        cmd = ctrl.step(st, ref, dt_us * 1e-6)
        u, _ = mapping.motors_controls(cmd.thrust_n, cmd.torque_frd_nm)
        core.set_actuator_target(u)
        core.advance(dt_us)
        pos = np.asarray(core.truth_flat()[0:3])
        c = world.min_clearance_m(pos)
        min_c = min(min_c, c)
        if k * dt_us * 1e-6 <= traj.duration_s:
            errs.append(float(np.linalg.norm(pos - traj.sample(min((k + 1) * dt_us * 1e-6, traj.duration_s)).pos_ned_m)))
        if c < 0.0:
            collisions, reason = 1, "collision"
            break
    e = np.asarray(errs)
    return {"seed": scene["seed"], "controller": controller, "safety": safety, "trajectory": scene["trajectory"],
            "obstacles": len(scene["obstacles"]), "reason": reason, "fallbacks": 0, "collisions": collisions,
            "min_clearance_m": float(min_c), "rmse_3d_m": float(np.sqrt(np.mean(e * e))),
            "max_err_m": float(e.max()), "wall_s": time.perf_counter() - t_wall}


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    c = np.array([r["min_clearance_m"] for r in rows], dtype=float)
    e = np.array([r["rmse_3d_m"] for r in rows], dtype=float)
    return {"flights": len(rows), "collisions": int(sum(int(r["collisions"] or 0) for r in rows)),
            "incomplete": int(sum(r["reason"] != "completed" for r in rows)),
            "min_clearance_m": float(np.min(c)), "clearance_p5_m": float(np.percentile(c, 5)),
            "clearance_median_m": float(np.median(c)), "rmse_3d_median_m": float(np.median(e)),
            "rmse_3d_p95_m": float(np.percentile(e, 95)), "rmse_3d_max_m": float(np.max(e))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--controllers", default="smc_backstepping,lqi")
    ap.add_argument("--duration", type=float, default=None, help="cap every trajectory at this many seconds")
    ap.add_argument("--loop", choices=("pure", "memory"), default="pure",
                    help="pure: VehicleCore + controller in one lockstep loop, no MAVLink (the 200); memory: the "
                         "service over the in-memory MAVLink link (slower, the tests' sample)")
    ap.add_argument("--out", default=None, help="directory for cbf_random_scenes.json (default: none written)")
    ap.add_argument("--jsonl", default=None, help="append each flight's row to this file as it lands")
    args = ap.parse_args(argv)
    controllers = [c for c in args.controllers.split(",") if c]
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.first_seed, args.first_seed + args.scenes):
            scene = make_scene(k, args.duration)
            for ctrl in controllers:
                if args.loop == "pure":
                    row = fly_scene_pure(scene, ctrl, seed=k)
                else:
                    row = asyncio.run(fly_scene(scene, ctrl, Path(tmp) / f"s{k}_{ctrl}.mcap", seed=k))
                rows.append(row)
                if args.jsonl:
                    with open(args.jsonl, "a") as f:
                        f.write(json.dumps(row) + "\n")
                print(f"scene {k} {ctrl}: collisions {row['collisions']} min_clearance_m {row['min_clearance_m']:.3f} "
                      f"rmse_3d_m {row['rmse_3d_m']:.3f} ({row['reason']}, {row['obstacles']} obstacles)", flush=True)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "cbf_random_scenes.json").write_text(json.dumps(rows, indent=1))
    total = 0
    for ctrl in controllers:
        s = summarize([r for r in rows if r["controller"] == ctrl])
        total += s["collisions"]
        for key, val in s.items():
            print(f"{ctrl}_{key}: {val:.4f}" if isinstance(val, float) else f"{ctrl}_{key}: {val}")
    print(f"collisions_total: {total}")
    return 0 if total == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
