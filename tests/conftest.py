"""Shared fixtures, samplers and tolerances for the manifold tests.

* :func:`manifolds` is the one list of manifolds every property test runs over; SPD joins
  automatically once ``cdsm_casadi.SPD`` exists.
* :class:`SXMaps` wraps each map of a manifold as a CasADi SX ``Function`` (built once per
  manifold and cached for the session) and evaluates it on numpy batches through ``map``.
* :class:`Evaluator` gives the numpy path and the SX path one calling convention, so every property
  is written once: ``ev.exp(x, v)`` with numpy in and numpy out.
* :func:`sample` draws seeded points and tangents: generic, near zero, equal, near the cut locus.
"""
from __future__ import annotations

import itertools
import os
import random
import zlib
from dataclasses import dataclass

import casadi as ca
import numpy as np
import pytest

import cdsm_casadi
from cdsm_casadi import SE3, SO3, Euclidean, Sphere
from cdsm_casadi.core.codegen_util import batch_from_casadi, batch_to_casadi

# -- randomness: every test seeded, its seed printed on failure ------------------------------
#: ``CDSM_TEST_SEED=N`` runs the suite under other seeds (to hunt a flaky test); default 0
SEED_ENV = "CDSM_TEST_SEED"


def seed_for_test(nodeid: str) -> int:
    """The seed of one test: crc32 of its id, xor the run's ``$CDSM_TEST_SEED``."""
    return zlib.crc32(nodeid.encode()) ^ int(os.environ.get(SEED_ENV, "0") or 0)


@pytest.fixture(autouse=True)
def seeded_randomness(request, monkeypatch):
    """Seeds Python's and numpy's global generators with the test's seed, and gives every
    ``np.random.default_rng()`` called without a seed (the library's ``rng=None`` defaults
    included) a stream of ``SeedSequence([seed, k])`` for its k-th such call in the test, so
    a test draws the same numbers on every run and machine. The seed is printed on failure."""
    seed = seed_for_test(request.node.nodeid)
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    real = np.random.default_rng
    calls = itertools.count()

    def default_rng(seed_arg=None):
        return real(np.random.SeedSequence([seed, next(calls)]) if seed_arg is None else seed_arg)

    monkeypatch.setattr(np.random, "default_rng", default_rng)
    request.node.user_properties.append(("seed", seed))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.failed:
        seed = dict(item.user_properties).get("seed", seed_for_test(item.nodeid))
        report.sections.append(("random seed", f"{seed} (crc32 of the test id xor ${SEED_ENV}="
                                               f"{os.environ.get(SEED_ENV, '0') or '0'})"))


# -- tolerances: the only place they are set ------------------------------------------------
TOL = {
    "identity": 1e-9,      # exp∘log, log∘exp, dist = ‖log‖, symmetry, transport identities
    "cut": 1e-10,          # the same identities 1e-3 from the cut locus, where rounding grows
                           # like ε/(π − θ) ≈ 2e-13 for well-conditioned formulas
    "backend": 1e-12,      # numpy path vs CasADi SX path (same formulas, different rounding)
    "batch": 1e-14,        # batched numpy vs a loop over points
    "oracle": 1e-10,       # vs scipy / explicit formulas
    "fd_rel": 1e-6,        # CasADi derivative vs central finite differences (relative)
    "fd_step": 1e-6,       # central difference step for first derivatives
    "fd2_step": 1e-4,      # step for second differences (Hessians)
    "codegen": 1e-12,      # generated C vs symbolic evaluation
    "equal_dist": 2e-14,   # dist(x, x): exact 0 on most manifolds; SPD(n): ‖log(x^-½ x x^-½)‖
                           # with the congruence I + O(ε·κ(x)) per entry, ≲ 2·n·ε·κ for n ≤ 3,
                           # κ ≤ e² (random_point): 2e-14 (measured ≤ 5e-16; was 1e-15 ≈ 4.5 ε)
}
N_SAMPLES = 8
CUT_GAP = 1e-3             # distance of the "near cut locus" samples from the cut locus
NEAR_ZERO = 1e-9           # tangent norm of the "near zero" samples
FAR = 5.0                  # tangent norm of the "cut" samples where there is no cut locus
KINDS = ("generic", "small", "near", "equal", "cut")

