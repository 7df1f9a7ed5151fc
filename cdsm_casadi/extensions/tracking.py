"""A tracker guard between a camera and the online curve re-fit (issue 23, item 3).

A camera tracker delivers keypoints (the shoulder, elbow and wrist of the arm to dress) at
~30 Hz; the robot's curve is rebuilt from them at every new estimate and its DS runs at 1 kHz.
:class:`TrackerGuard` sits between the two:

* it takes frames ``update(stamp, keypoints, confidence=None, now=None)`` and returns the
  *guarded* keypoints to build the curve from (:class:`GuardedFrame`);
* ``speed_scale(t)``, called at every control tick, returns ρ(t) ∈ [0, 1]: the robot applies
  ρ f(x) instead of f(x). For an autonomous field, ẋ = ρ(t) f(x) has the orbits of ẋ = f(x)
  (a re-timing), so the path is kept and only the speed changes;
* :class:`TwistBlend` makes the applied twist continuous in time when the curve jumps at a frame.

Rules, with the defaults of :class:`TrackerSettings` (Δt = the time since the keypoint's last
accepted measurement, capped at ``gate_horizon``):

1. **Validity.** A keypoint with a non-finite coordinate, or a confidence below
   ``min_confidence``, is *missing* in that frame (cameras report an occlusion as NaN). It is
   held; it neither confirms nor breaks a pending move (rule 3).
2. **Gate.** A valid keypoint is an inlier when it lies within
   ``gate = noise_gate + gate_speed · min(Δt, gate_horizon)`` of its last accepted measurement
   (0.04 m + 1.0 m/s · min(Δt, 1/30 s): at most 0.073 m, under the 10 cm of the smallest jump
   to reject; the gate does not grow over missing or rejected frames, where the arm may have
   moved further the confirmation rule 3 takes the move). An outlier is
   rejected for the frame: its keypoint holds its last estimate (no prediction: a held keypoint
   is the safe guess for a person standing still, and a prediction from noisy 30 Hz
   differences would amplify the noise).
3. **A real move.** ``confirm_frames`` (6) *consecutive* outliers of one keypoint that agree
   with each other (each within ``noise_gate`` of the one before) are a real move, not a glitch:
   the sixth is accepted and becomes the gate's reference. A missing frame in between neither
   counts nor resets; an outlier that disagrees starts a new count at 1. So a glitch of 1–5
   frames is rejected whatever it holds, and a real move is taken on its 6th frame (0.167 s
   after its first at 30 Hz, 0.2 s after the last frame before it) — before the timeout
   (``confirm_frames / rate < timeout`` is checked).
4. **Limb lengths.** The K − 1 segment lengths ‖k_{i+1} − k_i‖ (upper arm, forearm) are learned
   as the median over the first ``learn_frames`` (5) accepted frames. After that, a frame whose
   keypoints (the rejected ones held) give a segment length off by more than ``length_tol``
   (0.08 m) is rejected whole (a real move keeps the limbs' lengths; a tracker that latched onto
   something else usually does not). 0.08 m because keypoint detectors place a joint centre to a
   few cm and the dressing sim's swaying arm (``sim/dressing.py``, case v) moves its keypoints
   independently, stretching a limb by up to 7 cm; a tracker of a rigid arm model can use less.
5. **Filter.** The accepted measurements go through a first-order low-pass (an alpha filter,
   α = 1 − exp(−Δt/``smoothing``), ``smoothing`` = 0.03 s: α = 0.67 at 30 Hz, the noise's
   variance × α/(2 − α) = 0.5). It adds a lag of Δt (1 − α)/α ≤ ``smoothing`` on a ramp
   (16 ms at 30 Hz).
6. **Rate limit.** The guarded keypoints move toward the filtered ones by at most
   ``max_speed`` · (time since the previous frame) per keypoint (0.25 m/s: 8.3 mm a frame at
   30 Hz; the dressing cases' arms move at ≤ 0.1 m/s), so the curve, a smooth function of the
   keypoints, has a bounded rate of change. A confirmed 15 cm move is followed in 0.6 s.
7. **Time stamps.** A frame carries its capture time. A frame not newer than the last one is
   dropped (:attr:`GuardedFrame.dropped`); its age ``now − stamp`` is reported. Control time
   ``t`` and stamps are one clock.
8. **Timeout and braking.** With no *accepted* frame (every keypoint an inlier or a confirmed
   move, rule 4 passed) captured within ``timeout`` (0.25 s) before now, the guard is *holding*:
   ρ goes to 0 along a C¹ profile (bounded ρ̈ = 4/``braking_time``², ``braking_time`` = 0.2 s
   from 1 to 0, |ρ̇| ≤ 2/``braking_time``): the robot is still 0.45 s after the last accepted
   frame, inside a 0.5 s dropout. Applied as ρ f, the desired twist goes to zero and the
   impedance loop only damps (the robot stops and holds compliantly where it is, a push moves
   it for good); applied to the propagation part only, f_N + ρ (f − f_N) with f_N the DS's
   convergence term k_NC log_x π(x) (what ``sim/dressing.py`` does), the robot stops on the
   curve and the convergence term keeps holding it there against pushes. It resumes after
   ``resume_frames`` (3) consecutive accepted frames: ρ back to 1 along the same kind of profile
   over ``resume_time`` (1.0 s, ρ̈ = 4/``resume_time``²). 100 ms of latency leaves a frame
   133 ms old at most, under the timeout: latency alone does not stop the robot.

Status (:attr:`TrackerGuard.status`): ``"tracking"`` (the last frame was accepted, ρ = 1),
``"coasting"`` (the last frame was not, the timeout has not run out: the curve holds and the
robot goes on), ``"holding"`` (timed out, ρ → 0, waiting for ``resume_frames`` good frames),
``"resuming"`` (ρ ramping back to 1).

Twist continuity (:class:`TwistBlend`): the rate limit bounds the step of the *curve* at a
frame (≤ ``max_speed`` / rate per keypoint) but not its time derivative: the curve still jumps
at the frame. The blend removes the jump from the applied twist: at the first tick on a new
curve, the offset Δ = f_applied(previous tick) − f_new(x) is recorded and added back with the
weight 1 − smoothstep((t − t_c)/``window``). The applied twist's step between two ticks is then

    ‖f_a(t_{k+1}) − f_a(t_k)‖ ≤ ‖f(x_{k+1}) − f(x_k)‖ + (3/2)(dt/window) ‖Δ‖   (on one curve)

(smoothstep's slope is at most 3/2): 5 % of the frame's jump per tick for dt = 1 ms,
``window`` = 30 ms, and the frame's jump ‖Δ‖ is itself bounded by the rate limit times the
curve's sensitivity to its keypoints. ρ adds |ρ̇| dt ‖f‖ ≤ (2/``braking_time``) dt ‖f‖ (1 % of
‖f‖ per tick with the 0.2 s braking time). Blending the twists rather than interpolating the
keypoints at 1 kHz keeps one curve rebuild per frame (the closed-form rebuild and ``set_curve`` stay at 30 Hz) and needs
one evaluator, not two.

Neither object is shared between threads: one guard per camera stream, its ``update`` and
``speed_scale`` called from one thread (the control loop polling the camera's queue), or
under the caller's lock. No CasADi; numpy only.

Layer 6 (extensions): imports only :mod:`cdsm_casadi.core.messages`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdsm_casadi.core.messages import show

__all__ = ["TrackerSettings", "TrackerGuard", "GuardedFrame", "TwistBlend", "STATUSES"]

#: the guard's statuses
STATUSES = ("tracking", "coasting", "holding", "resuming")


def _smoothstep(u: float) -> float:
    u = 0.0 if u <= 0.0 else (1.0 if u >= 1.0 else u)
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class TrackerSettings:
    """The guard's rules (module docstring); lengths in m, times in s, speeds in m/s."""

    rate: float = 30.0              # nominal camera rate [Hz] (only checked against the rules)
    noise_gate: float = 0.04        # the gate's noise part; also the agreement radius of rule 3
    gate_speed: float = 1.0         # the gate's speed part (fastest plausible keypoint motion)
    gate_horizon: float = 1.0 / 30  # the longest Δt the gate grows over (one frame: a 10 cm
    #                                 jump must not pass after a rejected or missing frame)
    confirm_frames: int = 6         # consistent outliers taken as a real move (> a 5-frame glitch)
    learn_frames: int = 5           # accepted frames the limb lengths are learned from
    length_tol: float | None = 0.08  # None: no limb-length check
    min_confidence: float = 0.5
    smoothing: float = 0.03         # the alpha filter's time constant (0: no filter)
    max_speed: float = 0.25         # rate limit of the guarded keypoints
    timeout: float = 0.25
    braking_time: float = 0.2       # ρ: 1 → 0
    resume_time: float = 1.0        # ρ: 0 → 1
    resume_frames: int = 3

    def __post_init__(self):
        positive = ("rate", "noise_gate", "gate_speed", "gate_horizon", "max_speed", "timeout",
                    "braking_time", "resume_time")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating, np.integer)) and np.isfinite(v) and v > 0):
                raise ValueError(f"TrackerSettings: {name} must be positive and finite, got {show(v)}")
        if not (np.isfinite(self.smoothing) and self.smoothing >= 0):
            raise ValueError(f"TrackerSettings: smoothing must be ≥ 0 and finite, got {show(self.smoothing)}")
        if self.length_tol is not None and not (np.isfinite(self.length_tol) and self.length_tol > 0):
            raise ValueError(f"TrackerSettings: length_tol must be positive or None, got {show(self.length_tol)}")
        if not (np.isfinite(self.min_confidence) and 0.0 <= self.min_confidence <= 1.0):
            raise ValueError(f"TrackerSettings: min_confidence must lie in [0, 1], got {show(self.min_confidence)}")
        for name in ("confirm_frames", "learn_frames", "resume_frames"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"TrackerSettings: {name} must be an integer ≥ 1, got {show(v)}")
        if self.confirm_frames / self.rate >= self.timeout:
            raise ValueError(f"TrackerSettings: confirm_frames / rate = {show(self.confirm_frames / self.rate)} s "
                             f"must be below timeout = {show(self.timeout)} s (a real move must be taken "
                             "before the robot brakes)")

    def gate(self, dt: float) -> float:
        """The gate radius [m] for a keypoint last accepted ``dt`` seconds ago (rule 2)."""
        return self.noise_gate + self.gate_speed * min(max(dt, 0.0), self.gate_horizon)


