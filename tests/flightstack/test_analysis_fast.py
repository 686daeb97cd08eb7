"""The analysis's fast paths give what the plain ones give: column building, the chi-square
gate, plots drawn by forked workers (the same PNG bytes as drawn serially, failures
redrawn), and no matplotlib import when no plot is drawn."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2
from test_analysis import make_run

from flightstack.analysis import analyze_run, build_analysis, load_run
from flightstack.analysis import plots as plots_module
from flightstack.analysis.load import _column_general, _columns, _flatten
from flightstack.analysis.report import load_plan_file
from flightstack.analysis.summary import chi2_ppf

REPO = Path(__file__).resolve().parents[2]
HAS_FORK = plots_module._FORK_SAFE
needs_fork = pytest.mark.skipif(not HAS_FORK, reason="no safe fork() here: plots are serial")


def _reference_columns(rows: list[Any]) -> dict[str, np.ndarray]:
    """Row by row: each row flattened, then one column per key in first-seen order."""
    flat_rows = []
    keys: dict[str, None] = {}
    for row in rows:
        flat: dict[str, Any] = {}
        _flatten(row, "", flat)
        flat_rows.append(flat)
        keys.update(dict.fromkeys(flat))
    return {k: _column_general([r.get(k) for r in flat_rows]) for k in keys}


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind == "f":
        return np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b))
    if a.dtype == object:  # repr: NaN inside lists, 1 against 1.0, True against 1
        return all(repr(x) == repr(y) for x, y in zip(a.tolist(), b.tolist(), strict=True))
    return np.array_equal(a, b)


_SCALARS = (
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=3)
)
_VALUES = st.recursive(
    _SCALARS,
    lambda inner: (
        st.lists(inner, max_size=3)
        | st.dictionaries(st.sampled_from(["a", "b", "c.d"]), inner, max_size=3)
    ),
    max_leaves=8,
)
_KEYS = st.sampled_from(["t", "p", "q", "a", "a.b", "s"])


@st.composite
def _uniform_rows(draw: st.DrawFn) -> list[dict[str, Any]]:
    """Rows like a logged topic's: the same keys everywhere, each field one type family."""
    families = {
        "float": st.floats() | st.none(),
        "int": st.integers(-(2**64), 2**64),
        "number": st.integers(-5, 5) | st.floats(-1, 1) | st.none(),
        "bool": st.booleans(),
        "str": st.text(max_size=3),
        "vec3": st.lists(st.floats() | st.none(), min_size=3, max_size=3),
        "ragged": st.lists(st.floats(), max_size=2),
    }
    names = draw(st.lists(_KEYS, min_size=1, max_size=4, unique=True))
    kinds = [draw(st.sampled_from(sorted(families))) for _ in names]
    nested = draw(st.booleans())
    n = draw(st.integers(1, 6))
    rows = []
    for _ in range(n):
        row: dict[str, Any] = {
            k: draw(families[kind]) for k, kind in zip(names, kinds, strict=True)
        }
        if nested:
            row["stamp"] = {"sec": draw(st.integers(0, 9)), "nsec": draw(st.integers(0, 9))}
        rows.append(row)
    return rows


@settings(max_examples=200, deadline=None)
@given(
    st.one_of(_uniform_rows(), st.lists(st.dictionaries(_KEYS, _VALUES, max_size=4), max_size=5))
)
def test_columns_equal_the_row_by_row_build(rows: list[dict[str, Any]]) -> None:
    expected, got = _reference_columns(rows), _columns(rows)
    assert list(got) == list(expected)  # same fields, same order
    for key in expected:
        assert _same_array(got[key], expected[key]), (key, got[key], expected[key])


def test_columns_of_mixed_types_fall_back_exactly() -> None:
    rows = [
        {"x": 1, "f": True, "v": [1.0, 2.0], "d": {"a": 1}},
        {"x": True, "f": 1, "v": [1.0, None], "d": 3},
        {"x": None, "f": None, "v": [True, 2.0], "d": {"a": 2, "b": "s"}},
    ]
    expected, got = _reference_columns(rows), _columns(rows)
    assert list(got) == list(expected) == ["x", "f", "v", "d.a", "d", "d.b"]
    for key in expected:
        assert _same_array(got[key], expected[key]), key
    assert got["x"].dtype == float and got["f"].dtype == object and got["v"].dtype == object


