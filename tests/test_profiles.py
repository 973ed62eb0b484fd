"""firmware_profiles loader: every bundled profile loads with physically consistent values, and every class
of broken profile gives a ProfileError naming the file, the dotted key and what was expected."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from firmware_profiles import Profile, ProfileError, list_profiles, load_profile
from firmware_profiles.frames import GRAVITY_M_S2
from firmware_profiles.loader import DATA_DIR

EXPECTED = {"crazyflie21", "manipulator_base", "px4_sih_quadx", "quad_1kg", "quad_1p25kg", "quad_1p44kg"}

REQUIRED_PARAMS = (  # noqa: SIM905
    "MPC_XY_P MPC_Z_P MPC_XY_VEL_P_ACC MPC_XY_VEL_I_ACC MPC_XY_VEL_D_ACC MPC_Z_VEL_P_ACC MPC_Z_VEL_I_ACC "
    "MPC_Z_VEL_D_ACC MPC_THR_HOVER MPC_THR_MIN MPC_THR_MAX MPC_TILTMAX_AIR MPC_XY_VEL_MAX MPC_Z_VEL_MAX_UP "
    "MPC_Z_VEL_MAX_DN MPC_ACC_HOR MPC_LAND_SPEED MPC_TKO_SPEED MC_ROLL_P MC_PITCH_P MC_YAW_P MC_YAW_WEIGHT "
    "MC_ROLLRATE_P MC_ROLLRATE_I MC_ROLLRATE_D MC_ROLLRATE_FF MC_ROLLRATE_K MC_PITCHRATE_P MC_PITCHRATE_I "
    "MC_PITCHRATE_D MC_PITCHRATE_FF MC_PITCHRATE_K MC_YAWRATE_P MC_YAWRATE_I MC_YAWRATE_D MC_RR_INT_LIM "
    "MC_PR_INT_LIM MC_YR_INT_LIM MC_ROLLRATE_MAX MC_PITCHRATE_MAX MC_YAWRATE_MAX COM_OF_LOSS_T COM_OBL_RC_ACT "
    "COM_DISARM_LAND COM_DISARM_PRFLT COM_RC_IN_MODE NAV_RCL_ACT MIS_TAKEOFF_ALT RTL_RETURN_ALT RTL_DESCEND_ALT "
    "CAL_ACC0_ID CAL_GYRO0_ID CAL_MAG0_ID SYS_HITL MAV_SYS_ID MAV_TYPE SYS_AUTOSTART"
).split()

SIH_TEXT = (DATA_DIR / "px4_sih_quadx.toml").read_text()


@pytest.fixture(scope="module")
def profiles() -> dict[str, Profile]:
    return {name: load_profile(name) for name in list_profiles()}


# ------------------------------------------------------------------------------------------ good profiles


def test_list_profiles_has_every_issue_profile() -> None:
    assert set(list_profiles()) >= EXPECTED


def test_every_profile_loads_and_is_consistent(profiles: dict[str, Profile]) -> None:
    for name, p in profiles.items():
        assert p.name == name, "vehicle.name must match the file name"
        assert p.vehicle.mass_kg > 0.0
        J = p.vehicle.inertia
        assert J.shape == (3, 3) and np.allclose(J, J.T) and np.linalg.eigvalsh(J).min() > 0.0
        assert p.geometry.n_rotors == 4
        # Thrust-to-weight between 1.5 and 3 for every vehicle (hover needs margin, none is a racer).
        tw = p.vehicle.max_total_thrust_n / (p.vehicle.mass_kg * GRAVITY_M_S2)
        assert 1.5 < tw < 3.0, (name, tw)
        # Motor constants consistent with the curve: T_max = k_f w_max^2.
        m = p.plant.motor
        assert m.thrust_coefficient_n_s2 * m.max_speed_rad_s**2 == pytest.approx(p.plant.command.max_thrust_n)
        assert m.time_constant_s > 0.0
        # The loader is pure and frozen: the path is recorded, the dataclasses are immutable.
        assert p.path.endswith(f"{name}.toml")
        with pytest.raises(AttributeError):
            p.vehicle.mass_kg = 2.0  # type: ignore[misc]


def test_every_numeric_value_has_a_source(profiles: dict[str, Profile]) -> None:
    for name, p in profiles.items():
        for key in (
            "vehicle.mass_kg",
            "vehicle.inertia_kg_m2",
            "geometry.moment_ratio_m",
            "plant.motor.time_constant_s",
            "plant.motor.max_speed_rad_s",
            "plant.motor.thrust_coefficient_n_s2",
            "plant.command.thrust_poly_raw_n",
            "plant.drag.linear_n_per_m_s",
            "sensors.pos_noise_m",
            "sensors.gyro_noise_rad_s",
        ):
            assert p.sources.get(key), f"{name}: no source for {key}"
        for param in p.autopilot.params.values():
            assert param.unit and param.source, f"{name}: {param.name} lacks unit or source"


def test_px4_params_present_typed_and_hover_consistent(profiles: dict[str, Profile]) -> None:
    for name, p in profiles.items():
        params = p.autopilot.params
        missing = [k for k in REQUIRED_PARAMS if k not in params]
        assert not missing, f"{name}: missing {missing}"
        for k in ("COM_OBL_RC_ACT", "COM_RC_IN_MODE", "NAV_RCL_ACT", "SYS_AUTOSTART", "MAV_SYS_ID", "MAV_TYPE"):
            assert params[k].type == "int32"
            assert params[k].value == int(params[k].value)
        assert params["COM_OF_LOSS_T"].value == 1.0
        assert params["COM_OBL_RC_ACT"].value == 0
        # MPC_THR_HOVER: the vehicle's hover thrust as a fraction of full thrust (PX4 normalized thrust).
        hover = p.hover_thrust_n / p.vehicle.max_total_thrust_n
        assert params["MPC_THR_HOVER"].value == pytest.approx(hover, abs=0.006), name
        # THR_MDL_FAC describes the plant's curve: PX4's (1-f) u + f u^2 matches the thrust within 3 %
        # of full thrust (the Crazyflie's constant 5e-4 N term is the only deviation).
        f = params["THR_MDL_FAC"].value
        u = np.linspace(0.1, 1.0, 50)  # above any idle dead band
        model = ((1 - f) * u + f * u * u) * p.plant.command.max_thrust_n
        err = np.max(np.abs(model - p.plant.command.thrust_n(u))) / p.plant.command.max_thrust_n
        assert err < 0.03, (name, err)


def test_px4_v117_defaults(profiles: dict[str, Profile]) -> None:
    params = profiles["px4_sih_quadx"].autopilot.params
    expected = {
        "MPC_XY_P": 0.95, "MPC_Z_P": 1.0, "MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.4,
        "MPC_XY_VEL_D_ACC": 0.2, "MPC_Z_VEL_P_ACC": 4.0, "MPC_Z_VEL_I_ACC": 2.0, "MPC_Z_VEL_D_ACC": 0.0,
        "MC_ROLL_P": 6.5, "MC_PITCH_P": 6.5, "MC_YAW_P": 2.8, "MC_ROLLRATE_P": 0.15, "MC_ROLLRATE_I": 0.2,
        "MC_ROLLRATE_D": 0.003, "MC_ROLLRATE_FF": 0.0, "MC_ROLLRATE_K": 1.0, "MC_YAWRATE_P": 0.2,
        "MC_YAWRATE_I": 0.1, "MC_YAWRATE_D": 0.0, "COM_OF_LOSS_T": 1.0, "COM_DISARM_LAND": 2.0,
        "MIS_TAKEOFF_ALT": 2.5, "SYS_HITL": 0, "MPC_THR_HOVER": 0.49, "SYS_AUTOSTART": 10040,
    }  # fmt: skip
    for k, v in expected.items():
        assert params[k].value == pytest.approx(v), k


def test_px4_sih_quadx_matches_sih_defaults(profiles: dict[str, Profile]) -> None:
    p = profiles["px4_sih_quadx"]
    assert p.vehicle.mass_kg == 1.0
    assert np.allclose(p.vehicle.inertia, np.diag([0.025, 0.025, 0.030]))
    assert p.plant.command.max_thrust_n == pytest.approx(5.0)
    assert p.plant.command.thrust_n(0.3) == pytest.approx(1.5)  # linear in the command
    assert p.plant.motor.time_constant_s == 0.05
    assert p.geometry.moment_ratio_m * 5.0 == pytest.approx(0.1)  # SIH_Q_MAX
    assert p.plant.drag.linear_n_per_m_s == (1.0, 1.0, 1.0)
    assert p.plant.drag.angular_damping_nm_per_rad_s == (0.025, 0.025, 0.025)
    # PX4 quad X order: FR CCW, RL CCW, FL CW, RR CW at (+-0.2, +-0.2).
    pos = [r.pos_frd_m[:2] for r in p.geometry.rotors]
    assert pos == [(0.2, 0.2), (-0.2, -0.2), (0.2, -0.2), (-0.2, 0.2)]
    assert [r.direction for r in p.geometry.rotors] == ["ccw", "ccw", "cw", "cw"]


def test_crazyflie21_facts(profiles: dict[str, Profile]) -> None:
    p = profiles["crazyflie21"]
    assert 0.027 <= p.vehicle.mass_kg <= 0.032
    assert p.autopilot.kind == "crazyflie"
    cf = p.autopilot.crazyflie
    assert cf is not None and cf.rate_hz == 500.0
    assert (cf.rollrate_kp, cf.rollrate_ki, cf.rollrate_kd) == (250.0, 500.0, 2.5)
    assert (cf.yawrate_kp, cf.yawrate_ki) == (120.0, 16.7)
    assert (cf.roll_kp, cf.roll_ki, cf.yaw_kd) == (6.0, 3.0, 0.35)
    c = p.plant.command
    assert (c.raw_unit, c.raw_min, c.raw_max) == ("crazyflie_u16", 0.0, 65535.0)
    # Foerster's fit at full command: 0.1597 N per motor.
    assert c.max_thrust_n == pytest.approx(2.130295e-11 * 65535**2 + 1.032633e-6 * 65535 + 5.484560e-4)
    # Full inertia tensor in FRD: Jxy, Jxz flipped from Foerster's FLU values, Jyz kept.
    J = p.vehicle.inertia
    assert J[0, 1] < 0 and J[0, 2] < 0 and J[1, 2] > 0
    # Motor order M1..M4 = FR CCW, RR CW, RL CCW, FL CW; 46 mm from the centre.
    sx = [math.copysign(1, r.pos_frd_m[0]) for r in p.geometry.rotors]
    sy = [math.copysign(1, r.pos_frd_m[1]) for r in p.geometry.rotors]
    assert (sx, sy) == ([1, -1, -1, 1], [1, 1, -1, -1])
    assert [r.direction for r in p.geometry.rotors] == ["ccw", "cw", "ccw", "cw"]
    for r in p.geometry.rotors:
        assert math.hypot(*r.pos_frd_m) == pytest.approx(0.046, rel=1e-5)
    # Hover near 60 % of the 16-bit range (about 39,000).
    u = float(c.u_for_thrust(p.hover_thrust_n / 4))
    assert 36000 < c.normalized_to_raw(u) < 42000


def test_paper_values(profiles: dict[str, Profile]) -> None:
    m = profiles["manipulator_base"]
    assert m.vehicle.mass_kg == pytest.approx(3.60 + 0.56 + 0.44)
    assert 2 * math.hypot(*m.geometry.rotors[0].pos_frd_m[:2]) == pytest.approx(0.65)
    q = profiles["quad_1p25kg"]
    assert q.vehicle.mass_kg == 1.25 and q.geometry.frame == "quad_plus"
    assert q.vehicle.max_total_thrust_n == pytest.approx(25.0)
    assert q.vehicle.max_torque_nm == (7.0, 7.0, 7.0)
    assert np.allclose(profiles["quad_1p44kg"].vehicle.inertia, np.diag([0.03, 0.03, 0.04]))
    assert profiles["quad_1p44kg"].vehicle.mass_kg == 1.44
    assert np.allclose(profiles["quad_1kg"].vehicle.inertia, np.diag([0.02, 0.08, 0.07]))
    for p in profiles.values():
        s = p.sensors
        assert (s.pos_noise_m, s.vel_noise_m_s, s.att_noise_rad, s.gyro_noise_rad_s) == (0.010, 0.010, 0.0175, 0.0175)


def test_load_by_path_equals_load_by_name(tmp_path: Path) -> None:
    f = tmp_path / "copy.toml"
    f.write_text(SIH_TEXT)
    a, b = load_profile(f), load_profile("px4_sih_quadx")
    assert a.vehicle == b.vehicle and a.geometry == b.geometry and a.plant == b.plant
    assert load_profile(str(f)).path == str(f)
    assert load_profile(b) is b


# ---------------------------------------------------------------------------------------- broken profiles


def _broken(tmp_path: Path, old: str, new: str, text: str = SIH_TEXT) -> Path:
    assert old in text, old
    f = tmp_path / "broken.toml"
    f.write_text(text.replace(old, new, 1))
    return f


def _expect(path: Path, key: str, what: str) -> ProfileError:
    with pytest.raises(ProfileError) as ei:
        load_profile(path)
    msg = str(ei.value)
    assert msg.startswith(f"{path.name}: "), msg
    assert f": {key}: " in msg, msg
    assert re.search(what, msg), msg
    assert isinstance(ei.value, ValueError)
    assert ei.value.key == key
    return ei.value


BROKEN = [
    # (description, old, new, key, message regex)
    ("missing key", 'time_constant_s = { value = 0.05, source = "PX4 v1.17 SIH_T_TAU default" }\n', "",
     "plant.motor.time_constant_s", "missing required key"),
    ("missing table", "[sensors]\n", "[sensors_typo]\n", "sensors", "missing required key"),
    ("wrong type", "mass_kg = { value = 1.0,", 'mass_kg = { value = "heavy",', "vehicle.mass_kg",
     "expected a number, got str 'heavy'"),
    ("bool is not a number", "mass_kg = { value = 1.0,", "mass_kg = { value = true,", "vehicle.mass_kg",
     "expected a number"),
    ("negative mass", "mass_kg = { value = 1.0,", "mass_kg = { value = -1.0,", "vehicle.mass_kg",
     r"expected a number > 0, got -1"),
    ("zero time constant", "time_constant_s = { value = 0.05,", "time_constant_s = { value = 0.0,",
     "plant.motor.time_constant_s", "expected a number > 0"),
    ("inertia not positive definite", "[[0.025, 0.0, 0.0], [0.0, 0.025, 0.0], [0.0, 0.0, 0.030]]",
     "[[0.025, 0.0, 0.0], [0.0, -0.025, 0.0], [0.0, 0.0, 0.030]]", "vehicle.inertia_kg_m2", "positive definite"),
    ("inertia not symmetric", "[[0.025, 0.0, 0.0], [0.0, 0.025, 0.0], [0.0, 0.0, 0.030]]",
     "[[0.025, 0.001, 0.0], [0.0, 0.025, 0.0], [0.0, 0.0, 0.030]]", "vehicle.inertia_kg_m2", "symmetric"),
    ("inertia not 3x3", "[[0.025, 0.0, 0.0], [0.0, 0.025, 0.0], [0.0, 0.0, 0.030]]",
     "[[0.025, 0.0], [0.0, 0.025], [0.0, 0.0]]", r"vehicle.inertia_kg_m2[0]", "array of 3 numbers"),
    ("curve not monotonic", "value = [0.0, 5.0]", "value = [0.0, 5.0, -4.0]", "plant.command.thrust_poly_raw_n",
     r"monotonically on \[idle_raw, raw_max\]"),
    ("raw_max <= raw_min", 'raw_max = { value = 1.0,', 'raw_max = { value = 0.0,', "plant.command.raw_max",
     "raw_max > raw_min"),
    ("unknown raw unit", 'raw_unit = "normalized"', 'raw_unit = "volts"', "plant.command.raw_unit",
     "expected one of crazyflie_u16, pwm_us, normalized"),
    ("unknown key", 'name = "px4_sih_quadx"\n', 'name = "px4_sih_quadx"\ncolour = "red"\n', "vehicle.colour",
     "unknown key"),
    ("unknown key in a value table", "mass_kg = { value = 1.0,", "mass_kg = { value = 1.0, tolerance = 0.1,",
     "vehicle.mass_kg.tolerance", "unknown key"),
    ("vector of wrong length", "linear_n_per_m_s = { value = [1.0, 1.0, 1.0]",
     "linear_n_per_m_s = { value = [1.0, 1.0]", "plant.drag.linear_n_per_m_s", "array of 3 numbers"),
    ("negative drag", "linear_n_per_m_s = { value = [1.0, 1.0, 1.0]",
     "linear_n_per_m_s = { value = [1.0, -1.0, 1.0]", r"plant.drag.linear_n_per_m_s[1]", ">= 0"),
    ("param int32 with a fraction", "SYS_HITL = { value = 0,", "SYS_HITL = { value = 0.5,",
     "autopilot.params.SYS_HITL.value", "expected an integer"),
    ("param without unit", 'MPC_XY_P = { value = 0.95, type = "float", unit = "(m/s)/m", ',
     'MPC_XY_P = { value = 0.95, type = "float", ', "autopilot.params.MPC_XY_P.unit", "missing required key"),
    ("param bad type name", 'MPC_Z_P = { value = 1.0, type = "float"', 'MPC_Z_P = { value = 1.0, type = "double"',
     "autopilot.params.MPC_Z_P.type", "expected one of float, int32"),
    ("param name too long", "MPC_XY_VEL_P_ACC = {", "MPC_XY_VEL_P_ACC_LONG = {",
     "autopilot.params.MPC_XY_VEL_P_ACC_LONG", "at most 16 characters"),
    ("bad frame", 'frame = "quad_x"', 'frame = "hexa_y"', "geometry.frame", "expected one of quad_x"),
    ("missing arm", 'arm_x_m = { value = 0.2, source = "PX4 v1.17 SIH_L_PITCH default (half the front-rear motor distance)" }\n'
     'arm_y_m = { value = 0.2, source = "PX4 v1.17 SIH_L_ROLL default (half the left-right motor distance)" }\n', "",
     "geometry.arm_length_m", "missing required key"),
    ("custom frame without rotors", 'frame = "quad_x"', 'frame = "custom"', "geometry.rotor", "missing required key"),
    ("bad schema version", "schema_version = 1", "schema_version = 2", "schema_version", "expected 1"),
    ("not enough thrust", "value = [0.0, 5.0]", "value = [0.0, 2.0]", "plant.command.thrust_poly_raw_n",
     "above the weight"),
    ("inconsistent k_f", 'time_constant_s = { value = 0.05, source = "PX4 v1.17 SIH_T_TAU default" }\n',
     'time_constant_s = { value = 0.05, source = "PX4 v1.17 SIH_T_TAU default" }\nthrust_coefficient_n_s2 = 1.0e-5\n',
     "plant.motor.thrust_coefficient_n_s2", r"T_max / max_speed_rad_s\^2"),
    ("max total thrust disagrees with the curve", 'mass_kg = { value = 1.0, source = "PX4 v1.17 SIH_MASS default (sih_params.yaml)" }\n',
     'mass_kg = { value = 1.0, source = "x" }\nmax_total_thrust_n = 30.0\n', "vehicle.max_total_thrust_n",
     "within 1 %"),
    ("loop rate not a divisor of the physics rate", 'attitude_rate_hz = { value = 250.0,',
     'attitude_rate_hz = { value = 300.0,', "autopilot.attitude_rate_hz", "integer >= 1, got 300 Hz"),
    ("inertia violates the triangle inequality", "[[0.025, 0.0, 0.0], [0.0, 0.025, 0.0], [0.0, 0.0, 0.030]]",
     "[[0.025, 0.0, 0.0], [0.0, 0.025, 0.0], [0.0, 0.0, 0.060]]", "vehicle.inertia_kg_m2", "I1 \\+ I2 >= I3"),
    ("negative noise", "pos_noise_m = { value = 0.010,", "pos_noise_m = { value = -0.010,", "sensors.pos_noise_m",
     ">= 0"),
    ("crazyflie table on a px4 vehicle", 'kind = "px4"\n', 'kind = "px4"\n[autopilot.crazyflie]\nrate_hz = 500.0\n',
     "autopilot.crazyflie", "only for kind"),
]  # fmt: skip


@pytest.mark.parametrize(("old", "new", "key", "what"), [b[1:] for b in BROKEN], ids=[b[0] for b in BROKEN])
def test_broken_profile_errors(tmp_path: Path, old: str, new: str, key: str, what: str) -> None:
    _expect(_broken(tmp_path, old, new), key, what)


def test_custom_rotors_rank_deficient(tmp_path: Path) -> None:
    """Four rotors all spinning the same way give no yaw authority: effectiveness rank 3."""
    rotors = "".join(
        f'\n[[geometry.rotor]]\npos_frd_m = [{x}, {y}, 0.0]\ndirection = "ccw"\n'
        for x, y in ((0.2, 0.2), (-0.2, -0.2), (0.2, -0.2), (-0.2, 0.2))
    )
    text = SIH_TEXT.replace('frame = "quad_x"', 'frame = "custom"').replace("\n[plant.motor]", rotors + "\n[plant.motor]")
    for k in ("arm_x_m", "arm_y_m"):
        text = re.sub(rf"^{k} = .*\n", "", text, flags=re.M)
    f = tmp_path / "samespin.toml"
    f.write_text(text)
    _expect(f, "geometry", "full rank 4.*got rank 3")


def test_custom_rotor_errors(tmp_path: Path) -> None:
    base = SIH_TEXT.replace('frame = "quad_x"', 'frame = "custom"')
    for k in ("arm_x_m", "arm_y_m"):
        base = re.sub(rf"^{k} = .*\n", "", base, flags=re.M)
    bad = '\n[[geometry.rotor]]\npos_frd_m = [0.2, 0.2, 0.0]\ndirection = "sideways"\n'
    f = tmp_path / "rotor.toml"
    f.write_text(base.replace("\n[plant.motor]", bad + "\n[plant.motor]"))
    _expect(f, "geometry.rotor[0].direction", "expected one of cw, ccw")
    bad = '\n[[geometry.rotor]]\npos_frd_m = [0.2, 0.2, 0.0]\ndirection = "cw"\naxis_frd = [0.0, 0.0, -2.0]\n'
    f.write_text(base.replace("\n[plant.motor]", bad + "\n[plant.motor]"))
    _expect(f, "geometry.rotor[0].axis_frd", "unit vector")


def test_unreadable_and_unknown_files(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match=r"no such profile file.*px4_sih_quadx"):
        load_profile("no_such_vehicle")
    f = tmp_path / "garbage.toml"
    f.write_text("this is = = not toml")
    with pytest.raises(ProfileError, match=r"^garbage.toml: not valid TOML"):
        load_profile(f)
