"""Flat layouts of points and tangent vectors, the rollout arguments' checks and the checks of
points entering from Python (numpy only: the ctypes evaluator imports it).

CasADi flattens matrices column-major (``vec``); these helpers do the same for batches of
numpy points ``(B, *shape)`` so arrays can be handed to generated code and back.

The point check also exists as generated C (:func:`point_check_c_source`, for the evaluators'
``NAME_check_point``). Every return code of the generated C (the point check's, the
multi-curve checked calls', the parameter checks') is in one table, :data:`RETURN_CODES`.

Layer 0 (foundation): numpy only; the ctypes evaluator relies on that.
"""
from __future__ import annotations

import math

import numpy as np

from .messages import show

#: the warm-started rollout loop's counters, in the order of its C ``stats`` array
#: (:mod:`cdsm_casadi.symbolic.rollout`)
ROLLOUT_COUNTERS = ("cold", "warm", "newton", "rejected", "full_checks")
#: the warm-started multi-curve rollout loop's counters, accumulated over curves and steps
#: (:mod:`cdsm_casadi.symbolic.multi_rollout`)
MULTI_ROLLOUT_COUNTERS = ("full_projections", "warm_steps", "newton_evaluations", "warm_rejected", "full_checks",
                          "grid_restarts", "pruned", "reentries", "zero_weight_evaluations", "grid_proofs")
#: the manifest format of generated multi-curve evaluators (written by
#: :func:`cdsm_casadi.execution.multi_codegen.generate`, read by :class:`cdsm_casadi.evaluators.multi_evaluator.MultiEvaluator`;
#: 2: the warm-started rollout loop NAME_rollout_batch; 3: its pruning threshold; 4: the library
#: is libNAME.so, the checked entry points NAME_query_checked / NAME_rollout_checked with
#: "point_check" and "return_codes", the CRC-32 of P, H and C: "params_crc32", "h_crc32", "c_crc32";
#: 5: the weight rule with a cutoff and a goal region: H ends with the goal, C has 3 rows)
MULTI_FORMAT = "cdsm-multi-evaluator/5"


def to_cols(a, shape) -> np.ndarray:
    """(..., *shape) → (..., prod(shape)), column-major within each point."""
    a = np.asarray(a, dtype=float)
    lead = a.shape[:a.ndim - len(shape)]
    if len(shape) == 1:
        return np.ascontiguousarray(a.reshape(lead + (-1,)))
    return np.ascontiguousarray(np.swapaxes(a, -1, -2).reshape(lead + (-1,)))


def from_cols(c, shape) -> np.ndarray:
    """Inverse of :func:`to_cols`: (..., prod(shape)) → (..., *shape)."""
    c = np.asarray(c)
    lead = c.shape[:-1]
    if len(shape) == 1:
        return c.reshape(lead + tuple(shape))
    return np.swapaxes(c.reshape(lead + tuple(shape)[::-1]), -1, -2)


def rollout_args(who: str, dt, n_steps, check_every=1) -> tuple[float, int, int]:
    """(dt, n_steps, check_every) of a rollout, checked: dt > 0 finite, n_steps ≥ 0, check_every ≥ 0."""
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"{who}: dt must be positive, got {show(dt)}")
    n = int(n_steps)
    if n < 0:
        raise ValueError(f"{who}: n_steps must be ≥ 0")
    k = int(check_every)
    if k < 0:
        raise ValueError(f"{who}: check_every must be ≥ 0 (0: never check)")
    return float(dt), n, k


