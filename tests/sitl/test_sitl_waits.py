"""The SITL's waits: LockstepWaiter polls for the setpoint before it sleeps, doing
background work meanwhile, and keeps its timeout (real UDP sockets); RealtimePacer
does background work while it polls the clock and still releases no step early."""

from __future__ import annotations

import socket
import threading
import time

from sitl.clock import LockstepWaiter, RealtimePacer


def _pair() -> tuple[socket.socket, socket.socket]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    return rx, tx


def _wait(waiter: LockstepWaiter, rx: socket.socket, got: list) -> bool:
    def poll() -> None:
        try:
            while True:
                got.append(rx.recv(2048))
        except BlockingIOError:
            pass

    return waiter.wait(
        [rx], poll=poll, done=lambda: bool(got), idle=lambda: None, heartbeat=lambda: None
    )


def test_background_work_runs_while_waiting_and_the_answer_ends_the_wait():
    rx, tx = _pair()
    done: list[float] = []

    def work() -> int:
        if len(done) < 40:
            done.append(time.monotonic())
            return 1
        return 0

    waiter = LockstepWaiter(timeout_s=2.0, spin_s=0.5, background=work)
    sender = threading.Timer(0.05, tx.sendto, (b"setpoint", rx.getsockname()))
    got: list[bytes] = []
    try:
        sender.start()
        assert _wait(waiter, rx, got)
    finally:
        sender.cancel()
        rx.close()
        tx.close()
    assert got == [b"setpoint"]
    if waiter.poll_budget.spin_s > 0:  # a one-CPU machine never polls
        assert len(done) == 40
    assert waiter.timeouts == 0


def test_timeout_holds_while_polling():
    rx, tx = _pair()
    waiter = LockstepWaiter(timeout_s=0.1, spin_s=0.02, background=lambda: 0)
    t0 = time.monotonic()
    try:
        assert not _wait(waiter, rx, [])
    finally:
        rx.close()
        tx.close()
    assert time.monotonic() - t0 >= 0.1
    assert waiter.timeouts == 1


def test_realtime_pacer_works_in_its_polling_and_never_releases_early():
    pieces: list[float] = []

    def work() -> int:
        pieces.append(time.monotonic())
        return 1

    pacer = RealtimePacer(spin_s=0.01, background=work)  # >= the period: never sleeps
    pacer.start(0.0)
    released = []
    for k in range(1, 21):
        pacer.wait_until(k * 0.002)
        released.append(time.monotonic())
    late = pacer.lateness()
    assert len(late) == 20 and (late >= 0.0).all()
    assert all(r >= pacer.wall_deadline(k * 0.002) for k, r in enumerate(released, 1))
    assert len(pieces) > 20  # work ran in the waits, several pieces per step


def test_waits_that_sleep_anyway_switch_polling_off():
    """A client that does not answer within the polling (no CPU for it, or slow)
    makes polling pointless: after 10 such waits of 20 the waiter sleeps at once."""
    rx, tx = _pair()
    waiter = LockstepWaiter(timeout_s=0.005, spin_s=0.002, background=lambda: 0)
    if waiter.poll_budget.spin_s == 0:
        rx.close()
        tx.close()
        return  # one CPU: never polls
    try:
        for _ in range(10):
            assert not _wait(waiter, rx, [])
    finally:
        rx.close()
        tx.close()
    assert waiter.timeouts == 10
    assert waiter.poll_budget.pauses == 1 and waiter.poll_budget.spin_s == 0.0
