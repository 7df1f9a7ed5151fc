"""A generated multi-curve evaluator, through ctypes and numpy (layer 5, the evaluator, several curves).

:class:`MultiEvaluator` loads what :func:`cdsm_casadi.execution.multi_codegen.generate` wrote (the
manifest ``name.json`` and the library): ``f``, ``f_batch``, ``rollout`` (the warm-started C
loop, or blocks of full projections) and ``set_curves``. :class:`MultiDriver` calls the
warm-started loop of :mod:`cdsm_casadi.symbolic.multi_rollout` in a library (this evaluator's, or the
in-process one of :mod:`cdsm_casadi.execution.multi_runtime`). It depends on nothing above it but the
manifest format; the CasADi part of ``set_curves`` (every slot's DS parameters, the refitted far
curves) is reached through the evaluator's fallback registry
(:func:`cdsm_casadi.evaluators.evaluator.fallback` ``("multi_parameters")``:
:func:`cdsm_casadi.extensions.fallback.multi_parameters` by default), not an import.
"""
from __future__ import annotations

import ctypes as C
import json
import threading
from pathlib import Path

import numpy as np

from ..core._layout import MULTI_FORMAT as FORMAT
from ..core._layout import MULTI_ROLLOUT_COUNTERS as COUNTERS
from ..core._layout import RETURN_CODES, PointCheck, from_cols, rollout_args, spd_code, to_cols
from ..core.checksum import params_crc32, params_crc32_hex
from ..core.messages import show
from .evaluator import fallback


def _size(shape) -> int:
    return int(np.prod(shape))


class MultiDriver:
    """``<prefix>_rollout_batch`` of a compiled library through ctypes; one set of work arrays
    per calling thread (several threads may roll out at once)."""

    def __init__(self, lib_path: str, prefix: str):
        lib = C.CDLL(str(lib_path))
        self._fn = getattr(lib, f"{prefix}_rollout_batch")
        self._fn.restype = C.c_int
        vp = C.c_void_p
        self._fn.argtypes = [C.c_int, vp, vp, vp, vp, C.c_double, C.c_int, C.c_double, vp, vp, vp, vp, vp, vp]
        self._fn_threads = getattr(lib, f"{prefix}_rollout_batch_threads", None)
        if self._fn_threads is not None:
            self._fn_threads.restype = C.c_int
            self._fn_threads.argtypes = [C.c_int] + self._fn.argtypes
        sizes = [C.c_longlong() for _ in range(4)]
        getattr(lib, f"{prefix}_work_sizes")(*[C.byref(v) for v in sizes])
        self._sizes = tuple(max(int(v.value), 1) for v in sizes)
        self._lib = lib
        self._local = threading.local()

    def _new_work(self):
        n_arg, n_res, n_iw, n_w = self._sizes
        bufs = ((C.c_void_p * n_arg)(), (C.c_void_p * n_res)(), np.zeros(n_iw, dtype=np.int64),
                np.zeros(n_w))
        return (C.addressof(bufs[0]), C.addressof(bufs[1]), bufs[2].ctypes.data, bufs[3].ctypes.data), bufs

    def _work(self, threads: int):
        """The calling thread's work arrays: ``threads`` sets, and their pointer tables."""
        loc = self._local
        if not hasattr(loc, "work"):
            loc.work, loc.tables = [self._new_work()], {}
        while len(loc.work) < threads:
            loc.work.append(self._new_work())
        if threads > 1 and threads not in loc.tables:
            tabs = [(C.c_void_p * threads)(*[w[0][k] for w in loc.work[:threads]]) for k in range(4)]
            loc.tables[threads] = (tabs, [C.addressof(t) for t in tabs])
        return loc

    @property
    def has_threads(self) -> bool:
        return self._fn_threads is not None

    def rollout(self, X0, P, H, A, dt: float, n: int, stats=None, threads: int = 1, *,
                prune: float) -> np.ndarray:
        """B starts X0 (B, npt) → X (B, n + 1, npt). P, H as the multi-curve graph's inputs, A (its
        C) flattened column-major; ``stats``: an int64 array of len(COUNTERS), accumulated;
        ``threads``: the batch split over that many POSIX threads (where the library has them);
        ``prune``: the loop's pruning threshold (0: off; see the C loop; ``MultiCurveDS`` passes
        its ``effective_prune``, :class:`MultiEvaluator` its manifest's)."""
        X0 = np.ascontiguousarray(X0, dtype=float)
        B, npt = X0.shape
        X = np.empty((B, n + 1, npt))
        P = np.ascontiguousarray(P, dtype=float)
        H = np.ascontiguousarray(H, dtype=float)
        A = np.ascontiguousarray(A, dtype=float).ravel()
        if stats is None:
            st = np.zeros(len(COUNTERS), dtype=np.int64)
        else:
            st = stats
            if not (isinstance(st, np.ndarray) and st.dtype == np.int64 and st.ndim == 1
                    and st.size >= len(COUNTERS) and st.flags.c_contiguous and st.flags.writeable):
                raise ValueError(f"rollout: stats must be a writeable int64 array of {len(COUNTERS)} "
                                 f"counters {COUNTERS}, got {type(st).__name__} "
                                 f"{getattr(st, 'dtype', '')} {getattr(st, 'shape', '')}")
        prune = float(prune)
        if not (0.0 <= prune < 1.0):
            raise ValueError(f"rollout: prune must lie in [0, 1), got {show(prune)}")
        T = max(1, min(int(threads), B, 64)) if self._fn_threads is not None else 1
        loc = self._work(T)
        ptrs = (X0.ctypes.data, P.ctypes.data, H.ctypes.data, A.ctypes.data, float(dt), int(n), prune,
                X.ctypes.data, st.ctypes.data)
        if T == 1:
            rc = self._fn(B, *ptrs, *loc.work[0][0])
        else:
            rc = self._fn_threads(T, B, *ptrs, *loc.tables[T][1])
        if rc:
            raise FloatingPointError("MultiCurveDS.rollout: a generated function failed in the warm loop")
        return X


