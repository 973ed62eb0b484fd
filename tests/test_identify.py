"""Thrust-stand mode of simplant and the identification client (issue 5), against the real simplant process.

* ``python -m flightsvc.identify`` on crazyflie21 (its own ``simplant serve --thrust-stand``): the linear
  fit reaches R^2 >= 0.99 (the paper: 0.9989), the quadratic one ~0.9998; the measured thrusts follow the
  profile's true curve; the calibration file round-trips and inverts the true curve at hover.
* The stand at full thrust (more than the weight) never lifts off (truth altitude stays 0), the load cell
  reads the true total thrust; non-finite / out-of-range actuator setpoints are refused and counted.
"""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from firmware_profiles import load_profile
from flightsvc.calibration import Calibration
from flightsvc.identify import IdentifyError, main, sweep_commands
from tests.sitl import LockstepDriver, SimplantProcess, command_long, pymavlink_connection, wait_heartbeat

pytestmark = pytest.mark.sitl


def test_identify_crazyflie_cli_r2_and_calibration_roundtrip(tmp_path):
    out_path = tmp_path / "cal.json"
    buf = io.StringIO()
    rc = main(["--profile", "crazyflie21", "--out", str(out_path), "--points", "11", "--seed", "4"], out=buf)
    lines = buf.getvalue().strip().splitlines()
    assert rc == 0, buf.getvalue()
    key, _, val = lines[-1].partition(": ")
    assert key == "r2_linear"
    r2_lin = float(val)
    assert 0.99 <= r2_lin < 1.0  # linear in the envelope: ~0.992 (the curve is quadratic in the command)

    cal = Calibration.load(out_path)
    assert cal.linear.r2 == pytest.approx(r2_lin, abs=1e-6)
    assert cal.quadratic.r2 > 0.999 > cal.linear.r2
    assert cal.n_samples == 11 and cal.raw_unit == "crazyflie_u16"
    again = Calibration.load(out_path)
    assert again == cal
    cal.save(tmp_path / "cal2.json")
    assert Calibration.load(tmp_path / "cal2.json") == cal

    p = load_profile("crazyflie21")
    cmd = p.plant.command
    # every measured point follows the true (hidden) curve: motors settled, noise averaged down
    for s in cal.notes["samples"]:
        true_n = float(cmd.thrust_n(s["u"]))
        assert s["thrust_per_motor_n"] == pytest.approx(true_n, rel=0.02, abs=5e-4), s
    # the calibration inverts the true curve at hover (quadratic: within 1 % of full command)
    hover_per_motor_n = p.vehicle.mass_kg * 9.80665 / p.geometry.n_rotors
    u_true = float(cmd.u_for_thrust(hover_per_motor_n))
    assert float(cal.u_for_thrust(hover_per_motor_n)) == pytest.approx(u_true, abs=0.01)
    # the linear map is a few percent off at hover (why the calibration uses the quadratic by default)
    lin = Calibration(cal.profile, cal.raw_unit, cal.raw_min, cal.raw_max, cal.linear, cal.quadratic, "linear")
    assert abs(float(lin.u_for_thrust(hover_per_motor_n)) - u_true) < 0.05


def test_sweep_commands_validates():
    u = sweep_commands(5, (0.2, 0.6))
    assert u.tolist() == pytest.approx([0.2, 0.3, 0.4, 0.5, 0.6])
    for bad in ((0.5, 0.4), (-0.1, 0.5), (0.2, 1.5), (math.nan, 0.5)):
        with pytest.raises(IdentifyError):
            sweep_commands(5, bad)
    with pytest.raises(IdentifyError):
        sweep_commands(3)


def test_identify_cli_reports_unreachable_vehicle(capsys):
    # a vehicle that never answers: one-line error, exit 1 (no traceback)
    from tests.sitl import free_udp_port

    port = free_udp_port()
    rc = main(["--profile", "crazyflie21", "--connect", f"udpin://127.0.0.1:{port}",
                         "--timeout-s", "1"], out=io.StringIO())
    err = capsys.readouterr().err
    assert rc == 1
    assert err.startswith("flightsvc identify: error:") and err.count("\n") == 1


def _actuator(conn, u, t_us):
    conn.mav.set_actuator_control_target_send(int(t_us), 0, conn.target_system, conn.target_component,
                                              list(u) + [0.0] * (8 - len(u)))


