"""The SITL's two clocks: real-time pacing and the lockstep wait.

Real time (``--realtime``): :class:`RealtimePacer` releases each physics step at
``t0 + t_sim`` on the monotonic wall clock, drift-free (deadlines are absolute,
never ``sleep(dt)`` in a row). It sleeps until shortly before the deadline and spins
the last fraction of a millisecond, which is what keeps the step jitter well under
a millisecond on a loaded machine; lateness of every step is recorded.

Lockstep (``--lockstep``, HELPERS.md "Lockstep protocol"): the SITL owns sim time.
After each tick's SYSTEM_TIME marker :meth:`LockstepWaiter.wait` blocks on the
vehicles' sockets until every participating vehicle has answered with a setpoint
for that tick, or until ``lockstep_timeout_s`` of wall time, after which the sim
runs on (and the autopilot's failsafes see the missing setpoints). While it
waits it keeps the NatNet server answering and sends HEARTBEAT once per wall second.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable, Sequence

import numpy as np

import spinwait


class RealtimePacer:
    """Absolute-deadline pacing of sim time on the monotonic clock."""

    def __init__(
        self,
        spin_s: float = 0.0005,
        keep: int = 200_000,
        background: Callable[[], int] | None = None,
    ) -> None:
        self.spin_s = spin_s
        # Work for the polling part of a wait (the truth log's encoding), one small
        # piece per call, and only while a piece cannot make the step late.
        self.background = background
        self._t0: float | None = None
        self._late = np.zeros(keep)
        self._n = 0

    def start(self, sim_t: float) -> None:
        """Sim time ``sim_t`` is now."""
        self._t0 = time.monotonic() - sim_t

    def wall_deadline(self, sim_t: float) -> float:
        assert self._t0 is not None, "start() first"
        return self._t0 + sim_t

    def now(self) -> float:
        """Sim time that the wall clock shows now (ahead of the sim when it runs late)."""
        assert self._t0 is not None, "start() first"
        return time.monotonic() - self._t0

    def remaining(self, sim_t: float) -> float:
        return self.wall_deadline(sim_t) - time.monotonic()

    def wait_until(self, sim_t: float) -> float:
        """Block until wall time reaches sim time ``sim_t``; returns the lateness (s)."""
        deadline = self.wall_deadline(sim_t)
        now = time.monotonic()
        if deadline - now > self.spin_s:
            time.sleep(deadline - now - self.spin_s)
        work = self.background
        while (now := time.monotonic()) < deadline:
            if work is not None and deadline - now > spinwait.PIECE_S:
                work()
        late = now - deadline
        if self._n < len(self._late):
            self._late[self._n] = late
        self._n += 1
        return late

    def lateness(self) -> np.ndarray:
        """Lateness of the recorded steps (s)."""
        return self._late[: min(self._n, len(self._late))].copy()


class LockstepWaiter:
    """Wait, on the wall clock, for the setpoints that answer a tick marker."""

    def __init__(
        self,
        timeout_s: float,
        heartbeat_period_s: float = 1.0,
        idle_period_s: float = 0.005,
        spin_s: float = 0.0,
        background: Callable[[], int] | None = None,
    ) -> None:
        self.timeout_s = timeout_s
        # Poll up to spin_s before sleeping (while polling pays, see spinwait): the
        # client answers in well under a millisecond, and a vCPU that slept comes back
        # with cold caches. ``background()`` (one truth-log message) runs meanwhile.
        self.poll_budget = spinwait.PollBudget(spin_s)
        self.background = background
        self.heartbeat_period_s = heartbeat_period_s
        # NatNet requests while waiting are served this often: a setpoint usually comes first
        self.idle_period_s = idle_period_s
        self._last_idle = 0.0
        self.timeouts = 0
        self.waits = 0
        self.wait_wall_s = 0.0
        self._last_heartbeat = time.monotonic()

    def wait(
        self,
        sockets: Sequence,
        poll: Callable[[], None],
        done: Callable[[], bool],
        idle: Callable[[], None],
        heartbeat: Callable[[], None],
        timeout_s: float | None = None,
    ) -> bool:
        """Until ``done()``; False on timeout. ``poll`` drains the sockets, ``idle`` runs
        at most every ``idle_period_s`` (NatNet requests), ``heartbeat`` once per wall second.

        ``timeout_s=None`` uses the configured timeout; ``math.inf`` waits for ever (the
        start, before any client has spoken).
        """
        t_start = time.monotonic()
        limit = self.timeout_s if timeout_s is None else timeout_s
        self.waits += 1
        budget = self.poll_budget
        spin_s = budget.spin_s
        work = self.background
        polled = answered = False
        t_done = t_start
        try:
            while True:
                poll()
                if done():
                    # answered while polling: polling paid (PollBudget)
                    t_done = time.monotonic()
                    answered = polled and t_done <= t_start + spin_s
                    return True
                now = time.monotonic()
                if now - self._last_heartbeat >= self.heartbeat_period_s:
                    self._last_heartbeat = now
                    heartbeat()
                if now - self._last_idle >= self.idle_period_s:
                    self._last_idle = now
                    idle()
                remaining = t_start + limit - now
                if remaining <= 0:
                    self.timeouts += 1
                    return False
                spin_end = t_start + spin_s
                if now < spin_end:
                    polled = True
                    spinwait.poll(sockets, min(spin_end, t_start + limit), work)
                else:
                    select.select(sockets, [], [], min(remaining, 0.01))
        finally:
            self.wait_wall_s += time.monotonic() - t_start
            if polled:
                budget.record(answered, t_done - t_start)
            else:
                budget.waited()

    def note_heartbeat(self) -> None:
        """A heartbeat went out in the normal course: reset the wall-second timer."""
        self._last_heartbeat = time.monotonic()
