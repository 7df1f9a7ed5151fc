"""What a user reads: error messages and ``--help`` (issue 22, "a deployed skill can be silently wrong").

* Values in messages are plain numbers: no ``np.float64(0.18)`` (numpy 2's repr), however the
  value arrived. A scan of the source finds no ``!r`` in an f-string (messages go through
  :func:`cdsm_casadi.core.messages.show`), and errors triggered with numpy scalars say ``-0.18``.
"""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.core.messages import plain, show

ROOT = Path(__file__).resolve().parents[1]
#: the f-strings that write code or data, not messages: ``repr`` is what they need there
#: (file, the formatted expression)
REPR_WRITERS = {
    ("cdsm_casadi/__init__.py", "real"),                 # Python source for runpy
    ("cdsm_casadi/execution/codegen.py", "point_tol"),   # a C #define (a Python float: round trip)
    ("cdsm_casadi/frontends/skill.py", "v"),             # NAME_params.txt, one float per line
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
]


@pytest.mark.parametrize("what,call,number", NUMPY_ERRORS, ids=[w for w, _, _ in NUMPY_ERRORS])
def test_errors_show_numpy_scalars_as_plain_numbers(s2_curve, what, call, number):
    with pytest.raises(ValueError) as info:
        call(s2_curve)
    msg = str(info.value)
    assert "np." not in msg and number in msg, msg
