"""The ``cdsm`` console command.

    cdsm bench maps        per-manifold node counts and timings of exp/log/dist/transport
    cdsm bench fit         fit all 26 LASA S² shapes (curve-fitting NLP)
    cdsm bench lasa-s2     the paper's Table I on LASA S² (the main job)
    cdsm bench lasa-s2 --curves one,each,groups [--multimodal]
                           one curve vs several (MultiCurveDS) side by side, + Multi_Models_1..4
    cdsm bench multi       the same comparison on 4 shapes by default (its own seeds)
    cdsm bench phase       phase modulation (speed limit) over the 26 LASA S² shapes
    cdsm bench codegen     latency of the generated C evaluator (C, ctypes, casadi.external, VM)
    cdsm bench damping     variable damping: covariance → SPD curve build time, D(x)f(x) latency
    cdsm bench passive     latency of the passive impedance tick (energy tank, budget): C loop, Python
    cdsm bench sim         real-time factor of the Franka dressing torque loop (--robot mobile: the mobile manipulator's)
    cdsm codegen CURVE_FILE --out DIR   generate and compile a C evaluator of a curve's DS
    cdsm fit DEMOS... --manifold SE3 --out SKILL_DIR
                           your recordings (CSV/TSV, .npy/.npz, S² JSON; files or folders) → a
                           skill folder: curve.json, skill.json, the C evaluator, report.html
    cdsm view SKILL_DIR [--live]        open the skill's report (--live: serve its meshcat scene)
    cdsm rollout SKILL_DIR --from "x0..." --dt 0.01 --steps 500 --out path.csv
                           a rollout of the skill's DS, written in its demos' column convention
    cdsm sim dressing --case iii        the Franka dressing simulation (needs the ``sim`` extra)
    cdsm sim dressing --robot mobile --case far   the mobile manipulator's

Layer 7 (front ends).
"""
from __future__ import annotations

import argparse
import importlib
import re
import sys
import time
import warnings
import webbrowser
from pathlib import Path

import numpy as np

from ..core._io import atomic_write_text
from ..core.messages import show
from ..curves.curve import BezierCurve, manifold_from_dict
from ..curves.fitting import FitError
from ..evaluators.evaluator import load_evaluator
from ..execution.codegen import generate
from ..extensions.ds import CurveDS
from .rosbag import write_rollout_bag
from .recordings import (MANIFOLDS, QUAT_ORDERS, TIME_UNITS, ColumnConvention, RecordingError, RecordingWarning,
                         is_manifold_name,
                         point_from_row)
from .report import scene_commands, send_commands
from .skill import DEFAULT_GAINS, DEFAULT_SEGMENTS, SkillError, fit_skill, load_skill, read_skill, write_rollout
from .skill_kinds import CURVES

# bench name -> module in cdsm_casadi.frontends.bench exposing ``add_arguments(parser)`` and ``run(args)``
BENCHES = {
    "maps": "maps",
    "fit": "fit",
    "lasa-s2": "lasa_s2",
    "multi": "multi",
    "codegen": "codegen",
    "phase": "phase",
    "damping": "damping",
    "passive": "passive",
    "sim": "sim",
    "obstacles": "obstacles",
}


def plain_text(doc: str) -> str:
    """A docstring as ``--help`` prints it: reStructuredText markup gone (````x```` → x,
    ``:func:`~a.b`` → b, ```x``` → x, a closing ``::`` → ``:``) and the "Layer N (...)." line dropped."""
    text = re.sub(r":[a-z]+:`(~?)([^`]*)`", lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2),
                  doc)
    text = re.sub(r"``([^`]+)``", r"\1", text)
    text = re.sub(r"`([^`]+)`_?", r"\1", text)
    text = re.sub(r"::$", ":", text, flags=re.M)
    text = re.sub(r"^\s*Layer \d+ \([^)]*\)\.\s*$", "", text, flags=re.M)
    return re.sub(r"\n{3,}", "\n\n", text).strip() + "\n"


