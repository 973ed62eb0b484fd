"""Commander rules (issue 3): arming, modes, offboard freshness, offboard-loss failsafe and recovery,
auto takeoff / hold / land, auto-disarm; exercised on the real VehicleCore (no mocks)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.mavlink_wire import dialect as mav
from simplant.autopilot.commander import (
    AUTO_LAND,
    AUTO_LOITER,
    AUTO_RTL,
    AUTO_TAKEOFF,
    MAIN_OFFBOARD,
    MAIN_POSCTL,
    PREFLIGHT_DELAY_US,
    custom_mode,
    mean_as_numpy,
)
from simplant.autopilot.params import InvalidParamValueError, ParamStore, UnknownParamError
from simplant.core import VehicleCore

FRAME_US = 10_000
OFFBOARD = (MAIN_OFFBOARD, 0)


@pytest.fixture(scope="module")
def profile():
    return load_profile("px4_sih_quadx")


def make_core(profile, **params: float) -> VehicleCore:
    core = VehicleCore(profile, seed=7)
    for k, v in params.items():
        core.params.set(k, v)
    core.advance(PREFLIGHT_DELAY_US + FRAME_US)
    return core


def fly(core: VehicleCore, seconds: float, sp=None, until=None) -> float:
    """Advance in 10 ms frames, sending ``sp(core)`` each frame (if given); stop early when ``until(core)``.
    Returns the sim time flown (s)."""
    n = round(seconds * 1e6 / FRAME_US)
    for i in range(n):
        if sp is not None:
            sp(core)
        core.advance(FRAME_US)
        if until is not None and until(core):
            return (i + 1) * FRAME_US * 1e-6
    return n * FRAME_US * 1e-6


def hold_at(z: float = -2.0):
    return lambda c: c.set_position_target([0.0, 0.0, z], None, None, 0.0)


def alt(core: VehicleCore) -> float:
    return -float(core.truth()["pos_ned_m"][2])


def in_offboard_flight(profile, z: float = -2.0) -> VehicleCore:
    core = make_core(profile)
    core.set_position_target([0.0, 0.0, z], None, None, 0.0)
    assert core.set_mode(*OFFBOARD) == mav.MAV_RESULT_ACCEPTED
    assert core.arm() == mav.MAV_RESULT_ACCEPTED
    fly(core, 8.0, hold_at(z))
    assert abs(alt(core) + z) < 0.1
    return core


# --------------------------------------------------------------------------------------------- modes


def test_custom_mode_encoding():
    assert custom_mode(6, 0) == 6 << 16
    assert custom_mode(4, 3) == (4 << 16) | (3 << 24)


def test_boot_state_is_disarmed_hold_standby(profile):
    core = VehicleCore(profile)
    assert not core.armed
    assert (core.main_mode, core.sub_mode) == AUTO_LOITER
    assert core.system_status == mav.MAV_STATE_STANDBY
    assert core.landed


def test_any_valid_mode_switch_accepted_while_disarmed(profile):
    core = make_core(profile)
    for mode in [OFFBOARD, (MAIN_POSCTL, 0), (1, 0), (2, 0), (5, 0), (7, 0), AUTO_TAKEOFF, AUTO_LAND, AUTO_RTL]:
        assert core.set_mode(*mode) == mav.MAV_RESULT_ACCEPTED
        assert (core.main_mode, core.sub_mode) == mode
        assert core.custom_mode == custom_mode(*mode)
    assert core.set_mode(42, 0) == mav.MAV_RESULT_DENIED
    assert core.set_mode(4, 99) == mav.MAV_RESULT_TEMPORARILY_REJECTED  # PX4: "Unsupported auto mode"
    assert (core.main_mode, core.sub_mode) == AUTO_RTL


# --------------------------------------------------------------------------------------------- arming


def test_arming_refused_during_preflight_delay(profile):
    core = VehicleCore(profile)
    core.advance(500_000)
    assert core.arm() == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert not core.armed
    core.advance(PREFLIGHT_DELAY_US)
    assert core.arm() == mav.MAV_RESULT_ACCEPTED
    assert core.armed and core.system_status == mav.MAV_STATE_ACTIVE


def test_arming_in_offboard_needs_a_fresh_setpoint(profile):
    core = make_core(profile)
    assert core.set_mode(*OFFBOARD) == mav.MAV_RESULT_ACCEPTED
    assert core.arm() == mav.MAV_RESULT_TEMPORARILY_REJECTED
    core.set_position_target([0, 0, -1], None, None, 0.0)
    fly(core, 1.5)  # the setpoint goes stale (COM_OF_LOSS_T = 1 s)
    assert core.arm() == mav.MAV_RESULT_TEMPORARILY_REJECTED
    core.set_position_target([0, 0, -1], None, None, 0.0)
    assert core.arm() == mav.MAV_RESULT_ACCEPTED


def test_arming_refused_in_manual_modes_without_rc_and_force_bypasses(profile):
    core = make_core(profile)
    core.set_mode(MAIN_POSCTL, 0)
    assert core.arm() == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("Arming denied" in t for _, t in core.events)
    assert core.arm(force=True) == mav.MAV_RESULT_ACCEPTED
    assert core.armed


def test_force_arm_bypasses_preflight_delay(profile):
    core = VehicleCore(profile)
    assert core.arm(force=True) == mav.MAV_RESULT_ACCEPTED


def test_disarm_in_flight_denied_unless_forced(profile):
    core = in_offboard_flight(profile)
    assert core.disarm() == mav.MAV_RESULT_TEMPORARILY_REJECTED  # "Disarming denied: not landed"
    assert core.armed
    assert core.disarm(force=True) == mav.MAV_RESULT_ACCEPTED
    assert not core.armed
    fly(core, 0.3)
    assert core.truth()["vel_ned_m_s"][2] > 0.5  # motors off: it falls


def test_preflight_auto_disarm(profile):
    core = make_core(profile)
    assert core.arm() == mav.MAV_RESULT_ACCEPTED
    t = fly(core, 15.0, until=lambda c: not c.armed)
    assert t == pytest.approx(profile.autopilot.params["COM_DISARM_PRFLT"].value, abs=0.1)
    assert any("preflight" in txt for _, txt in core.events)


# --------------------------------------------------------------------------------------------- offboard


def test_switch_to_offboard_while_armed_needs_stream(profile):
    core = make_core(profile)
    assert core.arm() == mav.MAV_RESULT_ACCEPTED
    assert core.set_mode(*OFFBOARD) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert (core.main_mode, core.sub_mode) == AUTO_LOITER
    core.set_position_target([0, 0, -1], None, None, 0.0)
    fly(core, 0.5)
    assert core.set_mode(*OFFBOARD) == mav.MAV_RESULT_ACCEPTED
    assert core.main_mode == MAIN_OFFBOARD


def test_invalid_setpoints_rejected_and_counted(profile):
    core = make_core(profile)
    assert not core.set_position_target([np.nan, 0, 0])
    assert not core.set_position_target([0, 0, 0], [np.inf, 0, 0])
    assert not core.set_position_target(None, None, None)
    assert not core.set_position_target([0, 0, 0], yaw_rad=math.nan)
    assert not core.set_attitude_target([1, 0, 0, 0], 1.5)
    assert not core.set_attitude_target([0, 0, 0, 0], 0.5)
    assert not core.set_rates_target([0, 0, np.nan], 0.5)
    assert not core.set_actuator_target([0.5, 0.5, 0.5])
    assert not core.set_actuator_target([0.5, 0.5, 0.5, 1.2])
    assert core.rejected_setpoints == 9
    # none of them counts as an offboard stream
    core.set_mode(*OFFBOARD)
    assert core.arm() == mav.MAV_RESULT_TEMPORARILY_REJECTED


@pytest.mark.parametrize(
    ("action", "mode", "word"), [(0, AUTO_RTL, "RTL"), (3, AUTO_RTL, "RTL"), (4, AUTO_LAND, "Land"), (5, AUTO_LOITER, "Hold")]
)
def test_offboard_loss_failsafe_timing_and_action(profile, action, mode, word):
    core = in_offboard_flight(profile)
    core.params.set("COM_OBL_RC_ACT", action)
    core.set_position_target([0, 0, -2], None, None, 0.0)
    t_last = core.t_us
    period_us = core.k_pos * core.dt_us
    while core.main_mode == MAIN_OFFBOARD:
        core.advance(FRAME_US)
        assert core.t_us - t_last < 3_000_000
    t_fs = core.t_us
    loss_us = core.params.value("COM_OF_LOSS_T") * 1e6
    assert loss_us < t_fs - t_last <= loss_us + period_us + FRAME_US
    assert (core.main_mode, core.sub_mode) == mode
    assert core.system_status == mav.MAV_STATE_CRITICAL
    assert any(f"Failsafe: offboard lost, {word}" in txt for _, txt in core.events)


def test_offboard_recovers_when_stream_resumes(profile):
    core = in_offboard_flight(profile)
    fly(core, 1.5)
    assert (core.main_mode, core.sub_mode) == AUTO_RTL
    fly(core, 0.5, hold_at(-2.0))
    assert core.main_mode == MAIN_OFFBOARD
    assert core.system_status == mav.MAV_STATE_ACTIVE
    fly(core, 3.0, hold_at(-2.0))
    assert abs(alt(core) - 2.0) < 0.1


def test_rtl_lands_disarms_and_heartbeat_keeps_offboard(profile):
    core = in_offboard_flight(profile, z=-2.0)
    fly(core, 1.0, lambda c: c.set_position_target([3.0, 1.0, -2.0], None, None, 0.0))
    fly(core, 4.0, lambda c: c.set_position_target([3.0, 1.0, -2.0], None, None, 0.0))
    assert (core.main_mode, core.sub_mode) == OFFBOARD
    t = fly(core, 60.0, until=lambda c: not c.armed)
    assert not core.armed and t < 60.0
    tr = core.truth()
    assert tr["pos_ned_m"][2] == pytest.approx(0.0, abs=0.01)
    assert np.hypot(tr["pos_ned_m"][0], tr["pos_ned_m"][1]) < 0.3  # landed at home
    assert (core.main_mode, core.sub_mode) == OFFBOARD  # PX4 keeps the user's mode
    assert core.system_status == mav.MAV_STATE_STANDBY


# --------------------------------------------------------------------------------------------- auto


@pytest.mark.parametrize("name", ["px4_sih_quadx", "crazyflie21"])
def test_takeoff_hold_land_auto_disarm(name):
    profile = load_profile(name)
    core = make_core(profile, MIS_TAKEOFF_ALT=1.5)
    assert core.takeoff() == mav.MAV_RESULT_ACCEPTED
    assert (core.main_mode, core.sub_mode) == AUTO_TAKEOFF
    assert core.arm() == mav.MAV_RESULT_ACCEPTED
    t_tko = fly(core, 20.0, until=lambda c: (c.main_mode, c.sub_mode) == AUTO_LOITER)
    assert (core.main_mode, core.sub_mode) == AUTO_LOITER
    # no faster than MPC_TKO_SPEED (after the 1 s spool-up)
    assert t_tko >= 1.0 + 0.9 * 1.5 / core.params.value("MPC_TKO_SPEED")
    fly(core, 3.0)
    assert alt(core) == pytest.approx(1.5, abs=0.1)
    assert not core.landed
    assert core.land() == mav.MAV_RESULT_ACCEPTED
    # descends at MPC_LAND_SPEED
    fly(core, 1.0)
    assert core.truth()["vel_ned_m_s"][2] == pytest.approx(core.params.value("MPC_LAND_SPEED"), abs=0.15)
    t_land = fly(core, 20.0, until=lambda c: c.landed)
    assert core.landed and t_land < 20.0
    assert alt(core) < 0.01
    t_dis = fly(core, 5.0, until=lambda c: not c.armed)
    assert not core.armed
    assert t_dis == pytest.approx(core.params.value("COM_DISARM_LAND"), abs=0.1)
    assert (core.main_mode, core.sub_mode) == AUTO_LAND


def test_takeoff_command_altitude(profile):
    core = make_core(profile)
    core.arm()
    assert core.takeoff(3.0) == mav.MAV_RESULT_ACCEPTED
    fly(core, 25.0, until=lambda c: (c.main_mode, c.sub_mode) == AUTO_LOITER)
    fly(core, 3.0)
    assert alt(core) == pytest.approx(3.0, abs=0.1)
    assert core.takeoff(-1.0) == mav.MAV_RESULT_DENIED


# --------------------------------------------------------------------------------------------- params


def test_param_store_types_validation_and_order(profile):
    ps = ParamStore(profile.autopilot.params)
    names = ps.names()
    assert list(names) == sorted(names)
    assert "MPC_XY_P" in names and "CAL_ACC0_ID" in names and "SYS_HITL" in names
    assert ps.index(names[3]) == 3
    with pytest.raises(KeyError):
        ps.get("NOPE_PARAM")
    with pytest.raises(UnknownParamError):
        ps.set("NOPE_PARAM", 1.0)
    with pytest.raises(InvalidParamValueError):
        ps.set("MPC_XY_P", math.nan)
    with pytest.raises(InvalidParamValueError):
        ps.set("COM_OBL_RC_ACT", 1.5)
    assert ps.get("COM_OBL_RC_ACT").type == "int32"
    assert ps.set("COM_OBL_RC_ACT", 4).value == 4.0
    seen = []
    ps.add_listener(seen.append)
    ps.set("MPC_XY_P", 0.5)
    assert seen == ["MPC_XY_P"] and ps.value("MPC_XY_P") == 0.5


def test_steady_offboard_reuses_its_directive_until_the_setpoint_changes(profile):
    """While the same offboard setpoint stays current (restamped) the commander hands the controllers the
    same Directive (nothing to reload); a new setpoint, of any kind, gives a new one."""
    core = in_offboard_flight(profile)
    sp = ((0.0, 0.0, -2.0), None, None, 0.0, None)
    seen = set()
    for i in range(22):
        assert core.set_position_target_local(*sp)
        core.advance(FRAME_US)
        if i >= 2:  # after the first control period with it
            seen.add(id(core._directive))
    assert len(seen) == 1 and core._directive.kind == "position"
    d = core._directive
    assert core.set_position_target_local((0.0, 0.0, -2.1), None, None, 0.0, None)
    core.advance(2 * FRAME_US)
    assert core._directive is not d and core._directive.pos_ned_m.tolist() == [0.0, 0.0, -2.1]
    q = np.array([1.0, 0.0, 0.0, 0.0])
    assert core.set_attitude_target(q, 0.5)
    core.advance(2 * FRAME_US)
    d = core._directive
    assert d.kind == "attitude"
    core.advance(2 * FRAME_US)
    assert core._directive is d  # no new setpoint: the same one
    assert core.set_attitude_target(q, 0.5)
    core.advance(2 * FRAME_US)
    assert core._directive is not d  # a new setpoint object (attitude setpoints are not restamped)


def test_mean_as_numpy_is_numpy_mean_bit_for_bit():
    rng = np.random.default_rng(0)
    for n in range(0, 11):
        for _ in range(300):
            u = rng.random(n) * rng.choice([1.0, 1e-3, 1e3])
            want = float(np.mean(u)) if n else 0.0
            assert repr(mean_as_numpy(u)) == repr(want), (n, u)
    for n in range(1, 9):
        z = np.array([-0.0] * n)
        assert repr(mean_as_numpy(z)) == repr(float(np.mean(z))), n
