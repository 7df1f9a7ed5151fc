"""In-process execution of the DS graph (layer 4): compiled functions and the rollout driver.

:func:`compiled` turns a layout's library into callables: the library is the layout's generated
evaluator library (:func:`cdsm_casadi.execution.codegen.library`, compiled once and cached on disk:
the in-process DS and a deployed evaluator of the same layout share one compile), or CasADi's
virtual machine when no C compiler is found. :class:`Driver` calls that library's warm-started
rollout loop through ctypes, one set of work arrays per thread.

It consumes the DS layer through its public interface only; C generation for deployment
(:mod:`cdsm_casadi.execution.codegen`) is its sibling and neither imports the other (the library
path comes in as an argument). :class:`cdsm_casadi.extensions.ds.CurveDS` is the user object on top
of both.
"""
from __future__ import annotations

import ctypes as C
import functools
import threading

import casadi as ca
import numpy as np

from ..curves.curve import flat_size
from ..symbolic.ds_graph import DSLayout, ds_function, step_function


BATCH = 8        # points per call of the batch function (inputs are padded)
BLOCK = 25       # rollout steps per call of the rollout function


class Driver:
    """The compiled warm-started rollout loop (:mod:`cdsm_casadi.symbolic.rollout`) through ctypes; a
    batch over several threads is split in C (POSIX threads), one set of work arrays each.
    ``prefix``: the loop's symbol prefix in the library (``<prefix>rollout_batch``, …)."""

    def __init__(self, lib_path: str, threads: int, prefix: str = "cdsm_drv_"):
        self._C = C
        lib = C.CDLL(lib_path)
        self._batch = getattr(lib, f"{prefix}rollout_batch")
        self._batch.restype = C.c_int
        vp = C.c_void_p      # every pointer goes in as an address (int): the cheapest ctypes call
        self._batch.argtypes = [C.c_int, vp, vp, C.c_double, C.c_int, C.c_int, vp, vp, vp, vp, vp, vp]
        self._batch_threads = getattr(lib, f"{prefix}rollout_batch_threads")
        self._batch_threads.restype = C.c_int
        self._batch_threads.argtypes = [C.c_int] + self._batch.argtypes
        sizes = [C.c_longlong() for _ in range(4)]
        getattr(lib, f"{prefix}work_sizes")(*[C.byref(v) for v in sizes])
        self._sizes = tuple(max(int(v.value), 1) for v in sizes)
        self._lib = lib        # keep the library loaded with the handles
        self._work = [self._new_work() for _ in range(max(1, threads))]
        self._tables = {}
        self._lock = threading.Lock()    # one call at a time: the work arrays are shared

    def _new_work(self):
        """(addresses of arg, res, iw, w; the buffers themselves, kept alive with them)"""
        C = self._C
        n_arg, n_res, n_iw, n_w = self._sizes
        bufs = (C.c_void_p * n_arg)(), (C.c_void_p * n_res)(), np.zeros(n_iw, dtype=np.int64), np.zeros(n_w)
        return (C.addressof(bufs[0]), C.addressof(bufs[1]), bufs[2].ctypes.data, bufs[3].ctypes.data), bufs

    def _addr(self, a):
        """Data address of a C-contiguous array (``from_buffer`` is ~3× cheaper than ``.ctypes``,
        for writable, non-empty arrays)."""
        if a.flags.writeable and a.nbytes:
            return self._C.addressof(self._C.c_char.from_buffer(a))
        return a.ctypes.data

    def _run(self, work, X0, P, dt, n, check_every, X, stats):
        (arg, res, iw, w), _ = work
        A = self._addr
        return self._batch(X0.shape[0], A(X0), A(P), dt, n, check_every, A(X), A(stats), arg, res, iw, w)

    def rollout(self, X0, P, dt, n, check_every, X, stats, threads=1):
        """B starts X0 (B, npt) into X (B, n + 1, npt); stats (len(COUNTERS),) accumulated. 0 on success."""
        with self._lock:
            return self._rollout(X0, P, dt, n, check_every, X, stats, threads)

    def _rollout(self, X0, P, dt, n, check_every, X, stats, threads):
        B = X0.shape[0]
        threads = max(1, min(int(threads), B, 64))
        if threads == 1:
            return self._run(self._work[0], X0, P, dt, n, check_every, X, stats)
        while len(self._work) < threads:
            self._work.append(self._new_work())
        if threads not in self._tables:     # arg, res, iw, w of each thread: four C arrays of pointers
            C = self._C
            tabs = [(C.c_void_p * threads)(*[w[0][k] for w in self._work[:threads]]) for k in range(4)]
            self._tables[threads] = (tabs, [C.addressof(t) for t in tabs])
        A = self._addr
        return self._batch_threads(threads, B, A(X0), A(P), dt, n, check_every, A(X), A(stats),
                                   *self._tables[threads][1])


@functools.lru_cache(maxsize=None)
def compiled(layout: DSLayout, library: str | None = None, prefix: str = "cdsm_ds"):
    """{'single', 'batch', 'step_block'} Functions for a layout, plus 'driver': the path of the
    library with the warm-started rollout loop (None in the VM).

    ``library``: the layout's evaluator library (:func:`cdsm_casadi.execution.codegen.library`:
    the same compiled library a generated evaluator of this layout is, its symbols prefixed
    ``prefix``): 'single' and 'batch' are its ``<prefix>_eval`` and ``<prefix>_batch``, the
    driver its ``<prefix>_warm_rollout_batch`` (and ``…_threads``); 'step_block' is None (the
    compiled loop does every rollout). None: every Function in CasADi's virtual machine,
    'step_block' (BATCH starts, BLOCK full-projection steps) the rollout.
    """
    npt = flat_size(layout.manifold.point_shape)
    if library is not None:
        batch = ca.external(f"{prefix}_batch", library)
        if batch.size1_in(0) != npt or batch.size2_in(0) != BATCH:
            raise RuntimeError(f"{library}: {prefix}_batch takes {batch.size_in(0)} points, not ({npt}, {BATCH})")
        return {"single": ca.external(f"{prefix}_eval", library), "batch": batch, "step_block": None,
                "driver": (library, f"{prefix}_warm_")}
    ds = ds_function(layout)
    step = step_function(layout)
    xs = ca.MX.sym("X", npt, BATCH)
    Ps = ca.MX.sym("P", layout.size)
    dt = ca.MX.sym("dt")
    x1 = ca.MX.sym("x0", npt)
    traj, xk = [], x1
    for _ in range(BLOCK):          # BLOCK call nodes of one step function: P and dt shared
        xk = step(xk, Ps, dt)[0]
        traj.append(xk)
    roll1 = ca.Function("cdsm_roll1", [x1, Ps, dt], [ca.horzcat(*traj)])
    blocks = roll1.map("cdsm_roll_map", "serial", BATCH, [1, 2], [])
    step_block = ca.Function("cdsm_rollout_block", [xs, Ps, dt], [blocks(xs, Ps, dt)],
                             ["X0", "P", "dt"], ["X"])
    outs = ds.map("cdsm_ds_map", "serial", BATCH, [1], []).call([xs, Ps])
    batch = ca.Function("cdsm_ds_batch", [xs, Ps], outs, ["X", "P"], ["F", "S", "SIGMA", "PI"])
    return {"single": ds, "batch": batch, "step_block": step_block, "driver": None}
