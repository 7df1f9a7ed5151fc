"""From recordings to a skill folder: ``cdsm fit`` / ``view`` / ``rollout``, ``load_skill``.

* Reading: CSV in both quaternion orders (named and positional) gives the same points, which
  agree with scipy's ``Rotation`` (an independent quaternion convention); sign flips are made
  continuous and counted; a bad row names the file, the row, the column and the defect; a missing
  column names itself; mixed demo lengths, a folder, ``.npy``/``.npz``, the S² JSON format.
* The folder: both quaternion orders give the same curve; ``load_skill`` gives the DS and the
  compiled evaluator, which agree; a failed fit leaves the previous skill as it was; a folder
  that is not a skill is never replaced.
* The report: self-contained (no network reference), and rendered in headless Chromium: the
  meshcat scene's magenta curve and orange rollouts are on screen (skipped without Chromium).
* The CLI end to end through ``main(argv)``: fit, rollout in the input's column convention, view.
"""
from __future__ import annotations

import base64
import hashlib
import importlib.util
import io
import json
import re
import shutil
import subprocess
import sys
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import cdsm_casadi as cd
from cdsm_casadi.frontends.cli import main
from cdsm_casadi.frontends.plotting import CURVE_COLOR, DEMO_COLOR
from cdsm_casadi.frontends.report import ROLLOUT_COLOR, fig_fit, fig_profiles, profiles
from cdsm_casadi.frontends.recordings import RecordingError, RecordingWarning, example_recordings, read_recordings
from cdsm_casadi import CurveFileError
from cdsm_casadi.core.checksum import params_crc32, params_crc32_hex, params_h_text, params_text, parse_params_text
from cdsm_casadi.frontends.skill import SkillError, fit_skill, read_skill

SEG = 3          # few segments: small NLPs, quick C builds
#: the report's 3-D scene needs meshcat (the sim extra); without it the page says so
HAS_MESHCAT = importlib.util.find_spec("meshcat") is not None


# -- synthetic recordings with a known truth -------------------------------------------------------
def se3_truth(n: int, k: int = 0):
    """(t (n,), positions (n, 3), scipy Rotations): a reach that starts and ends at rest."""
    t = np.linspace(0.0, 1.5 + 0.1 * k, n)
    tau = t / t[-1]
    s = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5
    p0 = np.array([0.3, -0.1 + 0.05 * k, 0.4])
    p1 = np.array([0.5, 0.2, 0.2])
    p = p0 + (p1 - p0) * s[:, None] + np.array([0, 0, 0.05]) * np.sin(np.pi * s)[:, None]
    r0 = Rotation.from_rotvec([0.3 + 0.1 * k, -0.4, 0.2])
    r = r0 * Rotation.from_rotvec(s[:, None] * np.array([0.0, 0.9, -0.5]))
    return t, p, r


