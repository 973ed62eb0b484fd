#!/usr/bin/env python3
"""Replicate the Crazyflie SGC-MPC paper: ``nmpc`` on crazyflie21 over the onboard 500 Hz PID, helix and
lemniscate, in REALTIME at 100 Hz (a simplant process over UDP), with motion-capture-level pose noise.

* Vehicle: crazyflie21 with its pose noise set to motion-capture level, 1 mm position and 0.5 deg attitude
  (``--pos-noise-m``, ``--att-noise-deg``; the profile's own 1 cm / 1 deg is the ESO paper's Monte Carlo
  figure, not a mocap's), written as a derived profile TOML in ``--out``.
* Estimator: ``kalman:velocity=finite_difference`` -- the paper's velocity (finite differences of the mocap
  positions, the Kalman filter as the fallback for anomalous readings).
* Trajectories: ``helix`` (r 0.5 m, 8 s per turn, climbing 5 cm/s, 2 turns) and ``lemniscate`` (Gerono,
  a 0.5 m, 10 s period, 2 laps) -- the paper prints no sizes (its figures show a Crazyflie-sized helix and
  figure eight about 1 m across), so the trajectories' Crazyflie defaults are used.
* Output per trajectory: RMSE x/y/z (cm; x = north, y = west, z = up as in the paper's z-up world, so the
  magnitudes compare directly) from simplant's exact state (/truth), the largest error per axis and the
  reference's curvature where it happens (relative to the trajectory's 90th percentile of curvature), the
  paper's figures beside them, ``missed_deadlines`` of the realtime loop, and the step time.

    python scripts/replicate_crazyflie_mpc.py [--out DIR] [--duration S] [--clock realtime|lockstep]
                                              [--trajectories helix,lemniscate]

Prints ``name: value`` lines (the headline, the worst ratio ours / paper over every axis, last) and writes
``results.json`` into ``--out``.  docs/replication_crazyflie_mpc.md has a full run and the differences.
"""

# test-args: --duration 2 --clock lockstep --trajectories helix
from __future__ import annotations

import argparse
import asyncio
import json
import math
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from firmware_profiles.frames import ned_rows_to_nwu
from flightsvc.analysis import analyze, load
from flightsvc.analysis.metrics import tracking_errors
from flightsvc.api import FlightService

PAPER_RMSE_CM = {"helix": (1.9, 3.8, 1.9), "lemniscate": (2.2, 1.8, 1.7)}
"""The paper's position RMSE x / y / z (cm)."""
PAPER_PEAK_CM = {"lemniscate": ("x", 6.0), "helix": ("y", 13.0)}
"""The paper's error peaks in the high-curvature segments ("~6 cm in x" for the former, the lemniscate;
"13 cm in y" for the latter, the helix)."""
TRAJECTORIES = {"helix": "helix", "lemniscate": "lemniscate"}
CONTROLLER = "nmpc"
ESTIMATOR = "kalman:velocity=finite_difference"


def mocap_profile(out: Path, pos_noise_m: float, att_noise_rad: float) -> Path:
    """crazyflie21's TOML with the pose noise replaced (the file is the profile's, two values changed)."""
    import firmware_profiles

    src = Path(firmware_profiles.__file__).parent / "data" / "crazyflie21.toml"
    text = src.read_text()
    for key, val in (("pos_noise_m", pos_noise_m), ("att_noise_rad", att_noise_rad)):
        text, n = re.subn(rf"^{key} = \{{ value = [^,]+,", f"{key} = {{ value = {val!r},", text, flags=re.M)
        if n != 1:
            raise SystemExit(f"could not set {key} in {src}")
    dst = out / "crazyflie21_mocap.toml"
    dst.write_text(text)
    return dst


