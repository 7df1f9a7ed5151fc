"""From recordings to a deployed skill folder, and back: :func:`fit_skill`, :func:`load_skill`.

    skill = fit_skill(["demo1.csv", "demo2.csv"], "SE3", "my_skill")   # what ``cdsm fit`` runs
    ds = load_skill("my_skill")                      # a CurveDS
    ev = load_skill("my_skill", evaluator=True)      # the compiled evaluator (ctypes, no CasADi)

The skill folder::

    curve.json      the fitted curve (BezierCurve.save)
    skill.json      manifold, gains, length scale, the files' column convention (quaternion order,
                    time column), provenance (recordings' names and sha256 hashes, rows used and
                    dropped, sign flips), the fit's figures, per-demo residuals, rollouts from
                    perturbed starts; "files": the sha256 of every other file of the folder;
                    "sha256": its own (:func:`skill_sha256`)
    NAME.h, NAME.c, NAME_casadi.{c,h}, libNAME.so, NAME.json   the generated C evaluator and its
                    manifest (cdsm_casadi.execution.codegen; ``load_evaluator(folder)`` reads it)
    NAME_params.txt the DS parameters P that every C call takes, one number per line, then the
                    trailer ``# cdsm-params n=<count> crc32=0x<8 hex>`` (cdsm_casadi.core.checksum;
                    ``NAME_read_params`` reads and checks it)
    NAME_params.h   NAME_PARAMS_SIZE, NAME_PARAMS_CRC32: this fit's P, for a program that pins it
    report.html     one self-contained page (cdsm_casadi.frontends.report)

Every read (:func:`read_skill`, so :func:`load_skill` both ways, ``cdsm rollout``, ``cdsm view``)
verifies the folder first (:func:`verify_skill`): each listed file against its sha256, skill.json
against its own, and the files against each other (curve and gains vs the manifest, the params
file and header vs the manifest's ``params`` and ``params_crc32``); :func:`load_skill` then
recomputes P from curve.json and compares. A mismatch raises :class:`SkillError` naming the file
(re-run cdsm fit). skill.json of version 1 (no hashes) is refused.

The whole folder is built in a staging folder next to it and renamed into place (over an old
skill: swapped in one atomic step on Linux), so a failed fit or an interrupted run leaves the
previous skill as it was; a folder that is not a skill is never replaced. Each file is written
with the atomic writes of :mod:`cdsm_casadi.core._io`. The staging folder
(``.OUT.staging-<owner tag>``) of a run killed part-way stays; the next fit to ``OUT`` removes it
once its process has ended (:mod:`cdsm_casadi.core.debris`), and the compile cache does the same
with a killed compile's temporary library.

The evaluator is the library the fitted CurveDS itself runs on (compiled once, in pieces, in
parallel, when the DS is built: :func:`cdsm_casadi.execution.codegen.build_library`, docs/deploy.md
"How the library is built"); for another ``name`` its objects are renamed and only the C API is
compiled. The generated C depends only on the manifold and the number of segments (the curve is
an input), so the compile cache (keyed on the pieces' sources) serves every re-fit.

Layer 7 (front ends).
"""
from __future__ import annotations

import os
import re
import shutil
import time
import warnings
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .. import __version__
from ..core._io import CurveFileError, atomic_write_json, atomic_write_text, check_format, get_key, load_json
from ..core.checksum import file_sha256, params_h_text, params_text, parse_params_text
from ..core.messages import show
from ..core.progress import Steps
from ..curves.curve import curve_from_file_dict
from ..curves.fitting import fit_curve
from ..evaluators.evaluator import load_evaluator
from ..core.codegen_util import find_compiler
from ..execution.codegen import build_library, copy_library, generate, piece_flags
from ..extensions.ds import CurveDS
from ..geometry.manifolds import SO3
from .rosbag import is_bag, read_bag
from .recordings import (MANIFOLDS, TIME_UNITS, ColumnConvention, Recordings, is_manifold_name, manifold_for,
                         read_recordings, write_table)
