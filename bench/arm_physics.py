"""Physics steps per second of the manipulator with its Delta arm as dynamics vs the same vehicle without
(the arm carried as fixed mass, ``PlantSim(profile, arm=False)``), issue 15's target: >= 50 %.

Run: ``python bench/arm_physics.py [--seconds 3] [--runs 5]``.  PlantSim stepped in 10 ms lockstep frames
(one Python call per frame), hovering, the arm tracking a moving end-effector target (a new IK target
every frame).  Interleaved runs, medians.  Prints ``name: value unit`` lines; the headline (last) is
``arm_physics_ratio`` (with / without).  Timing uses ``time.perf_counter`` (benchmark only).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from firmware_profiles import load_profile
from simplant.physics import rigid_body as rb
from simplant.physics.plant import PlantSim

FRAME_STEPS = 10


def _sim(arm: bool) -> PlantSim:
    sim = PlantSim(load_profile("manipulator_base"), arm=arm, arm_payload_kg=1.2 if arm else None)
    u = sim.hover_command()
    sim.set_state(pos_ned_m=[0.0, 0.0, -1e4], rotor_speed_rad_s=np.full(4, rb.rotor_speed_for_command(u, sim.params)))
    sim.set_motor_commands(np.full(4, u))
    sim.step(FRAME_STEPS)
    return sim


def run(sim: PlantSim, seconds: float) -> float:
    frames = int(seconds * 100)
    t0 = time.perf_counter()
    for k in range(frames):
        if sim.has_arm:  # the paper's experiment 1: x_E^D sinusoidal, period 0.5 pi s
            sim.set_arm_ee_target([0.07 * math.sin(4.0 * k * 0.01), 0.0, -0.22])
        sim.step(FRAME_STEPS)
    return frames * FRAME_STEPS / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="simulated seconds per run")
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args()
    with_arm, without = _sim(True), _sim(False)
    r_arm, r_no = [], []
    for _ in range(a.runs):
        r_no.append(run(without, a.seconds))
        r_arm.append(run(with_arm, a.seconds))
    m_arm, m_no = statistics.median(r_arm), statistics.median(r_no)
    print(f"physics_steps_per_s_no_arm: {m_no:.0f} steps/s")
    print(f"physics_steps_per_s_arm: {m_arm:.0f} steps/s")
    print(f"arm_physics_ratio: {m_arm / m_no:.2f} ratio")


if __name__ == "__main__":
    main()
