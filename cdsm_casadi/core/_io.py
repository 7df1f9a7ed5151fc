"""Files the user keeps (curves, phase and damping schedules, evaluator manifests, demo files).

Writes are atomic: the bytes go to a temporary file in the target's folder, are flushed to disk
and renamed over the target (``os.replace``, atomic on POSIX), so a crash or an error part-way
leaves the previous file as it was and no temporary file behind. The temporary file is named
``.NAME.<owner tag>.<random>.tmp`` (:func:`cdsm_casadi.core.debris.owner_tag`): one that a killed
process left (``kill -9`` between create and rename) is removed by the next write of the same
file in that folder, once its maker is gone (:func:`cdsm_casadi.core.debris.remove_stale`).

Reads raise :class:`CurveFileError` (a ``ValueError``) naming the file, the key or the line and
column, and what was expected::

    curve.json: key 'manifold' missing (expected a cdsm-bezier-curve file)
    curve.json line 1 col 812: truncated JSON (Expecting ',' delimiter); expected a cdsm-bezier-curve file
    curve.json: 'params' has 40 numbers, expected 45 for SO3 with 5 segments

Layer 0 (foundation): the standard library only.
"""
from __future__ import annotations

import errno
import json
import math
import numbers
import os
import re
from pathlib import Path

from .debris import TAG_PATTERN, owner_tag, remove_stale
from .messages import show

__all__ = ["CurveFileError", "MissingFileError", "atomic_write_bytes", "atomic_write_text",
           "atomic_write_json", "load_json", "check_format", "get_key", "get_int", "get_number", "get_numbers"]


class CurveFileError(ValueError):
    """A saved file of this package cannot be read: missing, not a file, not JSON, truncated, or a
    key missing or of the wrong type, size or value. The message names the file, the key (or
    line and column) and what was expected; ``path`` holds the file."""

    def __init__(self, message: str, path=None):
        super().__init__(message)
        self.path = None if path is None else os.fspath(path)


class MissingFileError(CurveFileError, FileNotFoundError):
    """The file does not exist (also a ``FileNotFoundError``)."""

    def __init__(self, message: str, path=None):
        CurveFileError.__init__(self, message, path)
        self.errno, self.filename = errno.ENOENT, self.path

    def __str__(self):
        return self.args[0]


# -- writing --------------------------------------------------------------------------------
def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename.

    A symbolic link is written through (the link stays). The file gets the mode of the file it replaces, or the usual ``0o666 & ~umask`` for a new one
    (``tempfile.mkstemp`` would make it 0o600). Returns ``path`` as a ``Path``.
    """
    path = Path(path)
    if path.is_symlink():   # write through a link, keep the link
        path = path.resolve()
    folder = path.parent
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, cannot write a file there")
    try:
        mode = os.stat(path).st_mode & 0o7777
    except OSError:
        mode = None
    remove_stale(folder, _temp_pattern(path.name))     # what a killed writer of this file left
    fd, tmp = _create_temp(folder, path.name)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            if mode is not None and hasattr(os, "fchmod"):
                os.fchmod(fh.fileno(), mode)
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(folder)
    return path


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded with ``encoding``."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path, obj, **dumps_kwargs) -> Path:
    """:func:`atomic_write_text` of ``json.dumps(obj, **dumps_kwargs)`` (serialised before the
    file is touched, so an object that does not serialise leaves the old file as it was)."""
    return atomic_write_text(path, json.dumps(obj, **dumps_kwargs))


def _temp_pattern(name: str) -> str:
    """The names of :func:`_create_temp`'s files for the target ``name``, the owner tag as group."""
    return rf"\.{re.escape(name)}\.(?P<tag>{TAG_PATTERN})\.[0-9a-f]{{8}}\.tmp"


def _create_temp(folder: Path, name: str):
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0) | getattr(os, "O_CLOEXEC", 0)
    tag = owner_tag()
    for _ in range(100):
        tmp = folder / f".{name}.{tag}.{os.urandom(4).hex()}.tmp"
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{folder}: could not create a temporary file for {name}")


