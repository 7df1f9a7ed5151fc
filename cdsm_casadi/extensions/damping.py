"""Variable damping: SPD gain curves from the demonstrations' spread, coupled by phase to a DS.

The paper's section 5-C. Data flow::

    demos + nominal curve γ ─► phase_statistics (μ_s, Σ_s of log_{γ(s)} x in T_{γ(s)})
                             ─► damping_from_covariance (D_s = V diag(1/(λ + d)) Vᵀ)
                             ─► fit_damping_curve (a curve on SPD(n), fitted with fit_curve)
    CurveDS + schedule ─► VariableDampingDS:  x ↦ D(x) f(x),  D(x) = D(s̃(x))^α(dist(x, π(x)))

Schedules (anything with ``n``, ``param_vector()``, ``power(s, α)``, ``symbolic_power``):

* :class:`LogEuclideanSPDCurve`: the fitted default. D(s) = expm(W(s)) with W a composite
  quadratic Bézier curve in Sym(n) (isometric coordinates, n(n+1)/2 of them), fitted by
  :func:`cdsm_casadi.fit_curve` on ``Euclidean(n(n+1)/2)`` to the matrix logarithms of the D_s,
  i.e. minimising the log-Euclidean distance ‖logm D(s_i) − logm D_i‖_F. Why not the
  affine-invariant curve of the geometry core: a 6 × 6 affine-invariant fit differentiates
  through a symbolic logm per sample (≈ 1.7 M SX nodes, minutes to compile) and blending it
  toward the identity needs a logm per query (≈ 11 µs in C). Here the fit is a small least
  squares problem (≈ 10 ms) and D(s)^α = expm(α W(s)) is one symmetric expm.
* :class:`SPDBezierDamping`: a :class:`BezierCurve` on ``SPD(n)`` (affine-invariant; the
  paper's construction, practical for n ≤ 3: ``fit_damping_curve(..., metric="affine-invariant")``).
* :class:`LinearDiagonalDamping`: the expert schedule of the dressing experiment, gains rising
  linearly along the phase, e.g. 0.5 → 2.

Blending: the geodesic from I to D on SPD(n) is t ↦ D^t in both the affine-invariant and the
log-Euclidean metric, so D(x) = D(s̃)^α with α = smoothstep(dist(x, π(x)) / threshold) is
exactly I on the curve (the nominal behaviour is untouched there), D(s̃) beyond the threshold,
and C¹ in between.

Tangent coordinates: Lie groups use the body-frame algebra (SE(3): (ω, v), so D is 6 × 6), ℝⁿ its
own coordinates, S² the ambient ℝ³ (T_x ⊂ ℝ³; Σ has the normal direction as a null direction,
so D gives it the gain 1/d, and D f is projected back onto T_x).

Layer 6 (extensions): built on the public interfaces of the DS graph, CurveDS, codegen and the evaluator.
"""
from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from ..core._build import BufferedFunction, compile_cached
from ..core._io import CurveFileError, atomic_write_json, check_format, get_int, get_key, load_json
from ..core._layout import from_cols, rollout_args, to_cols
from ..core._ops import as_shape as _shape
from ..core.codegen_util import CompilerNotFoundError
from ..core.messages import show
from ..curves.curve import BezierCurve, curve_from_file_dict, flat_size, symbolic_eval
from ..curves.fitting import fit_curve, validate_demos
from ..evaluators.evaluator import load_evaluator
from ..execution import codegen
from ..geometry import linalg
from ..geometry.manifolds import SPD, Euclidean, Manifold
from ..symbolic.ds_graph import ds_function
from .ds import CurveDS

__all__ = [
    "PhaseStatistics", "phase_statistics", "damping_from_covariance", "damping_matrices",
    "sym_to_vec", "vec_to_sym", "LogEuclideanSPDCurve", "SPDBezierDamping",
    "LinearDiagonalDamping", "fit_damping_curve", "VariableDampingDS", "smoothstep",
]


# ================================================================ Sym(n) coordinates ==
def _tri(n: int):
    return np.triu_indices(n)


def sym_to_vec(W):
    """Isometric coordinates of symmetric matrices: (..., n, n) → (..., n(n+1)/2).

    Upper triangle row by row, off-diagonal entries times √2, so ‖vec‖₂ = ‖W‖_F.
    """
    W = np.asarray(W, dtype=float)
    n = W.shape[-1]
    if W.ndim < 2 or W.shape[-2] != n:
        raise ValueError(f"sym_to_vec: need (..., n, n) matrices, got shape {W.shape}")
    i, j = _tri(n)
    scale = np.where(i == j, 1.0, np.sqrt(2.0))
    return 0.5 * (W[..., i, j] + W[..., j, i]) * scale


