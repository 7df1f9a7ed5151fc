"""Figures of fitted curves and their demos (matplotlib, headless-safe).

Every function builds on :class:`matplotlib.figure.Figure` directly (never ``pyplot``), so it
works under any backend, opens no window and leaves no global figure behind; save the result
with ``fig.savefig(path)``. matplotlib is imported inside the functions only, so
``import cdsm_casadi`` does not import it.

* :func:`plot_sphere`         a shaded unit sphere on a 3-D axes
* :func:`plot_s2_fit`         S² demos (light), fitted curve, segment base points (and,
  optionally, each segment's tangent plane with its control points), like the paper's
  fig. ``tangentSpaces``
* :func:`plot_components`     a curve's coordinates over the phase: SO(3) quaternion ``wxyz``,
  SE(3) quaternion and translation, SPD(n) diagonal / off-diagonal entries, ℝⁿ / Sⁿ coordinates
* :func:`plot_spd2_ellipses`  SPD(2) matrices as ellipses along the phase, with their three
  entries over the phase

Colours: demos in light blue (as the paper), the curve in dark blue, base points in orange.

Layer 7 (front ends).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

DEMO_COLOR = "#9ecae1"      # light blue: reference data
CURVE_COLOR = "#08306b"     # dark blue: the fitted curve
BASE_COLOR = "#e6550d"      # orange: segment base points p_j
END_COLOR = "#31a354"       # green: the end point γ(1)
ENTRY_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2",
                "#7f7f7f", "#bcbd22", "#17becf")


# -- helpers ----------------------------------------------------------------------------------
def _new_figure(figsize):
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    from matplotlib.figure import Figure
    return Figure(figsize=figsize, layout="constrained")


def _phases(demos, phases):
    if phases is None:
        return [np.linspace(0.0, 1.0, len(d)) for d in demos]
    if len(phases) != len(demos):
        raise ValueError(f"{len(phases)} phase arrays for {len(demos)} demos")
    return [np.asarray(s, dtype=float).ravel() for s in phases]


def _as_demo_list(demos, point_ndim: int) -> list[np.ndarray]:
    if isinstance(demos, np.ndarray) and demos.ndim == 1 + point_ndim:
        return [demos]
    return [np.asarray(d, dtype=float) for d in demos]


def _align_quaternions(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Flip signs of quaternions q (N, 4) so that q · ref ≥ 0 row-wise (ref (N, 4))."""
    sign = np.where(np.sum(q * ref, axis=-1) < 0.0, -1.0, 1.0)
    return q * sign[:, None]


def _continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Flip signs along a sequence (N, 4) so consecutive quaternions have q·q' ≥ 0."""
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0.0, -1.0, 1.0))])
    return q * flips[:, None]


def _entry_colors(m: int) -> list:
    """m distinct colours (tab10-like for m ≤ 10, tab20 beyond)."""
    if m <= len(ENTRY_COLORS):
        return list(ENTRY_COLORS[:m])
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    from matplotlib import colormaps
    cmap = colormaps["tab20"]
    return [cmap(i % 20) for i in range(m)]


def _view_direction(elev: float, azim: float) -> np.ndarray:
    """Unit vector from the origin towards a matplotlib 3-D camera at (elev, azim) degrees."""
    e, a = np.deg2rad(elev), np.deg2rad(azim)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _front(x: np.ndarray, view: np.ndarray, lift: float = 1.004) -> np.ndarray:
    """Points (N, 3) on the sphere facing the camera, lifted slightly; back-facing ones → NaN
    (so lines break there instead of showing through the opaque sphere)."""
    x = np.array(x, dtype=float) * lift
    x[x @ view < 0.0] = np.nan
    return x


