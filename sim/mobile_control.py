"""The velocity-level controller of the mobile manipulator: one small QP per 40 Hz tick.

Given the DS body twist ξ = (ω, v) of the end effector (the library's SE(3) tangent, held
between 20 Hz DS updates), the current configuration q and the LOCAL frame Jacobian J (6 × 9,
rows (v, ω), columns u = (v_x, v_y, ω_z of the base in its own frame, q̇₁ … q̇₆)), the command
is

    u* = argmin_u  ‖J u − ν‖²_W  +  Σᵢ wᵢ(r) uᵢ²  +  w_p ‖u_arm − k_p (q_p ⊖ q)_arm‖²
         s.t.  max(−u_max, k_lim (q_min + m − q)) ≤ u ≤ min(u_max, k_lim (q_max − m − q))  (limited joints)
               −u_max ≤ u ≤ u_max                                                      (all)
               G u ≥ −k_col (d − d_min)                                    (self-collision pairs)

* ν = the DS twist in Pinocchio's LOCAL order (v, ω) (``twist_ds_to_local``, a block swap),
  first scaled down uniformly so that ‖v‖ ≤ ``v_cap`` and ‖ω‖ ≤ ``w_cap`` (the DS asks for
  2 × distance of convergence speed far from the curve; the scaling keeps the direction);
  W = ``w_task`` · diag(1, 1, 1, L², L², L²), L = ``rot_length`` m.
* base/arm weighting: the arm velocities cost ``w_arm``; the base velocities cost
  w_base(r) = w_far + (w_near − w_far)(1 − smoothstep((r − r_lo)/(r_hi − r_lo))), r = |p_ee −
  p_shoulder| / reach: the base is expensive while the arm has reach left and becomes cheap
  as the arm stretches out (r from ``r_lo`` to ``r_hi``).
* posture: the arm's velocity towards the posture q_p (the start posture) with gain k_p,
  ⊖ = ``pin.difference`` (continuous joints wrap); it keeps the arm away from its stretched
  configurations, which lets the base take over the reach.
* joint position limits: a velocity damper, k_lim = 1/``limit_horizon``, margin m, for the
  three limited joints (2, 3, 5); the other three are continuous.
* self-collision: the distances d and gradients G of ``cdsm_casadi.sim.mobile.COLLISION_PAIRS`` (arm spheres
  against the chassis box and the shoulder column; wrist and hand against the floor), a velocity
  damper with k_col = 1/``collision_horizon`` towards d_min.

Solved with CasADi's ``conic`` interface (dense: 9 variables, 18 bounds, 8 general constraints,
the collision rows), through preallocated buffers, the DAQP plugin by default (the fastest of the shipped dense solvers in ``cdsm bench sim --robot
mobile``; qpOASES and OSQP selectable). A failed solve returns u = 0 (a velocity-controlled
platform stops) and is counted in ``failures``.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from .controller import twist_ds_to_local
from .dressing import smoothstep
from .mobile import COLLISION_PAIRS, MobileRobot, collision_rows, random_configuration
from cdsm_casadi.core.messages import show

SOLVER_OPTIONS = {
    "daqp": {},
    "qpoases": {"printLevel": "none"},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000}},
    # PROXQP's default accuracy returned solutions 0.6 rad/s off DAQP's on random problems
    "proxqp": {"proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0, "max_iter": 10000}},
}


@dataclass(frozen=True)
class QPGains:
    """Weights and horizons of the velocity QP (see module doc)."""

    w_task: float = 100.0
    rot_length: float = 0.2        # m: 1 rad/s of rotation error weighs like 0.2 m/s
    v_cap: float = 0.15            # m/s, DS twist scaling
    w_cap: float = 0.6             # rad/s
    w_arm: float = 1e-2
    w_near: float = 20.0           # base weight while the arm has reach left
    w_far: float = 1e-3            # base weight once it has not
    r_lo: float = 0.55
    r_hi: float = 0.80
    w_posture: float = 0.2
    k_posture: float = 0.5         # 1/s
    limit_margin: float = 0.05     # rad
    limit_horizon: float = 0.5     # s
    d_min: float = 0.03            # m
    collision_horizon: float = 0.3  # s

    def __post_init__(self):
        for k, v in self.__dict__.items():
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"QPGains: {k} must be finite and > 0, got {show(v)}")
        if not self.r_lo < self.r_hi:
            raise ValueError(f"QPGains: need r_lo < r_hi, got {self.r_lo}, {self.r_hi}")


def cap_twist(xi: np.ndarray, v_cap: float, w_cap: float) -> np.ndarray:
    """The body twist (ω, v) scaled by one factor ≤ 1 so that ‖v‖ ≤ v_cap and ‖ω‖ ≤ w_cap."""
    xi = np.asarray(xi, dtype=float)
    nw, nv = float(np.linalg.norm(xi[:3])), float(np.linalg.norm(xi[3:]))
    s = min(1.0, v_cap / nv if nv > 0 else 1.0, w_cap / nw if nw > 0 else 1.0)
    return xi * s


@dataclass
class QPProblem:
    """One tick's QP in CasADi ``conic`` form: min ½ uᵀ H u + gᵀ u, lba ≤ A u ≤ uba, lbx ≤ u ≤ ubx."""

    H: np.ndarray
    g: np.ndarray
    A: np.ndarray
    lba: np.ndarray
    uba: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    reach_ratio: float
    w_base: float
    collision_distance: np.ndarray
    lbx_free: np.ndarray | None = None   # the bounds without the acceleration limits (None: none)
    ubx_free: np.ndarray | None = None


