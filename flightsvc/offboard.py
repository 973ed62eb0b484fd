"""OffboardSession: fly a trajectory in PX4's OFFBOARD mode (I/O glue around pure parts).

The control step itself is :class:`flightsvc.runner.ControlRunner` (state -> ``controller.step`` -> setpoint,
stamped ``t_us``; a step that raises or returns non-finite numbers becomes a position hold, event
``fallback``).  The session drives it at a fixed rate, measures the loop period and keeps holding after a
fallback (``controller.reset`` before any resume).

``OffboardSession.follow()`` applies PX4's offboard rules around it:

1. stream hold setpoints for ``prestream_s`` (> 1 s) of vehicle time, then ask for OFFBOARD;
2. once the commander's verdict (PX4's second COMMAND_ACK, or the heartbeat) says OFFBOARD, run the
   controller on the trajectory for its duration, at a fixed rate on absolute deadlines;
3. notice being thrown out (a heartbeat showing another mode: failsafe or a user's mode change, loss of
   heartbeat, disarm) and stop streaming at once;
4. at the end hold the last reference point, switch to AUTO_LOITER and stop streaming;

and returns a :class:`FollowResult` saying why it ended.

Clocks: in ``lockstep`` every tick runs synchronously in the link's receive callback on the vehicle's
end-of-frame marker ``t_k`` and the setpoint stamped ``t_k`` is the grant of the next frame (without a
setpoint -- stream cut -- the runner grants with SYSTEM_TIME), so a run is deterministic.  In ``realtime``
a task follows ``time.monotonic()``: it sleeps to just before each absolute deadline and spins the rest.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_profiles.frames import yaw_from_quat
from flightsvc.control.base import Reference, VehicleState
from flightsvc.link import mavlink
from flightsvc.runner import ControlRunner
from flightsvc.vehicle import (
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_RTL,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    VehicleSession,
    px4_mode_name,
)

GC_GEN0_THRESHOLD = 50_000
"""Allocations between two young-generation collections while a trajectory is flown (CPython's default is
700: at about a thousand short-lived objects per control tick that is a collection or two per tick, a
noticeable share of the service's time in lockstep; docs/architecture.md).  The objects made per tick are acyclic and freed by reference counting;
the collector still runs, just less often."""


@contextlib.contextmanager
def _gc_relaxed() -> Any:
    """Raise the gen-0 threshold to :data:`GC_GEN0_THRESHOLD` for the flight, restore it after."""
    before = gc.get_threshold()
    if before[0] and before[0] < GC_GEN0_THRESHOLD:
        gc.set_threshold(GC_GEN0_THRESHOLD, *before[1:])
    try:
        yield
    finally:
        if gc.get_threshold()[0] == GC_GEN0_THRESHOLD:  # nobody changed it meanwhile
            gc.set_threshold(*before)


@dataclass(frozen=True)
class RunnerConfig:
    rate_hz: float = 100.0
    prestream_s: float = 1.2
    """Setpoints streamed (vehicle time) before asking for OFFBOARD (PX4 wants > 1 s... of a >= 2 Hz stream)."""
    duration_s: float | None = None
    """Trajectory time to fly; None: the trajectory's own duration."""
    mode_timeout_s: float = 3.0
    """Wall time to wait for a mode verdict before giving up."""
    spin_s: float = 0.002
    """Realtime: the last part of each period is busy-waited (asyncio's sleep resolution is ~1 ms)."""
    resume_after_s: float | None = None
    """After a fallback, resume the controller (reset first) after this many seconds of holding; None:
    hold for the rest of the trajectory."""
    stream_cutoff_s: float | None = None
    """Fault injection (tests): stop sending setpoints this many trajectory seconds in, keep granting."""
    set_stream_rates: bool = True
    """Ask the vehicle for the pose messages at the control rate (PX4's defaults are 30-50 Hz)."""
    pose_source: str = "local_position"
    """``local_position`` (LOCAL_POSITION_NED + ATTITUDE_QUATERNION) or ``odometry`` (ODOMETRY)."""


@dataclass(frozen=True)
class FollowResult:
    """How a follow() ended."""

    reason: str
    """``completed``, ``failsafe``, ``mode_change``, ``offboard_refused``, ``heartbeat_lost``, ``disarmed``,
    ``error``."""
    text: str
    mode: str
    """The vehicle's mode at the end."""
    t_start_us: int | None
    t_end_us: int | None
    steps: int
    fallbacks: int
    step_p50_us: float
    step_p99_us: float
    jitter_p99_us: float
    setpoints: int
    wall_s: float = float("nan")
    """Wall (monotonic) seconds from the trajectory start to the end."""
    tick_p50_us: float = float("nan")
    tick_p99_us: float = float("nan")
    """Whole control tick of the active phase (state, reference, step, setpoint, logging): the loop's own
    overhead is ``tick - step``."""
    missed_deadlines: int = 0
    """Realtime loop, active phase: deadlines of the fixed grid that passed without a step (the process or
    its event loop was paused, or a tick overran a whole period); ``steps + missed_deadlines`` deadlines were
    due.  0 in lockstep (every frame is stepped)."""
    longest_gap_us: float = float("nan")
    """Realtime loop, active phase: the longest interval between two consecutive steps (monotonic us)."""

    @property
    def completed(self) -> bool:
        return self.reason == "completed"

    def as_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        d = asdict(self)
        d["completed"] = self.completed
        return d


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    return float(np.percentile(np.asarray(values, float), q))




class OffboardSession:
    """Fly one trajectory in OFFBOARD by PX4's rules (see the module doc)."""

    def __init__(self, vehicle: VehicleSession, runner: ControlRunner, trajectory: Any,
                 config: RunnerConfig | None = None, log: Any = None) -> None:
        self.vehicle = vehicle
        self.runner = runner
        self.trajectory = trajectory
        runner.trajectory = trajectory
        self.config = config or RunnerConfig(rate_hz=1.0 / runner.dt_s)
        self.log = log
        self.duration_s = float(self.config.duration_s if self.config.duration_s is not None
                                else trajectory.duration_s)
        self.period_us = round(1e6 / self.config.rate_hz)
        self.phase = "idle"
        self._done: asyncio.Future[FollowResult] | None = None
        self._mode_fut: asyncio.Future[Any] | None = None
        self._mode_deadline = 0.0
        self._hold_pos: np.ndarray | None = None
        self._hold_yaw = 0.0
        self._t_pre_us = 0
        self._t0_us: int | None = None
        self._t_entry_s = 0.0
        self._hb_at_entry = 0
        self._last_t_us: int | None = None
        self._next_tick_us = 0
        self._fallback_since_us: int | None = None
        self._ref_next: tuple[int, Reference] | None = None  # lockstep: the next tick's reference, prefetched
        self._first_frame_us: int | None = None  # lockstep: the first frame seen (for the frame gap check)
        self._frame_gap_ok = False
        self._ending_since_s = 0.0
        self.error: BaseException | None = None

    # ------------------------------------------------------------------ public
    async def follow(self) -> FollowResult:
        with _gc_relaxed():
            return await self._follow()

    async def _follow(self) -> FollowResult:
        v = self.vehicle
        loop = asyncio.get_running_loop()
        self._done = loop.create_future()
        if self.config.set_stream_rates:
            ids = ((mavlink.MAVLINK_MSG_ID_ODOMETRY,) if self.runner.pose_source == "odometry" else
                   (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION))
            for msg_id in ids:
                with contextlib.suppress(Exception):
                    await v.set_message_interval(msg_id, self.period_us)
        v.add_tap(self.runner.on_message, names=self.runner.needed_msg_names)
        state = self.runner.state(v.vehicle_t_us)
        if state is None:
            with contextlib.suppress(Exception):
                await v.wait_for(lambda m: self.runner.state(v.vehicle_t_us) is not None, 5.0,
                                 what="a position estimate")
            state = self.runner.state(v.vehicle_t_us)
        if state is None:
            v.remove_tap(self.runner.on_message)
            return self._result("error", "no position estimate from the vehicle")
        self._hold_pos = None  # captured at the first tick (deterministic in lockstep)
        self.phase = "prestream"
        self._t_pre_us = v.vehicle_now_us() if v.clock != "lockstep" else (
            v.pending_marker if v.pending_marker is not None else v.vehicle_now_us() + self.period_us)
        task: asyncio.Task[None] | None = None
        try:
            if v.clock == "lockstep":
                v.set_priority(self.runner.needed_msg_ids)  # the step's inputs decoded first
                v.set_drain(True)  # the next frames handled in the same callback
                v.frame_handler = self._on_frame
                pending = v.pending_marker
                if pending is not None:  # the frame we stand on (else the marker still to come) is tick 0
                    self._on_frame(pending)
            else:
                task = asyncio.create_task(self._realtime_loop(), name="control-loop")
            while not self._done.done():
                await asyncio.wait({self._done}, timeout=0.25)
                if not self._done.done() and v.heartbeat_lost:  # no frames come any more (lockstep)
                    self._finish("heartbeat_lost", self._out_text("heartbeat_lost"))
            return self._done.result()
        finally:
            v.set_priority(None)
            v.set_drain(False)
            if v.frame_handler == self._on_frame:  # bound methods: equal, never the same object
                v.frame_handler = None
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            v.remove_tap(self.runner.on_message)
            if self._mode_fut is not None and not self._mode_fut.done():
                self._mode_fut.cancel()

    # ------------------------------------------------------------------ drivers
    def _on_frame(self, t_k_us: int) -> None:
        if not self._frame_gap_ok and not self._check_frame_gap(t_k_us):
            return
        if self._next_tick_us and t_k_us < self._next_tick_us:
            self.vehicle.grant(t_k_us)  # a frame between control ticks (rate below the frame rate)
            return
        self._next_tick_us = t_k_us + self.period_us
        period = float(t_k_us - self._last_t_us) if self._last_t_us is not None else float(self.period_us)
        self._last_t_us = t_k_us
        r = self.runner
        n = len(r.step_us)
        t0 = time.perf_counter_ns()
        try:
            sent = self._tick(t_k_us, period, 0.0)
            if len(r.step_us) != n:
                r.tick_us.append((time.perf_counter_ns() - t0) / 1000.0)
        except Exception as e:  # never leave the vehicle waiting on a grant or the caller on a future
            self.error = e
            self._finish("error", f"{type(e).__name__}: {e}")
            sent = False
        if not sent:
            self.vehicle.grant(t_k_us)
        r.flush_log()
        if self.phase == "active" and self._t0_us is not None:
            # the vehicle computes the next frame now: sample the next tick's reference (a pure function of
            # time, so the same value the tick would compute) off the critical path
            t_next = t_k_us + self.period_us
            t_s = (t_next - self._t0_us) / 1e6
            self._ref_next = None
            if t_s < self.duration_s - 1e-9:
                with contextlib.suppress(Exception):  # a failing trajectory fails in the tick, as before
                    self._ref_next = (t_next, self.trajectory.sample(t_s))

    def _check_frame_gap(self, t_k_us: int) -> bool:
        """At the second lockstep frame: frames further apart than the control period cannot carry the
        controller's rate (each tick is one frame) -- end with an error instead of stepping with the wrong
        dt.  False when the flight was ended."""
        prev = self._first_frame_us
        if prev is None:
            self._first_frame_us = t_k_us
            return True
        self._frame_gap_ok = True
        gap = t_k_us - prev
        if gap > self.period_us:
            self.vehicle.grant(t_k_us)
            self._finish("error", f"control rate {self.config.rate_hz:g} Hz is faster than the vehicle's lockstep "
                         f"frames (every {gap} us); run the vehicle with a shorter lockstep period")
            return False
        return True

    async def _realtime_loop(self) -> None:
        period_s = 1.0 / self.config.rate_hz
        spin = self.config.spin_s
        mono = time.monotonic
        deadline = mono() + period_s
        prev = None
        while self._done is not None and not self._done.done():
            now = mono()
            if deadline - now > spin:
                await asyncio.sleep(deadline - now - spin)
            while mono() < deadline:
                pass
            t = mono()
            jitter_us = (t - deadline) * 1e6
            period_us = (t - prev) * 1e6 if prev is not None else period_s * 1e6
            prev = t
            try:
                r = self.runner
                n = len(r.step_us)
                t0 = time.perf_counter_ns()
                self._tick(self.vehicle.vehicle_now_us(), period_us, jitter_us)
                if len(r.step_us) != n:
                    r.tick_us.append((time.perf_counter_ns() - t0) / 1000.0)
                r.flush_log()
                if self.phase == "active":
                    r.jitter_us.append(jitter_us)
                    # (the first active step's period started before the phase did)
                    if len(r.jitter_us) > 1 and (math.isnan(r.longest_gap_us) or period_us > r.longest_gap_us):
                        r.longest_gap_us = period_us
            except Exception as e:
                self.error = e
                self._finish("error", f"{type(e).__name__}: {e}")
                return
            deadline += period_s
            if deadline < mono():  # overran a whole period (or was paused): skip, keep the grid
                missed = math.ceil((mono() - deadline) / period_s)
                deadline += missed * period_s
                if self.phase == "active":
                    self.runner.missed_deadlines += missed
            await asyncio.sleep(0)

    # ------------------------------------------------------------------ the phase machine
    def _hold(self, t_us: int, state: VehicleState | None = None, period_us: float = 0.0,
              jitter_us: float = 0.0) -> bool:
        assert self._hold_pos is not None
        cmd = ControlRunner.hold_command(self._hold_pos, self._hold_yaw)
        self.runner.send(t_us, cmd)
        if state is not None:
            self.runner.log_tick(t_us, state, None, period_us, jitter_us, 0.0, False)
        return True

    def _thrown_out(self) -> str | None:
        v = self.vehicle
        if v.heartbeat_lost:
            return "heartbeat_lost"
        if v.heartbeats <= self._hb_at_entry + (1 if v.clock == "realtime" else 0):
            return None  # no heartbeat since the switch yet (one sent just before it may still arrive)
        if v.custom_mode is not None and not v.in_mode(PX4_MAIN_OFFBOARD):
            if v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_RTL) or v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND) or \
                    any("failsafe" in t[2].lower() for t in list(v.statustext)[-5:]):
                return "failsafe"
            if v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER) and self._stream_stale():
                return "failsafe"
            return "mode_change"
        if not v.armed:
            return "disarmed"
        return None

    def _stream_stale(self) -> bool:
        """Our last setpoint is older than PX4's default COM_OF_LOSS_T: a hold now is the failsafe."""
        last = self.runner.last_setpoint_t_us
        return last is None or self.vehicle.vehicle_t_us - last > 500_000

    def _tick(self, t_us: int, period_us: float, jitter_us: float) -> bool:
        """One control period; returns True if a setpoint (a lockstep grant) was sent."""
        v = self.vehicle
        r = self.runner
        state = r.state(t_us)
        if self.phase == "prestream":
            if state is None:
                return False
            if self._hold_pos is None:
                self._hold_pos = np.asarray(state.pos_ned_m, float).copy()
                self._hold_yaw = float(yaw_from_quat(state.q_frd2ned))
            self._hold(t_us, state, period_us, jitter_us)
            if t_us - self._t_pre_us >= self.config.prestream_s * 1e6:
                self.phase = "entering"
                self._mode_fut = v.start_set_mode(PX4_MAIN_OFFBOARD)
                self._mode_deadline = time.monotonic() + self.config.mode_timeout_s
            return True
        if self.phase == "entering":
            f = self._mode_fut
            assert f is not None
            if f.done() and not f.cancelled() and f.result().result != mavlink.MAV_RESULT_ACCEPTED:
                from flightsvc.errors import mav_result_name

                self._finish("offboard_refused", f"OFFBOARD refused by the vehicle: "
                             f"{mav_result_name(f.result().result)}")
                return False
            if (f.done() and not f.cancelled()) or v.in_mode(PX4_MAIN_OFFBOARD):
                self.phase = "active"
                self._t0_us = t_us
                self._t_entry_s = time.monotonic()
                self._hb_at_entry = v.heartbeats
                if state is None:
                    self._finish("error", "lost the position estimate")
                    return False
                ref0 = self.trajectory.sample(0.0)
                r.controller.reset(state, ref0)
                if self.log is not None:
                    self.log.event(t_us, "mode_change", "OFFBOARD")
                    self.log.event(t_us, "trajectory_start", f"{getattr(self.trajectory, 'name', '')} "
                                   f"{self.duration_s:.3f} s")
            else:
                if time.monotonic() > self._mode_deadline:
                    self._finish("offboard_refused", "no OFFBOARD verdict from the vehicle in "
                                 f"{self.config.mode_timeout_s:.1f} s")
                    return False
                return self._hold(t_us, state, period_us, jitter_us) if state is not None else False
        if self.phase == "active":
            out = self._thrown_out()
            if out is not None:
                self._finish(out, self._out_text(out))
                return False
            assert self._t0_us is not None
            t_s = (t_us - self._t0_us) / 1e6
            if state is None:
                self._finish("error", "lost the position estimate")
                return False
            if t_s >= self.duration_s - 1e-9:
                ref_end = self.trajectory.sample(self.duration_s)
                self._hold_pos = np.asarray(ref_end.pos_ned_m, float).copy()
                self._hold_yaw = float(ref_end.yaw_rad)
                if self.log is not None:
                    self.log.event(t_us, "trajectory_end", f"{t_s:.3f} s")
                self.phase = "ending"
                self._mode_fut = v.start_set_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
                self._mode_deadline = time.monotonic() + self.config.mode_timeout_s
                return self._hold(t_us, state, period_us, jitter_us)
            pre = self._ref_next
            ref = pre[1] if pre is not None and pre[0] == t_us else self.trajectory.sample(t_s)
            cut = self.config.stream_cutoff_s
            if cut is not None and t_s >= cut:
                r.log_tick(t_us, state, ref, period_us, jitter_us, 0.0, False)
                return False  # fault injection: the stream stops, time still runs
            if self._fallback_since_us is not None:
                resume = self.config.resume_after_s
                if resume is not None and t_us - self._fallback_since_us >= resume * 1e6:
                    r.controller.reset(state, ref)
                    self._fallback_since_us = None
                else:
                    cmd = ControlRunner.hold_command(self._hold_pos, self._hold_yaw)  # type: ignore[arg-type]
                    r.send(t_us, cmd)
                    r.log_tick(t_us, state, ref, period_us, jitter_us, 0.0, True)
                    return True
            if r.arm is not None:  # the arm link (flightsvc.arm): q_d out; in E-P mode the planned base in
                ref = r.arm.on_tick(t_us, t_s, state, ref)
            cmd, fallback, step_us = r.step(t_us, state, ref, t_s)
            if fallback:
                self._fallback_since_us = t_us
                self._hold_pos = np.asarray(state.pos_ned_m, float).copy()
                self._hold_yaw = float(yaw_from_quat(state.q_frd2ned))
                cmd = ControlRunner.hold_command(self._hold_pos, self._hold_yaw)
            r.send(t_us, cmd)
            r.log_tick(t_us, state, ref, period_us, jitter_us, step_us, fallback)
            return True
        if self.phase == "ending":
            f = self._mode_fut
            assert f is not None
            if v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER) or (f.done() and not f.cancelled()):
                ok = v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER) or f.result().result == mavlink.MAV_RESULT_ACCEPTED
                if self.log is not None:
                    self.log.event(t_us, "mode_change", "AUTO_LOITER" if ok else "hold refused")
                    self.log.event(t_us, "completed", "trajectory flown, holding")
                self._finish("completed", "trajectory flown; vehicle holding (AUTO_LOITER)" if ok else
                             "trajectory flown; hold (AUTO_LOITER) refused, vehicle left in OFFBOARD")
                return False
            if time.monotonic() > self._mode_deadline:
                self._finish("completed", "trajectory flown; no verdict on AUTO_LOITER")
                return False
            return self._hold(t_us, state, period_us, jitter_us) if state is not None else False
        return False

    def _out_text(self, reason: str) -> str:
        v = self.vehicle
        if reason == "heartbeat_lost":
            return "vehicle heartbeat lost during the trajectory"
        if reason == "disarmed":
            return "vehicle disarmed during the trajectory"
        last = f" ({v.statustext[-1][2]})" if v.statustext else ""
        return f"thrown out of OFFBOARD: vehicle now in {px4_mode_name(v.custom_mode)}{last}"

    def _finish(self, reason: str, text: str) -> None:
        if self._done is None or self._done.done():
            return
        self.phase = "done"
        v = self.vehicle
        if self._mode_fut is not None and not self._mode_fut.done():
            self._mode_fut.cancel()  # now, not when the coroutine resumes: a pending wait lets time run
        if v.frame_handler == self._on_frame:  # bound methods: equal, never the same object
            v.frame_handler = None  # stop streaming at once
        v.set_drain(False)  # back to the event loop: the follow coroutine resumes now
        t_us = self._last_t_us if self._last_t_us is not None else v.vehicle_t_us
        if self.log is not None and reason != "completed":
            kind = {"failsafe": "failsafe", "mode_change": "mode_change"}.get(reason, "error")
            self.log.event(t_us, kind, text)
        self._done.set_result(self._result(reason, text, t_us))

    def _result(self, reason: str, text: str, t_end_us: int | None = None) -> FollowResult:
        r = self.runner
        mode = "AUTO_LOITER" if reason == "completed" and "holding" in text else px4_mode_name(
            self.vehicle.custom_mode)
        return FollowResult(reason, text, mode, self._t0_us, t_end_us,
                            len(r.step_us), r.fallbacks, _pct(r.step_us, 50), _pct(r.step_us, 99),
                            _pct(r.jitter_us, 99), r.setpoints,
                            time.monotonic() - self._t_entry_s if self._t0_us is not None else float("nan"),
                            _pct(r.tick_us, 50), _pct(r.tick_us, 99), r.missed_deadlines, r.longest_gap_us)
