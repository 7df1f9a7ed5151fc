"""The multi-curve field as one symbolic CasADi graph (layer 3, the symbolic DS, several curves).

    F(x; P_1..P_K, H, C) = Σ_i w_i(x) f_i(x; P_i)

Each f_i is a slot's single-curve DS, ``CurveDS.function()`` (x, P) → (f, s̃, σ, π), called on
its slice of the stacked parameters [P_1..P_K]; the slots are the curves, then the bundles' far
curves (:class:`~cdsm_casadi.extensions.multi.MultiCurveDS`). The weights are its rule written
symbolically (:func:`rule_weights`; the same formulas as the numpy reference and the rollout
loop's C, so they agree to rounding): U_i = log(a_i + c_i d_i²) + λ (1 − σ_i)², a softmax of
−βU tapered to exactly 0 at a score gap T, and a goal region where one slot takes over. The
slots' parameters, the rule's numbers ``H`` (:data:`HYPER`, then the goal) and the per-slot
coefficients ``C`` (a_i, c_i, g_i: :func:`score_coefficients`; then the rollout's pruning
bounds: :func:`pruning_bounds`) are *inputs*: re-fitted curves, other bundles or other settings
need no recompile. The graph depends only on the manifold and the per-slot layouts (segments
and phase layer of each slot).

The outer graph is MX with one call node per slot: slots of one layout share one SX Function,
so generated C holds each distinct single-curve kernel once (a K-slot library compiles about as
fast as one curve's). ``rollout_block`` is a block of :data:`BLOCK` steps x_{k+1} =
exp_x(dt F(x)) mapped over :data:`BATCH` starts with the full projection of every slot at
every step (the reference); the warm-started loop is :mod:`cdsm_casadi.symbolic.multi_rollout`.

Factories only, no compiling: :mod:`cdsm_casadi.execution.multi_runtime` compiles them in process,
:mod:`cdsm_casadi.execution.multi_codegen` writes them out as C, :mod:`cdsm_casadi.evaluators.multi_evaluator` loads
that C (ctypes + numpy).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..curves.curve import flat_size
from ..geometry.manifolds import Euclidean, Sphere
from .ds_graph import renamed
from .rollout import driver_constants

#: the weight rule's numbers, in the order of the graph's input ``H`` (then the goal point, flat
#: column-major): β, λ, τ, k_NC, k_TC, 1/T (T: the score gap beyond which a slot weighs exactly
#: 0; 0: no cutoff, plain softmax), r_in and 1/(r_out − r_in) of the goal region (r_in < 0: none)
HYPER = ("sharpness", "phase_weight", "lyapunov_width", "k_nc", "k_tc", "inv_cutoff", "goal_inner",
         "goal_inv_width")
#: rows of the per-slot coefficients ``C``: a_i, c_i of the score, g_i (1: the slot that takes over
#: in the goal region)
COEFFICIENT_ROWS = ("a", "c", "goal")
BATCH = 8         # points per call of the batch functions (inputs padded)
BLOCK = 25        # rollout steps per call of the rollout block


def _shaped(v, shape):
    """Column-major flat symbol → the manifold's point/tangent shape."""
    return v if len(shape) == 1 else v.reshape((shape[0], shape[1]))


def hyper_vector(sharpness, phase_weight, lyapunov_width, k_nc, k_tc, cutoff, goal_radius, goal) -> np.ndarray:
    """H: :data:`HYPER` (``cutoff`` T: the score gap, ``inf`` for none; ``goal_radius`` r: the goal
    region r_in = r, r_out = 2 r, 0 for none), then ``goal`` flattened column-major."""
    inv_cut = 0.0 if not np.isfinite(cutoff) else 1.0 / float(cutoff)
    r = float(goal_radius)
    inner, inv_width = (r, 1.0 / r) if r > 0 else (-1.0, 1.0)
    g = np.asarray(goal, dtype=float)
    g = g.ravel() if g.ndim == 1 else g.T.ravel()
    return np.concatenate([[sharpness, phase_weight, lyapunov_width, k_nc, k_tc, inv_cut, inner, inv_width], g])


