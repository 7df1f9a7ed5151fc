"""From recordings to a deployed skill folder, and back: :func:`fit_skill`, :func:`load_skill`.

    skill = fit_skill(["demo1.csv", "demo2.csv"], "SE3", "my_skill")   # what ``cdsm fit`` runs
    ds = load_skill("my_skill")                      # a CurveDS
    ev = load_skill("my_skill", evaluator=True)      # the compiled evaluator (ctypes, no CasADi)

The skill folder::

    curve.json      the fitted curve (BezierCurve.save)
    skill.json      manifold, gains, length scale, the files' column convention (quaternion order,
                    time column), provenance (file names and sha256 hashes, rows used and dropped,
                    sign flips), the fit's figures, per-demo residuals, rollouts from perturbed starts
    NAME.h, NAME.c, NAME_casadi.{c,h}, libNAME.so, NAME.json   the generated C evaluator and its
                    manifest (cdsm_casadi.execution.codegen; ``load_evaluator(folder)`` reads it)
    NAME_params.txt the DS parameters P that every C call takes, one number per line
    report.html     one self-contained page (cdsm_casadi.frontends.report)

The whole folder is built in a staging folder next to it and renamed into place (over an old
skill: swapped in one atomic step on Linux), so a failed fit or an interrupted run leaves the
previous skill as it was; a folder that is not a skill is never replaced. Each file is written with the atomic writes of :mod:`cdsm_casadi.core._io`.

Compiling the evaluator is the slow step (3–14 s with gcc -O3); the generated C depends only on
the manifold and the number of segments (the curve is an input), so the library is cached by the
hash of its sources in the library's cache folder and a re-fit reuses it.

Layer 7 (front ends).
"""
from __future__ import annotations

import ctypes
import datetime
import hashlib
import os
import shutil
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .. import __version__
from ..core._build import cache_dir
from ..core._io import CurveFileError, atomic_write_json, atomic_write_text, check_format, get_key, load_json
from ..core.codegen_util import compile_c, find_compiler
from ..core.progress import Steps
from ..curves.curve import BezierCurve, manifold_to_dict
from ..curves.fitting import fit_curve
from ..evaluators.evaluator import load_evaluator
from ..execution.codegen import generate
from ..extensions.ds import CurveDS
from ..geometry.manifolds import SO3
from .recordings import MANIFOLDS, TIME_UNITS, ColumnConvention, Recordings, manifold_for, read_recordings, write_table
from .report import write_report

SKILL_FORMAT = "cdsm-skill"
SKILL_VERSION = 1
#: (k_tc, k_nc, k_g): the library's CurveDS defaults
DEFAULT_GAINS = (1.0, 3.0, 8.0)
DEFAULT_SEGMENTS = 6
FLAGS = ("-O3",)
#: rollouts from perturbed starts: two per demo start, at most this many
N_ROLLOUTS = 6
#: perturbation of the starts: this fraction of the mean start → goal distance
PERTURBATION = 0.15

#: evaluator names that would clash with the skill's own files
RESERVED_NAMES = ("skill", "curve", "report")

_PUBLISH_LOCK = threading.Lock()
#: fit_curve shares its cached IPOPT solvers between callers: fits from several threads take turns
#: (a fit is 0.1–1 s; reading, compiling and the report run in parallel)
_FIT_LOCK = threading.Lock()


class SkillError(ValueError):
    """A skill cannot be made or read (the message says which file and why)."""


@dataclass
class Skill:
    """What :func:`fit_skill` made: the folder, the DS, the curve, the recordings, skill.json's dict."""

    directory: Path
    ds: CurveDS
    curve: BezierCurve
    recordings: Recordings
    info: dict


def auto_length_scale(demos) -> float:
    """L_c for SE(3) demos: their translation path length over their rotation path length (m per
    rad: a rotation of 1 rad then weighs as much as the translation that accompanies it); 1.0 when
    the demos hardly rotate or hardly move."""
    so3 = SO3()
    trans = rot = 0.0
    for d in demos:
        trans += float(np.sum(np.linalg.norm(np.diff(d[:, 4:], axis=0), axis=1)))
        rot += float(np.sum(so3.dist(d[:-1, :4], d[1:, :4])))
    if rot < 1e-6 or trans < 1e-9:
        return 1.0
    return float(np.clip(trans / rot, 1e-3, 1e3))


