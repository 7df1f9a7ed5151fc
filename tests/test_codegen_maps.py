"""Generated C of every map of every manifold: compiles with ``-O2 -Wall -Werror``, loads through
``casadi.external`` and matches the symbolic SX evaluation.

All maps of one manifold (exp, log, dist, sq_dist, transport, plus the Jacobian of sq_dist that
fitting objectives use) go into one C file: one gcc call per manifold. Build products live under
pytest's temporary directory, never the working directory.
"""
from __future__ import annotations

import re

import casadi as ca
import numpy as np
import pytest

from cdsm_casadi import Sphere
from cdsm_casadi.core.codegen_util import (CompilationError, CompilerNotFoundError, batch_from_casadi,
                                      batch_to_casadi, compile_c, compile_function, generate_c,
                                      load_external)

from conftest import CODEGEN_MAPS, TOL, SXMaps, assert_close, manifolds, sample, to_dm

WERROR_FLAGS = ("-O2",)  # compile_function(werror=True) adds -Wall -Werror


def _c_prefix(m) -> str:
    return re.sub(r"\W+", "_", m.name).strip("_")


class Compiled:
    def __init__(self, m, build_dir):
        self.m = m
        self.sx = SXMaps(m, prefix=_c_prefix(m))
        funs = [self.sx.function(n) for n in CODEGEN_MAPS]
        jac = self.sx.jacobian("sq_dist", 1)
        self.jac = ca.Function(f"{_c_prefix(m)}_jac_sq_dist", self.sx.symbols("sq_dist"),
                               jac.call(self.sx.symbols("sq_dist")))
        self.so = compile_function(funs + [self.jac], build_dir, name=f"{_c_prefix(m)}_maps",
                                   flags=WERROR_FLAGS, werror=True)
        self.ext = {n: load_external(f.name(), self.so) for n, f in zip(CODEGEN_MAPS, funs)}
        self.ext["jac_sq_dist"] = load_external(self.jac.name(), self.so)


@pytest.fixture(scope="module", params=manifolds(), ids=lambda m: m.name)
def compiled(request, tmp_path_factory):
    m = request.param
    return Compiled(m, tmp_path_factory.mktemp(_c_prefix(m)))


def test_build_products_in_tmp_dir(compiled, tmp_path_factory):
    assert compiled.so.is_file()
    assert compiled.so.with_suffix(".c").is_file()
    assert str(tmp_path_factory.getbasetemp()) in str(compiled.so.resolve())


@pytest.mark.parametrize("kind", ["generic", "small", "equal", "cut"])
@pytest.mark.parametrize("name", CODEGEN_MAPS + ("jac_sq_dist",))
def test_generated_c_matches_symbolic(compiled, name, kind):
    m = compiled.m
    s = sample(m, kind)
    sym = compiled.jac if name == "jac_sq_dist" else compiled.sx.function(name)
    ext = compiled.ext[name]
    assert ext.n_in() == sym.n_in() and ext.n_out() == sym.n_out()
    base = "sq_dist" if name == "jac_sq_dist" else name
    shapes = compiled.sx.shapes(base)
    for i in range(len(s.x)):
        args = {"exp": (s.x[i], s.v[i]), "log": (s.x[i], s.y[i]), "dist": (s.x[i], s.y[i]),
                "sq_dist": (s.x[i], s.y[i]), "transport": (s.x[i], s.y[i], s.w[i])}[base]
        dm = [to_dm(a, sh) for a, sh in zip(args, shapes)]
        want = np.array(sym(*dm))
        got = np.array(ext(*dm))
        assert_close(got, want, TOL["codegen"], f"{m.name} {name} generated C ({kind}, point {i})")


@pytest.mark.parametrize("name", CODEGEN_MAPS)
def test_generated_c_batched_map(compiled, name):
    """The loaded external maps over a batch like the symbolic Function (map layout helpers)."""
    m = compiled.m
    s = sample(m, "generic")
    b = len(s.x)
    args = {"exp": (s.x, s.v), "log": (s.x, s.y), "dist": (s.x, s.y), "sq_dist": (s.x, s.y),
            "transport": (s.x, s.y, s.w)}[name]
    shapes = compiled.sx.shapes(name)
    ins = [batch_to_casadi(a, sh) for a, sh in zip(args, shapes)]
    oshape = np.asarray(getattr(m, name)(*[a[0] for a in args])).shape
    got = batch_from_casadi(compiled.ext[name].map(b)(*ins), oshape, b)
    want = np.asarray(getattr(m, name)(*args))
    assert_close(got, want, TOL["backend"], f"{m.name} {name} mapped generated C vs numpy")