def _addr(a: np.ndarray) -> int:
    """Data address of a writable C-contiguous array (``from_buffer``: cheaper than ``.ctypes``)."""
    return C.addressof(C.c_char.from_buffer(a))


class _CFunction:
    """One generated Function through ctypes, per calling thread: its own work arrays, input
    buffers for the per-call inputs (``copied``: {index: size}), result buffers and the
    pointer arrays, all made once. The other inputs point at the arrays of the evaluator's
    current state (P, H, A), re-bound when the state object changes (``set_curves``)."""

    def __init__(self, lib, sym: str, copied: dict, n_out: list):
        self._f = lib[sym]
        self._f.restype = C.c_int
        self._f.argtypes = [C.c_void_p] * 4 + [C.c_int]
        work = lib[f"{sym}_work"]
        work.restype = C.c_int
        sz = [C.c_longlong() for _ in range(4)]
        work(*[C.byref(v) for v in sz])
        self._sizes = tuple(max(int(v.value), 1) for v in sz)
        self._copied, self._n_out = dict(copied), list(n_out)
        self._local = threading.local()

    def _thread(self):
        n_arg, n_res, n_iw, n_w = self._sizes
        arg, res = (C.c_void_p * n_arg)(), (C.c_void_p * n_res)()
        iw, w = np.zeros(n_iw, dtype=np.int64), np.zeros(n_w)
        ins = {i: np.zeros(n) for i, n in self._copied.items()}
        outs = [np.zeros(n) for n in self._n_out]
        for i, a in ins.items():
            arg[i] = _addr(a)
        for i, r in enumerate(outs):
            res[i] = _addr(r)
        t = self._local.t = [ins, outs, (C.addressof(arg), C.addressof(res), _addr(iw), _addr(w)),
                             None, (arg, res, iw, w)]
        return t

    def __call__(self, state: dict, values: dict) -> list:
        """Run with ``values`` copied into the per-call inputs and ``state`` ({index: array})
        pointed at; returns the calling thread's result buffers (copy before its next call)."""
        try:
            t = self._local.t
        except AttributeError:
            t = self._thread()
        ins, outs, addrs = t[0], t[1], t[2]
        if t[3] is not state:
            arg = t[4][0]
            for i, a in state.items():
                arg[i] = _addr(a)
            t[3] = state          # (keeps the bound arrays alive)
        for i, v in values.items():
            ins[i][:] = v
        if self._f(*addrs, 0) != 0:
            raise RuntimeError("MultiEvaluator: the generated function failed")
        return outs


class _Workspace(C.Structure):
    _fields_ = [("arg", C.c_void_p), ("res", C.c_void_p), ("iw", C.c_void_p), ("w", C.c_void_p)]


