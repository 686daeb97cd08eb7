"""CasADi functions compiled by the C compiler once and kept on disk between processes.

The estimator's steps and the SITL's physics steps are CasADi graphs of the
seed's equations; compiled they run 5-10x faster than in CasADi's virtual
machine. Compiling takes 0.5-2 s per function, so each library is kept in the
user's cache directory under the hash of its C source, and a new process loads
it in about a millisecond. Generating the C source only to hash it costs ~0.5 s
per process for the estimator, so every library also gets a second name keyed by
the function's signature, the configs it was built from (``context``) and a
fingerprint of the code that builds it: a start that finds that name generates
no C at all. Building the CasADi graphs themselves (with their common-subexpression
passes) still cost the flight stack ~0.2 s per start, so :meth:`CompileCache.by_label`
also keeps each library under a caller's label with that context and fingerprint: a
start that finds them all loads them and builds nothing. Both ``flightstack`` and
``sitl`` use this (it imports nothing of theirs).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca

log = logging.getLogger(__name__)

#: where a compiled function is: (its C source, if it had to be generated; the
#: library to load; the context's name for it, to be made once that library exists)
Where = tuple[str | None, Path, Path | None]

_LINK_FLAGS = ("-shared", "-fPIC")


def cache_dir() -> Path:
    """Where compiled functions are kept between processes (XDG cache, else the temp dir)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    for d in (
        Path(base) / "pole-acrobatics" / "casadi",
        Path(tempfile.gettempdir()) / "pole-acrobatics-casadi",
    ):
        try:
            d.mkdir(parents=True, exist_ok=True)
            if os.access(d, os.W_OK):
                return d
        except OSError:
            continue
    raise OSError("no writable cache directory for compiled CasADi functions")


def source(fn: ca.Function) -> str:
    """The C source of ``fn`` (what CasADi's own JIT compiles)."""
    cg = ca.CodeGenerator(fn.name() + ".c", {"with_header": False})
    cg.add(fn)
    return cg.dump()


@functools.lru_cache(maxsize=8)
def fingerprint(packages: tuple[str, ...], cflags: tuple[str, ...]) -> str:
    """Hash of everything a compiled function's C code follows from besides its
    configs: the code that builds it (every module of ``packages`` and of ``planner``,
    whose equations it is made of), the compiler flags and the versions of CasADi,
    numpy, scipy and Python."""
    import numpy as np
    import scipy

    h = hashlib.sha256(
        "\0".join(
            [ca.__version__, np.__version__, scipy.__version__, sys.version, *cflags]
        ).encode()
    )
    for package in sorted({*packages, str(Path(__file__).parent)}):
        for path in sorted(Path(package).glob("*.py")):
            h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def signature(fn: ca.Function) -> str:
    """Name, inputs and outputs (names and sparsity) and size of ``fn``'s graph."""
    parts = [fn.name()]
    for i in range(fn.n_in()):
        sp = fn.sparsity_in(i)
        parts.append(f"{fn.name_in(i)}:{sp.size1()}x{sp.size2()}:{sp.nnz()}")
    for i in range(fn.n_out()):
        sp = fn.sparsity_out(i)
        parts.append(f"{fn.name_out(i)}:{sp.size1()}x{sp.size2()}:{sp.nnz()}")
    try:
        parts.append(str(fn.n_instructions()))
    except RuntimeError:  # not every Function kind counts its instructions
        pass
    return "/".join(parts)


def build(cc: str, name: str, src: str, lib: Path, cflags: tuple[str, ...]) -> None:
    """Compile ``src`` into ``lib``."""
    # compile to private names, then rename: parallel processes never see half a file
    d, key = lib.parent, lib.stem.rsplit("-", 1)[1]
    tag = f"{os.getpid()}-{threading.get_ident()}"
    c_file, tmp_lib = d / f"{name}-{key}-{tag}.c", d / f"{name}-{key}-{tag}.so"
    try:
        c_file.write_text(src)
        subprocess.run(
            [cc, *cflags, *_LINK_FLAGS, "-o", str(tmp_lib), str(c_file)],
            check=True, capture_output=True, timeout=120,
        )  # fmt: skip
        os.replace(tmp_lib, lib)
    finally:
        c_file.unlink(missing_ok=True)
        tmp_lib.unlink(missing_ok=True)


