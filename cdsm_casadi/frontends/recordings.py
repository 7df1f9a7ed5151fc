"""Recorded demonstrations from files: CSV/TSV, ``.npy``/``.npz``, the S² JSON text format.

    rec = read_recordings(["demo1.csv", "demo2.csv"], "SE3")            # or a folder
    rec.demos        # list of (I_k, *point_shape) arrays in the library's layout (wxyz, then t)
    rec.columns      # the files' column convention (names, order, quaternion order, time)

One file holds one demonstration (the S² JSON text format, :func:`cdsm_casadi.frontends.datasets.load_s2_txt`,
may hold several). What a file's columns mean comes from its header:

* a time column (optional): ``t``, ``time``, ``timestamp``, ``stamp`` (or ``time_column=``);
  it must increase strictly, and sets the demo's phases (sample times, normalised) and duration
* positions ``x y z`` (also ``px``, ``pos_x``, ``position_x``, ``tx``), quaternions
  ``qw qx qy qz`` (also ``quat_w``, ``orientation_w``, ``ow``, ``rw``, ``q_w``), SPD(n) entries
  ``p11 p12 ... pnn`` (the upper triangle, or all n² entries, checked symmetric), S² ``x y z``.
  Named quaternion columns say their order (xyzw or wxyz; ``quat`` is then not needed, and one
  that contradicts the names is an error: the header decides); otherwise (a header without such
  names, a file with no header, ``.npy``, ``columns=``) ``quat="xyzw"`` or ``"wxyz"`` is required
  and the columns are taken in the order ``[time], position, quaternion`` (SE(3)).

Every file's columns are matched to the manifold before any row is read: a file of the wrong
width (say an S² ``.npy`` among SE(3) CSVs) is named with its width and the manifold's.

Every row is checked; a bad row raises :class:`RecordingError` naming the file, the row (1-based,
the header not counted, and the file's line), the column and the defect: not a number, not
finite, a quaternion or unit vector off norm 1 by more than 1e-2 (within that it is re-normalised,
as CSV files with 6 decimals need), a matrix not symmetric or not positive definite, a time not
after the previous one. ``drop_bad=True`` drops such rows instead and counts them
(:attr:`Recording.dropped`). Quaternion sign flips between consecutive samples are made
continuous (``Manifold.canonicalize``) and counted (:attr:`Recording.sign_flips`).

Layer 7 (front ends).
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import os
import warnings
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Sequence

import numpy as np

from ..core._io import CurveFileError, atomic_write_text
from ..core.messages import show
from ..geometry.manifolds import SE3, SO3, SPD, Euclidean, Manifold, Sphere
from .datasets import load_s2_txt

#: the ``--manifold`` names and the manifolds they stand for (SE3's length scale set later)
MANIFOLDS = ("R2", "R3", "S2", "SO3", "SE3", "SPD2", "SPD3", "SPD4", "SPD5", "SPD6")
#: file suffixes read from a folder
SUFFIXES = (".csv", ".tsv", ".npy", ".npz", ".json", ".txt")
TIME_NAMES = ("t", "time", "timestamp", "stamp", "time_s", "t_s")
QUAT_ORDERS = ("xyzw", "wxyz")
#: units of a time column, in seconds
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
#: a demonstration longer than this (in seconds, after ``time_unit``) is taken for a unit mistake
MAX_DURATION_S = 3600.0
#: a unit part this far off norm 1 is re-normalised; farther off is a bad row
#: (the library's CANONICALIZE_TOL: the point checks' canonicalize=True)
UNIT_TOL = 1e-2

_POS_ALIASES = ("{c}", "p{c}", "pos_{c}", "position_{c}", "position.{c}", "pose.position.{c}",
                "t{c}", "trans_{c}", "translation_{c}", "p_{c}")
_QUAT_ALIASES = ("q{c}", "q_{c}", "quat_{c}", "quaternion_{c}", "orientation_{c}", "orientation.{c}",
                 "pose.orientation.{c}", "o{c}", "r{c}", "rot_{c}")


class RecordingError(CurveFileError):
    """A recording cannot be read or has a bad row; the message names the file, the row, the
    column and the defect (a ``ValueError``)."""


class RecordingWarning(UserWarning):
    """Something read differently than asked, named (``cdsm fit`` prints it, ``--quiet`` or not)."""


#: ℝⁿ beyond R2, R3 (a DS in joint space, from ROS JointState): ``R<n>``, 1 ≤ n ≤ MAX_EUCLIDEAN
MAX_EUCLIDEAN = 32


def euclidean_n(name: str) -> int:
    """n of an ``R<n>`` name (1 ≤ n ≤ :data:`MAX_EUCLIDEAN`), else 0."""
    if isinstance(name, str) and name.startswith("R") and name[1:].isdigit():
        n = int(name[1:])
        return n if 1 <= n <= MAX_EUCLIDEAN else 0
    return 0


def is_manifold_name(name: str) -> bool:
    """One of :data:`MANIFOLDS` or ``R<n>`` (joint spaces)."""
    return name in MANIFOLDS or euclidean_n(name) > 0


def manifold_for(name: str, length_scale: float = 1.0) -> Manifold:
    """The manifold of a ``--manifold`` name (``R2``, ``R3``, ``S2``, ``SO3``, ``SE3``, ``SPD2`` …
    ``SPD6``; ``R<n>`` for a joint space)."""
    if name not in MANIFOLDS and euclidean_n(name):
        return Euclidean(euclidean_n(name))
    table = {"R2": lambda: Euclidean(2), "R3": lambda: Euclidean(3), "S2": lambda: Sphere(),
             "SO3": lambda: SO3(), "SE3": lambda: SE3(length_scale=length_scale),
             **{f"SPD{n}": (lambda n=n: SPD(n)) for n in range(2, 7)}}
    if name not in table:
        raise ValueError(f"unknown manifold {show(name)}; expected one of {', '.join(MANIFOLDS)}")
    return table[name]()


def _spd_n(name: str) -> int:
    return int(name[3:]) if name.startswith("SPD") else 0


def roles(manifold: str, quat: str | None = None) -> tuple[str, ...]:
    """The value columns' roles of ``manifold``, in the order a file without names holds them
    (SE(3): position, then the quaternion in ``quat`` order)."""
    q = tuple(f"q{c}" for c in (quat or "wxyz"))
    n = _spd_n(manifold)
    if n:
        return tuple(f"p{i + 1}{j + 1}" for i in range(n) for j in range(i, n))
    if manifold not in MANIFOLDS and euclidean_n(manifold):
        return tuple(f"x{i + 1}" for i in range(euclidean_n(manifold)))
    return {"R2": ("x", "y"), "R3": ("x", "y", "z"), "S2": ("x", "y", "z"), "SO3": q,
            "SE3": ("x", "y", "z") + q}[manifold]


@dataclass(frozen=True)
class ColumnConvention:
    """How a file's columns map to points: ``names`` (the value columns as the file names them,
    in the file's order), ``roles`` (what each holds: ``x``, ``qw``, ``p12``, ...), ``time`` (the
    time column's name, or None), ``quat`` (``"xyzw"``/``"wxyz"``: the file's quaternion order;
    None without quaternions). :meth:`to_rows` writes points back in this convention."""

    manifold: str
    names: tuple[str, ...]
    roles: tuple[str, ...]
    time: str | None = None
    quat: str | None = None

    def to_dict(self) -> dict:
        return {"manifold": self.manifold, "names": list(self.names), "roles": list(self.roles),
                "time": self.time, "quat": self.quat}

    @classmethod
    def from_dict(cls, d: dict) -> "ColumnConvention":
        return cls(d["manifold"], tuple(d["names"]), tuple(d["roles"]), d.get("time"), d.get("quat"))

    def to_rows(self, points) -> np.ndarray:
        """Points ``(N, *point_shape)`` (library layout) → ``(N, len(names))`` in the file's columns."""
        points = np.asarray(points, dtype=float)
        by_role = _role_values(self.manifold, points)
        return np.stack([by_role[r] for r in self.roles], axis=1)

    def header(self) -> list[str]:
        return ([self.time] if self.time else []) + list(self.names)


