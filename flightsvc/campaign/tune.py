"""``campaign tune``: minimize a campaign metric over controller parameters with a population optimizer
(:mod:`flightsvc.optimize`: GA, PSO, SSA), each generation flown as parallel flights on an engine.

The campaign file gains a ``[tune]`` table::

    [tune]
    method = "ga"                  # ga (default), pso, ssa
    metric = "rmse_3d_m"           # minimized: the mean over trajectories x runs of this metric
    population = 20
    iterations = 10
    seed = 0
    trajectories = ["line", "spiral"]   # default: [fly] trajectory
    [tune.params]
    kp_x = { low = 1.0, high = 20.0, log = true }          # a scalar parameter: its value
    "q_diag[0,2,4]" = { low = 0.1, high = 10.0, log = true } # elements of a tuple parameter: a FACTOR on
                                                             # the controller's default elements

Without ``[tune.params]`` the comparison paper's controllers (``pid``, ``lqr``, ``lqi``) get a default
search space (:data:`DEFAULT_SPACES`): the PID's position and attitude gains within 1/4..4x the hand-tuned
values, the LQ weight groups (position, velocity, attitude, rate, integral; thrust, roll/pitch, yaw torque)
as factors 0.1..10 on the hand-tuned weights, searched in log10.

The paper's GA settings as the default (``method = "ga"``): the paper tuned with MATLAB's ``ga`` from a
random initial population and then "reintroduced the optimal output gains as a seed candidate" -- so the
hand-tuned parameters are ``x0`` (one member of the initial population) and the crossover fraction is
MATLAB's default 0.8 (``pc``).  The paper gives neither population size nor generation count (MATLAB's
defaults, 200 x 100 nvars, would be ~10^5 flights per controller): ours default to 16 x 8; say more with
``--population`` / ``--iterations``.  A run that is not ``ok`` costs :data:`PENALTY` (the optimizer steers
away from diverging gains instead of crashing on a NaN).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from flightsvc.campaign.spec import Campaign, CampaignError, Fly, expand, with_params

PENALTY = 100.0
"""Cost of a run that is not ``ok`` (diverged, failed, error), in the metric's unit."""
PAPER_GA_OPTIONS: dict[str, Any] = {"pc": 0.8}
DEFAULT_POPULATION = 16
DEFAULT_ITERATIONS = 8

_PID_KEYS = ("kp_x", "kd_x", "kp_y", "kd_y", "kp_z", "ki_z", "kd_z", "kp_roll", "kd_roll", "kp_pitch", "kd_pitch")
_LQ_GROUPS = {"q_diag[0,2,4]": "position", "q_diag[1,3,5]": "velocity", "q_diag[6,8,10]": "attitude",
              "q_diag[7,9,11]": "rates", "r_diag[0]": "thrust", "r_diag[1,2]": "roll/pitch torque",
              "r_diag[3]": "yaw torque"}


@dataclass(frozen=True)
class Var:
    """One search coordinate: ``name`` (a scalar parameter, its value) or ``name[i,...]`` (a factor on those
    elements of a tuple parameter's default); ``log`` searches log10 of it."""

    key: str
    low: float
    high: float
    log: bool = False

    @property
    def param(self) -> str:
        return self.key.split("[", 1)[0]

    @property
    def indices(self) -> tuple[int, ...] | None:
        m = re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*\[([0-9, ]+)\]", self.key)
        return tuple(int(i) for i in m.group(1).split(",")) if m else None

    def bounds(self) -> tuple[float, float]:
        return (math.log10(self.low), math.log10(self.high)) if self.log else (self.low, self.high)

    def value(self, x: float) -> float:
        return float(10.0 ** x) if self.log else float(x)

    def coord(self, v: float) -> float:
        return math.log10(v) if self.log else v


def default_space(controller: str, profile: str) -> list[Var]:
    """The search space of the comparison paper's controllers around their hand-tuned parameters."""
    from firmware_profiles.specs import parse_spec

    name, _ = parse_spec(controller)
    if name == "pid":
        from flightsvc.api import load_profile_or_error, make_controller_or_error

        cfg = make_controller_or_error(controller, load_profile_or_error(profile)).config()
        gains = cfg.get("gains_paper_vehicle", cfg["gains"])  # explicit gains are in the paper vehicle's terms
        return [Var(k, gains[k] / 4.0, gains[k] * 4.0, log=True) for k in _PID_KEYS if gains.get(k, 0.0) > 0.0]
    if name in ("lqr", "lqi"):
        groups = dict(_LQ_GROUPS)
        if name == "lqi":
            groups["q_diag[12,13,14]"] = "integral"
        return [Var(k, 0.1, 10.0, log=True) for k in groups]
    raise CampaignError(f"tune: no default search space for controller {name!r}; give [tune.params]")


