"""The dressing DS as a generated C evaluator, built once per source text and cached on disk.

``dressing_evaluator(curve, ...)`` generates the C sources of ``CurveDS(curve, ...)`` into a
temporary directory, hashes them (sources and flags), and compiles into
``<cache>/sim_ds_<hash>/`` only when that directory does not exist yet (built in a fresh
sibling directory and renamed into place, so a library a process has loaded is never
overwritten). The curve, gains and duration are inputs of the generated library: one build
serves every arm configuration; ``set_curve`` re-targets it. The cache directory is
``$CDSM_CACHE_DIR/sim`` (default ``~/.cache/cdsm_casadi/sim``).

The closest-point projection uses ``SE3(length_scale=0.01)`` (the paper's L_c for projection,
``CurveDS(..., projection_manifold=...)``); every other distance uses the curve's
``SE3(length_scale=0.1)``.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path

from cdsm_casadi import CurveDS
from cdsm_casadi import SE3
from cdsm_casadi.execution.codegen import generate
from cdsm_casadi.core.codegen_util import compile_c
from cdsm_casadi.evaluators.evaluator import load_evaluator
from cdsm_casadi.extensions.damping import VariableDampingDS

NAME = "dress_ds"


def cache_root() -> Path:
    base = Path(os.environ.get("CDSM_CACHE_DIR", Path.home() / ".cache" / "cdsm_casadi"))
    d = base / "sim"
    d.mkdir(parents=True, exist_ok=True)
    return d


#: the paper's L_c for the closest-point projection (0.1, the curve's, everywhere else)
PROJECTION_LENGTH_SCALE = 0.01


def _ds(curve, k_tc, k_nc, k_g, duration):
    # compile=False: no in-process library; the generated C is what the loop calls
    return CurveDS(curve, k_tc=k_tc, k_nc=k_nc, k_g=k_g, duration=duration, compile=False,
                   projection_manifold=projection_manifold(curve.manifold))


def projection_manifold(manifold):
    """The projection metric of the dressing DS: ``SE3(length_scale=0.01)``."""
    if not isinstance(manifold, SE3):
        raise TypeError(f"the dressing DS lives on SE3, got {manifold.name}")
    return SE3(length_scale=PROJECTION_LENGTH_SCALE)


def dressing_evaluator(curve, k_tc: float = 1.0, k_nc: float = 2.0, k_g: float = 8.0,
                       duration: float = 10.0, damping=None, flags=("-O2",), cache: Path | None = None):
    """A generated, compiled evaluator of the dressing DS for ``curve``, re-targeted to it.

    ``damping``: a :class:`cdsm_casadi.sim.dressing.VariableDamping` (or anything with ``schedule()`` and
    ``threshold``): the evaluator is then the generated ``VariableDampingDS`` (``f`` returns
    D(x) f(x), ``damping(x)`` gives D, the nominal f and dist(x, π(x))).
    """
    root = Path(cache) if cache is not None else cache_root()
    root.mkdir(parents=True, exist_ok=True)
    ds = _ds(curve, k_tc, k_nc, k_g, duration)
    obj = ds
    if damping is not None:
        obj = VariableDampingDS(ds, damping.schedule(), threshold=damping.threshold, compile=False)
    with tempfile.TemporaryDirectory(dir=root) as tmp:
        generate(obj, tmp, name=NAME, flags=flags, compile=False)
        h = hashlib.sha256(" ".join(flags).encode())
        for f in sorted(Path(tmp).glob("*.[ch]")):
            h.update(f.name.encode() + f.read_bytes())
        key = h.hexdigest()[:20]
        final = root / f"{NAME}_{key}"
        if not (final / f"lib{NAME}.so").exists():
            compile_c([Path(tmp) / f"{NAME}.c", Path(tmp) / f"{NAME}_casadi.c"],
                      Path(tmp) / f"lib{NAME}.so", flags=flags)
            try:
                os.rename(tmp, final)            # atomic; a concurrent builder may win the race
            except OSError:
                if not (final / f"lib{NAME}.so").exists():
                    raise
            else:
                os.makedirs(tmp, exist_ok=True)  # TemporaryDirectory cleans up an empty dir
    ev = load_evaluator(final)
    ev.set_curve(curve.to_vector(), k_tc=k_tc, k_nc=k_nc, k_g=k_g, duration=duration)
    if damping is not None:   # the cached manifest may hold another schedule or threshold
        ev.set_damping(damping.schedule(), damping.threshold)
    return ev


def clear_cache(cache: Path | None = None) -> None:
    """Remove cached builds (only the ``dress_ds_*`` directories this module writes)."""
    root = Path(cache) if cache is not None else cache_root()
    for d in root.glob(f"{NAME}_*"):
        shutil.rmtree(d, ignore_errors=True)
