"""simplant's thin MAVLink layer: UDP endpoint, per-datagram codec, streams, commands/params, clocks.

Public API::

    from simplant.server import ServeConfig, build, serve
    cfg = ServeConfig(profile="crazyflie21", clock="lockstep")
    serve(cfg)                      # blocks until SIGINT/SIGTERM (or stop() returns True)

``build(cfg)`` returns ``(server, endpoint)`` without running a clock (tests, embedding).

Debug modes (off by default: PX4 has neither):

* ``truth=True`` (``--truth``): the exact state as LOCAL_POSITION_NED_COV (true pos/vel NED, float32) +
  ATTITUDE_QUATERNION_COV (true q_frd2ned, body rates FRD), both 50 Hz, ``time_usec`` = simulation time
  (see ``streams.py``).  The normal telemetry still carries the noisy estimate.
* ``thrust_stand=True`` (``--thrust-stand``): the vehicle is clamped on a load cell (``stand.py``: a
  downward force of 10 x max thrust + 10 N holds it on the ground while the real motor model runs); armed
  in OFFBOARD it takes SET_ACTUATOR_CONTROL_TARGET (normalized per-motor commands) and streams the measured
  total thrust (seeded load-cell noise, 0.2 % of full scale) as NAMED_VALUE_FLOAT ``STAND_N`` (N, 50 Hz).
  Auto-disarm (``COM_DISARM_LAND``, ``COM_DISARM_PRFLT``) is disabled on the stand (a clamped vehicle is
  "landed" at low thrust and never "takes off"); no wind or disturbance may be given with it.
* ``world=`` / ``obstacles=`` (``--world FILE``, ``--obstacle SPEC``): obstacles (``firmware_profiles.world``)
  known as ground truth.  With ``--truth`` the true clearance to every obstacle goes out as DEBUG_FLOAT_ARRAY
  ``CLEARANCE`` (see ``streams.py``); after every advance the server checks the true position, and entering an
  obstacle is a collision: STATUSTEXT ``collision: obstacle I ...`` and a forced disarm (motors off, the
  vehicle falls as a crashed one does; the server's ``collisions`` list keeps (t_us, index, clearance_m)).
"""

from __future__ import annotations

import gc
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, TextIO

from .codec import Encoder, Rx, RxStats, cstr, parse_datagram, spec
from .endpoint import EndpointError, UdpAddress, UdpEndpoint, parse_host_port
from .mavserver import MavServer, RateLimitedLog
from .streams import DEFAULT_RATES_HZ, Streams


class ServeError(Exception):
    """A configuration problem reported as one line (unknown profile, port in use, bad argument)."""


@dataclass(frozen=True)
class ServeConfig:
    profile: str = "crazyflie21"
    mavlink: str = "udp://127.0.0.1:14540"
    """Where telemetry goes until a peer talks to us (PX4 SITL's offboard API port)."""
    bind: str = "127.0.0.1:14580"
    sysid: int = 1
    compid: int = 1
    clock: Literal["realtime", "lockstep"] = "realtime"
    speed: float = 1.0
    wind: str | None = None
    disturbance: str | None = None
    seed: int = 0
    lockstep_period_ms: int = 10
    sensors: bool = True
    truth: bool = False
    """Stream the exact state (debug channel; see the module docstring)."""
    thrust_stand: bool = False
    """Clamp the vehicle on a load cell and stream NAMED_VALUE_FLOAT STAND_N."""
    pose_loss: float = 0.0
    """Fault injection: probability that one frame's position messages are dropped (seeded)."""
    initial_state: str | None = None
    """A scenario's initial state in flight (``firmware_profiles.scenario`` spec): boot armed, held there
    until OFFBOARD."""
    uncertainty: str | None = None
    """True plant = the profile's nominal mass/inertia x these factors (``Uncertainty.parse`` spec)."""
    signing_key: Any = None
    """MAVLink 2 signing: a key file path (``--signing-key``; 64 hex characters, mode 0600) or a
    ``SigningKey``; None: no key (SETUP_SIGNING may set one)."""
    as_px4: bool = False
    """Answer as stock PX4 SITL (no simplant identity, SET_ACTUATOR_CONTROL_TARGET ignored): to test clients'
    PX4 paths."""
    sensor_noise: str | None = None
    """Override the profile's sensor noise sigmas (``pos_m=0.01,vel_m_s=0.01,att_rad=0.0175,gyro_rad_s=0.0175,
    accel_m_s2=0.1``; keys not given keep the profile's value)."""
    world: str | None = None
    """A TOML world file of obstacles (``firmware_profiles.world``)."""
    obstacles: tuple[str, ...] = ()
    """Obstacle specs (``sphere:north_m=..,east_m=..,down_m=..,radius_m=..``), added to the world file's."""
    arm_payload_kg: float | None = None
    """Payload at the Delta arm's end-effector (profiles with ``[arm]``; None: the profile's, default 0)."""


