"""The campaign description: what to fly, what varies, how many runs, which metrics to keep.

A campaign is a TOML file or the same as a :class:`Campaign` dataclass::

    [campaign]
    name = "eso_table4"
    runs = 1000                    # per group and per grid point
    seed = 0                       # base of every run's seed (a run's seed is derived, stored in its row)
    metrics = ["mean_err_m", "rmse_3d_m", "max_err_m"]
    diverged_m = 5.0               # max_err_m above this = status "diverged"

    [fly]                          # the plug-in spec strings (as `flightsvc fly` takes them)
    profile = "manipulator_base"
    controller = "geometric_position"
    estimator = "eso"
    trajectory = "hover"
    duration_s = 20.0
    altitude_m = 1.0
    disturbance = ""               # a simplant disturbance spec ("paper_wind", "force_step:...")
    initial_state = ""             # firmware_profiles.scenario spec (when the service takes it)
    world = ""                     # obstacles world file (when the service takes it)
    safety = ""

    [vary]                         # every group starts from this
    mass = { dist = "uniform", pct = 5 }       # true mass = nominal x (1 + U(-5 %, +5 %))
    inertia = { dist = "normal", pct = 10 }    # each of I_xx, I_yy, I_zz independently, sd 10 %
    sensor_noise = { pos_m = 0.01, att_rad = 0.0175 }   # fixed sigmas (simplant --sensor-noise)
    [vary.grid]                    # cartesian product of controller parameters (each point x runs)
    kp_s2 = [4.0, 6.0]

    [[group]]                      # optional named groups, each overriding [vary]
    name = "low"
    inertia = { dist = "uniform", pct = 5 }

The plant flown is the profile with the drawn mass/inertia factors (simplant ``--uncertainty``) while the
controller and estimator keep the nominal profile: the model error a Monte Carlo robustness study needs.

:func:`expand` turns a campaign into its rows: one flat dict per run holding everything the task needs
(the spec strings, the drawn factors, the seed), so each run is reproducible from its row alone.  The
draws come from ``numpy.random.default_rng(SeedSequence([seed, group index, grid index, run index]))``:
adding runs or groups never changes the rows already drawn.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flightsvc.errors import ConfigError

DEFAULT_METRICS: tuple[str, ...] = ("rmse_3d_m", "mean_err_m", "max_err_m")
SENSOR_NOISE_KEYS: tuple[str, ...] = ("pos_m", "vel_m_s", "att_rad", "gyro_rad_s", "accel_m_s2")
DISTS = ("uniform", "normal")


class CampaignError(ConfigError):
    """A bad campaign description (one line naming the key)."""


@dataclass(frozen=True)
class Draw:
    """A scale factor drawn per run: ``uniform`` in [1 - pct %, 1 + pct %] or ``normal`` with sd pct %
    (truncated at 0.05 so a factor stays physical)."""

    dist: str = "uniform"
    pct: float = 0.0

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        p = self.pct / 100.0
        if self.dist == "uniform":
            x = 1.0 + rng.uniform(-p, p, n)
        else:
            x = 1.0 + p * rng.standard_normal(n)
        return np.maximum(x, 0.05)


@dataclass(frozen=True)
class Vary:
    """What varies between runs (see the module doc)."""

    mass: Draw | None = None
    inertia: Draw | None = None
    """Each principal moment I_xx, I_yy, I_zz drawn independently."""
    sensor_noise: Mapping[str, float] = field(default_factory=dict)
    grid: Mapping[str, tuple[Any, ...]] = field(default_factory=dict)
    """Controller parameter name -> values (the grid is their cartesian product)."""


@dataclass(frozen=True)
class Fly:
    profile: str = "crazyflie21"
    controller: str = "lqi"
    estimator: str = "vehicle"
    trajectory: str = "hover"
    duration_s: float | None = None
    altitude_m: float = 1.0
    disturbance: str = ""
    initial_state: str = ""
    world: str = ""
    safety: str = ""


@dataclass(frozen=True)
class Group:
    name: str
    vary: Vary


@dataclass(frozen=True)
class Campaign:
    name: str = "campaign"
    runs: int = 1
    seed: int = 0
    metrics: tuple[str, ...] = DEFAULT_METRICS
    diverged_m: float = 5.0
    fly: Fly = field(default_factory=Fly)
    vary: Vary = field(default_factory=Vary)
    groups: tuple[Group, ...] = ()
    keep_logs: bool = False
    """Keep each run's MCAP log in OUT/logs/RUN_ID.mcap (else a temporary file, deleted)."""

    def __post_init__(self) -> None:
        if not isinstance(self.runs, int) or self.runs < 1:
            raise CampaignError(f"campaign.runs must be an integer >= 1, got {self.runs!r}")
        if not (isinstance(self.diverged_m, (int, float)) and self.diverged_m > 0):
            raise CampaignError(f"campaign.diverged_m must be a number > 0, got {self.diverged_m!r}")
        names = [g.name for g in self.groups]
        if len(set(names)) != len(names):
            raise CampaignError(f"group names must be unique, got {names}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def total_runs(self) -> int:
        return len(expand(self))


# ---------------------------------------------------------------------------------------------- parsing

def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise CampaignError(f"{where}: expected a number, got {v!r}")
    return float(v)


def _draw(v: Any, where: str) -> Draw | None:
    if v is None:
        return None
    if isinstance(v, Draw):
        return v
    if not isinstance(v, Mapping):
        raise CampaignError(f"{where}: expected a table {{ dist = \"uniform\"|\"normal\", pct = N }}, got {v!r}")
    unknown = set(v) - {"dist", "pct"}
    if unknown:
        raise CampaignError(f"{where}: unknown key(s) {sorted(unknown)}; expected dist, pct")
    dist = v.get("dist", "uniform")
    if dist not in DISTS:
        raise CampaignError(f"{where}.dist: expected one of {', '.join(DISTS)}, got {dist!r}")
    pct = _num(v.get("pct", 0.0), f"{where}.pct")
    if not 0.0 <= pct < 100.0:
        raise CampaignError(f"{where}.pct: expected 0 <= pct < 100, got {pct}")
    return Draw(dist, pct)


def _vary(d: Mapping[str, Any], where: str, base: Vary | None = None) -> Vary:
    allowed = {"mass", "inertia", "sensor_noise", "grid"}
    unknown = set(d) - allowed - {"name"}
    if unknown:
        raise CampaignError(f"{where}: unknown key(s) {sorted(unknown)}; expected {', '.join(sorted(allowed))}")
    b = base or Vary()
    mass = _draw(d["mass"], f"{where}.mass") if "mass" in d else b.mass
    inertia = _draw(d["inertia"], f"{where}.inertia") if "inertia" in d else b.inertia
    noise = dict(b.sensor_noise)
    if "sensor_noise" in d:
        sn = d["sensor_noise"]
        if not isinstance(sn, Mapping):
            raise CampaignError(f"{where}.sensor_noise: expected a table of sigmas, got {sn!r}")
        for k, v in sn.items():
            if k not in SENSOR_NOISE_KEYS:
                raise CampaignError(f"{where}.sensor_noise.{k}: unknown; expected {', '.join(SENSOR_NOISE_KEYS)}")
            x = _num(v, f"{where}.sensor_noise.{k}")
            if x < 0:
                raise CampaignError(f"{where}.sensor_noise.{k}: must be >= 0, got {x}")
            noise[k] = x
    grid = dict(b.grid)
    if "grid" in d:
        g = d["grid"]
        if not isinstance(g, Mapping):
            raise CampaignError(f"{where}.grid: expected a table name = [values], got {g!r}")
        for k, vals in g.items():
            if not isinstance(vals, (list, tuple)) or not vals:
                raise CampaignError(f"{where}.grid.{k}: expected a non-empty list of values, got {vals!r}")
            grid[str(k)] = tuple(vals)
    return Vary(mass, inertia, noise, grid)


def _str(v: Any, where: str) -> str:
    if v is None:
        return ""
    if not isinstance(v, str):
        raise CampaignError(f"{where}: expected a spec string, got {v!r}")
    return v


def from_dict(d: Mapping[str, Any], source: str = "campaign") -> Campaign:
    """A :class:`Campaign` from the TOML structure (see the module doc); raises :class:`CampaignError`."""
    unknown = set(d) - {"campaign", "fly", "vary", "group"}
    if unknown:
        raise CampaignError(f"{source}: unknown table(s) {sorted(unknown)}; expected campaign, fly, vary, group")
    c = dict(d.get("campaign", {}))
    allowed_c = {"name", "runs", "seed", "metrics", "diverged_m", "keep_logs"}
    bad = set(c) - allowed_c
    if bad:
        raise CampaignError(f"{source}: [campaign] unknown key(s) {sorted(bad)}; expected {', '.join(sorted(allowed_c))}")
    f = dict(d.get("fly", {}))
    fly_fields = {x.name for x in dataclasses.fields(Fly)}
    bad = set(f) - fly_fields
    if bad:
        raise CampaignError(f"{source}: [fly] unknown key(s) {sorted(bad)}; expected {', '.join(sorted(fly_fields))}")
    fly_kw: dict[str, Any] = {}
    for k, v in f.items():
        if k == "duration_s":
            fly_kw[k] = None if v is None else _num(v, "fly.duration_s")
        elif k == "altitude_m":
            fly_kw[k] = _num(v, "fly.altitude_m")
        else:
            fly_kw[k] = _str(v, f"fly.{k}")
    fly = Fly(**fly_kw)
    vary = _vary(d.get("vary", {}), "vary")
    groups = []
    for i, g in enumerate(d.get("group", [])):
        if not isinstance(g, Mapping) or not isinstance(g.get("name"), str) or not g.get("name"):
            raise CampaignError(f"group[{i}]: every [[group]] needs a name = \"...\"")
        groups.append(Group(g["name"], _vary(g, f"group.{g['name']}", vary)))
    runs = c.get("runs", 1)
    if isinstance(runs, bool) or not isinstance(runs, int):
        raise CampaignError(f"campaign.runs must be an integer >= 1, got {runs!r}")
    seed = c.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise CampaignError(f"campaign.seed must be an integer >= 0, got {seed!r}")
    metrics = c.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(metrics, list) or not all(isinstance(m, str) for m in metrics) or not metrics:
        raise CampaignError(f"campaign.metrics must be a list of metric names, got {metrics!r}")
    from flightsvc.analysis.metrics import METRIC_KEYS

    known = set(METRIC_KEYS)
    bad_m = [m for m in metrics if m not in known]
    if bad_m:
        raise CampaignError(f"campaign.metrics: unknown metric(s) {bad_m}; known: {', '.join(METRIC_KEYS)}")
    return Campaign(name=str(c.get("name", Path(source).stem)), runs=runs, seed=seed, metrics=tuple(metrics),
                    diverged_m=_num(c.get("diverged_m", 5.0), "campaign.diverged_m"), fly=fly, vary=vary,
                    groups=tuple(groups), keep_logs=bool(c.get("keep_logs", False)))


def load_campaign(path: str | Path) -> Campaign:
    """Read and validate a campaign TOML file; a bad file raises :class:`CampaignError` (one line)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise CampaignError(f"cannot read campaign {p}: {e.strerror or e}") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CampaignError(f"{p}: not valid TOML: {e}") from None
    return from_dict(d, str(p))


# ---------------------------------------------------------------------------------------------- rows

def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "/".join(_fmt(x) for x in v)
    return repr(v) if isinstance(v, float) else str(v)


def with_params(spec: str, params: Mapping[str, Any]) -> str:
    """``spec`` (``NAME[:k=v,...]``) with ``params`` added or replacing keys of the same name."""
    from firmware_profiles.specs import parse_spec

    if not params:
        return spec
    name, kv = parse_spec(spec)
    merged = {**{k: _fmt(v) if not isinstance(v, str) else v for k, v in kv.items()},
              **{k: _fmt(v) for k, v in params.items()}}
    return name + ":" + ",".join(f"{k}={v}" for k, v in merged.items())


def run_id(row: Mapping[str, Any]) -> str:
    """A stable id of a row's flight parameters (everything but the id itself)."""
    body = json.dumps({k: v for k, v in row.items() if k not in ("run_id",)}, sort_keys=True, default=str)
    return hashlib.sha1(body.encode()).hexdigest()[:16]


def expand(c: Campaign) -> list[dict[str, Any]]:
    """Every run of the campaign as a flat row (see the module doc)."""
    groups = c.groups or (Group("all", c.vary),)
    rows: list[dict[str, Any]] = []
    for gi, g in enumerate(groups):
        keys = list(g.vary.grid)
        points = list(itertools.product(*(g.vary.grid[k] for k in keys))) if keys else [()]
        for pi, point in enumerate(points):
            params = dict(zip(keys, point, strict=True))
            controller = with_params(c.fly.controller, params)
            for i in range(c.runs):
                ss = np.random.SeedSequence([c.seed, gi, pi, i])
                rng = np.random.default_rng(ss)
                seed = int(ss.generate_state(1, dtype=np.uint32)[0] & 0x7FFFFFFF)
                mass = float(g.vary.mass.sample(rng, 1)[0]) if g.vary.mass else 1.0
                inertia = g.vary.inertia.sample(rng, 3) if g.vary.inertia else np.ones(3)
                row: dict[str, Any] = {
                    "campaign": c.name, "group": g.name, "grid_point": pi, "index": i, "seed": seed,
                    "profile": c.fly.profile, "controller": controller, "estimator": c.fly.estimator,
                    "trajectory": c.fly.trajectory, "duration_s": c.fly.duration_s, "altitude_m": c.fly.altitude_m,
                    "disturbance": c.fly.disturbance, "initial_state": c.fly.initial_state,
                    "world": c.fly.world, "safety": c.fly.safety,
                    "mass_scale": mass, "inertia_scale_x": float(inertia[0]),
                    "inertia_scale_y": float(inertia[1]), "inertia_scale_z": float(inertia[2]),
                    "sensor_noise": ",".join(f"{k}={v!r}" for k, v in sorted(g.vary.sensor_noise.items())),
                    "params": json.dumps(params, sort_keys=True),
                    "metrics": ",".join(c.metrics), "diverged_m": c.diverged_m,
                }
                row["run_id"] = run_id(row)
                rows.append(row)
    return rows
