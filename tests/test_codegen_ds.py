"""Generated C evaluators: agreement with the symbolic DS, re-targeting, mismatch errors, the
casadi-free ctypes path, casadi.external and the no-compiler fallback."""
from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.execution import codegen
from cdsm_casadi.evaluators.evaluator import EvaluatorMismatch, load_casadi_functions, load_evaluator

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from conftest import TOL as TOLS  # noqa: E402
from test_ds import random_curve  # noqa: E402
from test_rollout import TOL_WARM  # noqa: E402,F401  (warm vs full projection: its reason there)

#: generated C vs CasADi's VM of the same SX/MX graph: the same operations in the same order
#: (CasADi writes one C statement per node; gcc without -ffast-math keeps IEEE semantics, and its
#: default -ffp-contract=fast has nothing to contract on baseline x86-64: no FMA without -march /
#: -mfma, checked with gcc 12 -Q --help=target), and the same libm, so the projection's choice
#: among iterates that tie to rounding is made alike and f, s, π agree bit for bit (measured:
#: 0 under all three OPENBLAS_CORETYPE settings; BLAS is not involved). 1e-12 (TOL['codegen'])
#: leaves room for a libm or a compiler that rounds a transcendental differently.
TOL = TOLS["codegen"]
#: full-projection rollouts, generated C (one ``cold`` call per step) vs the VM's block-step
#: Function: the same per-step operations in another graph, bit for bit here; 1e-10 allows a
#: last-bit difference per step carried through 50 steps of a flow whose step map has
#: |∂x_{k+1}/∂x_k| ≤ 1 + dt·L (L ≈ k_nc + k_tc·|∂f/∂s| ≲ 10): ≤ 50·(1.1)^50 ε·|x| ≈ 1e-12,
#: with 100× to spare for a libm difference
TOL_ROLLOUT_VM = 1e-10
FLAGS = ("-O1",)      # compile time matters more than speed here; -Wall -Werror is on


def _cases():
    return {
        "S2": lambda: random_curve(cd.Sphere(), seed=1),
        "SO3": lambda: random_curve(cd.SO3(), seed=2),
        "SE3": lambda: random_curve(cd.SE3(length_scale=0.1), seed=3),
        "R2": lambda: random_curve(cd.Euclidean(2), seed=4),
        "SPD2": lambda: random_curve(cd.SPD(2), scale=0.3, seed=5),
    }


CASES = _cases()


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def built(request, tmp_path_factory):
    curve = CASES[request.param]()
    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0)
    out = tmp_path_factory.mktemp(f"gen_{request.param}")
    ev = ds.generate(out, name=f"ds_{request.param.lower()}", flags=FLAGS, werror=True)
    return request.param, curve, ds, ev, out


def query_points(curve, rng, n=12):
    """Near the start, the end, generic, and (spheres) the antipodes of curve points."""
    M = curve.manifold
    base = curve(np.r_[0.0, 1e-3, 0.5, 1.0 - 1e-3, 1.0, rng.uniform(0, 1, n)])
    v = np.stack([M.to_tangent(b, M.random_tangent(b, rng, 0.2)) for b in base])
    pts = [M.exp(base, v), base]
    if isinstance(M, cd.Sphere):
        pts.append(-curve(np.array([0.0, 0.5, 1.0])))
    return np.concatenate(pts)