# -- points entering from Python ---------------------------------------------------------------
#: Default tolerance of the point checks at entry (CurveDS, VariableDampingDS, the evaluators and
#: the generated ``NAME_f_checked``): | ‖x‖ − 1 | for unit vectors and quaternions (wxyz),
#: ‖P − Pᵀ‖_F / max(1, ‖P‖_F) for SPD matrices, which must also be positive definite: the
#: Cholesky factorisation of (P + Pᵀ)/2 succeeds (no margin: diag(e²⁵, e⁻²⁰) is a valid point).
#: Points from exp/log, normalised sensors and float64 round trips sit at ≈ 1e-15; float32
#: sources at ≈ 1e-7.
POINT_TOL = 1e-6
#: With canonicalize=True, points off the manifold by more than the tolerance but at most this
#: much are projected onto it (unit part re-normalised, matrix symmetrised) instead of refused.
CANONICALIZE_TOL = 1e-2
# -- return codes ---------------------------------------------------------------------------------
# Every return code of the generated C APIs, in one table (:data:`RETURN_CODES`; macros
# ``NAME_<KEY>`` in each generated header, which defines the codes its library can return):
#
#   0–5    POINT_CODES   NAME_check_point, NAME_f_checked (single curve), the multi-curve checked
#                        calls: NAME_OK, a generated function failed, a point's defect
#   6–8    CALL_CODES    the multi-curve NAME_query_checked / NAME_rollout_checked: an invalid
#                        argument (a NULL pointer, n <= 0, dt <= 0 or not finite, a non-finite
#                        entry of P, H or C), a non-finite output, a rollout step whose new state
#                        fails the point check
#   16–18  PARAMS_CODES  NAME_check_params / NAME_read_params (cdsm_casadi.core.checksum; both
#                        libraries): the parameter file unreadable, malformed, its CRC-32 wrong
#
# The ranges never overlap, so a code names its defect whichever call returned it.

#: the point check's codes (the SPD check here returns the same codes, by the same arithmetic)
POINT_CODES = {"OK": 0, "EVAL_FAILED": 1, "POINT_NONFINITE": 2, "POINT_NOT_UNIT": 3,
               "POINT_NOT_SYMMETRIC": 4, "POINT_NOT_POSITIVE_DEFINITE": 5}
#: the codes of checked calls that take more than a point (multi-curve)
CALL_CODES = {"BAD_ARGUMENT": 6, "OUTPUT_NONFINITE": 7, "STEP_OFF_MANIFOLD": 8}
#: the parameter vector's checks (``NAME_check_params``, ``NAME_read_params``)
PARAMS_CODES = {"PARAMS_UNREADABLE": 16, "PARAMS_MALFORMED": 17, "PARAMS_MISMATCH": 18}
#: every return code of the generated C, one table (see above)
RETURN_CODES = {**POINT_CODES, **CALL_CODES, **PARAMS_CODES}
if not len(set(RETURN_CODES.values())) == len(RETURN_CODES) == len(POINT_CODES) + len(CALL_CODES) + len(PARAMS_CODES):
    raise RuntimeError("cdsm_casadi.core._layout: two return codes share a name or a value")   # a bug here


def _unit_error(c, x):
    q = x[..., c["start"]:c["stop"]]
    return np.abs(np.sqrt(np.einsum("...i,...i->...", q, q)) - 1.0)


def spd_code(P, tol: float) -> tuple[int, float]:
    """(code, ‖P − Pᵀ‖_F / max(1, ‖P‖_F)) of one matrix ``P`` (nested lists, rows): 0, or
    ``POINT_NOT_SYMMETRIC`` when the asymmetry exceeds ``tol``, or
    ``POINT_NOT_POSITIVE_DEFINITE`` when the Cholesky factorisation of (P + Pᵀ)/2 fails.

    The generated C's arithmetic, operation for operation (sums in its order, the same sqrt and
    divisions), so Python and C decide every matrix alike, singular ones included (C compiled
    without fused multiply-adds, as by default on x86-64). Plain Python on ``tolist()``: cheaper
    than numpy's calls for n ≤ 6 (≈ 4 µs at n = 2 with the call around it)."""
    n = len(P)
    asym = nrm = 0.0
    for j in range(n):
        for i in range(n):
            a = P[i][j]
            d = a - P[j][i]
            asym += d * d
            nrm += a * a
    scale = max(1.0, math.sqrt(nrm))
    rel = math.sqrt(asym) / scale
    if not math.sqrt(asym) <= tol * scale:          # also NaN, ±inf
        return POINT_CODES["POINT_NOT_SYMMETRIC"], rel
    L = [[0.0] * n for _ in range(n)]
    for j in range(n):
        Lj = L[j]
        d = P[j][j]
        for k in range(j):
            d -= Lj[k] * Lj[k]
        if not d > 0:
            return POINT_CODES["POINT_NOT_POSITIVE_DEFINITE"], rel
        Lj[j] = math.sqrt(d)
        for i in range(j + 1, n):
            t = 0.5 * (P[i][j] + P[j][i])
            Li = L[i]
            for k in range(j):
                t -= Li[k] * Lj[k]
            Li[j] = t / Lj[j]
    return POINT_CODES["OK"], rel


