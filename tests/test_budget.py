"""The energy budget of velocity-controlled robots (``cdsm_casadi.extensions.budget``).

Independent oracles, not the module's formulas:

* the energy: ½ μ v² with μ = m_R m_H / (m_R + m_H) written out from hand-picked numbers;
* the ISO/TS 15066 numbers: the permissible speed F / sqrt(μ K) from F = 300 N, K = 30 N/mm,
  m_H = 3 kg typed here (1.0 m/s for a heavy robot);
* the effective mass: twice the least kinetic energy ½ q̇ᵀ M q̇ of a random robot (M, J) whose
  contact point has unit speed along u (uᵀ J_v q̇ = 1), by SLSQP (scipy);
* the distance to the arm: dense sampling of the segments.

The claims tried to break: the applied energy never above E_max within the radius, over random
twists (up to 10 m/s), inertias and distances; ρ exactly 1 below the fade (the mobile sim's
results unchanged); ρ C¹ in the distance and along a ray of twists (finite differences: the slope
has no jump at the joins of the fade); ρ non-increasing in the commanded speed, the applied speed
non-decreasing; ρ non-decreasing in the distance.
"""
from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from cdsm_casadi.extensions.budget import (ISO_UPPER_ARM_MASS, VelocityBudget, distance_to_keypoints,
                                           effective_mass)

scipy_optimize = pytest.importorskip("scipy.optimize")

#: the applied energy vs E_max: sat(E) ≤ E_max exactly in real arithmetic; the square root and the
#: products of the scale round to a few ulps
ROUND = 1e-12
#: finite-difference step and the slope jump allowed across a join: ρ is C¹ with a bounded second
#: derivative, so neighbouring central differences differ by O(h · max|ρ''|)
H = 1e-6


def _random_spd(rng, n, lo=0.2, hi=5.0):
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return Q @ np.diag(rng.uniform(lo, hi, n)) @ Q.T


def test_energy_is_half_reduced_mass_speed_squared():
    b = VelocityBudget(robot_mass=2.0, human_mass=3.0)
    # μ = 2·3/5 = 1.2 kg; v = 0.5 m/s → E = ½ · 1.2 · 0.25 = 0.15 J
    assert b.energy(np.array([0.3, -0.2, 0.1, 0.3, 0.4, 0.0])) == pytest.approx(0.15, rel=1e-14)
    assert b.energy(np.array([0.0, 0.0, 0.5])) == pytest.approx(0.15, rel=1e-14)
    # the lever: s = |v| + r|ω| = 0.5 + 0.1 · 2 = 0.7 → ½ · 1.2 · 0.49 = 0.294 J
    bl = VelocityBudget(robot_mass=2.0, human_mass=3.0, lever=0.1)
    assert bl.energy(np.array([0.0, 2.0, 0.0, 0.3, 0.4, 0.0])) == pytest.approx(0.294, rel=1e-14)


def test_iso_upper_arm_numbers():
    """ISO/TS 15066 Annex A (from memory): F = 300 N, K = 30 N/mm, m_H = 3 kg → the permissible
    relative speed F / sqrt(μ K): 1.0 m/s for a heavy robot (μ → 3 kg), 1.2247 m/s for a 6 kg
    one (μ = 2 kg); the energy at that speed is E_max = 300² / (2 · 30 000) = 1.5 J."""
    F, K = 300.0, 30_000.0
    b = VelocityBudget()
    assert b.energy_max == pytest.approx(1.5, rel=1e-15) and ISO_UPPER_ARM_MASS == 3.0
    assert b.permissible_speed(np.inf) == pytest.approx(1.0, rel=1e-12)
    assert b.permissible_speed(6.0) == pytest.approx(F / np.sqrt(2.0 * K), rel=1e-12)
    assert VelocityBudget(robot_mass=6.0).energy(np.array([F / np.sqrt(2.0 * K), 0, 0])) == pytest.approx(1.5)


