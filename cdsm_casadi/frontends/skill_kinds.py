"""The rest of the method through ``cdsm fit``: several curves, a speed limit, variable damping.

    fit_skill(files, "R2", "sk", curves="each")     # one curve per demo: a MultiCurveDS skill
    fit_skill(files, "R2", "sk", v_max=0.5)         # the phase layer: ‖f‖ ≤ 0.5 along the path
    fit_skill(files, "R2", "sk", damping=True)      # D(x) f(x), D from the demos' covariance

:func:`cdsm_casadi.frontends.skill.fit_skill` hands a fit here when any of ``curves``, ``v_max``
or ``damping`` is not its default; with all three at their defaults it fits as before, and its
skill.json has no ``"kind"`` key. A skill made here has ``"kind"``: ``{"curves", "requested",
"rule", "v_max", "damping"}``, and every loader (:func:`~cdsm_casadi.frontends.skill.read_skill`,
``load_skill`` both ways, ``cdsm rollout``, ``cdsm view``) verifies it as the default skill: every
file against skill.json's sha256, then the files against each other.

``curves``
    ``"one"`` (one curve: :class:`~cdsm_casadi.CurveDS`), ``"each"`` (a curve per demo),
    ``"groups"`` (a curve per :func:`~cdsm_casadi.group_demos` group), ``"auto"``: the library's
    own rule, :func:`~cdsm_casadi.group_demos` (Fréchet distances of the demos, average linkage;
    it splits only at a merge-height gap ≥ 2.5 between groups ≥ 0.3 median path lengths apart):
    one group → ``"one"``, several → ``"groups"``. ``"each"``, ``"groups"`` and ``"auto"``'s several
    groups then go through :func:`~cdsm_casadi.extensions.multi.select_curves` (scored in CasADi's
    VM): merged groups or one curve where they reproduce the demos from their starts more closely
    (the skill's ``"kind"`` records what was fitted — ``"one"`` if one curve won — and the
    ``"rule"`` the candidates' errors). Why that rule: one curve through demos of
    several modes runs between them (LASA multimodal: spatial distance 0.0467 against 0.0073 for
    a curve per group, docs/benchmarks.md "Several curves on LASA S²"); within one mode a curve per demo is 3.4× closer
    to each demo but costs 5× per query, which ``--curves each`` asks for explicitly.
    Several curves: the skill holds ``curves.json`` (the curves, the far curves, the groups and
    bundles), skill.json's ``"multi"`` (the MultiCurveDS settings) and the generated multi-curve
    library (``NAME.c``, ``NAME.h``, ``libNAME.so``, the manifest ``NAME.json`` of format
    cdsm-multi-evaluator/4; ``NAME_params.txt``: the stacked P, for ``NAME_read_params``);
    ``load_skill`` gives a :class:`~cdsm_casadi.MultiCurveDS`, with ``evaluator=True`` its
    :class:`~cdsm_casadi.evaluators.multi_evaluator.MultiEvaluator` (``set_curves`` included).
``v_max``
    A speed limit V (the manifold's metric per second: ℝⁿ its units; S², SO(3) rad/s; SE(3)
    √(‖v‖² + L_c²‖ω‖²)). Each curve (and far curve) gets the minimum-time timing of
    :func:`~cdsm_casadi.curves.phase.fit_phase` under ‖γ'(s)‖ ds/dt ≤ V / k_tc, stretched where
    needed so that the virtual extension's speed ‖γ'(0)‖ / T is within it too; the timing replaces
    the curve's own (saved in curve.json / curves.json, the phase layer of the DS and of its C),
    and the duration is the longest T. What it guarantees: the propagation term has norm
    k_tc ζ ‖γ'‖ ds/dt ≤ V at every x (transport is an isometry; several curves: a convex
    combination), so ‖f(x)‖ ≤ V + k_nc d(x, π(x)) (several curves: + k_nc Σ w_i d_i); on the
    path, where d = 0, the speed is at most V. Off the path the convergence term adds to it: a
    start far from the demos approaches faster than V (the limit is the phase layer's, not a clip).
``damping``
    Variable damping (one curve only): the demos' covariance around the curve in its moving
    tangent space (:func:`~cdsm_casadi.extensions.damping.phase_statistics`, aligned by
    projection, 50 phases), D_s = d (Σ_s + d I)⁻¹ (gains in (0, 1] at the 50 phases — the fitted
    curve between them may overshoot 1 by its residual — 1 where the demos agree, 1/2 where they
    spread by √d), fitted as a log-Euclidean SPD curve (4 segments), applied as
    D(x) = D(s̃)^α, α = smoothstep(dist / threshold): I on the curve.
    d defaults to the demos' mean variance per coordinate (raised, and said so, where the gains
    would span more than the generated matrix exponential handles), the threshold to √(n d), the
    demos' RMS spread. ``damping.json`` holds the schedule; the evaluator is the
    VariableDampingDS's (``NAME_damping``: D(x), D(x) f(x), f, dist, s, π in one call).

Layer 7 (front ends).
"""
from __future__ import annotations

