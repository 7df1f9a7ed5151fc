"""select_curves and reproduction_error (issue 25: several curves never worse than one).

Oracles: a brute-force nearest-sample search written here (every rollout point against every
demo sample, by the manifold's own distance) for the paper's spatial trajectory distance, and the
synthetic two-mode demos of tests/test_multi.py, where one curve runs between the modes. The
DSs run in CasADi's VM (``compile=False``: no library built for these slot counts) and the
curves have 6 segments on 60-sample demos, NLP sizes other tests compile.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi import Sphere
from cdsm_casadi.extensions.multi import HORIZON, path_error, perturbed_starts, reproduction_error

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_multi import J, N_DEMOS, _two_groups  # noqa: E402  (the demos of the several-curves tests)

S2 = Sphere()
VM = {"compile": False}


def _brute_error(ds, demos, horizon):
    """The paper's spatial trajectory distance by exhaustive search: rollouts of ``horizon`` steps
    of 1/(I − 1) from each demo's start, each point's distance to every sample of every demo."""
    errs = []
    for d in demos:
        n = d.shape[0] - 1
        R = np.asarray(ds.rollout(d[0], 1.0 / n, min(horizon, n)))[1:]
        per_demo = []
        for e in demos:
            D = np.asarray(S2.dist(np.repeat(R, e.shape[0], axis=0), np.tile(e, (R.shape[0], 1)))).reshape(R.shape[0], -1)
            per_demo.append(D.min(axis=1).mean())
        errs.append(min(per_demo))
    return float(np.mean(errs))


@pytest.fixture(scope="module")
def selected():
    demos, labels = _two_groups()
    curves = cd.select_curves(S2, demos, J, groups="each", ds_options=VM, one_segments=J, progress=None)
    return demos, labels, curves


def test_reproduction_error_is_the_spatial_distance_of_an_exhaustive_search():
    """The coarse-to-fine nearest-sample search gives the exhaustive search's figure: these arcs do
    not come back near themselves, so the two pick the same samples and agree to rounding (1e-12:
    the mean of the same distances, summed in another order)."""
    demos, _ = _two_groups()
    ds = cd.CurveDS(cd.fit_curve(S2, demos[:N_DEMOS], J, end="mean"), compile=False)
    for horizon in (HORIZON, 20):
        got = reproduction_error(ds, demos[:N_DEMOS], horizon=horizon)
        assert got == pytest.approx(_brute_error(ds, demos[:N_DEMOS], horizon), rel=0, abs=1e-12)
        assert got > 0


def test_select_curves_takes_the_candidate_with_the_smallest_error(selected):
    """The candidates are a curve per demo, merges of two groups, group_demos' groups and one curve;
    the returned one has the smallest error, and its error is the exhaustive search's figure for
    the DS of the returned curves."""
    demos, labels, curves = selected
    sel = curves[0].info["selection"]
    groups = [c["groups"] for c in sel["candidates"]]
    assert groups[0] == [[k] for k in range(len(demos))]
    assert groups[-1] == [list(range(len(demos)))] and sel["candidates"][-1]["one_curve"]
    assert not any(c["one_curve"] for c in sel["candidates"][:-1])
    gd = cd.group_demos(S2, demos)
    for prev, g in zip(groups, groups[1:-1]):     # a merge of two groups of the one before, or group_demos'
        new = [x for x in g if x not in prev]
        gone = sorted(i for x in prev if x not in g for i in x)
        assert g == gd or (len(g) == len(prev) - 1 and len(new) == 1 and new[0] == gone), (prev, g)
    errs = [c["error"] for c in sel["candidates"]]
    assert sel["chosen"] == int(np.argmin(errs))
    assert [c.info["demos"] for c in curves] == groups[sel["chosen"]]
    ds = cd.MultiCurveDS(curves, progress=None, **VM)
    assert errs[sel["chosen"]] == pytest.approx(_brute_error(ds, demos, HORIZON), rel=0, abs=1e-12)


def test_one_curve_through_two_modes_is_not_chosen(selected):
    """Demos of two modes (fans into the pole from opposite sides): one curve runs between them,
    so its rollouts from the demos' starts stay far from every demo, and several curves win."""
    demos, labels, curves = selected
    sel = curves[0].info["selection"]
    assert len(curves) > 1
    assert sel["candidates"][-1]["error"] > 2 * min(c["error"] for c in sel["candidates"])


@pytest.mark.parametrize("kw", [{"horizon": 0}, {"horizon": 2.5}, {"one_segments": 0}, {"one_segments": True}, {"ds_options": [1]},
                                {"perturbed": -1}, {"perturbed": True}])
