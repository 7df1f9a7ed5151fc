"""Several curves, one goal: the multi-curve DS and the curves for groups of demonstrations.

    f(x) = Σ_i w_i(x) f_i(x),   U_i = log(a_i + c_i d_i²) + λ (1 − σ_i)²,   t_i = U_i − min_j U_j
    w = (1 − b) ŵ / Σ ŵ + b g,   ŵ_i = e^{−β t_i} ψ(min(t_i / T, 1)),
    b = ψ(clip((d_goal − r) / r, 0, 1))

ψ(u) = (1 − u)³ (1 + 3u) (Wendland's C² taper): a slot whose score exceeds the smallest by
T = 2 log(cutoff_ratio) or more — a curve ``cutoff_ratio`` times as far as the nearest — weighs
*exactly* 0, so the rollout loop skips it exactly; below the cutoff the weights are the softmax
of −βU tapered. Within ``goal_radius`` r of the goal one slot (g: the first far curve, else
curve 0) is the field, exactly; between r and 2r it blends in (b from 1 to 0). Near the goal
every curve is within ε of every other, no distance ratio tells them apart and every slot
weighed: LASA S² (4 shapes), 26–43 % of the steps of the random-start rollouts lie within 0.01
of the goal with all 8 slots weighing.

The slots i are the given curves and, for every *bundle* of several curves (curves of demos of
one shape, found by :func:`cdsm_casadi.extensions.grouping.group_demos` on the curves), a *far curve*: one
curve fitted to the bundle's curves as one mean curve would be fitted to their demos
(:func:`cdsm_casadi.extensions.grouping.far_curves`). f_i is slot i's single-curve DS
(:class:`~cdsm_casadi.extensions.ds.CurveDS`, through its public batched ``evaluate``), d_i = d(x, π_i(x))
the distance to it, σ_i its (extended) phase. A curve scores with (a, c) = (ε², 1), a far curve
with (ρ², κ): curves are chosen by *ratios* of distances, and a bundle's far curve takes over
wherever x is farther from every curve of the bundle than max(ρ, √κ d_far).

Why ratios. A neighbour's curve 0.02 rad from a point 0.003 rad from its own curve gets a
relative weight ((0.003² + ε²)/(0.02² + ε²))^β ≈ 4e-7 (β = 4, ε = 1e-3), and the transition
between two curves is as wide as their gap. A fixed blend width on d² decided everything in a
prototype: τ = 1e-3 let the neighbour take over, τ = 1e-5 made every boundary a near-jump.

Why far curves. Far from the demos, choosing the nearest curve follows a bundle's outermost
curve (LASA, 26 shapes, one curve per demo, ratios only: path distance from random starts
0.0515 against 0.0441 for one mean curve; with far curves 0.0435). An earlier rule made the
curves of a bundle weigh equally beyond a reach instead (their mean field; 0.0450), but a mean
of fields can cancel: on LASA BendedLine a start of the whole-sphere grid came to rest
0.083 rad from the goal, where six curves' weak pulls near the goal balanced a seventh's strong
propagation along its virtual extension (Multi_Models_3: 0.75 rad). A far curve is one DS of
its own, which converges; and with ratio scores the weight passes between slots in transitions
as narrow as the min-switching argument of property (c) needs.

``fit_curves`` fits one curve per group of demos, all ending exactly at one goal (the Karcher
mean of every demo's last sample) and each starting where its demos started. ``select_curves``
fits several candidates (the groups asked for, merges of the groups whose demos' rollouts cross,
``group_demos``' groups, one curve) and keeps the one that reproduces the demos from their starts
most closely: several curves never reproduce them worse than one curve.

Layer 6 (extensions): several CurveDS graphs blended, on the public interfaces below.
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from ..core._build import BufferedFunction
from ..core._layout import from_cols, to_cols
from ..core.messages import show
from ..core.progress import Progress, Steps, progress_sink
from ..curves.curve import BezierCurve
from ..curves.fitting import fit_curve, karcher_mean, validate_demos
from ..evaluators.multi_evaluator import MultiDriver, MultiEvaluator, block_rollout
from ..execution.multi_codegen import generate as generate_multi
from ..execution.multi_runtime import compiled_functions
from ..geometry.manifolds import Manifold
from ..symbolic import multi_rollout
from ..symbolic.multi_graph import BATCH, BLOCK, hyper_vector, pruning_bounds, score_coefficients, taper
from .ds import CurveDS
from .grouping import far_curves as fit_far_curves
from .grouping import group_demos, resolve_bundles

#: default distance ratio beyond which a slot weighs exactly 0 (``MultiCurveDS(cutoff_ratio=)``)
CUTOFF_RATIO = 1.5
#: default radius of the goal region's inner ball (``MultiCurveDS(goal_radius=)``)
GOAL_RADIUS = 0.02
#: segment counts tried, in order, by ``fit_curves(..., n_segments="auto")``
AUTO_SEGMENTS = (4, 6, 8, 12, 16, 20)


def _positive(name, value, allow_zero=False):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"MultiCurveDS: {name} must be a number, got {show(value)}") from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"MultiCurveDS: {name} must be {'non-negative' if allow_zero else 'positive'} "
                         f"and finite, got {show(value)}")
    return v


class MultiCurveDS:
    """One dynamical system over several curves that share one goal.

    Parameters
    ----------
    curves : sequence of N ≥ 1 :class:`BezierCurve` on one manifold whose end points (goals)
        agree to ``goal_tol`` (geodesic distance); :func:`fit_curves` makes such curves
    k_tc, k_nc, k_g : the single-curve gains, the same for every curve
    sharpness : β > 0 of the weights (default 4: a curve 1.2 times as far as the nearest gets
        a relative weight 1.2^(−2β) ψ(log 1.2 / log 1.5) ≈ 0.09; 1.5 times as far or more: 0)
    eps : ε > 0, the distance below which curves are not told apart (manifold distance units,
        default 1e-3): where curves cross within ε they blend
    reach : ρ > ε (default 0.005): within ρ of a curve of its bundle the far curve never takes
        over from it
    cutoff_ratio : > 1 (default 1.5; ``inf``: no cutoff, the plain softmax): a slot whose
        score exceeds the smallest by T = 2 log(cutoff_ratio) or more — a curve this many times
        as far as the nearest — weighs exactly 0 (and rollouts skip it). LASA, 6 shapes,
        random-start rollouts, (cutoff_ratio, goal_radius): slots evaluated per step / path
        distance / path distance over 4 more draws: (inf, 0) the rule before 6.6 / 0.0415 /
        0.0458, (2, 0.01) 2.2 / 0.0413 / 0.0457, (1.5, 0.02) 1.9 / 0.0414 / 0.0460, (1.5, 0.03)
        1.9 / 0.0414 / 0.0460; spatial 0.0041 and success 1.0 for all
    goal_radius : r ≥ 0 (default 0.02; 0: none): within r of the goal one slot's DS (the first
        far curve, else curve 0: :attr:`goal_slot`) is the field, exactly; between r and 2r it
        blends in. Property (c) 3. needs every slot's curve to run into the goal within 2r
    far_discount : κ ∈ (0, 1] (default 3e-4): a far curve scores as if √κ ≈ 0.017 times as far
        as it is, so it takes over wherever the bundle's curves are farther than
        max(ρ, √κ d_far). LASA, 26 shapes, path distance from random starts: (ρ, κ) = (0.01,
        0.01) 0.0443, (0.01, 1e-3) 0.0442, (0.005, 1e-3) 0.0438, (0.005, 3e-4) 0.0435,
        (0.005, 1e-4) 0.0436, (0.004, 1e-3) 0.0436; spatial distance 0.0034 for all
    far_curves : ``"auto"`` (default: :func:`~cdsm_casadi.extensions.grouping.far_curves` with
        ``far_segments`` segments for every bundle of two or more curves; an IPOPT fit each,
        ≈ 0.1 s), ``None`` (no far curves: ratios of the curves' distances everywhere) or a list
        of curves, one per bundle of two or more curves (in bundle order), ending at the goal
    far_segments : segments of the fitted far curves (default 6, as one curve through all demos)
    curve_extension : phase length of the virtual extension before the start of the far curves
        and of every curve that has one (default 0.1; a curve alone in its bundle keeps the
        ``extension`` option, by default 1/J). Points behind the starts are the far curve's; a
        long extension (1/J) of a curve that sets off away from the goal runs back past the goal
        and captures rollouts there (LASA DoubleBendedLine: 3 of 7 random starts ≥ 0.7 rad from
        the goal after 2 s, 26 % of a whole-sphere grid unconverged after 4 s; 0.05 or 0.1: none;
        26 shapes: path distance 0.0444 with 0.05, 0.0443 with 0.1)
    bundles : ``"auto"`` (default: :func:`~cdsm_casadi.extensions.grouping.group_demos` on 200 samples
        of each curve), ``"one"`` or a list of index lists covering the curves once
    phase_weight : λ ≥ 0 of the phase term (default 0.05: breaks ties toward the curve further
        along; small, so that phases do not outvote distances near a demo's start)
    lyapunov_width : τ > 0 of the Lyapunov candidate (:meth:`lyapunov`, default 0.01)
    goal_tol : largest accepted distance between the curves' goals (default 1e-6)
    progress : ``"auto"`` (default: a line before and after each slow step — the far curves' fits,
        the compile of the one-graph field, ≈ 20 s the first time — to stderr where it is a
        terminal), True (to stderr always), None (quiet) or a callable taking one line
        (:mod:`cdsm_casadi.core.progress`)
    **options : passed to every :class:`CurveDS` (``duration``, ``projection``, ``extension``,
        ``phase``, ``compile``, ``projection_manifold``)

    The *slots* are the curves, then the far curves (:attr:`slots`; ``evaluate``'s per-slot
    outputs and :meth:`weights` have one entry each).

    Properties
    ----------
    (a) *Near its own curve it is that curve's DS*: f − f_i = Σ_{j≠i} w_j (f_j − f_i). On curve
        i (d_i = 0) outside the goal region, another curve j has w_j/w_i ≤ (ε²/(d_j² + ε²))^β
        e^{βλ(1+s_ext)²}, and exactly 0 where (d_j² + ε²)/ε² ≥ e^{T + λ(1+s_ext)²} (a curve
        ≥ 1.2 ε away with the defaults); a far curve ≤ (ε/ρ)^{2β} e^{βλ(1+s_ext)²} ≈ 3e-6, and
        exactly 0 since ρ/ε = 5 > cutoff_ratio e^{λ(1+s_ext)²/2} (defaults).
    (b) *Continuity*: the d_i are continuous everywhere (also where a projection jumps), the
        σ_i wherever f_i is, so the U_i and min_j U_j are continuous, ψ is C² on [0, 1] with
        ψ(1) = ψ'(1) = 0, and Σ ŵ ≥ 1 (the minimiser has t = 0): the weights are continuous,
        Lipschitz where the U_i are, and f is as continuous as the f_i it weights. Across a
        boundary between curves the weights change by |∇w| ≲ (β + 1.8/T) |∇t| with |∇t| ≲
        1/max(d, ε) (a transition as wide as the gap between the curves); a slot enters and
        leaves the sum with weight 0 and zero slope (ψ'(1) = 0). The discontinuities left are
        each single-curve DS's own, on its cut locus, scaled by its weight there.
        tests/test_multi.py scans lines across slot switches and the cutoff for jumps.
    (c) *Convergence to the shared goal.*
        1. Where the projection onto slot i is unique with an interior foot point, the
           propagation term is orthogonal to log_x π_i (first-order condition, carried by
           parallel transport along the minimising geodesic) and the convergence term moves x
           along that geodesic, whose points keep the foot point: ḋ_i = −k_NC d_i and σ̇_i ≥ 0
           (> 0 before the goal). So every function increasing in d_i and decreasing in σ_i —
           the paper's V_i = k_NC d_i²/2 + k_TC (1 − σ_i)²/2, and the score U_i — decreases
           along f_i, strictly except at the goal (for U_i: λ > 0).
        2. *Away from the goal region* (d_goal ≥ 2r) f is a convex combination of the fields of
           the slots in the support S(x) = {i : U_i < min_j U_j + T}. Where S(x) is one slot,
           f = f_i and U_min = U_i decreases strictly (1.). Where it is several, the upper
           Dini derivative of U_min along f is max over the minimisers i of Σ_{j ∈ S} w_j
           ∇U_i·f_j, < 0 when every cross term ∇U_i·f_j ≤ 0 (slot j's field does not pull
           away from the minimiser's curve) — near curves of one shape, which advance together,
           and far from the curves, where one far curve per bundle carries the weight. As T → 0
           (or β → ∞) the support shrinks to the minimisers and f becomes the min-switching
           system: U_min decreases along every Filippov solution (where slot i is the
           minimiser U̇_min = U̇_i < 0; on a sliding surface U_i = U_j the field μ f_i +
           (1 − μ) f_j is tangent to it with f_j pointing into {U_i < U_j}, so ∇U_i·f_j <
           ∇U_j·f_j < 0) — no equilibrium but the goal (multiple Lyapunov functions, Branicky
           1998; Liberzon 2003 §3.4). The cutoff makes the rule that system exactly wherever
           one slot is T below the others. Not guaranteed where the weight passes between
           slots whose fields disagree (curves of different modes meeting, crossing at large
           angles), where an average of disagreeing fields can vanish: that is how the
           bundle-mean rule this one replaced had equilibria (module docstring).
        3. *In the goal region* (d_goal < 2r) f is a convex combination of slot fields (b g
           and (1 − b) ŵ/Σŵ, weights ≥ 0 summing to 1). Assumption (G): within 2r of the goal
           every slot's field decreases d_goal strictly except at the goal — it holds where
           each slot's curve runs into the goal without turning back within 2r and bends
           little there: on the extension past the goal π_i = goal and f_i = k_NC log_x(goal);
           before it, flat to first order, ⟨log_x π_i, log_x goal⟩ = d_i² ≥ 0 and the
           propagation term k_TC ζ ṡ γ_i' points at the goal, ζ > 0 before it. Under (G) every
           convex combination decreases d_goal: each ball {d_goal ≤ ρ'}, ρ' < 2r, is forward
           invariant and every solution that enters the region converges to the goal,
           whatever the weights; inside the ball r it is slot g's DS, exactly. (G) is a
           property of the fitted curves, not checked here (``fit_curves`` trims the rest at
           a demo's end, which otherwise folds a hook past the goal: see ``trim_end``); the
           test checks it on LASA curves.
        4. The numerical check (tests/test_multi.py; ``cdsm bench lasa-s2 --curves``): every
           start of a whole-sphere grid converges to the goal, and the share of rollout steps
           where the soft minimum V (:meth:`lyapunov`) rises is reported.

    Costs: one compiled graph (:mod:`cdsm_casadi.symbolic.multi_graph`) evaluates all slots'
    single-curve DSs (``CurveDS.function()`` on the stacked parameters) and the weights,
    compiled once per manifold and per-slot layouts, cached on disk; the parameters and the
    rule's numbers are inputs. Rollouts warm-start every slot's projection and skip the slots
    whose weight they prove to be exactly 0 (:mod:`cdsm_casadi.symbolic.multi_rollout`: beyond the
    cutoff, by lower bounds on their distances; all but the goal slot in the goal ball).
    ``evaluate(x, reference=True)`` is the numpy path over each CurveDS's ``evaluate`` (the
    same formulas, agreeing to rounding). :meth:`generate`
    writes the same graph and loop as C with a ctypes loader. Every call may come from several
    threads at once (per-thread buffers).
    """

    def __init__(self, curves: Sequence[BezierCurve], k_tc: float = 1.0, k_nc: float = 3.0,
                 k_g: float = 8.0, *, sharpness: float = 4.0, eps: float = 1e-3,
                 reach: float = 0.005, far_discount: float = 3e-4, cutoff_ratio: float = CUTOFF_RATIO,
                 goal_radius: float = GOAL_RADIUS, far_curves="auto",
                 far_segments: int = 6, curve_extension: float | None = 0.1, bundles="auto",
                 phase_weight: float = 0.05,
                 lyapunov_width: float = 0.01, goal_tol: float = 1e-6, progress: Progress = "auto",
                 **options):
        steps = Steps(progress_sink(progress, "MultiCurveDS"))
        if isinstance(curves, BezierCurve):
            curves = [curves]
        try:
            curves = list(curves)
        except TypeError:
            raise ValueError(f"MultiCurveDS: curves must be a sequence of BezierCurve, got "
                             f"{type(curves).__name__}") from None
        if not curves:
            raise ValueError("MultiCurveDS: no curves given")
        for i, c in enumerate(curves):
            if not isinstance(c, BezierCurve):
                raise ValueError(f"MultiCurveDS: curve {i} is a {type(c).__name__}, not a BezierCurve")
        M = curves[0].manifold
        for i, c in enumerate(curves[1:], 1):
            if c.manifold != M:
                raise ValueError(f"MultiCurveDS: curve {i} is on {c.manifold.name}, curve 0 on {M.name}")
        self.sharpness = _positive("sharpness", sharpness)
        self.eps = _positive("eps", eps)
        self.reach = _positive("reach", reach)
        if not self.reach > self.eps:
            raise ValueError(f"MultiCurveDS: reach ({show(reach)}) must exceed eps ({show(eps)})")
        self.far_discount = _positive("far_discount", far_discount)
        try:
            self.cutoff_ratio = float(cutoff_ratio)
        except (TypeError, ValueError):
            self.cutoff_ratio = float("nan")
        if not self.cutoff_ratio > 1:       # NaN too; inf: no cutoff
            raise ValueError(f"MultiCurveDS: cutoff_ratio must be a number > 1 (inf: no cutoff), got "
                             f"{show(cutoff_ratio)}")
        self.goal_radius = _positive("goal_radius", goal_radius, allow_zero=True)
        if self.far_discount > 1:
            raise ValueError(f"MultiCurveDS: far_discount must lie in (0, 1], got {show(far_discount)}")
        if isinstance(far_segments, bool) or not isinstance(far_segments, (int, np.integer)) or far_segments < 1:
            raise ValueError(f"MultiCurveDS: far_segments must be a positive integer, got {show(far_segments)}")
        self.far_segments = int(far_segments)
        self.lyapunov_width = _positive("lyapunov_width", lyapunov_width)
        self.phase_weight = _positive("phase_weight", phase_weight, allow_zero=True)
        goal_tol = _positive("goal_tol", goal_tol, allow_zero=True)
        goal = np.asarray(curves[0].end_point, dtype=float)
        self.goal_tol = goal_tol
        self._check_goal(M, goal, curves, "curve")
        self.curves = curves
        self.manifold: Manifold = M
        self.goal = goal
        self.k_tc, self.k_nc, self.k_g = float(k_tc), float(k_nc), float(k_g)
        self.bundles = resolve_bundles(M, curves, bundles)
        #: the bundles that have a far curve (two or more curves), in bundle order
        self.far_bundles = [list(b) for b in self.bundles if len(b) > 1]
        if isinstance(far_curves, str):
            if far_curves != "auto":
                raise ValueError(f"MultiCurveDS: far_curves must be 'auto', None or a list of curves, "
                                 f"got {show(far_curves)}")
            far = (steps.run(f"fitting {len(self.far_bundles)} far curve(s) (one per bundle of several curves)",
                             fit_far_curves, M, curves, self.far_bundles, self.far_segments)
                   if self.far_bundles else [])
        elif far_curves is None:
            far, self.far_bundles = [], []
        else:
            far = list(far_curves)
            if len(far) != len(self.far_bundles) or not all(isinstance(c, BezierCurve) and c.manifold == M
                                                           for c in far):
                raise ValueError(f"MultiCurveDS: far_curves must be {len(self.far_bundles)} BezierCurve on "
                                 f"{M.name}, one per bundle of several curves {self.far_bundles}")
            self._check_goal(M, goal, far, "far curve")
        self.far_curves = far
        #: the slots: the curves, then the far curves
        self.slots = curves + far
        if curve_extension is not None:
            self.curve_extension = _positive("curve_extension", curve_extension)
        else:
            self.curve_extension = None
        with_far = {i for b in self.far_bundles for i in b} | set(range(len(curves), len(self.slots)))
        self.systems = []
        for i, c in enumerate(self.slots):
            opts = dict(options)
            if i in with_far and self.curve_extension is not None:
                opts["extension"] = self.curve_extension
            self.systems.append(CurveDS(c, k_tc=k_tc, k_nc=k_nc, k_g=k_g, **opts))
        #: the ``extension`` option each slot's CurveDS was made with (None: its default)
        self.slot_extensions = [self.curve_extension if (i in with_far and self.curve_extension is not None)
                                else options.get("extension") for i in range(len(self.slots))]
        self.ds_options = dict(options)
        compile_c = bool(options.get("compile", True))
        if compile_c:
            steps.run(f"compiling the field of {len(self.slots)} slots on {M.name} (cached on disk by layout)",
                      self._setup_compiled, compile_c)
        else:
            self._setup_compiled(compile_c)

    def _check_goal(self, M, goal, curves, what):
        gaps = [float(M.dist(goal, c.end_point)) for c in curves]
        bad = [i for i, g in enumerate(gaps) if not g <= self.goal_tol]
        if bad:
            i = bad[0]
            raise ValueError(f"MultiCurveDS: the curves must share one goal: {what} {i} ends "
                             f"{gaps[i]:.3g} from curve 0's end (goal_tol {self.goal_tol:.3g}); fit them "
                             f"with fit_curves (one end point for every curve)")

    def _setup_compiled(self, compile_c: bool):
        """The one-graph field of :mod:`cdsm_casadi.symbolic.multi_graph` (compiled once per manifold and
        per-slot layouts, cached on disk) with this DS's stacked parameters, H and C as inputs."""
        #: per-slot DS parameters (``CurveDS.parameters()``), stacked as the graph's input P
        self.parameter_list = [ds.parameters() for ds in self.systems]
        #: the rule's numbers (:data:`~cdsm_casadi.symbolic.multi_graph.HYPER`, then the goal)
        self.hyper = hyper_vector(self.sharpness, self.phase_weight, self.lyapunov_width,
                                  self.k_nc, self.k_tc, self.cutoff, self.goal_radius, self.goal)
        #: (rows, n_slots): a_i, c_i of the scores U_i = log(a_i + c_i d_i²) + λ (1 − σ_i)², g_i
        #: (1: the slot that takes over in the goal region), then the rollout's pruning bounds and
        #: grid radii (:func:`~cdsm_casadi.symbolic.multi_graph.pruning_bounds`)
        self.coefficients = np.vstack([
            score_coefficients(self.n_curves, len(self.far_curves), self.eps, self.reach, self.far_discount),
            pruning_bounds(self.manifold, [ds.layout for ds in self.systems], self.parameter_list)])
        funcs = compiled_functions(self.manifold, [ds.layout for ds in self.systems],
                                      [ds.function() for ds in self.systems],
                                      [p.size for p in self.parameter_list], compile_c)
        fixed = {1: np.concatenate(self.parameter_list), 2: self.hyper, 3: self.coefficients}
        self._cf, self._cbatch, self._cblock = (BufferedFunction(funcs[k], fixed)
                                                for k in ("f", "batch", "rollout_block"))
        # the warm-started loop (None in CasADi's VM)
        self._driver = None if funcs["driver"] is None else MultiDriver(funcs["driver"], "cdsm_multi")
        self._P = fixed[1]
        chk = self.systems[0]
        self._pcheck = self.manifold.point_check("MultiCurveDS", chk.point_tol, chk.canonicalize)
        self._pshape = tuple(self.manifold.point_shape)

    @property
    def n_curves(self) -> int:
        """The number of curves given (without the far curves)."""
        return len(self.curves)

    @property
    def n_slots(self) -> int:
        """Curves and far curves."""
        return len(self.slots)

    def _check_points(self, x):
        """(checked (B, *point_shape) batch, whether x was one point): shape, finiteness and
        the manifold's point check (``Manifold.point_check``)."""
        M = self.manifold
        x = np.asarray(x, dtype=float)
        k = len(M.point_shape)
        single = x.shape == tuple(M.point_shape)
        if not single and (x.ndim != k + 1 or x.shape[1:] != tuple(M.point_shape)):
            raise ValueError(f"MultiCurveDS: x must have shape {tuple(M.point_shape)} or "
                             f"(B, {', '.join(map(str, M.point_shape))}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("MultiCurveDS: x has non-finite entries")
        xb = x[None] if single else x
        return self._pcheck.check(xb, single), single

    @property
    def cutoff(self) -> float:
        """T = 2 log(cutoff_ratio): a slot whose score exceeds the smallest by T or more weighs
        exactly 0 (inf: no cutoff)."""
        return 2.0 * float(np.log(self.cutoff_ratio))

    @property
    def goal_slot(self) -> int:
        """The slot that takes over in the goal region (the first far curve, else curve 0)."""
        return int(np.argmax(self.coefficients[2]))

    def _weights(self, d2, sigma, d_goal):
        """(B, N) weights of the rule (module docstring), numpy: d2, sigma (B, N), d_goal (B,)."""
        a, c, g = self.coefficients[:3]
        U = np.log(a + c * d2) + self.phase_weight * (1.0 - sigma) ** 2
        t = U - U.min(axis=1, keepdims=True)
        e = np.exp(-self.sharpness * t) * taper(np.minimum(t / self.cutoff, 1.0))
        w_soft = e / e.sum(axis=1, keepdims=True)
        if self.goal_radius > 0:
            b = taper(np.clip((np.asarray(d_goal) - self.goal_radius) / self.goal_radius, 0.0, 1.0))[:, None]
        else:
            b = np.zeros((U.shape[0], 1))
        return (1.0 - b) * w_soft + b * (g / g.sum())[None, :]

    def _lyapunov_values(self, d2, sigma):
        """V = softmin_τ of the single-curve V_i = k_NC d_i²/2 + k_TC (1 − σ_i)²/2, 0 at the goal."""
        Vi = 0.5 * self.k_nc * d2 + 0.5 * self.k_tc * (1.0 - sigma) ** 2
        tau = self.lyapunov_width
        z = -Vi / tau
        zmax = z.max(axis=1, keepdims=True)
        lse = (zmax + np.log(np.exp(z - zmax).sum(axis=1, keepdims=True)))[:, 0]
        return -tau * lse + tau * np.log(self.n_slots)

    def evaluate(self, x, reference: bool = False):
        """The field and how it was combined, for x of shape point_shape or (B, *point_shape).

        Returns dict with ``f`` (tangent vectors, shape of x's tangent), and per curve (last
        axis N): ``weights`` w_i, ``s`` s̃_i ∈ [0, 1], ``sigma`` σ_i (extended phase), ``dist``
        d_i = d(x, π_i(x)); ``V`` the Lyapunov candidate (see :meth:`lyapunov`).

        The one compiled graph of every curve and the weights by default; ``reference=True``:
        numpy on each CurveDS's batched ``evaluate`` (the same formulas; agree to rounding).
        """
        xb, single = self._check_points(x)
        if not reference:
            return self._evaluate_compiled(xb, single)
        M = self.manifold
        B, N = xb.shape[0], self.n_slots
        if single:    # each CurveDS's one-point path (its batch path pads to a block)
            outs = [ds.evaluate(xb[0]) for ds in self.systems]
            outs = [{"f": o["f"][None], "s": np.array([o["s"]]), "sigma": np.array([o["sigma"]]),
                     "pi": o["pi"][None]} for o in outs]
        else:
            outs = [ds.evaluate(xb) for ds in self.systems]
        F = np.stack([o["f"] for o in outs], axis=1)                  # (B, N, *tangent)
        S = np.stack([o["s"] for o in outs], axis=1)                  # (B, N)
        sig = np.stack([o["sigma"] for o in outs], axis=1)
        Pi = np.stack([o["pi"] for o in outs], axis=1)                # (B, N, *point)
        Xr = np.broadcast_to(xb[:, None], Pi.shape).reshape((B * N,) + tuple(M.point_shape))
        d2 = np.asarray(M.sq_dist(Xr, Pi.reshape(Xr.shape)), dtype=float).reshape(B, N)
        d2 = np.maximum(d2, 0.0)
        dg = np.asarray(M.dist(xb, np.broadcast_to(self.goal, xb.shape)), dtype=float).reshape(B)
        w = self._weights(d2, sig, dg)
        f = np.einsum("bn,bn...->b...", w, F)
        res = {"f": f, "weights": w, "s": S, "sigma": sig, "dist": np.sqrt(d2),
               "V": self._lyapunov_values(d2, sig)}
        if single:
            res = {k: v[0] for k, v in res.items()}
            res["V"] = float(res["V"])
        return res

    def _evaluate_compiled(self, xb, single):
        M = self.manifold
        B = xb.shape[0]
        cols = to_cols(xb, M.point_shape)
        keys = ("f", "weights", "s", "sigma", "dist", "V")
        if single:
            out = {k: r.copy()[None] for k, r in zip(keys, self._cf(cols[0]))}
        else:
            parts = {k: [] for k in keys}
            pad = (-B) % BATCH
            cols = np.concatenate([cols, np.repeat(cols[-1:], pad, axis=0)]) if pad else cols
            for i in range(0, cols.shape[0], BATCH):
                for k, r in zip(keys, self._cbatch(cols[i:i + BATCH].ravel())):
                    parts[k].append(r.reshape(BATCH, -1).copy())
            out = {k: np.concatenate(v)[:B] for k, v in parts.items()}
        out["f"] = from_cols(out["f"], M.tangent_shape)
        out["V"] = out["V"][:, 0]
        if not np.all(np.isfinite(out["f"])):
            raise FloatingPointError("MultiCurveDS: non-finite velocity")
        if single:
            out = {k: v[0] for k, v in out.items()}
            out["V"] = float(out["V"])
        return out

    def __call__(self, x):
        """f(x): tangent vector at x (Lie groups: body frame); batched over a leading axis."""
        if self.n_slots == 1:       # one curve: its weight is exactly 1 (its CurveDS checks x)
            return self.systems[0](x)
        x = np.asarray(x, dtype=float)
        if x.shape == self._pshape and len(self._pshape) == 1:     # one point: the fast path
            f = self._cf(self._pcheck.vector(x))[0]
            if not np.isfinite(f).all():
                raise FloatingPointError(f"MultiCurveDS: non-finite velocity at {x}")
            return f.copy()
        return self.evaluate(x)["f"]

    def weights(self, x):
        """w(x): (N,) or (B, N) weights of the curves, summing to 1."""
        return self.evaluate(x)["weights"]

    def lyapunov(self, x):
        """V(x) = −τ log Σ_i exp(−V_i(x)/τ) + τ log N ≥ 0, zero only at the goal: the smooth
        minimum of the single-curve Lyapunov functions V_i = k_NC d_i²/2 + k_TC (1 − σ_i)²/2
        (:meth:`CurveDS.lyapunov` of each curve), within τ log N of their minimum."""
        return self.evaluate(x)["V"]

    #: threads for batch rollouts of the warm C loop (each start is independent; one set of work
    #: arrays per thread) where the batch has at least 1000 steps in all; 1: the calling thread
    rollout_threads: int = 1
    #: warm rollouts skip a slot while its weight is proven to be 0 (beyond the cutoff; in the
    #: goal ball every slot but the goal slot) or below this fraction of the heaviest slot's
    #: (what decides for a rule without a cutoff, ``cutoff_ratio=inf``); 0: every slot at every
    #: step. Only where the manifold's distance is a metric (ℝⁿ, S², SO(3), SPD; not SE(3)'s
    #: screw distance, where every slot is evaluated at every step): see :attr:`effective_prune`
    rollout_prune: float = multi_rollout.PRUNE

    @property
    def effective_prune(self) -> float:
        """The pruning threshold rollouts use: :attr:`rollout_prune`, or 0 where the manifold's
        distance has no triangle inequality (the bound would not hold)."""
        return float(self.rollout_prune) if multi_rollout.prunable(self.manifold) else 0.0

    def rollout(self, x0, dt: float, n_steps: int, warm_start: bool = True, stats=None):
        """x_{k+1} = exp_{x_k}(dt f(x_k)): x0 (point_shape) → (n_steps + 1, *point_shape);
        (B, *point_shape) → (B, n_steps + 1, *point_shape).

        ``warm_start`` (default): the C loop of :mod:`cdsm_casadi.symbolic.multi_rollout`, every slot's
        projection warm-started from its last phases and checked against its grid at every step
        (the single-curve rollout's projection, slot by slot), slots proven lighter than
        :attr:`effective_prune` times the heaviest left out, a batch spread over
        :attr:`rollout_threads` threads; ``stats``: an int64 array of
        ``len(multi_rollout.COUNTERS)`` that receives its counters. ``warm_start=False`` (and in
        CasADi's VM): the compiled block of :data:`~cdsm_casadi.symbolic.multi_graph.BLOCK` steps of the
        one-graph field, the full projection onto every curve at every step. The two agree to
        the projections' Newton tolerance (≈ 1e-5 over 200 steps on LASA Angle). One curve:
        that curve's ``CurveDS.rollout``.
        """
        try:
            dt_f = float(dt)
        except (TypeError, ValueError):
            raise ValueError(f"MultiCurveDS.rollout: dt must be a number, got {show(dt)}") from None
        if not (np.isfinite(dt_f) and dt_f > 0):
            raise ValueError(f"MultiCurveDS.rollout: dt must be positive and finite, got {show(dt)}")
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 0:
            raise ValueError(f"MultiCurveDS.rollout: n_steps must be a non-negative integer, got {show(n_steps)}")
        M = self.manifold
        xb, single = self._check_points(x0)
        if self.n_slots == 1:       # one curve: its weight is exactly 1, so its own (warm) rollout
            return self.systems[0].rollout(x0, dt_f, int(n_steps))
        if self._driver is not None and warm_start:
            threads = self.rollout_threads if xb.shape[0] * int(n_steps) >= 1000 else 1
            X = self._driver.rollout(to_cols(xb, M.point_shape), self._P, self.hyper, self.coefficients.T.ravel(),
                                     dt_f, int(n_steps), stats=stats, threads=threads,
                                     prune=self.effective_prune)
            out = from_cols(X.reshape(-1, X.shape[-1]), M.point_shape).reshape(
                (xb.shape[0], int(n_steps) + 1) + tuple(M.point_shape))
            if not np.all(np.isfinite(out)):
                raise FloatingPointError("MultiCurveDS.rollout: non-finite state")
            return out[0] if single else out
        dtv = np.array([dt_f])
        traj = block_rollout(lambda X: self._cblock(X, None, None, None, dtv)[0],
                             to_cols(xb, M.point_shape), int(n_steps), BATCH, BLOCK)
        B = xb.shape[0]
        out = from_cols(traj.reshape(B * (int(n_steps) + 1), -1), M.point_shape)
        out = out.reshape((B, int(n_steps) + 1) + tuple(M.point_shape))
        return out[0] if single else out

    def generate(self, directory, name: str = "cdsm_multi", flags=("-O3", "-fno-math-errno"),
                 werror: bool = False, progress: Progress = "auto"):
        """Write and compile a C evaluator of this field (:func:`cdsm_casadi.execution.multi_codegen.generate`:
        ``name.c``, ``name.h``, ``libname.so``, the manifest ``name.json``) and return it loaded
        (:class:`~cdsm_casadi.evaluators.multi_evaluator.MultiEvaluator`: ``f``, ``query``,
        ``f_batch``, ``rollout``, ``check_point``, ``set_curves``). The C API has unchecked calls
        (``name_query``, ``name_rollout``) and checked ones with return codes
        (``name_query_checked``, ``name_rollout_checked``; see the header). ``progress``: "auto"
        (default: a line before and after each slow step, to stderr when it is a terminal), True
        (to stderr always), None (quiet) or a callable taking one line; the compile takes most of
        the ≈ 10 s."""
        return MultiEvaluator(generate_multi(self, directory, name=name, flags=flags, werror=werror,
                                             progress=progress))


# -- curves for groups of demonstrations ---------------------------------------------------------
def _resolve_groups(manifold, demos, groups):
    K = len(demos)
    if isinstance(groups, str):
        if groups == "each":
            return [[k] for k in range(K)]
        if groups == "auto":
            return group_demos(manifold, demos)
        raise ValueError(f"fit_curves: groups must be 'each', 'auto' or a list of index lists, got {show(groups)}")
    try:
        out = [[int(i) for i in g] for g in groups]
    except (TypeError, ValueError):
        raise ValueError(f"fit_curves: groups must be 'each', 'auto' or a list of index lists, got {show(groups)}") from None
    seen = {}
    for gi, g in enumerate(out):
        if not g:
            raise ValueError(f"fit_curves: group {gi} is empty")
        for i in g:
            if not 0 <= i < K:
                raise ValueError(f"fit_curves: group {gi} names demo {i}; there are {K} demos (0..{K - 1})")
            if i in seen:
                raise ValueError(f"fit_curves: demo {i} is in groups {seen[i]} and {gi}")
            seen[i] = gi
    missing = [i for i in range(K) if i not in seen]
    if missing:
        raise ValueError(f"fit_curves: demos {missing} are in no group (groups must cover every demo)")
    return out


def _fit_adaptive(manifold, demos, goal, tol, options, steps, what):
    """The first of AUTO_SEGMENTS whose fit's mean residual is ≤ tol (else the last)."""
    curve = None
    for J in AUTO_SEGMENTS:
        curve = steps.run(f"{what}: {J} segments", fit_curve, manifold, demos, J, end=goal, **options)
        steps.say(f"  mean residual {curve.info['residual_mean']:.3g}"
                  + (" ≤" if curve.info["residual_mean"] <= tol else " >") + f" segment_tol {tol:g}")
        if curve.info["residual_mean"] <= tol:
            break
    return curve


def trim_trailing_rest(manifold: Manifold, demo: np.ndarray, fraction: float) -> np.ndarray:
    """Drop the samples of a demo that rests at its end: if its last ``fraction`` of path
    length takes more than twice that share of its samples, the samples after it covered
    (1 − fraction) of its path are dropped, all but the last (the demo still ends where it did)."""
    n = demo.shape[0]
    if fraction <= 0 or n < 4:
        return demo
    cum = np.concatenate([[0.0], np.cumsum(np.asarray(manifold.dist(demo[:-1], demo[1:]), dtype=float))])
    if cum[-1] <= 0:
        return demo
    first = int(np.argmax(cum >= (1.0 - fraction) * cum[-1]))   # first sample within the last share
    if n - first <= 2.0 * fraction * n:
        return demo
    keep = max(first + 1, 3)
    return np.concatenate([demo[:keep - 1], demo[-1:]]) if keep < n else demo


def _check_goal_spread(manifold, demos, goal, spread):
    """ValueError naming the demo that ends farthest from ``goal``, if farther than ``spread`` ×
    the median demo path length."""
    if not (np.isfinite(spread) and spread > 0):
        raise ValueError(f"fit_curves: goal_spread must be positive, got {show(spread)}")
    lengths = [float(np.sum(manifold.dist(d[:-1], d[1:]))) for d in demos]
    scale = float(np.median(lengths))
    ends = np.array([float(manifold.dist(d[-1], goal)) for d in demos])
    k = int(np.argmax(ends))
    if scale > 0 and ends[k] > spread * scale:
        raise ValueError(f"fit_curves: the demos do not end at one goal: demo {k} ends {ends[k]:.3g} from "
                         f"the goal ({ends[k] / scale:.2f} of the median demo path length {scale:.3g}; "
                         f"goal_spread {spread:g}). Demos with different goals are separate skills: "
                         f"fit them separately, or pass end= and a larger goal_spread")


def fit_curves(manifold: Manifold, demos, n_segments=12, groups="each", end="mean",
               start="mean", trim_end: float = 0.01, segment_tol: float = 3e-3,
               goal_spread: float = 0.1, progress: Progress = "auto", **options) -> list[BezierCurve]:
    """One curve per group of demos, every curve ending exactly at one shared goal.

    Parameters
    ----------
    manifold, demos : as :func:`~cdsm_casadi.curves.fitting.fit_curve` (K demos)
    n_segments : segments per curve (default 12: one demonstration of a long S² shape needs
        about that many), or ``"auto"``: per curve the fewest of ``AUTO_SEGMENTS`` whose mean
        geodesic residual is ≤ ``segment_tol`` (each count tried is a fit, and a compile of its
        NLP the first time it is seen)
    groups : ``"each"`` (one curve per demo, default), ``"auto"``
        (:func:`cdsm_casadi.extensions.grouping.group_demos` with its defaults) or a list of index lists
        covering every demo once
    end : ``"mean"`` (the Karcher mean of every demo's last sample) or a point: the goal of
        every curve
    start : ``"mean"`` (default): each curve starts at the Karcher mean of its group's first
        *recorded* samples (before ``fit_curve`` trims the rest), so a DS started where a
        demo started is on that demo's curve; None: a free start (``fit_curve``'s default;
        its start then sits where the trimmed demo begins, up to ``trim_rest`` of the path
        from the recorded start — measured on LASA JShape, 0.02 rad, which the DS takes
        ~0.3 s to close). Measured on four LASA shapes (one curve per demo, 12 segments):
        spatial trajectory distance 0.0034 with it, 0.0054 without, path distance the same
    trim_end : the end's counterpart of ``fit_curve``'s ``trim_rest`` (default 0.01; 0: off):
        a demo that rests at its end (its last 1 % of path takes more than 2 % of its samples)
        loses the samples of that last 1 % but its final one (:func:`trim_trailing_rest`).
        Without it a 12-segment curve through one slowing demo can fold its last segment into
        a hook past the goal, on which the DS stalls (LASA WShape, demo 5: every start of a
        whole-sphere grid ends 0.016 rad from the goal)
    goal_spread : the demos must end at the goal: a demo whose last sample lies farther than
        ``goal_spread`` × the median demo path length from it (default 0.1) is an error. Curves
        forced onto a goal their demos never reached fold back on themselves near the end, and
        the DS of such a curve (one curve alone, too) can circle at the fold instead of
        converging (measured: two synthetic S² groups with goals 1.8 rad apart averaged into
        one goal, curve speed falling to 0.1 of its mean at a hairpin, rollouts of CurveDS and
        MultiCurveDS alike circling 0.9 rad from the goal); demos with different goals are
        separate skills
    progress : "auto" (default: True where stderr is a terminal, quiet elsewhere), None (quiet),
        True (a line before and after each fit, to stderr:
        ``fit_curves: fitting curve 1 of 7 …`` / ``fit_curves:   done in 3.12 s``; the first fit of
        an NLP size compiles it, ≈ 20 s) or a callable taking one line (``cdsm_casadi.core.progress``)
    **options : passed to ``fit_curve`` (``trim_rest``, ``timing``, ...)

    Returns
    -------
    list of BezierCurve, one per group, in group order; ``curve.info["demos"]`` lists the demo
    indices it was fitted to. Pass them to :class:`MultiCurveDS`.
    """
    M = manifold
    X, _ = validate_demos(M, demos)
    if "phases" in options:
        raise ValueError("fit_curves: phases are not supported (each group's demos get uniform phases)")
    if start is not None and not (isinstance(start, str) and start == "mean"):
        raise ValueError(f"fit_curves: start must be 'mean' or None, got {show(start)}")
    if not (np.isfinite(trim_end) and 0 <= trim_end < 0.5):
        raise ValueError(f"fit_curves: trim_end must be in [0, 0.5), got {show(trim_end)}")
    if isinstance(end, str):
        if end != "mean":
            raise ValueError(f"fit_curves: end must be 'mean' or a point, got {show(end)}")
        goal = karcher_mean(M, np.stack([d[-1] for d in X]))
    elif end is None:
        raise ValueError("fit_curves: end must be 'mean' or a point (the curves share one goal)")
    else:
        try:
            goal = M.check_point(end)
        except ValueError as exc:
            raise ValueError(f"fit_curves: end point is not on {M.name}: {exc}") from None
    auto = isinstance(n_segments, str)
    if auto and n_segments != "auto":
        raise ValueError(f"fit_curves: n_segments must be a positive integer or 'auto', got {show(n_segments)}")
    if not auto and (isinstance(n_segments, bool) or not isinstance(n_segments, (int, np.integer))
                     or n_segments < 1):
        raise ValueError(f"fit_curves: n_segments must be a positive integer or 'auto', got {show(n_segments)}")
    if auto and not (np.isfinite(segment_tol) and segment_tol > 0):
        raise ValueError(f"fit_curves: segment_tol must be positive, got {show(segment_tol)}")
    steps = Steps(progress_sink(progress, "fit_curves"))
    t_all = time.perf_counter()
    _check_goal_spread(M, X, goal, goal_spread)
    grp = _resolve_groups(M, X, groups)
    curves = []
    for gi, g in enumerate(grp):
        sub = [trim_trailing_rest(M, X[i], trim_end) for i in g]
        opts = dict(options)
        if start is not None:
            opts["start"] = karcher_mean(M, np.stack([d[0] for d in sub]))
        n_samples = sum(d.shape[0] for d in sub)
        what = (f"fitting curve {gi + 1} of {len(grp)} on {M.name} to {len(g)} demo(s), {n_samples} samples "
                f"(IPOPT; the first fit of an NLP size compiles it)")
        if auto:
            c = _fit_adaptive(M, sub, goal, segment_tol, opts, steps, what)
        else:
            c = steps.run(f"{what}: {int(n_segments)} segments", fit_curve, M, sub, int(n_segments), end=goal,
                          **opts)
        c.info["demos"] = list(g)
        curves.append(c)
    steps.say(f"fitted {len(curves)} curve(s) in {time.perf_counter() - t_all:.2f} s")
    return curves


# -- several curves only where they reproduce the demos better than fewer ------------------------
#: coarse samples per demo of :func:`reproduction_error`'s nearest-sample search
_COARSE = 48


def _nearest_sample_distance(M: Manifold, points: np.ndarray, demo: np.ndarray) -> np.ndarray:
    """(P,) geodesic distance from each of ``points`` (P, *ps) to its nearest sample of ``demo``
    (I, *ps): the three nearest of every ``stride``-th sample (stride I // 48) first, then every
    sample within one stride of those three — exact wherever the nearest sample lies within a
    stride of one of them (a demo that passes near itself again could defeat it)."""
    P, I = points.shape[0], demo.shape[0]
    stride = max(1, I // _COARSE)

    def dists(idx):                                   # (P, m) distances to demo[idx] (P, m)
        m = idx.shape[1]
        X = np.repeat(points, m, axis=0)
        return np.asarray(M.dist(X, demo[idx.ravel()]), dtype=float).reshape(P, m)

    coarse = np.arange(0, I, stride)
    Dc = dists(np.broadcast_to(coarse, (P, coarse.size)))
    if stride == 1:
        return Dc.min(axis=1)
    best = coarse[np.argsort(Dc, axis=1)[:, :min(3, coarse.size)]]            # (P, 3)
    window = (best[:, :, None] + np.arange(-stride, stride + 1)).reshape(P, -1)
    return dists(np.clip(window, 0, I - 1)).min(axis=1)


#: rollout steps of :func:`reproduction_error` (the paper's protocol: 100 steps at the demos'
#: sampling interval)
HORIZON = 100


def _demo_rollouts(ds, demos, duration, horizon):
    """Per demo k: the rollout of ``ds`` from its first sample, min(horizon, I_k − 1) steps of
    duration / (I_k − 1) (horizon None: I_k − 1)."""
    def steps(d):
        n = max(d.shape[0] - 1, 1)
        return n, (n if horizon is None else min(int(horizon), n))

    if len({steps(d) for d in demos}) == 1:          # one batch (the usual case: equal sample counts)
        n, m = steps(demos[0])
        return list(np.asarray(ds.rollout(np.stack([d[0] for d in demos]), duration / n, m)))
    return [np.asarray(ds.rollout(d[0], duration / steps(d)[0], steps(d)[1])) for d in demos]


def reproduction_error(ds, demos, duration: float = 1.0, horizon: int | None = HORIZON, rollouts=None) -> float:
    """How closely ``ds`` (a :class:`MultiCurveDS` or :class:`~cdsm_casadi.extensions.ds.CurveDS`)
    reproduces the demos from their own starts — the paper's spatial trajectory distance: for
    each demo k (I_k samples), the rollout from its first sample, ``horizon`` steps (default 100,
    the paper's; None: the demo's whole duration) at its own sampling interval
    ``duration`` / (I_k − 1); the mean over the rollout's points (the start left out) of the
    geodesic distance to the nearest sample of the closest demo (the demo whose mean is
    smallest); the mean over the demos. ``rollouts``: those rollouts, if already made."""
    M = ds.manifold
    R = _demo_rollouts(ds, demos, duration, horizon) if rollouts is None else rollouts
    errs = [min(float(np.mean(_nearest_sample_distance(M, r[1:], e))) for e in demos) for r in R]
    return float(np.mean(errs)) if errs else 0.0


def perturbed_starts(manifold: Manifold, demos, goal, n_per_demo: int, seed: int = 0) -> np.ndarray:
    """(K · n_per_demo, *point_shape): each demo's first sample moved along a random tangent
    direction (``Manifold.random_tangent``) by a length uniform in [0, d(start, goal)) — starts
    as far from the demo's as that is from the goal at most; seeded (``seed``, deterministic)."""
    rng = np.random.default_rng(seed)
    out = []
    for d in demos:
        x = np.asarray(d[0], dtype=float)
        reach = float(manifold.dist(x, goal))
        for _ in range(int(n_per_demo)):
            v = manifold.to_tangent(x, manifold.random_tangent(x, rng))
            nv = float(manifold.norm(x, v))
            out.append(manifold.exp(x, v * (rng.uniform(0.0, reach) / nv)) if nv > 0 else x)
    return np.array(out)


def path_error(ds, demos, starts, duration: float = 1.0, stride: int = 4) -> float:
    """The paper's path distance from ``starts``: rollouts of two durations in 200 steps, the mean
    over every ``stride``-th point of the geodesic distance to the nearest sample of any demo."""
    M = ds.manifold
    R = np.asarray(ds.rollout(starts, duration / 100.0, 200))[:, ::stride]
    pts = R.reshape((-1,) + R.shape[2:])
    return float(np.mean(np.min([_nearest_sample_distance(M, pts, d) for d in demos], axis=0)))


def first_capture(ds, groups, rollouts):
    """The pair of groups (a, b), a < b, whose crossing the rollouts meet first, or None: the
    rollout from demo k's start (``rollouts[k]``, of the :class:`MultiCurveDS` ``ds`` of one curve
    per group) is *captured* at the first step where another group's curve is the heaviest slot
    while the rollout is farther than ``ds.reach`` from its own group's curve (it left its own
    demo's curve for another's, at that curve's phase); of all rollouts, the earliest capture (then
    the lowest demo index)."""
    if ds.n_slots == 1:
        return None
    of = {k: gi for gi, g in enumerate(groups) for k in g}
    best = None
    for k, r in enumerate(rollouts):
        e = ds.evaluate(r)
        own = of[k]
        top = np.argmax(e["weights"], axis=1)
        hit = np.flatnonzero((e["dist"][:, own] > ds.reach) & (top < len(groups)) & (top != own))
        if hit.size and (best is None or hit[0] < best[0]):
            best = (int(hit[0]), tuple(sorted((own, int(top[hit[0]])))))
    return None if best is None else best[1]


def _merged(groups, pair):
    a, b = pair
    out = [g for i, g in enumerate(groups) if i not in pair] + [sorted(groups[a] + groups[b])]
    return sorted(out, key=lambda g: g[0])


def select_curves(manifold: Manifold, demos, n_segments=12, groups="each", *, ds_options=None,
                  one_segments: int = 6, horizon: int | None = HORIZON, merge: bool = True,
                  perturbed: int = 0, progress: Progress = "auto",
                  **options) -> list[BezierCurve]:
    """:func:`fit_curves`, but several curves only where they reproduce the demos more closely than
    fewer: a *fallback chosen by rollouts from the demos' own starts*.

    Candidates, in this order: the curves for ``groups`` (if several); then, while the
    rollouts of the last candidate's :class:`MultiCurveDS` from the demos' starts leave their
    own demo's curve for another's (:func:`first_capture`: the crossing met first), the same with
    those two groups merged into one curve (``merge``); :func:`~cdsm_casadi.extensions.grouping.group_demos`'
    groups (if several, and fewer than asked); and one curve through every demo as
    :func:`~cdsm_casadi.curves.fitting.fit_curve` fits it alone (``one_segments`` segments, on the
    same goal; its DS is that curve's :class:`~cdsm_casadi.extensions.ds.CurveDS`) — the only
    single-curve candidate, so a fallback is exactly the one-curve DS. Each is scored by :func:`reproduction_error`
    (the paper's spatial trajectory distance: rollouts from every demo's start, ``horizon`` steps
    at the demos' sampling interval), and the smallest error wins (a tie: the fewer curves). So
    the chosen curves reproduce the demos from their starts at least as closely as one curve
    does, by construction — with this DS (``ds_options``) and this step; with ``perturbed`` > 0
    also only candidates whose :func:`path_error` from :func:`perturbed_starts` (``perturbed``
    per demo, seeded) is at most one curve's are admitted.

    Why. One curve per demo follows each demo from its start only while the rollout stays on that
    demo's curve. Where demos cross, or run closer at different phases than a rollout keeps to its
    own curve, the nearest curve becomes another demo's — further along or behind — and the
    rollout follows it. Measured (``cdsm bench lasa-s2 --curves one,each``): on the 1000-sample
    LASA S² shapes, Leaf_1 (one curve per demo 0.0103 against one curve's 0.0096: the rollout
    from demo 0's start is captured where it crosses the start of demo 4, then demo 2's); on the
    same shapes written as PUMA / LieFlows files with 101 samples per demo (``--s2-files``) on 12
    of 30 shapes (Saeghe 0.0405 against 0.0207): at that step, 1/100 of the duration, a curve's
    own single-curve DS strays from it by up to 0.008–0.021 rad (Angle, Saeghe; 10× less at
    1/999), more than neighbouring demos lie apart. Merging the demos a rollout jumps between
    removes the jump (Leaf_1: 5 curves, 0.0070); where no merge helps, one curve is the fallback.
    Why not a phase term in the score, or grouping by shape alone: the weights are
    :class:`MultiCurveDS`'s (a larger phase weight outvotes distances near a demo's start, its
    docstring), and demos of one shape that never meet lose nothing by keeping their own curves;
    the rollouts test exactly what goes wrong, with data the fit has (the demos), at fit time.
    Not judged without ``perturbed``: rollouts from elsewhere (random starts; docs/curves.md has
    the figures: not guaranteed there).

    Costs: a fit, a DS and rollouts per candidate (≤ K + 1 candidates; each new slot count
    compiles its DS graph once, ≈ 20 s, cached on disk; ``ds_options={"compile": False}``
    scores in CasADi's VM instead, ≈ 2 s per candidate, rollouts agreeing to ≈ 1e-5).

    Parameters
    ----------
    manifold, demos, n_segments, groups, progress, **options : as :func:`fit_curves` (``groups``
        is the first candidate: ``"each"``, ``"auto"`` or a list)
    ds_options : dict of :class:`MultiCurveDS` arguments for the scoring DSs (gains,
        ``duration``, ``compile``...; default: its defaults). The rollout step is ``duration`` / (I_k − 1).
    one_segments : segments of the one-curve candidate (default 6, as ``cdsm bench lasa-s2``)
    horizon : rollout steps of :func:`reproduction_error` (default 100, the paper's; None: each
        demo's whole duration)
    merge : whether to try the merged candidates (default True)
    perturbed : perturbed starts per demo for the path condition (default 0: none)

    Returns
    -------
    the chosen candidate's curves (as :func:`fit_curves`; each curve's ``info["selection"]``:
    ``"candidates"``, one dict per candidate in the order tried — ``"groups"``, ``"one_curve"``
    (the one-curve DS's candidate), ``"error"`` and with ``perturbed`` ``"path_error"`` — and
    ``"chosen"``, the index of the one returned).
    """
    M = manifold
    X, _ = validate_demos(M, demos)
    if ds_options is not None and not isinstance(ds_options, dict):
        raise ValueError(f"select_curves: ds_options must be a dict of MultiCurveDS arguments, got "
                         f"{type(ds_options).__name__}")
    ds_options = dict(ds_options or {})
    ds_options.setdefault("progress", None)
    duration = float(ds_options.get("duration", 1.0))
    steps = Steps(progress_sink(progress, "select_curves"))
    if isinstance(one_segments, bool) or not isinstance(one_segments, (int, np.integer)) or one_segments < 1:
        raise ValueError(f"select_curves: one_segments must be a positive integer, got {show(one_segments)}")
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer))
                                or horizon < 1):
        raise ValueError(f"select_curves: horizon must be a positive integer or None, got {show(horizon)}")
    if isinstance(perturbed, bool) or not isinstance(perturbed, (int, np.integer)) or perturbed < 0:
        raise ValueError(f"select_curves: perturbed must be a non-negative integer, got {show(perturbed)}")
    everyone = [list(range(len(X)))]
    # (groups, whether the one curve of fit_curve alone): several curves, then one curve through
    # every demo only as the one-curve DS (fit_curve, one_segments) — a single group of fit_curves
    # (n_segments, its start and end rules) is another DS, whose path from random starts can be
    # worse than both (LASA Leaf_1, 201 samples: 0.0485 against 0.0396)
    first = _resolve_groups(M, X, groups)
    candidates = [(first, False)] if len(first) > 1 else []
    gd = group_demos(M, X)
    if 1 < len(gd) < len(first):
        candidates.append((gd, False))
    candidates.append((everyone, True))
    rows, tried, found = [], [], []
    P = None
    if perturbed:
        end = options.get("end", "mean")
        goal = karcher_mean(M, np.stack([d[-1] for d in X])) if isinstance(end, str) else end
        P = perturbed_starts(M, X, goal, perturbed)
    ci = -1
    while candidates:
        g, alone = candidates.pop(0)
        if (g, alone) in tried:
            continue
        tried.append((g, alone))
        ci += 1
        if alone:               # one curve as fit_curve fits it alone (one_segments), on the shared goal
            end = options.get("end", "mean")
            goal = karcher_mean(M, np.stack([d[-1] for d in X])) if isinstance(end, str) else end
            one = steps.run(f"one curve through every demo: {one_segments} segments", fit_curve, M, X,
                            one_segments, end=goal)
            one.info["demos"] = list(range(len(X)))
            curves = [one]
        else:
            curves = fit_curves(M, X, n_segments, groups=g, progress=progress, **options)
        ds = steps.run(f"candidate {ci + 1}: the DS of {len(g)} curve(s)", MultiCurveDS, curves, **ds_options)
        R = _demo_rollouts(ds, X, duration, horizon)
        err = reproduction_error(ds, X, duration, horizon, R)
        row = {"groups": [list(x) for x in g], "one_curve": alone, "error": err}
        if P is not None:
            row["path_error"] = path_error(ds, X, P, duration)
        steps.say(f"  {len(g)} curve(s) {g}: reproduction error {err:.4g}"
                  + (f", path error {row['path_error']:.4g}" if P is not None else ""))
        rows.append(row)
        found.append(curves)
        pair = first_capture(ds, g, R) if merge else None
        if pair is not None and len(g) > 2:         # two merged are one curve: the last candidate
            candidates.insert(0, (_merged(g, pair), False))
    # the smallest error (a tie: the fewer curves, then the earlier); with perturbed starts among
    # the candidates whose path error is at most the one-curve DS's
    one = next(i for i, r in enumerate(rows) if r["one_curve"])
    ok = [i for i, r in enumerate(rows) if P is None or r["path_error"] <= rows[one]["path_error"]]
    chosen = min(ok, key=lambda i: (rows[i]["error"], len(rows[i]["groups"]), i))
    curves = found[chosen]
    for c in curves:
        c.info["selection"] = {"candidates": rows, "chosen": chosen}
    steps.say(f"chose {len(curves)} curve(s) (candidate {chosen + 1}: reproduction error {rows[chosen]['error']:.4g})")
    return curves
