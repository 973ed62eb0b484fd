"""ThrustMapping's compiled path (one kernel: allocation + thrust -> u + clipping) is bit-identical to the
numpy formulas it replaces (``allocate`` then the curve's ``u_for_thrust`` then min/max), for the profile's
own curve and for a calibration, including saturated requests, exact table nodes and the idle dead band;
other curve objects and other argument types take the generic path; errors are unchanged."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_profiles import list_profiles, load_profile
from firmware_profiles.allocation import allocate
from flightsvc.actuation import _GENERIC, _POLY, _TABLE, ThrustMapping
from flightsvc.calibration import Calibration, Fit

PROFILES = {name: load_profile(name) for name in list_profiles()}


def _bits(a) -> bytes:
    return np.asarray(a, dtype=np.float64).tobytes()


def _calibration(profile, use: str) -> Calibration:
    """A plausible raw(T) polynomial for the profile (inverse of its curve, fitted), linear or quadratic."""
    c = profile.plant.command
    u = np.linspace(0.1, 1.0, 50)
    t = np.asarray(c.thrust_n(u), float)
    raw = np.asarray(c.normalized_to_raw(u), float)
    lin = np.polynomial.polynomial.polyfit(t, raw, 1)
    quad = np.polynomial.polynomial.polyfit(t, raw, 2)
    return Calibration(profile.name, c.raw_unit, float(c.raw_min), float(c.raw_max),
                       Fit("linear", tuple(float(x) for x in lin), 1.0, 0.0),
                       Fit("quadratic", tuple(float(x) for x in quad), 1.0, 0.0), use)


def _curve(profile, calibration):
    return calibration if calibration is not None else profile.plant.command


def _ref_motor_u(curve, f) -> np.ndarray:
    """The formula of the original ThrustMapping.motor_u."""
    u = np.asarray(curve.u_for_thrust(np.asarray(f, float)), float)
    return np.minimum(np.maximum(u, 0.0), 1.0)


def _ref_motors(profile, curve, thrust_n, torque):
    """The original motors_for: allocate, then motor_u."""
    f = allocate(profile, float(thrust_n), np.asarray([float(v) for v in torque]))
    return f, _ref_motor_u(curve, f)


def _ref_thrust_normalized(profile, curve, thrust_n) -> float:
    u = float(_ref_motor_u(curve, max(0.0, float(thrust_n)) / profile.geometry.n_rotors))
    if profile.plant.command.raw_unit == "crazyflie_u16":
        return float(profile.plant.command.normalized_to_raw(u)) / 65535.0
    return u


def _requests(profile, n: int, seed: int) -> list[tuple[float, np.ndarray]]:
    """Random thrust/torque requests from well inside to far outside the envelope (most saturate), plus
    zero, full and exact-corner requests."""
    rng = np.random.default_rng(seed)
    tmax = float(profile.plant.command.max_thrust_n) * profile.geometry.n_rotors
    arm = max(max(abs(r.pos_frd_m[0]), abs(r.pos_frd_m[1])) for r in profile.geometry.rotors)
    tau_scale = np.array([tmax * arm, tmax * arm, tmax * profile.geometry.moment_ratio_m])
    out = []
    for k in range(n):
        spread = (0.02, 0.1, 0.5, 2.0)[k % 4]
        t = float(rng.uniform(-0.2, 1.3) * tmax)
        tau = rng.normal(0.0, spread, 3) * tau_scale
        out.append((t, tau))
    out += [(0.0, np.zeros(3)), (tmax, np.zeros(3)), (-0.0, np.array([-0.0, 0.0, -0.0])),
            (0.5 * tmax, np.array([0.0, 0.0, 1e3])), (0.5 * tmax, np.array([1e3, -1e3, 0.0])),
            (1e9, np.zeros(3)), (-1e9, np.array([1.0, 2.0, 3.0]))]
    return out


CASES = [(name, use) for name in sorted(PROFILES) for use in (None, "linear", "quadratic")]


@pytest.mark.parametrize(("name", "use"), CASES)
def test_motors_fast_path_is_bit_identical(name: str, use: str | None) -> None:
    p = PROFILES[name]
    cal = _calibration(p, use) if use else None
    m = ThrustMapping(p, cal)
    assert m._kind == (_POLY if use else _TABLE)  # the compiled path is the one under test
    curve = _curve(p, cal)
    n = p.geometry.n_rotors
    for t, tau in _requests(p, 1500, seed=hash(name) % 1000):
        f_ref, u_ref = _ref_motors(p, curve, t, tau)
        f, u = m.motors_for(t, tau)
        assert _bits(f) == _bits(f_ref) and _bits(u) == _bits(u_ref), (t, tau)
        assert f.shape == (n,) and u.shape == (n,) and f.dtype == u.dtype == np.float64
        ul, controls = m.motors_controls(t, tau)
        # what ControlRunner.send builds from motors_for
        want = [0.0] * 8
        want[:n] = u_ref.tolist()
        assert ul == u_ref.tolist() and controls == want
        assert all(type(x) is float for x in controls)
        assert _bits(ul) == _bits(u_ref)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy's polyval at +-inf / 1e300 (NaN, as the kernel)
@pytest.mark.parametrize(("name", "use"), CASES)
def test_motor_u_and_thrust_normalized_are_bit_identical(name: str, use: str | None) -> None:
    p = PROFILES[name]
    cal = _calibration(p, use) if use else None
    m = ThrustMapping(p, cal)
    curve = _curve(p, cal)
    c = p.plant.command
    tmax = float(c.max_thrust_n)
    rng = np.random.default_rng(1)
    table_t, _ = c._inverse_table
    x = np.concatenate([
        rng.uniform(-0.1 * tmax, 1.2 * tmax, 20000),
        table_t[::7], table_t[:40], np.nextafter(table_t[::13], np.inf), np.nextafter(table_t[::13], -np.inf),
        [0.0, -0.0, tmax, np.nextafter(tmax, np.inf), -1.0, 1e300, -1e300, np.inf, -np.inf, np.nan, 5e-324],
    ])
    assert _bits(m.motor_u(x)) == _bits(_ref_motor_u(curve, x))
    for v in [*x[::5].tolist(), 0.0, -0.0, tmax, np.inf, -np.inf, np.nan]:
        got = m.motor_u(np.array([v]))
        assert _bits(got) == _bits(_ref_motor_u(curve, np.array([v])))
    n = p.geometry.n_rotors
    for v in [*(x * n).tolist(), 0.0, -0.0, np.inf, -np.inf, np.nan, 1e308]:
        got = m.thrust_normalized(v)
        assert type(got) is float
        assert _bits(got) == _bits(_ref_thrust_normalized(p, curve, v)), v


def test_generic_path_for_other_curves_and_arguments() -> None:
    p = PROFILES["quad_1p25kg"]

    class Linear:
        def u_for_thrust(self, t):
            return np.asarray(t, float) / 6.25

    m = ThrustMapping(p, Linear())
    assert m._kind == _GENERIC
    f, u = m.motors_for(10.0, np.array([0.01, -0.02, 0.003]))
    f_ref, u_ref = _ref_motors(p, Linear(), 10.0, [0.01, -0.02, 0.003])
    assert _bits(f) == _bits(f_ref) and _bits(u) == _bits(u_ref)
    ul, controls = m.motors_controls(10.0, np.array([0.01, -0.02, 0.003]))
    assert ul == u_ref.tolist() and controls == u_ref.tolist() + [0.0] * 4
    assert m.thrust_normalized(12.5) == 0.5
    assert _bits(m.motor_u(2.5)) == _bits(0.4)

    fast = ThrustMapping(p)
    tau = np.array([0.01, -0.02, 0.003, 0.0, 0.5, 0.0])
    want = _ref_motors(p, p.plant.command, 10.0, tau[:3])
    # sequences, other dtypes and strided views go through the generic conversion: same numbers
    for arg in ([0.01, -0.02, 0.003], (0.01, -0.02, 0.003), tau[:3].copy(), tau[0:6:2] * 0 + tau[:3]):
        for got in (fast.motors_for(10.0, arg), (None, np.array(fast.motors_controls(10.0, arg)[0]))):
            assert _bits(got[1]) == _bits(want[1])
    strided = np.array([0.01, 9.0, -0.02, 9.0, 0.003])[::2]
    assert _bits(fast.motors_for(10.0, strided)[1]) == _bits(want[1])
    f32 = np.array([0.01, -0.02, 0.003], dtype=np.float32)
    assert _bits(fast.motors_for(np.float32(10.0), f32)[1]) == _bits(
        _ref_motors(p, p.plant.command, np.float32(10.0), f32)[1])
    # scalars and 0-d arrays in motor_u
    for v in (1.5, np.float64(1.5), np.array(1.5), 3):
        assert _bits(fast.motor_u(v)) == _bits(_ref_motor_u(p.plant.command, v))


@pytest.mark.parametrize("use", [None, "quadratic"])
def test_errors_unchanged(use: str | None) -> None:
    p = PROFILES["crazyflie21"]
    m = ThrustMapping(p, _calibration(p, use) if use else None)
    for t, tau in ((math.nan, np.zeros(3)), (math.inf, np.zeros(3)), (0.1, np.array([0.0, math.nan, 0.0])),
                   (0.1, np.array([0.0, 0.0, -math.inf])), (0.1, [math.nan, 0.0, 0.0])):
        with pytest.raises(ValueError, match="must be finite"):
            m.motors_for(t, tau)
        with pytest.raises(ValueError, match="must be finite"):
            m.motors_controls(t, tau)
    for bad in (np.zeros(2), np.zeros(4), [0.0, 0.0]):
        with pytest.raises(ValueError, match="values to unpack"):
            m.motors_for(0.1, bad)
        with pytest.raises(ValueError, match="values to unpack"):
            m.motors_controls(0.1, bad)
    with pytest.raises(ValueError, match="must be finite"):  # the shape is checked before finiteness
        m.motors_for(math.nan, np.zeros(3))
    with pytest.raises(TypeError):
        m.motors_for(object(), np.zeros(3))


def test_motors_for_returns_fresh_arrays_and_controls_fresh_lists() -> None:
    m = ThrustMapping(PROFILES["quad_1p25kg"])
    f1, u1 = m.motors_for(10.0, np.array([0.1, 0.0, 0.0]))
    keep = (f1.copy(), u1.copy())
    m.motors_for(3.0, np.array([0.0, 0.2, 0.0]))
    assert np.array_equal(f1, keep[0]) and np.array_equal(u1, keep[1])
    a = m.motors_controls(10.0, np.zeros(3))
    b = m.motors_controls(20.0, np.zeros(3))
    assert a[1] is not b[1] and a[1] != b[1] and a[1][4:] == [0.0] * 4
