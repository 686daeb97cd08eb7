"""One compiled call per mocap frame and per estimate (``[estimator] jit``).

The vehicle filter's frame (``vehicle.py``: propagate through the command
segments, correct with the vehicle body) and the current pole filter's predict +
update (``pole_ekf.py``), composed from the same SX functions into one CasADi
function per case, so the offboard loop makes one call per frame instead of five
(each ~2-4 us of Python around ~1 us of arithmetic). The gates are evaluated
inside exactly as :class:`~flightstack.estimation.estimator.PoleVehicleEstimator`
applies them (the attached update uses the measured vehicle position if the
vehicle's pose passed its gate, else the vehicle prior); the estimator repeats
each decision on the returned NIS and keeps all bookkeeping (counters, resets,
release, ground) in Python. Cases the functions do not cover (a reset in the
same frame, the release test, a gap of several steps, a missing body) take the
per-filter path, which computes the same numbers in more calls.
"""

from __future__ import annotations

import functools
import operator
from dataclasses import dataclass, fields

import casadi as ca
import numpy as np

from flightstack.estimation.config import EstimatorConfig
from flightstack.estimation.pole_ekf import (
    _CACHE,
    FREE_STEPS,
    _Fast,
    _functions_of,
    _sx_pole_functions,
    attached_predict_symbolic,
    filter_functions_symbolic,
    free_step_symbolic,
    gate_threshold,
)
from flightstack.estimation.vehicle import _NROW, _NS, vehicle_functions_symbolic
from planner.config import PoleConfig, VehicleConfig

# Vehicle segments per fused call: a 5 ms frame spans 1-2 (a command change inside),
# an estimate 30-40 ms ahead up to 5; unused slots still run, so they are few.
# More take the per-filter path.
FRAME_SEGMENTS = 3
ESTIMATE_SEGMENTS = 6
# Each unused slot costs its whole arithmetic (~0.4-1.2 us a call hot, more with
# cold caches), so the intervals of the lockstep loop (a frame: 1 segment; an
# estimate 30 ms ahead: 3) also have calls of exactly that size; an interval takes
# the smallest call it fits, with the same numbers (an inactive slot passes the
# state on unchanged). A free estimate's cost is its pole steps (~18 us): one size.
VARIANTS = {
    "attached": (1, FRAME_SEGMENTS),
    "free": (1, FRAME_SEGMENTS),
    "rest": (1, FRAME_SEGMENTS),
    "attached_estimate": (3, ESTIMATE_SEGMENTS),
    "free_estimate": (ESTIMATE_SEGMENTS,),
    "rest_estimate": (3, ESTIMATE_SEGMENTS),
}


@dataclass(frozen=True)
class FrameFunctions:
    """The compiled frame and estimate steps (:func:`frame_functions`).

    ``attached(s, rows, p_v, q_v, x, P, p_p, q_p)`` and ``free`` / ``rest(s, rows,
    p_v, q_v, x, P, h, p_p, q_p)`` -> ``(s prior, s next, acc, n_meas, x next, P
    next, NIS vehicle, NIS pole, ...)``, then ``gap, F_N / m_p`` (attached) or the
    log-likelihood (free); "next": the update if its gate passes, else the prior.
    ``attached_estimate(s, rows, x, P)`` -> ``(s, acc, acc at the end, x, P, s_p)``.
    """

    attached: ca.Function
    free: ca.Function
    rest: ca.Function
    attached_estimate: ca.Function
    # (s, rows, x, P, h (FREE_STEPS)) -> (s, acc, acc at the end, x, P projected)
    free_estimate: ca.Function
    rest_estimate: ca.Function


