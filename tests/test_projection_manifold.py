"""CurveDS(projection_manifold=...): the closest-point projection under its own metric (the
dressing task's SE3 with L_c = 0.01 for the projection, 0.1 for everything else), checked
against a brute-force projection under that metric, and carried through code generation."""
from __future__ import annotations

import json
import sys
import warnings

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.execution import codegen
from cdsm_casadi.evaluators.evaluator import EvaluatorMismatch, load_evaluator

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from conftest import EPS, TOL as TOLS  # noqa: E402
from test_ds import random_curve  # noqa: E402
from test_rollout import TOL_WARM  # noqa: E402  (warm vs full projection: its reason there)

from cdsm_casadi.symbolic.ds_graph import PHI_TIE_ULPS  # noqa: E402

BRUTE = 20001
#: generated C and the fallback vs the in-process DS: the same graph, bit for bit (see
#: test_codegen_ds.TOL; measured 0 under all three OPENBLAS_CORETYPE settings)
TOL = TOLS["codegen"]


def proj_slack(x, d):
    """How much farther than the metric's minimum the projection may land, per sample: it keeps
    a later Newton iterate whose φ = ½d² ties with the best within PHI_TIE_ULPS·ε·φ (at most 4
    such replacements), so d exceeds the minimum by ≤ 4·PHI_TIE_ULPS·ε·½d²/d; and each distance
    is rounded to a few ε of the coordinates it is computed from (16 ε (|x| + d), both sides).
    The dense search, whose samples are never nearer than the minimum, needs no slack."""
    return 2 * PHI_TIE_ULPS * EPS * d + 16 * EPS * (np.abs(x).max(axis=1) + d)
FLAGS = ("-O1",)
M, MP = cd.SE3(length_scale=0.1), cd.SE3(length_scale=0.01)


@pytest.fixture(scope="module")
def setup():
    curve = random_curve(M, J=3, seed=3)
    return curve, cd.CurveDS(curve, projection_manifold=MP), cd.CurveDS(curve)


def query_points(curve, n, rng):
    """Poses near the curve, with rotation offsets large against translation ones: the two
    length scales then disagree on which curve point is nearest."""
    base = curve(rng.uniform(0.05, 0.95, n))
    v = np.concatenate([rng.normal(size=(n, 3)) * 0.5, rng.normal(size=(n, 3)) * 0.02], axis=1)
    return M.exp(base, v)


def brute_force(Mb, curve, x):
    s = np.linspace(0.0, 1.0, BRUTE)
    G = curve(s)
    d = np.array([Mb.dist(xi[None], G) for xi in x])
    return d.min(axis=1), s[np.argmin(d, axis=1)]


def test_projection_uses_its_own_metric(setup):
    curve, ds, ds_m = setup
    x = query_points(curve, 30, np.random.default_rng(0))
    e, e_m = ds.evaluate(x), ds_m.evaluate(x)
    inside = (e["sigma"] >= 0) & (e_m["sigma"] >= 0)
    assert inside.sum() >= 20
    d_bf, s_bf = brute_force(MP, curve, x)
    # never worse than the dense search under the projection metric
    d = MP.dist(x, e["pi"])
    assert np.all(d[inside] <= d_bf[inside] + proj_slack(x, d)[inside])
    # ... and the curve's own metric projects elsewhere: the option changes the answer
    assert np.max(np.abs(e["s"] - e_m["s"])[inside]) > 1e-2
    # each projection is the nearest under its own metric (measured margins ≥ 4e-6: the slack
    # only covers the two projections agreeing where the metrics do)
    assert np.all(d[inside] <= MP.dist(x, e_m["pi"])[inside] + proj_slack(x, d)[inside])
    d_m = M.dist(x, e_m["pi"])
    assert np.all(d_m[inside] <= M.dist(x, e["pi"])[inside] + proj_slack(x, d_m)[inside])


