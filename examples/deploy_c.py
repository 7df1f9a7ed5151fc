"""Deploy a DS as C: generate, load through ctypes (no CasADi needed at run time), re-target to a
re-fitted curve without recompiling.

    python examples/deploy_c.py [--out results/examples/deploy]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

import cdsm_casadi as cd


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="results/examples/deploy")
    args = ap.parse_args(argv)
    M = cd.Sphere()
    curve = cd.fit_curve(M, cd.datasets.lasa_s2("Angle"), 6, end="mean")
    ds = cd.CurveDS(curve)
    ev = ds.generate(args.out, name="angle")             # writes angle.h, angle.c, libangle.so, ...
    x = M.exp(curve.end_point, np.array([0.7, -0.4, 0.0]))
    assert np.allclose(ev.f(x), ds(x), rtol=0, atol=1e-12)
    t0 = time.perf_counter()
    for _ in range(10000):
        ev.f(x)
    print(f"generated C from Python: {(time.perf_counter() - t0) / 10000 * 1e6:.2f} µs per query")
    refit = cd.fit_curve(M, cd.datasets.lasa_s2("Sine"), 6, end="mean")
    ev.set_curve(refit)                                   # same manifold and J: no recompile
    err = np.max(np.abs(ev.f(x) - cd.CurveDS(refit)(x)))
    print(f"re-targeted to another curve: max difference to the symbolic DS {err:.1e}")
    return 0 if err < 1e-12 else 1


if __name__ == "__main__":
    raise SystemExit(main())
