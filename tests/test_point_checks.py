"""Points are checked where they enter from Python (CurveDS, VariableDampingDS, the evaluators),
before any C runs; the generated library's NAME_check_point / NAME_f_checked check in C.

A point more than the tolerance (1e-6) off its manifold (unit norm on S² and for the quaternion
of SO(3) / SE(3), symmetry and a Cholesky factorisation on SPD(n), shapes and finiteness
everywhere) raises ValueError naming the manifold, the index in the batch and the defect;
``canonicalize=True`` projects nearly valid points instead.
"""
from __future__ import annotations

import ctypes as C
import json
import re
import shutil
import sys

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.execution import codegen
from cdsm_casadi.extensions import damping as dm
from cdsm_casadi.core._layout import CANONICALIZE_TOL, POINT_TOL, spd_code
from cdsm_casadi.evaluators.evaluator import load_evaluator

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_ds import random_curve  # noqa: E402

FLAGS = ("-O0",)     # the checks, not the speed, are under test: the quickest compile


# -- points off each manifold, and what the message must say ---------------------------------------
def _good(M, seed=0, n=None):
    return M.random_point(np.random.default_rng(seed), size=n)


def _scaled_quat(x, factor):
    x = np.array(x, dtype=float)
    x[..., :4] *= factor
    return x


# manifold → [(bad point, what the message calls it, regex of the defect)]
NONFINITE = ("point", "has non-finite entries")
BAD = {
    "S2": (cd.Sphere(), lambda g: [(np.array([0.0, 0.0, 2.0]), "point", r"is not a unit vector \(\| ‖x‖ − 1 \| = 1 >"),
                                   (np.zeros(3), "point", "is not a unit vector"),
                                   (g * (1 + 3e-6), "point", "is not a unit vector"),
                                   (np.array([np.nan, 0.0, 1.0]), *NONFINITE),
                                   (np.array([0.0, np.inf, 1.0]), *NONFINITE)]),
    "SO3": (cd.SO3(), lambda g: [(g * 1.1, "quaternion", r"is not unit \(\| ‖q‖ − 1 \| = 0.1 >"),
                                 (np.zeros(4), "quaternion", "is not unit")]),
    "SE3": (cd.SE3(length_scale=0.1), lambda g: [(_scaled_quat(g, 0.9), "quaternion", "is not unit"),
                                                (np.r_[g[:4], 0.0, np.nan, 1.0], *NONFINITE)]),
    "SPD2": (cd.SPD(2), lambda g: [(g + np.array([[0.0, 1e-3], [0.0, 0.0]]), "point", "is not symmetric"),
                                   (np.diag([1.0, -0.5]), "point",
                                    r"is not positive definite \(smallest eigenvalue -0.5"),
                                   (np.zeros((2, 2)), "point", "is not positive definite")]),
    "R2": (cd.Euclidean(2), lambda g: [(np.array([np.nan, 1.0]), *NONFINITE)]),
}


@pytest.fixture(scope="module", params=list(BAD), ids=list(BAD))
def case(request):
    M, bad = BAD[request.param]
    ds = cd.CurveDS(random_curve(M, scale=0.3 if isinstance(M, cd.SPD) else 0.4, seed=5))
    g = _good(M, seed=1)
    return M, ds, g, bad(g)


class _NoC:
    """Stands in for the compiled functions: any call means C was reached."""

    def __call__(self, *a, **k):
        raise AssertionError("C was called for a point that should have been refused")

    rollout = __call__


def _entry_points(ds):
    return {"ds(x)": ds, "evaluate": ds.evaluate, "phase": ds.phase, "project": ds.project,
            "lyapunov": ds.lyapunov, "rollout": lambda x: ds.rollout(x, 0.01, 3)}


