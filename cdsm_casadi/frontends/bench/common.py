"""What the LASA-on-S² benchmarks share: the goal, the success radius, the whole-sphere grid, the
distance to the nearest demo sample, the log-map chart and a best-of timer."""
from __future__ import annotations

import time

import numpy as np

from ...geometry.manifolds import Sphere

GOAL = np.array([0.0, 0.0, 1.0])
SUCCESS_RADIUS = 0.2
EXTRA_DRAWS = 9                 # more draws of the random starts, for the path distance's spread


def nearest_dist(points, samples):
    """Geodesic distance from each of points (N, 3) to its nearest of samples (M, 3)."""
    dots = np.clip(points @ samples.T, -1.0, 1.0)
    return np.arccos(dots.max(axis=1))


def sphere_grid(n):
    """n × n (θ, φ) starts over the whole sphere, the poles left out."""
    th = np.linspace(0.0, np.pi, n + 2)[1:-1]
    ph = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    return np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1).reshape(-1, 3)


def tangent_xy(P):
    """The log map at the goal, (…, 3) → (…, 2): the chart of every figure."""
    return Sphere().log(GOAL, P)[..., :2]


def best_time(fn, n, repeats=3):
    """Best over ``repeats`` runs of the mean time of ``n`` calls of ``fn`` (after one warm call)."""
    fn()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best
