"""Plug-in seams: the one spec parser (round trips, errors), every registry's declarations against its
plug-ins' code, the reference preview, safety filters and the cascade (pure parts; the flights are in
tests/test_composition_sitl.py, the entry-point install in tests/test_entry_points.py)."""

from __future__ import annotations

import json
import math
import string

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_profiles.specs import (
    Param,
    PluginInfo,
    Registry,
    SpecError,
    UnknownPluginError,
    format_spec,
    parse_spec,
)
from flightsvc.control import (
    CONTROLLER_REGISTRY,
    SAFETY_FILTER_REGISTRY,
    make_controller,
    make_safety_filter,
)
from flightsvc.control.base import (
    AttitudeThrust,
    PreviewRequest,
    Reference,
    ThrustTorques,
    VehicleState,
    sample_preview,
)
from flightsvc.control.model import PAPER_VEHICLE
from flightsvc.control.safety import AltitudeBand, Filtered, with_safety
from flightsvc.estimation import ESTIMATOR_REGISTRY, make_estimator
from flightsvc.plugins import REGISTRIES, plugin_table
from flightsvc.trajectories import TRAJECTORY_REGISTRY, all_params, make_trajectory
from flightsvc.trajectories import parse_spec as parse_trajectory
from simplant.physics.disturbances import DISTURBANCE_REGISTRY, make_disturbance

G = 9.80665

# ------------------------------------------------------------------------------------------ the spec parser
_names = st.text(string.ascii_lowercase + "_", min_size=1, max_size=12).filter(lambda s: s.strip("_"))
_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@st.composite
def _param_and_value(draw):
    typ = draw(st.sampled_from([float, int, bool, str, tuple]))
    optional = draw(st.booleans())
    if optional and draw(st.booleans()):
        value = None
    elif typ is float:
        value = draw(_finite)
    elif typ is int:
        value = draw(st.integers(-10**9, 10**9))
    elif typ is bool:
        value = draw(st.booleans())
    elif typ is str:
        value = draw(st.text(string.ascii_letters + string.digits + "_.-", min_size=1, max_size=10)
                     .filter(lambda s: not (optional and s.lower() == "none")))
    else:
        value = tuple(draw(st.lists(_finite, min_size=1, max_size=5)))
    return typ, optional, value


@settings(max_examples=300, deadline=None)
@given(name=_names, items=st.dictionaries(_names, _param_and_value(), max_size=6))
def test_spec_round_trip(name, items):
    """format_spec then parsing gives the same name and the same typed values, bit for bit."""
    params = tuple(Param(k, typ, None, optional=opt) for k, (typ, opt, _) in items.items())
    values = {k: v for k, (_, _, v) in items.items()}
    info = PluginInfo("thing", name, lambda **kw: kw, params)
    text = format_spec(name, values, params)
    got_name, raw = parse_spec(text, "thing")
    assert got_name == name
    got = info.parse_params(raw)
    assert got == values
    for k, v in values.items():
        assert type(got[k]) is type(v)
        if isinstance(v, float):
            assert math.copysign(1.0, got[k]) == math.copysign(1.0, v)


@settings(max_examples=200, deadline=None)
@given(name=_names, kv=st.dictionaries(_names, st.text(string.ascii_letters + string.digits + "._-/", max_size=8),
                                       max_size=5),
       pad=st.sampled_from(["", " ", "  "]))
def test_spec_syntax_ignores_whitespace_and_keeps_raw_values(name, kv, pad):
    body = ",".join(f"{pad}{k}{pad}={pad}{v}{pad}" for k, v in kv.items())
    got_name, raw = parse_spec(f"{pad}{name}{pad}" + (f":{body}" if kv else ""))
    assert got_name == name
    assert raw == kv