def test_curve_ds_refuses_points_off_the_manifold_before_any_c(case, monkeypatch):
    M, ds, good, bad = case
    name = re.escape(M.name)
    for k in ("_single", "_batch", "_block", "_driver"):
        monkeypatch.setattr(ds, k, _NoC())
    for x, thing, defect in bad:
        for what, call in _entry_points(ds).items():
            with pytest.raises(ValueError, match=f"^CurveDS: {name}: {thing} {defect}"):
                call(x)
            # in a batch: the index of the bad point
            with pytest.raises(ValueError, match=f"^CurveDS: {name}: {thing} 2 of the batch {defect}"):
                call(np.stack([good, good, x, good]))


def test_curve_ds_accepts_points_within_the_tolerance(case):
    M, ds, good, _ = case
    if isinstance(M, (cd.Sphere, cd.SO3, cd.SE3)):
        near = _scaled_quat(good, 1 + 0.5 * POINT_TOL) if not isinstance(M, cd.Sphere) else good * (1 + 0.5 * POINT_TOL)
    elif isinstance(M, cd.SPD):
        near = good + np.array([[0.0, 0.3 * POINT_TOL], [0.0, 0.0]])
    else:
        near = good + 1e3
    assert np.all(np.isfinite(ds(near)))
    assert np.all(np.isfinite(ds(np.stack([good, near]))))
    assert ds.rollout(near, 0.01, 2).shape[0] == 3


def test_wrong_shapes_name_the_manifold(case):
    M, ds, good, _ = case
    for x in (np.zeros(np.prod(M.point_shape) + 1), np.zeros((2, 2, 2, 2)), good.ravel()[:-1]):
        with pytest.raises(ValueError, match=f"CurveDS: x must have shape .* for {re.escape(M.name)}"):
            ds(x)


def test_the_issue_examples():
    ds = cd.CurveDS(random_curve(cd.Sphere(), seed=1))
    with pytest.raises(ValueError, match=r"Sphere\(2\): point is not a unit vector \(\| ‖x‖ − 1 \| = 1 > 1e-06\)"):
        ds(np.array([0, 0, 2.0]))
    with pytest.raises(ValueError, match=r"Sphere\(2\): point is not a unit vector \(\| ‖x‖ − 1 \| = 1 > 1e-06\)"):
        ds(np.zeros(3))


def test_canonicalize_projects_nearly_valid_points(case):
    M, ds, good, _ = case
    if isinstance(M, cd.Euclidean):
        pytest.skip("ℝⁿ has nothing to project")
    dsc = cd.CurveDS(ds.curve, canonicalize=True)
    assert dsc.canonicalize and not ds.canonicalize
    if isinstance(M, cd.SPD):
        off = np.array([[0.0, 1e-4], [0.0, 0.0]])
        near, proj = good + off, 0.5 * ((good + off) + (good + off).T)
        far = good + 100 * CANONICALIZE_TOL * np.array([[0.0, 1.0], [0.0, 0.0]]) * max(1.0, np.linalg.norm(good))
    else:
        near = _scaled_quat(good, 1 + 1e-4) if not isinstance(M, cd.Sphere) else good * (1 + 1e-4)
        k = 3 if isinstance(M, cd.Sphere) else 4
        proj = np.array(near)
        # as project_points (valid points stay as they are), with its arithmetic: numpy's own sum
        # of squares along the axis. np.linalg.norm of a 1-D vector is BLAS ddot, whose last bit
        # depends on the kernel (OPENBLAS_CORETYPE=Prescott: 1 ulp off, and this compares bits)
        proj[:k] /= np.sqrt(np.add.reduce(near[None, :k] * near[None, :k], axis=-1))[0]
        far = _scaled_quat(good, 1.5) if not isinstance(M, cd.Sphere) else good * 1.5
    np.testing.assert_array_equal(dsc(near), ds(proj))
    np.testing.assert_array_equal(dsc(np.stack([good, near])), ds(np.stack([good, proj])))
    np.testing.assert_array_equal(dsc.rollout(near, 0.01, 3), ds.rollout(proj, 0.01, 3))
    with pytest.raises(ValueError):
        ds(near)
    with pytest.raises(ValueError, match="too far off the manifold to canonicalize"):
        dsc(far)


