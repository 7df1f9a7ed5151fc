"""Property-based fuzzing of the public entry points (issue 13).

Random shapes, dtypes (float32, int, bool, object, str), non-contiguous and read-only arrays,
NaN / ±inf / 1e300, empty batches, points a little and far off the manifold. Every call either
returns finite values of the documented shape (points on the manifold, velocities tangent) or
raises one of the documented exceptions: ``ValueError`` (bad input; ``CurveFileError`` and
``PhaseInfeasible`` are subclasses), ``TypeError`` (an argument of the wrong kind) or
``FitError`` (IPOPT did not converge). Never a crash of the interpreter, a hang or a NaN.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cdsm_casadi as cd
from cdsm_casadi.extensions import damping as dm
from cdsm_casadi.evaluators.evaluator import load_evaluator

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_ds import random_curve  # noqa: E402

DOCUMENTED = (ValueError, TypeError, cd.FitError)   # FitError: IPOPT failed (a RuntimeError)
SETTINGS = dict(deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
S2 = cd.Sphere()

# -- array strategies -------------------------------------------------------------------------
SPECIAL = [np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, 1e-300]


@st.composite
def arrays(draw, point_shape, valid=None):
    """An array of a random batch shape around ``point_shape``; values valid points (from
    ``valid(rng, n)``), slightly or far off, or special; random dtype, layout and writeability."""
    lead = draw(st.sampled_from([(), (0,), (1,), (3,), (9,), (2, 2)]))
    trail = draw(st.sampled_from([point_shape, point_shape, point_shape, point_shape[:-1] + (point_shape[-1] + 1,),
                                  (1,) + point_shape, point_shape[:1]]))
    shape = lead + tuple(trail)
    n = int(np.prod(lead)) if lead else 1
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    kind = draw(st.sampled_from(["valid", "valid", "valid", "near", "far", "special", "zeros"]))
    if valid is not None and tuple(trail) == tuple(point_shape):
        base = valid(rng, n).reshape(lead + tuple(point_shape)) if n else np.zeros(shape)
    else:
        base = rng.normal(size=shape)
    if kind == "near":
        base = base * (1 + 10 ** rng.uniform(-9, -2))
    elif kind == "far":
        base = base * rng.uniform(0, 5) + rng.normal(size=shape)
    elif kind == "special" and base.size:
        base = base.copy()
        base.flat[rng.integers(base.size)] = SPECIAL[rng.integers(len(SPECIAL))]
    elif kind == "zeros":
        base = np.zeros(shape)
    dtype = draw(st.sampled_from(["float64", "float64", "float32", "int64", "bool", "object", "str", "list"]))
    if dtype == "list":
        out = base.tolist()
    elif dtype == "str":
        out = base.astype(str)
    else:
        with np.errstate(invalid="ignore"):       # NaN/inf cast to int: whatever numpy makes of it
            out = base.astype(dtype)
    if isinstance(out, np.ndarray) and out.ndim and draw(st.booleans()):     # non-contiguous view
        wide = np.repeat(out, 2, axis=-1)
        out = wide[..., ::2]
    if isinstance(out, np.ndarray) and draw(st.booleans()):
        out.setflags(write=False)
    return out


def _sphere_points(rng, n):
    x = rng.normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _is_batch(x, point_shape):
    return np.ndim(x) == len(point_shape) + 1


def check_points(M, X, what):
    X = np.asarray(X)
    if not np.all(np.isfinite(X)):
        raise AssertionError(f"{what}: non-finite output {X}")
    M.check_point(X.reshape((-1,) + tuple(M.point_shape)), atol=1e-6)


def check_accepted(M, X, what, tol=1e-5):
    """A call that returned must have been given points on the manifold (within the entry
    check's tolerance, 1e-6, with room for float32 inputs)."""
    X = np.asarray(X, dtype=float)
    if isinstance(M, (cd.Sphere, cd.SO3)):
        defect = np.abs(np.linalg.norm(X.reshape(-1, X.shape[-1]), axis=1) - 1) if X.size else np.zeros(0)
        if defect.size and defect.max() > tol:
            raise AssertionError(f"{what}: accepted a point {defect.max():.3g} off {M.name}")


def check_tangents(M, X, F, what):
    check_accepted(M, X, what)
    F = np.asarray(F)
    if not np.all(np.isfinite(F)):
        raise AssertionError(f"{what}: non-finite velocity {F}")
    if isinstance(M, cd.Sphere):
        Xn = np.asarray(X, float).reshape(-1, 3)
        norm = np.linalg.norm(Xn, axis=1)
        radial = np.abs(np.sum(Xn / norm[:, None] * F.reshape(-1, 3), axis=1))
        # tangent at the point as given: off the unit sphere by the tolerance the check allows
        allowed = (1e-9 + 4 * np.abs(norm - 1)) * (1 + np.abs(F).max())
        if radial.size and np.any(radial > allowed):
            raise AssertionError(f"{what}: velocity not tangent (radial part {radial.max():.3g})")


def call(fn, *args):
    """fn(*args) → (result, None) or (None, exception) for a documented exception."""
    try:
        return fn(*args), None
    except DOCUMENTED as exc:
        return None, exc


# -- fixtures ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def s2_ds():
    curve = cd.fit_curve(S2, [d[::10] for d in cd.datasets.lasa_s2("Angle")], 4, end="mean")
    return cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0)


@pytest.fixture(scope="module")
def so3_ds():
    return cd.CurveDS(random_curve(cd.SO3(), seed=2))