@dataclass(frozen=True)
class GuardedFrame:
    """What :meth:`TrackerGuard.update` returns.

    keypoints : (K, 3) array, the guarded keypoints to build the curve from (a copy; None
        before the first usable frame)
    changed : bool, the guarded keypoints moved (rebuild the curve)
    accepted : (K,) bool array, each keypoint's measurement taken this frame (inlier or
        confirmed move)
    frame_accepted : bool, the frame counts as accepted (rule 8)
    dropped : bool, the frame was stale (not newer than the last) and ignored
    status : one of :data:`STATUSES`
    age : float, ``now − stamp`` [s]
    reason : str, why the frame was not accepted ("" when it was)
    """

    keypoints: np.ndarray | None
    changed: bool
    accepted: np.ndarray
    frame_accepted: bool
    dropped: bool
    status: str
    age: float
    reason: str


class TrackerGuard:
    """Outlier rejection, filtering, timeout and smooth resume for a stream of (K, 3) keypoints.

    ``TrackerGuard(settings, initial=None, t0=0.0)``: with ``initial`` (K, 3), the guard starts
    tracking at t0 with ρ = 1 (the robot starts from a known arm); without it, it waits for the
    first frame whose keypoints are all valid, then for ``resume_frames`` accepted frames, with
    ρ = 0. The rules are in the module docstring. Not shared between threads (module docstring).
    """

    def __init__(self, settings: TrackerSettings = TrackerSettings(), initial=None, t0: float = 0.0):
        if not isinstance(settings, TrackerSettings):
            raise TypeError(f"TrackerGuard: settings must be a TrackerSettings, got {show(type(settings).__name__)}")
        self.settings = settings
        self._k = None                # number of keypoints
        self._ref = None              # (K, 3) last accepted measurement per keypoint (the gate's reference)
        self._ref_t = None            # (K,) its stamp
        self._filt = None             # (K, 3) alpha-filtered accepted measurements
        self._out = None              # (K, 3) guarded (rate-limited) keypoints
        self._cand = None             # (K, 3) last outlier per keypoint (rule 3)
        self._count = None            # (K,) consecutive agreeing outliers
        self._lengths = None          # (K-1,) learned segment lengths
        self._learn = []
        self._last_stamp = -np.inf
        self._last_accept = -np.inf   # stamp of the last accepted frame
        self._last_frame_ok = False
        self._holding = True
        self._resume_count = 0
        self._rho, self._rho_dot, self._rho_t = 0.0, 0.0, None
        self.counts = {"frames": 0, "accepted": 0, "dropped": 0, "rejected_keypoints": 0,
                       "missing_keypoints": 0, "confirmed_moves": 0, "length_rejections": 0,
                       "timeouts": 0}
        t0 = self._check_time(t0, "t0")
        if initial is not None:
            k = self._check_keypoints(initial, None)
            if not np.all(np.isfinite(k)):
                raise ValueError("TrackerGuard: initial keypoints must be finite")
            self._start(k, t0)
            self._last_accept, self._last_stamp = t0, t0
            self._last_frame_ok, self._holding = True, False
            self._rho, self._rho_t = 1.0, t0

    # -- checks ------------------------------------------------------------------------------
    @staticmethod
    def _check_time(t, what):
        try:
            v = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"TrackerGuard: {what} must be a finite number, got {show(t)}") from None
        if not np.isfinite(v):
            raise ValueError(f"TrackerGuard: {what} must be finite, got {show(t)}")
        return v

    def _check_keypoints(self, keypoints, confidence):
        k = np.array(keypoints, dtype=float)
        if k.ndim != 2 or k.shape[1] != 3 or k.shape[0] < 1:
            raise ValueError(f"TrackerGuard: keypoints must be a (K, 3) array, got shape {show(k.shape)}")
        if self._k is not None and k.shape[0] != self._k:
            raise ValueError(f"TrackerGuard: expected {self._k} keypoints, got {k.shape[0]}")
        if confidence is not None:
            c = np.array(confidence, dtype=float).reshape(-1) if np.ndim(confidence) else \
                np.full(k.shape[0], float(confidence))
            if c.shape != (k.shape[0],):
                raise ValueError(f"TrackerGuard: confidence must be a scalar or ({k.shape[0]},), "
                                 f"got shape {show(c.shape)}")
            if np.any(np.isnan(c)):
                raise ValueError(f"TrackerGuard: confidence has NaN entries: {show(c)}")
            k[c < self.settings.min_confidence] = np.nan      # low confidence = missing (rule 1)
        return k

    def _start(self, k, t):
        self._k = k.shape[0]
        self._ref, self._filt, self._out = k.copy(), k.copy(), k.copy()
        self._ref_t = np.full(self._k, t)
        self._cand = np.full_like(k, np.nan)
        self._count = np.zeros(self._k, dtype=int)
        self._learn = [self._segments(k)]
        self._maybe_learned()

    @staticmethod
    def _segments(k):
        return np.linalg.norm(np.diff(k, axis=0), axis=1)

    def _maybe_learned(self):
        s = self.settings
        if self._lengths is None and s.length_tol is not None and self._k > 1 and len(self._learn) >= s.learn_frames:
            self._lengths = np.median(np.array(self._learn), axis=0)

    # -- the frame ---------------------------------------------------------------------------
    @property
    def keypoints(self):
        """(K, 3) the guarded keypoints (a copy), None before the first usable frame."""
        return None if self._out is None else self._out.copy()

    @property
    def limb_lengths(self):
        """(K − 1,) learned segment lengths [m], None until learned."""
        return None if self._lengths is None else self._lengths.copy()

    def update(self, stamp, keypoints, confidence=None, now=None) -> GuardedFrame:
        """Take one camera frame: capture time ``stamp`` [s], ``keypoints`` (K, 3) (NaN rows
        for missing keypoints), ``confidence`` None, a scalar or (K,) in [0, 1] (a bool mask
        works: True = valid), ``now`` the control time (default: ``stamp``).

        Raises ValueError for a wrong shape, a non-finite stamp or now, NaN confidences; NaN
        keypoints are missing (rule 1), stale frames are dropped (rule 7)."""
        s = self.settings
        stamp = self._check_time(stamp, "stamp")
        now = stamp if now is None else self._check_time(now, "now")
        k = self._check_keypoints(keypoints, confidence)
        age = now - stamp
        self.counts["frames"] += 1
        none = np.zeros(k.shape[0], dtype=bool)
        if stamp <= self._last_stamp:
            self.counts["dropped"] += 1
            return GuardedFrame(self.keypoints, False, none, False, True, self._status(now), age,
                                f"stale frame: stamp {show(stamp)} ≤ last {show(self._last_stamp)}")
        dt_frame = stamp - self._last_stamp
        self._last_stamp = stamp
        valid = np.all(np.isfinite(k), axis=1)
        self.counts["missing_keypoints"] += int((~valid).sum())
        if self._out is None:                                   # waiting for a first usable frame
            if not valid.all():
                return GuardedFrame(None, False, none, False, False, self._status(now), age,
                                    "no usable first frame yet")
            self._start(k, stamp)
            self._accept_frame(stamp, now)
            return GuardedFrame(self.keypoints, True, ~none, True, False, self._status(now), age, "")

        self._check_timeout(now)
        # rules 2 and 3, per keypoint
        accepted = np.zeros(self._k, dtype=bool)
        confirmed = np.zeros(self._k, dtype=bool)
        for i in np.nonzero(valid)[0]:
            gate = s.gate(stamp - self._ref_t[i])
            if np.linalg.norm(k[i] - self._ref[i]) <= gate:
                accepted[i] = True
                continue
            if self._count[i] > 0 and np.linalg.norm(k[i] - self._cand[i]) <= s.noise_gate:
                self._count[i] += 1
            else:
                self._count[i] = 1
            self._cand[i] = k[i]
            if self._count[i] >= s.confirm_frames:
                accepted[i] = confirmed[i] = True
        self.counts["rejected_keypoints"] += int((valid & ~accepted).sum())
        reason = ""
        # rule 4: the limb lengths of the frame, rejected keypoints held
        if self._lengths is not None and accepted.any():
            trial = np.where(accepted[:, None], k, self._ref)
            err = np.abs(self._segments(trial) - self._lengths)
            if np.any(err > s.length_tol):
                self.counts["length_rejections"] += 1
                reason = f"limb lengths off by {show(np.round(err, 4))} m (> {show(s.length_tol)})"
                accepted[:] = False
                confirmed[:] = False
        for i in np.nonzero(accepted)[0]:
            self._count[i] = 0
            dt_i = stamp - self._ref_t[i]
            self._ref[i], self._ref_t[i] = k[i], stamp
            if confirmed[i]:
                self.counts["confirmed_moves"] += 1
                self._filt[i] = k[i]                     # the filter restarts at the new position
            else:
                a = 1.0 if s.smoothing == 0 else 1.0 - np.exp(-dt_i / s.smoothing)
                self._filt[i] += a * (k[i] - self._filt[i])
        frame_ok = bool(accepted.all())
        if not frame_ok and not reason:
            parts = []
            if (~valid).any():
                parts.append(f"missing keypoints {show(np.nonzero(~valid)[0].tolist())}")
            out = valid & ~accepted
            if out.any():
                parts.append(f"outliers {show(np.nonzero(out)[0].tolist())}")
            reason = "; ".join(parts)
        # rule 6: rate limit toward the filtered keypoints
        step = self._filt - self._out
        n = np.linalg.norm(step, axis=1)
        cap = s.max_speed * dt_frame
        scale = np.where(n > cap, cap / np.maximum(n, 1e-300), 1.0)
        moved = step * scale[:, None]
        changed = bool(np.any(n > 0))
        self._out = self._out + moved
        if frame_ok:
            self._accept_frame(stamp, now)
            if self._lengths is None and self._k > 1:
                self._learn.append(self._segments(k))
                self._maybe_learned()
        else:
            self._last_frame_ok = False
            self._resume_count = 0
        return GuardedFrame(self.keypoints, changed, accepted, frame_ok, False, self._status(now), age, reason)

    def _accept_frame(self, stamp, now):
        self.counts["accepted"] += 1
        self._last_accept = max(self._last_accept, stamp)
        self._last_frame_ok = True
        if self._holding:
            self._resume_count += 1
            if self._resume_count >= self.settings.resume_frames:
                self._holding, self._resume_count = False, 0

    def _check_timeout(self, now):
        if not self._holding and now - self._last_accept > self.settings.timeout:
            self._holding, self._resume_count = True, 0
            self.counts["timeouts"] += 1

    # -- the speed scale ---------------------------------------------------------------------
    def speed_scale(self, t) -> float:
        """ρ(t) ∈ [0, 1], to multiply the DS output with; call it at every control tick, t not
        decreasing (rule 8: a C¹ profile, |Δρ̇| ≤ 4 dt / min(braking_time, resume_time)² a tick).
        """
        t = self._check_time(t, "t")
        if self._rho_t is None:
            self._rho_t = t
        if t < self._rho_t:
            raise ValueError(f"TrackerGuard.speed_scale: t went back from {show(self._rho_t)} to {show(t)}")
        self._check_timeout(t)
        target = 0.0 if self._holding else 1.0
        s = self.settings
        T = s.braking_time if target == 0.0 else s.resume_time
        a = 4.0 / T ** 2                      # 1 → 0 (or back) in T from rest, bang-bang
        h = t - self._rho_t
        self._rho_t = t
        if h > 0:
            # the fastest speed from which a ticks of −a h each stop exactly at the target: the
            # discrete braking curve a h (√(¼ + 2|e|/(a h²)) − ½) (√(2 a |e|) of the continuous
            # one lags it by ~a h, and the stop at the target would then step ρ̇)
            e = target - self._rho
            v_star = np.sign(e) * a * h * (np.sqrt(0.25 + 2.0 * abs(e) / (a * h * h)) - 0.5)
            dv = np.clip(v_star - self._rho_dot, -a * h, a * h)
            self._rho_dot += dv
            self._rho += self._rho_dot * h
            if self._rho <= 0.0 or self._rho >= 1.0:
                self._rho = min(max(self._rho, 0.0), 1.0)
                self._rho_dot = 0.0
        return float(self._rho)

    @property
    def rho(self) -> float:
        """The last ρ returned by :meth:`speed_scale`."""
        return float(self._rho)

    def _status(self, now) -> str:
        if self._holding:
            return "holding"
        if self._rho < 1.0:
            return "resuming"
        return "tracking" if self._last_frame_ok else "coasting"

    def status(self, now=None) -> str:
        """One of :data:`STATUSES` at control time ``now`` (default: the last tick's)."""
        if now is not None:
            self._check_timeout(self._check_time(now, "now"))
        return self._status(now)


