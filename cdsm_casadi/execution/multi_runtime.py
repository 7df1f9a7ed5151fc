"""In-process execution of the multi-curve graph (layer 4, execution, several curves).

:func:`compiled_functions` compiles :func:`cdsm_casadi.symbolic.multi_graph.build_functions` and the
warm-started loop of :mod:`cdsm_casadi.symbolic.multi_rollout` into one shared library per (manifold,
per-slot layouts), cached on disk (:mod:`cdsm_casadi.core._build`), or CasADi's virtual machine
where no compiler exists. It consumes the graph through its public interface only; C
generation for deployment (:mod:`cdsm_casadi.execution.multi_codegen`) is its sibling and neither imports
the other. :class:`cdsm_casadi.extensions.multi.MultiCurveDS` is the user object on top of both.
"""
from __future__ import annotations

import threading
import warnings

from ..core._build import compile_cached
from ..core.codegen_util import CompilerNotFoundError
from ..symbolic import multi_rollout
from ..symbolic.multi_graph import bound_rows, build_functions, combine_function

_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()


def compiled_functions(manifold, layouts, kernels, sizes, compile_c: bool = True) -> dict:
    """:func:`build_functions` compiled once per (manifold, per-curve layouts) and cached on disk
    (``cdsm_casadi.core._build.compile_cached``); CasADi's VM where ``compile_c`` is False or no
    compiler exists. ``layouts`` is the hashable key (``CurveDS.layout`` of each curve);
    ``"driver"``: the path of the library with the warm-started loop (for
    :class:`cdsm_casadi.evaluators.multi_evaluator.MultiDriver`), None in the VM."""
    key = (manifold, tuple(layouts), bool(compile_c))
    with _CACHE_LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            return hit
        rows = bound_rows(layouts)
        funcs = build_functions(manifold, kernels, sizes, rows=rows)
        out = {**funcs, "driver": None}
        if compile_c:
            warm, loop = multi_rollout.sources(manifold, layouts, kernels, sizes,
                                               combine_function(manifold, len(kernels), rows=rows), "cdsm_multi",
                                               threads=True)
            try:
                # -Bsymbolic, -fno-semantic-interposition: the loop calls this library's
                # functions directly, also where another library with the same names is loaded
                lib = compile_cached(list(funcs.values()) + warm,
                                     f"cdsm_multi_{type(manifold).__name__}_K{len(kernels)}",
                                     flags=("-O3", "-fno-math-errno", "-fno-semantic-interposition",
                                            "-pthread", "-Wl,-Bsymbolic"), extra_source=loop)
                out = {k: lib[f.name()] for k, f in funcs.items()}
                out["driver"] = lib["_library"]
            except CompilerNotFoundError:
                warnings.warn("no C compiler found: the multi-curve DS runs in CasADi's virtual machine")
        _CACHE[key] = out
        return out