def _axis_of(q):
    """:func:`~flightstack.estimation.pole_ekf.axis_of` on SX."""
    q = q / ca.norm_2(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def _rotation_row_major(q):
    """``planner.frames.quat_to_rotmat(q).ravel()`` on SX."""
    q = q / ca.norm_2(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip


@functools.lru_cache(maxsize=8)
def frame_functions_symbolic(
    vehicle: VehicleConfig,
    pole: PoleConfig,
    cfg: EstimatorConfig,
    frame_segments: int = FRAME_SEGMENTS,
    estimate_segments: int = ESTIMATE_SEGMENTS,
) -> FrameFunctions:
    """:class:`FrameFunctions`, not compiled: MX functions calling the filters' own
    (each filter's code once in the compiled library); the frame functions take
    ``frame_segments`` rows, the estimates ``estimate_segments`` (a size other than
    the default named in the function's name: ``frame_attached_s1``)."""
    veh_frame, _ = vehicle_functions_symbolic(vehicle, cfg, frame_segments)
    _, veh_predict = vehicle_functions_symbolic(vehicle, cfg, estimate_segments)
    fns, pf = filter_functions_symbolic(pole, cfg), _sx_pole_functions(pole)
    f_tag = "" if frame_segments == FRAME_SEGMENTS else f"_s{frame_segments}"
    e_tag = "" if estimate_segments == ESTIMATE_SEGMENTS else f"_s{estimate_segments}"
    s, rows = ca.MX.sym("s", _NS), ca.MX.sym("rows", _NROW, frame_segments)
    p_v, q_v, p_p, q_p = (
        ca.MX.sym(n, k) for n, k in (("p_v", 3), ("q_v", 4), ("p_p", 3), ("q_p", 4))
    )
    s_prior, acc, s_post, nis_v = veh_frame(s, rows, p_v, q_v)
    n_meas = _axis_of(q_p)
    hs = rows[0, :].T
    # the vehicle's position as PoleVehicleEstimator.update_mocap takes it
    v_ok = ca.logic_not(nis_v > gate_threshold(cfg.gate_probability, 3))
    p_q = ca.if_else(v_ok, p_v, s_prior[0:3])
    P_prior = ca.reshape(s_prior[7:56], 7, 7)
    P_q = ca.if_else(v_ok, cfg.noise_pos**2 * ca.DM.eye(3), P_prior[0:3, 0:3])
    s_next = ca.if_else(v_ok, s_post, s_prior)
    head = [s_prior, s_next, acc, n_meas]
    gate5 = gate_threshold(cfg.gate_probability, 5)

    xa, Pa = ca.MX.sym("x", 4), ca.MX.sym("P", 4, 4)
    xa_pred, Pa_pred, _alive = attached_predict_symbolic(pole, cfg, frame_segments)(xa, Pa, hs, acc)
    R_d = cfg.noise_pos**2 * ca.DM.eye(3) + P_q
    xa_post, Pa_post, nis_a = fns.att_update(xa_pred, Pa_pred, p_p - p_q, n_meas, R_d)
    gap = ca.norm_2(p_p - pole.L * n_meas - p_q)
    # F_N with the states the estimator has after both gates (thrust_now, normal_force)
    a_ok = ca.logic_not(nis_a > gate5)
    x_a, P_a = ca.if_else(a_ok, xa_post, xa_pred), ca.if_else(a_ok, Pa_post, Pa_pred)
    force = pf.att_force(x_a, _rotation_row_major(s_next[56:60]), s_next[6] * s_next[60])
    attached = ca.Function(
        "frame_attached" + f_tag, [s, rows, p_v, q_v, xa, Pa, p_p, q_p],
        [*head, x_a, P_a, nis_v, nis_a, gap, force],
    )  # fmt: skip

    xf, Pf, h = ca.MX.sym("x", 12), ca.MX.sym("P", 12, 12), ca.MX.sym("h")
    free = []
    for resting in (False, True):
        xf_pred, Pf_pred = free_step_symbolic(pole, cfg, resting)(xf, Pf, h)
        xf_post, Pf_post, nis_f, loglik = fns.free_update(xf_pred, Pf_pred, p_p, n_meas)
        f_ok = ca.logic_not(nis_f > gate5)
        x_f, P_f = ca.if_else(f_ok, xf_post, xf_pred), ca.if_else(f_ok, Pf_post, Pf_pred)
        free.append(
            ca.Function(
                ("frame_rest" if resting else "frame_free") + f_tag,
                [s, rows, p_v, q_v, xf, Pf, h, p_p, q_p],
                [*head, x_f, P_f, nis_v, nis_f, loglik],
            )
        )  # fmt: skip

    rows = ca.MX.sym("rows", _NROW, estimate_segments)
    hs = rows[0, :].T
    s_end, acc, acc_end = veh_predict(s, rows)
    xa_end, Pa_end, _alive = attached_predict_symbolic(pole, cfg, estimate_segments)(
        xa, Pa, hs, acc
    )
    s_p = pf.handover(s_end[0:3], s_end[3:6], xa_end)[0]
    estimate = ca.Function(
        "estimate_attached" + e_tag, [s, rows, xa, Pa], [s_end, acc, acc_end, xa_end, Pa_end, s_p]
    )
    hf = ca.MX.sym("h", FREE_STEPS)
    ahead = []
    for fn in (fns.free_ahead, fns.rest_ahead):
        _s, _P, x_end, P_end = fn(xf, Pf, hf)
        ahead.append(
            ca.Function(
                fn.name().replace("ahead", "estimate") + e_tag, [s, rows, xf, Pf, hf],
                [s_end, acc, acc_end, x_end, P_end],
            )
        )  # fmt: skip
    return FrameFunctions(attached, free[0], free[1], estimate, *ahead)


def layout_of(fn: ca.Function) -> tuple[list[int], list[int]]:
    """The element counts of ``fn``'s inputs and of its outputs (a packed call's layout)."""
    return (
        [fn.numel_in(i) for i in range(fn.n_in())],
        [fn.numel_out(i) for i in range(fn.n_out())],
    )


def _packed(fn: ca.Function) -> ca.Function:
    """``fn`` with one input vector (its inputs' elements in order, column-major) and
    one output vector: the call's Python side then copies two buffers, not twenty."""
    x = ca.MX.sym("in", sum(fn.numel_in(i) for i in range(fn.n_in())))
    args, k = [], 0
    for i in range(fn.n_in()):
        n = fn.numel_in(i)
        args.append(ca.reshape(x[k : k + n], fn.size1_in(i), fn.size2_in(i)))
        k += n
    out = ca.vertcat(*[ca.vec(ca.densify(o)) for o in fn(*args)])
    return ca.Function(fn.name(), [x], [out])


class PackedCall:
    """A compiled :func:`_packed` function called with the original inputs (arrays,
    lists or 1-element sequences); returns flat views of a copy of its outputs, and
    the trailing scalar outputs as floats.

    The flight loop's calls fill the input buffer in place instead: ``inputs[i]`` is
    the flat (column-major) view of input ``i``; then :meth:`run` and :meth:`outputs`
    (what a call returns). One ``np.concatenate`` of many small pieces, lists among
    them, costs more Python than the compiled arithmetic it feeds."""

    def __init__(self, layout: ca.Function | tuple[list[int], list[int]], packed: ca.Function):
        """``layout``: the function ``packed`` was made of, or its :func:`layout_of`."""
        sizes_in, sizes = layout_of(layout) if isinstance(layout, ca.Function) else layout
        self._fast = _Fast(packed)
        self._in = self._fast.args[0]
        self._res = self._fast.res[0]
        ends = np.cumsum(sizes_in).tolist()
        self.inputs = [self._in[a:b] for a, b in zip([0, *ends[:-1]], ends, strict=True)]
        self.run = self._fast._run
        n_vec = len(sizes)
        while n_vec and sizes[n_vec - 1] == 1:
            n_vec -= 1
        ends = np.cumsum(sizes[:n_vec]).tolist()
        slices = [slice(a, b) for a, b in zip([0, *ends[:-1]], ends, strict=True)]
        # one C call cutting the block (itemgetter of one key returns no tuple)
        get = operator.itemgetter(*slices) if len(slices) > 1 else None
        self._views = get or (lambda block: tuple(block[s] for s in slices))
        self._n = ends[-1] if ends else 0

    def __call__(self, *args) -> list:
        np.concatenate(args, out=self._in)
        self._fast._run()
        return self.outputs()

    def outputs(self) -> list:
        """The last run's outputs: flat views of one copy, the trailing scalars as floats."""
        block = self._res.copy()
        return [*self._views(block), *block[self._n :].tolist()]


@functools.lru_cache(maxsize=8)
def frame_functions(
    vehicle: VehicleConfig, pole: PoleConfig, cfg: EstimatorConfig
) -> FrameFunctions:
    """:func:`frame_functions_symbolic`, packed (one input and one output vector,
    see :class:`PackedCall`) and compiled (cached on disk, see ``pole_ekf``)."""
    fns = frame_functions_symbolic(vehicle, pole, cfg)
    return FrameFunctions(
        *_functions_of(
            [_packed(getattr(fns, f.name)) for f in fields(fns)],
            cfg.jit,
            repr((vehicle, pole, cfg)),
        )
    )


def _symbolic_variant(vehicle, pole, cfg, name: str, segments: int) -> ca.Function:
    """Field ``name``, taking ``segments`` rows."""
    est = name.endswith("_estimate")
    sizes = (FRAME_SEGMENTS, segments) if est else (segments, ESTIMATE_SEGMENTS)
    return getattr(frame_functions_symbolic(vehicle, pole, cfg, *sizes), name)


@functools.lru_cache(maxsize=8)
def _variant_functions(
    vehicle: VehicleConfig, pole: PoleConfig, cfg: EstimatorConfig
) -> dict[tuple[str, int], tuple[ca.Function, ca.Function]]:
    """(field, segments) of :data:`VARIANTS` -> (layout, packed and compiled); a start
    that finds them all compiled in the cache builds none of their graphs."""
    keys = [(name, k) for name, ks in VARIANTS.items() for k in ks]
    layouts = {}

    def build() -> list[ca.Function]:
        fns = []
        for name, k in keys:
            fn = _symbolic_variant(vehicle, pole, cfg, name, k)
            layouts[fn.name()] = layout_of(fn)
            fns.append(_packed(fn))
        return fns

    compiled, described = _CACHE.by_label(
        [f"variant_{name}_{k}" for name, k in keys],
        build,
        cfg.jit,
        repr((vehicle, pole, cfg)),
        describe=lambda fn: layouts[fn.name()],
    )
    return {
        key: ((list(d[0]), list(d[1])), c)
        for key, d, c in zip(keys, described, compiled, strict=True)
    }


def frame_calls(
    vehicle: VehicleConfig, pole: PoleConfig, cfg: EstimatorConfig
) -> dict[str, list[PackedCall]]:
    """The :class:`FrameFunctions` as :class:`PackedCall` by field name, each a list
    indexed by the number of segment rows (0 to the most): the smallest call of
    :data:`VARIANTS` that takes them (its own buffers, one per size)."""
    fns = _variant_functions(vehicle, pole, cfg)
    out = {}
    for name, sizes in VARIANTS.items():
        calls = {k: PackedCall(*fns[name, k]) for k in sizes}
        out[name] = [calls[min(k for k in sizes if k >= n)] for n in range(max(sizes) + 1)]
    return out