def _codegen(args) -> int:
    curve = BezierCurve.load(args.curve_file)
    if args.manifold and args.manifold not in (curve.manifold.name, type(curve.manifold).__name__):
        raise SystemExit(f"cdsm codegen: {args.curve_file} holds a curve on {curve.manifold.name}, "
                         f"not {args.manifold}")
    ds = CurveDS(curve, k_tc=args.k_tc, k_nc=args.k_nc, k_g=args.k_g, duration=args.duration)
    out = generate(ds, args.out, name=args.name, flags=None if args.flags == "pieces" else tuple(args.flags.split()))
    ev = load_evaluator(out)
    x = curve(0.5)
    print(f"wrote {out}/{args.name}.h, {args.name}.c, {args.name}_casadi.c, lib{args.name}.so, {args.name}.json "
          f"({curve.manifold.name}, {curve.n_segments} segments); f(γ(0.5)) = {ev.f(x)}")
    return 0


def _manifold_name(text: str) -> str:
    if not is_manifold_name(text):
        raise argparse.ArgumentTypeError(f"unknown manifold {show(text)} (one of {', '.join(MANIFOLDS)}, or R<n>)")
    return text


def _gains(text: str) -> tuple[float, float, float]:
    try:
        g = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--gains must be three numbers k_tc,k_nc,k_g, got {show(text)}") from None
    if len(g) != 3 or not all(np.isfinite(v) and v > 0 for v in g):
        raise argparse.ArgumentTypeError(f"--gains must be three positive numbers k_tc,k_nc,k_g, got {show(text)}")
    return g


def _progress(args):
    if args.quiet:
        return None
    return lambda line: print(f"cdsm {args.command}: {line}", file=sys.stderr, flush=True)


def _fit(args) -> int:
    columns = None if args.columns is None else [c.strip() for c in args.columns.split(",") if c.strip()]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RecordingWarning)
        try:
            return _fit_skill(args, columns)
        finally:
            for w in caught:      # never silent, --quiet or not
                print(f"cdsm fit: warning: {w.message}", file=sys.stderr)


def _fit_skill(args, columns) -> int:
    bag = {}
    if args.topic is not None:
        bag["topic"] = args.topic
    if args.tf is not None:
        parts = [p.strip() for p in args.tf.split(",")]
        if len(parts) != 2 or not all(parts):
            raise SystemExit(f"cdsm fit: --tf wants PARENT,CHILD, got {show(args.tf)}")
        bag["tf"] = tuple(parts)
    if args.joints is not None:
        bag["joints"] = tuple(j.strip() for j in args.joints.split(",") if j.strip())
    if args.split is not None:
        bag["split"] = args.split
    if args.receive_time:
        bag["stamps"] = "receive"
    try:
        skill = fit_skill(args.demos, args.manifold, args.out, segments=args.segments, gains=args.gains,
                          length_scale=args.length_scale, quat=args.quat, columns=columns,
                          time_column=args.time_column, time_unit=args.time_unit, drop_bad=args.drop_bad,
                          name=args.name,
                          duration=args.duration, report=not args.no_report,
                          evaluator=not args.no_evaluator, progress=_progress(args), curves=args.curves,
                          v_max=args.v_max, damping=True if args.damping else None, **bag)
    except (RecordingError, SkillError, ValueError) as exc:
        raise SystemExit(f"cdsm fit: {exc}") from None
    except FitError as exc:     # IPOPT did not converge: nothing was written
        raise SystemExit(f"cdsm fit: {exc}; nothing written (try other --segments)") from None
    dropped = sum(d["rows_dropped"] for d in skill.info["data"])
    if dropped:     # never silent, --quiet or not
        print(f"cdsm fit: dropped {dropped} bad row(s) in all (--drop-bad; listed in {skill.directory}/skill.json)",
              file=sys.stderr)
    if not args.quiet:
        print(skill.directory)
    return 0


