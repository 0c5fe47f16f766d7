"""Our NatNet client: connect to Motive, follow its stream, time-stamp every frame.

One reader thread owns both sockets and does everything: it sends ``NAT_CONNECT`` until
``NAT_SERVERINFO`` arrives (which gives the NatNet version, hence the frame layout, and the
server's clock rate), requests the model definitions (again whenever a frame says the tracked
models changed), receives frames, sends keep-alives (unicast) and clock echoes, and notices when
the server goes quiet. Nothing it receives can stop it: a packet that fails to decode is counted
and reported (``decode_errors``, ``last_error``, a throttled ``decode_error`` event), a socket
error likewise.

Only our server is listened to. Every packet's source address is checked before it is decoded:
frames, server info and model definitions are taken only from ``server_address`` (any port: in
multicast Motive sends frames from its data socket, replies from its command port). Anything
else -- a second Motive on the default multicast group (labs with several rooms), or any host
sending to our ports -- is counted (``foreign_packets``, ``last_foreign``, a throttled
``foreign`` event) and dropped, so a foreign server description can never change the decoder's
NatNet version and a foreign frame never reaches the estimator. With ``server_address = ""``
(the server is not known) the client asks with ``NAT_DISCOVERY`` (to ``discovery_address``,
broadcast by default) and follows the first server that answers, for the life of the client;
every other source is foreign from then on.

Sockets (addresses and ports all from :class:`NatNetClientParams`):

- command socket: bound to ``(local_address, 0)``, sends to ``(server_address, command_port)``;
  receives server info, model definitions, responses and echoes. In unicast mode Motive sends
  the frames to this socket too (to the address its ``NAT_CONNECT`` came from), and the client
  keeps the subscription alive with ``NAT_KEEPALIVE`` every ``keepalive_period_s``.
- data socket (multicast only): bound to ``(multicast_group, data_port)`` with SO_REUSEADDR
  (binding to the group, not to an interface address, is what lets Linux deliver the group's
  datagrams and only those), member of the group on the interface ``local_address``.

Measurement time. Motive stamps each frame in its own high-resolution clock (``clock_hz`` ticks
per second): camera mid-exposure, camera data received, transmit. Their difference transmit -
mid-exposure is the *system latency* (what SampleClient prints), measured by Motive itself. The
client takes the host clocks right after ``recvfrom`` returns and puts the frame's measurement
(mid-exposure) at

    t_meas = t_arrival - system_latency - transit

where ``transit`` (network and socket, server transmit -> our arrival) is estimated as half the
smallest round trip of the last ``echo_window`` ``NAT_ECHOREQUEST``/``NAT_ECHORESPONSE``
exchanges (0 with echoes off). This needs no clock synchronisation and no drift model; its error
is the transit jitter (tens of microseconds on a wired LAN or loopback). ``t_meas`` is given in
both host clocks: ``time.monotonic_ns`` (for control) and ``time.time_ns`` (the wire messages'
clock). A system latency outside [0, ``max_latency_s``] is treated as unknown (0) and counted.
"""

from __future__ import annotations

import logging
import queue
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

from ..config import non_negative, port_or_any, positive
from ..errors import TransportError
from . import natnet as nn

log = logging.getLogger(__name__)
_FRAME_ID = struct.pack("<H", nn.MessageId.FRAMEOFDATA)     # a packet's first two bytes

State = Literal["stopped", "connecting", "connected", "streaming", "lost"]


