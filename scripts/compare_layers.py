"""Bit-for-bit comparison of two checkouts of cdsm-casadi on the 26 LASA S² shapes (issue 15).

For each unimodal LASA shape, with ``cdsm bench lasa-s2``'s settings (6 segments, ``end="mean"``,
gains k_TC = 1, k_NC = 3, k_g = 8), this records

* the fitted curve: ``curve.to_vector()`` and its ``timing``'s vector (the float64 bytes);
* the DS parameters: ``CurveDS.parameters()``;
* the generated C: every file ``CurveDS.generate`` writes except the shared library (the sources,
  the header, the manifest), byte for byte;
* rollouts: ``CurveDS.rollout`` from the demos' first points (100 steps of 1/999 and 200 of
  0.01, warm-started and cold), ``ds(x)`` and ``ds.evaluate`` at the starts, and the generated
  library's ``rollout`` through ``load_evaluator``.

It uses the public API only, so the same script runs against any commit: put that commit's
checkout first on ``PYTHONPATH``. Usage::

    PYTHONPATH=/path/to/before python scripts/compare_layers.py record before.npz
    python scripts/compare_layers.py record after.npz
    python scripts/compare_layers.py compare before.npz after.npz

``compare`` exits 1 and names every entry that differs in any byte.
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
from pathlib import Path

import numpy as np


def record(out: Path, shapes: list[str] | None) -> int:
    import cdsm_casadi as cd
    from cdsm_casadi.frontends.datasets import lasa_s2, lasa_s2_names

    print(f"cdsm_casadi from {Path(cd.__file__).parent}")
    names = shapes or lasa_s2_names()
    M = cd.Sphere()
    entries: dict[str, np.ndarray] = {}
    for i, name in enumerate(names):
        demos = lasa_s2(name)
        curve = cd.fit_curve(M, demos, n_segments=6, end="mean")
        entries[f"{name}/curve"] = np.asarray(curve.to_vector(), dtype=float)
        if curve.timing is not None:
            entries[f"{name}/timing"] = np.asarray(curve.timing.to_vector(), dtype=float)
        ds = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0)
        entries[f"{name}/params"] = np.asarray(ds.parameters(), dtype=float)
        X0 = np.stack([d[0] for d in demos])
        I = demos[0].shape[0]
        entries[f"{name}/f"] = np.asarray(ds(X0), dtype=float)
        ev = ds.evaluate(X0)
        for k in sorted(ev):
            entries[f"{name}/evaluate_{k}"] = np.asarray(ev[k], dtype=float)
        entries[f"{name}/rollout_100"] = ds.rollout(X0, 1.0 / (I - 1), 100)
        entries[f"{name}/rollout_200"] = ds.rollout(X0, 0.01, 200)
        entries[f"{name}/rollout_200_cold"] = ds.rollout(X0, 0.01, 200, warm_start=False)
        with tempfile.TemporaryDirectory() as tmp:
            ds.generate(tmp, "cdsm_ds")
            for p in sorted(Path(tmp).rglob("*")):
                if p.is_file() and p.suffix not in (".so", ".dylib", ".dll", ".o"):
                    data = p.read_bytes()
                    entries[f"{name}/generated/{p.relative_to(tmp).as_posix()}"] = np.frombuffer(data, dtype=np.uint8)
            ev_c = cd.load_evaluator(tmp)
            entries[f"{name}/evaluator_f"] = np.asarray(ev_c.f_batch(X0), dtype=float)
            entries[f"{name}/evaluator_rollout_200"] = np.asarray(ev_c.rollout(X0, 0.01, 200), dtype=float)
        print(f"  [{i + 1:2d}/{len(names)}] {name}")
    np.savez(out, **{k.replace("/", "|"): v for k, v in entries.items()})
    print(f"{len(entries)} entries → {out}")
    return 0


def compare(a: Path, b: Path) -> int:
    A, B = np.load(a), np.load(b)
    ka, kb = set(A.files), set(B.files)
    bad = [f"only in {a.name}: {k}" for k in sorted(ka - kb)] + [f"only in {b.name}: {k}" for k in sorted(kb - ka)]
    same = 0
    for k in sorted(ka & kb):
        x, y = A[k], B[k]
        if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
            extra = ""
            if x.shape == y.shape and x.dtype == y.dtype and x.dtype.kind == "f":
                extra = f" (max |Δ| {np.max(np.abs(x - y)):.3g})"
            bad.append(f"differs: {k.replace('|', '/')}{extra}")
        else:
            same += 1
    shapes = sorted({k.split("|")[0] for k in ka | kb})
    digest = hashlib.sha256(b"".join(A[k].tobytes() for k in sorted(ka))).hexdigest()[:16]
    print(f"{len(shapes)} shapes, {len(ka & kb)} common entries: {same} identical byte for byte, "
          f"{len(bad)} problems (sha256 of {a.name}'s entries: {digest})")
    for line in bad:
        print("  " + line)
    return 1 if bad else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--shapes", default="", help="comma-separated subset (default: all 26)")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = p.parse_args(argv)
    if args.cmd == "record":
        return record(args.out, [s for s in args.shapes.split(",") if s] or None)
    return compare(args.a, args.b)


if __name__ == "__main__":
    sys.exit(main())