class VelocityQP:
    """u = (base v_x, v_y, ω_z, q̇_arm) from the DS twist, one QP per call (see module doc)."""

    def __init__(self, robot: MobileRobot, gains: QPGains = QPGains(), q_posture=None,
                 solver: str = "daqp", person_rows: int = 0):
        if solver not in SOLVER_OPTIONS:
            raise ValueError(f"VelocityQP: solver must be one of {sorted(SOLVER_OPTIONS)}, got {show(solver)}")
        self.robot, self.gains, self.solver = robot, gains, solver
        self.q_posture = robot.q_home.copy() if q_posture is None else np.array(q_posture, dtype=float)
        if self.q_posture.shape != (robot.nq,):
            raise ValueError(f"VelocityQP: q_posture must be ({robot.nq},), got {self.q_posture.shape}")
        nv, nc = robot.nv, len(COLLISION_PAIRS) + int(person_rows)
        self.person_rows = int(person_rows)
        self.relaxed = 0          # solves retried without the acceleration limits (infeasible with them)
        self.nv = nv
        L2 = gains.rot_length ** 2
        self.W = gains.w_task * np.array([1.0, 1.0, 1.0, L2, L2, L2])
        self._conic = ca.conic("mobile_qp", solver, {"h": ca.Sparsity.dense(nv, nv),
                                                     "a": ca.Sparsity.dense(nc, nv)},
                               {**SOLVER_OPTIONS[solver], "error_on_fail": False})
        # called through preallocated buffers: converting seven numpy arrays to DM costs ≈ 150 µs
        # a call, the solve itself ≈ 5–30 µs
        self._buf, self._trigger = self._conic.buffer()
        self._args = [np.zeros(self._conic.nnz_in(i)) for i in range(self._conic.n_in())]
        self._res = [np.zeros(self._conic.nnz_out(i)) for i in range(self._conic.n_out())]
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        for i, r_ in enumerate(self._res):
            self._buf.set_res(i, memoryview(r_))
        self._slot = {name: i for i, name in enumerate(self._conic.name_in())}
        self.failures = 0
        self.solves = 0

    def problem(self, q: np.ndarray, data, J: np.ndarray, xi: np.ndarray, base_R: np.ndarray,
                base_t: np.ndarray, rows=None, accel=None) -> QPProblem:
        """The QP of one tick. ``data``: Pinocchio data with joint Jacobians and frame placements
        of q; J (6, 9) the LOCAL Jacobian of the end effector (rows (v, ω)); xi (6,) the DS body
        twist (ω, v); base_R (3, 3), base_t (3,) the base pose in the world (the frame of data).
        ``rows``: (G (R, 9), lb (R,)), R = ``person_rows``: more rows G u ≥ lb (the person's);
        ``accel``: (u_prev (9,), step (9,)): the acceleration limits |u − u_prev| ≤ step, intersected
        with the bounds above (where they cannot both hold, the velocity and position limits win:
        the axis's bound is the one of the limits nearest to the step's interval)."""
        g_, r = self.gains, self.robot
        nu = twist_ds_to_local(cap_twist(xi, g_.v_cap, g_.w_cap))
        ee = data.oMf[r.ee].translation
        ratio = float(np.linalg.norm(ee - data.oMi[r.shoulder].translation)) / r.reach
        a = smoothstep((ratio - g_.r_lo) / (g_.r_hi - g_.r_lo))
        w_base = g_.w_far + (g_.w_near - g_.w_far) * (1.0 - a)
        JW = J.T * self.W
        H = JW @ J
        lin = JW @ nu
        diag = np.full(self.nv, g_.w_arm)
        diag[:3] = w_base
        diag[3:] += g_.w_posture
        H[np.diag_indices(self.nv)] += diag
        e = pin.difference(r.model, q, self.q_posture)
        lin[3:] += g_.w_posture * g_.k_posture * e[3:]
        # bounds: velocity limits, position-limit velocity dampers
        ubx = r.v_max.copy()
        lbx = -ubx
        qi = q[r.q_idx]
        k = 1.0 / g_.limit_horizon
        lo = k * (r.q_min + g_.limit_margin - qi)
        hi = k * (r.q_max - g_.limit_margin - qi)
        li = r.limited
        lbx[li] = np.minimum(np.maximum(lbx[li], lo), ubx[li])
        ubx[li] = np.maximum(np.minimum(ubx[li], hi), lbx[li])
        d, G = collision_rows(r, data, base_R, base_t)
        lba = -(d - g_.d_min) / g_.collision_horizon
        if self.person_rows:
            if rows is None:
                raise ValueError(f"VelocityQP.problem: this QP has {self.person_rows} person rows; pass rows")
            Gp, lbp = rows
            if Gp.shape != (self.person_rows, self.nv) or lbp.shape != (self.person_rows,):
                raise ValueError(f"VelocityQP.problem: rows must be ({self.person_rows}, {self.nv}) and "
                                 f"({self.person_rows},), got {Gp.shape}, {lbp.shape}")
            G = np.vstack([G, Gp])
            lba = np.concatenate([lba, lbp])
        lbx_free = ubx_free = None
        if accel is not None:
            u_prev, step = accel
            lbx_free, ubx_free = lbx, ubx
            lo_a, hi_a = u_prev - step, u_prev + step
            lbx = np.minimum(np.maximum(lbx_free, lo_a), ubx_free)
            ubx = np.maximum(np.minimum(ubx_free, hi_a), lbx_free)
            lbx = np.minimum(lbx, ubx)
        return QPProblem(H=H, g=-lin, A=G, lba=lba, uba=np.full(len(lba), np.inf), lbx=lbx, ubx=ubx,
                         reach_ratio=ratio, w_base=w_base, collision_distance=d,
                         lbx_free=lbx_free, ubx_free=ubx_free)

    def solve(self, p: QPProblem) -> tuple[np.ndarray, bool]:
        """(u, ok): the QP solution, or zeros when the solver reports a failure."""
        self.solves += 1
        a, k = self._args, self._slot
        a[k["h"]][:] = p.H.ravel(order="F")
        a[k["g"]][:] = p.g
        a[k["a"]][:] = p.A.ravel(order="F")
        a[k["lba"]][:], a[k["uba"]][:] = p.lba, p.uba
        a[k["lbx"]][:], a[k["ubx"]][:] = p.lbx, p.ubx
        try:
            self._trigger()
            ok = bool(self._buf.stats().get("success", False))
        except RuntimeError:          # an ill-posed problem (CasADi's bound checks)
            ok = False
        u = self._res[0].copy()
        if (not ok or not np.all(np.isfinite(u))) and p.lbx_free is not None:
            # infeasible with the acceleration limits (a person row that must push harder than
            # they allow): the safety rows win, the limits are dropped for this tick (counted)
            self.relaxed += 1
            self.solves -= 1
            free = QPProblem(p.H, p.g, p.A, p.lba, p.uba, p.lbx_free, p.ubx_free, p.reach_ratio, p.w_base,
                             p.collision_distance)
            return self.solve(free)
        if not ok or not np.all(np.isfinite(u)):
            self.failures += 1
            return np.zeros(self.nv), False
        # the active-set solution meets the bounds to rounding: clip that rounding away
        return np.clip(u, p.lbx, p.ubx), True


