"""The faults of issue 16, each tried on purpose: the paths the older safety tests did not try.

One test (or a few) per fix, each failing on the code before it: an E-stop reset during the stop
sequence, the controller lease at the bridge, the serial port's lock holder, foreign NatNet
servers, an unwritable E-stop latch folder, lists that grew for ever, the launcher's spawn
options and a BLE link that took 7 s to close. Fake clocks for the engines; the sockets, ptys
and processes are real where the fault is theirs.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, wait_for, write_profile

from nodes.bridge.safety import SafetyEngine, SafetyParams

TICK = 1.0 / 120.0


def engine(arm, **kw) -> SafetyEngine:
    return SafetyEngine.from_arm(arm, SafetyParams(**kw), now_s=0.0)


# --- 1. an E-stop reset during the stop sequence -------------------------------------------------

def test_a_reset_during_the_stop_sequence_sends_no_setpoint_until_ss0_is_out(arm):
    """The review's timeline: E-stop at 1.0 s, reset at 1.1 s, a live controller commanding from
    1.15 s. The reset is accepted (the latch clears, the operator's `umarm estop --reset` is
    confirmed) but nothing but the stop lines goes on the wire until ss0 (4.2 s); the first
    setpoints after it re-send every actuator."""
    eng = engine(arm, stop_delays_s=(0.2, 3.0))
    t = 0.0
    while t < 1.0:
        eng.command(np.full(24, 90.0), t)
        eng.tick(t)
        t += TICK
    eng.estop("engage", 1.0, "operator")
    out = [(1.0, eng.tick(1.0))]
    eng.estop("reset", 1.1, "operator")
    assert not eng.estop_latched and eng.mode == "idle"
    t = 1.15
    while t < 5.0:
        eng.command(np.full(24, 60.0), t)
        out.append((t, eng.tick(t)))
        t += TICK
    t_ss0 = next(t for t, d in out if b"ss0 9999\n" in d.lines)
    assert [ln for _, d in out for ln in d.lines] == [b"bb0 9999\n", b"ex0 9999\n", b"ss0 9999\n"]
    during = [(t, d) for t, d in out if t < t_ss0]
    assert all(d.targets_kpa is None and d.mode != "run" for _, d in during)
    assert all(d.stopping for _, d in during)
    t_run = next(t for t, d in out if d.mode == "run")
    assert t_ss0 <= t_run <= t_ss0 + TICK + 1e-9
    assert next(d for t, d in out if t == t_run).invalidate        # every actuator re-sent


def test_a_reset_during_a_watchdog_vent_with_rearm_reset_waits_for_ss0(arm):
    """rearm = "reset": the operator's reset may come while the vent still runs; it re-arms,
    but no setpoint goes out before ss0."""
    eng = engine(arm, stop_delays_s=(0.2, 0.5), rearm="reset")
    eng.command(np.full(24, 90.0), 0.0)
    out = [(t, eng.tick(t)) for t in np.arange(0.0, 1.05, TICK)]      # safe at 1.0, bb0 out
    assert eng.mode == "safe" and eng.sequence.active
    eng.estop("reset", 1.05)
    t = 1.06
    while t < 2.5:
        eng.command(np.full(24, 60.0), t)
        out.append((t, eng.tick(t)))
        t += TICK
    t_ss0 = next(t for t, d in out if b"ss0 9999\n" in d.lines)
    assert all(d.targets_kpa is None for t, d in out if 1.0 <= t < t_ss0)
    assert next(t for t, d in out if d.mode == "run" and t > 1.0) >= t_ss0


# --- 6. nothing grows for ever in a long run -----------------------------------------------------

def test_safety_transitions_and_stop_lines_stay_bounded_over_many_events(arm):
    """A day of E-stops and watchdog vents: the engine keeps the recent transitions and stop
    lines (for the log), counts all of them, and holds no more than its bound."""
    eng = engine(arm, stop_delays_s=(0.0, 0.0))
    t = 0.0
    for _ in range(5000):
        eng.estop("engage", t)
        eng.tick(t)
        eng.estop("reset", t + 0.001)
        eng.command(np.full(24, 90.0), t + 0.002)
        eng.tick(t + 0.002)
        t += 0.01
    assert eng.n_transitions >= 15000
    assert len(eng.transitions) <= 256
    assert eng.transitions[-1][2] == "run"
    assert eng.sequence.n_emitted == 15000 and len(eng.sequence.emitted) <= 64
    assert [s for _, s in eng.sequence.emitted][-3:] == ["bb0", "ex0", "ss0"]


def test_topic_hz_keeps_a_bounded_window_of_stamps():
    from nodes.introspect import RateWindow

    w = RateWindow()
    for i in range(100_000):
        w.add(i * 10_000_000)                      # 100 Hz for 1000 s
    assert len(w.stamps_ns) <= w.maxlen == 1000 and w.count == 100_000
    s = w.summary()
    assert s["rate_hz"] == pytest.approx(100.0) and s["window"] == 1000
    assert RateWindow().summary() is None


class _FakeProc:
    """Popen-shaped: exits at once with code 1; records how it was started."""

    started: list[dict] = []

    def __init__(self, argv, **kw):
        _FakeProc.started.append(kw)
        self.pid, self.returncode, self.stdout = 0, 1, iter(())

    def poll(self):
        return self.returncode


def _launcher(tmp_path, monkeypatch):
    from nodes.launch import Launcher
    from nodes.profile import load_profile

    monkeypatch.setattr(subprocess, "Popen", _FakeProc)
    path, _ = write_profile(tmp_path, '[nodes.talker]\nkind = "probe"\n[nodes.talker.params]\n'
                                      'mode = "talker"\n', robot="bounded")
    return Launcher(load_profile(path), with_router=False, out=open("/dev/null", "w"),
                    restart_min_s=0.0, restart_max_s=0.0, fatal_after=10**9)


def test_the_launcher_counts_exits_and_keeps_no_list_of_them(tmp_path, monkeypatch):
    """A node that crashes all day: its exits are a count and its last code, not a list."""
    la = _launcher(tmp_path, monkeypatch)
    la.start()
    for _ in range(20_000):
        la.supervise_once()          # the exit seen, then the restart
    (c,) = la.children
    assert c.exits >= 9_999 and c.last_code == 1
    sizes = {k: len(v) for k, v in vars(c).items() if isinstance(v, (list, dict, set))}
    assert all(n <= len(c.argv) for n in sizes.values()), sizes
    assert len(c.tail) <= c.tail.maxlen
    la.out.close()


# --- 7. the launcher's spawn options -------------------------------------------------------------

def test_the_launcher_spawns_without_preexec_fn(tmp_path, monkeypatch):
    """preexec_fn runs Python between fork and exec, which can deadlock a threaded parent (the
    launcher has a log thread per child): children get their own session from
    start_new_session and set PR_SET_PDEATHSIG on themselves (``die_with_parent``)."""
    from nodes.launch import PARENT_ENV

    _FakeProc.started.clear()
    la = _launcher(tmp_path, monkeypatch)
    la.start()
    (kw,) = _FakeProc.started
    assert kw.get("preexec_fn") is None and kw["start_new_session"] is True
    assert kw["env"][PARENT_ENV] == str(os.getpid())
    la.out.close()


def _kids(pid: int) -> list[int]:
    """Live (not zombie) children of ``pid``."""
    out = []
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            kids = Path(f"/proc/{pid}/task/{t}/children").read_text().split()
        except OSError:
            continue
        out += [k for k in map(int, kids) if _alive(k)]
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.slow
def test_launcher_children_have_their_own_session_and_die_with_a_killed_launcher(tmp_path):
    """The behaviour preexec_fn gave, without it: each child leads its own session (Ctrl-C in
    the terminal reaches the launcher only, which stops the bridge first) and gets SIGTERM when
    the launcher is SIGKILLed."""
    path, _ = write_profile(tmp_path, '[nodes.talker]\nkind = "probe"\n[nodes.talker.params]\n'
                                      'mode = "talker"\nrate_hz = 5.0\n', robot="orphans")
    up = subprocess.Popen([sys.executable, "-m", "nodes.cli", "up", str(path)], cwd=REPO,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: [lines.append(x) for x in up.stdout], daemon=True)
    reader.start()
    try:
        wait_for(lambda: any("starting talker" in x for x in lines), 30, "the talker's start")
        kids = wait_for(lambda: (k := _kids(up.pid)) and len(k) == 2 and k, 30, "router and talker")
        assert all(os.getsid(k) == k for k in kids)             # start_new_session
        up.kill()
        up.wait(10)
        wait_for(lambda: not any(_alive(k) for k in kids), 20, "the children to die with it")
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(10)
        reader.join(5)


# --- 3. one bridge per serial device -------------------------------------------------------------

def test_a_second_open_of_the_bus_device_is_refused_naming_the_device_and_its_holder():
    """Two bridges on one adapter would interleave their lines on the bus. The device is
    locked (flock) while open; the second open fails, naming the device and who holds it."""
    import pty

    from nodes.bridge.link import make_transport
    from nodes.bridge.link_serial import lock_holder
    from nodes.errors import TransportError

    master, slave = pty.openpty()
    path = os.ttyname(slave)
    first = make_transport(f"pty://{path}")
    second = make_transport(f"pty://{path}")
    try:
        first.open()
        assert lock_holder(path) is not None and f"pid {os.getpid()}" in lock_holder(path)
        with pytest.raises(TransportError) as e:
            second.open()
        msg = str(e.value)
        assert path in msg and "in use" in msg and f"pid {os.getpid()}" in msg and "python" in msg
        assert second.link_state() == "down"
        first.close()
        assert lock_holder(path) is None
        second.open()                       # the lock goes with the first bridge
        assert second.link_state() == "up"
    finally:
        first.close()
        second.close()
        os.close(master)
        os.close(slave)


# --- 4. NatNet only from our Motive --------------------------------------------------------------

def _natnet_rig(arm, *, multicast, client_kw):
    from helpers import free_port

    from nodes.estimator.client import NatNetClient, NatNetClientParams
    from nodes.sim.motive import MotiveEmulator, MotiveParams, piece_origins0

    org = piece_origins0(arm)
    g = np.tile(np.eye(4), (len(org), 1, 1))
    g[:, :3, 3] = org
    cmd, data = free_port(), free_port()
    emu = MotiveEmulator(arm, lambda: g, MotiveParams(command_port=cmd, data_port=data,
                                                      multicast=multicast, natnet_version="4.1"))
    frames: list[int] = []
    client = NatNetClient(NatNetClientParams(command_port=cmd, data_port=data, multicast=multicast,
                                             **client_kw),
                          on_frame=lambda rf: frames.append(rf.frame.frame_number))
    return emu, client, frames


def _rogue_packets():
    """What a second Motive (another room on the default group) or any host may send."""
    from nodes.estimator import natnet as nn

    info = nn.encode(nn.ServerInfo("Rogue", (3, 0, 0, 0), (3, 0, 0, 0), clock_hz=1000,
                                   multicast=True, multicast_group="239.255.42.99", data_port=1511))
    defs = nn.encode(nn.ModelDefinitions(()), nn.V4_1)
    rb = (nn.RigidBody(1, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0, 1.0)),)
    frames = [nn.encode(nn.FrameOfData(10**8 + k, rigid_bodies=rb), nn.V4_1) for k in range(20)]
    return info, defs, frames


@pytest.mark.parametrize("multicast", [True, False], ids=["multicast", "unicast"])
def test_natnet_from_another_host_is_ignored_and_counted(arm, multicast):
    """A foreign server's description (NatNet 3.0) must not change our decoder's version, its
    model definitions must not replace ours, and its frames never reach the estimator."""
    import socket

    from nodes.estimator import natnet as nn

    emu, client, frames = _natnet_rig(arm, multicast=multicast, client_kw={})
    info, defs, rogue_frames = _rogue_packets()
    with emu, client, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue:
        assert client.wait_streaming(5.0) and client.wait_model_definitions(5.0) is not None
        ours = client.model_definitions
        rogue.bind(("127.0.0.2", 0))                     # another host (loopback has them all)
        if multicast:
            rogue.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            target = (emu.params.multicast_group, emu.params.data_port)
        else:
            target = client.local_command_address
        rogue.sendto(info, client.local_command_address)
        rogue.sendto(defs, client.local_command_address)
        for raw in rogue_frames:
            rogue.sendto(raw, target)
        wait_for(lambda: client.stats().foreign_packets >= 22, 5.0, "the foreign packets counted")
        n = client.stats().frames
        wait_for(lambda: client.stats().frames > n + 10, 5.0, "our stream going on")
        st = client.stats()
        assert st.version == nn.V4_1 and st.decode_errors == 0 and st.state == "streaming"
        assert client.model_definitions is ours
        assert not [f for f in frames if f >= 10**8]
        assert "127.0.0.2" in st.last_foreign


@pytest.mark.parametrize("multicast", [True, False], ids=["multicast", "unicast"])
def test_an_unknown_server_is_the_first_that_answers_discovery_and_only_it(arm, multicast):
    """server_address = "": the client asks by NAT_DISCOVERY (broadcast in a lab; here sent to
    loopback) and follows the first server that answers; others are foreign from then on."""
    import socket

    emu, client, frames = _natnet_rig(arm, multicast=multicast, client_kw={
        "server_address": "", "discovery_address": "127.0.0.1"})
    info, _defs, rogue_frames = _rogue_packets()
    with emu, client, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue:
        assert client.wait_connected(5.0).name != "Rogue"
        assert client.wait_streaming(5.0)
        assert client.stats().server_address == "127.0.0.1"
        rogue.bind(("127.0.0.2", 0))
        rogue.sendto(info, client.local_command_address)
        for raw in rogue_frames:
            rogue.sendto(raw, client.local_command_address)
        wait_for(lambda: client.stats().foreign_packets >= 21, 5.0, "the foreign packets counted")
        assert client.stats().server.name != "Rogue"
        assert not [f for f in frames if f >= 10**8]


# --- 8. a BLE link closes in bounded time --------------------------------------------------------

def _ble_stuck(where: str):
    """A BLE transport (fake radio) stuck ``where``: in a long scan, in the reconnect backoff,
    in a disconnect that never returns, or in an acknowledged write that never completes."""
    import asyncio

    from fakes.ble import FakeClient, nus

    from nodes.bridge import link_ble as ble

    class StuckClient(FakeClient):
        async def disconnect(self) -> None:
            if where == "disconnect":
                await asyncio.sleep(60)
            self.is_connected = False

        async def write_gatt_char(self, char, data, response=None) -> None:
            if where == "write":
                await asyncio.sleep(60)
            await super().write_gatt_char(char, data, response)

    async def finder(target, timeout):
        if where == "scan":
            await asyncio.sleep(60)                 # bleak scans for scan_timeout_s (10 s)
        return None if where == "backoff" else "dev"

    def factory(device, cb):
        return StuckClient(device, cb, [nus()], [])

    return ble.make_ble_transport("ble://UMARM-BUS?backoff_min_s=30&backoff_max_s=30",
                                  finder=finder, client_factory=factory)


@pytest.mark.parametrize("where", ["scan", "backoff", "disconnect", "write"])
def test_a_ble_transport_closes_within_one_second_wherever_its_link_is_stuck(where):
    """The bridge's second Ctrl-C exits at once; closing the BLE link took 7 s (a 5 s join,
    then 2 s after a cancel). Now close returns within its budget (close_timeout_s, 0.8 s)."""
    import time

    t = _ble_stuck(where)
    t.open()
    if where in ("disconnect", "write"):
        wait_for(lambda: t.link_state() == "up", 5.0, "the link up")
    if where == "write":
        assert t.write(b"bb10.00 61\n")
    if where == "backoff":
        wait_for(lambda: t.link.backoff_delays, 5.0, "the link in its backoff")
    t0 = time.monotonic()
    t.close()
    took = time.monotonic() - t0
    assert took <= 1.0, f"close took {took:.2f} s"
    assert t.link_state() == "down"


@pytest.mark.slow
def test_a_ble_bridge_exits_within_one_second_of_the_second_ctrl_c(tmp_path):
    """The bridge process on a BLE-like link whose device is gone (the link sits in a 30 s
    reconnect backoff): the first SIGINT starts the stop sequence (which cannot go out), the
    second exits -- within 1 s, where it took 7 s."""
    import signal
    import time

    path, router = write_profile(tmp_path, f'''
[nodes.bridge]
[nodes.bridge.params]
port = "blepty://{tmp_path / 'gone'}?backoff_min_s=30&backoff_max_s=30"
''', robot="blestop")
    common = ["--profile", str(path), "--router", router]
    procs = []
    lines: list[str] = []
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "nodes.cli", "router", *common], cwd=REPO,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        bridge = subprocess.Popen([sys.executable, "-m", "nodes.cli", "run", "bridge", *common],
                                  cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        procs.append(bridge)
        threading.Thread(target=lambda: [lines.append(x) for x in bridge.stdout], daemon=True).start()
        wait_for(lambda: any("bus link" in x for x in lines), 30, "the bridge serving")
        bridge.send_signal(signal.SIGINT)
        wait_for(lambda: any("stopping: stop sequence" in x for x in lines), 10, "the first signal seen")
        t0 = time.monotonic()
        bridge.send_signal(signal.SIGINT)
        bridge.wait(10)
        took = time.monotonic() - t0
        assert took <= 1.0, f"exit took {took:.2f} s after the second signal:\n" + "".join(lines)
        assert bridge.returncode == 0 and "Traceback" not in "".join(lines)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(10)


# --- 5. an E-stop latch that cannot be written ---------------------------------------------------

def test_engage_never_raises_when_the_latch_cannot_be_written_and_the_arm_still_goes_safe(arm, tmp_path):
    """The latch folder goes bad after start (a full or read-only disk, a folder removed): the
    E-stop still engages and vents; the failure is recorded for bus/status and the log."""
    path = tmp_path / "state" / "estop.json"
    eng = engine(arm, estop_state_path=str(path))
    assert eng.mode == "idle" and eng.latch_error == ""
    eng.command(np.full(24, 90.0), 0.0)
    eng.tick(0.0)
    path.parent.rmdir()
    path.parent.write_text("not a folder")               # the latch cannot be written now
    eng.estop("engage", 0.1, "operator")                  # used to raise out of the handler
    d = eng.tick(0.1)
    assert d.mode == "estop" and d.lines == (b"bb0 9999\n",) and d.targets_kpa is None
    assert str(path) in eng.latch_error and eng.latch_failures == 1
    assert not eng.command(np.full(24, 90.0), 0.2).accepted
    eng.estop("reset", 0.3)                               # in memory; the failure stays reported
    assert eng.mode == "idle" and eng.latch_failures == 2 and eng.latch_error


def test_a_bridge_whose_latch_folder_cannot_be_created_starts_latched(arm):
    """A restart with a latch folder that cannot be created (here under /proc, refused even to
    root) cannot know whether an E-stop was engaged before: it starts latched and vents,
    rather than idle, until an operator resets it."""
    path = f"/proc/umarm-no-such-folder-{os.getpid()}/estop.json"
    eng = SafetyEngine.from_arm(arm, SafetyParams(estop_state_path=path), now_s=0.0)
    assert eng.mode == "estop" and eng.estop_latched
    assert "not writable" in eng.estop_reason and "started latched" in eng.estop_reason
    assert path.rsplit("/", 2)[0] in eng.latch_error
    assert eng.tick(0.0).lines == (b"bb0 9999\n",)
    assert not eng.command(np.full(24, 90.0), 0.1).accepted
    eng.estop("reset", 5.0, "operator")
    assert eng.mode == "idle" and eng.latch_error          # still said: the next start latches


def test_the_bridge_reports_the_latch_failure_on_bus_status(arm, tmp_path):
    from nodes.bridge.node import Bridge, BridgeParams

    path = f"/proc/umarm-no-such-folder-{os.getpid()}/estop.json"
    br = Bridge(arm, BridgeParams(port="loop://?baud=115200", safety={"estop_state_path": path}),
                file=tmp_path / "p.toml", key="nodes.bridge.params", now_s=0.0)
    try:
        br.cycle(0.0)
        st = br.status(0.0)
        assert st.mode == "estop" and st.estop and "not writable" in st.latch_error
    finally:
        br.close()


def _start(args, tmp_path, lines=None):
    p = subprocess.Popen([sys.executable, "-m", "nodes.cli", *args], cwd=REPO, text=True,
                         stdout=subprocess.PIPE if lines is not None else subprocess.DEVNULL,
                         stderr=subprocess.STDOUT if lines is not None else subprocess.DEVNULL)
    if lines is not None:
        threading.Thread(target=lambda: [lines.append(x) for x in p.stdout], daemon=True).start()
    return p


def _stop(procs):
    for p in procs:
        if p.poll() is None:
            p.terminate()
            p.wait(10)


@pytest.mark.slow
def test_a_bridge_process_with_a_bad_latch_folder_runs_latched_and_says_so(tmp_path):
    """It used to refuse to start (and the launcher gave up on it: no bridge, the VEMAs on their
    last setpoints). Now it serves, latched, with the reason on bus/status and in its log."""
    import zenoh

    from nodes.profile import load_profile
    from schemas import BusStatus, Codec
    from schemas.keys import key

    bad = f"/proc/umarm-no-such-folder-{os.getpid()}/estop.json"
    path, router = write_profile(tmp_path, f'''
[nodes.bridge]
[nodes.bridge.params]
port = "loop://?baud=115200"
[nodes.bridge.params.safety]
estop_state_path = "{bad}"
stop_delays_s = [0.05, 0.1]
''', robot="latchbad")
    common = ["--profile", str(path), "--router", router]
    lines: list[str] = []
    procs = [_start(["router", *common], tmp_path)]
    got: list[BusStatus] = []
    codec = Codec({"n_joints": 12, "n_actuators": 24})
    try:
        procs.append(_start(["run", "bridge", *common], tmp_path, lines))
        with zenoh.open(load_profile(path).zenoh_config("local", role="peer")) as s:
            sub = s.declare_subscriber(
                key("latchbad", BusStatus),
                lambda smp: got.append(codec.decode(BusStatus, smp.payload.to_bytes())))
            wait_for(lambda: got, 30, "bus/status from the bridge")
            sub.undeclare()
        st = got[-1]
        assert st.mode == "estop" and st.estop and "not writable" in st.latch_error
        assert procs[1].poll() is None
        wait_for(lambda: any("E-STOP LATCH" in x and "starts latched" in x for x in lines), 10,
                 "the loud log line")
    finally:
        _stop(procs)


# --- 2. one commanding source at a time (the controller lease) -----------------------------------

A = "a" * 32          # two controllers' Zenoh session ids
B = "b" * 32


def _bridge(arm, tmp_path, **lease):
    from nodes.bridge.node import Bridge, BridgeParams

    br = Bridge(arm, BridgeParams(port="loop://?baud=115200", lease=lease,
                                  safety={"stop_delays_s": [0.05, 0.1]}),
                file=tmp_path / "p.toml", key="nodes.bridge.params", now_s=0.0)
    br.session(f"umarm/t/alive/controller/{A}", True, 0.0)
    br.session(f"umarm/t/alive/controller/{B}", True, 0.0)
    return br


def test_one_commanding_source_at_a_time_others_refused_and_counted(arm, tmp_path):
    """Controller A takes the lease with its first command; a second controller B (a stale
    `umarm run controller` in another terminal) is refused and counted, and its commands do
    not feed the watchdog: when A goes quiet the bridge holds and goes safe although B streams.
    The lease lapses with the vent, not before: B's setpoints go out only after its ss0."""
    br = _bridge(arm, tmp_path)
    try:
        assert br.status(0.0).lease_holder == ""
        assert br.command(np.full(24, 90.0), 0.0, None, source=A) == ""
        br.cycle(0.0, command=True)
        assert br.status(0.0).lease_holder == f"controller@{'a' * 8}"
        t, out = 0.0, []
        while t < 1.7:
            t += TICK
            if t < 0.5:
                assert br.command(np.full(24, 90.0), t, None, source=A) == ""
                t_last_a = t
            why = br.command(np.full(24, 150.0), t, None, source=B)
            br.cycle(t, command=True)
            out.append((t, why, br.safety.mode, br.scheduler.stats(t).p_sent_kpa.copy()))
        refused = [(t, w) for t, w, _, _ in out if w]
        assert all("held by controller@aaaaaaaa" in w and "from controller@bbbbbbbb" in w for _, w in refused)
        t_hold = next(t for t, _, m, _ in out if m == "hold")
        t_safe = next(t for t, _, m, _ in out if m == "safe")
        assert t_last_a + 0.2 <= t_hold <= t_last_a + 0.2 + TICK + 1e-9     # B did not feed it
        assert t_last_a + 1.0 <= t_safe <= t_last_a + 1.0 + TICK + 1e-9
        assert refused[-1][0] <= t_safe and br.lease.refused == len(refused)
        assert br.lease.holder == B and br.status(t).lease_refused == len(refused)
        assert not any(np.any(np.isclose(p, 150.0, atol=0.1)) for t, _, _, p in out if t < t_safe + 0.15)
        assert np.all(np.isclose(out[-1][3], 150.0, atol=0.05))            # B's, after ss0
    finally:
        br.close()


