"""``cdsm fit --curves each|groups|auto``, ``--v-max``, ``--damping``: the other kinds of skill.

Each kind fits, writes, verifies and loads both ways (Python and the compiled evaluator), and its
C and Python rollouts agree; a changed file is refused by every loader, and files that disagree
with each other (hashes brought up to date) by the cross-checks; the speed limit holds along
rollouts (and the same skill without it breaks it, so the test can fail); the default fit is
unchanged (no "kind" key, the same curve and parameters as without the new arguments);
combinations that make no sense are refused naming both flags.
"""
from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.frontends.cli import main
from cdsm_casadi.evaluators.multi_evaluator import MultiEvaluator
from cdsm_casadi.extensions.damping import VariableDampingDS
from cdsm_casadi.frontends.skill import SkillError, fit_skill, read_skill
from conftest import TOL
from test_skill import r2_demo_files

SEG = 3
NAME = "r2k"
#: what a rollout's speed may exceed V by, besides k_nc·d (the convergence term): the phase
#: fit's own dense check (its max_violation_rel, ≤ 1e-6 relative by fit_phase's contract when T
#: is free: the collocation gap is closed by stretching T) plus rounding of |x_{k+1} − x_k| / dt
SPEED_ROUNDING = 1e-12


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory):
    """Three ℝ² demos (the layout of test_skill.py's r2 skill: its compiled NLPs are reused)."""
    return r2_demo_files(tmp_path_factory.mktemp("r2k"))


KINDS = {"each": dict(curves="each"), "vmax": dict(v_max=0.5), "damping": dict(damping=True),
         "each_vmax": dict(curves="each", v_max=0.5)}