# -- the closest-point projection (tests/test_phase.py) ----------------------------------------
# The projection (cdsm_casadi.symbolic.ds_graph.ds_function) keeps, of its Newton iterates, the
# one with the smallest *computed* objective φ. One evaluation of φ is exact to
# PROJ_TOL["phi_ulps"]·ε·σ_φ, σ_φ the size of φ's rounding (S²: φ = −x·γ, σ_φ = 1; SO(3):
# −(q·q_γ)², σ_φ = 1; ½ d² (Euclidean, SE(3)): the residual's rounding ε·|x| times d, so
# σ_φ = d·|x|, |x| the norm of the point's coordinates). Near its minimiser s*, φ rises only by ½ φ'' δs²: an
# iterate δs away ties to rounding with a converged one while ½ φ'' δs² ≤ 2·phi_ulps·ε·σ_φ, so
# the phase is resolved to
#     δs ≤ 2 √(phi_ulps · ε · σ_φ / φ'')          (≈ 1e-8 on S² for φ'' ≈ 10)
# (docs/design.md "Warm-started rollouts": "its own ~1e-8 phase resolution"), whichever of the tying
# iterates the projection keeps (assumed: one of the Newton iterates converged, as 4 exact steps
# from the grid's bracket do on these curves). A bound on the phase, computed from the curve at
# hand, not a measurement: it holds under every BLAS kernel (the fitted curve changes in its
# last digits) and for a projection that resolves the phase better.
PROJ_TOL = {
    "phi_ulps": 4,         # rounding of one evaluation of φ (S²: exp_p and a 3-term dot product),
                           # in units of ε·σ_φ; the tie seen under OPENBLAS_CORETYPE=Haswell on
                           # the LASA Sine curve is 1.2 ulps (0.18 of the bound there)
    "reference": 1e-13,    # brentq on the first-order condition (well conditioned: its error
                           # is ≈ ε·|γ'|/φ'', ~1e-16), plus the FD of φ'' used in the bounds
    "rounding": 1e-12,     # floor of derived bounds on O(1) quantities computed from the phase
}
EPS = float(np.finfo(float).eps)


def phase_resolution(phi_scale, phi_dd):
    """Phase resolution of the projection: 2 √(phi_ulps · ε · σ_φ / φ''), per sample."""
    return 2.0 * np.sqrt(PROJ_TOL["phi_ulps"] * EPS * np.asarray(phi_scale) / np.asarray(phi_dd))


def reference_phase(curve, x, s_near, half_width=2e-3):
    """An independent high-accuracy projection: the root of the first-order condition
    ⟨log_γ(s) x, γ'(s)⟩ = 0 (scipy's brentq) in [s_near ∓ half_width] for each point."""
    from scipy.optimize import brentq
    M = curve.manifold

    def g(s, xi):
        p = curve(s)
        return float(M.inner(p, M.log(p, xi), curve.velocity(s)))

    out = []
    for xi, si in zip(np.asarray(x), np.atleast_1d(s_near)):
        lo, hi = max(si - half_width, 0.0), min(si + half_width, 1.0)
        out.append(brentq(g, lo, hi, args=(xi,), xtol=1e-16, rtol=4 * EPS, maxiter=200))
    return np.array(out)



def manifolds():
    """Every manifold the property tests run over (SPD when it exists)."""
    ms = [Euclidean(3), Sphere(), Sphere(3), SO3(), SE3(length_scale=0.1), SE3(1.0)]
    if hasattr(cdsm_casadi, "SPD"):
        ms += [cdsm_casadi.SPD(2), cdsm_casadi.SPD(3)]
    return ms


def manifold_id(m) -> str:
    return m.name


@pytest.fixture(params=manifolds(), ids=manifold_id)
def manifold(request):
    return request.param


@pytest.fixture(params=[m for m in manifolds() if m.is_lie_group], ids=manifold_id)
def lie_manifold(request):
    return request.param


@pytest.fixture(params=["numpy", "sx"])
def path_kind(request):
    return request.param


@pytest.fixture(scope="session")
def sx_registry():
    """``get(M) -> SXMaps``, one per manifold for the whole session."""
    cache: dict = {}

    def get(m):
        if m not in cache:
            cache[m] = SXMaps(m)
        return cache[m]

    return get


@pytest.fixture
def ev(manifold, path_kind, sx_registry):
    return Evaluator(manifold, path_kind, sx_registry(manifold))


@pytest.fixture
def lie_ev(lie_manifold, path_kind, sx_registry):
    return Evaluator(lie_manifold, path_kind, sx_registry(lie_manifold))


