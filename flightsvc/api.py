"""FlightService: the Python API for offboard mission scripts.

::

    async with FlightService.connect("udp://:14540", profile="crazyflie21") as svc:
        await svc.takeoff(1.0)
        result = await svc.follow("spiral", controller="lqi")
        await svc.land()

    async with FlightService.simulate(profile="quad_1p25kg", clock="lockstep", wind="paper", seed=1,
                                      log="run.mcap") as svc:
        ...

``simulate`` starts simplant as a companion process (``python -m simplant serve ...``) on a free port and
stops it afterwards (it also dies with us: PR_SET_PDEATHSIG).  With ``log=`` everything goes to an MCAP
file: every telemetry message, setpoints, reference, estimate, controller internals, loop timing, events,
poses and the run metadata; the log is flushed at least twice a second and closed on every exit path.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from flightsvc.errors import ConfigError, ConnectionTimeout, FlightServiceError, HeartbeatLost
from flightsvc.link import MavCodec, UdpLink, make_link, parse_url
from flightsvc.offboard import FollowResult, OffboardSession, RunnerConfig
from flightsvc.runner import ControlRunner
from flightsvc.telemetry.recorder import TelemetryRecorder
from flightsvc.vehicle import VehicleSession

__all__ = ["CompanionSimplant", "FlightService", "FollowResult", "RunnerConfig", "fly_once", "load_profile_or_error",
           "make_trajectory_or_error"]


MOTOR_TELEMETRY_HZ = 50.0
"""A simulated flight with the truth channel of a controller that does not command the motors itself (the
PX4 baseline, attitude and rates laws) asks simplant for its motor outputs (SERVO_OUTPUT_RAW) at this rate
(SET_MESSAGE_INTERVAL; default 10 Hz) before following, so that the control-effort metrics see every
controller's motors alike (``analysis.effort``)."""


def versions() -> dict[str, str]:
    out: dict[str, str] = {"python": sys.version.split()[0]}
    for mod in ("flightsvc", "numpy", "scipy", "pymavlink", "mcap", "numba"):
        try:
            from importlib.metadata import version

            out[mod] = version(mod)
        except Exception:
            continue
    return out


def load_profile_or_error(profile: Any) -> Any:
    from firmware_profiles import ProfileError, list_profiles, load_profile
    from firmware_profiles.schema import Profile

    if isinstance(profile, Profile):
        return profile
    try:
        return load_profile(profile)
    except ProfileError as e:
        msg = str(e)
        if "known" not in msg and os.sep not in str(profile):
            msg += f" (known profiles: {', '.join(list_profiles())})"
        raise ConfigError(msg) from None
    except FileNotFoundError:
        raise ConfigError(f"unknown profile {profile!r} (known: {', '.join(list_profiles())})") from None


def make_trajectory_or_error(spec: Any, start_pos_ned_m: Any, duration_s: float | None = None,
                             start_yaw_rad: float = 0.0) -> Any:
    """A trajectory object (``sample(t_s) -> Reference``, ``duration_s``) from a spec string
    ``NAME:key=value,...`` or an object that already is one."""
    if hasattr(spec, "sample") and hasattr(spec, "duration_s"):
        return spec
    try:
        from flightsvc.trajectories import make_trajectory
    except ImportError as e:  # pragma: no cover - until trajectories land
        raise ConfigError(f"trajectories are not available: {e}") from None
    try:
        return make_trajectory(str(spec), start_pos_ned_m, float(start_yaw_rad), duration_s)
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"trajectory {spec!r}: {e}") from None


def initial_state_or_error(spec: Any) -> Any:
    from firmware_profiles.scenario import parse_initial_state
    from firmware_profiles.specs import SpecError

    try:
        return parse_initial_state(spec)
    except SpecError as e:
        raise ConfigError(str(e)) from None


