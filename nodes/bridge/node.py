"""The bridge node: ``cmd/pressures`` -> VEMA lines on the bus, and the last line of safety.

Every accepted command is clamped (safety engine), scheduled within the link's byte budget
and written at once (event-driven, for latency). A timer at ``cycle_hz`` reads replies, polls
the protocol extensions, retries a lost link and, when no command has come for
``idle_plan_s``, plans refreshes and overdue lines; a one-shot timer wakes the loop exactly at
the safety engine's next deadline (hold, safe, the next stop step), so watchdog transitions
are not late by a tick. ``bus/status`` at ``status_hz`` and at once on every mode change
(stamped with the transition's time); ``bus/tank`` (a TankState, for the power node) whenever
the tank sensor answers.

The link is opened from the ``port`` URL (``serial://``, ``pty://``, ``ble://``, ``blepty://``);
while it is down the node keeps running, reports ``link = connecting``/``down`` and retries
with backoff. When it comes back after more than ``t_safe_s`` down -- the VEMAs went that long
without a line, so they are in an unknown state -- or after a stop line was lost with it, the
stop sequence goes out first, before any setpoint (:meth:`SafetyEngine.vent`).

One commanding source at a time: ``cmd/pressures`` from anyone but the holder of the command
lease (``lease.py``: a Zenoh session, by the source info of its samples and its liveliness token)
is refused before the safety engine sees it, and counted (``BusStatus.lease_refused``; the
holder is ``BusStatus.lease_holder``). An E-stop reset frees the lease.

Shutdown (SIGTERM/SIGINT): the stop sequence runs through the normal loop -- ``bus/status``
keeps flowing, nothing sleeps -- and the process exits once ``ss0`` is on the wire (at most
``shutdown_timeout_s``; a second signal exits at once).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from schemas import BusStatus, EStop, GripperCommand, PressureCommand, TankState
from schemas.keys import sessions_all

from .. import sdnotify
from ..config import parse, positive
from ..errors import ConfigError, SafetyError, TransportError
from ..live_params import LiveParams, jsonable
from ..runtime import Node, NodeContext, main_for
from .lease import CommandLease, LeaseParams
from .link import Backoff, LinkState, Transport, make_transport
from .protocol import PSI_KPA, STOP_STEPS, ExtensionParams, check_addresses
from .safety import EstopStore, SafetyEngine, SafetyParams
from .scheduler import ExtensionPoller, Scheduler, SchedulerParams

_STOP_PREFIXES = tuple(s.encode("ascii") + b" " for s in STOP_STEPS)


def _has_stop(lines: tuple[bytes, ...] | list[bytes]) -> bool:
    return any(ln.startswith(_STOP_PREFIXES) for ln in lines)


@dataclass(frozen=True)
class BridgeParams:
    """``[nodes.bridge.params]``."""

    # The bus: serial:///dev/ttyUSB0?baud=115200 (USB-RS485), serial:///dev/rfcomm0 (classic
    # Bluetooth SPP), ble://NAME (BLE UART module), pty:///tmp/umarm-sim/bus (the simulator).
    port: str = "pty:///tmp/umarm-sim/bus"
    scheduler: dict = field(default_factory=dict)    # SchedulerParams
    safety: dict = field(default_factory=dict)       # SafetyParams
    lease: dict = field(default_factory=dict)        # LeaseParams: one commanding source
    extensions: dict = field(default_factory=dict)   # ExtensionParams (firmware-dependent)
    # Housekeeping tick: replies, extension polls, link retries, refreshes between commands [Hz].
    cycle_hz: float = field(default=250.0, metadata={"check": positive})
    # Without a command for this long the tick plans (refreshes, overdue lines) [s]. Longer
    # than the command period, so refreshes ride with the commands' plans instead of queueing
    # just ahead of the next command's changes.
    idle_plan_s: float = field(default=0.0125, metadata={"check": positive})
    status_hz: float = field(default=10.0, metadata={"check": positive})
    # While the link is down, log why this often [s] (the first time 0.5 s after start).
    link_report_s: float = field(default=5.0, metadata={"check": positive})
    reopen_min_s: float = field(default=0.2, metadata={"check": positive})
    reopen_max_s: float = field(default=5.0, metadata={"check": positive})
    # Longest the shutdown stop sequence may keep the process alive [s]. The default stop
    # delays take 3.2 s; `umarm up` kills a node that takes longer than 5 s to stop.
    shutdown_timeout_s: float = field(default=4.5, metadata={"check": positive})
    # Benchmarks: write every setpoint line sent (address, centipsi, seq of the command it
    # carries) to this .npz at exit, so each line on the wire is matched to its command.
    trace: str = ""


class Bridge:
    """The bridge loop without Zenoh: transport, safety, scheduler and poller together."""

    def __init__(self, arm, p: BridgeParams, *, file, key: str, now_s: float) -> None:
        self.arm = arm
        self.p = p
        self.sched_params = parse(SchedulerParams, p.scheduler, file=file, key=f"{key}.scheduler")
        self.safety = SafetyEngine.from_arm(arm, parse(SafetyParams, p.safety, file=file,
                                                       key=f"{key}.safety"), now_s=now_s)
        self.lease = CommandLease(parse(LeaseParams, p.lease, file=file, key=f"{key}.lease"),
                                  lapse_s=self.safety.params.t_safe_s)
        self.ext = parse(ExtensionParams, p.extensions, file=file, key=f"{key}.extensions")
        check_addresses([int(a) for a in arm.addresses], arm.spec.bus.gripper_address,
                        arm.spec.bus.broadcast_address, self.ext, file=str(file))
        self.transport: Transport = make_transport(p.port)
        self.scheduler = Scheduler(arm.addresses, self.transport.capacity_bytes_per_s,
                                   self.sched_params, now_s=now_s)
        self.poller = ExtensionPoller(self.ext, arm.addresses, self.transport.capacity_bytes_per_s,
                                      now_s=now_s)
        self._backoff = Backoff(p.reopen_min_s, p.reopen_max_s)
        self._retry_at = now_s
        self._up = False
        self._t_down: float | None = None       # when the link was lost (None: up, or never up)
        self._stop_lost = False                 # a stop line could not be written
        self._t_plan = -math.inf
        self._plan_wanted = False
        self.link: LinkState = "connecting"
        self.errors = 0
        self.last_error = ""
        self.connects = 0
        self.link_losses = 0
        self.link_vents = 0
        self.lines_urgent = 0
        self.cmd_seq = -1                       # seq of the last accepted command
        self.trace: list[tuple[int, int, int, int]] | None = [] if p.trace else None

    # --- the link -----------------------------------------------------------------------------
    def _link_up(self, now_s: float) -> bool:
        st = self.transport.link_state()
        if st != "up" and now_s >= self._retry_at:
            try:
                self.transport.open()          # idempotent; BLE links connect on their own thread
            except TransportError as e:
                self.last_error = str(e)
                self._retry_at = now_s + self._backoff.next_delay()
            st = self.transport.link_state()
        if st == "up" and not self._up:
            self._on_up(now_s)
        elif st != "up" and self._up:
            self._on_down(now_s, str(self.transport.last_error or "link lost"))
        # never up yet: still connecting (the adapter may not be plugged in yet)
        self.link = "connecting" if st == "down" and not self.connects else st
        return st == "up"

    def _on_up(self, now_s: float) -> None:
        self._up = True
        self._backoff.reset()
        self.connects += 1
        self.scheduler.invalidate(now_s)       # the VEMAs' setpoints are unknown after (re)connect
        if self._t_down is not None:
            down_s = now_s - self._t_down
            if down_s >= self.safety.params.t_safe_s or self._stop_lost:
                why = (f"bus link back after {down_s:.2f} s down (> t_safe_s "
                       f"{self.safety.params.t_safe_s} s)" if down_s >= self.safety.params.t_safe_s
                       else "a stop line was lost while the link was down")
                self.safety.vent(now_s, why)
                self.link_vents += 1
        self._t_down = None
        self._stop_lost = False

    def _on_down(self, now_s: float, reason: str) -> None:
        self._up = False
        self._t_down = now_s
        self.link_losses += 1
        self.last_error = reason
        self._retry_at = now_s + self._backoff.next_delay()

    # --- inputs -------------------------------------------------------------------------------
    def command(self, p_kpa: np.ndarray, now_s: float, age_s: float | None, seq: int = -1,
                source: str = "") -> str:
        """A ``cmd/pressures`` sample from ``source`` (its publisher's Zenoh session id, "" if
        unknown); returns why it was refused ("" if accepted). Call :meth:`cycle` with
        ``command=True`` after it."""
        reason = self.lease.check(source, now_s)
        if reason:
            return reason                      # not the lease holder: never feeds the watchdog
        reason = self.safety.command(p_kpa, now_s, age_s=age_s).reason
        if not reason:
            self.cmd_seq = seq
            self.lease.accepted(source, now_s)
        return reason

    def estop(self, action, now_s: float, reason: str = "") -> None:
        """An E-stop request; a reset also frees the command lease (the way to hand over)."""
        self.safety.estop(action, now_s, reason)
        if action == "reset":
            self.lease.release(now_s, "E-stop reset: the next source to command takes the lease")

    def session(self, key: str, alive: bool, now_s: float) -> None:
        """A node's session token (``umarm/<robot>/alive/<node>/<zid>``) came or went."""
        node, zid = key.rsplit("/", 2)[-2:]
        self.lease.session(zid, node, alive, now_s)

    # --- the loop -----------------------------------------------------------------------------
    def cycle(self, now_s: float, *, command: bool = False) -> int:
        """One pass: link, replies, watchdog and stop sequence, plan, write. Returns bytes
        written. Plans on a command, on urgent lines, or after ``idle_plan_s`` without one."""
        self._plan_wanted |= command
        up = self._link_up(now_s)
        lines: tuple[bytes, ...] = ()
        try:
            # A command's cycle reads only when a reply is awaited (it may free the bus for
            # this plan); other bytes wait for the next tick, off the latency path.
            if up and not (command and self.poller.busy_until_s() == -math.inf):
                data = self.transport.read()
                if data:
                    self.poller.feed(data, now_s)
            d = self.safety.tick(now_s)
            self.lease.expire(now_s)           # after the tick: the watchdog's vent comes first
            lines = d.lines
            if d.invalidate:
                self.scheduler.invalidate(now_s)
            if d.targets_kpa is not None:
                self.scheduler.set_targets(d.targets_kpa, now_s)
            if not up:
                self._stop_lost |= _has_stop(lines)
                return 0
            n = 0
            due = self._plan_wanted or bool(lines) or now_s - self._t_plan >= self.p.idle_plan_s
            if due and (lines or now_s >= self.poller.busy_until_s()):
                tail, reserve = (self.poller.request(now_s) if d.targets_kpa is not None else ([], 0))
                plan = self.scheduler.plan(now_s, self.transport.backlog_bytes(), urgent=lines,
                                           tail=tail, tail_reserve_bytes=reserve,
                                           setpoints=d.targets_kpa is not None)
                self._t_plan = now_s
                self._plan_wanted = False
                if plan.data:
                    n = self._write(plan.data, lines)
                    if self.trace is not None and n == len(plan.data):
                        seq = self.cmd_seq if d.mode in ("run", "hold") else -1
                        t_w = time.time_ns()
                        self.trace += [(self.scheduler.addresses[i], round(v / PSI_KPA * 100.0), seq, t_w)
                                       for i, v in plan.lines]
                    if tail and n:
                        self.poller.sent(now_s + (plan.backlog_bytes + len(plan.data))
                                         / self.transport.capacity_bytes_per_s)
            self.transport.service()
            return n
        except TransportError as e:
            self.errors += 1
            self._stop_lost |= _has_stop(lines)
            self._on_down(now_s, str(e))
            self.link = self.transport.link_state()
            return 0

    def _write(self, data: bytes, urgent: tuple[bytes, ...]) -> int:
        if self.transport.write(data):
            self.lines_urgent += len(urgent)
            return len(data)
        if urgent:
            # Our queue is full (a stalled link): stale setpoints matter less than a stop line.
            self.transport.discard_pending()
            urgent_data = b"".join(urgent)
            if self.transport.write(urgent_data):
                self.lines_urgent += len(urgent)
                return len(urgent_data)
            self._stop_lost |= _has_stop(urgent)
        return 0

    def next_deadline_s(self) -> float:
        """When the loop must run next without input: the safety engine's next deadline."""
        return self.safety.next_deadline_s()

    # --- outputs ------------------------------------------------------------------------------
    def status(self, now_s: float, *, t_meas_ns: int | None = None, estop_ack_id: int = 0) -> BusStatus:
        st = self.scheduler.stats(now_s)
        never = ~np.isfinite(st.age_s) | ~np.isfinite(st.p_sent_kpa)
        age_ms = np.where(never, -1.0, st.age_s * 1e3)
        sent = np.where(np.isfinite(st.p_sent_kpa), st.p_sent_kpa, -1.0)
        age_max = float(st.age_max_s * 1e3) if math.isfinite(st.age_max_s) else -1.0
        age_p99 = float(st.age_p99_s * 1e3) if math.isfinite(st.age_p99_s) else -1.0
        return BusStatus(
            link=self.link if self.link in ("up", "down", "connecting") else "down",
            mode=self.safety.mode, bytes_per_s=float(st.bytes_per_s), utilisation=float(st.utilisation),
            age_max_ms=age_max, age_p99_ms=age_p99, age_ms=age_ms, p_sent_kpa=sent,
            lines_sent=int(st.lines_sent), lines_dropped=int(st.lines_dropped),
            estop=self.safety.estop_latched, estop_ack_id=estop_ack_id,
            rearm_needed=self.safety.awaiting_rearm, latch_error=self.safety.latch_error,
            lease_holder=self.lease.holder_label, lease_refused=self.lease.refused,
            t_meas_ns=time.time_ns() if t_meas_ns is None else t_meas_ns)

    def tank(self, newer_than_s: float = -math.inf) -> TankState | None:
        """The tank sensor's latest reading as a message, if it is newer than ``newer_than_s``."""
        if not self.ext.tank or self.ext.tank_address not in self.poller.tank:
            return None
        r = self.poller.tank[self.ext.tank_address]
        if r.t_s <= newer_than_s:
            return None
        supply = None
        if self.ext.supply_address is not None and self.ext.supply_address in self.poller.tank:
            supply = self.poller.tank[self.ext.supply_address].value
        return TankState(p_tank_kpa=r.value, p_supply_kpa=supply, source="bus", health_tank="ok",
                         health_supply="ok" if supply is not None else "absent",
                         t_meas_ns=time.time_ns() - int((time.monotonic() - r.t_s) * 1e9))

    # --- shutdown -----------------------------------------------------------------------------
    def begin_shutdown(self, now_s: float, reason: str) -> None:
        """Start the stop sequence; keep calling :meth:`cycle` until :meth:`shutdown_done`."""
        self.safety.shutdown(now_s, reason)
        self._plan_wanted = True

    def shutdown_done(self, now_s: float) -> bool:
        """The stop sequence is out and, as far as we can tell, on the wire."""
        return (self.safety.stop_done and self.transport.backlog_bytes() == 0
                and self.scheduler.stats(now_s).backlog_bytes == 0)

    def shutdown(self, reason: str, timeout_s: float) -> None:
        """Blocking fallback (the loop is gone): tick the stop sequence out, then close."""
        now = time.monotonic()
        if not self.safety.stop_done:
            self.begin_shutdown(now, reason)
        deadline = now + timeout_s
        while not self.shutdown_done(time.monotonic()) and time.monotonic() < deadline:
            self.cycle(time.monotonic())
            time.sleep(0.002)
        self.close()

    def close(self) -> None:
        self.transport.close()
        if self.trace is not None:
            write_trace(self.p.trace, self.trace)
            self.trace = None


