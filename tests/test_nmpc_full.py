"""nmpc_full (control/nmpc_full.py), the SSA-MPC-SMC seed's NMPC baseline: the RTI's fixed point is IPOPT's
solution of the same NLP, NED signs of the thrust + torque command, and a memory-link flight of the seed's
spiral on quad_1p44kg."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import GRAVITY_M_S2, euler_to_quat
from flightsvc.analysis import analyze
from flightsvc.api import FlightService
from flightsvc.control import make_controller
from flightsvc.control.base import Reference, VehicleState
from flightsvc.control.nmpc_full import dynamics

PROFILE = load_profile("quad_1p44kg")


def test_model_hovers_and_a_roll_torque_spins_up_roll():
    c = make_controller("nmpc_full", PROFILE)
    x = np.zeros(12)
    u = np.array([c.vehicle.mass_kg * GRAVITY_M_S2, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(dynamics(x, u, c.p), 0.0, atol=1e-12)
    u[1] = 0.03  # N m about FRD x
    assert dynamics(x, u, c.p)[9] == pytest.approx(0.03 / c.vehicle.inertia_diag_kg_m2[0])
    x[6] = 0.1  # rolled right (FRD): the thrust pushes east (NED +y)
    assert dynamics(x, u, c.p)[4] > 0.0


def test_rti_at_a_fixed_state_converges_to_the_ipopt_solution():
    """RTI steps on one problem are SQP iterations: their fixed point is IPOPT's (measured 1.8e-6 on the
    inputs, hpipm's speed_abs stopping); bound 1e-4."""
    st = VehicleState(0, np.array([0.1, -0.2, -1.0]), np.array([0.3, 0.1, 0.0]), euler_to_quat(0.05, -0.1, 0.3),
                      np.array([0.1, 0.0, 0.0]))
    ref = Reference(0, np.array([1.0, 0.2, -1.3]), np.array([0.2, 0.0, -0.1]), np.zeros(3), 0.5, 0.0)
    rti = make_controller("nmpc_full", PROFILE)
    oracle = make_controller("nmpc_full", PROFILE, solver="ipopt")
    rti.reset(st, ref)
    oracle.reset(st, ref)
    for _ in range(15):
        rti.step(st, ref, 0.0)
    oracle.step(st, ref, 0.0)
    assert oracle.internals()["solver_status"] == "Solve_Succeeded"
    (X1, U1), (X2, U2) = rti.solution(), oracle.solution()
    assert np.max(np.abs(U1 - U2)) < 1e-4
    assert np.max(np.abs(X1 - X2)) < 1e-4
    tau = np.asarray(rti.vehicle.max_torque_nm)
    assert np.all(np.abs(U1[:, 1:]) <= tau + 1e-6) and np.all(U1[:, 0] >= -1e-6)


@pytest.mark.parametrize("ref_ned, axis, sign", [((1.0, 0.0, -1.0), 1, -1.0), ((0.0, 1.0, -1.0), 0, 1.0)])
def test_reference_north_pitches_nose_down_east_rolls_right(ref_ned, axis, sign):
    c = make_controller("nmpc_full", PROFILE)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    ref = Reference.hold(list(ref_ned))
    c.reset(st, ref)
    for _ in range(3):
        cmd = c.step(st, ref, 0.01)
    assert sign * cmd.torque_frd_nm[axis] > 0.0  # FRD pitch < 0 is nose down (towards north); roll > 0 right
    up = Reference.hold([0.0, 0.0, -1.5])
    c.reset(st, up)
    assert c.step(st, up, 0.01).thrust_n > 1.05 * c.vehicle.mass_kg * GRAVITY_M_S2


def test_memory_link_flight_tracks_the_seed_spiral(tmp_path):
    """4 s of the seed's spiral (ramped in over 4 s) after a 2 m takeoff, quad_1p44kg with the profile's
    sensor noise, lockstep.  Measured RMSE 0.023 m, max 0.063 m (seed 1); bounds 0.06 / 0.2 m (about 2.6x: noise
    seeds, VM)."""
    log = tmp_path / "f.mcap"

    async def fly():
        async with FlightService.simulate(profile="quad_1p44kg", log=log, seed=1, link="memory") as svc:
            await svc.takeoff(2.0)
            r = await svc.follow("ssa_spiral:ramp_s=4", controller="nmpc_full", duration_s=4.0)
            await svc.land()
        return r

    r = asyncio.run(fly())
    m = analyze(log)
    assert m["completed"] and r.reason == "completed" and r.fallbacks == 0, r
    assert m["rmse_3d_m"] < 0.06 and m["max_err_m"] < 0.2, m