def score_coefficients(n_curves: int, n_far: int, eps: float, reach: float, discount: float) -> np.ndarray:
    """C (3 × (n_curves + n_far)): the score U_i = log(a_i + c_i d_i²) + … of each slot: a curve
    (a, c) = (ε², 1), a far curve (ρ², discount); g_i = 1 for the slot that takes over in the goal
    region (the first far curve, or curve 0 where there is none), 0 for the others."""
    a = [eps ** 2] * n_curves + [reach ** 2] * n_far
    c = [1.0] * n_curves + [discount] * n_far
    g = [0.0] * (n_curves + n_far)
    g[n_curves if n_far else 0] = 1.0
    return np.array([a, c, g], dtype=float)


#: dense samples per segment of the curves whose distances :func:`pruning_bounds` bounds, and
#: sub-steps per grid cell of the chord sums that bound a cell's arc length
BOUND_DENSE = 64
BOUND_SUBSTEPS = 4
#: points per grid cell from which :func:`pruning_bounds` bounds the grid radius ρ
GRID_SUBSTEPS = 16
#: the chord sums' safety factor on arc lengths (a chord sum of n sub-steps underestimates the
#: arc by ≈ κ²h²/24 relatively: ≤ 1e-4 for these curves; 2 % is margin)
ARC_MARGIN = 1.02


def bound_rows(layouts) -> int:
    """Rows of C: the rule's 3, then per other slot one lower bound per grid cell of the slot's
    own grid (:func:`pruning_bounds`), padded to the largest grid."""
    G = max(lay.grid_phases_count for lay in layouts)
    return len(COEFFICIENT_ROWS) + len(layouts) * (G - 1)


def _segment_points(M, P, c, k, t):
    """Points of segment k of a slot's extended curve at local parameters t (numpy, vectors)."""
    npt, ntg = c["NPT"], c["NTG"]
    p = P[k * npt:(k + 1) * npt]
    w2 = P[c["OFF_W2"] + k * ntg:c["OFF_W2"] + (k + 1) * ntg]
    w3 = P[c["OFF_W3"] + k * ntg:c["OFF_W3"] + (k + 1) * ntg]
    t = np.asarray(t, dtype=float)[:, None]
    u = 2 * (1 - t) * t * w2[None] + t * t * w3[None]
    return np.asarray(M.exp(np.broadcast_to(p, u.shape), u), dtype=float)


def _curve_at(M, P, c, s):
    """γ(s) of a slot's extended curve at phases s (the segment with knots[k] <= s < knots[k+1])."""
    knots = P[c["OFF_KNOTS"]:c["OFF_KNOTS"] + c["K"] + 1]
    s = np.clip(np.asarray(s, dtype=float), knots[0], knots[-1])
    k = np.clip(np.searchsorted(knots, s, side="right") - 1, 0, c["K"] - 1)
    out = np.empty((s.size, c["NPT"]))
    for kk in np.unique(k):
        m = k == kk
        out[m] = _segment_points(M, P, c, kk, (s[m] - knots[kk]) / (knots[kk + 1] - knots[kk]))
    return out


