"""Files the user keeps (issue 13, "Files"): atomic saves and loads that say what is wrong.

Every loader of the package (curves, phase curves, damping curves, S² demo files, evaluator
manifests) is given a good file cut at many byte offsets, corrupted (bad JSON, a key deleted, a
value of the wrong type or size, NaN), a missing path and a folder: each raises
``CurveFileError`` (a ``ValueError``) naming the file and the key or line. Saves that fail
part-way leave the previous file as it was and no temporary file behind.
"""
from __future__ import annotations

import json
import os
import re
import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pytest
from conftest import random_bezier_curve

import cdsm_casadi as cd
from cdsm_casadi.core import _io
from cdsm_casadi.execution import codegen
from cdsm_casadi import datasets as D
from cdsm_casadi.extensions.damping import LogEuclideanSPDCurve

CurveFileError, MissingFileError = cd.CurveFileError, cd.MissingFileError


# -- one entry per kind of file ----------------------------------------------------------------
@dataclass
class Kind:
    name: str
    save: Callable          # (folder) -> (path of the file, the saved object)
    load: Callable          # (path of the file) -> object
    same: Callable          # (a, b) -> bool, bit for bit
    corruptions: list       # (label, mutate(d) -> None, text the message must hold)
    load_arg: Callable = None   # path of the file -> what the loader takes (default: the path)


def _curve():
    return random_bezier_curve(cd.SO3(), 3, np.random.default_rng(13))


def _save_curve(folder):
    c = _curve()
    return c.save(folder / "curve.json"), c


def _same_curve(a, b):
    return a.manifold == b.manifold and np.array_equal(a.to_vector(), b.to_vector())


def _save_phase(folder):
    p = cd.PhaseCurve([0.1, 0.2, 0.15], [0.3, 0.45, 0.25], 2.5)
    return p.save(folder / "phase.json"), p


def _save_damping(folder):
    rng = np.random.default_rng(2)
    log_curve = cd.BezierCurve(cd.Euclidean(3), 0.2 * rng.normal(size=(2, 3)), 0.1 * rng.normal(size=(2, 3)),
                               0.1 * rng.normal(size=(2, 3)))
    d = LogEuclideanSPDCurve(2, log_curve)
    return d.save(folder / "damping.json"), d


def _same_damping(a, b):
    return a.n == b.n and _same_curve(a.log_curve, b.log_curve)


def _save_s2(folder):
    xyz = cd.Sphere().random_point(np.random.default_rng(1), size=(2, 5))
    path = folder / "demos.txt"
    D.save_s2_txt(path, list(xyz))
    return path, D.load_s2_txt(path)


def _same_s2(a, b):
    return all(np.array_equal(x, y) for x, y in zip(a.x + a.dx, b.x + b.dx)) and len(a.x) == len(b.x)


def _save_manifest(folder):
    curve = cd.BezierCurve.from_vector(cd.Euclidean(2), 2, np.arange(12.0) / 10)
    codegen.generate(cd.CurveDS(curve, compile=False), folder, name="m", compile=False)
    return folder / "m.json", json.loads((folder / "m.json").read_text())


def _load_manifest(folder):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # no library: the CasADi fallback
        return cd.load_evaluator(folder).manifest


def _set(key, value):
    def f(d):
        d[key] = value
    return f


def _delete(key):
    return lambda d: d.pop(key)


def _at(key, i, value):
    def f(d):
        d[key][i] = value
    return f


def _shorten(key, n=1):
    def f(d):
        d[key] = d[key][:-n]
    return f


