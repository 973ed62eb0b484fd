"""Campaigns (flightsvc.campaign): the description, the task function, the engines, resume, failures, report,
tune.  Flights are short lockstep hovers over the in-process memory link."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flightsvc.campaign import Campaign, CampaignError, Draw, Fly, Group, Vary, expand, from_dict, run_row
from flightsvc.campaign.engines import DaskEngine, LocalEngine
from flightsvc.campaign.runner import run_campaign
from flightsvc.campaign.store import load_results

# every flight starts hovering (initial_state: no takeoff), 1 s of trajectory: the cheapest real flight
HOVER = Fly(profile="crazyflie21", controller="lqi", trajectory="hover", duration_s=1.0,
            initial_state="pos_ned_m=0/0/-0.5")

TOML = """
[campaign]
name = "t"
runs = 4
seed = 7
metrics = ["rmse_3d_m", "max_err_m"]
[fly]
profile = "crazyflie21"
controller = "lqi"
trajectory = "hover"
duration_s = 2.0
[vary]
mass = { dist = "uniform", pct = 10 }
[vary.grid]
integral_limit = [2.0, 5.0]
[[group]]
name = "low"
inertia = { dist = "uniform", pct = 5 }
[[group]]
name = "high"
inertia = { dist = "normal", pct = 20 }
sensor_noise = { pos_m = 0.02 }
"""


def _campaign(runs: int = 2, **kw: Any) -> Campaign:
    return Campaign(name="c", runs=runs, seed=3, metrics=("rmse_3d_m", "max_err_m"), fly=HOVER, **kw)


def test_description_expands_into_reproducible_rows() -> None:
    import tomllib

    c = from_dict(tomllib.loads(TOML))
    rows = expand(c)
    assert len(rows) == 2 * 2 * 4  # groups x grid points x runs
    assert len({r["run_id"] for r in rows}) == len(rows)
    assert expand(c) == rows  # the same description -> the same rows, bit for bit
    low = [r for r in rows if r["group"] == "low"]
    assert all(0.9 <= r["mass_scale"] <= 1.1 for r in rows)
    assert all(0.95 <= r[f"inertia_scale_{a}"] <= 1.05 for r in low for a in "xyz")
    assert len({r["inertia_scale_x"] for r in low}) == len(low)  # drawn per run
    assert {r["controller"] for r in rows} == {"lqi:integral_limit=2.0", "lqi:integral_limit=5.0"}
    assert all(r["sensor_noise"] == "pos_m=0.02" for r in rows if r["group"] == "high")
    # more runs keep the rows already drawn (draws are keyed by seed, group, grid point, index)
    more = expand(dataclasses.replace(c, runs=6))
    assert [r for r in more if r["index"] < 4] == rows
    # seeds differ between runs
    assert len({r["seed"] for r in rows}) == len(rows)


@pytest.mark.parametrize("text, words", [
    ("[campaign]\nruns = 0", "campaign.runs"),
    ("[campaign]\nmetrics = ['rmse_4d']", "unknown metric"),
    ("[fly]\ncontroler = 'lqi'", "controler"),
    ("[vary]\nmass = { dist = 'cauchy', pct = 5 }", "vary.mass.dist"),
    ("[vary]\ninertia = { pct = 150 }", "vary.inertia.pct"),
    ("[vary]\nsensor_noise = { pos = 0.01 }", "sensor_noise.pos"),
    ("[vary.grid]\nkp = []", "vary.grid.kp"),
    ("[[group]]\nmass = { pct = 5 }", "needs a name"),
    ("[campagne]\nruns = 1", "unknown table"),
])
def test_bad_descriptions_give_one_line_errors(text: str, words: str) -> None:
    import tomllib

    with pytest.raises(CampaignError) as e:
        from_dict(tomllib.loads(text))
    assert words in str(e.value) and "\n" not in str(e.value)


def test_plant_truth_scaled_nominal_kept() -> None:
    """--uncertainty scales the true plant's mass/inertia; the service's profile stays nominal;
    --sensor-noise replaces the sigmas.  Bad specs are one-line ServeErrors."""
    from firmware_profiles import load_profile
    from simplant.physics import rigid_body as rb
    from simplant.server import ServeConfig, ServeError, build
    from simplant.server.memory import MemoryEndpoint

    cfg = ServeConfig(profile="crazyflie21", clock="lockstep", uncertainty="mass=1.2,inertia=0.9/1.1/1.0",
                      sensor_noise="pos_m=0.05,att_rad=0.001")
    server, _ = build(cfg, endpoint=MemoryEndpoint(lambda b: None))
    nominal = load_profile("crazyflie21")
    pp = server.core._pp
    assert pp[rb.P_MASS] == pytest.approx(1.2 * nominal.vehicle.mass_kg)
    j = pp[rb.P_J: rb.P_J + 9].reshape(3, 3)
    assert np.diag(j) == pytest.approx(np.diag(nominal.vehicle.inertia) * [0.9, 1.1, 1.0])
    assert server.core._sig_pos == 0.05 and server.core._sig_att == 0.001
    assert server.core._sig_vel == nominal.sensors.vel_noise_m_s
    for bad in (ServeConfig(clock="lockstep", uncertainty="mass=-1"), ServeConfig(clock="lockstep", sensor_noise="x=1")):
        with pytest.raises(ServeError) as e:
            build(bad, endpoint=MemoryEndpoint(lambda b: None))
        assert "\n" not in str(e.value)


def test_run_is_reproducible_from_its_row(tmp_path: Path) -> None:
    """Same row -> bit-identical metrics (lockstep, seeded), whether logged in memory or to an MCAP file
    (the per-run log option: analysis of the file gives the same numbers); another seed -> other noise,
    other numbers.  The hover error is the 1 cm-class of the Crazyflie's telemetry noise (measured 0.01-0.03 m)."""
    rows = expand(_campaign(runs=2, vary=Vary(mass=Draw("uniform", 10))))
    a, b, c = run_row(rows[0]), run_row(dict(rows[0]), str(tmp_path)), run_row(rows[1])
    assert (tmp_path / f"{rows[0]['run_id']}.mcap").stat().st_size > 10000
    assert a["status"] == b["status"] == c["status"] == "ok"
    for k in ("rmse_3d_m", "max_err_m"):
        assert a[k] == b[k]  # bit-identical
    assert a["rmse_3d_m"] != c["rmse_3d_m"]
    assert 0.001 < a["rmse_3d_m"] < 0.06 and a["max_err_m"] < 0.15


