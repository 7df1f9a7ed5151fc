"""What ``pip install .`` installs: one top-level import name, ``cdsm_casadi``.

The wheel is built by ``pip wheel`` from a copy of the sources (no build products in the
checkout) and its file list inspected: ``problems/`` and ``sim/`` arrive
as ``cdsm_casadi/problems`` and ``cdsm_casadi/sim`` (package-dir mapping in pyproject.toml),
nothing else lands at the top of site-packages.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> tuple[list[str], list[str] | None]:
    """(the wheel's file names, its top_level.txt's names or None)"""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.so", "*.egg-info")
    for name in ("cdsm_casadi", "problems", "sim"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    out = tmp_path_factory.mktemp("dist")
    # what `pip install .` builds (build isolation: the build requirements of pyproject.toml)
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(src)],
                          capture_output=True, text=True)
    wheels = sorted(out.glob("cdsm_casadi-*.whl"))
    if proc.returncode != 0 or len(wheels) != 1:
        raise RuntimeError(f"wheel build failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    wheel = wheels[0]
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        tops = [n for n in names if n.endswith(".dist-info/top_level.txt")]
        top_level = zf.read(tops[0]).decode().split() if tops else None
    return names, top_level


def test_one_top_level_name(wheel):
    wheel_names, top_level = wheel
    tops = {n.split("/", 1)[0] for n in wheel_names}
    dist_info = {t for t in tops if t.endswith(".dist-info")}
    assert len(dist_info) == 1, tops
    assert tops - dist_info == {"cdsm_casadi"}, f"top-level entries besides cdsm_casadi: {sorted(tops - dist_info)}"
    if top_level is not None:       # setuptools writes it; other backends need not
        assert top_level == ["cdsm_casadi"], top_level
    assert not any(n.startswith(("problems/", "sim/")) for n in wheel_names)


def test_problems_and_sim_are_namespaced(wheel):
    names = set(wheel[0])
    for path in ("cdsm_casadi/problems/__init__.py", "cdsm_casadi/problems/curve_fit.py",
                 "cdsm_casadi/problems/phase_fit.py", "cdsm_casadi/sim/__init__.py",
                 "cdsm_casadi/sim/dressing.py", "cdsm_casadi/sim/mobile.py",
                 "cdsm_casadi/py.typed", "cdsm_casadi/data/se3_reach/demo_1.csv"):
        assert path in names, f"{path} missing from the wheel"
    local = {f"cdsm_casadi/{p.relative_to(ROOT).as_posix()}" for d in ("problems", "sim")
             for p in (ROOT / d).glob("*.py")}
    assert local <= names, f"not in the wheel: {sorted(local - names)}"
    pkg = {p.relative_to(ROOT).as_posix() for p in (ROOT / "cdsm_casadi").rglob("*.py")
           if "__pycache__" not in p.parts}
    assert pkg <= names, f"not in the wheel: {sorted(pkg - names)}"
