"""Compile CasADi functions to a shared library once, cache it on disk, load it back.

The cache key is the SHA-256 of the generated C source and the compiler flags, so a rebuilt
NLP with the same structure reuses the library across processes.  Directory:
``$CDSM_CACHE_DIR`` or ``~/.cache/cdsm_casadi``. A library is compiled to
``.NAME_KEY.so.<owner tag>.tmp`` and renamed into place; one that a killed run left is removed by
the next process that uses the cache (:mod:`cdsm_casadi.core.debris`).

A library can also be built from pieces (:func:`compile_objects`, :func:`link_cached`): one C
file per piece, each with its own flags, compiled to a cached object file by its own compiler
process (as many at once as there are CPUs), then linked (≈ 0.1 s). Objects are cached by the
SHA-256 of their source, flags and compiler, and written to ``.NAME_KEY.o.<owner tag>.tmp``
(their source to ``.NAME_KEY.c.<owner tag>.tmp``) first, so several processes building the same library at once each see a whole object or none.
:func:`renamed_object` gives an object whose exported symbols carry another prefix (binutils'
``objcopy``), so one compile serves libraries of several names.

Layer 0 (foundation): compiles any CasADi Functions; used by the fitting NLP (layer 2) and the DS runtime (layer 4) alike.
"""
from __future__ import annotations

import concurrent.futures
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import Sequence

import casadi as ca
import numpy as np

from ._io import atomic_write_bytes
from .codegen_util import CompilerNotFoundError, compile_c, compile_object, find_compiler, link_shared
from .debris import TAG_PATTERN, owner_tag, remove_stale_once

#: the temporary libraries and objects of :func:`compile_cached`, :func:`compile_objects`,
#: :func:`link_cached` and :func:`renamed_object` (the owner tag as the group ``tag``)
TEMP_PATTERN = rf"\.[A-Za-z0-9_]+_[0-9a-f]{{20}}\.(?:so|o|c|syms)\.(?P<tag>{TAG_PATTERN})\.tmp"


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


def _key(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p if isinstance(p, bytes) else str(p).encode())
        h.update(b"\0")
    return h.hexdigest()[:20]


def _cache() -> Path:
    folder = cache_dir()
    remove_stale_once(folder, TEMP_PATTERN)      # what killed builds left
    return folder


def _publish(make, target: Path) -> None:
    """``make(tmp)`` writes a file; it is renamed to ``target`` (atomic: a concurrent builder sees
    the whole file or none)."""
    tmp = target.with_name(f".{target.name}.{owner_tag()}.tmp")
    try:
        make(tmp)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def compile_objects(pieces: Sequence[tuple[str, str, Sequence[str]]],
                    werror: bool = False) -> tuple[list[Path], int]:
    """Compile C pieces to cached object files, several compilers at once; returns (their paths,
    how many were compiled: the others were in the cache).

    ``pieces``: ``(stem, C source text, flags)`` each (``stem``: a C identifier naming the file;
    a source may ``#include`` system headers only). Pieces not yet in the cache are compiled in
    parallel, one compiler process each, at most ``os.cpu_count()`` at a time, the longest source
    first. Raises ``CompilerNotFoundError`` without a compiler and ``CompilationError`` (with the
    compiler's message) for a piece that fails. Thread- and process-safe (atomic renames).
    """
    cc = find_compiler()
    if cc is None:
        raise CompilerNotFoundError("no C compiler found (set $CC or install gcc)")
    folder = _cache()
    out, todo = [], []
    for stem, text, flags in pieces:
        obj = folder / f"{stem}_{_key(text, ' '.join(flags), werror, cc)}.o"
        out.append(obj)
        if not obj.exists():
            todo.append((text, tuple(flags), obj))

    def build(job):
        text, flags, obj = job
        src = obj.with_name(f".{obj.stem}.c.{owner_tag()}.tmp")     # this thread's own (gcc -x c)
        try:
            src.write_text(text)
            _publish(lambda tmp: compile_object(src, tmp, flags=flags, werror=werror, compiler=cc), obj)
        finally:
            src.unlink(missing_ok=True)

    todo.sort(key=lambda j: -len(j[0]))
    if len(todo) == 1:
        build(todo[0])
    elif todo:
        with concurrent.futures.ThreadPoolExecutor(min(len(todo), os.cpu_count() or 1)) as pool:
            for f in [pool.submit(build, j) for j in todo]:
                f.result()          # the first failure, after every compiler has finished
    return out, len(todo)


def link_cached(objects: Sequence[Path], stem: str, flags: Sequence[str] = ()) -> Path:
    """The shared library linked from ``objects`` (:func:`compile_objects`, :func:`renamed_object`)
    with the linker ``flags``, cached (key: the objects' names, which carry their own keys, and the
    flags). Returns its path."""
    cc = find_compiler()
    if cc is None:
        raise CompilerNotFoundError("no C compiler found (set $CC or install gcc)")
    lib = _cache() / f"{stem}_{_key(*[Path(o).name for o in objects], ' '.join(flags), cc)}.so"
    if not lib.exists():
        _publish(lambda tmp: link_shared(objects, tmp, flags, compiler=cc), lib)
    return lib


def renamed_object(obj: Path, old: str, new: str) -> Path | None:
    """``obj`` with every exported symbol ``<old>_…`` renamed ``<new>_…`` (cached); None when
    binutils' ``nm``/``objcopy`` are missing or the object exports a symbol without that prefix."""
    nm, objcopy = shutil.which("nm"), shutil.which("objcopy")
    if nm is None or objcopy is None:
        return None
    target = _cache() / f"{new}_{_key(Path(obj).name, old, new)}.o"
    if target.exists():
        return target
    proc = subprocess.run([nm, "-g", "--defined-only", "-P", str(obj)], capture_output=True, text=True)
    names = [line.split()[0] for line in proc.stdout.splitlines() if line.strip()]
    if proc.returncode != 0 or not names or any(not n.startswith(old + "_") for n in names):
        return None
    table = "".join(f"{n} {new}{n[len(old):]}\n" for n in names)

    def make(tmp):
        mapping = target.with_name(f".{target.stem}.syms.{owner_tag()}.tmp")
        try:
            mapping.write_text(table)
            r = subprocess.run([objcopy, f"--redefine-syms={mapping}", str(obj), str(tmp)],
                               capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"objcopy failed on {obj}: {r.stderr.strip()}")
        finally:
            mapping.unlink(missing_ok=True)
    try:
        _publish(make, target)
    except RuntimeError:
        return None
    return target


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