def test_generated_matches_symbolic(built):
    name, curve, ds, ev, _ = built
    assert type(ev).__name__ == "Evaluator"
    x = query_points(curve, np.random.default_rng(0))
    ds_vm = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0, compile=False)
    ref = ds_vm(x)
    np.testing.assert_allclose(ev.f_batch(x), ref, rtol=0, atol=TOL)
    for xi, ri in zip(x, ref):
        np.testing.assert_allclose(ev.f(xi), ri, rtol=0, atol=TOL)
    e = ds_vm.evaluate(x)
    for k in range(x.shape[0]):
        ek = ev.evaluate(x[k])
        assert abs(ek["s"] - e["s"][k]) <= TOL
        np.testing.assert_allclose(ek["pi"], e["pi"][k], rtol=0, atol=TOL)
    X0 = x[:3]
    # the full projection at every step: the same steps as the VM
    np.testing.assert_allclose(ev.rollout(X0, 0.01, 50, warm_start=False), ds_vm.rollout(X0, 0.01, 50),
                               rtol=0, atol=TOL_ROLLOUT_VM)
    # warm-started: the same C loop and generated functions as CurveDS.rollout's (other -O flags
    # only): bit for bit (TOL, measured 0); vs the VM's full projection within TOL_WARM
    # (test_rollout.py: a measured level, the warm Newton stopping at a step ≤ NEWTON_TOL)
    Xw, stats = ev.rollout(X0, 0.01, 50, return_stats=True)
    np.testing.assert_allclose(Xw, ds.rollout(X0, 0.01, 50), rtol=0, atol=TOL)
    np.testing.assert_allclose(Xw, ds_vm.rollout(X0, 0.01, 50), rtol=0, atol=TOL_WARM)
    assert stats["warm"] > stats["cold"], stats


def test_params_from_generated_prepare(built):
    name, curve, ds, ev, _ = built
    np.testing.assert_allclose(ev.params, ds.parameters(), rtol=0, atol=TOL)
    other = CASES[name]().__class__.from_vector(curve.manifold, curve.n_segments,
                                                curve.to_vector() * 1.0)
    ev.set_curve(other)
    np.testing.assert_allclose(ev.params, ds.parameters(), rtol=0, atol=TOL)


def test_refit_curve_needs_no_recompile(built):
    name, curve, ds, ev, out = built
    M = curve.manifold
    other = random_curve(M, seed=99) if not isinstance(M, cd.SPD) else random_curve(M, scale=0.3, seed=99)
    ev2 = load_evaluator(out, curve=other)
    x = query_points(other, np.random.default_rng(1))
    np.testing.assert_allclose(ev2.f_batch(x), cd.CurveDS(other)(x), rtol=0, atol=TOL)
    ev2.set_curve(other, k_nc=5.0)
    np.testing.assert_allclose(ev2.f_batch(x), cd.CurveDS(other, k_nc=5.0)(x), rtol=0, atol=TOL)


def test_mismatched_curve_is_refused(built):
    name, curve, ds, ev, out = built
    wrong_J = random_curve(curve.manifold, J=4, seed=3) if not isinstance(curve.manifold, cd.SPD) \
        else random_curve(curve.manifold, J=4, scale=0.3, seed=3)
    with pytest.raises(EvaluatorMismatch, match="segments"):
        ev.set_curve(wrong_J)
    other_m = random_curve(cd.Euclidean(3), seed=1) if not isinstance(curve.manifold, cd.Euclidean) \
        else random_curve(cd.Sphere(), seed=1)
    with pytest.raises(EvaluatorMismatch, match="built for"):
        load_evaluator(out, curve=other_m)
    with pytest.raises(EvaluatorMismatch, match="entries"):
        ev.set_curve(np.zeros(5))


def test_casadi_external_loads_the_same_library(built):
    name, curve, ds, ev, out = built
    funcs = load_casadi_functions(out)
    x = query_points(curve, np.random.default_rng(2))[:4]
    M = curve.manifold
    for xi in x:
        f = np.array(funcs["eval"](xi.T.ravel() if xi.ndim == 2 else xi, ev.params)[0]).ravel()
        ref = ev.f(xi)
        np.testing.assert_allclose(f, ref.T.ravel() if ref.ndim == 2 else ref, rtol=0, atol=TOL)


