"""Composition: several nodes in one process on one Zenoh session (nodes/compose.py).

The profile's ``process`` key, the launcher's one child per process, the lease on a shared
session, and through real processes: the composed loop runs, remote subscribers see every
command, and a controller hung in the same process as the bridge does not silence its
watchdog.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time

import mujoco  # noqa: F401  (the stacks run the simulator)
import numpy as np
import pytest
from helpers import loopback_peer

from nodes.bench.common import free_port
from nodes.bench.simstack import SimStack, process_overrides
from nodes.bridge.lease import CommandLease
from nodes.compose import ComposedProcess
from nodes.errors import ConfigError
from nodes.launch import Launcher
from nodes.profile import load_profile
from nodes.runtime import Node, NodeContext
from schemas import BusStatus, ControllerStatus, JointState, PressureCommand

LOOP = ("estimator", "controller", "bridge")


def _profile(nodes: dict):
    """The sim profile with ``nodes`` merged in (written, not started)."""
    return SimStack({"nodes": nodes}).profile_path


def test_a_process_groups_nodes_and_the_launcher_starts_it_as_one_child():
    prof = load_profile(_profile(process_overrides({"loop": LOOP})))
    groups = prof.processes_on("local")
    assert set(groups["loop"]) == set(LOOP)
    assert all(len(v) == 1 and k == v[0] for k, v in groups.items() if k != "loop")
    launcher = Launcher(prof, with_router=False)
    loop = next(c for c in launcher.children if c.name == "loop")
    assert set(loop.members) == set(LOOP) and loop.kind == "bridge"      # stopped first
    assert loop.argv[3:5] == ["compose", "loop"]
    assert not any(c.name in LOOP for c in launcher.children)
    only = Launcher(prof, with_router=False, only=["sim", "bridge", "controller"])
    loop = next(c for c in only.children if c.name == "loop")
    assert loop.members == tuple(n for n in groups["loop"] if n in ("bridge", "controller"))
    assert loop.argv[-3:] == ["--only", *loop.members]


@pytest.mark.parametrize(("nodes", "key", "says"), [
    ({"controller": {"process": "loop", "restart": False}, "bridge": {"process": "loop"}},
     "restart", "restart together"),
    ({"controller": {"process": "bridge"}}, "process", "another node's name"),
    ({"controller": {"process": "no way"}}, "process", "process name"),
])
def test_the_profile_refuses_a_process_it_cannot_run(nodes, key, says):
    with pytest.raises(ConfigError) as e:
        load_profile(_profile(nodes))
    assert f".{key}" in str(e.value) and says in str(e.value)


def test_a_lease_held_by_a_shared_session_goes_with_any_of_its_tokens():
    lease = CommandLease(lapse_s=1.0)
    zid = "ab" * 16
    for n in LOOP:
        lease.session(zid, n, True, 0.0)
    assert lease.check(zid, 0.1) == ""
    lease.accepted(zid, 0.1)
    assert lease.holder_label == f"bridge+controller+estimator@{zid[:8]}"
    lease.session(zid, "estimator", False, 0.2)           # a node of the process went
    assert lease.holder == ""
    assert any("estimator's (on its session) liveliness token went" in e for e in lease.take_events())
    assert lease.label(zid) == f"bridge+controller@{zid[:8]}"   # its other nodes are still watched
    assert lease.check(zid, 0.3) == ""


class Seen:
    def __init__(self):
        self.history: list[tuple[float, object]] = []

    def __call__(self, m):
        self.history.append((time.monotonic(), m))

    @property
    def last(self):
        return self.history[-1][1] if self.history else None


@pytest.mark.slow
@pytest.mark.parametrize("how", ["spin", "sleep", "state"])
def test_a_controller_hung_in_the_bridges_process_does_not_silence_the_watchdog(how):
    nodes = process_overrides({"loop": LOOP})
    nodes["controller"].update({"module": "nodes.bench.hung_controller", "restart": True,
                                "params": {"hang_after_s": 1.5, "hang": how}})
    with SimStack({"nodes": nodes}, robot=f"hung{how}", only=["sim", *LOOP]) as stack:
        cmds, bus, ctl = Seen(), Seen(), Seen()
        stack.subscribe(PressureCommand, cmds)
        stack.subscribe(BusStatus, bus)
        stack.subscribe(ControllerStatus, ctl)
        stack.wait_nodes(["sim", *LOOP], 40)
        pids = {n: stack.health[n].pid for n in LOOP}
        assert len(set(pids.values())) == 1, f"not one process: {pids}"
        stack.wait_for(lambda: bus.last is not None and bus.last.mode == "run", 20, "the loop never ran")
        # the remote subscriber (this test's session) gets every command the composed
        # controller sends, through Zenoh, while the bridge gets them in process
        stack.wait_for(lambda: stack.log_path.read_text().count("hanging now") > 0, 15, "no hang")
        t_hang = time.monotonic()
        if how == "state":   # most likely inline, on the estimator's thread; queued: on its own
            line = next(x for x in stack.log_path.read_text().splitlines() if "hanging now" in x)
            assert "natnet-client" in line or "on thread controller" in line, line
            print(line)
        stack.wait_for(lambda: bus.last.mode == "safe", 5, "the bridge never went safe")
        seqs = np.array([m.seq for _, m in cmds.history])
        assert seqs.size > 100 and np.all(np.diff(seqs) == 1), "a command was missed by the remote subscriber"
        t_last_cmd = cmds.history[-1][0]
        t_safe = next(t for t, m in bus.history if t > t_last_cmd and m.mode == "safe")
        t_hold = next(t for t, m in bus.history if t > t_last_cmd and m.mode == "hold")
        print(f"{how}: last command {t_last_cmd - t_hang:+.2f} s from the hang log line; bridge hold "
              f"after {t_hold - t_last_cmd:.2f} s, safe after {t_safe - t_last_cmd:.2f} s")
        # the watchdog's own times (0.2 s hold, 1.0 s safe) plus this client's view of them:
        # status messages at 10 Hz, and an immediate one on each mode change
        assert t_hold - t_last_cmd < 0.2 + 0.15
        assert 1.0 - 0.05 < t_safe - t_last_cmd < 1.0 + 0.15
        # the bridge's loop lives on beside the hung one: its status keeps coming
        n0 = len(bus.history)
        time.sleep(0.6)
        assert len(bus.history) - n0 >= 4
        assert ctl.last is not None and time.monotonic() - ctl.history[-1][0] > 1.2, \
            "the controller's loop still runs: it did not hang"


def _pair(shared, proc: ComposedProcess) -> tuple[Node, Node]:
    """The estimator and the controller of the sim profile, composed on ``shared``."""
    prof = load_profile(_profile({}))
    est, ctl = (Node(dataclasses.replace(NodeContext.from_profile(prof, n), session=shared, process=proc),
                     health=False) for n in ("estimator", "controller"))
    return est, ctl


@contextlib.contextmanager
def _composed_with_remote():
    """(process, estimator, controller, remote session): the pair composed on one peer, and a
    second peer connected to it; all closed afterwards."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    shared, remote = loopback_peer(listen=endpoint), None
    proc = ComposedProcess("t")
    est, ctl = _pair(shared, proc)
    try:
        remote = loopback_peer(connect=endpoint)
        yield proc, est, ctl, remote
    finally:
        for node in (est, ctl):
            node.close()
        if remote is not None:
            remote.close()
        shared.close()


