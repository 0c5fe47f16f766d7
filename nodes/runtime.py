"""A node on a Zenoh session: typed publishers and subscribers, one loop, health, clean exit.

Zenoh delivers samples on its own threads. A callback here only appends the raw payload and
its arrival time to the subscription's buffer and wakes the node's loop; it never decodes,
blocks or calls Zenoh. The loop (the node's main thread) decodes, validates, counts invalid
samples and calls the node's handlers, then runs due timers. So a node's code is
single-threaded: handlers, timers and anything ``post``-ed from other threads never race.

    node = Node(ctx)
    pub = node.publisher(PressureCommand)
    node.subscribe(JointState, on_state)          # latest-only (control)
    node.subscribe(EStop, on_estop, latest=False) # every sample, in order
    node.every(0.1, publish_status)
    node.run()                                    # until SIGINT/SIGTERM or node.stop()

``with Node(ctx) as node:`` closes it (and its session, if it opened one) on the way out, also
on an error before ``run``.

A malformed sample is counted (``invalid`` in the health message), logged at most once per
second per subscription, and dropped; it never reaches a handler and never raises into Zenoh.

A command from another host of the profile (its class has ``MAX_AGE_S``; its header's ``host``
is not ours) is admitted only if the link to that host is up, it was sent after the link last
came up, and its age -- arrival time less ``t_sent_ns`` moved onto our clock by the offset the
host's router measured -- is within ``MAX_AGE_S``; otherwise it is dropped and counted
(``stale_dropped``), never handed to a handler. An E-stop ``engage`` is always admitted. The
link view comes from ``link/<our host>`` (:class:`schemas.LinkStatus`, published by the router).

Identity. Every sample a :class:`Publisher` sends carries Zenoh's source info: the publisher's
id, whose ``zid`` is this node's session id, and its ``seq``. Besides ``alive/<node>`` each
node declares ``alive/<node>/<zid>``, so a receiver can tell which node, in which session, sent
a sample and whether that session is still alive (the bridge's command lease:
``subscribe(..., source=True)`` and :meth:`Node.watch_liveliness`).
"""

from __future__ import annotations

import faulthandler
import heapq
import itertools
import logging
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np

from schemas import Codec, EStop, Health, LinkStatus, Message, SchemaError
from schemas.keys import key as make_key
from schemas.keys import liveliness_key, session_key

from .arm.description import ArmDescription, load_arm
from .config import parse
from .profile import Profile, load_profile
from .signals import on_stop_signals

M = TypeVar("M", bound=Message)
P = TypeVar("P")

log = logging.getLogger("umarm.runtime")


