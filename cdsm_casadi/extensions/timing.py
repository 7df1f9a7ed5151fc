"""Human-aware timing (issue 24, item 2): slow the motion as a person approaches, stop it at the
protective separation, resume smoothly; the path is not changed, only its timing.

Speed and separation monitoring in the spirit of ISO/TS 15066 (clause 5.5.4; formula from memory
of the standard, check your copy). The protective separation distance is

    S_p = S_h + S_r + S_s + C + Z_d + Z_r
        = v_h (T_r + T_s) + v_r T_r + v_r T_s / 2 + C + Z_d + Z_r

with v_h the person's speed toward the robot (ISO 13855's 1.6 m/s when it is not measured),
v_r the robot's speed, T_r the reaction time of the system (sensing + computing + command),
T_s the robot's stopping time, S_s = v_r T_s / 2 its stopping distance under a constant
deceleration (the standard's B; the robot's own stopping data, ISO 10218-1 annex B, replace it
where known), C the intrusion distance (ISO 13855: how far a body part reaches past the sensed
surface), Z_d the person's position uncertainty (the sensor), Z_r the robot's. A robot may move
at v_r while the separation S ≥ S_p, so the allowed speed is

    v_allowed(S, v_h) = max(0, S − v_h (T_r + T_s) − C − Z_d − Z_r) / (T_r + T_s / 2)

and the protective stop happens where v_allowed = 0:  S_stop = v_h (T_r + T_s) + C + Z_d + Z_r.
The defaults of :class:`SeparationSettings` (T_r = 0.1 s, T_s = 0.3 s, C = 0.2 m, Z_d = 0.05 m,
Z_r = 0.01 m) are example numbers of a camera-tracked cobot, not values of any robot: measure
yours.

The scale. With ẋ = σ(t) f(x), σ ≥ 0, the integral curves of f are unchanged (a time
reparametrisation t' = ∫σ dt): the DS's path stays, its timing changes. :class:`HumanAwareTiming`
returns σ ∈ [0, 1] per tick: the target σ* = min(1, v_allowed / v_r(σ = 1)) (v_r(σ = 1): the
robot's speed at the nominal timing, e.g. ‖f(x)‖ of the DS's translation), followed by a C¹
profile (|σ̈| ≤ a a tick: σ̇ continuous), with σ ≤ σ* enforced on top: where the profile
cannot follow a falling target (the person appears closer than the profile can brake for, or
faster than ``v_h_design``), σ is cut to σ* and the tick is counted in ``clipped`` (σ̇ then
jumps; the speed limit holds first). Braking from 1 to 0 takes ``2 / √a`` from rest; it must not
exceed T_s (checked: the formula's S_s assumes the robot stops within T_s).

Applying it: multiply the DS output by σ (``ds(x) * sigma`` in Python, ``f[i] * sigma`` in C after
``name_f``: the generated evaluator needs nothing new, no recompile); :func:`timed_rollout` rolls
a CurveDS / MultiCurveDS / evaluator out under a person's trajectory.

Layer 6 (extensions): numpy only.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from ..core.messages import show


@dataclass(frozen=True)
class SeparationSettings:
    """The numbers of the separation formula (SI units; see the module docstring)."""

    T_r: float = 0.1        # reaction time of the system, s
    T_s: float = 0.3        # stopping time of the robot, s
    C: float = 0.2          # intrusion distance, m
    Z_d: float = 0.05       # person position uncertainty, m
    Z_r: float = 0.01       # robot position uncertainty, m
    v_h_default: float = 1.6  # person's speed when not measured (ISO 13855), m/s

    def __post_init__(self):
        for name in ("T_r", "T_s", "C", "Z_d", "Z_r", "v_h_default"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"SeparationSettings: {name} must be a finite number ≥ 0, got {show(v)}")
        if self.T_r + self.T_s <= 0:
            raise ValueError("SeparationSettings: T_r + T_s must be positive")

    @property
    def margin(self) -> float:
        """C + Z_d + Z_r (m)."""
        return self.C + self.Z_d + self.Z_r


class SeparationMonitor:
    """The separation formula, batched (numpy arrays of any shape broadcast together)."""

    def __init__(self, settings: SeparationSettings = SeparationSettings()):
        if not isinstance(settings, SeparationSettings):
            raise ValueError(f"SeparationMonitor: settings must be SeparationSettings, got {type(settings).__name__}")
        self.settings = settings

    def person_speed(self, v_h):
        """max(v_h, 0) as an array (v_h: speed toward the robot; None: ``v_h_default``)."""
        s = self.settings
        v = np.full(1, s.v_h_default) if v_h is None else np.asarray(v_h, dtype=float)
        if not np.all(np.isfinite(v)):
            raise ValueError("SeparationMonitor: the person's speed must be finite")
        return np.maximum(v, 0.0)          # a person moving away counts as standing still

    def protective_separation(self, v_r, v_h=None):
        """S_p = v_h (T_r + T_s) + v_r (T_r + T_s/2) + C + Z_d + Z_r (m)."""
        s = self.settings
        v_r = np.asarray(v_r, dtype=float)
        if not np.all(np.isfinite(v_r)) or np.any(v_r < 0):
            raise ValueError("SeparationMonitor: the robot's speed must be finite and ≥ 0")
        return self.person_speed(v_h) * (s.T_r + s.T_s) + v_r * (s.T_r + 0.5 * s.T_s) + s.margin

    def stop_separation(self, v_h=None):
        """S_stop: below it no speed is allowed (the protective stop)."""
        return self.protective_separation(0.0, v_h)

    def allowed_speed(self, separation, v_h=None):
        """v_allowed(S, v_h) = max(0, S − v_h (T_r + T_s) − C − Z_d − Z_r) / (T_r + T_s / 2)."""
        S = np.asarray(separation, dtype=float)
        if not np.all(np.isfinite(S)):
            raise ValueError("SeparationMonitor: the separation must be finite")
        s = self.settings
        return np.maximum(S - self.person_speed(v_h) * (s.T_r + s.T_s) - s.margin, 0.0) / (s.T_r + 0.5 * s.T_s)


class HumanAwareTiming:
    """σ(t) ∈ [0, 1] per control tick for ``n`` robots (or scenes) at once.

    Parameters
    ----------
    monitor : SeparationMonitor
    accel : a, the bound on |σ̈| (1/s²); braking 1 → 0 from rest takes 2/√a ≤ T_s (checked)
    n : how many robots the arrays of :meth:`update` hold (shape (n,); n = 1 takes scalars)

    :meth:`update` (t, separation, robot_speed, v_h) → σ: call it at every tick, t increasing.
    Thread-safe (one lock; the state is per instance).
    """

    def __init__(self, monitor: SeparationMonitor | None = None, accel: float | None = None, n: int = 1):
        self.monitor = monitor or SeparationMonitor()
        T_s = self.monitor.settings.T_s
        if accel is None:
            if T_s <= 0:
                raise ValueError("HumanAwareTiming: T_s = 0 leaves no time to brake smoothly; give accel")
            accel = 4.0 / T_s ** 2
        if not (math.isfinite(accel) and accel > 0):
            raise ValueError(f"HumanAwareTiming: accel must be positive and finite, got {show(accel)}")
        if 2.0 / math.sqrt(accel) > T_s * (1 + 1e-12):
            raise ValueError(f"HumanAwareTiming: braking 1 → 0 at accel {show(accel)} takes "
                             f"{2.0 / math.sqrt(accel):.3g} s, longer than the stopping time T_s = {show(T_s)} s "
                             f"the separation formula assumes; raise accel to ≥ {4.0 / T_s ** 2:.4g}")
        if int(n) < 1:
            raise ValueError(f"HumanAwareTiming: n must be ≥ 1, got {show(n)}")
        self.accel, self.n = float(accel), int(n)
        #: the profile's braking time from 1 to 0 (s): its look-ahead on the separation
        self.lookahead = 2.0 / math.sqrt(self.accel)
        self._lock = threading.Lock()
        self.reset()

    def reset(self):
        with self._lock:
            self._sigma = np.ones(self.n)
            self._rate = np.zeros(self.n)
            self._t = None
            self.clipped = 0
            self.target = np.ones(self.n)

    @property
    def sigma(self) -> np.ndarray:
        return self._sigma.copy()

    def target_scale(self, separation, robot_speed, v_h=None):
        """σ* = min(1, v_allowed / v_r(σ = 1)); 1 where the robot does not move."""
        v_allowed = self.monitor.allowed_speed(separation, v_h)
        v = np.asarray(robot_speed, dtype=float)
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError("HumanAwareTiming: robot_speed must be finite and ≥ 0")
        return np.where(v > 0, np.minimum(1.0, v_allowed / np.where(v > 0, v, 1.0)), 1.0)

    def update(self, t, separation, robot_speed, v_h=None):
        """σ at time t (s) for the separation(s) S (m) to the person, the robot speed(s) at σ = 1
        (m/s) and the person's speed toward the robot (m/s; None: ``v_h_default``)."""
        if not math.isfinite(float(t)):
            raise ValueError(f"HumanAwareTiming.update: t must be finite, got {show(t)}")
        target = np.broadcast_to(self.target_scale(separation, robot_speed, v_h), (self.n,)).astype(float)
        # the profile aims at the scale allowed after its own braking time 2/√a (the person
        # moving on at v_h meanwhile), so a steady approach never meets the hard limit
        # (the profile's lag on a target falling at r is r²/2a; the look-ahead gives r·2/√a:
        # enough for r < 4√a, 26 /s with the defaults, the approach at 1.6 m/s gives 13 /s at v_r = 0.5 m/s)
        ahead = np.maximum(np.asarray(separation, dtype=float) - self.monitor.person_speed(v_h) * self.lookahead, 0.0)
        aim = np.broadcast_to(self.target_scale(ahead, robot_speed, v_h), (self.n,)).astype(float)
        with self._lock:
            h = 0.0 if self._t is None else float(t) - self._t
            if h < 0:
                raise ValueError(f"HumanAwareTiming.update: t went back from {show(self._t)} to {show(t)}")
            self._t = float(t)
            a = self.accel
            if h > 0:
                # the fastest rate from which ticks of −a h stop exactly at the target (the
                # discrete braking curve, as TrackerGuard.speed_scale), reached by |Δσ̇| ≤ a h
                e = aim - self._sigma
                v_star = np.sign(e) * a * h * (np.sqrt(0.25 + 2.0 * np.abs(e) / (a * h * h)) - 0.5)
                self._rate += np.clip(v_star - self._rate, -a * h, a * h)
                self._sigma += self._rate * h
                low, high = self._sigma <= 0.0, self._sigma >= 1.0
                self._sigma = np.clip(self._sigma, 0.0, 1.0)
                self._rate[low | high] = 0.0
            over = self._sigma > target
            if np.any(over):       # the limit first: σ cut to σ* (σ̇ jumps), counted
                self.clipped += int(np.count_nonzero(over & (self._sigma - target > 1e-12)))
                self._sigma = np.where(over, target, self._sigma)
                self._rate = np.where(over, np.minimum(self._rate, 0.0), self._rate)
            self.target = target
            out = self._sigma.copy()
        return float(out[0]) if self.n == 1 else out