NAN = float("nan")
KINDS = [
    Kind("curve", _save_curve, cd.BezierCurve.load, _same_curve, [
        ("format deleted", _delete("format"), "key 'format' missing"),
        ("manifold deleted", _delete("manifold"), "key 'manifold' missing"),
        ("params deleted", _delete("params"), "key 'params' missing"),
        ("n_segments deleted", _delete("n_segments"), "key 'n_segments' missing"),
        ("foreign format", _set("format", "cdsm-phase-curve"), "'format' is 'cdsm-phase-curve', expected 'cdsm-bezier-curve'"),
        ("params short", _shorten("params", 2), "'params' has 28 numbers, expected 30 for SO3 with 3 segments"),
        ("params NaN", _at("params", 5, NAN), "'params'[5] is nan, expected a finite number"),
        ("params string", _at("params", 0, "1.0"), "'params'[0] is a string"),
        ("params not a list", _set("params", 3.0), "'params' is float (3.0), expected a list of numbers"),
        ("n_segments string", _set("n_segments", "3"), "'n_segments' is a string ('3'), expected an integer"),
        ("n_segments zero", _set("n_segments", 0), "'n_segments' is 0, expected an integer ≥ 1"),
        ("unknown manifold", _set("manifold", {"type": "SO4"}), "'manifold.type' is 'SO4', an unknown manifold"),
        ("manifold not an object", _set("manifold", "SO3"), "'manifold' is a string ('SO3'), expected an object"),
        ("manifold bad field", _set("manifold", {"type": "SE3", "length_scale": "x"}),
         "'manifold.length_scale' is 'x', expected a number"),
        ("manifold extra field", _set("manifold", {"type": "SO3", "n": 3}), "'manifold' has key(s) ['n']"),
        ("point off the manifold", _at("params", 0, 2.0), "'params' are not a curve on SO3"),
        ("version", _set("version", 7), "'version' is 7, expected 1"),
    ]),
    Kind("phase", _save_phase, cd.PhaseCurve.load, lambda a, b: (np.array_equal(a.w2, b.w2) and a.T == b.T
                                                                 and np.array_equal(a.w3, b.w3)), [
        ("format deleted", _delete("format"), "key 'format' missing"),
        ("T deleted", _delete("T"), "key 'T' missing"),
        ("w3 short", _shorten("w3"), "'w3' has 2 numbers, expected 3"),
        ("w2 NaN", _at("w2", 1, NAN), "'w2'[1] is nan, expected a finite number"),
        ("T negative", _set("T", -1.0), "'T' is -1.0, expected a positive number"),
        ("T string", _set("T", "2.5"), "'T' is a string ('2.5'), expected a number"),
        ("w2 empty", lambda d: d.update(w2=[], w3=[]), "'w2' is empty"),
    ]),
    Kind("damping", _save_damping, LogEuclideanSPDCurve.load, _same_damping, [
        ("kind deleted", _delete("kind"), "key 'kind' missing"),
        ("foreign kind", _set("kind", "spd-bezier"), "'kind' is 'spd-bezier', expected 'log-euclidean'"),
        ("n string", _set("n", "2"), "'n' is a string ('2'), expected an integer"),
        ("n wrong", _set("n", 3), "'log_curve' is not a damping curve for n = 3"),
        ("log_curve deleted", _delete("log_curve"), "key 'log_curve' missing"),
        ("nested params deleted", lambda d: d["log_curve"].pop("params"), "key 'log_curve.params' missing"),
        ("nested params short", lambda d: d["log_curve"].update(params=d["log_curve"]["params"][:-1]),
         "'log_curve.params' has 17 numbers, expected 18 for Euclidean(3) with 2 segments"),
        ("nested NaN", lambda d: d["log_curve"]["params"].__setitem__(3, NAN), "'log_curve.params'[3] is nan"),
    ]),
    Kind("s2 demos", _save_s2, D.load_s2_txt, _same_s2, [
        ("xyz deleted", _delete("xyz"), "missing key(s) 'xyz'"),
        ("xyz NaN", lambda d: d["xyz"][1][2].__setitem__(0, NAN), "'xyz' demo 1, sample 2: non-finite"),
        ("d_xyz short", lambda d: d["d_xyz"].pop(), "'d_xyz' must hold one array per demo"),
        ("xyz wrong width", lambda d: d["xyz"].__setitem__(0, [[0.0, 1.0]]), "'xyz' demo 0: expected"),
        ("other keys only", lambda d: (d.clear(), d.update(list=[1])) and None, "missing key(s)"),
    ]),
    Kind("manifest", _save_manifest, _load_manifest, lambda a, b: a == b, [
        ("params deleted", _delete("params"), "key 'params' missing"),
        ("name deleted", _delete("name"), "key 'name' missing"),
        ("library deleted", _delete("library"), "key 'library' missing"),
        ("params short", _shorten("params"), "expected"),
        ("params NaN", _at("params", 0, NAN), "'params'[0] is nan, expected a finite number"),
        ("param_size string", _set("param_size", "9"), "'param_size' is a string ('9'), expected an integer"),
        ("point_shape wrong", _set("point_shape", [0]), "'point_shape' is [0], expected a list of positive integers"),
        ("curve not an object", _set("curve", [1.0]), "'curve' is a list ([1.0]), expected an object"),
    ], load_arg=lambda path: path.parent),
]
IDS = [k.name for k in KINDS]