def _link(lib: Path, alias: Path) -> None:
    """Give ``lib`` its second name (atomically; a failure only costs the next start-up
    the C generation)."""
    tmp = alias.with_name(f"{alias.stem}-{os.getpid()}-{threading.get_ident()}.so")
    try:
        os.link(lib, tmp)
        os.replace(tmp, alias)
    except OSError:
        tmp.unlink(missing_ok=True)


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


@dataclass(frozen=True)
class CompileCache:
    """Compiled functions built by the code in ``packages`` (directories), with
    ``cflags`` (optimisation; ``-shared -fPIC`` are added)."""

    packages: tuple[str, ...] = ()
    cflags: tuple[str, ...] = ("-O1",)

    def library_path(self, fn: ca.Function, context: str | None = None) -> Where:
        """Where ``fn``'s library is (see :data:`Where`): under the hash of its C source,
        and with a ``context`` (the repr of the configs ``fn`` was built from) also
        under a key of its signature, that context and :func:`fingerprint`. An edit of
        the builders' code then costs the C generation once, and a compilation only if
        the C changed."""
        d = cache_dir()
        alias = None
        if context is not None:
            key = hashlib.sha256(
                "\0".join(
                    [fingerprint(self.packages, self.cflags), signature(fn), context]
                ).encode()
            ).hexdigest()[:16]
            alias = d / f"{fn.name()}-c{key}.so"
            if alias.exists():
                return None, alias, None
        src = source(fn)
        flags = (*self.cflags, *_LINK_FLAGS)
        key = hashlib.sha256("\0".join([src, ca.__version__, *flags]).encode()).hexdigest()[:16]
        return src, d / f"{fn.name()}-{key}.so", alias

    def compiled(self, fn: ca.Function, where: Where | None = None) -> ca.Function:
        """``fn`` from its cached library, compiled into the cache first if need be;
        ``where``: its :meth:`library_path`."""
        src, lib, alias = self.library_path(fn) if where is None else where
        cc = _compiler()
        if cc is None:
            raise OSError("no C compiler (gcc or cc) found")
        if lib.exists():
            try:
                loaded = ca.external(fn.name(), str(lib))
                if alias is not None:
                    _link(lib, alias)
                return loaded
            except RuntimeError:  # a damaged file (disk full, killed mid-copy): build anew
                log.warning("cached %s does not load; compiling it again", lib)
                lib.unlink(missing_ok=True)
                if src is None:  # it was the context's name: build under the source's
                    return self.compiled(fn, self.library_path(fn))
        build(cc, fn.name(), source(fn) if src is None else src, lib, self.cflags)
        loaded = ca.external(fn.name(), str(lib))
        if alias is not None:
            _link(lib, alias)
        return loaded

    def function(
        self, fn: ca.Function, jit: bool, context: str | None = None, where: Where | None = None
    ) -> ca.Function:
        """``fn`` compiled if ``jit`` (itself, in CasADi's VM, if that fails)."""
        if jit:
            try:
                if where is None:
                    where = self.library_path(fn, context)
                return self.compiled(fn, where)
            except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                log.warning("C compilation of %s failed, using CasADi's VM: %s", fn.name(), exc)
        return fn

    def functions(
        self, fns: list[ca.Function], jit: bool, context: str | None = None
    ) -> list[ca.Function]:
        """:meth:`function` of each; the libraries not cached yet are first compiled
        side by side, one C compiler per core (a fresh machine's first run compiles a
        dozen; the C is generated here, one at a time, as CasADi is not thread-safe)."""
        if not jit:
            return list(fns)
        try:
            where = [self.library_path(fn, context) for fn in fns]  # (the C once each)
        except OSError:  # no cache directory: function() says so, once per function
            return [self.function(fn, jit) for fn in fns]
        cc = _compiler()
        todo = [
            (cc, fn.name(), w[0], w[1], self.cflags)
            for fn, w in zip(fns, where, strict=True)
            if w[0] is not None and not w[1].exists()
        ]
        if cc is not None and len(todo) > 1:
            with ThreadPoolExecutor(min(len(todo), os.cpu_count() or 1)) as pool:
                for job, res in [(job, pool.submit(build, *job)) for job in todo]:
                    if res.exception() is not None:  # compiled (or reported) again below
                        log.debug("parallel compilation of %s failed: %s", job[1], res.exception())
        return [self.function(fn, jit, where=w) for fn, w in zip(fns, where, strict=True)]

    def by_label(
        self,
        labels: Sequence[str],
        build: Callable[[], Sequence[ca.Function]],
        jit: bool,
        context: str,
        describe: Callable[[ca.Function], Any] | None = None,
    ) -> tuple[list[ca.Function], list[Any]]:
        """The functions ``build()`` makes (one per label, in order) compiled if ``jit``
        (:meth:`functions`), and ``describe`` of each (JSON-able: what a caller needs of
        the function as built, e.g. the layout of a packed call's inputs; None without).

        Each compiled library is also kept under its label, keyed by ``context`` and
        :func:`fingerprint`, with its function's name and description beside it: a
        start that finds every label loads them and never calls ``build``. Labels are
        the caller's names (unique per context, usable in a file name)."""
        if jit:
            found = [self._load_labelled(label, context) for label in labels]
            if all(f is not None for f in found):
                return [f[0] for f in found], [f[1] for f in found]
        fns = list(build())
        if len(fns) != len(labels):
            raise ValueError(f"build() made {len(fns)} functions for {len(labels)} labels")
        out = self.functions(fns, jit, context)
        infos = [None if describe is None else describe(fn) for fn in fns]
        if jit:
            for label, fn, got, info in zip(labels, fns, out, infos, strict=True):
                if got is not fn:  # compiled (not CasADi's VM after a failed compile)
                    self._label(label, context, fn, info)
        return out, infos

    def _labelled_path(self, label: str, context: str) -> Path:
        key = hashlib.sha256(
            "\0".join([fingerprint(self.packages, self.cflags), label, context]).encode()
        ).hexdigest()[:16]
        return cache_dir() / f"{label}-n{key}.so"

    def _load_labelled(self, label: str, context: str) -> tuple[ca.Function, Any] | None:
        """The library kept under ``label`` and its (name, description), or None."""
        try:
            lib = self._labelled_path(label, context)
            if not lib.exists():
                return None
            info = json.loads(lib.with_suffix(".json").read_text())
            return ca.external(info["name"], str(lib)), info["describe"]
        except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
            # missing or damaged: the caller builds (and labels) it anew
            log.debug("no usable labelled library %s: %s", label, exc)
            return None

    def _label(self, label: str, context: str, fn: ca.Function, info: Any) -> None:
        """Give ``fn``'s cached library the name of ``label`` (its description first, so
        a library under that name always has one); a failure only costs a build."""
        try:
            _, lib, _ = self.library_path(fn, context)  # its signature's name: no C made
            alias = self._labelled_path(label, context)
            meta = alias.with_suffix(".json")
            tmp = meta.with_name(f"{meta.stem}-{os.getpid()}-{threading.get_ident()}.json")
            tmp.write_text(json.dumps({"name": fn.name(), "describe": info}))
            os.replace(tmp, meta)
            _link(lib, alias)
        except OSError as exc:
            log.debug("could not label %s: %s", label, exc)
