"""``cdsm bench sim --faults`` (issue 23, item 4): one short row through the CLI, the table
printed and the JSON's fields named for what they hold; the jump faults hit exactly their frames
with their sizes; the 100 ms latency row ends dressed or holding still."""
from __future__ import annotations

import json

import pytest

pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")

import numpy as np  # noqa: E402

from cdsm_casadi.frontends import cli  # noqa: E402
from cdsm_casadi.sim.dressing import cases, nominal_evaluator, run_case  # noqa: E402
from cdsm_casadi.sim.fault_bench import FAULTS, JUMPS, bench_config, fault_config, fault_row  # noqa: E402

FIELDS = {"case", "fault", "controller", "success", "end_error_m", "holding_still_at_end", "peak_tcp_speed_m_s",
          "peak_command_force_N", "max_twist_step", "time_to_resume_s", "rho_min", "tank_min_J",
          "energy_max_seen_J", "real_time_factor", "kappa_min", "above_budget", "dressed_or_holding_still"}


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
    assert out["not_run"] == {}                     # every fault of the issue is run


def test_every_fault_builds_a_config():
    base = bench_config()
    for f in FAULTS:
        cfg = fault_config(f, base)
        assert cfg.guard is not None
    assert len(fault_config("outliers_5pct", base).faults) > 10
    assert {"jump_10cm_1frame", "jump_15cm_3frames", "jump_20cm_5frames", "latency_100ms"} <= set(FAULTS)
    assert fault_config("latency_100ms", base).camera.latency == 0.1 and base.camera.latency == 0.0
    with pytest.raises(ValueError):
        fault_config("nope", base)


def test_only_rejects_unknown_rows():
    with pytest.raises(SystemExit):
        cli.main(["bench", "sim", "--faults", "--only", "i:none"])


@pytest.fixture(scope="module")
def evaluator():
    return nominal_evaluator(bench_config())


@pytest.mark.parametrize("name", list(JUMPS))
def test_jump_faults_hit_their_frames(panda, evaluator, name):
    """The issue's "keypoint jumps of 10–20 cm for 1–5 frames": in the recorded camera frames
    (estimate − truth), exactly ``frames`` consecutive frames are off by the jump's size (to the
    camera's 2 mm noise), all three keypoints, the first captured at or after t0 = 1.5 s."""
    size, frames = JUMPS[name]
    base = bench_config(controller="paper", sim_time=1.8)
    res = run_case(cases(base.T)["v"], fault_config(name, base), evaluator=evaluator, panda=panda)
    off = np.linalg.norm(res.keypoints_est - res.keypoints_true, axis=2)       # (frames, 3)
    hit = np.nonzero(off.max(axis=1) > size / 2)[0]
    assert len(hit) == frames and np.all(np.diff(hit) == 1), (name, res.cam_t[hit])
    assert res.cam_t[hit[0]] >= 1.5 and res.cam_t[hit[0] - 1] < 1.5
    assert np.abs(off[hit] - size).max() < 0.01           # 3-D noise of 2 mm a coordinate: ≲ 7 mm
    assert off[off.max(axis=1) <= size / 2].max() < 0.015  # the other frames: noise only


def test_latency_row_ends_dressed_or_holding_still(panda, evaluator):
    """Case (v), the swaying arm, every frame 100 ms late (the bench's row): the guard never
    times out (a frame is at most 133 ms old, under its 0.25 s timeout: ρ stays 1) and the run
    ends dressed or holding still."""
    row = fault_row("v", "latency_100ms", bench_config(), evaluator, panda)
    assert row["success"] or row["holding_still_at_end"], row
    assert row["rho_min"] == 1.0 and row["time_to_resume_s"] is None


def test_long_dropout_on_the_swaying_arm_leaves_no_tank_debt(panda, evaluator):
    """Case (v), 2 s without keypoints while the arm sways on: at the resume the re-fits move the
    curve by more than the tank holds (this row's tank went to −0.10 J before the spring's κ paid
    such debts). Now the tank never goes below 0 (to rounding), E never above the budget, and the
    run ends dressed or holding still."""
    row = fault_row("v", "dropout_2s", bench_config(), evaluator, panda)
    assert row["tank_min_J"] >= -1e-12, row
    assert not row["above_budget"] and row["dressed_or_holding_still"], row
