"""Our NatNet client over real UDP on loopback: against the Motive emulator (multicast and
unicast, NatNet 3.0 and 4.1), against a replay of the recorded Motive 2.1 session, and with a
server that goes quiet, sends garbage or streams faster than the consumer reads."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fakes.motive import FakeMotive
from helpers import free_port
from pcapng import read_udp

from nodes.arm.description import load_arm
from nodes.config import parse
from nodes.errors import ConfigError, TransportError
from nodes.estimator import natnet as nn
from nodes.estimator.client import NatNetClient, NatNetClientParams, NatNetConnectError
from nodes.sim.motive import MotiveEmulator, MotiveParams, piece_origins0

FIXTURES = Path(__file__).resolve().parent / "data" / "natnet"   # vendored, BSD-3 (LICENSE there)
MODES = [(True, "3.0"), (True, "4.1"), (False, "3.0"), (False, "4.1")]
IDS = [f"{'multicast' if m else 'unicast'}-{v}" for m, v in MODES]


@pytest.fixture(scope="module")
def arm():
    return load_arm()


def still(arm):
    org = piece_origins0(arm)
    g = np.tile(np.eye(4), (len(org), 1, 1))
    g[:, :3, 3] = org
    return lambda: g


def wait_until(pred, timeout=5.0) -> bool:
    """Poll ``pred`` until it holds (True) or ``timeout`` passes (False)."""
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            return False
        time.sleep(0.005)
    return True


class Events:
    """Collects client events; wait for one by kind."""

    def __init__(self):
        self.items = []
        self.cond = threading.Condition()

    def __call__(self, e):
        with self.cond:
            self.items.append(e)
            self.cond.notify_all()

    def wait(self, kind, count=1, timeout=5.0):
        with self.cond:
            ok = self.cond.wait_for(lambda: sum(e.kind == kind for e in self.items) >= count,
                                    timeout)
        assert ok, f"no {kind!r} event; got {[(e.kind, e.message) for e in self.items]}"

    def kinds(self):
        with self.cond:
            return [e.kind for e in self.items]


def rig(arm, *, multicast=True, version="4.1", emu_kw=None, client_kw=None, on_frame=None,
        events=None):
    cmd, data = free_port(), free_port()
    emu = MotiveEmulator(arm, still(arm), MotiveParams(
        command_port=cmd, data_port=data, multicast=multicast, natnet_version=version,
        **(emu_kw or {})))
    client = NatNetClient(NatNetClientParams(
        command_port=cmd, data_port=data, multicast=multicast, **(client_kw or {})),
        on_frame=on_frame, on_event=events)
    return emu, client


@pytest.mark.parametrize(("multicast", "version"), MODES, ids=IDS)
def test_connects_and_streams(arm, multicast, version):
    ev = Events()
    emu, client = rig(arm, multicast=multicast, version=version, events=ev,
                      client_kw={"echo_period_s": 0.05})
    with emu, client:
        info = client.wait_connected(5.0)
        assert info.version == nn.NatNetVersion.parse(version)
        assert info.clock_hz == emu.params.clock_hz and info.multicast == multicast
        defs = client.wait_model_definitions(5.0)
        assert [d.id for d in defs.rigid_bodies] == [b.id for b in arm.mocap_bodies]
        assert client.wait_streaming(5.0)
        frames = [client.get(5.0) for _ in range(20)]
        nums = [f.frame.frame_number for f in frames]
        assert nums == sorted(nums) and len(set(nums)) == 20
        for f in frames:
            assert [rb.id for rb in f.frame.rigid_bodies] == [b.id for b in arm.mocap_bodies]
            hz = info.clock_hz        # Motive's system latency, from the frame's own stamps
            assert f.latency_ns == (f.frame.stamp_transmit - f.frame.stamp_mid_exposure) * 10**9 // hz
            assert f.latency_ns >= 5e6 - 200     # the emulator never sends before its 5 ms
            assert f.t_meas_mono_ns == f.t_arrival_mono_ns - f.latency_ns - f.transit_ns
        assert wait_until(lambda: client.stats().transit_ns > 0)
        st = client.stats()
        assert st.state == "streaming" and st.decode_errors == 0 and st.socket_errors == 0
        assert st.version == info.version
    assert ev.kinds()[:1] == ["connected"] and "streaming" in ev.kinds()
    assert client.stats().state == "stopped"


def test_replays_the_recorded_motive_session():
    """The real Motive 2.1 packets through our sockets: all 518 frames decoded, each one's
    latency the one Motive's stamps give (SampleClient's "System latency")."""
    traffic = read_udp(FIXTURES / "traffic.pcapng")
    frames = [d.payload for d in traffic if d.payload[0] == nn.MessageId.FRAMEOFDATA]
    info_raw = (FIXTURES / "serverinfo_packet_v3.bin").read_bytes()
    info = nn.decode(info_raw)
    fake = FakeMotive(info_raw, (FIXTURES / "modeldef_packet_v3.bin").read_bytes())
    data_port = free_port()
    received = []
    done = threading.Condition()

    def on_frame(rf):
        with done:
            received.append(rf)
            done.notify_all()

    ev = Events()
    client = NatNetClient(NatNetClientParams(command_port=fake.port, data_port=data_port,
                                             echo_period_s=0.0, newest_only=False),   # every one
                          on_frame=on_frame, on_event=ev)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    try:
        with client:
            client.wait_connected(5.0)
            assert [d.name for d in client.wait_model_definitions(5.0).rigid_bodies] == ["RaceQuad"]
            ev.wait("warning")          # the recording streams to 1511, we listen elsewhere
            for raw in frames:
                tx.sendto(raw, ("239.255.42.99", data_port))
            with done:
                assert done.wait_for(lambda: len(received) == 518, 10.0), len(received)
            # a frame flagged "tracked models changed" makes the client ask again
            changed = nn.encode(nn.FrameOfData(163252, params=0x02), nn.V3_0)
            tx.sendto(changed, ("239.255.42.99", data_port))
            with fake.cond:
                assert fake.cond.wait_for(lambda: fake.modeldef_requests >= 2, 5.0)
        assert [rf.frame.frame_number for rf in received] == list(range(162734, 163253))
        for rf in received[:518]:
            f = rf.frame
            assert rf.latency_ns == (f.stamp_transmit - f.stamp_mid_exposure) * 10**9 // info.clock_hz
            assert 5.0e6 < rf.latency_ns < 6.5e6
            assert rf.transit_ns == 0
        st = client.stats()
        assert st.frames == 519 and st.frames_missed == 0 and st.decode_errors == 0
    finally:
        tx.close()
        fake.close()


def test_server_loss_is_detected_and_recovered(arm):
    ev = Events()
    emu, client = rig(arm, events=ev, client_kw={"server_timeout_s": 0.2})
    with emu, client:
        assert client.wait_streaming(5.0)
        emu.pause()
        ev.wait("lost")
        assert client.stats().state == "lost"
        emu.pause(False)
        ev.wait("streaming", count=2)
        assert client.stats().state == "streaming"


def test_unicast_keepalive_keeps_the_subscription(arm):
    """The emulator forgets a unicast client after 0.3 s without a keep-alive; ours sends one
    every 0.1 s, so the stream runs on without a gap."""
    ev = Events()
    got = []
    cond = threading.Condition()

    def on_frame(rf):
        with cond:
            got.append(rf.frame.frame_number)
            cond.notify_all()

    emu, client = rig(arm, multicast=False, events=ev, on_frame=on_frame,
                      emu_kw={"client_timeout_s": 0.3},
                      client_kw={"keepalive_period_s": 0.1, "server_timeout_s": 0.5})
    with emu, client:
        with cond:
            assert cond.wait_for(lambda: got and got[-1] - got[0] >= 150, 10.0)   # > 1.2 s
        with cond:
            gaps = np.diff(got)
        # the emulator never forgot us (it would after 0.3 s = 36 frames): no long gap
        assert gaps.max() < 36, gaps.max()
        assert "lost" not in ev.kinds()


def test_unicast_without_keepalive_loses_and_reconnects(arm):
    ev = Events()
    emu, client = rig(arm, multicast=False, events=ev,
                      emu_kw={"client_timeout_s": 0.2},
                      client_kw={"keepalive_period_s": 30.0, "server_timeout_s": 0.2})
    with emu, client:
        ev.wait("lost")                     # the emulator dropped us
        ev.wait("streaming", count=2)       # the client reconnected by itself


@pytest.mark.parametrize("multicast", [True, False], ids=["multicast", "unicast"])
def test_garbage_is_counted_never_fatal(arm, multicast):
    ev = Events()
    emu, client = rig(arm, multicast=multicast, events=ev)
    good = nn.encode(nn.FrameOfData(5, rigid_bodies=(nn.RigidBody(1, (0.0, 0, 0), (0.0, 0, 0, 1)),)),
                     nn.V4_1)
    junk = [b"", b"\x07", b"\x07\x00\x10\x00short", good[:-7], good[:40] + b"\xff" * 30,
            nn.encode(nn.FrameOfData(5), nn.V3_0), b"\x63\x00\x00\x00", bytes(range(256))]
    with emu, client, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue:
        assert client.wait_streaming(5.0)
        if multicast:
            rogue.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            rogue.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            target = (emu.params.multicast_group, emu.params.data_port)
        else:
            target = client.local_command_address
        for raw in junk:
            rogue.sendto(raw, target)
        ev.wait("decode_error")
        assert wait_until(lambda: client.stats().decode_errors >= len(junk) - 1)
        n = client.stats().frames
        assert wait_until(lambda: client.stats().frames > n + 10)
        st = client.stats()
        assert st.state == "streaming" and "at byte" in st.last_error
        assert ev.kinds().count("decode_error") == 1              # throttled to one a second


def test_no_server_times_out_clearly():
    client = NatNetClient(NatNetClientParams(command_port=free_port(), data_port=free_port(),
                                             connect_retry_s=0.05))
    with client:
        with pytest.raises(NatNetConnectError, match=r"127\.0\.0\.1:\d+ within 0.3 s"):
            client.wait_connected(0.3)
        assert isinstance(NatNetConnectError("x"), TransportError)
        assert client.stats().state == "connecting"


def test_consumer_errors_and_slow_consumers(arm):
    calls = []

    def bad(rf):
        calls.append(rf)
        raise RuntimeError("consumer bug")

    emu, client = rig(arm, on_frame=bad)
    with emu, client:
        assert client.wait_streaming(5.0)
        assert wait_until(lambda: client.stats().callback_errors >= 5)
        assert client.stats().state == "streaming" and "consumer bug" in client.stats().last_error
    emu, client = rig(arm, client_kw={"queue_size": 2})
    with emu, client:
        assert client.wait_streaming(5.0)
        assert wait_until(lambda: client.stats().queue_dropped >= 5)
        a, b = client.get(1.0), client.get(1.0)
        assert a.frame.frame_number < b.frame.frame_number
        latest = client.stats().frames
        assert b.frame.frame_number >= latest - 3          # oldest dropped, not newest


def test_a_client_behind_hands_on_only_the_newest_frame(arm):
    """Frames that queued on the socket while the consumer was busy are passed over, counted,
    and not counted as missed: the next frame handed on is the newest."""
    got: list[int] = []

    def slow(rf):
        got.append(rf.frame.frame_number)
        if len(got) == 5:
            time.sleep(0.1)                       # 12 frames queue at 120 Hz

    emu, client = rig(arm, on_frame=slow)
    with emu, client:
        assert client.wait_streaming(5.0)
        assert wait_until(lambda: len(got) >= 15)
        st = client.stats()
    jump = got[5] - got[4]
    assert jump >= 6, got[:10]
    assert st.passed_over >= jump - 1 and st.frames_missed == 0, st
    assert all(b > a for a, b in zip(got, got[1:], strict=False))


def test_params_are_validated():
    with pytest.raises(ValueError, match="server_address"):
        NatNetClientParams(server_address="motive.local")
    with pytest.raises(ValueError, match="not a multicast"):
        NatNetClientParams(multicast_group="192.168.1.1")
    with pytest.raises(ValueError, match="NatNet version"):
        NatNetClientParams(natnet_version="four")
    with pytest.raises(ConfigError, match="command_port"):
        parse(NatNetClientParams, {"command_port": 70000}, file="p.toml", key="estimator.natnet")
    with pytest.raises(ConfigError, match="unknown key"):
        parse(NatNetClientParams, {"server": "1.2.3.4"}, file="p.toml", key="estimator.natnet")
    p = parse(NatNetClientParams, {"server_address": "192.168.1.100", "local_address":
                                   "192.168.1.120", "multicast": False}, file="p.toml")
    assert (p.server_address, p.multicast, p.command_port) == ("192.168.1.100", False, 1510)


def test_forced_version_overrides_the_server(arm):
    """natnet_version forces the layout (a server that misreports its version)."""
    emu, client = rig(arm, version="4.1", client_kw={"natnet_version": "3.0"})
    with emu, client:
        client.wait_connected(5.0)
        assert client.stats().version == nn.V3_0
        assert wait_until(lambda: client.stats().decode_errors > 0)
        assert client.stats().frames == 0