def _old_format(found) -> str:
    """What a manifest of another format is, in words, for the refusal."""
    prefix = FORMAT.rsplit("/", 1)[0] + "/"
    if isinstance(found, str) and found.startswith(prefix):
        v = found[len(prefix):]
        if v.isdigit() and int(v) < int(FORMAT.rsplit("/", 1)[1]):
            return (f"{show(found)}, an older format (its library is NAME.so, without the checked entry points "
                    f"NAME_query_checked / NAME_rollout_checked and the parameter checksums)")
    return show(found)


class MultiEvaluator:
    """A generated multi-curve evaluator (numpy + ctypes): :meth:`f`, :meth:`query`,
    :meth:`f_batch`, :meth:`rollout`, :meth:`check_point`, :meth:`set_curves`. Thread-safe
    (per-thread work arrays; set_curves swaps the parameters in one assignment).

    ``f``, ``query`` and the warm ``rollout`` call the library's checked entry points
    (``NAME_query_checked``, ``NAME_rollout_checked``): the C code checks the point (the
    manifest's ``point_check``), the arguments, the output and, in a rollout, every new state,
    and a return code other than ``NAME_OK`` becomes a ``ValueError`` (a bad point or argument)
    or ``FloatingPointError`` (a non-finite result, a step off the manifold) naming the defect.
    ``f_batch`` and ``rollout(warm_start=False)`` check their points in numpy first
    (:class:`~cdsm_casadi.core._layout.PointCheck`, the same rule) and their output after.

    Loading checks that the manifest's parameters, H and C have the CRC-32 it records
    (``params_crc32``, ``h_crc32``, ``c_crc32``: :func:`cdsm_casadi.core.checksum.params_crc32_hex`,
    the single curve's checksum) and that the library was generated with them (its ``NAME_crc32``
    of its defaults): a manifest beside another generation's library is refused.
    """

    #: the return codes of the library's checked calls (``NAME_<KEY>`` in its header)
    codes = dict(RETURN_CODES)

    def __init__(self, manifest_path):
        path = Path(manifest_path)
        try:
            man = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"MultiEvaluator: cannot read manifest {path}: {exc}") from None
        if not isinstance(man, dict) or man.get("format") != FORMAT:
            found = man.get("format") if isinstance(man, dict) else type(man).__name__
            raise ValueError(f"MultiEvaluator: {path} is not a {FORMAT} manifest (found "
                             f"{_old_format(found)}: generate it again with this version)")
        try:
            self._load(path, man)
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"MultiEvaluator: manifest {path} lacks or mis-types {exc}") from None
        except AttributeError as exc:       # a symbol missing from the library (ctypes)
            raise ValueError(f"MultiEvaluator: the library {self.library_path} does not match {path}: {exc}; "
                             f"generate them again together") from None

    def _load(self, path, man):
        self.manifest, self.directory = man, path.parent
        self.library_path = str((path.parent / man["library"]).resolve())
        try:
            lib = C.CDLL(self.library_path)
        except OSError as exc:
            raise ValueError(f"MultiEvaluator: cannot load the library {self.library_path} that {path} names "
                             f"({exc})") from None
        self._lib = lib
        self.name = n = man["name"]
        mf = man["manifold"]
        self.point_shape, self.tangent_shape = tuple(mf["point_shape"]), tuple(mf["tangent_shape"])
        self.n_curves = int(man["n_curves"])
        self.n_slots = K = self.n_curves + int(man["n_far"])
        npt, ntg = _size(self.point_shape), _size(self.tangent_shape)
        #: the library's batch of points per call and steps per rollout block (the manifest's)
        self.batch, self.block = B, S = int(man["batch"]), int(man["block"])
        outs = [ntg, K, K, K, K, 1]
        self._batch = _CFunction(lib, f"{n}_batch", {0: npt * B}, [k * B for k in outs])
        self._block = _CFunction(lib, f"{n}_rollout_block", {0: npt * B, 4: 1}, [npt * S * B])
        pc = man["point_check"]
        #: the point check's tolerance (the library's NAME_POINT_TOL)
        self.point_tol = float(pc["tol"])
        self._constraint = dict(pc["constraint"])
        self._check = PointCheck("MultiEvaluator", mf["name"], self.point_shape, self._constraint, self.point_tol)
        vp = C.c_void_p
        self._query = lib[f"{n}_query_checked"]
        self._query.restype, self._query.argtypes = C.c_int, [vp] * 7
        self._roll = lib[f"{n}_rollout_checked"]
        self._roll.restype = C.c_int
        self._roll.argtypes = [vp, vp, vp, vp, C.c_double, C.c_int, vp, vp, vp]
        self._check_c = lib[f"{n}_check_point"]
        self._check_c.restype, self._check_c.argtypes = C.c_int, [vp]
        self._crc32_c = lib[f"{n}_crc32"]
        self._crc32_c.restype, self._crc32_c.argtypes = C.c_uint32, [vp, C.c_longlong]
        sizes = [C.c_longlong() for _ in range(4)]
        lib[f"{n}_api_work_sizes"](*[C.byref(v) for v in sizes])
        self._sizes = tuple(max(int(v.value), 1) for v in sizes)
        self._local = threading.local()
        P = np.array(man["parameters"], dtype=float)
        H = np.array(man["H"], dtype=float)
        A = np.ascontiguousarray(np.array(man["C"], dtype=float).T).ravel()
        self._verify_checksums(path, man, lib, {"params_crc32": P, "h_crc32": H, "c_crc32": A})
        self._set_state({1: P, 2: H, 3: A})
        #: the rollout's pruning threshold (the generated DS's effective_prune; 0: every slot)
        self.rollout_prune = float(man["rollout_prune"])

    def _verify_checksums(self, path, man, lib, arrays):
        n = man["name"]
        what = {"params_crc32": ("parameters", "P"), "h_crc32": ("H", "H"), "c_crc32": ("C", "C")}
        for key, a in arrays.items():
            want = man[key]
            field, x = what[key]
            if not isinstance(want, str):
                raise TypeError(f"{key} (a string '0x' + 8 hex digits)")
            if params_crc32_hex(a) != want:
                raise ValueError(f"MultiEvaluator: {path}: its {show(field)} ({a.size} numbers) have CRC-32 "
                                 f"{params_crc32_hex(a)}, its {show(key)} says {want}: the manifest was edited or "
                                 f"damaged; generate it again")
            fn = lib[f"{n}_default_{x}"]
            fn.restype = C.c_void_p
            got = f"0x{int(self._crc32_c(fn(), a.size)):08x}"
            if got != want:
                raise ValueError(f"MultiEvaluator: {self.library_path} was generated with another {x} than "
                                 f"{path} describes (CRC-32 {got}, manifest {want}): the library and the "
                                 f"manifest come from different generations; generate them again together")

    def _set_state(self, state):
        """Swap in P, H, C: the numpy arrays (f_batch, the blocks) and their addresses (the checked
        C calls), each one assignment, so a concurrent call sees the old or the new set whole."""
        self._state = state
        self._cstate = (state, tuple(_addr(state[i]) for i in (1, 2, 3)))

    def params_crc32(self) -> int:
        """:func:`cdsm_casadi.core.checksum.params_crc32` of the current P (the manifest's, or
        the one :meth:`set_curves` computed): what ``NAME_params_checksum(P)`` gives for that P in C
        (``params_crc32_hex`` writes it as the manifest does)."""
        return params_crc32(self._state[1])

    # -- the checked C calls ------------------------------------------------------------------
    def _thread(self):
        """The calling thread's workspace and buffers for the checked calls (made once)."""
        try:
            return self._local.t
        except AttributeError:
            pass
        n_arg, n_res, n_iw, n_w = self._sizes
        arg, res = (C.c_void_p * n_arg)(), (C.c_void_p * n_res)()
        iw, w = np.zeros(n_iw, dtype=np.int64), np.zeros(n_w)
        ws = _Workspace(C.addressof(arg), C.addressof(res), _addr(iw), _addr(w))
        x, f, wt = np.zeros(_size(self.point_shape)), np.zeros(_size(self.tangent_shape)), np.zeros(self.n_slots)
        done = C.c_int(0)
        t = self._local.t = (x, f, wt, _addr(x), _addr(f), _addr(wt), C.addressof(ws), done, C.addressof(done),
                             (arg, res, iw, w, ws))
        return t

    def _raise(self, who: str, rc: int, x=None, what: str = "x"):
        """The exception for a return code of a checked call (``x``: the flat point it was given)."""
        name = self.manifest["manifold"]["name"]
        if rc == RETURN_CODES["BAD_ARGUMENT"]:
            raise ValueError(f"{who}: the library refused its arguments (a non-finite entry of P, H or C, "
                             f"or a bad dt or step count)")
        if rc in (RETURN_CODES["POINT_NONFINITE"], RETURN_CODES["POINT_NOT_UNIT"],
                  RETURN_CODES["POINT_NOT_SYMMETRIC"], RETURN_CODES["POINT_NOT_POSITIVE_DEFINITE"]):
            raise ValueError(f"{who}: {what} {self.describe_point(x, rc)} on {name}")
        if rc == RETURN_CODES["EVAL_FAILED"]:
            raise FloatingPointError(f"{who}: a generated function failed")
        if rc == RETURN_CODES["OUTPUT_NONFINITE"]:
            raise FloatingPointError(f"{who}: non-finite velocity or weights at {what} = {from_cols(x, self.point_shape)}")
        raise RuntimeError(f"{who}: the library returned the unknown code {rc}")

    def describe_point(self, x, rc: int | None = None) -> str:
        """What is wrong with the point ``x`` (flat, column-major, or point_shape) in words, e.g.
        ``is not a unit vector: |x| = 2 (| |x| - 1 | = 1 > 1e-06)``; ``rc``: the library's code for
        it (default: :meth:`check_point`'s)."""
        x = np.asarray(x, dtype=float)
        npt = _size(self.point_shape)
        if x.shape == self.point_shape:
            x = to_cols(x[None], self.point_shape)[0]
        elif x.shape != (npt,):
            raise ValueError(f"MultiEvaluator.describe_point: x must have shape {self.point_shape} or ({npt},), "
                             f"got {x.shape}")
        rc = self.check_point(from_cols(x, self.point_shape)) if rc is None else rc
        c, tol = self._constraint, self.point_tol
        if rc == RETURN_CODES["OK"]:
            return "is a point of the manifold"
        if rc == RETURN_CODES["POINT_NONFINITE"]:
            i = int(np.argmax(~np.isfinite(x)))
            return f"has non-finite entries (entry {i} is {show(float(x[i]))})"
        if rc == RETURN_CODES["POINT_NOT_UNIT"]:
            q = x[c["start"]:c["stop"]]
            nq = float(np.sqrt(q @ q))
            if c.get("what") == "quaternion" or (c["start"], c["stop"]) != (0, x.size):
                return (f"has a quaternion x[{c['start']}:{c['stop']}] (wxyz) that is not unit: |q| = {nq:.17g} "
                        f"(| |q| - 1 | = {abs(nq - 1.0):.3g} > {tol:g})")
            return f"is not a unit vector: |x| = {nq:.17g} (| |x| - 1 | = {abs(nq - 1.0):.3g} > {tol:g})"
        if rc == RETURN_CODES["POINT_NOT_SYMMETRIC"]:
            Pm = from_cols(x, self.point_shape)
            rel = spd_code(Pm.tolist(), tol)[1]
            return f"is not symmetric (|P - P^T|_F / max(1, |P|_F) = {rel:.3g} > {tol:g})"
        if rc == RETURN_CODES["POINT_NOT_POSITIVE_DEFINITE"]:
            Pm = from_cols(x, self.point_shape)
            lam = float(np.linalg.eigvalsh(0.5 * (Pm + Pm.T))[0])
            return f"is not positive definite (smallest eigenvalue {lam:.3g}; no Cholesky factor)"
        return f"is refused with code {rc}"

    def check_point(self, x) -> int:
        """The library's ``NAME_check_point`` of one point (point_shape): ``codes["OK"]`` (0) or the
        code of its first defect."""
        x = np.asarray(x, dtype=float)
        if x.shape != self.point_shape:
            raise ValueError(f"MultiEvaluator.check_point: x must have shape {self.point_shape}, got {x.shape}")
        xc = np.ascontiguousarray(to_cols(x[None], self.point_shape)[0])
        return int(self._check_c(xc.ctypes.data))

    def _query_one(self, x, who):
        """(f, weights) buffers of the calling thread after ``NAME_query_checked`` at x."""
        x = np.asarray(x, dtype=float)
        if x.shape != self.point_shape:
            if x.ndim == len(self.point_shape) + 1 and x.shape[1:] == self.point_shape:
                raise ValueError(f"{who}: one point; use f_batch for a batch")
            raise ValueError(f"{who}: x must have shape {self.point_shape} or (B, {self.point_shape}), got {x.shape}")
        t = self._thread()
        if len(self.point_shape) == 1:
            t[0][:] = x
        else:
            t[0][:] = x.T.ravel()
        _, (pa, ha, ca) = self._cstate
        rc = self._query(t[3], pa, ha, ca, t[4], t[5], t[6])
        if rc:
            self._raise(who, rc, t[0].copy())
        return t[1], t[2]

    def f(self, x) -> np.ndarray:
        """F(x) for one point (point_shape) → tangent vector, through ``NAME_query_checked``."""
        f, _ = self._query_one(x, "MultiEvaluator.f")
        return from_cols(f.copy(), self.tangent_shape)

    def query(self, x) -> dict:
        """``NAME_query_checked`` at one point: ``{"f": tangent vector, "weights": (n_slots,)}``."""
        f, w = self._query_one(x, "MultiEvaluator.query")
        return {"f": from_cols(f.copy(), self.tangent_shape), "weights": w.copy()}

    def _as_batch(self, x, who):
        """(x as a batch (B, *point_shape), whether x was one point); a wrong shape raises."""
        x = np.asarray(x, dtype=float)
        sh = self.point_shape
        single = x.shape == sh
        xb = x[None] if single else x
        if xb.ndim != 1 + len(sh) or xb.shape[1:] != sh:
            raise ValueError(f"{who}: x must have shape {sh} or (B, {sh}), got {x.shape}")
        return xb, single

    def _points(self, x, who):
        """(the batch (B, *point_shape) checked in numpy, whether x was one point)."""
        xb, single = self._as_batch(x, who)
        return self._check.check(xb, single), single

    def f_batch(self, X) -> np.ndarray:
        """F for a batch (B, *point_shape) → (B, *tangent_shape)."""
        xb, _ = self._points(X, "MultiEvaluator.f_batch")
        if xb.shape[0] != np.asarray(X).shape[0] or np.asarray(X).ndim == len(self.point_shape):
            raise ValueError("MultiEvaluator.f_batch: a batch (B, *point_shape)")
        ntg, B = _size(self.tangent_shape), xb.shape[0]
        cols = to_cols(xb, self.point_shape)
        out = np.empty((B, ntg))
        state = self._state
        for i in range(0, B, self.batch):
            chunk = cols[i:i + self.batch]
            nb = chunk.shape[0]
            if nb < self.batch:
                chunk = np.concatenate([chunk, np.repeat(chunk[-1:], self.batch - nb, 0)])
            res = self._batch(state, {0: chunk.ravel()})
            out[i:i + nb] = res[0].reshape(self.batch, ntg)[:nb]
        if not np.isfinite(out).all():
            raise FloatingPointError(f"MultiEvaluator.f_batch: non-finite velocity at point "
                                     f"{int(np.argmax(~np.isfinite(out).all(axis=1)))} of the batch")
        return from_cols(out, self.tangent_shape)

    def rollout(self, x0, dt: float, n_steps: int, warm_start: bool = True) -> np.ndarray:
        """x_{k+1} = exp_x(dt F(x)): x0 (point_shape) → (n_steps + 1, *shape), (B, *shape) →
        (B, n_steps + 1, *shape). Warm-started projections (the C loop of
        :mod:`cdsm_casadi.symbolic.multi_rollout`, as ``MultiCurveDS.rollout``) by default, one
        ``NAME_rollout_checked`` per start: a bad start raises ``ValueError`` naming it, a step
        whose new state is not finite or off the manifold ``FloatingPointError`` naming the start,
        the step and the steps completed. ``warm_start=False``: the full projection of every curve
        at every step (blocks of the one-graph field; points checked in numpy)."""
        dt, n_steps, _ = rollout_args("MultiEvaluator.rollout", dt, n_steps)
        if not warm_start:
            xb, single = self._points(x0, "MultiEvaluator.rollout")
            state, dtv = self._state, np.array([dt])

            def block(X):
                return self._block(state, {0: X, 4: dtv})[0]
            traj = block_rollout(block, to_cols(xb, self.point_shape), n_steps, self.batch, self.block)
            out = from_cols(traj, self.point_shape)
            return out[0] if single else out
        xb, single = self._as_batch(x0, "MultiEvaluator.rollout")
        cols = to_cols(xb, self.point_shape)
        B, npt = cols.shape
        X = np.empty((B, n_steps + 1, npt))
        t = self._thread()
        _, (pa, ha, ca) = self._cstate
        for b in range(B):
            where = "x0" if single else f"x0[{b}]"
            if n_steps == 0:            # the C call takes n ≥ 1: the start alone, checked
                xc = np.ascontiguousarray(cols[b])
                rc = int(self._check_c(xc.ctypes.data))
                if rc:
                    self._raise("MultiEvaluator.rollout", rc, xc, where)
                X[b, 0] = xc
                continue
            xc = np.ascontiguousarray(cols[b])
            rc = self._roll(xc.ctypes.data, pa, ha, ca, dt, n_steps, X[b].ctypes.data, t[8], t[6])
            if rc == 0:
                continue
            done = int(t[7].value)
            if rc in (RETURN_CODES["OUTPUT_NONFINITE"], RETURN_CODES["STEP_OFF_MANIFOLD"]):
                bad = X[b, done + 1].copy()
                defect = ("is not finite" if rc == RETURN_CODES["OUTPUT_NONFINITE"]
                          else f"left the manifold: it {self.describe_point(bad)}")
                raise FloatingPointError(f"MultiEvaluator.rollout: from {where}, the state after step {done + 1} "
                                         f"of {n_steps} {defect} ({done} steps completed)")
            if rc == RETURN_CODES["EVAL_FAILED"]:
                raise FloatingPointError(f"MultiEvaluator.rollout: from {where}, a generated function failed in "
                                         f"step {done + 1} of {n_steps} ({done} steps completed)")
            self._raise("MultiEvaluator.rollout", rc, xc, where)
        out = from_cols(X.reshape(-1, npt), self.point_shape).reshape((B, n_steps + 1) + self.point_shape)
        return out[0] if single else out

    def set_curves(self, curves, bundles="auto"):
        """Swap in new curves (as many as compiled, same segments and phase layers per slot).
        The bundles are recomputed (``bundles`` as for MultiCurveDS) and the far curves refitted
        to them (:func:`cdsm_casadi.extensions.grouping.far_curves`, as ``far_curves="auto"`` does; the new
        bundles must need as many far curves as compiled); every slot's parameters come from
        ``CurveDS(curve, compile=False).parameters()`` (CasADi's prepare Function; needs casadi:
        :func:`cdsm_casadi.extensions.fallback.multi_parameters`, reached through the evaluator's fallback
        registry). The weight rule's numbers are kept, the goal in H is the new curves'. No
        recompile: same library."""
        curves = list(curves)
        if len(curves) != self.n_curves:
            raise ValueError(f"MultiEvaluator.set_curves: {len(curves)} curves given, compiled for {self.n_curves}")
        P, Cf = fallback("multi_parameters")(self.manifest, curves, bundles)
        # one assignment: a concurrent call sees the old state or the new one, whole
        H = self._state[2].copy()
        H[len(self.manifest["hyper_names"]):] = to_cols(np.asarray(curves[0].end_point, dtype=float)[None],
                                                        self.point_shape)[0]
        self._set_state({1: P, 2: H, 3: np.ascontiguousarray(Cf.T).ravel()})


def block_rollout(block, cols, n_steps, batch: int, steps: int):
    """Run a rollout block function ``block(X (batch·npt,)) → (batch·steps·npt,)`` (``steps``
    steps of ``batch`` starts) over the starts ``cols`` (B, npt) → (B, n_steps + 1, npt)."""
    B, npt = cols.shape
    traj = np.empty((B, n_steps + 1, npt))
    traj[:, 0] = cols
    for b0 in range(0, B, batch):
        nb = min(batch, B - b0)
        cur = np.ascontiguousarray(np.concatenate([cols[b0:b0 + nb],
                                                   np.repeat(cols[b0 + nb - 1:b0 + nb], batch - nb, 0)]))
        done = 0
        while done < n_steps:
            X = np.asarray(block(cur.ravel())).reshape(batch, steps, npt)
            take = min(steps, n_steps - done)
            traj[b0:b0 + nb, done + 1:done + 1 + take] = X[:nb, :take]
            cur = np.ascontiguousarray(X[:, steps - 1])
            done += take
    if not np.isfinite(traj.sum()):
        raise FloatingPointError("multi-curve rollout: non-finite state")
    return traj
