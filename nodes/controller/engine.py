"""The joint controller as a pure engine: joint state in, actuator pressures out.

Per state sample: the joints that are valid and fresh run their PID; a joint whose
measurement is invalid (its mocap body lost) holds its last output with its integrator and
ramp frozen, and on its return the integrator is re-biased so the output continues from the
held value (bumpless). If no joint is usable the engine returns None: the node publishes
nothing, so the bridge's watchdog holds and then goes to the safe state (safety invariant 5
here, invariant 2 at the bridge).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..arm.description import ArmDescription
from ..config import non_negative, positive
from .adapt import AdaptParams, GainBackoff
from .deadband import DeadbandCompensator, DeadbandParams
from .mapping import actuator_pressures_kpa
from .pid import JointPid, PidGains, clip

# The lab's gains (hardware-facts section 3), per joint of the 3-segment arm; other arms repeat
# the last segment's values. Kept here as documented defaults only: profiles set them.
LAB_KP = (0.11,) * 4 + (0.13,) * 4 + (0.20,) * 4
LAB_KI = (3.0,) * 4 + (3.0,) * 4 + (4.0,) * 4
LAB_KD = (0.0042,) * 6 + (0.003,) * 6
LAB_SCALE = (21.0, 21.0, 18.0, 18.0) + (6.0,) * 8
# Tuned on the simulated arm with the closed-loop harness (nodes/controller/harness.py; the
# search and its figures in docs/control.md): the lab's proportional and derivative gains, a
# tenth of its integral gain (the lab's integral time of ~40 ms is shorter than the loop's own
# delays and makes the on-off valves hunt), on low-passed measurements. Twice the proportional
# gain settles faster at p_antg = 110 kPa but oscillates below 55 kPa at gain 1.
TUNED_KP = LAB_KP
TUNED_KI = tuple(0.1 * k for k in LAB_KI)
TUNED_KD = LAB_KD


@dataclass(frozen=True)
class ControllerParams:
    """Parameters of the ``controller`` node (``[nodes.controller.params]`` in a profile)."""

    k_p: tuple[float, ...] = TUNED_KP
    k_i: tuple[float, ...] = TUNED_KI
    k_d: tuple[float, ...] = TUNED_KD
    scale: tuple[float, ...] = LAB_SCALE
    gain: float = field(default=1.0, metadata={"check": positive})
    mapping: Literal["paper", "lab"] = "paper"
    feedforward: bool = True
    # The gravity feedforward is recomputed at most this often [s] (0: after every state). Held
    # for 25 ms (three frames) it cost the soft arm: at 14 kPa on the harness the step settled
    # in 6.5 s at 7.1 mm against 4.7 s at 4.5 mm every frame (docs/control.md, "Issue 21,
    # 2026-12-24 (late night)"). Every frame costs 0.1-0.2 ms of Python (nodes/arm/statics.py).
    feedforward_period_s: float = field(default=0.0, metadata={"check": non_negative})
    # Payload at the tool the feedforward compensates [kg]; None: the arm description's tool mass.
    payload_kg: float | None = field(default=None, metadata={"check": lambda v: None if v is None or v >= 0
                                                               else "must be >= 0"})
    # State older than this is stale: hold (6 mocap frames at 120 Hz).
    stale_s: float = field(default=0.05, metadata={"check": positive})
    # bus/status (10 Hz) not seen for this long, once it has been: the bridge is unreachable,
    # stop commanding [s].
    bus_stale_s: float = field(default=0.5, metadata={"check": positive})
    # Command only once a bus/status has said the bridge takes commands (idle or run): a
    # controller (re)started while the bridge is E-stopped or vented stays quiet.
    wait_for_bridge: bool = True
    # Longest control step integrated at once; a longer gap (a hiccup) counts as this much.
    max_dt_s: float = field(default=0.05, metadata={"check": positive})
    status_hz: float = field(default=30.0, metadata={"check": positive})
    # First-order low-pass filters on the measured angles (for the P term) and velocities (for
    # the D term) [Hz]; 0 = off. Mocap noise (~1.4 mrad per joint) through the D term makes the
    # setpoints jitter by more than the VEMA valves' deadband, so the valves chatter and waste air.
    deadband: DeadbandParams = DeadbandParams(enabled=False)
    # Where gravity is in the base frame for the feedforward: "fixed" -- the arm file's mount;
    # "measured" -- the base's orientation on state/base (the imu node: a wearable rig), the
    # fixed mount again while that is missing or older than base_stale_s.
    base_orientation: Literal["fixed", "measured"] = "fixed"
    # The fixed mount's orientation (rpy, rad) when it is not the arm file's: the inchworm on
    # the floor (0, -pi/2, 0), whose arm file describes the ceiling. None: the arm file's.
    mount_rpy_rad: tuple[float, float, float] | None = None
    base_stale_s: float = field(default=0.1, metadata={"check": positive})
    # Gain scheduling on the co-contraction (issue 21; the paper: a softer arm needs a lower
    # gain): each joint's gain times (K_jj(p_antg) / K_jj(p_ref)) ** schedule_exponent, K the
    # model's joint stiffness at rest (nodes/arm/compliance.py), p_ref the arm file's p_antg,
    # never below schedule_min nor above 1. 0 = off (the gain alone, as the paper ran it). At
    # 14 kPa, gain 1: 0.5 left 0.5 kg unstable, 1.0 settled in 7.8 s, 0.75 in 2.0 s (0 kg) and
    # 6.3 s (0.5 kg) (docs/control.md).
    schedule_exponent: float = field(default=0.75, metadata={"check": lambda v: None if 0 <= v <= 2 else
                                                             "must be within 0-2"})
    schedule_min: float = field(default=0.1, metadata={"check": lambda v: None if 0 < v <= 1 else
                                                       "must be within (0, 1]"})
    # Per-joint gain backoff on a sustained oscillation at hold (adapt.py): a payload the
    # profile does not know (2 kg at gain 1 swings the middle segment at ~1 Hz) without it.
    adapt: AdaptParams = AdaptParams()
    q_cutoff_hz: float = field(default=10.0, metadata={"check": lambda v: None if v >= 0 else "must be >= 0"})
    dq_cutoff_hz: float = field(default=6.0, metadata={"check": lambda v: None if v >= 0 else "must be >= 0"})


def _per_joint(values: tuple[float, ...], n: int, name: str) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    if v.size == n:
        return v
    if v.size == 1:
        return np.full(n, v[0])
    if v.size == 12 and n % 4 == 0:   # lab defaults: repeat the last segment's values
        segs = [v[4 * s: 4 * s + 4] for s in range(3)]
        return np.concatenate([segs[min(s, 2)] for s in range(n // 4)])
    raise ValueError(f"{name} has {v.size} values; the arm has {n} joints (give {n} or 1)")


def gain_schedule(k_now: np.ndarray, k_ref: np.ndarray, exponent: float, s_min: float) -> np.ndarray:
    """Per-joint gain factors from the joints' stiffness now and at the reference
    co-contraction: (k_now / k_ref) ** exponent, within [s_min, 1]."""
    ratio = np.asarray(k_now, dtype=float) / np.maximum(np.asarray(k_ref, dtype=float), 1e-12)
    return np.clip(np.maximum(ratio, 0.0) ** exponent, s_min, 1.0)


class JointController:
    """12 PIDs, the antagonistic mapping and an optional feedforward, with hold logic."""

    def __init__(self, arm: ArmDescription, params: ControllerParams,
                 feedforward: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                 stiffness: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        """``stiffness(p_antg_kpa per joint) -> K_jj`` [N m/rad] per joint: the gain schedule's
        model (None: no schedule)."""
        n = arm.n_joints
        self.arm = arm
        self.p = params
        gains = PidGains(*(_per_joint(getattr(params, k), n, k) for k in ("k_p", "k_i", "k_d", "scale")))
        self.pid = JointPid(gains, arm.speed_limit_rad_s, arm.q_min_rad, arm.q_max_rad)
        self.gain = params.gain
        self.p_antg_kpa = np.array(arm.p_antg_kpa, dtype=float)
        self.stiffness_fn = stiffness
        self._k_ref = None if stiffness is None else stiffness(self.p_antg_kpa)
        self.schedule = np.ones(n)
        self.adapt = GainBackoff(n, params.adapt)
        self._adapt_pending: tuple[np.ndarray, np.ndarray, float, np.ndarray] | None = None
        self.k_p_kpa = arm.spec.actuation.k_p_kpa
        self.feedforward_fn = feedforward
        self.feedforward_on = params.feedforward and feedforward is not None
        self.mode: Literal["idle", "run", "hold"] = "idle"
        self.t_last_s: float | None = None
        self.held = np.zeros(n, dtype=bool)
        self.u = np.zeros(n)
        self.u_ff = np.zeros(n)
        self.p_kpa: np.ndarray | None = None
        self.have_command = False
        self._q_f: np.ndarray | None = None
        self._dq_f = np.zeros(n)
        # the feedforward's posture (feedforward_posture) and the reference it saw last [rad]
        self.q_ff_rad = np.zeros(n)
        self._q_ref_prev = np.zeros(n)
        db = params.deadband.deadband_kpa
        db = arm.spec.actuation.valve_deadband_kpa if db is None else db
        self.deadband = (DeadbandCompensator(arm.pairs, arm.n_actuators, db, arm.p_min_kpa, arm.p_max_kpa,
                                             params.deadband)
                         if params.deadband.enabled and db > 0 else None)
        self.t_now_s = 0.0

    def set_params(self, params: ControllerParams) -> None:
        """Live parameters (umarm param set): gains, the global gain, the feedforward switch,
        filters and times, from the next step on. Raises ValueError for per-joint lists of the
        wrong size; the mapping, payload, deadband and mount need a restart (the node says so)."""
        n = self.arm.n_joints
        gains = PidGains(*(_per_joint(getattr(params, k), n, k) for k in ("k_p", "k_i", "k_d", "scale")))
        self.pid.set_gains(gains)
        self.gain = params.gain
        self.feedforward_on = params.feedforward and self.feedforward_fn is not None
        self.p = params
        self.adapt.p = params.adapt
        self._reschedule()

    def _reschedule(self) -> None:
        if self.stiffness_fn is None or self.p.schedule_exponent == 0:
            self.schedule = np.ones(self.arm.n_joints)
        else:
            self.schedule = gain_schedule(self.stiffness_fn(self.p_antg_kpa), self._k_ref,
                                          self.p.schedule_exponent, self.p.schedule_min)

    @property
    def gain_j(self) -> np.ndarray:
        """The gain each joint's PID runs at: the global gain times its schedule and its
        backoff factor."""
        return self.gain * self.schedule * self.adapt.factor

    def _filter(self, q: np.ndarray, dq: np.ndarray, valid: np.ndarray,
                dt: float, every: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``every``: every joint is valid (the caller knows: no mask)."""
        if self._q_f is None or dt <= 0:
            self._q_f = np.array(q, dtype=float)
            self._dq_f = np.array(dq, dtype=float)
            return self._q_f.copy(), self._dq_f.copy()
        for cutoff, state, x in ((self.p.q_cutoff_hz, self._q_f, q), (self.p.dq_cutoff_hz, self._dq_f, dq)):
            a = 1.0 - np.exp(-2 * np.pi * cutoff * dt) if cutoff > 0 else 1.0
            if every:
                state += a * (x - state)
            else:
                state[:] = np.where(valid, state + a * (x - state), state)
        return self._q_f.copy(), self._dq_f.copy()

    # --- inputs ----------------------------------------------------------------------------
    def set_joint_command(self, q_cmd_rad: np.ndarray) -> None:
        self.pid.set_command(q_cmd_rad)
        self.have_command = True

    def set_stiffness(self, p_antg_kpa: np.ndarray) -> None:
        lo = np.maximum(self.arm.p_min_kpa[self.arm.pairs[:, 0]], self.arm.p_min_kpa[self.arm.pairs[:, 1]])
        hi = np.minimum(self.arm.p_max_kpa[self.arm.pairs[:, 0]], self.arm.p_max_kpa[self.arm.pairs[:, 1]])
        self.p_antg_kpa = np.clip(np.asarray(p_antg_kpa, dtype=float), lo, hi)
        self._reschedule()

    def set_gain(self, gain: float) -> None:
        self.gain = float(gain)

    def stop(self) -> None:
        """E-stop or disable: forget the loop; the next valid state restarts it bumplessly."""
        self.mode = "idle"
        self.t_last_s = None
        self._adapt_pending = None
        self.adapt.reset()
        if self.deadband is not None:
            self.deadband.reset()

    # --- the step --------------------------------------------------------------------------
    def on_state(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, valid: np.ndarray,
                 t_meas_s: float) -> np.ndarray | None:
        """One control step at measurement time ``t_meas_s``; pressures [kPa] or None (hold)."""
        p_kpa = self.step(q_rad, dq_rad_s, valid, t_meas_s)
        self.finish_step()
        return p_kpa

    def step(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, valid: np.ndarray,
             t_meas_s: float) -> np.ndarray | None:
        """:meth:`on_state` up to the pressures; the gain backoff's update, which changes only
        the next step's gains, waits for :meth:`finish_step` (the node calls it once the
        command is out: it is off the latency path) or runs at the next step's start."""
        self.finish_step()
        valid = np.asarray(valid, dtype=bool)
        self.t_now_s = t_meas_s
        if not valid.any():
            self.mode = "hold" if self.mode != "idle" else "idle"
            self.held[:] = True
            return None
        if self.mode == "idle" or self.t_last_s is None:
            # start where the arm is: reference = measurement, so enabling moves nothing
            self._q_f = None
            self._filter(q_rad, dq_rad_s, valid, 0.0)
            self.pid.reset(np.where(valid, q_rad, 0.0))
            if not self.have_command:
                self.pid.q_cmd[:] = self.pid.q_ref
            self.t_last_s = t_meas_s
            self.mode = "run"
            self.held[:] = ~valid
            u_ff = self._ff(q_rad, valid)
            self.pid.bias_integrator(np.zeros_like(u_ff), self.gain_j)
            self.u = np.clip(u_ff, -1, 1)
            self._q_ref_prev = self.pid.q_ref.copy()
            self.q_ff_rad = np.where(valid, q_rad, self.pid.q_ref)
            return self._pressures()
        dt = min(max(t_meas_s - self.t_last_s, 0.0), self.p.max_dt_s)
        self.t_last_s = t_meas_s
        self.mode = "run"
        every = bool(valid.all())
        q_rad, dq_rad_s = self._filter(q_rad, dq_rad_s, valid, dt, every)
        if every:
            return self._step_all_valid(q_rad, dq_rad_s, dt)
        return self._step_masked(q_rad, dq_rad_s, valid, dt)

    def _step_masked(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, valid: np.ndarray,
                     dt: float) -> np.ndarray:
        u_prev = self.u.copy()
        integ_prev = self.pid.integral.copy()
        qref_prev = self.pid.q_ref.copy()
        u_ff = self._ff(q_rad, valid)
        q_use = np.where(valid, q_rad, self.pid.q_ref)
        dq_use = np.where(valid, dq_rad_s, 0.0)
        returning = self.held & valid
        if returning.any():
            self._rebias_returning(returning, q_use, dq_use, u_prev, u_ff)
        u = self.pid.update(q_use, dq_use, dt, self.gain_j, bias=u_ff)
        # joints without a measurement keep their output, integrator and reference
        self.pid.integral = np.where(valid, self.pid.integral, integ_prev)
        self.pid.q_ref = np.where(valid, self.pid.q_ref, qref_prev)
        self.u = np.where(valid, u, u_prev)
        self.u_ff = u_ff
        self.held = ~valid
        self._queue_backoff(np.where(valid, self.pid.q_ref - q_use, 0.0), dt)
        self._feedforward_posture(q_use, dt)
        return self._pressures()

    def _step_all_valid(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, dt: float) -> np.ndarray:
        """:meth:`on_state` when every joint is measured (nearly every step): the same
        arithmetic without the masks that keep unmeasured joints, which cost a dozen array
        operations on the latency path."""
        u_ff = self._ff(q_rad, None)
        if self.held.any():
            self._rebias_returning(self.held, q_rad, dq_rad_s, self.u, u_ff)
        self.u = self.pid.update(q_rad, dq_rad_s, dt, self.gain_j, bias=u_ff).copy()
        self.u_ff = u_ff
        self.held = np.zeros(self.arm.n_joints, dtype=bool)
        self._queue_backoff(self.pid.q_ref - q_rad, dt)
        self._feedforward_posture(q_rad, dt)
        return self._pressures()

    def _feedforward_posture(self, q_f_rad: np.ndarray, dt: float) -> None:
        """Where the next feedforward is computed (it applies from the next step): the
        low-passed joints, not the raw measurement, which put Motive's noise unfiltered into the
        output and the valves (docs/control.md); moved on along the reference's motion, which
        has no noise, by the filter's lag and the step, so a tracked path's feedforward is not
        late either."""
        self._q_ref_prev, moved = self.pid.q_ref.copy(), self.pid.q_ref - self._q_ref_prev
        if self.p.q_cutoff_hz > 0 and dt > 0:
            # the filter's lag on a ramp, in steps: 1 / (exp(w dt) - 1) (1 / (w dt) continuous)
            lag_steps = 1.0 / math.expm1(2 * math.pi * self.p.q_cutoff_hz * dt)
            self.q_ff_rad = q_f_rad + moved * (lag_steps + 1.0)
        else:
            self.q_ff_rad = q_f_rad + moved

    def _rebias_returning(self, returning: np.ndarray, q_rad: np.ndarray, dq_rad_s: np.ndarray,
                          u_held: np.ndarray, u_ff: np.ndarray) -> None:
        """Bumpless: the ``returning`` joints' PIDs continue from their held output at the
        current error (their integrators set so)."""
        e = self.pid.q_ref - q_rad
        k = self.gain_j * self.pid.g.scale
        want = u_held - u_ff
        with np.errstate(divide="ignore", invalid="ignore"):
            i_new = (want / k - self.pid.g.k_p * e + self.pid.g.k_d * dq_rad_s) / self.pid.g.k_i
        self.pid.integral = np.where(returning & np.isfinite(i_new), i_new, self.pid.integral)

    def _queue_backoff(self, e_rad: np.ndarray, dt: float) -> None:
        # the reference as it is now, not as the next step's ramp leaves it in place
        self._adapt_pending = (e_rad, self.pid.q_ref.copy(), dt, self.gain * self.schedule)

    def finish_step(self) -> None:
        """The gain backoff's update for the last step, if it has not run yet."""
        if self._adapt_pending is None:
            return
        e_rad, q_ref, dt, schedule = self._adapt_pending
        self._adapt_pending = None
        changed = self.adapt.update(e_rad, q_ref, dt, schedule)
        if changed is not None:
            # the integral term holds the load: keep gain x k_i x integral through the change
            self.pid.integral = clip(self.pid.integral / changed, -self.pid.i_max, self.pid.i_max)

    def mark_stale(self) -> None:
        """No state for longer than ``stale_s``: hold everything (the node stops publishing)."""
        if self.mode == "run":
            self.mode = "hold"
            self.held[:] = True

    def _ff(self, q_rad: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
        """``valid`` None: every joint is measured."""
        if not self.feedforward_on or self.feedforward_fn is None:
            return np.zeros(self.arm.n_joints)
        q = q_rad if valid is None else np.where(valid, q_rad, self.pid.q_ref)
        return clip(self.feedforward_fn(q, self.p_antg_kpa), -1.0, 1.0)

    def _pressures(self) -> np.ndarray:
        p = actuator_pressures_kpa(
            self.u, self.arm.pairs, self.arm.n_actuators, self.p_antg_kpa, self.k_p_kpa,
            self.arm.p_min_kpa, self.arm.p_max_kpa, self.p.mapping)
        self.p_desired_kpa = p
        self.p_kpa = self.deadband.apply(p, self.t_now_s) if self.deadband is not None else p
        return self.p_kpa
