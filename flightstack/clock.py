"""The control loop's clocks: one loop body, two time sources (issue 4 "Timing").

``now = clock.next_tick()`` starts every tick. :class:`LockstepClock` takes time from
the SITL's SYSTEM_TIME tick markers through the link (HELPERS.md "Lockstep
protocol"): each marker is returned exactly once, in order, ``now =
time_boot_ms / 1000``. :class:`RealTimeClock` schedules absolute deadlines
``t0 + k / rate`` on ``time.monotonic`` (no drift: an overrun does not shift later
ticks), sleeping until shortly before a deadline and spinning the rest, and keeps
each tick's lateness for jitter statistics. :class:`MocapPhaseLock` (real time only)
moves that schedule's phase, slowly and boundedly, to just after the mocap frames'
arrival, so each setpoint uses a frame that is fresh.

Both return times on the link's clock base (sim seconds, or monotonic seconds), so
``link.heartbeat_age(now)`` and the records' ``t`` agree.
"""

from __future__ import annotations

import collections
import math
import os
import select
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np


class TickSource(Protocol):
    """What LockstepClock needs of a link (MavlinkLink and MavsdkLink provide it)."""

    def enable_lockstep(self) -> None: ...

    def wait_tick(
        self, timeout_s: float | None = None, meanwhile: tuple[int, Callable[[], Any]] | None = None
    ) -> int: ...


class Clock(Protocol):
    lockstep: bool

    def next_tick(self, meanwhile: tuple[int, Callable[[], Any]] | None = None) -> float: ...

    def now(self) -> float: ...


class LockstepClock:
    """Sim time from the SITL's tick markers (blocks until the next one)."""

    lockstep = True

    def __init__(self, link: TickSource, timeout_s: float | None = None) -> None:
        self._link = link
        self._timeout_s = timeout_s
        self._now = 0.0
        self.ticks = 0
        link.enable_lockstep()

    def next_tick(self, meanwhile: tuple[int, Callable[[], Any]] | None = None) -> float:
        """Block until the next SYSTEM_TIME marker; return its sim time (s).

        Raises ``LinkError`` when no marker arrives within the link's tick timeout.
        ``meanwhile = (fd, work)``: ``work()`` whenever ``fd`` turns readable during
        the wait (the mocap frames the SITL sends ahead of their tick).
        """
        ms = self._link.wait_tick(self._timeout_s, meanwhile)
        self._now = ms / 1000.0
        self.ticks += 1
        return self._now

    def now(self) -> float:
        return self._now


