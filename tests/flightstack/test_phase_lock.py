"""The real-time loop's phase lock to the mocap frames (flightstack.clock.MocapPhaseLock).

Simulated schedule: frames arrive every frame period (with jitter), the loop's tick
deadlines follow the lock's corrections. Properties: it converges to ``lag_s`` after
an arrival from any starting phase, never moves a deadline by more than
``max_step_s`` per tick, and does nothing when the rates do not divide.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.clock import MocapPhaseLock


def _run(lock, tick_period, frame_period, phase0, ticks, jitter=0.0, seed=0):
    """Deadlines of ``ticks`` ticks; returns (deadline - newest arrival, shifts) per tick."""
    rng = np.random.default_rng(seed)
    t0 = phase0
    shifts, ages = [], []
    frame_k = 0
    for k in range(ticks):
        deadline = t0 + k * tick_period
        # frames up to the deadline (arrival = capture + jitter; the lock sees captures)
        last_arrival = None
        while True:
            arrival = frame_k * frame_period + abs(rng.normal(0.0, jitter))
            if arrival > deadline:
                break
            lock.frame(frame_k, frame_k * frame_period, arrival)
            last_arrival = arrival
            frame_k += 1
        if last_arrival is None:
            continue
        ages.append(deadline - last_arrival)
        d = lock.correction(deadline, last_arrival, late_s=0.0)
        shifts.append(d)
        t0 += d
    return np.array(ages), np.array(shifts)


@settings(max_examples=40, deadline=None)
@given(phase0=st.floats(0.0, 0.02), ratio=st.sampled_from([1, 2, 4]))
def test_lock_converges_to_the_lag_from_any_phase(phase0, ratio):
    tick = 0.01
    lock = MocapPhaseLock(tick, lag_s=0.0007, gain=0.2, max_step_s=0.0002, acquire=False)
    ages, shifts = _run(lock, tick, tick / ratio, phase0 + 0.05, ticks=400)
    assert np.all(np.abs(shifts) <= 0.0002 + 1e-12)
    # the longest way round is half a frame period at 0.2 ms per tick: < 40 ticks
    assert np.allclose(ages[-50:], 0.0007, atol=2e-5)


@settings(max_examples=40, deadline=None)
@given(phase0=st.floats(0.0, 0.02), ratio=st.sampled_from([1, 2, 4]))
def test_the_lock_is_acquired_at_once_and_then_moves_the_period_little(phase0, ratio):
    """The first correction once locked takes the whole error (at most half a frame
    period): from any start phase the ticks are ``lag_s`` after an arrival within a
    tick or two, and after that no correction exceeds ``max_step_s``."""
    tick = 0.01
    lock = MocapPhaseLock(tick, lag_s=0.0007, gain=0.2, max_step_s=0.0002)
    ages, shifts = _run(lock, tick, tick / ratio, phase0 + 0.05, ticks=100)
    first = int(np.flatnonzero(shifts)[0]) if np.any(shifts) else len(shifts)
    assert first <= 1  # locked on the first ticks with two frames behind them
    assert abs(shifts[first]) <= 0.5 * tick / ratio + 1e-12
    assert np.all(np.abs(shifts[first + 1 :]) <= 0.0002 + 1e-12)
    assert np.allclose(ages[first + 1 :], 0.0007, atol=2e-5)


def test_lock_with_arrival_jitter_keeps_frames_fresh_and_the_period_steady():
    tick = 0.01
    lock = MocapPhaseLock(tick, lag_s=0.0007)
    ages, shifts = _run(lock, tick, 0.005, 0.0431, ticks=2000, jitter=0.0001, seed=3)
    settled = ages[100:]
    assert np.percentile(settled, 99) < 0.0012  # against up to 5 ms unlocked
    assert np.percentile(np.abs(shifts[100:]), 99) < 1e-4  # period barely moves


@settings(max_examples=10, deadline=None)
@given(jitter=st.floats(5e-5, 4e-4), seed=st.integers(0, 1000))
def test_a_smaller_gain_keeps_more_of_the_arrival_jitter_out_of_the_period(jitter, seed):
    """Each correction moves one setpoint period, by the gain times a noisy phase error:
    the shifts' spread is proportional to the gain (here 0.05 against 0.2: a quarter),
    while the frame the tick waits for stays as fresh on average (the lag)."""
    tick, runs = 0.01, {}
    for gain in (0.05, 0.2):
        lock = MocapPhaseLock(tick, lag_s=0.0007, gain=gain)
        runs[gain] = _run(lock, tick, 0.005, 0.0431, ticks=1500, jitter=jitter, seed=seed)
    (ages_lo, shifts_lo), (ages_hi, shifts_hi) = runs[0.05], runs[0.2]
    ratio = np.std(shifts_lo[100:]) / np.std(shifts_hi[100:])
    assert 0.15 < ratio < 0.4
    for ages in (ages_lo, ages_hi):  # the lag plus the newest frame's mean lateness
        assert abs(np.mean(ages[100:]) - 0.0007) < 0.5 * jitter + 5e-5


def test_no_lock_when_the_tick_is_not_a_whole_number_of_frames():
    tick = 0.01
    lock = MocapPhaseLock(tick)
    ages, shifts = _run(lock, tick, 0.0043, 0.0, ticks=200)
    assert not lock.locks() and np.all(shifts == 0.0)
    # unlocked, the phase wanders over the whole frame period
    assert ages.max() - ages.min() > 0.003


def test_late_ticks_and_unknown_frame_rate_change_nothing():
    lock = MocapPhaseLock(0.01)
    assert lock.correction(1.0, 0.996, late_s=0.0) == 0.0  # no frames seen yet
    lock.frame(0, 0.0)
    lock.frame(1, 0.005)
    assert lock.locks() and math.isclose(lock.frame_period_s, 0.005)
    assert lock.correction(1.0, 0.996, late_s=0.0) != 0.0
    assert lock.correction(1.0, 0.996, late_s=0.02) == 0.0  # a stalled start
    lock.frame(50, 0.9)  # a jump in frame numbers does not corrupt the period
    assert math.isclose(lock.frame_period_s, 0.005)


@settings(max_examples=60, deadline=None)
@given(arrival=st.floats(-0.02, 0.02), fp=st.sampled_from([0.005, 0.01]))
def test_a_frame_counts_missing_only_when_older_than_half_a_period_before_it_was_due(arrival, fp):
    lock = MocapPhaseLock(0.01, lag_s=0.0007)
    deadline = 1.0
    assert not lock.frame_missing(deadline, None)  # unlocked: never wait
    lock.frame(0, 0.0)
    lock.frame(1, fp)
    due = deadline - 0.0007
    missing = lock.frame_missing(deadline, deadline + arrival)
    assert missing == (deadline + arrival < due - 0.5 * fp)
    assert lock.frame_missing(deadline, None)  # locked, nothing received yet


@settings(max_examples=40, deadline=None)
@given(odd=st.floats(0.001, 0.05), position=st.integers(0, 3))
def test_an_odd_interval_among_the_first_frames_does_not_hold_the_lock_off(odd, position):
    """A real-time start once gave 3.8 ms for the first of 5 ms intervals: the lock
    must still lock (and acquire) within a few frames, on the true period."""
    lock = MocapPhaseLock(0.01)
    t, locked_at = 0.0, None
    for k in range(1, 12):
        t += odd if k - 1 == position else 0.005
        lock.frame(k, t)
        if locked_at is None and lock.locks():
            locked_at = k
    assert locked_at is not None and locked_at <= position + 3
    assert math.isclose(lock.frame_period_s, 0.005, rel_tol=1e-9)
    # and later the period follows the frames smoothly (a real rate change)
    for k in range(12, 400):
        t += 0.0049
        lock.frame(k, t)
    assert math.isclose(lock.frame_period_s, 0.0049, rel_tol=1e-3)


@settings(max_examples=25, deadline=None)
@given(jitter=st.floats(0.0, 0.002), seed=st.integers(0, 1000))
def test_the_adapted_lag_is_the_frames_arrival_jitter_within_the_configured_one(jitter, seed):
    """adapt: punctual frames are used sooner, jittery ones keep the configured margin;
    the lag stays within [ADAPT_MIN_S, lag_s] and ~99 % of frames arrive within it."""
    tick, lag = 0.01, 0.0007
    lock = MocapPhaseLock(tick, lag_s=lag, adapt=True)
    ages, _ = _run(lock, tick, 0.005, 0.0431, ticks=1500, jitter=jitter, seed=seed)
    assert MocapPhaseLock.ADAPT_MIN_S <= lock.lag_s <= lag
    # |N(0, jitter)|: its 99 % quantile is ~2.58 jitter
    q = 2.576 * jitter + MocapPhaseLock.ADAPT_MARGIN_S
    expect = min(lag, max(MocapPhaseLock.ADAPT_MIN_S, q))
    assert abs(lock.lag_s - expect) <= 0.35 * jitter + 2e-5
    if jitter < 1e-4:  # punctual frames: a fresher setpoint than the configured margin
        assert lock.lag_s < 0.5 * lag
        assert np.median(ages[-200:]) < 0.5 * lag


def test_without_adapt_or_receive_times_the_lag_is_the_configured_one():
    tick = 0.01
    fixed = MocapPhaseLock(tick, lag_s=0.0007)
    _run(fixed, tick, 0.005, 0.0431, ticks=600, jitter=0.0)
    assert fixed.lag_s == 0.0007
    adapting = MocapPhaseLock(tick, lag_s=0.0007, adapt=True)
    for k in range(1000):  # frames without a receive time (nothing to judge)
        adapting.frame(k, k * 0.005)
    assert adapting.lag_s == 0.0007


def test_frames_between_ticks_do_not_set_the_adapted_lag():
    """Only the frames a tick waits for count: the ones between ticks reach a loop
    asleep in select, whose wake-up (here 1.5 ms, every one) is no matter."""
    tick, fp = 0.01, 0.005
    lock = MocapPhaseLock(tick, lag_s=0.0007, adapt=True)
    t0 = 0.0431
    frame_k = 0
    for k in range(1500):
        deadline = t0 + k * tick
        last = None
        while frame_k * fp <= deadline - 0.0002:
            late = 0.0015 if frame_k % 2 else 0.00005  # the in-between frames taken late
            lock.frame(frame_k, frame_k * fp, frame_k * fp + late)
            last = frame_k * fp
            frame_k += 1
        if last is not None:
            t0 += lock.correction(deadline, last, late_s=0.0)
    assert lock.locks()
    assert lock.lag_s < 0.0004  # the ticks' own frames: punctual