# -- codegen_util itself --------------------------------------------------------------------------
def _square():
    x = ca.SX.sym("x", 2)
    return ca.Function("square", [x], [x * x])


def test_compile_single_function_and_load(tmp_path):
    f = _square()
    so = compile_function(f, tmp_path / "sub", werror=True)
    assert so == tmp_path / "sub" / "square.so"
    g = load_external("square", so)
    # squares of small integers are exact in floating point: bit for bit (rtol=0, atol=0)
    np.testing.assert_allclose(np.array(g(ca.DM([3.0, -2.0]))).ravel(), [9.0, 4.0], rtol=0, atol=0)


def test_compile_error_carries_gcc_stderr(tmp_path):
    c = tmp_path / "broken.c"
    c.write_text("int f(void) { return undefined_symbol_xyz; }\n")
    with pytest.raises(CompilationError, match="undefined_symbol_xyz") as info:
        compile_c(c)
    assert "gcc" in str(info.value) and isinstance(info.value, RuntimeError)


def test_werror_turns_warnings_into_errors(tmp_path):
    c = tmp_path / "warn.c"
    c.write_text("int f(void) { int unused_var_abc; return 0; }\n")
    compile_c(c)  # a warning only
    with pytest.raises(CompilationError, match="unused_var_abc"):
        compile_c(c, werror=True)


def test_missing_compiler_is_a_clear_error(tmp_path):
    c = generate_c(_square(), tmp_path)
    with pytest.raises(CompilerNotFoundError, match="not found on PATH"):
        compile_c(c, compiler="no-such-cc-4f1e")


def test_bad_function_names_rejected(tmp_path):
    x = ca.SX.sym("x")
    with pytest.raises(ValueError, match="libm"):
        compile_function(ca.Function("exp", [x], [x]), tmp_path)
    with pytest.raises(ValueError, match="unique"):
        compile_function([_square(), _square()], tmp_path, name="two")
    with pytest.raises(ValueError, match="name"):
        compile_function([_square(), ca.Function("cube", [x], [x ** 3])], tmp_path)
    with pytest.raises(FileNotFoundError):
        load_external("square", tmp_path / "missing.so")


def test_batch_layout_roundtrip():
    rng = np.random.default_rng(0)
    for shape in [(), (3,), (2, 3)]:
        a = rng.normal(size=(5,) + shape)
        np.testing.assert_array_equal(batch_from_casadi(batch_to_casadi(a, shape), shape, 5), a)
    # columns of the map layout are the points
    s = Sphere().random_point(rng, 4)
    np.testing.assert_array_equal(batch_to_casadi(s, (3,))[:, 2], s[2])


def test_bench_maps_smoke(tmp_path):
    """``cdsm bench maps`` end to end on two small manifolds, writing JSON under tmp_path."""
    import json

    from cdsm_casadi.frontends.cli import main
    out = tmp_path / "res" / "bench_maps.json"
    rc = main(["bench", "maps", "--batch", "20", "--repeat", "1", "--vm-calls", "2",
               "--only", r"^(Euclidean|Sphere)", "--build-dir", str(tmp_path / "build"),
               "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert set(res["manifolds"]) == {"Euclidean(3)", "Sphere(2)"}
    for r in res["manifolds"].values():
        assert set(r["maps"]) == {"exp", "log", "dist", "transport"}
        for d in r["maps"].values():
            assert d["sx_nodes"] > 0 and d["c_s_per_point"] > 0
            # generated C vs the numpy maps: the same formulas, different rounding (TOL['backend'];
            # the maps' own test measures ≤ 1.5e-14 against this bound, all three BLAS kernels)
            assert d["c_vs_numpy_max_abs_err"] < TOL["backend"]