def random_problem(qp: VelocityQP, rng, twist_scale: float = 1.0, margin: float = 0.0) -> tuple[QPProblem, np.ndarray]:
    """A tick's QP at a random collision-free configuration (``cdsm_casadi.sim.mobile.random_configuration``:
    limited joints anywhere within their limits less ``margin``, so near the limits and near the
    chassis too; configurations with a pair closer than d_min are drawn again) and a random DS
    twist (each entry N(0, twist_scale²), rad/s and m/s). Returns (problem, q)."""
    robot = qp.robot
    data = robot.model.createData()
    for _ in range(1000):
        q = random_configuration(robot, rng, margin=margin, base_box=1.0)
        pin.computeJointJacobians(robot.model, data, q)
        pin.updateFramePlacements(robot.model, data)
        if collision_rows(robot, data, data.oMi[1].rotation, data.oMi[1].translation)[0].min() >= qp.gains.d_min:
            break
    else:   # pragma: no cover - the arm is collision-free in most of its configurations
        raise RuntimeError("random_problem: no collision-free configuration in 1000 draws")
    J = pin.getFrameJacobian(robot.model, data, robot.ee, pin.LOCAL)
    xi = rng.normal(scale=twist_scale, size=6)
    return qp.problem(q, data, J, xi, data.oMi[1].rotation, data.oMi[1].translation), q