def write_trace(path: str, trace: list[tuple[int, int, int, int]]) -> None:
    """Lines sent, in order: arrays ``address``, ``centipsi``, ``seq`` and ``t_write_ns`` (host
    wall clock, when the write that carried the line returned) in a .npz at ``path``."""
    a = np.asarray(trace, dtype=np.int64).reshape(-1, 4)
    np.savez(path, address=a[:, 0], centipsi=a[:, 1], seq=a[:, 2], t_write_ns=a[:, 3])


# What `umarm param set bridge` may change (nodes/live_params.py), and the ranges a running
# bridge takes them in [s]: t_safe_s never above the 1 s watchdog bound of docs/safety.md.
LIVE_PARAMS = ("safety.t_hold_s", "safety.t_safe_s", "safety.max_command_age_s")
LIVE_SAFE_RANGE_S = {"t_hold_s": (0.05, 0.5), "t_safe_s": (0.1, 1.0), "max_command_age_s": (0.0, 0.5)}


class BridgeNode:
    """The bridge on a Zenoh session: inputs to :class:`Bridge`, its status out, shutdown through
    the live loop. State as attributes, one method per input."""

    def __init__(self, ctx: NodeContext) -> None:
        self.p = p = ctx.parse_params(BridgeParams)
        # Parameter errors raise; what is left is the E-stop latch folder's problem, with which
        # the bridge still starts -- latched (safety.py), rather than refuse and leave the VEMAs
        # on their last setpoints with no bridge at all.
        problems = check(ctx)
        self.br = br = Bridge(ctx.arm, p, file=ctx.profile.file, key=f"nodes.{ctx.name}.params",
                              now_s=time.monotonic())
        self.node = node = Node(ctx)
        node.use_sender()                 # a put waiting in Zenoh must not hold up the watchdog
        self.log = node.log
        for problem in problems:
            self.log.error("E-STOP LATCH: %s. The bridge starts latched (E-stop) and stays so until "
                           "`umarm estop --reset`; every restart will, until the folder is fixed", problem)
        self.seen_latch_failures = br.safety.latch_failures
        self.status_pub = node.publisher(BusStatus, express=False)
        # the firmware's tank extension goes to the power node, which publishes state/tank
        self.tank_pub = node.publisher(TankState, key=ctx.key("bus/tank"), express=False)
        self.refused = 0
        self.gripper_sent_deg: float | None = None   # the last gripper angle accepted
        self.gripper_refused: tuple | None = None
        self.estop_ack_id = 0                     # the last E-stop request acted on
        self.seen_transitions = br.safety.n_transitions   # how many mode changes were reported
        self.seen_link = br.link
        self.seen_tank_s = 0.0                   # monotonic time of the last tank reading sent
        self.deadline_s = math.inf                # the safety engine's deadline the timer is set for
        self.deadline_timer: int | None = None
        self.signals = 0
        self.pressures = node.subscribe(PressureCommand, self.on_pressures, source=True)
        node.watch_liveliness(sessions_all(ctx.robot), self.on_session)
        node.subscribe(GripperCommand, self.on_gripper, latest=False)
        node.subscribe(EStop, self.on_estop, latest=False)
        node.every(1.0 / p.cycle_hz, self.tick)
        node.every(1.0 / p.status_hz, self.publish_status)
        node.every(p.link_report_s, self.report_link, first_s=0.5)
        self.log.info("bridge on %s (%.0f B/s), safe state %s, T_hold %.0f ms, T_safe %.0f ms%s", p.port,
                      br.transport.capacity_bytes_per_s, br.safety.params.safe_state,
                      br.safety.params.t_hold_s * 1e3, br.safety.params.t_safe_s * 1e3,
                      ", E-STOP LATCHED (restored)" if br.safety.estop_latched else "")
        if br.ext.encoders:
            n_e = len(br.ext.encoder_addresses)
            self.log.info("bus encoders: one joint every %.0f ms, all %d at %.1f Hz -- a fallback and "
                          "cross-check, too slow to close the loop on (docs/encoders.md)",
                          br.ext.encoder_period_s * 1e3, n_e, 1.0 / (br.ext.encoder_period_s * n_e))

        LiveParams(node, BridgeParams, p, self.apply_params, live=LIVE_PARAMS, check=self.check_params,
                   view=self.view_params)

    # --- live parameters (umarm param set bridge safety.t_safe_s 0.5) -------------------------
    def safety_params(self, p: BridgeParams) -> SafetyParams:
        return parse(SafetyParams, p.safety, file=self.node.ctx.profile.file,
                     key=f"nodes.{self.node.ctx.name}.params.safety")

    def view_params(self, p: BridgeParams) -> dict:
        return {**jsonable(p), "safety": jsonable(self.safety_params(p))}

    def check_params(self, new: BridgeParams) -> str | None:
        """The safety times a running bridge may take: never a slower watchdog than invariant 2's
        bound (docs/safety.md), never a hold so short that commands at their rate would trip it."""
        try:
            sp = self.safety_params(new)
        except ConfigError as e:
            return e.reason
        for name, (lo, hi) in LIVE_SAFE_RANGE_S.items():
            v = getattr(sp, name)
            if not lo <= v <= hi:
                return f"a running bridge takes {name} within [{lo}, {hi}] s, got {v}"
        return None

    def apply_params(self, new: BridgeParams) -> None:
        sp, br = self.safety_params(new), self.br
        lapse_default = br.lease.lapse_s == br.safety.params.t_safe_s
        br.safety.params = sp                   # read afresh by every tick and deadline
        if lapse_default:
            br.lease.lapse_s = sp.t_safe_s       # the lease lapses with the watchdog, as at start
        self.p = new
        self.after_cycle()                      # the deadline timer on the new times

    @staticmethod
    def wall_ns(t_mono_s: float) -> int:
        return time.time_ns() - int((time.monotonic() - t_mono_s) * 1e9)

    def after_cycle(self) -> None:
        """Report what the last cycle changed; re-arm the deadline timer."""
        br, node = self.br, self.node
        tr = br.safety.transitions
        new = br.safety.n_transitions - self.seen_transitions
        if new > 0:
            now = time.monotonic()
            if new > len(tr):
                self.log.warning("%d bridge mode changes not shown", new - len(tr))
            for _t, a, b in list(tr)[-min(new, len(tr)):]:
                (self.log.warning if b in ("safe", "estop") else self.log.info)(
                    "bridge mode %s -> %s%s", a, b,
                    f" ({br.safety.vent_reason})" if b == "safe" and br.safety.vent_reason else "")
            self.seen_transitions = br.safety.n_transitions
            self.status_pub.put(br.status(now, t_meas_ns=self.wall_ns(tr[-1][0]),   # the change, at once
                                          estop_ack_id=self.estop_ack_id))
        for event in br.lease.take_events():
            self.log.info("%s", event)
        if br.safety.latch_failures != self.seen_latch_failures:
            self.seen_latch_failures = br.safety.latch_failures
            self.log.error("E-STOP LATCH NOT SAVED: %s. The E-stop acts all the same; a restarted "
                           "bridge starts latched while the folder stays bad", br.safety.latch_error)
        if br.link != self.seen_link:
            (self.log.info if br.link == "up" else self.log.warning)(
                "bus link %s%s", br.link, f" ({br.last_error})" if br.link != "up" and br.last_error else "")
            self.seen_link = br.link
        dl = br.next_deadline_s()
        if dl != self.deadline_s:
            if self.deadline_timer is not None:
                node.cancel(self.deadline_timer)
                self.deadline_timer = None
            self.deadline_s = dl
            if math.isfinite(dl):
                self.deadline_timer = node.after(max(0.0, dl - time.monotonic()), self.on_deadline)

    def on_deadline(self) -> None:
        self.deadline_timer, self.deadline_s = None, math.inf
        self.br.cycle(time.monotonic())
        self.after_cycle()

    # --- inputs ----------------------------------------------------------------------------
    def on_pressures(self, m: PressureCommand) -> None:
        now = time.monotonic()
        age = self.node.message_age_s(m)          # on our clock, the sender's offset applied
        reason = self.br.command(m.p_kpa, now, age, m.seq, source=self.pressures.last_source)
        if reason:
            self.refused += 1
            if self.node._throttle.ready("refused"):
                self.log.warning("command refused: %s (%d refused so far)", reason, self.refused)
        self.br.cycle(now, command=not reason)          # write at once: the latency path
        self.after_cycle()

    def on_gripper(self, m: GripperCommand) -> None:
        # the mission repeats its gripper angle each second: an angle already sent is not sent
        # again (the servo holds it); a refused one is said once per angle and mode
        if m.angle_deg == self.gripper_sent_deg:
            return
        if self.br.safety.gripper(m.angle_deg, time.monotonic()) is None:
            if (m.angle_deg, self.br.safety.mode) != self.gripper_refused:
                self.log.warning("gripper command %.1f deg refused (%s)", m.angle_deg, self.br.safety.mode)
            self.gripper_refused = (m.angle_deg, self.br.safety.mode)
        else:
            self.gripper_sent_deg, self.gripper_refused = m.angle_deg, None
        self.br.cycle(time.monotonic())
        self.after_cycle()

    def on_session(self, key: str, alive: bool) -> None:
        self.br.session(key, alive, time.monotonic())
        self.after_cycle()

    def on_estop(self, m: EStop) -> None:
        self.br.estop(m.action, time.monotonic(), m.reason)
        self.br.cycle(time.monotonic())            # engage: the stop sequence's first line now
        if m.request_id:
            self.estop_ack_id = m.request_id
        self.after_cycle()
        # The acknowledgement the sender waits for, also when nothing changed (already engaged).
        self.publish_status()

    # --- timers ----------------------------------------------------------------------------
    def tick(self) -> None:
        br = self.br
        br.cycle(time.monotonic())
        self.after_cycle()
        t = br.tank(newer_than_s=self.seen_tank_s)
        if t is not None:
            self.seen_tank_s = br.poller.tank[br.ext.tank_address].t_s
            self.tank_pub.put(t)

    def publish_status(self) -> None:
        self.status_pub.put(self.br.status(time.monotonic(), estop_ack_id=self.estop_ack_id))

    def report_link(self) -> None:
        # While the bus is unreachable, say why (and the fix) at start and every few seconds:
        # a bridge that waits silently for an adapter looks like one that works.
        if self.br.link != "up":
            self.log.warning("bus link %s: %s", self.br.link, self.br.last_error or "no connection yet")
        if self.br.safety.latch_error:       # and a latch that cannot be kept, as loudly
            self.log.error("E-stop latch: %s", self.br.safety.latch_error)

    # --- the loop and shutdown -------------------------------------------------------------
    def on_signal(self, *_: object) -> None:
        self.signals += 1
        self.node.wake()

    def run(self) -> int:
        """Serve; on SIGINT/SIGTERM run the stop sequence through the loop, then exit."""
        br, node, p = self.br, self.node, self.p
        node.on_stop_request(self.on_signal)   # from another thread: nodes/signals.py, nodes/compose.py
        t_stop: float | None = None
        clean = False
        watchdog = sdnotify.Watchdog()          # WatchdogSec/2 from systemd; off outside it
        try:
            br.cycle(time.monotonic())          # the first link attempt, before saying we serve
            self.after_cycle()
            sdnotify.notify("READY=1", f"STATUS=serving; bus link {br.link} ({p.port})")
            while not node.stopping:
                node.spin_once(max_wait_s=0.05)
                if not self.signals:
                    watchdog.maybe_ping(time.monotonic())   # from the loop: a hung loop stops the pings
                    continue
                # the bridge's state outside spin_once: a composed controller's command may
                # otherwise run its handler on the controller's thread meanwhile (runtime.py)
                with node.busy:
                    now = time.monotonic()
                    if t_stop is None:
                        t_stop = now
                        # No pings from here on: one would re-arm systemd's watchdog during the stop.
                        sdnotify.notify("STOPPING=1", "STATUS=stopping: stop sequence on the bus")
                        self.log.warning("stopping: stop sequence on the bus (the loop keeps running)")
                        br.begin_shutdown(now, "bridge shutdown")
                        br.cycle(now)
                        self.after_cycle()
                    if br.shutdown_done(now) or self.signals > 1 or now - t_stop > p.shutdown_timeout_s:
                        if not br.shutdown_done(now):
                            self.log.warning("exiting before the stop sequence finished (%s)",
                                             "second signal" if self.signals > 1 else "shutdown_timeout_s")
                        clean = True
                        break
        finally:
            with node.busy:
                if clean:
                    br.close()
                else:                                     # an error out of the loop: still vent
                    # STOPPING=1 disarms the watchdog: the blocking vent below sends no pings.
                    sdnotify.notify("STOPPING=1", "STATUS=loop error: stop sequence, then exit")
                    br.shutdown("bridge shutdown (loop error)", p.shutdown_timeout_s)
            node.close()
        return 0


