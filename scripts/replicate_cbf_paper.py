#!/usr/bin/env python3
"""Replicate the SMC-backstepping + CBF-QP paper's simulation (seed smc-backstepping-cbf-qp.txt) on simplant.

The paper's scenario, as it lists it: m = 1 kg, J = diag(0.02, 0.08, 0.07) (profile ``quad_1kg``); the
disturbances d_p, d_eta (``cbf`` disturbance); p_d = [2 cos t + 1, 2 sin t + 1, 0.2 t + 0.1], psi_d =
sin(cos 0.5 t) (``cbf_helix``, the curve at its own origin, no ramp); the obstacle at [2, 3, 4] with
r0 = 0.5; the initial state p0 = [3, 1, 0], v0 = 0, eta0 = [-0.5, 0.6, 0.7], omega0 = [1, 1, 0] (simplant
holds the vehicle there until OFFBOARD); Table 1's gains (``smc_backstepping``, ``cbf:margin_m=0,ecbf=false,realized=false``: the filter as written).  The
paper's z-up world is read as the trajectories read it (ENU) and its origin placed at ``ORIGIN_NED_M``
(2 m above simplant's ground: the paper's p0 has z = 0).  The paper feeds back the exact state, so simplant
runs ``--no-sensors``.  The same run without the filter shows what the filter prevents.

    python scripts/replicate_cbf_paper.py [--duration 25] [--out DIR]

Writes cbf_paper_distance.png (distance to the obstacle centre, >= r0), cbf_paper_errors.png (tracking
errors), cbf_paper_inputs.png (thrust and torques), the two logs, and prints ``name: value`` lines.
docs/replication_cbf_paper.md discusses them.
"""

# test-args: --duration 2 --out /tmp/replicate_cbf_paper_test
from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import Any

import numpy as np

PROFILE = "quad_1kg"
ORIGIN_NED_M = (0.0, 0.0, -2.0)
P_C_PAPER_M = (2.0, 3.0, 4.0)
R0_M = 0.5
P0, V0, ETA0, OMEGA0 = (3.0, 1.0, 0.0), (0.0, 0.0, 0.0), (-0.5, 0.6, 0.7), (1.0, 1.0, 0.0)
FILTER = "cbf:margin_m=0,ecbf=false,realized=false"


def scene() -> dict[str, Any]:
    """The paper's scenario in NED: trajectory spec, obstacle spec, initial state, disturbance."""
    from firmware_profiles.frames import R_enu2ned
    from firmware_profiles.scenario import InitialState

    o = np.asarray(ORIGIN_NED_M)
    c = o + R_enu2ned @ np.asarray(P_C_PAPER_M)
    init = InitialState.from_paper(P0, ORIGIN_NED_M, V0, ETA0, OMEGA0)
    return {"trajectory": "cbf_helix:origin_ned_m=" + "/".join(f"{x:g}" for x in o) + ",ramp_s=0",
            "obstacle": f"sphere:north_m={c[0]:g},east_m={c[1]:g},down_m={c[2]:g},radius_m={R0_M:g}",
            "centre_ned_m": c, "initial_state": init, "disturbance": "cbf:frame=enu"}


async def fly(log: Path, safety: str | None, duration_s: float) -> Any:
    from flightsvc.api import FlightService

    s = scene()
    async with FlightService.simulate(profile=PROFILE, log=log, link="memory", world=[s["obstacle"]],
                                      disturbance=s["disturbance"], initial_state=s["initial_state"],
                                      simplant_args=("--no-sensors",)) as svc:
        return await svc.follow(s["trajectory"], controller="smc_backstepping", safety=safety,
                                duration_s=duration_s)


def series(log: Path) -> dict[str, np.ndarray]:
    """Trajectory-segment time (s), true position, reference, distance to the centre, and the inputs."""
    from flightsvc.analysis import load
    from flightsvc.analysis.metrics import interp_onto

    fl = load(log, all_topics=True)
    t0, t1 = fl.segment("trajectory")
    tr = fl.truth.window(t0, t1)
    ref = fl.reference.window(t0, t1)
    ctl = fl.controller.window(t0, t1)
    pos = tr["pos_ned_m"]
    ref_pos = interp_onto(ref.t_us, ref["pos_ned_m"], tr.t_us)
    c = scene()["centre_ned_m"]
    out = {"t_s": (tr.t_us - t0) * 1e-6, "pos_ned_m": pos, "err_ned_m": pos - ref_pos,
           "dist_m": np.linalg.norm(pos - c, axis=1), "ctl_t_s": (ctl.t_us - t0) * 1e-6}
    if "u_n" in ctl:
        out["u_n"] = np.asarray(ctl["u_n"], dtype=float)
        out["tau_flu_nm"] = np.asarray([x for x in ctl["tau_flu_nm"]], dtype=float)
    return out


