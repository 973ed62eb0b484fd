"""Physics step throughput of simplant (one vehicle, with/without wind and sensors, and a batch).

Run: ``python bench/physics_step.py [--profile crazyflie21] [--seconds 20] [--batch 64]``.
Prints ``name: value unit`` lines; the headline (last line) is ``physics_steps_per_s``: PlantSim stepped in
10 ms lockstep frames (one Python call per frame), no disturbance, no sensors.
Timing uses ``time.perf_counter`` (benchmark only; the physics never reads a clock).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

from firmware_profiles import load_profile
from simplant.physics import rigid_body as rb
from simplant.physics.plant import PlantSim
from simplant.physics.sensors import SensorSuite

FRAME_STEPS = 10  # 10 ms lockstep frame at 1 kHz


def _flying(sim: PlantSim) -> None:
    u = sim.hover_command() * 1.001
    w = rb.rotor_speed_for_command(u, sim.params)
    sim.set_state(pos_ned_m=[0.0, 0.0, -50.0], rotor_speed_rad_s=[w] * sim.n_rotors)
    sim.set_motor_commands([u * 1.0, u * 1.001, u, u * 0.999])


def bench_kernel(profile, steps: int) -> float:
    params = rb.pack_params(profile)
    x = rb.initial_state(profile.geometry.n_rotors)
    x[rb.IX_POS + 2] = -50.0
    u = np.full(profile.geometry.n_rotors, 0.5)
    z = np.zeros((steps, 3))
    rb.advance(x, u, params, z, z, z, 1e-3, 10)  # compile / load cache
    t0 = time.perf_counter()
    rb.advance(x, u, params, z, z, z, 1e-3, steps)
    return steps / (time.perf_counter() - t0)


def bench_rk4_call(profile, steps: int) -> float:
    """One rk4_step + ground_contact call per step from Python (call overhead included)."""
    params = rb.pack_params(profile)
    x = rb.initial_state(profile.geometry.n_rotors)
    x[rb.IX_POS + 2] = -50.0
    u = np.full(profile.geometry.n_rotors, 0.5)
    z3 = np.zeros(3)
    rb.rk4_step(x, u, params, z3, z3, z3, 1e-3)
    t0 = time.perf_counter()
    for _ in range(steps):
        rb.rk4_step(x, u, params, z3, z3, z3, 1e-3)
        rb.ground_contact(x, params)
    return steps / (time.perf_counter() - t0)


def bench_plant(profile, steps: int, disturbance=None, sensors: bool = False, sensor_every: int = 1) -> float:
    sim = PlantSim(profile, disturbance=disturbance, seed=1)
    suite = SensorSuite(profile.sensors, seed=1) if sensors else None
    _flying(sim)
    sim.step(FRAME_STEPS)
    frames = steps // FRAME_STEPS
    t0 = time.perf_counter()
    for i in range(frames):
        sim.step(FRAME_STEPS)
        if suite is not None and i % sensor_every == 0:
            x = sim.state
            suite.estimate(x)
            suite.imu(x, sim.specific_force_frd_m_s2)
    return frames * FRAME_STEPS / (time.perf_counter() - t0)


def bench_batch(profile, n_vehicles: int, steps: int) -> float:
    params = rb.pack_params(profile)
    nx = rb.N_BASE + profile.geometry.n_rotors
    X = np.tile(rb.initial_state(profile.geometry.n_rotors), (n_vehicles, 1))
    X[:, rb.IX_POS + 2] = -50.0
    U = np.full((n_vehicles, profile.geometry.n_rotors), 0.5)
    P = np.tile(params, (n_vehicles, 1))
    z = np.zeros((n_vehicles, FRAME_STEPS, 3))
    landed = np.zeros(n_vehicles, dtype=np.bool_)
    rb.advance_batch(X, U, P, z, z, z, 1e-3, 1, landed)
    assert X.shape[1] == nx
    frames = max(1, steps // (FRAME_STEPS * n_vehicles))
    t0 = time.perf_counter()
    for _ in range(frames):
        rb.advance_batch(X, U, P, z, z, z, 1e-3, FRAME_STEPS, landed)
    return frames * FRAME_STEPS * n_vehicles / (time.perf_counter() - t0)


def bench_nojit(profile_name: str) -> float | None:
    """The same kernel interpreted (NUMBA_DISABLE_JIT=1, numpy scalar indexing) in a subprocess."""
    code = (
        "import time, numpy as np;"
        "from firmware_profiles import load_profile;"
        "from simplant.physics import rigid_body as rb;"
        f"p = load_profile({profile_name!r}); params = rb.pack_params(p);"
        "x = rb.initial_state(p.geometry.n_rotors); x[rb.IX_POS + 2] = -50.0; u = np.full(p.geometry.n_rotors, 0.5);"
        "n = 2000; z = np.zeros((n, 3)); t0 = time.perf_counter();"
        "rb.advance(x, u, params, z, z, z, 1e-3, n); print(n / (time.perf_counter() - t0))"
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    try:
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300, check=True
        )
        return float(out.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, ValueError, IndexError):
        return None


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profile", default="crazyflie21")
    ap.add_argument("--steps", type=int, default=200_000, help="physics steps per measurement")
    ap.add_argument("--batch", type=int, default=64, help="vehicles in the batch measurement (0: skip)")
    ap.add_argument("--no-interp", action="store_true", help="skip the interpreted (no-JIT) reference")
    args = ap.parse_args(argv)
    p = load_profile(args.profile)
    n = args.steps
    print(f"profile: {p.name}")
    if not args.no_interp:
        v = bench_nojit(args.profile)
        if v is not None:
            print(f"interpreted_kernel_steps_per_s: {v:.0f} steps/s")
    print(f"rk4_call_from_python_steps_per_s: {bench_rk4_call(p, n // 4):.0f} steps/s")
    kernel = bench_kernel(p, n)
    print(f"kernel_advance_steps_per_s: {kernel:.0f} steps/s")
    print(f"kernel_step_time: {1e6 / kernel:.3f} us")
    wind = bench_plant(p, n, disturbance="paper_wind")
    print(f"plantsim_paper_wind_steps_per_s: {wind:.0f} steps/s")
    both = bench_plant(p, n, disturbance="paper_wind", sensors=True, sensor_every=1)
    print(f"plantsim_wind_sensors_100hz_steps_per_s: {both:.0f} steps/s")
    if args.batch > 0:
        b = bench_batch(p, args.batch, n)
        print(f"batch{args.batch}_vehicle_steps_per_s: {b:.0f} vehicle-steps/s")
    plain = bench_plant(p, n)
    print(f"plantsim_frame{FRAME_STEPS}_steps_per_s: {plain:.0f} steps/s")
    print(f"physics_steps_per_s: {plain:.0f}")


if __name__ == "__main__":
    main()