import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..core._io import CurveFileError, atomic_write_json, atomic_write_text, get_key
from ..core.checksum import file_sha256, params_h_text, params_text, parse_params_text
from ..core.messages import show
from ..curves.curve import curve_from_file_dict
from ..curves.fitting import fit_curve
from ..curves.phase import PhaseInfeasible, fit_phase
from ..evaluators.evaluator import load_evaluator
from ..evaluators.multi_evaluator import MultiEvaluator
from ..execution.codegen import generate
from ..execution.multi_codegen import generate as generate_multi
from ..extensions.damping import (VariableDampingDS, damping_from_covariance, fit_damping_curve, phase_statistics,
                                  schedule_from_dict)
from ..extensions.ds import CurveDS
from ..extensions.grouping import far_curves as fit_far_curves
from ..extensions.grouping import group_demos, resolve_bundles
from ..extensions.multi import MultiCurveDS, select_curves
from ..geometry import linalg
from .report import write_report
from .skill_common import base_info, new_staging, start_extension
from .skill_common import (FIT_LOCK, FLAGS, RERUN, Skill, SkillError,
                           check_params, compile_cached, publish, read_json, skill_sha256,
                           verified_bytes, perturbed_starts)

#: what ``--curves`` takes
CURVES = ("one", "each", "groups", "auto")
#: segments of a speed limit's phase curve (fit_phase's default; cdsm bench phase)
PHASE_SEGMENTS = 10
#: phases of the damping statistics, segments of the damping schedule (docs/damping.md)
DAMPING_PHASES = 50
DAMPING_SEGMENTS = 4
#: the multi-curve library's flags (MultiCurveDS.generate's)
MULTI_FLAGS = ("-O3", "-fno-math-errno")
CURVES_FILE = "curves.json"
CURVES_FORMAT = "cdsm-skill-curves"
DAMPING_FILE = "damping.json"
#: the MultiCurveDS settings a skill records (and load_skill passes back)
MULTI_SETTINGS = ("sharpness", "eps", "reach", "far_discount", "far_segments", "curve_extension",
                  "phase_weight", "lyapunov_width", "goal_tol")


@dataclass(frozen=True)
class KindOptions:
    """``curves``, ``v_max`` and ``damping`` of a fit, checked (:func:`kind_options`)."""

    curves: str = "one"
    v_max: float | None = None
    damping: dict | None = None      # None: off; else its options ("d", "threshold": None = from the demos)


def kind_options(curves, v_max, damping) -> KindOptions | None:
    """The checked options; None when all are their defaults (the single-curve skill as before).
    Raises ``ValueError`` naming the flag (and both flags of a combination that makes no sense)."""
    if not isinstance(curves, str) or curves not in CURVES:
        raise ValueError(f"fit_skill: --curves must be one of {', '.join(CURVES)}, got {show(curves)}")
    if v_max is not None:
        try:
            v = float(v_max)
        except (TypeError, ValueError):
            raise ValueError(f"fit_skill: --v-max must be a speed (a positive number), got {show(v_max)}") from None
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"fit_skill: --v-max must be positive and finite, got {show(v_max)}")
        v_max = v
    opts = None
    if damping is not None and damping is not False:
        opts = {} if damping is True else damping
        if not isinstance(opts, dict) or set(opts) - {"d", "threshold"}:
            raise ValueError(f"fit_skill: --damping takes True or a dict with 'd' and/or 'threshold', got "
                             f"{show(damping)}")
        for k, v in opts.items():
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"fit_skill: --damping {k} must be positive and finite, got {show(v)}")
        if curves != "one":
            raise ValueError(f"fit_skill: --damping works with --curves one only, not --curves {curves}: variable "
                             f"damping shapes one curve's DS (VariableDampingDS), and --curves {curves} "
                             + ("may give several curves (a MultiCurveDS)" if curves == "auto"
                                else "gives several curves (a MultiCurveDS)"))
    if curves == "one" and v_max is None and opts is None:
        return None
    return KindOptions(curves, v_max, opts)