def plots(out: Path, on: dict[str, np.ndarray], off: dict[str, np.ndarray]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(on["t_s"], on["dist_m"], label="with cbf")
    ax.plot(off["t_s"], off["dist_m"], "--", label="without filter")
    ax.axhline(R0_M, color="k", lw=0.8, label="r0 = 0.5 m")
    ax.set(xlabel="t [s]", ylabel="|p - p_c| [m]", title="distance to the obstacle centre")
    ax.legend()
    files.append(out / "cbf_paper_distance.png")
    fig.savefig(files[-1], dpi=110, bbox_inches="tight")
    fig, axs = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    # the paper's axes (ENU: x east, y north, z up) from the NED error
    e = on["err_ned_m"]
    for a, (k, lab) in zip(axs, ((1, "x (east)"), (0, "y (north)"), (2, "z (up)")), strict=True):
        a.plot(on["t_s"], -e[:, 2] if k == 2 else e[:, k])
        a.set_ylabel(f"z_p {lab} [m]")
    axs[0].set_title("tracking errors with the filter (paper axes)")
    axs[-1].set_xlabel("t [s]")
    files.append(out / "cbf_paper_errors.png")
    fig.savefig(files[-1], dpi=110, bbox_inches="tight")
    if "u_n" in on:
        fig, axs = plt.subplots(4, 1, figsize=(8, 7), sharex=True)
        axs[0].plot(on["ctl_t_s"], on["u_n"])
        axs[0].set_ylabel("u [N]")
        for i in range(3):
            axs[i + 1].plot(on["ctl_t_s"], on["tau_flu_nm"][:, i])
            axs[i + 1].set_ylabel(f"tau_{i + 1} [N m]")
        axs[0].set_title("control inputs with the filter")
        axs[-1].set_xlabel("t [s]")
        files.append(out / "cbf_paper_inputs.png")
        fig.savefig(files[-1], dpi=110, bbox_inches="tight")
    plt.close("all")
    return files


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=35.0, help="seconds of the paper's run (default 35: the obstacle is passed at ~22 s)")
    ap.add_argument("--out", default=".", help="output directory (default: current)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from flightsvc.analysis import analyze

    logs = {"cbf": out / "cbf_paper_filter.mcap", "none": out / "cbf_paper_nofilter.mcap"}
    res_on = asyncio.run(fly(logs["cbf"], FILTER, args.duration))
    res_off = asyncio.run(fly(logs["none"], None, args.duration))
    on, off = series(logs["cbf"]), series(logs["none"])
    m_on, m_off = analyze(logs["cbf"]), analyze(logs["none"])
    files = plots(out, on, off)
    t = on["t_s"]
    # tracking after the obstacle: the last 3 s, once the vehicle is past it (the paper: "converge")
    pass_t = float(t[int(np.argmin(on["dist_m"]))])
    late = t >= min(max(pass_t + 2.0, t[-1] - 3.0), t[-1])  # (a short run: its last sample)
    err = np.linalg.norm(on["err_ned_m"], axis=1)
    early = (t >= 3.0) & (t < min(8.0, pass_t))
    lines = {
        "r0_m": R0_M,
        "filter_min_distance_to_centre_m": float(on["dist_m"].min()),
        "filter_min_clearance_m": m_on.get("min_clearance_m"),
        "filter_collisions": m_on.get("collisions"),
        "filter_result": res_on.reason,
        "filter_closest_approach_t_s": pass_t,
        "filter_error_before_obstacle_mean_m": float(err[early].mean()) if early.any() else float("nan"),
        "filter_error_after_obstacle_mean_m": float(err[late].mean()),
        "filter_error_after_obstacle_max_m": float(err[late].max()),
        "filter_max_error_m": float(err.max()),
        "filter_acted_share": None,
        "nofilter_min_distance_to_centre_m": float(off["dist_m"].min()),
        "nofilter_collisions": m_off.get("collisions"),
        "nofilter_result": res_off.reason,
    }
    try:
        from flightsvc.analysis import load

        ctl = load(logs["cbf"], all_topics=True).controller
        acted = [bool(s.get("acted")) for s in ctl["safety"]] if "safety" in ctl else []
        lines["filter_acted_share"] = float(np.mean(acted)) if acted else None
    except Exception:  # the share is a detail; the run is what counts
        pass
    for k, v in lines.items():
        print(f"{k}: {v:.4f}" if isinstance(v, float) else f"{k}: {v}")
    for f in files:
        print(f"written: {f}")
    ok = lines["filter_min_distance_to_centre_m"] >= R0_M and not m_on.get("collisions")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