@pytest.fixture(scope="module")
def skills(demos_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("kinds")
    return {k: fit_skill([demos_dir], "R2", root / k, segments=SEG, name=NAME, **kw) for k, kw in KINDS.items()}


@pytest.mark.parametrize("kind", list(KINDS))
def test_each_kind_fits_loads_both_ways_and_rolls_out(skills, kind, tmp_path):
    sk = skills[kind]
    d = sk.directory
    info = read_skill(d)
    multi = kind.startswith("each")
    assert info["kind"]["curves"] == ("each" if multi else "one")
    assert (d / ("curves.json" if multi else "curve.json")).is_file()
    assert (d / "damping.json").is_file() == (kind == "damping")
    ds, ev = cd.load_skill(d), cd.load_skill(d, evaluator=True)
    assert isinstance(ds, cd.MultiCurveDS if multi else (VariableDampingDS if kind == "damping" else cd.CurveDS))
    assert isinstance(ev, MultiEvaluator) if multi else ev.manifest["format"] == "cdsm-evaluator"
    if multi:
        assert ds.n_curves == 3 and info["multi"]["groups"] == [[0], [1], [2]]
    X = np.random.default_rng(0).normal(scale=0.5, size=(9, 2))
    # the generated C of the same graph (TOL['codegen']: rounding margin only, measured 0)
    np.testing.assert_allclose(ev.f_batch(X), ds(X), rtol=0, atol=TOL["codegen"])
    x0 = np.array([0.95, 0.12])
    dt = 0.01
    n = int(3 * info["gains"]["duration"] / dt)      # three traversals of the curve's own time
    Xp, Xc = ds.rollout(x0, dt, n), ev.rollout(x0, dt, n)
    # the same loops in C (warm-started, or the damped DS's plain step): TOL['codegen'] per step,
    # contracted by the DS (measured: bit for bit)
    np.testing.assert_allclose(Xc, Xp, rtol=0, atol=n * TOL["codegen"])
    assert np.linalg.norm(Xp[-1] - sk.curve.end_point) < 2e-2
    if kind == "damping":
        D = ds.damping(x0)
        np.testing.assert_allclose(ev.damping(x0)["D"], D, rtol=0, atol=TOL["codegen"])
        np.testing.assert_allclose(D, D.T, rtol=0, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(D) > 0) and np.all(np.linalg.eigvalsh(D) <= 1 + 1e-9)  # gains in (0, 1]
        np.testing.assert_allclose(ds.damping(sk.curve(0.5)), np.eye(2), atol=1e-9)  # I on the curve
    # cdsm rollout, both ways, in the demos' columns
    for extra in ([], ["--python"]):
        out = tmp_path / f"roll{len(extra)}.csv"
        args = ["rollout", str(d), "--from", "0.95,0.12", "--dt", str(dt), "--steps", str(n), "--out", str(out),
                "--quiet"] + extra
        if kind == "damping":
            args += ["--damping-out", str(tmp_path / f"D{len(extra)}.csv")]
        assert main(args) == 0
        rows = np.loadtxt(out, delimiter=",", skiprows=1)
        assert out.read_text().splitlines()[0] == "time,px,py" and rows.shape == (n + 1, 3)
        np.testing.assert_allclose(rows[:, 1:], Xp, rtol=0, atol=1e-9)     # CSV decimals: repr, exact
        if kind == "damping":
            Drows = np.loadtxt(tmp_path / f"D{len(extra)}.csv", delimiter=",", skiprows=1)
            assert Drows.shape == (n + 1, 3 + 4)
            np.testing.assert_allclose(Drows[0, 3:].reshape(2, 2), ds.damping(x0), rtol=0, atol=1e-12)
    assert main(["view", str(d), "--no-browser"]) == 0
    page = (d / "report.html").read_text()
    assert ("Curves by group" in page) == multi


def test_the_speed_limit_holds_along_rollouts_and_binds(skills):
    """‖f(x)‖ ≤ V + k_nc·Σ w_i d_i (the module docstring's bound); along rollouts from each demo's
    start and from γ(0) the measured speed |x_{k+1} − x_k| / dt (= ‖f(x_k)‖ for an ℝⁿ Euler step)
    keeps to it, reaches V (the limit binds), and the same curves without the limit exceed V."""
    V = 0.5
    for kind in ("vmax", "each_vmax"):
        sk = skills[kind]
        ds = cd.load_skill(sk.directory)
        info = read_skill(sk.directory)
        viol = max(s["max_violation_rel"] for s in info["timing"]["slots"])
        assert viol <= 1e-6
        starts = [r.points[0] for r in sk.recordings.recordings] + [sk.curve(0.0)]
        dt = 0.005
        X = ds.rollout(np.array(starts), dt, 1200)
        speed = np.linalg.norm(np.diff(X, axis=1), axis=2) / dt
        ev = ds.evaluate(X[:, :-1].reshape(-1, 2))
        d = np.sum(ev["weights"] * ev["dist"], axis=1) if kind == "each_vmax" else \
            np.linalg.norm(X[:, :-1].reshape(-1, 2) - ev["pi"], axis=1)
        bound = V * (1 + viol) + ds.k_nc * d.reshape(speed.shape) + SPEED_ROUNDING
        assert np.all(speed <= bound), float(np.max(speed - bound))
        assert speed[-1].max() > 0.6 * V        # from γ(0) it moves at the limit's scale
        assert X[-1, -1] @ X[-1, -1] < 1e-4     # and arrives
    free = cd.load_skill(skills["each"].directory)     # the same demos, no limit
    Xf = free.rollout(skills["each"].recordings.recordings[0].points[0], 0.005, 600)
    assert np.max(np.linalg.norm(np.diff(Xf, axis=0), axis=1) / 0.005) > 1.5 * V


def test_auto_picks_by_group_demos(demos_dir, tmp_path):
    """--curves auto: one group (these demos are one shape) → the one-curve DS, and says why."""
    sk = fit_skill([demos_dir], "R2", tmp_path / "a", segments=SEG, curves="auto", evaluator=False, report=False)
    info = read_skill(sk.directory)
    assert info["kind"]["curves"] == "one" and "one group" in info["kind"]["rule"]
    assert isinstance(cd.load_skill(sk.directory), cd.CurveDS)


def test_defaults_unchanged(demos_dir, tmp_path):
    """All three arguments at their defaults: the skill of before (no "kind" key, none of the new
    files), the same curve and parameters as a fit that does not pass them."""
    a = fit_skill([demos_dir], "R2", tmp_path / "a", segments=SEG, name=NAME, report=False)
    b = fit_skill([demos_dir], "R2", tmp_path / "b", segments=SEG, name=NAME, report=False, curves="one",
                  v_max=None, damping=None)
    ia, ib = read_skill(a.directory), read_skill(b.directory)
    assert not {"kind", "timing", "damping", "multi"} & set(ia)
    assert sorted(ia["files"]) == sorted(ib["files"])
    for f in ("curve.json", f"{NAME}_params.txt", f"{NAME}_params.h"):
        assert (a.directory / f).read_bytes() == (b.directory / f).read_bytes(), f


def _rehash(d, *names):
    info = json.loads((d / "skill.json").read_text())
    for n in names:
        info["files"][n] = hashlib.sha256((d / n).read_bytes()).hexdigest()
    rest = {k: v for k, v in info.items() if k != "sha256"}
    info["sha256"] = hashlib.sha256(json.dumps(rest, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    (d / "skill.json").write_text(json.dumps(info))


@pytest.mark.parametrize("kind,name", [("each", "curves.json"), ("each", f"{NAME}.json"), ("each", f"lib{NAME}.so"),
                                       ("damping", "damping.json"), ("vmax", "curve.json")])
def test_a_changed_file_is_refused(skills, tmp_path, kind, name):
    d = tmp_path / "sk"
    shutil.copytree(skills[kind].directory, d)
    data = bytearray((d / name).read_bytes())
    data[len(data) // 2] ^= 0x01
    (d / name).write_bytes(bytes(data))
    for load in (lambda: cd.load_skill(d), lambda: cd.load_skill(d, evaluator=True), lambda: read_skill(d)):
        with pytest.raises(SkillError, match=f"{name}: changed since the fit"):
            load()
    with pytest.raises(SystemExit, match="changed since the fit"):
        main(["rollout", str(d), "--from", "0.9,0.1", "--out", str(tmp_path / "r.csv"), "--quiet"])


def test_the_cross_checks_catch_what_the_hashes_let_through(skills, tmp_path):
    # damping.json's schedule edited and re-hashed: the manifest's schedule says otherwise
    d = tmp_path / "damp"
    shutil.copytree(skills["damping"].directory, d)
    doc = json.loads((d / "damping.json").read_text())
    doc["log_curve"]["params"][0] += 1e-3
    (d / "damping.json").write_text(json.dumps(doc))
    _rehash(d, "damping.json")
    with pytest.raises(SkillError, match="damping schedule"):
        read_skill(d)
    # curves.json's curve edited and re-hashed: P recomputed from it is not the manifest's
    d = tmp_path / "multi"
    shutil.copytree(skills["each"].directory, d)
    doc = json.loads((d / "curves.json").read_text())
    doc["curves"][1]["params"][0] += 1e-3
    (d / "curves.json").write_text(json.dumps(doc))
    _rehash(d, "curves.json")
    for ev in (False, True):
        with pytest.raises(SkillError, match="params are not what curve.json gives|params are not"):
            cd.load_skill(d, evaluator=ev)
    # the params file edited (and its trailer, and the hash): not the manifest's parameters
    d = tmp_path / "multi2"
    shutil.copytree(skills["each"].directory, d)
    from cdsm_casadi.core.checksum import params_text, parse_params_text
    p = d / f"{NAME}_params.txt"
    P = parse_params_text(p.read_text(), str(p))
    P[3] += 1.0
    p.write_text(params_text(P))
    _rehash(d, p.name)
    with pytest.raises(SkillError, match=f"{NAME}_params.txt: line 4"):
        read_skill(d)


def test_nonsense_is_refused_naming_the_flags(demos_dir, tmp_path, skills):
    for curves in ("each", "groups", "auto"):
        with pytest.raises(SystemExit, match=f"--damping works with --curves one only, not --curves {curves}"):
            main(["fit", str(demos_dir), "--manifold", "R2", "--out", str(tmp_path / "x"), "--curves", curves,
                  "--damping", "--quiet"])
    with pytest.raises(SystemExit):
        main(["fit", str(demos_dir), "--manifold", "R2", "--out", str(tmp_path / "x"), "--v-max", "-1"])
    with pytest.raises(ValueError, match="--v-max must be positive"):
        fit_skill([demos_dir], "R2", tmp_path / "x", v_max=float("nan"))
    with pytest.raises(ValueError, match="--curves must be one of"):
        fit_skill([demos_dir], "R2", tmp_path / "x", curves="every")
    with pytest.raises(SystemExit, match="--damping-out: .* has no variable damping"):
        main(["rollout", str(skills["each"].directory), "--from", "0.9,0.1", "--out", str(tmp_path / "r.csv"),
              "--damping-out", str(tmp_path / "D.csv")])
    assert not (tmp_path / "x").exists()
