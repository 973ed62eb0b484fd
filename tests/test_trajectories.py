"""Trajectories: start continuity, analytic derivatives vs finite differences, durations, shapes, parsing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightsvc.control.base import Reference
from flightsvc.trajectories import (
    TRAJECTORIES,
    TRAJECTORY_REGISTRY,
    TrajectoryError,
    list_trajectories,
    make_trajectory,
    parse_spec,
)

NAMES = TRAJECTORY_REGISTRY.names(include_hidden=True)  # built-ins, entry points, the template
START = np.array([1.5, -2.0, -1.2])

finite = st.floats(-50.0, 50.0, allow_nan=False)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=15, deadline=None)
@given(x=finite, y=finite, z=st.floats(-20.0, -0.3), yaw=st.floats(-math.pi, math.pi))
def test_starts_at_hover_point_at_rest(name, x, y, z, yaw):
    start = np.array([x, y, z])
    tr = make_trajectory(name, start, yaw)
    r = tr.sample(0.0)
    assert isinstance(r, Reference)
    np.testing.assert_allclose(r.pos_ned_m, start, atol=1e-12)
    np.testing.assert_allclose(r.vel_ned_m_s, 0.0, atol=1e-12)
    np.testing.assert_allclose(r.acc_ned_m_s2, 0.0, atol=1e-12)
    assert r.yaw_rad == pytest.approx(math.remainder(yaw, 2 * math.pi), abs=1e-9) or abs(
        abs(r.yaw_rad - yaw) - 2 * math.pi) < 1e-9
    assert r.yaw_rate_rad_s == 0.0
    # just after the start: still continuous (no jump)
    r1 = tr.sample(1e-3)
    assert np.linalg.norm(r1.pos_ned_m - start) < 1e-6
    assert np.linalg.norm(r1.vel_ned_m_s) < 1e-3


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=40, deadline=None)
@given(u=st.floats(0.0, 1.0))
def test_analytic_derivatives_match_finite_differences(name, u):
    tr = make_trajectory(name, START, 0.3)
    h = 1e-4
    t = h + u * (tr.duration_s - 2 * h)
    a, b = tr.sample(t - h), tr.sample(t + h)
    r = tr.sample(t)
    scale_v = 1.0 + np.abs(r.vel_ned_m_s).max()
    np.testing.assert_allclose((b.pos_ned_m - a.pos_ned_m) / (2 * h), r.vel_ned_m_s, atol=1e-5 * scale_v)
    np.testing.assert_allclose((b.vel_ned_m_s - a.vel_ned_m_s) / (2 * h), r.acc_ned_m_s2, atol=1e-4)
    np.testing.assert_allclose((b.acc_ned_m_s2 - a.acc_ned_m_s2) / (2 * h), r.jerk_ned_m_s3, atol=5e-3)
    dyaw = math.remainder(b.yaw_rad - a.yaw_rad, 2 * math.pi) / (2 * h)
    assert dyaw == pytest.approx(r.yaw_rate_rad_s, abs=1e-5)
    assert -math.pi <= r.yaw_rad < math.pi


@pytest.mark.parametrize("name", NAMES)
def test_ends_at_rest_and_holds(name):
    tr = make_trajectory(name, START)
    end = tr.sample(tr.duration_s)
    np.testing.assert_allclose(end.vel_ned_m_s, 0.0, atol=1e-12)
    after = tr.sample(tr.duration_s + 5.0)
    np.testing.assert_allclose(after.pos_ned_m, end.pos_ned_m)
    np.testing.assert_allclose(after.vel_ned_m_s, 0.0)
    before = tr.sample(-1.0)
    np.testing.assert_allclose(before.pos_ned_m, START)
    # velocity continuous everywhere (dense scan: no jump larger than a_max * dt)
    ts = np.linspace(0.0, tr.duration_s, 3001)
    v = np.array([tr.sample(t).vel_ned_m_s for t in ts])
    a = np.array([tr.sample(t).acc_ned_m_s2 for t in ts])
    dv = np.linalg.norm(np.diff(v, axis=0), axis=1)
    assert dv.max() <= np.linalg.norm(a, axis=1).max() * (ts[1] - ts[0]) * 1.01 + 1e-12


# the curve's own time + one ramp (half a ramp of curve time lost at each end)
EXPECTED_DURATION_S = {"hover": 10.0, "line": 13.0, "spiral": 33.0, "rose": 33.0, "ssa_spiral": 76.0,
                       "cbf_helix": 24.0, "flower": 103.0, "eso_circle": 23.0, "circle": 19.0, "helix": 19.0,
                       "lemniscate": 23.0, "trajectory_template": 11.0}


@pytest.mark.parametrize("name", NAMES)
def test_durations(name):
    tr = make_trajectory(name, START)
    if name in EXPECTED_DURATION_S:  # the built-ins' own figures; for any plug-in the rule below
        assert tr.duration_s == pytest.approx(EXPECTED_DURATION_S[name])
    assert tr.params["curve_time_s"] + tr.params["ramp_s"] == pytest.approx(tr.duration_s)
    assert make_trajectory(name, START, duration_s=7.5).duration_s == 7.5
    assert make_trajectory(f"{name}:duration_s=12", START).duration_s == 12.0
    assert make_trajectory(f"{name}:duration_s=12", START, duration_s=4.0).duration_s == 4.0  # argument wins
    json.dumps(tr.params)
    assert tr.name == name


def test_whole_curve_is_flown():
    """With the ramps, the closed curves end where they started and the line at its end point."""
    for name in ("circle", "rose", "eso_circle", "lemniscate", "flower"):
        tr = make_trajectory(name, START)
        np.testing.assert_allclose(tr.sample(tr.duration_s).pos_ned_m, START, atol=1e-9)
    tr = make_trajectory("line", START)
    np.testing.assert_allclose(tr.sample(tr.duration_s).pos_ned_m - START, [3.0, 2.0, -1.0], atol=1e-9)


def _scan(tr, n=4001):
    ts = np.linspace(0.0, tr.duration_s, n)
    return ts, [tr.sample(t) for t in ts]


def test_spiral_climbs_and_has_its_radius():
    tr = make_trajectory("spiral", START)
    _, rs = _scan(tr)
    p = np.array([r.pos_ned_m for r in rs])
    assert p[-1, 2] == pytest.approx(START[2] - 3.0, abs=1e-9)  # 30 s at 0.1 m/s up = 3 m (NED z down)
    assert np.all(np.diff(p[:, 2]) <= 1e-12)  # never descends
    centre = START[:2] + np.array([0.0, -2.0])  # ENU x = east starts at +R: centre 2 m west
    np.testing.assert_allclose(np.linalg.norm(p[:, :2] - centre, axis=1), 2.0, atol=1e-9)


def test_rose_shape_and_sinusoidal_z():
    tr = make_trajectory("rose", START)
    _, rs = _scan(tr)
    p = np.array([r.pos_ned_m for r in rs])
    # r = R cos(2 theta) about the centre: the centre is where the curve starts minus (R, 0) in ENU
    centre = START[:2] - np.array([0.0, 2.0])
    rad = np.linalg.norm(p[:, :2] - centre, axis=1)
    assert rad.max() == pytest.approx(2.0, abs=1e-3)
    assert rad.min() < 1e-2  # passes through the centre between petals
    assert (START[2] - p[:, 2]).max() == pytest.approx(0.5, abs=1e-3)
    assert (START[2] - p[:, 2]).min() == pytest.approx(-0.5, abs=1e-3)
    assert max(np.linalg.norm(r.vel_ned_m_s) for r in rs) < 1.0  # comfortable for the 1.25 kg quad
    assert max(np.linalg.norm(r.acc_ned_m_s2) for r in rs) < 0.6


def test_paper_curves_sizes():
    # CBF helix: radius 2 m about its centre, 0.2 m/s climb; yaw relative to the start, psi = sin(cos 0.5t)
    tr = make_trajectory("cbf_helix", START, 0.0)
    _, rs = _scan(tr)
    p = np.array([r.pos_ned_m for r in rs])
    centre = START[:2] - np.array([0.0, 2.0])
    np.testing.assert_allclose(np.linalg.norm(p[:, :2] - centre, axis=1), 2.0, atol=1e-9)
    assert p[-1, 2] == pytest.approx(START[2] - 0.2 * 20.0, abs=1e-9)
    yaws = np.array([r.yaw_rad for r in rs])
    # sin(cos 0.5 s) spans [sin(-1), sin(1)]: a range of 2 sin(1) = 1.68 rad
    assert np.ptp(yaws) == pytest.approx(2 * math.sin(1.0), abs=1e-3)
    # SSA spiral: radius 20 m, 1 m/s climb, yaw rate 0.2 rad/s (NED: clockwise = -ENU ccw)
    tr = make_trajectory("ssa_spiral", START, 0.0)
    mid = tr.sample(30.0)
    assert mid.yaw_rate_rad_s == pytest.approx(-0.2)
    assert np.linalg.norm(mid.vel_ned_m_s[:2]) == pytest.approx(4.0, rel=1e-9)
    assert mid.vel_ned_m_s[2] == pytest.approx(-1.0)
    # ESO circle: diameter 0.12 m
    tr = make_trajectory("eso_circle", START)
    _, rs = _scan(tr)
    p = np.array([r.pos_ned_m for r in rs])
    assert np.ptp(p[:, 0]) == pytest.approx(0.12, abs=1e-6)
    assert np.ptp(p[:, 1]) == pytest.approx(0.12, abs=1e-6)
    # ESO flower (eq. 73): r = 0.3 (1 - cos 0.08 pi t) reaches 0.6 m, four petals, returns to the start
    tr = make_trajectory("flower", START)
    _, rs = _scan(tr, 8001)
    p = np.array([r.pos_ned_m for r in rs])
    rad = np.linalg.norm(p[:, :2] - START[:2], axis=1)
    assert rad.max() == pytest.approx(0.6, abs=1e-3)
    peaks = np.sum((rad[1:-1] > rad[:-2]) & (rad[1:-1] >= rad[2:]) & (rad[1:-1] > 0.5))
    assert peaks == 4


def test_frames_enu_curve_to_ned():
    """The curves are defined in ENU (z up): a circle starting at its east-most point (ENU +x) moves
    north first (ENU +y = NED +x), counter-clockwise seen from above, i.e. then towards the west."""
    tr = make_trajectory("circle", START)
    v0 = tr.sample(0.3).vel_ned_m_s
    assert v0[0] > 0.0 and abs(v0[1]) < 0.01 * v0[0] and v0[2] == 0.0
    quarter = tr.sample(tr.params["ramp_s"] / 2 + 2.0)  # curve time 2 s + ramp lag: a quarter turn (8 s)
    np.testing.assert_allclose(quarter.pos_ned_m[:2] - START[:2], [0.5, -0.5], atol=1e-9)
    # the spiral climbs: up in ENU is negative z in NED
    assert make_trajectory("spiral", START).sample(10.0).vel_ned_m_s[2] < 0.0


def test_altitude_blend():
    tr = make_trajectory("circle:altitude_m=2.0", START)
    assert tr.sample(0.0).pos_ned_m[2] == pytest.approx(START[2])
    assert tr.sample(tr.duration_s / 2).pos_ned_m[2] == pytest.approx(-2.0)
    tr = make_trajectory("hover:altitude_m=1.7,time_s=6", np.array([0.0, 0.0, -1.0]))
    assert tr.duration_s == 6.0
    np.testing.assert_allclose(tr.sample(6.0).pos_ned_m, [0.0, 0.0, -1.7], atol=1e-12)
    np.testing.assert_allclose(tr.sample(6.0).vel_ned_m_s, 0.0, atol=1e-12)


def test_parse_spec_values_and_units():
    name, p = parse_spec("circle:radius_m=0.5,period_s=8,altitude_m=1")
    assert name == "circle" and p["radius_m"] == 0.5 and p["period_s"] == 8.0 and p["altitude_m"] == 1.0
    name, p = parse_spec(" helix : radius_m = 1.0 , climb_m_s=0.2 ".replace(" : ", ":"))
    assert p["climb_m_s"] == 0.2
    _, p = parse_spec("cbf_helix:paper_yaw=false")
    assert p["paper_yaw"] is False
    tr = make_trajectory("cbf_helix:paper_yaw=false", START, 0.4)
    assert all(tr.sample(t).yaw_rad == 0.4 for t in (0.0, 5.0, 10.0))
    _, p = parse_spec("rose:k=3")
    assert p["k"] == 3
    assert set(list_trajectories()) == set(TRAJECTORIES) == set(TRAJECTORY_REGISTRY.names())


@pytest.mark.parametrize("spec,msg", [
    ("", "empty"),
    ("square", "unknown trajectory 'square'"),
    ("circle:radius=0.5", "unknown key 'radius'"),
    ("circle:radius_m=abc", "not a number"),
    ("circle:radius_m=-1", "must be > 0"),
    ("circle:radius_m", "not key=value"),
    ("circle:period_s=0", "must be > 0"),
    ("circle:radius_m=nan", "finite"),
    ("rose:k=2.5", "positive integer"),
    ("cbf_helix:paper_yaw=maybe", "boolean"),
    ("line:ramp_s=-1", ">= 0"),
    ("circle:altitude_m=-2", "altitude_m"),
])
def test_parse_errors(spec, msg):
    with pytest.raises(TrajectoryError, match=msg):
        make_trajectory(spec, START)


def test_bad_arguments():
    with pytest.raises(TrajectoryError, match="duration_s"):
        make_trajectory("circle", START, duration_s=-3.0)
    with pytest.raises(TrajectoryError, match="finite"):
        make_trajectory("circle", [math.nan, 0.0, -1.0])
    with pytest.raises(TrajectoryError, match="known:"):
        make_trajectory("nope", START)
    assert issubclass(TrajectoryError, ValueError)


def test_t_us_stamps():
    tr = make_trajectory("circle", START)
    assert tr.sample(1.25, t0_us=5_000_000).t_us == 6_250_000
    assert tr.sample(0.0).t_us == 0


def test_sample_builds_the_same_reference_the_constructor_does() -> None:
    """sample() fills the frozen Reference's dict at once: same type, same fields, still frozen."""
    import dataclasses

    from flightsvc.control.base import Reference
    from flightsvc.trajectories import make_trajectory

    r = make_trajectory("circle", np.array([0.0, 0.0, -1.0])).sample(5.0)
    want = Reference(r.t_us, r.pos_ned_m, r.vel_ned_m_s, r.acc_ned_m_s2, r.yaw_rad, r.yaw_rate_rad_s,
                     r.jerk_ned_m_s3)
    assert type(r) is Reference and vars(r).keys() == vars(want).keys()
    assert all(getattr(r, k) is getattr(want, k) for k in vars(want))
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.yaw_rad = 1.0  # type: ignore[misc]