# -- S² ---------------------------------------------------------------------------------------
def plot_sphere(ax, color=(0.86, 0.88, 0.92), alpha: float = 1.0, resolution: int = 60,
                light=(0.4, -0.3, 0.85), ambient: float = 0.55, wireframe: bool = True):
    """Draw a shaded unit sphere on the 3-D axes ``ax`` (Lambert shading from ``light``).

    Sets equal aspect and hides the panes. Returns the surface artist.
    """
    u = np.linspace(0.0, 2.0 * np.pi, 2 * resolution + 1)
    v = np.linspace(0.0, np.pi, resolution + 1)
    x = np.outer(np.cos(u), np.sin(v))
    y = np.outer(np.sin(u), np.sin(v))
    z = np.outer(np.ones_like(u), np.cos(v))
    ld = np.asarray(light, dtype=float)
    ld = ld / np.linalg.norm(ld)
    lam = np.clip(x * ld[0] + y * ld[1] + z * ld[2], 0.0, 1.0)
    shade = ambient + (1.0 - ambient) * lam
    rgb = np.clip(np.asarray(color, dtype=float)[None, None, :] * shade[..., None], 0.0, 1.0)
    rgba = np.concatenate([rgb, np.full(shade.shape + (1,), alpha)], axis=-1)
    surf = ax.plot_surface(x, y, z, facecolors=rgba, rstride=1, cstride=1, linewidth=0,
                           antialiased=False, shade=False, zorder=0)
    if wireframe:
        ax.plot_wireframe(x, y, z, rstride=max(1, resolution // 6), cstride=max(1, resolution // 6),
                          color="white", linewidth=0.3, alpha=0.6, zorder=0.5)
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.set_zlim(-1, 1)
    ax.set_box_aspect((1, 1, 1), zoom=1.3)
    ax.set_axis_off()
    return surf


def plot_s2_fit(curve, demos, ax=None, n_eval: int = 400, view: tuple | None = None,
                show_tangent_spaces: bool = False, tangent_size: float = 0.35,
                title: str | None = None, demo_stride: int = 1):
    """Demos (light blue), the fitted curve (dark blue) and its base points on the sphere.

    Parameters
    ----------
    curve : BezierCurve on ``Sphere()``
    demos : list of (I_k, 3) unit vectors
    ax : a 3-D axes to draw into (default: a new Figure with one)
    view : (elev, azim) in degrees; default: looking at the Karcher-ish mean of the data, so the
        demos lie on the visible hemisphere (points behind the sphere are not drawn)
    show_tangent_spaces : also draw each segment's tangent plane at p_j, its control points
        w₁ = 0, w₂, w₃ and the tangent-space segment u_j (the paper's fig. tangentSpaces)
    demo_stride : plot every n-th demo sample (for large data sets)

    Returns
    -------
    matplotlib.figure.Figure
    """
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3-D projection)

    demos = _as_demo_list(demos, 1)
    if ax is None:
        fig = _new_figure((5.5, 5.5))
        ax = fig.add_subplot(projection="3d", computed_zorder=False)
    else:
        fig = ax.get_figure()
        ax.computed_zorder = False
    if view is None:
        m = np.mean(np.concatenate(demos, axis=0), axis=0)
        m = m / max(np.linalg.norm(m), 1e-12)
        view = (float(np.rad2deg(np.arcsin(np.clip(m[2], -1.0, 1.0)))),
                float(np.rad2deg(np.arctan2(m[1], m[0]))))
        view = (min(view[0], 70.0), view[1])  # keep a little perspective near the pole
    ax.view_init(elev=view[0], azim=view[1])
    vd = _view_direction(*view)
    plot_sphere(ax)
    for k, d in enumerate(demos):
        p = _front(d[::demo_stride], vd)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=DEMO_COLOR, lw=1.2, zorder=2,
                label="demonstrations" if k == 0 else None)
    s = np.linspace(0.0, 1.0, n_eval)
    g = _front(curve(s), vd)
    ax.plot(g[:, 0], g[:, 1], g[:, 2], color=CURVE_COLOR, lw=2.2, zorder=4,
            label=f"fitted curve (J = {curve.n_segments})")
    bp = _front(curve.base_points, vd, lift=1.01)
    ax.scatter(bp[:, 0], bp[:, 1], bp[:, 2], color=BASE_COLOR, s=30, depthshade=False, zorder=5,
               edgecolors="black", linewidths=0.5, label="base points $p_j$")
    e = _front(curve.end_point[None, :], vd, lift=1.01)
    ax.scatter(e[:, 0], e[:, 1], e[:, 2], color=END_COLOR, marker="*", s=120, depthshade=False,
               zorder=6, edgecolors="black", linewidths=0.5, label=r"end $\gamma(1)$")
    if show_tangent_spaces:
        _draw_tangent_spaces(ax, curve, tangent_size)
    ax.legend(loc="upper left", fontsize=8, frameon=False)
    if title:
        ax.set_title(title)
    return fig


