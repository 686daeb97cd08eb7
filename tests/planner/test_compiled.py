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
