"""The passive controller's figure over time (``sim/plots.py``, issue 23 item 4): tank level,
power flows, energy budget and force, pushes and faults shaded; written by ``save_all`` and by
``cdsm sim dressing --controller passive``, whose meshcat page then shows the tank's gauge."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")
pytest.importorskip("matplotlib")

from cdsm_casadi.extensions.tracking import TrackerSettings  # noqa: E402
from cdsm_casadi.frontends import cli  # noqa: E402
from cdsm_casadi.sim import plots  # noqa: E402
from cdsm_casadi.sim.dressing import DressingConfig, TrackerFault, cases, nominal_evaluator, run_case  # noqa: E402

T = 6.0
FAULT = TrackerFault("dropout", 1.0, 1.3)


@pytest.fixture(scope="module")
def passive_run(panda):
    """Case (iii) for 3 s: its first push (2.4–2.8 s) and a 0.3 s dropout, the passive law."""
    cfg = DressingConfig(T=T, sim_time=3.0, controller="passive", guard=TrackerSettings(), faults=(FAULT,))
    ev = nominal_evaluator(cfg)
    return run_case(cases(T)["iii"], cfg, evaluator=ev, panda=panda), ev, panda


def _captured(monkeypatch):
    """The figures plots.* close, kept for inspection."""
    import matplotlib.pyplot as plt

    figs, close = [], plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: (figs.append(fig), close(fig)))
    return figs


def test_plot_passive_draws_the_records(passive_run, tmp_path, monkeypatch):
    res, _, _ = passive_run
    res.passive["port_refit"] = np.zeros(res.t.size)                # a record the loop may add
    try:
        figs = _captured(monkeypatch)
        path = plots.plot_passive(res, tmp_path / "p.png")
    finally:
        del res.passive["port_refit"]
    assert path.stat().st_size > 20_000
    tank, power, energy, force = figs[0].axes[:4]
    ps = res.config.passive

    def line(ax, label):
        return next(ln for ln in ax.get_lines() if ln.get_label() == label)

    np.testing.assert_array_equal(line(tank, "tank level s").get_ydata(), res.passive["tank"])
    assert line(tank, f"s_max = {ps.tank_max:g} J").get_ydata()[0] == ps.tank_max
    np.testing.assert_array_equal(line(power, "dissipated ẋᵀDẋ (fills the tank)").get_ydata(),
                                  res.passive["dissipated"])
    np.testing.assert_array_equal(line(power, "drawn from the tank").get_ydata(), res.passive["drawn"])
    assert line(power, "port_refit") is not None
    np.testing.assert_array_equal(line(power, "other ports (null space, limits, saturation)").get_ydata(),
                                  res.passive["port"] / res.config.dt)
    np.testing.assert_array_equal(line(energy, "E = K + κλ1 V + s").get_ydata(), res.passive["energy"])
    np.testing.assert_array_equal(line(energy, "K = ½q̇ᵀMq̇").get_ydata(), res.passive["kinetic"])
    np.testing.assert_array_equal(line(figs[0].axes[4], "κ (spring scale)").get_ydata(), res.passive["kappa"])
    assert line(energy, f"E_max = {ps.energy_max:g} J").get_ydata()[0] == ps.energy_max
    rho_ax = figs[0].axes[5]                                        # the energy panel's right axis
    np.testing.assert_array_equal(line(rho_ax, "budget ρ").get_ydata(), res.passive["budget_rho"])
    np.testing.assert_array_equal(line(rho_ax, "guard ρ").get_ydata(), res.rho)
    f = np.hypot.reduce(res.passive["wrench"][:, 3:], axis=1)       # |F| of the body wrench (m, f)
    (fl,) = force.get_lines()
    np.testing.assert_allclose(fl.get_ydata(), f, rtol=1e-15, atol=0)
    # shaded: the push (gray) and the dropout (orange) in every panel
    for ax in (tank, power, energy, force):
        spans = [p.get_x() for p in ax.patches]
        assert sorted(np.round(spans, 6)) == [FAULT.t0, 2.4], spans


def test_plot_passive_needs_the_passive_records(passive_run, tmp_path):
    _, ev, panda = passive_run
    paper = run_case(cases(T)["iii"], DressingConfig(T=T, sim_time=0.05), evaluator=ev, panda=panda)
    with pytest.raises(ValueError, match="passive"):
        plots.plot_passive(paper, tmp_path / "p.png")
    assert not (tmp_path / "p.png").exists()


def test_cli_passive_writes_the_figure_and_the_gauge(tmp_path, capsys):
    """``cdsm sim dressing --controller passive``: ``case_iii_passive.png`` next to the other
    figures, and the page's scene holds the tank's gauge with its level animated."""
    rc = cli.main(["sim", "dressing", "--case", "iii", "--T", str(T), "--sim-time", "1.0",
                   "--controller", "passive", "--latency", "0.1", "--out", str(tmp_path)])
    assert rc == 0 and "passive: tank min" in capsys.readouterr().out
    files = json.loads((tmp_path / "case_iii.json").read_text())["files"]
    assert str(tmp_path / "case_iii_passive.png") in files and (tmp_path / "case_iii_passive.png").exists()
    html = (tmp_path / "case_iii.html").read_text(encoding="utf-8")
    from cdsm_casadi.sim import viz

    cmds = viz.scene_commands(html)
    assert "/meshcat/scene/tank/level/ok" in {c["path"] for c in cmds if c["type"] == "set_object"}
    clips = {a["path"] for a in cmds[-1]["animations"]}
    assert "/meshcat/scene/tank/level" in clips and "MeshCat.Viewer" in html
