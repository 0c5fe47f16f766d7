"""The command lease: one commanding source at a time at the bridge (safety invariant 6).

A source is a Zenoh session, named by its id (``zid``): the source info every umarm publisher
puts on its samples (:class:`nodes.runtime.Publisher`), and the second liveliness token every
node declares, ``umarm/<robot>/alive/<node>/<zid>`` (:func:`schemas.keys.session_key`).

- The lease is free at start. The first source whose ``cmd/pressures`` the safety engine
  accepts takes it -- if its liveliness token is seen (a source that cannot be watched cannot
  lose the lease when it dies).
- While it is held, commands from any other source are refused before the safety engine sees
  them (so they never feed the watchdog) and counted (``refused``, ``last_refused``).
- It lapses -- hand-over is explicit, never a mix -- when
  (a) the holder's liveliness token goes (the node exited, was killed, or lost its session:
  the next source takes it at its next command; in a composed process, any token of its
  session), or
  (b) no command of the holder was accepted for ``lapse_s`` (default the watchdog's
  ``t_safe_s``: the bridge has gone to its safe state -- vented -- in the same tick, just
  before, so the next source starts from the safe state; a shorter ``lapse_s`` hands over
  while the bridge holds, without a vent),
  or (c) an operator resets the E-stop (``umarm estop`` then ``umarm estop --reset``): the
  documented way to take over from a holder that is alive and streaming but unwanted.
- Commands without a source identity (a raw Zenoh publisher, not a umarm node) count as one
  source, ``anonymous``, with ``anonymous = true`` (the default): it can hold the lease, has no
  liveliness (only (b) and (c) end it), and two such publishers cannot be told apart. With
  ``anonymous = false`` they are refused.

Pure: the clock is passed in (seconds, monotonic); token events are handed in by the node.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from ..config import non_negative

ANONYMOUS = "anonymous"


@dataclass(frozen=True)
class LeaseParams:
    """``[nodes.bridge.params.lease]``. Times [s]."""

    enabled: bool = True                  # false: any source commands, as before the lease
    # Commands without a Zenoh source identity (raw Zenoh publishers): one source "anonymous"
    # (true), or refused (false).
    anonymous: bool = True
    # The holder's accepted commands stop this long -> the lease lapses; 0: the safety
    # engine's t_safe_s (the watchdog has vented by then).
    lapse_s: float = field(default=0.0, metadata={"check": non_negative})


class CommandLease:
    """Who may command, one source at a time (see the module docstring)."""

    def __init__(self, params: LeaseParams | None = None, *, lapse_s: float) -> None:
        self.params = p = params or LeaseParams()
        self.lapse_s = p.lapse_s or lapse_s
        self.holder = ""                  # a zid, ANONYMOUS, or "" (free)
        self.since_s = 0.0                # when the holder took it
        self.t_last_s = 0.0               # the holder's last accepted command
        # zid -> the node names with a token on it (several: a composed process's one session)
        self.alive: dict[str, set[str]] = {}
        self.refused = 0
        self.last_refused = ""            # label of the last source refused
        self.taken = 0                    # how many times the lease was taken
        self.events: deque[str] = deque(maxlen=64)   # for the node's log; drained by it

    # --- names ----------------------------------------------------------------------------
    def label(self, source: str) -> str:
        """``controller@1a2b3c4d`` (node name from its token, the zid's first 8 hex digits)."""
        if source == ANONYMOUS or not source:
            return ANONYMOUS
        return f"{'+'.join(sorted(self.alive.get(source, ()))) or '?'}@{source[:8]}"

    @property
    def holder_label(self) -> str:
        return self.label(self.holder) if self.holder else ""

    # --- inputs ---------------------------------------------------------------------------
    def check(self, source: str, now_s: float) -> str:
        """Whether a command from ``source`` (a zid, "" if it carried none) may go on to the
        safety engine: "" if so, else why not (counted)."""
        if not self.params.enabled:
            return ""
        if not source:
            if not self.params.anonymous:
                return self._refuse(ANONYMOUS, "the command carries no Zenoh source identity (not "
                                    "sent by a umarm node) and lease.anonymous is false")
            source = ANONYMOUS
        if not self.holder:
            if source != ANONYMOUS and source not in self.alive:
                return self._refuse(source, f"its session {source[:8]} has no liveliness token "
                                    "(yet): the lease goes only to a source the bridge can watch")
            return ""
        if source == self.holder:
            return ""
        return self._refuse(source, (
            f"the command lease is held by {self.holder_label} (for {now_s - self.since_s:.1f} s); "
            "it lapses when that node exits, after "
            f"{self.lapse_s:g} s without its commands, or on an E-stop reset"))

    def _refuse(self, source: str, why: str) -> str:
        self.refused += 1
        self.last_refused = self.label(source)
        return f"from {self.last_refused}: {why}"

    def accepted(self, source: str, now_s: float) -> None:
        """The safety engine accepted a command that :meth:`check` let through."""
        if not self.params.enabled:
            return
        source = source or ANONYMOUS
        if not self.holder:
            self.holder, self.since_s = source, now_s
            self.taken += 1
            self.events.append(f"command lease taken by {self.holder_label}")
        if source == self.holder:
            self.t_last_s = now_s

    def session(self, zid: str, node: str, alive: bool, now_s: float) -> None:
        """A session token came (``alive``) or went. In a composed process one session carries
        several nodes' tokens: any of them going releases a lease held by that session (the
        process is going down, or the node that commanded has gone)."""
        if alive:
            self.alive.setdefault(zid, set()).add(node)
            return
        if zid == self.holder:
            whose = "its" if self.alive.get(zid, set()) <= {node} else f"{node}'s (on its session)"
            self.release(now_s, f"{whose} liveliness token went (the node exited or lost its session)")
        names = self.alive.get(zid)
        if names is not None:
            names.discard(node)
            if not names:
                del self.alive[zid]

    def expire(self, now_s: float) -> None:
        """Lapse the lease if the holder's commands stopped for ``lapse_s``. The bridge calls it
        after the safety engine's tick, so with ``lapse_s = t_safe_s`` the watchdog's safe
        state (the vent) always comes first and the next holder starts from it."""
        if self.holder and now_s - self.t_last_s >= self.lapse_s:
            self.release(now_s, f"no command from it for {self.lapse_s:g} s")

    def release(self, now_s: float, why: str) -> None:
        if self.holder:
            self.events.append(f"command lease released by {self.holder_label}: {why}")
            self.holder = ""

    def take_events(self) -> list[str]:
        out = list(self.events)
        self.events.clear()
        return out
