"""The tracker guard (issue 23, item 3): synthetic 30 Hz keypoint streams, a 1 kHz tick loop
(each test's draws seeded by conftest.py; `CDSM_TEST_SEED=N` runs them under other seeds: 0–19 pass).

Each fault of the issue (jumps of 10–20 cm for 1–5 frames, dropouts of 0.5 s and 2 s, 5 % outlier
frames, 100 ms latency, 3× noise) and a real move of the arm; the rules' numbers are those of
:mod:`cdsm_casadi.extensions.tracking`. The bounds are the rules' own (the rate limit × the
frame interval, the C¹ profile's ρ̈ and ρ̇ bounds, the blend's (3/2) dt/window), each with its
rounding margin ``EPS`` (float64 sums of a few terms of order 1).
"""
from __future__ import annotations

import numpy as np
import pytest

from cdsm_casadi.extensions.tracking import STATUSES, TrackerGuard, TrackerSettings, TwistBlend

#: shoulder, elbow, wrist [m] (sim/dressing.py's nominal arm)
ARM = np.array([[0.45, 0.36, 0.25], [0.50, 0.06, 0.22], [0.48, -0.19, 0.27]])
RATE = 30.0
DT = 1e-3                # control tick
NOISE = 0.002            # the sim camera's noise std [m]
EPS = 1e-12              # rounding of the bounds' sums
S = TrackerSettings()


def frames(t_end, rng, noise=NOISE, arm=lambda t: ARM):
    """[(stamp, keypoints)] at 30 Hz from t = 0 (exclusive) to t_end."""
    n = int(t_end * RATE)
    return [((i + 1) / RATE, arm((i + 1) / RATE) + rng.normal(scale=noise, size=(3, 3))) for i in range(n)]


def run(frames_in, t_end, latency=None, guard=None, initial=ARM):
    """Tick at 1 kHz; deliver each frame (stamp, keypoints) when stamp + latency has passed.
    Returns the guard and the records (t, ρ, status per tick; guarded keypoints per frame)."""
    guard = guard or TrackerGuard(S, initial=initial, t0=0.0)
    arrive = [st + (0.0 if latency is None else latency[i]) for i, (st, _) in enumerate(frames_in)]
    order = sorted(range(len(frames_in)), key=lambda i: arrive[i])
    j = 0
    n = int(round(t_end / DT))
    rec = {"t": np.arange(n) * DT, "rho": np.empty(n), "status": [], "out": [], "out_t": [], "res": []}
    for k in range(n):
        t = k * DT
        while j < len(order) and arrive[order[j]] <= t + 1e-12:
            i = order[j]
            st, kp = frames_in[i]
            r = guard.update(st, kp, now=t)
            rec["res"].append((i, r))
            if not r.dropped and r.keypoints is not None:
                rec["out"].append(r.keypoints)
                rec["out_t"].append(st)
            j += 1
        rec["rho"][k] = guard.speed_scale(t)
        rec["status"].append(guard.status())
    rec["out"] = np.array(rec["out"])
    rec["out_t"] = np.array(rec["out_t"])
    return guard, rec


def assert_rate_limited(rec, settings=S):
    """Every step of the guarded keypoints ≤ max_speed × the time between the frames."""
    out, t = rec["out"], rec["out_t"]
    steps = np.linalg.norm(np.diff(out, axis=0), axis=2)          # (frames − 1, K)
    bound = settings.max_speed * np.diff(t)[:, None]
    assert np.all(steps <= bound + EPS), float((steps - bound).max())


def assert_rho_c1(rho, settings=S):
    """ρ ∈ [0, 1], |Δρ| ≤ ρ̇_max dt and |Δ²ρ| ≤ ρ̈_max dt² a tick (a C¹ profile)."""
    T = min(settings.braking_time, settings.resume_time)
    assert rho.min() >= 0.0 and rho.max() <= 1.0
    d1, d2 = np.abs(np.diff(rho)), np.abs(np.diff(rho, 2))
    assert d1.max() <= 2.0 / T * DT * (1 + 1e-9), d1.max()
    assert d2.max() <= 4.0 / T ** 2 * DT ** 2 * (1 + 1e-9), d2.max()