def test_the_lease_lapses_when_the_holders_token_goes(arm, tmp_path):
    """A is killed (its liveliness token goes): the lease is free at once, B takes it with its
    next command."""
    br = _bridge(arm, tmp_path)
    try:
        assert br.command(np.full(24, 90.0), 0.0, None, source=A) == ""
        assert br.command(np.full(24, 80.0), 0.01, None, source=B)
        br.session(f"umarm/t/alive/controller/{A}", False, 0.02)
        assert br.lease.holder == ""
        assert br.command(np.full(24, 80.0), 0.03, None, source=B) == ""
        assert br.lease.holder == B and br.lease.taken == 2
        events = br.lease.take_events()
        assert any("released by controller@aaaaaaaa: its liveliness token went" in e for e in events)
        assert events[-1] == "command lease taken by controller@bbbbbbbb"
    finally:
        br.close()


def test_the_lease_lapses_after_t_safe_without_the_holders_commands(arm, tmp_path):
    br = _bridge(arm, tmp_path)
    try:
        assert br.command(np.full(24, 90.0), 0.0, None, source=A) == ""
        assert br.command(np.full(24, 80.0), 0.99, None, source=B)      # A quiet 0.99 s: still A's
        br.cycle(1.0)
        assert br.lease.holder == ""                                     # t_safe_s = 1.0
        assert br.command(np.full(24, 80.0), 1.01, None, source=B) == ""
        assert br.lease.holder == B
    finally:
        br.close()