# -- fitting ------------------------------------------------------------------------------------
def choose_curves(mode: str, M, demos) -> tuple[str, list[list[int]], str]:
    """(the kind fitted: "one" or a multi kind, the groups of demo indices, the rule in words)."""
    K = len(demos)
    if mode == "one":
        return "one", [list(range(K))], "one curve through every demo (--curves one)"
    if mode == "each":
        return "each", [[k] for k in range(K)], "one curve per demo (--curves each)"
    groups = group_demos(M, demos)
    if mode == "groups":
        return "groups", groups, f"a curve per group_demos group: {groups} (--curves groups)"
    if len(groups) == 1:
        return "one", groups, ("--curves auto: group_demos finds one group (the demos are one shape): one curve")
    return "groups", groups, (f"--curves auto: group_demos finds {len(groups)} groups {groups} (demos of "
                              f"several shapes): a curve per group")


def speed_limited(curve, v: float):
    """The minimum-time timing of ``curve`` under ‖γ'‖ ds/dt ≤ v (:func:`fit_phase`), its T
    raised where needed so that the virtual extension (speed ‖γ'(0)‖ at rate ≤ 1/T there) keeps
    to v as well. Returns (PhaseCurve, figures)."""
    ph = fit_phase(curve, v_max=v, n_segments=PHASE_SEGMENTS)
    M = curve.manifold
    start_speed = float(M.norm(curve.start_point, curve.velocity(0.0)))
    T_ext = start_speed / v
    stretched = T_ext > ph.T
    if stretched:
        ph = ph.stretched(T_ext)
    return ph, {"T": ph.T, "iterations": ph.info.get("iterations"), "collocation_gap": ph.info.get("collocation_gap"),
                "max_violation_rel": ph.info.get("max_violation_rel"), "stretched_for_extension": bool(stretched)}


def fit_damping(ds: CurveDS, demos, options: dict) -> tuple:
    """(schedule, figures): the log-Euclidean SPD schedule of the demos' covariance around ``ds``'s
    curve (module docstring: d, the scale d, the threshold)."""
    M = ds.manifold
    if len(M.tangent_shape) != 1:
        raise ValueError(f"fit_skill: --damping needs a vector tangent space; {M.name} has tangent shape "
                         f"{tuple(M.tangent_shape)}")
    st = phase_statistics(ds.curve, demos, n_phases=DAMPING_PHASES, align="projection")
    n = int(st.cov.shape[-1])
    lam = np.linalg.eigvalsh(st.cov)
    var = float(np.mean(np.trace(st.cov, axis1=1, axis2=2))) / n
    lengths = [float(np.sum(M.dist(d[:-1], d[1:]))) for d in demos]
    floor = (1e-3 * float(np.median(lengths))) ** 2 or 1e-12
    d = float(options.get("d") or max(var, floor))
    raised = None
    # gains d / (λ + d) span log((λ_max + d) / d): keep it within the generated expm's range
    limit = 0.9 * linalg.EXPM_VALID_NORM
    lam_max = float(lam.max(initial=0.0))
    if math.log1p(max(lam_max, 0.0) / d) > limit:
        raised = d
        d = lam_max / math.expm1(limit)
    D = damping_from_covariance(st.cov, d, scale=d)
    sched = fit_damping_curve(st.phases, D, n_segments=DAMPING_SEGMENTS)
    threshold = float(options.get("threshold") or math.sqrt(n * d))
    figures = {"d": d, "scale": d, "threshold": threshold, "n_phases": DAMPING_PHASES,
               "segments": DAMPING_SEGMENTS, "align": "projection", "mean_variance": var, "d_raised_from": raised,
               "gain_min": float(np.min(d / (np.maximum(lam, 0.0) + d))), "demos": len(demos),
               "residual_mean": sched.info.get("residual_mean")}
    return sched, figures