def _draw_tangent_spaces(ax, curve, size):
    """Tangent planes at the p_j with control points and the tangent-space segments u_j."""
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    M = curve.manifold
    t = np.linspace(0.0, 1.0, 50)[:, None]
    for j, (p, w2, w3) in enumerate(curve.segments):
        B = M.tangent_basis(p)                       # (2, 3), orthonormal, ⟂ p
        r = max(size, 1.1 * float(np.max(np.abs(B @ np.stack([w2, w3]).T))))
        corners = [p + r * (a * B[0] + b * B[1]) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        ax.add_collection3d(Poly3DCollection([corners], facecolor=(1.0, 0.85, 0.6, 0.12),
                                             edgecolor=(0.8, 0.5, 0.2, 0.5), linewidths=0.5,
                                             zorder=3))
        u = 2.0 * (1.0 - t) * t * w2 + t * t * w3
        seg = p + u
        ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color=BASE_COLOR, lw=1.0, ls="--", zorder=3.5)
        cps = np.stack([p, p + w2, p + w3])
        ax.plot(cps[:, 0], cps[:, 1], cps[:, 2], color="0.3", lw=0.6, marker="o", ms=2.5,
                zorder=3.5)


# -- components over the phase ----------------------------------------------------------------
def _component_groups(manifold):
    """[(name, labels, extract(points (N, *point_shape)) -> (N, m))] for ``manifold``."""
    kind = type(manifold).__name__
    if kind == "SO3":
        return [("quaternion", list("wxyz"), lambda x: x)]
    if kind == "SE3":
        return [("quaternion", list("wxyz"), lambda x: x[:, :4]),
                ("translation", list("xyz"), lambda x: x[:, 4:7])]
    if kind == "SPD":
        n = manifold.n
        iu = np.triu_indices(n, 1)
        groups = [("diagonal", [f"$A_{{{i + 1}{i + 1}}}$" for i in range(n)],
                   lambda x: np.diagonal(x, axis1=-2, axis2=-1))]
        if n > 1:
            groups.append(("off-diagonal", [f"$A_{{{i + 1}{j + 1}}}$" for i, j in zip(*iu)],
                           lambda x: x[:, iu[0], iu[1]]))
        return groups
    shape = tuple(manifold.point_shape)
    if len(shape) != 1:
        return [("entry", [str(i) for i in range(int(np.prod(shape)))],
                 lambda x: x.reshape(x.shape[0], -1))]
    return [("coordinate", [f"$x_{i + 1}$" for i in range(shape[0])], lambda x: x)]