def test_point_tol_is_a_setting():
    M = cd.Sphere()
    x = np.array([0.0, 0.0, 1.0 + 1e-4])
    with pytest.raises(ValueError):
        cd.CurveDS(random_curve(M, seed=1))(x)
    assert np.all(np.isfinite(cd.CurveDS(random_curve(M, seed=1), point_tol=1e-3)(x)))
    with pytest.raises(ValueError, match="point_tol"):
        cd.CurveDS(random_curve(M, seed=1), point_tol=0.0)


def test_manifold_check_point_names_the_index():
    M = cd.Sphere()
    X = _good(M, n=4)
    X[2] *= 1.01
    with pytest.raises(ValueError, match=r"^Sphere\(2\): point \(2,\) is not a unit vector"):
        M.check_point(X)
    with pytest.raises(ValueError, match=r"^Sphere\(2\): point is not a unit vector"):
        M.check_point(X[2])
    Q = _good(cd.SO3(), n=(2, 3))
    Q[1, 2] *= 0.9
    with pytest.raises(ValueError, match=r"^SO3: quaternion \(1, 2\) is not unit"):
        cd.SO3().check_point(Q)
    assert cd.Sphere().point_constraint == {"kind": "unit", "start": 0, "stop": 3, "what": "vector"}
    assert cd.SE3().point_constraint["stop"] == 4 and cd.SPD(3).point_constraint == {"kind": "spd", "n": 3}
    assert cd.Euclidean(2).point_constraint == {"kind": "none"}


def test_variable_damping_ds_checks_its_points():
    ds = cd.CurveDS(random_curve(cd.Sphere(), J=6, seed=1))
    vds = dm.VariableDampingDS(ds, dm.LinearDiagonalDamping(3, 0.5, 2.0), threshold=0.05)
    g = _good(cd.Sphere(), n=3)
    for call in (vds, vds.evaluate, vds.damping, vds.phase, lambda x: vds.rollout(x, 0.01, 2)):
        with pytest.raises(ValueError, match=r"^VariableDampingDS: Sphere\(2\): point is not a unit vector"):
            call(np.array([0.0, 0.0, 2.0]))
        with pytest.raises(ValueError, match=r"^VariableDampingDS: Sphere\(2\): point 1 of the batch is not"):
            call(np.stack([g[0], 1.5 * g[1], g[2]]))
    assert np.all(np.isfinite(vds(g)))


# -- generated evaluators ----------------------------------------------------------------------------
GEN = {"S2": lambda: random_curve(cd.Sphere(), seed=1),
       "SE3": lambda: random_curve(cd.SE3(length_scale=0.1), seed=3),
       "SPD2": lambda: random_curve(cd.SPD(2), scale=0.3, seed=5)}


@pytest.fixture(scope="module", params=list(GEN), ids=list(GEN))
def built(request, tmp_path_factory):
    curve = GEN[request.param]()
    ds = cd.CurveDS(curve)
    out = tmp_path_factory.mktemp(f"pc_{request.param}")
    name = f"pc_{request.param.lower()}"
    ev = ds.generate(out, name=name, flags=FLAGS, werror=True)
    return ds, ev, out, name