def test_an_estop_reset_hands_the_lease_over(arm, tmp_path):
    """The documented take-over from a holder that is alive and streaming: E-stop, reset; the
    next source to command takes the lease."""
    br = _bridge(arm, tmp_path)
    try:
        assert br.command(np.full(24, 90.0), 0.0, None, source=A) == ""
        br.estop("engage", 0.1, "operator: take over")
        assert br.lease.holder == A
        br.estop("reset", 0.2, "operator")
        assert br.lease.holder == ""
        assert br.command(np.full(24, 80.0), 0.3, None, source=B) == ""
        assert br.command(np.full(24, 90.0), 0.31, None, source=A)
    finally:
        br.close()


def test_a_source_that_cannot_be_watched_cannot_take_the_lease(arm, tmp_path):
    """No liveliness token for that session: it could never lose the lease by dying. Commands
    without any source identity are one source, "anonymous" (raw Zenoh tools), or refused."""
    br = _bridge(arm, tmp_path)
    try:
        why = br.command(np.full(24, 90.0), 0.0, None, source="c" * 32)
        assert "no liveliness token" in why and br.lease.refused == 1
        assert br.command(np.full(24, 90.0), 0.1, None, source="") == ""
        assert br.status(0.1).lease_holder == "anonymous"
        assert "held by anonymous" in br.command(np.full(24, 90.0), 0.2, None, source=A)
    finally:
        br.close()
    strict = _bridge(arm, tmp_path, anonymous=False)
    try:
        assert "no Zenoh source identity" in strict.command(np.full(24, 90.0), 0.0, None, source="")
        assert strict.command(np.full(24, 90.0), 0.1, None, source=A) == ""
    finally:
        strict.close()


