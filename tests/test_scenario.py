"""Scenarios that start in the air (``--initial-state``) and plants that differ from the controller's model
(``--uncertainty``): the papers' simulations start from a given state in flight, with an offset from the
reference, and test robustness to mass and inertia errors.

* The spec parses, round-trips and refuses bad input in one line.
* A paper's z-up initial state and a paper trajectory placed with ``origin_ned_m`` agree (same frames).
* The held vehicle does not move until OFFBOARD, then flies from exactly that state (no jump: the first
  truth sample after the release is the initial state advanced by one frame of its own velocity).
* A flight over the memory link starts with the initial offset and converges to the reference; with
  ``mass=1.2`` the plant really is 20 % heavier (the commanded thrust at hover is 1.2 m g).
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import euler_enu_to_ned, euler_to_quat, q_flu2enu_to_q_frd2ned, quat_to_euler
from firmware_profiles.scenario import InitialState, parse_initial_state
from firmware_profiles.specs import SpecError
from flightsvc.analysis import load
from flightsvc.api import fly_once
from flightsvc.errors import ConfigError
from flightsvc.trajectories import make_trajectory
from simplant.autopilot.commander import MAIN_OFFBOARD
from simplant.core import VehicleCore

INIT = "pos_ned_m=3/-1/-2,vel_ned_m_s=0.5/0/0,euler_rad=-0.5/0.6/0.7,rates_frd_rad_s=1/1/0"


def test_spec_round_trip_and_errors() -> None:
    s = parse_initial_state(INIT)
    assert s.pos_ned_m == (3.0, -1.0, -2.0) and s.rates_frd_rad_s == (1.0, 1.0, 0.0)
    assert parse_initial_state(s.spec()) == s
    for bad, what in (("pos_ned_m=1/2", "3 finite"), ("pos_ned_m=0/0/1", "above the ground"),
                      ("speed=3", "unknown key"), ("pos_ned_m=a/b/c", "numbers"),
                      ("euler_rad=0/1.6/0", "pitch")):
        with pytest.raises(SpecError, match=what) as e:
            parse_initial_state(bad)
        assert "\n" not in str(e.value)


def test_euler_enu_to_ned_is_the_quaternion_conversion() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        e = (rng.uniform(-1, 1), rng.uniform(-1.2, 1.2), rng.uniform(-3, 3))
        q_ned = q_flu2enu_to_q_frd2ned(euler_to_quat(*e))
        ref = np.asarray(euler_to_quat(*euler_enu_to_ned(e)))
        assert min(np.abs(q_ned - ref).max(), np.abs(q_ned + ref).max()) < 1e-12, e


def test_paper_state_and_paper_trajectory_agree() -> None:
    """CBF paper: p_d(0) = [3, 1, 0.1], psi_d(0) = sin(1); a state on the reference maps to it."""
    origin = (0.0, 0.0, -1.5)
    traj = make_trajectory("cbf_helix:origin_ned_m=0/0/-1.5,ramp_s=0", (9.0, 9.0, -3.0), 0.3)
    ref = traj.sample(0.0)
    on_ref = InitialState.from_paper((3.0, 1.0, 0.1), origin, euler_rad=(0.0, 0.0, math.sin(1.0)))
    assert np.allclose(ref.pos_ned_m, on_ref.pos_ned_m, atol=1e-12)
    assert abs(ref.yaw_rad - on_ref.euler_rad[2]) < 1e-12
    # x is east, y north, z up: the paper's +x is NED east
    moved = InitialState.from_paper((4.0, 1.0, 0.1), origin)
    assert np.allclose(np.subtract(moved.pos_ned_m, on_ref.pos_ned_m), (0.0, 1.0, 0.0))
    # the start pose argument does not move a placed curve
    assert np.allclose(make_trajectory("cbf_helix:origin_ned_m=0/0/-1.5,ramp_s=0", (0, 0, -1), 0.0)
                       .sample(2.0).pos_ned_m, traj.sample(2.0).pos_ned_m)


def test_held_until_offboard_then_released_from_that_state() -> None:
    init = parse_initial_state(INIT)
    core = VehicleCore(load_profile("quad_1kg"), seed=0, initial_state=init)
    assert core.held and core.armed and not core.landed
    for _ in range(300):  # 3 s on the hook: nothing moves, no auto-disarm
        core.advance(10_000)
    tr = core.truth()
    assert np.array_equal(tr["pos_ned_m"], init.pos_ned_m) and np.array_equal(tr["vel_ned_m_s"], init.vel_ned_m_s)
    assert np.allclose(quat_to_euler(tr["q_frd2ned"]), init.euler_rad, atol=1e-12)
    assert core.armed and core.held
    hover_u = float(core.motor_outputs_norm()[0])
    assert 0.2 < hover_u < 0.9
    assert core.set_actuator_target(np.full(4, hover_u))
    assert core.set_mode(MAIN_OFFBOARD, 0) == 0
    core.advance(10_000)
    assert not core.held
    tr = core.truth()
    # released: one 10 ms frame of free flight from the initial state (v0 = 0.5 m/s north, no jump)
    assert abs(tr["pos_ned_m"][0] - (3.0 + 0.5 * 0.01)) < 2e-3
    assert np.allclose(tr["pos_ned_m"][1:], init.pos_ned_m[1:], atol=2e-3)
    assert any("released" in t for _, t in core.events)


def test_bad_options_are_one_line_errors() -> None:
    async def go(**kw: object) -> None:
        await fly_once(profile="quad_1kg", controller="lqi", trajectory="hover", log="/tmp/never.mcap",
                       link="memory", **kw)

    with pytest.raises(ConfigError, match="initial state"):
        asyncio.run(go(initial_state="pos_ned_m=0/0/3"))
    with pytest.raises(ConfigError, match="uncertainty"):
        asyncio.run(go(uncertainty="mass=-1"))
    with pytest.raises(ConfigError, match="simulator options"):
        asyncio.run(fly_once(profile="quad_1kg", controller="lqi", trajectory="hover", log="/tmp/never.mcap",
                             connect="udp://:14999", initial_state="pos_ned_m=0/0/-1"))


@pytest.mark.sitl
def test_flight_from_an_offset_initial_state_with_a_heavier_plant(tmp_path: Path) -> None:
    """The SSA paper's protocol in small: start 1 m east of the reference, tilted and turning, plant 20 %
    heavier than the controller's model; LQI (integral action) converges back to the reference."""
    log = tmp_path / "scenario.mcap"
    init = "pos_ned_m=0/1/-2,euler_rad=0.2/-0.1/0.3,rates_frd_rad_s=0.5/0/0"
    result = asyncio.run(fly_once(profile="quad_1p44kg", controller="lqi", log=log, link="memory",
                                  trajectory="hover:origin_ned_m=0/0/-2,time_s=8", initial_state=init,
                                  uncertainty="mass=1.2,inertia=1.1", land=False))
    assert result.completed, result
    fl = load(str(log))
    assert not fl.events_of("takeoff_start")
    assert fl.metadata["initial_state"].startswith("pos_ned_m=0.0/1.0/-2.0")
    tr = fl.truth
    t0 = fl.events_of("trajectory_start")[0].t_us
    i0 = int(np.searchsorted(tr.t_us, t0))
    p0 = tr["pos_ned_m"][i0]
    assert np.allclose(p0, (0.0, 1.0, -2.0), atol=0.05), p0  # the offset is there at the start
    ref = fl.reference
    assert np.allclose(ref["pos_ned_m"][0], (0.0, 0.0, -2.0), atol=1e-9)
    last = tr["pos_ned_m"][tr.t_us > tr.t_us[-1] - 2_000_000]
    assert np.abs(last - (0.0, 0.0, -2.0)).max() < 0.1, last.max(axis=0)
    # the true plant is 20 % heavier: the hover thrust LQI settles to is 1.2 m_nominal g
    sp = fl.setpoints
    thr = sp["thrust_n"][sp.t_us > sp.t_us[-1] - 2_000_000]
    thr = thr[np.isfinite(thr)]  # the hold after the trajectory is a position setpoint (no thrust)
    m = load_profile("quad_1p44kg").vehicle.mass_kg
    assert abs(float(np.mean(thr)) / (1.2 * m * 9.80665) - 1.0) < 0.03, np.mean(thr)