def _make_disturbance(cfg: ServeConfig, profile: Any) -> Any:
    specs = [s for s in (cfg.wind, cfg.disturbance) if s]
    if not specs:
        return None
    if len(specs) > 1:
        raise ServeError("give either --wind or --disturbance, not both")
    from simplant.physics.disturbances import DisturbanceError, make_disturbance

    try:
        return make_disturbance(
            specs[0], mass_kg=profile.vehicle.mass_kg, inertia_kg_m2=profile.vehicle.inertia, default_seed=cfg.seed
        )
    except DisturbanceError as e:
        raise ServeError(str(e)) from None


def _scenario(cfg: ServeConfig, profile: Any) -> tuple[Any, Any]:
    """The parsed ``--initial-state`` and ``--uncertainty`` (one-line ServeError on a bad spec)."""
    from firmware_profiles.scenario import parse_initial_state
    from firmware_profiles.specs import SpecError
    from simplant.physics.disturbances import DisturbanceError, Uncertainty

    try:
        init = parse_initial_state(cfg.initial_state) if cfg.initial_state else None
    except SpecError as e:
        raise ServeError(f"--initial-state: {e}") from None
    try:
        unc = Uncertainty.parse(cfg.uncertainty) if cfg.uncertainty else None
    except DisturbanceError as e:
        raise ServeError(f"--uncertainty: {e}") from None
    if init is not None and cfg.thrust_stand:
        raise ServeError("--thrust-stand holds the vehicle on a load cell: no --initial-state with it")
    return init, unc


def _validate(cfg: ServeConfig) -> None:
    if not 1 <= cfg.sysid <= 255:
        raise ServeError(f"--sysid {cfg.sysid} outside 1..255")
    if not 1 <= cfg.compid <= 255:
        raise ServeError(f"component id {cfg.compid} outside 1..255")
    if cfg.clock not in ("realtime", "lockstep"):
        raise ServeError(f"--clock must be realtime or lockstep, not {cfg.clock!r}")
    if not (cfg.speed > 0.0 and cfg.speed <= 1000.0):
        raise ServeError(f"--speed {cfg.speed} outside (0, 1000]")
    if not 1 <= cfg.lockstep_period_ms <= 1000:
        raise ServeError(f"--lockstep-period-ms {cfg.lockstep_period_ms} outside 1..1000")
    if not 0.0 <= cfg.pose_loss < 1.0:
        raise ServeError(f"--pose-loss {cfg.pose_loss} outside [0, 1)")
    if cfg.thrust_stand and (cfg.wind or cfg.disturbance):
        raise ServeError("--thrust-stand holds the vehicle on a load cell: no --wind or --disturbance with it")


SENSOR_NOISE_KEYS = {"pos_m": "pos_noise_m", "vel_m_s": "vel_noise_m_s", "att_rad": "att_noise_rad",
                     "gyro_rad_s": "gyro_noise_rad_s", "accel_m_s2": "accel_noise_m_s2"}


def _with_sensor_noise(profile: Any, spec: str | None) -> Any:
    """``profile`` with the sensor sigmas of ``spec`` (``pos_m=0.02,att_rad=0.01``) replaced."""
    if not spec:
        return profile
    import dataclasses

    kv: dict[str, float] = {}
    for part in spec.split(","):
        key, sep, val = part.partition("=")
        key = key.strip()
        if not sep or key not in SENSOR_NOISE_KEYS:
            raise ServeError(f"--sensor-noise: bad item {part!r}; expected key=value with keys "
                             f"{', '.join(SENSOR_NOISE_KEYS)}")
        try:
            v = float(val)
        except ValueError:
            raise ServeError(f"--sensor-noise: {key}={val!r} is not a number") from None
        if not (v >= 0.0 and v < float("inf")):
            raise ServeError(f"--sensor-noise: {key}={val} must be a finite number >= 0")
        kv[SENSOR_NOISE_KEYS[key]] = v
    return dataclasses.replace(profile, sensors=dataclasses.replace(profile.sensors, **kv))