def write_csv(path, header, rows, sep=","):
    lines = [sep.join(header)] + [sep.join(repr(float(v)) if not isinstance(v, str) else v for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def r2_demo_files(folder):
    """Three noisy ℝ² demos (minimum-jerk timing, 40/50/60 samples over 2 s) as CSVs in ``folder``."""
    rng = np.random.default_rng(3)
    for k in range(3):
        t = np.linspace(0, 2, 40 + 10 * k)
        s = 10 * (t / 2) ** 3 - 15 * (t / 2) ** 4 + 6 * (t / 2) ** 5
        p = np.column_stack([(1 - s) * (1.0 + 0.1 * k), (1 - s) * np.sin(2 * s + k * 0.2)])
        write_csv(folder / f"d{k}.csv", ["time", "px", "py"], np.column_stack([t, p + 1e-3 * rng.normal(size=p.shape)]))
    return folder


def se3_files(folder, order: str = "xyzw", named: bool = True, lengths=(40, 50, 60), flips=()):
    """One CSV per demo; quaternion columns in ``order``; ``named``: qx.. names, else q0..q3.
    ``flips``: (demo, row) pairs from which on the quaternion's sign is flipped."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, n in enumerate(lengths):
        t, p, r = se3_truth(n, k)
        xyzw = r.as_quat()
        for i in range(1, n):
            if xyzw[i] @ xyzw[i - 1] < 0:
                xyzw[i] *= -1
        for d, row in flips:
            if d == k:
                xyzw[row:] *= -1
        q = xyzw if order == "xyzw" else xyzw[:, [3, 0, 1, 2]]
        names = [f"q{c}" for c in order] if named else ["q0", "q1", "q2", "q3"]
        paths.append(write_csv(folder / f"demo_{k}.csv", ["t", "x", "y", "z", *names],
                               np.column_stack([t, p, q])))
    return paths


def wxyz_from_scipy(r: Rotation) -> np.ndarray:
    q = r.as_quat()
    return q[:, [3, 0, 1, 2]]


# -- reading -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("order,named", [("xyzw", True), ("wxyz", True), ("xyzw", False), ("wxyz", False)])
def test_quaternion_orders_read_the_same_poses(tmp_path, order, named):
    se3_files(tmp_path / "d", order, named)
    rec = read_recordings([tmp_path / "d"], "SE3", quat=None if named else order)
    assert rec.columns.quat == order
    for k, r in enumerate(rec.recordings):
        t, p, rot = se3_truth(r.points.shape[0], k)
        # write_csv writes repr(float): read back exactly (measured 0); 1e-15 margin
        np.testing.assert_allclose(r.points[:, 4:], p, rtol=0, atol=1e-15)
        # the rotation matrices against scipy's, not only the numbers (q and −q are the same rotation):
        # two quaternion-to-matrix formulas on a re-normalised q, a few ε each (measured 3.3e-16);
        # 1e-12 as TOL['oracle']-style margin
        R_ours = cd.SO3().to_matrix(r.points[:, :4])
        np.testing.assert_allclose(R_ours, rot.as_matrix(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.times, t, rtol=0, atol=0)
        assert r.sign_flips == 0


def test_named_columns_decide_the_quaternion_order(tmp_path):
    """Named quaternion columns say which is which: a --quat that agrees changes nothing, one that
    contradicts them is refused (tests/test_cli_messages.py: the message)."""
    se3_files(tmp_path / "d", "wxyz", True)
    a = read_recordings([tmp_path / "d"], "SE3", quat="wxyz")
    b = read_recordings([tmp_path / "d"], "SE3")
    assert a.columns.quat == "wxyz"
    for ra, rb in zip(a.recordings, b.recordings):
        np.testing.assert_array_equal(ra.points, rb.points)
    with pytest.raises(RecordingError, match=r"demo_0\.csv: --quat xyzw contradicts the header"):
        read_recordings([tmp_path / "d"], "SE3", quat="xyzw")


def test_positional_quaternions_need_quat(tmp_path):
    se3_files(tmp_path / "d", "xyzw", named=False)
    with pytest.raises(RecordingError, match=r"demo_0\.csv.*--quat xyzw or --quat wxyz"):
        read_recordings([tmp_path / "d"], "SE3")


def test_sign_flips_are_made_continuous(tmp_path):
    se3_files(tmp_path / "ref", "xyzw", lengths=(40, 50))
    se3_files(tmp_path / "flip", "xyzw", lengths=(40, 50), flips=[(0, 10), (0, 25), (1, 30)])
    ref = read_recordings([tmp_path / "ref"], "SE3")
    got = read_recordings([tmp_path / "flip"], "SE3")
    assert [r.sign_flips for r in got.recordings] == [2, 1]
    for a, b in zip(ref.recordings, got.recordings):
        q = b.points[:, :4]
        assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)            # continuous
        np.testing.assert_array_equal(b.points, a.points)              # and the same as never flipped


def test_csv_round_trip_in_both_orders_gives_the_same_curve(tmp_path):
    se3_files(tmp_path / "a", "xyzw", flips=[(1, 20)])
    se3_files(tmp_path / "b", "wxyz", named=False)
    sa = fit_skill([tmp_path / "a"], "SE3", tmp_path / "ska", segments=SEG, report=False, evaluator=False)
    sb = fit_skill([tmp_path / "b"], "SE3", tmp_path / "skb", segments=SEG, report=False, evaluator=False,
                   quat="wxyz")
    assert sa.info["length_scale"] == sb.info["length_scale"]
    # both orders (and the undone sign flip: a negation) read the same points bit for bit, so the
    # same NLP data and the same IPOPT iterates: the same parameters (measured 0, both kernels);
    # 1e-12 margin (data that differed in its last bits would move the optimum by the NLP's
    # conditioning times that: FIT_TOL['compiled'] = 1e-10 is the level for that case)
    np.testing.assert_allclose(sa.curve.to_vector(), sb.curve.to_vector(), rtol=0, atol=1e-12)
    assert sa.info["quaternion"] == "xyzw" and sb.info["quaternion"] == "wxyz"
    assert sa.info["data"][1]["sign_flips"] == 1


@pytest.mark.parametrize("cell,column,defect", [
    ("nan", "qy", "not a finite number"),
    ("abc", "x", "'abc' is not a number"),
    ("0.9", "qw", "quaternion not of norm 1"),
])
def test_a_bad_row_names_file_row_column_and_defect(tmp_path, cell, column, defect):
    t, p, r = se3_truth(30)
    rows = [[repr(float(v)) for v in (t[i], *p[i], *r.as_quat()[i])] for i in range(30)]
    header = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
    rows[6][header.index(column)] = cell
    f = write_csv(tmp_path / "rec.csv", header, rows)
    with pytest.raises(RecordingError) as exc:
        read_recordings([f], "SE3")
    msg = str(exc.value)
    assert "rec.csv row 7 (line 8)" in msg and column in msg and defect in msg, msg
    # --drop-bad drops it, counted, and keeps every other row
    rec = read_recordings([f], "SE3", drop_bad=True).recordings[0]
    assert rec.points.shape[0] == 29 and len(rec.dropped) == 1 and rec.dropped[0][0] == 7
    assert 7 not in rec.rows.tolist()


def test_time_must_increase(tmp_path):
    t, p, r = se3_truth(20)
    t[9] = t[8]
    f = write_csv(tmp_path / "rec.csv", ["t", "x", "y", "z", "qx", "qy", "qz", "qw"],
                  np.column_stack([t, p, r.as_quat()]))
    with pytest.raises(RecordingError, match=r"rec\.csv row 10 \(line 11\): column 't': time .* not after"):
        read_recordings([f], "SE3")


def test_time_units(tmp_path):
    """ROS stamps in ns: refused as seconds (a likely unit mistake), read with time_unit="ns"."""
    t, p, r = se3_truth(20)
    f = write_csv(tmp_path / "ros.csv", ["stamp", "x", "y", "z", "qx", "qy", "qz", "qw"],
                  np.column_stack([1.7e18 + t * 1e9, p, r.as_quat()]))
    with pytest.raises(RecordingError, match=r"ros\.csv: the time column 'stamp' spans 1\.5e\+09 s.*--time-unit"):
        read_recordings([f], "SE3")
    rec = read_recordings([f], "SE3", time_unit="ns").recordings[0]
    # a stamp 1.7e18 + t·1e9 is rounded to its ulp (256 ns: ≤ 128 ns off), × 1e-9 rounds again at
    # 1.7e9 s (ulp 2.4e-7 s: ≤ 1.2e-7 s off; 1.7e18 itself is exact, its product not): each time
    # difference is ≤ 1.28e-7 + 2·1.19e-7 ≈ 3.7e-7 s off, the phase t/T ≤ 2·3.7e-7/1.5 ≈ 4.9e-7
    # (measured: duration 0, phases 2.2e-7 under the default and Prescott kernels); 1e-6 above both
    assert rec.duration == pytest.approx(t[-1], abs=1e-6)
    np.testing.assert_allclose(rec.phases, t / t[-1], rtol=0, atol=1e-6)


def test_a_missing_column_is_named(tmp_path):
    t, p, r = se3_truth(20)
    f = write_csv(tmp_path / "rec.csv", ["t", "x", "y", "z", "qx", "qy", "qz"],
                  np.column_stack([t, p, r.as_quat()[:, :3]]))
    with pytest.raises(RecordingError, match=r"rec\.csv: no column for qw .*header: t, x, y, z, qx, qy, qz"):
        read_recordings([f], "SE3")
    g = write_csv(tmp_path / "r2.csv", ["time", "x"], np.column_stack([t, p[:, 0]]))
    with pytest.raises(RecordingError, match=r"r2\.csv: no column for y"):
        read_recordings([g], "R2")


def test_mixed_lengths_a_folder_and_other_formats(tmp_path):
    folder = tmp_path / "demos"
    se3_files(folder, "xyzw", lengths=(35, 48, 61))
    (folder / "notes.md").write_text("not a recording")
    rec = read_recordings([folder], "SE3")
    assert [r.points.shape[0] for r in rec.recordings] == [35, 48, 61]
    assert [r.label for r in rec.recordings] == ["demo_0.csv", "demo_1.csv", "demo_2.csv"]
    # .npy (positional: time, position, quaternion in --quat order), .npz (named columns), TSV
    t, p, r = se3_truth(25)
    np.save(tmp_path / "a.npy", np.column_stack([t, p, r.as_quat()]))
    np.savez(tmp_path / "b.npz", t=t, x=p[:, 0], y=p[:, 1], z=p[:, 2], qw=r.as_quat()[:, 3],
             qx=r.as_quat()[:, 0], qy=r.as_quat()[:, 1], qz=r.as_quat()[:, 2])
    write_csv(tmp_path / "c.tsv", ["time", "px", "py", "pz", "qx", "qy", "qz", "qw"],
              np.column_stack([t, p, r.as_quat()]), sep="\t")
    # b.npz names its quaternion columns in wxyz order: read by the names, and said so
    with pytest.warns(RecordingWarning, match=r"b\.npz: the header names the quaternion columns qw, qx, qy, qz "
                                              r"\(wxyz\): read by those names, not by --quat xyzw"):
        got = read_recordings([tmp_path / "a.npy", tmp_path / "b.npz", tmp_path / "c.tsv"], "SE3", quat="xyzw")
    for g in got.recordings:      # .npy / .npz exact, .tsv by repr exact: as in the CSV test above
        np.testing.assert_allclose(cd.SO3().to_matrix(g.points[:, :4]), r.as_matrix(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(g.points[:, 4:], p, rtol=0, atol=1e-15)
        np.testing.assert_allclose(g.times, t, rtol=0, atol=0)
    with pytest.raises(RecordingError, match="no such file or folder"):
        read_recordings([tmp_path / "missing.csv"], "SE3")


def test_s2_json_and_unit_vectors(tmp_path):
    demos = cd.datasets.synthetic_demos(cd.Sphere(), 2, 30, 0.01, rng=1)[0]
    cd.datasets.save_s2_txt(tmp_path / "s2.json", demos)
    rec = read_recordings([tmp_path / "s2.json"], "S2")
    assert len(rec.recordings) == 2
    # re-normalised on reading: x/‖x‖ moves a unit vector's entries by ≲ 2 ε ≈ 4.4e-16 (its norm's
    # 1.5 ε and the division's ε/2; measured 1.1e-16)
    np.testing.assert_allclose(rec.demos[0], demos[0], rtol=0, atol=1e-15)
    # a CSV with 6 decimals is re-normalised; a vector far from unit is a bad row
    x = np.round(demos[0], 6)
    f = write_csv(tmp_path / "s2.csv", ["x", "y", "z"], x)
    r = read_recordings([f], "S2").recordings[0]
    # ‖x/‖x‖‖ = 1 to the rounding of two 3-term norms (≲ 1.5 ε each) and the divisions (ε/2):
    # ≲ 3.5 ε ≈ 7.8e-16 (measured 2.2e-16)
    np.testing.assert_allclose(np.linalg.norm(r.points, axis=1), 1.0, rtol=0, atol=1e-15)
    x[4] *= 1.1
    write_csv(f, ["x", "y", "z"], x)
    with pytest.raises(RecordingError, match=r"s2\.csv row 5 \(line 6\): columns 'x, y, z': not a unit vector"):
        read_recordings([f], "S2")


def test_spd_entries(tmp_path):
    demos = cd.datasets.spd_demos(2, 2, 30, 0.01, rng=2)[0]
    d = demos[0]
    f = write_csv(tmp_path / "spd.csv", ["p11", "p12", "p22"], np.column_stack([d[:, 0, 0], d[:, 0, 1], d[:, 1, 1]]))
    np.testing.assert_allclose(read_recordings([f], "SPD2").demos[0], d, rtol=0, atol=1e-15)   # repr: exact
    bad = d.copy()
    bad[3] = [[1.0, 2.0], [2.0, 1.0]]        # symmetric, not positive definite
    write_csv(f, ["p11", "p12", "p22"], np.column_stack([bad[:, 0, 0], bad[:, 0, 1], bad[:, 1, 1]]))
    with pytest.raises(RecordingError, match=r"row 4 .*not positive definite"):
        read_recordings([f], "SPD2")


# -- the skill folder -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def r2_skill(tmp_path_factory):
    """An ℝ² skill with its compiled evaluator (a quick C build, cached by source hash)."""
    tmp = r2_demo_files(tmp_path_factory.mktemp("r2"))
    out = tmp / "skill"
    return fit_skill([tmp], "R2", out, segments=SEG, name="r2ds"), tmp


def test_load_skill_round_trip(r2_skill):
    skill, tmp = r2_skill
    d = skill.directory
    for f in ("skill.json",) + R2_FILES:
        assert (d / f).is_file(), f
    assert not list(d.parent.glob(".skill.*")), "no staging folder left behind"
    info = read_skill(d)
    assert info["gains"] == {"k_tc": 1.0, "k_nc": 3.0, "k_g": 8.0, "duration": pytest.approx(2.0)}
    assert [x["file"] for x in info["data"]] == ["d0.csv", "d1.csv", "d2.csv"]
    assert info["data"][0]["sha256"] == hashlib.sha256((tmp / "d0.csv").read_bytes()).hexdigest()
    ds = cd.load_skill(d)
    ev = cd.load_skill(d, evaluator=True)
    np.testing.assert_array_equal(ds.curve.to_vector(), skill.curve.to_vector())
    X = np.random.default_rng(0).normal(size=(20, 2))
    # generated C vs CasADi's VM of the same graph: same operations, same order, no FMA, same libm:
    # bit for bit (measured 0); 1e-12 = TOL['codegen'] (test_codegen_ds.py), rounding margin only
    np.testing.assert_allclose(ev.f_batch(X), ds.evaluate(X)["f"], rtol=0, atol=1e-12)
    # the same curve vector in the same Function: the same numbers
    np.testing.assert_allclose(ds.evaluate(X)["f"], skill.ds.evaluate(X)["f"], rtol=0, atol=0)
    # the rollouts from perturbed starts reach the goal (they are in skill.json and the report)
    assert max(info["rollouts"]["final_distance_to_goal"]) < 1e-2
    # a curve.json changed after the fit is refused
    c = json.loads((d / "curve.json").read_text())
    c["params"][0] += 1e-3
    (d / "curve.json").write_text(json.dumps(c))
    try:
        with pytest.raises(SkillError, match="changed since the fit"):
            cd.load_skill(d)
    finally:
        skill.curve.save(d / "curve.json")


#: every file of the r2 skill that skill.json lists (all but skill.json)
R2_FILES = ("curve.json", "r2ds.json", "r2ds_params.txt", "r2ds_params.h", "r2ds.h", "r2ds.c", "r2ds_casadi.c",
            "r2ds_casadi.h", "libr2ds.so", "report.html")


def _copy(skill_dir, tmp_path, name="sk"):
    d = tmp_path / name
    shutil.copytree(skill_dir, d)
    return d


def _self_sha256(info: dict) -> str:
    """skill.json's own sha256, as docs/quickstart.md defines it: of the canonical JSON of its dict
    without the key "sha256" (keys sorted, no spaces)."""
    rest = {k: v for k, v in info.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(rest, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _rehash(d, *names, edit=None):
    """skill.json with the sha256 of ``names`` (and its own) brought up to date, after ``edit(info)``:
    a folder whose hashes match but whose files disagree (what only the cross-checks catch)."""
    info = json.loads((d / "skill.json").read_text())
    if edit is not None:
        edit(info)
    for n in names:
        info["files"][n] = hashlib.sha256((d / n).read_bytes()).hexdigest()
    info["sha256"] = _self_sha256(info)
    (d / "skill.json").write_text(json.dumps(info))


def _loaders(d, out):
    """Every public way in: both load_skill calls, read_skill, cdsm rollout (both paths, writing
    ``out``), cdsm view."""
    return {"load_skill": lambda: cd.load_skill(d), "load_skill(evaluator=True)": lambda: cd.load_skill(d, evaluator=True),
            "read_skill": lambda: read_skill(d),
            "cdsm rollout": lambda: main(["rollout", str(d), "--from", "0.4,-0.3", "--out", str(out), "--quiet"]),
            "cdsm rollout --python": lambda: main(["rollout", str(d), "--from", "0.4,-0.3", "--out", str(out),
                                                   "--python", "--quiet"]),
            "cdsm view": lambda: main(["view", str(d), "--no-browser"])}


def test_skill_json_lists_every_file_with_its_sha256(r2_skill, tmp_path):
    d = r2_skill[0].directory
    info = read_skill(d)
    assert sorted(info["files"]) == sorted(R2_FILES) == sorted(p.name for p in d.iterdir() if p.name != "skill.json")
    for name, h in info["files"].items():
        assert h == hashlib.sha256((d / name).read_bytes()).hexdigest(), name
    for name, load in _loaders(d, tmp_path / "roll.csv").items():       # the untouched skill passes every loader
        load()
    assert (tmp_path / "roll.csv").is_file()


@pytest.mark.parametrize("name", R2_FILES)
def test_a_changed_file_is_refused_by_every_loader(r2_skill, tmp_path, name):
    """One byte of any file of the skill changed (or the file removed): every loader refuses,
    naming the file and saying to re-run cdsm fit."""
    d = _copy(r2_skill[0].directory, tmp_path)
    data = bytearray((d / name).read_bytes())
    data[len(data) // 2] ^= 0x01
    (d / name).write_bytes(bytes(data))
    for how, load in _loaders(d, tmp_path / "roll.csv").items():
        with pytest.raises((SkillError, SystemExit), match=rf"{re.escape(name)}: changed since the fit.*re-run cdsm fit"):
            load()
    (d / name).unlink()
    with pytest.raises(SkillError, match=rf"{re.escape(name)}: missing"):
        cd.load_skill(d, evaluator=True)


def test_the_cross_checks_catch_what_the_hashes_let_through(r2_skill, tmp_path):
    """skill.json's hashes brought up to date after an edit (a tool that rewrote the folder): the
    files are checked against each other. And the guard is needed: the same edited manifest,
    its checksum removed, loads and gives another f (the failure the hashes and checks prevent)."""
    src = r2_skill[0].directory
    x = np.array([0.4, -0.3])
    f_ref = cd.load_skill(src, evaluator=True).f(x)
    m0 = json.loads((src / "r2ds.json").read_text())
    i = int(np.argmax(np.abs(np.array(m0["params"]))))     # a number that matters

    # 1. an edited manifest number: its params_crc32 disagrees
    d = _copy(src, tmp_path, "a")
    m = json.loads((d / "r2ds.json").read_text())
    m["params"][i] += 0.25
    (d / "r2ds.json").write_text(json.dumps(m))
    _rehash(d, "r2ds.json")
    for load in (lambda: cd.load_skill(d, evaluator=True), lambda: cd.load_skill(d)):
        with pytest.raises((SkillError, CurveFileError), match=r"r2ds(_params\.txt|\.json)"):
            load()
    with pytest.raises(CurveFileError, match=r"r2ds\.json: 'params' has CRC-32 .* 'params_crc32' says"):
        cd.load_evaluator(d)
    # the unguarded load: accepted, and f is wrong
    del m["params_crc32"]
    ev = cd.load_evaluator(d, manifest=m)
    assert np.max(np.abs(ev.f(x) - f_ref)) > 1e-3

    # 2. the manifest with a matching params_crc32: the params file disagrees
    m["params_crc32"] = params_crc32_hex(m["params"])
    (d / "r2ds.json").write_text(json.dumps(m))
    _rehash(d, "r2ds.json")
    with pytest.raises(SkillError, match=rf"r2ds_params\.txt: line {i + 1} is"):
        cd.load_skill(d, evaluator=True)

    # 3. manifest, params file and header all agree: P is not what curve.json gives
    (d / "r2ds_params.txt").write_text(params_text(m["params"]))
    (d / "r2ds_params.h").write_text(params_h_text("r2ds", m["params"]))
    _rehash(d, "r2ds_params.txt", "r2ds_params.h")
    for load in (lambda: cd.load_skill(d, evaluator=True), lambda: cd.load_skill(d)):
        with pytest.raises(SkillError, match=r"r2ds\.json: its params are not what curve\.json gives"):
            load()

    # 4. curve.json edited and re-hashed: it is no longer the manifest's curve
    d = _copy(src, tmp_path, "b")
    c = json.loads((d / "curve.json").read_text())
    c["params"][0] += 1e-3
    (d / "curve.json").write_text(json.dumps(c))
    _rehash(d, "curve.json")
    with pytest.raises(SkillError, match=r"r2ds\.json: its curve is not .*curve\.json's"):
        cd.load_skill(d)

    # 5. r2ds_params.h from another fit
    d = _copy(src, tmp_path, "c")
    (d / "r2ds_params.h").write_text(params_h_text("r2ds", np.array(m0["params"]) * 2))
    _rehash(d, "r2ds_params.h")
    with pytest.raises(SkillError, match=r"r2ds_params\.h: its CRC-32 0x[0-9a-f]{8} is not r2ds\.json's"):
        cd.load_skill(d, evaluator=True)

    # 6. the gains in skill.json edited: its own sha256 differs; brought up to date: not the manifest's
    d = _copy(src, tmp_path, "e")
    info = json.loads((d / "skill.json").read_text())
    assert info["sha256"] == _self_sha256(info)
    info["gains"]["k_g"] = 4.0
    (d / "skill.json").write_text(json.dumps(info))
    with pytest.raises(SkillError, match=r"skill\.json: changed since the fit"):
        cd.load_skill(d)
    _rehash(d)
    with pytest.raises(SkillError, match=r"r2ds\.json: its gains"):
        cd.load_skill(d)


def test_old_skill_json_is_refused_by_name(r2_skill, tmp_path):
    """A skill.json of version 1 (no sha256 of the files) cannot be checked: refused, saying why
    and what to do."""
    d = _copy(r2_skill[0].directory, tmp_path)
    info = json.loads((d / "skill.json").read_text())
    info["version"] = 1
    del info["files"]
    (d / "skill.json").write_text(json.dumps(info))
    for how, load in _loaders(d, tmp_path / "roll.csv").items():
        with pytest.raises((SkillError, SystemExit), match=r"skill\.json: version 1, .*sha256.*re-run cdsm fit"):
            load()


def test_failed_fit_keeps_the_old_skill_and_other_folders_are_never_replaced(r2_skill, tmp_path):
    skill, tmp = r2_skill
    before = {p.name: p.read_bytes() for p in skill.directory.iterdir()}
    bad = tmp_path / "bad.csv"
    write_csv(bad, ["x", "y"], [[0, 0], [1, "nan"], [2, 2], [3, 3]])
    with pytest.raises(RecordingError):
        fit_skill([bad], "R2", skill.directory, segments=SEG)
    assert {p.name: p.read_bytes() for p in skill.directory.iterdir()} == before
    other = tmp_path / "mine"
    other.mkdir()
    (other / "thesis.tex").write_text("keep me")
    with pytest.raises(SkillError, match="not a skill folder"):
        fit_skill([tmp], "R2", other, segments=SEG, evaluator=False, report=False)
    assert (other / "thesis.tex").read_text() == "keep me"
    with pytest.raises(ValueError, match="name must be a C identifier other than skill"):
        fit_skill([tmp], "R2", tmp_path / "x", name="skill")


# -- the CLI and the report ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def se3_cli_skill(tmp_path_factory):
    """`cdsm fit` on the shipped example (SE(3), xyzw, one sign flip), without the C build."""
    out = tmp_path_factory.mktemp("se3") / "reach"
    assert main(["fit", str(example_recordings()), "--manifold", "SE3", "--out", str(out),
                 "--segments", str(SEG), "--gains", "1,3,8", "--no-evaluator", "--quiet"]) == 0
    return out


def test_cli_fit_rollout_view(se3_cli_skill, tmp_path, capsys):
    info = read_skill(se3_cli_skill)
    assert info["quaternion"] == "xyzw" and info["manifold"] == "SE3" and info["segments"] == SEG
    assert [d["sign_flips"] for d in info["data"]] == [0, 1, 0]
    assert info["evaluator"] is None and info["length_scale"] > 0
    start = "0.20,0.18,0.48,-0.517,-0.830,0.0,0.2088"          # x y z qx qy qz qw, as the demos
    out = tmp_path / "roll.csv"
    assert main(["rollout", str(se3_cli_skill), "--from", start, "--dt", "0.01", "--steps", "400",
                 "--out", str(out), "--quiet"]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "t,x,y,z,qx,qy,qz,qw" and len(lines) == 402
    last = np.array([float(v) for v in lines[-1].split(",")])
    demo_end = np.loadtxt(example_recordings() / "demo_1.csv", delimiter=",", skiprows=1)[-1]
    goal = cd.load_skill(se3_cli_skill).curve.end_point
    # the goal in the file's convention (xyzw) against the rollout's end, by rotation matrices
    R_end = Rotation.from_quat(last[4:8]).as_matrix()
    np.testing.assert_allclose(R_end, cd.SO3().to_matrix(goal[:4]), atol=1e-2)
    np.testing.assert_allclose(last[1:4], goal[4:], atol=1e-2)
    assert np.linalg.norm(last[1:4] - demo_end[1:4]) < 0.02
    assert main(["view", str(se3_cli_skill), "--no-browser"]) == 0
    assert capsys.readouterr().out.strip().endswith("report.html")
    with pytest.raises(SystemExit, match=r"--from must be 7 finite numbers"):
        main(["rollout", str(se3_cli_skill), "--from", "1,2,3", "--out", str(out)])
    with pytest.raises(SystemExit, match=r"cdsm fit: .*--quat"):
        se3_files(tmp_path / "pos", named=False)
        main(["fit", str(tmp_path / "pos"), "--manifold", "SE3", "--out", str(tmp_path / "o"), "--quiet"])


def test_cli_progress_lines(tmp_path, capsys):
    se3_files(tmp_path / "d")      # the layout of the round-trip test's: its compiled NLP
    assert main(["fit", str(tmp_path / "d"), "--manifold", "SE3", "--out", str(tmp_path / "s"),
                 "--segments", str(SEG), "--no-evaluator", "--no-report"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"cdsm fit: fitting 3 segments on SE3.*\n.*done in [0-9.]+ s", err), err
    assert "read 3 demos (150 samples)" in err


def test_report_is_self_contained(se3_cli_skill):
    page = (se3_cli_skill / "report.html").read_text()
    assert 0.3e6 < len(page) < 8e6
    assert page.count('<img alt="') == 4 and page.count('src="data:image/png;base64,') == 4
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", page), "a network reference"
    assert ("<iframe" in page and "MeshCat" in page) if HAS_MESHCAT else "meshcat is not installed" in page
    for word in ("per-demo residuals", "Solve_Succeeded", "demo_2.csv", "xyzw", "speed", "phase"):
        assert word.lower() in page.lower(), word
    # the figures decode, and show what they say: the curve (dark blue) over the demos (light blue)
    # in the first, rollouts (orange) in the profiles
    pytest.importorskip("PIL")
    from PIL import Image
    imgs = [np.asarray(Image.open(io.BytesIO(base64.b64decode(b))).convert("RGB")).astype(int)
            for b in re.findall(r'<img alt="[^"]*" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)]
    assert len(imgs) == 4

    def count(im, hexcolor, tol=30):
        rgb = np.array([int(hexcolor[i:i + 2], 16) for i in (1, 3, 5)])
        return int(np.all(np.abs(im - rgb) < tol, axis=-1).sum())
    assert count(imgs[0], CURVE_COLOR) > 200 and count(imgs[0], DEMO_COLOR) > 200
    assert count(imgs[0], ROLLOUT_COLOR) > 100
    assert count(imgs[3], ROLLOUT_COLOR) > 500


def test_report_renders_in_chromium(se3_cli_skill, tmp_path):
    pytest.importorskip("PIL")      # optional: Pillow (with the sim extra), and Chromium below
    pytest.importorskip("meshcat")
    from PIL import Image
    from cdsm_casadi.sim._chromium import ChromiumNotFound, find_chromium, screenshot
    try:
        find_chromium()
    except ChromiumNotFound as exc:
        pytest.skip(f"no Chromium: {exc}")
    png = screenshot(se3_cli_skill / "report.html", tmp_path / "report.png", size=(1280, 1400), at="end")
    im = np.asarray(Image.open(png).convert("RGB")).astype(int)

    def near(rgb, tol=40):
        return np.all(np.abs(im - np.array(rgb)) < tol, axis=-1)
    magenta = near((0xd0, 0x1c, 0x8b))          # the scene's curve
    orange = near((0xf1, 0x69, 0x13))           # rollouts and their traces
    sky = near((0x80, 0xb0, 0xe8), 60)          # the viewer's background
    assert sky.sum() > 50000, "no meshcat viewer on screen"
    assert magenta.sum() > 300, f"curve pixels: {magenta.sum()}"
    assert orange.sum() > 300, f"rollout pixels: {orange.sum()}"
    rows = np.flatnonzero(magenta.any(axis=1))
    sky_rows = np.flatnonzero(sky.any(axis=1))
    assert sky_rows.min() <= rows.min() and rows.max() <= sky_rows.max(), "curve outside the viewer"
    # the frames move: the scene held at the start differs from the scene at the end, in the viewer
    first = np.asarray(Image.open(screenshot(se3_cli_skill / "report.html", tmp_path / "start.png",
                                             size=(1280, 1400), at=0)).convert("RGB")).astype(int)
    changed = np.any(np.abs(first - im) > 60, axis=-1)
    assert changed.sum() > 300, f"changed pixels start → end: {changed.sum()}"
    assert changed[:sky_rows.min()].sum() == 0, "pixels outside the viewer changed"


C_MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include "r2ds.h"
int main(int argc, char** argv) {
  double* P = malloc(r2ds_param_size() * sizeof(double));
  int rc = r2ds_read_params(argv[1], P);              /* the skill's r2ds_params.txt, checked */
  if (rc) { fprintf(stderr, "%s: rc %d\n", argv[1], rc); return rc; }
  long long na, nr, ni, nw;
  r2ds_work_sizes(&na, &nr, &ni, &nw);
  r2ds_workspace ws = {malloc(na * sizeof(double*)), malloc(nr * sizeof(double*)),
                       malloc(ni * sizeof(long long)), malloc(nw * sizeof(double))};
  double x[2] = {atof(argv[2]), atof(argv[3])}, f[2], s, pi[2];
  if (r2ds_f_checked(x, P, f, &s, pi, &ws) != 0) return 3;
  printf("%.17g %.17g %.17g\n", f[0], f[1], s);
  return 0;
}
"""

#: a program that pins one fit at compile time: r2ds_params.h's CRC-32 against the P it read
C_PINNED = r"""
#include <stdio.h>
#include <stdlib.h>
#include "r2ds.h"
#include "r2ds_params.h"
int main(int argc, char** argv) {
  double P[R2DS_PARAMS_SIZE];
  FILE* fp = fopen(argv[1], "r");
  if (!fp) return 2;
  for (int i = 0; i < R2DS_PARAMS_SIZE; i++) if (fscanf(fp, "%lf", &P[i]) != 1) return 2;
  fclose(fp);
  printf("%u\n", (unsigned)r2ds_params_checksum(P));
  return r2ds_check_params(P, R2DS_PARAMS_CRC32);
}
"""


def _compile(cc, src, d, lib, exe):
    subprocess.run([cc, "-Wall", "-Werror", str(src), f"-I{d}", f"-L{d}", f"-l{lib}", f"-Wl,-rpath,{d}", "-o",
                    str(exe)], check=True, capture_output=True)


def _edit_line(text: str, i: int, new: str) -> str:
    lines = text.split("\n")
    lines[i] = new
    return "\n".join(lines)


def test_the_evaluator_from_c(r2_skill, tmp_path):
    """The documented C path (docs/deploy.md): the skill's header, library and params file, from a C program; the
    parameter file checked by r2ds_read_params (count and CRC-32): a corrupted one is refused
    with its code, and never evaluated."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler")
    d = r2_skill[0].directory
    (tmp_path / "main.c").write_text(C_MAIN)
    exe = tmp_path / "main"
    _compile(cc, tmp_path / "main.c", d, "r2ds", exe)
    x = np.array([0.4, -0.3])

    def run(params):
        return subprocess.run([str(exe), str(params), repr(float(x[0])), repr(float(x[1]))], capture_output=True,
                              text=True)
    r = run(d / "r2ds_params.txt")
    assert r.returncode == 0, r.stderr
    out = r.stdout.split()
    ev = cd.load_skill(d).evaluate(x)
    # printed with %.17g (exact), generated C vs the VM of the same graph: TOL['codegen'] (measured 0)
    np.testing.assert_allclose([float(v) for v in out[:2]], ev["f"], rtol=0, atol=1e-12)
    assert float(out[2]) == pytest.approx(ev["s"], abs=1e-12)
    # corrupted copies: each refused with its code (the header's macros, parsed: not assumed)
    header = (d / "r2ds.h").read_text()
    code = {k: int(re.search(rf"#define R2DS_PARAMS_{k} (\d+)", header).group(1))
            for k in ("UNREADABLE", "MALFORMED", "MISMATCH")}
    assert len(set(code.values())) == 3 and 0 not in code.values()
    good = (d / "r2ds_params.txt").read_text()
    lines = good.split("\n")
    n = len(lines) - 2                       # the numbers; then the trailer and the final ""
    v3 = float(lines[3])
    bad = {
        "abc": (_edit_line(good, 3, "abc"), "MALFORMED"),
        "an edited number": (_edit_line(good, 3, repr(v3 + 0.25)), "MISMATCH"),
        "the last bit of a number": (_edit_line(good, 3, repr(float(np.nextafter(v3, np.inf)))), "MISMATCH"),
        "a line lost": ("\n".join(lines[:3] + lines[4:]), "MALFORMED"),
        "a line added": ("\n".join(lines[:3] + ["0.5"] + lines[3:]), "MALFORMED"),
        "no trailer (older file)": ("\n".join(lines[:n]) + "\n", "MALFORMED"),
        "a trailer from another fit": (_edit_line(good, n, "# cdsm-params n=%d crc32=0x%08x" % (n, 12345)), "MISMATCH"),
        "the wrong count": (_edit_line(good, n, lines[n].replace(f"n={n}", f"n={n + 1}")), "MALFORMED"),
        "junk after the trailer": (good + "1.0\n", "MALFORMED"),
        "nan with its CRC-32": (None, "MALFORMED"),
    }
    for what, (text, want) in bad.items():
        if text is None:       # a non-finite number whose trailer matches: refused for being non-finite
            P = np.array([float(v) for v in lines[:n]])
            P[3] = np.nan
            text = "".join(f"{v!r}\n" for v in P.tolist()) + f"# cdsm-params n={n} crc32={params_crc32_hex(P)}\n"
        f = tmp_path / "bad_params.txt"
        f.write_text(text)
        r = run(f)
        assert r.returncode == code[want], (what, r.returncode, r.stdout, r.stderr)
        assert r.stdout == "" and "bad_params.txt: rc" in r.stderr, what
        with pytest.raises(CurveFileError, match="bad_params.txt"):      # Python reads it as strictly
            parse_params_text(text, str(f), size=n)
    assert run(tmp_path / "missing.txt").returncode == code["UNREADABLE"]
    parse_params_text(good, "good", size=n)      # (and the good one passes both)


def test_params_checksum_c_python_and_zlib(r2_skill, tmp_path):
    """One checksum everywhere: the library's r2ds_params_checksum of P equals zlib.crc32 of P
    packed by struct (little-endian doubles: an independent packing), params_crc32, the manifest's
    params_crc32, the params file's trailer and r2ds_params.h's macro; and for random vectors
    (signed zeros, subnormals, huge values) C equals zlib."""
    import ctypes
    import struct
    import zlib
    d = r2_skill[0].directory
    m = json.loads((d / "r2ds.json").read_text())
    P = np.array(m["params"])
    want = zlib.crc32(struct.pack(f"<{P.size}d", *P.tolist()))
    assert params_crc32(P) == want and m["params_crc32"] == f"0x{want:08x}"
    assert (d / "r2ds_params.txt").read_text().splitlines()[-1] == f"# cdsm-params n={P.size} crc32=0x{want:08x}"
    assert f"#define R2DS_PARAMS_CRC32 0x{want:08x}u" in (d / "r2ds_params.h").read_text()
    lib = ctypes.CDLL(str(d / "libr2ds.so"))
    fn = lib.r2ds_params_checksum
    fn.restype, fn.argtypes = ctypes.c_uint32, [ctypes.POINTER(ctypes.c_double)]
    chk = lib.r2ds_check_params
    chk.restype, chk.argtypes = ctypes.c_int, [ctypes.POINTER(ctypes.c_double), ctypes.c_uint32]
    rng = np.random.default_rng(7)
    for k in range(20):
        Q = P.copy() if k == 0 else rng.normal(size=P.size) * 10.0 ** rng.integers(-300, 300, P.size)
        if k == 1:
            Q[:4] = [0.0, -0.0, 5e-324, -1.7976931348623157e308]
        Q = np.ascontiguousarray(Q)
        ptr = Q.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        c = zlib.crc32(struct.pack(f"<{Q.size}d", *Q.tolist()))
        assert fn(ptr) == c == params_crc32(Q), k
        assert chk(ptr, c) == 0 and chk(ptr, c ^ 1) != 0
    # -0.0 and 0.0 are different bytes, so different checksums (documented)
    assert params_crc32([0.0]) != params_crc32([-0.0])
    # the pinned program: P from the file, checked against the macro of r2ds_params.h
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler")
    (tmp_path / "pinned.c").write_text(C_PINNED)
    _compile(cc, tmp_path / "pinned.c", d, "r2ds", tmp_path / "pinned")
    r = subprocess.run([str(tmp_path / "pinned"), str(d / "r2ds_params.txt")], capture_output=True, text=True)
    assert r.returncode == 0 and int(r.stdout) == want, (r.returncode, r.stdout, r.stderr)
    text = (d / "r2ds_params.txt").read_text()
    (tmp_path / "edited.txt").write_text(_edit_line(text, 0, repr(float(text.split()[0]) + 0.25)))
    r = subprocess.run([str(tmp_path / "pinned"), str(tmp_path / "edited.txt")], capture_output=True, text=True)
    assert r.returncode != 0 and int(r.stdout) != want


@pytest.mark.parametrize("manifold", ["S2", "SO3", "R3"])
def test_every_manifold_fits_and_reports(manifold, tmp_path):
    """Files in each manifold's columns → a skill with a report (figures drawn for its kind)."""
    M = {"S2": cd.Sphere(), "SO3": cd.SO3(), "R3": cd.Euclidean(3)}[manifold]
    demos = cd.datasets.synthetic_demos(M, 2, 40, 0.01, rng=5)[0]
    for k, d in enumerate(demos):
        if manifold == "SO3":      # the file in xyzw, as scipy writes it
            rows, head = d[:, [1, 2, 3, 0]], ["qx", "qy", "qz", "qw"]
        else:
            rows, head = d, ["x", "y", "z"]
        write_csv(tmp_path / f"d{k}.csv", head, rows)
    sk = fit_skill([tmp_path], manifold, tmp_path / "out", segments=SEG, evaluator=False)
    for got, want in zip(sk.recordings.demos, demos):
        # the reader re-normalises (and fixes the quaternion's sign): a few ε against canonicalize's own
        # normalisation (measured 8.9e-16); 1e-12 margin
        np.testing.assert_allclose(got, M.canonicalize(want), rtol=0, atol=1e-12)
    page = (tmp_path / "out" / "report.html").read_text()
    assert page.count('<img alt="') == 4
    assert ("<iframe" in page) == (manifold == "SO3" and HAS_MESHCAT)
    assert max(sk.info["rollouts"]["final_distance_to_goal"]) < 0.05


def test_spd2_report_figures():
    """SPD(2)'s figures: ellipses along the phase, the rollout profiles (CasADi's VM: the compiled
    SPD graphs take a minute to build the first time, which the fit and report do not need here)."""
    M = cd.SPD(2)
    demos = cd.datasets.synthetic_demos(M, 2, 40, 0.01, rng=5)[0]
    curve = cd.fit_curve(M, demos, SEG, end="mean", compile=False)
    ds = cd.CurveDS(curve, compile=False)
    R = ds.rollout(np.stack([d[0] for d in demos]), 0.005, 400)      # twice the duration, as fit_skill
    fig = fig_fit("SPD2", curve, ds, demos, R)
    assert len(fig.axes) >= 2
    prof = profiles("SPD2", ds, R, 0.005, demos, [None, None])
    assert prof["dist"][:, -1].max() < 0.05 * prof["dist"][:, 0].min()
    # the phase increments are ≥ 1.5e-6 here (measured; the last step's), ≫ the projection's phase
    # resolution (≈ 1e-8; up to 5e-7 only at an end at rest): −1e-9 allows rounding, no noise
    assert np.all(np.diff(prof["phase"], axis=1) > -1e-9)
    fig_profiles(prof)


def test_columns_by_name(tmp_path):
    """--columns picks and orders the value columns of a file whose names say nothing."""
    t, p, r = se3_truth(30)
    q = r.as_quat()
    f = write_csv(tmp_path / "odd.csv", ["stamp_ns", "a", "b", "c", "d", "e", "f", "g", "junk"],
                  np.column_stack([t, q[:, 3], p, q[:, :3], np.zeros(30)]))
    rec = read_recordings([f], "SE3", quat="wxyz", columns=["b", "c", "d", "a", "e", "f", "g"],
                          time_column="stamp_ns")
    # as in test_quaternion_orders_read_the_same_poses: a few ε (measured 3.3e-16), repr exact (0)
    np.testing.assert_allclose(cd.SO3().to_matrix(rec.demos[0][:, :4]), r.as_matrix(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.demos[0][:, 4:], p, rtol=0, atol=1e-15)
    assert rec.columns.header() == ["stamp_ns", "a", "b", "c", "d", "e", "f", "g"]
    # written back in that convention: the file's own order
    np.testing.assert_allclose(rec.columns.to_rows(rec.demos[0]), np.column_stack([q[:, 3], p, q[:, :3]]),
                               rtol=0, atol=1e-12)       # re-normalised q: a few ε (measured 0)
    with pytest.raises(RecordingError, match="no column 'zz'"):
        read_recordings([f], "SE3", quat="wxyz", columns=["b", "c", "d", "a", "e", "f", "zz"])
    with pytest.raises(RecordingError, match="give --quat"):
        read_recordings([f], "SE3", columns=["b", "c", "d", "a", "e", "f", "g"])


def test_concurrent_fits(r2_skill, tmp_path):
    """Several threads: each gets its own complete skill; the same target ends as one complete skill."""
    src = r2_skill[1]
    targets = [tmp_path / "a", tmp_path / "b", tmp_path / "same", tmp_path / "same"]
    with ThreadPoolExecutor(4) as pool:
        skills = list(pool.map(lambda out: fit_skill([src], "R2", out, segments=SEG, evaluator=False,
                                                     report=False), targets))
    ref = r2_skill[0].curve.to_vector()
    for s in skills:
        np.testing.assert_array_equal(s.curve.to_vector(), ref)
    for out in set(targets):
        np.testing.assert_array_equal(cd.load_skill(out).curve.to_vector(), ref)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "same"], "staging folders left"


def test_view_live_serves_the_scene_and_stops(se3_cli_skill):
    """`cdsm view --live`: a meshcat server serves the viewer while the command runs, and is gone after."""
    pytest.importorskip("meshcat")
    proc = subprocess.Popen([sys.executable, "-m", "cdsm_casadi.frontends.cli", "view", str(se3_cli_skill), "--live",
                             "--no-browser", "--seconds", "4"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        url = None
        for line in proc.stdout:
            m = re.search(r"cdsm view --live: (http://\S+)", line)
            if m:
                url = m.group(1)
                break
        assert url is not None, proc.stderr.read()
        with urllib.request.urlopen(url, timeout=5) as r:
            assert r.status == 200 and b"meshcat" in r.read().lower()
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with pytest.raises(OSError):
        urllib.request.urlopen(url, timeout=2)


def test_report_without_meshcat(tmp_path, monkeypatch):
    """Without meshcat (an optional dependency) the report has its figures and says why no scene."""
    monkeypatch.setitem(sys.modules, "meshcat", None)      # `import meshcat` raises ImportError
    se3_files(tmp_path / "d")
    fit_skill([tmp_path / "d"], "SE3", tmp_path / "s", segments=SEG, evaluator=False)
    page = (tmp_path / "s" / "report.html").read_text()
    assert "No 3-D scene: meshcat is not installed" in page and "<iframe" not in page
    assert page.count('<img alt="') == 4


# -- what a killed run leaves ---------------------------------------------------------------------
FIT_SCRIPT = """
import sys
from cdsm_casadi.frontends.skill import fit_skill
fit_skill([sys.argv[1]], "R2", sys.argv[2], segments=3, name=sys.argv[3], report=False,
          progress=lambda line: print(line, flush=True))
"""


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            if int(stat[stat.rfind(")") + 2:].split()[1]) == pid:
                out.append(int(p.name))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")
def test_kill_9_during_the_compile_leaves_debris_the_next_fit_removes(r2_skill, tmp_path):
    """A fit killed with SIGKILL while gcc compiles its evaluator leaves its staging folder (and the
    compile cache its temporary object); the next fit removes exactly those, and nothing of a
    process that still runs, of this process's other threads, of another host (unless a day old),
    or with a name that only looks alike."""
    import os
    import secrets
    import signal
    import time
    from cdsm_casadi.core._build import cache_dir
    from cdsm_casadi.core.debris import owner_tag, process_start
    if (shutil.which("gcc") or shutil.which("cc")) is None:
        pytest.skip("no C compiler")
    src = r2_skill[1]
    out = tmp_path / "skill"
    name = f"kill{secrets.token_hex(4)}"          # a C API of its own: the compile cache misses
    cache = cache_dir()
    script = tmp_path / "fit.py"
    script.write_text(FIT_SCRIPT)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"])
    try:
        proc = subprocess.Popen([sys.executable, str(script), str(src), str(out), name], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        for line in proc.stdout:
            if line.startswith("building the C evaluator"):
                break
        else:
            pytest.fail(f"the fit never reached the compile: {proc.stderr.read()}")
        t_end = time.monotonic() + 30
        while not (gcc := _children(proc.pid)) and time.monotonic() < t_end:
            time.sleep(0.01)
        assert gcc, "no compiler process seen"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert proc.returncode == -signal.SIGKILL
        t_end = time.monotonic() + 120            # the orphaned gcc finishes (or fails) on its own
        while any(Path(f"/proc/{g}").exists() for g in gcc) and time.monotonic() < t_end:
            time.sleep(0.05)
        staged = list(tmp_path.glob(".skill.staging-*"))
        assert len(staged) == 1 and (staged[0] / "curve.json").is_file() and not out.exists()
        dead = staged[0].name.split(".staging-", 1)[1]
        host, pid = dead.split("-")[:2]
        assert int(pid) == proc.pid
        tmps = list(cache.glob(f".{name}_api_*.[co].{dead}.tmp"))       # the source and maybe the object
        if not any(".o." in t.name for t in tmps):     # gcc died with its parent's pipes before
            tmps.append(cache / f".{name}_api_{'0' * 20}.o.{dead}.tmp")      # writing: the same debris, by hand
            tmps[-1].write_bytes(b"\x7fELF half")

        live = f"{host}-{sleeper.pid}-{process_start(sleeper.pid)}-7"
        reused = f"{host}-{sleeper.pid}-{process_start(sleeper.pid) + 1}-7"     # that PID, another start
        mine = owner_tag().rsplit("-", 1)[0] + "-12345"                          # this process, another thread
        keep = [f".skill.staging-{live}", f".skill.staging-{mine}", ".skill.staging-otherhost9-1-1-1",
                f".skill.staging-{dead}x", f".skill2.staging-{dead}", f".skill.staging-{dead}.bak",
                f"skill.staging-{dead}"]
        gone = [f".skill.staging-{reused}", ".skill.old-otherhost9-2-2-2"]
        for n in keep + gone:
            (tmp_path / n).mkdir()
            (tmp_path / n / "x").write_text("x")
        old = time.time() - 2 * 24 * 3600
        os.utime(tmp_path / ".skill.old-otherhost9-2-2-2", (old, old))
        live_tmp = cache / f".{name}_api_{'1' * 20}.o.{live}.tmp"
        live_tmp.write_bytes(b"in use")

        # the next run: a new process, to the end
        r = subprocess.run([sys.executable, str(script), str(src), str(out), name], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert f"removed .skill.staging-{dead}/" in r.stdout
        assert not staged[0].exists() and not any(t.exists() for t in tmps)
        for n in gone:
            assert not (tmp_path / n).exists(), n
        for n in keep:
            assert (tmp_path / n / "x").read_text() == "x", n
        assert live_tmp.read_bytes() == b"in use"
        assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".skill.")) == \
            sorted(n for n in keep if n.startswith(".skill."))
        cd.load_skill(out, evaluator=True)        # and the skill is whole
    finally:
        sleeper.kill()
        sleeper.wait()
        for f in [*cache.glob(f"*lib{name}_*"), *cache.glob(f"*{name}_*.o*")]:
            f.unlink()


def test_readme_c_example(tmp_path):
    """The documented C program (docs/deploy.md, "One curve"), as printed (its own file names: a
    skill ``reach`` fitted to the shipped SE(3) recordings), compiled with the page's command line:
    it prints rc 0 and Python's velocity; with one number of reach_params.txt edited it refuses,
    with the checksum's code."""
    cc = shutil.which("gcc")
    if cc is None:
        pytest.skip("no gcc (the documented command line)")
    readme = (Path(__file__).resolve().parents[1] / "docs" / "deploy.md").read_text()
    prog = re.search(r"## One curve.*?```c\n(.*?)```", readme, re.S).group(1)
    cmd = re.search(r"\n    (gcc main\.c .*)\n", readme).group(1)
    assert "reach_read_params" in prog
    fit_skill([example_recordings()], "SE3", tmp_path / "reach", segments=SEG, name="reach", report=False)
    (tmp_path / "main.c").write_text(prog)
    build = cmd.split(" && ")[0]
    subprocess.run(build, shell=True, cwd=tmp_path, check=True, capture_output=True)
    r = subprocess.run(["./main"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, (r.stdout, r.stderr)
    m = re.fullmatch(r"rc 0  f = \((\S+) (\S+) (\S+) \| (\S+) (\S+) (\S+)\)  s = (\S+)\n", r.stdout)
    assert m, r.stdout
    x = np.array([float(v) for v in re.search(r"double x\[7\] = \{([^}]*)\}", prog).group(1).split(",")])
    x[:4] /= np.linalg.norm(x[:4])
    e = cd.load_skill(tmp_path / "reach", evaluator=True).evaluate(x)
    # printed %.3f: half a unit of the last digit, 5e-4 (measured 4e-4, 4.2e-4: uniform rounding error,
    # not a drift), plus C vs Python of the same graph (TOL['codegen'] = 1e-12) for a value on a tie
    np.testing.assert_allclose([float(v) for v in m.groups()[:6]], e["f"], rtol=0, atol=5e-4 + 1e-12)
    assert float(m.group(7)) == pytest.approx(e["s"], abs=5e-4 + 1e-12)
    header = (tmp_path / "reach" / "reach.h").read_text()
    mismatch = int(re.search(r"#define REACH_PARAMS_MISMATCH (\d+)", header).group(1))
    p = tmp_path / "reach" / "reach_params.txt"
    text = p.read_text()
    p.write_text(_edit_line(text, 2, repr(float(text.split()[2]) + 0.25)))
    r = subprocess.run(["./main"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == mismatch and r.stdout == "" and "reach_params.txt" in r.stderr, (r.returncode, r.stderr)