def _load(kind, path):
    return kind.load(kind.load_arg(path) if kind.load_arg else path)


def _raises(kind, path, *needles, exc=CurveFileError):
    with pytest.raises(exc) as info:
        _load(kind, path)
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    for n in (str(path),) + needles:
        assert n in msg, f"{kind.name}: {n!r} not in {msg!r}"
    return msg


def _offsets(n):
    """Every offset of a small file; 120 spread over a large one plus its last 20 bytes."""
    if n <= 1500:
        return range(n)
    return sorted(set(np.linspace(0, n - 1, 120).astype(int)) | set(range(n - 20, n)))


# -- round trips ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS, ids=IDS)
def test_round_trip_is_exact(kind, tmp_path):
    path, obj = kind.save(tmp_path)
    assert kind.same(_load(kind, path), obj)
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


# -- truncation --------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS, ids=IDS)
def test_truncated_files(kind, tmp_path):
    path, _ = kind.save(tmp_path)
    good = path.read_bytes()
    for cut in _offsets(len(good)):
        path.write_bytes(good[:cut])
        if cut == 0:
            _raises(kind, path, "empty file")
            continue
        msg = _raises(kind, path, "truncated JSON", f"the file ends after {cut} bytes")
        assert re.search(r" line \d+ col \d+: ", msg), msg


def test_truncation_message_names_line_and_column(tmp_path):
    path = tmp_path / "curve.json"
    path.write_text('{\n  "format": "cdsm-bezier-curve",\n  "manifold": ')
    with pytest.raises(CurveFileError, match=re.escape(f"{path} line 3 col 15: truncated JSON")):
        cd.BezierCurve.load(path)


# -- corruption ---------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS, ids=IDS)
def test_corrupted_keys(kind, tmp_path):
    path, _ = kind.save(tmp_path)
    good = json.loads(path.read_text())
    for label, mutate, needle in kind.corruptions:
        d = json.loads(json.dumps(good))
        mutate(d)
        path.write_text(json.dumps(d))
        try:
            _raises(kind, path, needle)
        except AssertionError as exc:
            raise AssertionError(f"{kind.name}, {label}: {exc}") from None


@pytest.mark.parametrize("kind", KINDS, ids=IDS)
def test_bad_json_and_bad_bytes(kind, tmp_path):
    path, _ = kind.save(tmp_path)
    good = path.read_text()
    # a closing brace replaced by a bracket in the middle: bad, not truncated
    i = good.index("}") if "}" in good[:-1] else good.index(",")
    path.write_text(good[:i] + "]" + good[i + 1:])
    msg = _raises(kind, path, "bad JSON", "line 1 col")
    assert "truncated" not in msg
    path.write_text("{'single': 'quotes'}")
    _raises(kind, path, "line 1 col 2: bad JSON")
    path.write_bytes(b'{"format": "\xff\xfe"}')
    _raises(kind, path, "is not UTF-8")
    path.write_text("[1, 2, 3]")
    if kind.load_arg is None:
        _raises(kind, path, "expected")
    else:   # valid JSON but no manifest: the folder holds none
        with pytest.raises(FileNotFoundError, match=re.escape(f"({path.name}: no 'format': 'cdsm-evaluator')")):
            _load(kind, path)


@pytest.mark.parametrize("kind", KINDS, ids=IDS)
def test_missing_file_and_folder(kind, tmp_path):
    path, _ = kind.save(tmp_path)
    if kind.load_arg is None:
        gone = tmp_path / "gone.json"
        _raises(kind, gone, "no such file", exc=MissingFileError)
        with pytest.raises(FileNotFoundError):   # MissingFileError is one as well
            kind.load(gone)
        with pytest.raises(CurveFileError, match=re.escape(f"{tmp_path}: is a directory")):
            kind.load(tmp_path)
    else:   # the manifest is found in a folder: a missing folder, a file given for the folder
        with pytest.raises(FileNotFoundError, match=re.escape(f"{tmp_path / 'gone'} is not a folder")):
            kind.load(tmp_path / "gone")
        with pytest.raises(FileNotFoundError, match=re.escape(f"{path} is not a folder")):
            kind.load(path)
        path.unlink()
        with pytest.raises(FileNotFoundError, match="no cdsm-evaluator manifest"):
            kind.load(tmp_path)


