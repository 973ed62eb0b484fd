"""The pid / lqr / lqi compiled kernels (``control/_kernels``) against the readable laws they are the fast
twins of (``impl="reference"``, plain NumPy in ``control/pid.py`` and ``control/lqr.py``), over long random
sequences with saturation, integrator clamping and anti-windup, non-finite inputs, resets and every argument
form:

* pid: bit-identical (the same arithmetic in the same order);
* lqr / lqi: within 1e-12 of the command's scale (max thrust, max torque), saturation flags identical --
  ``K @ X`` is summed in BLAS's order in the reference, left to right in the kernel.

And the compiled path still gives, bit for bit, what it gave before the laws were split from the kernels
(digests of the same sequences recorded from that code), so lockstep flight logs stay identical."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import euler_to_quat
from flightsvc.control import make_controller
from flightsvc.control.base import Reference, ThrustTorques, VehicleState
from flightsvc.control.model import PAPER_VEHICLE

_ONE_M_UP = np.array([0.0, 0.0, -1.0])


def _bits(a) -> bytes:
    return np.asarray(a, dtype=np.float64).tobytes()


def _inputs(rng, k: int, nonfinite: bool):
    """A state/reference pair: mostly near hover with noise, sometimes far off (saturation, integrator
    clamps), sometimes (``nonfinite``) with a NaN/inf somewhere."""
    big = k % 5 == 0
    s = 5.0 if big else 0.2
    pos = rng.normal(0.0, s, 3) + _ONE_M_UP
    vel = rng.normal(0.0, s, 3)
    q = euler_to_quat(*rng.normal(0.0, 0.6 if big else 0.05, 3))
    if k % 7 == 0:
        q = q * rng.uniform(0.5, 1.5)  # not normalized
    rates = rng.normal(0.0, 2.0 if big else 0.1, 3)
    rpos = rng.normal(0.0, 0.5, 3) + _ONE_M_UP
    rvel = rng.normal(0.0, 0.5, 3)
    racc = rng.normal(0.0, 3.0 if big else 0.5, 3)
    ryaw = float(rng.uniform(-4.0, 4.0))
    ryawr = float(rng.normal(0.0, 0.5))
    dt = (0.01, 0.01, 0.004, 0.0, -0.01, 0.05)[k % 6]
    arrays = [pos, vel, q, rates, rpos, rvel, racc]
    if nonfinite and k % 11 == 3:
        a = arrays[int(rng.integers(0, 7))]
        a[int(rng.integers(0, a.shape[0]))] = (math.nan, math.inf, -math.inf)[k % 3]
    if nonfinite and k % 23 == 5:
        ryaw = math.nan
    if nonfinite and k % 29 == 7:
        dt = math.nan
    st = VehicleState(k * 10_000, pos, vel, q, rates)
    ref = Reference(k * 10_000, rpos, rvel, racc, ryaw, ryawr)
    return st, ref, dt


def _windup_inputs(k: int):
    """A steady offset (0.3 m north-east, 0.1 m low, 0.05 rad roll) for long steps: the integrators wind up
    to their clamps without the outputs saturating."""
    st = VehicleState(k * 50_000, np.array([0.3, 0.3, -0.9]), np.zeros(3), euler_to_quat(0.05, 0.0, 0.0),
                      np.zeros(3))
    return st, Reference.hold([0.0, 0.0, -1.0], t_us=k * 50_000), 0.05


VARIANTS = [
    ("pid", {}), ("pid", {"gains": "paper"}), ("pid", {"z_acc_ff": True, "integral_limit": 0.05}),
    ("lqr", {}), ("lqr", {"weights": "paper", "acc_ff": False}),
    ("lqi", {}), ("lqi", {"weights": "paper"}), ("lqi", {"integral_limit": 0.01, "acc_ff": False}),
]
PROFILES = ["paper_vehicle", "quad_1p25kg", "crazyflie21", "px4_sih_quadx"]


def _profile(name: str):
    return PAPER_VEHICLE if name == "paper_vehicle" else load_profile(name)


def _integrators(c) -> np.ndarray:
    return c.integrators if c.name == "pid" else c.integral_enu_m_s


def _close_internals(got, want, tol: float) -> bool:
    """Equal keys in the same order, equal flags and None (non-finite), floats within ``tol``."""
    if list(got) != list(want):
        return False

    def same(a, b) -> bool:
        if isinstance(a, list):
            return isinstance(b, list) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
        if isinstance(a, bool) or a is None:
            return a == b and type(a) is type(b)
        return isinstance(b, float) and not isinstance(b, bool) and abs(a - b) <= tol

    return all(same(got[k], want[k]) for k in got)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize(("name", "params"), VARIANTS)
def test_compiled_law_equals_the_readable_reference(name: str, params: dict, profile: str) -> None:
    prof = _profile(profile)
    c = make_controller(name, prof, **params)
    ref = make_controller(name, prof, impl="reference", **params)
    assert (c.impl, ref.impl) == ("compiled", "reference")
    v = c.vehicle
    # pid: bit for bit; lq: 1e-12 of the command's scale
    tol_thrust = 0.0 if name == "pid" else 1e-12 * v.max_total_thrust_n
    tol_torque = 0.0 if name == "pid" else 1e-12 * max(v.max_torque_nm)
    limit = c.integral_limit
    rng = np.random.default_rng(abs(hash((name, profile, tuple(params)))) % 2**32)
    st0, r0, _ = _inputs(rng, 1, False)
    c.reset(st0, r0)
    ref.reset(st0, r0)
    assert c.internals() == ref.internals() == {}
    n_sat = n_clamped = n_frozen = n_nan_cmd = 0
    for k in range(1500):
        st, r, dt = _inputs(rng, k, nonfinite=k > 1000)
        if 200 <= k < 600:
            st, r, dt = _windup_inputs(k)
        if k == 700:  # the integrators start again from zero on both
            c.reset(st, r)
            ref.reset(st, r)
            assert c.internals() == ref.internals() == {}
            assert not _integrators(c).any()
        before = _integrators(c)
        got = c.step(st, r, dt)
        want = ref.step(st, r, dt)
        for cmd in (got, want):
            assert type(cmd) is ThrustTorques and type(cmd.thrust_n) is float
            assert type(cmd.torque_frd_nm) is np.ndarray and cmd.torque_frd_nm.dtype == np.float64
        assert got.is_finite() == want.is_finite(), k  # the runner's fallback rule sees the same NaN
        n_nan_cmd += not got.is_finite()
        gi, wi = c.internals(), ref.internals()
        if name == "pid":
            assert _bits(got.thrust_n) == _bits(want.thrust_n), k
            assert _bits(got.torque_frd_nm) == _bits(want.torque_frd_nm), k
            assert _bits(_integrators(c)) == _bits(_integrators(ref)), k
            assert gi == wi, k
            assert list(gi) == list(wi)  # same key order (the logged JSON is the same text)
            sat = gi["sat_thrust"] or gi["sat_tilt"] or any(gi["sat_torque"])
        else:
            np.testing.assert_allclose(got.thrust_n, want.thrust_n, rtol=0, atol=tol_thrust, equal_nan=True)
            np.testing.assert_allclose(got.torque_frd_nm, want.torque_frd_nm, rtol=0, atol=tol_torque,
                                       equal_nan=True)
            np.testing.assert_allclose(_integrators(c), _integrators(ref), rtol=0, atol=1e-12 * limit)
            assert _close_internals(gi, wi, 1e-12 * v.max_total_thrust_n), (k, gi, wi)
            sat = gi["sat_thrust"] or any(gi["sat_torque"])
        n_sat += bool(sat) and got.is_finite()
        n_clamped += bool(np.any(np.abs(_integrators(c)) == limit))
        n_frozen += bool(sat and got.is_finite() and dt > 0.0 and np.array_equal(before, _integrators(c)))
    # the sequence exercised what it is meant to: saturation, clamped integrators, NaN commands
    assert n_sat > 50
    assert n_nan_cmd > 10
    if name != "lqr":
        assert n_frozen > 0  # anti-windup: an integrator held while its output saturates
    if name == "pid" or limit < 0.1:
        assert n_clamped > 0


@pytest.mark.parametrize("impl", ["compiled", "reference"])
@pytest.mark.parametrize("name", ["pid", "lqr", "lqi"])
def test_a_nan_state_gives_a_nan_command_and_leaves_the_integrators(name: str, impl: str) -> None:
    """The runner's fallback rule: a non-finite state must come out as a non-finite (detectable) command,
    and must not poison the integrators."""
    c = make_controller(name, load_profile("quad_1p25kg"), impl=impl)
    st = VehicleState.hover_at([0.3, -0.2, -1.0])
    r = Reference.hold([0.0, 0.0, -1.0])
    c.reset(st, r)
    for _ in range(20):
        c.step(st, r, 0.01)
    before = _integrators(c)
    if name != "lqr":
        assert np.any(before != 0.0)
    for field in ("pos_ned_m", "vel_ned_m_s", "q_frd2ned"):
        bad = {f: np.array(getattr(st, f), dtype=float) for f in ("pos_ned_m", "vel_ned_m_s", "q_frd2ned",
                                                                   "rates_frd_rad_s")}
        bad[field][0] = math.nan
        cmd = c.step(VehicleState(st.t_us, **bad), r, 0.01)
        assert not cmd.is_finite(), field
        assert np.all(np.isfinite(_integrators(c)))
    cmd = c.step(st, r, 0.01)
    assert cmd.is_finite()


@pytest.mark.parametrize("name", ["pid", "lqr", "lqi"])
def test_other_argument_forms_give_the_same_numbers(name: str) -> None:
    """Lists, float32, strided views, ints, numpy scalars: the compiled path converts them and gives the
    reference's numbers."""
    prof = load_profile("quad_1p25kg")
    c = make_controller(name, prof)
    ref = make_controller(name, prof, impl="reference")
    rng = np.random.default_rng(3)
    for k in range(60):
        st, r, dt = _inputs(rng, k, nonfinite=False)
        form = k % 6
        if form == 1:
            st = VehicleState(st.t_us, st.pos_ned_m.tolist(), tuple(st.vel_ned_m_s), list(st.q_frd2ned),
                              st.rates_frd_rad_s.tolist())
        elif form == 2:
            r = Reference(r.t_us, r.pos_ned_m.astype(np.float32), r.vel_ned_m_s, r.acc_ned_m_s2.astype(np.float32),
                          np.float32(r.yaw_rad), r.yaw_rate_rad_s)
        elif form == 3:
            wide = np.repeat(st.pos_ned_m, 2)
            st = VehicleState(st.t_us, wide[::2], st.vel_ned_m_s, st.q_frd2ned, st.rates_frd_rad_s)
        elif form == 4:
            r = Reference(r.t_us, r.pos_ned_m, r.vel_ned_m_s, r.acc_ned_m_s2, 1, np.float64(0.25))
            dt = np.float64(dt)
        elif form == 5:
            st = VehicleState(st.t_us, np.array([0, 1, -2]), st.vel_ned_m_s, st.q_frd2ned, st.rates_frd_rad_s)
            dt = np.array(0.01)
        got = c.step(st, r, dt)
        want = ref.step(st, r, dt)
        np.testing.assert_allclose(got.thrust_n, want.thrust_n, rtol=0, atol=1e-12 * c.vehicle.max_total_thrust_n)
        np.testing.assert_allclose(got.torque_frd_nm, want.torque_frd_nm, rtol=0,
                                   atol=1e-12 * max(c.vehicle.max_torque_nm))
        if name == "pid":
            assert _bits(got.thrust_n) == _bits(want.thrust_n) and c.internals() == ref.internals(), k