@dataclass(frozen=True)
class TuneSpec:
    method: str = "ga"
    metric: str = "rmse_3d_m"
    population: int = DEFAULT_POPULATION
    iterations: int = DEFAULT_ITERATIONS
    seed: int = 0
    trajectories: tuple[str, ...] = ()
    params: tuple[Var, ...] = ()
    options: Mapping[str, Any] = dataclasses.field(default_factory=dict)


def parse_tune(d: Mapping[str, Any]) -> TuneSpec:
    allowed = {"method", "metric", "population", "iterations", "seed", "trajectories", "params", "options"}
    bad = set(d) - allowed
    if bad:
        raise CampaignError(f"[tune] unknown key(s) {sorted(bad)}; expected {', '.join(sorted(allowed))}")
    params = []
    for k, v in dict(d.get("params", {})).items():
        if not isinstance(v, Mapping) or "low" not in v or "high" not in v:
            raise CampaignError(f"tune.params.{k}: expected {{ low = N, high = N[, log = true] }}")
        lo, hi = float(v["low"]), float(v["high"])
        if not lo < hi or (v.get("log") and lo <= 0):
            raise CampaignError(f"tune.params.{k}: need low < high (and low > 0 with log), got {lo}, {hi}")
        params.append(Var(str(k), lo, hi, bool(v.get("log", False))))
    trajs = d.get("trajectories", [])
    if not isinstance(trajs, list) or not all(isinstance(t, str) for t in trajs):
        raise CampaignError(f"tune.trajectories: expected a list of trajectory specs, got {trajs!r}")
    return TuneSpec(method=str(d.get("method", "ga")), metric=str(d.get("metric", "rmse_3d_m")),
                    population=int(d.get("population", DEFAULT_POPULATION)),
                    iterations=int(d.get("iterations", DEFAULT_ITERATIONS)), seed=int(d.get("seed", 0)),
                    trajectories=tuple(trajs), params=tuple(params), options=dict(d.get("options", {})))


@dataclass(frozen=True)
class TuneResult:
    spec: str
    """The best controller as a spec string ``fly --controller`` takes."""
    f: float
    x: tuple[float, ...]
    metric: str
    method: str
    evaluations: int
    flights: int
    history_best_f: tuple[float, ...]
    x0_f: float
    """Cost of the starting (hand-tuned) parameters (the first individual of the first generation)."""


def candidate_spec(controller: str, profile: str, space: list[Var], x: np.ndarray, base: Mapping[str, Any]) -> str:
    """The controller spec for search point ``x``."""
    params: dict[str, Any] = {}
    for var, xi in zip(space, x, strict=True):
        v = var.value(float(xi))
        idx = var.indices
        if idx is None:
            params[var.param] = round(v, 12)
        else:
            arr = list(params.get(var.param, base[var.param]))
            for i in idx:
                arr[i] = round(float(base[var.param][i]) * v, 12)
            params[var.param] = tuple(arr)
    return with_params(controller, params)


def _base_config(controller: str, profile: str, space: list[Var]) -> dict[str, Any]:
    if not any(v.indices is not None for v in space):
        return {}
    from flightsvc.api import load_profile_or_error, make_controller_or_error

    cfg = make_controller_or_error(controller, load_profile_or_error(profile)).config()
    out = {}
    for v in space:
        if v.indices is not None:
            # an explicit tuple is read in the paper vehicle's terms when the controller rescales (lqr r_diag)
            base = cfg.get(f"{v.param}_paper_vehicle", cfg.get(v.param))
            if not isinstance(base, (list, tuple)) or max(v.indices) >= len(base):
                raise CampaignError(f"tune.params.{v.key}: the controller's {v.param} has no such elements")
            out[v.param] = [float(b) for b in base]
    return out