def test_effective_mass_is_the_least_kinetic_energy_along_the_direction():
    """m_R(u) = 2 min {½ q̇ᵀ M q̇ : uᵀ J_v q̇ = 1}, for a random 7-joint robot, Λ = (J M⁻¹ Jᵀ)⁻¹ in
    the order (ω, v); and the largest over directions (direction=None) bounds every one."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        M = _random_spd(rng, 7, 0.05, 3.0)
        J = rng.normal(size=(6, 7))                     # rows (ω, v)
        lam = np.linalg.inv(J @ np.linalg.solve(M, J.T))
        lam = 0.5 * (lam + lam.T)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        a = J[3:].T @ u
        res = scipy_optimize.minimize(lambda qd: qd @ M @ qd, np.zeros(7), jac=lambda qd: 2 * M @ qd,
                                      constraints=[{"type": "eq", "fun": lambda qd: a @ qd - 1.0,
                                                    "jac": lambda qd: a}],
                                      method="SLSQP", options={"ftol": 1e-15, "maxiter": 500})
        assert res.success
        assert effective_mass(lam, u) == pytest.approx(res.fun, rel=1e-6)     # SLSQP's accuracy
        # the translational Λ_v = ((J M⁻¹ Jᵀ)_vv)⁻¹ gives the same mass
        lam_v = np.linalg.inv((J @ np.linalg.solve(M, J.T))[3:, 3:])
        assert effective_mass(0.5 * (lam_v + lam_v.T), u) == pytest.approx(res.fun, rel=1e-6)
        assert effective_mass(lam) >= effective_mass(lam, u) * (1 - 1e-12)
    # a point mass: m along every direction
    assert effective_mass(4.0 * np.eye(3), np.array([0.6, 0.8, 0.0])) == pytest.approx(4.0, rel=1e-14)


def test_applied_energy_never_exceeds_the_budget_near_the_person():
    rng = np.random.default_rng(0)
    for b in (VelocityBudget(), VelocityBudget(energy_max=0.05, energy_band=0.05, lever=0.1),
              VelocityBudget(energy_max=0.2, energy_band=0.01, radius=0.0, blend=0.1)):
        n = 4000
        xi = rng.normal(size=(n, 6)) * rng.uniform(0, 10, (n, 1))
        lam = np.array([_random_spd(rng, 6) for _ in range(n)])
        d = rng.uniform(0, b.radius, n)
        applied, rho = b.apply(xi, d, inertia=lam)
        assert np.all((rho > 0) & (rho <= 1))
        E = b.energy(applied, inertia=lam)
        assert E.max() <= b.energy_max * (1 + ROUND), E.max()
        assert E.max() > 0.99 * b.energy_max          # the cap is reached, not undercut
        # away from the person the budget relaxes: ρ never smaller than at the radius, 1 beyond
        far = rng.uniform(b.radius, b.radius + 2 * b.blend, n)
        rho_far = b.scale(xi, far, inertia=lam)
        assert np.all(rho_far >= rho - ROUND)
        assert np.all(rho_far[far >= b.radius + b.blend] == 1.0)


def test_rho_is_exactly_one_below_the_fade():
    """Below E_max − ΔE the twist is untouched, bit for bit (so a run below it is unchanged)."""
    b = VelocityBudget(robot_mass=5.0)               # μ = 15/8 kg; E_max − ΔE = 1.125 J ↔ 1.095 m/s
    xi = np.array([0.1, 0.2, 0.3, 0.6, 0.0, 0.8])    # |v| = 1.0
    assert b.scale(xi) == 1.0
    out, rho = b.apply(xi, 0.0)
    assert rho == 1.0 and np.array_equal(out, xi)
    assert b.scale(np.zeros(6)) == 1.0
    assert b.scale(xi * 1.2) < 1.0                  # 1.2 m/s: inside the fade


def _slopes(fun, grid):
    """Central differences of fun on grid (step H)."""
    return np.array([(fun(g + H) - fun(g - H)) / (2 * H) for g in grid])


def test_rho_is_c1_along_a_ray_and_in_the_distance():
    b = VelocityBudget(robot_mass=4.0, radius=0.2, blend=0.3)
    xi = np.array([0.0, 0.0, 0.0, 0.6, 0.0, 0.8])    # unit speed
    mu = 4.0 * 3.0 / 7.0
    E0, E1 = b.energy_max - b.band, b.energy_max + b.band
    c0, c1 = np.sqrt(2 * E0 / mu), np.sqrt(2 * E1 / mu)
    for d in (0.0, 0.35):
        ray = lambda c: b.scale(c * xi, d)          # noqa: E731
        for c in (c0, c1, 0.5 * (c0 + c1)):          # both joins of the fade and inside it
            left = (ray(c - H) - ray(c - 2 * H)) / H
            right = (ray(c + 2 * H) - ray(c + H)) / H
            assert abs(left - right) < 1e-4, (c, left, right)
        grid = np.linspace(0.5 * c0, 1.5 * c1, 400)
        s = _slopes(ray, grid)
        assert np.abs(np.diff(s)).max() < 0.05 * np.abs(s).max()   # no slope jump between neighbours
    dist = lambda d: b.scale(2.0 * c1 * xi, d)      # noqa: E731
    for d in (b.radius, b.radius + b.blend, b.radius + 0.4 * b.blend):
        left = (dist(d - H) - dist(d - 2 * H)) / H
        right = (dist(d + 2 * H) - dist(d + H)) / H
        assert abs(left - right) < 1e-4, (d, left, right)


def test_monotone_in_speed_and_distance():
    b = VelocityBudget(energy_max=0.3, robot_mass=2.0)
    xi = np.array([0.1, -0.2, 0.3, 0.3, -0.4, 0.5])
    c = np.linspace(0.0, 5.0, 2001)
    rho = b.scale(c[:, None] * xi, np.zeros_like(c))
    assert np.all(np.diff(rho) <= ROUND)                       # ρ non-increasing
    assert np.all(np.diff(rho * c) >= -ROUND)                  # the applied speed non-decreasing
    d = np.linspace(0.0, 1.0, 501)
    rho_d = b.scale(np.broadcast_to(3.0 * xi, (d.size, 6)), d)
    assert np.all(np.diff(rho_d) >= -ROUND) and rho_d[0] < 0.5 and rho_d[-1] == 1.0


def test_batched_equals_one_by_one_and_threads_agree():
    rng = np.random.default_rng(1)
    b = VelocityBudget(energy_max=0.1)
    xi = rng.normal(size=(50, 6))
    lam = np.array([_random_spd(rng, 6) for _ in range(50)])
    d = rng.uniform(0, 1, 50)
    batch = b.scale(xi, d, inertia=lam)
    one = np.array([b.scale(x, di, inertia=L) for x, di, L in zip(xi, d, lam)])
    assert np.allclose(batch, one, rtol=0, atol=1e-15)
    out = [None] * 4

    def work(i):
        out[i] = b.scale(xi, d, inertia=lam)
    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(np.array_equal(o, batch) for o in out)
    with pytest.raises(dataclasses.FrozenInstanceError):
        b.energy_max = 2.0


def test_distance_to_keypoints_against_sampled_segments():
    rng = np.random.default_rng(2)
    kp = rng.normal(size=(3, 3)) * 0.3
    pts = rng.normal(size=(200, 3)) * 0.5
    s = np.linspace(0, 1, 20001)[:, None]
    dense = np.concatenate([kp[0] + s * (kp[1] - kp[0]), kp[1] + s * (kp[2] - kp[1])])
    ref = np.min(np.linalg.norm(pts[:, None] - dense[None], axis=-1), axis=1)
    seg = max(np.linalg.norm(kp[1] - kp[0]), np.linalg.norm(kp[2] - kp[1]))
    got = distance_to_keypoints(pts, kp)
    assert np.all(got <= ref + 1e-12) and np.all(ref - got <= seg / 20000)   # the sampling's step
    assert distance_to_keypoints(np.array([1.0, 2.0, 2.0]), np.zeros((1, 3))) == pytest.approx(3.0)


@pytest.mark.parametrize("kw, match", [
    ({"energy_max": 0.0}, "energy_max must be finite and > 0"),
    ({"energy_max": np.nan}, "energy_max must be finite"),
    ({"human_mass": -1.0}, "human_mass must be finite and > 0"),
    ({"robot_mass": np.inf}, "robot_mass must be finite"),
    ({"energy_band": 2.0}, "energy_band must be ≤ energy_max"),
    ({"energy_band": 0.0}, "energy_band must be finite and > 0"),
    ({"radius": -0.1}, "radius must be finite and ≥ 0"),
    ({"blend": 0.0}, "blend must be finite and > 0"),
    ({"lever": "a"}, "lever must be a number"),
])
def test_bad_parameters_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        VelocityBudget(**kw)


def test_bad_inputs_raise():
    b = VelocityBudget()
    bm = VelocityBudget(robot_mass=5.0)
    lam = np.eye(6)
    with pytest.raises(ValueError, match="twist has non-finite entries"):
        b.scale(np.array([0, 0, 0, np.nan, 0, 0]), inertia=lam)
    with pytest.raises(ValueError, match="last axis of 3 or 6"):
        b.scale(np.zeros(4), inertia=lam)
    with pytest.raises(ValueError, match="needs the robot's Cartesian inertia"):
        b.scale(np.ones(6))
    with pytest.raises(ValueError, match="not both"):
        bm.scale(np.ones(6), inertia=lam)
    with pytest.raises(ValueError, match="positive definite"):
        b.scale(np.ones(6), inertia=-lam)
    with pytest.raises(ValueError, match="symmetric"):
        b.scale(np.ones(6), inertia=lam + np.triu(np.ones((6, 6)), 1))
    with pytest.raises(ValueError, match="inertia has non-finite"):
        b.scale(np.ones(6), inertia=np.where(np.eye(6) > 0, np.inf, 0.0))
    with pytest.raises(ValueError, match="distance must be ≥ 0"):
        bm.scale(np.ones(6), -0.1)
    with pytest.raises(ValueError, match="distance has non-finite"):
        bm.scale(np.ones(6), np.nan)
    with pytest.raises(ValueError, match="unit vector"):
        effective_mass(lam, np.array([1.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="keypoints must be"):
        distance_to_keypoints(np.zeros(3), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="needs a robot_mass"):
        b.permissible_speed()