def vec_to_sym(v, n: int | None = None):
    """Inverse of :func:`sym_to_vec` (numpy (..., m) or CasADi (m, 1) → (n, n))."""
    if isinstance(v, (ca.SX, ca.MX, ca.DM)):
        m = v.numel()
        n = _n_from_m(m) if n is None else n
        i, j = _tri(n)
        rows = [[None] * n for _ in range(n)]
        for k, (a, b) in enumerate(zip(i, j)):
            e = v[k] if a == b else v[k] / np.sqrt(2.0)
            rows[a][b] = rows[b][a] = e
        return ca.vertcat(*[ca.horzcat(*r) for r in rows])
    v = np.asarray(v, dtype=float)
    m = v.shape[-1]
    n = _n_from_m(m) if n is None else n
    i, j = _tri(n)
    scale = np.where(i == j, 1.0, 1.0 / np.sqrt(2.0))
    W = np.zeros(v.shape[:-1] + (n, n))
    W[..., i, j] = v * scale
    W[..., j, i] = v * scale
    return W


def _n_from_m(m: int) -> int:
    n = int(round((np.sqrt(8 * m + 1) - 1) / 2))
    if n * (n + 1) // 2 != m:
        raise ValueError(f"{m} coordinates are not n(n+1)/2 for any n")
    return n


def smoothstep(u):
    """3u² − 2u³ on [0, 1], clamped outside (numpy or CasADi)."""
    if isinstance(u, (ca.SX, ca.MX, ca.DM)):
        u = ca.fmin(ca.fmax(u, 0.0), 1.0)
    else:
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


# ===================================================================== statistics ==
@dataclass(frozen=True)
class PhaseStatistics:
    """Mean and covariance of the demos in the curve's moving tangent space.

    phases : (S,)        s_i
    points : (S, *point_shape)  γ(s_i)
    mean   : (S, d)      μ_s = (1/K) Σ_k log_{γ(s)}(x_k(s))      (tangent coordinates, d = tangent size)
    cov    : (S, d, d)   Σ_s = 1/(K − ddof) Σ_k (l_k − μ_s)(l_k − μ_s)ᵀ
    logs   : (K, S, d)   the l_k = log_{γ(s)}(x_k(s)) themselves
    """

    phases: np.ndarray
    points: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    logs: np.ndarray

    @property
    def n_demos(self) -> int:
        return int(self.logs.shape[0])


def _resample(M: Manifold, demo: np.ndarray, s_demo: np.ndarray, s_grid: np.ndarray) -> np.ndarray:
    """Geodesic interpolation of a demo (phases s_demo, non-decreasing) at s_grid (clamped)."""
    s_demo = np.maximum.accumulate(s_demo)
    i = np.clip(np.searchsorted(s_demo, s_grid, side="right") - 1, 0, s_demo.size - 2)
    gap = s_demo[i + 1] - s_demo[i]
    lam = np.where(gap > 0, (s_grid - s_demo[i]) / np.where(gap > 0, gap, 1.0), 0.0)
    lam = np.clip(lam, 0.0, 1.0)
    a, b = demo[i], demo[i + 1]
    v = M.log(a, b)
    lam = lam.reshape((-1,) + (1,) * len(M.tangent_shape))
    return M.exp(a, lam * v)