def make_controller_or_error(name: str, profile: Any, params: Mapping[str, Any] | None = None,
                             safety: Any = None, world: Any = None) -> Any:
    """A controller from a spec ``NAME[:key=value,...]`` (or a controller object), wrapped by the safety
    filter ``safety`` (a spec or a filter object) when given.  ``world`` (obstacles,
    ``firmware_profiles.world``) reaches every controller and filter that takes a ``world`` keyword."""
    from flightsvc.control import make_controller, make_safety_filter
    from flightsvc.control.safety import with_safety

    try:
        ctrl = name if hasattr(name, "step") and hasattr(name, "command_kind") else \
            make_controller(str(name), profile, world=world, **dict(params or {}))
        filt = None
        if safety is not None:
            filt = safety if hasattr(safety, "filter") and hasattr(safety, "command_kinds") else \
                make_safety_filter(str(safety), profile, world=world)
        return with_safety(ctrl, filt)
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(str(e)) from None


def make_estimator_or_error(name: Any, profile: Any) -> Any:
    if hasattr(name, "estimate") and hasattr(name, "on_pose"):
        return name
    if name == "vehicle":  # the default: no need to import the filters (filterpy -> scipy.stats takes ~2 s)
        from flightsvc.estimation.vehicle import VehicleEstimator

        return VehicleEstimator()
    from flightsvc.estimation import make_estimator

    try:
        return make_estimator(str(name), profile)
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(str(e)) from None


def control_rate_hz(controller: Any, rate_hz: float | None) -> float:
    """The loop rate: the controller's declared ``rate_hz`` if it has one (a different explicit ``rate_hz``
    is an error), else ``rate_hz``, else 100 Hz."""
    declared = getattr(controller, "rate_hz", None)
    if declared is not None:
        if rate_hz is not None and float(rate_hz) != float(declared):
            raise ConfigError(f"controller {controller.name!r} runs at its declared {float(declared):g} Hz; "
                              f"rate {float(rate_hz):g} Hz asked")
        return float(declared)
    return 100.0 if rate_hz is None else float(rate_hz)


def _set_pdeathsig() -> None:  # pragma: no cover - runs in the child
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: die with the service
    except Exception:
        pass


class CompanionSimplant:
    """A ``simplant serve`` process sending to our UDP port (started after we listen)."""

    def __init__(self, profile: str, port: int, *, clock: str = "lockstep", wind: str | None = None,
                 seed: int = 0, speed: float | None = None, extra_args: tuple[str, ...] = ()) -> None:
        self.args = ["serve", "--profile", profile, "--mavlink", f"udp://127.0.0.1:{port}", "--bind",
                     "127.0.0.1:0", "--clock", clock,
                     "--seed", str(int(seed))]
        if wind:
            self.args += ["--wind", str(wind)]
        if speed is not None:
            self.args += ["--speed", str(speed)]
        self.args += list(extra_args)
        self.proc: subprocess.Popen[bytes] | None = None
        self._stderr: Any = None

    def start(self) -> None:
        root = Path(__file__).resolve().parent.parent
        if (root / "simplant" / "__main__.py").exists():
            cmd = [sys.executable, "-m", "simplant", *self.args]
        else:
            cmd = [sys.executable, "-c", "import sys; from simplant.cli import main; sys.exit(main())", *self.args]
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 -- closed in stop()
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self._stderr, preexec_fn=_set_pdeathsig, env=env)

    def failure(self) -> str | None:
        """If the process has exited: its last stderr line."""
        if self.proc is None or self.proc.poll() is None:
            return None
        return f"simplant exited with status {self.proc.returncode}: {self.stderr_tail() or 'no output'}"

    def stderr_tail(self) -> str:
        if self._stderr is None:
            return ""
        try:
            self._stderr.seek(0)
            lines = [ln for ln in self._stderr.read().decode(errors="replace").splitlines() if ln.strip()]
        except (OSError, ValueError):
            return ""
        return lines[-1].strip() if lines else ""

    def stop(self, timeout_s: float = 3.0) -> None:
        p = self.proc
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout_s)
        if self._stderr is not None:
            with contextlib.suppress(Exception):
                self._stderr.close()
            self._stderr = None