# -- CasADi SX functions of the maps --------------------------------------------------------
# argument kinds of each map (the base point first, as everywhere)
MAP_ARGS = {
    "exp": ("point", "tangent"),
    "log": ("point", "point"),
    "dist": ("point", "point"),
    "sq_dist": ("point", "point"),
    "transport": ("point", "point", "tangent"),
    "inner": ("point", "tangent", "tangent"),
    "norm": ("point", "tangent"),
    "to_tangent": ("point", "tangent"),
    # Lie groups
    "compose": ("point", "point"),
    "inverse": ("point",),
    "group_exp": ("tangent",),
    "group_log": ("point",),
    "act": ("point", "vec3"),
    "to_matrix": ("point",),
}
ARG_NAMES = {"exp": "xv", "log": "xy", "dist": "xy", "sq_dist": "xy", "transport": "xyv",
             "inner": "xuv", "norm": "xv", "to_tangent": "xv", "compose": "gh", "inverse": "g",
             "group_exp": "v", "group_log": "g", "act": "gp", "to_matrix": "g"}
CODEGEN_MAPS = ("exp", "log", "dist", "sq_dist", "transport")


def arg_shape(m, kind) -> tuple:
    return {"point": tuple(m.point_shape), "tangent": tuple(m.tangent_shape), "vec3": (3,)}[kind]


def sx_sym(name, shape):
    return ca.SX.sym(name, *shape) if len(shape) == 2 else ca.SX.sym(name, shape[0])


def out_shape(f: ca.Function, i: int = 0) -> tuple:
    r, c = f.size_out(i)
    if c == 1:
        return () if r == 1 else (r,)
    return (r, c)


def to_dm(a, shape):
    a = np.asarray(a, dtype=float)
    return ca.DM(a.reshape(-1, 1)) if len(shape) == 1 else ca.DM(a.reshape(shape))


def from_dm(d, shape):
    a = np.array(d, dtype=float)
    return a.reshape(shape) if len(shape) != 2 else a


def vec_f(a) -> np.ndarray:
    """CasADi's vec (column-major) of a per-point numpy array."""
    return np.asarray(a, dtype=float).reshape(-1, order="F")


class SXMaps:
    """The maps of one manifold as SX Functions, with numpy-batch evaluation."""

    def __init__(self, m, prefix: str = "m"):
        self.m = m
        self.prefix = prefix
        self._funs: dict = {}
        self._maps: dict = {}
        self._syms: dict = {}

    def shapes(self, name):
        return [arg_shape(self.m, k) for k in MAP_ARGS[name]]

    def symbols(self, name):
        if name not in self._syms:
            self._syms[name] = [sx_sym(a, s) for a, s in zip(ARG_NAMES[name], self.shapes(name))]
        return self._syms[name]

    def expr(self, name):
        args = self.symbols(name)
        return getattr(self.m, name)(*args)

    def function(self, name) -> ca.Function:
        if name not in self._funs:
            args = self.symbols(name)
            self._funs[name] = ca.Function(f"{self.prefix}_{name}", args, [self.expr(name)],
                                           list(ARG_NAMES[name]), ["out"])
        return self._funs[name]

    def jacobian(self, name, wrt: int) -> ca.Function:
        """(numel(out), numel(arg_wrt)) Jacobian, column-major vec on both sides."""
        key = ("jac", name, wrt)
        if key not in self._funs:
            args = self.symbols(name)
            e = self.expr(name)
            self._funs[key] = ca.Function(f"jac_{name}_{wrt}", args,
                                          [ca.jacobian(ca.vec(e), args[wrt])])
        return self._funs[key]

    def hessian(self, name, wrt: int, scalarise=None) -> ca.Function:
        """Hessian of a scalar map (or of ``scalarise(output)``) w.r.t. argument ``wrt``."""
        key = ("hess", name, wrt, scalarise)
        if key not in self._funs:
            args = self.symbols(name)
            e = self.expr(name)
            if scalarise is not None:
                e = scalarise(e)
            h, g = ca.hessian(e, args[wrt])
            self._funs[key] = ca.Function(f"hess_{name}_{wrt}", args, [e, g, h])
        return self._funs[key]

    def call(self, name, *arrays):
        """Evaluate map ``name`` on numpy arguments, each ``shape`` or ``(B, *shape)``."""
        f = self.function(name)
        shapes = self.shapes(name)
        arrays = [np.asarray(a, dtype=float) for a in arrays]
        leads = [a.shape[:a.ndim - len(s)] for a, s in zip(arrays, shapes)]
        lead = np.broadcast_shapes(*leads)
        oshape = out_shape(f)
        if lead == ():
            return from_dm(f(*[to_dm(a, s) for a, s in zip(arrays, shapes)]), oshape)
        if len(lead) != 1:
            raise ValueError("SXMaps.call supports one batch axis")
        b = lead[0]
        key = (name, b)
        if key not in self._maps:
            self._maps[key] = f.map(b)
        fm = self._maps[key]
        ins = [batch_to_casadi(np.broadcast_to(a, lead + tuple(s)), s)
               for a, s in zip(arrays, shapes)]
        return batch_from_casadi(fm(*ins), oshape, b)


