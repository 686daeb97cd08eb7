"""When a waiting loop polls instead of sleeping (both sides of the lockstep
protocol, and the real-time loops' ``busy_wait`` options).

A process woken from sleep on a VM runs its next piece of work 2-3x slower (cold
caches) and may wake late; polling for a peer that answers within a fraction of
a millisecond avoids both (lockstep demo on a quiet 2-CPU VM: 8.6x -> 14x). It pays
only while the peer has a CPU of its own: when other work shares the cores, the
poller holds the very CPU its peer is waiting for (the same demo beside two busy
processes: 2-3x slower than sleeping). :class:`PollBudget` tells the two apart
from how the waits end. Depends on nothing of ours: ``sitl`` and ``flightstack``
both use it.
"""

from __future__ import annotations

import collections
import os
import select
import time
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["PIECE_S", "PollBudget", "available_cpus", "poll"]

#: the longest one piece of a polling wait's work may take (one run-log message
#: encoded and written, cold caches): pieces run only while this much time is left
PIECE_S = 0.0002


def available_cpus() -> int:
    """CPUs this process may run on (polling for a peer on the only one would starve it)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def poll(
    fds: Sequence[Any],
    until: float,
    work: Callable[[], Any] | None = None,
    piece_s: float = PIECE_S,
) -> list:
    """Poll ``fds`` until one is readable or monotonic ``until``: the readable ones
    (an empty list, false, at ``until``).

    ``work()`` (one small piece: a run-log message) runs between polls while at
    least ``piece_s`` remains, so it never makes the wait late by more than a poll.
    """
    while True:
        ready = select.select(fds, [], [], 0.0)[0]
        if ready:
            return ready
        remaining = until - time.monotonic()
        if remaining <= 0.0:
            return ready
        if work is not None and remaining > piece_s:
            work()


class PollBudget:
    """How long the next wait may poll before it sleeps.

    ``spin_s`` while the waits are answered quickly, within ``answer_s`` (default
    half of ``spin_s``). When ``misses`` of the last ``window`` waits were not (they
    slept anyway, or polled long: the peer is not getting a CPU of its own), polling
    is off for a pause of ``pause`` waits, then tried again; a pause that follows
    straight on the last one (the next ``window`` waits missed again) lasts twice as
    long, up to ``max_pause``. Off from the start with fewer than 2 CPUs.

    On a quiet machine misses come in short runs (a blocking command, a log chunk
    compressed): those cost one short pause. Beside busy processes nearly every
    wait misses, and the pauses grow until the probing costs little.
    """

    def __init__(
        self,
        spin_s: float,
        window: int = 20,
        misses: int = 10,
        pause: int = 50,
        max_pause: int = 1600,
        answer_s: float | None = None,
    ) -> None:
        self._spin_s = spin_s if available_cpus() >= 2 else 0.0
        self.answer_s = spin_s / 2 if answer_s is None else answer_s
        self.misses = misses
        self.window = window
        self.pause = pause
        self.max_pause = max_pause
        self._next_pause = pause
        self._recent: collections.deque[bool] = collections.deque(maxlen=window)
        self._paused = 0
        self._since_pause = 0  # waits polled since the last pause ended
        self.pauses = 0  # times polling was switched off

    @property
    def spin_s(self) -> float:
        return 0.0 if self._paused else self._spin_s

    def record(self, answered: bool, waited_s: float = 0.0) -> None:
        """The outcome of a wait that polled: answered while polling (after
        ``waited_s`` of it), or not."""
        if self._paused:
            return
        self._since_pause += 1
        self._recent.append(not answered or waited_s > self.answer_s)
        if sum(self._recent) >= self.misses:
            # straight after the last pause: back off further; else start short again
            quick = self.pauses and self._since_pause <= self.window
            self._paused = min(self._next_pause * 2, self.max_pause) if quick else self.pause
            self._next_pause = self._paused
            self.pauses += 1
            self._recent.clear()
            self._since_pause = 0

    def waited(self) -> None:
        """A wait ended without polling: counts down a pause."""
        if self._paused:
            self._paused -= 1
