"""Load a generated DS evaluator with ctypes and numpy only (no CasADi at run time).

    ev = cdsm_casadi.load_evaluator("build/angle")
    v = ev.f(x)                 # one query
    V = ev.f_batch(X)           # (B, *point_shape) → (B, *tangent_shape)
    X = ev.rollout(x0, dt, n)   # (n + 1, *point_shape)
    ev.set_curve(curve)         # a re-fitted curve with the same manifold and J: no recompile

Work arrays are allocated once per instance; a lock makes one instance safe to share between
threads (for parallel evaluation give each thread its own instance).

Points are checked before any C runs (numpy only, from the manifest's ``point_check``): a
non-finite entry or a point more than the tolerance (1e-6) off the manifold raises ``ValueError``
naming the manifold, the index in the batch and the defect; ``load_evaluator(...,
canonicalize=True)`` projects nearly valid points instead. The C functions themselves do not
check (``NAME_f_checked`` and ``NAME_check_point`` do).

The parameters are checked at load: the manifest's ``params`` against its ``params_crc32``
(format ≥ 4; :func:`cdsm_casadi.core.checksum.params_crc32`), and the library's own
``NAME_params_checksum`` of them against Python's.

Layer 5 (evaluator): depends on the foundation only (numpy, ctypes, the manifest format); where the library is missing its CasADi fallback is reached through :func:`fallback` (a registry with an entry-point default), not an import.
"""
from __future__ import annotations

import ctypes as C
import importlib
import math
import os
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..core._io import CurveFileError, get_int, get_key, get_numbers, load_json
from ..core.checksum import params_crc32, params_crc32_hex
from ..core._layout import POINT_TOL, PointCheck
from ..core._layout import ROLLOUT_COUNTERS as COUNTERS
from ..core._layout import from_cols as _unvec
from ..core._layout import rollout_args
from ..core._layout import to_cols as _vec
from ..core.messages import show

_DP = C.POINTER(C.c_double)


class EvaluatorMismatch(ValueError):
    """The library, its manifest, or a curve given to it disagree (manifold, segments, sizes)."""


class _Workspace(C.Structure):
    _fields_ = [("arg", C.POINTER(_DP)), ("res", C.POINTER(_DP)),
                ("iw", C.POINTER(C.c_longlong)), ("w", _DP)]


def _manifest(directory: Path) -> dict:
    """The cdsm-evaluator manifest among ``directory``'s *.json files, its keys checked: a
    truncated or corrupt manifest raises CurveFileError naming the file and the key or line."""
    if not directory.is_dir():
        raise FileNotFoundError(f"load_evaluator: {directory} is not a folder (expected the folder "
                                f"written by generate, with a cdsm-evaluator manifest *.json)")
    unreadable, others = [], []
    for f in sorted(directory.glob("*.json")):
        try:
            d = load_json(f, "a cdsm-evaluator manifest")
        except CurveFileError as exc:
            unreadable.append(str(exc))
            continue
        if isinstance(d, dict) and d.get("format") == "cdsm-evaluator":
            return _check_manifest(d, str(f))
        others.append(f.name)
    if unreadable:
        raise CurveFileError(f"load_evaluator: no readable cdsm-evaluator manifest in {directory}: "
                             + "; ".join(unreadable), directory)
    raise FileNotFoundError(f"load_evaluator: no cdsm-evaluator manifest (*.json) in {directory}"
                            + (f" ({', '.join(others)}: no 'format': 'cdsm-evaluator')" if others else ""))


def _check_manifest(m: dict, src: str) -> dict:
    what = "a cdsm-evaluator manifest"
    for k in ("name", "manifold_name", "library"):
        get_key(m, k, src, what, str, "a string")
    for k in ("manifold", "gains", "curve"):
        get_key(m, k, src, what, dict, "an object")
    for k in ("point_shape", "tangent_shape"):
        if not all(isinstance(n, int) and not isinstance(n, bool) and n > 0
                   for n in get_key(m, k, src, what, list, "a list of sizes")):
            raise CurveFileError(f"{src}: '{k}' is {show(m[k])}, expected a list of positive integers", src)
    for k in ("n_segments", "param_size", "curve_size"):
        get_int(m, k, src, what, minimum=1)
    get_numbers(m, "params", src, what, m["param_size"], "(its 'param_size')")
    if "params_crc32" in m:      # format version ≥ 4
        want = get_key(m, "params_crc32", src, what, str, "a string '0x' + 8 hex digits")
        got = params_crc32_hex(m["params"])
        if got != want:
            raise CurveFileError(f"{src}: 'params' has CRC-32 {got}, its 'params_crc32' says {want}: the "
                                 f"manifest was changed after it was generated; regenerate it (cdsm fit / "
                                 f"cdsm codegen)", src)
    return m


