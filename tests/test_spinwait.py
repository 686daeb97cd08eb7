"""spinwait: polling waits (real UDP sockets) and the budget that turns polling off
when it does not pay."""

from __future__ import annotations

import socket
import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

import spinwait
from spinwait import PollBudget


def _udp_pair():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    return rx, tx


def test_poll_returns_when_a_datagram_arrives_and_works_meanwhile():
    rx, tx = _udp_pair()
    pieces = []
    timer = threading.Timer(0.03, tx.sendto, (b"frame", rx.getsockname()))
    try:
        t0 = time.monotonic()
        timer.start()
        assert spinwait.poll([rx], t0 + 2.0, lambda: pieces.append(1))
        assert time.monotonic() - t0 >= 0.03 - 1e-3
        assert rx.recv(64) == b"frame"
    finally:
        timer.cancel()
        rx.close()
        tx.close()
    assert pieces  # the work ran in the wait


def test_poll_keeps_its_limit():
    rx, tx = _udp_pair()
    try:
        limit = time.monotonic() + 0.02
        assert not spinwait.poll([rx], limit, lambda: None)
        assert time.monotonic() >= limit
    finally:
        rx.close()
        tx.close()


def _budget(**kw) -> PollBudget:
    b = PollBudget(0.002, **kw)
    if spinwait.available_cpus() < 2:
        pytest.skip("one CPU: polling is always off")
    return b


def test_budget_polls_while_waits_are_answered():
    b = _budget()
    for _ in range(1000):
        assert b.spin_s == 0.002
        b.record(True)
    assert b.pauses == 0


def test_budget_pauses_after_misses_and_tries_again():
    b = _budget(window=20, misses=5, pause=50)
    for _ in range(4):
        b.record(False)
    assert b.spin_s == 0.002  # 4 of 20: still polling
    b.record(False)
    assert b.spin_s == 0.0 and b.pauses == 1
    for _ in range(49):
        b.waited()
        assert b.spin_s == 0.0
    b.waited()
    assert b.spin_s == 0.002  # the pause is over: polling again, with a fresh window
    for _ in range(4):
        b.record(False)
    assert b.spin_s == 0.002


def _pause_length(b: PollBudget) -> int:
    n = 0
    while b.spin_s == 0.0:
        b.waited()
        n += 1
    return n


def test_pauses_back_off_while_misses_go_on_and_start_short_again():
    b = _budget(window=20, misses=5, pause=50, max_pause=300)
    lengths = []
    for _ in range(5):  # every wait misses: each probe of 5 waits ends in a longer pause
        for _ in range(5):
            b.record(False)
        lengths.append(_pause_length(b))
    assert lengths == [50, 100, 200, 300, 300]
    for _ in range(100):  # answered again, for longer than a window ...
        b.record(True)
    for _ in range(5):  # ... so the next run of misses costs a short pause
        b.record(False)
    assert _pause_length(b) == 50


@given(st.lists(st.booleans(), max_size=400))
def test_budget_polls_unless_a_window_had_too_many_misses(outcomes):
    """Whatever the history: polling stops exactly when `misses` of the waits since
    the last pause (at most `window`) missed, and a pause is `pause` times a power of
    two, at most `max_pause`."""
    b = _budget(window=10, misses=3, pause=7, max_pause=56)
    recent: list[bool] = []
    for answered in outcomes:
        assert b.spin_s == 0.002
        b.record(answered)
        recent = (recent + [not answered])[-10:]
        if sum(recent) >= 3:
            n = _pause_length(b)
            assert n in (7, 14, 28, 56)
            recent = []
        else:
            assert b.spin_s == 0.002


def test_one_cpu_never_polls(monkeypatch):
    monkeypatch.setattr(spinwait, "available_cpus", lambda: 1)
    assert PollBudget(0.002).spin_s == 0.0


def test_answers_that_take_long_count_as_misses():
    b = _budget(window=20, misses=5, pause=50, answer_s=0.001)
    for _ in range(4):
        b.record(True, 0.0015)  # answered, but after 1.5 ms of polling
    b.record(True, 0.0002)
    assert b.spin_s == 0.002
    b.record(True, 0.0015)
    assert b.spin_s == 0.0 and b.pauses == 1
