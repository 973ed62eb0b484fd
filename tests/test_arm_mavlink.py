"""The Delta arm's MAVLink interface (docs/architecture.md "Delta arm"): DEBUG_FLOAT_ARRAY ``ARM_CMD`` in,
``ARM`` telemetry and ``ARM_TRUTH`` (truth channel) out, refused with a STATUSTEXT on vehicles without an arm;
over the in-process memory link and once over UDP with pymavlink."""

from __future__ import annotations

import numpy as np
from pymavlink import mavutil

from firmware_profiles import delta_arm as da
from firmware_profiles import load_profile
from firmware_profiles.frames import R_frd2ned
from firmware_profiles.mavlink_wire import dialect as mavlink
from simplant.server import ServeConfig
from simplant.server.memory import MemoryVehicle
from tests.sitl import LockstepDriver, SimplantProcess, pymavlink_connection, wait_heartbeat

ARM = load_profile("manipulator_base").arm


class _Client:
    """A lockstep client of a MemoryVehicle with pymavlink's codec."""

    def __init__(self, **cfg: object) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = mavlink.MAVLink(None)
        self.inbox: list = []
        self.v = MemoryVehicle(ServeConfig(clock="lockstep", **cfg))
        self.v.start(self._deliver)

    def _deliver(self, data: bytes) -> None:
        self.inbox += self.rx.parse_buffer(data) or []

    def send(self, msg: object) -> None:
        self.v.receive(msg.pack(self.mav))

    def arm_cmd(self, kind: int, target: tuple[float, float, float]) -> None:
        self.send(mavlink.MAVLink_debug_float_array_message(0, b"ARM_CMD", kind, [*target, *[0.0] * 55]))

    def frames(self, n: int, before_grant=None) -> list:
        """Grant ``n`` frames (``before_grant()`` each time first); the messages received."""
        out = []
        for _ in range(n):
            t = self.v.server.core.t_us
            if before_grant is not None:
                before_grant()
            self.send(mavlink.MAVLink_system_time_message(0, t // 1000))
            out += self.inbox
            self.inbox = []
        return out


def _named(msgs: list, name: str) -> list:
    return [m for m in msgs if m.get_type() == "DEBUG_FLOAT_ARRAY" and m.name == name]


def test_arm_over_the_memory_link_targets_telemetry_truth_and_refusals() -> None:
    c = _Client(profile="manipulator_base", truth=True, arm_payload_kg=1.2)
    target = (0.06, -0.04, -0.26)
    msgs = c.frames(80, lambda: c.arm_cmd(2, target))  # 0.8 s, end-effector setpoints every frame
    arm = _named(msgs, "ARM")
    assert len(arm) == 81 and all(m.array_id == 1 for m in arm)  # the first frame + every 10 ms (100 Hz)
    d = np.array(arm[-1].data)
    q = da.inverse_kinematics(ARM, np.array(target))
    np.testing.assert_allclose(d[0:3], q, atol=2e-4)  # joints at the targets
    np.testing.assert_allclose(d[6:9], target, atol=2e-4)  # p_E^D
    np.testing.assert_allclose(d[12:15], q, atol=1e-6)  # the servo setpoints
    assert d[15] == np.float32(1.2)  # the payload the service needs for a_f, tau_s
    pos, m = da.mass_points_frd(da.DeltaArm(**{**ARM.__dict__, "payload_kg": 1.2}), d[0:3])
    np.testing.assert_allclose(d[16:19], m @ pos / (3.6 + m.sum()), atol=1e-6)  # p_C^B
    truth = _named(msgs, "ARM_TRUTH")
    assert len(truth) == 81
    core = c.v.server.core
    tr = core.truth()
    p_e_ned = tr["pos_ned_m"] + R_frd2ned(tr["q_frd2ned"]) @ da.arm_to_body_frd(ARM, np.array(d[6:9]))
    np.testing.assert_allclose(truth[-1].data[24:27], p_e_ned, atol=1e-5)  # p_E, world NED

    # joint targets (array_id 1), then refusals: out of reach, joint limits, unknown array_id
    msgs = c.frames(60, lambda: c.arm_cmd(1, (0.1, -0.5, -0.3)))
    np.testing.assert_allclose(_named(msgs, "ARM")[-1].data[0:3], (0.1, -0.5, -0.3), atol=5e-4)
    msgs = c.frames(1, lambda: c.arm_cmd(2, (0.0, 0.0, -0.7)))
    text = "".join(m.text for m in msgs if m.get_type() == "STATUSTEXT")  # chunked beyond 50 characters
    assert text.startswith("ARM_CMD refused: end-effector [0.0, 0.0, -0.7] m") and "out of reach" in text, text
    assert core.rejected_setpoints >= 1
    np.testing.assert_allclose(core.arm_joint_target_rad(), (0.1, -0.5, -0.3), atol=1e-6)  # unchanged
    msgs = c.frames(101, lambda: c.arm_cmd(7, (0.0, 0.0, 0.0)))  # STATUSTEXT at most once a second
    assert sum("ARM_CMD refused: array_id 7" in m.text for m in msgs if m.get_type() == "STATUSTEXT") == 1


def test_arm_cmd_refused_on_a_vehicle_without_an_arm() -> None:
    c = _Client(profile="crazyflie21", truth=True)
    msgs = c.frames(3, lambda: c.arm_cmd(1, (0.0, 0.0, 0.0)))
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert texts == ["ARM_CMD refused: profile crazyflie21 has no arm"]
    assert not _named(msgs, "ARM") and not _named(msgs, "ARM_TRUTH")
    sev = [m.severity for m in msgs if m.get_type() == "STATUSTEXT"]
    assert sev == [mavlink.MAV_SEVERITY_ERROR]


def test_arm_over_udp_with_pymavlink() -> None:
    with SimplantProcess(profile="manipulator_base", clock="lockstep", extra_args=["--arm-payload-kg", "1.2"]) as sp:
        conn = pymavlink_connection(sp.client_url)
        wait_heartbeat(conn, timeout_s=60.0)  # a loaded machine may pause the fresh process for seconds
        drv = LockstepDriver(conn)
        q_target = (-0.2, -0.6, -0.4)
        seen = []

        def send(t_us: int) -> None:
            conn.mav.debug_float_array_send(0, b"ARM_CMD", 1, [*q_target, *[0.0] * 55])
            conn.mav.system_time_send(0, t_us // 1000)

        drv.step(timeout_s=60.0)
        drv.run(0.6, send, on_frame=lambda t, msgs: seen.extend(m for m in msgs if m.get_type() == "DEBUG_FLOAT_ARRAY"))
        arm = [m for m in seen if m.name == "ARM"]
        assert len(arm) >= 55
        np.testing.assert_allclose(arm[-1].data[0:3], q_target, atol=5e-4)
        np.testing.assert_allclose(arm[-1].data[6:9], da.forward_kinematics(ARM, np.array(q_target)), atol=1e-4)
        assert arm[-1].data[15] == np.float32(1.2)
        assert isinstance(conn, mavutil.mavfile)