def plot_components(curve, demos, phases=None, n_eval: int = 400, fig=None,
                    title: str | None = None, separate: bool | None = None):
    """A curve's components over the phase s, demos (light) against the curve (dark).

    SO(3): quaternion ``w, x, y, z`` (one panel each); SE(3): the quaternion row and the
    translation row; SPD(n): diagonal and off-diagonal entries (one panel each, one colour per
    entry); other manifolds: the flattened coordinates. Quaternion signs of the demos are
    aligned with the curve at the same phase (q and −q are the same rotation).

    Parameters
    ----------
    curve : BezierCurve
    demos : list of (I_k, *point_shape) arrays
    phases : list of (I_k,) phases of the demos (default: uniform in [0, 1])
    separate : one panel per component (default: yes when a group has ≤ 4 components)

    Returns
    -------
    matplotlib.figure.Figure
    """
    M = curve.manifold
    demos = _as_demo_list(demos, len(M.point_shape))
    phases = _phases(demos, phases)
    groups = _component_groups(M)
    quat = type(M).__name__ in ("SO3", "SE3")
    s = np.linspace(0.0, 1.0, n_eval)
    g = np.asarray(curve(s), dtype=float)
    if quat:
        g = np.array(g)
        g[:, :4] = _continuous_quaternions(g[:, :4])
    dd = []
    for d, sd in zip(demos, phases):
        d = np.array(d, dtype=float)
        if quat:
            ref = _align_quaternions(np.asarray(curve(sd), dtype=float)[:, :4],
                                     _interp_rows(sd, s, g[:, :4]))
            d[:, :4] = _align_quaternions(d[:, :4], ref)
        dd.append(d)
    panels = []
    for title_g, labels, ext in groups:
        sep = (len(labels) <= 4) if separate is None else separate
        panels.append((title_g, labels, ext, sep))
    ncols = max(len(lab) if sep else 1 for _, lab, _, sep in panels)
    if fig is None:
        fig = _new_figure((max(2.6 * ncols + 0.6, 8.0), 2.6 * len(panels) + 0.4))
    axes = fig.subplots(len(panels), ncols, squeeze=False, sharex=True)
    for r, (title_g, labels, ext, sep) in enumerate(panels):
        gc = ext(g)
        dcs = [ext(d) for d in dd]
        colors = _entry_colors(len(labels))
        for c, lab in enumerate(labels):
            ax = axes[r, c if sep else 0]
            col = CURVE_COLOR if sep else colors[c]
            for k, (dc, sd) in enumerate(zip(dcs, phases)):
                ax.plot(sd, dc[:, c], color=DEMO_COLOR if sep else col, alpha=1.0 if sep else 0.25,
                        lw=0.9, label="demos" if (k == 0 and c == 0 and sep) else None)
            ax.plot(s, gc[:, c], color=col, lw=2.0,
                    label=("curve" if c == 0 else None) if sep else lab)
            if sep:
                ax.set_title(f"{title_g} {lab}", fontsize=9)
        if not sep:
            axes[r, 0].set_title(f"{title_g} entries (demos light, curve dark)", fontsize=9)
            if len(labels) > 8:   # many entries: legend beside the panel
                axes[r, 0].legend(fontsize=7, ncol=2, frameon=False, loc="upper left",
                                  bbox_to_anchor=(1.01, 1.0))
            else:
                axes[r, 0].legend(fontsize=7, ncol=len(labels), frameon=False, loc="best")
        for c in range(len(labels) if sep else 1, ncols):
            axes[r, c].set_visible(False)
    if panels[0][3]:
        axes[0, 0].legend(fontsize=7, frameon=False)
    for c in range(ncols):  # x labels on the lowest visible panel of each column
        visible = [r for r in range(len(panels)) if axes[r, c].get_visible()]
        if visible:
            axes[visible[-1], c].set_xlabel("phase $s$")
            axes[visible[-1], c].xaxis.set_tick_params(labelbottom=True)
    for j in range(1, curve.n_segments):
        for ax in axes.ravel():
            ax.axvline(j / curve.n_segments, color="0.85", lw=0.6, zorder=0)
    fig.suptitle(title or f"{M.name}: fitted curve (J = {curve.n_segments}) vs demos", fontsize=10)
    return fig


def _interp_rows(sq, s, g):
    """Row-wise linear interpolation of g (N, m) sampled at s (N,) to the phases sq."""
    return np.stack([np.interp(sq, s, g[:, i]) for i in range(g.shape[1])], axis=-1)


# -- SPD(2) -----------------------------------------------------------------------------------
def _ellipse(ax, A, center, scale, **kw):
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    from matplotlib.patches import Ellipse

    lam, V = np.linalg.eigh(0.5 * (A + A.T))
    lam = np.clip(lam, 0.0, None)
    angle = float(np.rad2deg(np.arctan2(V[1, 1], V[0, 1])))
    e = Ellipse(center, width=2 * scale * np.sqrt(lam[1]), height=2 * scale * np.sqrt(lam[0]),
                angle=angle, **kw)
    ax.add_patch(e)
    return e


