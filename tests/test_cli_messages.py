"""What a user reads: error messages and ``--help`` (issue 22, "a deployed skill can be silently wrong").

* Values in messages are plain numbers: no ``np.float64(0.18)`` (numpy 2's repr), however the
  value arrived. A scan of the source finds no ``!r`` in an f-string (messages go through
  :func:`cdsm_casadi.core.messages.show`), and errors triggered with numpy scalars say ``-0.18``.
* ``cdsm fit``: a file of another manifold is named by its width (and the manifold's) before any
  ``--quat`` question or row; a ``--quat`` that contradicts a header naming the quaternion
  columns is refused, one beside files that need it is warned about; pose files for a point
  manifold are refused.
* ``cdsm rollout --from``: a non-unit quaternion is named in the skill's column order (the order
  the user typed), with the values as typed.
* ``--help``: plain text for ``cdsm`` and every subcommand (no reStructuredText markup).
"""
from __future__ import annotations

import ast
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.frontends.cli import main, plain_text
from cdsm_casadi.core.messages import plain, show
from cdsm_casadi.extensions.damping import damping_from_covariance
from cdsm_casadi.frontends.recordings import (ColumnConvention, RecordingError, example_recordings, point_from_row,
                                   read_recordings)
from cdsm_casadi.frontends.skill import read_skill

ROOT = Path(__file__).resolve().parents[1]
#: the f-strings that write code or data, not messages: ``repr`` is what they need there
#: (file, the formatted expression)
REPR_WRITERS = {
    ("cdsm_casadi/__init__.py", "real"),                 # Python source for runpy
    ("cdsm_casadi/execution/codegen.py", "point_tol"),   # a C #define (a Python float: round trip)
    ("cdsm_casadi/core/checksum.py", "x"),               # NAME_params.txt, one float per line
}


# -- values in messages ------------------------------------------------------------------------
def test_show_prints_plain_numbers():
    assert show(np.float64(0.18)) == "0.18"
    assert show(np.int64(3)) == "3"
    assert show((np.float64(0.5), np.float64(-1.0))) == "(0.5, -1.0)"
    assert show([np.float32(0.25)]) == "[0.25]"
    assert show(np.array([[1.0, 2.5]])) == "[[1.0, 2.5]]"
    assert show({"a": np.float64(1.5)}) == "{'a': 1.5}"
    assert show("wxyz") == "'wxyz'" and show(None) == "None" and show(0.1) == "0.1"
    assert show(np.float64("nan")) == "nan" and show(np.bool_(True)) == "True"
    assert plain(np.float64(2.0)).__class__ is float


def _fstring_reprs(path: Path):
    """(line, expression) of every ``{expr!r}`` in the file's f-strings."""
    src = path.read_text()
    for node in ast.walk(ast.parse(src, str(path))):
        if isinstance(node, ast.FormattedValue) and node.conversion == ord("r"):
            yield node.lineno, ast.get_source_segment(src, node.value)


def test_no_repr_in_messages():
    """numpy 2 writes a scalar's repr as ``np.float64(0.18)``: a message formats values with
    ``show(x)``, never ``{x!r}`` (nor repr of a tuple or list of them)."""
    found = []
    for folder in ("cdsm_casadi", "problems", "sim"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            for line, expr in _fstring_reprs(path):
                if (rel, expr) not in REPR_WRITERS:
                    found.append(f"{rel}:{line}: {{{expr}!r}}")
    assert not found, "use show(x) (cdsm_casadi.core.messages) in messages:\n" + "\n".join(found)


@pytest.fixture(scope="module")
def s2_curve():
    demos = [d[::25] for d in cd.datasets.lasa_s2("Angle")[:2]]
    return cd.fit_curve(cd.Sphere(), demos, 2, end="mean")


F = np.float64
#: (what, a call with a numpy scalar that raises, the plain number the message must show)
NUMPY_ERRORS = [
    ("CurveDS gain", lambda c: cd.CurveDS(c, k_tc=F(-0.18)), "-0.18"),
    ("CurveDS.rollout dt", lambda c: cd.CurveDS(c).rollout(c(0.5), F(-0.18), 3), "-0.18"),
    ("SE3 length scale", lambda c: cd.SE3(length_scale=F(-0.18)), "-0.18"),
    ("Sphere n", lambda c: cd.Sphere(np.int64(0)), "got 0"),
    ("SPD n", lambda c: cd.SPD(np.int64(0)), "got 0"),
    ("fit_curve trim_rest", lambda c: cd.fit_curve(cd.Sphere(), [c(np.linspace(0, 1, 20))] * 2, 2,
                                                   trim_rest=F(0.7)), "0.7"),
    ("fit_phase v_max", lambda c: cd.fit_phase(c, v_max=F(-0.18)), "-0.18"),
    ("PointCheck tol", lambda c: cd.Sphere().point_check("who", tol=F(-0.18)), "-0.18"),
    ("check_point index", lambda c: cd.Sphere().check_point(np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 0.0]])),
     "index (1, 0)"),
    ("covariance index", lambda c: damping_from_covariance(np.array([np.eye(2), -np.eye(2)]), 1.0),
     "covariance (1,)"),
]


