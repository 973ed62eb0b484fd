"""Thrust-map identification on simplant's thrust stand (the Crazyflie MPC paper's procedure).

The vehicle runs clamped on a load cell (``simplant serve --thrust-stand``).  :func:`identify` switches it
to OFFBOARD, force-arms it (it cannot fly off a stand), streams SET_ACTUATOR_CONTROL_TARGET with every motor
at the same normalized command ``u`` for each point of a sweep over ``u_range``, waits ``settle_s`` of vehicle
time for the motors to settle, averages the load cell (NAMED_VALUE_FLOAT ``STAND_N``, newtons) over
``average_s``, then fits ``raw = f(thrust per motor)`` with :func:`flightsvc.calibration.fit_calibration`
(linear and quadratic, R^2 of each), where ``raw = profile.plant.command.normalized_to_raw(u)`` is the
vehicle's own command unit (the Crazyflie's 16-bit thrust).  It disarms at the end (and on every error).

In lockstep the sweep runs as fast as the vehicle computes; the setpoint of each frame is the grant.

CLI (the lead wires it into ``flightsvc identify``)::

    python -m flightsvc.identify --profile crazyflie21 [--connect URL [--clock realtime|lockstep]]
        [--out cal.json] [--points N] [--fit linear|quadratic] [--seed S] [--timeout-s T]

Without ``--connect`` it starts ``python -m simplant serve --thrust-stand --clock lockstep`` itself on
free loopback ports.  It prints one line per point, both fits, and as its LAST line ``r2_linear: X``.
Exit status 0, or 1 with a one-line error.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from flightsvc.calibration import DEFAULT_SWEEP_U, Calibration, CalibrationError, fit_calibration
from flightsvc.errors import FlightError
from flightsvc.link import mavlink

STAND_VALUE_NAME = "STAND_N"
"""NAMED_VALUE_FLOAT name of the stand's load cell (simplant.server.stand)."""
SEND_PERIOD_S = 0.02
"""Realtime: actuator setpoint period (50 Hz, well inside COM_OF_LOSS_T)."""


class IdentifyError(FlightError):
    """The identification could not run (no stand readings, refused setpoints, bad sweep)."""


@dataclass(frozen=True)
class StandPoint:
    u_norm: float
    raw: float
    thrust_total_n: float
    """Mean load-cell reading over the averaging window (all motors)."""
    thrust_per_motor_n: float
    std_n: float
    """Standard deviation of the readings in the window."""
    n_readings: int


def sweep_commands(points: int, u_range: tuple[float, float] = DEFAULT_SWEEP_U) -> np.ndarray:
    """``points`` equally spaced normalized commands over ``u_range`` (inclusive)."""
    lo, hi = (float(u_range[0]), float(u_range[1]))
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi <= 1.0):
        raise IdentifyError(f"u_range must satisfy 0 <= lo < hi <= 1, got {u_range!r}")
    if int(points) < 4:
        raise IdentifyError(f"need at least 4 sweep points, got {points}")
    return np.linspace(lo, hi, int(points))


class _StandClient:
    """Streams equal actuator commands and collects STAND_N readings with their vehicle time."""

    def __init__(self, session: Any, n_motors: int) -> None:
        self.v = session
        self.n = n_motors
        self.u = 0.0
        self.readings: list[tuple[int, float]] = []
        self._task: asyncio.Task[None] | None = None

    def _setpoint(self, t_us: int) -> Any:
        controls = [self.u] * self.n + [0.0] * (8 - self.n)
        return mavlink.MAVLink_set_actuator_control_target_message(
            int(t_us), 0, self.v.target_system or 1, self.v.target_component or 1, controls[:8])

    def _on_frame(self, t_k_us: int) -> None:  # lockstep: the setpoint is the frame's grant
        self.v.send(self._setpoint(t_k_us))
        self.v.granted_setpoint(t_k_us)

    def _tap(self, msg: Any, t_us: int | None) -> None:
        if msg.get_type() == "NAMED_VALUE_FLOAT" and str(msg.name).rstrip("\0") == STAND_VALUE_NAME:
            self.readings.append((int(msg.time_boot_ms) * 1000, float(msg.value)))

    async def _sender(self) -> None:
        while True:
            self.v.send(self._setpoint(self.v.vehicle_now_us()))
            await asyncio.sleep(SEND_PERIOD_S)

    def start(self) -> None:
        self.v.add_tap(self._tap)
        if self.v.clock == "lockstep":
            self.v.frame_handler = self._on_frame
            self.v.grant_pending()  # let the frame the vehicle waits on run (with no setpoint yet)
        else:
            self._task = asyncio.create_task(self._sender(), name="stand-setpoints")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
            self._task = None
        if self.v.clock == "lockstep" and self.v.frame_handler == self._on_frame:
            self.v.frame_handler = None
            self.v.grant_pending()
        self.v.remove_tap(self._tap)

    def mean_between(self, t0_us: int, t1_us: int) -> tuple[float, float, int]:
        vals = np.array([v for t, v in self.readings if t0_us <= t < t1_us], dtype=float)
        if vals.size == 0:
            return math.nan, math.nan, 0
        return float(vals.mean()), float(vals.std()), int(vals.size)