@dataclass(frozen=True)
class NatNetClientParams:
    """Where Motive is and how to listen to it. Defaults are Motive's own defaults, on loopback.

    ``server_address``: Motive's IP (its command port answers connects); the only source whose
    packets are taken. "": not known -- the first server to answer a ``NAT_DISCOVERY`` sent to
    ``discovery_address`` (the broadcast address by default) is followed. ``local_address``: this
    host's interface towards Motive (bind address, multicast interface). ``multicast``: Motive's
    "Transmission Type" (multicast to ``multicast_group:data_port``, or unicast to us).
    ``natnet_version``: "" to decode with the version the server reports, else e.g. "4.1".
    ``bodies_only``: decode only rigid bodies and timing (markers, skeletons, assets, force plates,
    devices skipped, bounds-checked): the estimator needs nothing else, and it is the fast path.
    """

    server_address: str = "127.0.0.1"
    discovery_address: str = "255.255.255.255"
    local_address: str = "127.0.0.1"
    multicast: bool = True
    multicast_group: str = "239.255.42.99"
    command_port: int = field(default=1510, metadata={"check": port_or_any})
    data_port: int = field(default=1511, metadata={"check": port_or_any})
    natnet_version: str = ""
    bodies_only: bool = True
    client_name: str = "umarm"
    connect_retry_s: float = field(default=0.5, metadata={"check": positive})
    server_timeout_s: float = field(default=0.5, metadata={"check": positive})
    keepalive_period_s: float = field(default=1.0, metadata={"check": positive})
    echo_period_s: float = field(default=1.0, metadata={"check": non_negative})
    echo_window: int = field(default=16, metadata={"check": lambda v: None if v >= 1 else
                                                    f"must be >= 1, got {v}"})
    max_latency_s: float = field(default=1.0, metadata={"check": positive})
    recv_buffer_bytes: int = field(default=1 << 20, metadata={"check": positive})
    queue_size: int = field(default=8, metadata={"check": positive})
    event_throttle_s: float = field(default=1.0, metadata={"check": non_negative})
    # Hand on only the newest of the frames queued on the socket (the others decoded, counted in
    # passed_over): what a control loop wants when its thread fell behind. False: every frame
    # (a recorder, a replay).
    newest_only: bool = True

    def __post_init__(self) -> None:
        for name in ("server_address", "local_address", "multicast_group", "discovery_address"):
            if name == "server_address" and not self.server_address:
                continue                                 # not known: discovered
            try:
                socket.inet_aton(getattr(self, name))
            except OSError as e:
                raise ValueError(f"{name} must be an IPv4 address, got "
                                 f"{getattr(self, name)!r}") from e
        if self.multicast and not 224 <= int(self.multicast_group.split(".")[0]) <= 239:
            raise ValueError(f"multicast_group {self.multicast_group} is not a multicast address")
        if self.natnet_version:
            nn.NatNetVersion.parse(self.natnet_version)


class Clock(Protocol):
    def monotonic_ns(self) -> int: ...
    def time_ns(self) -> int: ...


class SystemClock:
    monotonic_ns = staticmethod(time.monotonic_ns)
    time_ns = staticmethod(time.time_ns)


@dataclass(frozen=True, slots=True)
class ReceivedFrame:
    """A decoded frame with its host-side timing [ns]. ``t_meas_*``: camera mid-exposure in host
    time (see the module docstring); ``latency_ns``: Motive's system latency;
    ``transit_ns``: the echo-based transit estimate used."""

    frame: nn.FrameOfData
    t_arrival_mono_ns: int
    t_arrival_wall_ns: int
    t_meas_mono_ns: int
    t_meas_wall_ns: int
    latency_ns: int
    transit_ns: int


@dataclass(frozen=True, slots=True)
class ClientEvent:
    """Something the operator should hear about. ``kind``: connected, streaming, lost,
    model_definitions, decode_error, socket_error, warning, foreign (a packet from anyone but
    our server, throttled), discovered (server_address "" and a server answered)."""

    kind: str
    message: str
    t_mono_ns: int


@dataclass(frozen=True, slots=True)
class ClientStats:
    state: State
    frames: int
    frames_missed: int               # gaps in the frame numbers (drops upstream or on the wire)
    decode_errors: int
    socket_errors: int
    callback_errors: int
    queue_dropped: int
    latency_unknown: int
    last_error: str
    server: nn.ServerInfo | None
    version: nn.NatNetVersion | None
    transit_ns: int
    last_frame_age_s: float
    foreign_packets: int = 0         # from any source but our server: dropped undecoded
    last_foreign: str = ""           # the last one's source and kind, for the log
    server_address: str = ""         # whom we listen to ("" while a discovery is unanswered)
    passed_over: int = 0             # frames not handed on: a newer one was queued behind (newest_only)


class NatNetConnectError(TransportError):
    """No server answered within the timeout; names the server and ports."""


