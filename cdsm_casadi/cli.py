"""The ``cdsm`` console command.

    cdsm bench maps        per-manifold node counts and timings of exp/log/dist/transport
    cdsm bench fit         fit all 26 LASA S² shapes (curve-fitting NLP)
    cdsm bench lasa-s2     the paper's Table I on LASA S² (the main job)
    cdsm bench lasa-s2 --curves one,each,groups [--multimodal]
                           one curve vs several (MultiCurveDS) side by side, + Multi_Models_1..4
    cdsm bench multi       the same comparison on 4 shapes by default (its own seeds)
    cdsm bench phase       phase modulation (speed limit) over the 26 LASA S² shapes
    cdsm bench codegen     latency of the generated C evaluator (C, ctypes, casadi.external, VM)
    cdsm bench damping     variable damping: covariance → SPD curve build time, D(x)f(x) latency
    cdsm bench sim         real-time factor of the Franka dressing torque loop
    cdsm codegen CURVE_FILE --out DIR   generate and compile a C evaluator of a curve's DS
    cdsm sim dressing --case iii        the Franka dressing simulation (needs the ``sim`` extra)
"""
from __future__ import annotations

import argparse
import importlib
import sys

# bench name -> module in cdsm_casadi.bench exposing ``add_arguments(parser)`` and ``run(args)``
BENCHES = {
    "maps": "maps",
    "fit": "fit",
    "lasa-s2": "lasa_s2",
    "multi": "multi",
    "codegen": "codegen",
    "phase": "phase",
    "damping": "damping",
    "sim": "sim",
}


def _codegen(args) -> int:
    from .curve import BezierCurve
    from .ds import CurveDS
    from .evaluator import load_evaluator
    curve = BezierCurve.load(args.curve_file)
    if args.manifold and args.manifold not in (curve.manifold.name, type(curve.manifold).__name__):
        raise SystemExit(f"cdsm codegen: {args.curve_file} holds a curve on {curve.manifold.name}, "
                         f"not {args.manifold}")
    ds = CurveDS(curve, k_tc=args.k_tc, k_nc=args.k_nc, k_g=args.k_g, duration=args.duration)
    from .codegen import generate
    out = generate(ds, args.out, name=args.name, flags=tuple(args.flags.split()))
    ev = load_evaluator(out)
    x = curve(0.5)
    print(f"wrote {out}/{args.name}.h, {args.name}.c, {args.name}_casadi.c, lib{args.name}.so, {args.name}.json "
          f"({curve.manifold.name}, {curve.n_segments} segments); f(γ(0.5)) = {ev.f(x)}")
    return 0


def _add_sim(sub) -> None:
    """``cdsm sim ...`` lives in the top-level ``sim`` package (Pinocchio, meshcat: the ``sim`` extra)."""
    p = sub.add_parser("sim", help="robot simulations (Franka dressing); needs pip install -e '.[sim]'")
    try:
        module = importlib.import_module("sim.cli")
    except ModuleNotFoundError as exc:
        missing = exc.name

        def unavailable(args):
            raise SystemExit(f"cdsm sim: cannot import {missing!r}; install the simulation extra with "
                             f"pip install -e '.[sim]'")
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=unavailable)
        return
    module.add_arguments(p)
    p.set_defaults(func=module.run)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="cdsm", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="run a benchmark (prints figures, writes JSON)")
    bench_sub = bench.add_subparsers(dest="bench", required=True)
    for name, mod in BENCHES.items():
        try:
            module = importlib.import_module(f"cdsm_casadi.bench.{mod}")
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("cdsm_casadi.bench"):
                continue
            raise
        p = bench_sub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0])
        module.add_arguments(p)
        p.set_defaults(func=module.run)
    cg = sub.add_parser("codegen", help="generate and compile a C evaluator of a curve's DS")
    cg.add_argument("curve_file", help="a curve saved with BezierCurve.save (JSON)")
    cg.add_argument("--out", required=True, help="output directory")
    cg.add_argument("--manifold", default=None, help="expected manifold (e.g. Sphere, SE3): checked")
    cg.add_argument("--name", default="cdsm_ds", help="C prefix of the generated API")
    cg.add_argument("--k-tc", type=float, default=1.0)
    cg.add_argument("--k-nc", type=float, default=3.0)
    cg.add_argument("--k-g", type=float, default=8.0)
    cg.add_argument("--duration", type=float, default=1.0)
    cg.add_argument("--flags", default="-O3", help="compiler flags, e.g. --flags='-O2 -march=native'")
    cg.set_defaults(func=_codegen)
    _add_sim(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
