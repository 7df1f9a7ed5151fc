"""Starts from rest on the example recordings: how long a rollout from the demos' rest spot takes
to leave, with the default timing and with ``timing="pace"`` plus a virtual extension that
reaches back to the rest spot (what ``cdsm fit`` uses; issue 24, item 3).

    python examples/start_from_rest.py

The recordings (``cdsm_casadi/data/se3_reach``, three SE(3) demos of ≈ 2.2 s that start and
end at rest) are fitted with 8 segments; each DS rolls out from the demos' mean first sample
(dt 0.01 s). Printed: the first times the position is 5 %, 50 % and 99 % of the straight-line
way from its start to its end, for the demos (from their own samples, the mean over the three)
and for each rollout.
"""
from __future__ import annotations

import numpy as np

import cdsm_casadi as cd
from cdsm_casadi.curves.fitting import karcher_mean
from cdsm_casadi.frontends.recordings import example_recordings, manifold_for, read_recordings
from cdsm_casadi.frontends.skill import auto_length_scale, start_extension


def progress_times(P, t, fractions=(0.05, 0.5, 0.99)):
    """First times the position P(t) (N, 3) is a fraction of the way from P(0) to P(end)."""
    d = np.linalg.norm(P - P[0], axis=1) / np.linalg.norm(P[-1] - P[0])
    return [float(t[np.argmax(d >= f)]) if (d >= f).any() else float("nan") for f in fractions]


def main(argv=None) -> int:
    """Prints the table; exit code 0 when the cdsm fit setting leaves the start (5 %) sooner
    than the default timing does and reaches the goal sooner, else 1."""
    rec = read_recordings(example_recordings(), "SE3")
    M = manifold_for("SE3", auto_length_scale(rec.demos))
    T = float(np.mean(rec.durations))
    x0 = karcher_mean(M, np.stack([X[0] for X in rec.demos]))
    dt = 0.01
    # the demos' own pace, from their samples: when each is 5 %, 50 %, 99 % of the way
    demo = np.mean([progress_times(X[:, 4:], r.times - r.times[0]) for X, r in zip(rec.demos, rec.recordings)],
                   axis=0)
    print(f"{'straight-line progress from the start':<46}{'5 %':>8}{'50 %':>8}{'99 %':>8}")
    print(f"{'the demos (their samples, mean)':<46}" + "".join(f"{v:>6.2f} s" for v in demo))
    rows = {"demos": demo}
    for label, timing, ext in (("default timing, default extension", True, False),
                               ("timing='pace', default extension", "pace", False),
                               ("timing='pace', start_extension (cdsm fit)", "pace", True)):
        curve = cd.fit_curve(M, rec.demos, 8, phases=rec.phases, end="mean", timing=timing)
        e = start_extension(M, curve, rec.demos) if ext else None
        ds = cd.CurveDS(curve, duration=T, extension=e)
        Y = ds.rollout(x0[None], dt, int(2 * T / dt))[0]
        rows[label] = progress_times(Y[:, 4:], np.arange(len(Y)) * dt)
        print(f"{label:<46}" + "".join(f"{v:>6.2f} s" for v in rows[label]))
    before, after = rows["default timing, default extension"], rows["timing='pace', start_extension (cdsm fit)"]
    return 0 if (after[0] < before[0] and after[2] < before[2]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