def _view(args) -> int:
    try:
        info = read_skill(args.skill_dir)
    except (SkillError, ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"cdsm view: {exc}") from None
    if args.live:
        return _view_live(args, info)
    report = Path(args.skill_dir).resolve() / "report.html"
    if not report.is_file():
        raise SystemExit(f"cdsm view: {report} does not exist (fitted with --no-report?)")
    print(report.as_uri())
    if not args.no_browser and not webbrowser.open(report.as_uri()):
        print("cdsm view: no browser could be started here; open the file above in one", file=sys.stderr)
    return 0


def _view_live(args, info) -> int:
    """Serve the skill's meshcat scene (curve, frames along it and along rollouts) until Ctrl-C."""
    if info["manifold"] not in ("SO3", "SE3"):
        raise SystemExit(f"cdsm view --live: the meshcat scene is drawn for SO3 and SE3 skills; this one is "
                         f"on {info['manifold']} (its report.html has the figures)")
    try:
        import meshcat       # optional: the ``sim`` extra
    except ImportError:
        raise SystemExit("cdsm view --live: meshcat is not installed (pip install meshcat, or the sim extra)") from None
    ds = load_skill(args.skill_dir)
    ro = info["rollouts"]
    starts = np.array(ro["starts"]).reshape((-1,) + tuple(ds.manifold.point_shape))
    rollouts = ds.rollout(starts, ro["dt"], ro["steps"])
    curve = ds.curve if hasattr(ds, "curve") else ds.curves[0]      # several curves: the scene draws curve 0
    if not hasattr(ds, "curve"):
        print(f"cdsm view --live: the scene draws curve 0 of {ds.n_curves} (report.html draws them all, by group)",
              file=sys.stderr)
    commands = scene_commands(info["manifold"], curve, rollouts)
    vis = meshcat.Visualizer()
    try:
        send_commands(vis, commands)
        print(f"cdsm view --live: {vis.url()} (Ctrl-C stops the server)", flush=True)
        if not args.no_browser:
            webbrowser.open(vis.url())
        t_end = None if args.seconds is None else time.monotonic() + args.seconds
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        proc = getattr(vis.window, "server_proc", None)
        if proc is not None and proc.poll() is None:     # the server meshcat started for us, by its PID
            proc.kill()
            proc.wait()
    return 0


def _parse_point(text: str, n: int) -> tuple[np.ndarray, list[str]]:
    """(the values, the texts as typed) of ``--from``."""
    parts = [p for p in text.replace(",", " ").split() if p]
    try:
        vals = np.array([float(p) for p in parts])
    except ValueError:
        raise SystemExit(f"cdsm rollout: --from must be {n} numbers, got {show(text)}") from None
    if vals.size != n or not np.all(np.isfinite(vals)):
        raise SystemExit(f"cdsm rollout: --from must be {n} finite numbers, got {vals.size} ({show(text)})")
    return vals, parts