async def identify(session: Any, profile: Any, points: int = 13, u_range: tuple[float, float] = DEFAULT_SWEEP_U,
                   settle_s: float = 0.6, average_s: float = 0.5, *, use: str = "quadratic",
                   on_point: Callable[[StandPoint], None] | None = None,
                   timeout_per_point_s: float = 30.0) -> Calibration:
    """Sweep the stand and fit the calibration (see the module docstring).

    ``session`` is an open :class:`flightsvc.vehicle.VehicleSession` to a vehicle on a thrust stand;
    ``profile`` its :class:`firmware_profiles.schema.Profile`.  ``on_point`` is called after each point.
    Raises :class:`IdentifyError` if the stand sends no readings, :class:`CalibrationError` if the fit
    fails; flight errors (CommandDenied, HeartbeatLost, ...) propagate after a disarm attempt."""
    from flightsvc.vehicle import PX4_MAIN_OFFBOARD

    cmds = sweep_commands(points, u_range)
    if not (settle_s >= 0.0 and average_s > 0.0 and math.isfinite(settle_s) and math.isfinite(average_s)):
        raise IdentifyError(f"settle_s must be >= 0 and average_s > 0, got {settle_s}, {average_s}")
    if use not in ("linear", "quadratic"):
        raise CalibrationError(f"use must be 'linear' or 'quadratic', not {use!r}")
    n = int(profile.geometry.n_rotors)
    if n > 8:
        raise IdentifyError(f"SET_ACTUATOR_CONTROL_TARGET carries 8 motors, the profile has {n}")
    cmd_curve = profile.plant.command
    stand = _StandClient(session, n)
    stand.start()
    pts: list[StandPoint] = []
    armed = False
    try:
        await session.sleep_vehicle(0.1)  # a few setpoints first: OFFBOARD needs a fresh one
        await session.set_mode(PX4_MAIN_OFFBOARD)
        await session.arm(force=True)
        armed = True
        for u in cmds:
            stand.u = float(u)
            await session.sleep_vehicle(settle_s, timeout_s=timeout_per_point_s)
            t0 = session.vehicle_now_us()
            await session.sleep_vehicle(average_s, timeout_s=timeout_per_point_s)
            t1 = session.vehicle_now_us()
            mean, std, k = stand.mean_between(t0, t1)
            if k == 0:
                raise IdentifyError(f"no {STAND_VALUE_NAME} readings from the vehicle at u={u:.3f}: is it "
                                    "running with --thrust-stand?")
            pt = StandPoint(float(u), float(cmd_curve.normalized_to_raw(float(u))), mean, mean / n, std, k)
            pts.append(pt)
            if on_point is not None:
                on_point(pt)
        stand.u = 0.0
        await session.sleep_vehicle(0.1)
        await session.disarm(force=True)
        armed = False
    finally:
        if armed:
            stand.u = 0.0
            with contextlib.suppress(Exception):
                await session.disarm(force=True)
        await stand.stop()
    raw = np.array([p.raw for p in pts])
    thrust = np.array([p.thrust_per_motor_n for p in pts])
    cal = fit_calibration(profile.name, cmd_curve.raw_unit, float(cmd_curve.raw_min), float(cmd_curve.raw_max),
                          raw, thrust, use=use)
    notes = {"procedure": "simplant thrust stand", "points": len(pts), "u_range": [float(cmds[0]), float(cmds[-1])],
             "settle_s": settle_s, "average_s": average_s,
             "samples": [{"u": p.u_norm, "raw": p.raw, "thrust_per_motor_n": p.thrust_per_motor_n,
                          "std_total_n": p.std_n, "n": p.n_readings} for p in pts]}
    return Calibration(cal.profile, cal.raw_unit, cal.raw_min, cal.raw_max, cal.linear, cal.quadratic, cal.use,
                       cal.n_samples, cal.thrust_range_n, cal.battery_v, notes)