def _fsync_dir(folder: Path) -> None:
    """Make the rename itself durable (POSIX; a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# -- reading --------------------------------------------------------------------------------
def load_json(path, what: str):
    """The JSON document in ``path``; ``what`` names the expected content ("a cdsm-bezier-curve
    file") for the messages. Raises :class:`MissingFileError` for a missing file and
    :class:`CurveFileError` for a folder, an unreadable file, non-UTF-8 bytes, an empty file
    and bad or truncated JSON (with line and column)."""
    src = os.fspath(path)
    try:
        raw = Path(src).read_bytes()
    except FileNotFoundError:
        raise MissingFileError(f"{src}: no such file (expected {what})", src) from None
    except IsADirectoryError:
        raise CurveFileError(f"{src}: is a directory, expected {what}", src) from None
    except OSError as exc:
        if Path(src).is_dir():   # Windows reports a folder as PermissionError
            raise CurveFileError(f"{src}: is a directory, expected {what}", src) from None
        raise CurveFileError(f"{src}: cannot read ({exc.strerror or exc}); expected {what}", src) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CurveFileError(f"{src}: byte {exc.start} is not UTF-8 text; expected {what}", src) from None
    if not text.strip():
        raise CurveFileError(f"{src}: empty file, expected {what}", src)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        kind = (f"truncated JSON, the file ends after {len(raw)} bytes" if _truncated(text, exc)
                else "bad JSON")
        raise CurveFileError(f"{src} line {exc.lineno} col {exc.colno}: {kind} ({exc.msg}); "
                             f"expected {what}", src) from None


_NUMBER_PREFIX = re.compile(r"-?[0-9]*\.?[0-9]*(?:[eE][+-]?[0-9]*)?")
_LITERALS = ("true", "false", "null", "NaN", "Infinity", "-Infinity")


def _truncated(text: str, exc: json.JSONDecodeError) -> bool:
    """Whether the parse failed because the document stops early: at the end of the text, in a
    string (JSON strings hold no raw newline, so an unterminated one runs to the end) or in the
    last number or literal."""
    if exc.msg.startswith("Unterminated string"):
        return True
    tail = text[exc.pos:].rstrip()
    return (not tail or _NUMBER_PREFIX.fullmatch(tail) is not None
            or any(lit.startswith(tail) for lit in _LITERALS))


def _key_name(prefix: str, key) -> str:
    return f"{prefix}.{key}" if prefix else str(key)


def _type_name(v) -> str:
    return "null" if v is None else {dict: "an object", list: "a list", str: "a string", bool: "a boolean"}.get(
        type(v), type(v).__name__)


def get_key(d, key: str, src, what: str, types=None, expected: str | None = None, prefix: str = ""):
    """``d[key]``, checked: ``d`` must be a JSON object holding ``key``, of one of ``types``
    (described by ``expected`` in the message). ``prefix`` names the enclosing keys ("log_curve")."""
    if not isinstance(d, dict):
        where = f"'{prefix}'" if prefix else "the document"
        raise CurveFileError(f"{src}: {where} is {_type_name(d)}, expected a JSON object ({what})", src)
    name = _key_name(prefix, key)
    if key not in d:
        raise CurveFileError(f"{src}: key '{name}' missing (expected {what})", src)
    v = d[key]
    if types is not None and (not isinstance(v, types) or (isinstance(v, bool) and bool not in _tuple(types))):
        raise CurveFileError(f"{src}: '{name}' is {_type_name(v)} {_short(v)}, expected {expected}", src)
    return v


def check_format(d, src, expected: str, key: str = "format", prefix: str = "") -> None:
    """Raise unless ``d[key] == expected`` (the marker that says what a file holds)."""
    v = get_key(d, key, src, f"a {expected} file", prefix=prefix)
    if v != expected:
        raise CurveFileError(f"{src}: '{_key_name(prefix, key)}' is {_short(v)[1:-1]}, expected {show(expected)}", src)


def get_int(d, key: str, src, what: str, minimum: int | None = None, prefix: str = "") -> int:
    """``d[key]`` as an int (a JSON integer, ≥ ``minimum`` when given)."""
    v = get_key(d, key, src, what, numbers.Integral, "an integer", prefix)
    v = int(v)
    if minimum is not None and v < minimum:
        raise CurveFileError(f"{src}: '{_key_name(prefix, key)}' is {v}, expected an integer ≥ {minimum}", src)
    return v


def get_number(d, key: str, src, what: str, positive: bool = False, prefix: str = "") -> float:
    """``d[key]``: one finite number (> 0 with ``positive``)."""
    v = get_key(d, key, src, what, numbers.Real, "a number", prefix)
    name = _key_name(prefix, key)
    if not math.isfinite(float(v)):
        raise CurveFileError(f"{src}: '{name}' is {show(v)}, expected a finite number", src)
    if positive and not v > 0:
        raise CurveFileError(f"{src}: '{name}' is {show(v)}, expected a positive number", src)
    return float(v)


def get_numbers(d, key: str, src, what: str, size: int | None = None, size_note: str = "",
                positive: bool = False, prefix: str = "") -> list:
    """``d[key]``: a list of finite numbers (``size`` of them when given; ``size_note`` says why,
    e.g. "for SO3 with 6 segments")."""
    v = get_key(d, key, src, what, None, prefix=prefix)
    if hasattr(v, "tolist") and not isinstance(v, (list, tuple)):   # a numpy array (in-memory dicts)
        v = v.tolist()
    if not isinstance(v, (list, tuple)):
        raise CurveFileError(f"{src}: '{_key_name(prefix, key)}' is {_type_name(v)} {_short(v)}, "
                             f"expected a list of numbers", src)
    name = _key_name(prefix, key)
    if size is not None and len(v) != size:
        raise CurveFileError(f"{src}: '{name}' has {len(v)} numbers, expected {size}"
                             + (f" {size_note}" if size_note else ""), src)
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, numbers.Real):
            raise CurveFileError(f"{src}: '{name}'[{i}] is {_type_name(x)} {_short(x)}, expected a number", src)
        if not math.isfinite(float(x)):
            raise CurveFileError(f"{src}: '{name}'[{i}] is {show(x)}, expected a finite number", src)
        if positive and not x > 0:
            raise CurveFileError(f"{src}: '{name}'[{i}] is {show(x)}, expected a positive number", src)
    return v


def _tuple(types):
    return types if isinstance(types, tuple) else (types,)


def _short(v) -> str:
    r = repr(v)
    return f"({r[:40]}…)" if len(r) > 40 else f"({r})"