def _rollout(args) -> int:
    try:
        info = read_skill(args.skill_dir)
        conv = ColumnConvention.from_dict(info["columns"])
        # in the skill's columns and order, checked there (the message names them as typed)
        vals, typed = _parse_point(args.x0, len(conv.names))
        x0 = point_from_row(conv, vals, who="--from", typed=typed)
        use_ev = info.get("evaluator") is not None and not args.python
        kind = info.get("kind") or {}
        multi = kind.get("curves", "one") != "one"
        if args.damping_out is not None and not kind.get("damping"):
            raise SystemExit(f"cdsm rollout: --damping-out: {args.skill_dir} has no variable damping (fit it with "
                             f"cdsm fit --damping)")
        model = load_skill(args.skill_dir, evaluator=use_ev, canonicalize=True) if use_ev and not multi else \
            load_skill(args.skill_dir, evaluator=use_ev)
        if not use_ev or multi:      # the multi-curve evaluator checks, but does not canonicalize
            M = getattr(model, "manifold", None) or manifold_from_dict(info["manifold_spec"], "skill.json")
            x0 = M.point_check("--from", canonicalize=True).check(x0[None], True)[0]
        X = model.rollout(x0, args.dt, args.steps)
        damp = None if args.damping_out is None else _damping_along(model, X)
    except (SkillError, ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"cdsm rollout: {exc}") from None
    if damp is not None:
        dout = write_damping(args.damping_out, damp, args.dt, info)
        if not args.quiet:
            print(f"cdsm rollout: wrote {dout} ({X.shape[0]} rows: t, s, dist, D11..D{damp['D'].shape[1]}"
                  f"{damp['D'].shape[1]}, D(x) row by row)", file=sys.stderr)
    if str(args.out).lower().endswith(".mcap"):
        try:
            out = write_rollout_bag(args.out, X, np.arange(X.shape[0]) * args.dt, info["manifold"],
                                    topic=args.topic, frame_id=args.frame_id)
        except (ValueError, RecordingError) as exc:
            raise SystemExit(f"cdsm rollout: {exc}") from None
        if not args.quiet:
            print(f"cdsm rollout: wrote {out}/ (ROS 2 bag, MCAP: {X.shape[0]} PoseStamped on {args.topic}, "
                  f"one nav_msgs/Path on {args.topic}/path)", file=sys.stderr)
        return 0
    out = write_rollout(args.out, info, X, args.dt)
    if not args.quiet:
        cols = ", ".join(conv.header() if conv.time else ["t", *conv.names])
        what = {"each": "MultiCurveDS", "groups": "MultiCurveDS"}.get(kind.get("curves"), "CurveDS")
        what = "VariableDampingDS" if kind.get("damping") else what
        print(f"cdsm rollout: wrote {out} ({X.shape[0]} rows: {cols}; "
              f"{'compiled evaluator' if use_ev else what})", file=sys.stderr)
    return 0


def _damping_along(model, X) -> dict:
    """D(x), s̃(x) and d(x, π(x)) at each state of a rollout X of a damped skill (its
    VariableDampingDS, or its evaluator one C call per state)."""
    if hasattr(model, "evaluate") and hasattr(model, "schedule"):      # VariableDampingDS: batched
        ev = model.evaluate(X)
        return {"D": np.asarray(ev["D"]), "s": np.asarray(ev["s"]), "dist": np.asarray(ev["dist"])}
    rows = [model.damping(x) for x in X]
    return {"D": np.stack([r["D"] for r in rows]), "s": np.array([r["s"] for r in rows]),
            "dist": np.array([r["dist"] for r in rows])}


def write_damping(path, damp: dict, dt: float, info: dict) -> Path:
    """CSV of t (the skill's time unit), s, dist and D's entries row by row (D11, D12, ..)."""
    n = damp["D"].shape[1]
    unit = TIME_UNITS[info.get("time_unit", "s")]
    head = ["t", "s", "dist"] + [f"D{i + 1}{j + 1}" for i in range(n) for j in range(n)]
    t = np.arange(damp["D"].shape[0]) * dt / unit
    rows = np.column_stack([t, damp["s"], damp["dist"], damp["D"].reshape(len(t), -1)])
    text = ",".join(head) + "\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in rows) + "\n"
    return atomic_write_text(path, text)


