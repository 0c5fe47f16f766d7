"""The bridge's safety engine: the last hop before the wire decides what may reach it.

- Every setpoint is clamped to its actuator's [p_min, p_max] (arm description) and then
  rounded to a wire value *inside* that window, so the clamp holds byte for byte (safety
  invariant 1). A command with any NaN or infinity, or of the wrong length, is refused whole
  and counted; it never reaches the wire and does not feed the watchdog.
- Command watchdog (invariant 2): no accepted command for ``t_hold_s`` -> ``hold`` (the last
  setpoints stay, refreshed); for ``t_safe_s`` -> ``safe``: either ``vent`` (the stop sequence)
  or ``hold_baseline`` (every actuator to its joint's baseline pressure p_antg). Transitions
  happen on the first :meth:`SafetyEngine.tick` past the limit, so within one tick period.
- E-stop (invariant 3): ``engage`` latches and runs the stop sequence; only an explicit
  ``reset`` clears it. The bridge owns the latch, so a controller restart cannot clear it;
  with ``estop_state_path`` set it is also written to a file and restored at start, so a
  bridge restart cannot either (an unreadable file counts as latched). Writing the file never
  stands in the way of stopping: a write that fails is recorded (``latch_error``,
  ``latch_failures``; the bridge reports it on ``bus/status`` and logs it loudly) and the E-stop
  acts all the same. A bridge that starts with a latch folder it cannot write (or a file it
  cannot read) cannot know whether an E-stop was engaged before, so it starts latched.
- The stop sequence ``bb0 -> stop_delays_s[0] -> ex0 -> stop_delays_s[1] -> ss0`` (the lab's
  steps, broadcast) is a state machine ticked by the bridge loop; nothing here sleeps (the
  lab code blocked its serial thread for 3-5 s).
- :meth:`SafetyEngine.vent` runs the stop sequence on the bridge's request, whatever the
  profile's safe state: the bridge calls it when its link returns after being down longer
  than ``t_safe_s`` (the VEMAs went that long without a line, the watchdog's condition seen
  from their side) or after a stop line was lost with the link.

Modes (``BusStatus.mode``): ``idle`` (nothing accepted since start or since an E-stop reset:
nothing is sent), ``run``, ``hold``, ``safe``, ``estop``. After a vent (watchdog, link or
:meth:`~SafetyEngine.vent`) the sequence runs to its end, no setpoint goes out meanwhile; a
fresh command then returns to ``run`` and every actuator is re-sent. An E-stop reset while a
stop sequence runs is accepted (the latch clears at once and that is what the operator is told)
but the sequence still runs to its end: the bridge stays ``idle`` (``Decision.stopping``) and
the first command newer than the reset acts only once ``ss0`` is out.

Pure: the clock is passed in (seconds, monotonic); the only I/O is the optional latch file.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ..config import non_negative, positive
from ..errors import SafetyError
from .protocol import BROADCAST_ADDRESS, PSI_KPA, STOP_STEPS, StopStep, encode_gripper, encode_stop

Mode = Literal["idle", "run", "hold", "safe", "estop"]
SafeState = Literal["vent", "hold_baseline"]


def _delays_ok(v: tuple[float, float]) -> str | None:
    return None if all(d >= 0 and math.isfinite(d) for d in v) else f"delays must be >= 0, got {v}"


@dataclass(frozen=True)
class SafetyParams:
    """Watchdog, safe state, stop sequence and E-stop latch of the bridge. Times [s]."""

    t_hold_s: float = field(default=0.2, metadata={"check": positive})   # stale -> hold
    t_safe_s: float = field(default=1.0, metadata={"check": positive})   # stale -> safe state
    safe_state: SafeState = "vent"
    # bb0 -> ex0 and ex0 -> ss0. The lab used (0.2, 3.0) in its PID process, (0.2, 5.0) in
    # direct-pressure mode and (2.0, 6.0) in arm_stopper.py.
    stop_delays_s: tuple[float, float] = field(default=(0.2, 3.0), metadata={"check": _delays_ok})
    # Each stop line is sent this many times back to back (the steps are idempotent; there is
    # no ack, so a second copy covers a line lost to noise). 1 = byte for byte the lab's.
    stop_repeat: int = field(default=1, metadata={"check": lambda v: None if v >= 1 else "must be >= 1"})
    # Latch file, so the E-stop also survives a bridge restart ("" = not persisted).
    estop_state_path: str = ""
    # Gripper angles outside this window are clamped [deg]; None: the arm's open..close range.
    gripper_min_deg: float | None = field(default=None, metadata={"check": lambda v: None if (
        v is None or v >= 0) else "must be >= 0"})
    gripper_max_deg: float | None = None
    # A command older than this when it arrives is refused as stale [s] (its age from the
    # sender's stamp, checked by the node); 0 = no check.
    max_command_age_s: float = field(default=0.0, metadata={"check": non_negative})
    # After the stop sequence vented the arm (lost commands, the bus link back after t_safe_s):
    # "command" -- a fresh command re-arms (run); "reset" -- commands are refused until an
    # operator's `umarm estop --reset`, so an arm that vented because the laptop's link dropped
    # does not re-inflate by itself when the link comes back (field profiles).
    rearm: Literal["command", "reset"] = "command"

    def __post_init__(self) -> None:
        if not self.t_safe_s > self.t_hold_s:
            raise ValueError(f"t_safe_s ({self.t_safe_s}) must exceed t_hold_s ({self.t_hold_s})")


# --- the stop sequence ---------------------------------------------------------------------------

class StopSequence:
    """bb0, wait, ex0, wait, ss0 on the broadcast address, as a ticked state machine."""

    EMITTED_KEPT = 64

    def __init__(self, delays_s: tuple[float, float], broadcast_address: int = BROADCAST_ADDRESS,
                 repeat: int = 1) -> None:
        self.delays_s = delays_s
        self.lines = {s: encode_stop(s, broadcast_address) * repeat for s in STOP_STEPS}
        self._next = len(STOP_STEPS)        # index of the step to emit next; 3 = idle / done
        self._due_s = math.inf
        self.started_s: float | None = None
        # The recent lines sent (time [s], step), for the log and tests; a long run vents many
        # times, so only the last few are kept and the rest counted.
        self.emitted: deque[tuple[float, StopStep]] = deque(maxlen=self.EMITTED_KEPT)
        self.n_emitted = 0
        self.runs = 0

    @property
    def active(self) -> bool:
        return self._next < len(STOP_STEPS)

    @property
    def done(self) -> bool:
        """True once ss0 of the last started run is out (False before any run)."""
        return self.started_s is not None and not self.active

    def start(self, now_s: float) -> None:
        """Begin (or restart from bb0) the sequence; bb0 goes out on the next tick."""
        self._next, self._due_s, self.started_s = 0, now_s, now_s
        self.runs += 1

    def tick(self, now_s: float) -> list[bytes]:
        """The stop lines due at ``now_s`` (each step's delay counts from the previous line)."""
        out: list[bytes] = []
        while self.active and now_s >= self._due_s:
            step = STOP_STEPS[self._next]
            out.append(self.lines[step])
            self.emitted.append((now_s, step))
            self.n_emitted += 1
            self._next += 1
            if self.active:
                self._due_s = now_s + self.delays_s[self._next - 1]
        return out

    @property
    def next_due_s(self) -> float:
        """When the next line is due [s] (inf when idle): the loop's wake-up deadline."""
        return self._due_s if self.active else math.inf


# --- the E-stop latch file -----------------------------------------------------------------------

class EstopStore:
    """The latch on disk: ``{"latched": bool, "reason": str}``, written atomically."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path).expanduser()

    def problem(self) -> str:
        """Why the latch cannot be kept ("" if it can): :meth:`check_writable`, as text."""
        try:
            self.check_writable()
        except SafetyError as e:
            return str(e)
        return ""

    def check_writable(self) -> None:
        """Raise SafetyError with the fix unless the latch can be written (checked at start: a
        bridge that could not persist an E-stop would come back after a restart unlatched)."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=self.path.name, suffix=".probe")
            os.close(fd)
            os.unlink(tmp)
        except OSError as e:
            raise SafetyError(
                f"the E-stop state folder {self.path.parent} is not writable ({e}): the latch "
                "would not survive a restart. Create it for the bridge's user (systemd: "
                "StateDirectory=umarm gives /var/lib/umarm), or change estop_state_path") from e

    def load(self) -> tuple[bool, str]:
        """(latched, reason). No file: not latched. Unreadable: latched (fail safe)."""
        try:
            data = json.loads(self.path.read_text())
            latched = data["latched"]
            if not isinstance(latched, bool):
                raise ValueError(f"'latched' is {latched!r}, not true/false")
            return latched, str(data.get("reason", ""))
        except FileNotFoundError:
            return False, ""
        except (OSError, ValueError, KeyError, TypeError) as e:
            return True, f"E-stop state file {self.path} unreadable ({e}); latched to be safe"

    def save(self, latched: bool, reason: str) -> None:
        """Write the latch atomically; SafetyError (naming the file) if it cannot be."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=self.path.name, suffix=".tmp")
        except OSError as e:
            raise SafetyError(f"cannot write the E-stop state file {self.path}: {e}") from e
        try:
            with os.fdopen(fd, "w") as fh:
                json.dump({"latched": latched, "reason": reason}, fh)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
        except OSError as e:
            Path(tmp).unlink(missing_ok=True)
            raise SafetyError(f"cannot write the E-stop state file {self.path}: {e}") from e


# --- the engine ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class CommandResult:
    accepted: bool
    reason: str                           # "" when accepted
    p_kpa: np.ndarray | None              # what will be sent (clamped, wire-rounded)
    n_clamped: int                        # elements moved by the clamp


@dataclass(frozen=True)
class Decision:
    """What the bridge loop does this tick."""

    mode: Mode
    targets_kpa: np.ndarray | None        # setpoints to schedule; None: send no setpoints
    lines: tuple[bytes, ...]              # urgent lines (stop steps, gripper), first on the wire
    invalidate: bool                      # the VEMAs' setpoints are now unknown: re-send all
    stopping: bool                        # a stop sequence is running


def wire_limits_centi(lo_kpa: np.ndarray, hi_kpa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lowest and the highest wire value [0.01 psi] whose pressure lies in [lo, hi] [kPa]:
    rounding a limit to 0.01 psi can cross it (p_min = 6.895 kPa rounds to 6.894757), so the
    rounded value steps inward."""
    lo, hi = np.asarray(lo_kpa, dtype=float), np.asarray(hi_kpa, dtype=float)
    c_lo = np.rint(lo / PSI_KPA * 100.0)
    c_lo = np.where(c_lo * PSI_KPA / 100.0 < lo, c_lo + 1, c_lo)
    c_hi = np.rint(hi / PSI_KPA * 100.0)
    c_hi = np.where(c_hi * PSI_KPA / 100.0 > hi, c_hi - 1, c_hi)
    return c_lo, c_hi


def wire_clamp_centi(p_kpa: np.ndarray, c_lo: np.ndarray, c_hi: np.ndarray) -> np.ndarray:
    """``p_kpa`` rounded to 0.01 psi and held within the wire limits (:func:`wire_limits_centi`)
    [kPa]. Rounding first and clamping in wire units is the same as clamping first (a value
    below ``lo`` rounds to at most ``c_lo``), in half the array operations."""
    c = np.minimum(np.maximum(np.rint(p_kpa / PSI_KPA * 100.0), c_lo), c_hi)
    return c * PSI_KPA / 100.0


def wire_clamp_kpa(p_kpa: np.ndarray, lo_kpa: np.ndarray, hi_kpa: np.ndarray) -> np.ndarray:
    """Clamp to [lo, hi] and round to 0.01 psi without leaving [lo, hi] [kPa], vectorised."""
    return wire_clamp_centi(np.asarray(p_kpa, dtype=float), *wire_limits_centi(lo_kpa, hi_kpa))


class SafetyEngine:
    """Clamp, watchdog, E-stop latch and stop sequence for ``n`` actuators."""

    TRANSITIONS_KEPT = 256

    def __init__(self, p_min_kpa: np.ndarray, p_max_kpa: np.ndarray, baseline_kpa: np.ndarray,
                 params: SafetyParams | None = None, *, now_s: float,
                 broadcast_address: int = BROADCAST_ADDRESS, gripper_address: int = 3,
                 gripper_range_deg: tuple[float, float] = (0.0, 180.0)) -> None:
        self.params = p = params or SafetyParams()
        self.p_min_kpa = np.asarray(p_min_kpa, dtype=float).copy()
        self.p_max_kpa = np.asarray(p_max_kpa, dtype=float).copy()
        self.n = self.p_min_kpa.shape[0]
        if self.p_max_kpa.shape != (self.n,) or np.any(self.p_min_kpa >= self.p_max_kpa):
            raise SafetyError(f"need p_min < p_max for each of {self.n} actuators")
        self._c_lo, self._c_hi = wire_limits_centi(self.p_min_kpa, self.p_max_kpa)
        bad = np.flatnonzero(self._c_lo > self._c_hi)
        if bad.size:
            raise SafetyError(f"actuators {bad.tolist()}: no 0.01 psi wire value lies within "
                              "[p_min, p_max]")
        self.baseline_kpa = wire_clamp_centi(np.asarray(baseline_kpa, dtype=float), self._c_lo, self._c_hi)
        self.gripper_address = gripper_address
        lo = p.gripper_min_deg if p.gripper_min_deg is not None else min(gripper_range_deg)
        hi = p.gripper_max_deg if p.gripper_max_deg is not None else max(gripper_range_deg)
        self.gripper_range_deg = (lo, hi)
        self.sequence = StopSequence(p.stop_delays_s, broadcast_address, p.stop_repeat)
        self._store = EstopStore(p.estop_state_path) if p.estop_state_path else None
        self._mode: Mode = "idle"
        self._p: np.ndarray | None = None        # last accepted setpoints
        self._t_cmd = -math.inf                  # when the last accepted command arrived
        self._t_reset = -math.inf
        self._t_vent = -math.inf
        self._lines: list[bytes] = []
        self._invalidate = False
        self._shutdown = False
        self._vented = False                     # a vent ran since the last run: re-send all
        self.vents = 0                           # vent() calls (link loss), for the status
        self.estop_reason = ""
        self.vent_reason = ""
        self.refused_nonfinite = 0
        self.refused_shape = 0
        self.refused_estop = 0
        self.refused_stale = 0
        self.refused_rearm = 0                # commands while vented, waiting for a reset
        self.values_clamped = 0
        self.commands_accepted = 0
        self.latch_error = ""                  # why the latch file could not be kept ("": fine)
        self.latch_failures = 0                # writes of the latch file that failed
        # (time [s], from, to) of the recent mode changes; all of them are counted in
        # n_transitions (the node logs the new ones by that count). Bounded for long runs.
        self.transitions: deque[tuple[float, Mode, Mode]] = deque(maxlen=self.TRANSITIONS_KEPT)
        self.n_transitions = 0
        if self._store is not None:
            latched, reason = self._store.load()
            problem = self._store.problem()
            if problem:
                # No file may only mean none could be written: the last E-stop may be lost.
                self.latch_error = problem
                if not latched:
                    latched, reason = True, (f"{problem}; started latched, since an E-stop engaged "
                                             "before this start may not have been saved")
            elif latched and "unreadable" in reason:
                self.latch_error = reason
            if latched:
                self.estop_reason = reason or "restored from the E-stop state file"
                self._set_mode("estop", now_s)
                self._begin_stop(now_s)

    @classmethod
    def from_arm(cls, arm, params: SafetyParams | None = None, *, now_s: float) -> SafetyEngine:
        """Limits, baselines (both actuators of a joint at its p_antg) and addresses of ``arm``."""
        baseline = np.zeros(arm.n_actuators)
        for j, (a0, a1) in enumerate(arm.pairs):
            baseline[a0] = baseline[a1] = arm.p_antg_kpa[j]
        bus = arm.spec.bus
        return cls(arm.p_min_kpa, arm.p_max_kpa, baseline, params, now_s=now_s,
                   broadcast_address=bus.broadcast_address, gripper_address=bus.gripper_address,
                   gripper_range_deg=(bus.gripper_open_deg, bus.gripper_close_deg))

    # --- state --------------------------------------------------------------------------------
    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def estop_latched(self) -> bool:
        return self._mode == "estop"

    @property
    def awaiting_rearm(self) -> bool:
        """Vented and waiting for an operator's reset (``rearm = "reset"``)."""
        return self.params.rearm == "reset" and self._mode == "safe" and self._vented

    @property
    def stop_done(self) -> bool:
        """After :meth:`shutdown`: the stop sequence is out, the process may exit."""
        return self._shutdown and not self.sequence.active

    def _set_mode(self, mode: Mode, now_s: float) -> None:
        if mode != self._mode:
            self.transitions.append((now_s, self._mode, mode))
            self.n_transitions += 1
            self._mode = mode

    def _begin_stop(self, now_s: float) -> None:
        self.sequence.start(now_s)
        self._invalidate = True
        self._vented = True

    # --- inputs -------------------------------------------------------------------------------
    def command(self, p_kpa, now_s: float, *, age_s: float | None = None) -> CommandResult:
        """A ``cmd/pressures`` sample [kPa] received at ``now_s``; ``age_s``: its age from the
        sender's stamp, if known. Returns what will be sent, or why it was refused."""
        p = np.asarray(p_kpa, dtype=float)
        if p.shape != (self.n,):
            self.refused_shape += 1
            return CommandResult(False, f"expected {self.n} pressures, got shape {p.shape}", None, 0)
        if not np.isfinite(p).all():
            self.refused_nonfinite += 1
            bad = np.flatnonzero(~np.isfinite(p)).tolist()
            return CommandResult(False, f"non-finite pressure at actuators {bad}", None, 0)
        if self._mode == "estop" or self._shutdown:
            self.refused_estop += 1
            return CommandResult(False, "E-stop latched" if self._mode == "estop" else "shutting down",
                                 None, 0)
        if self.awaiting_rearm:
            self.refused_rearm += 1
            return CommandResult(False, "vented (" + (self.vent_reason or "commands lost") + "): "
                                 "waiting for an operator's `umarm estop --reset`", None, 0)
        mca = self.params.max_command_age_s
        if mca > 0 and age_s is not None and age_s > mca:
            self.refused_stale += 1
            return CommandResult(False, f"command is {age_s:.3f} s old (limit {mca} s)", None, 0)
        q = wire_clamp_centi(p, self._c_lo, self._c_hi)
        n_clamped = int(np.count_nonzero(p < self.p_min_kpa)) + int(np.count_nonzero(p > self.p_max_kpa))
        self.values_clamped += n_clamped
        self.commands_accepted += 1
        self._p = q
        self._t_cmd = now_s
        return CommandResult(True, "", q.copy(), n_clamped)

    def gripper(self, angle_deg: float, now_s: float) -> bytes | None:
        """A ``cmd/gripper`` angle [deg]: the line to send (clamped), or None if refused
        (non-finite, E-stop, shutting down). Queued into the next tick's urgent lines."""
        if not math.isfinite(angle_deg):
            self.refused_nonfinite += 1
            return None
        if self._mode == "estop" or self._shutdown:
            self.refused_estop += 1
            return None
        lo, hi = self.gripper_range_deg
        line = encode_gripper(self.gripper_address, min(max(angle_deg, lo), hi))
        self._lines.append(line)
        return line

    def estop(self, action: Literal["engage", "reset"], now_s: float, reason: str = "") -> None:
        """``engage`` latches and starts the stop sequence; ``reset`` clears the latch (or
        re-arms a vented bridge with ``rearm = "reset"``). A reset never cuts a stop sequence
        short: a command newer than it acts once ``ss0`` is out."""
        if action == "engage":
            if self._mode != "estop":
                self._set_mode("estop", now_s)
                self.estop_reason = reason or "engaged"
                self._begin_stop(now_s)
                self._persist(True)
        elif action == "reset":
            if self._mode == "estop":
                self._persist(False)
                self.estop_reason = ""
                self._t_reset = now_s
                self._p = None
                self._set_mode("idle", now_s)
            elif self.awaiting_rearm:
                # re-armed: commands from now on count, once the vent's ss0 is out (tick)
                self._t_reset = now_s
                self._p = None
                self._set_mode("idle", now_s)
        else:
            raise SafetyError(f"unknown E-stop action {action!r}; expected 'engage' or 'reset'")

    def _persist(self, latched: bool) -> None:
        """Write the latch; never raises (an E-stop must act even if the disk does not)."""
        if self._store is None:
            return
        try:
            self._store.save(latched, self.estop_reason)
        except SafetyError as e:
            self.latch_failures += 1
            self.latch_error = str(e)
        else:
            self.latch_error = ""

    def vent(self, now_s: float, reason: str) -> None:
        """Run the stop sequence now (from bb0, restarting one in progress), whatever the
        profile's safe state: mode ``safe`` (``estop`` stays ``estop``). No setpoint is sent
        until the sequence is out; then a command newer than ``now_s`` resumes ``run``. For the
        bridge's own reasons, e.g. its link returning after more than ``t_safe_s`` down."""
        self.vents += 1
        self.vent_reason = reason
        if self._mode != "estop":
            self._set_mode("safe", now_s)
        self._t_vent = now_s                     # only commands newer than this resume
        self._begin_stop(now_s)

    def shutdown(self, now_s: float, reason: str = "shutdown") -> None:
        """Shutdown or a fatal transport error: vent through the stop sequence; commands are
        ignored from now on. Tick until :attr:`stop_done`."""
        if not self._shutdown:
            self._shutdown = True
            self.estop_reason = self.estop_reason or reason
            if self._mode != "estop":
                self._set_mode("safe", now_s)
            self._begin_stop(now_s)

    # --- the tick -----------------------------------------------------------------------------
    def tick(self, now_s: float) -> Decision:
        """Advance the watchdog and the stop sequence; what to send this tick."""
        p = self.params
        fresh = self._p is not None and self._t_cmd > max(self._t_reset, self._t_vent)
        stale_s = now_s - self._t_cmd
        mode = self._mode
        if mode not in ("estop",) and not self._shutdown and fresh:
            if stale_s < p.t_hold_s:
                if self.sequence.active:
                    # A stop sequence runs (a vent, or an E-stop reset before its ss0): it
                    # finishes first, so no setpoint ever lands between bb0, ex0 and ss0.
                    pass
                else:
                    if self._vented:
                        self._invalidate = True           # vented: every setpoint is unknown
                    self._vented = False
                    self._set_mode("run", now_s)
            elif stale_s < p.t_safe_s:
                if mode == "run":
                    self._set_mode("hold", now_s)
            elif mode in ("run", "hold", "idle"):
                self._set_mode("safe", now_s)
                if p.safe_state == "vent":
                    self._begin_stop(now_s)
        lines = list(self._lines)
        self._lines.clear()
        lines = self.sequence.tick(now_s) + lines
        mode = self._mode
        targets: np.ndarray | None
        if mode in ("run", "hold"):
            targets = self._p
        elif mode == "safe" and p.safe_state == "hold_baseline" and not self._shutdown and not self._vented:
            targets = self.baseline_kpa
        else:
            targets = None
        inv, self._invalidate = self._invalidate, False
        return Decision(mode, None if targets is None else targets.copy(), tuple(lines), inv,
                        self.sequence.active)

    def next_deadline_s(self) -> float:
        """The next time [s] :meth:`tick` has something to do even without input."""
        p = self.params
        t = self.sequence.next_due_s
        if self._mode == "run":
            t = min(t, self._t_cmd + p.t_hold_s)
        elif self._mode == "hold":
            t = min(t, self._t_cmd + p.t_safe_s)
        return t
