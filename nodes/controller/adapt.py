"""Gain backoff on a sustained oscillation at hold: an unknown payload without knowing it.

A heavy payload lowers the arm's modes (2 kg at the tool: ~1 Hz, the middle segment swinging
tens of mrad) until the PID tuned for the bare arm no longer damps them; the paper's remedy is a
lower global gain, chosen by hand for the load. Here each joint's gain has a factor that starts
at 1 and is lowered only where the joint oscillates while its reference stands still:

- the oscillation: the joint error ``e = q_ref - q`` minus its own low-pass (``slow_hz``), its
  mean square over ``window_s`` (a first-order average), counted only for a joint whose
  error has crossed that low-pass at least twice since the average started: a swing crosses
  its mean, a slow approach (a low gain creeping in, which the high-pass alone reads as tens
  of mrad) does not. A settled arm reads 0.5-2 mrad rms (the valves' band and the mocap
  noise); a swinging one tens.
- the gate: only once every joint's reference has stood still (moved slower than
  ``still_rad_s``) for ``gate_s``. A step's own transient and a tracked path never count.
- the backoff: when the largest rms exceeds ``threshold_rad``, every joint above half of it
  has its factor multiplied by ``backoff`` (never below ``floor``), the averages restart, and
  the next backoff waits ``gate_s`` again, so the smaller gain gets its chance to damp.

The factors stay until :meth:`reset` (the controller's stop: an E-stop, a disable); a payload
does not go away by itself. Pure: time steps passed in; vectorised over the joints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import positive


def _fraction(v: float) -> str | None:
    return None if 0 < v < 1 else "must be within (0, 1)"


@dataclass(frozen=True)
class AdaptParams:
    """``[nodes.controller.params.adapt]``: the gain backoff. Times [s], angles [rad]."""

    enabled: bool = True
    # rms of a joint's oscillation (its error minus the error's low-pass) that triggers a backoff
    threshold_rad: float = field(default=0.010, metadata={"check": positive})
    slow_hz: float = field(default=0.3, metadata={"check": positive})
    window_s: float = field(default=0.8, metadata={"check": positive})
    # how long every joint's reference must have stood still before the rms counts
    gate_s: float = field(default=1.0, metadata={"check": positive})
    still_rad_s: float = field(default=0.02, metadata={"check": positive})
    backoff: float = field(default=0.7, metadata={"check": _fraction})
    floor: float = field(default=0.3, metadata={"check": _fraction})


class GainBackoff:
    """Per-joint gain factors in (0, 1], each at least ``floor`` over the joint's gain without
    it; call :meth:`update` once per control step."""

    def __init__(self, n_joints: int, params: AdaptParams) -> None:
        self.p = params
        self.factor = np.ones(n_joints)
        self.e_slow = np.zeros(n_joints)
        self.ms = np.zeros(n_joints)
        self.sign = np.zeros(n_joints)
        self.crossings = np.zeros(n_joints, dtype=int)
        self.q_ref_prev: np.ndarray | None = None
        self.still_s = 0.0
        self.backoffs = 0

    def reset(self) -> None:
        self.factor[:] = 1.0
        self._restart()

    def _restart(self) -> None:
        self._clear()
        self.q_ref_prev = None

    def _clear(self) -> None:
        self.ms[:] = 0.0
        self.crossings[:] = 0
        self.still_s = 0.0

    def update(self, e_rad: np.ndarray, q_ref_rad: np.ndarray, dt_s: float,
               schedule: np.ndarray | float = 1.0) -> np.ndarray | None:
        """One step with the joints' errors and references. When the factors change, what each
        was multiplied by (1 where it stayed; the caller keeps its integral term with it), else
        None.
        ``schedule``: the joints' gain without the factor (the global gain times the gain
        schedule), which the floor bounds together with it: a soft arm's schedule is already
        low (0.22-0.28 at 14 kPa), and so is a gain the operator lowered (the paper's 0.1)."""
        if not self.p.enabled or dt_s <= 0:
            return None
        if self.q_ref_prev is None:
            self.q_ref_prev = np.array(q_ref_rad, dtype=float)
            self.e_slow[:] = e_rad
            return None
        moving = np.max(np.abs(q_ref_rad - self.q_ref_prev)) > self.p.still_rad_s * dt_s
        self.q_ref_prev[:] = q_ref_rad
        a_slow = 1.0 - math.exp(-2.0 * math.pi * self.p.slow_hz * dt_s)
        self.e_slow += a_slow * (e_rad - self.e_slow)
        if moving:
            self._clear()
            return None
        self.still_s += dt_s
        if self.still_s < self.p.gate_s:
            return None
        fast = e_rad - self.e_slow
        self.ms += min(1.0, dt_s / self.p.window_s) * (fast * fast - self.ms)
        sign = np.sign(fast)
        self.crossings += sign * self.sign < 0
        self.sign = np.where(sign != 0, sign, self.sign)
        if self.still_s < self.p.gate_s + self.p.window_s:
            return None                  # the average has not seen a whole window yet
        # a swing crosses its mean; a slow approach (a low gain creeping in) does not
        rms = np.where(self.crossings >= 2, np.sqrt(self.ms), 0.0)
        top = float(rms.max())
        if top <= self.p.threshold_rad:
            return None
        low = np.minimum(1.0, self.p.floor / np.maximum(np.broadcast_to(schedule, rms.shape), 1e-9))
        hit = (rms >= 0.5 * top) & (self.factor > low)
        self._clear()
        if not hit.any():
            return None
        before = self.factor.copy()
        self.factor[hit] = np.maximum(self.factor[hit] * self.p.backoff, low[hit])
        self.backoffs += 1
        return self.factor / before
