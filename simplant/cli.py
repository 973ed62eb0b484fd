"""``simplant`` command line: ``simplant serve --profile crazyflie21 [...]``.

Errors (unknown profile, port in use, bad arguments) are one line on stderr and a non-zero exit, never a
traceback.  On success the first stdout line is the machine-readable ready line::

    simplant ready bind=127.0.0.1:14580 target=127.0.0.1:14540 clock=lockstep profile=crazyflie21 ...

Debug modes: ``--truth`` streams the exact state (LOCAL_POSITION_NED_COV + ATTITUDE_QUATERNION_COV);
``--thrust-stand`` clamps the vehicle on a load cell (NAMED_VALUE_FLOAT STAND_N); see ``simplant.server``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any, NoReturn


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"simplant: error: {message} (see simplant {self.prog.split()[-1]} --help)\n")
        raise SystemExit(2)


class _RaisingParser(_Parser):
    def error(self, message: str) -> NoReturn:
        from simplant.server import ServeError

        raise ServeError(f"{message} (see simplant {self.prog.split()[-1]} --help)")


def _parser(parser_class: type[argparse.ArgumentParser] = _Parser) -> argparse.ArgumentParser:
    p = parser_class(prog="simplant", description="simulated PX4-like vehicle on MAVLink 2")
    sub = p.add_subparsers(dest="command", required=True, parser_class=parser_class)
    s = sub.add_parser("serve", help="run a vehicle on MAVLink/UDP", description="run a vehicle on MAVLink/UDP")
    s.add_argument("--profile", default="crazyflie21", help="vehicle profile name or TOML path")
    s.add_argument("--mavlink", default="udp://127.0.0.1:14540",
                   help="where telemetry goes until a peer talks to us (default udp://127.0.0.1:14540)")
    s.add_argument("--bind", default="127.0.0.1:14580", help="own UDP address (default 127.0.0.1:14580; port 0 = any)")
    s.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    s.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    s.add_argument("--speed", type=float, default=1.0, help="realtime speed factor K (default 1)")
    s.add_argument("--wind", default=None, help="wind model spec, e.g. paper_wind or constant_wind:...")
    s.add_argument("--disturbance", default=None, help="disturbance spec (see simplant.physics.disturbances)")
    s.add_argument("--seed", type=int, default=0, help="seed of sensor noise and stochastic disturbances")
    s.add_argument("--lockstep-period-ms", type=int, default=10, help="lockstep frame period (default 10 ms)")
    s.add_argument("--no-sensors", action="store_true", help="telemetry is the exact state (no sensor noise)")
    s.add_argument("--truth", action="store_true",
                   help="debug: also stream the exact state (LOCAL_POSITION_NED_COV + ATTITUDE_QUATERNION_COV, 50 Hz)")
    s.add_argument("--pose-loss", type=float, default=0.0, metavar="P",
                   help="fault injection: drop each frame's position messages with probability P (seeded)")
    s.add_argument("--thrust-stand", action="store_true",
                   help="clamp the vehicle on a load cell: SET_ACTUATOR_CONTROL_TARGET in, NAMED_VALUE_FLOAT STAND_N out")
    s.add_argument("--initial-state", default=None, metavar="SPEC",
                   help="start in flight, armed and held at this state until OFFBOARD, e.g. "
                        "pos_ned_m=3/-1/-2,vel_ned_m_s=0/0/0,euler_rad=0/0/0,rates_frd_rad_s=0/0/0")
    s.add_argument("--uncertainty", default=None, metavar="SPEC",
                   help="true plant = nominal x factors, e.g. mass=1.1,inertia=0.9/1.1/1.0 (controllers keep the "
                        "profile's nominal values)")
    s.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing: key file (64 hex characters, chmod 600); sign everything sent, refuse "
                        "unsigned or wrongly signed input")
    s.add_argument("--as-px4", action="store_true",
                   help="answer as stock PX4 SITL: no simplant identity in AUTOPILOT_VERSION, "
                        "SET_ACTUATOR_CONTROL_TARGET ignored (to test a client's PX4 path)")
    s.add_argument("--sensor-noise", default=None, metavar="SPEC",
                   help="sensor sigmas replacing the profile's, e.g. pos_m=0.01,vel_m_s=0.01,att_rad=0.0175")
    s.add_argument("--world", default=None, metavar="FILE",
                   help="obstacles from a TOML world file ([[obstacle]] tables, firmware_profiles.world)")
    s.add_argument("--obstacle", action="append", default=[], metavar="SPEC",
                   help="an obstacle, e.g. sphere:north_m=2,east_m=-3,down_m=-6,radius_m=0.5 (repeatable): "
                        "clearances on the truth channel (DEBUG_FLOAT_ARRAY CLEARANCE), entering one = a crash")
    s.add_argument("--arm-payload-kg", type=float, default=None, metavar="KG",
                   help="payload at the Delta arm's end-effector (profiles with an [arm], e.g. 1.2 as the ESO paper)")
    h = sub.add_parser("hil", help="be the simulator of real PX4 firmware (PX4's simulator MAVLink API)",
                       description="simplant's plant as the simulator of a real PX4 (SITL over TCP 4560, or a "
                                   "Pixhawk in HITL over serial): HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION out, "
                                   "HIL_ACTUATOR_CONTROLS in (docs/hil.md)")
    h.add_argument("--profile", default="crazyflie21", help="vehicle profile name or TOML path")
    h.add_argument("--listen", default=None, metavar="tcp://[HOST]:PORT",
                   help="wait for PX4 SITL's simulator_mavlink to connect (the default: tcp://127.0.0.1:4560)")
    h.add_argument("--connect", default=None, metavar="tcp://HOST:PORT", help="connect to a peer that listens")
    h.add_argument("--serial", default=None, metavar="DEV:BAUD",
                   help="a Pixhawk in HITL mode (SYS_HITL 1), e.g. /dev/ttyACM0:921600 (realtime)")
    h.add_argument("--clock", choices=("lockstep", "realtime"), default=None,
                   help="lockstep (default over TCP: time advances only on PX4's actuator answer) or realtime "
                        "(default over serial)")
    h.add_argument("--speed", type=float, default=1.0, help="realtime speed factor (and the freewheel pace)")
    h.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S s of simulation time")
    h.add_argument("--freewheel-wait", type=float, default=None, metavar="S",
                   help="lockstep, before PX4's first actuator message: wait S s for an answer to each sensor step "
                        "before simulating it anyway (default one IMU period of real time)")
    h.add_argument("--accept-timeout", type=float, default=None, metavar="S", help="give up if no PX4 connects")
    h.add_argument("--seed", type=int, default=0, help="seed of sensor noise and stochastic disturbances")
    h.add_argument("--no-sensors", action="store_true", help="exact sensor values (no noise)")
    h.add_argument("--disturbance", default=None, help="disturbance spec (see simplant.physics.disturbances)")
    h.add_argument("--uncertainty", default=None, metavar="SPEC", help="true plant = nominal x factors")
    h.add_argument("--print-params", action="store_true",
                   help="print the PX4 airframe and parameters for this profile and exit")
    h.add_argument("--params-format", choices=("env", "nsh"), default="env",
                   help="env: export PX4_PARAM_*=... lines (SITL); nsh: param set lines (a Pixhawk's console)")
    return p


def _hil(args: argparse.Namespace) -> int:
    from simplant.hil import HilConfig, HilError
    from simplant.hil.io import parse_link, serve_hil

    try:
        if args.print_params:
            from firmware_profiles import ProfileError
            from simplant.hil.params import format_params

            try:
                sys.stdout.write(format_params(args.profile, args.params_format))
            except ProfileError as e:
                raise HilError(str(e)) from None
            return 0
        spec = parse_link(args.listen, args.connect, args.serial)
        clock = args.clock or ("realtime" if spec.kind == "serial" else "lockstep")
        if not args.speed > 0:
            raise HilError(f"--speed must be > 0, got {args.speed:g}")
        cfg = HilConfig(profile=args.profile, seed=args.seed, disturbance=args.disturbance,
                        uncertainty=args.uncertainty, sensors=not args.no_sensors, lockstep=clock == "lockstep")
        serve_hil(cfg, spec, duration_s=args.duration, speed=args.speed, freewheel_wait_s=args.freewheel_wait,
                  accept_timeout_s=args.accept_timeout)
        return 0
    except HilError as e:
        sys.stderr.write(f"simplant: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        return 130


def _serve_config(args: argparse.Namespace) -> Any:
    from simplant.server import ServeConfig

    return ServeConfig(
        profile=args.profile, mavlink=args.mavlink, bind=args.bind, sysid=args.sysid, clock=args.clock,
        speed=args.speed, wind=args.wind, disturbance=args.disturbance, seed=args.seed,
        lockstep_period_ms=args.lockstep_period_ms, sensors=not args.no_sensors, truth=args.truth,
        thrust_stand=args.thrust_stand, pose_loss=args.pose_loss, as_px4=args.as_px4,
        initial_state=args.initial_state, uncertainty=args.uncertainty, sensor_noise=args.sensor_noise,
        world=args.world, obstacles=tuple(args.obstacle), signing_key=args.signing_key,
        arm_payload_kg=args.arm_payload_kg,
    )


def serve_config(argv: Sequence[str]) -> Any:
    """The :class:`~simplant.server.ServeConfig` that ``simplant serve ARGV...`` would run (the in-memory
    vehicle takes its options so); a bad argument raises :class:`~simplant.server.ServeError`."""
    args = _parser(_RaisingParser).parse_args(["serve", *argv])
    return _serve_config(args)


def memory_vehicle(argv: Sequence[str]) -> Any:
    """The in-process :class:`~simplant.server.memory.MemoryVehicle` that ``simplant serve ARGV...`` would run
    over UDP (``--clock lockstep`` required; nothing built or sent yet)."""
    from simplant.server.memory import MemoryVehicle

    return MemoryVehicle(serve_config(argv))


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "hil":
        return _hil(args)
    if args.command == "serve":
        from simplant.server import ServeError, serve

        cfg = _serve_config(args)
        try:
            return serve(cfg)
        except ServeError as e:
            sys.stderr.write(f"simplant: error: {e}\n")
            return 2
        except KeyboardInterrupt:  # a signal before the handlers were installed
            return 130
    return 2  # pragma: no cover


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
