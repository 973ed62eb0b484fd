"""The pytest plugin for users' own loopback SITL tests (``flightsvc.pytest_plugin``, entry point ``pytest11``),
run by pytest's own ``pytester`` on a small user test file in a fresh pytest process:

* an ``async def`` test asking for ``flight`` gets an open FlightService on a simulated vehicle chosen by the
  ``flight`` marker, flies (the vehicle really climbs: NED down negative) and passes;
* a failing flight test keeps its MCAP log and the report names it (a "flightsvc log" section);
* misuse (a sync test, an unknown marker option) is a clear error.
"""

from __future__ import annotations

from importlib import metadata

import pytest

pytest_plugins = ["pytester"]

USER_TESTS = '''
import pytest

@pytest.mark.flight(profile="quad_1p25kg", seed=2)
async def test_climbs_and_holds(flight):
    await flight.takeoff(1.5)
    pos = flight.vehicle.position()
    assert pos.pos_ned_m[2] < -1.3          # NED: up is negative down
    result = await flight.follow("hover:time_s=2", controller="lqi")
    assert result.completed
    await flight.land()

@pytest.mark.flight(profile="quad_1p25kg")
async def test_fails_after_takeoff(flight):
    await flight.takeoff(1.0)
    assert flight.vehicle.position().pos_ned_m[2] > 0.0, "deliberately wrong"

def test_sync_test_cannot_fly(flight):
    flight.takeoff(1.0)

@pytest.mark.flight(profil="typo")
async def test_bad_marker(flight):
    pass
'''


def test_entry_point_is_installed() -> None:
    eps = {e.name: e.value for e in metadata.entry_points(group="pytest11")}
    assert eps.get("flightsvc") == "flightsvc.pytest_plugin"


@pytest.mark.sitl
def test_user_suite_with_the_flight_fixture(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_user=USER_TESTS)
    res = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-rA")
    out = res.stdout.str()
    res.assert_outcomes(passed=1, failed=2, errors=1)
    assert "test_climbs_and_holds PASSED" in out or "PASSED test_user.py::test_climbs_and_holds" in out
    # the failing flight's log is kept and named in the report
    assert "flightsvc log" in out and "flight.mcap" in out
    logs = [line for line in out.splitlines() if "MCAP log of this test's flight:" in line]
    assert logs and all("not written" not in line for line in logs[:1]), logs
    path = logs[0].split("flight:", 1)[1].strip()
    from flightsvc.analysis import load

    fl = load(path)
    assert fl.events_of("takeoff_start"), "the failed test's log holds its flight"
    assert "only usable in an `async def` test" in out
    assert "unknown option(s) ['profil']" in out
