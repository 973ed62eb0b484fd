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

import contextlib  # noqa: E402
import fcntl  # noqa: E402
import tempfile  # noqa: E402

import pytest  # noqa: E402

_WORKER = os.environ.get("PYTEST_XDIST_WORKER")


@contextlib.contextmanager
def _run_lock(exclusive: bool):
    base = Path(tempfile.gettempdir()) / f"flightsvc-pytest-{os.environ.get('PYTEST_XDIST_TESTRUNUID', 'run')}"
    base.mkdir(exist_ok=True)
    with open(base / "turnstile", "a") as turnstile, open(base / "room", "a") as room:
        fcntl.flock(turnstile, fcntl.LOCK_EX)
        try:
            fcntl.flock(room, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        finally:
            fcntl.flock(turnstile, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(room, fcntl.LOCK_UN)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if _WORKER is None:
        yield
        return
    with _run_lock(item.get_closest_marker("wallclock") is not None):
        yield
