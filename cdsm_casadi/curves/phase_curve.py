"""The phase curve s = σ(t/T) of a timing (the paper's section 4-D): the curves layer's timing.

A composite quadratic Bézier on ℝ≥0 with J_s segments in normalised time τ = t/T: σ(0) = 0,
σ(1) = 1, C¹, dσ/dτ > 0. :func:`solve_local` inverts one segment in closed form (numpy or
CasADi), which the DS's phase layer (:func:`cdsm_casadi.symbolic.ds_graph.phase_rate`) uses. Fitting a
phase curve (the phase NLP) is :mod:`cdsm_casadi.curves.phase`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core._io import CurveFileError, atomic_write_json, check_format, get_number, get_numbers, load_json
from ..core.messages import show


@dataclass(frozen=True, eq=False)
class PhaseCurve:
    """σ(τ) = composite quadratic Bézier on [0, 1] (knot values ``p``, controls ``w2``, ``w3``),
    time-scaled by the duration ``T``: γˢ(t) = σ(t / T)."""

    w2: np.ndarray   # (J,)
    w3: np.ndarray   # (J,)
    T: float
    info: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        w2 = np.asarray(self.w2, dtype=float).ravel()
        w3 = np.asarray(self.w3, dtype=float).ravel()
        if w2.shape != w3.shape or w2.size < 1:
            raise ValueError("PhaseCurve: w2 and w3 must be non-empty and of equal length")
        if not (np.all(np.isfinite(w2)) and np.all(np.isfinite(w3)) and np.isfinite(self.T) and self.T > 0):
            raise ValueError("PhaseCurve: non-finite controls or non-positive duration")
        object.__setattr__(self, "w2", w2)
        object.__setattr__(self, "w3", w3)
        object.__setattr__(self, "T", float(self.T))

    @property
    def n_segments(self) -> int:
        return self.w2.size

    @property
    def knots(self) -> np.ndarray:
        """σ at the segment starts and at τ = 1: (J + 1,)."""
        return np.concatenate([[0.0], np.cumsum(self.w3)])

    @classmethod
    def identity(cls, n_segments: int = 10, T: float = 1.0) -> "PhaseCurve":
        """σ(τ) = τ: the demos' own timing stretched to T."""
        w3 = np.full(n_segments, 1.0 / n_segments)
        return cls(0.5 * w3, w3, T)

    def _locate(self, t):
        J = self.n_segments
        tau = np.clip(np.asarray(t, dtype=float) / self.T, 0.0, 1.0)
        j = np.minimum(np.floor(tau * J).astype(int), J - 1)
        return j, tau * J - j

    def __call__(self, t):
        """s = γˢ(t)."""
        j, u = self._locate(t)
        return self.knots[j] + 2 * (1 - u) * u * self.w2[j] + u * u * self.w3[j]

    def rate(self, t):
        """ds/dt = σ'(t/T) / T."""
        j, u = self._locate(t)
        J = self.n_segments
        return J * (2 * (1 - 2 * u) * self.w2[j] + 2 * u * self.w3[j]) / self.T

    def time_of(self, s):
        """t(s): the inverse of γˢ (closed form per segment)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
        k = self.knots
        j = np.clip(np.searchsorted(k, s, side="right") - 1, 0, self.n_segments - 1)
        u = solve_local(s - k[j], self.w2[j], self.w3[j])
        return (j + u) / self.n_segments * self.T

    def rate_at_phase(self, s):
        """ds/dt at the time the phase reaches s."""
        return self.rate(self.time_of(s))

    def stretched(self, T: float) -> "PhaseCurve":
        """The same σ over another duration T (this curve itself when T is unchanged)."""
        if not (np.isfinite(T) and T > 0):
            raise ValueError(f"PhaseCurve.stretched: T must be positive and finite, got {show(T)}")
        return self if float(T) == self.T else PhaseCurve(self.w2, self.w3, float(T), dict(self.info))

    def to_vector(self) -> np.ndarray:
        """[knots (J+1), w2 (J), w3 (J), T]: the DS parameter block of the phase layer."""
        return np.concatenate([self.knots, self.w2, self.w3, [self.T]])

    def save(self, path) -> Path:
        """Write JSON atomically (a temporary file in the same folder, renamed over ``path``)."""
        path = Path(path)
        atomic_write_json(path, {"format": "cdsm-phase-curve", "w2": self.w2.tolist(),
                                 "w3": self.w3.tolist(), "T": self.T}, allow_nan=False)
        return path

    @classmethod
    def load(cls, path) -> "PhaseCurve":
        """Read a file of :meth:`save`; raises ``CurveFileError`` (a ``ValueError``) naming the
        file and the bad or missing key."""
        src, what = str(path), "a cdsm-phase-curve file"
        d = load_json(path, what)
        check_format(d, src, "cdsm-phase-curve")
        w2 = get_numbers(d, "w2", src, what)
        w3 = get_numbers(d, "w3", src, what, len(w2), "(one per segment, as in 'w2')")
        T = get_number(d, "T", src, what, positive=True)
        if not w2:
            raise CurveFileError(f"{src}: 'w2' is empty, expected at least one segment", src)
        return cls(w2, w3, T)


def solve_local(ds, w2, w3, xp=np):
    """u ∈ [0, 1] with 2(1−u)u w2 + u² w3 = ds, i.e. A u² + B u − ds = 0 (A = w3 − 2w2, B = 2w2);
    the cancellation-free root 2 ds / (B + √(B² + 4 A ds))."""
    A, B = w3 - 2 * w2, 2 * w2
    disc = xp.sqrt(xp.maximum(B * B + 4 * A * ds, 0.0)) if xp is np else xp.sqrt(xp.fmax(B * B + 4 * A * ds, 0.0))
    den = B + disc
    if xp is np:
        return np.clip(np.where(den > 0, 2 * ds / np.where(den > 0, den, 1.0), 0.0), 0.0, 1.0)
    return xp.fmin(xp.fmax(xp.if_else(den > 0, 2 * ds / xp.if_else(den > 0, den, 1.0), 0.0), 0.0), 1.0)