def _v_max(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--v-max must be a speed (a positive number), got {show(text)}") from None
    if not (np.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"--v-max must be positive and finite, got {show(text)}")
    return v


def _add_skill_commands(sub) -> None:
    f = sub.add_parser("fit", help="fit a skill to your recordings (CSV/TSV, .npy/.npz, S² JSON, ROS bags)",
                       description="Read demonstrations (one file per demo, or folders of them, or ROS bags), "
                       "fit a curve on the manifold and write a skill folder: curve.json, skill.json, the "
                       "generated C evaluator (NAME.h/.c, libNAME.so, NAME.json) and report.html.")
    f.add_argument("demos", nargs="+", help="recordings: files or folders; or ROS bags (a ROS 2 bag folder, "
                                            ".mcap, .db3, a ROS 1 .bag) with --topic, --tf or --joints")
    f.add_argument("--manifold", default=None, type=_manifold_name, metavar="{" + ",".join(MANIFOLDS) + ",R<n>}",
                   help="the demos' manifold (required for files; ROS bags: SE3 for poses, R<n> for --joints)")
    f.add_argument("--topic", default=None,
                   help="ROS bag: the pose topic (PoseStamped, PoseWithCovarianceStamped, TransformStamped, "
                        "Odometry), or with --joints the JointState topic")
    f.add_argument("--tf", default=None, metavar="PARENT,CHILD",
                   help="ROS bag: the transform PARENT → CHILD out of /tf and /tf_static (chains composed)")
    f.add_argument("--joints", default=None, metavar="A,B,..",
                   help="ROS bag: sensor_msgs/JointState positions of these joints (a DS in joint space, R<n>)")
    f.add_argument("--split", default=None, metavar="none|gap:S|rest:V,S|windows:FILE",
                   help="ROS bag: several demos in one bag: cut at time gaps > S s, at rests (speed < V for ≥ S s), "
                        "or at the t0,t1 windows of FILE (s from the first stamp); default none")
    f.add_argument("--receive-time", action="store_true",
                   help="ROS bag: use the bag's receive times instead of the messages' header stamps")
    f.add_argument("--out", required=True, help="the skill folder to write (replaced if it is a skill)")
    f.add_argument("--segments", type=int, default=DEFAULT_SEGMENTS, help="Bézier segments (default %(default)s)")
    f.add_argument("--gains", type=_gains, default=DEFAULT_GAINS, help="k_tc,k_nc,k_g (default 1,3,8)")
    f.add_argument("--length-scale", type=float, default=None,
                   help="SE(3): metres per radian of the screw metric (default: from the demos)")
    f.add_argument("--quat", choices=QUAT_ORDERS, default=None,
                   help="quaternion order in the files; required when the columns do not say (no qx.. "
                        "names); where a header names them, the names decide: a --quat that "
                        "contradicts them is an error (a warning where other files need --quat)")
    f.add_argument("--columns", default=None,
                   help="the files' value columns, comma-separated, in the order x,y,z then the quaternion "
                        "in --quat order (SE3), p11,p12,.. (SPD)")
    f.add_argument("--time-column", default=None, help="name of the time column ('none': ignore one)")
    f.add_argument("--time-unit", default="s", choices=("s", "ms", "us", "ns"),
                   help="unit of the time column (default s; ROS stamps: ns)")
    f.add_argument("--duration", type=float, default=None,
                   help="seconds to traverse the curve (default: the demos' mean duration, else 1)")
    f.add_argument("--drop-bad", action="store_true", help="drop bad rows (counted) instead of stopping")
    f.add_argument("--name", default="cdsm_ds", help="C prefix of the evaluator (default %(default)s)")
    f.add_argument("--no-report", action="store_true", help="skip report.html")
    f.add_argument("--no-evaluator", action="store_true", help="skip generating and compiling the C evaluator")
    f.add_argument("--curves", choices=CURVES, default="one",
                   help="one curve (default), one per demo (each), one per group of demos of one shape (groups: "
                        "group_demos), or auto (group_demos: one group -> one, several -> groups); several "
                        "curves make a MultiCurveDS skill with its generated multi-curve library")
    f.add_argument("--v-max", type=_v_max, default=None, metavar="V",
                   help="speed limit (the manifold's metric per second: R<n> its units, S2/SO3 rad/s, SE3 "
                        "sqrt(|v|^2 + L_c^2 |w|^2)): the phase layer re-times each curve to it (fit_phase); "
                        "|f| <= V on the path, + k_nc * distance off it")
    f.add_argument("--damping", action="store_true",
                   help="variable damping from the demos' covariance around the curve (VariableDampingDS; "
                        "--curves one only): D(x) f(x), D = I on the curve")
    f.add_argument("--quiet", action="store_true", help="no progress lines")
    f.set_defaults(func=_fit)
    v = sub.add_parser("view", help="open a skill's report.html (--live: serve its meshcat scene)")
    v.add_argument("skill_dir")
    v.add_argument("--live", action="store_true", help="serve the meshcat scene (SO3/SE3) until Ctrl-C")
    v.add_argument("--no-browser", action="store_true", help="print the address only")
    v.add_argument("--seconds", type=float, default=None, help=argparse.SUPPRESS)   # tests: stop after
    v.set_defaults(func=_view)
    r = sub.add_parser("rollout", help="roll a skill's DS out from a start, write CSV in the demos' columns")
    r.add_argument("skill_dir")
    r.add_argument("--from", dest="x0", required=True,
                   help="the start, in the demos' value columns and order (e.g. \"x,y,z,qx,qy,qz,qw\")")
    r.add_argument("--dt", type=float, default=0.01)
    r.add_argument("--steps", type=int, default=500)
    r.add_argument("--out", required=True, help="CSV (or .tsv) to write; a name ending in .mcap: a ROS 2 bag "
                                                "(MCAP) of PoseStamped and one nav_msgs/Path (SE3, SO3, R3 skills)")
    r.add_argument("--topic", default="/cdsm/rollout", help=".mcap: the PoseStamped topic (default %(default)s)")
    r.add_argument("--frame-id", default="world", help=".mcap: the header frame_id (default %(default)s)")
    r.add_argument("--python", action="store_true", help="use the CurveDS instead of the compiled evaluator")
    r.add_argument("--damping-out", default=None, metavar="PATH",
                   help="a damped skill (cdsm fit --damping): also write D(x) along the rollout to this CSV "
                        "(t, s, dist, D11..Dnn row by row)")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=_rollout)


