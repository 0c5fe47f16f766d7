"""Composition: several nodes of one host in one OS process, on one Zenoh session.

    [nodes.estimator]
    process = "loop"
    [nodes.controller]
    process = "loop"
    [nodes.bridge]
    process = "loop"

``umarm up`` starts such a group as one process (``umarm compose loop``). Each node runs its
own ``main(ctx)``, unchanged, on a thread of its own, with its own loop, inputs, timers and
health; only the session is shared (``NodeContext.session``).

Delivery. A typed subscription of a composed node is declared on Zenoh for remote samples
only; the process's own publishers put each payload into the matching subscriptions' buffers
themselves (:class:`nodes.runtime.LocalRoutes`), then hand it to Zenoh, which sends it to the
subscribers elsewhere. The payload, its arrival stamp and its source id are those a Zenoh
delivery would bring, so decoding, validation, the stale checks and the bridge's lease work as
before; ``umarm topic echo``, the recorder, the viewer and the other host see every message.
Raw subscriptions (viewers, introspection) keep Zenoh's own same-session delivery.

Stopping. The main thread owns SIGINT/SIGTERM and asks every node to stop
(:meth:`Node.on_stop_request`): the bridge runs its stop sequence in its own loop as it does
alone. A node whose ``main`` returns or raises when no stop was asked stops the others, and the
process exits non-zero: the launcher restarts the group whole (its nodes share ``restart``; the
profile refuses a group that does not). A node that does not stop is left behind: the process exits
without it once its bridge has finished its stop sequence (at most ``stop_timeout_s``, within
the launcher's 5 s) and the others had ``other_timeout_s``.

The interpreter lock. The nodes' threads share one GIL, and a thread that computes keeps a
woken one waiting until it blocks, or for CPython's switch interval (5 ms). Two orderings keep
the critical path (state -> command -> bus line) first: a publisher wakes its in-process
subscribers before Zenoh's put, which releases the lock, so the woken node takes it there; and
the controller's gravity feedforward (~0.6 ms of Python) runs ``FF_AFTER_S`` after its command,
not while the bridge beside it writes that command. A shorter switch interval was worse
(measured: p50 3.5 ms at 0.2 ms against 2.6 ms at 5 ms): the bridge was interrupted mid-write.

What it does not isolate. A node stuck in Python (a handler that never returns, or spins) stops
only its own loop: the others' threads run on, so the bridge's watchdog sees the commands stop
and vents (``tests/test_compose.py`` proves both kinds). A node stuck in C code that holds the
GIL, or one that crashes the interpreter (a segfault in an extension), takes the whole process
with it, the bridge's watchdog included; in one process per node it would take only itself.
That is why one process per node stays the default (docs/architecture.md, "Composition").
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

from .errors import ConfigError
from .profile import Profile, load_profile
from .runtime import LocalRoutes, NodeContext
from .signals import on_stop_signals

log = logging.getLogger("umarm.compose")


class ComposedProcess:
    """The stop requests of one composed process: who to tell, and whether it was asked."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._fns: list[Callable[[], None]] = []
        self._lock = threading.Lock()
        self.reason = ""
        self.requests = 0
        self.local = LocalRoutes()        # the nodes' subscriptions, for in-process delivery

    @property
    def stopping(self) -> bool:
        return self.requests > 0

    def on_stop(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` on each stop request (at once if one came before it registered)."""
        with self._lock:
            self._fns.append(fn)
            n = self.requests
        for _ in range(n):
            fn()

    def request_stop(self, reason: str) -> None:
        """Ask every node to stop; a second request is passed on too (the bridge's "stop now")."""
        with self._lock:
            self.requests += 1
            self.reason = self.reason or reason
            fns = list(self._fns)
        for fn in fns:
            try:
                fn()
            except Exception:
                log.exception("stop request to %s failed", getattr(fn, "__qualname__", fn))


@dataclasses.dataclass
class _Member:
    name: str
    ctx: NodeContext
    main: Callable[[NodeContext], int | None]
    thread: threading.Thread | None = None
    rc: int | None = None


def members_of(prof: Profile, process: str, host: str | None, only: list[str] | None = None) -> list[str]:
    """The node names of ``process`` on ``host``; errors name the profile and the key."""
    host_name, _ = prof.host(host)
    groups = prof.processes_on(host_name)
    if process not in groups:
        raise ConfigError(prof.file, "nodes", f"no process {process!r} on host {host_name}; its "
                          f"processes are {sorted(groups)}")
    names = groups[process]
    if only:
        unknown = sorted(set(only) - set(names))
        if unknown:
            raise ConfigError(prof.file, "nodes", f"not nodes of process {process!r}: {unknown}; it "
                              f"has {names}")
        names = [n for n in names if n in only]
    return names


def run_process(profile: str | Path | Profile, process: str, host: str | None = None,
                router: str | None = None, only: list[str] | None = None,
                stop_timeout_s: float = 4.8, other_timeout_s: float = 1.0) -> int:
    """Run ``process``'s nodes until a signal or until one of them ends; returns 0 on a clean
    stop, else the first non-zero exit code of a node (1 if a node ended by itself with 0)."""
    import zenoh

    prof = profile if isinstance(profile, Profile) else load_profile(profile)
    names = members_of(prof, process, host, only)
    members = []
    for n in names:
        ctx = NodeContext.from_profile(prof, n, host, router)
        members.append(_Member(n, ctx, importlib.import_module(prof.module_of(n)).main))
    session = zenoh.open(members[0].ctx.zenoh_config())
    proc = ComposedProcess(process)
    on_stop_signals(lambda sig: proc.request_stop(f"signal {sig}"))
    log.info("process %s (pid %d): nodes %s on one Zenoh session %s", process, os.getpid(),
             ", ".join(names), session.zid())
    done = threading.Event()

    def serve(m: _Member) -> None:
        try:
            m.rc = int(m.main(m.ctx) or 0)
        except BaseException:
            log.exception("node %s failed", m.name)
            m.rc = 1
        finally:
            done.set()

    for m in members:
        m.ctx = dataclasses.replace(m.ctx, session=session, process=proc)
        m.thread = threading.Thread(target=serve, args=(m,), name=m.name, daemon=True)
        m.thread.start()
    rc = 0
    t_stop: float | None = None
    while True:
        done.wait(0.1)
        done.clear()
        ended = [m for m in members if m.rc is not None]
        for m in ended:
            if not proc.stopping:
                log.error("node %s ended (exit code %d) while nobody asked it to: stopping %s",
                          m.name, m.rc, ", ".join(x.name for x in members if x.rc is None) or "nothing")
                rc = m.rc or 1
                proc.request_stop(f"{m.name} ended")
            elif m.rc and not rc:
                rc = m.rc
        if len(ended) == len(members):
            break
        if proc.stopping:
            t_stop = t_stop or time.monotonic()
            # a bridge's stop sequence takes its time (its own shutdown_timeout_s bounds it);
            # the others have nothing to finish
            bridge_left = any(m.rc is None and m.ctx.profile.node(m.name).kind == "bridge" for m in members)
            if time.monotonic() - t_stop > (stop_timeout_s if bridge_left else other_timeout_s):
                stuck = [m.name for m in members if m.rc is None]
                log.error("%s did not stop within %.1f s: exiting without %s", ", ".join(stuck),
                          stop_timeout_s, "it" if len(stuck) == 1 else "them")
                logging.shutdown()
                os._exit(rc or 1)       # a stuck thread may be inside the session: no close
    session.close()
    return rc