def test_param_values_have_the_declared_types():
    p = {x.name: x for x in (Param("a", float), Param("n", int, low=0), Param("b", bool), Param("v", tuple),
                             Param("o", float, optional=True), Param("s", str, choices=("x", "y")))}
    assert p["a"].parse("8", "t") == 8.0 and type(p["a"].parse("8", "t")) is float
    assert p["n"].parse("3.0", "t") == 3 and type(p["n"].parse("3", "t")) is int
    assert p["b"].parse("Off", "t") is False and p["b"].parse("yes", "t") is True
    assert p["v"].parse("1/2/3.5", "t") == (1.0, 2.0, 3.5)
    assert p["o"].parse("none", "t") is None
    for key, raw, msg in (("a", "x", "is not a number"), ("a", "inf", "finite"), ("n", "2.5", "positive integer"),
                          ("n", "0", "positive integer"), ("b", "maybe", "boolean"), ("s", "z", "one of x, y"),
                          ("v", "1/x", "separated by '/'")):
        with pytest.raises(SpecError, match=msg) as e:
            p[key].parse(raw, "thing 't'")
        assert f"thing 't': {key}=" in str(e.value) and "\n" not in str(e.value)


# ------------------------------------------------------------------------------------------ every registry
@pytest.mark.parametrize("kind", sorted(REGISTRIES))
def test_registry_errors_name_the_plugin_and_the_key(kind):
    reg = REGISTRIES[kind]
    names = reg.names()
    assert names, kind
    with pytest.raises(UnknownPluginError) as e:
        reg.resolve("no_such_plugin")
    assert f"unknown {reg.kind} 'no_such_plugin'" in str(e.value)
    assert all(n in str(e.value) for n in names)
    info = reg.get(names[0])
    with pytest.raises(SpecError) as e:
        reg.resolve(f"{names[0]}:no_such_key=1")
    msg = str(e.value)
    assert f"{reg.kind} '{names[0]}'" in msg and "'no_such_key'" in msg
    assert all(p.name in msg for p in info.params)
    with pytest.raises(SpecError, match="is not key=value"):
        reg.resolve(f"{names[0]}:oops")


def _numeric_param(info):
    return next((p for p in info.params if p.type in (float, int) and not p.optional), None)


@pytest.mark.parametrize("kind", sorted(REGISTRIES))
def test_bad_values_are_one_line_errors(kind):
    reg = REGISTRIES[kind]
    for info in reg.infos(include_hidden=True):
        p = _numeric_param(info)
        if p is None:
            continue
        with pytest.raises(SpecError) as e:
            reg.resolve(f"{info.name}:{p.name}=abc")
        assert f"{reg.kind} '{info.name}': {p.name}='abc'" in str(e.value) and "\n" not in str(e.value)


def _nondefault(p: Param):
    if p.type is bool:
        return not p.default
    if p.type is float and p.default is not None:
        return p.default * 1.5 if p.default else 0.5
    return None


def test_controller_declarations_match_the_constructors():
    """Every declared default is what the controller does without the key; a changed value changes the
    configuration (the declaration reaches the code)."""
    for info in CONTROLLER_REGISTRY.infos(include_hidden=True):
        base = make_controller(info.name, PAPER_VEHICLE).config()
        given = {p.name: p.default for p in info.params if p.default is not None}
        spec = format_spec(info.name, given, info.params)
        assert make_controller(spec, PAPER_VEHICLE).config() == base, info.name
        for p in info.params:
            v = _nondefault(p)
            if v is None or p.name in ("integral_limit",):
                continue
            try:
                cfg = make_controller(format_spec(info.name, {p.name: v}, info.params), PAPER_VEHICLE).config()
            except ValueError:
                continue  # refused by the code (e.g. rates that do not divide): the key reached it
            assert cfg != base, (info.name, p.name)


def test_estimator_declarations_match_the_constructors():
    from firmware_profiles import load_profile

    prof = load_profile("crazyflie21")
    for info in ESTIMATOR_REGISTRY.infos(include_hidden=True):
        base = json.dumps(make_estimator(info.name, prof).config(), default=str)
        given = {p.name: p.default for p in info.params if p.default is not None and p.name != "pos_noise_m"}
        got = json.dumps(make_estimator(format_spec(info.name, given, info.params), prof).config(), default=str)
        assert got == base, info.name