def _state(n: int, k: int) -> JointState:
    return JointState(q_rad=np.full(n, 0.01 * k), dq_rad_s=np.zeros(n), valid=np.ones(n, bool),
                      frame=k, t_meas_ns=time.time_ns())


def test_an_idle_neighbours_handler_runs_on_the_publishers_thread_and_a_busy_ones_queues():
    """The hand-over without a wake: an idle node's handler runs inside the publisher's put;
    a node at work (its lock held) gets the sample queued, and a later sample queues behind it
    instead of overtaking."""
    shared = loopback_peer()
    proc = ComposedProcess("t")
    est, ctl = _pair(shared, proc)
    try:
        seen: list[tuple[int, int]] = []
        ctl.subscribe(JointState, lambda m: seen.append((m.frame, threading.get_ident())), latest=False)
        pub = est.publisher(JointState)
        n = ctl.ctx.arm.n_joints
        pub.put(_state(n, 1))
        assert seen == [(1, threading.get_ident())], "ran inside put, on the publisher's thread"
        with ctl.busy:                              # the controller's loop at work
            pub.put(_state(n, 2))
            assert len(seen) == 1
        pub.put(_state(n, 3))                       # 2 is still queued: 3 waits behind it
        assert len(seen) == 1
        ctl.spin_once(0.0)
        assert [f for f, _ in seen] == [1, 2, 3]
        sub = ctl._subs[0]
        assert sub.received == sub.taken == 3 and sub.dropped == 0
    finally:
        for node in (est, ctl):
            node.close()
        shared.close()


def test_in_process_delivery_reaches_each_subscriber_once_and_remote_ones_through_zenoh():
    with _composed_with_remote() as (proc, est, ctl, remote):
        far: list[int] = []
        remote.declare_subscriber(ctl.ctx.key(JointState), lambda s: far.append(1))
        near: list[JointState] = []
        ctl.subscribe(JointState, near.append, latest=False)
        time.sleep(0.5)                             # the remote subscriber reaches our session
        pub = est.publisher(JointState)
        n = ctl.ctx.arm.n_joints
        for k in range(1, 21):
            pub.put(_state(n, k))
        late: list[JointState] = []                 # declared after the first puts: seen from then
        est.subscribe(JointState, late.append, latest=False)
        for k in range(21, 41):
            pub.put(_state(n, k))
        t_end = time.monotonic() + 3.0
        while (len(near) < 40 or len(far) < 40) and time.monotonic() < t_end:
            ctl.spin_once(0.05)
            est.spin_once(0.0)
        assert [m.frame for m in near] == list(range(1, 41)), "each sample once, in order"
        assert [m.frame for m in late] == list(range(21, 41))
        assert len(far) == 40, f"the remote subscriber got {len(far)} of 40"
        assert proc.local.matching(ctl.ctx.key(JointState)) == [ctl._subs[0], est._subs[0]]
    assert proc.local.matching(ctl.ctx.key(JointState)) == []      # the closed nodes' are gone


