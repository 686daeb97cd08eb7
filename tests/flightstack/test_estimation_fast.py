"""The flight loop's lean estimator path against the general one.

The fused calls fill their compiled input buffer in place (``PackedCall.inputs``),
the segment rows are written from per-command templates (``VehicleFilter.rows_into``),
the vehicle's shape and prior are unpacked only when read, and the estimates'
messages convert each array once: each must give exactly what the general code
gives (the rows and the call bit for bit; the estimates to the compiled-vs-numpy
tolerance of ``test_estimation_compiled``).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from test_estimation_sim import mocap_frames, simulate

from flightstack.estimation import FREE, EstimatorConfig, PoleVehicleEstimator
from flightstack.estimation.frame_step import VARIANTS, frame_calls
from flightstack.estimation.pole_ekf import FREE_STEPS
from flightstack.estimation.vehicle import _NROW, InputHistory, VehicleFilter
from planner.config import PoleConfig, VehicleConfig

VEH, POLE = VehicleConfig(), PoleConfig()

# --------------------------------------------------------------------------- segment rows

_time = st.floats(0.0, 0.2, allow_nan=False)
_rate = st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=3, max_size=3)


@settings(max_examples=200, deadline=None)
@example(  # repeated command times (the newest of equal ones is in force), no rates
    commands=[(0.01, 9.0, [0.1, 0, 0]), (0.02, 9.5, [0, 0.2, 0]), (0.02, 9.7, [0, 0, 0.3]),
              (0.02, 9.9, [0.1, 0.1, 0]), (0.03, 10.0, [0, 0, 0])],
    rates=[], t0=0.005, span=0.04, max_step=0.01, segments=6,
)  # fmt: skip
@given(
    commands=st.lists(st.tuples(_time, st.floats(0.0, 20.0), _rate), max_size=12),
    rates=st.lists(st.tuples(_time, _rate), max_size=4),
    t0=_time,
    span=st.floats(1e-6, 0.08),
    max_step=st.sampled_from([0.004, 0.01, 0.02]),
    segments=st.integers(1, 6),
)
def test_rows_into_writes_the_rows(commands, rates, t0, span, max_step, segments):
    """Any command history (repeated times too), with or without telemetry rates:
    the buffer holds ``_rows`` zero-padded, bit for bit; False if they do not fit."""
    inputs = InputHistory()
    for t, a, w in sorted(commands, key=lambda c: c[0]):
        inputs.set_inputs(t, a, w)
    for t, w in sorted(rates, key=lambda r: r[0]):
        inputs.set_rate(t, w)
    vf = VehicleFilter(VEH, EstimatorConfig(max_step=max_step), inputs)
    vf.t = t0
    rows = vf._rows(t0, t0 + span)
    buf = np.full(_NROW * segments, np.nan)
    n = vf.rows_into(buf, t0 + span)
    assert n == (len(rows) // _NROW if len(rows) <= len(buf) else None)
    if n is not None:
        want = np.array(rows + [0.0] * (len(buf) - len(rows)))
        assert want.tobytes() == buf.tobytes()


def test_rows_into_before_any_command_and_without_jit():
    inputs = InputHistory()
    vf = VehicleFilter(VEH, EstimatorConfig(), inputs)
    vf.t = 1.0
    buf = np.full(_NROW * 3, np.nan)
    assert vf.rows_into(buf, 1.025) == 3
    assert np.array_equal(buf, np.array(vf._rows(1.0, 1.025)))
    np.testing.assert_allclose(buf[0::_NROW], [0.01, 0.01, 0.005], rtol=1e-9)
    assert not np.any(buf[5::_NROW])  # no command in force: a zero "has command" flag
    slow = VehicleFilter(VEH, EstimatorConfig(jit=False), inputs)
    slow.t = 1.0
    assert slow.rows_into(buf, 1.025) is None  # the rows only feed compiled calls


# --------------------------------------------------------------------------- packed calls


@pytest.mark.parametrize("name", ["attached", "free", "attached_estimate", "free_estimate"])
def test_packed_call_filled_in_place_is_the_call(name):
    """``inputs`` + ``run`` + ``outputs`` return what calling with the arguments does,
    and the outputs do not change when the buffers are used again."""
    calls = frame_calls(VEH, POLE, EstimatorConfig())
    call = calls[name][-1]
    rng = np.random.default_rng(7)
    for _ in range(5):
        args = [rng.normal(0, 0.3, len(v)) for v in call.inputs]
        args[0][56:60] = [1.0, 0.0, 0.0, 0.0]  # a unit attitude; the rest is any number
        want = call(*args)
        for view, a in zip(call.inputs, args, strict=True):
            view[:] = a
        call.run()
        got = call.outputs()
        call(*[a + 1.0 for a in args])  # the returned arrays are copies
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert np.asarray(g).tobytes() == np.asarray(w).tobytes()


@pytest.mark.parametrize("vectors", [1, 2])
def test_packed_call_of_few_outputs(vectors):
    """One vector output and a scalar (the views cut one by one), or two: the
    function's own outputs, the scalar as a float."""
    import casadi as ca

    from flightstack.estimation.frame_step import PackedCall, _packed

    x, y = ca.SX.sym("x", 3), ca.SX.sym("y")
    exprs = [x * y, ca.vertcat(y, y + 1)][:vectors] + [ca.sum1(x)]
    fn = ca.Function("f", [x, y], exprs)
    call = PackedCall(fn, _packed(fn))
    got = call([1.0, 2.0, 3.0], [0.5])
    want = [np.asarray(o).ravel() for o in fn([1.0, 2.0, 3.0], 0.5)]
    assert len(got) == len(want) == vectors + 1
    for g, w in zip(got[:-1], want[:-1], strict=True):
        assert np.array_equal(g, w)
    assert type(got[-1]) is float and got[-1] == 6.0


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _flight_inputs(name: str, rows: np.ndarray, rng) -> list[np.ndarray]:
    """The inputs of call ``name`` (``FrameFunctions``' order) in a flight-like state,
    the measurements close to it (so the gates pass), with ``rows``."""
    s = np.zeros(65)
    s[0:3], s[3:6], s[6] = [0.1, -0.2, 1.5], rng.normal(0, 0.01, 3), 1.0
    s[7:56] = (np.diag([1e-6] * 3 + [1e-4] * 3 + [1e-4]) + 1e-8).ravel()
    s[56:60], s[60], s[61:64], s[64] = _unit([1.0, *rng.normal(0, 0.05, 3)]), 9.9, [0, 0, 0], 1.0
    s[61:64] = rng.normal(0, 0.3, 3)
    p_v, q_v = s[0:3] + rng.normal(0, 1e-3, 3), _unit(s[56:60] + rng.normal(0, 0.01, 4))
    if name.startswith("attached"):
        x, P = rng.normal(0, 1e-4, 4), np.diag([1e-4, 1e-4, 1e-2, 1e-2])
        p_p, q_p = p_v + [0.0, 0.0, POLE.L], _unit([1.0, *rng.normal(0, 1e-3, 3)])
    else:
        x = np.array([0.1, -0.2, 2.5, *rng.normal(0, 1, 3), *_unit([0.1, 0.0, 1.0]), 0, 0.5, 0])
        x[9:12] -= (x[6:9] @ x[9:12]) * x[6:9]
        P = np.eye(12) * 1e-4
        p_p = x[0:3] + 0.005 * x[3:6] + rng.normal(0, 1e-4, 3)
        q_p = _unit([1.0, 0.0, 0.05, 0.0])  # about the axis x[6:9]
    if name.endswith("estimate"):
        h = [np.full(FREE_STEPS, 0.01)] if not name.startswith("attached") else []
        return [s, rows, x, P.ravel("F"), *h]
    h = [] if name == "attached" else [np.array([0.005])]
    return [s, rows, p_v, q_v, x, P.ravel("F"), *h, p_p, q_p]


