"""Seeded emulation of a lossy radio link: loss, delay + jitter, duplication, corruption.

One :class:`FaultyDirection` per link and direction. Datagrams enter with the
(sim) time they were sent and leave when due; every decision comes from the
direction's own seeded generator, so under lockstep the same traffic gives the
same faults. Times are whatever clock the caller uses (sim seconds in lockstep).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from sitl.config import LinkDirectionConfig


@dataclass
class LinkStats:
    """What one direction did to its traffic (counts of datagrams)."""

    sent: int = 0
    lost: int = 0
    duplicated: int = 0
    corrupted: int = 0
    delivered: int = 0
    forced_loss: int = 0  # lost while an injected link outage was active


class FaultyDirection:
    """A queue that applies one direction's faults to datagrams, in the caller's time."""

    def __init__(self, config: LinkDirectionConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng
        self._queue: list[tuple[float, int, bytes]] = []
        self._order = 0
        self.outage = False  # an injected total loss (link_loss)
        self.stats = LinkStats()
        c = config
        self._clean = not (c.loss or c.delay_s or c.jitter_s or c.duplicate or c.corrupt)

    @property
    def transparent(self) -> bool:
        """No fault configured and no outage: datagrams may bypass the queue."""
        c = self.config
        return not self.outage and not (
            c.loss or c.delay_s or c.jitter_s or c.duplicate or c.corrupt
        )

    def push(self, data: bytes, t: float) -> None:
        """A datagram sent at time ``t``."""
        self.stats.sent += 1
        if self.outage:
            self.stats.forced_loss += 1
            return
        if self._clean:  # no fault configured: due at once, no random draw (as below)
            self._order += 1
            heapq.heappush(self._queue, (t, self._order, data))
            return
        c = self.config
        if c.loss and self._rng.random() < c.loss:
            self.stats.lost += 1
            return
        copies = 1
        if c.duplicate and self._rng.random() < c.duplicate:
            copies = 2
            self.stats.duplicated += 1
        for _ in range(copies):
            payload = data
            if c.corrupt and data and self._rng.random() < c.corrupt:
                buf = bytearray(data)
                i = int(self._rng.integers(len(buf)))
                buf[i] ^= int(self._rng.integers(1, 256))
                payload = bytes(buf)
                self.stats.corrupted += 1
            delay = c.delay_s
            if c.jitter_s:
                delay = max(0.0, delay + c.jitter_s * float(self._rng.standard_normal()))
            self._order += 1
            heapq.heappush(self._queue, (t + delay, self._order, payload))

    def pop_due(self, t: float) -> list[bytes]:
        """Datagrams due at or before ``t``, in due order."""
        out = []
        q = self._queue
        while q and q[0][0] <= t + 1e-12:
            out.append(heapq.heappop(q)[2])
        self.stats.delivered += len(out)
        return out

    def next_due(self) -> float | None:
        return self._queue[0][0] if self._queue else None

    def __len__(self) -> int:
        return len(self._queue)


class FaultyLink:
    """Both directions of one link: ``up`` (client to vehicle) and ``down``."""

    def __init__(self, up: LinkDirectionConfig, down: LinkDirectionConfig, seed: int, key: tuple):
        ss = np.random.SeedSequence([seed, *key])
        up_ss, down_ss = ss.spawn(2)
        self.up = FaultyDirection(up, np.random.default_rng(up_ss))
        self.down = FaultyDirection(down, np.random.default_rng(down_ss))

    def set_outage(self, on: bool) -> None:
        self.up.outage = on
        self.down.outage = on