def pruning_bounds(manifold, layouts, params) -> np.ndarray:
    """((rows − 3) × K): for slot i (column), per other slot j a block of lower bounds, one per
    cell [g_k, g_{k+1}] of slot i's grid phases: L_ij[k] ≤ d(γ_i(s), γ_j) for every s in the
    cell (γ_j the extended curve). With them the rollout loop bounds a left-out slot j from the
    best slot i's phase σ_i and distance d_i: d_j(x) ≥ d(γ_i(σ_i), γ_j) − d(x, γ_i(σ_i)) ≥
    L_ij[cell(σ_i)] − d_i (triangle inequality), a bound that does not decay as x moves along
    slot i. Each cell is cut into BOUND_SUBSTEPS pieces with points y_m; D_m ≤ d(y_m, γ_j) is the
    distance to BOUND_DENSE samples per segment of γ_j less half their largest spacing (every
    point of γ_j is that close to a sample), ℓ_m ≥ the arc from y_m to y_{m+1} (their distance ×
    ARC_MARGIN), and L = min_m (D_m + D_{m+1} − ℓ_m) / 2, at least 0 (d(·, γ_j) is 1-Lipschitz).

    The diagonal block (j = i, never read as a pair bound) holds in its first row slot i's grid
    radius ρ_i: every point of γ_i lies within ρ_i of one of its grid samples (the ones its
    projection's grid scan compares with), so d(x, γ_i) ≥ min_k d(x, g_k) − ρ_i, the loop's
    cheap proof that a returning slot still weighs 0. ρ_i = ARC_MARGIN × the largest distance of
    GRID_SUBSTEPS + 1 points per grid cell to their nearest grid sample, plus half the largest arc
    between two of them (every point of the cell is that close to one of them); 0 (no proof)
    where the grid does not span the extended curve's phases.
    S² and ℝⁿ only (elsewhere zeros: no bound, the loop keeps its path-length bound)."""
    K = len(layouts)
    G = max(lay.grid_phases_count for lay in layouts)
    out = np.zeros((K * (G - 1), K))
    M = manifold
    if type(M) not in (Sphere, Euclidean):
        return out
    sphere = isinstance(M, Sphere)

    def nearest(A, B):      # each row of A: its distance to the nearest row of B
        if sphere:          # arccos is decreasing: the largest dot product is the nearest
            return np.arccos(np.clip((A @ B.T).max(axis=1), -1.0, 1.0))
        return np.sqrt(np.maximum((A * A).sum(1) + ((B * B).sum(1)[None] - 2 * A @ B.T).min(axis=1), 0.0))

    def edist(A, B):        # row by row
        return np.arccos(np.clip(np.sum(A * B, axis=-1), -1.0, 1.0)) if sphere else np.linalg.norm(A - B, axis=-1)

    cs = [driver_constants(lay) for lay in layouts]
    dense, rho, subs, arcs, grid_rho = [], [], [], [], []
    for c, P in zip(cs, params):
        P = np.asarray(P, dtype=float)
        gs = P[c["OFF_GS"]:c["OFF_GS"] + c["G"]]
        q = np.concatenate([_segment_points(M, P, c, k, np.linspace(0, 1, BOUND_DENSE + 1)) for k in range(c["K"])])
        dense.append(q)
        # every point of γ_j is within half an arc between neighbouring dense samples of one of them
        rho.append(0.5 * ARC_MARGIN * float(edist(q[:-1], q[1:]).max()))
        # the grid samples as the grid scan sees them (S², ℝⁿ: a sample's features are its point)
        knots = P[c["OFF_KNOTS"]:c["OFF_KNOTS"] + c["K"] + 1]
        gp = P[c["OFF_GF"]:c["OFF_GF"] + c["NF"] * c["G"]].reshape(c["G"], c["NF"])
        fine = np.linspace(gs[:-1], gs[1:], GRID_SUBSTEPS + 1).T                    # (G − 1, n + 1)
        fp = _curve_at(M, P, c, fine.ravel()).reshape(fine.shape + (c["NPT"],))
        half = 0.5 * ARC_MARGIN * float(edist(fp[:, :-1], fp[:, 1:]).max())       # ≥ half a sub-arc
        covered = c["NF"] == c["NPT"] and gs[0] <= knots[0] and gs[-1] >= knots[-1]
        grid_rho.append(ARC_MARGIN * float(nearest(fp.reshape(-1, c["NPT"]), gp).max()) + half if covered else 0.0)
        sub = np.linspace(gs[:-1], gs[1:], BOUND_SUBSTEPS + 1).T            # (G − 1, n + 1)
        pts = _curve_at(M, P, c, sub.ravel()).reshape(sub.shape + (c["NPT"],))
        subs.append(pts)
        arcs.append(ARC_MARGIN * edist(pts[:, :-1], pts[:, 1:]))          # (G − 1, n)
    for i in range(K):
        Gi, n1 = subs[i].shape[0], subs[i].shape[1]
        out[i * (G - 1), i] = grid_rho[i]
        Y = subs[i].reshape(Gi * n1, -1)
        for j in range(K):
            if j == i:
                continue
            D = (nearest(Y, dense[j]) - rho[j]).reshape(Gi, n1)
            L = np.maximum(0.5 * (D[:, :-1] + D[:, 1:] - arcs[i]).min(axis=1), 0.0)
            out[j * (G - 1):j * (G - 1) + Gi, i] = L
    return out