# ---------------------------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flightsvc identify",
                                description="identify the thrust -> command map on a thrust stand")
    p.add_argument("--profile", required=True, help="vehicle profile name or TOML path")
    p.add_argument("--connect", default=None,
                   help="URL of a vehicle on a thrust stand (default: start simplant --thrust-stand)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default=None,
                   help="clock of the vehicle (default: lockstep for our own simplant, realtime with --connect)")
    p.add_argument("--out", default=None, help="write the calibration JSON here")
    p.add_argument("--points", type=int, default=13, help="sweep points (default 13)")
    p.add_argument("--u-min", type=float, default=DEFAULT_SWEEP_U[0])
    p.add_argument("--u-max", type=float, default=DEFAULT_SWEEP_U[1])
    p.add_argument("--settle-s", type=float, default=0.6)
    p.add_argument("--average-s", type=float, default=0.5)
    p.add_argument("--fit", choices=("linear", "quadratic"), default="quadratic",
                   help="fit the calibration uses (both are reported; default quadratic)")
    p.add_argument("--seed", type=int, default=0, help="seed of our simplant's load-cell noise")
    p.add_argument("--timeout-s", type=float, default=None,
                   help="connection timeout (default 10 s with --connect, 60 s for our simplant companion, whose "
                        "first start may compile kernels)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (64 hex characters, chmod 600)")
    return p


def _fmt_fit(name: str, fit: Any) -> str:
    coeffs = ", ".join(f"{c:.6g}" for c in fit.coeffs_raw)
    return f"{name}: raw = poly([{coeffs}])(thrust_n)  r2={fit.r2:.6f}  rmse_raw={fit.rmse_raw:.4g}"


async def _run(args: argparse.Namespace, out: Any) -> Calibration:
    from flightsvc.api import FlightService

    if args.connect:
        svc = FlightService.connect(args.connect, args.profile, clock=args.clock or "realtime",
                                    connect_timeout_s=args.timeout_s or 10.0, signing_key=args.signing_key)
    else:
        svc = FlightService.simulate(args.profile, clock=args.clock or "lockstep", seed=args.seed,
                                     simplant_args=("--thrust-stand",), connect_timeout_s=args.timeout_s or 60.0,
                                     signing_key=args.signing_key)
    async with svc:
        assert svc.vehicle is not None

        def show(p: StandPoint) -> None:
            out.write(f"u={p.u_norm:.4f} raw={p.raw:.1f} thrust_total_n={p.thrust_total_n:.5f} "
                      f"thrust_per_motor_n={p.thrust_per_motor_n:.5f} std_n={p.std_n:.5f} n={p.n_readings}\n")
            out.flush()

        return await identify(svc.vehicle, svc.profile, points=args.points, u_range=(args.u_min, args.u_max),
                              settle_s=args.settle_s, average_s=args.average_s, use=args.fit, on_point=show)


def main(argv: Sequence[str] | None = None, out: Any = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.timeout_s is not None and not (math.isfinite(args.timeout_s) and args.timeout_s > 0):
        parser.error(f"--timeout-s must be a positive number of seconds, got {args.timeout_s}")
    out = out or sys.stdout
    from flightsvc.errors import FlightServiceError

    try:
        cal = asyncio.run(_run(args, out))
    except (FlightServiceError, CalibrationError, OSError) as e:
        sys.stderr.write(f"flightsvc identify: error: {e}\n")
        return 1
    except KeyboardInterrupt:
        return 130
    out.write(_fmt_fit("linear", cal.linear) + "\n")
    out.write(_fmt_fit("quadratic", cal.quadratic) + "\n")
    out.write(f"calibration uses: {cal.use}; thrust range per motor {cal.thrust_range_n[0]:.4f}.."
              f"{cal.thrust_range_n[1]:.4f} N; raw unit {cal.raw_unit}\n")
    if args.out:
        try:
            cal.save(args.out)
        except OSError as e:
            sys.stderr.write(f"flightsvc identify: error: cannot write {args.out}: {e.strerror or e}\n")
            return 1
        out.write(f"wrote {args.out}\n")
    out.write(f"r2_linear: {cal.linear.r2:.6f}\n")
    out.flush()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
