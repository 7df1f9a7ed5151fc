"""What every kind of skill folder shares: its format, the compile cache, publishing, hashes.

:mod:`cdsm_casadi.frontends.skill` (the one-curve skill, and ``fit_skill``/``load_skill`` for every
kind) and :mod:`cdsm_casadi.frontends.skill_kinds` (several curves, a speed limit, variable
damping) write and read their folders through these: the staging folder renamed into place
(:func:`publish`), the C library compiled once per source hash (:func:`compile_cached`), skill.json's
own sha256 (:func:`skill_sha256`), a file's bytes read once and checked against it
(:func:`verified_bytes`), P recomputed against the stored one (:func:`check_params`).

Layer 7 (front ends).
"""
from __future__ import annotations

import ctypes
import datetime
import hashlib
import json
import os
import re
import shutil
import sys
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..core._build import cache_dir
from ..core._io import CurveFileError
from ..core.codegen_util import compile_c, find_compiler
from ..core.debris import TAG_PATTERN, owner_tag, remove_stale, remove_stale_once
from ..core.progress import Steps
from ..curves.fitting import karcher_mean
from ..curves.curve import BezierCurve, manifold_to_dict
from ..extensions.ds import CurveDS
from .recordings import Recordings

SKILL_FORMAT = "cdsm-skill"
SKILL_VERSION = 2     # 2: "files" (the sha256 of every file), NAME_params.txt's trailer, NAME_params.h

FLAGS = ("-O3",)

PUBLISH_LOCK = threading.Lock()
#: fit_curve shares its cached IPOPT solvers between callers: fits from several threads take turns
#: (a fit is 0.1–1 s; reading, compiling and the report run in parallel)
FIT_LOCK = threading.Lock()


class SkillError(ValueError):
    """A skill cannot be made or read (the message says which file and why)."""



# -- the evaluator, compiled once per source ----------------------------------------------------
def compile_cached(folder: Path, name: str, steps: Steps, files: Sequence[str] | None = None,
                    flags: Sequence[str] = FLAGS) -> str:
    """Compile ``folder``'s generated sources into ``lib<name>.so`` through the cache; returns
    "cached", "compiled" or "no compiler". ``files``: the sources then headers (default: the
    single-curve evaluator's NAME.c, NAME_casadi.c, NAME.h, NAME_casadi.h)."""
    flags = tuple(flags)
    names = files or [f"{name}.c", f"{name}_casadi.c", f"{name}.h", f"{name}_casadi.h"]
    sources = [folder / f for f in names if f.endswith(".c")]
    headers = [folder / f for f in names if f.endswith(".h")]     # NAME.c includes them
    cc = find_compiler()
    if cc is None:
        warnings.warn("fit_skill: no C compiler found; the skill has the C sources only and "
                      "load_skill(..., evaluator=True) falls back to CasADi")
        return "no compiler"
    h = hashlib.sha256()
    for s in sources + headers:
        h.update(s.read_bytes())
    h.update(" ".join(flags).encode() + b"\0" + cc.encode())
    cache = cache_dir() / "skills"
    remove_stale_once(cache, LIB_TEMP)       # libraries a killed compile left half-made
    cached = cache / f"lib{name}_{h.hexdigest()[:24]}.so"
    target = folder / f"lib{name}.so"
    if cached.is_file():
        shutil.copyfile(cached, target)
        steps.say(f"compiled evaluator found in the cache ({cached.parent})")
        return "cached"
    cached.parent.mkdir(parents=True, exist_ok=True)
    tmp = cached.with_name(f".{cached.name}.{owner_tag()}.tmp")
    try:
        steps.run(f"compiling the C evaluator (gcc {' '.join(flags)}, first time for this manifold and "
                  f"segment count)", compile_c, sources, tmp, flags=flags, compiler=cc)
        os.replace(tmp, cached)       # atomic: a concurrent fit sees the whole library or none
    finally:
        tmp.unlink(missing_ok=True)
    shutil.copyfile(cached, target)
    return "compiled"