def _spd_codes(x, tol):
    """(codes, relative asymmetries) over the leading axes of ``x`` (..., n, n)."""
    lead = x.shape[:-2]
    res = [spd_code(P, tol) for P in x.reshape((-1,) + x.shape[-2:]).tolist()]
    codes = np.array([r[0] for r in res], dtype=int).reshape(lead)
    rels = np.array([r[1] for r in res], dtype=float).reshape(lead)
    return codes, rels


def _first(mask):
    """Index tuple of the first True of a boolean array (``()`` for a 0-d one)."""
    return tuple(int(i) for i in np.unravel_index(int(np.argmax(mask)), mask.shape)) if mask.ndim else ()


def _off(constraint: dict, x: np.ndarray, tol: float) -> np.ndarray:
    """Boolean array over the leading axes of ``x`` (finite): the point is more than ``tol`` off."""
    kind = constraint["kind"]
    if kind == "unit":
        return _unit_error(constraint, x) > tol
    if kind == "spd":
        return _spd_codes(x, tol)[0] != 0
    return np.zeros(x.shape[:x.ndim - 1], dtype=bool)


def point_defect(name: str, constraint: dict, x: np.ndarray, tol: float, where=None) -> str | None:
    """What is wrong with the first point of ``x`` (``(..., *point_shape)``, finite) that is more than
    ``tol`` off the manifold described by ``constraint`` (``Manifold.point_constraint``), or None.

    ``where(idx)`` names the point from its index over the leading axes (default: ``""`` for a
    single point, ``" (i, j)"`` otherwise).
    """
    kind = constraint["kind"]
    if kind == "none":
        return None
    where = where or (lambda idx: f" {idx}" if idx else "")
    if kind == "unit":
        err = _unit_error(constraint, x)
        bad = err > tol
        if not bad.any():
            return None
        idx = _first(bad)
        if constraint.get("what") == "quaternion":
            return (f"{name}: quaternion{where(idx)} is not unit (| ‖q‖ − 1 | = {err[idx]:.3g} > {tol:g}); "
                    f"expected wxyz unit quaternion")
        return f"{name}: point{where(idx)} is not a unit vector (| ‖x‖ − 1 | = {err[idx]:.3g} > {tol:g})"
    if kind == "spd":
        codes, rels = _spd_codes(x, tol)
        if not codes.any():
            return None
        idx = _first(codes != 0)
        if codes[idx] == POINT_CODES["POINT_NOT_SYMMETRIC"]:
            return (f"{name}: point{where(idx)} is not symmetric "
                    f"(‖P − Pᵀ‖_F / max(1, ‖P‖_F) = {rels[idx]:.3g} > {tol:g})")
        lam = float(np.linalg.eigvalsh(0.5 * (x[idx] + x[idx].T))[0])
        return (f"{name}: point{where(idx)} is not positive definite "
                f"(smallest eigenvalue {lam:.3g}; no Cholesky factor)")
    raise ValueError(f"unknown point constraint {show(constraint)}")


def project_points(constraint: dict, x: np.ndarray) -> np.ndarray:
    """A copy of ``x`` projected onto the manifold where the constraint allows a cheap projection:
    unit part re-normalised, matrices symmetrised (positive definiteness is not restored)."""
    x = np.array(x, dtype=float)
    kind = constraint["kind"]
    if kind == "unit":
        a, b = constraint["start"], constraint["stop"]
        x[..., a:b] /= np.linalg.norm(x[..., a:b], axis=-1, keepdims=True)
    elif kind == "spd":
        x = 0.5 * (x + np.swapaxes(x, -1, -2))
    return x


