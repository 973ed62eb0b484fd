"""Obstacles known to both sides (issue 14): the one parser, exact clearances, simplant's truth channel and
collision rule, and the service's analysis keys."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_profiles.world import (
    Box,
    Cylinder,
    Sphere,
    World,
    WorldError,
    load_world,
    make_world,
    parse_obstacle,
)


def test_specs_parse_and_round_trip() -> None:
    s = parse_obstacle("sphere:north_m=2,east_m=-3,down_m=-6,radius_m=0.5")
    assert s == Sphere(2.0, -3.0, -6.0, 0.5)
    b = parse_obstacle("box:north_m=0,east_m=1,down_m=-1,size_north_m=2,size_east_m=4,size_down_m=2")
    c = parse_obstacle("cylinder:north_m=1,east_m=1,radius_m=0.3,top_down_m=-3,bottom_down_m=0")
    w = World((s, b, c))
    assert make_world(w.specs()) == w
    assert World.from_dict(w.as_dict()) == w


@pytest.mark.parametrize("spec, words", [
    ("cube:north_m=1", "unknown kind"),
    ("sphere:north_m=1,east_m=0,down_m=0", "needs radius_m"),
    ("sphere:north_m=1,east_m=0,down_m=0,radius_m=-1", "radius_m"),
    ("sphere:north_m=x,east_m=0,down_m=0,radius_m=1", "north_m"),
    ("sphere:north_m=1,east_m=0,down_m=0,radius_m=1,colour=3", "unknown key"),
    ("cylinder:north_m=1,east_m=1,radius_m=0.3,top_down_m=0,bottom_down_m=-3", "must be above"),
])
def test_bad_specs_are_one_line_errors(spec: str, words: str) -> None:
    with pytest.raises(WorldError) as e:
        parse_obstacle(spec)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_toml_world_file(tmp_path: Path) -> None:
    f = tmp_path / "w.toml"
    f.write_text('[[obstacle]]\nkind = "sphere"\nnorth_m = 2.0\neast_m = -3.0\ndown_m = -6.0\nradius_m = 0.5\n'
                 '[[obstacle]]\nkind = "box"\nnorth_m = 0\neast_m = 0\ndown_m = -1\nsize_north_m = 1\n'
                 'size_east_m = 1\nsize_down_m = 1\n')
    w = load_world(f)
    assert w.obstacles == (Sphere(2, -3, -6, 0.5), Box(0, 0, -1, 1, 1, 1))
    assert make_world(f, ["sphere:north_m=0,east_m=0,down_m=0,radius_m=1"]).obstacles[2] == Sphere(0, 0, 0, 1)
    bad = tmp_path / "bad.toml"
    bad.write_text('[[obstacle]]\nkind = "sphere"\nnorth_m = "two"\n')
    with pytest.raises(WorldError, match="north_m"):
        load_world(bad)
    with pytest.raises(WorldError, match=r"(?i)no such file"):
        load_world(tmp_path / "missing.toml")


def test_clearances_are_signed_distances_to_the_surface() -> None:
    s = Sphere(2.0, -3.0, -6.0, 0.5)
    assert s.clearance_m([2.0, -3.0, -4.0]) == pytest.approx(1.5)     # 2 m above the centre
    assert s.clearance_m(s.center_ned_m) == pytest.approx(-0.5)        # centre: minus the radius
    b = Box(0.0, 0.0, 0.0, 2.0, 4.0, 6.0)                              # half sizes 1, 2, 3
    assert b.clearance_m([3.0, 0.0, 0.0]) == pytest.approx(2.0)        # face
    assert b.clearance_m([2.0, 3.0, 0.0]) == pytest.approx(math.sqrt(2.0))  # edge
    assert b.clearance_m([0.0, 0.0, 0.0]) == pytest.approx(-1.0)       # inside: to the nearest face
    c = Cylinder(0.0, 0.0, 1.0, -2.0, 0.0)                             # r 1, from 2 m up to the ground
    assert c.clearance_m([3.0, 0.0, -1.0]) == pytest.approx(2.0)       # side
    assert c.clearance_m([0.0, 0.0, -5.0]) == pytest.approx(3.0)       # above the top
    assert c.clearance_m([4.0, 0.0, -6.0]) == pytest.approx(5.0)       # off the rim: 3-4-5
    assert c.clearance_m([0.0, 0.0, -1.0]) == pytest.approx(-1.0)      # axis, mid height
    w = World((s, b))
    p = np.array([[2.0, -3.0, -4.0], [3.0, 0.0, 0.0]])
    assert np.allclose(w.clearances_along_m(p), [[1.5, w.obstacles[1].clearance_m(p[0])],
                                                 [s.clearance_m(p[1]), 2.0]])
    assert w.min_clearance_m(p[1]) == pytest.approx(2.0)


@pytest.mark.sitl
def test_simplant_streams_clearance_and_a_collision_is_a_crash(tmp_path: Path) -> None:
    """A straight line north through a sphere at 1 m altitude without any filter: simplant streams the true
    clearance (DEBUG_FLOAT_ARRAY CLEARANCE, equal to the sphere's distance from /truth), reports the
    collision (STATUSTEXT) and disarms; the service's analysis finds the same (min_clearance_m < 0, one
    collision) from /truth and the world in the log's metadata."""
    from flightsvc.analysis import analyze, load
    from flightsvc.api import FlightService

    log = tmp_path / "hit.mcap"
    sphere = "sphere:north_m=1.5,east_m=0,down_m=-1,radius_m=0.3"

    async def main() -> object:
        async with FlightService.simulate(profile="quad_1kg", log=log, link="memory", world=[sphere],
                                          initial_state="pos_ned_m=0/0/-1") as svc:
            return await svc.follow("line:north_m=3,east_m=0,up_m=0,time_s=4", controller="lqi")

    result = asyncio.run(main())
    assert result.reason == "disarmed"  # the vehicle's crash ended the trajectory
    m = analyze(log)
    assert m["collisions"] == 1 and m["min_clearance_m"] < 0.0
    fl = load(log, all_topics=True)
    assert fl.metadata["world"]["obstacles"][0]["radius_m"] == 0.3
    texts = [t for t in fl.topics["/mavlink/STATUSTEXT"]["text"] if t.startswith("collision:")]
    assert len(texts) == 1
    cl = fl.topics["/mavlink/DEBUG_FLOAT_ARRAY"]
    assert set(cl["name"]) == {"CLEARANCE"} and set(cl["array_id"]) == {1}
    tr = fl.truth
    # the clearance sample and the truth sample of the same frame (same time_usec): equal to float32
    idx = np.searchsorted(tr.t_us, cl["time_usec"].astype(np.int64))
    ok = idx < len(tr)
    same = tr.t_us[idx[ok]] == cl["time_usec"].astype(np.int64)[ok]
    expect = World((parse_obstacle(sphere),)).clearances_along_m(tr["pos_ned_m"][idx[ok]][same])[:, 0]
    got = np.array([row[0] for row in cl["data"]])[ok][same]
    assert len(got) > 100 and np.max(np.abs(got - expect)) < 1e-5


def test_bad_obstacle_on_the_command_lines_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    from flightsvc.cli import main as flightsvc_main
    from simplant.cli import serve_config
    from simplant.server import ServeError, build

    assert flightsvc_main(["fly", "--obstacle", "sphere:north_m=1"]) == 2
    err = capsys.readouterr().err
    assert "needs" in err and "radius_m" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(ServeError, match="unknown kind"):
        build(serve_config(["--obstacle", "cone:north_m=1", "--clock", "lockstep"]))