def taper(u):
    """ψ(u) = (1 − u)³ (1 + 3u) on u ∈ [0, 1] (Wendland's C² function: ψ(0) = 1, ψ(1) = 0, ψ'(0) =
    ψ'(1) = ψ''(1) = 0), numpy or CasADi; u is clipped to [0, 1] by the caller."""
    v = 1 - u
    return v * v * v * (1 + 3 * u)       # products, not pow: the generated C calls no libm here


def rule_weights(U, D_goal, H, G, active=None):
    """The weights w (K × 1) of the rule (SX): U (K × 1) the scores, D_goal the distance to the goal,
    H as :data:`HYPER`, G (K × 1) the goal row of C, ``active`` (K × 1, 1/0; None: all): slots
    left out by the rollout loop, whose weights it proved to be exactly 0.

        t_i = U_i − min_j U_j,  ŵ_i = e^{−β t_i} ψ(min(t_i / T, 1)),  w_soft = ŵ / Σ ŵ
        b = ψ(clip((d_goal − r_in) / (r_out − r_in), 0, 1)),  w = (1 − b) w_soft + b G / Σ G
    """
    beta, inv_cut, r_in, inv_w = H[0], H[5], H[6], H[7]
    if active is not None:      # a left-out slot counts as the best one (no underflow), times 0
        best = ca.mmin(ca.if_else(active > 0, U, 1e300))
        U = ca.if_else(active > 0, U, best)
    t = U - ca.mmin(U)
    u = ca.fmin(t * inv_cut, 1)
    e = ca.exp(-beta * t) * taper(u)
    if active is not None:
        e = e * active
    w_soft = e / ca.sum1(e)
    b = taper(ca.fmin(ca.fmax((D_goal - r_in) * inv_w, 0), 1))
    return (1 - b) * w_soft + b * G / ca.sum1(G)


def goal_distance_function(manifold, prefix):
    """SX Function (x, H) → d(x, goal), the goal being H's last point entries."""
    M = manifold
    npt = flat_size(M.point_shape)
    x, H = ca.SX.sym("x", npt), ca.SX.sym("H", len(HYPER) + npt)
    d2 = ca.fmax(M.sq_dist(_shaped(x, M.point_shape), _shaped(H[len(HYPER):], M.point_shape)), 0)
    return ca.Function(f"{prefix}_goal_dist", [x, H], [ca.sqrt(d2)], ["x", "H"], ["d"])


def _sq_dist_function(manifold, prefix):
    """SX Function (x, y) → max(d²(x, y), 0), one kernel called once per curve."""
    M = manifold
    npt = flat_size(M.point_shape)
    x, y = ca.SX.sym("x", npt), ca.SX.sym("y", npt)
    d2 = ca.fmax(M.sq_dist(_shaped(x, M.point_shape), _shaped(y, M.point_shape)), 0)
    return ca.Function(f"{prefix}_sq_dist", [x, y], [d2])


def combine_function(manifold, K: int, prefix: str = "cdsm_multi", rows: int = len(COEFFICIENT_ROWS)):
    """SX Function (F, S, SIG, D2, DG, H, C) → (f, weights, s, sigma, dist, V): the weight rule of
    :class:`cdsm_casadi.extensions.multi.MultiCurveDS` (:func:`rule_weights`) on the K single-curve
    outputs (columns), the squared distances d_i² = d²(x, π_i(x)) and the distance DG to the goal."""
    M = manifold
    ntg, npt = flat_size(M.tangent_shape), flat_size(M.point_shape)
    F = ca.SX.sym("F", ntg, K)
    S, SIG, D2 = ca.SX.sym("S", 1, K), ca.SX.sym("SIG", 1, K), ca.SX.sym("D2", 1, K)
    DG = ca.SX.sym("DG")
    H, Cf = ca.SX.sym("H", len(HYPER) + npt), ca.SX.sym("C", rows, K)
    lam, tau, k_nc, k_tc = H[1], H[2], H[3], H[4]
    d2 = D2.T
    sig = SIG.T
    U = ca.log(Cf[0, :].T + Cf[1, :].T * d2) + lam * (1 - sig) ** 2
    w = rule_weights(U, DG, H, Cf[2, :].T)
    Vi = 0.5 * k_nc * d2 + 0.5 * k_tc * (1 - sig) ** 2
    zv = -Vi / tau
    zmax = ca.mmax(zv)
    V = -tau * (zmax + ca.log(ca.sum1(ca.exp(zv - zmax)))) + tau * np.log(K)
    f = ca.mtimes(F, w)
    return ca.Function(f"{prefix}_combine", [F, S, SIG, D2, DG, H, Cf],
                       [f, w, S.T, sig, ca.sqrt(d2), V],
                       ["F", "S", "SIG", "D2", "DG", "H", "C"], ["f", "w", "s", "sigma", "dist", "V"])