class Evaluator:
    """One calling convention for the numpy path and the SX path: ``ev.exp(x, v)``."""

    def __init__(self, m, kind, sx: SXMaps):
        self.m, self.kind, self.sx = m, kind, sx

    def __getattr__(self, name):
        if name not in MAP_ARGS:
            raise AttributeError(name)
        if self.kind == "numpy":
            return getattr(self.m, name)
        return lambda *args: self.sx.call(name, *args)

    def __repr__(self):
        return f"Evaluator({self.m.name}, {self.kind})"


# -- samples ---------------------------------------------------------------------------------
def rot_slice(m):
    """Slice of a tangent vector that must stay below the injectivity radius (None: no bound)."""
    if isinstance(m, Sphere):
        return slice(None)
    if isinstance(m, (SO3, SE3)):
        return slice(0, 3)
    return None


def has_cut_locus(m) -> bool:
    return rot_slice(m) is not None


def seed_of(*parts) -> int:
    return zlib.crc32("/".join(map(str, parts)).encode())


def tangent_with_rot_norm(m, x, rng, norms):
    """Random tangent at x whose rotation part (sphere: whole vector; no cut locus: the whole
    vector in the manifold's metric) has the given norms."""
    v = m.random_tangent(x, rng)
    sl = rot_slice(m)
    if sl is None:
        nv = np.asarray(m.norm(x, v))
        return v * (np.asarray(norms) / nv)[(...,) + (None,) * len(m.tangent_shape)]
    r = v[..., sl]
    r = r / np.linalg.norm(r, axis=-1, keepdims=True) * np.asarray(norms)[..., None]
    v = np.array(v)
    v[..., sl] = r
    return v


def special_point(m):
    """The identity / a canonical point (where repeated eigenvalues and zero angles live)."""
    if hasattr(m, "identity"):
        return np.asarray(m.identity(), dtype=float)
    if len(m.point_shape) == 2:
        return np.eye(m.point_shape[0])
    if isinstance(m, Sphere):
        return np.eye(m.n + 1)[0]
    return np.zeros(m.point_shape)


@dataclass
class Sample:
    """Batched (N, ...) arrays: points x, y; tangents v, w at x.

    ``generic``: y independent of x, v of moderate size; otherwise y = exp(x, v) with
    ``small``: ‖v‖ log-uniform in [1e-3, 0.5] (where the Taylor branches switch, θ² = 1e-2),
    ``near``: ‖v‖ = 1e-9, ``equal``: v = 0 and y = x, ``cut``: rotation angle π − 1e-3
    (manifolds without a cut locus: far apart, ‖v‖ = 5).
    ``w`` is an independent generic tangent at x (transported in the transport tests).
    """
    x: np.ndarray
    y: np.ndarray
    v: np.ndarray
    w: np.ndarray
    kind: str


def sample(m, kind, n=N_SAMPLES) -> Sample:
    rng = np.random.default_rng(seed_of(m.name, kind))
    x = m.random_point(rng, size=n)
    w = tangent_with_rot_norm(m, x, rng, rng.uniform(0.2, 2.8, size=n))
    if kind == "generic":
        y = m.random_point(rng, size=n)
        v = tangent_with_rot_norm(m, x, rng, rng.uniform(0.2, 2.8, size=n))
        return Sample(x, y, v, w, kind)
    if kind == "small":
        v = tangent_with_rot_norm(m, x, rng, np.exp(rng.uniform(np.log(1e-3), np.log(0.5), n)))
    elif kind == "near":
        v = tangent_with_rot_norm(m, x, rng, np.ones(n))
        v = NEAR_ZERO * v / np.asarray(m.norm(x, v))[(...,) + (None,) * len(m.tangent_shape)]
    elif kind == "equal":
        v = np.zeros(x.shape[:1] + tuple(m.tangent_shape))
    elif kind == "cut":
        gap = np.pi - CUT_GAP if has_cut_locus(m) else FAR
        v = tangent_with_rot_norm(m, x, rng, np.full(n, gap))
    else:
        raise ValueError(kind)
    y = np.array(x) if kind == "equal" else m.exp(x, v)
    return Sample(x, y, v, w, kind)


