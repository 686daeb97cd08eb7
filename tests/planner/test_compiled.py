"""planner.compiled: CasADi functions compiled once, found again without their C."""

from __future__ import annotations

import casadi as ca
import numpy as np

from planner import compiled
from planner.compiled import CompileCache


def test_a_cached_function_with_a_context_loads_without_generating_c(tmp_path, monkeypatch):
    """The second name (builders' code, signature, configs) finds the library without
    generating its C; another context does not share it; the source-keyed library is
    found again after the code changed, without compiling."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cache = CompileCache(packages=(str(tmp_path),))
    x = ca.SX.sym("x", 3)
    fn = ca.Function("ctx_probe", [x], [ca.sin(x) * x[1]])
    arg = np.array([0.2, -1.3, 0.7])
    first = cache.functions([fn], True, "config A")[0]
    np.testing.assert_allclose(np.asarray(first(arg)).ravel(), np.sin(arg) * arg[1], rtol=1e-15)
    src, lib, alias = cache.library_path(fn, "config A")
    assert src is None and alias is None and lib.name.startswith("ctx_probe-c")

    def no_c(_fn):
        raise AssertionError("C generated although the library is cached")

    with monkeypatch.context() as m:
        m.setattr(compiled, "source", no_c)
        again = cache.functions([fn], True, "config A")[0]
    np.testing.assert_array_equal(np.asarray(again(arg)), np.asarray(first(arg)))
    other = cache.library_path(fn, "config B")
    assert other[0] is not None and other[2] != lib  # another context: its own name
    # the builders' code changed: a new second name, the same source-keyed library
    (tmp_path / "builder.py").write_text("# edited\n")
    compiled.fingerprint.cache_clear()
    src, by_source, alias = cache.library_path(fn, "config A")
    assert src is not None and by_source.exists() and alias is not None and not alias.exists()
    built = []
    monkeypatch.setattr(compiled, "build", lambda *a: built.append(a))
    cache.functions([fn], True, "config A")
    assert built == [] and alias.exists()


def test_other_flags_are_another_library(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    x = ca.SX.sym("x", 2)
    fn = ca.Function("flags_probe", [x], [x * x[0]])
    o1 = CompileCache(cflags=("-O1",)).library_path(fn)[1]
    o2 = CompileCache(cflags=("-O2",)).library_path(fn)[1]
    assert o1 != o2
    f2 = CompileCache(cflags=("-O2",)).function(fn, True)
    np.testing.assert_array_equal(np.asarray(f2([3.0, 2.0])).ravel(), [9.0, 6.0])
    assert o2.exists() and not o1.exists()


def test_labelled_functions_load_without_being_built(tmp_path, monkeypatch):
    """by_label: the first start builds, compiles and labels; the next one loads each
    library with its description and never calls the builder; another context, an
    edit of the builders' code or a damaged description builds again."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cache = CompileCache(packages=(str(tmp_path),))
    calls = []

    def build():
        calls.append(1)
        x = ca.SX.sym("x", 2)
        return [
            ca.Function("lab_a", [x], [x * x[1]]),
            ca.Function("lab_b", [x], [ca.cos(x)]),
        ]

    def describe(fn):
        return [fn.name(), fn.numel_in(0)]

    labels = ["first", "second"]
    fns, infos = cache.by_label(labels, build, True, "ctx", describe)
    assert len(calls) == 1 and infos == [["lab_a", 2], ["lab_b", 2]]
    arg = np.array([0.5, -2.0])
    want = [np.asarray(f(arg)).ravel() for f in fns]
    np.testing.assert_allclose(want[1], np.cos(arg), rtol=1e-15)

    again, infos2 = cache.by_label(labels, build, True, "ctx", describe)
    assert len(calls) == 1 and infos2 == infos  # loaded, not built
    assert [f.name() for f in again] == ["lab_a", "lab_b"]
    for f, w in zip(again, want, strict=True):
        np.testing.assert_array_equal(np.asarray(f(arg)).ravel(), w)

    cache.by_label(labels, build, True, "another ctx", describe)
    assert len(calls) == 2
    # a damaged description: that label is built (and labelled) again, nothing crashes
    meta = cache._labelled_path("second", "ctx").with_suffix(".json")
    meta.write_text("{not json")
    fixed, infos3 = cache.by_label(labels, build, True, "ctx", describe)
    assert len(calls) == 3 and infos3 == infos and meta.read_text().startswith("{")
    np.testing.assert_array_equal(np.asarray(fixed[0](arg)).ravel(), want[0])
    # the builders' code changed: built again
    (tmp_path / "builder.py").write_text("# edited\n")
    compiled.fingerprint.cache_clear()
    cache.by_label(labels, build, True, "ctx", describe)
    assert len(calls) == 4


def test_labelled_functions_without_jit_are_built_each_time(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    x = ca.SX.sym("x")
    made = []

    def build():
        made.append(ca.Function("lab_vm", [x], [2 * x]))
        return made[-1:]

    cache = CompileCache(packages=(str(tmp_path),))
    for _ in range(2):
        (fn,), (info,) = cache.by_label(["vm"], build, False, "ctx")
        assert fn is made[-1] and info is None
    assert len(made) == 2 and not list(tmp_path.rglob("vm-*"))