class PointCheck:
    """The check of points entering from Python, numpy only (the ctypes evaluator uses it too).

    ``check(xb, single)`` takes a float batch ``(B, *shape)`` whose shape is already checked and
    raises ``ValueError`` naming ``who``, the manifold, the index in the batch and the defect for
    a non-finite entry or a point more than ``tol`` off the manifold; it returns ``xb`` (or, with
    ``canonicalize``, a projected copy when some point is off by at most ``CANONICALIZE_TOL``).
    ``vector(x)`` is the fast path for one point of a vector point shape.
    """

    def __init__(self, who: str, name: str, shape, constraint: dict, tol: float = POINT_TOL,
                 canonicalize: bool = False):
        if not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"{who}: point_tol must be positive and finite, got {show(tol)}")
        self.who, self.name, self.shape = who, name, tuple(shape)
        self.constraint, self.tol, self.canonicalize = dict(constraint), float(tol), bool(canonicalize)
        self._kind = self.constraint["kind"]
        npt = int(np.prod(self.shape))
        self._part = None        # the unit part, where it is not the whole point
        if self._kind == "unit" and (self.constraint["start"], self.constraint["stop"]) != (0, npt):
            self._part = slice(self.constraint["start"], self.constraint["stop"])
        if self._kind == "unit" and self._part is None:
            self.vector = self._vector_unit

    def vector(self, x: np.ndarray) -> np.ndarray:
        """One point of a vector point shape (a float array of that shape): ``x`` itself when it
        is valid, else what :meth:`check` makes of it.

        A valid point costs one ``tolist`` and one ``math.hypot`` (≈ 0.3 µs; numpy's dot of a
        3-vector alone is ≈ 0.45 µs). NaN and ±inf fail both tests (``hypot``, ``sum``), so
        finiteness needs no separate pass."""
        v = x.tolist()
        if self._kind == "unit":
            if self._part is None:
                if abs(math.hypot(*v) - 1.0) <= self.tol:
                    return x
            elif abs(math.hypot(*v[self._part]) - 1.0) <= self.tol and math.isfinite(sum(v)):
                return x
        elif self._kind == "none" and math.isfinite(sum(v)):
            return x
        return self.check(x[None], True)[0]

    def _vector_unit(self, x: np.ndarray) -> np.ndarray:
        """:meth:`vector` where the whole point is the unit vector (spheres): one branch less."""
        if abs(math.hypot(*x.tolist()) - 1.0) <= self.tol:
            return x
        return self.check(x[None], True)[0]

    def _all_valid(self, xb: np.ndarray) -> bool:
        """A quick test that every point of the batch is valid (False: look closer)."""
        if xb.shape[0] == 0:
            return True
        if self._kind == "spd":      # the generated C's check, per matrix (NaN and ±inf fail it)
            tol = self.tol
            return not any(spd_code(P, tol)[0] for P in xb.tolist())
        if xb.ndim == 2 and xb.shape[0] <= 16:      # a few vector points: as vector(), per point
            part, tol = self._part, self.tol
            for v in xb.tolist():
                if self._kind == "none" or part is not None:
                    if not math.isfinite(sum(v)):
                        return False
                if self._kind == "unit" and not abs(math.hypot(*(v if part is None else v[part])) - 1.0) <= tol:
                    return False
            return True
        flat = xb.reshape(xb.shape[0], -1)
        if self._kind == "none" or self._part is not None:
            if not math.isfinite(flat.sum()):
                return False
        if self._kind == "unit":
            q = flat if self._part is None else flat[:, self._part]
            # | ‖q‖ − 1 | ≤ | ‖q‖² − 1 |: a squared-norm defect within tol passes (NaN fails)
            return bool(np.abs(np.einsum("ij,ij->i", q, q) - 1.0).max() <= self.tol)
        return True

    def check(self, xb: np.ndarray, single: bool = False) -> np.ndarray:
        """The batch ``xb`` (``(B, *shape)`` floats), checked (see the class); ``single``: it is one
        point given without a batch axis (the messages then name no index)."""
        if self._all_valid(xb):
            return xb
        who = self.who

        def where(idx):
            return "" if single else f" {idx[0]} of the batch"

        fin = np.isfinite(xb)
        if not fin.all():
            bad = ~fin.reshape(fin.shape[0], -1).all(axis=1)
            i = int(np.argmax(bad))
            raise ValueError(f"{who}: {self.name}: point{where((i,))} has non-finite entries")
        msg = point_defect(self.name, self.constraint, xb, self.tol, where)
        if msg is None:
            return xb
        if not self.canonicalize:
            raise ValueError(f"{who}: {msg}")
        far = point_defect(self.name, self.constraint, xb, max(CANONICALIZE_TOL, self.tol), where)
        if far is not None:
            raise ValueError(f"{who}: {far}: too far off the manifold to canonicalize")
        off = _off(self.constraint, xb, self.tol)     # only these change: valid points stay as given
        out = np.array(xb, dtype=float)
        out[off] = project_points(self.constraint, xb[off])
        return out