def test_disturbance_and_trajectory_declarations():
    for info in DISTURBANCE_REGISTRY.infos(include_hidden=True):
        given = {p.name: p.default for p in info.params if p.default is not None}
        d = make_disturbance(format_spec(info.name, given, info.params), mass_kg=1.0)
        f, m, w = d.sample(0, 1000, 4, np.zeros(17))
        assert f.shape == m.shape == w.shape == (4, 3), info.name
    for info in TRAJECTORY_REGISTRY.infos(include_hidden=True):
        name, params = parse_trajectory(info.name)
        assert params == {p.name: p.default for p in all_params(info)}
        _, params2 = parse_trajectory(format_spec(name, {k: v for k, v in params.items() if v is not None},
                                                      all_params(info)))
        assert params2 == params


def test_spec_values_equal_the_former_parsers():
    """The spec parser gives the values (and types) the kind-specific parsers gave."""
    _, p = parse_trajectory("rose:k=3,radius_m=1,ramp_s=2")
    assert p["k"] == 3 and type(p["k"]) is int and type(p["radius_m"]) is float and p["duration_s"] is None
    d = make_disturbance("paper_wind:seed=3,area_m2=0.01,mode=air")
    assert d.seed == 3 and d.mode == "air" and d.q_coef == 0.5 * 1.225 * 0.01 * 0.75
    c = make_controller("lqi:weights=paper", PAPER_VEHICLE)
    assert c.config() == make_controller("lqi", PAPER_VEHICLE, weights="paper").config()
    k = make_estimator("kalman:fd_gate_sigma=3,history_us=1000,velocity=finite_difference")
    assert k.cfg.fd_gate_sigma == 3.0 and k.cfg.history_us == 1000 and k.cfg.velocity == "finite_difference"


def test_docs_plugin_table_is_the_registries():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "architecture.md").read_text()
    begin, end = "<!-- plugin-table:begin -->\n", "<!-- plugin-table:end -->"
    assert begin in doc and end in doc
    table = doc.split(begin, 1)[1].split(end, 1)[0]
    assert table == plugin_table(), "regenerate with: python -m flightsvc.plugins --write-docs"


def test_registry_refuses_a_duplicate_and_lists_hidden_only_on_request():
    """(A broken entry point: tests/test_entry_points.py installs one.)"""
    reg = Registry("thing", "flightsvc.no_such_group_for_tests")
    reg.register("a", dict)
    reg.register("b", dict, hidden=True)
    with pytest.raises(ValueError, match="already registered"):
        reg.register("a", dict)
    assert reg.names() == ["a"] and reg.names(include_hidden=True) == ["a", "b"]
    assert reg.get("b").hidden and "b" in reg


# ------------------------------------------------------------------------------------------ preview
@pytest.mark.parametrize("spec", ["helix", "rose", "ssa_spiral", "hover:altitude_m=2", "lemniscate"])
def test_preview_equals_sampling_point_by_point(spec):
    tr = make_trajectory(spec, [0.3, -0.2, -1.0], 0.4)
    for t_s in (0.0, 1.234, tr.duration_s - 0.5):
        for req in (PreviewRequest(step_s=0.1, count=25), PreviewRequest(times_s=(0.0, 0.05, 0.5, 3.0, 100.0))):
            pv = sample_preview(tr, t_s, req)
            times = t_s + req.offsets_s()
            assert len(pv) == len(times)
            assert pv.pos_ned_m.shape == (len(times), 3) and pv.t_us.dtype == np.int64
            for i, t in enumerate(times):
                r = tr.sample(float(t))
                assert pv.t_us[i] == r.t_us
                for f in ("pos_ned_m", "vel_ned_m_s", "acc_ned_m_s2", "jerk_ned_m_s3"):
                    np.testing.assert_array_equal(getattr(pv, f)[i], getattr(r, f))
                assert pv.yaw_rad[i] == r.yaw_rad and pv.yaw_rate_rad_s[i] == r.yaw_rate_rad_s
                np.testing.assert_array_equal(pv.at(i).pos_ned_m, r.pos_ned_m)
    # a trajectory object with only sample(): the same values through the fallback
    class Plain:
        def sample(self, t_s):
            return tr.sample(t_s)

    a = sample_preview(Plain(), 1.0, PreviewRequest(step_s=0.2, count=5))
    b = sample_preview(tr, 1.0, PreviewRequest(step_s=0.2, count=5))
    np.testing.assert_array_equal(a.pos_ned_m, b.pos_ned_m)