def _legacy_constraint(d: dict) -> dict:
    """The point constraint of a manifold dict (``manifold_to_dict``) for manifests of format
    version ≤ 2, which do not store it (``Manifold.point_constraint``, written out)."""
    kind = d.get("type")
    if kind == "Sphere":
        return {"kind": "unit", "start": 0, "stop": int(d.get("n", 2)) + 1, "what": "vector"}
    if kind in ("SO3", "SE3"):
        return {"kind": "unit", "start": 0, "stop": 4, "what": "quaternion"}
    if kind == "SPD":
        return {"kind": "spd", "n": int(d.get("n", 2))}
    if kind == "Euclidean":
        return {"kind": "none"}
    raise EvaluatorMismatch(f"manifest: no point check known for manifold type {show(kind)}")


def point_check(manifest: dict, point_tol: float | None = None, canonicalize: bool = False) -> PointCheck:
    """The numpy check of query points for an evaluator's manifest (tolerance: ``point_tol``, else
    the manifest's, else :data:`cdsm_casadi.core._layout.POINT_TOL`)."""
    pc = manifest.get("point_check") or {}
    constraint = pc.get("constraint") or _legacy_constraint(manifest["manifold"])
    need = {"none": (), "unit": ("start", "stop"), "spd": ("n",)}
    if not isinstance(constraint, dict) or constraint.get("kind") not in need \
            or any(not isinstance(constraint.get(k), int) for k in need[constraint["kind"]]):
        raise EvaluatorMismatch(f"manifest: point_check constraint {show(constraint)} is not one this version knows")
    tol = point_tol if point_tol is not None else float(pc.get("tol", POINT_TOL))
    return PointCheck("evaluator", manifest["manifold_name"], manifest["point_shape"], constraint, tol,
                      canonicalize)


def curve_document(curve):
    """(source file or None, the curve as its dict — or a flat vector as given): a JSON path is
    read once here, a BezierCurve turned into its dict."""
    if isinstance(curve, (str, Path)):
        return str(curve), load_json(curve, "a cdsm-bezier-curve file")
    if hasattr(curve, "to_dict"):
        return None, curve.to_dict()
    return None, curve


def check_curve(manifest: dict, curve, src=None) -> np.ndarray:
    """Curve vector from a BezierCurve, its dict, a JSON path or a flat vector; checked. ``src``:
    the file a dict was read from (:func:`curve_document`), for the error messages."""
    if src is None:
        src, curve = curve_document(curve)
    if isinstance(curve, dict):
        want = manifest["manifold"]
        if curve.get("manifold") != want:
            raise EvaluatorMismatch(f"curve is on {curve.get('manifold')}, the evaluator was built for {want}")
        if int(curve.get("n_segments", -1)) != manifest["n_segments"]:
            raise EvaluatorMismatch(f"curve has {curve.get('n_segments')} segments, the evaluator was "
                                    f"built for {manifest['n_segments']}")
        if src is not None:
            get_numbers(curve, "params", src, "a cdsm-bezier-curve file")
        curve = curve["params"]
    vec = np.asarray(curve, dtype=float).ravel()
    if vec.size != manifest["curve_size"]:
        raise EvaluatorMismatch(f"curve vector has {vec.size} entries, the evaluator expects "
                                f"{manifest['curve_size']} ({manifest['manifold_name']}, "
                                f"{manifest['n_segments']} segments)")
    if not np.all(np.isfinite(vec)):
        raise ValueError("curve vector has non-finite entries")
    return vec