def check(ctx: NodeContext) -> list[str]:
    """What must hold before the bridge may start (and what ``umarm up --check`` checks): every
    parameter table, the bus URL and its options (the link is not opened), the bus addresses,
    and a writable E-stop latch folder. Parameter errors raise ConfigError; the rest is listed
    (the bridge itself still starts without a writable latch folder, latched)."""
    p = ctx.parse_params(BridgeParams)
    key = f"nodes.{ctx.name}.params"
    file = ctx.profile.file
    parse(SchedulerParams, p.scheduler, file=file, key=f"{key}.scheduler")
    safety = parse(SafetyParams, p.safety, file=file, key=f"{key}.safety")
    parse(LeaseParams, p.lease, file=file, key=f"{key}.lease")
    ext = parse(ExtensionParams, p.extensions, file=file, key=f"{key}.extensions")
    check_addresses([int(a) for a in ctx.arm.addresses], ctx.arm.spec.bus.gripper_address,
                    ctx.arm.spec.bus.broadcast_address, ext, file=str(file))
    try:
        make_transport(p.port)
    except TransportError as e:
        raise ConfigError(file, f"{key}.port", str(e)) from e
    problems = []
    if safety.estop_state_path:
        try:
            EstopStore(safety.estop_state_path).check_writable()
        except SafetyError as e:
            problems.append(str(e))
    return problems


def run(ctx: NodeContext) -> int:
    return BridgeNode(ctx).run()


main = main_for(run)
