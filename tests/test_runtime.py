"""The node runtime and the launcher, with real processes, a real router and real Zenoh sessions."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
from helpers import REPO, write_profile
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.profile import load_profile
from schemas import Codec, Health, PressureCommand, SchemaError
from schemas.keys import key, liveliness_all

NODES = """
[nodes.talker]
kind = "probe"
[nodes.talker.params]
mode = "talker"
out_key = "probe/in"
rate_hz = 50.0

[nodes.echo]
kind = "probe"
[nodes.echo.params]
mode = "echo"
in_key = "probe/in"
out_key = "probe/out"
"""


class Watcher:
    """The test's own Zenoh session: collects samples and liveliness events with arrival times."""

    def __init__(self, profile_path, robot: str):
        import zenoh

        prof = load_profile(profile_path)
        self.robot = robot
        self.session = zenoh.open(prof.zenoh_config("local", role="peer"))
        self.codec = Codec({"n_joints": 12, "n_actuators": 24})
        self.out: queue.SimpleQueue = queue.SimpleQueue()
        self.alive: queue.SimpleQueue = queue.SimpleQueue()
        self.health: dict[str, Health] = {}
        self.events: list[tuple[str, str, float]] = []
        self._subs = [
            self.session.declare_subscriber(key(robot, "probe/out"),
                                            lambda s: self.out.put(s.payload.to_bytes())),
            self.session.liveliness().declare_subscriber(
                liveliness_all(robot),
                lambda s: self.alive.put((str(s.key_expr).rsplit("/", 1)[-1], str(s.kind),
                                          time.monotonic())),
                history=True),
            self.session.declare_subscriber(key(robot, Health, node="*"), self._on_health),
        ]

    def _on_health(self, s):
        try:
            h = self.codec.decode(Health, s.payload.to_bytes())
        except SchemaError:
            return
        self.health[h.node] = h

    def wait_health(self, node: str, pred, timeout: float = 15.0) -> Health:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            h = self.health.get(node)
            if h is not None and pred(h):
                return h
            time.sleep(0.05)
        raise AssertionError(f"health of {node} never satisfied the condition; "
                             f"last: {self.health.get(node)}")

    def wait_alive_event(self, node: str, kind: str, after: float = 0.0, timeout: float = 15.0) -> float:
        """Time of the first liveliness ``kind`` event of ``node`` at or after ``after``."""
        deadline = time.monotonic() + timeout
        while True:
            while True:
                try:
                    self.events.append(self.alive.get_nowait())
                except queue.Empty:
                    break
            for n, k, t in self.events:
                if n == node and kind in k and t >= after:
                    return t
            if time.monotonic() > deadline:
                raise AssertionError(f"no liveliness {kind} for {node}; events: {self.events}")
            time.sleep(0.005)

    def next_out(self, timeout: float = 10.0) -> PressureCommand:
        return self.codec.decode(PressureCommand, self.out.get(timeout=timeout))

    def close(self):
        for s in self._subs:
            s.undeclare()
        self.session.close()


