"""Obstacle metrics of a flight (issue 14): ``min_clearance_m`` and ``collisions``.

The world comes from the log's run metadata (``world``: ``firmware_profiles.world.World.as_dict``, written by
the service when a flight has obstacles); the path is the true one (``/truth``, simplant's exact state), else
the analysis position source.

* ``min_clearance_m``: the smallest signed distance from the vehicle to any obstacle surface over the whole
  flight (takeoff and landing included: an obstacle can be hit there too), m, negative inside.
* ``collisions``: how many times the vehicle entered an obstacle: simplant's ``collision:`` STATUSTEXT
  events (its check runs on every 10 ms frame), or, if more, the entries seen in the path (clearance going
  from >= 0 to < 0, per obstacle).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from .flightlog import FlightLog

COLLISION_PREFIX = "collision:"


def log_world(log: FlightLog) -> Any:
    """The :class:`firmware_profiles.world.World` of the log's metadata (None without obstacles)."""
    w = log.metadata.get("world") if isinstance(log.metadata, Mapping) else None
    if not isinstance(w, Mapping) or not w.get("obstacles"):
        return None
    from firmware_profiles.world import World

    return World.from_dict(w, "log metadata world")


def path_collisions(clearance_m: np.ndarray) -> int:
    """Entries into an obstacle along an (N, n_obstacles) clearance series (starting inside counts one)."""
    inside = np.asarray(clearance_m) < 0.0
    if inside.size == 0:
        return 0
    entries = inside[1:] & ~inside[:-1]
    return int(np.sum(entries) + np.sum(inside[0]))


def statustext_collisions(log: FlightLog) -> int:
    st = log.topics.get("/mavlink/STATUSTEXT")
    if st is None or "text" not in st:
        return 0
    return sum(1 for t in st["text"] if str(t).startswith(COLLISION_PREFIX))


def obstacle_metrics(log: FlightLog) -> dict[str, Any]:
    """``{"min_clearance_m", "collisions"}`` for a log with a world, else ``{}``."""
    world = log_world(log)
    if world is None:
        return {}
    path = log.truth if log.truth is not None and "pos_ned_m" in log.truth else log.position
    if path is None or len(path) == 0:
        return {"min_clearance_m": None, "collisions": statustext_collisions(log)}
    p = np.asarray(path["pos_ned_m"], dtype=float).reshape(-1, 3)
    c = world.clearances_along_m(p)
    return {"min_clearance_m": float(np.min(c)) if c.size else None,
            "collisions": max(statustext_collisions(log), path_collisions(c))}
