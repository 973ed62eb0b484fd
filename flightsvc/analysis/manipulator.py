"""Aerial-manipulator metrics (issue 15) of a flight with the service's arm link (``/arm``, flightsvc.arm):

* ``base_err_mean_m``, ``base_err_max_m``: |p - p_d| of the base, the true position (``/truth``, else the
  logged position) against the planned base path (``/arm`` ``p_base_d_ned_m``: the planner's p_d in E-P
  mode, the base trajectory in P-P mode);
* ``ee_err_mean_m``, ``ee_err_max_m``: |p_E - p_E,d| of the end-effector, the true end-effector
  (``/arm_truth`` ``p_ee_ned_m``, simplant's truth channel; else the service's estimate ``/arm``
  ``p_ee_ned_m``) against the desired end-effector path (``/arm`` ``p_ee_d_ned_m``).

``ee_source`` says which end-effector position was used.  Empty for flights without ``/arm``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

MANIPULATOR_KEYS = ("base_err_mean_m", "base_err_max_m", "ee_err_mean_m", "ee_err_max_m")


def _at(t_us: np.ndarray, src_t_us: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t_us, src_t_us, values[:, i]) for i in range(values.shape[1])])


def _inside(t_us: np.ndarray, src_t_us: np.ndarray) -> np.ndarray:
    return (t_us >= src_t_us[0]) & (t_us <= src_t_us[-1])


def manipulator_errors(log: Any, t0_us: int, t1_us: int) -> dict[str, Any] | None:
    """The time series behind :func:`manipulator_metrics`: t_us, base_err_m, ee_err_m, ee_source."""
    arm = log.topics.get("/arm")
    if arm is None or len(arm) == 0:
        return None
    a = arm.window(t0_us, t1_us)
    if len(a) < 2:
        return None
    t = np.asarray(a.t_us, dtype=np.int64)
    pos = log.truth if log.truth is not None and "pos_ned_m" in log.truth else log.position
    keep = _inside(t, pos.t_us)
    truth = log.topics.get("/arm_truth")
    ee_source = "truth" if truth is not None and len(truth) > 1 and "p_ee_ned_m" in truth else "estimate"
    if ee_source == "truth":
        keep &= _inside(t, truth.t_us)
    t = t[keep]
    p = _at(t, pos.t_us, np.asarray(pos["pos_ned_m"], float))
    base_err = np.linalg.norm(p - np.asarray(a["p_base_d_ned_m"], float)[keep], axis=1)
    if ee_source == "truth":
        pe = _at(t, truth.t_us, np.asarray(truth["p_ee_ned_m"], float))
    else:
        pe = np.asarray(a["p_ee_ned_m"], float)[keep]
    ee_err = np.linalg.norm(pe - np.asarray(a["p_ee_d_ned_m"], float)[keep], axis=1)
    return {"t_us": t, "base_err_m": base_err, "ee_err_m": ee_err, "ee_source": ee_source, "p_base_ned_m": p,
            "p_ee_ned_m": pe, "p_base_d_ned_m": np.asarray(a["p_base_d_ned_m"], float)[keep],
            "p_ee_d_ned_m": np.asarray(a["p_ee_d_ned_m"], float)[keep]}


def manipulator_metrics(log: Any, t0_us: int, t1_us: int) -> dict[str, Any]:
    """The four keys (and ``ee_source``) over ``[t0_us, t1_us]``; {} without an arm link in the log."""
    e = manipulator_errors(log, t0_us, t1_us)
    if e is None or len(e["t_us"]) == 0:
        return {}
    return {"base_err_mean_m": float(np.mean(e["base_err_m"])), "base_err_max_m": float(np.max(e["base_err_m"])),
            "ee_err_mean_m": float(np.mean(e["ee_err_m"])), "ee_err_max_m": float(np.max(e["ee_err_m"])),
            "ee_source": e["ee_source"]}