def test_manifest_beside_other_json_is_found(tmp_path):
    """A broken unrelated *.json next to a good manifest does not hide it."""
    path, good = _save_manifest(tmp_path)
    (tmp_path / "a_notes.json").write_text("{ broken")
    assert _load_manifest(tmp_path) == good


def test_evaluator_set_curve_from_a_bad_file(tmp_path):
    _save_manifest(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ev = cd.load_evaluator(tmp_path)
    curve = cd.BezierCurve.from_vector(cd.Euclidean(2), 2, np.arange(12.0) / 20)
    path = curve.save(tmp_path / "other.curve")
    ev.set_curve(path)
    path.write_text(path.read_text()[:40])
    with pytest.raises(CurveFileError, match=re.escape(f"{path} line 1 col")):
        ev.set_curve(path)


# -- atomic saves ---------------------------------------------------------------------------------
SAVERS = {
    "curve": lambda path, k: random_bezier_curve(cd.SO3(), 3, np.random.default_rng(k)).save(path),
    "phase": lambda path, k: cd.PhaseCurve([0.1 * (k + 1)], [1.0], 1.0 + k).save(path),
    "damping": lambda path, k: LogEuclideanSPDCurve(1, cd.BezierCurve(
        cd.Euclidean(1), [[0.1 * k]], [[0.0]], [[0.1]])).save(path),
    "s2 demos": lambda path, k: D.save_s2_txt(path, list(cd.Sphere().random_point(
        np.random.default_rng(k), size=(1, 3)))),
}


@pytest.mark.parametrize("what", list(SAVERS))
@pytest.mark.parametrize("fail", ["replace", "write", "fsync", "dumps"])
def test_failed_save_keeps_the_old_file(what, fail, tmp_path, monkeypatch):
    path = tmp_path / "kept.json"
    SAVERS[what](path, 0)
    before = path.read_bytes()

    class Boom(RuntimeError):
        pass

    def boom(*a, **k):
        raise Boom(fail)

    if fail == "replace":
        monkeypatch.setattr(os, "replace", boom)
    elif fail == "fsync":
        monkeypatch.setattr(os, "fsync", boom)
    elif fail == "dumps":
        monkeypatch.setattr(_io.json, "dumps", boom)
    else:   # the write itself dies half-way: half the bytes reach the temporary file
        real = os.fdopen

        def fdopen(fd, *a, **k):
            fh = real(fd, *a, **k)
            write = fh.write

            class Half:
                def __getattr__(self, name):
                    return getattr(fh, name)

                def __enter__(self):
                    return self

                def __exit__(self, *exc):
                    return fh.__exit__(*exc)

                def write(self, data):
                    write(data[:len(data) // 2])
                    raise Boom("disk full")
            return Half()
        monkeypatch.setattr(_io.os, "fdopen", fdopen)
    with pytest.raises(Boom):
        SAVERS[what](path, 1)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.json"]   # no temporary file left
    SAVERS[what](path, 1)                                                # and a later save works
    assert path.read_bytes() != before


def test_atomic_write_keeps_mode_and_links(tmp_path):
    target = tmp_path / "real.json"
    _io.atomic_write_text(target, "{}")
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask     # not mkstemp's 0o600
    target.chmod(0o640)
    _io.atomic_write_text(target, "[]")
    assert target.stat().st_mode & 0o777 == 0o640             # the replaced file's mode
    link = tmp_path / "link.json"
    link.symlink_to(target)
    _io.atomic_write_text(link, "[1]")
    assert link.is_symlink() and target.read_text() == "[1]"
    with pytest.raises(IsADirectoryError):
        _io.atomic_write_text(tmp_path, "{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.json", "real.json"]


def test_from_dict_errors_are_value_errors():
    d = _curve().to_dict()
    del d["params"]
    with pytest.raises(ValueError, match="BezierCurve.from_dict: key 'params' missing"):
        cd.BezierCurve.from_dict(d)
    d = _curve().to_dict()
    d["params"] = np.asarray(d["params"])          # in-memory dicts may hold arrays
    assert _same_curve(cd.BezierCurve.from_dict(d), _curve())
