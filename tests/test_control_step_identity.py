"""The pid / lqr / lqi step entry points (one fixed-signature compiled call on a packed ``mem`` vector) give
bit-for-bit what the step kernels gave through the original call (``f64`` conversions, separate gain /
integrator / parameter arrays, the 21/23 outputs sliced in Python), over long random sequences with
saturation, integrator clamping, non-finite inputs and every argument form; ``internals()`` is the same."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import euler_to_quat
from flightsvc.control import make_controller
from flightsvc.control._util import f64, jsonable
from flightsvc.control.base import Reference, ThrustTorques, VehicleState
from flightsvc.control.lqr import _lq_step_kernel
from flightsvc.control.model import PAPER_VEHICLE
from flightsvc.control.pid import _pid_step_kernel


def _bits(a) -> bytes:
    return np.asarray(a, dtype=np.float64).tobytes()


class _Reference:
    """The original step/internals of a controller, on copies of its gains and parameters."""

    def __init__(self, c) -> None:
        self.pid = c.name == "pid"
        if self.pid:
            self.g = np.array(c._g)
            self.i = np.zeros(6)
            self.params = np.array(c._params)
        else:
            self.K = np.array(c._K)
            self.i = np.zeros(3)
            self.params = np.array(c._params)
            self.integral = c._integral
        self.last = None

    def step(self, state, reference, dt_s):
        args = (f64(state.pos_ned_m), f64(state.vel_ned_m_s), f64(state.q_frd2ned), f64(state.rates_frd_rad_s),
                f64(reference.pos_ned_m), f64(reference.vel_ned_m_s), f64(reference.acc_ned_m_s2),
                float(reference.yaw_rad), float(reference.yaw_rate_rad_s), float(dt_s))
        if self.pid:
            out = _pid_step_kernel(*args, self.g, self.i, self.params)
            self.last = out
            return ThrustTorques(float(out[0]), out[18:21].copy())
        out = _lq_step_kernel(*args, self.K, self.i, self.params)
        self.last = out
        return ThrustTorques(float(out[0]), out[20:23].copy())

    def internals(self):
        if self.last is None:
            return {}
        v = self.last.tolist()
        if self.pid:
            return jsonable({
                "err_pos_heading_m": v[9:12], "err_att_rad": v[12:15], "att_des_paper_rad": v[15:18],
                "integrators": self.i.tolist(), "u_paper": v[0:4], "sat_thrust": bool(v[4]),
                "sat_tilt": bool(v[5]), "sat_torque": [bool(x) for x in v[6:9]]})
        d = {"err_state_paper": v[8:20], "u_paper": v[0:4], "sat_thrust": bool(v[4]),
             "sat_torque": [bool(x) for x in v[5:8]]}
        if self.integral:
            d["integral_enu_m_s"] = self.i.tolist()
        return jsonable(d)  # == the original (its fast return was for all-finite values, where this is d)


_ONE_M_UP = np.array([0.0, 0.0, -1.0])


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


VARIANTS = [
    ("pid", {}), ("pid", {"gains": "paper"}), ("pid", {"z_acc_ff": True, "integral_limit": 0.05}),
    ("lqr", {}), ("lqr", {"weights": "paper", "acc_ff": False}),
    ("lqi", {}), ("lqi", {"weights": "paper"}), ("lqi", {"integral_limit": 0.01, "acc_ff": False}),
]
PROFILES = ["paper_vehicle", "quad_1p25kg", "crazyflie21", "px4_sih_quadx"]


def _profile(name: str):
    return PAPER_VEHICLE if name == "paper_vehicle" else load_profile(name)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize(("name", "params"), VARIANTS)
def test_step_and_internals_bit_identical_to_the_original_call(name: str, params: dict, profile: str) -> None:
    c = make_controller(name, _profile(profile), **params)
    ref = _Reference(c)
    rng = np.random.default_rng(abs(hash((name, profile, tuple(params)))) % 2**32)
    st0, r0, _ = _inputs(rng, 1, False)
    c.reset(st0, r0)
    assert c.internals() == ref.internals() == {}
    prev = None
    for k in range(1500):
        st, r, dt = _inputs(rng, k, nonfinite=k > 1000)
        if k == 700:  # the integrators start again from zero on both
            c.reset(st, r)
            ref.i[:] = 0.0
            ref.last = None
            assert c.internals() == {}
        got = c.step(st, r, dt)
        want = ref.step(st, r, dt)
        assert type(got) is ThrustTorques and type(got.thrust_n) is float
        assert type(got.torque_frd_nm) is np.ndarray and got.torque_frd_nm.dtype == np.float64
        assert _bits(got.thrust_n) == _bits(want.thrust_n), k
        assert _bits(got.torque_frd_nm) == _bits(want.torque_frd_nm), k
        assert _bits(c._i if name == "pid" else c._xi) == _bits(ref.i), k
        assert got.is_finite() == want.is_finite()
        gi, wi = c.internals(), ref.internals()
        assert gi == wi, k
        assert list(gi) == list(wi)  # same key order (the logged JSON is the same text)
        if prev is not None:
            assert prev.torque_frd_nm is not got.torque_frd_nm  # a new array per command
        prev = got


@pytest.mark.parametrize("name", ["pid", "lqr", "lqi"])
def test_other_argument_forms_take_the_converting_path(name: str) -> None:
    """Lists, float32, strided views, ints, numpy scalars: the same numbers as the original call."""
    prof = load_profile("quad_1p25kg")
    c = make_controller(name, prof)
    ref = _Reference(c)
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
        assert _bits(got.thrust_n) == _bits(want.thrust_n), k
        assert _bits(got.torque_frd_nm) == _bits(want.torque_frd_nm), k
        assert c.internals() == ref.internals()
