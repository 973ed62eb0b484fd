"""Link liveness judged on evidence: an awake clock that discounts this process's own pauses, and the
heartbeat-loss rule (pure: every reading takes ``now_s``, a ``time.monotonic()`` value).

Why: on a VM that freezes for 1-2 s (steal time), or while the event loop is blocked, the wall clock keeps
running although nothing could have been received.  Counting that time as the vehicle's silence declares a
loss that did not happen (a lockstep PX4 SITL also stops its own clock during such a freeze, so its next
heartbeat arrives one period plus the freeze after the last one).

:class:`AwakeClock` is ticked about every ``period_s`` by the session's watchdog task; a gap between ticks
longer than ``period_s + slack_s`` is a pause of this process (or of its event loop), and its excess over one
period is not counted.  A reading first books a gap that is still open, so a timeout that fires right after
a pause, before the next tick, sees the pause too.  :meth:`AwakeClock.awake_at` maps an earlier monotonic
instant (a message's arrival) onto the same scale.

:func:`heartbeat_lost` is the loss rule.
"""

from __future__ import annotations

import math
from collections import deque


class AwakeClock:
    """Monotonic time minus the pauses this process noticed in its own ticking."""

    def __init__(self, now_s: float, *, period_s: float = 0.25, slack_s: float = 0.25) -> None:
        if not (period_s > 0 and slack_s >= 0):
            raise ValueError(f"period_s must be > 0 and slack_s >= 0 (got {period_s}, {slack_s})")
        self.period_s = float(period_s)
        self.slack_s = float(slack_s)
        self._last_tick_s = float(now_s)
        self.paused_s = 0.0
        """Total pause time noticed so far (s)."""
        self.pauses = 0
        self.longest_pause_s = 0.0
        self._booked: deque[tuple[float, float]] = deque([(-math.inf, 0.0)], maxlen=64)
        """(monotonic end of a pause, total paused up to it), oldest first."""

    def _book(self, now_s: float) -> None:
        gap = now_s - self._last_tick_s
        if gap > self.period_s + self.slack_s:
            pause = gap - self.period_s
            self.paused_s += pause
            self.pauses += 1
            self.longest_pause_s = max(self.longest_pause_s, pause)
            self._booked.append((now_s, self.paused_s))
            self._last_tick_s = now_s

    def tick(self, now_s: float) -> None:
        """Called about every ``period_s`` by the owner's periodic task."""
        self._book(now_s)
        self._last_tick_s = now_s

    def awake(self, now_s: float) -> float:
        """``now_s`` minus every pause noticed up to ``now_s`` (including one still open)."""
        self._book(now_s)
        return now_s - self.paused_s

    def awake_at(self, t_s: float) -> float:
        """The awake reading of an earlier instant ``t_s`` (pauses booked after ``t_s`` not subtracted).
        Anything that happened in this process happened outside its pauses, so an event's instant is never
        inside a booked pause."""
        paused = 0.0
        for end_s, total in reversed(self._booked):
            if end_s <= t_s:
                paused = total
                break
        return t_s - paused


def heartbeat_lost(timeout_s: float, awake_now_s: float, heartbeat_awake_s: float | None,
                   message_awake_s: float | None, heartbeat_vehicle_us: int | None,
                   newest_vehicle_us: int | None) -> bool:
    """The vehicle is lost when no heartbeat came for ``timeout_s`` of awake time and either nothing at all
    came for that long, or the vehicle's clock is not known, or the vehicle's own clock also ran more than
    ``timeout_s`` since its last heartbeat (a vehicle still sending stamped messages whose clock stopped --
    a frozen lockstep SITL -- is not lost).  Before the first heartbeat nothing is lost (connecting has its
    own timeout)."""
    if heartbeat_awake_s is None or awake_now_s - heartbeat_awake_s <= timeout_s:
        return False
    if message_awake_s is None or awake_now_s - message_awake_s > timeout_s:
        return True
    if heartbeat_vehicle_us is None or newest_vehicle_us is None:
        return True
    return newest_vehicle_us - heartbeat_vehicle_us > timeout_s * 1e6