def tune(campaign: Campaign, spec: TuneSpec, out: str | Path, *, engine: str = "local", workers: int | None = None,
         address: str | None = None, progress: TextIO | None = sys.stderr) -> TuneResult:
    """Minimize ``spec.metric`` (see the module doc); every flight is recorded in ``out`` like a campaign's
    (rerunning with the same seed reuses the flights already flown)."""
    from flightsvc.campaign.engines import make_engine
    from flightsvc.campaign.runner import run_campaign
    from flightsvc.campaign.store import load_results
    from flightsvc.optimize import minimize

    fly = campaign.fly
    space = list(spec.params) or default_space(fly.controller, fly.profile)
    base = _base_config(fly.controller, fly.profile, space)
    lower, upper = zip(*(v.bounds() for v in space), strict=True)
    # x0: the hand-tuned parameters (factor 1 on tuple elements, the current value of a scalar)
    x0 = np.array([v.coord(1.0) if v.indices is not None else _scalar_default(fly, v) for v in space])
    x0 = np.clip(x0, lower, upper)
    trajectories = spec.trajectories or (fly.trajectory,)
    options = dict(PAPER_GA_OPTIONS) if spec.method == "ga" else {}
    options.update(spec.options)
    eng = make_engine(engine, workers=workers, address=address)
    flights = 0
    first_f: list[float] = []

    def f_batch(X: np.ndarray) -> np.ndarray:
        nonlocal flights
        specs = [candidate_spec(fly.controller, fly.profile, space, x, base) for x in X]
        rows: list[dict[str, Any]] = []
        owner: list[int] = []
        for k, s in enumerate(specs):
            for t in trajectories:
                c = dataclasses.replace(campaign, fly=dataclasses.replace(fly, controller=s, trajectory=t),
                                        metrics=tuple(dict.fromkeys((spec.metric, *campaign.metrics))), groups=())
                for r in expand(c):
                    rows.append(r)
                    owner.append(k)
        run_campaign(campaign, out, engine=eng, rows=rows, progress=progress)
        flights += len(rows)
        res = {r["run_id"]: r for r in load_results(out)}
        cost = np.zeros(len(specs))
        count = np.zeros(len(specs))
        for r, k in zip(rows, owner, strict=True):
            got = res.get(r["run_id"], {})
            v = got.get(spec.metric)
            ok = got.get("status") == "ok" and isinstance(v, (int, float)) and math.isfinite(v)
            cost[k] += float(v) if ok else PENALTY
            count[k] += 1
        f = cost / np.maximum(count, 1)
        if not first_f:
            first_f.append(float(f[0]))
        return f

    try:
        res = minimize(spec.method, f_batch, np.array(lower), np.array(upper), population=spec.population,
                       iterations=spec.iterations, seed=spec.seed, x0=x0, **options)
    except ValueError as e:
        raise CampaignError(f"tune: {e}") from None
    finally:
        eng.close()
    best = candidate_spec(fly.controller, fly.profile, space, res.x, base)
    return TuneResult(spec=best, f=float(res.f), x=tuple(float(v) for v in res.x), metric=spec.metric,
                      method=res.method, evaluations=int(res.evaluations), flights=flights,
                      history_best_f=tuple(float(v) for v in res.history_best_f),
                      x0_f=first_f[0] if first_f else float("nan"))


def _scalar_default(fly: Fly, v: Var) -> float:
    """The controller's current value of a scalar parameter, in search coordinates (x0)."""
    from flightsvc.api import load_profile_or_error, make_controller_or_error

    cfg = make_controller_or_error(fly.controller, load_profile_or_error(fly.profile)).config()
    gains = cfg.get("gains_paper_vehicle", cfg.get("gains", {}))
    val = cfg.get(v.param, gains.get(v.param) if isinstance(gains, dict) else None)
    if not isinstance(val, (int, float)) or (v.log and val <= 0):
        return float(np.mean(v.bounds()))
    return v.coord(float(val))


def tune_file(path: str | Path, *, out: str | Path | None = None, engine: str = "local", workers: int | None = None,
              address: str | None = None, method: str | None = None, population: int | None = None,
              iterations: int | None = None, metric: str | None = None, seed: int | None = None) -> TuneResult:
    import tomllib

    from flightsvc.campaign.spec import from_dict

    try:
        d = tomllib.loads(Path(path).read_text())
    except OSError as e:
        raise CampaignError(f"cannot read campaign {path}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise CampaignError(f"{path}: not valid TOML: {e}") from None
    t = parse_tune(d.pop("tune", {}))
    c = from_dict(d, str(path))
    over = {k: v for k, v in {"method": method, "population": population, "iterations": iterations,
                              "metric": metric, "seed": seed}.items() if v is not None}
    t = dataclasses.replace(t, **over)
    out = Path(out) if out else Path(tempfile.mkdtemp(prefix="tune_"))
    res = tune(c, t, out, engine=engine, workers=workers, address=address)
    (out / "tune.json").write_text(json.dumps(dataclasses.asdict(res), indent=2) + "\n")
    return res