class FlightService:
    """An offboard flight service for one vehicle (see the module doc).  Use ``async with``."""

    def __init__(self, url: str | None, profile: Any, *, clock: str = "realtime", log: str | os.PathLike[str] |
                 None = None, metadata: Mapping[str, Any] | None = None, connect_timeout_s: float = 10.0,
                 companion: CompanionSimplant | None = None, sim_options: Mapping[str, Any] | None = None,
                 calibration: Any = None, heartbeat_timeout_s: float | None = None,
                 log_writer: str = "auto", live: str | None = None, world: Any = None,
                 signing_key: Any = None) -> None:
        if clock not in ("realtime", "lockstep"):
            raise ConfigError(f"clock must be 'realtime' or 'lockstep', got {clock!r}")
        self.profile = load_profile_or_error(profile)
        self.world = _world_or_error(world)
        """The obstacles (``firmware_profiles.world.World``) the controllers, filters and the log know."""
        if url is not None:
            parse_url(url)  # a bad URL fails here, before any I/O
        self.url = url
        self.clock = clock
        self.log_path = Path(log) if log is not None else None
        if self.log_path is not None and not self.log_path.parent.exists():
            raise ConfigError(f"log directory does not exist: {self.log_path.parent}")
        if log_writer not in ("auto", "process", "inline"):
            raise ConfigError(f"log_writer must be 'auto', 'process' or 'inline', got {log_writer!r}")
        if log_writer == "auto":  # measured on 2 CPUs: inline 18.4-19.5x lockstep, process 14.0-15.6x
            log_writer = "process" if (os.cpu_count() or 1) >= 4 and live is None else "inline"
        if live is not None:
            if self.log_path is None:
                raise ConfigError("the live view serves the flight log's messages: give a log path too")
            if log_writer == "process":
                raise ConfigError("the live view mirrors the in-process log writer: use log_writer='inline'")
            from flightsvc.telemetry.live import LiveView

            self.live: LiveView | None = LiveView(live)  # no I/O yet: the server starts in __aenter__
        else:
            self.live = None
        self.log_writer = log_writer
        """``process``: the MCAP log is encoded and written by a child process, off the control loop (the
        choice of ``auto`` with 4 CPUs or more); ``inline``: in this process, after each lockstep grant
        (``auto`` below 4 CPUs, where a fourth busy process costs more than the encoding it takes over)."""
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.signing_key: Any = None
        """MAVLink 2 signing (``signing_key=``: a key file path, 32 bytes or a ``SigningKey``): the service
        signs everything it sends and drops vehicle messages without a valid signature; a simulated vehicle
        gets the same key."""
        self._signing_key_file: str | None = None  # the path the key came from (for the companion)
        if signing_key is not None:
            from firmware_profiles.mavlink_wire.signing import SigningKey, SigningKeyError

            try:
                self.signing_key = SigningKey.coerce(signing_key)
            except SigningKeyError as e:
                raise ConfigError(str(e)) from None
            if isinstance(signing_key, (str, os.PathLike)):
                self._signing_key_file = str(signing_key)
        self._tmp_key_dir: Any = None
        self.connect_timeout_s = connect_timeout_s
        self._sim_options = dict(sim_options or {})
        self.companion = companion
        self.calibration = calibration
        # a companion may stall for seconds while numba compiles its kernels on first use (no heartbeat)
        if heartbeat_timeout_s is None:
            from flightsvc.vehicle import DEFAULT_HEARTBEAT_TIMEOUT_S

            heartbeat_timeout_s = DEFAULT_HEARTBEAT_TIMEOUT_S if url is not None else 15.0
        elif not (math.isfinite(heartbeat_timeout_s) and heartbeat_timeout_s > 0):
            raise ConfigError(f"heartbeat timeout must be a positive number of seconds, got {heartbeat_timeout_s}")
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self._recorder = TelemetryRecorder()
        self.vehicle: VehicleSession | None = None
        self.log: Any = None
        self.results: list[FollowResult] = []
        self._motor_rate_set = False
        self._run_md: dict[str, Any] = {}
        self._watch: asyncio.Task[None] | None = None
        self.sim: Any = None
        """``simulate(link="memory")``: the in-process vehicle (``simplant.server.memory.MemoryVehicle``)."""

    # ------------------------------------------------------------------ constructors
    @classmethod
    def connect(cls, url: str = "udp://:14540", profile: Any = "crazyflie21", *, clock: str = "realtime",
                log: str | os.PathLike[str] | None = None, **kw: Any) -> FlightService:
        """A service for a vehicle at ``url`` (MAVSDK form).  ``clock="lockstep"`` for a lockstep simplant."""
        return cls(url, profile, clock=clock, log=log, **kw)

    @classmethod
    def simulate(cls, profile: Any = "crazyflie21", *, clock: str = "lockstep", wind: str | None = None,
                 seed: int = 0, speed: float | None = None, log: str | os.PathLike[str] | None = None,
                 simplant_args: tuple[str, ...] = (), truth: bool = True, disturbance: str | None = None,
                 link: str = "udp", initial_state: Any = None, uncertainty: str | None = None,
                 world: Any = None, **kw: Any) -> FlightService:
        """A service flying a simulated simplant vehicle.  ``link="udp"``: a companion process it starts
        (and stops after); ``link="memory"``: the same vehicle (server, core, lockstep rule, options) in this
        process, the same MAVLink datagrams over an in-memory link (lockstep only).  ``truth`` asks simplant
        for its exact-state debug channel, logged as ``/truth`` (the analysis then measures the path really
        flown, not the noisy estimate) and, if needed, for the motor outputs at :data:`MOTOR_TELEMETRY_HZ`;
        ``disturbance`` is a simplant disturbance spec; ``simplant_args``
        more ``simplant serve`` options.  ``initial_state`` (a ``firmware_profiles.scenario`` spec or
        ``InitialState``): the vehicle boots armed in flight, held at that state until OFFBOARD (then no
        takeoff: :meth:`follow` starts from it); ``uncertainty`` (``mass=1.1,inertia=0.9/1.1/1``): the true
        plant's mass and inertia are the profile's times these factors (the controllers keep the profile's);
        ``world``: obstacles (a ``World``, a world file, obstacle specs), the same for simplant (``--obstacle``
        each: ground truth, clearances, collisions) and the service."""
        if link not in ("udp", "memory"):
            raise ConfigError(f"link must be 'udp' or 'memory', got {link!r}")
        if link == "memory" and clock != "lockstep":
            raise ConfigError(f"the memory link runs the lockstep clock only, not {clock!r} (use link='udp')")
        kw.setdefault("connect_timeout_s", 60.0)  # the first start compiles numba kernels (tens of s)
        extra = tuple(simplant_args)
        if truth and "--truth" not in extra:
            extra += ("--truth",)
        if disturbance:
            extra += ("--disturbance", str(disturbance))
        init = initial_state_or_error(initial_state)
        if init is not None:
            extra += ("--initial-state", init.spec())
        if uncertainty:
            from simplant.physics.disturbances import DisturbanceError, Uncertainty

            try:
                Uncertainty.parse(str(uncertainty))
            except DisturbanceError as e:
                raise ConfigError(f"uncertainty: {e}") from None
            extra += ("--uncertainty", str(uncertainty))
        w = _world_or_error(world)
        for spec in w.specs():
            extra += ("--obstacle", spec)
        svc = cls(None, profile, clock=clock, log=log, world=w,
                  sim_options={"wind": wind, "seed": seed, "speed": speed, "extra_args": extra,
                               "disturbance": disturbance, "link": link,
                               "motor_telemetry_hz": MOTOR_TELEMETRY_HZ if truth else None},
                  **kw)
        return svc

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> FlightService:
        try:
            await self._open()
        except BaseException:
            await self._close()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self._close()

    async def _open(self) -> None:
        memory = self.url is None and self._sim_options.get("link") == "memory"
        md = {"profile": self.profile.name, "clock": self.clock, "versions": versions(),
              "connect": self.url or ("simplant in-process (memory link)" if memory else "simplant companion")}
        if self.url is None:
            md["disturbance"] = self._sim_options.get("wind") or self._sim_options.get("disturbance") or "none"
            md["seed"] = self._sim_options.get("seed", 0)
        if self.world:
            md["world"] = self.world.as_dict()
        md.update(self.metadata)
        self._run_md = md
        if self.log_path is not None:
            from flightsvc.telemetry import McapLogWriter
            from flightsvc.telemetry.log_process import ProcessLogWriter

            try:
                opener = ProcessLogWriter if self.log_writer == "process" else McapLogWriter
                self.log = opener.open(self.log_path, md)
            except OSError as e:
                raise ConfigError(f"cannot write log {self.log_path}: {e.strerror or e}") from None
            if self.live is not None:
                self.live.start()
                self.log.add_sink(self.live.publish)
        if memory:
            await self._open_memory()
        elif self.url is None:
            link = UdpLink(parse_url("udpin://127.0.0.1:0"), MavCodec())
            await link.open()
            addr = link.local_address
            assert addr is not None
            self.companion = self._companion(addr[1])
            self.companion.start()
            self.vehicle = VehicleSession(link, clock=self.clock, connect_timeout_s=self.connect_timeout_s,
                                          heartbeat_timeout_s=self.heartbeat_timeout_s,
                                          signing_key=self.signing_key)
            opener = asyncio.create_task(self.vehicle.open())
            while not opener.done():
                await asyncio.wait({opener}, timeout=0.2)
                fail = self.companion.failure()
                if fail is not None and not opener.done():
                    opener.cancel()
                    with contextlib.suppress(BaseException):
                        await opener
                    raise FlightServiceError(fail)
            try:
                opener.result()
            except ConnectionTimeout:
                fail = self.companion.failure() or self.companion.stderr_tail()
                raise ConnectionTimeout(f"the simplant companion did not answer within "
                                        f"{self.connect_timeout_s:.0f} s{': ' + fail if fail else ''}") from None
        else:
            link = make_link(self.url, MavCodec())
            self.vehicle = VehicleSession(link, clock=self.clock, connect_timeout_s=self.connect_timeout_s,
                                          heartbeat_timeout_s=self.heartbeat_timeout_s,
                                          signing_key=self.signing_key)
            await self.vehicle.open()
        if self.log is not None:
            tap = self._forward_messages if self.log_writer == "process" else self._log_messages
            self.vehicle.add_batch_tap(tap)  # logged after the frame's setpoint
        if self.companion is not None:
            self._watch = asyncio.create_task(self._watch_companion(), name="companion-watch")
        md["vehicle"] = {"sysid": self.vehicle.target_system, "compid": self.vehicle.target_component,
                         "autopilot": self.vehicle.autopilot, "simplant": self.vehicle.is_simplant}

    def _companion(self, port: int) -> CompanionSimplant:
        o = self._sim_options
        extra = tuple(o.get("extra_args", ()))
        if self.signing_key is not None and port:  # the simulated vehicle gets our key (from a 0600 file)
            extra = ("--signing-key", self._companion_key_file(), *extra)
        return CompanionSimplant(self.profile.path or self.profile.name, port, clock=self.clock,
                                 wind=o.get("wind"), seed=int(o.get("seed") or 0),
                                 speed=o.get("speed"), extra_args=extra)

    def _companion_key_file(self) -> str:
        """The key file for the companion: the one given, else the key written to a private temporary one."""
        if self._signing_key_file is not None:
            return self._signing_key_file
        from firmware_profiles.mavlink_wire.signing import write_key_file

        self._tmp_key_dir = tempfile.TemporaryDirectory(prefix="flightsvc-key-")
        return str(write_key_file(Path(self._tmp_key_dir.name) / "signing.key", self.signing_key))

    async def _open_memory(self) -> None:
        """The vehicle ``simplant serve`` would run with the companion's arguments, in this process."""
        from flightsvc.link.memory import MemoryLink
        from simplant.cli import memory_vehicle
        from simplant.server import ServeError

        args = self._companion(0).args
        try:
            self.sim = memory_vehicle(args[1:])  # without "serve"
        except ServeError as e:
            raise ConfigError(f"simplant: {e}") from None
        if self.signing_key is not None and self.sim.config.signing_key is None:
            self.sim.config = dataclasses.replace(self.sim.config, signing_key=self.signing_key)
        link = MemoryLink(self.sim, MavCodec())
        self.vehicle = VehicleSession(link, clock=self.clock, connect_timeout_s=self.connect_timeout_s,
                                      heartbeat_timeout_s=self.heartbeat_timeout_s, signing_key=self.signing_key)
        try:
            await self.vehicle.open()
        except ServeError as e:
            raise ConfigError(f"simplant: {e}") from None

    async def _watch_companion(self) -> None:
        assert self.companion is not None
        while True:
            await asyncio.sleep(0.2)
            fail = self.companion.failure()
            if fail is not None:
                if self.vehicle is not None:
                    self.vehicle.abort(FlightServiceError(fail))
                return

    async def _close(self) -> None:
        if self._watch is not None:
            self._watch.cancel()
            with contextlib.suppress(BaseException):
                await self._watch
        try:
            if self.vehicle is not None:
                with contextlib.suppress(Exception):
                    await self.vehicle.close()
        finally:
            try:
                if self.companion is not None:
                    self.companion.stop()
                if self._tmp_key_dir is not None:
                    self._tmp_key_dir.cleanup()
                    self._tmp_key_dir = None
            finally:
                if self.log is not None:
                    with contextlib.suppress(Exception):
                        self.log.close()
                if self.live is not None:
                    with contextlib.suppress(Exception):
                        self.live.stop()

    def _log_messages(self, batch: list[tuple[Any, int | None]]) -> None:
        """The in-process log's batch tap: every telemetry message of a datagram (a lockstep frame) as
        ``/mavlink/<TYPE>`` records (+ ``/truth``), written in one go after the frame's setpoint is out."""
        now = self.vehicle.vehicle_t_us  # type: ignore[union-attr]
        self.log.write_many(self._recorder.records(  # type: ignore[union-attr]
            (m, now if t is None else t) for m, t in batch))

    def _forward_messages(self, batch: list[tuple[Any, int | None]]) -> None:
        """The log process's batch tap: the datagram's accepted frames and their times, one packet."""
        self.log.write_telemetry(batch, self.vehicle.vehicle_t_us)  # type: ignore[union-attr]

    def _event(self, kind: str, text: str = "") -> None:
        if self.log is not None and self.vehicle is not None:
            self.log.event(self.vehicle.vehicle_t_us, kind, text)

    def _require(self) -> VehicleSession:
        if self.vehicle is None:
            raise FlightServiceError("the service is not connected (use 'async with')")
        return self.vehicle

    # ------------------------------------------------------------------ missions
    async def takeoff(self, alt_m: float = 1.0, **kw: Any) -> None:
        v = self._require()
        self._event("takeoff_start", f"{alt_m:.2f} m")
        try:
            await v.takeoff(alt_m, **kw)
        except FlightServiceError as e:
            self._event("error", f"takeoff: {e}")
            raise

    async def land(self, **kw: Any) -> None:
        v = self._require()
        self._event("land_start", "")
        try:
            await v.land(**kw)
        except FlightServiceError as e:
            self._event("error", f"land: {e}")
            raise
        self._event("landed", "")

    async def hold(self) -> None:
        await self._require().hold()

    async def follow(self, trajectory: Any, controller: Any = "lqi", *, duration_s: float | None = None,
                     rate_hz: float | None = None, estimator: Any = "vehicle",
                     controller_params: Mapping[str, Any] | None = None,
                     config: RunnerConfig | None = None, safety: Any = None, end_effector: str | None = None,
                     planner: str | None = None, ee_target_ned_m: Any = None,
                     arm_path: Any = None) -> FollowResult:
        """Fly ``trajectory`` (a spec ``NAME:key=value,...`` or a trajectory object, started at the current
        position) with ``controller`` (a spec ``lqi:weights=paper`` or an object) in OFFBOARD, then hold;
        returns why it ended.  ``safety``: a safety filter spec (``altitude_band:max_alt_m=1.5``) wrapping
        the controller.  The loop runs at the controller's declared ``rate_hz``, else ``rate_hz`` (100 Hz).
        On a profile with a Delta arm: ``end_effector`` (a trajectory spec, e.g. ``flower``) is flown by the
        end-effector from where it is, with the cooperative planner ``planner`` (``"ep"``: the planner also
        plans the base, ``trajectory`` then only sets the duration; ``"pp"``: the base flies ``trajectory``);
        ``planner="pp"`` without ``end_effector`` holds the end-effector at ``ee_target_ned_m`` (default: where
        it is at the start) while the base flies ``trajectory`` (flightsvc.arm, flightsvc.planning);
        ``arm_path`` (``t_s -> p_E^D``, arm frame, m): the arm follows it, no planner."""
        v = self._require()
        from flightsvc.actuation import ThrustMapping

        ctrl = make_controller_or_error(controller, self.profile, controller_params, safety, self.world)
        est = make_estimator_or_error(estimator, self.profile)
        pos = v.position()
        if pos is None:
            with contextlib.suppress(FlightServiceError):
                await v.wait_for(lambda m: v.position() is not None, 5.0, what="a position")
            pos = v.position()
        if pos is None:
            raise FlightServiceError("no position from the vehicle (LOCAL_POSITION_NED / ODOMETRY)")
        from firmware_profiles.frames import yaw_from_quat

        yaw0 = float(yaw_from_quat(pos.q_frd2ned)) if pos.q_frd2ned is not None else 0.0
        traj = make_trajectory_or_error(trajectory, pos.pos_ned_m, duration_s, yaw0)
        rate = control_rate_hz(ctrl, rate_hz if config is None else None)
        cfg = config or RunnerConfig(rate_hz=rate, duration_s=duration_s)
        if cfg.rate_hz != rate and getattr(ctrl, "rate_hz", None) is not None:
            cfg = dataclasses.replace(cfg, rate_hz=rate)
        runner = ControlRunner(v, ctrl, ThrustMapping(self.profile, self.calibration), est, self.log, cfg.rate_hz,
                               cfg.pose_source)
        if self.log is not None:
            md = dict(self._run_md)
            md.update({"controller": getattr(ctrl, "name", str(controller)),
                       "controller_config": _safe(ctrl.config), "gains": _safe(ctrl.config),
                       "estimator": getattr(est, "name", str(estimator)), "estimator_config": _safe(est.config),
                       "trajectory": trajectory if isinstance(trajectory, str) else getattr(traj, "name", ""),
                       "trajectory_params": _safe(getattr(traj, "params", None)),
                       "duration_s": float(cfg.duration_s if cfg.duration_s is not None else traj.duration_s),
                       "rate_hz": cfg.rate_hz, "thrust_mapping": runner.mapping.source})
            md.update(self.metadata)
            self._run_md = md
            self.log.add_metadata("run", md)
        hz = self._sim_options.get("motor_telemetry_hz") if self.url is None else None
        if hz and getattr(ctrl, "command_kind", "") != "thrust_torques" and not self._motor_rate_set:
            # the motor outputs at a rate the control-effort metrics can use (analysis.effort); a thrust +
            # torques law's own /setpoint u_norm are the motor commands already
            from flightsvc.link import mavlink

            await v.set_message_interval(mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, round(1e6 / hz))
            self._motor_rate_set = True
        link = None
        if end_effector is not None or planner is not None or arm_path is not None:
            from firmware_profiles.specs import SpecError
            from flightsvc.arm import ArmLink, EndEffectorTrajectory

            mode = "path" if arm_path is not None else (planner or "ep")
            if mode not in ("ep", "pp", "path"):
                raise ConfigError(f"planner must be 'ep' or 'pp', got {planner!r}")
            if self.profile.arm is None:
                raise ConfigError(f"profile {self.profile.name} has no Delta arm: no end-effector planning")
            try:
                ee = EndEffectorTrajectory(end_effector) if end_effector is not None else None
                link = ArmLink(v, self.profile, ctrl, mode=mode, ee_trajectory=ee, ee_target_ned_m=ee_target_ned_m,
                               log=self.log, arm_path=arm_path)
            except (ValueError, SpecError) as e:
                raise ConfigError(f"end-effector: {e}") from None
            runner.arm = link
        session = OffboardSession(v, runner, traj, cfg, self.log)
        try:
            result = await session.follow()
        finally:
            if link is not None:
                link.close()
        self.results.append(result)
        if self.log is not None:
            self.log.add_metadata("result", result.as_dict())
        return result