def _role_values(manifold: str, x: np.ndarray) -> dict:
    n = _spd_n(manifold)
    if n:
        return {f"p{i + 1}{j + 1}": x[:, i, j] for i in range(n) for j in range(n)}
    if manifold == "SO3":
        return dict(zip(("qw", "qx", "qy", "qz"), x.T))
    if manifold == "SE3":
        return dict(zip(("qw", "qx", "qy", "qz", "x", "y", "z"), x.T))
    if manifold not in MANIFOLDS and euclidean_n(manifold):
        return dict(zip(roles(manifold), x.T))
    return dict(zip(("x", "y", "z"), x.T))


def _points_from_roles(manifold: str, cols: dict) -> np.ndarray:
    """The library layout from role → (N,) values."""
    n = _spd_n(manifold)
    if n:
        N = len(next(iter(cols.values())))
        P = np.empty((N, n, n))
        for i in range(n):
            for j in range(n):
                key = f"p{i + 1}{j + 1}" if f"p{i + 1}{j + 1}" in cols else f"p{j + 1}{i + 1}"
                P[:, i, j] = cols[key]
        return P
    if manifold not in MANIFOLDS and euclidean_n(manifold):
        return np.stack([cols[r] for r in roles(manifold)], axis=1)
    order = {"SO3": ("qw", "qx", "qy", "qz"), "SE3": ("qw", "qx", "qy", "qz", "x", "y", "z"),
             "R2": ("x", "y")}.get(manifold, ("x", "y", "z"))
    return np.stack([cols[r] for r in order], axis=1)


@dataclass(frozen=True)
class Recording:
    """One demonstration read from a file.

    ``points``: (I, *point_shape) in the library's layout (quaternions wxyz, signs continuous);
    ``times``: (I,) seconds or None; ``rows``: (I,) the 1-based data rows kept; ``dropped``: the
    rows dropped with ``drop_bad`` as (row, reason); ``sign_flips``: how many consecutive
    quaternion pairs had their sign made continuous; ``renormalized``: rows whose unit part was
    re-normalised (off by at most 1e-2); ``sha256`` of the file's bytes; ``index``: the demo's
    number within a file holding several (S² JSON), else 0."""

    path: str
    sha256: str
    points: np.ndarray
    times: np.ndarray | None
    rows: np.ndarray
    dropped: tuple = ()
    sign_flips: int = 0
    renormalized: int = 0
    index: int = 0

    @property
    def label(self) -> str:
        name = Path(self.path).name
        return name if self.index == 0 and not name.endswith((".json", ".txt")) else f"{name}[{self.index}]"

    @property
    def phases(self) -> np.ndarray:
        """(I,) in [0, 1]: the sample times normalised (uniform without a time column)."""
        if self.times is None:
            return np.linspace(0.0, 1.0, self.points.shape[0])
        t = self.times - self.times[0]
        return t / t[-1]

    @property
    def duration(self) -> float | None:
        return None if self.times is None else float(self.times[-1] - self.times[0])