def _curve_timing(doc):
    """(w2, w3, T) of the timing a curve document (:func:`curve_document`) carries, or None."""
    t = doc.get("timing") if isinstance(doc, dict) else None
    if t is None:
        return None
    try:
        return (np.asarray(t["w2"], dtype=float).ravel(), np.asarray(t["w3"], dtype=float).ravel(),
                float(t.get("T", 1.0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"set_curve: the curve's timing is malformed ({exc})") from None


def next_phase(manifest: dict, doc, duration: float):
    """The phase vector set_curve uses when none is given: the new curve's timing (uniform when
    it has none) if the library's phase layer follows the curve's timing (``phase_source`` =
    "timing"), else the phase the evaluator holds (e.g. a speed limit)."""
    nph = int(manifest.get("phase_size", 0))
    current = np.asarray(manifest.get("phase") or np.zeros(nph), dtype=float)
    if not nph or manifest.get("phase_source") != "timing":
        return current
    Js = (nph - 2) // 3
    timing = _curve_timing(doc)
    if timing is None:
        w2, w3, share = np.full(Js, 0.5 / Js), np.full(Js, 1.0 / Js), 1.0
    else:
        w2, w3, share = timing
        if w2.size != Js or w3.size != Js:
            raise EvaluatorMismatch(f"the curve's timing has {w2.size} segments, the evaluator's phase layer "
                                    f"{Js}: pass phase= explicitly or regenerate")
    # as CurveDS(phase="auto"): the timing stretched to duration × its T (the demos' moving share)
    return np.concatenate([[0.0], np.cumsum(w3), w2, w3, [float(duration) * share]])


class Evaluator:
    """ctypes evaluator of a generated library (see :func:`load_evaluator`)."""

    def __init__(self, directory, manifest: dict, lib: C.CDLL, canonicalize: bool = False,
                 point_tol: float | None = None):
        self.directory = Path(directory)
        self.manifest = manifest
        self.name = n = manifest["name"]
        self.point_shape = tuple(manifest["point_shape"])
        self.tangent_shape = tuple(manifest["tangent_shape"])
        self._check = point_check(manifest, point_tol, canonicalize)
        self._lib = lib
        self._lock = threading.Lock()
        get = lambda s, res, args: self._fn(f"{n}_{s}", res, args)  # noqa: E731
        for s in ("n_segments", "point_size", "tangent_size", "param_size", "curve_size"):
            get(s, C.c_int, [])
        get("manifold", C.c_char_p, [])
        self._check_library()
        ws = C.POINTER(_Workspace)
        self._f = get("f", C.c_int, [_DP, _DP, _DP, _DP, _DP, ws])
        self._fb = get("f_batch", C.c_int, [C.c_int, _DP, _DP, _DP, ws])
        self._roll = get("rollout", C.c_int, [_DP, _DP, C.c_double, C.c_int, _DP, ws])
        # warm-started rollouts with options and counters (libraries of a plain CurveDS)
        self._roll_opts = get("rollout_opts", C.c_int, [_DP, _DP, C.c_double, C.c_int, C.c_int, _DP, _DP,
                                                        C.POINTER(C.c_longlong), ws]) \
            if manifest.get("rollout") == "warm" else None
        self._prep = get("prepare", C.c_int, [_DP, _DP, C.c_double, _DP, _DP, ws])
        sizes = [C.c_longlong() for _ in range(4)]
        get("work_sizes", None, [C.POINTER(C.c_longlong)] * 4)(*[C.byref(s) for s in sizes])
        self._sizes = tuple(max(int(s.value), 1) for s in sizes)
        # work arrays, allocated once (more for parallel batch rollouts, on first use)
        self._wsp, self._ws_keep = self._new_workspace()
        self._pool = None
        self._pool_ws = []
        self._npt, self._ntg = int(np.prod(self.point_shape)), int(np.prod(self.tangent_shape))
        self._x = np.zeros(self._npt)
        self._fo = np.zeros(self._ntg)
        self._so = np.zeros(1)
        self._po = np.zeros(self._npt)
        self._P = np.array(manifest["params"], dtype=float)
        if self._P.size != manifest["param_size"]:
            raise EvaluatorMismatch("manifest parameters do not match its param_size")
        self._check_checksum()
        self._xp, self._fp, self._sp, self._pp = (a.ctypes.data_as(_DP) for a in (self._x, self._fo, self._so, self._po))
        self._Pp = self._P.ctypes.data_as(_DP)
        # the hot path calls the raw symbol without argtypes conversion, with prebuilt pointers
        self._f_raw = self._lib[f"{n}_f"]          # a separate function object (no argtypes)
        self._f_raw.restype = C.c_int
        self._f_args = (C.c_void_p(self._x.ctypes.data), C.c_void_p(self._P.ctypes.data),
                        C.c_void_p(self._fo.ctypes.data), None, None, self._wsp)
        # variable damping (VariableDampingDS.generate): f is D(x) f(x); D(x) on request
        self._damp = manifest.get("damping")
        if self._damp:
            nd = int(self._damp["n"])
            self._dmp = get("damping", C.c_int, [_DP] * 8 + [ws])
            self._Do, self._fno, self._do = np.zeros(nd * nd), np.zeros(self._ntg), np.zeros(1)
            self._dmp_raw = self._lib[f"{n}_damping"]
            self._dmp_raw.restype = C.c_int
            self._dmp_args = tuple(C.c_void_p(a.ctypes.data) for a in
                                   (self._x, self._P, self._fo, self._Do, self._fno, self._do, self._so,
                                    self._po)) + (self._wsp,)

    def _new_workspace(self):
        n_arg, n_res, n_iw, n_w = self._sizes
        arg, res = (_DP * n_arg)(), (_DP * n_res)()
        iw, w = np.zeros(n_iw, dtype=np.int64), np.zeros(n_w)
        ws = _Workspace(C.cast(arg, C.POINTER(_DP)), C.cast(res, C.POINTER(_DP)),
                        iw.ctypes.data_as(C.POINTER(C.c_longlong)), w.ctypes.data_as(_DP))
        return C.pointer(ws), (arg, res, iw, w, ws)   # keep the buffers alive with the pointer

    def _fn(self, sym, restype, argtypes):
        try:
            f = getattr(self._lib, sym)
        except AttributeError:
            raise EvaluatorMismatch(f"library {self.directory} has no symbol {sym}: built under another name?") from None
        f.restype = restype
        f.argtypes = argtypes
        return f

    def _check_library(self):
        m, n = self.manifest, self.name
        lib_m = getattr(self._lib, f"{n}_manifold")().decode()
        checks = [("manifold", lib_m, m["manifold_name"]),
                  ("segments", getattr(self._lib, f"{n}_n_segments")(), m["n_segments"]),
                  ("point size", getattr(self._lib, f"{n}_point_size")(), int(np.prod(m["point_shape"]))),
                  ("parameter size", getattr(self._lib, f"{n}_param_size")(), m["param_size"]),
                  ("curve size", getattr(self._lib, f"{n}_curve_size")(), m["curve_size"])]
        if "projection_manifold_name" in m:
            sym = getattr(self._lib, f"{n}_projection_manifold", None)
            if sym is None:
                raise EvaluatorMismatch(f"library {self.directory} has no {n}_projection_manifold: built by "
                                        f"another version?")
            sym.restype = C.c_char_p
            checks.append(("projection manifold", sym().decode(), m["projection_manifold_name"]))
        for what, got, want in checks:
            if got != want:
                raise EvaluatorMismatch(f"library {self.directory}: {what} is {got}, its manifest says {want}")

    def _check_checksum(self):
        """The library's NAME_params_checksum of the manifest's P equals Python's (libraries of
        format version ≥ 4; their manifests carry ``params_crc32``)."""
        sym = getattr(self._lib, f"{self.name}_params_checksum", None)
        if sym is None:
            if "params_crc32" in self.manifest:
                raise EvaluatorMismatch(f"library {self.directory} has no {self.name}_params_checksum but its "
                                        f"manifest has 'params_crc32': built by another version?")
            return
        sym.restype, sym.argtypes = C.c_uint32, [_DP]
        got, want = int(sym(self._P.ctypes.data_as(_DP))), params_crc32(self._P)
        if got != want:
            raise EvaluatorMismatch(f"library {self.directory}: {self.name}_params_checksum gives 0x{got:08x}, "
                                    f"Python's CRC-32 of the same P 0x{want:08x}")

    # -- parameters -------------------------------------------------------------------------
    @property
    def params(self) -> np.ndarray:
        return self._P.copy()

    def set_curve(self, curve, k_tc=None, k_nc=None, k_g=None, duration=None, extension=None, phase=None):
        """Re-target to another curve (same manifold and J) through the generated prepare.

        ``phase``: a PhaseCurve (or its to_vector()) for a library built with a phase layer of
        the same number of segments. Default: for a library generated from a DS that ran its
        curve's own timing (``CurveDS(phase="auto")``, the default), the new curve's timing
        (uniform if it has none), stretched to ``duration``; otherwise the phase the evaluator
        holds (a speed limit stays)."""
        with self._lock:
            out, g, ph = self._prepared(curve, k_tc, k_nc, k_g, duration, extension, phase)
            self._P[:] = out
            self.manifest["gains"] = g
            if ph is not None:
                self.manifest["phase"] = ph.tolist()

    def params_for(self, curve, k_tc=None, k_nc=None, k_g=None, duration=None, extension=None,
                   phase=None) -> np.ndarray:
        """The parameter vector P that :meth:`set_curve` with these arguments would set (the
        evaluator is left as it is): e.g. to check a stored P against the curve it came from."""
        with self._lock:
            return self._prepared(curve, k_tc, k_nc, k_g, duration, extension, phase)[0]

    def _prepared(self, curve, k_tc, k_nc, k_g, duration, extension, phase):
        """(P, gains, phase vector or None) from the generated prepare; call with the lock held."""
        src, doc = curve_document(curve)
        vec = np.ascontiguousarray(check_curve(self.manifest, doc, src))
        nph = int(self.manifest.get("phase_size", 0))
        g = dict(self.manifest["gains"])
        for k, v in (("k_tc", k_tc), ("k_nc", k_nc), ("k_g", k_g), ("duration", duration)):
            if v is not None:
                if not (np.isfinite(v) and v > 0):
                    raise ValueError(f"set_curve: {k} must be positive and finite, got {show(v)}")
                g[k] = float(v)
        if phase is None:
            ph = next_phase(self.manifest, doc, g["duration"])
        else:
            ph = np.asarray(phase.to_vector() if hasattr(phase, "to_vector") else phase, dtype=float).ravel()
        if ph.size != nph:
            raise EvaluatorMismatch(f"phase vector has {ph.size} entries, the evaluator expects {nph}")
        ph = np.ascontiguousarray(ph) if nph else np.zeros(1)
        gains = np.array([g["k_tc"], g["k_nc"], g["k_g"], g["duration"]])
        ext = extension if extension is not None else (self.manifest.get("extension") or -1.0)
        out = self._P.copy()       # prepare writes the DS part; a damping tail stays as it is
        rc = self._prep(vec.ctypes.data_as(_DP), gains.ctypes.data_as(_DP), float(ext),
                        ph.ctypes.data_as(_DP), out.ctypes.data_as(_DP), self._wsp)
        if rc != 0 or not np.all(np.isfinite(out)):
            raise ValueError("set_curve: the curve gives non-finite DS parameters")
        return out, g, (ph if nph else None)

    # -- queries ------------------------------------------------------------------------------
    def _point(self, x):
        """One point: shape checked, then finiteness and the manifold (maybe projected)."""
        x = np.asarray(x, dtype=float)
        if x.shape != self.point_shape:
            raise ValueError(f"evaluator: x must have shape {self.point_shape}, got {x.shape}")
        if x.ndim == 1:
            return self._check.vector(x)
        return self._check.check(x[None], True)[0]

    def f(self, x):
        """Tangent vector f(x) (Lie groups: body frame). The hot path: the point check (≈ 0.3 µs on
        S²), one copy in, one C call with prebuilt pointers, one copy out, one finiteness test of
        the output."""
        x = self._point(x)
        xv = x if x.ndim == 1 else x.T.ravel()
        with self._lock:
            self._x[:] = xv
            rc = self._f_raw(*self._f_args)
            out = self._fo.copy()
        if rc != 0:
            raise RuntimeError("evaluator: f failed")
        if not math.isfinite(sum(out.tolist())) and not np.isfinite(out).all():   # (the sum may overflow)
            raise FloatingPointError(f"evaluator: non-finite velocity at {x}")
        return out if x.ndim == 1 else _unvec(out, self.tangent_shape)

    __call__ = f

    def evaluate(self, x):
        """dict(f, s, pi) for one point."""
        x = self._point(x)
        with self._lock:
            self._x[:] = x.ravel(order="F")
            if self._f(self._xp, self._Pp, self._fp, self._sp, self._pp, self._wsp) != 0:
                raise RuntimeError("evaluator: f failed")
            f, s, p = self._fo.copy(), float(self._so[0]), self._po.copy()
        return {"f": _unvec(f, self.tangent_shape), "s": s, "pi": _unvec(p, self.point_shape)}

    def phase(self, x):
        return self.evaluate(x)["s"]

    def project(self, x):
        return self.evaluate(x)["pi"]

    # -- variable damping -------------------------------------------------------------------
    def _need_damping(self):
        if not self._damp:
            raise AttributeError("evaluator: this library has no variable damping "
                                 "(generate it from a VariableDampingDS)")

    def damping(self, x):
        """dict(D (n, n), Df = D(x) f(x), f (nominal), dist = d(x, π(x)), s = s̃(x), pi = π(x)) for one
        point, from one C call (what a control tick needs)."""
        self._need_damping()
        x = self._point(x)
        n = int(self._damp["n"])
        with self._lock:
            self._x[:] = x.ravel(order="F")
            rc = self._dmp_raw(*self._dmp_args)
            D = self._Do.reshape(n, n).T.copy()     # column-major in C
            Df, f, dist = self._fo.copy(), self._fno.copy(), float(self._do[0])
            s, pi = float(self._so[0]), self._po.copy()
        if rc != 0 or not np.isfinite(Df).all():
            raise FloatingPointError(f"evaluator: damping failed or non-finite at {x}")
        return {"D": D, "Df": _unvec(Df, self.tangent_shape), "f": _unvec(f, self.tangent_shape), "dist": dist,
                "s": s, "pi": _unvec(pi, self.point_shape)}

    def set_damping(self, schedule=None, threshold=None):
        """Re-target the damping schedule (same kind and size: an object with ``param_vector()``
        or the vector itself) and/or the blend threshold, without recompiling."""
        self._need_damping()
        n0 = int(self.manifest["ds_param_size"])
        ns = int(self._damp["schedule_size"])
        with self._lock:
            tail = self._P[n0:].copy()
        if schedule is not None:
            if hasattr(schedule, "to_dict") and schedule.to_dict().get("kind") != self._damp["schedule"]["kind"]:
                raise EvaluatorMismatch(f"schedule is {schedule.to_dict().get('kind')}, the library was built "
                                        f"for {self._damp['schedule']['kind']}")
            v = np.asarray(schedule.param_vector() if hasattr(schedule, "param_vector") else schedule,
                           dtype=float).ravel()
            if v.size != ns or not np.all(np.isfinite(v)):
                raise EvaluatorMismatch(f"schedule has {v.size} parameters, the library expects {ns} finite ones")
            tail[:ns] = v
        if threshold is not None:
            if not (np.isfinite(threshold) and threshold > 0):
                raise ValueError(f"set_damping: threshold must be a positive distance, got {show(threshold)}")
            tail[ns] = float(threshold)
        with self._lock:
            self._P[n0:] = tail
            if schedule is not None and hasattr(schedule, "to_dict"):
                self._damp["schedule"] = schedule.to_dict()
            if threshold is not None:
                self._damp["threshold"] = float(threshold)

    def f_batch(self, X):
        """(B, *point_shape) → (B, *tangent_shape)."""
        X = np.asarray(X, dtype=float)
        if X.ndim != 1 + len(self.point_shape) or X.shape[1:] != self.point_shape:
            raise ValueError(f"evaluator: X must have shape (B, {self.point_shape}), got {X.shape}")
        X = self._check.check(X)
        Xv = _vec(X, self.point_shape)
        F = np.zeros((X.shape[0], self._ntg))
        with self._lock:
            rc = self._fb(X.shape[0], Xv.ctypes.data_as(_DP), self._Pp, F.ctypes.data_as(_DP), self._wsp)
        if rc != 0 or not np.isfinite(F).all():
            raise FloatingPointError("evaluator: f_batch failed or gave non-finite velocities")
        return _unvec(F, self.tangent_shape)

    #: threads for batch rollouts (each start is independent; one workspace per thread)
    parallel_workers: int = min(4, os.cpu_count() or 1)

    def rollout(self, x0, dt: float, n_steps: int, warm_start: bool = True, check_every: int = 1,
                return_stats: bool = False):
        """(n_steps + 1, *point_shape) for one start, or (B, n_steps + 1, ...) for a batch; a batch
        is spread over ``parallel_workers`` threads (set it to 1 for a single thread).

        ``warm_start``, ``check_every`` and ``return_stats`` as :meth:`CurveDS.rollout` (libraries
        of a plain CurveDS; a wrapper's library runs its own step and ignores them)."""
        dt, n, check_every = rollout_args("evaluator", dt, n_steps, check_every)
        mode = check_every if warm_start else -1
        x0 = np.asarray(x0, dtype=float)
        single = x0.shape == self.point_shape
        xb = x0[None] if single else x0
        if xb.ndim != 1 + len(self.point_shape) or xb.shape[1:] != self.point_shape:
            raise ValueError(f"evaluator: x0 must have shape {self.point_shape} or (B, ...), got {x0.shape}")
        xb = self._check.check(xb, single)
        Xv = _vec(xb, self.point_shape)
        B = xb.shape[0]
        out = np.zeros((B, n + 1, self._npt))
        with self._lock:
            P = self._P.copy()                  # a consistent snapshot for all workers
        Pp = P.ctypes.data_as(_DP)

        counters = np.zeros((B, len(COUNTERS)), dtype=np.int64)

        def work(idx, wsp):
            for b in idx:
                if self._roll_opts is not None:
                    rc = self._roll_opts(Xv[b].ctypes.data_as(_DP), Pp, float(dt), n, mode, out[b].ctypes.data_as(_DP),
                                         None, counters[b].ctypes.data_as(C.POINTER(C.c_longlong)), wsp)
                else:
                    rc = self._roll(Xv[b].ctypes.data_as(_DP), Pp, float(dt), n, out[b].ctypes.data_as(_DP), wsp)
                if rc != 0:
                    raise RuntimeError("evaluator: rollout failed")

        workers = min(self.parallel_workers, B)
        if workers <= 1:
            with self._lock:
                work(range(B), self._wsp)
        else:
            # ctypes releases the GIL during the C call: starts run in parallel, one workspace each
            with self._lock:
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(self.parallel_workers)
                while len(self._pool_ws) < workers:
                    self._pool_ws.append(self._new_workspace())
                futs = [self._pool.submit(work, range(k, B, workers), self._pool_ws[k][0]) for k in range(workers)]
                for f in futs:
                    f.result()
        if not np.isfinite(out).all():
            raise FloatingPointError("evaluator: rollout produced non-finite states")
        res = _unvec(out, self.point_shape)
        res = res[0] if single else res
        if return_stats:
            return res, dict(zip(COUNTERS, map(int, counters.sum(0))))
        return res


# -- what needs CasADi, reached through a registry ---------------------------------------
#: where each CasADi-side function of the evaluators lives, as an entry point
#: "module:attribute", resolved on first use (so this module imports neither CasADi nor the DS):
#:
#: * ``"evaluator"``: the no-library fallback, a factory (directory, manifest, canonicalize,
#:   point_tol) → an evaluator with this module's API; default the in-process CasADi evaluator
#:   (:class:`cdsm_casadi.extensions.fallback.CasadiEvaluator`, which needs CasADi and the DS);
#: * ``"multi_parameters"``: (manifest, curves, bundles) → (P, C) of a generated multi-curve
#:   evaluator for new curves (:meth:`cdsm_casadi.evaluators.multi_evaluator.MultiEvaluator.set_curves`;
#:   default :func:`cdsm_casadi.extensions.fallback.multi_parameters`).
FALLBACK_ENTRY_POINTS = {"evaluator": "cdsm_casadi.extensions.fallback:CasadiEvaluator",
                         "multi_parameters": "cdsm_casadi.extensions.fallback:multi_parameters"}
#: the no-library fallback's entry point (``FALLBACK_ENTRY_POINTS["evaluator"]``)
FALLBACK_ENTRY_POINT = FALLBACK_ENTRY_POINTS["evaluator"]
_fallback_lock = threading.Lock()
_fallback_registry: dict = {}


def _fallback_kind(kind: str, who: str) -> str:
    if kind not in FALLBACK_ENTRY_POINTS:
        raise ValueError(f"{who}: unknown kind {show(kind)} (one of {', '.join(FALLBACK_ENTRY_POINTS)})")
    return kind


def register_fallback(factory, kind: str = "evaluator") -> None:
    """Use ``factory`` for ``kind`` (see :data:`FALLBACK_ENTRY_POINTS`; default: the evaluator
    wherever a library is missing) instead of its entry point."""
    if not callable(factory):
        raise TypeError(f"register_fallback: expected a callable, got {type(factory).__name__}")
    with _fallback_lock:
        _fallback_registry[_fallback_kind(kind, "register_fallback")] = factory


def fallback(kind: str = "evaluator"):
    """The function registered for ``kind``, else its entry point in
    :data:`FALLBACK_ENTRY_POINTS` (imported once)."""
    with _fallback_lock:
        if _fallback_kind(kind, "fallback") not in _fallback_registry:
            module, _, attr = FALLBACK_ENTRY_POINTS[kind].partition(":")
            _fallback_registry[kind] = getattr(importlib.import_module(module), attr)
        return _fallback_registry[kind]


def __getattr__(name):
    if name == "CasadiEvaluator":     # where it was before it moved to cdsm_casadi.extensions.fallback
        return getattr(importlib.import_module("cdsm_casadi.extensions.fallback"), name)
    raise AttributeError(f"module {show(__name__)} has no attribute {show(name)}")


def load_evaluator(directory, curve=None, canonicalize: bool = False, point_tol: float | None = None,
                   manifest: dict | None = None, manifest_file=None):
    """Load the evaluator written by :meth:`CurveDS.generate` / ``cdsm codegen``.

    Uses the compiled library through ctypes (numpy only). Without the library (no compiler
    when it was generated) it falls back to in-process CasADi with a warning. ``curve``
    (optional: BezierCurve, its dict or JSON file, or a flat vector) re-targets the evaluator;
    a curve on another manifold or with another number of segments raises EvaluatorMismatch.
    Query points more than ``point_tol`` (default: the manifest's, 1e-6) off the manifold raise
    ``ValueError``; ``canonicalize=True`` projects those off by at most 1e-2 instead.

    The manifest is the cdsm-evaluator ``*.json`` in ``directory``, or ``manifest`` (its dict,
    already read, e.g. by :func:`cdsm_casadi.load_skill` after comparing the file's sha256;
    ``manifest_file`` names it in messages). Its ``params`` must match its ``params_crc32``
    (``CurveFileError`` otherwise) and the library's ``NAME_params_checksum`` must agree with
    Python's (:func:`cdsm_casadi.core.checksum.params_crc32`; ``EvaluatorMismatch``).
    """
    directory = Path(directory)
    if manifest is None:
        manifest = _manifest(directory)
    else:
        manifest = _check_manifest(manifest, str(manifest_file or directory / f"{manifest.get('name')}.json"))
    lib_path = directory / manifest["library"]
    if lib_path.exists():
        ev = Evaluator(directory, manifest, C.CDLL(str(lib_path.resolve())), canonicalize, point_tol)
    else:
        warnings.warn(f"load_evaluator: {lib_path.name} not found (no compiler when it was generated?); "
                      "falling back to the in-process CasADi function, which is slower")
        ev = fallback()(directory, manifest, canonicalize, point_tol)
    if curve is not None:
        ev.set_curve(curve)
    return ev


def load_casadi_functions(directory) -> dict:
    """The generated CasADi functions (NAME_eval, NAME_step, NAME_prepare_casadi) via casadi.external."""
    import casadi as ca   # optional here: the ctypes evaluator runs without CasADi
    directory = Path(directory)
    m = _manifest(directory)
    lib = str((directory / m["library"]).resolve())
    n = m["name"]
    return {k: ca.external(f"{n}_{k}", lib) for k in ("eval", "step", "prepare_casadi")}