def _world_or_error(world: Any) -> Any:
    """A ``firmware_profiles.world.World`` from a World, a world file, a dict or obstacle specs (ConfigError)."""
    from firmware_profiles.world import WorldError, make_world

    try:
        return make_world(world)
    except WorldError as e:
        raise ConfigError(str(e)) from None


def _safe(f: Any) -> Any:
    try:
        return dict(f()) if callable(f) else f
    except Exception:
        return None


async def fly_once(*, profile: str, controller: str, trajectory: str, log: str | os.PathLike[str],
                   duration_s: float | None = None, wind: str | None = None, seed: int = 0,
                   clock: str = "lockstep", connect: str | None = None, altitude_m: float = 1.0,
                   rate_hz: float | None = None, estimator: str = "vehicle", connect_timeout_s: float = 60.0,
                   land: bool = True, metadata: dict[str, Any] | None = None, disturbance: str | None = None,
                   calibration: str | os.PathLike[str] | None = None,
                   heartbeat_timeout_s: float | None = None, safety: str | None = None,
                   link: str = "udp", initial_state: Any = None, uncertainty: str | None = None,
                   live: str | None = None, world: Any = None, signing_key: Any = None,
                   end_effector: str | None = None, planner: str | None = None,
                   arm_payload_kg: float | None = None) -> Any:
    """One full mission (takeoff, follow, hold, land) into ``log``; returns the FollowResult.  If the
    takeoff or the trajectory fails while the vehicle still answers, it is landed before the error is
    raised (a vehicle is never left hovering by an aborted mission).  With ``initial_state`` the simulated
    vehicle starts in flight at that state and there is no takeoff (``FlightService.simulate``).
    ``signing_key``: MAVLink 2 signing on both sides (:class:`FlightService`).  ``end_effector``,
    ``planner``: the Delta arm's cooperative planning (:meth:`FlightService.follow`); ``arm_payload_kg``: the
    simulated arm's payload (simplant ``--arm-payload-kg``)."""
    cal = None
    if calibration is not None:
        from flightsvc.calibration import Calibration, CalibrationError

        try:
            cal = Calibration.load(calibration)
        except CalibrationError as e:
            raise ConfigError(str(e)) from None
    md = {"trajectory": trajectory, "controller": controller, "disturbance": wind or disturbance or "none",
          "seed": seed, "calibration": str(calibration) if calibration else "profile curve", **(metadata or {})}
    init = initial_state_or_error(initial_state)
    if init is not None or uncertainty:
        if connect:
            raise ConfigError("initial_state and uncertainty are simulator options: not with connect")
        md.update({"initial_state": init.spec() if init is not None else None, "uncertainty": uncertainty})
    if connect:
        svc = FlightService.connect(connect, profile, clock=clock, log=log, metadata=md,
                                    connect_timeout_s=connect_timeout_s, calibration=cal,
                                    heartbeat_timeout_s=heartbeat_timeout_s, live=live, world=world, signing_key=signing_key)
    else:
        svc = FlightService.simulate(profile, clock=clock, wind=wind, seed=seed, log=log, metadata=md,
                                     connect_timeout_s=connect_timeout_s, disturbance=disturbance,
                                     calibration=cal, heartbeat_timeout_s=heartbeat_timeout_s, link=link,
                                     initial_state=init, uncertainty=uncertainty, live=live, world=world, signing_key=signing_key,
                                     simplant_args=() if arm_payload_kg is None else
                                     ("--arm-payload-kg", str(float(arm_payload_kg))))
    async with svc:
        if svc.live is not None:
            print(f"live view: {svc.live.url} (Foxglove: Open connection)", file=sys.stderr, flush=True)
        try:
            if init is None:
                await svc.takeoff(altitude_m)
            result = await svc.follow(trajectory, controller, duration_s=duration_s, rate_hz=rate_hz,
                                      estimator=estimator, safety=safety, end_effector=end_effector,
                                      planner=planner)
        except FlightServiceError as e:
            if land and not isinstance(e, HeartbeatLost) and svc.vehicle is not None and svc.vehicle.armed:
                with contextlib.suppress(FlightServiceError):
                    await svc.land()
            raise
        if land and result.reason != "heartbeat_lost":
            await svc.land()
    return result
