"""The controller engine: eq. 1 mapping, PID behaviour, hold and bumpless resume."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.controller.engine import ControllerParams, JointController
from nodes.controller.mapping import actuator_pressures_kpa, pair_pressures_kpa
from nodes.controller.pid import JointPid, PidGains


def test_eq1_mapping_values():
    p_a, p_b = pair_pressures_kpa(np.array([0.0, 0.5, -0.5, 1.0]), 100.0, 80.0, 10.0, 250.0)
    np.testing.assert_allclose(p_a, [100, 140, 60, 180])
    np.testing.assert_allclose(p_b, [100, 60, 140, 20])
    p_a, p_b = pair_pressures_kpa(np.array([1.0]), 100.0, 200.0, 10.0, 250.0)
    assert p_a[0] == 250.0 and p_b[0] == 10.0          # clipped at both ends


def test_lab_mapping_reaches_both_limits_at_full_output():
    p_a, p_b = pair_pressures_kpa(np.array([1.0, -1.0, 0.0]), 103.4, 0.0, 6.9, 344.7, mode="lab")
    np.testing.assert_allclose(p_a, [344.7, 6.9, 103.4])
    np.testing.assert_allclose(p_b, [6.9, 344.7, 103.4])


@settings(max_examples=300, deadline=None)
@given(u=st.lists(st.floats(-1e6, 1e6), min_size=12, max_size=12),
       p_antg=st.lists(st.floats(0, 1000), min_size=12, max_size=12),
       mode=st.sampled_from(["paper", "lab"]))
def test_pressures_never_leave_the_window(arm, u, p_antg, mode):
    p = actuator_pressures_kpa(np.array(u), arm.pairs, arm.n_actuators, np.array(p_antg), 241.0,
                               arm.p_min_kpa, arm.p_max_kpa, mode)
    assert np.all(p >= arm.p_min_kpa) and np.all(p <= arm.p_max_kpa)


def test_pairs_get_act0_on_positive_output(arm):
    u = np.zeros(12)
    u[5] = 0.5
    p = actuator_pressures_kpa(u, arm.pairs, 24, arm.p_antg_kpa, 241.0, arm.p_min_kpa, arm.p_max_kpa)
    a0, a1 = arm.pairs[5]
    assert p[a0] > arm.p_antg_kpa[5] > p[a1]
    others = np.setdiff1d(np.arange(24), [a0, a1])
    np.testing.assert_allclose(p[others], np.repeat(arm.p_antg_kpa, 2)[np.argsort(arm.pairs.ravel())][others])


def _pid(n=3, kp=1.0, ki=2.0, kd=0.1, scale=1.0, speed=1.0):
    g = PidGains(np.full(n, kp), np.full(n, ki), np.full(n, kd), np.full(n, scale))
    return JointPid(g, np.full(n, speed), np.full(n, -0.3), np.full(n, 0.3))


def test_reference_step_gives_no_derivative_kick():
    pid = _pid(speed=100.0)
    pid.reset(np.zeros(3))
    pid.set_command(np.array([0.1, 0.0, 0.0]))
    u = pid.update(np.zeros(3), np.zeros(3), 0.01, 1.0)
    # P on the full step (ramp fast enough), I one step worth, no D from the reference step
    assert u[0] == pytest.approx(1.0 * 0.1 + 2.0 * 0.1 * 0.01)


def test_ramp_respects_the_speed_limit():
    pid = _pid(speed=0.2)
    pid.reset(np.zeros(3))
    pid.set_command(np.array([0.3, -0.3, 0.0]))
    for _ in range(10):
        pid.update(np.zeros(3), np.zeros(3), 0.01, 1.0)
    np.testing.assert_allclose(pid.q_ref, [0.02, -0.02, 0.0])


def test_commands_outside_the_limits_are_clamped():
    pid = _pid()
    pid.set_command(np.array([5.0, -5.0, 0.1]))
    np.testing.assert_allclose(pid.q_cmd, [0.3, -0.3, 0.1])


def test_anti_windup_bounds_the_integrator_and_recovers_fast():
    pid = _pid(kp=10.0, ki=10.0, kd=0.0, speed=100.0)
    pid.reset(np.zeros(3))
    pid.set_command(np.full(3, 0.3))
    for _ in range(2000):                      # 20 s stuck far from the reference
        u = pid.update(np.zeros(3), np.zeros(3), 0.01, 1.0)
    assert np.all(u == 1.0)
    assert np.all(np.abs(pid.integral) <= pid.i_max + 1e-12)
    # the arm arrives past the reference: the output must leave saturation at once
    u = pid.update(np.full(3, 0.35), np.zeros(3), 0.01, 1.0)
    assert np.all(u < 1.0)


def _controller(arm, **kw):
    return JointController(arm, ControllerParams(feedforward=False, **kw))


def test_first_state_starts_where_the_arm_is(arm):
    c = _controller(arm)
    q = np.linspace(-0.1, 0.1, 12)
    p = c.on_state(q, np.zeros(12), np.ones(12, bool), 0.0)
    np.testing.assert_allclose(c.pid.q_ref, q)
    # zero error -> zero output -> both sides of every pair at p_antg
    np.testing.assert_allclose(p[arm.pairs[:, 0]], arm.p_antg_kpa)
    np.testing.assert_allclose(p[arm.pairs[:, 1]], arm.p_antg_kpa)


def test_the_all_valid_step_is_the_masked_step_bit_for_bit(arm):
    """Nearly every step has every joint measured and takes the path without masks (the
    latency path); it must compute exactly what the masked path computes with an all-true
    mask, through held joints returning, a command, a backoff and the feedforward. The node's
    split (``step``, the command out, then ``finish_step``) computes the same again."""
    rng = np.random.default_rng(3)
    ff = lambda q, p_antg: 0.3 * np.sin(q)                            # noqa: E731
    fast = JointController(arm, ControllerParams(), feedforward=ff)
    slow = JointController(arm, ControllerParams(), feedforward=ff)
    slow._step_all_valid = lambda q, dq, dt: slow._step_masked(q, dq, np.ones(12, bool), dt)
    split = JointController(arm, ControllerParams(), feedforward=ff)     # the node's way
    t, paths = 0.0, set()
    for k in range(900):
        t += 1 / 120 + rng.normal(0, 1e-4)
        valid = np.ones(12, bool)
        if 200 <= k < 230:
            valid[[4, 5]] = False                     # lost, then back: the bumpless return
        if k == 100:
            for c in (fast, slow, split):
                c.set_joint_command(np.full(12, 0.08))
        q = 0.05 * np.sin(0.4 * k / 120 * np.pi + np.arange(12)) + rng.normal(0, 3e-3, 12)
        if k >= 500:
            q = q + 0.02 * np.sin(2 * np.pi * 2.0 * k / 120)              # a swing: a backoff
        dq = rng.normal(0, 0.01, 12)
        p_f, p_s = fast.on_state(q, dq, valid, t), slow.on_state(q, dq, valid, t)
        paths.add(bool(valid.all()))
        np.testing.assert_array_equal(p_f, p_s)
        np.testing.assert_array_equal(split.step(q, dq, valid, t), p_s)
        if k % 3:                          # a caller that skips it: the next step catches up
            split.finish_step()
        for name in ("u", "u_ff", "held", "q_ff_rad"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))
        np.testing.assert_array_equal(fast.pid.integral, slow.pid.integral)
        np.testing.assert_array_equal(fast.pid.q_ref, slow.pid.q_ref)
        np.testing.assert_array_equal(fast.adapt.ms, slow.adapt.ms)
        np.testing.assert_array_equal(fast.adapt.e_slow, slow.adapt.e_slow)
    split.finish_step()
    np.testing.assert_array_equal(split.adapt.factor, slow.adapt.factor)
    assert paths == {True, False} and fast.adapt.backoffs == slow.adapt.backoffs == split.adapt.backoffs >= 1


def test_invalid_joint_holds_then_resumes_without_a_bump(arm):
    c = _controller(arm)
    q = np.zeros(12)
    valid = np.ones(12, bool)
    c.on_state(q, np.zeros(12), valid, 0.0)
    c.set_joint_command(np.full(12, 0.1))
    t = 0.0
    for _ in range(50):
        t += 1 / 120
        c.on_state(q, np.zeros(12), valid, t)
    u_before = c.u.copy()
    integ_before = c.pid.integral.copy()
    lost = valid.copy()
    lost[[4, 5]] = False                        # body 2 lost: segment 2's top joints
    for _ in range(30):
        t += 1 / 120
        c.on_state(q + 0.05, np.zeros(12), lost, t)   # measurement garbage for lost joints
    assert np.all(c.u[[4, 5]] == u_before[[4, 5]]), "held joints keep their output"
    assert np.all(c.pid.integral[[4, 5]] == integ_before[[4, 5]]), "and their integrators"
    u_held = c.u.copy()
    t += 1 / 120
    c.on_state(q + 0.05, np.zeros(12), valid, t)
    # bumpless: the returning joints continue from the held output (one PID step of change)
    assert np.all(np.abs(c.u[[4, 5]] - u_held[[4, 5]]) < 0.05)


def test_no_valid_joint_means_no_output(arm):
    c = _controller(arm)
    c.on_state(np.zeros(12), np.zeros(12), np.ones(12, bool), 0.0)
    assert c.on_state(np.zeros(12), np.zeros(12), np.zeros(12, bool), 0.01) is None
    assert c.mode == "hold"


def test_stiffness_is_clamped_to_the_pressure_window(arm):
    c = _controller(arm)
    c.set_stiffness(np.full(12, 1e4))
    assert np.all(c.p_antg_kpa == arm.spec.actuation.p_max_kpa)


def test_the_gain_follows_the_co_contraction_through_the_joints_stiffness(arm):
    """Gain scheduling (issue 21): each joint's gain is the global gain times
    (K_jj(p_antg) / K_jj(p_ref)) ** 0.75 from the compliance model, within [0.1, 1]; the arm's own
    p_antg keeps the gain as set; off (exponent 0), the gain alone."""
    from nodes.controller.engine import gain_schedule
    from nodes.controller.node import joint_stiffness_at_rest

    p = ControllerParams(gain=0.8)
    k = joint_stiffness_at_rest(arm, p)
    ctl = JointController(arm, p, stiffness=k)
    np.testing.assert_allclose(ctl.gain_j, 0.8)
    ctl.set_stiffness(np.full(arm.n_joints, 14.0))
    ratio = k(np.full(arm.n_joints, 14.0)) / k(np.array(arm.p_antg_kpa, dtype=float))
    assert np.all((ratio > 0.1) & (ratio < 0.25))            # the McKibbens' stiffness ~ pressure
    np.testing.assert_allclose(ctl.gain_j, 0.8 * np.clip(ratio ** 0.75, 0.1, 1.0))
    assert np.all(ctl.gain_j < 0.8 * 0.35)
    off = JointController(arm, ControllerParams(gain=0.8, schedule_exponent=0.0), stiffness=k)
    off.set_stiffness(np.full(arm.n_joints, 14.0))
    np.testing.assert_allclose(off.gain_j, 0.8)
    # the PIDs run at it: the same error, a proportionally smaller output
    q, ok = np.zeros(arm.n_joints), np.ones(arm.n_joints, bool)
    for c in (ctl, off):
        c.on_state(q, q, ok, 0.0)
        c.set_joint_command(np.full(arm.n_joints, 0.005))
        c.on_state(q, q, ok, 0.02)
    assert np.all(np.abs(off.u) > 0)
    np.testing.assert_allclose(ctl.u / off.u, ctl.gain_j / 0.8, rtol=1e-9)
    assert gain_schedule(np.array([0.001]), np.array([1.0]), 1.0, 0.1)[0] == 0.1
    assert gain_schedule(np.array([2.0]), np.array([1.0]), 1.0, 0.1)[0] == 1.0


def test_the_feedforward_posture_is_filtered_and_keeps_up_with_the_reference(arm):
    """The gravity feedforward is computed at ``q_ff_rad`` and applies at the next step. At a
    hold it must carry the measurement's noise only through the q filter (the raw measurement
    put all of it into the output); on a moving reference it must be where the arm is at the
    next step, not the filter's lag behind."""
    rng = np.random.default_rng(0)
    c = _controller(arm)
    c.on_state(np.zeros(12), np.zeros(12), np.ones(12, bool), 0.0)
    t, seen = 0.0, []
    for _ in range(1200):
        t += 1 / 120
        c.on_state(rng.normal(0.0, 1.5e-3, 12), np.zeros(12), np.ones(12, bool), t)
        seen.append(c.q_ff_rad.copy())
    ratio = np.std(seen[600:]) / 1.5e-3
    assert 0.3 < ratio < 0.65, ratio                   # a 10 Hz first order at 120 Hz: 0.51

    c = _controller(arm)
    c.on_state(np.zeros(12), np.zeros(12), np.ones(12, bool), 0.0)
    c.set_joint_command(np.full(12, 0.3))              # q_ref ramps at the speed limit
    t, q_ff, q_f = 0.0, None, None
    miss_ff, miss_f = [], []
    for _ in range(60):
        t += 1 / 120
        q = c.pid.q_ref.copy()                         # the arm on its reference
        if q_ff is not None:                           # the last step's posture, against now
            miss_ff.append(np.abs(q_ff - q).max())
            miss_f.append(np.abs(q_f - q).max())
        c.on_state(q, np.zeros(12), np.ones(12, bool), t)
        q_ff, q_f = c.q_ff_rad.copy(), c._q_f.copy()
    # steps 20-45: every joint ramping (the fastest, at 0.7 rad/s, reaches 0.3 rad at ~51)
    assert np.mean(miss_f[20:45]) > 5e-3               # the filter alone lags, a step more
    assert np.mean(miss_ff[20:45]) < 0.05 * np.mean(miss_f[20:45]), (miss_ff[20:45], miss_f[20:45])