def _add_sim(sub) -> None:
    """``cdsm sim ...`` lives in the top-level ``sim`` package (Pinocchio, meshcat: the ``sim`` extra)."""
    p = sub.add_parser("sim", help="robot simulations (Franka dressing); needs pip install -e '.[sim]'")
    try:
        module = importlib.import_module("cdsm_casadi.sim.cli")
    except ModuleNotFoundError as exc:
        missing = exc.name

        def unavailable(args):
            raise SystemExit(f"cdsm sim: cannot import {show(missing)}; install the simulation extra with "
                             f"pip install -e '.[sim]'")
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=unavailable)
        return
    module.add_arguments(p)
    p.set_defaults(func=module.run)


def build_parser() -> argparse.ArgumentParser:
    """The ``cdsm`` argument parser, every subcommand and flag (the documentation's CLI page is
    generated from it: ``docs/hooks/cli_page.py``)."""
    parser = argparse.ArgumentParser(prog="cdsm", description=plain_text(__doc__),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="run a benchmark (prints figures, writes JSON)")
    bench_sub = bench.add_subparsers(dest="bench", required=True)
    for name, mod in BENCHES.items():
        try:
            module = importlib.import_module(f"cdsm_casadi.frontends.bench.{mod}")
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("cdsm_casadi.frontends.bench"):
                continue
            raise
        summary = plain_text((module.__doc__ or "").strip().splitlines()[0]).strip()
        p = bench_sub.add_parser(name, help=summary, description=summary)
        module.add_arguments(p)
        p.set_defaults(func=module.run)
    cg = sub.add_parser("codegen", help="generate and compile a C evaluator of a curve's DS")
    cg.add_argument("curve_file", help="a curve saved with BezierCurve.save (JSON)")
    cg.add_argument("--out", required=True, help="output directory")
    cg.add_argument("--manifold", default=None, help="expected manifold (e.g. Sphere, SE3): checked")
    cg.add_argument("--name", default="cdsm_ds", help="C prefix of the generated API")
    cg.add_argument("--k-tc", type=float, default=1.0)
    cg.add_argument("--k-nc", type=float, default=3.0)
    cg.add_argument("--k-g", type=float, default=8.0)
    cg.add_argument("--duration", type=float, default=1.0)
    cg.add_argument("--flags", default="pieces",
                    help="'pieces' (default): each piece of the library its own flags, as cdsm fit builds "
                         "(cdsm_casadi.execution.codegen.piece_flags); or compiler flags for every piece, "
                         "e.g. --flags='-O2 -march=native'")
    cg.set_defaults(func=_codegen)
    _add_skill_commands(sub)
    _add_sim(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
