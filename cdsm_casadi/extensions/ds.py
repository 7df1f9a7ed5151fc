"""The curve-induced dynamical system (the paper's sections 4-B and 4-C).

    f(x) = k_TC ζ(s̃) PT_{π(x)→x}(γ'(s̃)) / T + k_NC log_x(π(x)),   ζ(s̃) = 1 − s̃^{k_g}

with π(x) = γ(s̃(x)) the closest point of the curve (Lie groups: body-frame algebra elements,
transport = left translation). T = ``duration`` (default 1: the phase advances one unit per
time unit, as a demo normalised to duration 1).

Projection. Before its start the curve is extended virtually by the geodesic tangent to
γ'(0) (the paper's stability analysis), over a phase interval [−s_ext, 0). s̃(x) is found by

1. a grid: the nearest of ``grid`` samples per segment (and on the extension), compared with
   the manifold's cheap ``proximity`` (ordered like the distance; the manifold's projection
   adapter, :mod:`cdsm_casadi.symbolic.projection`); ties go to the largest phase;
2. ``newton`` Newton steps on φ(s) = ½ d²(x, γ(s)) — or a cheaper function of the distance with
   the same minimisers (the adapter's ``projection_objective``: −x·γ on spheres, −(q·q_γ)² on SO(3))
   — with exact derivatives (CasADi AD), each clamped to the bracket between the neighbouring
   grid samples, keeping the best iterate.

The whole evaluation is one fixed-operation-count CasADi graph. Its inputs are the query point
and a flat parameter vector (curve, extension, grid, gains; see :meth:`CurveDS.parameters`),
so one compiled function serves every curve with the same manifold and segment count: a
re-fitted curve needs no recompilation. ``ds(x)`` evaluates that function (compiled C when a
compiler is available, cached on disk; CasADi's VM otherwise) through preallocated buffers, one
set per thread: every call may come from several threads at once.

Points are checked where they enter (``ds(x)``, ``evaluate``, ``phase``, ``project``,
``lyapunov``, ``rollout``): a non-finite entry or a point more than ``point_tol`` off the manifold
(:data:`cdsm_casadi.core._layout.POINT_TOL`: unit norm, symmetry and a Cholesky factorisation) raises
``ValueError`` naming the manifold, the index in the batch and the defect, before any C runs;
``canonicalize=True`` projects points off by at most ``CANONICALIZE_TOL`` instead.

Layer 6 (extensions): :class:`CurveDS` is the user object over the symbolic DS (:mod:`cdsm_casadi.symbolic.ds_graph`), its in-process execution (:mod:`cdsm_casadi.execution.runtime`), C generation (:mod:`cdsm_casadi.execution.codegen`) and the evaluator. The names that lived here before the split (``ProjectionSettings``, ``EXTENSION_RAMP``, ``BATCH``, ``BLOCK``) are re-exported.
"""
from __future__ import annotations

import math
import warnings

import casadi as ca
import numpy as np

from ..core._build import BufferedFunction
from ..core.codegen_util import CompilerNotFoundError
from ..core.messages import show
from ..execution import codegen
from ..core._layout import POINT_TOL  # noqa: F401 (documented here)
from ..core._layout import ROLLOUT_COUNTERS as COUNTERS
from ..core._layout import from_cols as _from_cols
from ..core._layout import rollout_args as _rollout_args
from ..core._layout import to_cols as _to_cols
from ..curves.curve import BezierCurve, flat_size
# the symbolic DS (layer 3) and its in-process execution (layer 4), re-exported where they were
from ..evaluators.evaluator import load_evaluator
from ..execution.runtime import BATCH, BLOCK, Driver, compiled  # noqa: F401
from ..geometry.manifolds import Manifold
from ..symbolic.ds_graph import EXTENSION_RAMP, DSLayout, ProjectionSettings, ds_function, prepare_function  # noqa: F401


