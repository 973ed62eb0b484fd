"""A pytest plugin for loopback SITL integration tests of your own missions (installed with the package as the
``pytest11`` entry point ``flightsvc``, so any test suite in an environment with flightsvc has it).

::

    import pytest

    @pytest.mark.flight(profile="quad_1p25kg", seed=3, disturbance="paper_wind")
    async def test_my_mission(flight):
        await flight.takeoff(1.0)
        result = await flight.follow("helix:radius_m=1", controller="lqi")
        assert result.completed
        await flight.land()

``flight`` is an open :class:`flightsvc.api.FlightService` flying a simplant vehicle, started before the test
and stopped after it (every exit path: the service's ``async with``).  An ``async def`` test that asks for it
runs in its own event loop, which the plugin provides (no pytest-asyncio needed; if that plugin is installed it
leaves these tests to this one).  Options, from the ``flight`` marker (keyword arguments of
:meth:`FlightService.simulate`): ``profile`` (default ``crazyflie21``), ``clock`` (``lockstep``), ``link``
(``memory``: the vehicle in the test's process; ``udp``: its own process), ``seed``, ``disturbance``, ``wind``,
``initial_state``, ``uncertainty``, ``simplant_args``, ``truth``.  ``--flight-link udp|memory`` changes the default
link for the session.

The MCAP log of each test goes to its ``tmp_path`` (``flight.mcap``); when the test fails its path is in the
report (a "flightsvc log" section), so the flight can be opened in Foxglove or ``flightsvc analyze``; the logs of
passing tests are left to pytest's temporary-directory cleanup.
"""

from __future__ import annotations

import asyncio
import inspect
from pathlib import Path
from typing import Any

import pytest

MARKER = "flight"
_SIMULATE_KEYS = ("profile", "clock", "link", "seed", "disturbance", "wind", "initial_state", "uncertainty",
                  "simplant_args", "truth", "speed", "connect_timeout_s", "heartbeat_timeout_s", "calibration")


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("flightsvc")
    group.addoption("--flight-link", choices=("memory", "udp"), default="memory",
                    help="flightsvc: default link of the `flight` fixture's simulated vehicle (default memory)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{MARKER}(**simulate_kwargs): options of the `flight` fixture's simulated vehicle "
                   "(profile, clock, link, seed, disturbance, initial_state, uncertainty, ...)")


class FlightRequest:
    """What the ``flight`` fixture gives before the test's loop runs: the options and the log path.  The plugin
    replaces it by the open :class:`~flightsvc.api.FlightService` when it runs the ``async def`` test."""

    def __init__(self, options: dict[str, Any], log_path: Path) -> None:
        self.options = options
        self.log_path = log_path

    def service(self) -> Any:
        from flightsvc.api import FlightService

        opts = dict(self.options)
        profile = opts.pop("profile", "crazyflie21")
        return FlightService.simulate(profile, log=self.log_path, **opts)

    def __getattr__(self, name: str) -> Any:
        raise RuntimeError(f"the `flight` fixture is only usable in an `async def` test (it asked for "
                           f"flight.{name}); make the test a coroutine function")


def _options(item: pytest.Item) -> dict[str, Any]:
    opts: dict[str, Any] = {"clock": "lockstep", "link": item.config.getoption("--flight-link")}
    for m in reversed(list(item.iter_markers(MARKER))):  # the closest marker wins
        if m.args:
            raise pytest.UsageError(f"{item.nodeid}: @pytest.mark.flight takes keyword arguments only, got {m.args!r}")
        unknown = sorted(set(m.kwargs) - set(_SIMULATE_KEYS))
        if unknown:
            raise pytest.UsageError(f"{item.nodeid}: @pytest.mark.flight: unknown option(s) {unknown} "
                                    f"(valid: {', '.join(_SIMULATE_KEYS)})")
        opts.update(m.kwargs)
    return opts


@pytest.fixture
def flight(request: pytest.FixtureRequest, tmp_path: Path) -> FlightRequest:
    """An open FlightService on a simulated simplant vehicle, for an ``async def`` test (see the module doc)."""
    fr = FlightRequest(_options(request.node), tmp_path / "flight.mcap")
    request.node.stash[_LOG_KEY] = fr.log_path
    return fr


_LOG_KEY = pytest.StashKey[Path]()


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem: pytest.Function) -> bool | None:
    fn = pyfuncitem.obj
    if not inspect.iscoroutinefunction(fn) or "flight" not in pyfuncitem.funcargs:
        return None
    fr = pyfuncitem.funcargs["flight"]
    if not isinstance(fr, FlightRequest):
        return None
    kwargs = {name: pyfuncitem.funcargs[name] for name in inspect.signature(fn).parameters}

    async def run() -> None:
        async with fr.service() as svc:
            kwargs["flight"] = svc
            await fn(**kwargs)

    asyncio.run(run())
    return True


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    rep = yield
    log = item.stash.get(_LOG_KEY, None)
    if log is not None and rep.failed and call.when in ("setup", "call"):
        where = str(log) if log.exists() else f"{log} (not written: the flight did not start)"
        rep.sections.append(("flightsvc log", f"MCAP log of this test's flight: {where}"))
    return rep