def timed_rollout(f, exp, x0, dt: float, n_steps: int, timing: HumanAwareTiming, person, speed):
    """x_{k+1} = exp(x_k, σ_k dt f(x_k)) with σ_k from ``timing`` (one robot).

    f : x → tangent vector (a CurveDS, MultiCurveDS or evaluator's ``f``)
    exp : the manifold's exp(x, v)
    person : t → (separation (m) at robot state x, person's speed toward the robot (m/s)), called
        as ``person(t, x)``
    speed : (x, f(x)) → the robot's speed at σ = 1 (m/s), e.g. the norm of the translation

    Returns (X (n_steps + 1, ...), sigma (n_steps,), t (n_steps,)).
    """
    if not (math.isfinite(dt) and dt > 0) or int(n_steps) < 1:
        raise ValueError(f"timed_rollout: dt must be positive and n_steps ≥ 1, got {show(dt)}, {show(n_steps)}")
    X = [np.asarray(x0, dtype=float)]
    sig, ts = np.empty(int(n_steps)), np.arange(int(n_steps)) * dt
    for k in range(int(n_steps)):
        x = X[-1]
        v = np.asarray(f(x))
        S, v_h = person(ts[k], x)
        sig[k] = timing.update(ts[k], S, speed(x, v), v_h)
        X.append(exp(x, sig[k] * dt * v))
    return np.stack(X), sig, ts
