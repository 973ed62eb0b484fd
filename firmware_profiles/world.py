"""Obstacles known to both sides: the one description simplant (ground truth, collisions) and flightsvc
(controllers, safety filters, analysis) read.

A world is a tuple of obstacles in the NED world frame, given as obstacle specs (the plug-in spec syntax of
:mod:`firmware_profiles.specs`) or a small TOML file::

    sphere:north_m=2,east_m=-3,down_m=-6,radius_m=0.5
    box:north_m=0,east_m=0,down_m=-1,size_north_m=1,size_east_m=2,size_down_m=2      (axis-aligned)
    cylinder:north_m=1,east_m=1,radius_m=0.3,top_down_m=-3,bottom_down_m=0            (vertical axis)

    # world.toml
    [[obstacle]]
    kind = "sphere"
    north_m = 2.0
    east_m = -3.0
    down_m = -6.0
    radius_m = 0.5

``clearance_m(p)`` is the signed distance from a point to the obstacle's surface (negative inside): exact for
spheres, boxes and finite cylinders.  ``World.clearances_m(p)`` gives it for every obstacle, ``World.
min_clearance_m(p)`` the smallest.  Pure (``load_world`` reads the file), no numba.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np

from .specs import Param, PluginInfo, SpecError, format_spec, parse_spec

__all__ = [
    "OBSTACLE_KINDS",
    "Box",
    "Cylinder",
    "Sphere",
    "World",
    "WorldError",
    "load_world",
    "make_world",
    "parse_obstacle",
]


class WorldError(SpecError):
    """A bad obstacle spec or world file (one line, names the obstacle, the key or the file)."""


def _sd_box(d: np.ndarray, half: np.ndarray) -> float:
    """Signed distance of the offset ``d`` (from the centre) to an axis-aligned box of half sizes ``half``."""
    q = np.abs(d) - half
    outside = float(np.linalg.norm(np.maximum(q, 0.0)))
    inside = min(float(np.max(q)), 0.0)
    return outside + inside


@dataclass(frozen=True)
class Sphere:
    """A sphere (the seed's obstacle: centre ``p_c`` and radius ``r_0``)."""

    kind: ClassVar[str] = "sphere"
    north_m: float
    east_m: float
    down_m: float
    radius_m: float

    @property
    def center_ned_m(self) -> np.ndarray:
        return np.array([self.north_m, self.east_m, self.down_m])

    def clearance_m(self, pos_ned_m: Any) -> float:
        return float(np.linalg.norm(np.asarray(pos_ned_m, float) - self.center_ned_m)) - self.radius_m

    def bounding_radius_m(self) -> float:
        return self.radius_m


@dataclass(frozen=True)
class Box:
    """An axis-aligned box (NED), centre and full sizes."""

    kind: ClassVar[str] = "box"
    north_m: float
    east_m: float
    down_m: float
    size_north_m: float
    size_east_m: float
    size_down_m: float

    @property
    def center_ned_m(self) -> np.ndarray:
        return np.array([self.north_m, self.east_m, self.down_m])

    @property
    def half_ned_m(self) -> np.ndarray:
        return 0.5 * np.array([self.size_north_m, self.size_east_m, self.size_down_m])

    def clearance_m(self, pos_ned_m: Any) -> float:
        return _sd_box(np.asarray(pos_ned_m, float) - self.center_ned_m, self.half_ned_m)

    def bounding_radius_m(self) -> float:
        return float(np.linalg.norm(self.half_ned_m))


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder (axis along down) from ``top_down_m`` to ``bottom_down_m`` (top above bottom:
    ``top_down_m < bottom_down_m``)."""

    kind: ClassVar[str] = "cylinder"
    north_m: float
    east_m: float
    radius_m: float
    top_down_m: float
    bottom_down_m: float

    @property
    def center_ned_m(self) -> np.ndarray:
        return np.array([self.north_m, self.east_m, 0.5 * (self.top_down_m + self.bottom_down_m)])

    def clearance_m(self, pos_ned_m: Any) -> float:
        p = np.asarray(pos_ned_m, float)
        radial = math.hypot(p[0] - self.north_m, p[1] - self.east_m) - self.radius_m
        half = 0.5 * (self.bottom_down_m - self.top_down_m)
        axial = abs(p[2] - 0.5 * (self.top_down_m + self.bottom_down_m)) - half
        return math.hypot(max(radial, 0.0), max(axial, 0.0)) + min(max(radial, axial), 0.0)

    def bounding_radius_m(self) -> float:
        return math.hypot(self.radius_m, 0.5 * (self.bottom_down_m - self.top_down_m))


Obstacle = Sphere | Box | Cylinder

_P = {
    "north_m": Param("north_m", float, None, "m", "centre, north"),
    "east_m": Param("east_m", float, None, "m", "centre, east"),
    "down_m": Param("down_m", float, None, "m", "centre, down (negative = above the origin)"),
    "radius_m": Param("radius_m", float, None, "m", "radius", low=0.0),
    "size_north_m": Param("size_north_m", float, None, "m", "full size along north", low=0.0),
    "size_east_m": Param("size_east_m", float, None, "m", "full size along east", low=0.0),
    "size_down_m": Param("size_down_m", float, None, "m", "full size along down", low=0.0),
    "top_down_m": Param("top_down_m", float, None, "m", "top face (down coordinate)"),
    "bottom_down_m": Param("bottom_down_m", float, None, "m", "bottom face (down coordinate)"),
}


def _info(cls: type, summary: str) -> PluginInfo:
    return PluginInfo("obstacle", cls.kind, cls, tuple(_P[f.name] for f in fields(cls)), summary)


OBSTACLE_KINDS: dict[str, PluginInfo] = {i.name: i for i in (
    _info(Sphere, "sphere (centre, radius)"),
    _info(Box, "axis-aligned box (centre, full sizes)"),
    _info(Cylinder, "vertical cylinder (axis north/east, radius, top and bottom down coordinates)"),
)}


def _build(kind: str, values: Mapping[str, Any], where: str) -> Obstacle:
    info = OBSTACLE_KINDS.get(kind)
    if info is None:
        raise WorldError(f"{where}: unknown obstacle kind {kind!r} (known: {', '.join(OBSTACLE_KINDS)})")
    missing = [p.name for p in info.params if p.name not in values]
    if missing:
        raise WorldError(f"{where}: obstacle {kind!r} needs {', '.join(missing)}")
    obs = info.factory(**{k: float(v) for k, v in values.items()})
    if isinstance(obs, Cylinder) and not obs.top_down_m < obs.bottom_down_m:
        raise WorldError(f"{where}: cylinder top_down_m={obs.top_down_m} must be above (less than) "
                         f"bottom_down_m={obs.bottom_down_m}")
    return obs


def parse_obstacle(spec: str) -> Obstacle:
    """One obstacle from ``KIND:key=value,...`` (:class:`WorldError` names the bad part)."""
    try:
        kind, raw = parse_spec(spec, "obstacle")
    except SpecError as e:
        raise WorldError(str(e)) from None
    info = OBSTACLE_KINDS.get(kind)
    if info is None:
        raise WorldError(f"obstacle spec {spec!r}: unknown kind {kind!r} (known: {', '.join(OBSTACLE_KINDS)})")
    try:
        values = info.parse_params(raw)
    except SpecError as e:
        raise WorldError(str(e)) from None
    return _build(kind, values, f"obstacle spec {spec!r}")


def obstacle_spec(obs: Obstacle) -> str:
    """The spec string of ``obs`` (``parse_obstacle(obstacle_spec(o)) == o``)."""
    info = OBSTACLE_KINDS[obs.kind]
    return format_spec(obs.kind, {f.name: getattr(obs, f.name) for f in fields(obs)}, info.params)


@dataclass(frozen=True)
class World:
    """The obstacles of a scene (NED)."""

    obstacles: tuple[Obstacle, ...] = ()

    def __len__(self) -> int:
        return len(self.obstacles)

    def __bool__(self) -> bool:
        return bool(self.obstacles)

    def clearances_m(self, pos_ned_m: Any) -> np.ndarray:
        """(n,) signed distance from ``pos_ned_m`` to each obstacle's surface (negative inside), m."""
        return np.array([o.clearance_m(pos_ned_m) for o in self.obstacles], dtype=float)

    def min_clearance_m(self, pos_ned_m: Any) -> float:
        """The smallest clearance (inf without obstacles)."""
        return float(min((o.clearance_m(pos_ned_m) for o in self.obstacles), default=math.inf))

    def clearances_along_m(self, pos_ned_m: np.ndarray) -> np.ndarray:
        """(N, n) clearance to each obstacle at each row of an (N, 3) path (vectorized for spheres)."""
        p = np.asarray(pos_ned_m, float).reshape(-1, 3)
        cols = []
        for o in self.obstacles:
            if isinstance(o, Sphere):
                cols.append(np.linalg.norm(p - o.center_ned_m, axis=1) - o.radius_m)
            else:
                cols.append(np.array([o.clearance_m(x) for x in p], dtype=float).reshape(len(p)))
        return np.stack(cols, axis=1) if cols else np.zeros((len(p), 0))

    def min_clearance_along_m(self, pos_ned_m: np.ndarray) -> np.ndarray:
        """(N,) smallest clearance at each row of an (N, 3) path (inf without obstacles)."""
        c = self.clearances_along_m(pos_ned_m)
        return c.min(axis=1) if c.shape[1] else np.full(len(c), math.inf)

    def specs(self) -> list[str]:
        return [obstacle_spec(o) for o in self.obstacles]

    def as_dict(self) -> dict[str, Any]:
        """JSON-able (the log's metadata ``world``): ``{"obstacles": [{"kind": ..., keys...}, ...]}``."""
        return {"obstacles": [{"kind": o.kind, **{f.name: float(getattr(o, f.name)) for f in fields(o)}}
                              for o in self.obstacles]}

    @staticmethod
    def from_dict(d: Mapping[str, Any], where: str = "world") -> World:
        """The inverse of :meth:`as_dict` (also the TOML file's table: ``obstacle`` or ``obstacles``)."""
        rows = d.get("obstacles", d.get("obstacle", []))
        if not isinstance(rows, list):
            raise WorldError(f"{where}: 'obstacle' must be an array of tables ([[obstacle]])")
        out = []
        for i, row in enumerate(rows):
            w = f"{where}: obstacle {i}"
            if not isinstance(row, Mapping) or "kind" not in row:
                raise WorldError(f"{w}: needs a 'kind' ({', '.join(OBSTACLE_KINDS)})")
            values = {k: v for k, v in row.items() if k != "kind"}
            info = OBSTACLE_KINDS.get(str(row["kind"]))
            if info is not None:
                known = info.param_map()
                bad = [k for k in values if k not in known]
                if bad:
                    raise WorldError(f"{w}: unknown key(s) {bad} (known: {', '.join(known)})")
                for k, v in values.items():
                    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                        raise WorldError(f"{w}: {k}={v!r} is not a finite number")
                    try:
                        known[k].check(float(v), w)
                    except SpecError as e:
                        raise WorldError(str(e)) from None
            out.append(_build(str(row["kind"]), values, w))
        return World(tuple(out))


def load_world(path: str | os.PathLike[str]) -> World:
    """A world from a TOML file of ``[[obstacle]]`` tables (:class:`WorldError` on a bad file)."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as e:
        raise WorldError(f"world file {path}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise WorldError(f"world file {path}: not TOML: {e}") from None
    return World.from_dict(data, f"world file {path}")


def make_world(world: Any = None, obstacles: Iterable[str] | None = None) -> World:
    """One world from what a user gives: a :class:`World`, a world file path, a dict (``as_dict`` form), a
    sequence of obstacle specs or objects; plus ``obstacles`` (specs) appended."""
    if world is None or world == "":
        w = World()
    elif isinstance(world, World):
        w = world
    elif isinstance(world, Mapping):
        w = World.from_dict(world)
    elif isinstance(world, str | os.PathLike):
        w = load_world(world)
    elif isinstance(world, Sequence):
        w = World(tuple(parse_obstacle(o) if isinstance(o, str) else o for o in world))
    else:
        raise WorldError(f"not a world: {world!r}")
    extra = tuple(parse_obstacle(s) for s in (obstacles or ()))
    return World(w.obstacles + extra) if extra else w
