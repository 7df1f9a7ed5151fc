"""One compiled library for the in-process DS and the deployed evaluator, built from pieces.

* :func:`cdsm_casadi.core._build.compile_objects`: pieces compiled once (cached by source, flags,
  compiler), in parallel; :func:`~cdsm_casadi.core._build.renamed_object`: the same object under
  another symbol prefix; :func:`~cdsm_casadi.core._build.link_cached`.
* :func:`cdsm_casadi.execution.codegen.build_library`: the in-process CurveDS loads the very
  library a generated evaluator of the default name is (byte for byte), another name links the
  same compiled kernels renamed (only its C API is compiled), and several threads building one
  library into an empty cache all get it whole.
* NAME_step calls the eval kernel (one copy of the DS graph in the C) instead of inlining it:
  checked against :func:`cdsm_casadi.symbolic.ds_graph.step_function`, evaluated by CasADi's VM.
"""
from __future__ import annotations

import ctypes
import shutil
import threading

import casadi as ca
import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.core._build import compile_objects, link_cached, renamed_object
from cdsm_casadi.execution import codegen, runtime
from cdsm_casadi.symbolic.ds_graph import step_function

from conftest import random_bezier_curve

pytestmark = pytest.mark.skipif((shutil.which("gcc") or shutil.which("cc")) is None, reason="no C compiler")

#: the composed step against the inlined SX step evaluated by CasADi's VM: the same operations, so
#: the two agree to rounding (compiled C may contract multiply-adds where the target has FMA);
#: relative to max(1, |x|)
STEP_TOL = 1e-12

PIECE = """
#include <math.h>
double {p}_twice(double x) {{ return 2.0 * x; }}
double {p}_hyp(double a, double b) {{ return sqrt(a * a + b * b); }}
"""