@given(st.floats(0.0, 1.0), st.integers(1, 60))
def test_chi2_ppf_is_scipy_stats_bit_for_bit(prob: float, dof: int) -> None:
    expected = float(chi2.ppf(prob, dof))
    got = chi2_ppf(prob, dof)
    assert got == expected or (math.isnan(got) and math.isnan(expected))


@pytest.fixture(scope="module")
def analysis(tmp_path_factory):
    run_dir = make_run(tmp_path_factory.mktemp("plots") / "run")
    run, truth = load_run(run_dir / "run.mcap"), load_run(run_dir / "sitl.mcap")
    plan_path = run_dir / "plan.json"
    return build_analysis(run, truth, load_plan_file(plan_path), plan_path, None)


def _drawn(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.glob("*.png"))}


@needs_fork
def test_parallel_plots_equal_serial_ones(analysis, tmp_path: Path) -> None:
    serial = plots_module.make_plots(analysis, tmp_path / "serial", workers=1)
    parallel = plots_module.make_plots(analysis, tmp_path / "parallel", workers=3)
    assert parallel == serial
    assert list(parallel) == list(plots_module.PLOTS)
    # (the synthetic pole stays where it was released: no catch point to predict)
    assert all(v["status"] == "ok" for k, v in serial.items() if k != "prediction.png")
    assert _drawn(tmp_path / "parallel") == _drawn(tmp_path / "serial")  # byte for byte
    assert len(_drawn(tmp_path / "serial")) == len(plots_module.PLOTS)


@pytest.fixture
def few_plots(monkeypatch: pytest.MonkeyPatch) -> None:
    """Three of the plots: enough for the tests of who draws and what fails (the
    parallel-equals-serial test above draws them all); each full set costs seconds."""
    keep = ("nis.png", "xz_path.png", "timing.png")
    monkeypatch.setattr(plots_module, "PLOTS", {k: plots_module.PLOTS[k] for k in keep})


@needs_fork
@pytest.mark.parametrize("failure", ["raise", "die"])
def test_a_failing_worker_leaves_the_plot_to_the_parent(
    analysis, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, failure: str, few_plots
) -> None:
    """A plot that raises in a worker, or a worker that dies (BrokenProcessPool), is
    drawn by the parent: the same statuses and files as the serial path."""
    parent = os.getpid()
    title, fn = plots_module.PLOTS["nis.png"]

    def flaky(a, path: Path) -> str:
        if os.getpid() != parent:
            if failure == "die":
                os._exit(3)
            raise RuntimeError("only in a worker")
        return fn(a, path)

    monkeypatch.setitem(plots_module.PLOTS, "nis.png", (title, flaky))
    serial = plots_module.make_plots(analysis, tmp_path / "serial", workers=1)
    parallel = plots_module.make_plots(analysis, tmp_path / "parallel", workers=2)
    assert parallel == serial
    assert _drawn(tmp_path / "parallel") == _drawn(tmp_path / "serial")


def test_errors_of_a_plot_surface_as_in_the_serial_path(
    analysis, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, few_plots
) -> None:
    def broken(a, path: Path) -> str:
        raise ValueError("broken plot")

    monkeypatch.setitem(plots_module.PLOTS, "xz_path.png", ("xz", broken))
    for workers in (1, 2):
        with pytest.raises(ValueError, match="broken plot"):
            plots_module.make_plots(analysis, tmp_path / str(workers), workers=workers)