@pytest.mark.parametrize("name", list(VARIANTS))
def test_smaller_calls_give_the_same_numbers(name):
    """Every size of one call (``VARIANTS``), on the rows that fit it: the outputs of
    the full-size call, bit for bit (an inactive slot passes the state on)."""
    calls = frame_calls(VEH, POLE, EstimatorConfig())[name]
    full = calls[-1]
    inputs = InputHistory()
    rng = np.random.default_rng(3)
    for k in range(12):
        inputs.set_inputs(0.01 * k, 9.81 + rng.normal(0, 0.1), rng.normal(0, 0.5, 3))
    vf = VehicleFilter(VEH, EstimatorConfig(), inputs)
    vf.t = 0.0302
    for span in (0.001, 0.004, 0.005, 0.009, 0.015, 0.025, 0.03, 0.035, 0.05):
        rows = np.zeros(len(full.inputs[1]))
        n = vf.rows_into(rows, vf.t + span)
        if n is None:
            continue
        small = calls[n]
        for sizes in {len(small.inputs[1]), len(full.inputs[1])}:
            assert sizes >= n * _NROW
        args = _flight_inputs(name, rows, rng)
        want = full(*args)
        got = small(*[rows[: len(v)] if i == 1 else a for i, (v, a) in enumerate(
            zip(small.inputs, args, strict=True))])  # fmt: skip
        if name in ("attached", "free", "rest"):
            tail = 1 if name == "attached" else 0  # (gap, force) or (log-likelihood)
            assert got[-3 - tail] <= 7.81 and got[-2 - tail] <= 11.07  # both gates passed
        # the vehicle's segment accelerations come per slot: the used ones compared
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            g, w = np.asarray(g), np.asarray(w)
            if g.shape != w.shape:
                assert i == (2 if name in ("attached", "free", "rest") else 1)
                g, w = g[: 3 * n], w[: 3 * n]
            assert g.tobytes() == w.tobytes(), (name, n, i)


