"""Smoke test of ``cdsm bench sim --faults`` (issue 23, item 4): one short row through the CLI,
the table printed and the JSON's fields named for what they hold."""
from __future__ import annotations

import json

import pytest

pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")

from cdsm_casadi.frontends import cli  # noqa: E402
from cdsm_casadi.sim.fault_bench import FAULTS, bench_config, fault_config  # noqa: E402

FIELDS = {"case", "fault", "controller", "success", "end_error_m", "holding_still_at_end", "peak_tcp_speed_m_s",
          "peak_command_force_N", "max_twist_step", "time_to_resume_s", "rho_min", "tank_min_J",
          "energy_max_seen_J", "real_time_factor"}


def test_one_row(tmp_path, capsys):
    rc = cli.main(["bench", "sim", "--faults", "--only", "v:dropout_0.5s", "--sim-time", "3.5",
                   "--out", str(tmp_path)])
    assert rc == 0
    assert "dropout_0.5s" in capsys.readouterr().out
    out = json.loads((tmp_path / "bench_sim_faults.json").read_text())
    (row,) = out["rows"]
    assert FIELDS <= set(row) and row["controller"] == "passive"
    assert row["rho_min"] == 0.0 and 0.5 < row["time_to_resume_s"] < 1.5   # held, then resumed
    assert row["tank_min_J"] is not None and row["peak_tcp_speed_m_s"] < 0.5
    assert "latency_100ms" in out["not_run"]


def test_every_fault_builds_a_config():
    base = bench_config()
    for f in FAULTS:
        cfg = fault_config(f, base)
        assert cfg.guard is not None
    assert len(fault_config("outliers_5pct", base).faults) > 10
    with pytest.raises(ValueError):
        fault_config("nope", base)


def test_only_rejects_unknown_rows():
    with pytest.raises(SystemExit):
        cli.main(["bench", "sim", "--faults", "--only", "i:none"])