def tol_for(kind) -> float:
    return TOL["cut"] if kind == "cut" else TOL["identity"]


def assert_close(got, want, tol, what="", rel=True):
    """max |got − want| ≤ tol (· max(1, |want|) when ``rel``), with a readable message."""
    got = np.asarray(got, dtype=float)
    want = np.asarray(want, dtype=float)
    assert got.shape == want.shape, f"{what}: shape {got.shape} != {want.shape}"
    assert np.all(np.isfinite(got)), f"{what}: non-finite values {got}"
    err = np.abs(got - want)
    bound = tol * (np.maximum(1.0, np.abs(want)) if rel else 1.0)
    if np.any(err > bound):
        i = np.unravel_index(np.argmax(err - bound), err.shape)
        raise AssertionError(f"{what}: max error {err.max():.3g} > tol {tol:g} "
                             f"(at {i}: got {got[i]!r}, want {want[i]!r})")


# -- curves and fitting (tests/test_curve.py, tests/test_fitting.py) -------------------------
# the manifolds the curve tests run over
CURVE_MANIFOLDS = (Euclidean(2), Sphere(), SO3(), SE3(length_scale=0.1),
                   cdsm_casadi.geometry.manifolds.SPD(2), cdsm_casadi.geometry.manifolds.SPD(3))
CURVE_TOL = {
    "joint": 1e-9,         # C⁰ distance and C¹ velocity jump at joints (relative to ‖dγ/ds‖)
    "fd_trunc": 1e-10,     # self-check of the joint FD stencil: |D(h) − D(h/2)| / ‖dγ/ds‖
    "kink": 1e-6,          # c1="transport" must leave a jump at least this big (curved spaces)
    "fd_central": 1e-9,    # velocity vs 4th-order central FD inside segments (relative)
}
FIT_TOL = {
    "end": 1e-10,          # γ(1) vs a requested end point
    "exact_fit": 1e-6,     # noise-free composite-Bézier data: residual and distance to the truth
    "hessian_rel": 1e-6,   # Gauss–Newton vs exact-Hessian optimum (relative objective)
    "compiled": 1e-10,     # compiled vs CasADi-VM NLP: curve parameters
    "sign": 1e-9,          # quaternion sign flips: curve points (up to sign), relative objective
}


def random_bezier_curve(m, n_segments, rng, size=0.3, c1="dexp"):
    """A random continuous composite Bézier curve on ``m`` (``cdsm_casadi.curves.curve.BezierCurve``).

    ‖w₂,₀‖ = size, ‖w₃ⱼ‖ = 2·size (the manifold's metric).  Manifolds with a constant tangent
    frame go through ``chain_segments``; embedded ones (spheres), whose w₃ⱼ must be tangent at
    the not yet known p_j, are chained step by step with ``next_segment`` and ``to_tangent``.
    """
    from cdsm_casadi.curves.curve import BezierCurve, chain_segments, next_segment

    def tangent(p, norm):
        v = m.to_tangent(p, m.random_tangent(p, rng))
        return v * (norm / float(np.asarray(m.norm(p, v))))

    p0 = m.random_point(rng)
    w2_0 = tangent(p0, size)
    if m.constant_tangent_frame:
        w3s = [tangent(p0, 2 * size) for _ in range(n_segments)]  # any array is tangent
        ps, w2s = chain_segments(m, p0, w2_0, w3s, c1=c1)
    else:
        ps, w2s, w3s = [p0], [w2_0], []
        for j in range(n_segments):
            w3s.append(tangent(ps[j], 2 * size))
            if j + 1 < n_segments:
                pn, w2n = next_segment(m, ps[j], w2s[j], w3s[j], c1=c1)
                ps.append(pn)
                w2s.append(w2n)
    return BezierCurve(m, np.stack(ps), np.stack(w2s), np.stack(w3s))


# -- the robots of the simulations (the sim extra): loaded once per session, read only ----------
@pytest.fixture(scope="session")
def panda():
    """The Franka Panda of ``cdsm_casadi.sim.robot.load_panda()`` (its Pinocchio model; tests
    make their own ``model.createData()``)."""
    pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
    pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")
    from cdsm_casadi.sim.robot import load_panda       # lazy: the sim extra
    return load_panda()


@pytest.fixture(scope="session")
def robot():
    """The mobile manipulator of ``cdsm_casadi.sim.mobile.load_mobile()``."""
    pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
    pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")
    from cdsm_casadi.sim.mobile import load_mobile     # lazy: the sim extra
    return load_mobile()
