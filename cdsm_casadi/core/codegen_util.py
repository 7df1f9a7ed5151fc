"""Generate C from CasADi Functions, compile it with gcc and load it back.

Typical use::

    so = compile_function(f, build_dir, flags=("-O3",))   # one .c and one .so in build_dir
    g = load_external(f.name(), so)                       # a casadi.Function, same signature

Several Functions can go into one C file (one compile, one shared object)::

    so = compile_function([f_exp, f_log], build_dir, name="sphere_maps", werror=True)
    f_exp_c = load_external("f_exp", so)

Generated SX code links only libc/libm. The compiler is always called with
``-shared -fPIC``; ``werror=True`` adds ``-Wall -Werror`` (what the tests use).

:func:`batch_to_casadi` and :func:`batch_from_casadi` convert numpy batches
``(B, *shape)`` to and from the horizontally concatenated layout of ``Function.map(B)``.

Layer 0 (foundation): compiler tooling, no knowledge of curves or the DS.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import Sequence, Union

import casadi as ca
import numpy as np

from .messages import show

__all__ = [
    "CompilerNotFoundError",
    "CompilationError",
    "generate_c",
    "compile_c",
    "compile_object",
    "link_shared",
    "compile_function",
    "load_external",
    "batch_to_casadi",
    "batch_from_casadi",
]

FunctionOrList = Union[ca.Function, Sequence[ca.Function]]

_C_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
# Names a generated function must not take: generated C defines a global symbol with the
# Function's name, which would clash with these libc/libm functions.
_RESERVED = frozenset("""
    main exp exp2 expm1 log log2 log10 log1p sqrt cbrt pow sin cos tan asin acos atan atan2
    sinh cosh tanh asinh acosh atanh fabs fmin fmax floor ceil round trunc fmod erf erfc
    tgamma lgamma hypot copysign abs free malloc calloc realloc memcpy memset printf