def _probe_points(M, rng):
    """Points on and off M around the tolerance, with the code C must give each."""
    codes = codegen.POINT_CODES
    pts = []
    for g in M.random_point(rng, size=4):
        pts.append((g, codes["OK"]))
        nan = np.array(g, dtype=float)
        nan.flat[-1] = np.nan
        pts.append((nan, codes["POINT_NONFINITE"]))
        if isinstance(M, (cd.Sphere, cd.SE3)):
            k = 3 if isinstance(M, cd.Sphere) else 4
            for eps, code in ((0.5e-6, "OK"), (-0.5e-6, "OK"), (2e-6, "POINT_NOT_UNIT"),
                              (-2e-6, "POINT_NOT_UNIT"), (0.3, "POINT_NOT_UNIT")):
                x = np.array(g)
                x[:k] *= 1 + eps
                pts.append((x, codes[code]))
            if isinstance(M, cd.SE3):
                pts.append((np.r_[g[:4], 1e3, -1e3, 5.0], codes["OK"]))      # the translation is free
        if isinstance(M, cd.SPD):
            for eps, code in ((0.3e-6, "OK"), (3e-6, "POINT_NOT_SYMMETRIC")):
                x = np.array(g)
                x[0, 1] += eps * max(1.0, np.linalg.norm(g))
                pts.append((x, codes[code]))
            lam, V = np.linalg.eigh(g)
            # (not exactly singular: there the rounding of each Cholesky decides)
            for l0, code in ((1e-9, "OK"), (-1e-9, "POINT_NOT_POSITIVE_DEFINITE"),
                             (-1e-3, "POINT_NOT_POSITIVE_DEFINITE")):
                pts.append(((V * np.array([l0, lam[1]])) @ V.T, codes[code]))
    return pts


def _c_layout(x):
    return np.ascontiguousarray(np.asarray(x, dtype=float).T.ravel() if x.ndim == 2 else x)


def test_c_check_point_and_f_checked(built):
    ds, ev, out, name = built
    M = ds.manifold
    lib = C.CDLL(str(out / f"lib{name}.so"))
    dp = C.POINTER(C.c_double)
    check = lib[f"{name}_check_point"]
    check.restype, check.argtypes = C.c_int, [dp]
    fchk = lib[f"{name}_f_checked"]
    fchk.restype = C.c_int
    fchk.argtypes = [dp, dp, dp, dp, dp, C.c_void_p]
    wsp, _keep = ev._new_workspace()
    P = np.ascontiguousarray(ev.params)
    ntg = int(np.prod(M.tangent_shape))
    header = (out / f"{name}.h").read_text()
    for key, code in codegen.POINT_CODES.items():
        assert re.search(rf"#define {name.upper()}_{key} {code}\b", header), key
    assert "NOT checked" in header and f"{name}_f_checked" in header
    seen = set()
    for x, want in _probe_points(M, np.random.default_rng(0)):
        xc = _c_layout(x)
        assert check(xc.ctypes.data_as(dp)) == want, (x, want)
        f = np.full(ntg, -7.0)
        s = np.full(1, -7.0)
        rc = fchk(xc.ctypes.data_as(dp), P.ctypes.data_as(dp), f.ctypes.data_as(dp), s.ctypes.data_as(dp),
                  None, C.cast(wsp, C.c_void_p))
        assert rc == want
        if want == 0:
            np.testing.assert_array_equal(f, _c_layout(ev.f(x)))     # the same velocity as NAME_f
            assert s[0] == ev.evaluate(x)["s"]
            ev.f(x)
        else:
            assert np.all(f == -7.0) and s[0] == -7.0               # nothing written
            with pytest.raises(ValueError):                           # Python refuses the same points
                ev.f(x)
        seen.add(want)
    assert len(seen) >= 3
    if isinstance(M, cd.SPD):
        # matrices on the boundaries (singular to rounding, asymmetry at the tolerance): the C and
        # the Python checks decide them alike (the same arithmetic)
        rng = np.random.default_rng(1)
        codes = []
        for _ in range(300):
            g = M.random_point(rng)
            lam, V = np.linalg.eigh(g)
            P = (V * np.array([rng.choice([0.0, 1e-17, -1e-17]), lam[1]])) @ V.T
            if rng.uniform() < 0.5:
                P[0, 1] += rng.choice([1.0, -1.0]) * POINT_TOL * max(1.0, np.linalg.norm(P)) * (1 + rng.normal() * 1e-9)
            code = spd_code(P.tolist(), POINT_TOL)[0]
            assert check(_c_layout(P).ctypes.data_as(dp)) == code, P
            codes.append(code)
        assert len(set(codes)) == 3, set(codes)


