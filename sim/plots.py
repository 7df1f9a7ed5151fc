"""Figures of a dressing run, after the paper's ``fig:experiment_SE3``,
``fig:experiment_twists_over_time`` and ``fig:experiment_torques_over_time``; with the passive
controller, its tank, power flows, energy budget and force over time (:func:`plot_passive`)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from cdsm_casadi import SE3, BezierCurve
from cdsm_casadi import SE3

PINK, BLUE, GRAY, LIGHTBLUE, VIOLET, ORANGE = "#d6336c", "#1c7ed6", "#868e96", "#74c0fc", "#5f3dc4", "#f76707"


def _curve_points(vec, n=120):
    c = BezierCurve.from_vector(SE3(length_scale=0.1), 2, vec)
    return c(np.linspace(0.0, 1.0, n))


def _push_mask(res):
    during = np.zeros(res.t.size, bool)
    after = np.zeros(res.t.size, bool)
    for p in res.case.pushes:
        i0, i1 = np.searchsorted(res.t, p.t0), np.searchsorted(res.t, p.t1)
        during[i0:i1] = True
        back = np.nonzero(res.dist[i1:] < 0.01)[0]
        i2 = i1 + (back[0] if back.size else res.t.size - i1)
        after[i1:i2] = True
    return during, after & ~during


def _shade(ax, res):
    for p in res.case.pushes:
        ax.axvspan(p.t0, p.t1, color=GRAY, alpha=0.2, lw=0)


def plot_se3(res, path):
    """3D: the curve (at the first push, or the final one) with its key-pose frames, the arm,
    the TCP path: unperturbed (pink), pushed (gray), recovering until within 1 cm (light blue)."""
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    pushes = [p for p in res.case.pushes if p.t0 <= res.t[-1]]     # those of a shortened run too
    t_snap = pushes[0].t0 if pushes else res.t[-1]
    C = _curve_points(res.curve_at(t_snap))
    ax.plot(C[:, 4], C[:, 5], C[:, 6], color=VIOLET, lw=2.5, label=f"curve (t = {t_snap:.1f} s)")
    Mx = SE3(0.1).to_matrix(C[::20])
    for T in Mx:
        for k, col in enumerate(("r", "g", "b")):
            a = T[:3, 3] + 0.04 * T[:3, k]
            ax.plot(*zip(T[:3, 3], a), color=col, lw=1)
    i = max(int(np.searchsorted(res.cam_t, t_snap, side="right")) - 1, 0)
    K = res.keypoints_true[i]
    ax.plot(K[:, 0], K[:, 1], K[:, 2], "o-", color="#e8a87c", lw=6, alpha=0.8, label="arm (shoulder, elbow, wrist)")
    X = res.x[:, 4:]
    during, after = _push_mask(res)
    free = ~(during | after)
    for mask, col, lab in ((free, PINK, "TCP, unperturbed"), (during, GRAY, "TCP, pushed"),
                           (after, LIGHTBLUE, "TCP, recovering")):
        Y = X.copy()
        Y[~mask] = np.nan
        ax.plot(Y[:, 0], Y[:, 1], Y[:, 2], color=col, lw=1.8, label=lab)
    for p in pushes:
        j = min(int(np.searchsorted(res.t, p.t0)), res.t.size - 1)
        w = np.asarray(p.wrench)
        if np.linalg.norm(w[:3]) > 0:
            d = 0.05 * w[:3] / np.linalg.norm(w[:3])
            ax.quiver(*X[j], *d, color="k", lw=1.5)
        ax.text(*X[j], f" {p.label}", fontsize=7)
    ax.scatter(*X[0], color="k", s=20, label="start")
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
    lo, hi = np.minimum(X.min(0), C[:, 4:].min(0)), np.maximum(X.max(0), C[:, 4:].max(0))
    c, r = (lo + hi) / 2, (hi - lo).max() / 2 + 0.03
    ax.set_xlim(c[0] - r, c[0] + r), ax.set_ylim(c[1] - r, c[1] + r), ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_title(f"{res.case.title}: curve and end-effector path (robot base frame)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)


def _pair(res):
    """(variable, fixed) series: the applied one and the comparison, labelled by damping."""
    if res.config.fixed_damping:
        return (res.xd_cmp, res.tau_cmp), (res.xd, res.tau)
    return (res.xd, res.tau), (res.xd_cmp, res.tau_cmp)


def plot_twists(res, path):
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    (xv, _), (xf, _) = _pair(res)
    names = ["ω_x", "ω_y", "ω_z", "v_x", "v_y", "v_z"]
    units = ["rad/s"] * 3 + ["m/s"] * 3
    fig, axs = plt.subplots(6, 1, figsize=(8, 9), sharex=True)
    for k, ax in enumerate(axs):
        _shade(ax, res)
        ax.plot(res.t, xf[:, k], color=BLUE, lw=1, label="fixed damping (f)")
        ax.plot(res.t, xv[:, k], color=PINK, lw=1, label="variable damping (D(x) f)")
        ax.set_ylabel(f"{names[k]} [{units[k]}]", fontsize=8)
        ax2 = ax.twinx()
        ax2.plot(res.t, res.s, color=GRAY, lw=1)
        ax2.set_ylim(0, 1.05)
        ax2.tick_params(labelsize=7, colors=GRAY)
    axs[0].legend(fontsize=7, loc="upper right")
    axs[0].set_title(f"{res.case.title}: desired body twists, phase s̃ in gray, pushes shaded "
                     f"({'fixed' if res.config.fixed_damping else 'variable'} damping applied)", fontsize=8)
    axs[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_torques(res, path):
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    (_, tv), (_, tf) = _pair(res)
    fig, axs = plt.subplots(7, 1, figsize=(8, 10), sharex=True)
    for k, ax in enumerate(axs):
        _shade(ax, res)
        ax.plot(res.t, tf[:, k], color=BLUE, lw=1, label="fixed damping")
        ax.plot(res.t, tv[:, k], color=PINK, lw=1, label="variable damping")
        ax.set_ylabel(f"τ{k + 1} [N m]", fontsize=8)
        ax2 = ax.twinx()
        ax2.plot(res.t, res.s, color=GRAY, lw=1)
        ax2.set_ylim(0, 1.05)
        ax2.tick_params(labelsize=7, colors=GRAY)
    axs[0].legend(fontsize=7, loc="upper right")
    axs[0].set_title(f"{res.case.title}: joint torque commands (D_c = diag(90, 90, 90, 4, 4, 4)), "
                     "phase in gray", fontsize=8)
    axs[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_distance(res, path):
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 3))
    _shade(ax, res)
    ax.semilogy(res.t, np.maximum(res.dist, 1e-5), color=PINK, lw=1, label="SE(3) distance to π(x) (L_c = 0.1)")
    ax.semilogy(res.t, np.maximum(res.dist_pos, 1e-5), color=BLUE, lw=1, label="position distance")
    ax.axhline(0.01, color="k", ls="--", lw=0.8, label="1 cm")
    ax.set_xlabel("t [s]"), ax.set_ylabel("[m]")
    ax.legend(fontsize=7)
    ax.set_title(f"{res.case.title}: distance to the curve", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def _shade_windows(ax, res, labels=False):
    """Pushes (gray) and injected tracker faults (orange) as shaded time windows (those of a
    shortened run's time span only)."""
    t_end = float(res.t[-1])
    for kind, windows, color, alpha in (("push", res.case.pushes, GRAY, 0.2),
                                        ("tracker fault", res.config.faults, ORANGE, 0.18)):
        shown = [w for w in windows if w.t0 <= t_end]
        for i, w in enumerate(shown):
            ax.axvspan(w.t0, min(w.t1, t_end), color=color, alpha=alpha, lw=0,
                       label=kind if labels and i == 0 else None)


#: Result.passive's per-tick records that :func:`plot_passive` draws by name; others that are
#: (n,) series are drawn as extra curves (a power port [W] in the power panel, anything else on
#: the budget panel's unit axis)
_PASSIVE_KNOWN = ("tank", "dissipated", "drawn", "energy", "budget_rho", "beta", "wrench", "kappa", "port",
                  "kinetic")


HEADROOM = 1.4      # y-axis top over the largest value drawn, the legends sit above the curves


def _legend_both(ax, twin):
    """One legend above the curves for an axis and its twin."""
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = twin.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper center", ncol=3)


def _unit_twin(ax, label):
    """A right axis over [0, 1] (switches, scales: β, κ, ρ), gray, room above for the legend."""
    twin = ax.twinx()
    twin.set_ylim(-0.05, HEADROOM)
    twin.set_ylabel(label, color=GRAY, fontsize=8)
    twin.tick_params(labelsize=7, colors=GRAY)
    return twin


def _finish(fig, axs, path):
    """Shared x label, small ticks, tight layout, written to ``path`` and closed."""
    axs[-1].set_xlabel("t [s]")
    for ax in axs:
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return Path(path)


def plot_passive(res, path):
    """The passive controller over time (``res.passive``, ``DressingConfig(controller="passive")``):

    1. tank level s [J] with s_max and the low band δ = s_max/10 where drawing fades (the
       controller's default), β (the draw switch) and κ (the spring's scale, < 1 where a
       port's debt was paid from the spring) on the right axis;
    2. power flows [W]: dissipated ẋᵀDẋ (fills the tank) and drawn from it (the non-conservative
       power), and the other ports' power (port energy per tick / dt: null space, limits,
       saturation, gravity's hold);
    3. energy budget: E = K + κλ1 V + s [J] and the kinetic energy K = ½q̇ᵀMq̇ against E_max
       and E_max − ΔE (where the DS speed starts to be scaled), the budget's ρ (and the tracker
       guard's ρ, if on) on the right axis;
    4. the command force |F| [N] (the force part of the passive law's wrench).

    Pushes (gray) and injected tracker faults (orange) shaded. Raises ValueError for a run
    without the passive controller.
    """
    pa = res.passive
    if pa is None:
        raise ValueError("plot_passive: the run has no passive-controller records (controller='paper')")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    ps = res.config.passive
    t, n = res.t, res.t.size
    extra = {k: np.asarray(v) for k, v in pa.items()
             if k not in _PASSIVE_KNOWN and np.shape(v) == (n,)}
    ports = {k: v for k, v in extra.items() if "port" in k}
    scalars = {k: v for k, v in extra.items() if k not in ports}
    fig, axs = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    for ax in axs:
        _shade_windows(ax, res, labels=ax is axs[0])
    ax = axs[0]
    ax.plot(t, pa["tank"], color=VIOLET, lw=1.2, label="tank level s")
    ax.axhline(ps.tank_max, color="k", ls="--", lw=0.8, label=f"s_max = {ps.tank_max:g} J")
    ax.axhline(ps.tank_max / 10, color="k", ls=":", lw=0.8, label="low band δ = s_max/10")
    ax.set_ylabel("tank [J]", fontsize=8)
    top = HEADROOM * max(ps.tank_max, float(np.max(pa["tank"])))   # room for the legend above
    ax.set_ylim(min(0.0, float(np.min(pa["tank"]))) - 0.02 * ps.tank_max, top)
    ax2 = _unit_twin(ax, "β, κ")
    ax2.plot(t, pa["beta"], color=GRAY, lw=0.8, label="β (draw switch)")
    if "kappa" in pa:
        ax2.plot(t, pa["kappa"], color=ORANGE, lw=0.8, label="κ (spring scale)")
    _legend_both(ax, ax2)
    ax = axs[1]
    ax.plot(t, pa["dissipated"], color=BLUE, lw=1, label="dissipated ẋᵀDẋ (fills the tank)")
    ax.plot(t, pa["drawn"], color=PINK, lw=1, label="drawn from the tank")
    if "port" in pa:
        ax.plot(t, np.asarray(pa["port"]) / res.config.dt, color=GRAY, lw=0.8,
                label="other ports (null space, limits, saturation)")
    for k, v in ports.items():
        ax.plot(t, v, lw=1, label=k)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_ylabel("power [W]", fontsize=8)
    ax.legend(fontsize=7, loc="upper right")
    ax = axs[2]
    e_max = ps.energy_max
    band = e_max / 5 if ps.energy_band is None else ps.energy_band
    ax.plot(t, pa["energy"], color=VIOLET, lw=1.2, label="E = K + κλ1 V + s")
    if "kinetic" in pa:
        ax.plot(t, pa["kinetic"], color=BLUE, lw=0.8, label="K = ½q̇ᵀMq̇")
    ax.axhline(e_max, color="k", ls="--", lw=0.8, label=f"E_max = {e_max:g} J")
    ax.axhline(e_max - band, color="k", ls=":", lw=0.8, label="E_max − ΔE (speed scaling starts)")
    ax.set_ylim(0.0, 1.6 * max(e_max, float(np.max(pa["energy"]))))
    ax.set_ylabel("energy [J]", fontsize=8)
    ax2 = _unit_twin(ax, "ρ")
    ax2.plot(t, pa["budget_rho"], color=GRAY, lw=1, label="budget ρ")
    if res.rho is not None:
        ax2.plot(t, res.rho, color=ORANGE, lw=1, ls="--", label="guard ρ")
    for k, v in scalars.items():
        ax2.plot(t, v, lw=0.8, label=k)
    _legend_both(ax, ax2)
    ax = axs[3]
    force = np.linalg.norm(np.asarray(pa["wrench"])[:, 3:], axis=1)
    ax.plot(t, force, color=PINK, lw=1, label=f"|F| (peak {force.max():.1f} N)")
    ax.set_ylabel("command force [N]", fontsize=8)
    ax.legend(fontsize=7, loc="upper right")
    axs[0].set_title(f"{res.case.title}: passive controller, energy tank and budget "
                     "(pushes gray, tracker faults orange)", fontsize=8)
    return _finish(fig, axs, path)


def plot_passivity(runs: dict, path, title: str = ""):
    """The passivity bound under one adversary, one law per entry of ``runs`` (label → Result
    with ``audit``, e.g. from :func:`cdsm_casadi.sim.passivity_bench.adversary_row`):

    1. R(t), the energy the environment has received [J], each law against its bound
       W(0) + the integrator's slack (dashed);
    2. the phase s̃ along the curve (what each law made of the task);
    3. the passive law's tank s [J] and κ (right axis).
    """
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    colors = [PINK, VIOLET, BLUE, ORANGE]
    fig, axs = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for (label, res), c in zip(runs.items(), colors):
        au = res.audit
        if au is None:
            raise ValueError(f"plot_passivity: run {label} has no energy audit (DressingConfig(audit=True))")
        bound = au["storage"][0] + au["slack"]
        axs[0].plot(res.t, au["received"], color=c, lw=1.2, label=f"{label}: received R(t)")
        axs[0].plot(res.t, bound, color=c, lw=0.8, ls="--", label=f"{label}: bound W(0) + slack")
        axs[1].plot(res.t, res.s, color=c, lw=1.2, label=label)
        if res.passive is not None:
            axs[2].plot(res.t, res.passive["tank"], color=c, lw=1.2, label=f"{label}: tank s")
            _unit_twin(axs[2], "κ").plot(res.t, res.passive["kappa"], color=GRAY, lw=0.8, label="κ")
    axs[0].set_ylabel("energy [J]", fontsize=8)
    axs[0].legend(fontsize=7, loc="upper left", ncol=2)
    axs[1].set_ylabel("phase s̃", fontsize=8)
    axs[1].set_ylim(0.0, 1.05)
    axs[1].legend(fontsize=7, loc="upper left")
    axs[2].set_ylabel("tank [J]", fontsize=8)
    axs[2].legend(fontsize=7, loc="upper right")
    axs[0].set_title(title, fontsize=8)
    return _finish(fig, axs, path)


def save_all(res, out_dir, stem):
    """The run's figures: ``<stem>_{se3,twists,torques,distance}.png``, and ``<stem>_passive.png``
    with the passive controller."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = [plot_se3(res, out / f"{stem}_se3.png"), plot_twists(res, out / f"{stem}_twists.png"),
             plot_torques(res, out / f"{stem}_torques.png"), plot_distance(res, out / f"{stem}_distance.png")]
    if res.passive is not None:
        files.append(plot_passive(res, out / f"{stem}_passive.png"))
    return files


# -- the mobile manipulator (sim.mobile_dressing.MobileResult) --------------------------------
def _elbow_shade(ax, res):
    lo, hi = res.stats["elbow_window"]
    w = np.nonzero((res.s >= lo) & (res.s <= hi))[0]
    if w.size:
        ax.axvspan(res.t[w[0]], res.t[w[-1]], color=VIOLET, alpha=0.08, lw=0)


def plot_mobile_path(res, path):
    """3D: the final curve, the arm, the end-effector path (pink) and the base path on the floor
    (blue, heading ticks every second), start and end poses of the base."""
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    C = _curve_points(res.curve_vec[-1])
    ax.plot(C[:, 4], C[:, 5], C[:, 6], color=VIOLET, lw=2.5, label="curve (final)")
    C0 = _curve_points(res.curve_vec[0])
    if np.abs(C0[:, 4:] - C[:, 4:]).max() > 0.01:
        ax.plot(C0[:, 4], C0[:, 5], C0[:, 6], color=VIOLET, lw=1, ls="--", label="curve (start)")
    K = res.keypoints_true[-1]
    ax.plot(K[:, 0], K[:, 1], K[:, 2], "o-", color="#e8a87c", lw=6, alpha=0.8, label="arm (shoulder, elbow, wrist)")
    X = res.x[:, 4:]
    ax.plot(X[:, 0], X[:, 1], X[:, 2], color=PINK, lw=1.8, label="end effector")
    B = res.base
    ax.plot(B[:, 0], B[:, 1], np.zeros(len(B)), color=BLUE, lw=2, label="base (floor)")
    lo, hi = res.stats["elbow_window"]
    el = (res.s >= lo) & (res.s <= hi)
    if el.any():
        Xe, Be = np.where(el[:, None], X, np.nan), np.where(el[:, None], B, np.nan)
        ax.plot(Xe[:, 0], Xe[:, 1], Xe[:, 2], color=LIGHTBLUE, lw=3.5, label=f"elbow window (s̃ ∈ [{lo}, {hi}])")
        ax.plot(Be[:, 0], Be[:, 1], np.zeros(len(B)), color=LIGHTBLUE, lw=3.5)
    step = max(int(round(1.0 / res.config.dt)), 1)
    for b in B[::step]:
        ax.plot([b[0], b[0] + 0.12 * np.cos(b[2])], [b[1], b[1] + 0.12 * np.sin(b[2])], [0, 0], color=BLUE, lw=0.8)
    ax.scatter(*X[0], color="k", s=20, label="start")
    ax.scatter(B[0, 0], B[0, 1], 0, color="k", s=20)
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
    P = np.concatenate([X, C[:, 4:], np.column_stack([B[:, :2], np.zeros(len(B))])])
    lo, hi = P.min(0), P.max(0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2 + 0.05
    ax.set_xlim(c[0] - r, c[0] + r), ax.set_ylim(c[1] - r, c[1] + r), ax.set_zlim(max(c[2] - r, -0.02), c[2] + r)
    ax.set_title(f"mobile, {res.case.title}: end-effector path, curve, base path (world)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)


def plot_mobile_velocities(res, path):
    """Commanded (40 Hz, held) and actual (lagged) velocities of the base axes and the six arm
    joints against their limits; the elbow window shaded."""
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    names = ["base v_x [m/s]", "base v_y [m/s]", "base ω_z [rad/s]"] + [f"q̇{k} [rad/s]" for k in range(1, 7)]
    vmax = np.asarray(res.stats["v_max"], dtype=float)
    fig, axs = plt.subplots(9, 1, figsize=(8, 11), sharex=True)
    for k, ax in enumerate(axs):
        _elbow_shade(ax, res)
        ax.step(res.t, res.u[:, k], where="post", color=BLUE, lw=0.9, label="command (40 Hz)")
        ax.plot(res.t, res.v[:, k], color=PINK, lw=1, label="actual")
        for sgn in (-1, 1):
            ax.axhline(sgn * vmax[k], color="k", ls="--", lw=0.7)
        ax.set_ylabel(names[k], fontsize=7)
        ax.tick_params(labelsize=7)
    axs[0].legend(fontsize=7, loc="upper right")
    axs[0].set_title(f"mobile, {res.case.title}: velocities and limits (dashed); elbow window shaded", fontsize=8)
    axs[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_mobile_distance(res, path):
    """Distance to the curve (SE(3) and position) and the phase s̃ over time, the arm's reach
    ratio and the base weight of the QP below."""
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    fig, (ax, axr) = plt.subplots(2, 1, figsize=(8, 5), sharex=True, height_ratios=(2, 1))
    _elbow_shade(ax, res)
    ax.semilogy(res.t, np.maximum(res.dist, 1e-5), color=PINK, lw=1, label="SE(3) distance to π(x) (L_c = 0.1)")
    ax.semilogy(res.t, np.maximum(res.dist_pos, 1e-5), color=BLUE, lw=1, label="position distance")
    ax.axhline(0.01, color="k", ls="--", lw=0.8, label="1 cm")
    ax.set_ylabel("[m]")
    ax2 = ax.twinx()
    ax2.plot(res.t, res.s, color=GRAY, lw=1.2, label="phase s̃")
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("s̃", color=GRAY)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(f"mobile, {res.case.title}: distance to the curve, phase (gray); elbow window shaded", fontsize=9)
    _elbow_shade(axr, res)
    axr.plot(res.t, res.reach_ratio, color=VIOLET, lw=1, label="reach ratio |p_ee − p_shoulder| / reach")
    axr.plot(res.t, res.w_base / res.w_base.max(), color=BLUE, lw=1, ls="--", label="base weight (relative)")
    axr.set_ylim(0, 1.05)
    axr.legend(fontsize=7, loc="lower right")
    axr.set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def save_mobile(res, out_dir, stem):
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [plot_mobile_path(res, out / f"{stem}_path.png"),
            plot_mobile_velocities(res, out / f"{stem}_velocities.png"),
            plot_mobile_distance(res, out / f"{stem}_distance.png")]