def _library(layout) -> str | None:
    """The layout's compiled library (the evaluator library :func:`codegen.library`, cached), or
    None (with a warning) where there is no C compiler: CasADi's VM then."""
    try:
        return codegen.library(layout, BATCH)
    except CompilerNotFoundError:
        warnings.warn("no C compiler found: the DS is evaluated by CasADi's virtual machine "
                      "(slower); install gcc for compiled evaluation")
        return None


def _check_projection_manifold(M: Manifold, Mp) -> Manifold:
    """The projection's manifold: ``M`` itself by default, else one of the same type and shapes."""
    if Mp is None:
        return M
    if not isinstance(Mp, Manifold):
        raise ValueError(f"CurveDS: projection_manifold must be a Manifold, got {type(Mp).__name__}")
    if type(Mp) is not type(M) or tuple(Mp.point_shape) != tuple(M.point_shape) \
            or tuple(Mp.tangent_shape) != tuple(M.tangent_shape):
        raise ValueError(f"CurveDS: projection_manifold {Mp.name} is not of the curve's manifold type "
                         f"and shape ({M.name}, points {tuple(M.point_shape)})")
    return Mp


class CurveDS:
    """The dynamical system induced by a curve γ on its manifold.

    Parameters
    ----------
    curve : BezierCurve (γ(1) is the goal x*)
    k_tc, k_nc : propagation and convergence gains (> 0)
    k_g : goal exponent of ζ(s̃) = 1 − s̃^{k_g} (> 0)
    duration : time to traverse the curve on it (phase rate 1/T); with the curve's own timing,
        the demos' duration (rest included): the curve then takes ``timing.T`` × duration
    phase : ``"auto"`` (default): the curve's own ``timing`` (the demos' pace that
        :func:`~cdsm_casadi.curves.fitting.fit_curve` keeps when it trims their rest at the start:
        σ over the share ``timing.T`` of their duration they spend moving), stretched to
        ``duration`` × ``timing.T``; none when the curve has no timing. A PhaseCurve
        (:func:`cdsm_casadi.curves.phase.fit_phase`, e.g. a speed limit) replaces it; ``None`` gives the
        paper's uniform rate 1/duration. With a phase layer the propagation term is scaled by
        its ds/dt at the current phase (on the virtual extension: ramped from the rate at the
        start up to at least 1/T over the quarter of the extension nearest the start, so a slow
        start never holds back points behind it)
    projection : ProjectionSettings
    compile : evaluate compiled C (default) or CasADi's VM
    projection_manifold : optional manifold of the same type and point shape as
        ``curve.manifold`` whose metric the closest-point projection uses (grid proximity and
        Newton objective), e.g. ``SE3(length_scale=0.01)`` for a curve on ``SE3(0.1)``; log,
        distance, transport and the Lyapunov function stay on ``curve.manifold``
    point_tol : how far off the manifold a query point may be (default 1e-6: | ‖x‖ − 1 | for unit
        vectors and quaternions, relative asymmetry for SPD; :data:`cdsm_casadi.core._layout.POINT_TOL`)
    canonicalize : project query points that are more than ``point_tol`` but at most 1e-2 off
        the manifold (re-normalise, symmetrise) instead of raising ``ValueError``

    Every call may come from several threads at once (per-thread buffers; the compiled rollout
    loop takes a lock).
    """

    def __init__(self, curve: BezierCurve, k_tc: float = 1.0, k_nc: float = 3.0, k_g: float = 8.0,
                 duration: float = 1.0, projection: ProjectionSettings = ProjectionSettings(),
                 extension: float | None = None, phase="auto", compile: bool = True,
                 projection_manifold: Manifold | None = None, point_tol: float = POINT_TOL,
                 canonicalize: bool = False):
        for name, val in (("k_tc", k_tc), ("k_nc", k_nc), ("k_g", k_g), ("duration", duration)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"CurveDS: {name} must be positive and finite, got {show(val)}")
        self.curve = curve
        self.manifold = curve.manifold
        self.k_tc, self.k_nc, self.k_g, self.duration = float(k_tc), float(k_nc), float(k_g), float(duration)
        if extension is not None and not (np.isfinite(extension) and extension > 0):
            raise ValueError(f"CurveDS: extension must be a positive phase length, got {show(extension)}")
        self._extension = extension
        #: where the phase layer comes from: "timing" (the curve's own, phase="auto"), "given"
        #: (a PhaseCurve passed in) or None (no phase layer); generated evaluators' set_curve
        #: follows a new curve's timing only for "timing"
        self.phase_source = None
        if isinstance(phase, str):
            if phase != "auto":
                raise ValueError(f"CurveDS: phase must be 'auto', None or a PhaseCurve, got {show(phase)}")
            timing = getattr(curve, "timing", None)
            phase = None if timing is None else timing.stretched(self.duration * timing.T)
            self.phase_source = None if phase is None else "timing"
        elif phase is not None:
            if duration != 1.0:
                raise ValueError("CurveDS: give either duration or a phase curve (its T sets the timing)")
            self.phase_source = "given"
        self.phase_curve = phase
        self.projection_manifold = _check_projection_manifold(self.manifold, projection_manifold)
        self.layout = DSLayout(self.manifold, curve.n_segments, projection,
                              phase.n_segments if phase is not None else 0,
                              None if self.projection_manifold == self.manifold else self.projection_manifold)
        self._check = self.manifold.point_check("CurveDS", point_tol, canonicalize)
        self._pshape = tuple(self.manifold.point_shape)
        self._vshape = self._pshape if len(self._pshape) == 1 else None   # ds(x)'s fast path
        self._params = self.parameters()
        self._funcs = compiled(self.layout, _library(self.layout) if compile else None, codegen.PREFIX)
        drv = self._funcs["driver"]          # (library, the loop's symbol prefix), or None
        self._driver = Driver(drv[0], 1, drv[1]) if drv else None
        # P stays in the buffers (input 1 of each function)
        self._single, self._batch, self._block = (
            None if self._funcs[k] is None else BufferedFunction(self._funcs[k], {1: self._params})
            for k in ("single", "batch", "step_block"))     # step_block: the VM's rollout only

    @property
    def point_tol(self) -> float:
        return self._check.tol

    @property
    def param_vector(self) -> np.ndarray:
        """The current DS parameter vector P (read-only view; :meth:`parameters` recomputes it)."""
        v = self._params.view()
        v.flags.writeable = False
        return v

    @property
    def extension_request(self) -> float | None:
        """The ``extension`` asked for at construction (None: the default, one segment)."""
        return self._extension

    @property
    def canonicalize(self) -> bool:
        return self._check.canonicalize

    # -- parameters ---------------------------------------------------------------------
    def extension(self):
        """(p_ext, s_ext): start and phase length of the virtual geodesic before γ(0).

        Default length: one segment (1/J of the phase), and at most half the injectivity
        radius. Points behind it project onto its first point; a longer extension would make
        them ride it at the curve's initial phase rate before reaching the curve.
        """
        M, npt = self.manifold, flat_size(self.manifold.point_shape)
        parts = self.layout.split(self._params)
        p_ext = _from_cols(parts["curve"][:npt][None], M.point_shape)[0]
        return p_ext, float(-parts["knots"][0])

    def parameters(self) -> np.ndarray:
        """The flat parameter vector of the DS graph for this curve and these gains.

        Computed by the same CasADi function that generated code exports as ``prepare``, so a
        curve re-fitted elsewhere gives bit-identical parameters in C.
        """
        prep = prepare_function(self.layout)
        gains = [self.k_tc, self.k_nc, self.k_g, self.duration]
        ext = -1.0 if self._extension is None else self._extension
        ph = self.phase_curve.to_vector() if self.phase_curve is not None else np.zeros(0)
        vec = np.array(prep(self.curve.to_vector(), gains, ext, ph)).ravel()
        if not np.all(np.isfinite(vec)):
            raise ValueError("CurveDS: the curve gives non-finite DS parameters (degenerate curve?)")
        return vec

    # -- evaluation ---------------------------------------------------------------------
    def _as_points(self, x, check=None):
        """(checked (B, *point_shape) batch, whether x was one point); see :class:`CurveDS`.
        ``check``: another PointCheck (a wrapper's, with its own name in the messages)."""
        check = check or self._check
        x = np.asarray(x, dtype=float)
        sh = self._pshape
        single = x.shape == sh
        xb = x[None] if single else x
        if xb.ndim != 1 + len(sh) or xb.shape[1:] != sh:
            raise ValueError(f"{check.who}: x must have shape {sh} or (B, {sh}) for {self.manifold.name}, "
                             f"got {x.shape}")
        return check.check(xb, single), single

    def evaluate(self, x):
        """dict(f, s, sigma, pi) for x of shape point_shape or (B, *point_shape)."""
        return self._evaluate(*self._as_points(x))

    def _evaluate(self, xb, single):
        M = self.manifold
        B = xb.shape[0]
        cols = _to_cols(xb, M.point_shape)
        if single:
            f, s, sig, pi = self._single(cols[0])
            out = {"f": f.copy()[None], "s": s.copy(), "sigma": sig.copy(), "pi": pi.copy()[None]}
        else:
            parts = {"f": [], "s": [], "sigma": [], "pi": []}
            pad = (-B) % BATCH
            cols = np.concatenate([cols, np.repeat(cols[-1:], pad, axis=0)]) if pad else cols
            for i in range(0, cols.shape[0], BATCH):
                f, s, sig, pi = self._batch(cols[i:i + BATCH].ravel())
                parts["f"].append(f.reshape(BATCH, -1).copy())
                parts["s"].append(s.copy())
                parts["sigma"].append(sig.copy())
                parts["pi"].append(pi.reshape(BATCH, -1).copy())
            out = {k: np.concatenate(v)[:B] for k, v in parts.items()}
        out["f"] = _from_cols(out["f"], M.tangent_shape)
        out["pi"] = _from_cols(out["pi"], M.point_shape)
        if not np.all(np.isfinite(out["f"])):
            raise FloatingPointError("CurveDS: non-finite velocity (please report: input "
                                     f"{xb[~np.isfinite(out['f'].reshape(B, -1)).any(1)][0]})")
        if single:
            return {"f": out["f"][0], "s": float(out["s"][0]), "sigma": float(out["sigma"][0]),
                    "pi": out["pi"][0]}
        return out

    def __call__(self, x):
        """f(x): tangent vector at x (Lie groups: body frame)."""
        x = np.asarray(x, dtype=float)
        if x.shape == self._vshape:         # fast path: one point of a vector point shape
            x = self._check.vector(x)
            f = self._single(x)[0]
            if not math.isfinite(sum(f.tolist())) and not np.isfinite(f).all():   # (the sum may overflow)
                raise FloatingPointError(f"CurveDS: non-finite velocity at {x}")
            return f.copy()
        return self.evaluate(x)["f"]

    def phase(self, x):
        """s̃(x) ∈ [0, 1]."""
        return self.evaluate(x)["s"]

    def project(self, x):
        """π(x) = γ(s̃(x)) (on the virtual extension for points before the start)."""
        return self.evaluate(x)["pi"]

    def lyapunov(self, x):
        """V(x) = k_NC ½ d²(x, π(x)) + k_TC ½ (1 − s̃(x))² (the paper's Lyapunov candidate)."""
        xb, single = self._as_points(x)
        e = self._evaluate(xb, single)
        d2 = self.manifold.sq_dist(xb[0] if single else xb, e["pi"])
        return self.k_nc * 0.5 * d2 + self.k_tc * 0.5 * (1.0 - np.asarray(e["sigma"])) ** 2

    #: threads for batch rollouts in compiled C (each start is independent; one set of work
    #: arrays per thread); 1: the calling thread only
    rollout_threads: int = 1

    def rollout(self, x0, dt: float, n_steps: int, warm_start: bool = True, check_every: int = 1,
                return_stats: bool = False):
        """Forward simulation x_{k+1} = exp_{x_k}(dt f(x_k)).

        x0 of shape point_shape → (n_steps+1, *point_shape); (B, *point_shape) →
        (B, n_steps+1, *point_shape).

        With compiled C the whole batch is one call of the rollout loop of
        :mod:`cdsm_casadi.symbolic.rollout`: each step's projection is warm-started from the previous
        phases and, every ``check_every`` steps (default: every step), checked against the grid
        of the full projection, which takes over wherever the warm result is not in the basin
        the full projection would pick. ``warm_start=False`` runs the full projection at every
        step (the reference); ``check_every=0`` never checks (diagnostics only: it can stay in
        a wrong basin). ``return_stats`` also returns the loop's counters (dict: ``cold``
        full projections, ``warm`` warm steps, ``newton`` Newton evaluations, ``rejected``
        warm attempts that fell back). A batch of at least 1000 steps in total is
        spread over :attr:`rollout_threads` threads. Without a compiler (CasADi's VM) every
        step runs the full projection.
        """
        dt, n_steps, check_every = _rollout_args("CurveDS.rollout", dt, n_steps, check_every)
        M = self.manifold
        xb, single = self._as_points(x0)
        B = xb.shape[0]
        npt = flat_size(M.point_shape)
        traj = np.empty((B, n_steps + 1, npt))
        cols = _to_cols(xb, M.point_shape)
        counters = np.zeros(len(COUNTERS), dtype=np.int64)
        if self._driver is not None:
            threads = self.rollout_threads if B * n_steps >= 1000 else 1
            if self._driver.rollout(cols, self._params, float(dt), n_steps, check_every if warm_start else -1,
                                    traj, counters, threads) != 0:
                raise RuntimeError("CurveDS.rollout: the compiled rollout failed")
        else:
            self._rollout_blocks(cols, float(dt), n_steps, traj)
            counters[0] = B * n_steps
        if not np.isfinite(traj.sum()):     # NaN / ±inf anywhere propagate into the sum
            raise FloatingPointError("CurveDS.rollout: non-finite state")
        out = _from_cols(traj.reshape(B * (n_steps + 1), npt), M.point_shape)
        out = out.reshape((B, n_steps + 1) + tuple(M.point_shape))
        out = out[0] if single else out
        if return_stats:
            return out, dict(zip(COUNTERS, map(int, counters)))
        return out

    def _rollout_blocks(self, cols, dt, n_steps, traj):
        """Rollout by the block-step Function (full projection at every step; CasADi's VM)."""
        B, npt = cols.shape
        traj[:, 0] = cols
        for b0 in range(0, B, BATCH):
            nb = min(BATCH, B - b0)
            cur = np.concatenate([cols[b0:b0 + nb], np.repeat(cols[b0 + nb - 1:b0 + nb], BATCH - nb, 0)])
            done = 0
            while done < n_steps:
                (X,) = self._block(cur.ravel(), None, dt)
                # layout: for each of BATCH starts, BLOCK steps of npt (column-major blocks)
                X = X.reshape(BATCH, BLOCK, npt)
                take = min(BLOCK, n_steps - done)
                traj[b0:b0 + nb, done + 1:done + 1 + take] = X[:nb, :take]
                cur = X[:, BLOCK - 1].copy()
                done += take

    # -- code generation ----------------------------------------------------------------
    def generate(self, directory, name: str = "cdsm_ds", flags=None, werror: bool = False):
        """Write and compile a C evaluator of this DS (see :mod:`cdsm_casadi.execution.codegen`); returns
        an evaluator loaded from it (ctypes; the CasADi fallback when there is no compiler)."""
        out = codegen.generate(self, directory, name=name, flags=flags, werror=werror)
        return load_evaluator(out)

    # -- symbolic ---------------------------------------------------------------------------
    def function(self) -> ca.Function:
        """The SX Function (x, P) → (f, s̃, σ, π); pass :meth:`parameters` as P."""
        return ds_function(self.layout)