def request_realtime_priority(priority: int = 50) -> bool:
    """Ask for SCHED_FIFO for this process (as PX4 on Linux runs its loops).

    On a loaded machine it is what keeps the 100 Hz deadlines: without it the loop
    waits behind other processes for whole scheduler slices. Needs root or
    CAP_SYS_NICE (or an rtprio limit); returns False, and changes nothing, otherwise.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError, PermissionError):
        return False
    return True


class RealTimeClock:
    """Drift-free ``rate_hz`` ticks on ``time.monotonic``.

    ``spin_s``: the last part of each wait is a busy spin, because ``time.sleep``
    overshoots by tens to hundreds of microseconds. A tick that starts more than one
    period late skips the missed deadlines (counted in ``overruns``), so the phase of
    the schedule is kept and no burst of catch-up ticks follows.
    """

    lockstep = False

    def __init__(self, rate_hz: float, spin_s: float = 0.0005, keep: int = 100_000) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz = {rate_hz!r} must be a positive number")
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.spin_s = spin_s
        self._keep = keep
        self._t0: float | None = None
        self._k = 0
        self.ticks = 0
        self.overruns = 0
        self.last_deadline: float | None = None  # scheduled start of the latest tick
        self.last_late = 0.0  # lateness of the latest tick start (s)
        self.shifted_s = 0.0  # total schedule shift by shift() (s)
        self.lateness: list[float] = []  # actual start - deadline, per tick (s)

    @property
    def t0(self) -> float | None:
        """Monotonic time of the first tick (the schedule's origin)."""
        return self._t0

    def now(self) -> float:
        return time.monotonic()

    def next_tick(self, meanwhile: tuple[int, Callable[[], Any]] | None = None) -> float:
        """Wait for the next deadline; return the monotonic time the tick started.

        ``meanwhile = (fd, work)``: ``work()`` whenever ``fd`` turns readable in the
        final spin (the mocap socket: a frame that comes in the last ``spin_s`` before
        the deadline -- the very frame the phase lock puts there -- is taken on arrival,
        its receive time true, not at the tick's start).
        """
        if self._t0 is None:
            self._t0 = time.monotonic()
            self.last_deadline = self._t0
            self.ticks = 1
            self._record(0.0)
            return self._t0
        self._k += 1
        deadline = self._t0 + self._k * self.period
        remaining = deadline - time.monotonic()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        if meanwhile is None:
            while True:
                now = time.monotonic()
                if now >= deadline:
                    break
        else:
            fds, work = [meanwhile[0]], meanwhile[1]
            select_ = select.select
            while True:
                now = time.monotonic()
                if now >= deadline:
                    break
                if select_(fds, [], [], 0.0)[0]:
                    work()
        late = now - deadline
        self.last_deadline = deadline
        if late > self.period:
            skipped = int(late / self.period)
            self._k += skipped
            self.overruns += skipped
        self.ticks += 1
        self._record(late)
        return now

    def hold_until(self, after_start_s: float) -> bool:
        """Spin until ``after_start_s`` past the latest tick's scheduled start (a fixed
        phase for what the tick sends, ``[timing] send_phase_s``); False, at once, if
        that time has passed."""
        if self.last_deadline is None:
            return False
        t = self.last_deadline + after_start_s
        if time.monotonic() >= t:
            return False
        while time.monotonic() < t:
            pass
        return True

    def shift(self, delta_s: float) -> None:
        """Move every later deadline by ``delta_s`` (phase adjustment, see MocapPhaseLock)."""
        if self._t0 is not None:
            self._t0 += delta_s
            self.shifted_s += delta_s

    def _record(self, late: float) -> None:
        self.last_late = late
        if len(self.lateness) < self._keep:
            self.lateness.append(late)

    def jitter_stats(self) -> dict[str, float]:
        """Lateness of tick starts against their deadlines, in milliseconds."""
        if not self.lateness:
            return {"ticks": 0}
        ms = np.asarray(self.lateness) * 1000.0
        return {
            "ticks": float(len(ms)),
            "mean_ms": float(ms.mean()),
            "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()),
            "overruns": float(self.overruns),
        }


#: frame intervals whose median is the phase lock's frame period before it smooths
_FIRST_INTERVALS = 9


class MocapPhaseLock:
    """Keep real-time ticks just after a mocap frame arrives (issue 4: frame to setpoint).

    With a free-running 100 Hz schedule and 200 Hz frames, the newest frame is on
    average a quarter period old when a tick starts, and up to half a period. This
    phase-locked loop nudges the tick schedule (``RealTimeClock.shift``) so each tick
    starts ``lag_s`` after a frame's arrival: the error is the time from the newest
    frame's arrival to the tick's deadline less ``lag_s``, folded into one frame
    period (whichever frame is nearest), and each tick corrects ``gain`` of it, by at
    most ``max_step_s`` -- so the setpoint period changes by no more than that, and
    the schedule stays absolute (drift-free against the mocap clock, which is the
    one that matters in a mocap lab). It locks only when the tick period is a whole
    number of frame periods; ticks that start late (a stall) are ignored.

    The first correction once locked (``acquire``) takes the whole error at once: from
    the schedule's random start phase, up to half a frame period at ``max_step_s`` a
    tick left the first ~15 ticks' setpoints on a frame up to 5 ms old (the stream
    before OFFBOARD, where one longer or shorter setpoint period does no harm).

    ``adapt``: ``lag_s`` is the most the lag may be; the lag in use is the frames' own
    jitter (the spread of ``t_receive`` less capture time over the last
    ``ADAPT_FRAMES`` frames the ticks wait for, to its ``ADAPT_QUANTILE``) plus
    ``ADAPT_MARGIN_S``, at
    least ``ADAPT_MIN_S``: punctual frames (a quiet LAN, the SITL on a quiet host) are
    used that much sooner, jittery ones keep the configured margin. The loop passes
    the time a frame is in its estimate as ``t_receive``, so the lag covers the
    update too. Re-judged every ``ADAPT_FRAMES`` / 2 frames; the lock moves the
    schedule to a new lag gradually.
    """

    #: frames whose arrival jitter sets the adapted lag
    ADAPT_FRAMES = 400
    #: the share of frames that arrive within the adapted lag
    ADAPT_QUANTILE = 0.99
    ADAPT_MARGIN_S = 0.0001
    ADAPT_MIN_S = 0.0002

    def __init__(
        self,
        tick_period_s: float,
        lag_s: float = 0.0007,
        gain: float = 0.2,
        max_step_s: float = 0.0002,
        acquire: bool = True,
        adapt: bool = False,
    ) -> None:
        self.tick_period_s = tick_period_s
        self.lag_s = lag_s
        self.lag_max_s = lag_s
        self.adapt = adapt
        self._delays: collections.deque[float] = collections.deque(maxlen=self.ADAPT_FRAMES)
        self._since_adapt = 0
        self._deadline: float | None = None  # the latest tick's, from correction()
        self.gain = gain
        self.max_step_s = max_step_s
        self.frame_period_s: float | None = None
        self._prev: tuple[int, float] | None = None  # (frame number, capture time)
        self._acquiring = acquire
        # the first intervals' median, before the smoothing takes over: one odd first
        # interval (3.8 ms of 5 at a real-time start) kept the smoothed period outside
        # the 2 % that lock for ~25 ticks, their setpoints on frames up to 2.5 ms old
        self._first_intervals: list[float] | None = []

    def frame(self, frame_number: int, t_capture: float, t_receive: float | None = None) -> None:
        """A received frame: refines the frame period from the capture stamps (and,
        ``adapt``, the lag from its receive time)."""
        if self.adapt and t_receive is not None and self._ticks_frame(t_receive):
            self._adapt(t_receive - t_capture)
        prev, self._prev = self._prev, (frame_number, t_capture)
        if prev is None or not 1 <= frame_number - prev[0] <= 5:
            return
        dt = (t_capture - prev[1]) / (frame_number - prev[0])
        if not 1e-4 < dt < 0.1:
            return
        first = self._first_intervals
        if first is not None:
            first.append(dt)
            self.frame_period_s = sorted(first)[len(first) // 2]
            if len(first) >= _FIRST_INTERVALS:
                self._first_intervals = None
            return
        fp = self.frame_period_s
        self.frame_period_s = fp + 0.05 * (dt - fp)

    def _ticks_frame(self, t: float) -> bool:
        """A frame taken within a quarter frame period of a deadline: one a tick waits
        for (the lag is for those; the others come between ticks, to a loop asleep in
        select, whose wake-up is no matter)."""
        deadline, fp = self._deadline, self.frame_period_s
        if deadline is None or fp is None:
            return False
        since = (t - deadline) % self.tick_period_s
        return since < 0.25 * fp or since > self.tick_period_s - 0.25 * fp

    def _adapt(self, delay: float) -> None:
        delays = self._delays
        delays.append(delay)
        self._since_adapt += 1
        if self._since_adapt < self.ADAPT_FRAMES // 2 or len(delays) < self.ADAPT_FRAMES // 2:
            return
        self._since_adapt = 0
        d = sorted(delays)  # ~30 us, twice a second at 200 Hz
        spread = d[int(self.ADAPT_QUANTILE * (len(d) - 1))] - d[0]
        self.lag_s = min(self.lag_max_s, max(self.ADAPT_MIN_S, spread + self.ADAPT_MARGIN_S))

    def locks(self) -> bool:
        """True when the tick period is (within 2 %) a whole number of frame periods."""
        fp = self.frame_period_s
        if fp is None:
            return False
        ratio = self.tick_period_s / fp
        return round(ratio) >= 1 and abs(ratio - round(ratio)) < 0.02 * ratio

    def frame_missing(self, deadline: float, newest_arrival: float | None) -> bool:
        """Locked, and the frame this tick was put after (due ``lag_s`` before its
        deadline) has not arrived: the newest one is older than half a frame period
        before it."""
        if not self.locks():
            return False
        if newest_arrival is None:
            return True
        assert self.frame_period_s is not None
        return newest_arrival < deadline - self.lag_s - 0.5 * self.frame_period_s

    def correction(self, deadline: float, last_arrival: float, late_s: float) -> float:
        """The schedule shift (s) for this tick; 0 while unlocked or after a late start."""
        self._deadline = deadline
        if not self.locks() or late_s > 0.001:
            return 0.0
        fp = self.frame_period_s
        assert fp is not None
        e = deadline - last_arrival - self.lag_s
        e = (e + 0.5 * fp) % fp - 0.5 * fp
        if self._acquiring:
            self._acquiring = False
            return -e
        step = self.max_step_s  # plain floats: np.clip of a scalar costs ~10 us a tick
        return min(step, max(-step, -self.gain * e))