def build(cfg: ServeConfig, *, log_stream: TextIO | None = None, endpoint: Any = None) -> tuple[MavServer, Any]:
    """Load the profile, build the core, open the socket (or use ``endpoint``: the in-memory one of
    ``simplant.server.memory``, which ignores ``cfg.mavlink`` and ``cfg.bind``).  Raises :class:`ServeError`."""
    _validate(cfg)
    signing = None
    if cfg.signing_key is not None:  # first: a bad key file is refused before anything is built
        from firmware_profiles.mavlink_wire.signing import Signing, SigningKey, SigningKeyError

        try:
            signing = Signing(SigningKey.coerce(cfg.signing_key))
        except SigningKeyError as e:
            raise ServeError(str(e)) from None
    from firmware_profiles.loader import ProfileError, list_profiles, load_profile

    try:
        profile = load_profile(cfg.profile)
    except ProfileError as e:
        msg = " ".join(str(e).split()) or repr(e)
        if "profiles" not in msg:
            msg += f" (known profiles: {', '.join(list_profiles())})"
        raise ServeError(f"cannot load profile {cfg.profile!r}: {msg}") from None
    except OSError as e:
        raise ServeError(f"cannot load profile {cfg.profile!r}: {e}") from None
    period_us = cfg.lockstep_period_ms * 1000
    phys_dt_us = round(1e6 / profile.sim.physics_rate_hz)
    if cfg.clock == "lockstep" and period_us % phys_dt_us:
        raise ServeError(f"--lockstep-period-ms {cfg.lockstep_period_ms} is not a multiple of the physics step")
    try:
        target = parse_host_port(cfg.mavlink)
        bind = parse_host_port(cfg.bind)
    except EndpointError as e:
        raise ServeError(str(e)) from None
    disturbance = _make_disturbance(cfg, profile)
    initial_state, uncertainty = _scenario(cfg, profile)
    from firmware_profiles.world import WorldError, make_world

    try:
        world = make_world(cfg.world, cfg.obstacles)
    except WorldError as e:
        raise ServeError(str(e)) from None

    from simplant.core import VehicleCore

    from .stand import LoadCell, StandClamp

    load_cell = None
    try:
        if cfg.thrust_stand:
            disturbance = StandClamp(float(profile.vehicle.max_total_thrust_n))
        core = VehicleCore(_with_sensor_noise(profile, cfg.sensor_noise), seed=cfg.seed, disturbance=disturbance,
                           sensors=cfg.sensors, speed=cfg.speed, initial_state=initial_state, uncertainty=uncertainty,
                           arm_payload_kg=cfg.arm_payload_kg)
        if cfg.thrust_stand:
            load_cell = LoadCell(core, profile, seed=cfg.seed)
            # a clamped vehicle is "landed" at low thrust and never takes off: no auto-disarm on the stand
            core.params.set("COM_DISARM_LAND", 0.0)
            core.params.set("COM_DISARM_PRFLT", 0.0)
    except (ValueError, TypeError) as e:
        raise ServeError(f"cannot build the vehicle: {e}") from None
    if endpoint is not None:
        ep = endpoint
    else:
        try:
            ep = UdpEndpoint(bind, target)
        except EndpointError as e:
            raise ServeError(str(e)) from None
    server = MavServer(
        core, profile, ep, sysid=cfg.sysid, compid=cfg.compid, lockstep=cfg.clock == "lockstep",
        log=RateLimitedLog(log_stream), truth=cfg.truth, load_cell=load_cell, pose_loss=cfg.pose_loss, seed=cfg.seed,
        as_px4=cfg.as_px4, world=world, signing=signing,
    )
    return server, ep


