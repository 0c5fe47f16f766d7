"""Joint estimates from the Hall angle sensors: the ``hall`` source beside ``mocap``.

Two readouts deliver :class:`EncoderReading` objects on their own thread:

- :class:`HubReadout`: the encoder hub's USB serial frames (``hall_hub.HubReader``: CRC,
  resynchronisation, gaps, unplug and replug, stuck sensors);
- :class:`SpiReadout`: the AS5048A daisy chain read by this computer at ``rate_hz``
  (``as5048.ChainReader``: parity, error flags, diagnostics), on ``/dev/spidevB.D`` or, for the
  simulator, ``unix://PATH`` (``spi_link.SocketSpi``).

:class:`HallSource` turns each reading, on that same thread, into a
:class:`~nodes.estimator.joints.JointEstimate`: the calibrated angles
(``encoder_calibration.joint_angles_rad``), velocities (below), per-joint
validity (a sensor error or a stuck sensor invalidates its joint, whose angle is held as a lost
mocap body's is) and the tool pose by forward kinematics. The measurement time is the reading's
arrival on this computer (the hub samples about 1 ms before; the SPI chain's sample is one
transfer old), which makes the estimator's figure "arrival -> published" exact.

Velocities: the least-squares slope of each joint's last ``velocity_window`` readings (their
real arrival times). At 500 Hz, 10 readings span 18 ms: a delay of 9 ms, as the mocap path's
20 Hz first-order filter (8 ms), with a noise of sigma / (dt sqrt(sum (k - k_mean)^2)) =
1.05 mrad / (2 ms * 9.1) = 0.06 rad/s at the data sheet's sensor noise, where the first-order
filter on first differences at this rate would leave 0.26 rad/s. A joint invalid, or a gap
longer than ``velocity.max_gap_s``, restarts its window at dq = 0; 3 readings are needed.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from ..arm.description import ArmDescription
from ..arm.kinematics import fk_tool
from ..arm.rotations import quat_xyzw_from_matrix_1
from ..config import positive
from .encoder_calibration import RAD_PER_COUNT, EncoderCalibration, joint_angles_rad
from .hall_hub import HubReader, HubReaderParams, HubReading, LinkState
from .joints import JointEstimate, VelocityFilterParams
from .source import SourceSample, SourceStatus


@dataclass(frozen=True)
class SpiReadoutParams:
    """``[nodes.estimator.params.hall.spi]``: the chain read by this computer."""

    # "/dev/spidev0.0" on the onboard computer; "unix://PATH" for the simulator's chain; the
    # profile names it (required).
    device: str = field(metadata={"check": lambda v: None if v else "name the SPI device"})
    speed_hz: int = field(default=1_000_000, metadata={"check": positive})
    rate_hz: float = field(default=500.0, metadata={"check": positive})
    diag_every: int = field(default=50, metadata={"check": positive})


@dataclass(frozen=True)
class HallParams:
    """``[nodes.estimator.params.hall]``: which readout, and the calibration file."""

    readout: Literal["hub", "spi"] = "hub"
    hub: dict = field(default_factory=dict)       # HubReaderParams
    spi: dict = field(default_factory=dict)       # SpiReadoutParams
    # The file `umarm calibrate encoders` writes (relative to the profile); required.
    calibration: str = ""
    # Publish every k-th estimate; the angles, velocities and stuck-sensor checks run on every
    # reading. 4: a 500 Hz hub gives state/joints at 125 Hz, about the mocap rate the controller
    # and the bus are sized for (the controller runs once per state sample, ~1 ms with its
    # feedforward; at 500 Hz it starves a 2-core machine: docs/encoders.md). 1: the sensor rate.
    publish_every: int = field(default=4, metadata={"check": positive})
    # Readings in each joint's velocity slope (module docstring).
    velocity_window: int = field(default=10, metadata={"check": lambda v: None if v >= 3 else "must be >= 3"})


@dataclass(frozen=True, slots=True)
class EncoderReading:
    """One read of all sensors: raw counts (-1 where not valid), validity, arrival time."""

    raw_counts: np.ndarray
    valid: np.ndarray
    t_meas_mono_ns: int
    seq: int


@dataclass(frozen=True)
class ReadoutStats:
    state: LinkState
    readings: int
    errors: int           # frames or transfers rejected (CRC, header, parity, transfer failures)
    detail: str


class Readout(Protocol):
    def start(self, on_reading: Callable[[EncoderReading], None]) -> None: ...
    def stop(self) -> None: ...
    def stats(self) -> ReadoutStats: ...


class HubClock:
    """The host time [monotonic ns] of a hub frame, from the hub's own clock.

    Frames reach us in bursts: USB packs them, and our reader thread is not always scheduled
    the moment one lands. Stamped at arrival, five frames 2 ms apart may carry times 0.1 ms
    apart, and a velocity fitted to those is five times too large -- a spike the controller's
    D term turns into a saturated command. The hub stamps each frame with its clock
    (``t_hub_us``), so: ``t = t_hub + offset``, the offset the least ``t_rx - t_hub`` seen over
    the last ``window_s`` (the frame that came with the least delay; the window lets the
    offset follow the two crystals' drift, ~100 ppm). The u32 microsecond clock's wrap (every
    71.6 min) is unwrapped; a clock that jumps back (the hub rebooted, replugged) starts over.
    """

    WRAP_US = 1 << 32

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_ns = int(window_s * 1e9)
        self.reset()

    def reset(self) -> None:
        self._last_raw: int | None = None
        self._wraps = 0
        self._mins: deque[tuple[int, int]] = deque()     # (t_rx, t_rx - t_hub), d increasing

    def stamp(self, t_rx_ns: int, t_hub_us: int) -> int:
        last = self._last_raw
        if last is not None and t_hub_us < last:
            if last - t_hub_us > self.WRAP_US // 2:
                self._wraps += 1                              # the u32 wrapped
            else:
                self.reset()                                  # the hub's clock restarted
        self._last_raw = t_hub_us
        t_hub_ns = (self._wraps * self.WRAP_US + t_hub_us) * 1000
        d = t_rx_ns - t_hub_ns
        q = self._mins
        while q and q[-1][1] >= d:
            q.pop()
        q.append((t_rx_ns, d))
        while q[0][0] < t_rx_ns - self.window_ns:
            q.popleft()
        return t_hub_ns + q[0][1]


class HubReadout:
    """The encoder hub on USB serial (:class:`~nodes.estimator.hall_hub.HubReader`); readings
    stamped by the hub's clock (:class:`HubClock`)."""

    def __init__(self, params: HubReaderParams,
                 on_state: Callable[[LinkState, str], None] | None = None) -> None:
        self.params = params
        self.on_state = on_state
        self.reader: HubReader | None = None
        self.clock = HubClock()

    def start(self, on_reading: Callable[[EncoderReading], None]) -> None:
        clock = self.clock

        def relay(r: HubReading) -> None:
            valid = np.array(r.valid, dtype=bool)
            counts = np.where(valid, np.array(r.frame.raw_counts, dtype=np.int64), -1)
            t = clock.stamp(r.t_rx_mono_ns, r.frame.t_hub_us)
            on_reading(EncoderReading(counts, valid, t, r.frame.seq))

        self.reader = HubReader(self.params, on_reading=relay, on_state=self.on_state)
        self.reader.start()

    def stop(self) -> None:
        if self.reader is not None:
            self.reader.close()

    def stats(self) -> ReadoutStats:
        if self.reader is None:
            return ReadoutStats("down", 0, 0, "not started")
        s = self.reader.stats()
        errors = s.crc_errors + s.bad_headers + s.bad_fields + s.wrong_n
        detail = (f"hub {self.params.device} {s.state}: {s.frames} frames, {s.crc_errors} CRC errors, "
                  f"{s.gaps} gaps ({s.missing} frames lost), {s.resyncs} bytes skipped, "
                  f"{s.frozen_events} stuck-sensor events, {s.opens} opens, {s.dropped} frames "
                  "passed over (this reader behind: a newer one in the same read)")
        if s.last_error:
            detail += f"; last error: {s.last_error}"
        return ReadoutStats(s.state, s.frames, errors, detail)


def open_spi(p: SpiReadoutParams):
    """The chain's ``xfer2`` device: spidev for ``/dev/spidevB.D``, the socket for ``unix://``."""
    if p.device.startswith("unix://"):
        from .spi_link import SocketSpi

        return SocketSpi(p.device[len("unix://"):])
    from .as5048 import EncoderParamError, open_spidev

    name = p.device.removeprefix("/dev/spidev")
    try:
        bus, dev = (int(x) for x in name.split("."))
    except ValueError as e:
        raise EncoderParamError(f"SPI device {p.device!r}: expected /dev/spidevB.D or unix://PATH") from e
    return open_spidev(bus, dev, p.speed_hz)


class SpiReadout:
    """The AS5048A chain read by this computer at ``rate_hz`` on its own thread. A transfer that
    fails (device gone, chain unpowered) marks the link ``down`` and is retried every 0.1 s."""

    def __init__(self, params: SpiReadoutParams, n: int,
                 on_state: Callable[[LinkState, str], None] | None = None) -> None:
        self.params, self.n, self.on_state = params, n, on_state
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.state: LinkState = "connecting"
        self.readings = self.failures = 0
        self.last_error = ""
        self.chain = None
        self.spi = None

    def start(self, on_reading: Callable[[EncoderReading], None]) -> None:
        from .as5048 import ChainReader

        self.spi = open_spi(self.params)          # fails at start with the fix in the message
        self.chain = ChainReader(self.spi, self.n, diag_every=self.params.diag_every)
        self._thread = threading.Thread(target=self._run, args=(on_reading,), name="spi-readout",
                                        daemon=True)
        self._thread.start()

    def _set(self, state: LinkState, why: str) -> None:
        if state != self.state:
            self.state = state
            if self.on_state is not None:
                self.on_state(state, why)

    def _run(self, on_reading: Callable[[EncoderReading], None]) -> None:
        from .as5048 import ChainReader

        period = 1.0 / self.params.rate_hz
        t_next = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            try:
                s = self.chain.read_angles()
            except OSError as e:              # SpiError is one; the socket's errors too
                self.failures += 1
                self.last_error = str(e)
                self._set("down", str(e))
                if self._stop.wait(0.1):
                    return
                try:
                    self.spi.close()
                    self.spi = open_spi(self.params)
                    self.chain = ChainReader(self.spi, self.n, diag_every=self.params.diag_every)
                except OSError as e2:
                    self.last_error = str(e2)
                t_next = time.monotonic()
                continue
            if self.chain.cycles > 1:         # the first answers are the pipeline's priming
                self._set("up", "transfers answered")
                seq = (seq + 1) & 0xFFFF
                self.readings += 1
                on_reading(EncoderReading(s.raw_counts, s.valid, time.monotonic_ns(), seq))
            t_next += period
            delay = t_next - time.monotonic()
            if delay < -5 * period:           # fell far behind (a stalled machine): resync
                t_next = time.monotonic()
            elif delay > 0 and self._stop.wait(delay):
                return

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self.spi is not None:
            self.spi.close()

    def stats(self) -> ReadoutStats:
        c = self.chain
        errors = self.failures + (c.parity_errors + c.error_flags if c is not None else 0)
        detail = (f"SPI {self.params.device} {self.state}: {self.readings} readings at "
                  f"{self.params.rate_hz:g} Hz, {c.parity_errors if c else 0} parity errors, "
                  f"{c.error_flags if c else 0} error flags, {self.failures} failed transfers")
        if self.last_error:
            detail += f"; last error: {self.last_error}"
        return ReadoutStats(self.state, self.readings, errors, detail)


class HallSource:
    """Joint estimates from a :class:`Readout` and an :class:`EncoderCalibration` (module
    docstring). A :class:`~nodes.estimator.source.JointSource`."""

    name = "hall"

    def __init__(self, arm: ArmDescription, readout: Readout, calibration: EncoderCalibration,
                 velocity: VelocityFilterParams | None = None, *,
                 on_sample: Callable[[SourceSample], None] | None = None,
                 publish_every: int = 1, velocity_window: int = 10) -> None:
        self.arm = arm
        self.publish_every = publish_every
        self.window = velocity_window
        self.readout = readout
        self.direction, self.zero_rad, self.harmonics = calibration.arrays()
        self.velocity = velocity or VelocityFilterParams()
        n = arm.n_joints
        self._q = np.zeros(n)
        self._dq = np.zeros(n)
        self._has = np.zeros(n, dtype=bool)
        self._t_ns = np.zeros(n, dtype=np.int64)
        self._buf_q = np.zeros((velocity_window, n))       # ring of the last readings
        self._buf_t = np.zeros(velocity_window)            # their times [s], since _t0
        self._run = np.zeros(n, dtype=np.int64)            # consecutive valid readings per joint
        self._k_ring = 0
        self._t0_ns: int | None = None
        self._tool_p = np.zeros(3)
        self._tool_q = np.array([1.0, 0.0, 0.0, 0.0])
        self._on_sample = on_sample
        self._cond = threading.Condition()
        self._latest: SourceSample | None = None
        self._fresh = False
        self.samples = 0
        self.invalid_joints = 0
        self.errors = 0               # exceptions in the per-reading code (a bug: counted, logged)

    def start(self) -> None:
        self.readout.start(self._reading)

    def stop(self) -> None:
        self.readout.stop()

    def __enter__(self) -> HallSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def estimate(self, r: EncoderReading, tool: bool = True) -> JointEstimate:
        """One reading -> an estimate (updates the held angles and the velocities). ``tool``:
        compute the tool pose (forward kinematics, ~40 us) -- else the last one is kept."""
        valid = r.valid
        q_new = joint_angles_rad(r.raw_counts * RAD_PER_COUNT, self.direction, self.zero_rad,
                                 self.harmonics)
        if self._t0_ns is None:
            self._t0_ns = r.t_meas_mono_ns
        t_s = (r.t_meas_mono_ns - self._t0_ns) * 1e-9
        gap = (r.t_meas_mono_ns - self._t_ns) * 1e-9 > self.velocity.max_gap_s
        self._run = np.where(valid & ~(gap & self._has) & self._has, self._run + 1, np.where(valid, 1, 0))
        w = self.window
        k = self._k_ring = (self._k_ring + 1) % w
        self._buf_q[k] = np.where(valid, q_new, self._buf_q[k])
        self._buf_t[k] = t_s
        self._dq = self._slopes(np.minimum(self._run, w))
        self._q = np.where(valid, q_new, self._q)
        self._t_ns = np.where(valid, r.t_meas_mono_ns, self._t_ns)
        self._has = valid.copy()
        tool_valid = bool(valid.all())
        if tool_valid and tool:
            t = fk_tool(self.arm, self._q)
            self._tool_p = t[:3, 3].copy()
            x, y, z, w = quat_xyzw_from_matrix_1(t[:3, :3].tolist())
            self._tool_q = np.array([w, x, y, z])
        return JointEstimate(
            frame=r.seq, t_meas_mono_ns=r.t_meas_mono_ns,
            # the offset taken now, not once at start: an NTP step of the wall clock must move
            # the stamps with it, or every reader comparing them to its own wall clock (the
            # controller's staleness check) sees the state 10 s old or 10 s in the future
            t_meas_wall_ns=r.t_meas_mono_ns + time.time_ns() - time.monotonic_ns(),
            q_rad=self._q.copy(), dq_rad_s=self._dq.copy(), valid=valid.copy(),
            tool_p_m=self._tool_p.copy(), tool_quat_wxyz=self._tool_q.copy(), tool_valid=tool_valid)

    def _slopes(self, used: np.ndarray) -> np.ndarray:
        """Per joint: the least-squares slope [rad/s] of its last ``used[j]`` readings (0 below 3)."""
        w = self.window
        order = (self._k_ring - np.arange(w)) % w            # newest first
        t, q = self._buf_t[order], self._buf_q[order]
        out = np.zeros(len(used))
        full = used >= w
        if full.all():                                       # the usual case: one product
            tc = t - t.mean()
            den = float(tc @ tc)
            return (tc / den) @ q if den > 0.0 else out      # sum(tc) = 0: no mean of q needed
        if full.any():
            tc = t - t.mean()
            den = float(tc @ tc)
            if den > 0.0:
                out[full] = (tc / den) @ q[:, full]
        for j in np.flatnonzero((used >= 3) & ~full):         # a window still filling: rare
            u = int(used[j])
            tc = t[:u] - t[:u].mean()
            den = float(tc @ tc)
            if den > 0.0:
                out[j] = float(tc @ (q[:u, j] - q[:u, j].mean())) / den
        return out

    def _reading(self, r: EncoderReading) -> None:
        publish = (self.samples + 1) % self.publish_every == 0
        est = self.estimate(r, tool=publish)
        sample = SourceSample(est, r, time.monotonic_ns())
        with self._cond:
            self._latest = sample
            self._fresh = True
            self.samples += 1
            self.invalid_joints = int((~est.valid).sum())
            self._cond.notify_all()
        if self._on_sample is not None and publish:
            self._on_sample(sample)

    def latest(self, timeout_s: float) -> SourceSample | None:
        with self._cond:
            if not self._fresh:
                self._cond.wait_for(lambda: self._fresh, timeout_s)
            if not self._fresh:
                return None
            self._fresh = False
            return self._latest

    def input_stats(self) -> tuple[int, int]:
        """(readings received, readings or frames rejected) for the node's health."""
        s = self.readout.stats()
        return s.readings + s.errors, s.errors

    def status(self) -> SourceStatus:
        s = self.readout.stats()
        with self._cond:
            samples, invalid = self.samples, self.invalid_joints
        if s.state != "up":
            state = "lost" if samples else "starting"
        elif samples == 0:
            state = "starting"
        else:
            state = "degraded" if invalid else "ok"
        bad = [self.arm.joint_names()[j] for j in np.flatnonzero(~self._has)] if samples else []
        detail = s.detail + (f"; joints invalid: {', '.join(bad)}" if bad else "")
        return SourceStatus(self.name, state, samples, s.errors, detail)