def test_failing_and_diverging_runs_are_recorded_with_reason() -> None:
    c = _campaign(runs=1)
    bad = dict(expand(dataclasses.replace(c, fly=dataclasses.replace(HOVER, controller="nosuch")))[0])
    r = run_row(bad)
    assert r["status"] == "error" and "nosuch" in r["reason"] and math.isnan(r["rmse_3d_m"])
    tight = dict(expand(dataclasses.replace(c, diverged_m=1e-4))[0])
    r = run_row(tight)
    assert r["status"] == "diverged" and "max_err_m" in r["reason"] and r["rmse_3d_m"] > 0


class _KillOnFirstResult(LocalEngine):
    """Kills one busy worker process (SIGKILL) when the first run has finished: the others are mid-run."""

    killed: list[int]

    def run(self, rows, on_result):  # type: ignore[no-untyped-def]
        def hook(row, result, attempts):  # type: ignore[no-untyped-def]
            on_result(row, result, attempts)
            if not self.killed and self._pool is not None:
                pid = next(iter(self._pool._processes))  # type: ignore[attr-defined]
                os.kill(pid, signal.SIGKILL)
                self.killed.append(pid)

        super().run(rows, hook)


def test_local_engine_survives_a_killed_worker_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from flightsvc.cli import main

    c = _campaign(runs=2, groups=(Group("a", Vary()), Group("b", Vary(mass=Draw("normal", 5)))))
    eng = _KillOnFirstResult(workers=2)
    eng.killed = []
    try:
        res = run_campaign(c, tmp_path, engine=eng, progress=None)
        assert eng.killed
        rows = load_results(tmp_path)
        assert res["flown"] == 4 and len(rows) == 4 == len({r["run_id"] for r in rows})
        assert all(r["status"] == "ok" for r in rows), [r["reason"] for r in rows]
        retried = [r for r in rows if r["attempts"] > 1]
        assert retried and all(not r["worker"].endswith(f":{eng.killed[0]}") for r in retried)
        # a rerun flies nothing; a grown campaign flies only the new runs and keeps the old ones
        assert run_campaign(c, tmp_path, engine=eng, progress=None)["flown"] == 0
        res2 = run_campaign(dataclasses.replace(c, runs=3), tmp_path, engine=eng, progress=None)
    finally:
        eng.close()
    assert res2["flown"] == 2 and res2["skipped"] == 4
    assert len(load_results(tmp_path)) == 6
    # the report: one line per group and metric, figures from the rows; PNGs written
    capsys.readouterr()
    assert main(["campaign", "report", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    a = [r["rmse_3d_m"] for r in load_results(tmp_path) if r["group"] == "a"]
    line = next(ln for ln in out.splitlines() if ln.startswith("| a | rmse_3d_m |"))
    assert line.split("|")[3].strip() == "3" and float(line.split("|")[5]) == pytest.approx(np.mean(a), rel=1e-3)
    assert (tmp_path / "report" / "box_rmse_3d_m.png").stat().st_size > 1000
    assert (tmp_path / "report" / "hist_max_err_m.png").exists()


def test_tune_improves_on_the_start_and_prints_a_flyable_spec(tmp_path: Path) -> None:
    from flightsvc.api import load_profile_or_error, make_controller_or_error
    from flightsvc.campaign.tune import TuneSpec, Var, tune

    c = Campaign(name="tune", runs=1, metrics=("rmse_3d_m",),
                 fly=Fly(profile="quad_1p25kg", controller="lqi", trajectory="line:time_s=2", duration_s=2.0,
                         initial_state="pos_ned_m=0/0/-1"))
    spec = TuneSpec(method="ga", population=3, iterations=1, seed=1,
                    params=(Var("q_diag[0,2,4]", 0.3, 3.0, log=True),))
    res = tune(c, spec, tmp_path, workers=2, progress=None)
    assert res.f <= res.x0_f  # elitist GA: never worse than the hand-tuned start it was seeded with
    assert res.flights == res.evaluations and 0.0 < res.f < 0.2
    ctrl = make_controller_or_error(res.spec, load_profile_or_error("quad_1p25kg"))
    q = ctrl.config()["q_diag"]
    base = make_controller_or_error("lqi", load_profile_or_error("quad_1p25kg")).config()["q_diag"]
    factor = q[0] / base[0]
    assert q[2] / base[2] == pytest.approx(factor) and 0.3 <= factor <= 3.0 and q[1] == base[1]


def test_dask_cluster_runs_the_same_task_and_retries_a_killed_worker(tmp_path: Path) -> None:
    """(Last in this file: a Dask client leaves threads in this process, and the local engine only forks a
    single-threaded driver.)  A real LocalCluster (2 worker processes); one worker is killed mid-run: its run is rescheduled on
    another worker and recorded once, with the same result the row gives in this process."""
    distributed = pytest.importorskip("distributed")
    c = _campaign(runs=3)
    killed: dict[str, Any] = {}
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as lc:
        class Killer(DaskEngine):
            def run(self, rows, on_result):  # type: ignore[no-untyped-def]
                def hook(row, result, attempts):  # type: ignore[no-untyped-def]
                    on_result(row, result, attempts)
                    if not killed:
                        client = self.client
                        pids = client.run(os.getpid)
                        busy = {w: ks for w, ks in client.processing().items() if ks}
                        w = next(iter(busy))
                        killed.update(pid=pids[w], keys=set(busy[w]))
                        os.kill(pids[w], signal.SIGKILL)
                super().run(rows, hook)

        eng = Killer(address=lc.scheduler_address)
        try:
            res = run_campaign(c, tmp_path, engine=eng, progress=None)
        finally:
            eng.close()
    rows = {r["run_id"]: r for r in load_results(tmp_path)}
    assert killed and res["flown"] == 3 and len(rows) == 3
    assert all(r["status"] == "ok" for r in rows.values()), [r["reason"] for r in rows.values()]
    moved = [r for r in rows.values() if f"run-{r['run_id']}-{os.getpid()}" in killed["keys"]]
    assert moved and all(not r["worker"].endswith(f":{killed['pid']}") for r in moved)
    again = run_row(next(r for r in expand(c) if r["run_id"] == moved[0]["run_id"]))
    assert again["rmse_3d_m"] == moved[0]["rmse_3d_m"]  # bit-identical on another process
