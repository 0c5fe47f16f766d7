"""The bus scheduler: byte budget from the link, priorities (changed first, largest then
oldest), deadband, round-robin refresh, the staleness bound, fairness under overload and the
statistics it reports. Pure: every test drives a fake clock."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.bridge.protocol import (
    PSI_KPA,
    ExtensionParams,
    encode_gripper,
    encode_pressure,
    encode_stop,
    parse_line,
)
from nodes.bridge.scheduler import ExtensionPoller, Scheduler, SchedulerParams
from nodes.config import parse
from nodes.errors import ConfigError

C_115200 = 11520.0          # bytes/s, 8N1
T = 1.0 / 120.0


def addrs(arm):
    return [int(a) for a in arm.addresses]


def warm(s: Scheduler, p: np.ndarray, t: float, cycles: int = 40) -> float:
    """Plan until every actuator has been sent ``p`` once; returns the time reached."""
    s.set_targets(p, t)
    for _ in range(cycles):
        s.plan(t)
        t += T
    assert np.array_equal(s.stats(t).p_sent_kpa, p)
    return t


def sent_indices(plan) -> list[int]:
    return [i for i, _ in plan.lines]


def test_budget_follows_the_baud_rate(arm):
    """0.9 x 11520 B/s x 1/120 s = 86 bytes: 7 eleven-byte lines, and the bytes are real lines."""
    s = Scheduler(addrs(arm), C_115200)
    s.set_targets(np.full(24, 103.4), 0.0)
    plan = s.plan(0.0)
    assert plan.budget_bytes == 86
    assert len(plan.lines) == 7 and len(plan.data) == 77
    lines = plan.data.split(b"\n")[:-1]
    assert [parse_line(x).address for x in lines] == addrs(arm)[:7]
    # The same instant again: the 77 bytes are still queued, nothing more fits.
    assert s.plan(0.0).lines == ()
    # One tick later the queue has drained: 86 more, plus the 9 bytes the first plan could
    # not use (carried over, at most one line's worth): 8 lines.
    assert len(s.plan(T).lines) == 8


def test_measured_backlog_shrinks_the_budget(arm):
    s = Scheduler(addrs(arm), C_115200)
    s.set_targets(np.full(24, 103.4), 0.0)
    assert s.plan(0.0, backlog_bytes=80).lines == ()      # the OS still holds 80 bytes
    assert len(s.plan(T, backlog_bytes=40).lines) == 4    # 86 - 40 = 46 bytes: 4 lines


def test_planned_rate_stays_within_fill_however_often_it_plans(arm):
    """Planning at 1 kHz instead of 120 Hz must not push more than fill x capacity."""
    s = Scheduler(addrs(arm), C_115200)
    t = 0.0
    rng = np.random.default_rng(1)
    nbytes = 0
    for _ in range(2000):
        s.set_targets(rng.uniform(10, 200, 24), t)
        nbytes += len(s.plan(t).data)
        t += 0.001
    assert nbytes / t <= 0.9 * C_115200 + 86 / t
    assert s.stats(t).utilisation == pytest.approx(0.9, abs=0.02)


def test_changed_first_largest_change_then_oldest(arm):
    s = Scheduler(addrs(arm), C_115200)
    p = np.full(24, 100.0)
    t = warm(s, p, 0.0)
    q = p.copy()
    q[5] += 10.0
    s.set_targets(q, t)                         # 5 changes first
    q = q.copy()
    q[9] += 10.0                                # 9 changes by as much, later
    q[2] += 20.0                                # 2 changes most
    s.set_targets(q, t + 0.001)
    plan = s.plan(t + 0.002)
    assert sent_indices(plan)[:3] == [2, 5, 9]


def test_deadband_holds_back_small_changes_until_the_refresh(arm):
    s = Scheduler(addrs(arm), C_115200, SchedulerParams(deadband_kpa=0.5, refresh_s=0.1))
    p = np.full(24, 100.0)
    t = warm(s, p, 0.0)
    q = p.copy()
    q[3] += 0.4
    q[7] += 0.6
    s.set_targets(q, t)
    age3 = s.age_s(t)[3]
    plan = s.plan(t)
    assert sent_indices(plan)[0] == 7            # the change beyond the deadband goes first
    # The 0.4 kPa change is no change: it goes out only with actuator 3's refresh.
    while 3 not in sent_indices(plan):
        t += T
        age3 = s.age_s(t)[3]
        plan = s.plan(t)
    assert age3 >= 0.1
    assert s.p_sent_kpa[3] == pytest.approx(100.4)


def test_round_robin_refresh_reaches_every_actuator(arm):
    """No changes at all: each actuator is still re-sent every refresh_s (plus a tick)."""
    prm = SchedulerParams(refresh_s=0.1)
    s = Scheduler(addrs(arm), C_115200, prm)
    t = warm(s, np.full(24, 50.0), 0.0)
    last = np.full(24, t)
    worst = 0.0
    for _ in range(600):
        for i in sent_indices(s.plan(t)):
            worst = max(worst, t - last[i])
            last[i] = t
        t += T
    assert prm.refresh_s <= worst <= prm.refresh_s + 2 * T
    # 24 lines every ~0.1 s: about a quarter of the wire.
    assert 0.15 < s.stats(t).utilisation < 0.35


def test_superseded_changes_are_counted_as_dropped(arm):
    s = Scheduler(addrs(arm), C_115200)
    p = np.full(24, 100.0)
    t = warm(s, p, 0.0)
    s.set_targets(p + 5.0, t)
    s.set_targets(p + 6.0, t + 0.001)            # 24 changes replaced before any was sent
    assert s.stats(t).lines_dropped == 24
    s.set_targets(p + 6.0, t + 0.002)            # the same targets again: nothing superseded
    assert s.stats(t).lines_dropped == 24


def test_urgent_first_tail_last_and_setpoints_off(arm):
    s = Scheduler(addrs(arm), C_115200)
    s.set_targets(np.full(24, 100.0), 0.0)
    stop = encode_stop("bb0")
    grip = encode_gripper(3, 70.0)
    plan = s.plan(0.0, urgent=[stop, grip], tail=[b"qt90 9998\n"], tail_reserve_bytes=15)
    assert plan.data.startswith(stop + grip) and plan.data.endswith(b"qt90 9998\n")
    # 86 - 19 (urgent) - 10 (tail) - 15 (reply window) = 42 bytes: 3 setpoint lines.
    assert len(plan.lines) == 3
    only = s.plan(1.0, urgent=[encode_stop("ex0")], setpoints=False)
    assert only.data == b"ex0 9999\n" and only.lines == ()


def test_invalidate_resends_everything_first(arm):
    s = Scheduler(addrs(arm), C_115200)
    p = np.full(24, 100.0)
    t = warm(s, p, 0.0)
    s.invalidate(t)
    seen: set[int] = set()
    for _ in range(4):
        seen.update(sent_indices(s.plan(t)))
        t += T
    assert seen == set(range(24))                # all 24 in 4 plans of 7, despite no change


def test_nothing_is_sent_without_a_target(arm):
    s = Scheduler(addrs(arm), C_115200)
    assert s.plan(0.0).data == b""
    s.set_targets(np.full(24, 100.0), 0.0)
    s.forget_targets()
    assert s.plan(1.0).data == b""


def test_targets_must_be_finite_and_complete(arm):
    s = Scheduler(addrs(arm), C_115200)
    with pytest.raises(ValueError):
        s.set_targets(np.full(23, 100.0), 0.0)
    bad = np.full(24, 100.0)
    bad[4] = np.nan
    with pytest.raises(ValueError):
        s.set_targets(bad, 0.0)


def staleness_bound(prm: SchedulerParams, n: int, line_bytes: int, capacity: float, tick_s: float) -> float:
    th = max(tick_s, prm.horizon_s)
    return prm.max_age_s + (n + 1) * line_bytes / (prm.fill * capacity) + 2 * th


@settings(max_examples=25, deadline=None)
@given(capacity=st.sampled_from([C_115200, 5760.0, 2000.0, 1200.0]),
       tick_s=st.sampled_from([1 / 500, 1 / 120, 1 / 60]),
       load=st.floats(0.0, 1.0), seed=st.integers(0, 2**31 - 1))
def test_every_actuator_is_resent_within_the_documented_bound(arm, capacity, tick_s, load, seed):
    """Whatever changes, however much: age never exceeds the bound in the module docstring."""
    prm = SchedulerParams()
    s = Scheduler(addrs(arm), capacity, prm)
    rng = np.random.default_rng(seed)
    p = rng.uniform(10, 250, 24)
    t = 0.0
    s.set_targets(p, t)
    bound = staleness_bound(prm, 24, 11, capacity, tick_s)
    worst = 0.0
    for _ in range(int(2.0 / tick_s)):
        moving = rng.random(24) < load
        p = np.where(moving, np.clip(p + rng.normal(0, 20, 24), 7, 275), p)
        s.set_targets(p, t)
        s.plan(t)
        if t > bound:                            # after every actuator's first send
            worst = max(worst, float(s.age_s(t).max()))
        t += tick_s
    assert worst <= bound


def test_overload_is_shared_fairly_and_error_stays_bounded(arm):
    """Workload (b) of the bus benchmark: 24 sinusoids of 30 kPa at 0.5 Hz, 120 Hz commands,
    more than the wire carries. Every actuator gets its share, and the pressure error is at
    most the slope times the time the wire needs for one round of all 24."""
    s = Scheduler(addrs(arm), C_115200)
    phase = np.arange(24) * 2 * np.pi / 24
    amp, f = 30.0, 0.5
    sent_count = np.zeros(24, dtype=int)
    err_max = 0.0
    t = 0.0
    for _ in range(1200):                        # 10 s
        target = 120.0 + amp * np.sin(2 * np.pi * f * t + phase)
        s.set_targets(target, t)
        for i in sent_indices(s.plan(t)):
            sent_count[i] += 1
        if t > 1.0:
            err_max = max(err_max, float(np.max(np.abs(target - s.p_sent_kpa))))
        t += T
    assert sent_count.max() - sent_count.min() <= 0.1 * sent_count.mean()
    slope = amp * 2 * np.pi * f                  # kPa/s
    round_s = 24 * 11 / (0.9 * C_115200)         # one round of all lines on the wire
    assert err_max <= slope * (round_s + 2 * T)
    st_ = s.stats(t)
    assert st_.lines_dropped > 0 and 0.85 <= st_.utilisation <= 0.91


def test_uneven_load_sends_the_movers_every_cycle(arm):
    """Workload (a): 4 actuators following 10 kPa at 1 Hz, 20 holding with noise below the
    deadband. The movers go out in every plan and first; the wire stays well under capacity."""
    prm = SchedulerParams()
    s = Scheduler(addrs(arm), C_115200, prm)
    rng = np.random.default_rng(7)
    base = np.full(24, 100.0)
    movers = [0, 5, 11, 17]
    t = 0.0
    missed = 0
    for k in range(1200):
        target = base + rng.uniform(-0.2, 0.2, 24)
        target[movers] = 100.0 + 10.0 * np.sin(2 * np.pi * t + np.arange(4))
        s.set_targets(target, t)
        plan = s.plan(t)
        if k > 60:
            changed = [i for i in movers if abs(target[i] - s.p_sent_kpa[i]) > prm.deadband_kpa]
            missed += len(changed)
        t += T
    assert missed == 0
    assert s.stats(t).utilisation < 0.6
    assert plan is not None


def test_stats_window(arm):
    s = Scheduler(addrs(arm), C_115200, SchedulerParams(stats_window_s=1.0))
    s.set_targets(np.full(24, 100.0), 0.0)
    total = 0
    t = 0.0
    for _ in range(240):
        total += len(s.plan(t).data)
        t += T
    st_ = s.stats(t - T)
    assert st_.lines_sent * 11 == s.bytes_sent == total
    assert st_.bytes_per_s == pytest.approx(st_.utilisation * C_115200)
    assert st_.age_p99_s <= st_.age_max_s + 1e-12 or st_.age_p99_s <= SchedulerParams().refresh_s + 2 * T
    assert st_.age_s.shape == (24,) and np.all(st_.age_s >= 0)


def test_lines_are_the_protocol_encoding(arm):
    s = Scheduler(addrs(arm), C_115200)
    p = np.linspace(7.0, 275.0, 24)
    s.set_targets(p, 0.0)
    plan = s.plan(0.0)
    assert plan.data == b"".join(encode_pressure(addrs(arm)[i], v) for i, v in plan.lines)


def test_params_from_toml_reject_unknown_keys():
    prm = parse(SchedulerParams, {"deadband_kpa": 1.0, "refresh_s": 0.2}, file="profile.toml",
                key="bridge.scheduler")
    assert prm.deadband_kpa == 1.0 and prm.max_age_s == 0.25
    with pytest.raises(ConfigError, match="bridge.scheduler.dead_band"):
        parse(SchedulerParams, {"dead_band": 1.0}, file="profile.toml", key="bridge.scheduler")
    with pytest.raises(ConfigError, match="fill"):
        parse(SchedulerParams, {"fill": 1.5}, file="profile.toml", key="bridge.scheduler")


def test_staleness_bound_examples_in_the_docstring():
    prm = SchedulerParams()
    assert staleness_bound(prm, 24, 11, C_115200, T) == pytest.approx(0.29, abs=0.005)
    assert staleness_bound(prm, 24, 11, 2000.0, T) == pytest.approx(0.42, abs=0.005)
    assert math.isfinite(staleness_bound(prm, 24, 11, 2000.0, 1 / 500))


# --- extension polling ---------------------------------------------------------------------------

def test_poller_is_silent_with_the_extensions_off(arm):
    poll = ExtensionPoller(ExtensionParams(), addrs(arm), C_115200)
    assert poll.request(0.0) == ([], 0) and poll.next_due_s() == math.inf


def test_poller_one_request_at_a_time_with_timeouts(arm):
    ext = ExtensionParams(tank=True, supply_address=91, readback=True)
    poll = ExtensionPoller(ext, addrs(arm), C_115200)
    tail, reserve = poll.request(0.0)
    assert tail == [b"qt90 9998\n"] and reserve == 15 + 12      # reply line + 1 ms of 11520 B/s
    poll.sent(0.001)
    assert poll.request(0.002) == ([], 0)                       # still waiting for the reply
    assert poll.feed(b"rt87.02 90\n", 0.0025)[0].subject == 90
    assert poll.tank[90].value == pytest.approx(600.0, abs=0.04)
    assert poll.request(0.003)[0] == [b"qp74 9998\n"]           # tank sensors not due yet
    poll.sent(0.004)
    assert poll.request(0.0089) == ([], 0)
    assert poll.request(0.0091)[0] == []                        # readback not due for 50 ms
    assert poll.timeouts == 1
    assert poll.request(0.25)[0] == [b"qt91 9998\n"]            # the supply sensor, 0.25 s on
    poll.sent(0.251)
    assert poll.feed(b"rt1.00 90\nrt80.00 91\n", 0.252) and poll.unexpected == 1
    assert poll.tank[91].value == pytest.approx(80 * PSI_KPA)


def test_poller_round_robin_over_encoders_in_radians(arm):
    ext = ExtensionParams(encoders=True, encoder_addresses=(101, 102, 103), encoder_period_s=0.01)
    poll = ExtensionPoller(ext, addrs(arm), C_115200)
    got = []
    t = 0.0
    for _ in range(6):
        tail, _ = poll.request(t)
        got += tail
        poll.sent(t)
        subject = int(tail[0].split(b" ")[0][2:])
        poll.feed(b"re-5.73 %d\n" % subject, t + 0.001)
        t += 0.01
    assert got == [b"qe101 9998\n", b"qe102 9998\n", b"qe103 9998\n"] * 2
    assert poll.joint[2].value == pytest.approx(-0.1, abs=1e-4)


def _uneven_on_ble(arm, share: float) -> tuple[float, float]:
    """Workload (a) on a 2000 B/s BLE link with the BLE profile's scheduler: (worst mover error
    [kPa], worst holder age [s]) over 5 s after the first."""
    prm = SchedulerParams(max_age_s=1.0, refresh_s=0.5, refresh_share=share)
    s = Scheduler(addrs(arm), 2000.0, prm)
    rng = np.random.default_rng(0)
    movers = [0, 6, 12, 18]
    holders = [i for i in range(24) if i not in movers]
    err = age = 0.0
    t = 0.0
    for _ in range(720):
        target = 100.0 + rng.uniform(-0.2, 0.2, 24)
        target[movers] = 120.0 + 10.0 * np.sin(2 * np.pi * t + np.arange(4) * np.pi / 2)
        s.set_targets(target, t)
        s.plan(t)
        if t > 1.0:
            err = max(err, float(np.max(np.abs(target[movers] - s.p_sent_kpa[movers]))))
            age = max(age, float(np.max(s.stats(t).age_s[holders])))
        t += T
    return err, age


def test_a_refresh_share_keeps_ble_holders_from_falling_overdue_together(arm):
    """Without a share the movers take the whole 2000 B/s budget until all 20 holders are
    overdue at once, and that burst preempts the movers (docs/bus-protocol.md: ~6 kPa against
    a 1.25 kPa floor). With it the holders are refreshed in turn, before they are overdue."""
    err0, age0 = _uneven_on_ble(arm, 0.0)
    err, age = _uneven_on_ble(arm, 0.2)
    assert age0 >= 1.0 and err0 > 4.0            # the weakness, as documented
    assert age < 0.6                              # refresh_s + a few plans, never max_age_s
    assert err < 0.5 * err0 and err < 2.5


def test_a_refresh_share_costs_nothing_while_the_wire_has_room(arm):
    """115200 baud, workload (a): the plans are the same lines in the same order with and
    without a share (the movers first: the latency path)."""
    def lines(share: float) -> list:
        s = Scheduler(addrs(arm), C_115200, SchedulerParams(refresh_share=share))
        rng = np.random.default_rng(3)
        out, t = [], 0.0
        for _ in range(600):
            target = 100.0 + rng.uniform(-0.2, 0.2, 24)
            target[[0, 6, 12, 18]] = 120.0 + 10.0 * np.sin(2 * np.pi * t + np.arange(4))
            s.set_targets(target, t)
            out.append(sent_indices(s.plan(t)))          # in wire order
            t += T
        return out
    assert lines(0.2) == lines(0.0)