# -- publishing the folder ----------------------------------------------------------------------
def is_skill(folder: Path) -> bool:
    return (folder / "skill.json").is_file()


def exchange(a: Path, b: Path) -> bool:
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


def publish(staging: Path, out: Path) -> None:
    """Rename the staging folder to ``out``. An existing skill there is replaced: swapped with the
    staging folder in one atomic step where the system can (Linux), else renamed away first (a
    moment without ``out``), then deleted. Anything else there is refused."""
    with PUBLISH_LOCK:
        if out.exists():
            if not out.is_dir() or (any(out.iterdir()) and not is_skill(out)):
                raise SkillError(f"{out}: exists and is not a skill folder (no skill.json); not replacing it")
            if exchange(staging, out):
                shutil.rmtree(staging, ignore_errors=True)      # now the old skill
                return
            old = out.with_name(f".{out.name}.old-{owner_tag()}")
            os.rename(out, old)
            try:
                os.rename(staging, out)
            except BaseException:
                os.rename(old, out)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(staging, out)


def debris_pattern(out_name: str) -> str:
    """The staging and old folders of fits to ``out_name`` (the owner tag as the group ``tag``)."""
    return rf"\.{re.escape(out_name)}\.(?:staging|old)-(?P<tag>{TAG_PATTERN})"


#: the compile cache's temporary libraries (``compile_cached``)
LIB_TEMP = rf"\.lib[A-Za-z_][A-Za-z0-9_]*_[0-9a-f]{{24}}\.so\.(?P<tag>{TAG_PATTERN})\.tmp"



#: |P(curve.json) − P(manifest)|∞ ≤ P_TOL · max(1, |P|∞): the same SX graph evaluated by two builds
#: (the fit's CurveDS, the evaluator's gcc -O3 library) rounds differently by a few ulp per
#: operation (e.g. fused multiply-adds where the target has them); an edited number is far above
P_TOL = 1e-9
RERUN = "re-run cdsm fit (the recordings are listed in skill.json under 'data')"


def skill_sha256(info: dict) -> str:
    """skill.json's own sha256: of the canonical JSON of its dict without the key ``"sha256"``
    (``json.dumps(..., sort_keys=True, separators=(",", ":"))``, UTF-8)."""
    rest = {k: v for k, v in info.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(rest, sort_keys=True, separators=(",", ":"), allow_nan=False)
                          .encode("utf-8")).hexdigest()



def verified_bytes(d: Path, info: dict, name: str) -> bytes:
    """The bytes of the skill's file ``name``, read once and compared with skill.json's sha256."""
    want = info["files"].get(name)
    path = d / name
    if want is None:
        raise SkillError(f"{d / 'skill.json'}: lists no sha256 for {name}: the folder is not as cdsm fit "
                         f"wrote it; {RERUN}")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SkillError(f"{path}: missing (skill.json lists it); {RERUN}") from None
    except OSError as exc:
        raise SkillError(f"{path}: cannot be read ({exc.strerror or exc}); {RERUN}") from None
    if hashlib.sha256(data).hexdigest() != want:
        raise SkillError(f"{path}: changed since the fit (its sha256 differs from skill.json's); {RERUN}")
    return data


