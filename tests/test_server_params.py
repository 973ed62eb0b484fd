"""PARAM protocol of `simplant serve` over real UDP (pymavlink client, lockstep): list, read, typed set
with echo (INT32 bytewise, as PX4), unknown names, refused values, and a gain that changes the flight."""

from __future__ import annotations

import math
import struct
import time

import pytest
from pymavlink import mavutil

from tests.sitl import (
    LockstepDriver,
    SimplantProcess,
    lockstep_takeoff_offboard,
    position_sender,
    pymavlink_connection,
)

M = mavutil.mavlink
pytestmark = pytest.mark.sitl


def _f2i(x: float) -> int:
    return struct.unpack("<i", struct.pack("<f", x))[0]


def _i2f(i: int) -> float:
    return struct.unpack("<f", struct.pack("<i", i))[0]


def _recv(conn, typ: str, timeout_s: float = 2.0, pred=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(type=typ, blocking=True, timeout=0.1)
        if m is not None and (pred is None or pred(m)):
            return m
    return None


@pytest.fixture(scope="module")
def vehicle():
    with SimplantProcess(profile="crazyflie21", clock="lockstep", extra_args=["--no-sensors"]) as sp:
        conn = pymavlink_connection(sp.client_url)
        conn.target_system, conn.target_component = 1, 1
        drv = LockstepDriver(conn)
        drv.step()
        yield sp, conn, drv
        conn.close()


def _param_list(conn) -> dict[str, object]:
    conn.mav.param_request_list_send(1, 1)
    got: dict[str, object] = {}
    count = None
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and (count is None or len(got) < count):
        m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if m is not None:
            count = m.param_count
            got[m.param_id] = m
    return got


def test_param_list_is_complete_indexed_and_typed(vehicle):
    _, conn, _ = vehicle
    params = _param_list(conn)
    count = next(iter(params.values())).param_count
    assert len(params) == count > 20
    assert sorted(m.param_index for m in params.values()) == list(range(count))
    for name in ("MPC_XY_P", "MC_ROLLRATE_P", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_LAND",
                 "CAL_ACC0_ID", "CAL_GYRO0_ID", "CAL_MAG0_ID", "SYS_HITL", "MIS_TAKEOFF_ALT"):
        assert name in params, name
    assert params["MPC_XY_P"].param_type == M.MAV_PARAM_TYPE_REAL32
    assert math.isclose(params["MPC_XY_P"].param_value, 0.95, rel_tol=1e-6)
    assert params["COM_OF_LOSS_T"].param_type == M.MAV_PARAM_TYPE_REAL32
    assert params["COM_OBL_RC_ACT"].param_type == M.MAV_PARAM_TYPE_INT32
    # INT32 values travel bytewise in the float field (PX4, MAVSDK): CAL_*_ID are non-zero device ids
    assert _f2i(params["CAL_ACC0_ID"].param_value) != 0
    assert params["CAL_ACC0_ID"].param_type == M.MAV_PARAM_TYPE_INT32


def test_param_read_by_name_and_index(vehicle):
    _, conn, _ = vehicle
    conn.mav.param_request_read_send(1, 1, b"MPC_Z_P", -1)
    by_name = _recv(conn, "PARAM_VALUE", pred=lambda m: m.param_id == "MPC_Z_P")
    assert by_name is not None and math.isclose(by_name.param_value, 1.0)
    conn.mav.param_request_read_send(1, 1, b"", by_name.param_index)
    by_index = _recv(conn, "PARAM_VALUE", pred=lambda m: m.param_index == by_name.param_index)
    assert by_index is not None and by_index.param_id == "MPC_Z_P"


def test_param_set_echo_typed_and_refusals(vehicle):
    _, conn, _ = vehicle
    conn.mav.param_set_send(1, 1, b"MC_YAW_P", 2.5, M.MAV_PARAM_TYPE_REAL32)
    echo = _recv(conn, "PARAM_VALUE", pred=lambda m: m.param_id == "MC_YAW_P")
    assert echo is not None and math.isclose(echo.param_value, 2.5) and echo.param_type == M.MAV_PARAM_TYPE_REAL32
    # INT32 bytewise
    conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", _i2f(5), M.MAV_PARAM_TYPE_INT32)
    echo = _recv(conn, "PARAM_VALUE", pred=lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert echo is not None and _f2i(echo.param_value) == 5 and echo.param_type == M.MAV_PARAM_TYPE_INT32
    conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", _i2f(0), M.MAV_PARAM_TYPE_INT32)
    assert _f2i(_recv(conn, "PARAM_VALUE", pred=lambda m: m.param_id == "COM_OBL_RC_ACT").param_value) == 0
    # NaN is refused: the echo carries the unchanged value
    conn.mav.param_set_send(1, 1, b"MC_YAW_P", float("nan"), M.MAV_PARAM_TYPE_REAL32)
    echo = _recv(conn, "PARAM_VALUE", pred=lambda m: m.param_id == "MC_YAW_P")
    assert echo is not None and math.isclose(echo.param_value, 2.5)
    # unknown name: no PARAM_VALUE (as PX4), a STATUSTEXT instead
    conn.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)
    st = _recv(conn, "STATUSTEXT", pred=lambda m: "NO_SUCH_PARAM" in m.text)
    assert st is not None
    assert _recv(conn, "PARAM_VALUE", timeout_s=0.5, pred=lambda m: m.param_id == "NO_SUCH_PARAM") is None
    # another system's request is ignored
    conn.mav.param_request_read_send(7, 1, b"MPC_Z_P", -1)
    assert _recv(conn, "PARAM_VALUE", timeout_s=0.5) is None


def test_param_set_changes_the_flight(vehicle):
    """MPC_XY_VEL_MAX limits the horizontal speed of an offboard position step (PX4 semantics)."""
    _, conn, drv = vehicle
    target = {"x": 0.0}
    send = position_sender(conn, lambda: (target["x"], 0.0, -1.0))
    lockstep_takeoff_offboard(conn, drv, z_m=-1.0, settle_s=8.0)

    def leg(x: float, duration_s: float) -> float:
        target["x"] = x
        vmax = 0.0

        def watch(t, msgs):
            nonlocal vmax
            for m in msgs:
                if m.get_type() == "LOCAL_POSITION_NED":
                    vmax = max(vmax, math.hypot(m.vx, m.vy))

        drv.run(duration_s, send, watch)
        return vmax

    v_default = leg(2.0, 6.0)
    conn.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 0.3, M.MAV_PARAM_TYPE_REAL32)
    echo = _recv(conn, "PARAM_VALUE", pred=lambda m: m.param_id == "MPC_XY_VEL_MAX")
    assert echo is not None and math.isclose(echo.param_value, 0.3, rel_tol=1e-6)
    v_limited = leg(0.0, 9.0)
    assert v_default > 0.6, v_default  # default MPC_XY_VEL_MAX 1.0 m/s
    assert v_limited < 0.3 * 1.15, v_limited