""".split())


class CompilerNotFoundError(RuntimeError):
    """The C compiler is not on ``PATH``."""


class CompilationError(RuntimeError):
    """The C compiler failed; the message carries its command line and stderr."""


def _as_list(fun: FunctionOrList) -> list[ca.Function]:
    funs = [fun] if isinstance(fun, ca.Function) else list(fun)
    if not funs:
        raise ValueError("compile_function: no Function given")
    for f in funs:
        if not isinstance(f, ca.Function):
            raise TypeError(f"expected casadi.Function, got {type(f).__name__}")
        n = f.name()
        if not _C_IDENT.match(n) or n in _RESERVED:
            raise ValueError(
                f"Function name {show(n)} cannot be a C symbol of generated code "
                f"(needs a C identifier that is not a libc/libm name); rename the Function")
    names = [f.name() for f in funs]
    if len(set(names)) != len(names):
        raise ValueError(f"Function names in one C file must be unique, got {names}")
    return funs


def generate_c(fun: FunctionOrList, directory, name: str | None = None,
               opts: dict | None = None) -> Path:
    """Write the C code of ``fun`` (one Function or several) to ``directory/name.c``.

    ``name`` defaults to the Function's name (required for several Functions).
    ``opts`` are passed to ``casadi.CodeGenerator`` (default ``{"with_header": False}``).
    """
    funs = _as_list(fun)
    if name is None:
        if len(funs) > 1:
            raise ValueError("generate_c: give a name for a C file holding several Functions")
        name = funs[0].name()
    if not _C_IDENT.match(name):
        raise ValueError(f"C file name {show(name)} must be a C identifier")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False, **(opts or {})})
    for f in funs:
        cg.add(f)
    out = cg.generate(str(directory) + os.sep)
    return Path(out)


def find_compiler(compiler: str | None = None) -> str | None:
    """Path of the C compiler: ``compiler``, else ``$CC``, else gcc or cc on PATH (None if none)."""
    if compiler is not None:
        return shutil.which(compiler)
    cc = os.environ.get("CC")
    return shutil.which(cc) if cc else (shutil.which("gcc") or shutil.which("cc"))


def compile_c(c_path, so_path=None, flags: Sequence[str] = ("-O2",), werror: bool = False,
              compiler: str | None = None) -> Path:
    """Compile one C file (or a list of them) into a shared object; return its path.

    Raises :class:`CompilerNotFoundError` if no compiler is found (``compiler``, ``$CC``, gcc, cc)
    and :class:`CompilationError` (with the compiler's stderr) if compilation fails.
    """
    sources = [Path(c) for c in (c_path if isinstance(c_path, (list, tuple)) else [c_path])]
    so_path = sources[0].with_suffix(".so") if so_path is None else Path(so_path)
    exe = find_compiler(compiler)
    if exe is None:
        raise CompilerNotFoundError(
            f"C compiler {show(compiler or os.environ.get('CC') or 'gcc')} not found on PATH; it is needed "
            f"to compile generated CasADi code (Debian/Ubuntu: apt-get install gcc)")
    cmd = [exe, *flags]
    if werror:
        cmd += ["-Wall", "-Werror"]
    cmd += ["-shared", "-fPIC", "-o", str(so_path), *map(str, sources), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise CompilationError(
            f"compiling {', '.join(map(str, sources))} failed (exit {proc.returncode})\n"
            f"command: {' '.join(cmd)}\n{proc.stderr.strip()}")
    return so_path


def _run(cmd, what: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise CompilationError(f"{what} failed (exit {proc.returncode})\ncommand: {' '.join(cmd)}\n"
                               f"{proc.stderr.strip()}")


def _compiler(compiler: str | None) -> str:
    exe = find_compiler(compiler)
    if exe is None:
        raise CompilerNotFoundError(
            f"C compiler {show(compiler or os.environ.get('CC') or 'gcc')} not found on PATH; it is needed "
            f"to compile generated CasADi code (Debian/Ubuntu: apt-get install gcc)")
    return exe


def compile_object(c_path, o_path, flags: Sequence[str] = ("-O2",), werror: bool = False,
                   compiler: str | None = None) -> Path:
    """Compile one C file into a position-independent object file (``-c -fPIC``); return its path.

    Objects compiled separately (each with its own flags, several compilers at once) are joined
    by :func:`link_shared`. Raises as :func:`compile_c`."""
    cmd = [_compiler(compiler), *flags, *(["-Wall", "-Werror"] if werror else []), "-c", "-fPIC",
           "-o", str(o_path), "-x", "c", str(c_path)]       # C whatever the file's name ends with
    _run(cmd, f"compiling {c_path}")
    return Path(o_path)


def link_shared(objects: Sequence, so_path, flags: Sequence[str] = (), compiler: str | None = None) -> Path:
    """Link object files (:func:`compile_object`) into a shared object; ``flags``: linker flags
    (e.g. ``-pthread``, ``-Wl,-Bsymbolic``). Raises as :func:`compile_c`."""
    cmd = [_compiler(compiler), "-shared", *flags, "-o", str(so_path), *map(str, objects), "-lm"]
    _run(cmd, f"linking {so_path}")
    return Path(so_path)


def compile_function(fun: FunctionOrList, directory, name: str | None = None,
                     flags: Sequence[str] = ("-O2",), werror: bool = False) -> Path:
    """Generate C for ``fun`` (one Function or several, one C file) in ``directory``, compile it
    to ``directory/name.so`` and return that path. Load each Function with :func:`load_external`.
    """
    c_path = generate_c(fun, directory, name)
    return compile_c(c_path, flags=flags, werror=werror)


def load_external(name: str, so_path, opts: dict | None = None) -> ca.Function:
    """Load the generated Function ``name`` from the shared object ``so_path``."""
    so_path = Path(so_path)
    if not so_path.is_file():
        raise FileNotFoundError(f"shared object {so_path} does not exist")
    return ca.external(name, str(so_path.resolve()), opts or {})


# -- numpy batches <-> Function.map layout ------------------------------------------------------
def batch_to_casadi(arr, shape: Sequence[int]) -> np.ndarray:
    """``(B, *shape)`` numpy batch → ``(rows, cols·B)`` array for a ``map(B)`` input.

    ``shape`` is the per-point shape: ``()`` scalar, ``(n,)`` column vector, ``(r, c)`` matrix.
    """
    arr = np.asarray(arr, dtype=float)
    shape = tuple(shape)
    b = arr.shape[0]
    if arr.shape[1:] != shape:
        raise ValueError(f"expected batch of shape (B, *{shape}), got {arr.shape}")
    if len(shape) == 0:
        return arr.reshape(1, b)
    if len(shape) == 1:
        return np.ascontiguousarray(arr.T)
    if len(shape) == 2:
        r, c = shape
        return arr.transpose(1, 0, 2).reshape(r, b * c)
    raise ValueError(f"per-point shape must have at most 2 axes, got {shape}")


def batch_from_casadi(out, shape: Sequence[int], batch: int) -> np.ndarray:
    """Inverse of :func:`batch_to_casadi`: ``(rows, cols·B)`` → ``(B, *shape)``."""
    out = np.asarray(out, dtype=float)
    shape = tuple(shape)
    if len(shape) == 0:
        return out.reshape(batch)
    if len(shape) == 1:
        return np.ascontiguousarray(out.reshape(shape[0], batch).T)
    if len(shape) == 2:
        r, c = shape
        return out.reshape(r, batch, c).transpose(1, 0, 2)
    raise ValueError(f"per-point shape must have at most 2 axes, got {shape}")