def warm_up(profile: Any = None) -> None:
    """Compile (or load from numba's cache) every kernel the vehicle will run -- the frame functions the
    streams use and, on a throwaway core of the same profile, an armed offboard flight frame -- before the
    ready line, so that no command waits on the compiler (a fresh checkout compiles for tens of seconds)."""
    import numpy as np

    if profile is not None:
        from simplant.core import VehicleCore

        core = VehicleCore(profile, seed=0)
        core.advance(2_100_000)  # past the preflight delay
        core.set_position_target([0.0, 0.0, -1.0], None, None, 0.0)
        core.set_mode(6, 0)
        core.arm(force=True)
        for _ in range(3):
            core.set_position_target([0.0, 0.0, -1.0], None, None, 0.0)
            core.advance(10_000)
        core.telemetry_flat() if hasattr(core, "telemetry_flat") else core.estimate()

    from firmware_profiles.frames import (
        euler_to_quat,
        quat_to_euler,
        rotate_frd2ned,
        rotate_ned2frd,
        yaw_from_quat,
    )

    q = np.array([1.0, 0.0, 0.0, 0.0])
    v = np.zeros(3)
    quat_to_euler(q)
    rotate_ned2frd(q, v)
    rotate_frd2ned(q, v)
    euler_to_quat(0.0, 0.0, 0.0)
    yaw_from_quat(q)


def ready_line(cfg: ServeConfig, ep: UdpEndpoint) -> str:
    return (
        f"simplant ready bind={ep.bound} target={ep.target} clock={cfg.clock} profile={cfg.profile} "
        f"sysid={cfg.sysid} speed={cfg.speed:g} period_ms={cfg.lockstep_period_ms}"
        + (" truth=1" if cfg.truth else "") + (" thrust_stand=1" if cfg.thrust_stand else "")
        + (" as_px4=1" if cfg.as_px4 else "")
        + (f" obstacles={len(cfg.obstacles)}" if cfg.obstacles else "") + (f" world={cfg.world}" if cfg.world else "")
        + (" signing=1" if cfg.signing_key is not None else "")
    )


def serve(cfg: ServeConfig, *, stop: Callable[[], bool] | None = None, out: TextIO | None = None,
          install_signals: bool = True) -> int:
    """Run the vehicle until SIGINT/SIGTERM (or ``stop()``); prints the ready line on ``out``."""
    from .clock import run_lockstep, run_realtime

    server, ep = build(cfg)
    warm_up(server.core.profile if hasattr(server.core, "profile") else None)
    # the run loop allocates many short-lived objects and creates no reference cycles of note: move the
    # start-up objects (modules, numba, pymavlink tables) out of the collector's way and collect less often
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 50, 100)
    flag = {"stop": False}

    def _on_signal(signum: int, frame: Any) -> None:
        flag["stop"] = True

    if install_signals:
        signal.signal(signal.SIGTERM, _on_signal)
        signal.signal(signal.SIGINT, _on_signal)

    def _stop() -> bool:
        return flag["stop"] or (stop is not None and stop())

    out = out or sys.stdout
    out.write(ready_line(cfg, ep) + "\n")
    out.flush()
    cpu0 = time.process_time()
    try:
        if cfg.clock == "lockstep":
            st = run_lockstep(server, _stop, period_us=cfg.lockstep_period_ms * 1000)
        else:
            st = run_realtime(server, _stop, speed=cfg.speed)
    finally:
        ep.close()
    rs = server.rx_stats
    sys.stderr.write(
        f"simplant: stopped t={server.core.t_us / 1e6:.3f}s frames={st.frames} wall={st.wall_s:.2f}s "
        f"cpu={time.process_time() - cpu0:.2f}s "
        f"overruns={st.overruns} rx_ok={rs.frames_ok} rx_dropped={rs.dropped} rx_refused={rs.refused} "
        f"(unsigned={rs.unsigned} bad_signature={rs.bad_signature} replayed={rs.replayed}) "
        f"counters={server.counters}\n"
    )
    return 0


__all__ = [
    "DEFAULT_RATES_HZ",
    "Encoder",
    "EndpointError",
    "MavServer",
    "Rx",
    "RxStats",
    "ServeConfig",
    "ServeError",
    "Streams",
    "UdpAddress",
    "UdpEndpoint",
    "build",
    "cstr",
    "parse_datagram",
    "parse_host_port",
    "ready_line",
    "serve",
    "spec",
]