# -- the faults --------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [0.10, 0.15, 0.20])
@pytest.mark.parametrize("n_frames", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("which", ["wrist", "all"])
def test_jumps_of_1_to_5_frames_are_rejected(size, n_frames, which):
    """A jump of 10–20 cm held for 1–5 frames at one consistent position (the worst case for the
    confirmation rule): rejected; the guarded keypoints stay near the arm and rate-limited; ρ = 1."""
    rng = np.random.default_rng()
    fr = frames(2.0, rng)
    d = rng.normal(size=3)
    d *= size / np.linalg.norm(d)
    rows = [2] if which == "wrist" else [0, 1, 2]
    for i in range(30, 30 + n_frames):
        fr[i][1][rows] += d
    guard, rec = run(fr, 2.0)
    assert guard.counts["confirmed_moves"] == 0
    assert np.linalg.norm(rec["out"] - ARM, axis=2).max() < 4 * NOISE * np.sqrt(3)
    assert_rate_limited(rec)
    assert np.all(rec["rho"] == 1.0)
    assert set(rec["status"]) <= {"tracking", "coasting"}


@pytest.mark.parametrize("gap", [0.5, 2.0])
@pytest.mark.parametrize("kind", ["missing", "nan"])
def test_dropouts_brake_to_zero_and_resume_smoothly(gap, kind):
    """No frame (or NaN frames) for 0.5 s / 2 s: ρ = 1 until the timeout, 0 by timeout + braking,
    back to 1 after resume_frames frames + resume_time; C¹ throughout."""
    rng = np.random.default_rng()
    t0 = 1.0
    fr = frames(t0 + gap + 2.0, rng)
    t_last = max(st for st, _ in fr if st < t0 + 1e-9)              # the last frame before the gap
    if kind == "missing":
        fr = [(st, kp) for st, kp in fr if not (t0 < st < t0 + gap)]
    else:
        fr = [(st, np.full((3, 3), np.nan) if t0 < st < t0 + gap else kp) for st, kp in fr]
    t_first = min(st for st, _ in fr if st > t0 + gap - 1e-9)
    t_end = t0 + gap + 2.0
    guard, rec = run(fr, t_end)
    t, rho = rec["t"], rec["rho"]
    assert np.all(rho[t <= t_last + S.timeout] == 1.0)
    t_zero = t_last + S.timeout + S.braking_time
    assert np.all(rho[(t > t_last + S.timeout + 2 * DT) & (t < t_zero - 2 * DT)] < 1.0)
    assert np.all(rho[(t >= t_zero + 2 * DT) & (t < t_first)] == 0.0), "ρ reaches 0 after timeout + braking"
    assert guard.counts["timeouts"] == 1
    # resume: resume_frames accepted frames from t_first, then resume_time to 1
    t_resume = t_first + (S.resume_frames - 1) / RATE
    assert np.all(rho[(t >= t_zero + 2 * DT) & (t < t_resume)] == 0.0)
    assert np.all(rho[t >= t_resume + S.resume_time + 2 * DT] == 1.0)
    st = np.array(rec["status"])
    assert "holding" in st and "resuming" in st and st[-1] == "tracking"
    assert set(st) <= set(STATUSES)
    assert_rho_c1(rho)
    assert_rate_limited(rec)


def test_five_percent_outlier_frames():
    """5 % of the frames carry 10–20 cm jumps of random keypoints in random directions: all
    rejected (they never agree 6 times running), ρ = 1, the guarded keypoints near the arm."""
    rng = np.random.default_rng()
    fr = frames(20.0, rng)
    bad = rng.random(len(fr)) < 0.05
    for i in np.nonzero(bad)[0]:
        rows = rng.random(3) < 0.5
        rows[rng.integers(3)] = True
        d = rng.normal(size=(3, 3))
        d *= (rng.uniform(0.10, 0.20, size=3) / np.linalg.norm(d, axis=1))[:, None]
        fr[i][1][rows] += d[rows]
    guard, rec = run(fr, 20.0)
    assert bad.sum() > 0.03 * len(fr)
    assert guard.counts["confirmed_moves"] == 0
    seen = [i for i, _ in rec["res"]]
    assert guard.counts["accepted"] == len(seen) - bad[seen].sum()
    assert np.linalg.norm(rec["out"] - ARM, axis=2).max() < 4 * NOISE * np.sqrt(3)
    assert np.all(rec["rho"] == 1.0)
    assert_rate_limited(rec)


def test_latency_100ms_stale_frames_dropped():
    """Frames arrive 100 ± 30 ms after capture, some out of order: the older ones are dropped,
    the ages reported, the robot keeps going (ρ = 1)."""
    rng = np.random.default_rng()
    fr = frames(10.0, rng)
    lat = 0.1 + rng.uniform(-0.03, 0.03, size=len(fr))
    guard, rec = run(fr, 10.0, latency=lat)
    arrive = np.array([st for st, _ in fr]) + lat
    order = [i for i, _ in rec["res"]]                           # the delivery order
    assert order == sorted(order, key=lambda i: arrive[i])
    stale = np.array([j > 0 and i < max(order[:j]) for j, i in enumerate(order)])
    assert stale.sum() > 10                                        # the test has stale frames
    dropped = [r.dropped for _, r in rec["res"]]
    assert sum(dropped) == stale.sum() == guard.counts["dropped"]
    for i, r in rec["res"]:
        assert r.age == pytest.approx(np.ceil(arrive[i] / DT - 1e-9) * DT - fr[i][0], abs=1e-9)
        assert r.age >= 0.07 - 1e-9
    assert np.all(rec["rho"] == 1.0)
    assert_rate_limited(rec)


def test_triple_noise_stays_within_the_rate_limit():
    """3× the sim camera's noise on a swaying arm (a rigid motion: ±0.1 rad about the vertical
    through the shoulder, ±4 cm sideways): frames accepted, rate limit held, the guarded
    keypoints' frame-to-frame jitter below the raw one's (the filter), ρ = 1."""
    rng = np.random.default_rng()

    def sway(t):
        a = 0.1 * np.sin(2 * np.pi * t / 6.0)
        c, s = np.cos(a), np.sin(a)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return (ARM - ARM[0]) @ R.T + ARM[0] + [0.04 * np.sin(2 * np.pi * t / 7.0), 0.0, 0.0]

    fr = frames(20.0, rng, noise=3 * NOISE, arm=sway)
    guard, rec = run(fr, 20.0)
    assert guard.counts["accepted"] >= 0.99 * len(rec["res"])
    assert_rate_limited(rec)
    raw = np.array([fr[i][1] for i, _ in rec["res"]])
    true = np.array([sway(fr[i][0]) for i, _ in rec["res"]])
    assert np.std(np.diff(rec["out"], axis=0)) < 0.7 * np.std(np.diff(raw, axis=0))
    assert np.abs(rec["out"][30:] - true[30:]).max() < 0.03
    assert np.all(rec["rho"] == 1.0)


def test_real_move_accepted_after_confirm_frames():
    """The arm shifts 15 cm at once and stays: accepted on its 6th frame (confirm_frames), then
    followed at max_speed; no braking (confirm_frames / rate < timeout)."""
    rng = np.random.default_rng()
    shift = np.array([0.0, 0.15, 0.0])
    j = 30                                                         # first shifted frame
    fr = frames(3.0, rng, arm=lambda t: ARM + (shift if t >= (j + 1) / RATE - 1e-9 else 0.0))
    guard, rec = run(fr, 3.0)
    res = [r for _, r in rec["res"]]
    assert not any(r.frame_accepted for r in res[j:j + S.confirm_frames - 1])
    assert res[j + S.confirm_frames - 1].frame_accepted
    assert guard.counts["confirmed_moves"] == 3
    err = np.linalg.norm(rec["out"] - (ARM + shift), axis=2).max(axis=1)
    follow = 0.15 / S.max_speed
    k_done = j + S.confirm_frames + int(np.ceil((follow + 0.05) * RATE))
    assert np.all(err[k_done:] < 0.01)
    assert_rate_limited(rec)
    assert np.all(rec["rho"] == 1.0)


def test_single_keypoint_move_breaking_a_limb_length_is_never_taken():
    """The wrist 'moves' 15 cm along the forearm and stays (a tracker latched onto something
    else): the limb-length check rejects it every frame; the robot brakes and holds."""
    rng = np.random.default_rng()
    fore = (ARM[2] - ARM[1]) / np.linalg.norm(ARM[2] - ARM[1])
    fr = frames(2.0, rng)
    for i in range(30, len(fr)):
        fr[i][1][2] += 0.15 * fore
    guard, rec = run(fr, 2.0)
    assert guard.limb_lengths is not None
    assert guard.counts["length_rejections"] > 0 and guard.counts["confirmed_moves"] == 0
    assert np.linalg.norm(rec["out"] - ARM, axis=2).max() < 0.02
    assert rec["rho"][-1] == 0.0 and rec["status"][-1] == "holding"


def test_start_without_initial_keypoints():
    """No initial estimate: ρ = 0 and holding until the first full frame and resume_frames."""
    rng = np.random.default_rng()
    fr = frames(2.0, rng)
    fr[0] = (fr[0][0], np.where(np.arange(3)[:, None] == 1, np.nan, fr[0][1]))
    guard, rec = run(fr, 2.0, initial=None)
    assert rec["rho"][0] == 0.0 and rec["status"][0] == "holding"
    assert rec["rho"][-1] == 1.0
    assert_rho_c1(rec["rho"])


# -- twist continuity ----------------------------------------------------------------------------
def test_twist_blend_bounds_the_step_and_unblended_breaks_it():
    """A DS twist that jumps by up to 5 cm/s at every 30 Hz frame: blended, the step between two
    ticks is ≤ its own smooth change + (3/2)(dt/window)‖Δ‖; unblended it is the jump itself."""
    rng = np.random.default_rng()
    blend = TwistBlend(0.03)
    n = 2000
    t = np.arange(n) * DT
    base = np.stack([0.1 * np.sin(t + p) for p in range(6)], axis=1)   # smooth part
    cam_every = int(round(1 / (RATE * DT)))
    jumps = np.zeros((n, 6))
    level = np.zeros(6)
    for k in range(n):
        if k and k % cam_every == 0:
            level = level + rng.uniform(-0.05, 0.05, size=6) / np.sqrt(6)
        jumps[k] = level
    f = base + jumps
    out = np.array([blend(t[k], f[k], switched=(k > 0 and k % cam_every == 0)) for k in range(n)])
    step = np.linalg.norm(np.diff(out, axis=0), axis=1)
    own = np.linalg.norm(np.diff(base, axis=0), axis=1)
    max_jump = np.linalg.norm(np.diff(jumps, axis=0), axis=1).max()
    # a switch lands while the previous blend has ended (window 30 ms < 33 ms): one offset at a time
    bound = own + blend.step_bound(DT, max_jump + own.max()) + EPS
    assert np.all(step <= bound), float((step - bound).max())
    raw_step = np.linalg.norm(np.diff(f, axis=0), axis=1)
    assert raw_step.max() > 5 * bound.max()                      # unblended: the jump passes
    # and the blend converges to the new curve's twist after the window
    k = 5 * cam_every + int(0.031 / DT)
    assert np.allclose(out[k], f[k], atol=0)


# -- bad inputs ---------------------------------------------------------------------------------
def test_bad_inputs_raise_or_are_rejected():
    g = TrackerGuard(S, initial=ARM, t0=0.0)
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        g.update(0.1, np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        g.update(0.1, np.zeros(3))
    with pytest.raises(ValueError, match="expected 3 keypoints"):
        g.update(0.1, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="stamp must be finite"):
        g.update(np.nan, ARM)
    with pytest.raises(ValueError, match="stamp must be a finite number, got 'x'"):
        g.update("x", ARM)
    with pytest.raises(ValueError, match="confidence must be a scalar or"):
        g.update(0.1, ARM, confidence=[1.0, 1.0])
    with pytest.raises(ValueError, match="NaN"):
        g.update(0.1, ARM, confidence=[1.0, np.nan, 1.0])
    with pytest.raises(ValueError, match="initial keypoints must be finite"):
        TrackerGuard(S, initial=np.full((3, 3), np.nan))
    with pytest.raises(TypeError, match="TrackerSettings"):
        TrackerGuard({"timeout": 0.2})
    # NaN keypoints and low confidence: missing, held
    r = g.update(0.1, np.where(np.arange(3)[:, None] == 2, np.nan, ARM))
    assert not r.frame_accepted and "missing keypoints [2]" in r.reason and np.array_equal(r.keypoints, ARM)
    r = g.update(0.2, ARM + 0.01, confidence=np.array([True, False, True]))
    assert list(r.accepted) == [True, False, True] and "missing keypoints [1]" in r.reason
    # stale and repeated stamps: dropped, nothing changes
    for st in (0.2, 0.15):
        r = g.update(st, ARM + 0.5)
        assert r.dropped and not r.changed and "stale frame" in r.reason
    g.speed_scale(1.0)
    with pytest.raises(ValueError, match="t went back from 1.0 to 0.5"):
        g.speed_scale(0.5)


@pytest.mark.parametrize("kw, match", [
    ({"timeout": 0.0}, "timeout must be positive"),
    ({"max_speed": -1.0}, "max_speed must be positive"),
    ({"noise_gate": np.float64(np.inf)}, r"noise_gate must be positive and finite, got inf"),
    ({"braking_time": np.nan}, "braking_time must be positive"),
    ({"smoothing": -0.1}, "smoothing must be ≥ 0"),
    ({"length_tol": 0.0}, "length_tol must be positive or None"),
    ({"min_confidence": 1.5}, r"min_confidence must lie in \[0, 1\]"),
    ({"confirm_frames": 0}, "confirm_frames must be an integer ≥ 1"),
    ({"resume_frames": 2.5}, "resume_frames must be an integer ≥ 1"),
    ({"confirm_frames": 9}, "must be below timeout"),
])
def test_bad_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        TrackerSettings(**kw)


def test_bad_blend():
    with pytest.raises(ValueError, match="window must be positive"):
        TwistBlend(0.0)
    b = TwistBlend()
    b(0.0, np.zeros(6))
    with pytest.raises(ValueError, match="shape changed"):
        b(0.001, np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        b(0.001, np.full(6, np.nan))
