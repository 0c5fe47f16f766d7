"""The bridge's safety engine: clamps that hold on the wire, refusal of non-finite commands,
watchdog transitions, the latched E-stop (also across a restart via its state file), and the
stop sequence as a ticked state machine -- all on a fake clock. The last test sends random
commands through safety, scheduler and a real pty into the bus emulator and checks the bytes."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from fakes.bank import RecordingBank
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from nodes.bridge.link import open_transport
from nodes.bridge.protocol import Malformed, Setpoint, Stop, encode_pressure, parse_line, quantize_kpa
from nodes.bridge.safety import SafetyEngine, SafetyParams, StopSequence, wire_clamp_kpa
from nodes.bridge.scheduler import Scheduler
from nodes.config import parse
from nodes.errors import ConfigError, SafetyError
from nodes.sim.bus_emulator import BusEmulator

TICK = 1.0 / 120.0


def engine(arm, **kw) -> SafetyEngine:
    return SafetyEngine.from_arm(arm, SafetyParams(**kw), now_s=0.0)


def run(eng: SafetyEngine, t0: float, t1: float, dt: float = TICK):
    """Tick from t0 to t1; returns [(t, Decision)]."""
    out = []
    t = t0
    while t <= t1 + 1e-12:
        out.append((t, eng.tick(t)))
        t += dt
    return out


def first(decisions, pred):
    return next(t for t, d in decisions if pred(d))


# --- clamps and refusal --------------------------------------------------------------------------

@settings(max_examples=200)
@given(arrays(np.float64, 24, elements=st.floats(-1e6, 1e6)))
def test_every_accepted_setpoint_is_inside_the_window_on_the_wire(arm, p):
    eng = engine(arm)
    res = eng.command(p, 0.0)
    assert res.accepted
    lo, hi = arm.p_min_kpa, arm.p_max_kpa
    assert np.all(res.p_kpa >= lo) and np.all(res.p_kpa <= hi)
    # ... and what the wire carries parses back inside it too.
    for i, v in enumerate(res.p_kpa):
        got = parse_line(encode_pressure(int(arm.addresses[i]), v)[:-1])
        assert lo[i] <= got.p_kpa <= hi[i]
    assert res.n_clamped == int(np.count_nonzero((p < lo) | (p > hi)))


def test_clamp_counts_and_values(arm):
    eng = engine(arm)
    p = np.full(24, 100.0)
    p[0], p[1] = -50.0, 1e9
    res = eng.command(p, 0.0)
    assert res.n_clamped == 2 and eng.values_clamped == 2
    assert arm.p_min_kpa[0] <= res.p_kpa[0] <= arm.p_min_kpa[0] + 0.07
    assert arm.p_max_kpa[1] - 0.07 <= res.p_kpa[1] <= arm.p_max_kpa[1]
    assert res.p_kpa[2] == pytest.approx(100.0, abs=0.035)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_commands_are_refused_whole_and_counted(arm, bad):
    eng = engine(arm)
    good = np.full(24, 80.0)
    eng.command(good, 0.0)
    p = good + 10.0
    p[17] = bad
    res = eng.command(p, 0.01)
    assert not res.accepted and "17" in res.reason and res.p_kpa is None
    assert eng.refused_nonfinite == 1
    d = eng.tick(0.02)
    assert np.allclose(d.targets_kpa, wire_clamp_kpa(good, arm.p_min_kpa, arm.p_max_kpa))


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, 24, elements=st.floats(-50.0, 400.0)),
       st.floats(0.0, 50.0), st.floats(0.08, 400.0))
def test_the_engines_wire_clamp_is_the_scalar_quantizer_on_every_actuator(arm, p, lo, span):
    """The engine rounds in wire units and clamps there (half the array operations of
    clamping first): the result is, value for value, ``protocol.quantize_kpa``."""
    lo_a = np.full(24, lo)
    lo_a[::3] = arm.p_min_kpa[::3]                       # 6.895 kPa: plain rounding crosses it
    hi_a = lo_a + span
    want = [quantize_kpa(float(x), float(a), float(b)) for x, a, b in zip(p, lo_a, hi_a, strict=True)]
    assert wire_clamp_kpa(p, lo_a, hi_a).tolist() == want
    eng = SafetyEngine(lo_a, hi_a, lo_a, now_s=0.0)
    res = eng.command(p, 0.0)
    assert res.accepted and res.p_kpa.tolist() == want
    assert res.n_clamped == int(np.count_nonzero((p < lo_a) | (p > hi_a)))


def test_limits_with_no_wire_value_between_them_are_refused_at_start():
    with pytest.raises(SafetyError, match=r"actuators \[1\]: no 0.01 psi wire value"):
        SafetyEngine(np.array([6.0, 6.90]), np.array([9.0, 6.91]), np.array([7.0, 6.9]), now_s=0.0)


def test_refused_commands_do_not_feed_the_watchdog(arm):
    """A controller spewing NaN is as dead as a silent one: hold, then safe."""
    eng = engine(arm)
    eng.command(np.full(24, 80.0), 0.0)
    nan = np.full(24, np.nan)
    modes = []
    t = 0.0
    while t < 1.2:
        eng.command(nan, t)
        modes.append((t, eng.tick(t).mode))
        t += TICK
    assert next(t for t, m in modes if m == "hold") == pytest.approx(0.2, abs=TICK)
    assert next(t for t, m in modes if m == "safe") == pytest.approx(1.0, abs=TICK)


def test_wrong_length_is_refused(arm):
    eng = engine(arm)
    assert not eng.command(np.zeros(23), 0.0).accepted and eng.refused_shape == 1


# --- watchdog ------------------------------------------------------------------------------------

def test_watchdog_run_hold_safe_vent_with_the_stop_sequence(arm):
    eng = engine(arm)
    assert eng.tick(0.0).mode == "idle" and eng.tick(0.0).targets_kpa is None
    for t in np.arange(0.0, 0.5, TICK):
        eng.command(np.full(24, 90.0), t)
        assert eng.tick(t).mode == "run"
    t_last = t
    ds = run(eng, t_last + TICK, t_last + 5.0)
    t_hold = first(ds, lambda d: d.mode == "hold")
    t_safe = first(ds, lambda d: d.mode == "safe")
    assert 0.2 <= t_hold - t_last <= 0.2 + TICK + 1e-9
    assert 1.0 <= t_safe - t_last <= 1.0 + TICK + 1e-9
    # Hold keeps sending the last setpoints; safe (vent) sends none and runs the sequence.
    assert all(d.targets_kpa is not None for t, d in ds if d.mode == "hold")
    stops = [(t, ln) for t, d in ds for ln in d.lines]
    assert [ln for _, ln in stops] == [b"bb0 9999\n", b"ex0 9999\n", b"ss0 9999\n"]
    assert stops[0][0] == t_safe
    assert stops[1][0] - stops[0][0] == pytest.approx(0.2, abs=TICK)
    assert stops[2][0] - stops[1][0] == pytest.approx(3.0, abs=TICK)
    at_safe = next(d for t, d in ds if t == t_safe)
    assert at_safe.invalidate and at_safe.targets_kpa is None and at_safe.stopping


def test_safety_times_changed_while_running_take_effect_at_the_next_tick(arm):
    """``umarm param set bridge safety.t_safe_s 0.5`` replaces the engine's params between two
    ticks (nodes/bridge/node.py: apply_params): the watchdog goes safe on the new time."""
    import dataclasses

    eng = engine(arm)
    for t in np.arange(0.0, 0.3, TICK):
        eng.command(np.full(24, 90.0), t)
        eng.tick(t)
    eng.params = dataclasses.replace(eng.params, t_hold_s=0.1, t_safe_s=0.5)
    ds = run(eng, t + TICK, t + 2.0)
    assert 0.1 <= first(ds, lambda d: d.mode == "hold") - t <= 0.1 + TICK + 1e-9
    assert 0.5 <= first(ds, lambda d: d.mode == "safe") - t <= 0.5 + TICK + 1e-9
    assert eng.next_deadline_s() >= t + 0.5


def test_fresh_command_resumes_from_hold(arm):
    eng = engine(arm)
    eng.command(np.full(24, 90.0), 0.0)
    ds = run(eng, 0.0, 0.5)
    assert ds[-1][1].mode == "hold"
    eng.command(np.full(24, 95.0), 0.5)
    d = eng.tick(0.5)
    assert d.mode == "run" and d.targets_kpa[0] == pytest.approx(95.0, abs=0.035)
    assert not d.invalidate


def test_with_rearm_reset_a_vented_arm_waits_for_an_operator(arm):
    """Field profiles (rearm = "reset"): once the watchdog vented, the commands that come back
    (the laptop's link returned) are refused -- the arm does not re-inflate by itself -- until
    an E-stop reset; then a fresh command runs again."""
    eng = engine(arm, stop_delays_s=(0.2, 0.5), rearm="reset")
    eng.command(np.full(24, 90.0), 0.0)
    run(eng, 0.0, 2.0)                                 # safe at 1.0, sequence out by 1.7
    assert eng.mode == "safe" and eng.awaiting_rearm
    r = eng.command(np.full(24, 90.0), 2.0)
    assert not r.accepted and "umarm estop --reset" in r.reason and eng.refused_rearm == 1
    assert all(d.mode == "safe" and d.targets_kpa is None for _, d in run(eng, 2.0, 2.5))
    eng.estop("reset", 2.5)
    assert eng.mode == "idle" and not eng.awaiting_rearm
    assert eng.command(np.full(24, 80.0), 2.6).accepted
    d = eng.tick(2.6)
    assert d.mode == "run" and d.targets_kpa[0] == pytest.approx(80.0, abs=0.035)


def test_after_a_vent_the_sequence_finishes_before_run_resumes(arm):
    eng = engine(arm, stop_delays_s=(0.2, 3.0))
    eng.command(np.full(24, 90.0), 0.0)
    run(eng, 0.0, 1.1)                              # safe at 1.0, bb0 sent
    eng.command(np.full(24, 60.0), 1.5)              # one command mid-sequence, then silence
    ds = run(eng, 1.5, 5.0)
    resumed = [(t, d) for t, d in ds if d.mode == "run"]
    # A controller that is back keeps commanding while the sequence runs:
    eng2 = engine(arm, stop_delays_s=(0.2, 3.0))
    eng2.command(np.full(24, 90.0), 0.0)
    run(eng2, 0.0, 1.1)
    t = 1.5
    out = []
    while t < 5.0:
        eng2.command(np.full(24, 60.0), t)
        out.append((t, eng2.tick(t)))
        t += TICK
    t_ss0 = next(t for t, d in out if b"ss0 9999\n" in d.lines)
    t_run = first(out, lambda d: d.mode == "run")
    assert t_run > t_ss0 - 1e-9 and t_run - t_ss0 <= TICK + 1e-9
    at_run = next(d for t, d in out if t == t_run)
    assert at_run.invalidate                        # everything is re-sent after the vent
    assert resumed == []                            # stale by the time the vent ends: no run


def test_hold_baseline_safe_state(arm):
    eng = engine(arm, safe_state="hold_baseline")
    eng.command(np.full(24, 200.0), 0.0)
    ds = run(eng, 0.0, 1.5)
    d = ds[-1][1]
    assert d.mode == "safe" and d.lines == ()
    for j, (a0, a1) in enumerate(arm.pairs):
        assert d.targets_kpa[a0] == pytest.approx(arm.p_antg_kpa[j], abs=0.035)
        assert d.targets_kpa[a1] == pytest.approx(arm.p_antg_kpa[j], abs=0.035)
    eng.command(np.full(24, 100.0), 1.5)
    assert eng.tick(1.5).mode == "run"


def test_vent_on_request_runs_the_sequence_before_any_setpoint(arm):
    """vent() (the bridge's link came back after T_safe): bb0 on the next tick, no setpoint
    until ss0 is out, then only a command newer than the vent resumes run, re-sending all."""
    eng = engine(arm, stop_delays_s=(0.05, 0.1))
    eng.command(np.full(24, 90.0), 0.0)
    assert eng.tick(0.0).mode == "run"
    eng.vent(0.01, "link down 1.5 s")
    assert eng.mode == "safe" and eng.vents == 1 and eng.vent_reason == "link down 1.5 s"
    d = eng.tick(0.01)
    assert d.lines == (b"bb0 9999\n",) and d.targets_kpa is None and d.invalidate
    ds = run(eng, 0.01 + TICK, 0.3)               # the last command is older than the vent
    assert all(d.targets_kpa is None and d.mode == "safe" for _, d in ds)
    assert [ln for _, d in ds for ln in d.lines] == [b"ex0 9999\n", b"ss0 9999\n"]
    eng.command(np.full(24, 70.0), 0.3)
    d = eng.tick(0.3)
    assert d.mode == "run" and d.invalidate and d.targets_kpa[0] == pytest.approx(70.0, abs=0.035)


def test_vent_ignores_the_hold_baseline_safe_state_and_keeps_an_estop(arm):
    eng = engine(arm, safe_state="hold_baseline", stop_delays_s=(0.05, 0.1))
    t = 0.0
    eng.command(np.full(24, 90.0), t)
    eng.vent(t, "link")
    out = []
    while t < 0.3:                                  # a live controller keeps commanding
        eng.command(np.full(24, 90.0), t)
        out.append((t, eng.tick(t)))
        t += TICK
    t_ss0 = next(t for t, d in out if b"ss0 9999\n" in d.lines)
    assert all(d.targets_kpa is None for t, d in out if t < t_ss0)   # no baseline while venting
    assert first(out, lambda d: d.mode == "run") >= t_ss0
    eng2 = engine(arm, stop_delays_s=(0.05, 0.1))
    eng2.estop("engage", 0.0, "test")
    run(eng2, 0.0, 0.5)
    eng2.vent(0.5, "link")
    d = eng2.tick(0.5)
    assert d.mode == "estop" and d.lines == (b"bb0 9999\n",)


def test_next_deadline_tells_the_loop_when_to_wake(arm):
    eng = engine(arm)
    assert eng.next_deadline_s() == math.inf
    eng.command(np.full(24, 90.0), 1.0)
    eng.tick(1.0)
    assert eng.next_deadline_s() == pytest.approx(1.2)
    eng.tick(1.25)
    assert eng.next_deadline_s() == pytest.approx(2.0)
    eng.tick(2.0)
    assert eng.next_deadline_s() == pytest.approx(2.2)          # ex0 due


# --- E-stop --------------------------------------------------------------------------------------

def test_estop_latches_until_an_explicit_reset(arm):
    eng = engine(arm)
    eng.command(np.full(24, 90.0), 0.0)
    eng.tick(0.0)
    eng.estop("engage", 0.1, "operator")
    d = eng.tick(0.1)
    assert d.mode == "estop" and d.lines == (b"bb0 9999\n",) and d.targets_kpa is None
    # Fresh commands (a restarted controller) are refused and counted; the latch stays.
    for t in np.arange(0.2, 10.0, 0.05):
        assert not eng.command(np.full(24, 90.0), t).accepted
        assert eng.tick(t).mode == "estop"
    assert eng.refused_estop > 100
    assert [s for _, s in eng.sequence.emitted] == ["bb0", "ex0", "ss0"]
    assert eng.gripper(70.0, 10.0) is None
    eng.estop("reset", 10.0, "operator")
    # Reset is not run: nothing is sent until a command newer than the reset arrives.
    assert eng.tick(10.01).mode == "idle" and eng.tick(10.01).targets_kpa is None
    assert eng.command(np.full(24, 90.0), 10.02).accepted
    assert eng.tick(10.02).mode == "run"


def test_estop_restarts_the_sequence_and_ignores_double_engage(arm):
    eng = engine(arm)
    eng.estop("engage", 0.0)
    eng.tick(0.0)
    eng.estop("engage", 0.1)                        # already latched: no second sequence
    assert eng.sequence.runs == 1
    with pytest.raises(SafetyError):
        eng.estop("pause", 0.2)                     # type: ignore[arg-type]


def test_estop_survives_a_bridge_restart_through_its_state_file(arm, tmp_path):
    path = tmp_path / "state" / "estop.json"
    eng = SafetyEngine.from_arm(arm, SafetyParams(estop_state_path=str(path)), now_s=0.0)
    eng.estop("engage", 0.0, "operator: test")
    assert path.exists()
    # A new bridge process: it starts latched and vents at once.
    eng2 = SafetyEngine.from_arm(arm, SafetyParams(estop_state_path=str(path)), now_s=100.0)
    assert eng2.mode == "estop" and eng2.estop_reason == "operator: test"
    assert eng2.tick(100.0).lines == (b"bb0 9999\n",)
    assert not eng2.command(np.full(24, 90.0), 100.1).accepted
    eng2.estop("reset", 101.0)
    eng3 = SafetyEngine.from_arm(arm, SafetyParams(estop_state_path=str(path)), now_s=200.0)
    assert eng3.mode == "idle" and eng3.tick(200.0).lines == ()


def test_unreadable_state_file_counts_as_latched(arm, tmp_path):
    path = tmp_path / "estop.json"
    path.write_text("{not json")
    eng = SafetyEngine.from_arm(arm, SafetyParams(estop_state_path=str(path)), now_s=0.0)
    assert eng.mode == "estop" and "unreadable" in eng.estop_reason


# --- the stop sequence ---------------------------------------------------------------------------

@pytest.mark.parametrize("delays", [(0.2, 3.0), (0.2, 5.0), (2.0, 6.0)])
def test_stop_sequence_steps_and_timing(delays):
    """The lab's three variants, as parameters; each tick returns at once."""
    seq = StopSequence(delays)
    assert not seq.active and not seq.done
    seq.start(10.0)
    emitted = []
    t = 10.0
    while seq.active:
        for ln in seq.tick(t):
            emitted.append((round(t - 10.0, 6), ln))
        t += 0.001
    assert [ln for _, ln in emitted] == [b"bb0 9999\n", b"ex0 9999\n", b"ss0 9999\n"]
    assert emitted[0][0] == 0.0
    assert emitted[1][0] == pytest.approx(delays[0], abs=0.0011)
    assert emitted[2][0] == pytest.approx(delays[0] + delays[1], abs=0.0022)
    assert seq.done


def test_stop_sequence_catches_up_after_a_late_tick():
    """A loop that stalled still emits the steps in order, never two at once early."""
    seq = StopSequence((0.2, 3.0), repeat=2)
    seq.start(0.0)
    assert seq.tick(0.0) == [b"bb0 9999\nbb0 9999\n"]
    assert seq.tick(0.19) == []
    assert seq.tick(5.0) == [b"ex0 9999\nex0 9999\n"]       # ss0 counts from when ex0 went out
    assert seq.tick(7.9) == []
    assert seq.tick(8.0) == [b"ss0 9999\nss0 9999\n"]


def test_shutdown_vents_and_reports_done(arm):
    eng = engine(arm)
    eng.command(np.full(24, 90.0), 0.0)
    eng.tick(0.0)
    eng.shutdown(0.1, "SIGTERM")
    assert not eng.stop_done
    lines = [ln for _, d in run(eng, 0.1, 3.5, 0.01) for ln in d.lines]
    assert lines == [b"bb0 9999\n", b"ex0 9999\n", b"ss0 9999\n"] and eng.stop_done
    assert not eng.command(np.full(24, 90.0), 3.6).accepted


# --- gripper and parameters ----------------------------------------------------------------------

def test_gripper_passes_through_clamped(arm):
    eng = engine(arm)
    assert eng.gripper(70.0, 0.0) == b"gg70.00 3\n"
    assert eng.gripper(200.0, 0.0) == b"gg125.00 3\n"        # the arm's open..close range
    assert eng.gripper(math.nan, 0.0) is None
    assert eng.tick(0.0).lines == (b"gg70.00 3\n", b"gg125.00 3\n")


def test_params_from_toml():
    p = parse(SafetyParams, {"t_hold_s": 0.1, "t_safe_s": 0.5, "safe_state": "hold_baseline",
                             "stop_delays_s": [0.2, 5.0]}, file="profile.toml", key="bridge.safety")
    assert p.stop_delays_s == (0.2, 5.0) and p.safe_state == "hold_baseline"
    with pytest.raises(ConfigError, match="safe_state"):
        parse(SafetyParams, {"safe_state": "float"}, file="profile.toml", key="bridge.safety")
    with pytest.raises(ConfigError, match="t_safe_s"):
        parse(SafetyParams, {"t_hold_s": 2.0}, file="profile.toml", key="bridge.safety")
    with pytest.raises(ConfigError, match="unknown key"):
        parse(SafetyParams, {"t_stop_s": 2.0}, file="profile.toml", key="bridge.safety")


# --- through the pty: nothing unsafe reaches the emulated wire -----------------------------------

def test_random_commands_never_put_an_unsafe_byte_on_the_wire(arm):
    """NaN, infinities and out-of-range values through safety + scheduler + pty: the emulator
    only ever receives valid lines within [p_min, p_max], then the stop sequence."""
    rng = np.random.default_rng(3)
    bank = RecordingBank(arm.n_actuators)
    with BusEmulator.from_arm(bank, arm) as emu:
        tr = open_transport(emu.url)
        eng = SafetyEngine.from_arm(arm, SafetyParams(stop_delays_s=(0.01, 0.01)), now_s=0.0)
        sched = Scheduler([int(a) for a in arm.addresses], tr.capacity_bytes_per_s)
        t = 0.0
        for k in range(150):
            p = rng.uniform(-100, 400, 24)
            if k % 7 == 0:
                p[rng.integers(24)] = rng.choice([np.nan, np.inf, -np.inf])
            eng.command(p, t)
            d = eng.tick(t)
            if d.invalidate:
                sched.invalidate(t)
            if d.targets_kpa is not None:
                sched.set_targets(d.targets_kpa, t)
            tr.write(sched.plan(t, tr.backlog_bytes(), urgent=d.lines,
                                setpoints=d.targets_kpa is not None).data)
            tr.service()
            t += TICK
        eng.shutdown(t)
        while not eng.stop_done:
            d = eng.tick(t)
            tr.write(sched.plan(t, tr.backlog_bytes(), urgent=d.lines, setpoints=False).data)
            t += TICK
        deadline = time.monotonic() + 10
        while tr.backlog_bytes() or emu.stats().bytes_rx < tr.bytes_written:
            tr.service()
            assert time.monotonic() < deadline
            time.sleep(0.002)
        end = time.monotonic() + 10
        while emu.stats().lines < sched.lines_sent + 3 + 1 and time.monotonic() < end:
            time.sleep(0.002)
        tr.close()
        recs = [r.line for r in emu.drain_records()]
    assert eng.refused_nonfinite > 0 and eng.values_clamped > 0
    assert recs[0] == Malformed("empty", b"")           # the transport's opening LF
    body = recs[1:]
    assert not any(isinstance(r, Malformed) for r in body)
    setpoints = [r for r in body if isinstance(r, Setpoint)]
    assert len(setpoints) == sched.lines_sent
    idx = {int(a): i for i, a in enumerate(arm.addresses)}
    for r in setpoints:
        i = idx[r.address]
        assert arm.p_min_kpa[i] <= r.p_kpa <= arm.p_max_kpa[i]
    assert [r.step for r in body if isinstance(r, Stop)] == ["bb0", "ex0", "ss0"]
    assert isinstance(body[-1], Stop)
    assert {c[1] for c in bank.calls if c[0] == "bb"} == set(range(arm.n_actuators))   # every VEMA set
