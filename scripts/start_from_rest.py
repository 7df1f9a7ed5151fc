"""Issue 24 item 3: starts from rest at the example recordings (se3_reach), default vs timing="pace".

    TIMING=pace EXT=0.35 python scripts/start_from_rest.py   (TIMING=1: default; EXT=0: default extension)
"""
import os, sys, numpy as np, cdsm_casadi as cd
from cdsm_casadi.frontends.recordings import read_recordings, example_recordings, manifold_for
from cdsm_casadi.frontends.skill import auto_length_scale
from cdsm_casadi.curves.fitting import karcher_mean
rec = read_recordings([example_recordings()], "SE3")
L = auto_length_scale(rec.demos); M = manifold_for("SE3", L)
T = float(np.mean(rec.durations))
TM=os.environ.get("TIMING","1"); curve = cd.fit_curve(M, rec.demos, 8, phases=rec.phases, end="mean", timing=("pace" if TM=="pace" else True))
print("timing", None if curve.timing is None else (curve.timing.T, np.round(curve.timing.rate(np.linspace(0, curve.timing.T, 6)), 3)))
import os; ext=float(os.environ.get("EXT","0")) or None; ds = cd.CurveDS(curve, duration=T, extension=ext)
dt = 0.01
starts = np.stack([X[0] for X in rec.demos] + [karcher_mean(M, np.stack([X[0] for X in rec.demos]))])
Y = ds.rollout(starts, dt, int(2 * T / dt))
plen = np.mean([M.dist(X[:-1], X[1:]).sum() for X in rec.demos])
for i, y in enumerate(Y):
    e = ds.evaluate(y); t = np.arange(len(y)) * dt
    lv = lambda s: t[np.argmax(e["sigma"] >= s)] if (e["sigma"] >= s).any() else np.nan
    dg = M.dist(y, curve.end_point[None])
    tg = t[np.argmax(dg <= 0.01 * plen)] if (dg <= 0.01 * plen).any() else np.nan
    sp = M.norm(y, e["f"])
    print(f"start {i}: t(s>=0.02) {lv(0.02):.2f} t(s>=0.05) {lv(0.05):.2f} t(s>=0.5) {lv(0.5):.2f} "
          f"goal(1% path) {tg:.2f} s; speed at t=0 {sp[0]:.3f}, min speed over first 0.5 s {sp[:50].min():.3f}")