from .report import write_report
from .skill_common import FIT_LOCK as _FIT_LOCK
from .skill_common import LIB_TEMP as _LIB_TEMP  # noqa: F401
from .skill_common import RERUN as _RERUN
from .skill_common import MAX_START_EXTENSION, base_info, new_staging, start_extension  # noqa: F401 (re-exported)
from .skill_common import (FLAGS, N_ROLLOUTS, P_TOL, PERTURBATION, SKILL_FORMAT, SKILL_VERSION, Skill,  # noqa: F401
                           SkillError, perturbed_starts, skill_sha256)
from .skill_common import check_params as _check_params
from .skill_common import is_skill as _is_skill
from .skill_common import publish as _publish
from .skill_common import read_json as _json
from .skill_common import verified_bytes as _verified_bytes
from .skill_kinds import fit_kind, kind_options, load_kind, verify_kind

#: (k_tc, k_nc, k_g): the library's CurveDS defaults
DEFAULT_GAINS = (1.0, 3.0, 8.0)
DEFAULT_SEGMENTS = 6
#: evaluator names that would clash with the skill's own files
RESERVED_NAMES = ("skill", "curve", "curves", "damping", "report")


# -- the length scale and the rollouts ---------------------------------------------------------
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


# -- fit ----------------------------------------------------------------------------------------
def fit_skill(inputs, manifold: str, out, *, segments: int = DEFAULT_SEGMENTS,
              gains: Sequence[float] = DEFAULT_GAINS, length_scale: float | None = None,
              quat: str | None = None, columns: Sequence[str] | None = None,
              time_column: str | None = None, time_unit: str = "s", drop_bad: bool = False,
              name: str = "cdsm_ds",
              duration: float | None = None, report: bool = True, evaluator: bool = True,
              progress: Callable[[str], None] | None = None, topic: str | None = None,
              tf: Sequence[str] | None = None, joints: Sequence[str] | None = None, split: str | None = None,
              stamps: str = "header", curves: str = "one", v_max: float | None = None,
              damping=None) -> Skill:
    """Read demos (files or folders, or ROS bags), fit a curve, write the skill folder ``out``.

    manifold : ``R2``, ``R3``, ``S2``, ``SO3``, ``SE3``, ``SPD2`` … ``SPD6``, ``R<n>`` (joint
    spaces); None for ROS bags (SE3 for poses, R<n> for n joints). topic, tf, joints, split,
    stamps : the ROS bag source (:func:`cdsm_casadi.frontends.rosbag.read_bag`; every input is
    then a bag). segments : Bézier
    segments. gains : (k_tc, k_nc, k_g). length_scale : SE(3)'s L_c (default: from the demos,
    :func:`auto_length_scale`). quat, columns, time_column, time_unit, drop_bad : see
    :func:`cdsm_casadi.frontends.recordings.read_recordings`. duration : time to traverse the curve
    (default: the demos' mean duration from their time column, else 1). name : the C prefix of
    the evaluator (not ``skill``, ``curve`` or ``report``: those files are the skill's). evaluator :
    write the generated C evaluator (default True). progress : called with a line before and after
    each slow step (None: quiet). curves : ``"one"`` (default), ``"each"``, ``"groups"``,
    ``"auto"``; v_max : a speed limit (the phase layer); damping : True (or a dict with ``d``,
    ``threshold``) for variable damping: see :mod:`cdsm_casadi.frontends.skill_kinds` (with all three
    at their defaults the skill is the one-curve skill described here, unchanged).

    Safe to call from several threads (their fits take turns; two calls with the same ``out``
    leave one complete skill there).

    Raises :class:`~cdsm_casadi.frontends.recordings.RecordingError` for a bad file or row,
    ``ValueError`` for bad settings, :class:`~cdsm_casadi.FitError` when IPOPT fails (nothing is
    written then), :class:`SkillError` when ``out`` exists and is not a skill folder.
    """
    bags = [p for p in ([inputs] if isinstance(inputs, (str, os.PathLike)) else list(inputs)) if is_bag(p)]
    if bags and len(bags) != (1 if isinstance(inputs, (str, os.PathLike)) else len(list(inputs))):
        raise ValueError("fit_skill: give ROS bags or recording files, not both")
    if not bags and any(v is not None for v in (topic, tf, joints, split)):
        raise ValueError("fit_skill: topic, tf, joints and split are for ROS bags (a folder with metadata.yaml, "
                         "or a .bag, .mcap or .db3 file)")
    if manifold is None and not bags:
        raise ValueError(f"fit_skill: give the manifold (one of {', '.join(MANIFOLDS)}, or R<n>)")
    if manifold is not None and not is_manifold_name(manifold):
        raise ValueError(f"fit_skill: unknown manifold {show(manifold)}; expected one of {', '.join(MANIFOLDS)} "
                         "or R<n> (a joint space)")
    gains = tuple(float(g) for g in gains)
    if len(gains) != 3 or not all(np.isfinite(g) and g > 0 for g in gains):
        raise ValueError(f"fit_skill: gains must be three positive numbers k_tc, k_nc, k_g, got {gains}")
    if int(segments) < 1:
        raise ValueError(f"fit_skill: segments must be ≥ 1, got {segments}")
    if length_scale is not None and manifold != "SE3":
        raise ValueError(f"fit_skill: length_scale is for SE3 only (manifold {manifold})")
    if length_scale is not None and not (np.isfinite(length_scale) and length_scale > 0):
        raise ValueError(f"fit_skill: length_scale must be positive, got {show(length_scale)}")
    if name in RESERVED_NAMES or not name.isidentifier() or not name.isascii():
        raise ValueError(f"fit_skill: name must be a C identifier other than {', '.join(RESERVED_NAMES)}, "
                         f"got {show(name)}")
    kind = kind_options(curves, v_max, damping)     # None: the one-curve skill below
    out = Path(os.path.abspath(out))      # a name to put the staging folder beside, even for "."
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not _is_skill(out))):
        raise SkillError(f"fit_skill: {out} exists and is not a skill folder (no skill.json); choose "
                         f"another --out or remove it")
    steps = Steps(progress)
    t_all = time.perf_counter()
    if bags:
        rec = steps.run("reading the ROS bag(s)", _read_bags, bags, manifold, topic=topic, tf=tf, joints=joints,
                        split=split, stamps=stamps, drop_bad=drop_bad)
        manifold = rec.manifold
        time_unit = "s"
        for c in rec.source["cuts"]:
            steps.say(f"  demo {c['index']}: {c['samples']} samples, t = {c['t0']:.3f}–{c['t1']:.3f} s "
                      f"(cut by {c['by']})")
    else:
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
    if kind is not None:      # several curves, a speed limit, variable damping: frontends/skill_kinds.py
        return fit_kind(kind, rec=rec, M=M, manifold=manifold, L=L, T=T, segments=int(segments), gains=gains,
                        name=name, out=out, evaluator=evaluator, report=report, steps=steps, t_all=t_all,
                        time_unit=time_unit)
    with _FIT_LOCK:
        curve = steps.run(f"fitting {int(segments)} segments on {M.name} to {n_rows} samples (IPOPT; the first "
                          f"fit of a problem size also builds and compiles its NLP)",
                          fit_curve, M, rec.demos, int(segments), phases=rec.phases, end="mean", timing="pace")
    ext = start_extension(M, curve, rec.demos)
    ds = steps.run("building the DS (compiled C, cached per manifold and segment count)", CurveDS, curve,
                   k_tc=gains[0], k_nc=gains[1], k_g=gains[2], duration=T, extension=ext)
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

    staging = new_staging(out, steps)
    try:
        curve.save(staging / "curve.json")
        built = None
        if evaluator:
            steps.run("generating the C evaluator", generate, ds, staging, name=name, compile=False)
            built = _build_evaluator(ds, staging, name, steps)
            # P for C programs: the manifest's "params", one number per line (NAME_param_size() of
            # them), then the trailer with their count and CRC-32 (NAME_read_params checks it);
            # NAME_params.h: the same CRC-32 as a macro, for a program that pins this fit
            P = ds.parameters()
            atomic_write_text(staging / f"{name}_params.txt", params_text(P))
            atomic_write_text(staging / f"{name}_params.h", params_h_text(name, P))
        fit = {k: curve.info.get(k) for k in ("status", "iterations", "objective", "residual_mean",
                                              "residual_rms", "n_samples", "time_build", "time_solve",
                                              "time_total")}
        info = base_info(name=name, manifold=manifold, M=M, segments=segments, L=L,
                         gains={"k_tc": gains[0], "k_nc": gains[1], "k_g": gains[2], "duration": T},
                         extension=ext, rec=rec, time_unit=time_unit, fit=fit, residuals=residuals,
                         rollouts={"dt": dt, "steps": n_steps, "starts": starts.reshape(len(starts), -1).tolist(),
                                   "final_distance_to_goal": final}, version=__version__)
        info.update({
            "curve": {"file": "curve.json", "sha256": file_sha256(staging / "curve.json")},
            "evaluator": None if not evaluator else {
                "name": name, "manifest": f"{name}.json", "library": f"lib{name}.so", "build": built,
                "params": f"{name}_params.txt", "params_header": f"{name}_params.h",
                "flags": list(piece_flags(ds.layout)["kernels"])},
        })
        if report:
            steps.run("writing report.html", write_report, staging / "report.html", info, curve, ds, rec,
                      rollouts)
        info["time_total"] = time.perf_counter() - t_all
        # every file but skill.json itself, by name: what every load compares
        info["files"] = {f.name: file_sha256(f) for f in sorted(staging.iterdir())
                         if f.is_file() and f.name != "skill.json"}
        info["sha256"] = skill_sha256(info)      # and its own (the gains, the settings)
        atomic_write_json(staging / "skill.json", info, indent=1, allow_nan=False)
        _publish(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    steps.say(f"wrote {out}/ (curve.json, skill.json"
              + (f", {name}.h/.c, lib{name}.so, {name}.json, {name}_params.txt/.h" if evaluator else "")
              + (", report.html" if report else "") + f") in {time.perf_counter() - t_all:.2f} s; "
              f"mean residual {fit['residual_mean']:.3g}, rollouts end {max(final):.2g} from the goal")
    return Skill(out, ds, curve, rec, info)


def _build_evaluator(ds: CurveDS, folder: Path, name: str, steps: Steps) -> str:
    """lib<name>.so into ``folder``: the in-process DS's compiled library (the same pieces, renamed
    for ``name``; :func:`cdsm_casadi.execution.codegen.build_library`), linked from the compile
    cache. Returns "cached" (nothing compiled), "compiled" or "no compiler"."""
    if find_compiler() is None:
        warnings.warn("fit_skill: no C compiler found; the skill has the C sources only and "
                      "load_skill(..., evaluator=True) falls back to CasADi")
        return "no compiler"
    lib, n = steps.run("building the C evaluator (the DS's compiled kernels, linked from the cache)",
                       build_library, ds, name)
    copy_library(lib, folder / f"lib{name}.so")
    return "compiled" if n else "cached"


def _read_bags(bags, manifold, **kw) -> Recordings:
    """Every bag's demos, one Recordings (the first bag's columns; ``source`` lists each bag's)."""
    parts = [read_bag(b, manifold, **kw) for b in bags]
    if len({r.manifold for r in parts}) != 1:
        raise ValueError(f"fit_skill: the bags give demos on {', '.join(sorted({r.manifold for r in parts}))}")
    recs = tuple(r for part in parts for r in part.recordings)
    source = dict(parts[0].source)
    if len(parts) > 1:
        source = {"kind": "ros bags", "bags": [p.source for p in parts],
                  "cuts": [c for p in parts for c in p.source["cuts"]]}
    return Recordings(parts[0].manifold, recs, parts[0].columns, tuple(f for p in parts for f in p.files), source)




# -- load ---------------------------------------------------------------------------------------
def read_skill(directory, verify: bool = True) -> dict:
    """skill.json of a skill folder, checked (format, version, the keys the loaders use); with
    ``verify`` (the default) also every file of the folder (:func:`verify_skill`)."""
    d = Path(directory)
    src = d / "skill.json"
    if not d.is_dir():
        raise SkillError(f"load_skill: {d} is not a folder (expected a skill folder written by cdsm fit)")
    info = load_json(src, "a cdsm-skill file (skill.json)")
    check_format(info, str(src), SKILL_FORMAT)
    if info.get("version") == 1:
        raise SkillError(f"{src}: version 1, written before skill.json listed the sha256 of every file of the "
                         f"skill: its evaluator and parameter files cannot be checked; {_RERUN}")
    if info.get("version") != SKILL_VERSION:
        raise CurveFileError(f"{src}: 'version' is {show(info.get('version'))}, expected {SKILL_VERSION}", str(src))
    want = get_key(info, "sha256", str(src), "a cdsm-skill file", str, "a string")
    try:
        got = skill_sha256(info)
    except ValueError:        # NaN or Infinity: not what fit_skill wrote
        got = None
    if got != want:
        raise SkillError(f"{src}: changed since the fit (its own sha256 differs from the one it holds); {_RERUN}")
    g = get_key(info, "gains", str(src), "a cdsm-skill file", dict, "an object")
    for k in ("k_tc", "k_nc", "k_g", "duration"):
        get_key(g, k, str(src), "a cdsm-skill file", (int, float), "a number", prefix="gains")
    get_key(info, "columns", str(src), "a cdsm-skill file", dict, "an object")
    files = get_key(info, "files", str(src), "a cdsm-skill file", dict, "an object")
    for name, h in files.items():
        if not isinstance(name, str) or Path(name).name != name or name in ("", ".", "..", "skill.json") \
                or not (isinstance(h, str) and re.fullmatch(r"[0-9a-f]{64}", h)):
            raise CurveFileError(f"{src}: 'files' entry {show(name)}: {show(h)} is not a file name of the folder with "
                                 f"its sha256 (64 hex digits)", str(src))
    if verify:
        verify_skill(d, info)
    return info


def verify_skill(directory, info: dict | None = None) -> dict:
    """Compare every file skill.json lists with its sha256, then check what the files say of each
    other: curve.json's curve and the gains are the evaluator manifest's; NAME_params.txt holds the
    manifest's ``params`` exactly, with its own count and CRC-32 right; NAME_params.h's CRC-32 is
    the manifest's ``params_crc32``. Returns skill.json's dict. Raises :class:`SkillError` naming
    the first file that differs (or ``CurveFileError`` for one that cannot be parsed), and saying
    what to do: re-run cdsm fit."""
    d = Path(directory)
    if info is None:
        return read_skill(d, verify=True)
    for name in sorted(info["files"]):
        _verified_bytes(d, info, name)
    ev = info.get("evaluator")
    curve_file = info.get("curve", {}).get("file", "curve.json")
    if curve_file not in info["files"]:
        raise SkillError(f"{d / 'skill.json'}: lists no sha256 for {curve_file}; {_RERUN}")
    kind = info.get("kind")      # several curves, a speed limit, damping (skill_kinds.verify_kind)
    if kind is not None and (ev is None or not isinstance(kind, dict) or kind.get("curves") != "one"):
        verify_kind(d, info, None)
        return info
    if ev is None:
        return info
    for k in ("manifest", "params", "params_header"):
        if not isinstance(ev.get(k), str):
            raise CurveFileError(f"{d / 'skill.json'}: 'evaluator.{k}' is {show(ev.get(k))}, expected a file name",
                                 str(d / "skill.json"))
    mpath = d / ev["manifest"]
    manifest = _json(d, info, ev["manifest"], "a cdsm-evaluator manifest")
    curve = _json(d, info, curve_file, "a cdsm-bezier-curve file")
    try:
        P = np.asarray(get_key(manifest, "params", str(mpath), "a cdsm-evaluator manifest", list, "a list"),
                       dtype=float)
        mc = get_key(manifest, "curve", str(mpath), "a cdsm-evaluator manifest", dict, "an object")
        crc = get_key(manifest, "params_crc32", str(mpath), "a cdsm-evaluator manifest", str, "a string")
        same_curve = (mc.get("manifold") == curve.get("manifold") and mc.get("params") == curve.get("params")
                      and mc.get("n_segments") == curve.get("n_segments"))
    except (TypeError, ValueError, AttributeError) as exc:
        raise CurveFileError(f"{mpath}: {exc}", str(mpath)) from None
    if not same_curve:
        raise SkillError(f"{mpath}: its curve is not {d / curve_file}'s; {_RERUN}")
    if manifest.get("gains") != info["gains"]:
        raise SkillError(f"{mpath}: its gains {manifest.get('gains')} are not skill.json's {info['gains']}; {_RERUN}")
    ppath = d / ev["params"]
    text = _verified_bytes(d, info, ev["params"]).decode("utf-8", "replace")
    Pt = parse_params_text(text, str(ppath), size=P.size)
    if not np.array_equal(Pt, P) or np.any(np.signbit(Pt) != np.signbit(P)):
        i = int(np.flatnonzero((Pt != P) | (np.signbit(Pt) != np.signbit(P)))[0])
        raise SkillError(f"{ppath}: line {i + 1} is {show(Pt[i])}, {mpath.name}'s params[{i}] {show(P[i])}; {_RERUN}")
    hpath = d / ev["params_header"]
    m = re.search(r"#define \w+_PARAMS_CRC32 (0x[0-9a-f]{8})u",
                  _verified_bytes(d, info, ev["params_header"]).decode("utf-8", "replace"))
    if m is None or m.group(1) != crc:
        raise SkillError(f"{hpath}: its CRC-32 {m.group(1) if m else '(none)'} is not {mpath.name}'s "
                         f"params_crc32 {crc}; {_RERUN}")
    if kind is not None:
        verify_kind(d, info, manifest)
    return info


def skill_columns(info: dict) -> ColumnConvention:
    return ColumnConvention.from_dict(info["columns"])


def load_skill(directory, evaluator: bool = False, **evaluator_kw):
    """The DS of a skill folder (a :class:`~cdsm_casadi.CurveDS` with the skill's gains and
    duration), or with ``evaluator=True`` its compiled evaluator (``load_evaluator``; keyword
    arguments go to it; ``curve=`` re-targets it after the checks).

    Both ways every file skill.json lists is compared with its sha256 first, and the files with
    each other (:func:`verify_skill`); then the DS parameters P are recomputed from curve.json
    (through the evaluator's own prepare, or the DS) and compared with the manifest's. Raises
    :class:`SkillError` naming the file that differs (re-run cdsm fit), ``CurveFileError`` for a
    file that cannot be read, ``EvaluatorMismatch`` for a library that disagrees with its manifest.
    Thread-safe (reads only)."""
    d = Path(directory)
    info = read_skill(d, verify=True)
    if info.get("kind") is not None:     # a MultiCurveDS, a speed limit, damping (skill_kinds.load_kind)
        return load_kind(d, info, evaluator, evaluator_kw)
    curve_file = info.get("curve", {}).get("file", "curve.json")
    curve_doc = _json(d, info, curve_file, "a cdsm-bezier-curve file")
    ev_info = info.get("evaluator")
    if evaluator:
        if ev_info is None:
            raise SkillError(f"load_skill: {d} has no evaluator (fitted with --no-evaluator)")
        mpath = d / ev_info["manifest"]
        manifest = _json(d, info, ev_info["manifest"], "a cdsm-evaluator manifest")
        retarget = evaluator_kw.pop("curve", None)
        ev = load_evaluator(d, manifest=manifest, manifest_file=mpath, **evaluator_kw)
        if hasattr(ev, "params_for"):          # the compiled library (the CasADi fallback rebuilds P itself)
            _check_params("the library's prepare", ev.params_for(curve_doc), ev.params, mpath)
        if retarget is not None:
            ev.set_curve(retarget)
        return ev
    curve = curve_from_file_dict(curve_doc, str(d / curve_file))
    g = info["gains"]
    ds = CurveDS(curve, k_tc=g["k_tc"], k_nc=g["k_nc"], k_g=g["k_g"], duration=g["duration"],
                 extension=info.get("extension"))
    if ev_info is not None:
        mpath = d / ev_info["manifest"]
        _check_params("the CurveDS", ds.parameters(), _json(d, info, ev_info["manifest"], "a manifest")["params"],
                      mpath)
    return ds


def write_rollout(path, info: dict, X: np.ndarray, dt: float) -> Path:
    """A rollout ``(n + 1, *point_shape)`` with time step ``dt`` (s) as CSV/TSV in the skill's column
    convention (its columns, quaternion order, time column and time unit)."""
    unit = TIME_UNITS[info.get("time_unit", "s")]
    return write_table(path, skill_columns(info), X, times=np.arange(X.shape[0]) * dt / unit)


__all__ = ["DEFAULT_GAINS", "DEFAULT_SEGMENTS", "P_TOL", "Skill", "SkillError", "auto_length_scale",
           "demo_residuals", "fit_skill", "load_skill", "perturbed_starts", "read_skill", "skill_columns",
           "skill_sha256", "verify_skill", "write_rollout"]
