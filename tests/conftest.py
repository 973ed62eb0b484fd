"""Generic pytest setup: the repository root on sys.path (so ``from tests.sitl import ...`` works) and
MAVLink 2 for pymavlink clients."""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

_ROOT = str(Path(__file__).resolve().parents[1])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)


# ----------------------------------------------------------------------------------------------------------
# Parallel runs (pytest-xdist, ``-n auto`` in pyproject): tests marked ``wallclock`` judge behaviour against
# the wall clock (realtime pacing, deadlines, speed factors, timeouts), so they run alone: each holds a file
# lock exclusively while every other test holds it shared.  The turnstile gives the exclusive side priority
# (it is held while waiting for the room to empty, so no new test starts meanwhile).

import fcntl  # noqa: E402
import tempfile  # noqa: E402

import pytest  # noqa: E402

_WORKER = os.environ.get("PYTEST_XDIST_WORKER")


_held: list = []  # the open lock files of this worker while it holds the room (a wallclock run)


def _acquire(exclusive: bool) -> list:
    base = Path(tempfile.gettempdir()) / f"flightsvc-pytest-{os.environ.get('PYTEST_XDIST_TESTRUNUID', 'run')}"
    base.mkdir(exist_ok=True)
    room = open(base / "room", "a")  # noqa: SIM115 (held across hook calls, closed by _release)
    with open(base / "turnstile", "a") as turnstile:
        fcntl.flock(turnstile, fcntl.LOCK_EX)
        try:
            fcntl.flock(room, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        finally:
            fcntl.flock(turnstile, fcntl.LOCK_UN)
    return [room]


def _release(files: list) -> None:
    for f in files:
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()


def _wallclock(item) -> bool:
    return item is not None and item.get_closest_marker("wallclock") is not None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Shared for ordinary tests; exclusive for wallclock ones, and kept across consecutive wallclock tests of
    one module (their module fixtures, e.g. a realtime vehicle streaming into a socket nobody reads, would
    otherwise wait out the other worker's tests)."""
    if _WORKER is None:
        yield
        return
    wall = _wallclock(item)
    files = _held.pop() if _held else _acquire(wall)
    try:
        yield
    finally:
        if wall and _wallclock(nextitem) and nextitem.module is item.module:
            _held.append(files)
        else:
            _release(files)