@pytest.fixture
def system(tmp_path):
    """`umarm up` of a two-node profile as a real subprocess, and a watcher session."""
    path, router = write_profile(tmp_path, NODES, robot="rt")
    proc = subprocess.Popen([sys.executable, "-m", "nodes.cli", "up", str(path)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: [lines.append(x) for x in proc.stdout], daemon=True).start()
    w = Watcher(path, "rt")
    try:
        yield proc, w, lines
    finally:
        w.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        assert any("all stopped" in x for x in lines), "".join(lines[-20:])


@pytest.mark.slow
def test_two_processes_exchange_typed_messages_and_a_killed_node_restarts(system):
    proc, w, lines = system
    w.wait_alive_event("talker", "PUT")
    w.wait_alive_event("echo", "PUT")
    first = w.next_out()
    assert isinstance(first, PressureCommand) and first.p_kpa.shape == (24,)
    assert first.seq >= 1 and first.t_meas_ns > 0
    h = w.wait_health("echo", lambda h: h.received > 0)
    pid = h.pid
    t_kill = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    t_gone = w.wait_alive_event("echo", "DELETE", after=t_kill)
    t_back = w.wait_alive_event("echo", "PUT", after=t_gone)
    assert t_gone >= t_kill
    print(f"SIGKILL -> liveliness gone {t_gone - t_kill:.3f} s, back {t_back - t_kill:.3f} s")
    # the first restart waits restart_min_s (50 ms), then a fresh interpreter imports numpy and
    # Zenoh: 0.5-1.2 s on a loaded 2-core CI machine. A launcher on its longest backoff would
    # take 5 s, one that does not restart never.
    assert t_back - t_kill < 3.0, f"restart took {t_back - t_kill:.2f} s"
    h2 = w.wait_health("echo", lambda h: h.pid != pid)
    assert h2.pid != pid
    # the new process serves again
    while not w.out.empty():
        w.out.get()
    assert w.next_out().seq >= 1
    assert any("echo exited with code -9" in x for x in lines)


def _bad_payloads(rng: np.random.Generator, codec: Codec, n: int) -> list[bytes]:
    good = msgpack.unpackb(codec.encode(PressureCommand(p_kpa=np.ones(24))))
    out: list[bytes] = []
    makers = [
        lambda: rng.bytes(int(rng.integers(0, 300))),
        lambda: msgpack.packb({**good, "p_kpa": [1.0] * int(rng.choice([0, 1, 23, 25, 48]))}),
        lambda: msgpack.packb({**good, "p_kpa": [float("nan")] * 24}),
        lambda: msgpack.packb({**good, "p_kpa": [1.0] * 23 + [float("-inf")]}),
        lambda: msgpack.packb({**good, "p_kpa": ["x"] * 24}),
        lambda: msgpack.packb({**good, "p_kpa": {"a": 1}}),
        lambda: msgpack.packb({**good, "_v": int(rng.integers(2, 1000))}),
        lambda: msgpack.packb({**good, "seq": "one"}),
        lambda: msgpack.packb([1, 2, 3]),
        lambda: msgpack.packb({**good, "surprise": True}),
    ]
    for i in range(n):
        out.append(makers[i % len(makers)]())
    return out


@pytest.mark.slow
def test_malformed_payloads_are_counted_and_the_node_keeps_serving(system):
    proc, w, _ = system
    import zenoh

    w.wait_alive_event("echo", "PUT")
    w.next_out()
    codec = w.codec
    rng = np.random.default_rng(7)
    bad = _bad_payloads(rng, codec, 1000)
    # plus 200 byte strings from hypothesis, kept if they are indeed invalid
    captured: list[list[bytes]] = []
    collect = settings(max_examples=1, database=None, deadline=None)(
        given(st.lists(st.binary(min_size=1, max_size=200), min_size=200, max_size=200))(
            lambda xs: captured.append(xs)))
    collect()
    bad += [b for b in captured[0] if _is_invalid(codec, b)]
    base = w.wait_health("echo", lambda h: True).invalid
    pub = w.session.declare_publisher(key("rt", "probe/in"), express=True,
                                      congestion_control=zenoh.CongestionControl.BLOCK)
    marker = 0
    for i, payload in enumerate(bad):
        pub.put(payload)
        if i % 50 == 0:
            marker += 1
            pub.put(codec.encode(PressureCommand(p_kpa=np.full(24, 1000.0 + marker))))
            time.sleep(0.005)
    h = w.wait_health("echo", lambda h: h.invalid - base >= len(bad))
    assert h.invalid - base == len(bad), "every malformed payload counted exactly once"
    got = set()
    deadline = time.monotonic() + 10
    while len(got) < marker and time.monotonic() < deadline:
        try:
            m = w.next_out(timeout=1.0)
        except queue.Empty:
            continue
        if m.p_kpa[0] > 1000:
            got.add(int(m.p_kpa[0]) - 1000)
    assert got == set(range(1, marker + 1)), "every valid message between the bad ones was served"
    assert proc.poll() is None
    pub.undeclare()


def _is_invalid(codec: Codec, payload: bytes) -> bool:
    try:
        codec.decode(PressureCommand, payload)
    except SchemaError:
        return True
    return False


def test_node_in_process_timers_posts_and_handler_errors(tmp_path):
    """Timers fire in order from the loop; posted work runs in the loop; a failing handler is
    counted and the loop goes on."""
    import zenoh

    from nodes.runtime import Node, NodeContext

    path, router = write_profile(tmp_path, NODES, robot="ip")
    prof = load_profile(path)
    router_sess = zenoh.open(prof.zenoh_config("local", role="router"))
    try:
        ctx = NodeContext.from_profile(path, "echo")
        node = Node(ctx)
        seen: list[str] = []
        loop_thread = threading.current_thread()
        node.after(0.02, lambda: seen.append("b"))
        node.after(0.01, lambda: seen.append("a"))
        tid = node.every(0.005, lambda: seen.append("tick"))
        threading.Thread(target=lambda: node.post(
            lambda: seen.append("posted" if threading.current_thread() is loop_thread else "WRONG"))).start()
        node.after(0.03, lambda: 1 / 0)
        node.after(0.05, node.stop)
        node.run(install_signals=False)
        assert seen.index("a") < seen.index("b")
        assert "posted" in seen and "WRONG" not in seen
        assert seen.count("tick") >= 3
        assert node.errors == 1
        node.cancel(tid)
    finally:
        router_sess.close()


@pytest.mark.slow
def test_sigusr1_prints_every_threads_stack_and_the_node_goes_on():
    """``kill -USR1 PID``: where a stuck node is stuck, in its log, without stopping it."""
    code = ("import os, signal, threading, time\n"
            "from nodes.runtime import setup_logging\n"
            "setup_logging()\n"
            "def parked_in_a_named_function():\n"
            "    time.sleep(5)\n"
            "threading.Thread(target=parked_in_a_named_function, daemon=True).start()\n"
            "time.sleep(0.2)\n"
            "os.kill(os.getpid(), signal.SIGUSR1)\n"
            "time.sleep(0.2)\n"
            "print('still here', flush=True)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "still here" in r.stdout, r.stderr
    assert "parked_in_a_named_function" in r.stderr and "Current thread" in r.stderr, r.stderr