def _npy_recording(tmp_path, rows, name="demo.npy"):
    np.save(tmp_path / name, np.asarray(rows, dtype=float))
    return tmp_path / name


#: recordings from .npy: the cells arrive as numpy scalars (t, then the values)
NPY_ERRORS = [
    ("a NaN cell", "R2", [[0, 0.1, 0.2], [1, np.nan, 0.3], [2, 0.2, 0.2], [3, 0.3, 0.1]],
     "demo.npy row 2 (line 2): column 'x': nan is not a finite number"),
    ("time not increasing", "R2", [[0, 0.1, 0.2], [0.18, 0.2, 0.3], [0.18, 0.2, 0.2], [1, 0.3, 0.1]],
     "demo.npy row 3 (line 3): column 't': time 0.18 is not after the previous row's 0.18"),
]


@pytest.mark.parametrize("what,manifold,rows,text", NPY_ERRORS, ids=[w for w, *_ in NPY_ERRORS])
def test_recording_errors_show_plain_numbers(tmp_path, what, manifold, rows, text):
    path = _npy_recording(tmp_path, rows)
    with pytest.raises(RecordingError) as info:
        read_recordings([path], manifold)
    msg = str(info.value)
    assert "np." not in msg and text in msg, msg


@pytest.mark.parametrize("what,call,number", NUMPY_ERRORS, ids=[w for w, _, _ in NUMPY_ERRORS])
def test_errors_show_numpy_scalars_as_plain_numbers(s2_curve, what, call, number):
    with pytest.raises(ValueError) as info:
        call(s2_curve)
    msg = str(info.value)
    assert "np." not in msg and number in msg, msg


# -- cdsm fit: which files, which columns ----------------------------------------------------------
def _example_folder(tmp_path) -> Path:
    """The shipped SE(3) demos (header t,x,y,z,qx,qy,qz,qw) copied, without their README."""
    folder = tmp_path / "demos"
    folder.mkdir()
    for f in sorted(example_recordings().glob("*.csv")):
        shutil.copy(f, folder / f.name)
    return folder


def _s2_points(n: int = 40) -> np.ndarray:
    x = np.random.default_rng(0).normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _fit_error(argv) -> str:
    with pytest.raises(SystemExit) as info:
        main(argv)
    return str(info.value.code)


@pytest.mark.parametrize("quat", [None, "xyzw"])
def test_a_file_of_another_manifold_is_named_by_its_width_first(tmp_path, quat):
    """An S² .npy among SE(3) CSVs: the file, its width and the manifold's, before any --quat
    question and before any row (demo_1.csv has a bad row here: the width is reported first)."""
    folder = _example_folder(tmp_path)
    lines = (folder / "demo_1.csv").read_text().splitlines()
    lines[5] = lines[5].replace(lines[5].split(",")[4], "nan", 1)
    (folder / "demo_1.csv").write_text("\n".join(lines) + "\n")
    np.save(folder / "s2.npy", _s2_points())
    out = tmp_path / "skill"
    msg = _fit_error(["fit", str(folder), "--manifold", "SE3", "--out", str(out), "--quiet"]
                     + ([] if quat is None else ["--quat", quat]))
    assert f"{folder / 's2.npy'}: 3 columns, but SE3 needs 7 columns (x, y, z and a quaternion), or 8 " \
           "with a time column first; 3 columns fit R3, S2, SPD2 (or R2 with a time column): a file of " \
           "another manifold?" in msg, msg
    assert "--quat" not in msg and "row" not in msg
    assert not out.exists()


def test_width_with_a_named_time_column(tmp_path):
    (tmp_path / "t.csv").write_text("t,a,b\n0,1,2\n1,2,3\n2,3,4\n")
    msg = _fit_error(["fit", str(tmp_path / "t.csv"), "--manifold", "SE3", "--out", str(tmp_path / "s")])
    assert "t.csv: 3 columns, one of them time, but SE3 needs 7 value columns (x, y, z and a quaternion) " \
           "besides the time column 't'; 2 value columns fit R2" in msg, msg