def test_ctypes_path_runs_without_casadi(built, tmp_path):
    name, curve, ds, ev, out = built
    x = query_points(curve, np.random.default_rng(3))[:5]
    np.save(tmp_path / "x.npy", x)
    np.save(tmp_path / "ref.npy", ev.f_batch(x))
    script = f"""
import sys, numpy as np
sys.modules["casadi"] = None            # any "import casadi" now raises ImportError
import cdsm_casadi
ev = cdsm_casadi.load_evaluator({str(out)!r})
x = np.load({str(tmp_path / 'x.npy')!r})
got = np.stack([ev.f(xi) for xi in x])
assert "casadi" not in [m for m in sys.modules if sys.modules[m] is not None]
np.testing.assert_allclose(got, np.load({str(tmp_path / 'ref.npy')!r}), rtol=0, atol=0)
np.testing.assert_allclose(ev.f_batch(x), got, rtol=0, atol=0)
print("ok", ev.rollout(x[0], 0.01, 3).shape)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ok")


def test_library_for_another_manifold_refuses_to_load(tmp_path):
    # generate only (never load: overwriting a loaded shared library would crash the process)
    codegen.generate(cd.CurveDS(random_curve(cd.Sphere(), seed=1)), tmp_path / "a", name="same", flags=FLAGS)
    codegen.generate(cd.CurveDS(random_curve(cd.SO3(), seed=1)), tmp_path / "b", name="same", flags=FLAGS)
    # put the SO3 library beside the sphere manifest
    (tmp_path / "a" / "libsame.so").write_bytes((tmp_path / "b" / "libsame.so").read_bytes())
    with pytest.raises(EvaluatorMismatch, match="manifold is SO3, its manifest says Sphere"):
        load_evaluator(tmp_path / "a")


def test_missing_compiler_falls_back_with_a_warning(tmp_path, monkeypatch):
    curve = random_curve(cd.Sphere(), seed=1)
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    with pytest.warns(UserWarning, match="no C compiler"):
        codegen.generate(cd.CurveDS(curve), tmp_path, name="nocc")
    assert not (tmp_path / "libnocc.so").exists()
    with pytest.warns(UserWarning, match="falling back"):
        ev = load_evaluator(tmp_path)
    x = query_points(curve, np.random.default_rng(4))
    np.testing.assert_allclose(ev.f_batch(x), cd.CurveDS(curve)(x), rtol=0, atol=TOL)


def test_fallback_set_curve_keeps_extension_and_phase(tmp_path):
    M = cd.Sphere()
    curve = cd.fit_curve(M, cd.datasets.lasa_s2("Angle"), 6, end="mean", trim_rest=0.01)
    ph = cd.fit_phase(curve, v_max=3.0, n_segments=4)
    ds = cd.CurveDS(curve, phase=ph, extension=0.05)
    codegen.generate(ds, tmp_path, name="fb", compile=False)
    with pytest.warns(UserWarning, match="falling back"):
        ev = load_evaluator(tmp_path)
    refit = cd.fit_curve(M, cd.datasets.lasa_s2("Sine"), 6, end="mean", trim_rest=0.01)
    ev.set_curve(refit)
    x = query_points(refit, np.random.default_rng(5))
    ref = cd.CurveDS(refit, phase=ph, extension=0.05)
    np.testing.assert_allclose(ev.f_batch(x), ref(x), rtol=0, atol=TOL)


def test_bad_queries_raise(built):
    name, curve, ds, ev, out = built
    bad = np.full(curve.manifold.point_shape, np.nan)
    with pytest.raises(ValueError, match="non-finite"):
        ev.f(bad)
    with pytest.raises(ValueError, match="shape"):
        ev.f(np.zeros(11))
    with pytest.raises(ValueError, match="dt"):
        ev.rollout(curve(0.5), 0.0, 3)


def test_cli_codegen(tmp_path):
    curve = random_curve(cd.Sphere(), seed=1)
    path = curve.save(tmp_path / "curve.json")
    from cdsm_casadi.frontends.cli import main
    assert main(["codegen", str(path), "--out", str(tmp_path / "gen"), "--manifold", "Sphere",
                 "--flags=-O1"]) == 0
    man = json.loads((tmp_path / "gen" / "cdsm_ds.json").read_text())
    assert man["manifold_name"] == "Sphere(2)" and (tmp_path / "gen" / "libcdsm_ds.so").exists()
    with pytest.raises(SystemExit, match="not SE3"):
        main(["codegen", str(path), "--out", str(tmp_path / "gen2"), "--manifold", "SE3"])
    warnings.simplefilter("default")


@pytest.mark.slow
def test_spd6_generated_evaluator_end_to_end(tmp_path):
    """SPD(6): the DS graphs are MX with the matrix kernels as call nodes (the inlined SX graph,
    ≈ 500k nodes, does not compile in practical time); generated C, the in-process compiled DS
    and CasADi's VM of the same graph agree. Measured on a 2-core machine: ≈ 20 s per gcc -O1
    build (two here: the generated library and CurveDS's own)."""
    curve = random_curve(cd.SPD(6), scale=0.3, seed=6)
    ds_vm = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0, compile=False)
    assert ds_vm.function().is_a("MXFunction")
    ev = ds_vm.generate(tmp_path / "gen", name="ds_spd6", flags=FLAGS, werror=True)
    assert type(ev).__name__ == "Evaluator"
    x = query_points(curve, np.random.default_rng(0), n=6)
    ref = ds_vm(x)
    np.testing.assert_allclose(ev.f_batch(x), ref, rtol=0, atol=TOL)
    e = ds_vm.evaluate(x)
    for k in range(x.shape[0]):
        np.testing.assert_allclose(ev.f(x[k]), ref[k], rtol=0, atol=TOL)
        ek = ev.evaluate(x[k])
        assert abs(ek["s"] - e["s"][k]) <= TOL
        np.testing.assert_allclose(ek["pi"], e["pi"][k], rtol=0, atol=TOL)
    # an independent reference for the field: the numpy (LAPACK) maps at the graph's own phase
    # and projection (so no projection error enters): two implementations of the SPD(6) matrix
    # functions, each accurate to ≈ n·ε·κ(x)·|f|; TOL['oracle'] = 1e-10 as for every numpy-vs-
    # formula check (measured 3.3e-13, the same under all three OPENBLAS_CORETYPE settings)
    M = curve.manifold
    for k in range(x.shape[0]):
        if not 0.0 < e["sigma"][k] < 1.0:       # on the curve itself (not its extension)
            continue
        v = curve.velocity(e["sigma"][k])
        want = (1.0 - e["s"][k] ** 8) * M.transport(e["pi"][k], x[k], v) + 3.0 * M.log(x[k], e["pi"][k])
        np.testing.assert_allclose(ref[k], want, rtol=0, atol=TOLS["oracle"])
    X0 = x[:2]
    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0)        # compiled in-process (MX graphs)
    np.testing.assert_allclose(ds(x), ref, rtol=0, atol=TOL)
    np.testing.assert_allclose(ev.rollout(X0, 0.01, 20, warm_start=False), ds_vm.rollout(X0, 0.01, 20),
                               rtol=0, atol=TOL_ROLLOUT_VM)
    Xw, stats = ev.rollout(X0, 0.01, 20, return_stats=True)
    np.testing.assert_allclose(Xw, ds.rollout(X0, 0.01, 20), rtol=0, atol=TOL)
    np.testing.assert_allclose(Xw, ds_vm.rollout(X0, 0.01, 20), rtol=0, atol=TOL_WARM)
    assert stats["warm"] > stats["cold"], stats
    other = random_curve(M, scale=0.3, seed=60)
    ev.set_curve(other, k_nc=5.0)
    ds_other = cd.CurveDS(other, k_nc=5.0, compile=False)
    np.testing.assert_allclose(ev.params, ds_other.parameters(), rtol=0, atol=TOL)
    np.testing.assert_allclose(ev.f_batch(x), ds_other(x), rtol=0, atol=TOL)