def curvature(vel: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """|v x a| / |v|^3 of the reference (1/m; 0 where it hardly moves)."""
    sp = np.linalg.norm(vel, axis=1)
    k = np.linalg.norm(np.cross(vel, acc), axis=1) / np.maximum(sp, 1e-3) ** 3
    return np.where(sp > 0.05, k, 0.0)


async def fly(profile: Path, name: str, duration_s: float | None, log: Path, clock: str) -> dict[str, Any]:
    t0 = time.monotonic()
    async with FlightService.simulate(profile=str(profile), clock=clock, seed=1, log=log) as svc:
        await svc.takeoff(1.0)
        result = await svc.follow(TRAJECTORIES[name], controller=CONTROLLER, estimator=ESTIMATOR,
                                  duration_s=duration_s)
        # printed before the landing, which can time out on a starved machine
        print(f"# {name}: flown, {result.steps} steps, {result.missed_deadlines} missed deadlines, "
              f"{result.fallbacks} fallbacks", flush=True)
        await svc.land()
    m = analyze(log)
    lg = load(log)
    ref = lg.reference
    te = tracking_errors(ref.t_us, ref.fields["pos_ned_m"], lg.position.t_us, lg.position.fields["pos_ned_m"])
    err_cm = ned_rows_to_nwu(te.err_ned_m) * 100.0  # the paper's axes: x north, y west, z up
    keep = np.isin(ref.t_us, te.t_us)
    kappa = curvature(ref.fields["vel_ned_m_s"][keep], ref.fields["acc_ned_m_s2"][keep])
    k90 = float(np.percentile(kappa, 90)) if len(kappa) else float("nan")
    out: dict[str, Any] = {"completed": bool(m["completed"]), "steps": int(result.steps),
                           "missed_deadlines": int(result.missed_deadlines), "fallbacks": int(result.fallbacks),
                           "step_p50_us": m.get("step_p50_us"), "step_p99_us": m.get("step_p99_us"),
                           "thrust_rate_rms_n_s": m.get("thrust_rate_rms_n_s"),
                           "motor_hf_share": m.get("motor_hf_share"),
                           "wall_s": time.monotonic() - t0}
    for i, ax in enumerate("xyz"):
        out[f"rmse_{ax}_cm"] = float(math.sqrt(np.mean(err_cm[:, i] ** 2)))
        j = int(np.argmax(np.abs(err_cm[:, i])))
        out[f"peak_{ax}_cm"] = float(abs(err_cm[j, i]))
        out[f"peak_{ax}_curvature_over_p90"] = float(kappa[j] / k90) if k90 > 0 else float("nan")
    return out


async def main_async(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="crazyflie_mpc_"))
    out.mkdir(parents=True, exist_ok=True)
    prof = mocap_profile(out, args.pos_noise_m, math.radians(args.att_noise_deg))
    print(f"pose_noise: {args.pos_noise_m * 1000:g} mm, {args.att_noise_deg:g} deg")
    print(f"estimator: {ESTIMATOR}")
    print(f"clock: {args.clock}")
    results: dict[str, Any] = {}
    worst = 0.0
    for name in args.trajectories.split(","):
        if name not in TRAJECTORIES:
            print(f"unknown trajectory {name!r} (known: {', '.join(TRAJECTORIES)})")
            return 2
        r = await fly(prof, name, args.duration, out / f"{name}.mcap", args.clock)
        results[name] = r
        paper = PAPER_RMSE_CM[name]
        for i, ax in enumerate("xyz"):
            ratio = r[f"rmse_{ax}_cm"] / paper[i]
            worst = max(worst, ratio)
            print(f"{name}_rmse_{ax}_cm: {r[f'rmse_{ax}_cm']:.2f} (paper {paper[i]:.1f})")
        pax, pval = PAPER_PEAK_CM[name]
        for ax in "xyz":
            note = f" (paper ~{pval:g})" if ax == pax else ""
            print(f"{name}_peak_{ax}_cm: {r[f'peak_{ax}_cm']:.2f}{note} at curvature "
                  f"{r[f'peak_{ax}_curvature_over_p90']:.2f} x p90")
        print(f"{name}_missed_deadlines: {r['missed_deadlines']} of {r['steps'] + r['missed_deadlines']}")
        print(f"{name}_fallbacks: {r['fallbacks']}")
        for k in ("thrust_rate_rms_n_s", "motor_hf_share"):  # control effort (issue 12), beside the RMSE
            v = r[k]
            print(f"{name}_{k}: {v:.4g}" if isinstance(v, float) else f"{name}_{k}: {v}")
        print(f"{name}_step_p50_us: {r['step_p50_us']:.0f}")
        print(f"{name}_step_p99_us: {r['step_p99_us']:.0f}")
        if not r["completed"]:
            print(f"{name}: NOT completed")
            return 1
    (out / "results.json").write_text(json.dumps({"paper_rmse_cm": PAPER_RMSE_CM, "ours": results,
                                                  "pos_noise_m": args.pos_noise_m,
                                                  "att_noise_deg": args.att_noise_deg}, indent=2))
    print(f"out: {out}")
    print(f"worst_rmse_ratio_to_paper: {worst:.2f}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="directory for the logs and results.json (default: a temp dir)")
    ap.add_argument("--duration", type=float, default=None, help="trajectory seconds (default: the whole curve)")
    ap.add_argument("--clock", default="realtime", choices=("realtime", "lockstep"),
                    help="realtime (the paper's 100 Hz against the vehicle's clock) or lockstep (deterministic)")
    ap.add_argument("--trajectories", default="helix,lemniscate", help="which of helix,lemniscate to fly")
    ap.add_argument("--pos-noise-m", type=float, default=0.001, help="mocap position noise (1 sigma, m)")
    ap.add_argument("--att-noise-deg", type=float, default=0.5, help="mocap attitude noise (1 sigma, deg)")
    return asyncio.run(main_async(ap.parse_args()))


if __name__ == "__main__":
    raise SystemExit(main())
