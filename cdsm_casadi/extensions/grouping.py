"""Group demonstrations by the shape of their whole path on the manifold.

Distance between two demos: the discrete Fréchet distance (Eiter & Mannila 1994) with geodesic
point distances, on each demo resampled to ``n_points`` samples at equal arc-length spacing
(chosen from the demo's own samples: points stay exact, the rest at the start and the
sampling rate do not count). Grouping: average-linkage agglomerative clustering of those
distances (scipy), deterministic for given demos.

Number of groups (``n_groups=None``), from the merge heights h_1 ≤ … ≤ h_{K−1} of the tree
and a separation floor h_min = ``min_separation`` × the demos' median path length (0.3 by
default; LASA: demos of one shape lie within 0.16 path lengths of each other, the modes of the
multimodal shapes ≥ 0.8 apart). Splitting into g groups undoes the last g − 1 merges: its
separation is h_{K−g+1} (the merge that would join two of them) and its *gap*
h_{K−g+1} / h_{K−g} (how much farther apart the groups are than the demos within them).

* every demo its own group if even the closest pair is separated: h_1 ≥ h_min;
* else the g ∈ [2, K − 1] with the largest gap among those with gap ≥ ``min_gap`` (2.5) and
  separation ≥ h_min;
* else one group.

Layer 6 (extensions): on :func:`cdsm_casadi.curves.fitting.fit_curve`.
"""
from __future__ import annotations

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.distance import squareform

from ..core.messages import show
from ..curves.fitting import fit_curve, validate_demos
from ..geometry.manifolds import Manifold

#: samples of each curve a far curve is fitted to (:func:`far_curves`)
FAR_SAMPLES = 100


def resample_arclength(manifold: Manifold, demo: np.ndarray, n_points: int) -> np.ndarray:
    """``n_points`` samples of a demo (I, *point_shape) at equal arc-length spacing: for each
    target length, the first sample that has covered it (first and last samples kept)."""
    d = np.asarray(demo, dtype=float)
    if d.shape[0] <= n_points:
        return d.copy()
    steps = np.asarray(manifold.dist(d[:-1], d[1:]), dtype=float).reshape(-1)
    cum = np.concatenate([[0.0], np.cumsum(steps)])
    if cum[-1] <= 0:
        return d[np.linspace(0, d.shape[0] - 1, n_points).round().astype(int)]
    targets = np.linspace(0.0, cum[-1], n_points)
    idx = np.minimum(np.searchsorted(cum, targets, side="left"), d.shape[0] - 1)
    idx[0], idx[-1] = 0, d.shape[0] - 1
    return d[idx]


def _pairwise_dist(manifold, a, b):
    """(n, m) geodesic distances between the samples of a (n, *ps) and b (m, *ps)."""
    n, m = a.shape[0], b.shape[0]
    A = np.repeat(a, m, axis=0)
    B = np.tile(b, (n,) + (1,) * (b.ndim - 1))
    return np.asarray(manifold.dist(A, B), dtype=float).reshape(n, m)


def frechet_distance(manifold: Manifold, a: np.ndarray, b: np.ndarray) -> float:
    """Discrete Fréchet distance between two sample sequences (n, *ps), (m, *ps) on a manifold:
    min over monotone couplings of the largest geodesic distance between coupled samples.

    Dynamic programme c[i, j] = max(D[i, j], min(c[i−1, j], c[i, j−1], c[i−1, j−1])),
    evaluated by anti-diagonals (n + m − 1 vectorised steps)."""
    D = _pairwise_dist(manifold, np.asarray(a, float), np.asarray(b, float))
    n, m = D.shape
    c = np.full((n, m), np.inf)
    c[0, 0] = D[0, 0]
    for k in range(1, n + m - 1):
        i = np.arange(max(0, k - m + 1), min(n, k + 1))
        j = k - i
        prev = np.full(i.shape, np.inf)
        ok = i > 0
        prev[ok] = np.minimum(prev[ok], c[i[ok] - 1, j[ok]])
        ok = j > 0
        prev[ok] = np.minimum(prev[ok], c[i[ok], j[ok] - 1])
        ok = (i > 0) & (j > 0)
        prev[ok] = np.minimum(prev[ok], c[i[ok] - 1, j[ok] - 1])
        c[i, j] = np.maximum(D[i, j], prev)
    return float(c[n - 1, m - 1])


def demo_distances(manifold: Manifold, demos, n_points: int = 40) -> np.ndarray:
    """(K, K) symmetric matrix of discrete Fréchet distances between the demos, each resampled
    to ``n_points`` samples at equal arc-length spacing."""
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < 2:
        raise ValueError(f"demo_distances: n_points must be an integer ≥ 2, got {show(n_points)}")
    X, _ = validate_demos(manifold, demos)
    R = [resample_arclength(manifold, d, int(n_points)) for d in X]
    K = len(R)
    out = np.zeros((K, K))
    for i in range(K):
        for j in range(i + 1, K):
            out[i, j] = out[j, i] = frechet_distance(manifold, R[i], R[j])
    return out


