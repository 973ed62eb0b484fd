"""The service's arm link (flightsvc.arm) with the cooperative planner over the memory link: the planner's
joint targets reach the arm (ARM_CMD), the end-effector holds its start point while the base hovers (P-P),
and `analyze` reports the manipulator keys from the true positions; refused on a vehicle without an arm."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from flightsvc.analysis import analyze, load
from flightsvc.api import fly_once
from flightsvc.errors import ConfigError


@pytest.mark.sitl
def test_pp_hold_end_effector_over_the_memory_link(tmp_path: Path) -> None:
    log = tmp_path / "pp.mcap"
    res = asyncio.run(fly_once(profile="manipulator_base", controller="eso_so3", trajectory="hover:time_s=3",
                               log=log, link="memory", initial_state="pos_ned_m=0/0/-1", land=False, planner="pp"))
    assert res.completed, res
    fl = load(str(log), all_topics=True)
    arm = fl.topics["/arm"]
    assert len(arm) >= 250  # one record per 10 ms control step
    # the end-effector target is its start point (NED, hanging ~0.3 m below the base at 1 m)
    pe_d = arm["p_ee_d_ned_m"]
    assert np.allclose(pe_d, pe_d[0]) and -0.8 < pe_d[0][2] < -0.6, pe_d[0]
    # the joint targets reach the servos: the measured joints follow q_d (one step later; the servos'
    # 60 rad/s loop and 5.76 rad/s speed limit leave a lag when the CLIK moves q_d fast)
    q, q_d = arm["q_rad"], arm["q_d_rad"]
    lag = np.abs(q[20:] - q_d[19:-1])
    assert lag.mean() < 0.05 and lag.max() < 0.25, (lag.mean(), lag.max())
    m = analyze(str(log))
    for k in ("base_err_mean_m", "base_err_max_m", "ee_err_mean_m", "ee_err_max_m"):
        assert k in m and m[k] is not None and np.isfinite(m[k]), (k, m.get(k))
    assert m["ee_source"] == "truth"
    assert m["ee_err_mean_m"] < 0.05 and m["base_err_mean_m"] < 0.05, m


def test_end_effector_planning_refused_without_an_arm(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no Delta arm"):
        asyncio.run(fly_once(profile="quad_1kg", controller="lqi", trajectory="hover:time_s=1", link="memory",
                             log=tmp_path / "x.mcap", initial_state="pos_ned_m=0/0/-1", planner="pp", land=False))
