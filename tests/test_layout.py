"""Declared layouts of simplant's packed vectors (simplant.layout), the shared setpoint checks
(simplant.autopilot.setpoints), and profiles that load without numba."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from simplant.autopilot import setpoints as spv
from simplant.core import layouts as cl
from simplant.layout import Field, Layout, LayoutError
from simplant.physics import rigid_body as rb


def test_state_layout_with_an_arm_part_keeps_the_existing_offsets():
    """A Delta-arm-like part appended to the plant state: the base states and the rotor speeds keep their
    offsets, the arm's follow the rotors (their offset depends on the rotor count)."""
    arm = rb.STATE_LAYOUT.extend(
        Field("arm_joint_rad", 3), Field("arm_joint_rate_rad_s", 3), Field("payload_pos_arm_m", 3), name="state+arm"
    )
    for name in rb.STATE_LAYOUT.names():
        assert arm.offset(name, n_rotors=4) == rb.STATE_LAYOUT.offset(name, n_rotors=4)
    assert arm.offset("rotor_speed_rad_s") == rb.IX_ROTOR == 13  # fixed: no symbolic field before it
    assert arm.offset("arm_joint_rad", n_rotors=4) == 17
    assert arm.offset("arm_joint_rate_rad_s", n_rotors=6) == 13 + 6 + 3
    assert arm.slice("payload_pos_arm_m", n_rotors=4) == slice(23, 26)
    assert arm.size(n_rotors=4) == 26 and rb.STATE_LAYOUT.size(n_rotors=4) == 17
    with pytest.raises(LayoutError, match=r"pass n_rotors=\.\.\."):
        arm.offset("payload_pos_arm_m")  # after the rotor block: needs the count
    # the plant builds its vectors from the declaration
    assert rb.initial_state(4).shape == (rb.STATE_LAYOUT.size(n_rotors=4),)


def test_parameter_and_telemetry_layouts_extend_in_one_place():
    p = rb.PARAM_LAYOUT.extend(Field("arm_mass_kg", 1), Field("arm_lengths_m", 4))
    assert p.offset("rotors") == rb.P_ROTOR0 == 44
    assert p.offset("arm_mass_kg", n_rotors=4) == 44 + 7 * 4
    assert p.size(n_rotors=4) == rb.PARAM_LAYOUT.size(n_rotors=4) + 5
    t = cl.TELEMETRY.extend(Field("arm_joint_rad", 3), Field("ee_pos_ned_m", 3))
    assert [t.offset(n) for n in cl.TELEMETRY.names()] == [cl.TELEMETRY.offset(n) for n in cl.TELEMETRY.names()]
    assert t.offset("arm_joint_rad") == cl.TEL_N == 28
    assert t.size() == 34


def test_declared_offsets_are_the_packed_offsets_the_kernels_use():
    """The constants derive from the declarations and equal the vectors' long-standing offsets (the
    lockstep output is byte-identical: tests/test_lockstep_golden.py)."""
    assert (rb.IX_POS, rb.IX_VEL, rb.IX_Q, rb.IX_RATES, rb.IX_ROTOR) == (0, 3, 6, 10, 13)
    assert (rb.P_J, rb.P_JINV, rb.P_G, rb.P_KF, rb.P_POLY, rb.P_ROTOR0) == (1, 10, 19, 29, 36, 44)
    assert (cl.SC_N, cl.ST_N, cl.SP_N, cl.OB_N, cl.DV_N, cl.TP_N) == (10, 30, 10, 37, 24, 14)
    assert (cl.ST_QEST, cl.OB_THRUST, cl.DV_RESET, cl.TEL_ACC, cl.TEL_GYRO) == (26, 36, 23, 22, 25)
    assert (cl.TZ_N, cl.OZ_N, cl.IZ_N) == (18, 12, 6)
    s = cl.TELEMETRY.slices()
    assert s["q_frd2ned"] == slice(6, 10) and s["gyro_frd_rad_s"] == slice(25, 28)


def test_bad_layouts_are_one_line_errors():
    with pytest.raises(LayoutError, match="declared twice"):
        Layout("x", [Field("a_m", 1), Field("a_m", 2)])
    with pytest.raises(LayoutError, match="size must be >= 1"):
        Layout("x", [Field("a_m", 0)])
    with pytest.raises(LayoutError, match=r"not 'count' or 'k\*count'"):
        Layout("x", [Field("a_m", "n+1")])
    with pytest.raises(LayoutError, match="no field 'b_m'"):
        Layout("x", [Field("a_m", 1)]).offset("b_m")
    with pytest.raises(LayoutError, match="n_rotors must be an int >= 0"):
        rb.STATE_LAYOUT.size(n_rotors=-1)


def test_setpoint_limits_are_shared_and_reasons_are_one_line():
    lim = spv.LIMITS
    ok = spv.check_position((lim.pos_m, 0, 0), None, None, None, None)
    assert ok[0].tolist() == [lim.pos_m, 0, 0] and math.isnan(ok[3]) and math.isnan(ok[4])
    for bad in [((lim.pos_m * 1.001, 0, 0), None, None, None, None), ((0, 0, 0), None, None, 4 * math.pi + 0.1, None),
                (None, (0, 0, math.nan), None, None, None), (None, None, None, None, None),
                (None, None, (0, 0, 101.0), None, lim.rate_rad_s * 2)]:
        with pytest.raises(spv.SetpointError) as e:
            spv.check_position(*bad)
        assert "\n" not in str(e.value)
        with pytest.raises(spv.SetpointError):  # the server's fast path agrees
            spv.check_position_local(*(tuple(float(c) for c in v) if isinstance(v, tuple) else v for v in bad))
    q, t, yr = spv.check_attitude([1.05, 0, 0, 0], 0.5, [0, 0, 0.3])
    assert q.tolist() == [1.0, 0, 0, 0] and t == 0.5 and yr == 0.3
    with pytest.raises(spv.SetpointError, match="norm"):
        spv.check_attitude([1.2, 0, 0, 0], 0.5)
    with pytest.raises(spv.SetpointError, match="norm"):
        spv.wire_quaternion((1.2, 0.0, 0.0, 0.0))
    with pytest.raises(spv.SetpointError, match="thrust"):
        spv.check_rates([0, 0, 0], 1.5)
    assert spv.check_actuator((0.0, 0.5, 1.0, 0.25), 4).tolist() == [0.0, 0.5, 1.0, 0.25]
    with pytest.raises(spv.SetpointError, match="one per motor"):
        spv.check_actuator(np.zeros(3), 4)
    with pytest.raises(spv.SetpointError, match=r"outside 0\.\.1"):
        spv.check_actuator([0.5, 0.5, 0.5, 1.2], 4)


def test_profiles_load_without_numba():
    code = (
        "import sys\n"
        "from firmware_profiles import list_profiles, load_profile\n"
        "for n in list_profiles():\n"
        "    p = load_profile(n); p.hover_thrust_n; p.geometry.effectiveness\n"
        "assert 'numba' not in sys.modules, 'numba imported'\n"
        "print(len(list_profiles()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) >= 6