def test_evaluator_refuses_points_before_c(built, monkeypatch):
    ds, ev, out, name = built
    M = ds.manifold
    g = _good(M, seed=2, n=3)
    bad = np.array(g[1])
    if isinstance(M, cd.SPD):
        bad[0, 1] += 1e-3
    else:
        bad[:3 if isinstance(M, cd.Sphere) else 4] *= 1.5
    name_re = re.escape(M.name)
    raw = ev._f_raw
    monkeypatch.setattr(ev, "_f_raw", _NoC())
    monkeypatch.setattr(ev, "_f", _NoC())
    monkeypatch.setattr(ev, "_fb", _NoC())
    monkeypatch.setattr(ev, "_roll", _NoC())
    monkeypatch.setattr(ev, "_roll_opts", _NoC())
    for call in (ev.f, ev.evaluate, ev.phase, ev.project, lambda x: ev.rollout(x, 0.01, 2)):
        with pytest.raises(ValueError, match=f"^evaluator: {name_re}: (point|quaternion) is not"):
            call(bad)
    for call in (ev.f_batch, lambda X: ev.rollout(X, 0.01, 2)):
        with pytest.raises(ValueError, match=f"^evaluator: {name_re}: (point|quaternion) 1 of the batch is not"):
            call(np.stack([g[0], bad, g[2]]))
    monkeypatch.setattr(ev, "_f_raw", raw)
    if isinstance(M, cd.Sphere):     # the issue's example
        with pytest.raises(ValueError, match=r"Sphere\(2\): point is not a unit vector"):
            ev.f([0, 0, 3.0])


def test_evaluator_canonicalize_and_the_fallback(built, tmp_path):
    ds, ev, out, name = built
    M = ds.manifold
    if not isinstance(M, cd.Sphere):
        pytest.skip("one manifold is enough here")
    x = _good(M, seed=3)
    evc = load_evaluator(out, canonicalize=True)
    np.testing.assert_array_equal(evc.f(x * (1 + 1e-4)), ev.f(x * (1 + 1e-4) / np.linalg.norm(x * (1 + 1e-4))))
    with pytest.raises(ValueError, match="too far off"):
        evc.f(2 * x)
    # the CasADi fallback (no library) checks as the DS does
    codegen.generate(ds, tmp_path / "vm", name="pc_vm", compile=False)
    with pytest.warns(UserWarning, match="falling back"):
        fb = load_evaluator(tmp_path / "vm")
    with pytest.raises(ValueError, match=r"Sphere\(2\): point is not a unit vector"):
        fb.f(np.array([0.0, 0.0, 3.0]))
    with pytest.raises(ValueError, match=r"point 1 of the batch"):
        fb.f_batch(np.stack([x, 2 * x]))


def test_manifest_carries_the_check_and_old_manifests_still_load(built, tmp_path):
    ds, ev, out, name = built
    M = ds.manifold
    m = json.loads((out / f"{name}.json").read_text())
    assert m["version"] == codegen.VERSION == 4
    assert m["point_check"] == {"constraint": M.point_constraint, "tol": POINT_TOL}
    # a version-2 manifest (no point_check): the check comes from the manifold's type
    old = tmp_path / "v2"
    old.mkdir()
    shutil.copy(out / f"lib{name}.so", old / f"lib{name}.so")
    del m["point_check"], m["params_crc32"]
    m["version"] = 2
    (old / f"{name}.json").write_text(json.dumps(m))
    ev2 = load_evaluator(old)
    assert ev2._check.constraint == M.point_constraint
    g = _good(M, seed=4)
    np.testing.assert_array_equal(ev2.f(g), ev.f(g))
    bad = np.array(g)
    bad.flat[1] += 0.5
    with pytest.raises(ValueError, match=re.escape(M.name)):
        ev2.f(bad)