def test_preview_request_is_checked():
    for bad in (dict(step_s=0.0, count=3), dict(step_s=0.1, count=0), dict(times_s=(0.2, 0.1)),
                dict(times_s=(-1.0,))):
        with pytest.raises(ValueError, match="preview"):
            PreviewRequest(**bad)


# ------------------------------------------------------------------------------------------ safety filters
def _state(alt_m, climb_m_s=0.0):
    return VehicleState(0, np.array([0.0, 0.0, -alt_m]), np.array([0.0, 0.0, -climb_m_s]),
                        np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))


@pytest.mark.parametrize("fname", SAFETY_FILTER_REGISTRY.names(include_hidden=True))
def test_safety_filter_contract(fname):
    """Every filter wraps every controller whose command kind it understands (a finite hover command, the
    kind kept, internals JSON with ``acted``) and refuses the others with a clear error."""
    spec = "altitude_band:min_alt_m=0.2,max_alt_m=5" if fname == "altitude_band" else fname
    for cname in CONTROLLER_REGISTRY.names(include_hidden=True):
        ctrl = make_controller(cname, PAPER_VEHICLE)
        filt = make_safety_filter(spec, PAPER_VEHICLE)
        if ctrl.command_kind not in filt.command_kinds:
            with pytest.raises(ValueError, match=f"safety filter '{filt.name}' understands"):
                with_safety(ctrl, filt)
            continue
        f = with_safety(ctrl, filt)
        assert f.command_kind == ctrl.command_kind and f.name == f"{cname}+{filt.name}"
        st0, ref = _state(1.0), Reference.hold([0.0, 0.0, -1.0])
        f.reset(st0, ref)
        cmd = f.step(st0, ref, 0.01)
        assert cmd.kind == ctrl.command_kind and cmd.is_finite()
        ints = f.internals()
        json.dumps(ints, allow_nan=False)
        assert ints["safety"]["acted"] is False  # hover inside the limits
        json.dumps(f.config(), allow_nan=False)


def test_altitude_band_clips_thrust_at_the_ceiling_and_floor():
    band = AltitudeBand(PAPER_VEHICLE, min_alt_m=0.5, max_alt_m=1.5)
    m = PAPER_VEHICLE.mass_kg
    hover = ThrustTorques(m * G, np.zeros(3))
    assert band.filter(_state(1.0), None, hover, 0.01) is hover  # inside: the same command
    climb = ThrustTorques(2.0 * m * G, np.array([0.01, 0.0, 0.0]))
    out = band.filter(_state(1.5, climb_m_s=0.5), None, climb, 0.01)  # at the ceiling, climbing
    # h = 0, h' = -0.5: a_up <= -k_d 0.5 = -2 m/s^2
    assert out.thrust_n == pytest.approx(m * (G - 2.0))
    np.testing.assert_array_equal(out.torque_frd_nm, climb.torque_frd_nm)
    assert band.internals()["acted"] is True
    drop = AttitudeThrust(np.array([1.0, 0.0, 0.0, 0.0]), 0.0)
    out = band.filter(_state(0.5, climb_m_s=-1.0), None, drop, 0.01)  # at the floor, sinking
    assert out.thrust_n == pytest.approx(m * (G + 4.0)) and out.kind == "attitude"
    lo, hi = band.thrust_interval_n(1.0, 0.0, 1.0)
    assert lo < m * G < hi
    with pytest.raises(ValueError, match="min_alt_m and/or max_alt_m"):
        AltitudeBand(PAPER_VEHICLE)
    with pytest.raises(SpecError, match="max_alt_m='x'"):
        make_safety_filter("altitude_band:max_alt_m=x", PAPER_VEHICLE)


def test_filtered_forwards_declarations():
    class Declaring:
        name, command_kind, rate_hz, preview = "d", "thrust_torques", 50.0, PreviewRequest(step_s=0.1, count=2)

    f = Filtered(Declaring(), AltitudeBand(PAPER_VEHICLE, max_alt_m=2.0))
    assert f.rate_hz == 50.0 and f.preview == Declaring.preview