def _fit_summary(curves) -> dict:
    """skill.json's "fit" over one or several curves' fit_curve info (sums; residuals weighted by samples)."""
    infos = [c.info for c in curves]
    n = [int(i.get("n_samples") or 0) for i in infos]
    tot = max(sum(n), 1)
    statuses = sorted({str(i.get("status")) for i in infos})
    return {"status": statuses[0] if len(statuses) == 1 else ", ".join(statuses),
            "iterations": int(sum(int(i.get("iterations") or 0) for i in infos)),
            "objective": float(sum(float(i.get("objective") or 0.0) for i in infos)),
            "residual_mean": float(sum(k * float(i.get("residual_mean") or 0.0) for k, i in zip(n, infos)) / tot),
            "residual_rms": float(math.sqrt(sum(k * float(i.get("residual_rms") or 0.0) ** 2
                                                for k, i in zip(n, infos)) / tot)),
            "n_samples": int(sum(n)),
            **{k: float(sum(float(i.get(k) or 0.0) for i in infos))
               for k in ("time_build", "time_solve", "time_total")}}


def _residuals(M, systems, groups, rec) -> list[dict]:
    """Per demo: the distance of its samples to its own group's curve (closest point), and of its
    end to the goal."""
    of = {k: g for g, ks in enumerate(groups) for k in ks}
    out = []
    for k, r in enumerate(rec.recordings):
        ds = systems[of[k]]
        d = np.atleast_1d(M.dist(r.points, ds.project(r.points)))
        out.append({"demo": r.label, "curve": of[k], "samples": int(r.points.shape[0]), "mean": float(np.mean(d)),
                    "max": float(np.max(d)), "end_to_goal": float(M.dist(r.points[-1], ds.curve.end_point))})
    return out