def choose_n_groups(heights, h_min: float, min_gap: float) -> int:
    """The number of groups for ascending merge heights (K − 1,) by the rule of the module
    docstring."""
    h = np.asarray(heights, dtype=float)
    K = h.size + 1
    if K == 1:
        return 1
    if h[0] >= h_min:
        return K
    best, best_gap = 1, min_gap
    for g in range(2, K):
        lo, hi = h[K - g - 1], h[K - g]
        gap = hi / lo if lo > 0 else np.inf
        if hi >= h_min and gap >= best_gap and (best == 1 or gap > best_gap):
            best, best_gap = g, gap
    return best


def group_demos(manifold: Manifold, demos, n_groups: int | None = None, *, n_points: int = 40,
                min_gap: float = 2.5, min_separation: float = 0.3) -> list[list[int]]:
    """Groups of demo indices, by average-linkage clustering of the demos' discrete Fréchet
    distances (see the module docstring).

    Parameters
    ----------
    manifold, demos : K demos (I_k, *point_shape) on the manifold
    n_groups : the number of groups (1 ≤ n_groups ≤ K), or None: chosen from the merge heights
        (module docstring: the largest gap ≥ ``min_gap`` among splits separated by at least
        ``min_separation`` × the median path length)
    n_points : samples per demo for the distance (equal arc-length spacing)

    Returns
    -------
    list of groups, each a sorted list of indices; groups ordered by their smallest index.
    Deterministic: the same demos give the same groups.
    """
    if not (np.isfinite(min_gap) and min_gap > 1):
        raise ValueError(f"group_demos: min_gap must be > 1, got {show(min_gap)}")
    if not (np.isfinite(min_separation) and min_separation >= 0):
        raise ValueError(f"group_demos: min_separation must be ≥ 0, got {show(min_separation)}")
    X, _ = validate_demos(manifold, demos)
    D = demo_distances(manifold, X, n_points)
    K = D.shape[0]
    if n_groups is not None:
        if isinstance(n_groups, bool) or not isinstance(n_groups, (int, np.integer)) or not 1 <= n_groups <= K:
            raise ValueError(f"group_demos: n_groups must be an integer in [1, {K}] (the number of demos), "
                             f"got {show(n_groups)}")
        n_groups = int(n_groups)
    if K == 1:
        return [[0]]
    Z = linkage(squareform(D, checks=False), method="average")
    if n_groups is None:
        lengths = [float(np.sum(manifold.dist(d[:-1], d[1:]))) for d in X]
        n_groups = choose_n_groups(Z[:, 2], min_separation * float(np.median(lengths)), min_gap)
    if n_groups == 1:
        return [list(range(K))]
    if n_groups == K:
        return [[k] for k in range(K)]
    labels = fcluster(Z, n_groups, criterion="maxclust")
    groups: dict[int, list[int]] = {}
    for k, lab in enumerate(labels):
        groups.setdefault(int(lab), []).append(k)
    return sorted(groups.values(), key=lambda g: g[0])


def resolve_bundles(M, curves, bundles):
    """Bundles of curve indices: "auto" (``group_demos`` on the curves' samples), "one" (all
    in one) or an explicit list of index lists covering every curve once."""
    N = len(curves)
    if isinstance(bundles, str):
        if bundles == "one":
            return [list(range(N))]
        if bundles == "auto":
            if N == 1:
                return [[0]]
            s = np.linspace(0.0, 1.0, 200)
            return group_demos(M, [np.asarray(c(s), dtype=float) for c in curves])
        raise ValueError(f"MultiCurveDS: bundles must be 'auto', 'one' or a list of index lists, got {show(bundles)}")
    try:
        out = [[int(i) for i in b] for b in bundles]
    except (TypeError, ValueError):
        raise ValueError(f"MultiCurveDS: bundles must be 'auto', 'one' or a list of index lists, "
                         f"got {show(bundles)}") from None
    flat = sorted(i for b in out for i in b)
    if flat != list(range(N)) or any(not b for b in out):
        raise ValueError(f"MultiCurveDS: bundles must cover the curves 0..{N - 1} once each in non-empty "
                         f"lists, got {out}")
    return out


def far_curves(manifold: Manifold, curves, bundles, n_segments: int = 6) -> list:
    """One curve per bundle, fitted to its curves as one curve would be fitted to their demos:
    ``FAR_SAMPLES`` samples of each curve at uniform phases, the end fixed at the curves'
    shared goal, the start free (:func:`~cdsm_casadi.curves.fitting.fit_curve`'s defaults otherwise).
    ``bundles``: lists of curve indices; deterministic. Measured on LASA S² (one 12-segment
    curve per demo, the MultiCurveDS bench's random starts), against the same fit from the
    samples the curves' own timings space like their demos: path distance 0.0552 vs 0.0611 on
    Angle, 0.0650 vs 0.0955 on JShape; a start fixed at the curves' mean start: 0.0559, 0.0652."""
    out = []
    s = np.linspace(0.0, 1.0, FAR_SAMPLES)
    for b in bundles:
        members = [curves[i] for i in b]
        samples = [np.asarray(c(s), dtype=float) for c in members]
        far = fit_curve(manifold, samples, n_segments, end=np.asarray(members[0].end_point, dtype=float))
        far.info["far_of"] = list(b)
        out.append(far)
    return out
