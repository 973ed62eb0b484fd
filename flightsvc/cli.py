"""The ``flightsvc`` command line.

* ``flightsvc fly --profile P --controller SPEC --trajectory SPEC [--duration S] [--wind W] [--seed N]
  [--clock lockstep|realtime] [--log run.mcap] [--connect URL] [--estimator SPEC] [--safety SPEC]
  [--disturbance SPEC] [--calibration FILE] [--signing-key FILE]``: every SPEC is ``NAME[:key=value,...]`` (``fly --help`` lists
  the registered plug-ins and their keys, from the registries); without ``--connect`` it starts simplant
  as a companion process (and stops it after); takes off, flies the trajectory in OFFBOARD, holds, lands,
  and prints a summary computed from the log (flightsvc.analysis).
* ``flightsvc analyze`` / ``flightsvc compare``: flightsvc.analysis.cli.
* ``flightsvc campaign run|report|tune``: many flights (flightsvc.campaign, docs/campaigns.md).
* ``flightsvc demo [--out DIR]``: the rose petal on quad_1p25kg with LQI and with the PX4 baseline.
* ``flightsvc identify --profile P [--connect URL] [--out cal.json]``: thrust-stand identification
  (flightsvc.identify); ``fly --calibration cal.json`` then maps newtons through it.

Errors a user can make give one line on stderr and a non-zero exit (2: bad input / no vehicle; 1: the
flight did not complete; 130/143: interrupted), never a traceback (``FLIGHTSVC_DEBUG=1`` shows it).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import signal
import sys
import tempfile
import traceback
from collections.abc import Callable, Coroutine, Sequence
from pathlib import Path
from typing import Any

from flightsvc.errors import ConfigError, FlightServiceError

EXIT_FLIGHT_INCOMPLETE = 1
EXIT_USAGE = 2


class _Interrupted(Exception):
    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


def run_async(main: Callable[[], Coroutine[Any, Any, int]]) -> int:
    """Run ``main()`` with SIGINT/SIGTERM cancelling it (so every ``finally`` -- log close -- runs)."""
    got: list[int] = []

    async def wrapper() -> int:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None

        def on_signal(signum: int) -> None:
            got.append(signum)
            task.cancel()

        for s in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(s, on_signal, s)
        try:
            return await main()
        except asyncio.CancelledError:
            if got:
                raise _Interrupted(got[0]) from None
            raise

    return asyncio.run(wrapper())


def _validate_fly(args: argparse.Namespace) -> Any:
    """Check profile, controller, trajectory and URL before any process or socket is started."""
    from flightsvc.api import (
        control_rate_hz,
        load_profile_or_error,
        make_controller_or_error,
        make_estimator_or_error,
        make_trajectory_or_error,
    )
    from flightsvc.link import parse_url
    from flightsvc.runner import check_rate_hz

    if args.signing_key:
        from firmware_profiles.mavlink_wire.signing import SigningKey, SigningKeyError

        try:
            SigningKey.load(args.signing_key)
        except SigningKeyError as e:
            raise ConfigError(str(e)) from None
    profile = load_profile_or_error(args.profile)
    world = _fly_world(args)
    ctrl = make_controller_or_error(args.controller, profile, safety=args.safety, world=world)
    try:
        check_rate_hz(ctrl, control_rate_hz(ctrl, args.rate))
    except ValueError as e:
        raise ConfigError(str(e)) from None
    make_estimator_or_error(args.estimator, profile)
    make_trajectory_or_error(args.trajectory, (0.0, 0.0, -1.0), args.duration)
    disturbance = args.wind or args.disturbance
    if disturbance and not args.connect:
        from simplant.physics.disturbances import make_disturbance

        try:
            make_disturbance(disturbance, mass_kg=profile.vehicle.mass_kg, inertia_kg_m2=profile.vehicle.inertia)
        except ValueError as e:
            raise ConfigError(str(e)) from None
    if args.connect:
        parse_url(args.connect)
        if args.initial_state or args.uncertainty:
            raise ConfigError("--initial-state and --uncertainty are simulator options: not with --connect")
    if args.initial_state:
        from flightsvc.api import initial_state_or_error

        initial_state_or_error(args.initial_state)
    if args.uncertainty:
        from simplant.physics.disturbances import DisturbanceError, Uncertainty

        try:
            Uncertainty.parse(args.uncertainty)
        except DisturbanceError as e:
            raise ConfigError(f"--uncertainty: {e}") from None
    if args.link == "memory":
        if args.connect:
            raise ConfigError("--link memory flies simplant in this process: not with --connect")
        if args.clock != "lockstep":
            raise ConfigError(f"--link memory runs the lockstep clock only, not --clock {args.clock}")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be positive, got {args.duration}")
    if args.heartbeat_timeout is not None and not (math.isfinite(args.heartbeat_timeout) and args.heartbeat_timeout > 0):
        raise ConfigError(f"--heartbeat-timeout must be a positive number of seconds, got {args.heartbeat_timeout}")
    if args.live is not None:
        from flightsvc.telemetry.live import parse_live_address

        parse_live_address(args.live)
    if args.log:
        d = Path(args.log).resolve().parent
        if not d.exists():
            raise ConfigError(f"log directory does not exist: {d}")
    return profile


def _fly_world(args: argparse.Namespace) -> Any:
    """The obstacles of ``--world FILE`` and ``--obstacle SPEC`` (firmware_profiles.world), checked."""
    from firmware_profiles.world import WorldError, make_world

    try:
        return make_world(args.world, args.obstacle)
    except WorldError as e:
        raise ConfigError(str(e)) from None


def _summary(metrics: dict[str, Any], result: Any) -> str:
    def f(key: str, scale: float = 1.0, fmt: str = "{:.4f}") -> str:
        v = metrics.get(key)
        return "-" if v is None else fmt.format(v * scale)

    lines = [
        f"result: {result.reason} ({result.text})",
        f"rmse_m: x {f('rmse_x_m')}  y {f('rmse_y_m')}  z {f('rmse_z_m')}  3d {f('rmse_3d_m')}",
        f"max_err_m: {f('max_err_m')}   mean_err_m: {f('mean_err_m')}",
        f"step_us: p50 {f('step_p50_us', fmt='{:.1f}')}  p99 {f('step_p99_us', fmt='{:.1f}')}   "
        f"jitter_p99_us: {f('jitter_p99_us', fmt='{:.1f}')}   curvature_peaks: {f('curvature_peaks', fmt='{:.0f}')}"
        f"   (position: {metrics.get('position_source', '-')})",
        f"effort: thrust rate {f('thrust_rate_rms_n_s', fmt='{:.2f}')} N/s  torque rate "
        f"{f('torque_rate_rms_nm_s', fmt='{:.3f}')} N m/s  motor HF {f('motor_hf_share', 100.0, '{:.2f}')} %"
        f"   (from: {metrics.get('effort_source') or '-'})",
    ]
    if "min_clearance_m" in metrics:
        lines.append(f"obstacles: min_clearance_m {f('min_clearance_m')}   collisions {metrics.get('collisions')}")
    return "\n".join(lines)


def cmd_fly(args: argparse.Namespace) -> int:
    _validate_fly(args)
    tmp = None
    log = args.log
    if not log:
        fd, tmp = tempfile.mkstemp(suffix=".mcap", prefix="flightsvc_")
        os.close(fd)
        log = tmp
    try:
        from flightsvc.api import fly_once

        result = run_async(lambda: fly_once(
            profile=args.profile, controller=args.controller, trajectory=args.trajectory, log=log,
            duration_s=args.duration, wind=args.wind, seed=args.seed, clock=args.clock, connect=args.connect,
            altitude_m=args.altitude, rate_hz=args.rate, estimator=args.estimator,
            connect_timeout_s=args.timeout or (15.0 if args.connect else 60.0), disturbance=args.disturbance,
            calibration=args.calibration, heartbeat_timeout_s=args.heartbeat_timeout, safety=args.safety,
            link=args.link, initial_state=args.initial_state, uncertainty=args.uncertainty, live=args.live,
            world=_fly_world(args), signing_key=args.signing_key, end_effector=args.end_effector,
            planner=args.planner, arm_payload_kg=args.arm_payload_kg))
        from flightsvc.analysis import analyze

        try:
            metrics = analyze(log)
        except Exception as e:  # the flight happened; a log that cannot be analysed is not a crash
            metrics = {}
            print(f"flightsvc fly: warning: cannot analyse the log: {e}", file=sys.stderr)
        print(_summary(metrics, result))
        if args.log:
            print(f"log: {args.log}")
        return 0 if result.completed else EXIT_FLIGHT_INCOMPLETE
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def cmd_demo(args: argparse.Namespace) -> int:
    from flightsvc.demo import run_demo

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    files = run_async(lambda: run_demo(out, duration_s=args.duration))
    for p in files:
        print(f"written: {p}")
    return 0


def cmd_identify(args: argparse.Namespace) -> int:
    from flightsvc.identify import main as identify_main

    return identify_main(args.identify_args)


def _with_plugin_epilog(parser: argparse.ArgumentParser) -> Callable[[], str]:
    """``format_help`` that fills the epilog from the registries when help is asked for (so building the
    parser imports no plug-in)."""
    fmt = parser.format_help

    def format_help() -> str:
        if parser.epilog is None:
            from flightsvc.plugins import help_text

            parser.epilog = help_text()
        return fmt()

    return format_help


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flightsvc", description="MAVLink offboard flight-control service")
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fly", help="take off, fly a trajectory with a controller, hold, land; print a summary",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Every plug-in option takes a spec NAME[:key=value,...], e.g. "
                                   "--controller lqi:weights=paper --trajectory helix:radius_m=1.")
    f.format_help = _with_plugin_epilog(f)  # type: ignore[method-assign]
    f.add_argument("--profile", default="crazyflie21", help="vehicle profile (default crazyflie21)")
    f.add_argument("--controller", default="lqi", help="controller spec (default lqi; list below)")
    f.add_argument("--trajectory", default="hover", help="trajectory spec (default hover; list below)")
    f.add_argument("--duration", type=float, default=None, help="trajectory seconds (default: its own)")
    f.add_argument("--wind", default=None, help="simplant disturbance spec (companion only; same as --disturbance)")
    f.add_argument("--disturbance", default=None,
                   help="simplant disturbance spec, e.g. force_step:north_n=0.5,start_s=10 (companion only)")
    f.add_argument("--safety", default=None,
                   help="safety filter spec wrapping the controller, e.g. altitude_band:max_alt_m=1.5")
    f.add_argument("--world", default=None, metavar="FILE",
                   help="obstacles from a TOML world file ([[obstacle]] tables); simplant and the service know them")
    f.add_argument("--obstacle", action="append", default=[], metavar="SPEC",
                   help="an obstacle, e.g. sphere:north_m=2,east_m=-3,down_m=-6,radius_m=0.5 (repeatable)")
    f.add_argument("--calibration", default=None,
                   help="thrust calibration JSON from `flightsvc identify` (default: the profile's curve)")
    f.add_argument("--seed", type=int, default=0, help="simplant seed (companion only)")
    f.add_argument("--initial-state", default=None, metavar="SPEC",
                   help="start in flight (no takeoff), held at this state until OFFBOARD, e.g. "
                        "pos_ned_m=0/5/-2,euler_rad=0/0/0 (companion only)")
    f.add_argument("--end-effector", default=None, metavar="TRAJECTORY",
                   help="a Delta-arm vehicle's end-effector flies this trajectory (e.g. flower) from where it is, "
                        "with the cooperative planner (--planner)")
    f.add_argument("--planner", choices=["ep", "pp"], default=None,
                   help="cooperative planner: ep plans the base too (the trajectory sets the duration); pp: the "
                        "base flies the trajectory, the end-effector its own or holds its start point")
    f.add_argument("--arm-payload-kg", type=float, default=None,
                   help="payload at the simulated arm's end-effector, kg (companion only)")
    f.add_argument("--uncertainty", default=None, metavar="SPEC",
                   help="true plant = nominal x factors, e.g. mass=1.1,inertia=0.9 (companion only)")
    f.add_argument("--clock", choices=["lockstep", "realtime"], default=None,
                   help="lockstep (default with the companion) or realtime (default with --connect)")
    f.add_argument("--link", choices=["udp", "memory"], default="udp",
                   help="companion simplant: its own process over UDP (default) or in this process over an "
                        "in-memory link (lockstep only; the same vehicle and bytes)")
    f.add_argument("--log", default=None, help="MCAP log file to write (default: a temporary file)")
    f.add_argument("--live", nargs="?", const="127.0.0.1:8765", default=None, metavar="HOST:PORT",
                   help="serve the flight live to Foxglove over WebSocket (default 127.0.0.1:8765, loopback; "
                        "0.0.0.0:8765 for the network), the same channels and schemas as the log")
    f.add_argument("--connect", default=None, help="vehicle URL, e.g. udp://:14540 (default: start simplant)")
    f.add_argument("--altitude", type=float, default=1.0, help="takeoff altitude in m (default 1.0)")
    f.add_argument("--rate", type=float, default=None,
                   help="control rate in Hz (default: the controller's declared rate, else 100)")
    f.add_argument("--estimator", default="vehicle", help="estimator spec (default vehicle; list below)")
    f.add_argument("--timeout", type=float, default=None,
                   help="seconds to wait for the vehicle (default 15 with --connect, 60 for the companion)")
    f.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (64 hex characters, chmod 600): sign everything sent, drop "
                        "vehicle messages without a valid signature; the companion vehicle gets the same key")
    f.add_argument("--heartbeat-timeout", type=float, default=None, metavar="S",
                   help="seconds of silence (while this process runs) before the vehicle counts as lost "
                        "(default 5 with --connect, 15 for the companion)")
    f.set_defaults(func=cmd_fly)
    d = sub.add_parser("demo", help="rose petal on quad_1p25kg with LQI and PX4: logs, plot, table")
    d.add_argument("--out", default=".", help="output directory (default: current directory)")
    d.add_argument("--duration", type=float, default=None, help="trajectory seconds (default: the rose's 30 s)")
    d.set_defaults(func=cmd_demo)
    i = sub.add_parser("identify", add_help=False,
                       help="identify the thrust -> command map on a thrust stand (see `identify --help`)")
    i.add_argument("identify_args", nargs=argparse.REMAINDER)
    i.set_defaults(func=cmd_identify)
    try:
        from flightsvc.analysis.cli import register
    except ImportError:  # pragma: no cover
        pass
    else:
        register(sub)
    from flightsvc.campaign.cli import register as register_campaign

    register_campaign(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["identify"]:  # its own parser (argparse's REMAINDER does not take leading options)
        from flightsvc.identify import main as identify_main

        return identify_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "command", None) == "fly" and args.clock is None:
        args.clock = "realtime" if args.connect else "lockstep"
    prog = f"flightsvc {args.command}"
    try:
        return int(args.func(args))
    except _Interrupted as e:
        print(f"{prog}: interrupted ({e}); log closed", file=sys.stderr)
        return 128 + e.signum
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except (FlightServiceError, ValueError, OSError) as e:
        if os.environ.get("FLIGHTSVC_DEBUG"):
            traceback.print_exc()
        msg = (str(e).splitlines() or [type(e).__name__])[0]
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as e:  # a bug: still one line (FLIGHTSVC_DEBUG=1 for the traceback)
        if os.environ.get("FLIGHTSVC_DEBUG"):
            traceback.print_exc()
        print(f"{prog}: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