def fit_kind(opts: KindOptions, *, rec, M, manifold: str, L, T: float, segments: int, gains, name: str, out: Path,
             evaluator: bool, report: bool, steps, t_all: float, time_unit: str):
    """The part of :func:`~cdsm_casadi.frontends.skill.fit_skill` after reading the demos, for the
    kinds of this module (its arguments, checked; ``M`` the manifold, ``L`` SE(3)'s length scale,
    ``T`` the demos' duration). Returns the Skill."""
    demos = rec.demos
    k_tc, k_nc, k_g = gains
    mode, groups, rule = choose_curves(opts.curves, M, demos)
    steps.say(rule)
    with FIT_LOCK:       # fit_curve's and fit_phase's cached IPOPT solvers: fits take turns
        if mode != "one":
            # several curves only where they reproduce the demos from their starts more closely than
            # fewer (select_curves: merged groups, group_demos' groups, one curve), scored in CasADi's VM
            # (no library compiled per candidate; its rollouts agree with the compiled ones to ≈ 1e-5)
            curves = steps.run(f"choosing the curves: {len(groups)} group(s) {groups}, merged where the demos' "
                               f"rollouts cross, or one curve (select_curves, {segments} segments)",
                               select_curves, M, demos, segments, groups=groups, one_segments=segments,
                               ds_options={"k_tc": k_tc, "k_nc": k_nc, "k_g": k_g, "duration": T, "compile": False},
                               progress=None)
            sel = curves[0].info["selection"]
            errors = ", ".join(f"{len(c['groups'])}: {c['error']:.3g}" for c in sel["candidates"])
            chosen = [list(c.info["demos"]) for c in curves]
            if len(curves) == 1:
                mode, groups = "one", chosen
                said = f"select_curves: one curve reproduces the demos best (error by curve count {errors})"
            else:
                if chosen != groups:
                    mode = "groups"
                groups = chosen
                said = f"select_curves: {len(curves)} curves {groups} (error by curve count {errors})"
            steps.say(said)
            rule += f"; {said}"
        if mode == "one":
            curves = [steps.run(f"fitting {segments} segments on {M.name} to {sum(d.shape[0] for d in demos)} "
                                f"samples (IPOPT)", fit_curve, M, demos, segments, phases=rec.phases, end="mean",
                                timing="pace" if opts.v_max is None else True)]   # --v-max: replaced below
            bundles, far_bundles, far = [[0]], [], []
        else:
            bundles = resolve_bundles(M, curves, "auto")
            far_bundles = [list(b) for b in bundles if len(b) > 1]
            far = (steps.run(f"fitting {len(far_bundles)} far curve(s) (one per bundle of several curves)",
                             fit_far_curves, M, curves, far_bundles, 6) if far_bundles else [])
        duration, timing = T, None
        if opts.v_max is not None:
            slots = curves + far
            try:
                limited = [steps.run(f"timing curve {i + 1} of {len(slots)} to the speed limit {opts.v_max:g} "
                                     f"(fit_phase, {PHASE_SEGMENTS} segments)", speed_limited, c, opts.v_max / k_tc)
                           for i, c in enumerate(slots)]
            except PhaseInfeasible as exc:
                raise ValueError(f"fit_skill: --v-max {opts.v_max:g}: {exc}") from None
            duration = max(ph.T for ph, _ in limited)
            # a curve's timing is relative (its T the share of the DS's duration it takes, as the
            # fit's own timing: CurveDS stretches it to duration × T): the limited σ over T = 1,
            # the seconds in the duration
            slots = [c.with_timing(ph.stretched(ph.T / duration)) for c, (ph, _) in zip(slots, limited)]
            curves, far = slots[:len(curves)], slots[len(curves):]
            timing = {"v_max": opts.v_max, "propagation_limit": opts.v_max / k_tc, "duration": duration,
                      "phase_segments": PHASE_SEGMENTS, "slots": [fig for _, fig in limited],
                      "bound": "|f(x)| <= v_max + k_nc * d(x, pi(x)) (several curves: + k_nc * sum_i w_i d_i)"}
            steps.say(f"speed limit {opts.v_max:g}: the curves take {', '.join(f'{ph.T:.3g}' for ph, _ in limited)} s "
                      f"at it; the skill's duration {duration:.3g} s")
        damping_info = None
        # as fit_skill's one curve: the extension back to the demos' rest spot, unless a speed
        # limit times the curve (its stretch covers the default extension only)
        ext = start_extension(M, curves[0], demos) if mode == "one" and opts.v_max is None else None
        if mode == "one":
            ds = steps.run("building the DS (compiled C, cached per manifold and segment count)", CurveDS,
                           curves[0], k_tc=k_tc, k_nc=k_nc, k_g=k_g, duration=duration, extension=ext)
            model, systems = ds, [ds]
            if opts.damping is not None:
                try:
                    sched, damping_info = steps.run("fitting the damping schedule (demos' covariance → SPD curve)",
                                                    fit_damping, ds, demos, opts.damping)
                except ValueError as exc:
                    raise ValueError(f"fit_skill: --damping: {exc}") from None
                if damping_info["d_raised_from"] is not None:
                    steps.say(f"damping: d raised from {damping_info['d_raised_from']:.3g} to {damping_info['d']:.3g} "
                              f"(the gains' spread must stay within the generated matrix exponential's range)")
                model = steps.run("building the damped DS", VariableDampingDS, ds, sched,
                                  threshold=damping_info["threshold"])
                steps.say(f"damping: d = {damping_info['d']:.3g}, threshold {damping_info['threshold']:.3g}, "
                          f"smallest gain {damping_info['gain_min']:.3g}")
        else:
            model = steps.run(f"building the MultiCurveDS ({len(curves)} curve(s), {len(far)} far)", MultiCurveDS,
                              curves, k_tc=k_tc, k_nc=k_nc, k_g=k_g, far_curves=far, bundles=bundles,
                              progress=None, duration=duration)
            systems = model.systems
    goal = curves[0].end_point
    starts = perturbed_starts(M, demos, goal)
    dt = duration / 200.0
    # damping slows the approach where the demos spread (gains down to gain_min): a longer horizon
    n_steps = 400 if damping_info is None else int(400 / max(damping_info["gain_min"], 0.1))
    rollouts = np.asarray(model.rollout(starts, dt, n_steps))
    final = [float(M.dist(X[-1], goal)) for X in rollouts]
    residuals = _residuals(M, systems, groups, rec)
    fit = _fit_summary(curves)
    steps.say(f"fit: {fit['status']}, mean residual {fit['residual_mean']:.3g}; {len(starts)} rollouts from "
              f"perturbed starts end ≤ {max(final):.2g} from the goal after {n_steps} steps of {dt:.3g} s")

    staging = new_staging(out, steps)
    try:
        built = None
        if mode == "one":
            curve_file = "curve.json"
            curves[0].save(staging / curve_file)
            if damping_info is not None:
                model.schedule.save(staging / DAMPING_FILE)
            if evaluator:
                steps.run("generating the C evaluator", generate, model, staging, name=name, flags=FLAGS,
                          compile=False)
                built = compile_cached(staging, name, steps)
                P = np.asarray(model.param_vector, dtype=float)
                atomic_write_text(staging / f"{name}_params.txt", params_text(P))
                atomic_write_text(staging / f"{name}_params.h", params_h_text(name, P))
        else:
            curve_file = CURVES_FILE
            atomic_write_json(staging / curve_file, {
                "format": CURVES_FORMAT, "curves": [c.to_dict() for c in curves],
                "far_curves": [c.to_dict() for c in far], "groups": groups, "bundles": model.bundles,
                "far_bundles": model.far_bundles}, indent=1, allow_nan=False)
            if evaluator:
                steps.run(f"generating the multi-curve C library ({model.n_slots} slots)", generate_multi, model,
                          staging, name=name, flags=MULTI_FLAGS, progress=None, compile=False)
                built = compile_cached(staging, name, steps, files=[f"{name}.c", f"{name}.h"], flags=MULTI_FLAGS)
                P = np.concatenate(model.parameter_list)
                atomic_write_text(staging / f"{name}_params.txt", params_text(P))
        info = base_info(name=name, manifold=manifold, M=M, segments=segments, L=L,
                         gains={"k_tc": k_tc, "k_nc": k_nc, "k_g": k_g, "duration": duration},
                         extension=ext, rec=rec, time_unit=time_unit, fit=fit, residuals=residuals,
                         rollouts={"dt": dt, "steps": n_steps, "starts": starts.reshape(len(starts), -1).tolist(),
                                   "final_distance_to_goal": final}, version=__version__)
        info.update({
            "kind": {"curves": mode, "requested": opts.curves, "rule": rule, "n_curves": len(curves),
                     "v_max": opts.v_max, "damping": damping_info is not None},
            "curve": {"file": curve_file, "sha256": file_sha256(staging / curve_file)},
            "timing": timing,
            "damping": None if damping_info is None else {"file": DAMPING_FILE, **damping_info},
            "multi": None if mode == "one" else {
                "groups": groups, "bundles": model.bundles, "far_bundles": model.far_bundles,
                "n_slots": model.n_slots, "settings": {k: getattr(model, k) for k in MULTI_SETTINGS},
                "curves_fit": [{"demos": g, "segments": c.n_segments, "status": c.info.get("status"),
                                "residual_mean": c.info.get("residual_mean")} for g, c in zip(groups, curves)]},
            "evaluator": None if not evaluator else {
                "name": name, "manifest": f"{name}.json", "library": f"lib{name}.so", "build": built,
                "params": f"{name}_params.txt", "params_header": f"{name}_params.h" if mode == "one" else None,
                "flags": list(FLAGS if mode == "one" else MULTI_FLAGS),
                "format": "cdsm-evaluator" if mode == "one" else "cdsm-multi-evaluator/4"},
        })
        if report:
            steps.run("writing report.html", write_report, staging / "report.html", info, curves[0], model, rec,
                      rollouts, curves=None if mode == "one" else (curves, groups))
        info["time_total"] = time.perf_counter() - t_all
        info["files"] = {f.name: file_sha256(f) for f in sorted(staging.iterdir())
                         if f.is_file() and f.name != "skill.json"}
        info["sha256"] = skill_sha256(info)
        atomic_write_json(staging / "skill.json", info, indent=1, allow_nan=False)
        publish(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    what = {"one": "one curve", "each": f"{len(curves)} curve(s), one per demo",
            "groups": f"{len(curves)} curve(s), one per group"}[mode]
    steps.say(f"wrote {out}/ ({what}" + (f", speed limit {opts.v_max:g}" if timing else "")
              + (", variable damping" if damping_info else "") + f") in {time.perf_counter() - t_all:.2f} s; "
              f"mean residual {fit['residual_mean']:.3g}, rollouts end {max(final):.2g} from the goal")
    return Skill(out, model, curves[0], rec, info)


# -- verifying and loading ------------------------------------------------------------------------
def _curves_doc(d: Path, info: dict):
    """(curves, far curves, the document) of curves.json (already hash-checked)."""
    src = str(d / CURVES_FILE)
    doc = read_json(d, info, CURVES_FILE, "a cdsm-skill-curves file")
    if not isinstance(doc, dict) or doc.get("format") != CURVES_FORMAT:
        raise CurveFileError(f"{src}: not a {CURVES_FORMAT} file", src)
    lists = {k: get_key(doc, k, src, "a cdsm-skill-curves file", list, "a list") for k in ("curves", "far_curves")}
    curves = [curve_from_file_dict(c, src, f"curves[{i}]") for i, c in enumerate(lists["curves"])]
    far = [curve_from_file_dict(c, src, f"far_curves[{i}]") for i, c in enumerate(lists["far_curves"])]
    return curves, far, doc


def verify_kind(d: Path, info: dict, manifest: dict | None) -> None:
    """The cross-checks of this module's files (after every hash matched): a multi-curve skill's
    curves.json against its manifest (counts, segments, bundles, gains, duration) and its
    NAME_params.txt against the manifest's parameters; a damped skill's damping.json against the
    manifest's schedule, threshold and the tail of its params; a timed skill's curve.json timing
    against the manifest's curve. ``manifest``: the verified single-curve manifest (None: none,
    or a multi-curve skill)."""
    kind = info["kind"]
    sj = d / "skill.json"
    if not isinstance(kind, dict) or kind.get("curves") not in ("one", "each", "groups"):
        raise CurveFileError(f"{sj}: 'kind' is {show(kind)}, not a kind cdsm fit writes", str(sj))
    ev = info.get("evaluator")
    if kind["curves"] != "one":
        curves, far, doc = _curves_doc(d, info)
        if ev is None:
            return
        mpath = d / ev["manifest"]
        man = read_json(d, info, ev["manifest"], "a cdsm-multi-evaluator manifest")
        try:
            segs = [int(c["n_segments"]) for c in man["curves"]]
            checks = [("the number of curves", man["n_curves"], len(curves)),
                      ("the number of far curves", man["n_far"], len(far)),
                      ("the curves' segments", segs, [c.n_segments for c in curves + far]),
                      ("the bundles", man["bundles"], doc.get("bundles")),
                      ("the gains", [man["multi_options"][k] for k in ("k_tc", "k_nc", "k_g")],
                       [info["gains"][k] for k in ("k_tc", "k_nc", "k_g")]),
                      ("the duration", man["ds_options"].get("duration"), info["gains"]["duration"])]
            P = np.asarray(man["parameters"], dtype=float)
        except (KeyError, TypeError, ValueError) as exc:
            raise CurveFileError(f"{mpath}: lacks or mis-types {exc}", str(mpath)) from None
        for what, got, want in checks:
            if got != want:
                raise SkillError(f"{mpath}: {what} ({show(got)}) are not curves.json's and skill.json's "
                                 f"({show(want)}); {RERUN}")
        ppath = d / ev["params"]
        Pt = parse_params_text(verified_bytes(d, info, ev["params"]).decode("utf-8", "replace"), str(ppath),
                               size=P.size)
        if not np.array_equal(Pt, P):
            i = int(np.flatnonzero(Pt != P)[0])
            raise SkillError(f"{ppath}: line {i + 1} is {show(Pt[i])}, {mpath.name}'s parameters[{i}] {show(P[i])}; "
                             f"{RERUN}")
        return
    if manifest is None:
        return
    mpath = d / ev["manifest"]
    curve = read_json(d, info, info["curve"]["file"], "a cdsm-bezier-curve file")
    if manifest.get("curve", {}).get("timing") != curve.get("timing"):
        raise SkillError(f"{mpath}: its curve's timing is not {d / info['curve']['file']}'s; {RERUN}")
    dm = info.get("damping")
    if (dm is None) != (manifest.get("damping") is None):
        raise SkillError(f"{mpath}: {'has' if manifest.get('damping') else 'lacks'} variable damping, skill.json "
                         f"{'does not' if dm is None else 'does'}; {RERUN}")
    if dm is None:
        return
    doc = read_json(d, info, dm["file"], "a damping schedule file")
    md = manifest["damping"]
    if md.get("schedule") != doc or md.get("threshold") != dm.get("threshold"):
        raise SkillError(f"{mpath}: its damping schedule or threshold is not {d / dm['file']}'s and skill.json's; "
                         f"{RERUN}")
    try:
        sched = schedule_from_dict(doc)
    except (KeyError, TypeError, ValueError) as exc:
        raise CurveFileError(f"{d / dm['file']}: not a damping schedule ({exc})", str(d / dm["file"])) from None
    P = np.asarray(manifest["params"], dtype=float)
    tail = np.concatenate([sched.param_vector(), [float(dm["threshold"])]])
    n0 = int(manifest["ds_param_size"])
    if P.size != n0 + tail.size or not np.array_equal(P[n0:], tail):
        raise SkillError(f"{mpath}: the damping part of its params is not {d / dm['file']}'s schedule and threshold; "
                         f"{RERUN}")


def load_kind(d: Path, info: dict, evaluator: bool, evaluator_kw: dict):
    """:func:`~cdsm_casadi.frontends.skill.load_skill` for this module's kinds (the folder verified)."""
    kind, g = info["kind"], info["gains"]
    ev_info = info.get("evaluator")
    if evaluator and ev_info is None:
        raise SkillError(f"load_skill: {d} has no evaluator (fitted with --no-evaluator)")
    mpath = None if ev_info is None else d / ev_info["manifest"]
    if kind["curves"] == "one":
        curve_doc = read_json(d, info, info["curve"]["file"], "a cdsm-bezier-curve file")
        manifest = None if ev_info is None else read_json(d, info, ev_info["manifest"], "a cdsm-evaluator manifest")
        if evaluator:
            retarget = evaluator_kw.pop("curve", None)
            ev = load_evaluator(d, manifest=manifest, manifest_file=mpath, **evaluator_kw)
            if hasattr(ev, "params_for"):
                check_params("the library's prepare", ev.params_for(curve_doc), ev.params, mpath)
            if retarget is not None:
                ev.set_curve(retarget)
            return ev
        curve = curve_from_file_dict(curve_doc, str(d / info["curve"]["file"]))
        model = CurveDS(curve, k_tc=g["k_tc"], k_nc=g["k_nc"], k_g=g["k_g"], duration=g["duration"],
                        extension=info.get("extension"))
        dm = info.get("damping")
        if dm is not None:
            doc = read_json(d, info, dm["file"], "a damping schedule file")
            try:
                sched = schedule_from_dict(doc)
            except (KeyError, TypeError, ValueError) as exc:
                raise CurveFileError(f"{d / dm['file']}: not a damping schedule ({exc})", str(d / dm["file"])) from None
            model = VariableDampingDS(model, sched, threshold=float(dm["threshold"]))
        if manifest is not None:
            check_params("the DS", model.param_vector, manifest["params"], mpath)
        return model
    curves, far, doc = _curves_doc(d, info)
    settings = info["multi"]["settings"]

    def build(compile_c: bool):
        return MultiCurveDS(curves, k_tc=g["k_tc"], k_nc=g["k_nc"], k_g=g["k_g"], far_curves=far,
                            bundles=doc["bundles"], progress=None, duration=g["duration"], compile=compile_c,
                            **settings)
    if evaluator:
        if evaluator_kw:
            raise ValueError(f"load_skill: a multi-curve skill's evaluator takes no options, got "
                             f"{', '.join(sorted(evaluator_kw))}")
        ev = MultiEvaluator(mpath)
        ref = build(False)      # P from curves.json: CasADi's VM, no compile
        check_params("curves.json's curves", np.concatenate(ref.parameter_list), ev.manifest["parameters"], mpath)
        return ev
    mds = build(True)
    if mpath is not None:
        man = read_json(d, info, ev_info["manifest"], "a cdsm-multi-evaluator manifest")
        check_params("the MultiCurveDS", np.concatenate(mds.parameter_list), man["parameters"], mpath)
        check_params("the MultiCurveDS's C", np.asarray(mds.coefficients, dtype=float).ravel(),
                         np.asarray(man["C"], dtype=float).ravel(), mpath)
    return mds


__all__ = ["CURVES", "KindOptions", "choose_curves", "fit_damping", "fit_kind", "kind_options", "load_kind",
           "speed_limited", "verify_kind"]