class NatNetClient:
    """A NatNet client running in its own thread. Use as a context manager or start()/stop().

    ``on_frame(ReceivedFrame)`` is called in the reader thread (keep it short); without it frames
    go to a bounded queue read with :meth:`get` (the oldest is dropped when full, counted).
    ``on_event(ClientEvent)`` likewise for state changes and (throttled) errors.
    """

    def __init__(self, params: NatNetClientParams = NatNetClientParams(), *,
                 on_frame: Callable[[ReceivedFrame], None] | None = None,
                 on_event: Callable[[ClientEvent], None] | None = None,
                 clock: Clock | None = None) -> None:
        self.params = params
        self._on_frame = on_frame
        self._on_event = on_event
        self._clock = clock or SystemClock()
        self._forced = nn.NatNetVersion.parse(params.natnet_version) if params.natnet_version else None
        self._queue: queue.Queue[ReceivedFrame] = queue.Queue(params.queue_size)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._server_event = threading.Event()
        self._streaming_event = threading.Event()
        self._model_event = threading.Event()
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        # state below is written by the reader thread only
        self._state: State = "stopped"
        self._server: nn.ServerInfo | None = None
        self._version: nn.NatNetVersion | None = self._forced
        self._models: nn.ModelDefinitions | None = None
        self._frames = 0
        self._missed = 0
        self._decode_errors = 0
        self._socket_errors = 0
        self._callback_errors = 0
        self._queue_dropped = 0
        self._passed_over = 0
        self._latency_unknown = 0
        self._foreign = 0
        self._last_foreign = ""
        self._last_error = ""
        # the only source we take packets from; None until a discovery is answered
        self._server_ip: str | None = params.server_address or None
        self._last_frame_number: int | None = None
        self._last_frame_mono = 0
        self._rtts: deque[int] = deque(maxlen=params.echo_window)
        self._last_event_mono: dict[str, int] = {}
        self._next_connect = 0
        self._next_keepalive = 0
        self._next_echo = 0
        self._next_modeldef = 0
        self._want_models = True

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> NatNetClient:
        if self._thread is not None:
            return self
        p = self.params
        try:
            self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._cmd.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, p.recv_buffer_bytes)
            self._cmd.bind((p.local_address, 0))
            if not p.server_address:
                self._cmd.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            if p.multicast:
                d = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._data = d
                d.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                if hasattr(socket, "SO_REUSEPORT"):
                    d.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
                d.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, p.recv_buffer_bytes)
                d.bind((p.multicast_group, p.data_port))
                d.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                             socket.inet_aton(p.multicast_group) + socket.inet_aton(p.local_address))
            self._wake_r, self._wake_w = socket.socketpair()
        except OSError as e:
            self._close_sockets()
            raise NatNetConnectError(
                f"cannot open NatNet sockets (local {p.local_address}, "
                f"{'multicast ' + p.multicast_group + ':' + str(p.data_port) if p.multicast else 'unicast'}"
                f"): {e}") from e
        self._stop.clear()
        self._state = "connecting"
        self._thread = threading.Thread(target=self._run, name="natnet-client", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"x")
            except OSError:
                pass
        thread.join(timeout=5.0)
        if self._cmd is not None and self._server is not None:
            try:
                self._cmd.sendto(nn.encode(nn.Disconnect()), self._server_addr)
            except OSError:
                pass
        self._close_sockets()
        self._state = "stopped"

    def __enter__(self) -> NatNetClient:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _close_sockets(self) -> None:
        for s in (self._cmd, self._data, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._cmd = self._data = self._wake_r = self._wake_w = None

    # --- public queries ----------------------------------------------------------------------

    @property
    def local_command_address(self) -> tuple[str, int]:
        """The (address, port) our command socket is bound to (where unicast frames arrive)."""
        if self._cmd is None:
            raise TransportError("client not started")
        return self._cmd.getsockname()

    def wait_connected(self, timeout_s: float) -> nn.ServerInfo:
        """Block until the server has answered; raises NatNetConnectError on timeout."""
        if not self._server_event.wait(timeout_s):
            p = self.params
            where = p.server_address or f"{p.discovery_address} (discovery)"
            raise NatNetConnectError(
                f"no NatNet server info from {where}:{p.command_port} within {timeout_s} s")
        assert self._server is not None
        return self._server

    def wait_streaming(self, timeout_s: float) -> bool:
        return self._streaming_event.wait(timeout_s)

    def wait_model_definitions(self, timeout_s: float) -> nn.ModelDefinitions | None:
        return self._models if self._model_event.wait(timeout_s) else None

    def get(self, timeout_s: float | None = None) -> ReceivedFrame | None:
        """The oldest queued frame, waiting up to ``timeout_s`` (None: forever); None if none."""
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def request_model_definitions(self) -> None:
        self._want_models = True
        self._next_modeldef = 0

    @property
    def model_definitions(self) -> nn.ModelDefinitions | None:
        return self._models

    def stats(self) -> ClientStats:
        now = self._clock.monotonic_ns()
        with self._lock:
            return ClientStats(
                state=self._state, frames=self._frames, frames_missed=self._missed,
                decode_errors=self._decode_errors, socket_errors=self._socket_errors,
                callback_errors=self._callback_errors, queue_dropped=self._queue_dropped,
                latency_unknown=self._latency_unknown, last_error=self._last_error,
                server=self._server, version=self._version, transit_ns=self._transit_ns(),
                last_frame_age_s=(now - self._last_frame_mono) / 1e9 if self._frames else float("inf"),
                foreign_packets=self._foreign, last_foreign=self._last_foreign,
                server_address=self._server_ip or "", passed_over=self._passed_over)

    # --- the reader thread -------------------------------------------------------------------

    @property
    def _server_addr(self) -> tuple[str, int]:
        """Where requests go: our server, or the discovery address while it is not known."""
        return (self._server_ip or self.params.discovery_address, self.params.command_port)

    def _run(self) -> None:
        socks = [s for s in (self._cmd, self._data, self._wake_r) if s is not None]
        while not self._stop.is_set():
            now = self._clock.monotonic_ns()
            timeout_s = max(0.0, min(self._periodic(now), 0.05))
            try:
                ready, _, _ = select.select(socks, [], [], timeout_s)
            except (OSError, ValueError) as e:
                if self._stop.is_set():
                    break
                self._error("socket_error", f"select: {e}")
                time.sleep(0.01)
                continue
            for s in ready:
                if s is self._wake_r:
                    return
                self._drain(s)

    def _drain(self, s: socket.socket) -> None:
        # Read everything queued on this socket without blocking, stamping each on arrival. Of
        # the frames, only the newest goes on. Several are queued only when this thread fell
        # behind (a composed loop runs the estimate, the controller and the bridge on it), and
        # each older one, stamped now, would pass for fresh while it costs the work that keeps
        # the thread behind. Other packets are handled in order.
        pending: tuple[bytes, int, int] | None = None
        while True:
            try:
                data, addr = s.recvfrom(65536, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            except OSError as e:
                self._error("socket_error", f"recv: {e}")
                break
            t_mono = self._clock.monotonic_ns()
            t_wall = self._clock.time_ns()
            if self._server_ip is None:
                self._discovered(data, addr, t_mono)
            elif addr[0] != self._server_ip:
                self._foreign_packet(data, addr)
            elif self.params.newest_only and data[:2] == _FRAME_ID:
                if pending is not None:
                    self._handle(*pending, hand_on=False)
                pending = (data, t_mono, t_wall)
            else:
                self._handle(data, t_mono, t_wall)
        if pending is not None:
            self._handle(*pending)

    def _foreign_packet(self, data: bytes, addr: tuple[str, int]) -> None:
        """A packet from anyone but our server: counted and dropped, never decoded."""
        try:
            kind = nn.MessageId(nn.decode_header(data)[0]).name
        except (nn.NatNetDecodeError, ValueError):
            kind = "unknown"
        what = f"{kind} from {addr[0]}:{addr[1]}"
        with self._lock:
            self._foreign += 1
            self._last_foreign = what
            n = self._foreign
        self._error("foreign", f"{what} ignored: we follow only "
                    f"{self._server_ip or 'the server that answers our discovery'} "
                    f"({n} foreign packets so far)", count=False)

    def _discovered(self, data: bytes, addr: tuple[str, int], t_mono: int) -> None:
        """Server not known yet: the first server info answering our discovery names it."""
        try:
            mid, _ = nn.decode_header(data)
            info = nn.decode(data) if mid == nn.MessageId.SERVERINFO else None
        except nn.NatNetDecodeError:
            info = None
        if not isinstance(info, nn.ServerInfo):
            self._foreign_packet(data, addr)
            return
        with self._lock:
            self._server_ip = addr[0]
        self._emit("discovered", f"{info.name} at {addr[0]} answered the discovery: following it "
                   "(and only it) from now on", t_mono)
        # The subscription itself (unicast) comes with NAT_CONNECT, now to that server only.
        self._send(nn.Connect(self.params.client_name, (0, 1, 0, 0), (4, 1, 0, 0)))
        self._next_connect = t_mono + int(self.params.connect_retry_s * 1e9)

    def _handle(self, data: bytes, t_mono: int, t_wall: int, *, hand_on: bool = True) -> None:
        """Decode one packet and act on it; a frame with ``hand_on`` False (a newer one is
        queued behind it) is only checked and counted."""
        try:
            mid, _ = nn.decode_header(data)
            if mid == nn.MessageId.FRAMEOFDATA:
                if self._version is None:
                    return                   # server info not in yet: layout unknown
                f = nn.decode_frame(data, self._version, bodies_only=self.params.bodies_only)
                if hand_on:
                    self._frame(f, t_mono, t_wall)
                else:
                    self._pass_over(f)
                return
            packet = nn.decode(data, self._version or nn.V3_0)
        except nn.NatNetDecodeError as e:
            with self._lock:
                self._decode_errors += 1
                self._last_error = str(e)
            self._error("decode_error", str(e), count=False)
            return
        if isinstance(packet, nn.ServerInfo):
            self._server_info(packet, t_mono)
        elif isinstance(packet, nn.ModelDefinitions):
            self._models = packet
            self._want_models = False
            self._model_event.set()
            self._emit("model_definitions",
                       f"{len(packet.rigid_bodies)} rigid bodies: "
                       + ", ".join(f"{d.id} {d.name!r}" for d in packet.rigid_bodies), t_mono)
        elif isinstance(packet, nn.EchoResponse):
            rtt = t_mono - packet.client_stamp
            if 0 <= rtt < int(self.params.max_latency_s * 1e9):
                with self._lock:
                    self._rtts.append(rtt)

    def _count_frame(self, f: nn.FrameOfData) -> None:
        """A frame received (the lock held): counted, and a gap in the numbers counted missed."""
        last = self._last_frame_number
        if last is not None and f.frame_number > last + 1:
            self._missed += f.frame_number - last - 1
        self._last_frame_number = f.frame_number
        self._frames += 1

    def _pass_over(self, f: nn.FrameOfData) -> None:
        """A frame replaced by a newer one in the same drain: received, not handed on."""
        with self._lock:
            self._passed_over += 1
            self._count_frame(f)

    def _server_info(self, s: nn.ServerInfo, t_mono: int) -> None:
        p = self.params
        version = self._forced or s.version
        if (version.major, version.minor) < nn.SUPPORTED_MIN:
            self._error("warning", f"server {s.name} streams NatNet {s.version}; 3.0+ is needed")
            return
        first = self._server is None
        with self._lock:
            self._server = s
            self._version = version
            rejoined = self._state == "lost"
            if self._state == "connecting":
                self._state = "connected"
        self._server_event.set()
        if rejoined:
            # a server that answers again may be a restarted Motive with other models
            self.request_model_definitions()
        if first:
            self._emit("connected", f"{s.name} {'.'.join(map(str, s.app_version))}, NatNet "
                       f"{s.version} (decoding as {version}), clock {s.clock_hz} Hz", t_mono)
            if s.clock_hz <= 0:
                self._error("warning", "server sent no clock rate: frame latency unknown")
            if p.multicast and s.clock_hz > 0 and (
                    not s.multicast or s.multicast_group != p.multicast_group
                    or s.data_port != p.data_port):
                where = f"multicast {s.multicast_group}" if s.multicast else "unicast"
                self._error("warning", f"server streams {where}:{s.data_port}, we listen on "
                            f"{p.multicast_group}:{p.data_port}")

    def _frame(self, f: nn.FrameOfData, t_mono: int, t_wall: int) -> None:
        server = self._server
        clock_hz = server.clock_hz if server is not None else 0
        latency = 0
        if clock_hz > 0 and f.stamp_transmit:
            latency = (f.stamp_transmit - f.stamp_mid_exposure) * 1_000_000_000 // clock_hz
            if not 0 <= latency <= self.params.max_latency_s * 1e9:
                latency = -1
        elif clock_hz > 0:
            latency = -1
        transit = self._transit_ns()
        unknown = latency < 0
        if unknown:
            latency = 0
        back = latency + transit
        rf = ReceivedFrame(f, t_mono, t_wall, t_mono - back, t_wall - back, latency, transit)
        with self._lock:
            if unknown:
                self._latency_unknown += 1
            self._count_frame(f)
            self._last_frame_mono = t_mono
            previous = self._state
            self._state = "streaming"
        if previous != "streaming":
            self._streaming_event.set()
            self._emit("streaming", f"frames arriving (frame {f.frame_number})", t_mono)
        if f.tracked_models_changed:
            self.request_model_definitions()
        if self._on_frame is not None:
            try:
                self._on_frame(rf)
            except Exception as e:   # noqa: BLE001 - a consumer bug must not stop the stream
                with self._lock:
                    self._callback_errors += 1
                    self._last_error = f"on_frame: {e!r}"
                self._error("warning", f"on_frame raised {e!r}", count=False)
            return
        while True:
            try:
                self._queue.put_nowait(rf)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    with self._lock:
                        self._queue_dropped += 1
                except queue.Empty:
                    pass

    def _periodic(self, now: int) -> float:
        """Send what is due; returns seconds until the next thing is due."""
        p = self.params
        nxt = []
        cmd = self._cmd
        assert cmd is not None
        if self._state in ("connecting", "lost") and now >= self._next_connect:
            cls = nn.Connect if self._server_ip else nn.Discovery
            self._send(cls(p.client_name, (0, 1, 0, 0), (4, 1, 0, 0)))
            self._next_connect = now + int(p.connect_retry_s * 1e9)
        if self._state in ("connecting", "lost"):
            nxt.append(self._next_connect)
        if self._server is not None:
            if self._want_models and now >= self._next_modeldef:
                self._send(nn.RequestModelDef())
                self._next_modeldef = now + int(p.connect_retry_s * 1e9)
            if self._want_models:
                nxt.append(self._next_modeldef)
            if not p.multicast:
                if now >= self._next_keepalive:
                    self._send(nn.KeepAlive())
                    self._next_keepalive = now + int(p.keepalive_period_s * 1e9)
                nxt.append(self._next_keepalive)
            if p.echo_period_s > 0:
                if now >= self._next_echo:
                    self._send(nn.EchoRequest(self._clock.monotonic_ns()))
                    self._next_echo = now + int(p.echo_period_s * 1e9)
                nxt.append(self._next_echo)
        if self._state == "streaming":
            deadline = self._last_frame_mono + int(p.server_timeout_s * 1e9)
            if now >= deadline:
                with self._lock:
                    self._state = "lost"
                self._streaming_event.clear()
                self._emit("lost", f"no frame for {p.server_timeout_s} s from "
                           f"{self._server_ip}: server lost, reconnecting", now)
                self._next_connect = now
                nxt.append(now)
            else:
                nxt.append(deadline)
        return (min(nxt) - now) / 1e9 if nxt else 0.05

    def _send(self, packet: nn.Packet) -> None:
        assert self._cmd is not None
        try:
            self._cmd.sendto(nn.encode(packet), self._server_addr)
        except OSError as e:
            self._error("socket_error", f"send {type(packet).__name__} to "
                        f"{self._server_addr[0]}:{self._server_addr[1]}: {e}")

    def _transit_ns(self) -> int:
        return min(self._rtts) // 2 if self._rtts else 0

    # --- reporting ---------------------------------------------------------------------------

    def _error(self, kind: str, message: str, *, count: bool = True) -> None:
        if count and kind == "socket_error":
            with self._lock:
                self._socket_errors += 1
                self._last_error = message
        now = self._clock.monotonic_ns()
        last = self._last_event_mono.get(kind)
        if last is not None and now - last < self.params.event_throttle_s * 1e9:
            return
        self._last_event_mono[kind] = now
        log.warning("natnet client: %s: %s", kind, message)
        self._emit(kind, message, now, log_it=False)

    def _emit(self, kind: str, message: str, t_mono: int, *, log_it: bool = True) -> None:
        if log_it:
            log.info("natnet client: %s: %s", kind, message)
        if self._on_event is not None:
            try:
                self._on_event(ClientEvent(kind, message, t_mono))
            except Exception as e:   # noqa: BLE001 - a consumer bug must not stop the stream
                with self._lock:
                    self._callback_errors += 1
                log.warning("natnet client: on_event raised %r", e)