@dataclass(frozen=True)
class Recordings:
    """What :func:`read_recordings` returns: the recordings, their manifold name and the column
    convention of the first file (``columns``; rollouts are written in it)."""

    manifold: str
    recordings: tuple
    columns: ColumnConvention
    files: tuple = field(default=())
    source: dict | None = None       # where they came from beyond files (a ROS bag: topic, split, cuts)

    @property
    def demos(self) -> list[np.ndarray]:
        return [r.points for r in self.recordings]

    @property
    def phases(self) -> list[np.ndarray]:
        return [r.phases for r in self.recordings]

    @property
    def durations(self) -> list[float | None]:
        return [r.duration for r in self.recordings]


# -- entry point ---------------------------------------------------------------------------------
def expand_paths(paths: Sequence) -> list[Path]:
    """Files from files and folders (a folder: its files with a known suffix, sorted by name)."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in SUFFIXES
                           and not f.name.startswith("."))
            if not found:
                raise RecordingError(f"{p}: folder holds no recordings (expected files ending in "
                                     f"{', '.join(SUFFIXES)})", p)
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise RecordingError(f"{p}: no such file or folder", p)
    if not out:
        raise RecordingError("no recordings given")
    return out


def read_recordings(paths, manifold: str, quat: str | None = None, columns: Sequence[str] | None = None,
                    time_column: str | None = None, drop_bad: bool = False,
                    time_unit: str = "s") -> Recordings:
    """Read and validate demonstrations (see the module docstring).

    paths : files and/or folders. manifold : one of :data:`MANIFOLDS`. quat : ``"xyzw"`` or
    ``"wxyz"`` (required where the columns do not name the quaternion components; where a header
    names them, the names decide: a ``quat`` that contradicts them raises, or, when other files
    need it, warns with :class:`RecordingWarning`).
    columns : the file's value columns in the order of :func:`roles` (``quat`` order for the
    quaternion). time_column : its name (``"none"``: no time column; default: by name).
    time_unit : ``s`` (default), ``ms``, ``us`` or ``ns`` (ROS stamps); a demo longer than an hour
    is refused as a likely unit mistake.
    drop_bad : drop bad rows (counted in each :class:`Recording`) instead of raising.

    Raises :class:`RecordingError` (a ``ValueError``) naming file, row, column and defect.
    """
    if manifold not in MANIFOLDS:
        raise ValueError(f"unknown manifold {show(manifold)}; expected one of {', '.join(MANIFOLDS)}")
    if quat is not None and quat not in QUAT_ORDERS:
        raise ValueError(f"quat must be one of {QUAT_ORDERS}, got {show(quat)}")
    if time_unit not in TIME_UNITS:
        raise ValueError(f"time_unit must be one of {tuple(TIME_UNITS)}, got {show(time_unit)}")
    files = expand_paths(paths)
    # every file's columns against the manifold first (a file of another manifold in the folder
    # is named before any row is read), then the rows
    tables = [_table(f, manifold, quat, columns, time_column) for f in files]
    _check_quat_flag(files, tables, quat)
    recs, conv = [], None
    for f, table in zip(files, tables):
        got, c = _rows(f, manifold, table, drop_bad)
        for r in got:
            if r.times is not None:
                r = dataclasses.replace(r, times=r.times * TIME_UNITS[time_unit])
                if r.duration > MAX_DURATION_S:
                    raise RecordingError(
                        f"{f}: the time column '{c.time}' spans {r.duration:.4g} s (from {r.times[0]:.6g} to "
                        f"{r.times[-1]:.6g}); a unit mistake? give --time-unit ms, us or ns (ROS stamps are ns)", f)
            recs.append(r)
        conv = conv or c
    return Recordings(manifold, tuple(recs), conv, tuple(str(f) for f in files))


def example_recordings() -> Path:
    """The folder of the shipped example: three SE(3) demos, ``t,x,y,z,qx,qy,qz,qw`` (xyzw), 50 Hz,
    one quaternion sign flip (``cdsm fit $(python -c ...) --manifold SE3``; see its README.md)."""
    return Path(str(files("cdsm_casadi") / "data" / "se3_reach"))


def example_bag() -> Path:
    """The shipped example as a ROS 2 bag (MCAP): the three demos of :func:`example_recordings`
    back to back on ``/tool_pose`` (PoseStamped) and ``/tf`` (base → tool), 1 s at rest between
    them (``cdsm fit BAG --topic /tool_pose --split rest:0.005,0.3s``; see its README.md)."""
    return Path(str(files("cdsm_casadi") / "data" / "se3_reach_bag"))


# -- reading a table ----------------------------------------------------------------------------
def _table(path: Path, manifold, quat, columns, time_column) -> dict:
    """A file's bytes parsed and its columns resolved against ``manifold`` (no row checked yet)."""
    src = str(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise RecordingError(f"{src}: cannot read ({exc.strerror or exc})", src) from None
    digest = hashlib.sha256(raw).hexdigest()
    suffix = path.suffix.lower()
    if suffix in (".json", ".txt") and raw.lstrip()[:1] in (b"{", b"["):
        if manifold != "S2":
            raise RecordingError(f"{path}: a JSON demo file (the S² text format) holds S² demos; "
                                 f"--manifold is {manifold}", path)
        return {"digest": digest, "s2_json": True}
    if suffix == ".npy":
        arr = _load_npy(path, raw)
        header, cells, lines = None, arr, list(range(1, arr.shape[0] + 1))
    elif suffix == ".npz":
        header, cells, lines = _load_npz(path, raw)
    else:
        header, cells, lines = _parse_text(path, raw, "\t" if suffix == ".tsv" else None)
    conv, value_idx, time_idx = _resolve(src, manifold, header, _width(cells), quat, columns, time_column)
    named = bool(conv.quat) and header is not None and columns is None and (
        _by_name(manifold, [h.lower() for h in header], exclude=time_idx) is not None)
    return {"digest": digest, "s2_json": False, "conv": conv, "cells": cells, "lines": lines,
            "value_idx": value_idx, "time_idx": time_idx, "named_quat": named}


def _rows(path: Path, manifold, t: dict, drop_bad: bool):
    """(the file's recordings, its column convention): its rows checked (see the module docstring)."""
    if t["s2_json"]:
        return _read_s2_json(path, manifold, t["digest"]), ColumnConvention(manifold, ("x", "y", "z"),
                                                                               ("x", "y", "z"))
    rec = _validate(str(path), t["digest"], manifold, t["conv"], t["cells"], t["lines"], t["value_idx"],
                    t["time_idx"], drop_bad)
    return [rec], t["conv"]


def _width(cells) -> int:
    if isinstance(cells, np.ndarray):
        return cells.shape[1]
    return len(cells[0]) if cells else 0


def _load_npy(path, raw) -> np.ndarray:
    try:
        arr = np.load(io.BytesIO(raw), allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise RecordingError(f"{path}: not a numpy .npy file ({exc})", path) from None
    if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.number):
        raise RecordingError(f"{path}: expected a numeric (samples, columns) array, got "
                             f"{arr.dtype} of shape {arr.shape}", path)
    return arr.astype(float)


def _load_npz(path, raw):
    try:
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError) as exc:
        raise RecordingError(f"{path}: not a numpy .npz file ({exc})", path) from None
    if len(arrays) == 1 and next(iter(arrays.values())).ndim == 2:
        arr = next(iter(arrays.values())).astype(float)
        return None, arr, list(range(1, arr.shape[0] + 1))
    lens = {k: a.shape for k, a in arrays.items()}
    if not arrays or any(a.ndim != 1 for a in arrays.values()) or len({a.shape for a in arrays.values()}) != 1:
        raise RecordingError(f"{path}: expected one 2-D array or named 1-D columns of one length, got "
                             f"{lens}", path)
    names = list(arrays)
    arr = np.stack([arrays[k].astype(float) for k in names], axis=1)
    return names, arr, list(range(1, arr.shape[0] + 1))


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _parse_text(path, raw: bytes, delimiter):
    """(header or None, rows of cell strings, 1-based line number of each row)."""
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise RecordingError(f"{path}: byte {exc.start} is not UTF-8 text", path) from None
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines())
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise RecordingError(f"{path}: no data (empty or only comments)", path)
    if delimiter is None:
        first = lines[0][1]
        counts = {d: first.count(d) for d in (",", "\t", ";")}
        delimiter = max(counts, key=counts.get)
        if counts[delimiter] == 0:
            delimiter = None      # whitespace-separated
    rows = []
    for lineno, ln in lines:
        cells = ln.split() if delimiter is None else next(csv.reader([ln], delimiter=delimiter))
        rows.append((lineno, [c.strip() for c in cells]))
    header = None
    if not all(_is_number(c) for c in rows[0][1]):
        header = rows[0][1]
        rows = rows[1:]
        if len(set(header)) != len(header):
            dup = sorted({h for h in header if header.count(h) > 1})
            raise RecordingError(f"{path}: header repeats column name(s) {dup}", path)
    if not rows:
        raise RecordingError(f"{path}: a header and no data rows", path)
    width = len(header) if header else len(rows[0][1])
    for k, (lineno, cells) in enumerate(rows):
        if len(cells) != width:
            raise RecordingError(f"{path} row {k + 1} (line {lineno}): {len(cells)} cells, expected "
                                 f"{width} ({'the header' if header else 'the first row'} has {width})", path)
    return header, [c for _, c in rows], [n for n, _ in rows]