# --------------------------------------------------------------------------- estimator


def _trace(truth, frames, cfg):
    est = PoleVehicleEstimator(VEH, POLE, cfg)
    out, fi = [], 0
    for k, (_tc, a_q, omega) in enumerate(truth.commands):
        now = k * 0.01
        while fi < len(frames) and frames[fi][0] <= now + 1e-9:
            est.update_mocap(frames[fi][1])
            fi += 1
            vf = est.vehicle
            if vf.initialised:
                sh = vf.shape
                out.append(("frame", est.mode, vf.x_prior.copy(), vf.P_prior.copy(),
                            vf.kf.x.copy(), sh.q.copy(), sh.a_eff, sh.w_eff.copy(),
                            sh.commands_in_force, est.last_gap, est.last_normal_force))  # fmt: skip
        v, p = est.estimate(now)
        out.append(("estimate", v, p, v.message().to_dict(), p.message().to_dict()))
        est.set_inputs(now, a_q, omega)
    return est, out


def _close(a, b, what):
    if isinstance(a, float | int | bool | str) or a is None:
        if isinstance(a, float) and isinstance(b, float):
            assert abs(a - b) <= 1e-7 * max(1.0, abs(a)) or (np.isnan(a) and np.isnan(b)), what
        else:
            assert a == b, what
        return
    np.testing.assert_allclose(np.asarray(b, float), np.asarray(a, float), rtol=1e-6, atol=1e-9)


@settings(max_examples=2, deadline=None)  # a whole flight estimated twice each
@given(seed=st.integers(0, 10_000), throw=st.booleans())
def test_estimator_lean_path_is_the_numpy_path(seed, throw):
    """Random flights (drops, outliers): every frame's vehicle prior, state and shape
    (read through the lazy unpacking), every estimate and both messages of each tick
    agree between the compiled lean path and the numpy one."""
    truth = simulate(VEH, POLE, 2.4, throw_at=1.4 if throw else None, seed=seed)
    frames = mocap_frames(truth, drop=0.05, outliers=0.01, seed=seed + 1)
    (ref, a), (fast, b) = (_trace(truth, frames, EstimatorConfig(jit=j)) for j in (False, True))
    assert fast._fused is not None and ref._fused is None
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x[0] == y[0]
        if x[0] == "frame":
            assert x[1] == y[1] and x[8] == y[8]
            for i in (2, 3, 4, 5, 6, 7, 9, 10):
                _close(x[i], y[i], f"frame field {i}")
            continue
        (va, pa, vma, pma), (vb, pb, vmb, pmb) = x[1:], y[1:]
        assert va.valid == vb.valid and pa.valid == pb.valid and pa.mode == pb.mode
        if not (va.valid and pa.valid):
            continue
        for key in vma:
            _close(vma[key], vmb[key], f"vehicle message {key}")
        for key in pma:
            _close(pma[key], pmb[key], f"pole message {key}")
        np.testing.assert_allclose(vb.cov, va.cov, rtol=1e-7, atol=1e-15)
        np.testing.assert_allclose(pb.s_p, pa.s_p, rtol=0, atol=1e-9)
    assert [e.message for e in ref.pop_events()] == [e.message for e in fast.pop_events()]


def test_messages_carry_the_estimate():
    """Each message field is the estimate's own number (attached and free)."""
    truth = simulate(VEH, POLE, 2.4, throw_at=1.4, seed=5)
    est, out = _trace(truth, mocap_frames(truth, seed=6), EstimatorConfig())
    seen = set()
    for rec in out:
        if rec[0] != "estimate":
            continue
        v, p, vm, pm = rec[1:]
        if not v.valid:  # NaN goes to the log as null
            continue
        assert vm["cov_diag"] == [v.cov[i, i] for i in range(7)]
        assert vm["p"] == list(v.p) and vm["q"] == list(v.q) and vm["omega"] == list(v.omega)
        if not p.valid:
            continue
        seen.add(p.mode)
        want = [list(p.p), list(p.v), list(p.n), list(p.omega)]
        assert [pm[k] for k in ("p", "v", "n", "omega")] == want
        assert pm["cov_diag"] == [p.cov[i, i] for i in range(len(p.cov))]
        ab = [pm[k] for k in ("a", "b", "a_dot", "b_dot")]
        assert ab == ([None] * 4 if p.ab is None else list(p.ab))
        assert all(type(x) is float for x in pm["p"] + pm["cov_diag"])
    assert seen == {"attached", FREE}