def perturbed_starts(manifold, demos, goal, n: int = N_ROLLOUTS, scale: float = PERTURBATION,
                     seed: int = 0) -> np.ndarray:
    """(n, *point_shape): demo starts moved by random tangents of norm ``scale`` × the mean
    start → goal distance (seeded)."""
    rng = np.random.default_rng(seed)
    starts = [d[0] for d in demos]
    size = scale * float(np.mean([manifold.dist(s, goal) for s in starts]))
    out = []
    for k in range(n):
        x = starts[k % len(starts)]
        v = manifold.random_tangent(x, rng)
        v = manifold.to_tangent(x, v)
        nv = float(manifold.norm(x, v))
        out.append(manifold.exp(x, v * (size / nv)) if nv > 0 else x)
    return np.array(out)


def demo_residuals(manifold, ds: CurveDS, recordings: Recordings) -> list[dict]:
    """Per demo: distance of its samples to the curve (closest point), mean / max, and of its
    end to the goal."""
    out = []
    goal = ds.curve.end_point
    for r in recordings.recordings:
        d = np.atleast_1d(manifold.dist(r.points, ds.project(r.points)))
        out.append({"demo": r.label, "samples": int(r.points.shape[0]), "mean": float(np.mean(d)),
                    "max": float(np.max(d)), "end_to_goal": float(manifold.dist(r.points[-1], goal))})
    return out


# -- the evaluator, compiled once per source ----------------------------------------------------
def _compile_cached(folder: Path, name: str, steps: Steps) -> str:
    """Compile ``folder``'s generated sources into ``lib<name>.so`` through the cache; returns
    "cached", "compiled" or "no compiler"."""
    sources = [folder / f"{name}.c", folder / f"{name}_casadi.c"]
    cc = find_compiler()
    if cc is None:
        warnings.warn("fit_skill: no C compiler found; the skill has the C sources only and "
                      "load_skill(..., evaluator=True) falls back to CasADi")
        return "no compiler"
    h = hashlib.sha256()
    for s in sources:
        h.update(s.read_bytes())
    h.update(" ".join(FLAGS).encode() + b"\0" + cc.encode())
    cached = cache_dir() / "skills" / f"lib{name}_{h.hexdigest()[:24]}.so"
    target = folder / f"lib{name}.so"
    if cached.is_file():
        shutil.copyfile(cached, target)
        steps.say(f"compiled evaluator found in the cache ({cached.parent})")
        return "cached"
    cached.parent.mkdir(parents=True, exist_ok=True)
    tmp = cached.with_name(f".{cached.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    steps.run(f"compiling the C evaluator (gcc {' '.join(FLAGS)}, first time for this manifold and "
              f"segment count)", compile_c, sources, tmp, flags=FLAGS, compiler=cc)
    os.replace(tmp, cached)       # atomic: a concurrent fit sees the whole library or none
    shutil.copyfile(cached, target)
    return "compiled"


# -- publishing the folder ----------------------------------------------------------------------
def _is_skill(folder: Path) -> bool:
    return (folder / "skill.json").is_file()


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``); False where the
    system or the file system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0