@pytest.fixture
def cache(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("CDSM_CACHE_DIR", str(d))
    return d


def test_pieces_compile_once_in_parallel_then_come_from_the_cache(cache):
    pieces = [("pa_one", PIECE.format(p="pa"), ("-O2",)), ("pb_two", PIECE.format(p="pb"), ("-O0",))]
    objs, n = compile_objects(pieces)
    assert n == 2 and all(o.is_file() for o in objs)
    again, n2 = compile_objects(pieces)
    assert n2 == 0 and again == objs
    other, n3 = compile_objects([("pa_one", PIECE.format(p="pa"), ("-O1",))])     # other flags: own object
    assert n3 == 1 and other[0] != objs[0]
    lib = ctypes.CDLL(str(link_cached(objs, "libpieces")))
    for f in (lib.pa_hyp, lib.pb_hyp):
        f.restype, f.argtypes = ctypes.c_double, [ctypes.c_double, ctypes.c_double]
    assert lib.pa_hyp(3.0, 4.0) == 5.0 and lib.pb_hyp(5.0, 12.0) == 13.0
    assert not list(cache.glob(".*.tmp*")), "no temporary file left"


def test_a_failing_piece_names_itself(cache):
    with pytest.raises(cd.core.codegen_util.CompilationError, match="pbad"):
        compile_objects([("pgood", PIECE.format(p="pgood"), ()), ("pbad", "int broken(", ())])
    assert not list(cache.glob("pbad_*.o")) and not list(cache.glob(".*.tmp*"))


def test_renamed_object_exports_the_new_names_only(cache):
    if shutil.which("objcopy") is None or shutil.which("nm") is None:
        pytest.skip("no binutils")
    (obj,), _ = compile_objects([("pold_k", PIECE.format(p="pold"), ("-O1",))])
    moved = renamed_object(obj, "pold", "pnew")
    assert moved is not None and renamed_object(obj, "pold", "pnew") == moved      # cached
    lib = ctypes.CDLL(str(link_cached([moved], "libpnew")))
    lib.pnew_twice.restype, lib.pnew_twice.argtypes = ctypes.c_double, [ctypes.c_double]
    assert lib.pnew_twice(1.25) == 2.5
    assert not hasattr(lib, "pold_twice")
    # a symbol outside the prefix: refused (the caller compiles under the new name instead)
    assert renamed_object(obj, "other", "pnew") is None


@pytest.fixture(scope="module")
def s2_ds():
    rng = np.random.default_rng(7)
    return cd.CurveDS(random_bezier_curve(cd.Sphere(), 2, rng))


def test_the_in_process_ds_runs_on_the_deployed_library(s2_ds, tmp_path):
    """The default name: the generated libcdsm_ds.so is the in-process DS's library, byte for
    byte; another name: only its C API is compiled (the kernels are renamed copies), and both
    evaluators agree with the DS."""
    ds = s2_ds
    lib_in_process = ds._funcs["driver"][0]
    path, n = codegen.build_library(ds, codegen.PREFIX)
    assert str(path) == lib_in_process and n == 0
    ev = ds.generate(tmp_path / "a")
    assert (tmp_path / "a" / "libcdsm_ds.so").read_bytes() == path.read_bytes()
    rng = np.random.default_rng(3)
    X = cd.Sphere().random_point(rng, 16)
    want = ds.evaluate(X)["f"]
    np.testing.assert_array_equal(ev.f_batch(X), want)
    if shutil.which("objcopy") is not None:
        _, n_other = codegen.build_library(ds, "other_name")
        assert n_other <= 1, "the kernels are compiled once, whatever the name"
    ev2 = ds.generate(tmp_path / "b", name="other_name")
    np.testing.assert_array_equal(ev2.f_batch(X), want)
    assert runtime.BATCH == codegen.BATCH          # the in-process batch is the library's


def test_the_step_calls_the_eval_kernel_and_matches_the_inlined_step(s2_ds, tmp_path):
    ds = s2_ds
    lib = ds._funcs["driver"][0]
    step_c = ca.external(f"{codegen.PREFIX}_step", lib)
    step_vm = step_function(ds.layout)
    rng = np.random.default_rng(11)
    X = cd.Sphere().random_point(rng, 32)
    for x in X:
        a = [np.array(v).ravel() for v in step_c(x, ds.param_vector, 0.05)]
        b = [np.array(v).ravel() for v in step_vm(x, ds.param_vector, 0.05)]
        for u, v in zip(a, b):
            assert np.max(np.abs(u - v)) <= STEP_TOL * max(1.0, float(np.max(np.abs(v))))
    # one copy of the DS graph in the generated C: the evaluation kernel is not inlined twice
    src = (tmp_path / "c")
    codegen.generate(ds, src, compile=False)
    text = (src / "cdsm_ds_casadi.c").read_text()
    big = [len(body) for body in text.split("static int casadi_f")[1:] if len(body) > 20_000]
    assert len(big) == 2, "the DS graph (eval) and prepare, each once"


def test_threads_building_one_library_into_an_empty_cache(cache):
    """Several threads (each its own compilers) build the same library at once: all get the same
    whole library, and the cache holds one object per piece and no temporary file."""
    rng = np.random.default_rng(5)
    curve = random_bezier_curve(cd.Euclidean(2), 2, rng)
    layout = cd.CurveDS(curve, compile=False).layout
    out, errors = [], []

    def build():
        try:
            out.append(codegen.build_library(None, codegen.PREFIX, layout=layout)[0])
        except BaseException as exc:       # noqa: BLE001 (reported below)
            errors.append(exc)
    threads = [threading.Thread(target=build) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(set(out)) == 1 and out[0].is_file()
    lib = ctypes.CDLL(str(out[0]))
    assert lib.cdsm_ds_n_segments() == 2
    assert not list(cache.glob(".*.tmp*"))
    # the kernels and prepare; the warm functions are compiled with the C API (its loop calls them)
    assert sorted(p.name.rsplit("_", 1)[0] for p in cache.glob("*.o")) == \
        ["cdsm_ds_api", "cdsm_ds_k_kernels", "cdsm_ds_k_prepare"]