def build_functions(manifold, kernels, sizes, prefix: str = "cdsm_multi", rows: int = len(COEFFICIENT_ROWS)):
    """The multi-curve Functions for per-curve kernels (``CurveDS.function()`` of each slot) and
    parameter sizes: ``{"f", "batch", "rollout_block"}`` named ``<prefix>_f`` etc.

    * ``f``: (x, P, H, C) → (f, w, s, sigma, dist, V), P the stacked [P_1..P_K]
    * ``batch``: (X (npt × BATCH), P, H, C) → the same, one column per point
    * ``rollout_block``: (X0 (npt × BATCH), P, H, C, dt) → X (npt·BLOCK × BATCH): BLOCK steps
    """
    M = manifold
    K = len(kernels)
    npt, ntg = flat_size(M.point_shape), flat_size(M.tangent_shape)
    distinct = {}
    for k in kernels:                    # one renamed Function per distinct kernel
        if id(k) not in distinct:
            distinct[id(k)] = renamed(k, f"{prefix}_curve{len(distinct)}")
    combine = combine_function(M, K, prefix, rows)
    sqd = _sq_dist_function(M, prefix)
    gdist = goal_distance_function(M, prefix)
    x, P = ca.MX.sym("x", npt), ca.MX.sym("P", int(sum(sizes)))
    H, A = ca.MX.sym("H", len(HYPER) + npt), ca.MX.sym("C", rows, K)
    outs, off = [], 0
    for k, n in zip(kernels, sizes):
        outs.append(distinct[id(k)](x, P[off:off + n]))
        off += n
    cols = [ca.horzcat(*[o[j] for o in outs]) for j in range(3)]
    d2 = ca.horzcat(*[sqd(x, o[3]) for o in outs])
    res = combine(cols[0], cols[1], cols[2], d2, gdist(x, H), H, A)
    names_out = ["f", "w", "s", "sigma", "dist", "V"]
    f = ca.Function(f"{prefix}_f", [x, P, H, A], res, ["x", "P", "H", "C"], names_out)
    Xs = ca.MX.sym("X", npt, BATCH)
    bres = f.map(f"{prefix}_map", "serial", BATCH, [1, 2, 3], []).call([Xs, P, H, A])
    batch = ca.Function(f"{prefix}_batch", [Xs, P, H, A], bres, ["X", "P", "H", "C"], names_out)
    xs, vs = ca.SX.sym("x", npt), ca.SX.sym("v", ntg)
    expf = ca.Function(f"{prefix}_exp", [xs, vs],
                       [ca.vec(M.exp(_shaped(xs, M.point_shape), _shaped(vs, M.tangent_shape)))])
    dt = ca.MX.sym("dt")
    step = ca.Function(f"{prefix}_step", [x, P, H, A, dt], [expf(x, dt * f(x, P, H, A)[0])])
    x1 = ca.MX.sym("x0", npt)
    traj, xk = [], x1
    for _ in range(BLOCK):
        xk = step(xk, P, H, A, dt)
        traj.append(xk)
    roll1 = ca.Function(f"{prefix}_roll1", [x1, P, H, A, dt], [ca.vertcat(*traj)])
    rmap = roll1.map(f"{prefix}_roll_map", "serial", BATCH, [1, 2, 3, 4], [])
    block = ca.Function(f"{prefix}_rollout_block", [Xs, P, H, A, dt], [rmap(Xs, P, H, A, dt)],
                        ["X0", "P", "H", "C", "dt"], ["X"])
    return {"f": f, "batch": batch, "rollout_block": block}
