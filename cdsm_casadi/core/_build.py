"""Compile CasADi functions to a shared library once, cache it on disk, load it back.

The cache key is the SHA-256 of the generated C source and the compiler flags, so a rebuilt
NLP with the same structure reuses the library across processes.  Directory:
``$CDSM_CACHE_DIR`` or ``~/.cache/cdsm_casadi``. A library is compiled to
``.NAME_KEY.so.<owner tag>.tmp`` and renamed into place; one that a killed run left is removed by
the next process that uses the cache (:mod:`cdsm_casadi.core.debris`).

Layer 0 (foundation): compiles any CasADi Functions; used by the fitting NLP (layer 2) and the DS runtime (layer 4) alike.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import threading
from pathlib import Path
from typing import Sequence

import casadi as ca
import numpy as np

from ._io import atomic_write_bytes
from .codegen_util import CompilerNotFoundError, compile_c, find_compiler
from .debris import TAG_PATTERN, owner_tag, remove_stale_once

#: the temporary libraries of :func:`compile_cached` (the owner tag as the group ``tag``)
TEMP_PATTERN = rf"\.[A-Za-z0-9_]+_[0-9a-f]{{20}}\.so\.(?P<tag>{TAG_PATTERN})\.tmp"


def cache_dir() -> Path:
    d = Path(os.environ.get("CDSM_CACHE_DIR", Path.home() / ".cache" / "cdsm_casadi"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def compile_cached(functions: Sequence[ca.Function], name: str,
                   flags: Sequence[str] = ("-O1",), extra_source: str = "") -> dict[str, ca.Function]:
    """Generate C for ``functions``, compile (or reuse a cached build) and load them.

    ``extra_source``: hand-written C compiled into the same library (e.g. a loop calling the
    functions; load it with ctypes from the returned path).

    Returns ``{function_name: casadi.external(...)}`` plus ``"_library"``: the library's path.
    Compilation errors come from :func:`cdsm_casadi.core.codegen_util.compile_c`. Raises ``RuntimeError`` with the
    compiler's message if compilation fails and ``CompilerNotFoundError`` if no compiler exists.
    """
    if find_compiler() is None:
        raise CompilerNotFoundError("no C compiler found (set $CC or install gcc)")
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for f in functions:
            gen.add(f)
        src_path = Path(gen.generate(tmp + os.sep))
        src = src_path.read_bytes() + extra_source.encode()
    key = hashlib.sha256(src + " ".join(flags).encode()).hexdigest()[:20]
    folder = cache_dir()
    remove_stale_once(folder, TEMP_PATTERN)      # what killed builds left
    lib = folder / f"{name}_{key}.so"
    if not lib.exists():
        work = folder / f"{name}_{key}.c"
        atomic_write_bytes(work, src)     # a concurrent builder never compiles a half-written file
        tmp_lib = folder / f".{lib.name}.{owner_tag()}.tmp"
        try:
            compile_c(work, tmp_lib, flags=flags)
            os.replace(tmp_lib, lib)  # atomic: concurrent builders never see a partial file
        finally:
            tmp_lib.unlink(missing_ok=True)
    out = {f.name(): ca.external(f.name(), str(lib)) for f in functions}
    out["_library"] = str(lib)
    return out


class BufferedFunction:
    """A CasADi Function called through preallocated numpy buffers (≈ 0.4 µs overhead), one set
    of buffers (and CasADi memory) per calling thread, made on its first call.

    ``fixed`` ({input index: array}) fills inputs the callers leave out or pass as ``None`` (e.g.
    the DS parameters; matrices in CasADi's column-major order). A call returns the calling
    thread's result buffers: read or copy them before that thread calls again. Per-thread
    buffers (``threading.local``, ≈ 0.05 µs a call) rather than a lock (≈ 0.2 µs) because they
    cost less on this path and let threads that release the GIL run at once.
    """

    def __init__(self, fun: ca.Function, fixed: dict | None = None):
        self.fun = fun
        self._fixed = {int(i): np.array(v, dtype=float).ravel(order="F") for i, v in (fixed or {}).items()}
        self._local = threading.local()

    def _new(self):
        fun = self.fun
        buf, trigger = fun.buffer()
        args = [np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())]
        res = [np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())]
        for i, v in self._fixed.items():
            args[i][:] = v
        for i, a in enumerate(args):
            buf.set_arg(i, memoryview(a))
        for i, r in enumerate(res):
            buf.set_res(i, memoryview(r))
        self._local.state = state = (buf, trigger, args, res)
        return state

    def __call__(self, *args):
        try:
            _, trigger, bufs, res = self._local.state
        except AttributeError:
            _, trigger, bufs, res = self._new()
        for a, v in zip(bufs, args):
            if v is not None:
                a[:] = v
        trigger()
        return res