# ------------------------------------------------------------------------------------------ cascade
def test_cascade_runs_the_outer_law_at_its_rate():
    c = make_controller("cascade:rate_hz=100,outer_rate_hz=25", PAPER_VEHICLE)
    assert c.rate_hz == 100.0 and c.every == 4
    calls = []
    step = c.outer.step

    def counting(state, ref, dt_s):
        calls.append(dt_s)
        return step(state, ref, dt_s)

    c.outer.step = counting
    st0, ref = VehicleState.hover_at([0.0, 0.0, -1.0]), Reference.hold([0.1, 0.0, -1.0])
    c.reset(st0, ref)
    for _ in range(12):
        cmd = c.step(st0, ref, 0.01)
    assert calls == [pytest.approx(0.04)] * 3
    assert cmd.kind == "thrust_torques" and cmd.torque_frd_nm[1] < 0.0  # north of us: pitch nose down
    with pytest.raises(ValueError, match="whole multiple"):
        make_controller("cascade:rate_hz=100,outer_rate_hz=30", PAPER_VEHICLE)
    with pytest.raises(ValueError, match="needs 'attitude'"):
        make_controller("cascade:outer=lqi", PAPER_VEHICLE)


def test_geometric_loops_follow_the_paper_at_hover():
    """At the reference and at rest: thrust m g along b3 = e3, R_d = R (e_R = 0, no torque); displaced
    east, b3d tilts so the thrust pushes west (the error's sign)."""
    c = make_controller("geometric_position", PAPER_VEHICLE)
    st0 = VehicleState.hover_at([0.0, 0.0, -1.0], yaw_rad=0.3)
    cmd = c.step(st0, Reference.hold([0.0, 0.0, -1.0], yaw_rad=0.3), 0.01)
    assert cmd.thrust_n == pytest.approx(PAPER_VEHICLE.mass_kg * G)
    np.testing.assert_allclose(cmd.q_frd2ned, st0.q_frd2ned, atol=1e-12)
    east = VehicleState.hover_at([0.0, 0.5, -1.0])
    cmd = c.step(east, Reference.hold([0.0, 0.0, -1.0]), 0.0)
    from firmware_profiles.frames import R_frd2ned

    thrust_dir_ned = -R_frd2ned(cmd.q_frd2ned)[:, 2]
    assert thrust_dir_ned[1] < 0.0 and thrust_dir_ned[2] < 0.0


def test_plugin_table_lists_every_registered_plugin():
    table = plugin_table()
    for kind, reg in REGISTRIES.items():
        for name in reg.names():
            assert f"| {kind} | `{name}` |" in table
        for name in set(reg.names(include_hidden=True)) - set(reg.names()):
            assert f"`{name}`" not in table  # hidden: the templates


# ------------------------------------------------------------------------------------------ the CLI
@pytest.mark.parametrize("args,needles", [
    (("--controller", "lqi:weights=nope"), ("controller 'lqi'", "weights='nope'", "paper, retuned")),
    (("--controller", "lqi:gain=1"), ("controller 'lqi'", "unknown key 'gain'", "weights")),
    (("--estimator", "kalman:bogus=1"), ("estimator 'kalman'", "unknown key 'bogus'", "fd_gate_sigma")),
    (("--trajectory", "helix:radius_m=x"), ("trajectory 'helix'", "radius_m='x'", "not a number")),
    (("--disturbance", "paper_wind:speed=1"), ("disturbance 'paper_wind'", "unknown key 'speed'", "mean_m_s")),
    (("--safety", "altitude_band:max_alt_m=x"), ("safety filter 'altitude_band'", "max_alt_m='x'")),
    (("--controller", "px4", "--safety", "altitude_band:max_alt_m=2"), ("understands", "'position'")),
    (("--controller", "cascade", "--rate", "50"), ("declared 100 Hz",)),
    (("--rate", "300"), ("whole number of microseconds",)),
])
def test_fly_rejects_bad_specs_in_one_line_before_starting(args, needles):
    import subprocess
    import sys
    from pathlib import Path

    p = subprocess.run([sys.executable, "-m", "flightsvc", "fly", *args], capture_output=True, text=True,
                       timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert p.stderr.count("\n") == 1 and p.stderr.startswith("flightsvc fly: error: "), p.stderr
    for n in needles:
        assert n in p.stderr, (n, p.stderr)