def plot_spd2_ellipses(curve, data, phases=None, n_ellipses: int = 11, n_eval: int = 400,
                       fig=None, title: str | None = None):
    """SPD(2) matrices as ellipses {x : xᵀA⁻¹x = 1} along the phase, and their entries over s.

    Top: at ``n_ellipses`` phases the curve's ellipse (dark outline) over the demos' ellipses at
    the nearest sample (light fill), centred at (s, 0) and scaled by one common factor.
    Bottom: A₁₁, A₁₂, A₂₂ over the phase, demos (light) and curve (dark).

    Parameters
    ----------
    curve : BezierCurve on SPD(2)
    data : list of (I_k, 2, 2) SPD matrices (the demos)
    phases : list of (I_k,) phases of the demos (default: uniform)

    Returns
    -------
    matplotlib.figure.Figure
    """
    M = curve.manifold
    if tuple(M.point_shape) != (2, 2):
        raise ValueError(f"plot_spd2_ellipses needs a curve on SPD(2), got {M.name}")
    data = _as_demo_list(data, 2)
    phases = _phases(data, phases)
    if fig is None:
        fig = _new_figure((9.0, 5.6))
    ax_e, ax_c = fig.subplots(2, 1, height_ratios=[1.1, 1.0])
    sk = np.linspace(0.0, 1.0, n_ellipses)
    gk = np.asarray(curve(sk), dtype=float)
    dk = []
    for d, sd in zip(data, phases):
        idx = np.abs(sd[None, :] - sk[:, None]).argmin(axis=1)
        dk.append(d[idx])
    allm = np.concatenate([gk] + dk, axis=0)
    rmax = float(np.sqrt(np.max(np.linalg.eigvalsh(0.5 * (allm + np.swapaxes(allm, -1, -2))))))
    spacing = 1.0 / max(n_ellipses - 1, 1)
    scale = 0.48 * spacing / max(rmax, 1e-12)
    for k, s in enumerate(sk):
        for d in dk:
            _ellipse(ax_e, d[k], (s, 0.0), scale, facecolor=DEMO_COLOR, edgecolor="none", alpha=0.35)
        _ellipse(ax_e, gk[k], (s, 0.0), scale, facecolor="none", edgecolor=CURVE_COLOR, lw=1.6)
        ax_e.plot([s], [0.0], marker="+", color=CURVE_COLOR, ms=4)
    ax_e.set_xlim(-0.6 * spacing, 1.0 + 0.6 * spacing)
    ax_e.set_ylim(-0.6 * spacing, 0.6 * spacing)
    ax_e.set_aspect("equal")
    ax_e.set_yticks([])
    ax_e.set_xlabel("phase $s$")
    ax_e.set_title(r"ellipses $\{x: x^\top A^{-1} x = 1\}$ (demos light, curve dark outline)",
                   fontsize=9)
    s = np.linspace(0.0, 1.0, n_eval)
    g = np.asarray(curve(s), dtype=float)
    entries = ((0, 0, "$A_{11}$"), (0, 1, "$A_{12}$"), (1, 1, "$A_{22}$"))
    for c, (i, j, lab) in enumerate(entries):
        col = ENTRY_COLORS[c]
        for d, sd in zip(data, phases):
            ax_c.plot(sd, d[:, i, j], color=col, alpha=0.25, lw=0.9)
        ax_c.plot(s, g[:, i, j], color=col, lw=2.0, label=lab)
    for j in range(1, curve.n_segments):
        ax_c.axvline(j / curve.n_segments, color="0.85", lw=0.6, zorder=0)
    ax_c.set_xlabel("phase $s$")
    ax_c.set_title("entries over the phase (demos light, curve dark)", fontsize=9)
    ax_c.legend(fontsize=8, ncol=3, frameon=False)
    fig.suptitle(title or f"SPD(2): fitted curve (J = {curve.n_segments}) vs demos", fontsize=10)
    return fig


def save_figure(fig, path, dpi: int = 130):
    """``fig.savefig(path)`` after creating the parent folder; returns the path."""

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


__all__ = ["plot_sphere", "plot_s2_fit", "plot_components", "plot_spd2_ellipses", "save_figure"]