def test_stand_holds_full_thrust_and_refuses_bad_setpoints():
    p = load_profile("crazyflie21")
    weight_n = p.vehicle.mass_kg * 9.80665
    full_n = 4 * float(p.plant.command.thrust_n(1.0))
    assert full_n > 2.0 * weight_n  # at full command it would climb hard
    with SimplantProcess(profile="crazyflie21", clock="lockstep",
                         extra_args=["--thrust-stand", "--truth", "--seed", "2"]) as sp:
        conn = pymavlink_connection(sp.client_url)
        wait_heartbeat(conn)
        drv = LockstepDriver(conn)
        u = [1.0, 1.0, 1.0, 1.0]
        send = lambda t: _actuator(conn, u, t)  # noqa: E731
        drv.step()
        drv.run(2.2, send)  # past the preflight delay, with fresh setpoints
        acks = command_long(conn, 176, 1, 6, 0, n_acks=2)  # DO_SET_MODE OFFBOARD
        assert [a.result for a in acks] == [0, 0]
        acks = command_long(conn, 400, 1.0, 21196.0)  # force arm
        assert acks[0].result == 0

        z, vz, stand, errors = [], [], [], []

        def collect(t, msgs):
            for m in msgs:
                ty = m.get_type()
                if ty == "LOCAL_POSITION_NED_COV":
                    z.append(m.z)
                    vz.append(m.vz)
                elif ty == "NAMED_VALUE_FLOAT" and m.name == "STAND_N":
                    stand.append((m.time_boot_ms, m.value))
                elif ty == "SYS_STATUS":
                    errors.append(m.errors_comm)

        drv.run(1.0, send, on_frame=collect)  # spin up
        z.clear()
        vz.clear()
        stand.clear()
        drv.run(2.0, send, on_frame=collect)
        assert len(z) >= 95 and len(stand) >= 95  # 50 Hz each
        assert max(abs(v) for v in z) == 0.0 and max(abs(v) for v in vz) == 0.0  # never lifts off
        vals = np.array([v for _, v in stand])
        assert vals.mean() == pytest.approx(full_n, rel=0.01)
        noise = 0.002 * p.vehicle.max_total_thrust_n
        assert 0.5 * noise < vals.std() < 2.0 * noise  # seeded load-cell noise
        err0 = errors[-1]

        # bad input: NaN / out-of-range commands are refused, counted, never applied
        drv.step()  # answer the frame with a plain grant; the bad ones go in while the next one waits
        _actuator(conn, [math.nan, 0.0, 0.0, 0.0], drv.t_us)
        _actuator(conn, [1.5, 0.0, 0.0, 0.0], drv.t_us)
        _actuator(conn, [math.inf, math.inf, math.inf, math.inf], drv.t_us)
        stand.clear()
        errors.clear()
        drv.run(1.0, send, on_frame=collect)
        assert errors and errors[-1] - err0 == 3
        assert np.mean([v for _, v in stand]) == pytest.approx(full_n, rel=0.01)  # still full thrust
        assert max(abs(v) for v in z) == 0.0

        u[:] = [0.0] * 4
        drv.run(0.3, send)
        acks = command_long(conn, 400, 0.0, 21196.0, pump=drv.grant)
        assert acks[0].result == 0
        drv.grant()
        assert "rejected setpoint: SET_ACTUATOR_CONTROL_TARGET" in sp.stderr_text()


@pytest.mark.wallclock
def test_identify_against_a_realtime_stand_via_connect():
    """The realtime path (setpoints streamed at 50 Hz by a task) against a vehicle we did not start."""
    with SimplantProcess(profile="crazyflie21", clock="realtime", extra_args=["--thrust-stand", "--seed", "1"]) as sp:
        buf = io.StringIO()
        rc = main(["--profile", "crazyflie21", "--connect", sp.service_url, "--points", "5", "--settle-s", "0.4",
                   "--average-s", "0.3", "--fit", "linear"], out=buf)
        out = buf.getvalue().strip().splitlines()
        assert rc == 0, buf.getvalue() + sp.stderr_text()
        pts = [ln for ln in out if ln.startswith("u=")]
        assert len(pts) == 5
        assert "calibration uses: linear" in buf.getvalue()
        r2 = float(out[-1].split(": ")[1])
        assert 0.98 < r2 <= 1.0  # 5 points over the envelope