@pytest.fixture(scope="module")
def s2_evaluator(s2_ds, tmp_path_factory):
    out = tmp_path_factory.mktemp("fuzz_ev")
    s2_ds.generate(out, name="fuzz_s2", flags=("-O1",))
    return load_evaluator(out)


# -- the DS ----------------------------------------------------------------------------------
@settings(max_examples=120, **SETTINGS)
@given(x=arrays((3,), _sphere_points))
def test_curve_ds_calls(s2_ds, x):
    M = S2
    for name, fn in (("ds(x)", s2_ds), ("evaluate", lambda a: s2_ds.evaluate(a)["f"]),
                     ("phase", s2_ds.phase), ("project", s2_ds.project), ("lyapunov", s2_ds.lyapunov)):
        out, exc = call(fn, x)
        if exc is not None:
            continue
        out = np.asarray(out)
        check_accepted(M, x, name)
        if not np.all(np.isfinite(out)):
            raise AssertionError(f"{name}: non-finite output for {x!r}")
        if name in ("ds(x)", "evaluate"):
            check_tangents(M, x, out, name)
        if name == "project":
            check_points(M, out, name)


@settings(max_examples=60, **SETTINGS)
@given(x=arrays((3,), _sphere_points), dt=st.sampled_from([0.01, 0.0, -0.1, np.nan, np.inf, 1e300, "0.01", 1]),
       n=st.sampled_from([0, 1, 5, -1, 2.5, np.int64(3), True]))
def test_curve_ds_rollout(s2_ds, x, dt, n):
    out, exc = call(lambda: s2_ds.rollout(x, dt, n))
    if exc is None:
        check_accepted(S2, x, "rollout")
        check_points(S2, out, "rollout")


@settings(max_examples=60, **SETTINGS)
@given(x=arrays((4,), lambda rng, n: cd.SO3().random_point(rng, n)))
def test_so3_ds_calls(so3_ds, x):
    out, exc = call(so3_ds, x)
    if exc is None:
        check_accepted(cd.SO3(), x, "SO3 ds(x)")
    if exc is None and not np.all(np.isfinite(out)):
        raise AssertionError(f"SO3 ds(x): non-finite output for {x!r}")


# -- the generated evaluator -----------------------------------------------------------------
@settings(max_examples=120, **SETTINGS)
@given(x=arrays((3,), _sphere_points))
def test_evaluator_calls(s2_evaluator, x):
    ev = s2_evaluator
    for name, fn in (("f", ev.f), ("f_batch", ev.f_batch)):
        out, exc = call(fn, x)
        if exc is None:
            check_tangents(S2, x, out, f"ev.{name}")
    out, exc = call(lambda: ev.rollout(x, 0.01, 3))
    if exc is None:
        check_accepted(S2, x, "ev.rollout")
        check_points(S2, out, "ev.rollout")


# -- fitting, phase, damping -----------------------------------------------------------------
@settings(max_examples=12, **SETTINGS)
@given(n_demos=st.sampled_from([0, 1, 2]), n_samples=st.sampled_from([0, 1, 2, 3, 40]),
       defect=st.sampled_from(["none", "nan", "inf", "off", "int", "object", "shape", "float32"]),
       J=st.sampled_from([1, 2, 0, -1, 2.5]))
def test_fit_curve(n_demos, n_samples, defect, J):
    rng = np.random.default_rng(n_demos * 100 + n_samples)
    base = cd.datasets.lasa_s2("Sine")
    demos = []
    for k in range(n_demos):
        d = base[k][:: max(1, 1000 // max(n_samples, 1))][:n_samples].copy() if n_samples else np.zeros((0, 3))
        demos.append(d)
    if demos and demos[0].size:
        d0 = demos[0]
        if defect == "nan":
            d0[rng.integers(d0.shape[0]), 0] = np.nan
        elif defect == "inf":
            d0[-1, 2] = np.inf
        elif defect == "off":
            d0[0] *= 1.5
        elif defect == "int":
            demos[0] = d0.astype(int)
        elif defect == "object":
            demos[0] = d0.astype(object)
        elif defect == "shape":
            demos[0] = d0[:, :2]
        elif defect == "float32":
            demos[0] = d0.astype(np.float32)
    out, exc = call(lambda: cd.fit_curve(S2, demos, J, end="mean"))
    if exc is None:
        check_points(S2, out(np.linspace(0, 1, 50)), "fit_curve")


@settings(max_examples=20, **SETTINGS)
@given(v_max=st.sampled_from([2.0, 0.0, -1.0, np.nan, np.inf, 1e300, 1e-300, "2"]),
       T=st.sampled_from([None, 1.0, 0.0, -1.0, np.nan, 1e-6]))
def test_fit_phase(s2_ds, v_max, T):
    out, exc = call(lambda: cd.fit_phase(s2_ds.curve, v_max=v_max, T=T, n_segments=4))
    if exc is None:
        t = np.linspace(0, out.T, 200)
        if not (np.all(np.isfinite(out(t))) and np.all(out.rate(t) > 0)):
            raise AssertionError(f"fit_phase gave a bad timing for v_max={v_max!r}, T={T!r}")


@pytest.fixture(scope="module")
def s2_damped(s2_ds):
    return dm.VariableDampingDS(s2_ds, dm.LinearDiagonalDamping(3, 0.5, 2.0), threshold=0.05)


@settings(max_examples=60, **SETTINGS)
@given(x=arrays((3,), _sphere_points))
def test_variable_damping_calls(s2_damped, x):
    out, exc = call(s2_damped, x)
    if exc is None:
        check_accepted(S2, x, "VariableDampingDS")
    if exc is None and not np.all(np.isfinite(out)):
        raise AssertionError(f"VariableDampingDS: non-finite output for {x!r}")