def phase_statistics(curve: BezierCurve, demos, n_phases: int = 50, phases=None, align: str = "time",
                     ddof: int = 0) -> PhaseStatistics:
    """μ_s and Σ_s of the demos around ``curve`` at ``n_phases`` phases s ∈ [0, 1].

    Parameters
    ----------
    curve : the nominal curve γ (ℝⁿ, S², SO(3), SE(3): a 1-D tangent shape)
    demos : K arrays (I_k, *point_shape)
    phases : optional K arrays (I_k,) in [0, 1] (default: uniform in time per demo, the paper)
    align : ``"time"`` — sample k of demo j is at its normalised time (the paper); or
        ``"projection"`` — at its closest-point phase s̃ on γ (made non-decreasing), which
        removes timing differences between the demos from the covariance
    ddof : 0 (the paper's 1/K) or 1 (unbiased, needs K ≥ 2)

    K = 1 or identical demos give Σ_s = 0 (and :func:`damping_from_covariance` then gives the
    largest gain 1/d in every direction) — defined, not an error.
    """
    M = curve.manifold
    if len(M.tangent_shape) != 1:
        raise ValueError(f"phase_statistics: needs a vector tangent space; {M.name} has tangent shape "
                         f"{M.tangent_shape}")
    S = int(n_phases)
    if S < 2:
        raise ValueError(f"phase_statistics: n_phases must be ≥ 2, got {n_phases}")
    if ddof not in (0, 1):
        raise ValueError(f"phase_statistics: ddof must be 0 or 1, got {ddof}")
    X, ph = validate_demos(M, demos, phases)
    K = len(X)
    if K - ddof < 1:
        raise ValueError(f"phase_statistics: ddof={ddof} needs at least {ddof + 1} demos, got {K}")
    if align == "projection":
        ds = CurveDS(curve, k_g=1.0)
        ph = [np.asarray(ds.phase(x), dtype=float) for x in X]
    elif align != "time":
        raise ValueError(f"phase_statistics: align must be 'time' or 'projection', got {show(align)}")
    s = np.linspace(0.0, 1.0, S)
    g = curve(s)
    d = int(M.tangent_shape[0])
    logs = np.empty((K, S, d))
    for k, (x, sk) in enumerate(zip(X, ph)):
        xs = _resample(M, x, sk, s)
        logs[k] = M.log(g, xs).reshape(S, d)
    if not np.all(np.isfinite(logs)):
        raise FloatingPointError("phase_statistics: non-finite logarithms (a demo at the cut locus of γ?)")
    mu = logs.mean(axis=0)
    dev = logs - mu
    cov = np.einsum("ksi,ksj->sij", dev, dev) / (K - ddof)
    return PhaseStatistics(phases=s, points=g, mean=mu, cov=0.5 * (cov + np.swapaxes(cov, 1, 2)), logs=logs)


