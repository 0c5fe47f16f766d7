"""The gain backoff (nodes/controller/adapt.py): it lowers only the joints that swing while
their references stand still, keeps the integral term through the change, and takes the
unknown 2 kg payload that the bare arm's gains do not hold (the harness on simulated time)."""

from __future__ import annotations

import dataclasses

import mujoco  # noqa: F401  (the harness imports the plant)
import numpy as np

from nodes.controller.adapt import AdaptParams, GainBackoff
from nodes.controller.engine import ControllerParams, JointController

DT = 1.0 / 120.0


def _feed(b: GainBackoff, amp_rad: np.ndarray, seconds: float, q_ref: np.ndarray | None = None,
          moving: bool = False, schedule: float | np.ndarray = 1.0) -> int:
    changes = 0
    q_ref = np.zeros(amp_rad.size) if q_ref is None else q_ref
    for k in range(int(seconds / DT)):
        t = k * DT
        e = amp_rad * np.sin(2 * np.pi * 1.0 * t)
        ref = q_ref + (0.1 * t if moving else 0.0)
        changes += b.update(e, ref, DT, schedule) is not None
    return changes


def test_a_swinging_joint_at_hold_is_backed_off_and_the_others_are_not():
    b = GainBackoff(4, AdaptParams())
    amp = np.array([0.0, 0.03, 0.002, 0.02])          # rad: one swings, one hunts, one is still
    assert _feed(b, amp, 2.5) == 1                    # gate (1 s) + a whole window (0.8 s)
    assert b.factor.tolist() == [1.0, 0.7, 1.0, 0.7]
    assert _feed(b, amp, 20.0) > 1
    assert b.factor[1] == b.factor[3] == AdaptParams().floor and b.factor[0] == b.factor[2] == 1.0
    b.reset()
    assert b.factor.tolist() == [1.0] * 4


def test_hunting_below_the_threshold_and_a_moving_reference_never_back_off():
    b = GainBackoff(3, AdaptParams())
    assert _feed(b, np.full(3, 0.004), 10.0) == 0      # 4 mrad: a settled soft arm's hunting
    assert _feed(b, np.full(3, 0.05), 10.0, moving=True) == 0   # a tracked path's errors
    assert b.factor.tolist() == [1.0] * 3


def test_the_floor_counts_the_gain_schedule():
    b = GainBackoff(2, AdaptParams())
    # a 14 kPa arm: the schedule is already 0.25, below the floor (0.3): nothing to take
    assert _feed(b, np.full(2, 0.05), 10.0, schedule=np.array([0.25, 1.0])) >= 1
    assert b.factor[0] == 1.0 and b.factor[1] < 1.0


def test_a_backoff_keeps_the_integral_term_so_the_held_load_does_not_drop(arm):
    p = ControllerParams(adapt=AdaptParams(threshold_rad=0.001, gate_s=0.05, window_s=0.05),
                         feedforward=False)
    ctl = JointController(arm, p)
    n = arm.n_joints
    valid = np.ones(n, dtype=bool)
    q0 = np.zeros(n)
    ctl.on_state(q0, np.zeros(n), valid, 0.0)
    seen = 0
    for k in range(1, 600):
        t = k * DT
        q = q0 - 0.01 + 0.005 * np.sin(2 * np.pi * t)   # sags 10 mrad and swings 5 mrad
        g_before = ctl.gain_j.copy()
        before_i = g_before * ctl.pid.integral
        before = ctl.adapt.backoffs
        ctl.on_state(q, np.zeros(n), valid, t)
        if ctl.adapt.backoffs > before:
            seen += 1
            # the step integrates its error at the old gain, then the change moves nothing
            want = before_i + g_before * (ctl.pid.q_ref - ctl._q_f) * DT     # the PID sees the low-passed q
            after_i = ctl.gain_j * ctl.pid.integral
            assert np.allclose(after_i, want, rtol=1e-9, atol=1e-12)
            assert not np.allclose(ctl.gain_j, g_before)
    assert seen >= 1 and ctl.adapt.factor.min() < 1.0
    ctl.stop()
    assert ctl.adapt.factor.tolist() == [1.0] * n


def test_two_kilograms_at_gain_one_settle_sooner_and_swing_less_with_the_backoff(arm):
    """Without the backoff the 2 kg arm swings. Before the feedforward's posture was filtered
    (6cc7dc8) it did not settle at all; now it settles late with 3-5 times the steady swing
    (seed 0: 5.9 s / 5.1 mm, against 4.4 s / 1.4 mm with the backoff)."""
    from nodes.bench.control import STEP_OFFSET_M, step_metrics
    from nodes.bench.harness import Harness, HarnessParams
    from nodes.sim.params import SimParams

    def step(adapt: bool) -> tuple[float | None, float, GainBackoff]:
        ctl = ControllerParams(adapt=AdaptParams(enabled=adapt))
        h = Harness(arm, ctl=ctl, sim=dataclasses.replace(SimParams(), payload_kg=2.0),
                    hp=HarnessParams(seed=0), p_antg_kpa=110.0)
        h.run(3.0)
        target = h.plant.tool_position_m() + STEP_OFFSET_M
        rec = h.run(8.0, target=lambda t: target)
        t = np.asarray(rec.t) - rec.t[0]
        err = np.linalg.norm(np.asarray(rec.p_true) - target, axis=1)
        settle, steady_mm = step_metrics(t, err, float(np.linalg.norm(STEP_OFFSET_M)))
        return settle, steady_mm, h.ctl.adapt

    settle, steady_mm, adapt = step(True)
    assert settle is not None and settle < 7.0, f"2 kg did not settle: {steady_mm:.1f} mm"
    assert steady_mm < 5.0
    assert adapt.backoffs >= 1 and adapt.factor[:4].tolist() == [1.0] * 4   # the base kept its gain
    settle_off, steady_off, _ = step(False)
    assert settle_off is None or settle_off > settle + 1.0, "without the backoff it settled as soon"
    assert steady_off > 3 * steady_mm, "without the backoff it swung no more: the test proves nothing"
