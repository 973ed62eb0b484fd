#!/usr/bin/env python3
"""Lockstep real-time factor of ``simplant hil`` (the PX4 simulator bridge) flown by the PX4 stand-in.

Two processes, as with a real PX4 SITL: ``simplant hil --listen tcp://127.0.0.1:0`` (a subprocess) and the
stand-in of ``tests/hil_standin.py`` (this process) connected over TCP, hover at 1 m then a climb, 250 Hz
HIL_SENSOR steps, ``--duration`` s of simulation time per run (default 20), ``--runs`` runs (default 3).
Per run: the RTF and the CPU each side spent per step in the flight loop.  Headline, last:
``hil_lockstep_rtf``, the median.  Before it, ``hil_part_*_p50``: per part of a step in one process (no
socket), the median wall time of the bridge's ``sensor_frame`` / ``receive`` / ``advance`` and of the
stand-in's answer; ``hil_bridge_only_step`` / ``_rtf``: the bridge's own mean cost per step so.
``python_loop_1k_us`` (a 1000-iteration Python loop, median of 200) and ``load_average_1min`` say how busy
this machine was during the run, to compare figures taken under different loads.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from simplant.hil import HilBridge, HilConfig  # noqa: E402
from tests.hil_standin import Px4StandIn  # noqa: E402


def python_loop_us() -> float:
    out = []
    for _ in range(200):
        t0 = time.perf_counter()
        s = 0
        for i in range(1000):
            s += i
        out.append((time.perf_counter() - t0) * 1e6)
    return statistics.median(out)


def one_run(profile: str, duration_s: float) -> tuple[float, float, float]:
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-m", "simplant", "hil", "--profile", profile, "--listen", "tcp://127.0.0.1:0",
                          "--duration", str(duration_s), "--freewheel-wait", "30", "--accept-timeout", "120"],
                         stdout=subprocess.PIPE, text=True, env=env)
    assert p.stdout is not None
    line = p.stdout.readline()
    m = re.search(r"listen=tcp://[^:]+:(\d+)", line)
    if not m:
        p.kill()
        raise SystemExit(f"hil_lockstep: simplant hil did not start: {line.strip()!r}")
    s = Px4StandIn(profile, lambda t: 1.0 if t < duration_s / 2 else 1.5, record=False)
    s.connect("127.0.0.1", int(m.group(1)))
    cpu0 = time.process_time()
    s.run()
    standin_cpu = time.process_time() - cpu0
    rest = p.stdout.read()
    status = p.wait()
    done = re.search(r"rtf=([0-9.]+) cpu_s=([0-9.]+) steps=(\d+)", rest)
    if status != 0 or not done:
        raise SystemExit(f"hil_lockstep: simplant hil failed: {rest.strip()!r}")
    steps = int(done.group(3))
    bridge_cpu = float(done.group(2))  # the bridge's loop only (its start-up excluded)
    return float(done.group(1)), bridge_cpu / steps * 1e6, standin_cpu / steps * 1e6


def bridge_only_us(profile: str, steps: int = 2500) -> tuple[float, dict[str, float]]:
    """The bridge's own cost per step in this process, no socket: sensor frame, the stand-in's answer to it
    (its lean wire path and flight code), receive, advance.  Returns the bridge's wall time per step (the
    stand-in's part excluded) and the median wall time of each part."""
    b = HilBridge(HilConfig(profile=profile))
    s = Px4StandIn(profile, record=False)
    mav = s.mav
    b.receive(mav.command_long_encode(0, 0, 511, 0, 115, 5000, 0, 0, 0, 0, 0).pack(mav))  # 200 Hz truth, as PX4
    parts: dict[str, list[int]] = {"sensor_frame": [], "standin_answer": [], "receive": [], "advance": []}
    pc = time.perf_counter_ns
    for _ in range(steps):
        t0 = pc()
        frame = b.sensor_frame()
        t1 = pc()
        reply, _ = s.answer_frames(frame)
        t2 = pc()
        b.receive(reply)
        t3 = pc()
        b.advance()
        t4 = pc()
        for k, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            parts[k].append(dt)
    bridge_ns = sum(sum(parts[k]) for k in ("sensor_frame", "receive", "advance"))
    return bridge_ns / steps / 1e3, {k: statistics.median(v) / 1e3 for k, v in parts.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="crazyflie21")
    ap.add_argument("--duration", type=float, default=20.0, help="simulation seconds per run (default 20)")
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    print(f"load_average_1min_before: {os.getloadavg()[0]:.1f}", flush=True)
    print(f"python_loop_1k_us: {python_loop_us():.1f} us", flush=True)
    rtfs, bridge, standin = [], [], []
    for i in range(args.runs):
        rtf, b_us, s_us = one_run(args.profile, args.duration)
        rtfs.append(rtf)
        bridge.append(b_us)
        standin.append(s_us)
        print(f"run{i}_rtf: {rtf:.2f}x", flush=True)
        print(f"run{i}_bridge_cpu_per_step: {b_us:.0f} us", flush=True)
        print(f"run{i}_standin_cpu_per_step: {s_us:.0f} us", flush=True)
    res = sorted((bridge_only_us(args.profile) for _ in range(3)), key=lambda r: r[0])
    only, parts = res[1]
    for k, v in parts.items():
        print(f"hil_part_{k}_p50: {v:.1f} us")
    print(f"hil_bridge_only_step: {only:.0f} us (in process, no socket; mean of sensor_frame + receive + advance)")
    print(f"hil_bridge_only_rtf: {HilBridge(HilConfig(profile=args.profile)).imu_dt_us / only:.1f}x")
    print(f"hil_bridge_cpu_per_step: {statistics.median(bridge):.0f} us")
    print(f"hil_standin_cpu_per_step: {statistics.median(standin):.0f} us")
    print(f"python_loop_1k_us_after: {python_loop_us():.1f} us")
    print(f"load_average_1min: {os.getloadavg()[0]:.1f}")
    print(f"hil_lockstep_rtf: {statistics.median(rtfs):.2f}x")


if __name__ == "__main__":
    main()
