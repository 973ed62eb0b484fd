"""The Controller contract, run over every registered controller (flightsvc.control.CONTROLLER_REGISTRY:
built-ins, the hidden template and any entry-point plug-in installed)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flightsvc.control import CONTROLLER_REGISTRY, UnknownControllerError, make_controller
from flightsvc.control.base import Command, Controller, Reference, VehicleState
from flightsvc.control.model import PAPER_VEHICLE, NominalVehicle

NAMES = CONTROLLER_REGISTRY.names(include_hidden=True)  # built-ins, entry points, the template


def _profiles():
    out = [("paper_vehicle", PAPER_VEHICLE)]
    try:
        from firmware_profiles import load_profile

        out += [(n, load_profile(n)) for n in ("quad_1p25kg", "crazyflie21", "px4_sih_quadx")]
    except Exception as exc:  # pragma: no cover - profiles not available
        pytest.skip(f"profiles not loadable: {exc}")
    return out


PROFILES = _profiles()


def _mass(profile) -> float:
    return profile.mass_kg if isinstance(profile, NominalVehicle) else profile.vehicle.mass_kg


@pytest.fixture(params=NAMES)
def name(request):
    return request.param


@pytest.mark.parametrize("pname,profile", PROFILES, ids=[p[0] for p in PROFILES])
def test_hover_command_is_finite_and_of_declared_kind(name, pname, profile):
    c = make_controller(name, profile)
    assert isinstance(c, Controller)
    assert c.name == name
    st = VehicleState.hover_at([0.5, -0.2, -1.0], t_us=1_000_000, yaw_rad=0.4)
    ref = Reference.hold([0.5, -0.2, -1.0], t_us=1_000_000, yaw_rad=0.4)
    c.reset(st, ref)
    cmd = c.step(st, ref, 0.01)
    assert isinstance(cmd, Command)
    assert cmd.kind == c.command_kind
    assert cmd.is_finite()
    if cmd.kind == "thrust_torques":
        # at the reference, at rest: hover thrust, no torque
        assert cmd.thrust_n == pytest.approx(_mass(profile) * 9.80665, rel=1e-9)
        np.testing.assert_allclose(cmd.torque_frd_nm, 0.0, atol=1e-12)
    elif cmd.kind == "position":
        np.testing.assert_allclose(cmd.pos_ned_m, ref.pos_ned_m)


def test_reset_clears_integrators(name):
    """After steps with a persistent error, reset() makes the controller act like a fresh one."""
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    far = Reference.hold([0.4, -0.3, -1.5], yaw_rad=0.2)
    here = Reference.hold([0.0, 0.0, -1.0])
    c = make_controller(name, PAPER_VEHICLE)
    c.reset(st, far)
    for _ in range(200):
        c.step(st, far, 0.01)
    c.reset(st, here)
    a = c.step(st, here, 0.01)
    fresh = make_controller(name, PAPER_VEHICLE)
    fresh.reset(st, here)
    b = fresh.step(st, here, 0.01)
    for x, y in zip(a.arrays(), b.arrays()):
        np.testing.assert_allclose(np.asarray(x, dtype=float), np.asarray(y, dtype=float), atol=1e-12)


def test_integrators_accumulate_then_reset_to_zero(name):
    c = make_controller(name, PAPER_VEHICLE)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    far = Reference.hold([0.2, 0.2, -1.2])
    c.reset(st, far)
    for _ in range(50):
        c.step(st, far, 0.01)
    ints = c.internals()
    keys = [k for k in ints if k.startswith("integ")]
    if not keys:
        return  # px4 baseline: nothing to integrate
    assert any(np.any(np.abs(np.asarray(ints[k], dtype=float)) > 0.0) for k in keys)
    c.reset(st, far)
    c.step(st, Reference.hold([0.0, 0.0, -1.0]), 0.0)  # dt 0: no integration
    ints = c.internals()
    for k in keys:
        np.testing.assert_array_equal(np.asarray(ints[k], dtype=float), 0.0)


def test_config_and_internals_are_json(name):
    c = make_controller(name, PAPER_VEHICLE)
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    ref = Reference.hold([1.0, 0.0, -2.0])
    c.reset(st, ref)
    json.dumps(c.internals())
    c.step(st, ref, 0.01)
    s = json.dumps(c.config(), allow_nan=False)
    assert name in s
    json.dumps(c.internals(), allow_nan=False)


@pytest.mark.parametrize("where", ["pos", "vel", "q", "rates", "ref_pos", "ref_yaw", "dt"])
def test_nan_input_gives_non_finite_command_not_exception(name, where):
    st = VehicleState.hover_at([0.0, 0.0, -1.0])
    ref = Reference.hold([0.0, 0.0, -1.0])
    c = make_controller(name, PAPER_VEHICLE)
    c.reset(st, ref)
    nan3 = np.array([math.nan, 0.0, 0.0])
    dt = 0.01
    if where == "pos":
        st = VehicleState(0, nan3, np.zeros(3), st.q_frd2ned, np.zeros(3))
    elif where == "vel":
        st = VehicleState(0, st.pos_ned_m, nan3, st.q_frd2ned, np.zeros(3))
    elif where == "q":
        st = VehicleState(0, st.pos_ned_m, np.zeros(3), np.array([math.nan, 0.0, 0.0, 0.0]), np.zeros(3))
    elif where == "rates":
        st = VehicleState(0, st.pos_ned_m, np.zeros(3), st.q_frd2ned, nan3)
    elif where == "ref_pos":
        ref = Reference.hold([math.nan, 0.0, -1.0])
    elif where == "ref_yaw":
        ref = Reference.hold([0.0, 0.0, -1.0], yaw_rad=math.nan)
    else:
        dt = math.nan
    cmd = c.step(st, ref, dt)
    json.dumps(c.internals(), allow_nan=False)  # internals stay loggable
    if where == "dt":
        # dt only feeds the integrators; the command itself may stay finite, the state must stay clean
        pass
    elif name == "px4" and where in ("pos", "vel", "q", "rates"):
        # the baseline forwards the reference only; a broken estimate is the vehicle's business
        assert cmd.is_finite()
    else:
        assert not cmd.is_finite()
    # the controller is not poisoned: a clean step right after is finite again
    good = c.step(VehicleState.hover_at([0.0, 0.0, -1.0]), Reference.hold([0.0, 0.0, -1.0]), 0.01)
    assert good.is_finite()


def test_unknown_controller_and_parameter_errors():
    with pytest.raises(UnknownControllerError, match=f"known: {', '.join(CONTROLLER_REGISTRY.names())}"):
        make_controller("mpcx", PAPER_VEHICLE)
    for name in NAMES:
        with pytest.raises(ValueError, match="unknown"):
            make_controller(name, PAPER_VEHICLE, no_such_gain=1.0)
    with pytest.raises(ValueError, match="gain set"):
        make_controller("pid", PAPER_VEHICLE, gains="nope")
    with pytest.raises(ValueError, match="weight set"):
        make_controller("lqi", PAPER_VEHICLE, weights="nope")
    with pytest.raises(ValueError, match="15"):
        make_controller("lqi", PAPER_VEHICLE, q_diag=[1.0] * 12)


def test_profile_and_paper_vehicle_agree():
    """The quad_1p25kg profile is the paper's vehicle, so gain scaling is the identity there."""
    from firmware_profiles import load_profile

    v = NominalVehicle.from_profile(load_profile("quad_1p25kg"))
    assert v.mass_kg == PAPER_VEHICLE.mass_kg
    assert v.inertia_diag_kg_m2 == pytest.approx(PAPER_VEHICLE.inertia_diag_kg_m2)
    assert v.max_total_thrust_n == pytest.approx(25.0)
    # the paper's 7 N m controller-side limit is above what the rotors give: the physical limit applies
    # (roll/pitch: one 6.25 N rotor at 0.25 m; yaw: two rotors at full thrust x 0.016 m)
    assert v.max_torque_nm == pytest.approx((1.5625, 1.5625, 0.2))
