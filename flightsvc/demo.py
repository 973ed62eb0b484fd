"""``flightsvc demo``: the rose petal on quad_1p25kg with LQI and with the PX4 baseline (lockstep simplant).

Writes ``demo_lqi.mcap``, ``demo_px4.mcap``, ``demo_paths.png`` (3D paths against the reference) and
``demo_table.md`` (the analyze metrics side by side) into the output directory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

PROFILE = "quad_1p25kg"
TRAJECTORY = "rose"
CONTROLLERS = ("lqi", "px4")
TABLE_KEYS = ("rmse_x_m", "rmse_y_m", "rmse_z_m", "rmse_3d_m", "mean_err_m", "max_err_m", "curvature_peaks",
              "step_p50_us", "step_p99_us", "completed")


async def run_demo(out: Path, duration_s: float | None = None, seed: int = 0) -> list[Path]:
    from flightsvc.analysis import analyze, load
    from flightsvc.api import fly_once

    files: list[Path] = []
    metrics: dict[str, dict[str, Any]] = {}
    logs: dict[str, Path] = {}
    for ctrl in CONTROLLERS:
        log = out / f"demo_{ctrl}.mcap"
        result = await fly_once(profile=PROFILE, controller=ctrl, trajectory=TRAJECTORY, log=log,
                                duration_s=duration_s, seed=seed, clock="lockstep", altitude_m=1.5)
        metrics[ctrl] = {**analyze(log), "result": result.reason}
        logs[ctrl] = log
        files.append(log)
    png = out / "demo_paths.png"
    _plot(png, {c: load(str(p)) for c, p in logs.items()})
    files.append(png)
    md = out / "demo_table.md"
    md.write_text(_table(metrics))
    files.append(md)
    return files


def _segment(fl: Any) -> tuple[np.ndarray, np.ndarray]:
    t0, t1 = fl.segment("trajectory")
    pos = fl.position.window(t0, t1)["pos_ned_m"]
    ref = fl.reference.window(t0, t1)["pos_ned_m"]
    return pos, ref


def _plot(path: Path, flights: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from firmware_profiles.frames import ned_rows_to_enu

    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    ref_drawn = False
    for name, fl in flights.items():
        pos, ref = _segment(fl)
        if not ref_drawn:  # plotted in ENU: x = east, y = north, z = up
            r_enu = ned_rows_to_enu(ref)
            ax.plot(r_enu[:, 0], r_enu[:, 1], r_enu[:, 2], "k--", lw=1.2, label="reference")
            ref_drawn = True
        p_enu = ned_rows_to_enu(pos)
        ax.plot(p_enu[:, 0], p_enu[:, 1], p_enu[:, 2], lw=1.0, label=name)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("up [m]")
    ax.set_title(f"{TRAJECTORY} on {PROFILE}: flown paths vs reference")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4f}" if abs(v) < 100 else f"{v:.1f}"
    return "-" if v is None else str(v)


def _table(metrics: dict[str, dict[str, Any]]) -> str:
    names = list(metrics)
    lines = [f"# {TRAJECTORY} on {PROFILE} (simplant, lockstep)", "",
             "| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k in (*TABLE_KEYS, "result"):
        lines.append(f"| {k} | " + " | ".join(_fmt(metrics[n].get(k)) for n in names) + " |")
    return "\n".join(lines) + "\n"