def test_field_and_lyapunov_stay_on_the_curve_manifold(setup):
    curve, ds, _ = setup
    x = query_points(curve, 10, np.random.default_rng(1))
    e = ds.evaluate(x)
    inside = e["sigma"] >= 0
    s, pi = e["s"][inside], e["pi"][inside]
    xi = x[inside]
    f_ref = ds.k_tc * (1 - s ** ds.k_g)[:, None] * M.transport(pi, xi, curve.velocity(s)) + ds.k_nc * M.log(xi, pi)
    # the same formulas in numpy at the DS's own phase and projection (no projection error
    # enters): numpy path vs SX path, TOL['backend'] relative to |f| (measured 1.3e-15)
    np.testing.assert_allclose(e["f"][inside], f_ref, rtol=0,
                               atol=TOLS["backend"] * max(1.0, np.abs(f_ref).max()))
    V_ref = ds.k_nc * 0.5 * M.sq_dist(xi, pi) + ds.k_tc * 0.5 * (1 - e["sigma"][inside]) ** 2
    # the Lyapunov function: the same sum of squares, a few roundings apart (measured 0)
    np.testing.assert_allclose(ds.lyapunov(xi), V_ref, rtol=TOLS["backend"], atol=1e-14)


def test_warm_rollout_with_projection_metric(setup):
    curve, ds, _ = setup
    x0 = query_points(curve, 4, np.random.default_rng(2))
    Xw, st = ds.rollout(x0, 0.01, 150, return_stats=True)
    assert st["warm"] > st["cold"]
    np.testing.assert_allclose(Xw, ds.rollout(x0, 0.01, 150, warm_start=False), rtol=0, atol=TOL_WARM)


@pytest.mark.parametrize("bad", [cd.SO3(), cd.Euclidean(7), cd.Sphere(6), "SE3(0.01)"])
def test_projection_manifold_is_validated(bad):
    with pytest.raises(ValueError, match="projection_manifold"):
        cd.CurveDS(random_curve(M, J=2, seed=1), projection_manifold=bad)
    with pytest.raises(ValueError, match="projection_manifold"):
        cd.CurveDS(random_curve(cd.Sphere(), J=2, seed=1), projection_manifold=cd.Sphere(3))


def test_generated_library_records_and_checks_it(setup, tmp_path):
    curve, ds, _ = setup
    ev = ds.generate(tmp_path / "pm", name="pm", flags=FLAGS, werror=True)
    man = json.loads((tmp_path / "pm" / "pm.json").read_text())
    assert man["projection_manifold"] == {"type": "SE3", "length_scale": 0.01}
    assert man["projection_manifold_name"] == MP.name
    x = query_points(curve, 8, np.random.default_rng(3))
    np.testing.assert_allclose(ev.f_batch(x), ds(x), rtol=0, atol=TOL)
    np.testing.assert_allclose(ev.rollout(x[:2], 0.01, 40), ds.rollout(x[:2], 0.01, 40), rtol=0, atol=TOL)
    # re-targeting keeps the projection metric
    other = random_curve(M, J=3, seed=8)
    ev.set_curve(other)
    y = query_points(other, 8, np.random.default_rng(4))
    np.testing.assert_allclose(ev.f_batch(y), cd.CurveDS(other, projection_manifold=MP)(y), rtol=0, atol=TOL)
    # the in-process fallback reads it from the manifest
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        (tmp_path / "fb").mkdir()
        codegen.generate(ds, tmp_path / "fb", name="fb", compile=False)
        fb = load_evaluator(tmp_path / "fb")
    assert fb._ds.projection_manifold == MP
    np.testing.assert_allclose(fb.f_batch(x), ds(x), rtol=0, atol=TOL)


def test_library_for_another_projection_metric_refuses_to_load(tmp_path):
    curve = random_curve(M, J=2, seed=4)
    # generate only (never load: overwriting a loaded shared library would crash the process)
    codegen.generate(cd.CurveDS(curve, projection_manifold=MP), tmp_path / "a", name="same", flags=FLAGS)
    codegen.generate(cd.CurveDS(curve), tmp_path / "b", name="same", flags=FLAGS)
    (tmp_path / "a" / "libsame.so").write_bytes((tmp_path / "b" / "libsame.so").read_bytes())
    with pytest.raises(EvaluatorMismatch, match="projection manifold is SE3\\(length_scale=0.1\\), its manifest "
                                                "says SE3\\(length_scale=0.01\\)"):
        load_evaluator(tmp_path / "a")