def test_no_matplotlib_without_plots(tmp_path: Path, few_plots) -> None:
    run_dir = make_run(tmp_path / "run")
    code = (
        "import sys\n"
        "from flightstack.analysis import analyze_run\n"
        f"s = analyze_run({str(run_dir)!r}, plots=False)\n"
        "assert s['plots'] == {} and 'success' in s\n"
        "print('matplotlib' in sys.modules, 'scipy.stats' in sys.modules)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]
    assert not list((run_dir / "report").glob("*.png"))
    with_plots = analyze_run(run_dir)
    assert set(with_plots["plots"]) == set(plots_module.PLOTS)


@settings(max_examples=12, deadline=None)
@given(
    st.lists(st.floats(-1e6, 1e6) | st.just(float("nan")), min_size=1, max_size=80),
    st.sampled_from([None, 0.5]),
)
def test_hist_has_the_bins_of_matplotlibs_hist(values: list[float], alpha: float | None) -> None:
    """The timing plot's step-patch histogram counts what ``ax.hist(..., bins=60)`` counts
    (over a range widened to 1 % of the values' size where they are nearly one value)."""
    import matplotlib.pyplot as plt

    x = np.array(values)
    if np.isnan(x).all():
        return  # ax.hist itself refuses (no finite range)
    finite = x[np.isfinite(x)]
    lo, hi = finite.min(), finite.max()
    size = max(abs(lo), abs(hi), 1e-9)
    fig, (ax_h, ax_s) = plt.subplots(1, 2)
    try:
        counts, edges, _ = ax_h.hist(x, bins=60, color="tab:green", alpha=alpha)
        plots_module._hist(ax_s, x, color="tab:green", alpha=alpha)
        (patch,) = ax_s.patches
        got = patch.get_data()
        if hi - lo >= 0.01 * size:
            assert np.array_equal(got.values, counts) and np.array_equal(got.edges, edges)
        else:
            assert got.edges[0] <= lo and got.edges[-1] >= hi
            assert got.edges[-1] - got.edges[0] >= 0.01 * size * (1 - 1e-9)
            assert got.values.sum() == finite.size
            assert np.array_equal(got.values, np.histogram(finite, bins=got.edges)[0])
        assert patch.get_facecolor() == ax_h.patches[0].get_facecolor()
    finally:
        plt.close(fig)


def test_hist_of_lockstep_periods_has_no_offset_axis() -> None:
    """Lockstep's mocap intervals are 5 ms give or take float rounding: the axis reads
    in plain milliseconds, not "1e-12 + 5"."""
    import matplotlib.pyplot as plt

    x = 5.0 + np.array([0.0, 1e-12, -1e-12, 2e-12] * 50)
    fig, ax = plt.subplots()
    try:
        plots_module._hist(ax, x)
        fig.canvas.draw()
        assert ax.xaxis.get_major_formatter().get_offset() == ""
        labels = [float(t.get_text().replace("\u2212", "-")) for t in ax.get_xticklabels()]
        assert labels and all(4.9 < v < 5.1 for v in labels), labels
    finally:
        plt.close(fig)


@pytest.fixture
def drawn_by(monkeypatch: pytest.MonkeyPatch, few_plots) -> list[int]:
    """The pids that drew each plot, as the parent sees them (a worker's appends stay
    in the worker)."""
    pids: list[int] = []
    for name, (title, fn) in list(plots_module.PLOTS.items()):

        def tracked(a, path: Path, fn=fn) -> str:
            pids.append(os.getpid())
            return fn(a, path)

        monkeypatch.setitem(plots_module.PLOTS, name, (title, tracked))
    return pids


def test_plots_stay_serial_while_other_threads_run(
    analysis, tmp_path: Path, drawn_by: list[int]
) -> None:
    """fork() with another thread alive could inherit a lock held forever: draw here."""
    import threading

    stop = threading.Event()
    thread = threading.Thread(target=stop.wait)
    thread.start()
    try:
        result = plots_module.make_plots(analysis, tmp_path / "threads", workers=2)
    finally:
        stop.set()
        thread.join()
    assert drawn_by == [os.getpid()] * len(plots_module.PLOTS)
    drawn_by.clear()
    assert plots_module.make_plots(analysis, tmp_path / "forked", workers=2) == result
    if HAS_FORK:
        assert drawn_by == []  # every plot drawn by a worker


def test_one_cpu_draws_serially(
    analysis, tmp_path: Path, drawn_by: list[int], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(plots_module, "_usable_cpus", lambda: 1)
    result = plots_module.make_plots(analysis, tmp_path / "one")
    assert drawn_by == [os.getpid()] * len(plots_module.PLOTS)
    assert all(v["status"] == "ok" for v in result.values())
