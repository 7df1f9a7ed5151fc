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
from ..core._layout import PointCheck, from_cols, rollout_args, to_cols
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


class MultiEvaluator:
    """A generated multi-curve evaluator (numpy + ctypes): :meth:`f`, :meth:`f_batch`,
    :meth:`rollout`, :meth:`set_curves`. Thread-safe (per-thread work arrays; set_curves swaps
    the parameters in one assignment)."""

    def __init__(self, manifest_path):
        path = Path(manifest_path)
        try:
            man = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"MultiEvaluator: cannot read manifest {path}: {exc}") from None
        if not isinstance(man, dict) or man.get("format") != FORMAT:
            raise ValueError(f"MultiEvaluator: {path} is not a {FORMAT} manifest (found "
                             f"{show(man.get('format') if isinstance(man, dict) else type(man).__name__)}: "
                             f"generate it again with this version)")
        try:
            self._load(path, man)
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"MultiEvaluator: manifest {path} lacks or mis-types {exc}") from None

    def _load(self, path, man):
        self.manifest, self.directory = man, path.parent
        self.library_path = str((path.parent / man["library"]).resolve())
        lib = C.CDLL(self.library_path)
        self._lib = lib
        n = man["name"]
        mf = man["manifold"]
        self.point_shape, self.tangent_shape = tuple(mf["point_shape"]), tuple(mf["tangent_shape"])
        self.n_curves = int(man["n_curves"])
        self.n_slots = K = self.n_curves + int(man["n_far"])
        npt, ntg = _size(self.point_shape), _size(self.tangent_shape)
        #: the library's batch of points per call and steps per rollout block (the manifest's)
        self.batch, self.block = B, S = int(man["batch"]), int(man["block"])
        outs = [ntg, K, K, K, K, 1]
        self._f = _CFunction(lib, f"{n}_f", {0: npt}, outs)
        self._batch = _CFunction(lib, f"{n}_batch", {0: npt * B}, [k * B for k in outs])
        self._block = _CFunction(lib, f"{n}_rollout_block", {0: npt * B, 4: 1}, [npt * S * B])
        self._check = PointCheck("MultiEvaluator", mf["name"], self.point_shape, mf["point_constraint"],
                                 float(man["ds_options"].get("point_tol", 1e-6)))
        self._state = {1: np.array(man["parameters"], dtype=float), 2: np.array(man["H"], dtype=float),
                       3: np.ascontiguousarray(np.array(man["C"], dtype=float).T).ravel()}
        self._driver = MultiDriver(self.library_path, n)
        #: the rollout's pruning threshold (the generated DS's effective_prune; 0: every slot)
        self.rollout_prune = float(man["rollout_prune"])

    def _points(self, x, who):
        x = np.asarray(x, dtype=float)
        sh = self.point_shape
        single = x.shape == sh
        xb = x[None] if single else x
        if xb.ndim != 1 + len(sh) or xb.shape[1:] != sh:
            raise ValueError(f"{who}: x must have shape {sh} or (B, {sh}), got {x.shape}")
        return self._check.check(xb, single), single

    def f(self, x) -> np.ndarray:
        """F(x) for one point (point_shape) → tangent vector."""
        x = np.asarray(x, dtype=float)
        if x.shape == self.point_shape and len(self.point_shape) == 1:    # one vector point: fast path
            res = self._f(self._state, {0: self._check.vector(x)})
        else:
            xb, single = self._points(x, "MultiEvaluator.f")
            if not single:
                raise ValueError("MultiEvaluator.f: one point; use f_batch for a batch")
            res = self._f(self._state, {0: to_cols(xb, self.point_shape)[0]})
        if not np.isfinite(res[0]).all():
            raise FloatingPointError("MultiEvaluator.f: non-finite velocity")
        return from_cols(res[0].copy(), self.tangent_shape)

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
        return from_cols(out, self.tangent_shape)

    def rollout(self, x0, dt: float, n_steps: int, warm_start: bool = True) -> np.ndarray:
        """x_{k+1} = exp_x(dt F(x)): x0 (point_shape) → (n_steps + 1, *shape), (B, *shape) →
        (B, n_steps + 1, *shape). Warm-started projections (the C loop of
        :mod:`cdsm_casadi.symbolic.multi_rollout`, as ``MultiCurveDS.rollout``) by default;
        ``warm_start=False``: the full projection of every curve at every step."""
        dt, n_steps, _ = rollout_args("MultiEvaluator.rollout", dt, n_steps)
        xb, single = self._points(x0, "MultiEvaluator.rollout")
        state, dtv = self._state, np.array([dt])
        if warm_start:
            X = self._driver.rollout(to_cols(xb, self.point_shape), state[1], state[2], state[3], dt, n_steps,
                                     prune=self.rollout_prune)
            if not np.isfinite(X).all():
                raise FloatingPointError("MultiEvaluator.rollout: non-finite state")
            out = from_cols(X.reshape(-1, X.shape[-1]), self.point_shape).reshape(
                (xb.shape[0], n_steps + 1) + self.point_shape)
            return out[0] if single else out

        def block(X):
            return self._block(state, {0: X, 4: dtv})[0]
        traj = block_rollout(block, to_cols(xb, self.point_shape), n_steps, self.batch, self.block)
        out = from_cols(traj, self.point_shape)
        return out[0] if single else out

    def set_curves(self, curves, bundles="auto"):
        """Swap in new curves (as many as compiled, same segments and phase layers per slot).
        The bundles are recomputed (``bundles`` as for MultiCurveDS) and the far curves refitted
        to them (:func:`cdsm_casadi.extensions.grouping.far_curves`, as ``far_curves="auto"`` does; the new
        bundles must need as many far curves as compiled); every slot's parameters come from
        ``CurveDS(curve, compile=False).parameters()`` (CasADi's prepare Function; needs casadi:
        :func:`cdsm_casadi.extensions.fallback.multi_parameters`, reached through the evaluator's fallback
        registry). The weight rule's numbers are kept. No recompile: same library."""
        curves = list(curves)
        if len(curves) != self.n_curves:
            raise ValueError(f"MultiEvaluator.set_curves: {len(curves)} curves given, compiled for {self.n_curves}")
        P, Cf = fallback("multi_parameters")(self.manifest, curves, bundles)
        # one assignment: a concurrent call sees the old state or the new one, whole
        self._state = {1: P, 2: self._state[2], 3: np.ascontiguousarray(Cf.T).ravel()}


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