def test_pose_files_for_a_point_manifold(tmp_path):
    """SE(3) CSVs read as S² (their x, y, z named): refused, naming the quaternion columns."""
    folder = _example_folder(tmp_path)
    msg = _fit_error(["fit", str(folder), "--manifold", "S2", "--out", str(tmp_path / "s")])
    assert "demo_1.csv: the header names a quaternion (qx, qy, qz, qw) besides the positions: a pose " \
           "recording (--manifold SE3 or SO3), not S2 points; to fit S2 to its positions alone give " \
           "--columns x,y,z" in msg, msg


def test_quat_that_contradicts_the_header_is_refused(tmp_path):
    folder = _example_folder(tmp_path)
    msg = _fit_error(["fit", str(folder), "--manifold", "SE3", "--quat", "wxyz", "--out", str(tmp_path / "s")])
    assert f"{folder / 'demo_1.csv'}: --quat wxyz contradicts the header, which names the quaternion " \
           "columns qx, qy, qz, qw (xyzw) (3 files in all); the header decides: drop --quat (or give " \
           "--quat xyzw)" in msg, msg
    # one that agrees is fine, and reads what no --quat reads
    a = read_recordings([folder], "SE3", quat="xyzw")
    b = read_recordings([folder], "SE3")
    assert a.columns.quat == "xyzw"
    for ra, rb in zip(a.recordings, b.recordings):
        np.testing.assert_array_equal(ra.points, rb.points)


def test_quaternion_columns_named_in_another_order(tmp_path):
    (tmp_path / "odd.csv").write_text("t,x,y,z,qw,qz,qy,qx\n" + "".join(
        f"{k},0,0,{k},1,0,0,0\n" for k in range(5)))
    with pytest.raises(RecordingError, match=r"odd\.csv: the header names the quaternion columns in the "
                                             r"order qw, qz, qy, qx \(wzyx\), neither xyzw nor wxyz"):
        read_recordings([tmp_path / "odd.csv"], "SE3", quat="xyzw")