class _Stuck:
    """A Zenoh publisher whose put waits until released, then puts for real: a put held up inside
    Zenoh (a blocked router, a cut link's full queue), which needs two hosts to make for real."""

    def __init__(self, pub) -> None:
        self.pub = pub
        self.key_expr = pub.key_expr
        self.release = threading.Event()
        self.calls = 0

    def put(self, payload, **kw) -> None:
        self.calls += 1
        self.release.wait(10.0)
        self.pub.put(payload, **kw)


def test_a_waiting_zenoh_put_holds_up_neither_in_process_delivery_nor_the_publisher(caplog):
    """A node that puts through its sender (the bridge does): with Zenoh's put stuck, the
    publisher's thread goes on and a composed neighbour still gets each sample at once; when
    Zenoh takes them again the remote subscriber gets them all, in order, and the long put is
    logged."""
    with _composed_with_remote() as (_, est, ctl, remote):
        far: list[int] = []
        lock = threading.Lock()

        def on_far(s) -> None:
            with lock:
                far.append(1)
        remote.declare_subscriber(ctl.ctx.key(JointState), on_far)
        near: list[int] = []
        ctl.subscribe(JointState, lambda m: near.append(m.frame), latest=False)
        time.sleep(0.5)
        est.use_sender()
        pub = est.publisher(JointState)
        stuck = pub._pub = _Stuck(pub._pub)
        n = ctl.ctx.arm.n_joints
        t0 = time.monotonic()
        for k in range(1, 31):
            pub.put(_state(n, k))
        dt = time.monotonic() - t0
        assert near == list(range(1, 31)), "the neighbour got every sample while Zenoh was stuck"
        assert dt < 0.5, f"the publisher's thread waited {dt:.2f} s"
        t_end = time.monotonic() + 2.0
        while stuck.calls == 0 and time.monotonic() < t_end:
            time.sleep(0.01)
        time.sleep(0.2)
        assert stuck.calls == 1 and far == [], "the sender thread is the one waiting"
        with caplog.at_level("WARNING", logger="umarm.runtime"):
            stuck.release.set()
            assert est.sender.flush(3.0)
            t_end = time.monotonic() + 3.0
            while len(far) < 30 and time.monotonic() < t_end:
                time.sleep(0.02)
        assert len(far) == 30 and est.sender.dropped == 0, (len(far), est.sender.dropped)
        assert any("took" in r.getMessage() and "went on" in r.getMessage() for r in caplog.records)


def test_the_sender_drops_the_oldest_when_zenoh_cannot_take_them_and_counts_them():
    from nodes.runtime import Sender

    class Pub:
        key_expr = "t"

        def __init__(self) -> None:
            self.got: list[bytes] = []
            self.release = threading.Event()

        def put(self, payload, source_info=None) -> None:
            self.release.wait(5.0)
            self.got.append(payload)

    pub, snd = Pub(), Sender("t", maxlen=4)
    snd.put(pub, b"1", None)
    t_end = time.monotonic() + 2.0
    while snd._q and time.monotonic() < t_end:        # 1 is taken, and waits in Zenoh
        time.sleep(0.01)
    for k in range(2, 11):
        snd.put(pub, str(k).encode(), None)
    assert snd.dropped == 5                             # 2..6: the queue keeps the newest four
    pub.release.set()
    assert snd.flush(2.0)
    assert pub.got == [b"1", b"7", b"8", b"9", b"10"] and snd.sent == 5
    snd.close()
    snd.put(pub, b"late", None)                         # after close: nothing, and no thread left
    time.sleep(0.05)
    assert pub.got[-1] == b"10"


def test_the_bridge_puts_through_a_sender_of_its_own(tmp_path):
    """Its tick is the watchdog: a put that waits in Zenoh must not hold it up."""
    from nodes.bridge.node import BridgeNode

    prof = load_profile(_profile({"bridge": {"params": {"port": "loop://"}}}))
    ctx = NodeContext.from_profile(prof, "bridge")
    shared = loopback_peer()
    try:
        b = BridgeNode(dataclasses.replace(ctx, session=shared))
        try:
            assert b.node.sender is not None
            b.publish_status()                         # the status goes through that thread
            assert b.node.sender.flush(2.0) and b.node.sender.sent >= 1
        finally:
            b.node.close()
    finally:
        shared.close()
