"""The bus scheduler: which setpoint lines go on the wire this cycle, within a byte budget.

The VEMA bus has no readback and carries about 1050 eleven-byte lines a second at 115200 baud
8N1, so sending all 24 lines every 120 Hz cycle (2880 lines/s) cannot work: the OS queue
grows and every line arrives later. Each call to :meth:`Scheduler.plan` instead

1. computes a byte budget: the bytes the wire drains by the next plan, less what is still
   queued ahead of us -- the larger of the transport's own count and our model of the queue
   (ptys and many USB adapters report 0). The model drains at ``fill`` x capacity, so the
   planned rate never exceeds that fraction of the wire however often ``plan`` is called;
2. fills it in priority order, each actuator at most once:

   a. overdue: not sent for ``max_age_s`` -- oldest first (this is the staleness guarantee);
   b. changed: target differs from the last value sent by more than ``deadband_kpa`` --
      largest change first, then the one waiting longest;
   c. refresh: not sent for ``refresh_s`` -- oldest first, with whatever budget is left, so
      that a line lost on the wire is repaired without readback. Of these, the oldest holders
      (not changed) that a credit of ``refresh_share`` x each plan's budget pays for (at most
      two lines) have their bytes kept from the changed lines: when movers take the whole
      budget the holders are still refreshed in turn, instead of all falling overdue at once.

   The first line that does not fit ends the plan, so a lower priority never overtakes.

Staleness bound (age = time since an actuator's last line was planned). With N actuators,
lines of at most L bytes, capacity C [bytes/s], plans every T [s] (T_h = max(T, horizon_s)),
every actuator is re-sent within::

    age_max <= max_age_s + (N + 1) * L / (fill * C) + 2 * T_h

whatever the load: once an actuator is overdue, only overdue actuators sent before it -- at
most N - 1 of them, each once -- go ahead of it, and the plans carry fill * C bytes a second
after at most one horizon of queue. With spare capacity for N / refresh_s lines a second on
top of the changes, refreshes keep age_max near refresh_s + T_h. A planned line is fully on
the wire within fill * T_h + 2 L / C (a budget left unused because the next line did not fit
carries over, up to one line). Examples with the defaults at 120 Hz (L = 11, N = 24):
115200 8N1 (C = 11520 B/s): age_max <= 0.25 + 0.027 + 0.017 = 0.29 s; a 2000 B/s BLE link:
age_max <= 0.25 + 0.153 + 0.017 = 0.42 s. Extension requests and urgent lines take their
bytes out of the same budget (add their rate to the denominator's share).

Under overload (every actuator changing), "largest change first" equalises the error: an
actuator not sent keeps growing its change until it wins, so each is sent about every
N * L / (fill * C) seconds and its error is bounded by its slope times that interval
(docs/bus-protocol.md).

Pure: the clock is passed in; nothing here does I/O.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..config import in_range, non_negative, positive
from .protocol import (
    MAX_CENTI,
    ExtensionParams,
    LineSplitter,
    Reply,
    centipsi_to_kpa,
    encode_pressure,
    encode_query,
    parse_line,
)


@dataclass(frozen=True)
class SchedulerParams:
    """Budget and priorities of the bus scheduler. Times [s], pressures [kPa]."""

    # Fraction of the link's capacity the scheduler plans; the rest absorbs jitter of the
    # tick and the line-length spread (10-11 bytes), and stays free for extension replies.
    fill: float = field(default=0.9, metadata={"check": in_range(0.05, 1.0)})
    # Least wire time a plan may fill ahead [s]. Keep it >= the bridge's tick period, or the
    # wire idles between ticks; the queue ahead of a new line is at most fill * this.
    horizon_s: float = field(default=1.0 / 120.0, metadata={"check": positive})
    # After a long pause between plans, do not queue more than this [s] of wire time at once.
    max_horizon_s: float = field(default=0.05, metadata={"check": positive})
    # A target within this of the last value sent is not a change [kPa]. The wire resolution
    # is 0.01 psi = 0.069 kPa; the VEMA valves' own deadband is larger.
    deadband_kpa: float = field(default=0.5, metadata={"check": non_negative})
    # Re-send an unchanged setpoint after this long, if the budget has room [s].
    refresh_s: float = field(default=0.1, metadata={"check": positive})
    # Share of each plan's setpoint budget kept for refreshes of holders (actuators not
    # changing) already due, ahead of the changed ones: without it, movers that take the whole
    # budget starve the holders until they all fall overdue together, and that burst then
    # preempts the movers (on a 2000 B/s link: a 6 kPa mover error). Accrued as a credit of at
    # most two lines, spent only when a holder is due: no cost while the wire has room.
    refresh_share: float = field(default=0.2, metadata={"check": in_range(0.0, 0.9)})
    # Re-send before anything else once not sent for this long [s] (the hard staleness bound).
    max_age_s: float = field(default=0.25, metadata={"check": positive})
    # Window of bytes/s, utilisation and the age percentile [s].
    stats_window_s: float = field(default=1.0, metadata={"check": positive})


@dataclass(frozen=True)
class Plan:
    """What to write this cycle: ``data`` = urgent lines, setpoint lines, tail lines."""

    data: bytes
    lines: tuple[tuple[int, float], ...]     # (actuator index, p_kpa) of the setpoint lines
    budget_bytes: int                        # the budget before this plan
    backlog_bytes: int                       # queued ahead of this plan (model or measured)


@dataclass(frozen=True)
class SchedulerStats:
    bytes_per_s: float                       # planned over the stats window [B/s]
    utilisation: float                       # bytes_per_s / capacity
    age_s: np.ndarray                        # per actuator, since its last line [s]
    age_max_s: float
    age_p99_s: float                         # over all plans in the stats window
    p_sent_kpa: np.ndarray                   # last value sent per actuator (NaN: never)
    lines_sent: int
    lines_dropped: int                       # changed targets superseded before being sent
    bytes_sent: int
    backlog_bytes: int                       # modelled queue ahead of the next plan


class Scheduler:
    """Byte-budgeted setpoint scheduler over ``addresses`` (arm-description order)."""

    def __init__(self, addresses: Sequence[int], capacity_bytes_per_s: float,
                 params: SchedulerParams | None = None, *, now_s: float = 0.0,
                 encode: Callable[[int, float], bytes] = encode_pressure) -> None:
        if not capacity_bytes_per_s > 0:
            raise ValueError(f"capacity_bytes_per_s must be > 0, got {capacity_bytes_per_s}")
        self.addresses = [int(a) for a in addresses]
        self.n = len(self.addresses)
        self.capacity_bytes_per_s = float(capacity_bytes_per_s)
        self.params = params or SchedulerParams()
        self.encode = encode
        # The queue model drains at fill x capacity: budgeting as if the wire were that much
        # slower caps the planned rate at fill x capacity however often plan() is called.
        self._drain_bytes_per_s = self.params.fill * self.capacity_bytes_per_s
        self._credit_bytes = float(max((len(encode(a, centipsi_to_kpa(MAX_CENTI))) for a in self.addresses),
                                       default=0))
        n = self.n
        self._target = np.full(n, np.nan)
        self._sent = np.full(n, np.nan)
        self._t_sent = np.full(n, float(now_s))
        self._pending = np.zeros(n, dtype=bool)
        self._t_pending = np.full(n, np.inf)
        self._t_start = float(now_s)
        self._t_last_plan: float | None = None
        self._queued_model = 0.0
        self._refresh_credit = 0.0
        self._last_backlog = 0
        self.lines_sent = 0
        self.lines_dropped = 0
        self.bytes_sent = 0
        self._window: deque[tuple[float, int]] = deque()           # (t, bytes planned)
        self._ages: deque[tuple[float, np.ndarray]] = deque()

    # --- inputs -------------------------------------------------------------------------------
    def set_targets(self, p_kpa: np.ndarray, now_s: float) -> None:
        """New setpoints [kPa] (already clamped by the safety engine), one per actuator."""
        p = np.asarray(p_kpa, dtype=float)
        if p.shape != (self.n,) or not np.isfinite(p).all():
            raise ValueError(f"expected {self.n} finite targets [kPa], got shape {p.shape}")
        if (p == self._target).all():
            # the same targets again (the bridge's tick between commands): the pending lines
            # and their times are already what this would compute
            return
        superseded = self._pending & (p != self._target)
        self.lines_dropped += int(np.count_nonzero(superseded))
        changed = ~(np.abs(p - self._sent) <= self.params.deadband_kpa)   # NaN sent: changed
        self._t_pending = np.where(changed & ~self._pending, now_s,
                                   np.where(changed, self._t_pending, np.inf))
        self._pending = changed
        self._target = p.copy()

    def invalidate(self, now_s: float) -> None:
        """The VEMAs' setpoints are unknown (after a stop sequence or a reconnect): treat every
        actuator with a target as changed, so all are re-sent first."""
        self._sent[:] = np.nan
        known = np.isfinite(self._target)
        self._t_pending = np.where(known & ~self._pending, now_s, self._t_pending)
        self._pending = known.copy()

    def forget_targets(self) -> None:
        """Drop the targets (E-stop, safe state): nothing is sent until the next set_targets."""
        self._target[:] = np.nan
        self._pending[:] = False
        self._t_pending[:] = np.inf

    # --- the plan -----------------------------------------------------------------------------
    def budget_bytes(self, now_s: float, backlog_bytes: int | None = None) -> int:
        """Bytes a plan at ``now_s`` may queue (does not change state)."""
        return self._budget(now_s, backlog_bytes)[0]

    def _budget(self, now_s: float, measured: int | None) -> tuple[int, float, int]:
        """(budget [bytes], queue ahead [bytes] as the next model base, queue for reporting)."""
        p = self.params
        if self._t_last_plan is None:
            dt, model = p.horizon_s, 0.0
        else:
            dt = max(0.0, now_s - self._t_last_plan)
            # Down to -credit: budget a plan could not use (the next line did not fit) carries
            # over to the next plan, so line granularity does not waste the wire.
            model = max(-self._credit_bytes, self._queued_model - self._drain_bytes_per_s * dt)
        backlog = max(model, float(measured)) if measured else model
        horizon = min(max(dt, p.horizon_s), p.max_horizon_s)
        budget = math.floor(p.fill * self.capacity_bytes_per_s * horizon - backlog)
        return budget, backlog, max(0, int(math.ceil(backlog)))

    def plan(self, now_s: float, backlog_bytes: int | None = None, *, urgent: Sequence[bytes] = (),
             tail: Sequence[bytes] = (), tail_reserve_bytes: int = 0, setpoints: bool = True) -> Plan:
        """Choose this cycle's lines and mark them sent at ``now_s``.

        ``backlog_bytes``: what the transport says is still queued (``Transport.backlog_bytes``).
        ``urgent``: lines that go first whatever the budget (stop steps, gripper). ``tail``:
        lines that go last (extension requests, whose replies need the bus quiet afterwards),
        with ``tail_reserve_bytes`` of the budget kept free for those replies.
        ``setpoints=False``: no setpoint lines (safe state, E-stop).
        """
        budget, model, backlog = self._budget(now_s, backlog_bytes)
        urgent_b = sum(len(u) for u in urgent)
        tail_b = sum(len(t) for t in tail)
        left = budget - urgent_b - tail_b - tail_reserve_bytes
        chosen: list[tuple[int, float]] = []
        lines: list[bytes] = []
        if setpoints and left > 0:
            target = self._target.tolist()
            self._refresh_credit = min(self._refresh_credit + self.params.refresh_share * left,
                                       2.0 * self._credit_bytes)
            overdue, changed, reserved, due = self._priority(
                now_s, int(self._refresh_credit // self._credit_bytes))
            res_lines = {i: self.encode(self.addresses[i], target[i]) for i in reserved}
            keep = sum(len(x) for x in res_lines.values())
            # tiers in order, each with the bytes it must leave: the changed lines leave the
            # reserved refreshes theirs, which then go even if a changed one did not fit
            for group, leave, ends in ((overdue, 0, True), (changed, keep, False),
                                       (reserved, 0, True), (due, 0, True)):
                stop = False
                for i in group:
                    line = res_lines[i] if group is reserved else self.encode(self.addresses[i], target[i])
                    if len(line) > left - leave:
                        stop = True
                        break
                    left -= len(line)
                    lines.append(line)
                    chosen.append((i, target[i]))
                    if group is reserved:
                        self._refresh_credit -= len(line)
                if stop and ends:
                    break
        if chosen:
            idx = np.array([i for i, _ in chosen])             # one index array for the four
            self._sent[idx] = [p for _, p in chosen]
            self._t_sent[idx] = now_s
            self._pending[idx] = False
            self._t_pending[idx] = np.inf
        data = b"".join([*urgent, *lines, *tail])
        self._queued_model = model + len(data)
        self._last_backlog = backlog
        self._t_last_plan = now_s
        self.lines_sent += len(lines)
        self.bytes_sent += len(data)
        self._record(now_s, len(data))
        return Plan(data, tuple(chosen), budget, backlog)

    def _priority(self, now_s: float,
                  n_reserved: int = 0) -> tuple[list[int], list[int], list[int], list[int]]:
        """Actuator indices by tier, each once; actuators without a target are skipped:
        (overdue, changed, reserved refreshes, other refreshes due)."""
        # Runs on every command (the latency path) on 24 actuators, where each numpy call's
        # overhead is the cost: the ndarray methods (not the np.* wrappers), and empty tiers
        # skipped.
        p = self.params
        known = np.isfinite(self._target)
        age = now_s - self._t_sent
        seen = np.zeros(self.n, dtype=bool)

        def take(idx: np.ndarray) -> list[int]:
            if not idx.size:
                return []
            idx = idx[~seen[idx]]
            seen[idx] = True
            return idx.tolist()

        t_sent = self._t_sent
        overdue = (known & (age >= p.max_age_s)).nonzero()[0]
        t_overdue = take(overdue[t_sent[overdue].argsort(kind="stable")]) if overdue.size else []
        changed = (known & self._pending).nonzero()[0]
        t_changed: list[int] = []
        if changed.size:
            mag = np.abs(self._target[changed] - self._sent[changed])
            mag[np.isnan(mag)] = np.inf                                   # never sent: first
            t_changed = take(changed[np.lexsort((self._t_pending[changed], -mag))])
        due = (known & (age >= p.refresh_s)).nonzero()[0]
        if not due.size:
            return t_overdue, t_changed, [], []
        due = due[t_sent[due].argsort(kind="stable")]
        t_reserved = take(due[~self._pending[due] & ~seen[due]][:n_reserved]) if n_reserved > 0 else []
        return t_overdue, t_changed, t_reserved, take(due)

    # --- statistics ---------------------------------------------------------------------------
    def _record(self, now_s: float, nbytes: int) -> None:
        w = self.params.stats_window_s
        self._window.append((now_s, nbytes))
        self._ages.append((now_s, now_s - self._t_sent))
        while self._window and self._window[0][0] <= now_s - w:
            self._window.popleft()
        while self._ages and self._ages[0][0] <= now_s - w:
            self._ages.popleft()

    def stats(self, now_s: float) -> SchedulerStats:
        w = self.params.stats_window_s
        span = min(w, now_s - self._t_start)
        nbytes = sum(b for t, b in self._window if t > now_s - w)
        bps = nbytes / span if span > 0 else 0.0
        age = now_s - self._t_sent
        recent = [a for t, a in self._ages if t > now_s - w]
        p99 = float(np.percentile(np.concatenate(recent), 99)) if recent else float(age.max(initial=0))
        model = max(0.0, self._queued_model - self._drain_bytes_per_s * (
            now_s - (self._t_last_plan if self._t_last_plan is not None else now_s)))
        return SchedulerStats(
            bytes_per_s=bps, utilisation=bps / self.capacity_bytes_per_s, age_s=age,
            age_max_s=float(age.max(initial=0.0)), age_p99_s=p99, p_sent_kpa=self._sent.copy(),
            lines_sent=self.lines_sent, lines_dropped=self.lines_dropped,
            bytes_sent=self.bytes_sent, backlog_bytes=int(math.ceil(model)))

    @property
    def targets_kpa(self) -> np.ndarray:
        return self._target.copy()

    @property
    def p_sent_kpa(self) -> np.ndarray:
        """Last value sent per actuator [kPa] (NaN: never, or invalidated)."""
        return self._sent.copy()

    def age_s(self, now_s: float) -> np.ndarray:
        """Per actuator, time since its last line was planned [s] (cheap; stats() is not)."""
        return now_s - self._t_sent


# --- extension polling ---------------------------------------------------------------------------

@dataclass(frozen=True)
class SensorReading:
    value: float                 # kPa (tank, supply, chamber) or rad (encoder)
    t_s: float                   # when the reply arrived


class ExtensionPoller:
    """Requests for the protocol extensions, one outstanding at a time (the bus is half duplex),
    and the readings their replies carry.

    Each plan: ``tail, reserve = poller.request(now_s)`` goes into ``Scheduler.plan(...,
    tail=tail, tail_reserve_bytes=reserve)``, then ``poller.sent(t_lf_s)`` with the estimated
    time the request's LF leaves the wire (now + (backlog + plan bytes) / capacity). Received
    bytes go to :meth:`feed`. Until the reply is in (or ``reply_timeout_s`` after the LF, a
    timeout) the bus belongs to the device: plan nothing before :meth:`busy_until_s`. Due
    order: tank (and supply), encoders, readback; one subject per request, round robin.
    """

    def __init__(self, ext: ExtensionParams, actuator_addresses: Sequence[int],
                 capacity_bytes_per_s: float, *, now_s: float = 0.0) -> None:
        self.ext = ext
        self.actuators = [int(a) for a in actuator_addresses]
        self.index_of = {a: i for i, a in enumerate(self.actuators)}
        self.encoder_index = {a: j for j, a in enumerate(ext.encoder_addresses)}
        # Wire time the reply occupies after the request: the device's delay plus the line.
        self.reserve_bytes = ext.reply_bytes_max + int(
            math.ceil(ext.reply_delay_max_s * capacity_bytes_per_s))
        self.splitter = LineSplitter()
        self._next: dict[str, float] = {"t": now_s, "e": now_s, "p": now_s}
        self._rr = {"t": 0, "e": 0, "p": 0}
        self._out: tuple[str, int] | None = None     # (kind, subject) awaiting its reply
        self._t_request: float | None = None         # planned, LF time not yet known
        self._deadline = math.inf
        self.tank: dict[int, SensorReading] = {}     # by sensor address
        self.chamber: dict[int, SensorReading] = {}  # by actuator index
        self.joint: dict[int, SensorReading] = {}    # by encoder (joint) index
        self.requests = 0
        self.replies = 0
        self.timeouts = 0
        self.unexpected = 0                          # lines that were not the awaited reply

    def _subjects(self, kind: str) -> list[int]:
        e = self.ext
        if kind == "t" and e.tank:
            return [e.tank_address] + ([e.supply_address] if e.supply_address is not None else [])
        if kind == "e" and e.encoders:
            return list(e.encoder_addresses)
        if kind == "p" and e.readback:
            return self.actuators
        return []

    def _period(self, kind: str) -> float:
        e = self.ext
        return {"t": e.tank_period_s / max(1, len(self._subjects("t"))), "e": e.encoder_period_s,
                "p": e.readback_period_s}[kind]

    def request(self, now_s: float) -> tuple[list[bytes], int]:
        """The request due now, if any, and the reply window [bytes] to keep free after it."""
        if self._out is not None:
            if now_s < self._deadline:
                return [], 0
            self.timeouts += 1
            self._out = None
        for kind in ("t", "e", "p"):
            subjects = self._subjects(kind)
            if subjects and now_s >= self._next[kind]:
                subject = subjects[self._rr[kind] % len(subjects)]
                self._rr[kind] += 1
                self._next[kind] = max(self._next[kind] + self._period(kind), now_s)
                self._out = (kind, subject)
                self._t_request = now_s
                self._deadline = math.inf
                self.requests += 1
                return [encode_query(kind, subject, self.ext.query_address)], self.reserve_bytes  # type: ignore[arg-type]
        return [], 0

    def sent(self, t_lf_s: float) -> None:
        """The request planned last went out; its LF leaves the wire at about ``t_lf_s``."""
        if self._out is not None and self._t_request is not None:
            self._deadline = t_lf_s + self.ext.reply_timeout_s
            self._t_request = None

    def feed(self, data: bytes, now_s: float) -> list[Reply]:
        """Bytes read from the transport; returns the replies they completed."""
        out: list[Reply] = []
        for _, raw in self.splitter.feed(data):
            r = None if raw is None else parse_line(raw, query_address=self.ext.query_address)
            if not isinstance(r, Reply) or self._out != (r.kind, r.subject):
                self.unexpected += 1
                continue
            self._out = None
            self.replies += 1
            reading = SensorReading(math.radians(r.value) if r.kind == "e" else r.value, now_s)
            if r.kind == "t":
                self.tank[r.subject] = reading
            elif r.kind == "p":
                self.chamber[self.index_of[r.subject]] = reading
            else:
                self.joint[self.encoder_index[r.subject]] = reading
            out.append(r)
        return out

    def busy_until_s(self) -> float:
        """Until when the bus belongs to a device's reply: plan nothing before this [s]
        (-inf when no reply is awaited; the LF estimate plus the reply timeout otherwise)."""
        return -math.inf if self._out is None else self._deadline

    def next_due_s(self) -> float:
        """When :meth:`request` may next have something to send."""
        if self._out is not None:
            return self._deadline
        due = [self._next[k] for k in ("t", "e", "p") if self._subjects(k)]
        return min(due, default=math.inf)