class TwistBlend:
    """The applied twist made continuous across curve switches (module docstring).

    ``blend(t, f, switched)`` at every tick: ``f`` the DS output on the curve in force,
    ``switched`` True on the first tick after the curve changed. Returns
    f + (1 − smoothstep((t − t_c)/window)) Δ, Δ = (the previous tick's output) − f at the switch.
    Twists of one tick and the next live at nearby points and are added as vectors (body twists
    at the TCP, or the velocity command of a velocity-controlled base). Not shared between
    threads.
    """

    def __init__(self, window: float = 0.03):
        if not (isinstance(window, (int, float, np.floating)) and np.isfinite(window) and window > 0):
            raise ValueError(f"TwistBlend: window must be positive and finite, got {show(window)}")
        self.window = float(window)
        self._last = None
        self._offset = None
        self._t_c = None

    def step_bound(self, dt: float, jump: float) -> float:
        """The blend's part of the largest step between two ticks ``dt`` apart for a switch of
        size ``jump`` = ‖Δ‖: (3/2)(dt/window)‖Δ‖ (smoothstep's largest slope is 3/2)."""
        return 1.5 * dt / self.window * jump

    def __call__(self, t, f, switched: bool = False) -> np.ndarray:
        f = np.asarray(f, dtype=float)
        if not np.all(np.isfinite(f)):
            raise ValueError(f"TwistBlend: the twist has non-finite entries: {show(f)}")
        if self._last is not None and f.shape != self._last.shape:
            raise ValueError(f"TwistBlend: twist shape changed from {show(self._last.shape)} to {show(f.shape)}")
        t = float(t)
        if switched and self._last is not None:
            self._offset, self._t_c = self._last - f, t
        out = f
        if self._offset is not None:
            w = 1.0 - _smoothstep((t - self._t_c) / self.window)
            if w <= 0.0:
                self._offset = None
            else:
                out = f + w * self._offset
        self._last = out.copy()
        return out