def setup_logging(level: str | int | None = None) -> None:
    """Logging, and ``kill -USR1 PID`` printing every thread's Python stack to the log: where a
    stuck node is stuck, without stopping it."""
    level = level or os.environ.get("UMARM_LOG", "INFO")
    logging.basicConfig(level=level, format="%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    try:
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    except (AttributeError, OSError, ValueError):
        pass        # no SIGUSR1 (Windows), or stderr is not a file (a CLI run inside a test)


@dataclass
class NodeContext:
    """Everything a node needs to start: who it is, where it runs, the arm, its parameters."""

    name: str
    profile: Profile
    host: str
    arm: ArmDescription
    params: dict[str, Any]
    router: str | None = None          # override of the host's router endpoint
    # In a composed process (nodes/compose.py): the process's one Zenoh session, and the
    # process itself, which asks its nodes to stop (its main thread has the signals).
    session: Any = None
    process: Any = None

    @property
    def robot(self) -> str:
        return self.profile.robot

    def parse_params(self, cls: type[P]) -> P:
        """The node's ``params`` table as a frozen dataclass; errors name the profile and key."""
        return parse(cls, self.params, file=self.profile.file, key=f"nodes.{self.name}.params")

    def zenoh_config(self) -> Any:
        return self.profile.zenoh_config(self.host, role="node", router_override=self.router)

    def key(self, rel: str | type[Message], **names: str) -> str:
        return make_key(self.robot, rel, **names)

    @classmethod
    def from_profile(cls, profile: str | Path | Profile, node: str, host: str | None = None,
                     router: str | None = None) -> NodeContext:
        prof = profile if isinstance(profile, Profile) else load_profile(profile)
        spec = prof.node(node)
        host_name, _ = prof.host(host or spec.host)
        return cls(name=node, profile=prof, host=host_name, arm=load_arm(prof.arm_path),
                   params=dict(spec.params), router=router)


@dataclass(frozen=True)
class PeerLink:
    """One other host as this host's router sees it (from ``link/<host>``)."""

    alive: bool
    synced: bool
    offset_ns: int          # its clock minus ours
    up_since_ns: int        # when the link last came up, on our clock


class Throttle:
    """At most one event per ``period_s`` per key: for logging errors inside loops."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_ns = int(period_s * 1e9)
        self._last: dict[str, int] = {}
        self.suppressed: dict[str, int] = {}

    def ready(self, key: str) -> bool:
        now = time.monotonic_ns()
        if now - self._last.get(key, -self.period_ns) >= self.period_ns:
            self._last[key] = now
            return True
        self.suppressed[key] = self.suppressed.get(key, 0) + 1
        return False

    def take_suppressed(self, key: str) -> int:
        return self.suppressed.pop(key, 0)


class Sender:
    """Zenoh puts off a node's own thread: one thread, in order, a bounded queue.

    A put can wait inside Zenoh: a blocking push can hold up a router (eclipse-zenoh/zenoh
    #1876), and a link that is cut fills its queue until the lease runs out. The bridge's loop
    is its watchdog -- the tick that holds, then vents, when commands stop -- so its status
    puts must never wait there (:meth:`Node.use_sender`). Here the node's thread queues the
    payload and goes on, and this thread hands them to Zenoh. When Zenoh cannot take them the
    queue fills, and the oldest are dropped and counted, as Zenoh's congestion control (DROP,
    every publisher's) would drop them. A put that took long is logged with the count."""

    SLOW_S = 0.1

    def __init__(self, name: str, maxlen: int = 512) -> None:
        self.name = name
        self._q: deque = deque(maxlen=maxlen)
        self._cv = threading.Condition(threading.Lock())
        self._thread: threading.Thread | None = None
        self._closed = False
        self._busy = False
        self.dropped = 0
        self.sent = 0
        self._log = logging.getLogger("umarm.runtime")

    def put(self, pub: Any, payload: bytes, source_info: Any) -> None:
        with self._cv:
            if self._closed:
                return                      # the session is going: nothing would reach it
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
            self._q.append((pub, payload, source_info))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=f"{self.name}-sender", daemon=True)
                self._thread.start()
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._closed:
                    self._cv.wait()
                if not self._q:
                    return
                pub, payload, si = self._q.popleft()
                self._busy = True
                dropped0 = self.dropped
            t0 = time.monotonic()
            try:
                pub.put(payload, source_info=si)
                self.sent += 1
            except Exception as e:          # an undeclared publisher at shutdown, a closed session
                self._log.debug("put on %s failed: %s", getattr(pub, "key_expr", "?"), e)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()
            dt = time.monotonic() - t0
            if dt > self.SLOW_S:
                self._log.warning("a Zenoh put on %s took %.2f s (%d dropped meanwhile); the nodes' "
                                  "threads went on", getattr(pub, "key_expr", "?"), dt,
                                  self.dropped - dropped0)

    def flush(self, timeout_s: float) -> bool:
        """Wait until everything queued is handed to Zenoh (or ``timeout_s``); True if it was."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._q or self._busy:
                left = deadline - time.monotonic()
                if left <= 0 or self._thread is None:
                    return not self._q and not self._busy
                self._cv.wait(left)
        return True

    def close(self, timeout_s: float = 0.5) -> None:
        """Send what is queued (for at most ``timeout_s``: the last status messages of a
        shutdown), then stop."""
        self.flush(timeout_s)
        with self._cv:
            self._closed = True
            self._q.clear()
            self._cv.notify_all()


class LocalRoutes:
    """A composed process's typed subscriptions (nodes/compose.py), for its publishers to hand
    their messages to directly.

    Such a subscription is declared on Zenoh for remote samples only, and a publisher of the
    process hands each message to the matching ones itself before it packs the payload and
    gives it to Zenoh (which then sends it to remote subscribers only). What it hands over is
    the message decoding that payload would give (``Codec.check_local``: validated by the encoding, the
    header stamped, the arrays read-only copies), with the arrival stamp and the source id a
    Zenoh delivery would bring, so the stale checks are the same. Gained: no trip through
    Zenoh's routing and back into Python, no decoding, and the receiving node's handler runs
    before the publisher gives up the interpreter lock in Zenoh's put."""

    def __init__(self) -> None:
        self._subs: list[Subscription] = []
        self._lock = threading.Lock()
        self.version = 0

    def add(self, sub: Subscription) -> None:
        with self._lock:
            self._subs.append(sub)
            self.version += 1

    def remove(self, sub: Subscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)
                self.version += 1

    def matching(self, keyexpr: str) -> list[Subscription]:
        import zenoh

        k = zenoh.KeyExpr(keyexpr)
        with self._lock:
            return [s for s in self._subs if k.intersects(zenoh.KeyExpr(s.keyexpr))]


class _Input:
    """What every input of a node shares: a bounded buffer filled by a Zenoh callback, drained
    by the loop, and the counts the health message reports."""

    def __init__(self, node: Node, keyexpr: str, maxlen: int, wake: bool = True) -> None:
        self.node = node
        self.keyexpr = keyexpr
        self._wake = wake
        self._buf: deque = deque(maxlen=maxlen)
        self.received = 0
        self.taken = 0
        self.invalid = 0
        self.stale = 0                 # cross-host commands dropped as stale (see the module doc)
        self._decl: Any = None

    def _push(self, item: Any) -> None:
        """Zenoh's thread: append and wake (unless the input is read only when the loop runs
        for other reasons), nothing else."""
        self._buf.append(item)
        self.received += 1
        if self._wake:
            self.node._wake.set()

    def _items(self):
        buf = self._buf
        while buf:
            try:
                item = buf.popleft()
            except IndexError:
                return
            self.taken += 1
            yield item

    @property
    def dropped(self) -> int:
        return max(0, self.received - self.taken - len(self._buf))

    def close(self) -> None:
        self._decl.undeclare()


class Subscription(_Input, Generic[M]):
    """A typed input of a node. ``latest`` keeps only the newest sample (control streams)."""

    def __init__(self, node: Node, cls: type[M], keyexpr: str,
                 handler: Callable[[M], None] | None, latest: bool, depth: int,
                 source: bool = False, wake: bool = True) -> None:
        super().__init__(node, keyexpr, 1 if latest else depth, wake)
        self.cls = cls
        self.handler = handler
        self.last: M | None = None
        self.last_rx_ns = 0            # time.time_ns() of the newest valid sample's arrival
        self.last_rx_mono_ns = 0
        # source=True: the Zenoh session id (hex) of the sample being handled, from its source
        # info ("" when the publisher sent none: not a umarm node)
        self.last_source = ""
        cb = self._on_sample_with_source if source else self._on_sample
        self._local = node.local_routes
        if self._local is None:
            self._decl = node.session.declare_subscriber(keyexpr, cb)
        else:                                  # the process's own publishers hand samples in
            import zenoh

            self._decl = node.session.declare_subscriber(keyexpr, cb, allowed_origin=zenoh.Locality.REMOTE)
            self._local.add(self)

    def _on_sample(self, sample: Any) -> None:
        self._push((sample.payload.to_bytes(), time.time_ns(), ""))

    def _on_sample_with_source(self, sample: Any) -> None:
        si = sample.source_info
        sid = si.source_id if si is not None else None
        self._push((sample.payload.to_bytes(), time.time_ns(), str(sid.zid) if sid is not None else ""))

    def _drain(self) -> None:
        for payload, t_rx, src in self._items():
            self._handle(payload, t_rx, src)

    def _handle(self, payload: bytes | Message, t_rx: int, src: str) -> None:
        """``payload``: a sample's bytes, or the message a publisher of this process already
        validated (``Codec.check_local``)."""
        if isinstance(payload, Message):
            msg = payload
            if type(msg) is not self.cls:      # a key shared by two types: as decoding would say
                self.invalid += 1
                self.node._invalid_log(self.keyexpr, SchemaError(
                    self.cls.__name__, "_m", f"message is {type(msg).__name__!r}, expected "
                                             f"{self.cls.__name__!r}"))
                return
        else:
            try:
                msg = self.node.codec.decode(self.cls, payload)
            except SchemaError as e:
                self.invalid += 1
                self.node._invalid_log(self.keyexpr, e)
                return
        why = self.node.stale_reason(msg, t_rx)
        if why:
            self.stale += 1
            self.node._stale_log(self.keyexpr, msg, why)
            return
        self.last = msg
        self.last_rx_ns = t_rx
        self.last_rx_mono_ns = time.monotonic_ns()
        self.last_source = src
        if self.handler is not None:
            self.node._call(self.handler, msg)

    def _deliver(self, item: tuple[Message, int, str]) -> None:
        """A publisher of the same process hands a sample over (LocalRoutes). When this node's
        loop is idle (its lock free) and nothing is queued ahead, the handler runs at once on
        the publisher's thread -- no wake, no hand-over of the interpreter lock; otherwise
        the sample is queued and the loop woken, as from Zenoh."""
        node = self.node
        if self._buf or not self._wake or node._closed or not node._busy.acquire(blocking=False):
            self._push(item)
            return
        try:
            self.received += 1
            self.taken += 1
            self._handle(*item)
        finally:
            node._busy.release()

    def close(self) -> None:
        if self._local is not None:
            self._local.remove(self)
        super().close()

    def age_s(self) -> float:
        """Seconds since the newest valid sample arrived (inf if none yet)."""
        if not self.last_rx_mono_ns:
            return float("inf")
        return (time.monotonic_ns() - self.last_rx_mono_ns) / 1e9


class RawSubscription(_Input):
    """Undecoded samples of any key (viewers, introspection): handler(key, payload, t_rx_ns)."""

    def __init__(self, node: Node, keyexpr: str, handler: Callable[[str, bytes, int], None],
                 depth: int) -> None:
        super().__init__(node, keyexpr, depth)
        self.handler = handler
        self._decl = node.session.declare_subscriber(keyexpr, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        self._push((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def _drain(self) -> None:
        for k, payload, t_rx in self._items():
            self.node._call(self.handler, k, payload, t_rx)


class LivelinessWatch(_Input):
    """Liveliness tokens matching ``keyexpr``, present ones first (history): handler(key, alive)
    in the loop, ``alive`` False when a token goes (its node exited or lost its session)."""

    def __init__(self, node: Node, keyexpr: str, handler: Callable[[str, bool], None]) -> None:
        import zenoh

        super().__init__(node, keyexpr, 4096)
        self.handler = handler
        self._put = zenoh.SampleKind.PUT
        self._decl = node.session.liveliness().declare_subscriber(keyexpr, self._on_sample, history=True)

    def _on_sample(self, sample: Any) -> None:
        self._push((str(sample.key_expr), sample.kind == self._put))

    def _drain(self) -> None:
        for k, alive in self._items():
            self.node._call(self.handler, k, alive)


class Publisher(Generic[M]):
    """A typed output. ``put`` validates, stamps ``seq`` and ``t_sent_ns`` and sends, with
    Zenoh's source info (this publisher's id, the sample's ``seq``): who sent it."""

    def __init__(self, node: Node, cls: type[M], keyexpr: str, express: bool,
                 priority: Any = None) -> None:
        import zenoh

        self.node = node
        self.cls = cls
        self.keyexpr = keyexpr
        self.seq = 0
        kwargs: dict[str, Any] = {"express": express,
                                  "congestion_control": zenoh.CongestionControl.DROP}
        if priority is not None:
            kwargs["priority"] = priority
        self._pub = node.session.declare_publisher(keyexpr, **kwargs)
        self._id = self._pub.id
        self._zid = str(self._id.zid)
        self._source_info = zenoh.SourceInfo
        self._local = node.local_routes
        self._local_version = -1
        self._local_subs: list[Subscription] = []

    def put(self, msg: M) -> bytes:
        if not isinstance(msg, self.cls):
            raise TypeError(f"publisher of {self.cls.__name__} got {type(msg).__name__}")
        self.seq += 1
        if self._local is not None and self._local_version != self._local.version:
            self._local_version = self._local.version
            self._local_subs = self._local.matching(self.keyexpr)
        if self._local_subs:                  # only ever filled in a composed process
            # the subscribers get the message decoding the payload would give, without decoding,
            # and before the payload is packed: the loop's next hop does not wait for remote bytes
            wire, local = self.node.codec.check_local(msg, seq=self.seq, host=self.node.host)
            t_rx = time.time_ns()
            for sub in self._local_subs:
                sub._deliver((local, t_rx, self._zid))
            payload = self.node.codec.pack(wire)
        else:
            payload = self.node.codec.encode(msg, seq=self.seq, host=self.node.host)
        si = self._source_info(self._id, self.seq & 0xFFFFFFFF)
        if self.node.sender is not None:
            self.node.sender.put(self._pub, payload, si)
        else:
            self._pub.put(payload, source_info=si)
        return payload

    def close(self) -> None:
        self._pub.undeclare()


class Queryable(_Input):
    """Answers queries in the node's loop: handler(payload bytes) -> reply payload bytes."""

    def __init__(self, node: Node, keyexpr: str, handler: Callable[[bytes], bytes]) -> None:
        super().__init__(node, keyexpr, 64)
        self.handler = handler
        self._decl = node.session.declare_queryable(keyexpr, self._push)

    def _drain(self) -> None:
        for query in self._items():
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                reply = self.handler(payload)
            except SchemaError as e:
                self.invalid += 1
                self.node._invalid_log(self.keyexpr, e)
                query.reply_err(str(e).encode())
            except Exception as e:  # a handler bug must not leave the caller waiting
                self.node.errors += 1
                self.node.log.exception("query handler on %s failed", self.keyexpr)
                query.reply_err(f"{type(e).__name__}: {e}".encode())
            else:
                query.reply(self.keyexpr, reply)
            finally:
                query.drop()


class Node:
    """One service: a Zenoh session, its inputs and outputs, and the loop that runs them."""

    def __init__(self, ctx: NodeContext, *, session: Any = None, health: bool = True) -> None:
        import zenoh

        self.ctx = ctx
        self.name = ctx.name
        self.host = ctx.host
        self.log = logging.getLogger(f"umarm.{ctx.name}")
        self.peers: dict[str, PeerLink] = {}    # this host's view of the others (link/<host>)
        self.codec = Codec(ctx.arm.dims)
        session = session if session is not None else ctx.session
        self._own_session = session is None
        # a composed process's in-process delivery (LocalRoutes), None in a process of its own
        self.local_routes: LocalRoutes | None = getattr(ctx.process, "local", None)
        # a thread for this node's puts (use_sender); None: they run on the caller's thread
        self.sender: Sender | None = None
        self.session = session if session is not None else zenoh.open(ctx.zenoh_config())
        self._wake = threading.Event()
        self._stop = threading.Event()
        # held while the loop works (inputs, posts, timers) and while a composed neighbour's
        # publisher runs one of this node's handlers on its own thread (Subscription._deliver):
        # the node's state is only ever touched by one thread at a time
        self.busy = self._busy = threading.Lock()
        self._subs: list[_Input] = []
        self._pubs: list[Publisher] = []
        self._timers: list[tuple[int, int, int, Callable[[], None]]] = []  # (due_ns, id, period_ns, fn)
        self._timer_ids = itertools.count()
        self._cancelled: set[int] = set()
        self._posted: deque[Callable[[], None]] = deque()
        self._on_close: list[Callable[[], None]] = []
        self._throttle = Throttle(1.0)
        self._durations_ns: deque[int] = deque(maxlen=4096)
        self._iterations = 0
        self._iter_mark = (time.monotonic_ns(), 0)
        self.t_start_mono_ns = time.monotonic_ns()
        self.errors = 0
        self._closed = False
        self._token = self.session.liveliness().declare_token(liveliness_key(ctx.robot, ctx.name))
        self.zid = str(self.session.zid())        # this node's Zenoh identity (source info)
        self._session_token = self.session.liveliness().declare_token(
            session_key(ctx.robot, ctx.name, self.zid))
        # the bridge names a command source by it (node@zid[:8]): say which process is which
        self.log.info("zenoh session %s (pid %d)", self.zid, os.getpid())
        if health:
            self._health_pub = self.publisher(Health, key=ctx.key(Health, node=ctx.name), express=False)
            self.every(1.0, self._publish_health)
        if len(ctx.profile.spec.hosts) > 1:
            self.subscribe(LinkStatus, self._on_link, key=ctx.key(LinkStatus, host=ctx.host))

    # --- declarations ----------------------------------------------------------------------
    def use_sender(self) -> None:
        """Put through a thread of this node's own (:class:`Sender`), so that a put waiting
        inside Zenoh never holds up this node's loop (the bridge's: its tick is the watchdog).
        In-process delivery to a composed neighbour stays on the publisher's thread."""
        if self.sender is None:
            self.sender = Sender(self.name)

    def publisher(self, cls: type[M], *, key: str | None = None, express: bool = True,
                  priority: Any = None) -> Publisher[M]:
        pub = Publisher(self, cls, key or self.ctx.key(cls), express, priority)
        self._pubs.append(pub)
        return pub

    def subscribe(self, cls: type[M], handler: Callable[[M], None] | None = None, *,
                  key: str | None = None, latest: bool = True, depth: int = 256,
                  source: bool = False, wake: bool = True) -> Subscription[M]:
        """``source``: keep each sample's publisher session id (``Subscription.last_source``).
        ``wake=False``: a sample does not wake the loop; it is taken when the loop next runs
        (its timers, other inputs): for state read now and then, not acted on."""
        sub = Subscription(self, cls, key or self.ctx.key(cls), handler, latest, depth, source, wake)
        self._subs.append(sub)
        return sub

    def watch_liveliness(self, keyexpr: str, handler: Callable[[str, bool], None]) -> LivelinessWatch:
        """Call ``handler(key, alive)`` in the loop for each token matching ``keyexpr``: the
        present ones at once, then as they come and go."""
        w = LivelinessWatch(self, keyexpr, handler)
        self._subs.append(w)
        return w

    def subscribe_raw(self, keyexpr: str, handler: Callable[[str, bytes, int], None], *,
                      depth: int = 4096) -> RawSubscription:
        sub = RawSubscription(self, keyexpr, handler, depth)
        self._subs.append(sub)
        return sub

    def queryable(self, rel_key: str, handler: Callable[[bytes], bytes]) -> Queryable:
        q = Queryable(self, self.ctx.key(rel_key), handler)
        self._subs.append(q)
        return q

    def every(self, period_s: float, fn: Callable[[], None], *, first_s: float | None = None) -> int:
        """Call ``fn`` from the loop every ``period_s``; returns an id for :meth:`cancel`."""
        if period_s <= 0:
            raise ValueError(f"timer period must be > 0, got {period_s}")
        tid = next(self._timer_ids)
        period = int(period_s * 1e9)
        first = period if first_s is None else int(first_s * 1e9)
        heapq.heappush(self._timers, (time.monotonic_ns() + first, tid, period, fn))
        self._wake.set()
        return tid

    def after(self, delay_s: float, fn: Callable[[], None]) -> int:
        tid = next(self._timer_ids)
        heapq.heappush(self._timers, (time.monotonic_ns() + int(delay_s * 1e9), tid, 0, fn))
        self._wake.set()
        return tid

    def cancel(self, timer_id: int) -> None:
        self._cancelled.add(timer_id)

    def post(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` in the loop soon. Safe from any thread (sockets, serial readers)."""
        self._posted.append(fn)
        self._wake.set()

    def wake(self) -> None:
        self._wake.set()

    def on_close(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` at shutdown, before the session closes (e.g. the bridge's stop sequence)."""
        self._on_close.append(fn)

    # --- the loop --------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()
        self._wake.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def install_signals(self) -> None:
        """SIGINT/SIGTERM stop the loop (for nodes that drive :meth:`spin_once` themselves)."""
        self.on_stop_request(lambda: self.stop())

    def on_stop_request(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` (from another thread) each time the process is asked to stop: SIGINT or
        SIGTERM, or in a composed process its own stop (a signal to it, a node of it gone)."""
        if self.ctx.process is not None:
            self.ctx.process.on_stop(fn)
        else:
            on_stop_signals(lambda _sig: fn())          # not in the handler: nodes/signals.py

    def run(self, *, until: Callable[[], bool] | None = None, install_signals: bool = True) -> None:
        """Serve until SIGINT/SIGTERM, :meth:`stop` or ``until()``; then close."""
        if install_signals:
            self.install_signals()
        try:
            while not self._stop.is_set():
                self.spin_once()
                if until is not None and until():
                    break
        finally:
            self.close()

    def spin_once(self, max_wait_s: float = 0.5) -> None:
        """Wait for input or the next timer (at most ``max_wait_s``), then process it."""
        now = time.monotonic_ns()
        timeout = max_wait_s
        if self._timers:
            timeout = min(timeout, max(0.0, (self._timers[0][0] - now) / 1e9))
        if timeout > 0:
            self._wake.wait(timeout)
        self._wake.clear()
        with self._busy:
            self._work()

    def _work(self) -> None:
        t0 = time.perf_counter_ns()
        worked = False
        for s in self._subs:
            if s._buf:
                s._drain()
                worked = True
        while self._posted:
            fn = self._posted.popleft()
            self._call(fn)
            worked = True
        now = time.monotonic_ns()
        while self._timers and self._timers[0][0] <= now:
            due, tid, period, fn = heapq.heappop(self._timers)
            if tid in self._cancelled:
                self._cancelled.discard(tid)
                continue
            if period:
                # Re-arm from the due time (no drift); skip missed periods instead of bursting.
                nxt = due + period
                if nxt <= now:
                    nxt = now + period - (now - due) % period
                heapq.heappush(self._timers, (nxt, tid, period, fn))
            self._call(fn)
            worked = True
        if worked:
            self._iterations += 1
            self._durations_ns.append(time.perf_counter_ns() - t0)

    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:
            self.errors += 1
            if self._throttle.ready(f"err:{getattr(fn, '__qualname__', fn)}"):
                self.log.exception("handler %s failed (errors so far: %d)",
                                   getattr(fn, "__qualname__", fn), self.errors)

    # --- commands across hosts ----------------------------------------------------------------
    def _on_link(self, m: LinkStatus) -> None:
        for i, peer in enumerate(m.peers):
            self.peers[peer] = PeerLink(bool(m.alive[i]), bool(m.synced[i]),
                                        int(round(float(m.offset_ms[i]) * 1e6)), int(m.up_since_ns[i]))

    def stale_reason(self, msg: Message, t_rx_ns: int) -> str:
        """Why a command from another host must not act ("" if it may): see the module doc."""
        limit = msg.MAX_AGE_S
        if limit is None or not msg.host or msg.host == self.host:
            return ""
        if isinstance(msg, EStop) and msg.action == "engage":
            return ""
        peer = self.peers.get(msg.host)
        if peer is None:
            known = msg.host in self.ctx.profile.spec.hosts
            return "no link view of that host yet" if known else "from a host not in the profile"
        if not peer.alive:
            return "the link to that host is down"
        if not peer.synced:
            return "that host's clock offset is not measured yet"
        t_sent = msg.t_sent_ns - peer.offset_ns             # on our clock
        if t_sent < peer.up_since_ns:
            return "sent before the link came back"
        age = (t_rx_ns - t_sent) / 1e9
        if age > limit:
            return f"{age:.3f} s old (limit {limit} s)"
        return ""

    def message_age_s(self, msg: Message, t_rx_ns: int | None = None) -> float | None:
        """Age [s] of ``msg`` since it was sent, on our clock (the sender's offset applied);
        None if it carries no send time."""
        if not msg.t_sent_ns:
            return None
        offset = 0
        if msg.host and msg.host != self.host and msg.host in self.peers:
            offset = self.peers[msg.host].offset_ns
        return max(0.0, ((t_rx_ns or time.time_ns()) - (msg.t_sent_ns - offset)) / 1e9)

    def _stale_log(self, keyexpr: str, msg: Message, why: str) -> None:
        k = f"stale:{keyexpr}"
        if self._throttle.ready(k):
            more = self._throttle.take_suppressed(k)
            self.log.warning("dropped %s from host %s: %s%s", type(msg).__name__, msg.host, why,
                             f" (+{more} more in the last second)" if more else "")

    def _invalid_log(self, keyexpr: str, err: SchemaError) -> None:
        k = f"inv:{keyexpr}"
        if self._throttle.ready(k):
            more = self._throttle.take_suppressed(k)
            self.log.warning("invalid sample on %s: %s%s", keyexpr, err,
                             f" (+{more} more in the last second)" if more else "")

    # --- health ----------------------------------------------------------------------------
    def stats(self) -> dict[str, float | int]:
        now = time.monotonic_ns()
        t_mark, n_mark = self._iter_mark
        dt = max(1e-9, (now - t_mark) / 1e9)
        hz = (self._iterations - n_mark) / dt
        self._iter_mark = (now, self._iterations)
        d = np.fromiter(self._durations_ns, dtype=np.int64) / 1e6 if self._durations_ns else np.zeros(1)
        self._durations_ns.clear()
        return {
            "loop_hz": hz,
            "loop_p50_ms": float(np.percentile(d, 50)),
            "loop_p99_ms": float(np.percentile(d, 99)),
            "received": sum(s.received for s in self._subs),
            "dropped": sum(s.dropped for s in self._subs),
            "invalid": sum(s.invalid for s in self._subs),
            "stale_dropped": sum(s.stale for s in self._subs),
        }

    def _publish_health(self) -> None:
        st = self.stats()
        self._health_pub.put(Health(
            node=self.name, loop_hz=st["loop_hz"], loop_p50_ms=st["loop_p50_ms"],
            loop_p99_ms=st["loop_p99_ms"], received=int(st["received"]), dropped=int(st["dropped"]),
            invalid=int(st["invalid"]), uptime_s=(time.monotonic_ns() - self.t_start_mono_ns) / 1e9,
            pid=os.getpid(), stale_dropped=int(st["stale_dropped"]), t_meas_ns=time.time_ns()))

    # --- shutdown --------------------------------------------------------------------------
    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for fn in reversed(self._on_close):
            try:
                fn()
            except Exception:
                self.log.exception("shutdown hook %s failed", getattr(fn, "__qualname__", fn))
        for s in self._subs:
            try:
                s.close()
            except Exception:  # the session may already be gone at interpreter exit
                pass
        if self.sender is not None:
            self.sender.close(0.5)            # the last messages (a final status) go out first
        for tok in (self._session_token, self._token):
            try:
                tok.undeclare()
            except Exception:
                pass
        if self._own_session:
            self.session.close()


def main_for(node_main: Callable[[NodeContext], int | None]) -> Callable[[NodeContext], int]:
    """Wrap a node's main so a configuration error exits with a clear message, not a trace."""
    from .errors import ConfigError

    def wrapped(ctx: NodeContext) -> int:
        try:
            return int(node_main(ctx) or 0)
        except ConfigError as e:
            logging.getLogger(f"umarm.{ctx.name}").error("%s", e)
            return 2

    return wrapped
