"""Trajectory template: copy this file to add a trajectory (register it at the end of ``trajectories.py``,
or from a package of your own through the ``flightsvc.trajectories`` entry-point group naming its
``PLUGIN``; then add its test).

A trajectory plug-in is a factory ``build(params) -> (curve, yaw, curve_time_s)``:

* ``curve(s)`` gives ``[c(s), c'(s), c''(s), c'''(s)]`` (four 3-lists) in the papers' z-up frame, read as
  ENU (x east, y north, z up); ``trajectories.Trajectory`` converts it to NED with frames.py, translates it
  to the hover point and time-warps it (the quintic ramps), carrying the derivatives analytically -- so the
  derivatives must be exact;
* ``yaw(s) -> (psi, psi')`` in ENU (counter-clockwise), or None to keep the start yaw;
* ``curve_time_s``: the curve time flown (the default duration adds ``ramp_s``).

``PARAMS`` declares the keys (``trajectory_template:amp_m=0.2``); ``ramp_s`` and ``duration_s`` are added
to every trajectory.  This one bobs up and down: ``z(s) = amp sin(w s)``, ``w = 2 pi / period_s``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from firmware_profiles.specs import Param, PluginInfo

PARAMS = (
    Param("amp_m", float, 0.2, "m", "vertical amplitude", low=0.0),
    Param("period_s", float, 4.0, "s", "one bob", low=0.0),
    Param("cycles", float, 2.0, "", "bobs flown", low=0.0),
)


def bob(amp_m: float, period_s: float) -> Callable[[float], list[list[float]]]:
    w = 2.0 * math.pi / period_s

    def curve(s: float) -> list[list[float]]:
        sn, cs = math.sin(w * s), math.cos(w * s)
        z = [amp_m * sn, amp_m * w * cs, -amp_m * w * w * sn, -amp_m * w**3 * cs]  # z and its derivatives
        return [[0.0, 0.0, z[n]] for n in range(4)]

    return curve


def build(p: Mapping[str, Any]) -> tuple[Any, Any, float]:
    return bob(p["amp_m"], p["period_s"]), None, p["cycles"] * p["period_s"]


# hidden: resolvable by name and run by the trajectory tests, not listed (drop hidden=True in your copy)
PLUGIN = PluginInfo("trajectory", "trajectory_template", build, PARAMS,
                    "vertical bob z = amp sin(2 pi s / period) (the trajectory template)", hidden=True)