def damping_from_covariance(cov, d: float, scale: float = 1.0) -> np.ndarray:
    """D = scale · V diag(1/(λᵢ + d)) Vᵀ = scale · (Σ + d I)⁻¹ for Σ = V diag(λ) Vᵀ; (..., n, n) → (..., n, n).

    ``d > 0`` bounds the gains by scale/d (Σ = 0 gives D = (scale/d) I). The paper uses
    scale = 1; ``scale=d`` gives gains in (0, 1]: 1 where the demos agree, smaller where they
    spread. Eigenvalues in [−1e-9·λ_max, 0) are round-off and taken as 0; anything more
    negative is not a covariance and raises.
    """
    if not (np.isfinite(d) and d > 0):
        raise ValueError(f"damping_from_covariance: the damping gain d must be positive and finite, got {show(d)}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"damping_from_covariance: scale must be positive and finite, got {show(scale)}")
    cov = np.asarray(cov, dtype=float)
    if cov.ndim < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"damping_from_covariance: need (..., n, n) matrices, got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise ValueError("damping_from_covariance: covariance has non-finite entries")
    asym = np.abs(cov - np.swapaxes(cov, -1, -2)).max(initial=0.0)
    size = max(np.abs(cov).max(initial=0.0), 1e-300)
    if asym > 1e-9 * size:
        raise ValueError(f"damping_from_covariance: covariance is not symmetric (asymmetry {asym:.3g})")
    lam, V = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    lo = lam.min(axis=-1)
    hi = np.abs(lam).max(axis=-1)
    if np.any(lo < -1e-9 * np.maximum(hi, 1e-300) - 1e-300):
        idx = np.unravel_index(int(np.argmin(lo)), lo.shape) if lo.ndim else ()
        raise ValueError(f"damping_from_covariance: covariance {show(idx)} has a negative eigenvalue "
                         f"{float(np.min(lo)):.3g}: not positive semi-definite")
    g = scale / (np.maximum(lam, 0.0) + d)
    D = np.einsum("...ik,...k,...jk->...ij", V, g, V)
    return 0.5 * (D + np.swapaxes(D, -1, -2))


def damping_matrices(curve: BezierCurve, demos, d: float, n_phases: int = 50, scale: float = 1.0, **kw):
    """(phases (S,), D (S, n, n), PhaseStatistics): the phase-indexed damping matrices {D_s}.

    ``kw`` go to :func:`phase_statistics` (phases, align, ddof); ``d``, ``scale`` to
    :func:`damping_from_covariance`.
    """
    st = phase_statistics(curve, demos, n_phases=n_phases, **kw)
    return st.phases, damping_from_covariance(st.cov, d, scale), st


# ====================================================================== schedules ==
def _check_phase(s):
    s = np.asarray(s, dtype=float)
    if not np.all(np.isfinite(s)):
        raise ValueError("damping schedule: phase has non-finite entries")
    return np.clip(s, 0.0, 1.0)


def _sym_power(D, alpha):
    """D^α for SPD D (..., n, n), α broadcast over the leading axes (numpy, by eigh)."""
    lam, V = np.linalg.eigh(D)
    a = np.asarray(alpha, dtype=float)[..., None]
    return np.einsum("...ik,...k,...jk->...ij", V, np.exp(a * np.log(lam)), V)


@dataclass(frozen=True, eq=False)
class LinearDiagonalDamping:
    """D(s) = diag(start + (end − start) s) · I_n: the dressing experiment's expert schedule."""

    n: int = 6
    start: float = 0.5
    end: float = 2.0
    kind = "linear-diagonal"

    def __post_init__(self):
        if int(self.n) < 1:
            raise ValueError(f"LinearDiagonalDamping: n must be ≥ 1, got {self.n}")
        for name, v in (("start", self.start), ("end", self.end)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"LinearDiagonalDamping: {name} must be a positive gain, got {show(v)}")

    def param_vector(self) -> np.ndarray:
        return np.array([float(self.start), float(self.end)])

    @property
    def param_size(self) -> int:
        return 2

    def gains(self, s):
        s = _check_phase(s)
        return self.start + (self.end - self.start) * s

    def __call__(self, s):
        return self.power(s, 1.0)

    def power(self, s, alpha):
        g = np.asarray(self.gains(s))
        a = np.broadcast_to(np.asarray(alpha, dtype=float), g.shape)
        return np.eye(self.n) * (g ** a)[..., None, None]

    def symbolic_power(self, s, alpha, params):
        s = ca.fmin(ca.fmax(s, 0.0), 1.0)
        g = params[0] + (params[1] - params[0]) * s
        return ca.SX.eye(self.n) * ca.exp(alpha * ca.log(g))

    def to_dict(self) -> dict:
        return {"kind": self.kind, "n": int(self.n), "start": float(self.start), "end": float(self.end)}


@dataclass(frozen=True, eq=False)
class LogEuclideanSPDCurve:
    """D(s) = expm(W(s)): W a composite quadratic Bézier curve in Sym(n) (coordinates :func:`sym_to_vec`).

    ``log_curve`` is a :class:`BezierCurve` on ``Euclidean(n(n+1)/2)``; ``info`` the fit's
    diagnostics (residuals are log-Euclidean distances ‖logm D(s_i) − logm D_i‖_F).
    """

    n: int
    log_curve: BezierCurve
    info: dict = field(default_factory=dict, compare=False, repr=False)
    kind = "log-euclidean"

    def __post_init__(self):
        m = int(self.n) * (int(self.n) + 1) // 2
        if self.log_curve.manifold != Euclidean(m):
            raise ValueError(f"LogEuclideanSPDCurve: log_curve must live on Euclidean({m}) for n = {self.n}, "
                             f"got {self.log_curve.manifold.name}")
        # the symbolic (generated) expm is accurate for eigenvalue spreads up to EXPM_VALID_NORM:
        # refuse a schedule beyond it rather than evaluate it wrongly in C
        lam = np.linalg.eigvalsh(self.log(np.linspace(0.0, 1.0, 201)))
        spread = float(np.max(lam[:, -1] - lam[:, 0]))
        if spread > linalg.EXPM_VALID_NORM:
            raise ValueError(f"LogEuclideanSPDCurve: the gains span a factor e^{spread:.1f} along the curve, "
                             f"beyond the e^{linalg.EXPM_VALID_NORM:g} the symbolic matrix exponential "
                             f"handles accurately (raise d in damping_from_covariance)")

    @property
    def n_segments(self) -> int:
        return self.log_curve.n_segments

    def param_vector(self) -> np.ndarray:
        return self.log_curve.to_vector()

    @property
    def param_size(self) -> int:
        return self.log_curve.to_vector().size

    def log(self, s):
        """W(s) = logm D(s): (..., n, n)."""
        return vec_to_sym(self.log_curve(_check_phase(s)), self.n)

    def __call__(self, s):
        return linalg.expm_sym(self.log(s))

    def power(self, s, alpha):
        W = self.log(s)
        a = np.asarray(alpha, dtype=float)
        return linalg.expm_sym(a[..., None, None] * W if a.ndim else float(a) * W)

    def symbolic_power(self, s, alpha, params):
        s = ca.fmin(ca.fmax(s, 0.0), 1.0)
        m = self.n * (self.n + 1) // 2
        w, _ = symbolic_eval(Euclidean(m), self.log_curve.n_segments, s, params)
        return linalg.expm_sym(alpha * vec_to_sym(ca.vec(w), self.n))

    def to_dict(self) -> dict:
        return {"kind": self.kind, "n": int(self.n), "log_curve": self.log_curve.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "LogEuclideanSPDCurve":
        return cls(int(d["n"]), BezierCurve.from_dict(d["log_curve"]))

    def save(self, path) -> Path:
        """Write JSON atomically (a temporary file in the same folder, renamed over ``path``)."""
        path = Path(path)
        atomic_write_json(path, self.to_dict(), allow_nan=False)
        return path

    @classmethod
    def load(cls, path) -> "LogEuclideanSPDCurve":
        """Read a file of :meth:`save`; raises ``CurveFileError`` (a ``ValueError``) naming the
        file and the bad or missing key."""
        src, what = str(path), "a log-euclidean damping curve file"
        d = load_json(path, what)
        check_format(d, src, cls.kind, key="kind")
        n = get_int(d, "n", src, what, minimum=1)
        curve = curve_from_file_dict(get_key(d, "log_curve", src, what, dict, "an object"), src, "log_curve")
        try:
            return cls(n, curve)
        except ValueError as exc:
            raise CurveFileError(f"{src}: 'log_curve' is not a damping curve for n = {n} ({exc})", src) from None


@dataclass(frozen=True, eq=False)
class SPDBezierDamping:
    """A :class:`BezierCurve` on ``SPD(n)`` (affine-invariant) used as a damping schedule.

    D(s)^α needs a matrix logarithm per query (symbolic: ≈ 24 k SX nodes at n = 6): prefer
    :class:`LogEuclideanSPDCurve` for n > 3 and for generated code.
    """

    curve: BezierCurve
    kind = "spd-bezier"

    def __post_init__(self):
        if not isinstance(self.curve.manifold, SPD):
            raise ValueError(f"SPDBezierDamping: needs a curve on SPD(n), got {self.curve.manifold.name}")

    @property
    def n(self) -> int:
        return int(self.curve.manifold.n)

    @property
    def info(self) -> dict:
        return self.curve.info

    def param_vector(self) -> np.ndarray:
        return self.curve.to_vector()

    @property
    def param_size(self) -> int:
        return self.curve.to_vector().size

    def __call__(self, s):
        return self.curve(_check_phase(s))

    def power(self, s, alpha):
        return _sym_power(self(s), alpha)

    def symbolic_power(self, s, alpha, params):
        s = ca.fmin(ca.fmax(s, 0.0), 1.0)
        D, _ = symbolic_eval(self.curve.manifold, self.curve.n_segments, s, params)
        return linalg.expm_sym(alpha * linalg.logm_spd(D))

    def to_dict(self) -> dict:
        return {"kind": self.kind, "curve": self.curve.to_dict()}


def schedule_from_dict(d: dict):
    kind = d.get("kind")
    if kind == LinearDiagonalDamping.kind:
        return LinearDiagonalDamping(int(d["n"]), float(d["start"]), float(d["end"]))
    if kind == LogEuclideanSPDCurve.kind:
        return LogEuclideanSPDCurve.from_dict(d)
    if kind == SPDBezierDamping.kind:
        return SPDBezierDamping(BezierCurve.from_dict(d["curve"]))
    raise ValueError(f"unknown damping schedule kind {show(kind)}")


def fit_damping_curve(phases, D, n_segments: int = 4, metric: str = "log-euclidean", **fit_kwargs):
    """Fit a curve on SPD(n) to phase-indexed matrices {(s_i, D_i)}.

    ``metric="log-euclidean"`` (default, any n ≤ 6): :class:`LogEuclideanSPDCurve` by
    :func:`cdsm_casadi.fit_curve` on the isometric coordinates of logm D_i.
    ``metric="affine-invariant"``: :class:`SPDBezierDamping` by ``fit_curve(SPD(n), ...)`` (the
    paper's form; compile time grows steeply with n: practical for n ≤ 3).
    ``fit_kwargs`` go to :func:`cdsm_casadi.fit_curve` (e.g. ``ipopt_options``).
    """
    s = np.asarray(phases, dtype=float).ravel()
    D = np.asarray(D, dtype=float)
    if D.ndim != 3 or D.shape[1] != D.shape[2]:
        raise ValueError(f"fit_damping_curve: D must be (S, n, n), got {D.shape}")
    if D.shape[0] != s.size:
        raise ValueError(f"fit_damping_curve: {s.size} phases for {D.shape[0]} matrices")
    if s.size < 3:
        raise ValueError(f"fit_damping_curve: need at least 3 phase-indexed matrices, got {s.size}")
    if not (np.all(np.isfinite(s)) and s.min() >= 0 and s.max() <= 1 and np.all(np.diff(s) >= 0)):
        raise ValueError("fit_damping_curve: phases must be finite, non-decreasing and within [0, 1]")
    n = D.shape[1]
    M = SPD(n)
    try:
        M.check_point(D)
    except ValueError as exc:
        bad = next(i for i in range(D.shape[0]) if not _is_spd(D[i]))
        raise ValueError(f"fit_damping_curve: D[{bad}] is not symmetric positive definite ({exc})") from None
    if metric == "log-euclidean":
        W = sym_to_vec(linalg.logm_spd(D))
        m = W.shape[1]
        log_curve = fit_curve(Euclidean(m), [W], n_segments=n_segments, phases=[s], **fit_kwargs)
        return LogEuclideanSPDCurve(n, log_curve, info=dict(log_curve.info))
    if metric == "affine-invariant":
        return SPDBezierDamping(fit_curve(M, [D], n_segments=n_segments, phases=[s], **fit_kwargs))
    raise ValueError(f"fit_damping_curve: metric must be 'log-euclidean' or 'affine-invariant', got {show(metric)}")


def _is_spd(A) -> bool:
    if not np.all(np.isfinite(A)) or np.abs(A - A.T).max() > 1e-9 * max(np.abs(A).max(), 1e-300):
        return False
    try:
        np.linalg.cholesky(A)
        return True
    except np.linalg.LinAlgError:
        return False


# ============================================================ the damped DS ==
@functools.lru_cache(maxsize=None)
def _vds_function(layout, schedule_key, threshold_in_P: bool = True):
    """SX Function (x, P) → (Df, s̃, σ, π, D, dist, f); P = [P_ds; schedule params; threshold]."""
    M = layout.manifold
    schedule = _SCHEDULE_REGISTRY[schedule_key]
    npt = flat_size(M.point_shape)
    nsch = schedule.param_size
    xs = ca.SX.sym("x", npt)
    P = ca.SX.sym("P", layout.size + nsch + 1)
    Pds, Psch, thr = P[:layout.size], P[layout.size:layout.size + nsch], P[layout.size + nsch]
    f, s, sig, pi = ds_function(layout)(xs, Pds)
    X, PI = _shape(xs, M.point_shape), _shape(pi, M.point_shape)
    dist = M.dist(X, PI)
    alpha = smoothstep(dist / thr)
    D = schedule.symbolic_power(s, alpha, Psch)
    Df = ca.vec(M.to_tangent(X, _shape(ca.mtimes(D, f), M.tangent_shape)))
    return ca.Function("cdsm_vds", [xs, P], [Df, s, sig, pi, ca.vec(ca.densify(D)), dist, f],
                       ["x", "P"], ["Df", "s", "sigma", "pi", "D", "dist", "f"])


# schedules are not hashable by value; the graph depends on the kind and sizes only
_SCHEDULE_REGISTRY: dict = {}


def _schedule_key(schedule) -> tuple:
    key = (schedule.kind, int(schedule.n), int(schedule.param_size),
           getattr(schedule, "n_segments", None) or getattr(getattr(schedule, "curve", None), "n_segments", None))
    _SCHEDULE_REGISTRY.setdefault(key, schedule)
    return key


class VariableDampingDS:
    """x ↦ D(x) f(x): a CurveDS whose velocity is shaped by a phase-indexed SPD schedule.

    D(x) = D(s̃(x))^α, α = smoothstep(dist(x, π(x)) / threshold): I on the curve, the schedule's
    matrix at distance ≥ threshold. The paper uses threshold 0.05 (and 0.01).

    Parameters
    ----------
    ds : the nominal CurveDS (its manifold's tangent coordinates have size n)
    schedule : LinearDiagonalDamping, LogEuclideanSPDCurve (fit_damping_curve) or SPDBezierDamping
    threshold : distance (in ds.manifold's metric) beyond which the schedule applies fully
    compile : evaluate compiled C (default) or CasADi's VM

    Query points are checked as by ``ds`` (its ``point_tol`` and ``canonicalize``); every call may
    come from several threads at once.
    """

    def __init__(self, ds: CurveDS, schedule, threshold: float = 0.05, compile: bool = True):
        if not isinstance(ds, CurveDS):
            raise TypeError(f"VariableDampingDS: ds must be a CurveDS, got {type(ds).__name__}")
        M = ds.manifold
        if len(M.tangent_shape) != 1:
            raise ValueError(f"VariableDampingDS: needs a vector tangent space; {M.name} has {M.tangent_shape}")
        if int(schedule.n) != int(M.tangent_shape[0]):
            raise ValueError(f"VariableDampingDS: the schedule is {schedule.n}×{schedule.n} but {M.name} "
                             f"velocities have {M.tangent_shape[0]} coordinates")
        if not (np.isfinite(threshold) and threshold > 0):
            raise ValueError(f"VariableDampingDS: threshold must be a positive distance, got {show(threshold)}")
        self.ds, self.schedule, self.threshold = ds, schedule, float(threshold)
        self.manifold, self.curve = M, ds.curve
        self._key = _schedule_key(schedule)
        self._fun = _vds_function(ds.layout, self._key)
        self._compiled = _compiled_vds(ds.layout, self._key, compile)
        self._P = self.parameters()
        self._single = BufferedFunction(self._compiled["single"], {1: self._P})    # one buffer set per thread
        self._check = M.point_check("VariableDampingDS", ds.point_tol, ds.canonicalize)

    def parameters(self) -> np.ndarray:
        """P = [DS parameters; schedule parameters; threshold]."""
        return np.concatenate([self.ds.param_vector, self.schedule.param_vector(), [self.threshold]])

    def evaluate(self, x):
        """dict(Df, f, D, s, sigma, pi, dist, alpha) for x of shape point_shape or (B, *point_shape)."""
        return self._evaluate(*self.ds._as_points(x, self._check))

    def _evaluate(self, xb, single):
        M = self.manifold
        cols = to_cols(xb, M.point_shape)
        if cols.shape[0] == 1:                  # one point: the buffered single function, no padding
            outs = [np.array(o, dtype=float).reshape(-1, 1) for o in self._single(cols[0])]
        else:
            outs = [np.asarray(o) for o in self._compiled["batch"](cols.T, self._P)]
        Df, s, sig, pi, D, dist, f = outs
        B = xb.shape[0]
        n = self.schedule.n
        res = {"Df": Df.T.reshape(B, n), "f": f.T.reshape(B, n), "s": s.ravel(), "sigma": sig.ravel(),
               "pi": from_cols(pi.T, M.point_shape), "D": D.T.reshape(B, n, n).transpose(0, 2, 1),
               "dist": dist.ravel()}
        res["alpha"] = smoothstep(res["dist"] / self.threshold)
        if not np.all(np.isfinite(res["Df"])):
            raise FloatingPointError("VariableDampingDS: non-finite velocity")
        if single:
            return {k: (float(v[0]) if v.ndim == 1 else v[0]) for k, v in res.items()}
        return res

    def __call__(self, x):
        """D(x) f(x)."""
        return self.evaluate(x)["Df"]

    def damping(self, x):
        """D(x): (n, n) or (B, n, n)."""
        return self.evaluate(x)["D"]

    def phase(self, x):
        return self.evaluate(x)["s"]

    def rollout(self, x0, dt: float, n_steps: int):
        """x_{k+1} = exp_{x_k}(dt D(x_k) f(x_k)); shapes as :meth:`CurveDS.rollout`."""
        dt, n, _ = rollout_args("VariableDampingDS.rollout", dt, n_steps)
        M = self.manifold
        xb, single = self.ds._as_points(x0, self._check)
        out = np.empty((xb.shape[0], n + 1) + tuple(M.point_shape))
        out[:, 0] = xb
        x = xb
        for k in range(n):       # the states are exp's: checked once, at the start
            x = M.exp(x, dt * self._evaluate(x, False)["Df"].reshape((x.shape[0],) + tuple(M.tangent_shape)))
            out[:, k + 1] = x
        if not np.all(np.isfinite(out)):
            raise FloatingPointError("VariableDampingDS.rollout: non-finite state")
        return out[0] if single else out

    def function(self) -> ca.Function:
        """The SX Function (x, P) → (Df, s̃, σ, π, vec D, dist, f); pass :meth:`parameters` as P."""
        return self._fun

    # -- code generation ----------------------------------------------------------------
    # what cdsm_casadi.execution.codegen.generate reads from the DS it generates
    layout = property(lambda self: self.ds.layout)
    phase_curve = property(lambda self: self.ds.phase_curve)
    phase_source = property(lambda self: self.ds.phase_source)
    k_tc = property(lambda self: self.ds.k_tc)
    k_nc = property(lambda self: self.ds.k_nc)
    k_g = property(lambda self: self.ds.k_g)
    duration = property(lambda self: self.ds.duration)
    # the generation interface (cdsm_casadi.execution.codegen.generate)
    extension_request = property(lambda self: self.ds.extension_request)
    param_vector = property(lambda self: self._P)

    def codegen_spec(self, name: str) -> dict:
        M = self.manifold
        npt = flat_size(M.point_shape)
        xs, Ps, dt = ca.SX.sym("x", npt), ca.SX.sym("P", self._P.size), ca.SX.sym("dt")
        Df = self._fun(xs, Ps)[0]
        xn = M.exp(_shape(xs, M.point_shape), _shape(dt * Df, M.tangent_shape))
        step = ca.Function("cdsm_vds_step", [xs, Ps, dt], [ca.vec(xn)], ["x", "P", "dt"], ["x_next"])
        n = int(self.schedule.n)
        return {
            "eval": self._fun, "step": step,
            "header": _DAMPING_HEADER.replace("{n}", str(n)),
            "source": _DAMPING_SOURCE,
            "manifest": {"damping": {"n": n, "threshold": self.threshold,
                                     "schedule": self.schedule.to_dict(),
                                     "schedule_size": int(self.schedule.param_size)}},
        }

    def generate(self, directory, name: str = "cdsm_vds", flags=("-O3",), werror: bool = False):
        """Write and compile a C evaluator of D(x) f(x) (same API as :meth:`CurveDS.generate`,
        plus ``NAME_damping`` / ``Evaluator.damping``); returns the loaded evaluator."""
        return load_evaluator(codegen.generate(self, directory, name=name, flags=flags, werror=werror))


_DAMPING_HEADER = """
/* Variable damping (this library's f is D(x) f(x)), everything one control tick needs in one
 * call: D(x) f(x), D(x) ({n}×{n}, column-major), the nominal f(x), dist(x, pi(x)), the phase s
 * and the closest point pi. Any output may be NULL. P holds the DS parameters first (what
 * {name}_prepare writes), then the damping schedule's parameters and the blend threshold,
 * which {name}_prepare leaves as they are. */
int {name}_damping(const double* x, const double* P, double* Df, double* D, double* f, double* dist,
                   double* s, double* pi, {name}_workspace* ws);
"""

_DAMPING_SOURCE = """
int {name}_damping(const double* x, const double* P, double* Df, double* D, double* f, double* dist,
                   double* s, double* pi, {name}_workspace* ws) {{
  ws->arg[0] = x; ws->arg[1] = P;
  ws->res[0] = Df; ws->res[1] = s; ws->res[2] = 0; ws->res[3] = pi;
  ws->res[4] = D; ws->res[5] = dist; ws->res[6] = f;
  return {name}_eval(ws->arg, ws->res, ws->iw, ws->w, 0);
}}
"""


BATCH = 64


@functools.lru_cache(maxsize=None)
def _compiled_vds(layout, key, compile_c: bool):
    fun = _vds_function(layout, key)
    npt = flat_size(layout.manifold.point_shape)
    X = ca.MX.sym("X", npt, BATCH)
    P = ca.MX.sym("P", fun.nnz_in(1))
    outs = fun.map("cdsm_vds_map", "serial", BATCH, [1], []).call([X, P])
    batch = ca.Function("cdsm_vds_batch", [X, P], outs)
    funcs = {"single": fun, "batch": batch}
    if compile_c:
        try:
            lib = compile_cached(list(funcs.values()), f"cdsm_vds_{type(layout.manifold).__name__}",
                                 flags=("-O2",) if fun.n_nodes() < 50_000 else ("-O1",))
            funcs = {k: lib[f.name()] for k, f in funcs.items()}
        except CompilerNotFoundError:
            warnings.warn("no C compiler found: VariableDampingDS runs in CasADi's virtual machine (slower)")
    return _Batched(funcs, npt, BATCH)


class _Batched:
    """Calls the BATCH-wide map in chunks, padding the last one."""

    def __init__(self, funcs, npt, width):
        self.funcs, self.npt, self.width = funcs, npt, width

    def __getitem__(self, k):
        if k != "batch":
            return self.funcs[k]
        return self._batch

    def _batch(self, cols_T, P):
        B = cols_T.shape[1]
        w = self.width
        parts = []
        for i in range(0, B, w):
            blk = cols_T[:, i:i + w]
            nb = blk.shape[1]
            if nb < w:
                blk = np.concatenate([blk, np.repeat(blk[:, -1:], w - nb, axis=1)], axis=1)
            parts.append([np.asarray(o)[:, :nb] for o in self.funcs["batch"](blk, P)])
        return [np.concatenate([p[j] for p in parts], axis=1) for j in range(len(parts[0]))]