def _resolve(src, manifold, header, width, quat, columns, time_column):
    """(ColumnConvention, index of each role's column, time column index or None)."""
    lower = [h.lower() for h in header] if header else None
    # the time column
    t_idx = None
    if time_column is not None and time_column.lower() != "none":
        if lower is None or time_column.lower() not in lower:
            raise RecordingError(f"{src}: no time column {show(time_column)} (header: "
                                 f"{', '.join(header) if header else 'none'})", src)
        t_idx = lower.index(time_column.lower())
    elif time_column is None and lower is not None:
        t_idx = next((lower.index(n) for n in TIME_NAMES if n in lower), None)
    has_quat = manifold in ("SO3", "SE3")
    if columns is not None:                       # named by the user, in the roles' order
        if has_quat and quat is None:
            raise RecordingError(f"{src}: --columns names the columns by position; give --quat xyzw "
                                 f"or wxyz to say the quaternion order", src)
        want = roles(manifold, quat)
        columns = list(columns)
        if len(columns) != len(want):
            raise RecordingError(f"{src}: {len(columns)} columns given, {manifold} needs {len(want)} "
                                 f"({', '.join(want)})", src)
        if lower is None:
            raise RecordingError(f"{src}: --columns needs a file with a header (this one has none)", src)
        idx = []
        for c in columns:
            if c.lower() not in lower:
                raise RecordingError(f"{src}: no column {show(c)} (header: {', '.join(header)})", src)
            idx.append(lower.index(c.lower()))
        return _convention(manifold, header, idx, want, t_idx, quat), idx, t_idx
    if lower is not None:
        found = _by_name(manifold, lower, exclude=t_idx)
        if found is not None:
            idx, rl, named_quat = found
            # named columns say which is which: ``quat`` is for the files whose columns do not, and
            # one that contradicts the names is refused (a wrong order would silently change the skill)
            if has_quat:
                _check_quat_order(src, header, idx, rl, named_quat)
            elif manifold in ("R2", "R3", "S2"):
                _check_no_quat(src, manifold, header, lower, t_idx)
            return _convention(manifold, header, idx, rl, t_idx, named_quat if has_quat else None), idx, t_idx
    if lower is not None and _by_name(manifold, lower, exclude=t_idx, partial=True):
        missing = _missing(manifold, lower, t_idx, quat)
        raise RecordingError(f"{src}: no column for {', '.join(missing)} ({manifold} needs "
                             f"{', '.join(roles(manifold, quat or 'xyzw'))}; header: {', '.join(header)})", src)
    # positional: [time], then the roles in order; the width first (a file of another manifold),
    # then the quaternion order
    want = roles(manifold, quat or "xyzw")
    n_spd = _spd_n(manifold)
    if n_spd and width - (0 if t_idx is None else 1) in (n_spd * n_spd, n_spd * n_spd + 1) and \
            width not in (len(want), len(want) + 1):
        want = tuple(f"p{i + 1}{j + 1}" for i in range(n_spd) for j in range(n_spd))
    n_val = len(want)
    if t_idx is None and width == n_val + 1:
        t_idx = 0
    rest = [i for i in range(width) if i != t_idx]
    if len(rest) != n_val:
        raise RecordingError(_width_message(src, manifold, header, width, t_idx, want), src)
    if has_quat and quat is None:
        what = "has no header" if lower is None else "does not name the quaternion columns (qx qy qz qw)"
        raise RecordingError(f"{src}: the file {what}; give --quat xyzw or --quat wxyz (and --columns "
                             f"if the order is not [time,] {', '.join(roles(manifold, 'xyzw'))})", src)
    names = tuple(header[i] for i in rest) if header else want
    tname = (header[t_idx] if header else "t") if t_idx is not None else None
    return ColumnConvention(manifold, names, want, tname, quat if has_quat else None), rest, t_idx


