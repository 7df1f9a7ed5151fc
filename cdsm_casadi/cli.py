"""The ``cdsm`` console command.

    cdsm bench maps        per-manifold node counts and timings of exp/log/dist/transport
    cdsm bench fit         fit all 26 LASA S² shapes (curve-fitting NLP)
    cdsm bench lasa-s2     the paper's Table I on LASA S² (the main job)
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
}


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
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