def _publish(staging: Path, out: Path) -> None:
    """Rename the staging folder to ``out``. An existing skill there is replaced: swapped with the
    staging folder in one atomic step where the system can (Linux), else renamed away first (a
    moment without ``out``), then deleted. Anything else there is refused."""
    with _PUBLISH_LOCK:
        if out.exists():
            if not out.is_dir() or (any(out.iterdir()) and not _is_skill(out)):
                raise SkillError(f"{out}: exists and is not a skill folder (no skill.json); not replacing it")
            if _exchange(staging, out):
                shutil.rmtree(staging, ignore_errors=True)      # now the old skill
                return
            old = out.with_name(f".{out.name}.old-{os.getpid()}-{threading.get_ident()}")
            os.rename(out, old)
            try:
                os.rename(staging, out)
            except BaseException:
                os.rename(old, out)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(staging, out)


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# -- fit ----------------------------------------------------------------------------------------
def fit_skill(inputs, manifold: str, out, *, segments: int = DEFAULT_SEGMENTS,
              gains: Sequence[float] = DEFAULT_GAINS, length_scale: float | None = None,
              quat: str | None = None, columns: Sequence[str] | None = None,
              time_column: str | None = None, time_unit: str = "s", drop_bad: bool = False,
              name: str = "cdsm_ds",
              duration: float | None = None, report: bool = True, evaluator: bool = True,
              progress: Callable[[str], None] | None = None) -> Skill:
    """Read demos (files or folders), fit a curve, write the skill folder ``out``.

    manifold : ``R2``, ``R3``, ``S2``, ``SO3``, ``SE3``, ``SPD2``, ``SPD3``. segments : Bézier
    segments. gains : (k_tc, k_nc, k_g). length_scale : SE(3)'s L_c (default: from the demos,
    :func:`auto_length_scale`). quat, columns, time_column, time_unit, drop_bad : see
    :func:`cdsm_casadi.frontends.recordings.read_recordings`. duration : time to traverse the curve
    (default: the demos' mean duration from their time column, else 1). name : the C prefix of
    the evaluator (not ``skill``, ``curve`` or ``report``: those files are the skill's). evaluator :
    write the generated C evaluator (default True). progress : called with a line before and after
    each slow step (None: quiet).

    Safe to call from several threads (their fits take turns; two calls with the same ``out``
    leave one complete skill there).

    Raises :class:`~cdsm_casadi.frontends.recordings.RecordingError` for a bad file or row,
    ``ValueError`` for bad settings, :class:`~cdsm_casadi.FitError` when IPOPT fails (nothing is
    written then), :class:`SkillError` when ``out`` exists and is not a skill folder.
    """
    if manifold not in MANIFOLDS:
        raise ValueError(f"fit_skill: unknown manifold {manifold!r}; expected one of {', '.join(MANIFOLDS)}")
    gains = tuple(float(g) for g in gains)
    if len(gains) != 3 or not all(np.isfinite(g) and g > 0 for g in gains):
        raise ValueError(f"fit_skill: gains must be three positive numbers k_tc, k_nc, k_g, got {gains}")
    if int(segments) < 1:
        raise ValueError(f"fit_skill: segments must be ≥ 1, got {segments}")
    if length_scale is not None and manifold != "SE3":
        raise ValueError(f"fit_skill: length_scale is for SE3 only (manifold {manifold})")
    if length_scale is not None and not (np.isfinite(length_scale) and length_scale > 0):
        raise ValueError(f"fit_skill: length_scale must be positive, got {length_scale!r}")
    if name in RESERVED_NAMES or not name.isidentifier() or not name.isascii():
        raise ValueError(f"fit_skill: name must be a C identifier other than {', '.join(RESERVED_NAMES)}, "
                         f"got {name!r}")
    out = Path(os.path.abspath(out))      # a name to put the staging folder beside, even for "."
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not _is_skill(out))):
        raise SkillError(f"fit_skill: {out} exists and is not a skill folder (no skill.json); choose "
                         f"another --out or remove it")
    steps = Steps(progress)
    t_all = time.perf_counter()
    rec = steps.run("reading the recordings", read_recordings, inputs, manifold, quat=quat, columns=columns,
                    time_column=time_column, drop_bad=drop_bad, time_unit=time_unit)
    n_rows = sum(r.points.shape[0] for r in rec.recordings)
    steps.say(f"read {len(rec.recordings)} demos ({n_rows} samples) from {len(rec.files)} file(s); "
              f"columns {', '.join(rec.columns.header())}"
              + (f", quaternion {rec.columns.quat}" if rec.columns.quat else ""))
    for r in rec.recordings:
        if r.dropped:
            steps.say(f"  {r.label}: dropped {len(r.dropped)} bad row(s) (first: row {r.dropped[0][0]}: "
                      f"{r.dropped[0][1]})")
        if r.sign_flips:
            steps.say(f"  {r.label}: {r.sign_flips} quaternion sign flip(s) made continuous")
    L = None
    if manifold == "SE3":
        L = float(length_scale) if length_scale is not None else auto_length_scale(rec.demos)
        steps.say(f"SE(3) length scale L_c = {L:.4g} m/rad"
                  + ("" if length_scale is not None else " (from the demos' path lengths)"))
    M = manifold_for(manifold, L if L is not None else 1.0)
    durs = [d for d in rec.durations if d is not None]
    T = float(duration) if duration is not None else (float(np.mean(durs)) if durs else 1.0)
    with _FIT_LOCK:
        curve = steps.run(f"fitting {int(segments)} segments on {M.name} to {n_rows} samples (IPOPT; the first "
                          f"fit of a problem size also builds and compiles its NLP)",
                          fit_curve, M, rec.demos, int(segments), phases=rec.phases, end="mean")
    ds = steps.run("building the DS (compiled C, cached per manifold and segment count)", CurveDS, curve,
                   k_tc=gains[0], k_nc=gains[1], k_g=gains[2], duration=T)
    goal = curve.end_point
    starts = perturbed_starts(M, rec.demos, goal)
    dt = T / 200.0
    n_steps = 400
    rollouts = ds.rollout(starts, dt, n_steps)
    final = [float(M.dist(X[-1], goal)) for X in rollouts]
    residuals = demo_residuals(M, ds, rec)
    steps.say(f"fit: {curve.info['status']} in {curve.info['iterations']} iterations, mean residual "
              f"{curve.info['residual_mean']:.3g}; {len(starts)} rollouts from perturbed starts end "
              f"≤ {max(final):.2g} from the goal after {n_steps} steps of {dt:.3g} s")

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.with_name(f".{out.name}.staging-{os.getpid()}-{threading.get_ident()}")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    try:
        curve.save(staging / "curve.json")
        built = None
        if evaluator:
            steps.run("generating the C evaluator", generate, ds, staging, name=name, flags=FLAGS, compile=False)
            built = _compile_cached(staging, name, steps)
            # P for C programs: the manifest's "params", one number per line (NAME_param_size() of them)
            atomic_write_text(staging / f"{name}_params.txt", "".join(f"{v!r}\n" for v in ds.parameters().tolist()))
        fit = {k: curve.info.get(k) for k in ("status", "iterations", "objective", "residual_mean",
                                              "residual_rms", "n_samples", "time_build", "time_solve",
                                              "time_total")}
        info = {
            "format": SKILL_FORMAT, "version": SKILL_VERSION, "name": name,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "cdsm_casadi": __version__,
            "manifold": manifold, "manifold_spec": manifold_to_dict(M), "manifold_name": M.name,
            "segments": int(segments), "length_scale": L,
            "gains": {"k_tc": gains[0], "k_nc": gains[1], "k_g": gains[2], "duration": T},
            "quaternion": rec.columns.quat, "columns": rec.columns.to_dict(), "time_unit": time_unit,
            "data": [{"file": Path(r.path).name, "path": r.path, "sha256": r.sha256, "demo": r.label,
                      "rows_used": int(r.points.shape[0]), "rows_dropped": len(r.dropped),
                      "dropped": [list(d) for d in r.dropped[:20]], "sign_flips": r.sign_flips,
                      "renormalized": r.renormalized, "duration": r.duration} for r in rec.recordings],
            "fit": fit, "residuals": residuals,
            "rollouts": {"dt": dt, "steps": n_steps, "starts": starts.reshape(len(starts), -1).tolist(),
                         "final_distance_to_goal": final, "perturbation": PERTURBATION},
            "curve": {"file": "curve.json", "sha256": _sha256(staging / "curve.json")},
            "evaluator": None if not evaluator else {
                "name": name, "manifest": f"{name}.json", "library": f"lib{name}.so", "build": built,
                "params": f"{name}_params.txt",
                "flags": list(FLAGS)},
        }
        if report:
            steps.run("writing report.html", write_report, staging / "report.html", info, curve, ds, rec,
                      rollouts)
        info["time_total"] = time.perf_counter() - t_all
        atomic_write_json(staging / "skill.json", info, indent=1, allow_nan=False)
        _publish(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    steps.say(f"wrote {out}/ (curve.json, skill.json"
              + (f", {name}.h/.c, lib{name}.so, {name}.json, {name}_params.txt" if evaluator else "")
              + (", report.html" if report else "") + f") in {time.perf_counter() - t_all:.2f} s; "
              f"mean residual {fit['residual_mean']:.3g}, rollouts end {max(final):.2g} from the goal")
    return Skill(out, ds, curve, rec, info)


# -- load ---------------------------------------------------------------------------------------
def read_skill(directory) -> dict:
    """skill.json of a skill folder, checked (format, version, the keys the loaders use)."""
    d = Path(directory)
    src = d / "skill.json"
    if not d.is_dir():
        raise SkillError(f"load_skill: {d} is not a folder (expected a skill folder written by cdsm fit)")
    info = load_json(src, "a cdsm-skill file (skill.json)")
    check_format(info, str(src), SKILL_FORMAT)
    if info.get("version") != SKILL_VERSION:
        raise CurveFileError(f"{src}: 'version' is {info.get('version')!r}, expected {SKILL_VERSION}", str(src))
    g = get_key(info, "gains", str(src), "a cdsm-skill file", dict, "an object")
    for k in ("k_tc", "k_nc", "k_g", "duration"):
        get_key(g, k, str(src), "a cdsm-skill file", (int, float), "a number", prefix="gains")
    get_key(info, "columns", str(src), "a cdsm-skill file", dict, "an object")
    return info


def skill_columns(info: dict) -> ColumnConvention:
    return ColumnConvention.from_dict(info["columns"])


def load_skill(directory, evaluator: bool = False, **evaluator_kw):
    """The DS of a skill folder (a :class:`~cdsm_casadi.CurveDS` with the skill's gains and
    duration), or with ``evaluator=True`` its compiled evaluator (``load_evaluator``; keyword
    arguments go to it). Raises :class:`SkillError` / ``CurveFileError`` naming the file: no
    skill.json, a curve.json changed since the fit (its sha256 is in skill.json)."""
    d = Path(directory)
    info = read_skill(d)
    if evaluator:
        if info.get("evaluator") is None:
            raise SkillError(f"load_skill: {d} has no evaluator (fitted with --no-evaluator)")
        return load_evaluator(d, **evaluator_kw)
    cpath = d / info.get("curve", {}).get("file", "curve.json")
    want = info.get("curve", {}).get("sha256")
    if cpath.is_file() and want is not None and _sha256(cpath) != want:
        raise SkillError(f"load_skill: {cpath} changed since the fit (sha256 differs from skill.json's); "
                         f"re-run cdsm fit")
    curve = BezierCurve.load(cpath)
    g = info["gains"]
    return CurveDS(curve, k_tc=g["k_tc"], k_nc=g["k_nc"], k_g=g["k_g"], duration=g["duration"])


def write_rollout(path, info: dict, X: np.ndarray, dt: float) -> Path:
    """A rollout ``(n + 1, *point_shape)`` with time step ``dt`` (s) as CSV/TSV in the skill's column
    convention (its columns, quaternion order, time column and time unit)."""
    unit = TIME_UNITS[info.get("time_unit", "s")]
    return write_table(path, skill_columns(info), X, times=np.arange(X.shape[0]) * dt / unit)


__all__ = ["DEFAULT_GAINS", "DEFAULT_SEGMENTS", "Skill", "SkillError", "auto_length_scale", "demo_residuals",
           "fit_skill", "load_skill", "perturbed_starts", "read_skill", "skill_columns", "write_rollout"]