def test_impl_is_checked() -> None:
    with pytest.raises(ValueError, match="impl must be one of compiled, reference"):
        make_controller("lqi", load_profile("quad_1p25kg"), impl="fast")


# sha256 (first 16 hex digits) of the compiled path's thrust, torque and internals JSON over the sequences of
# _pinned_digest, recorded from the code before the readable laws were split from the kernels
PINNED = {
    "0-paper_vehicle": "79576907e05bd67d",
    "0-quad_1p25kg": "16aee9d91cf1df83",
    "0-crazyflie21": "192fc49917053eb0",
    "0-px4_sih_quadx": "3a9fce8dc81e0cf8",
    "1-paper_vehicle": "8145a01f70a1114f",
    "1-quad_1p25kg": "e4f5d9ee2cfb22b2",
    "1-crazyflie21": "215f8f16b2372692",
    "1-px4_sih_quadx": "c7394948ebae23d7",
    "2-paper_vehicle": "dc2e51fe72a29e89",
    "2-quad_1p25kg": "a7ee1e3b2c62a855",
    "2-crazyflie21": "9f7a05fb307487cf",
    "2-px4_sih_quadx": "4094030edbe62050",
    "3-paper_vehicle": "9893e179c7703083",
    "3-quad_1p25kg": "ad4a58482b0a0725",
    "3-crazyflie21": "a21b64fac9d3ccb9",
    "3-px4_sih_quadx": "78f75ca39970f4a4",
    "4-paper_vehicle": "86337b46cbc60eb1",
    "4-quad_1p25kg": "f6b8f74cf9e721ce",
    "4-crazyflie21": "c7ab1c76f7722cd6",
    "4-px4_sih_quadx": "c34910ee5fed88c2",
    "5-paper_vehicle": "0bdb0881436794ac",
    "5-quad_1p25kg": "5ed7f34db1063477",
    "5-crazyflie21": "c5c7c609dc7862ee",
    "5-px4_sih_quadx": "2310fc2076b1e84f",
    "6-paper_vehicle": "aaed2e25428b9f80",
    "6-quad_1p25kg": "528066d4548207e6",
    "6-crazyflie21": "28395a15cbba921e",
    "6-px4_sih_quadx": "770c2a3dc20757ae",
    "7-paper_vehicle": "2004b9e548e85686",
    "7-quad_1p25kg": "7b51f243c62397cb",
    "7-crazyflie21": "81f77b74a87be15e",
    "7-px4_sih_quadx": "f6da7d07e20bd67f",
}


def _pinned_digest(name: str, params: dict, profile: str, seed: int) -> str:
    c = make_controller(name, _profile(profile), **params)
    rng = np.random.default_rng(seed)
    h = hashlib.sha256()
    for k in range(1500):
        st, r, dt = _inputs(rng, k, nonfinite=k > 1000)
        if k == 700:
            c.reset(st, r)
        cmd = c.step(st, r, dt)
        h.update(np.float64(cmd.thrust_n).tobytes())
        h.update(np.asarray(cmd.torque_frd_nm, np.float64).tobytes())
        h.update(json.dumps(c.internals()).encode())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("variant", range(len(VARIANTS)))
def test_compiled_path_is_bit_identical_to_before(variant: int) -> None:
    name, params = VARIANTS[variant]
    for j, profile in enumerate(PROFILES):
        assert _pinned_digest(name, params, profile, 1000 * variant + j) == PINNED[f"{variant}-{profile}"], profile