def test_select_curves_refuses_bad_settings(kw):
    demos, _ = _two_groups()
    with pytest.raises(ValueError, match="select_curves"):
        cd.select_curves(S2, demos, J, progress=None, **{"ds_options": VM, **kw})


def _brute_path(ds, demos, starts):
    R = np.asarray(ds.rollout(starts, 0.01, 200))[:, ::4].reshape(-1, 3)
    S = np.concatenate(demos)
    D = np.asarray(S2.dist(np.repeat(R, S.shape[0], axis=0), np.tile(S, (R.shape[0], 1)))).reshape(R.shape[0], -1)
    return float(D.min(axis=1).mean())


def test_perturbed_starts_and_path_error():
    """Starts within d(start, goal) of their demo's start, the same for the same seed, others for
    another; the path error is the exhaustive search's figure."""
    demos, _ = _two_groups()
    goal = np.array([0.0, 0.0, 1.0])
    P = perturbed_starts(S2, demos, goal, 2)
    assert P.shape == (2 * len(demos), 3)
    for k, d in enumerate(demos):
        for x in P[2 * k:2 * k + 2]:
            assert 0 < S2.dist(x, d[0]) < S2.dist(d[0], goal)
    assert np.array_equal(P, perturbed_starts(S2, demos, goal, 2))
    assert not np.allclose(P, perturbed_starts(S2, demos, goal, 2, seed=1))
    ds = cd.CurveDS(cd.fit_curve(S2, demos[:N_DEMOS], J, end="mean"), compile=False)
    assert path_error(ds, demos[:N_DEMOS], P[:4]) == pytest.approx(_brute_path(ds, demos[:N_DEMOS], P[:4]),
                                                                   rel=0, abs=1e-12)


def test_select_curves_with_perturbed_starts_admits_only_paths_no_worse_than_one_curve():
    demos, _ = _two_groups()
    curves = cd.select_curves(S2, demos, J, ds_options=VM, one_segments=J, perturbed=1, merge=False, progress=None)
    sel = curves[0].info["selection"]
    rows = sel["candidates"]
    one = rows[-1]
    assert all("path_error" in r for r in rows)
    ok = [i for i, r in enumerate(rows) if r["path_error"] <= one["path_error"]]
    assert sel["chosen"] in ok
    assert rows[sel["chosen"]]["error"] == min(rows[i]["error"] for i in ok)


def test_bench_s2_files_runs_on_the_files(tmp_path, monkeypatch):
    """``cdsm bench lasa-s2 --curves one,each --s2-files A.json B.json``: one row per file, named by
    its stem, the demos read back from the file (PUMA / LieFlows format, save_s2_txt)."""
    import argparse
    from cdsm_casadi.frontends.bench import lasa_s2, multi
    from cdsm_casadi.frontends.datasets import save_s2_txt
    demos, _ = _two_groups()
    paths = []
    for name, part in (("A", demos[:N_DEMOS]), ("B", demos[N_DEMOS:])):
        paths.append(str(tmp_path / f"{name}.json"))
        save_s2_txt(paths[-1], part)
    seen = {}
    monkeypatch.setattr(multi, "bench", lambda names, variants, starts, out, **kw: seen.update(
        names=names, variants=variants, load=kw["load"]))
    p = argparse.ArgumentParser()
    lasa_s2.add_arguments(p)
    assert lasa_s2.run(p.parse_args(["--curves", "one,each", "--s2-files", *paths])) == 0
    assert seen["names"] == ["A", "B"] and seen["variants"] == ["one", "each"]
    for name, part in (("A", demos[:N_DEMOS]), ("B", demos[N_DEMOS:])):
        got = seen["load"](name)
        assert len(got) == len(part) and all(np.allclose(g, d, rtol=0, atol=1e-15) for g, d in zip(got, part))
    with pytest.raises(SystemExit, match="--s2-files replaces"):
        lasa_s2.run(p.parse_args(["--curves", "each", "--s2-files", paths[0], "--shapes", "Angle"]))


def test_one_group_is_the_one_curve_ds():
    """A single group asked for is the one-curve candidate: fit_curve's own fit (one_segments, the
    demos' mean goal), the same curve as a direct fit_curve call."""
    demos, _ = _two_groups()
    part = demos[:N_DEMOS]
    curves = cd.select_curves(S2, part, 12, groups=[list(range(N_DEMOS))], ds_options=VM, one_segments=J,
                              progress=None)
    ref = cd.fit_curve(S2, part, J, end="mean")
    assert len(curves) == 1 and curves[0].n_segments == J
    s = np.linspace(0.0, 1.0, 50)
    assert np.max(S2.dist(curves[0](s), ref(s))) <= 1e-12      # the same NLP and data: the same solution
    assert curves[0].info["selection"]["candidates"] == [curves[0].info["selection"]["candidates"][0]]