# -- the same point check, as generated C --------------------------------------------------------
def point_rule(constraint: dict) -> tuple[str, str]:
    """(what a point must satisfy, the unit part) in words, for generated headers."""
    kind = constraint["kind"]
    if kind == "unit":
        a, b = constraint["start"], constraint["stop"]
        part = "x" if a == 0 and constraint.get("what") != "quaternion" else f"x[{a}..{b - 1}] (wxyz)"
        return f"finite, unit norm of {part}", part
    if kind == "spd":
        return "finite, symmetric, positive definite", "(no unit part on this manifold)"
    return "finite entries", "(no unit part on this manifold)"


def point_check_c_source(name: str, constraint: dict, npt: int) -> str:
    """C of ``int name_check_point(const double* x)`` for a point constraint
    (``Manifold.point_constraint``): 0, or the code of the first defect, in the order of
    :data:`POINT_CODES` (macros ``NAME_POINT_*``, ``NAME_OK`` and the tolerance ``NAME_POINT_TOL``
    from the generated header; ``<math.h>`` for ``isfinite``, ``sqrt``, ``fabs``, ``fmax``). The
    SPD check is :func:`spd_code`'s arithmetic; a unit norm is decided as :class:`PointCheck`
    decides it, up to rounding at the tolerance."""
    N = name.upper()
    lines = [f"int {name}_check_point(const double* x) {{", "  int i;",
             f"  for (i = 0; i < {npt}; ++i) if (!isfinite(x[i])) return {N}_POINT_NONFINITE;"]
    kind = constraint["kind"]
    if kind == "unit":
        a, b = int(constraint["start"]), int(constraint["stop"])
        lines += ["  {", "    double n2 = 0;", f"    for (i = {a}; i < {b}; ++i) n2 += x[i] * x[i];",
                  f"    if (!(fabs(sqrt(n2) - 1.0) <= {N}_POINT_TOL)) return {N}_POINT_NOT_UNIT;", "  }"]
    elif kind == "spd":
        n = int(constraint["n"])
        # column-major P(i, j) = x[i + n j]; spd_code does the same arithmetic
        lines += ["  {", f"    double asym = 0, nrm = 0, L[{n * n}];", "    int j, k;",
                  f"    for (j = 0; j < {n}; ++j) for (i = 0; i < {n}; ++i) {{",
                  f"      double d = x[i + {n} * j] - x[j + {n} * i];",
                  f"      asym += d * d; nrm += x[i + {n} * j] * x[i + {n} * j];", "    }",
                  f"    if (!(sqrt(asym) <= {N}_POINT_TOL * fmax(1.0, sqrt(nrm)))) return {N}_POINT_NOT_SYMMETRIC;",
                  f"    for (j = 0; j < {n}; ++j) {{   /* Cholesky of (P + P^T)/2, L column-major */",
                  f"      double d = x[j + {n} * j];",
                  f"      for (k = 0; k < j; ++k) d -= L[j + {n} * k] * L[j + {n} * k];",
                  f"      if (!(d > 0)) return {N}_POINT_NOT_POSITIVE_DEFINITE;",
                  f"      L[j + {n} * j] = sqrt(d);",
                  f"      for (i = j + 1; i < {n}; ++i) {{",
                  f"        double t = 0.5 * (x[i + {n} * j] + x[j + {n} * i]);",
                  f"        for (k = 0; k < j; ++k) t -= L[i + {n} * k] * L[j + {n} * k];",
                  f"        L[i + {n} * j] = t / L[j + {n} * j];", "      }", "    }", "  }"]
    elif kind != "none":
        raise ValueError(f"generate: no C point check for the constraint {show(constraint)}")
    lines += [f"  return {N}_OK;", "}"]
    return "\n".join(lines) + "\n"