def read_json(d: Path, info: dict, name: str, what: str):
    try:
        return json.loads(verified_bytes(d, info, name).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:     # unchanged, but not JSON: as written
        raise CurveFileError(f"{d / name}: not {what} ({exc})", str(d / name)) from None



def check_params(what: str, got: np.ndarray, want: np.ndarray, src: Path) -> None:
    """P recomputed from curve.json (``got``) against the stored one, within :data:`P_TOL`."""
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    scale = max(1.0, float(np.max(np.abs(want)))) if want.size else 1.0
    err = float(np.max(np.abs(got - want))) if got.shape == want.shape else np.inf
    if not err <= P_TOL * scale:
        raise SkillError(f"{src}: its params are not what curve.json gives ({what}: max difference {err:.3g}); "
                         f"{RERUN}")


#: rollouts from perturbed starts: two per demo start, at most this many
N_ROLLOUTS = 6
#: perturbation of the starts: this fraction of the mean start → goal distance
PERTURBATION = 0.15


@dataclass
class Skill:
    """What :func:`fit_skill` made: the folder, the DS, the curve, the recordings, skill.json's dict."""

    directory: Path
    ds: CurveDS
    curve: BezierCurve
    recordings: Recordings
    info: dict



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


#: the longest virtual extension a skill gets (phase units): a longer one, for demos whose rest spot is
#: far behind the curve's start, would reach round towards the goal (MultiCurveDS's docstring)
MAX_START_EXTENSION = 0.5


def start_extension(M, curve, demos) -> float | None:
    """The virtual extension (phase length) that reaches back from the curve's start γ(0) to the
    demos' mean first sample (where the robot rests before a demo; the fit trims that rest, so the
    spot lies behind γ(0)): d(x_rest, γ(0)) / |γ'(0)|, so that a start from rest there is on the
    extension and leaves at the curve's pace instead of creeping onto a short extension's far end
    (issue 24). None (the default, one segment) when that is shorter; at most
    :data:`MAX_START_EXTENSION`."""
    x_rest = karcher_mean(M, np.stack([np.asarray(d)[0] for d in demos]))
    g0 = curve.start_point
    speed = float(M.norm(g0, curve.velocity(0.0)))
    if not (np.isfinite(speed) and speed > 0):
        return None
    ext = float(M.dist(x_rest, g0)) / speed
    if ext <= 1.0 / curve.n_segments:
        return None
    return min(ext, MAX_START_EXTENSION)


def base_info(*, name: str, manifold: str, M, segments: int, L, gains: dict, extension, rec: Recordings,
              time_unit: str, fit: dict, residuals, rollouts: dict, version: str) -> dict:
    """The keys every skill.json has (a fit of any kind; the callers add their own): format,
    version, name, creation time, the library's version, the manifold, the gains, the virtual
    extension, the recordings' columns, source and per-file figures, the fit, residuals and the
    report's rollouts (``rollouts``: dt, steps, starts (N, d), final distances)."""
    return {
        "format": SKILL_FORMAT, "version": SKILL_VERSION, "name": name,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "cdsm_casadi": version,
        "manifold": manifold, "manifold_spec": manifold_to_dict(M), "manifold_name": M.name,
        "segments": int(segments), "length_scale": L,
        "gains": gains,
        "extension": extension,      # the virtual extension's phase length (None: one segment), start_extension
        "quaternion": rec.columns.quat, "columns": rec.columns.to_dict(), "time_unit": time_unit,
        "source": rec.source,
        "data": [{"file": Path(r.path).name, "path": r.path, "sha256": r.sha256, "demo": r.label,
                  "rows_used": int(r.points.shape[0]), "rows_dropped": len(r.dropped),
                  "dropped": [list(x) for x in r.dropped[:20]], "sign_flips": r.sign_flips,
                  "renormalized": r.renormalized, "duration": r.duration} for r in rec.recordings],
        "fit": fit, "residuals": residuals,
        "rollouts": {**rollouts, "perturbation": PERTURBATION},
    }


def new_staging(out: Path, steps: Steps) -> Path:
    """An empty staging folder beside ``out`` (``.<name>.staging-<owner tag>``; published by
    :func:`publish`), after removing what fits killed part-way left there (said through ``steps``)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    for gone in remove_stale(out.parent, debris_pattern(out.name)):    # what killed fits left
        steps.say(f"removed {gone.name}/, left by a fit that did not finish (its process has ended)")
    staging = out.with_name(f".{out.name}.staging-{owner_tag()}")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    return staging