def test_quat_for_unnamed_files_beside_named_ones_warns(tmp_path, capsys):
    """--quat wxyz for a positional .npy beside a CSV that names xyzw: each read its own way, and
    cdsm fit says so (--quiet or not)."""
    folder = tmp_path / "d"
    folder.mkdir()
    shutil.copy(example_recordings() / "demo_1.csv", folder / "a.csv")
    rows = np.loadtxt(example_recordings() / "demo_3.csv", delimiter=",", skiprows=1)
    np.save(folder / "b.npy", rows[:, [0, 1, 2, 3, 7, 4, 5, 6]])       # t, x, y, z, qw, qx, qy, qz
    assert main(["fit", str(folder), "--manifold", "SE3", "--quat", "wxyz", "--out", str(tmp_path / "s"),
                 "--segments", "3", "--no-evaluator", "--no-report", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert f"cdsm fit: warning: {folder / 'a.csv'}: the header names the quaternion columns qx, qy, qz, qw " \
           "(xyzw): read by those names, not by --quat wxyz (which the files without names use: b.npy)" in err, err
    rec = read_skill(tmp_path / "s")
    assert [d["file"] for d in rec["data"]] == ["a.csv", "b.npy"]


# -- cdsm rollout --from: in the skill's columns --------------------------------------------------
@pytest.fixture(scope="module")
def wxyz_skill(tmp_path_factory):
    """A skill fitted to files whose header names wxyz (so --from is typed in wxyz) and one in
    xyzw, without the C build."""
    base = tmp_path_factory.mktemp("skills")
    out = {}
    for order in ("xyzw", "wxyz"):
        folder = base / f"demos_{order}"
        folder.mkdir()
        for f in sorted(example_recordings().glob("*.csv")):
            rows = np.loadtxt(f, delimiter=",", skiprows=1)
            cols = [0, 1, 2, 3, 4, 5, 6, 7] if order == "xyzw" else [0, 1, 2, 3, 7, 4, 5, 6]
            names = ["t", "x", "y", "z"] + [f"q{c}" for c in order]
            np.savetxt(folder / f.name, rows[:, cols], delimiter=",", header=",".join(names), comments="")
        out[order] = base / f"skill_{order}"
        assert main(["fit", str(folder), "--manifold", "SE3", "--out", str(out[order]), "--segments", "3",
                     "--no-evaluator", "--no-report", "--quiet"]) == 0
    return out


@pytest.mark.parametrize("order", ["xyzw", "wxyz"])
def test_rollout_from_names_the_quaternion_as_typed(wxyz_skill, tmp_path, order):
    q_typed = {"xyzw": "-0.517,-0.830,0.0,0.5", "wxyz": "0.5,-0.517,-0.830,0.0"}[order]
    names = ", ".join(f"q{c}" for c in order)
    msg = _fit_error(["rollout", str(wxyz_skill[order]), "--from", f"0.20,0.18,0.48,{q_typed}",
                      "--out", str(tmp_path / "r.csv")])
    assert msg == (f"cdsm rollout: --from: the quaternion {names} = {q_typed.replace(',', ', ')} ({order}, "
                   f"the skill's column order) has norm 1.09827, not 1 (off by 0.0983 > 0.01); give a unit "
                   f"quaternion"), msg
    assert not (tmp_path / "r.csv").exists()
    # within 1e-2 of unit (typed decimals): re-normalised, the rollout written
    q_ok = {"xyzw": "-0.517,-0.830,0.0,0.21", "wxyz": "0.21,-0.517,-0.830,0.0"}[order]
    assert main(["rollout", str(wxyz_skill[order]), "--from", f"0.20,0.18,0.48,{q_ok}", "--steps", "5",
                 "--out", str(tmp_path / "r.csv"), "--quiet"]) == 0
    assert (tmp_path / "r.csv").read_text().splitlines()[0] == "t,x,y,z," + names.replace(", ", ",")


def test_point_from_row_unit_vector():
    conv = ColumnConvention("S2", ("dx", "dy", "dz"), ("x", "y", "z"))
    with pytest.raises(ValueError, match=r"^start: the unit vector dx, dy, dz = 0.5, 0.5, 0.0 has norm "
                                         r"0.707107, not 1 \(off by 0.293 > 0.01\); give a unit vector$"):
        point_from_row(conv, np.array([0.5, 0.5, np.float64(0.0)]), who="start")
    np.testing.assert_allclose(point_from_row(conv, [0.0, 0.0, 1.005]), [0.0, 0.0, 1.0], rtol=0, atol=1e-15)


# -- --help is plain text ------------------------------------------------------------------------
RST = re.compile(r"``|:(func|class|meth|mod|attr|data|exc|obj):`|`[^`\n]+`_?|^\s*Layer \d+ \(", re.M)


def _help(argv, capsys) -> str:
    with pytest.raises(SystemExit) as info:
        main([*argv, "--help"])
    assert info.value.code == 0
    return capsys.readouterr().out


def _commands(argv, capsys, depth=0):
    """Every command under ``argv`` (read from the usage line's ``{a,b,...}``), with its help."""
    text = _help(argv, capsys)
    yield argv, text
    m = re.search(r"\{([a-z0-9,-]+)\}", text.split("\n\n")[0])
    if m and depth < 3:
        for name in m.group(1).split(","):
            yield from _commands([*argv, name], capsys, depth + 1)


def test_help_is_plain_text(capsys):
    """``cdsm --help`` and every subcommand's: no reStructuredText (````x````, ``:func:``, ```x```)
    and no "Layer 7" line (the module docstrings are the source of some of it)."""
    seen = {}
    for argv, text in _commands([], capsys):
        seen[" ".join(["cdsm", *argv])] = text
        bad = [ln for ln in text.splitlines() if RST.search(ln)]
        assert not bad, f"cdsm {' '.join(argv)} --help:\n" + "\n".join(bad)
    for cmd in ("cdsm", "cdsm fit", "cdsm rollout", "cdsm view", "cdsm codegen", "cdsm bench",
                "cdsm bench lasa-s2", "cdsm bench multi", "cdsm sim"):
        assert cmd in seen, sorted(seen)
    assert "the Franka dressing simulation (needs the sim extra)" in seen["cdsm"]
    assert "latency of the generated C evaluator" in seen["cdsm bench codegen"]     # a description


def test_plain_text():
    doc = "See :func:`~cdsm_casadi.frontends.recordings.read_recordings`, :class:`cd.Sphere` and ``cdsm fit``::\n\n" \
          "    cdsm fit X\n\nLayer 7 (front ends).\n"
    assert plain_text(doc) == "See read_recordings, cd.Sphere and cdsm fit:\n\n    cdsm fit X\n"