def _width_message(src, manifold, header, width, t_idx, want) -> str:
    """A file whose width is not the manifold's: its width, the manifold's, and the manifolds whose
    points are that wide (a folder that mixes files of two manifolds)."""
    n_val = len(want)
    what = _role_list(manifold, want)
    if t_idx is not None:
        need = f"{n_val} value columns ({what}) besides the time column '{header[t_idx] if header else 't'}'"
        fits = _manifolds_of_width(width - 1)
        have = f"{width} columns, one of them time"
    else:
        need = f"{n_val} columns ({what}), or {n_val + 1} with a time column first"
        fits = _manifolds_of_width(width, with_time=True)
        have = f"{width} column{'s' if width != 1 else ''}"
    msg = f"{src}: {have}, but {manifold} needs {need}"
    if fits:
        n = width - (t_idx is not None)
        msg += f"; {n} {'value ' if t_idx is not None else ''}column{'s' if n != 1 else ''} fit {fits}: " \
               f"a file of another manifold?"
    return msg + (f" (header: {', '.join(header)})" if header else "")


def _role_list(manifold, want) -> str:
    if manifold == "SE3":
        return "x, y, z and a quaternion"
    if manifold == "SO3":
        return "a quaternion"
    return ", ".join(want)


def _manifolds_of_width(n: int, with_time: bool = False) -> str:
    """The ``--manifold`` names whose points take ``n`` value columns (``with_time``: or n − 1 and
    a time column)."""
    def widths(m):
        k = _spd_n(m)
        return (k * (k + 1) // 2, k * k) if k else (len(roles(m)),)
    exact = [m for m in MANIFOLDS if n in widths(m)]
    timed = [m for m in MANIFOLDS if with_time and n - 1 in widths(m) and m not in exact]
    return ", ".join(exact) + (f" (or {', '.join(timed)} with a time column)" if timed else "")


def _check_no_quat(src, manifold, header, lower, t_idx) -> None:
    """A header that names a whole quaternion besides the positions is a pose recording, not one of
    ``manifold`` (``--columns`` takes the position columns alone, where that is meant)."""
    qi = [_find(lower, _QUAT_ALIASES, c, t_idx) for c in "xyzw"]
    if all(i is not None for i in qi):
        names = ", ".join(header[i] for i in sorted(qi))
        raise RecordingError(f"{src}: the header names a quaternion ({names}) besides the positions: "
                             f"a pose recording (--manifold SE3 or SO3), not {manifold} points; to fit "
                             f"{manifold} to its positions alone give --columns "
                             f"{','.join(header[i] for i in _by_name(manifold, lower, t_idx)[0])}", src)


def _quat_names(conv: ColumnConvention) -> str:
    """The quaternion columns as the file names them, in the file's order."""
    return ", ".join(n for n, r in zip(conv.names, conv.roles) if r.startswith("q"))


def _check_quat_order(src, header, idx, rl, named_quat) -> None:
    """Quaternion columns named in the header: in the order xyzw or wxyz (the orders a column
    convention, and a rollout written in it, can hold)."""
    if named_quat not in QUAT_ORDERS:
        names = ", ".join(header[i] for i, r in sorted(zip(idx, rl)) if r.startswith("q"))
        raise RecordingError(f"{src}: the header names the quaternion columns in the order {names} "
                             f"({named_quat}), neither xyzw nor wxyz; reorder the columns, or give "
                             f"--columns x,y,z,qx,qy,qz,qw --quat xyzw by name", src)


def _check_quat_flag(files, tables, quat) -> None:
    """An explicit ``quat`` against the files whose header names the quaternion columns: the names
    decide. Where no file needs ``quat`` (all name their columns), one that contradicts a header is
    an error; where some file needs it (no names), a named file that disagrees is read by its names
    and a :class:`RecordingWarning` says so (never silently)."""
    if quat is None:
        return
    named = [(f, t["conv"]) for f, t in zip(files, tables) if not t["s2_json"] and t["named_quat"]]
    clash = [(f, c) for f, c in named if c.quat != quat]
    if not clash:
        return
    users = [f for f, t in zip(files, tables) if not t["s2_json"] and not t["named_quat"]]
    f, c = clash[0]
    if not users:
        more = f" ({len(clash)} files in all)" if len(clash) > 1 else ""
        raise RecordingError(f"{f}: --quat {quat} contradicts the header, which names the quaternion "
                             f"columns {_quat_names(c)} ({c.quat}){more}; the header decides: drop --quat "
                             f"(or give --quat {c.quat}), or, if the header is wrong, give --columns "
                             f"x,y,z,... in --quat order", f)
    for f, c in clash:
        warnings.warn(RecordingWarning(
            f"{f}: the header names the quaternion columns {_quat_names(c)} ({c.quat}): read by those "
            f"names, not by --quat {quat} (which the files without names use: {Path(users[0]).name}"
            f"{f' and {len(users) - 1} more' if len(users) > 1 else ''})"), stacklevel=3)


def _convention(manifold, header, idx, rl, t_idx, quat):
    order = sorted(range(len(idx)), key=lambda k: idx[k])      # the file's order
    return ColumnConvention(manifold, tuple(header[idx[k]] for k in order), tuple(rl[k] for k in order),
                            header[t_idx] if t_idx is not None else None, quat)


def _find(lower, aliases, comp, exclude):
    for a in aliases:
        name = a.format(c=comp)
        if name in lower and lower.index(name) != exclude:
            return lower.index(name)
    return None


def _by_name(manifold, lower, exclude=None, partial=False):
    """Columns by name: (indices, roles, quaternion order in the file) or None (``partial``: True
    when some but not all are named)."""
    n = _spd_n(manifold)
    if n:
        full = all(f"p{i + 1}{j + 1}" in lower for i in range(n) for j in range(n))
        want = [f"p{i + 1}{j + 1}" for i in range(n) for j in range(n)] if full else list(roles(manifold))
        hits = [lower.index(w) if w in lower else None for w in want]
        if partial:
            return any(h is not None for h in hits) and not all(h is not None for h in hits)
        if not all(h is not None for h in hits):
            return None
        return hits, want, None
    if manifold in ("SO3", "SE3"):
        qi = [_find(lower, _QUAT_ALIASES, c, exclude) for c in "wxyz"]
        if manifold == "SO3" and not all(i is not None for i in qi):
            plain = [_find(lower, ("{c}",), c, exclude) for c in "wxyz"]
            if all(i is not None for i in plain):
                qi = plain
        comps = [("q" + c, i) for c, i in zip("wxyz", qi)]
        pos = [(c, _find(lower, _POS_ALIASES, c, exclude)) for c in "xyz"] if manifold == "SE3" else []
        allc = pos + comps
        if partial:     # a group (position, quaternion) named in part: a column is missing
            return any(any(i is not None for _, i in g) and not all(i is not None for _, i in g)
                       for g in (pos, comps) if g)
        if not all(i is not None for _, i in allc):
            return None
        order = "".join(c for c, _ in sorted(zip("wxyz", qi), key=lambda p: p[1]))
        return [i for _, i in allc], [r for r, _ in allc], order     # not xyzw or wxyz: refused
    comps = [(c, _find(lower, _POS_ALIASES, c, exclude)) for c in roles(manifold)]
    if partial:
        got = [i is not None for _, i in comps]
        return any(got) and not all(got)
    if not all(i is not None for _, i in comps):
        return None
    return [i for _, i in comps], [r for r, _ in comps], None


def _missing(manifold, lower, exclude, quat):
    n = _spd_n(manifold)
    if n:
        return [r for r in roles(manifold) if r not in lower]
    out = []
    if manifold == "SE3":
        out += [c for c in "xyz" if _find(lower, _POS_ALIASES, c, exclude) is None]
    if manifold in ("SO3", "SE3"):
        out += ["q" + c for c in (quat or "xyzw") if _find(lower, _QUAT_ALIASES, c, exclude) is None]
        return out
    return [c for c in roles(manifold) if _find(lower, _POS_ALIASES, c, exclude) is None]


# -- validating rows -----------------------------------------------------------------------------
def _validate(src, digest, manifold, conv, cells, lines, value_idx, time_idx, drop_bad) -> Recording:
    N = len(cells) if not isinstance(cells, np.ndarray) else cells.shape[0]
    names = dict(zip(sorted(value_idx), conv.names))       # column index -> its name
    col_name = lambda i: names.get(i, conv.time or "t")    # noqa: E731
    bad: dict[int, str] = {}

    def number(k, i):
        v = cells[k][i]
        if isinstance(v, str):
            try:
                x = float(v)
            except ValueError:
                bad.setdefault(k, f"column '{col_name(i)}': {show(v)} is not a number")
                return np.nan
        else:
            x = float(v)
        if not np.isfinite(x):
            bad.setdefault(k, f"column '{col_name(i)}': {show(v)} is not a finite number")
        return x

    cols = {}
    for role, i in zip(_roles_by_index(conv, value_idx), value_idx):
        cols[role] = np.array([number(k, i) for k in range(N)])
    times = None
    if time_idx is not None:
        times = np.array([number(k, time_idx) for k in range(N)])
    points = _points_from_roles(manifold, {r: np.nan_to_num(v) for r, v in cols.items()})
    # the manifold's own point check, row by row where the batch check fails
    M = manifold_for(manifold)
    check = M.point_check(f"{src}", tol=1e-6, canonicalize=True)
    renorm = 0
    try:
        fixed = check.check(points)
        renorm = int(np.sum(np.any(np.abs(fixed - points) > 0, axis=tuple(range(1, points.ndim)))))
        points = fixed
    except ValueError:
        for k in range(N):
            if k in bad:
                continue
            try:
                p = check.check(points[k:k + 1], single=True)
            except ValueError as exc:
                bad.setdefault(k, _defect(manifold, conv, value_idx, exc))
                continue
            if np.any(p != points[k:k + 1]):
                renorm += 1
                points[k] = p[0]
    con = M.point_constraint
    if con["kind"] == "unit":    # every unit part exactly unit (those within 1e-6 too: the check keeps them)
        a, b = con["start"], con["stop"]
        nrm = np.linalg.norm(points[:, a:b], axis=1, keepdims=True)
        points[:, a:b] /= np.where(nrm > 0, nrm, 1.0)      # (zero rows are bad rows, named above)
    n_spd = _spd_n(manifold)
    if n_spd and any(r.startswith("p") and r[1] > r[2] for r in conv.roles):   # all n² given
        for k in range(N):
            if k not in bad:
                asym = np.abs(points[k] - points[k].T).max()
                if asym > 1e-6 * max(1.0, np.abs(points[k]).max()):
                    i, j = np.unravel_index(np.argmax(np.abs(points[k] - points[k].T)), points[k].shape)
                    a, b = _name_of(conv, f"p{i + 1}{j + 1}"), _name_of(conv, f"p{j + 1}{i + 1}")
                    bad[k] = (f"columns '{a}', '{b}': "
                              f"matrix not symmetric ({show(points[k][i, j])} vs {show(points[k][j, i])})")
        points = 0.5 * (points + np.swapaxes(points, -1, -2))
    if times is not None:
        last = None
        for k in range(N):
            if k in bad:
                continue
            if last is not None and not times[k] > last:
                bad[k] = f"column '{conv.time}': time {show(times[k])} is not after the previous row's {show(last)}"
                continue
            last = times[k]
    if bad and not drop_bad:
        k = min(bad)
        raise RecordingError(f"{src} row {k + 1} (line {lines[k]}): {bad[k]}"
                             + (f" ({len(bad)} bad rows in all; --drop-bad drops them)" if len(bad) > 1
                                else " (--drop-bad drops such rows)"), src)
    keep = np.array([k not in bad for k in range(N)], dtype=bool)
    points = points[keep]
    times = None if times is None else times[keep]
    if points.shape[0] < 3:
        raise RecordingError(f"{src}: {points.shape[0]} usable rows{' after dropping bad ones' if bad else ''}; "
                             f"a demonstration needs at least 3", src)
    flips = 0
    if manifold in ("SO3", "SE3"):
        q = points[:, :4]
        flips = int(np.sum(np.sum(q[1:] * q[:-1], axis=1) < 0))     # consecutive pairs q·q' < 0
        points = M.canonicalize(points)
    dropped = tuple((int(k + 1), bad[k]) for k in sorted(bad))
    return Recording(src, digest, points, times, np.flatnonzero(keep) + 1, dropped, flips, renorm)


def _roles_by_index(conv, value_idx):
    """The role of each index in ``value_idx`` (conv lists roles in file order)."""
    order = sorted(range(len(value_idx)), key=lambda k: value_idx[k])
    out = [None] * len(value_idx)
    for pos, k in enumerate(order):
        out[k] = conv.roles[pos]
    return out


def _name_of(conv, role):
    return conv.names[conv.roles.index(role)] if role in conv.roles else role


def _defect(manifold, conv, value_idx, exc) -> str:
    msg = str(exc).replace(": too far off the manifold to canonicalize", "")
    if manifold in ("SO3", "SE3"):
        names = ", ".join(_name_of(conv, r) for r in ("qx", "qy", "qz", "qw"))
        tail = msg.split("quaternion", 1)[-1].split(";")[0].replace("is not unit", "").strip()
        return f"columns '{names}': quaternion not of norm 1 {tail}".rstrip()
    if manifold == "S2":
        tail = msg.split("unit vector", 1)[-1].strip()
        return f"columns '{', '.join(conv.names)}': not a unit vector {tail}".rstrip()
    if _spd_n(manifold):
        tail = msg.split(": point", 1)[-1].split(" ", 1)[-1] if ": point" in msg else msg
        return f"columns '{', '.join(conv.names)}': matrix {tail}"
    return msg


def _read_s2_json(path, manifold, digest) -> list[Recording]:
    data = load_s2_txt(path, atol=UNIT_TOL)
    M = Sphere()
    out = []
    for k, x in enumerate(data.x):
        n = np.linalg.norm(x, axis=1, keepdims=True)
        y = x / n
        out.append(Recording(str(path), digest, M.check_point(y), None, np.arange(1, len(y) + 1),
                             (), 0, int(np.sum(np.abs(n[:, 0] - 1) > 1e-6)), k))
    return out


def points_from_rows(columns: ColumnConvention, rows) -> np.ndarray:
    """Rows ``(N, len(names))`` in ``columns``' convention → points (library layout, not checked)."""
    rows = np.asarray(rows, dtype=float)
    if rows.ndim != 2 or rows.shape[1] != len(columns.roles):
        raise ValueError(f"expected rows of {len(columns.roles)} values ({', '.join(columns.names)}), "
                         f"got shape {rows.shape}")
    return _points_from_roles(columns.manifold, dict(zip(columns.roles, rows.T)))


def point_from_row(columns: ColumnConvention, row, who: str = "row", typed: Sequence[str] | None = None) -> np.ndarray:
    """One point (library layout) from one row ``(len(names),)`` in ``columns``' convention, its
    unit part (quaternion, unit vector) checked in that convention: off norm 1 by more than
    :data:`UNIT_TOL` raises ``ValueError`` naming the columns in the row's order and the values as
    given (``typed``: the texts they were parsed from); within it, re-normalised. Other
    constraints (SPD) are the manifold's point check's."""
    row = np.asarray(row, dtype=float)
    point = points_from_rows(columns, row[None])[0]
    con = manifold_for(columns.manifold).point_constraint
    if con["kind"] != "unit":
        return point
    a, b = con["start"], con["stop"]
    n = float(np.linalg.norm(point[a:b]))
    if abs(n - 1.0) <= UNIT_TOL:
        point[a:b] /= n
        return point
    quat = columns.manifold in ("SO3", "SE3")
    k = [i for i, r in enumerate(columns.roles) if r.startswith("q") or not quat]   # the row's order
    texts = [typed[i] if typed is not None else show(float(row[i])) for i in k]
    order = f" ({columns.quat}, the skill's column order)" if quat else ""
    raise ValueError(f"{who}: the {'quaternion' if quat else 'unit vector'} "
                     f"{', '.join(columns.names[i] for i in k)} = {', '.join(texts)}{order} has norm {n:.6g}, "
                     f"not 1 (off by {abs(n - 1.0):.3g} > {UNIT_TOL:g}); give a unit "
                     f"{'quaternion' if quat else 'vector'}")


def write_table(path, columns: ColumnConvention, points, times=None) -> Path:
    """Write points (library layout) as CSV/TSV (by suffix) in ``columns``' convention
    (the time column first when ``times`` is given), atomically."""
    path = Path(path)
    rows = columns.to_rows(points)
    sep = "\t" if path.suffix.lower() == ".tsv" else ","
    head = ([columns.time or "t"] if times is not None else []) + list(columns.names)
    buf = io.StringIO()
    buf.write(sep.join(head) + "\n")
    for k in range(rows.shape[0]):
        vals = ([repr(float(times[k]))] if times is not None else []) + [repr(float(v)) for v in rows[k]]
        buf.write(sep.join(vals) + "\n")
    return atomic_write_text(path, buf.getvalue())


__all__ = ["MANIFOLDS", "MAX_EUCLIDEAN", "ColumnConvention", "euclidean_n", "is_manifold_name", "example_bag",
           "example_recordings", "Recording", "Recordings", "RecordingError",
           "RecordingWarning",
           "expand_paths",
           "manifold_for", "point_from_row", "points_from_rows", "read_recordings", "roles", "write_table"]