def test_the_lease_keeps_no_list_of_the_sessions_it_saw(arm, tmp_path):
    br = _bridge(arm, tmp_path)
    try:
        for k in range(10_000):
            zid = f"{k:032x}"
            br.session(f"umarm/t/alive/controller/{zid}", True, k * 0.01)
            br.command(np.full(24, 90.0), k * 0.01, None, source=zid)
            br.session(f"umarm/t/alive/controller/{zid}", False, k * 0.01 + 0.005)
        assert len(br.lease.alive) == 2 and len(br.lease.events) <= 64 and br.lease.taken == 10_000
    finally:
        br.close()


def test_mission_time_ignores_a_wall_clock_step(monkeypatch):
    """The runner's clock: a +10 s NTP step of the wall clock does not move mission time (on
    the wall clock a trace's target jumped 500 mm along a circle at 50 mm/s)."""
    import time as _time

    from nodes.mission.node import MissionNode

    a = MissionNode.now()
    real = _time.time
    monkeypatch.setattr(_time, "time", lambda: real() + 10.0)
    monkeypatch.setattr(_time, "time_ns", lambda: int((real() + 10.0) * 1e9))
    assert MissionNode.now() - a < 1.0


def test_tool_stamps_are_put_on_the_mission_clock():
    """Tool samples carry wall-clock stamps, the runner runs on the monotonic clock: the node puts
    each stamp on the mission clock by its age (before, a step's metrics compared times 1.8e9 s
    apart: a settle time of 1.8e9 s and a circle's mean error of 327 mm were printed)."""
    import time as _time

    from nodes.mission.node import MissionNode

    age_s = 0.25
    t = MissionNode.mono_of_wall_ns(_time.time_ns() - int(age_s * 1e9))
    assert abs((MissionNode.now() - t) - age_s) < 0.02
