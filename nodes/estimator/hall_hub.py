"""The encoder hub: a microcontroller reads the arm's 12 Hall angle sensors and streams frames
over USB serial; this module is the frame (encoder and decoder) and the host's reader.

Each joint axis carries one AS5048A-class sensor (14-bit magnetic angle, one per axis, two per
U-joint). The hub reads all of them over SPI at a fixed rate and sends one binary frame per
read on a USB CDC-ACM serial port (``/dev/ttyACM0``) -- or a USB-UART bridge (``/dev/ttyUSB0``).
The host opens the device with pyserial (:class:`HubReader`); the simulator's
``nodes/sim/encoders.py:HubEmulator`` serves the same frames on a pty.

Frame (protocol version 1), all multi-byte fields little endian::

    offset    size  field      encoding
    0         2     sync       0xA5 0x5A
    2         1     version    1
    3         1     n          number of sensors that follow: 12 on UMArm (1..32 legal)
    4         2     seq        u16, +1 every frame, 65535 wraps to 0; 0 again after power-up
    6         4     t_hub_us   u32, hub clock [us] when the sensors were read; wraps (71.6 min)
    10 + 3i   2     angle[i]   u16, sensor i's raw 14-bit angle 0..16383, bits 15..14 zero
    12 + 3i   1     status[i]  u8, bit field below; 0 = a good reading
    10 + 3n   2     crc        u16, CRC-16/CCITT-FALSE over bytes 2 .. 9 + 3n (version to the
                               last status byte, the sync excluded)
    total     12 + 3n = 48 bytes for n = 12

    status bit  name              meaning
    0 (0x01)    MAG_WEAK          magnet too weak: the sensor's COMP high flag (AGC at its top)
    1 (0x02)    MAG_STRONG        magnet too strong: the sensor's COMP low flag (AGC at 0)
    2 (0x04)    CORDIC_OVERFLOW   the sensor's COF flag: angle and magnitude invalid
    3 (0x08)    LINK_ERROR        SPI error between hub and sensor: parity error in the answer,
                                  the error flag (EF) set, or a framing error
    4 (0x10)    MISSING           the sensor does not answer (no chip, cable off)
    5..7        reserved          0

CRC-16/CCITT-FALSE: polynomial 0x1021, initial value 0xFFFF, not reflected, no final XOR;
check value ``crc("123456789") = 0x29B1`` (``binascii.crc_hqx(data, 0xFFFF)`` computes it).

Sensor i is the i-th joint axis in arm order (the order of ``state/joints``). Firmware rules:

- Send each frame with one USB write (48 bytes < 64: one short bulk packet, delivered in the
  next 1 ms USB frame with no zero-length packet needed).
- ``angle`` is the raw reading, never filtered, averaged or dead-banded: the host detects a
  stuck sensor by its value not dithering (below). With ``LINK_ERROR`` or ``MISSING`` set the
  angle field is 0 and means nothing; with ``MAG_WEAK`` / ``MAG_STRONG`` / ``CORDIC_OVERFLOW`` it
  is the sensor's reading, which the host does not trust either.
- Read the 12 sensors back to back and stamp ``t_hub_us`` at that read; keep the rate steady
  (500 Hz default, 1 kHz allowed); never repeat a frame (the host drops a repeated ``seq``).

Bandwidth, for 48-byte frames:

- 500 Hz: 24 000 B/s; 1 kHz: 48 000 B/s.
- UART 8N1 (10 bits a byte): 115200 baud carries 11 520 B/s -- 500 Hz would need 208 % of it
  (it fits 240 frames/s), so 115200 is ruled out. 921600 baud carries 92 160 B/s: 500 Hz is
  26 %, 1 kHz is 52 %. A USB-UART bridge (FTDI) must also have ``latency_timer`` at 1 ms, or
  it batches 16 ms (8 frames) of data per USB transfer.
- USB CDC-ACM full speed (12 Mbit/s, 64-byte bulk packets): up to 19 packets per 1 ms frame,
  about 1.2 MB/s in theory and 0.5-1 MB/s with a typical MCU USB stack; 1 kHz uses < 10 % of
  even 0.5 MB/s. CDC-ACM ignores the baud rate; we set 921600 (``HubReaderParams.baud``) so
  that a USB-UART bridge works with the same settings.

Stuck sensors. A sensor that repeats the same raw value for ``frozen_after_s`` = 0.1 s of hub
time and at least ``frozen_min_frames`` = 50 frames is reported invalid (``frozen``) until its
value changes. Why that bound is safe: the AS5048A's output noise is up to 0.06 deg rms =
2.73 LSB (ams AS5048A/B data sheet, electrical system specifications), and it converts at
about 11 kHz, so readings 1-2 ms apart carry independent noise. With noise sigma [LSB], the
chance that a run of N readings of a motionless magnet all give the same code is at most
p^(N-1) with p = erf(1 / (2 sqrt(2) sigma)), the best case of the magnet at a code's centre:
p = 0.145 at the data sheet's 2.73 LSB (49 repeats: 1e-41) and p = 0.68 for a sensor five times
quieter, sigma = 0.5 LSB (7e-9; at 500 readings a second one false alarm per 3 days of a
motionless sensor). A sensor or hub that stops updating is thus caught within 0.1 s (five
periods of a 50 Hz controller) and a healthy one practically never. A hub that
dead-bands its output, or a simulator run with noise 0, looks frozen at rest: do neither.
"""

from __future__ import annotations

import binascii
import errno
import logging
import math
import os
import select
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntFlag
from typing import Any, Literal

import numpy as np

from ..config import positive
from ..errors import TransportError, UmarmError

log = logging.getLogger(__name__)

SYNC = b"\xa5\x5a"
VERSION = 1
N_SENSORS = 12                       # UMArm: 6 U-joints x 2 axes
MAX_SENSORS = 32
HEADER_BYTES = 10                    # sync, version, n, seq, t_hub_us
SENSOR_BYTES = 3                     # angle u16 + status u8
CRC_BYTES = 2
COUNTS_PER_TURN = 1 << 14            # 14-bit sensor
COUNT_MASK = COUNTS_PER_TURN - 1
RAD_PER_COUNT = 2.0 * math.pi / COUNTS_PER_TURN     # 383.5 urad = 0.0220 deg
CRC_INIT = 0xFFFF

LinkState = Literal["up", "down", "connecting"]


class SensorStatus(IntFlag):
    """A sensor's status byte (the table in the module docstring); 0 is a good reading."""

    MAG_WEAK = 0x01           # COMP high: field below range
    MAG_STRONG = 0x02         # COMP low: field above range
    CORDIC_OVERFLOW = 0x04    # COF
    LINK_ERROR = 0x08         # parity / EF / framing between hub and sensor
    MISSING = 0x10            # no answer


WIRE_STATUS_MASK = 0x1F       # bits 5..7 reserved


class HubProtocolError(UmarmError, ValueError):
    """A value cannot be put in a hub frame (out of range, wrong count)."""


class EncoderParamError(UmarmError, ValueError):
    """A parameter of an encoder reader is out of range (the message names it and its range)."""


class HubOpenError(TransportError):
    """The hub's serial device could not be opened; the message says the fix."""


def frame_bytes(n: int = N_SENSORS) -> int:
    """Size [bytes] of a frame carrying ``n`` sensors: 12 + 3 n (48 for 12)."""
    return HEADER_BYTES + SENSOR_BYTES * n + CRC_BYTES


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final XOR)."""
    return binascii.crc_hqx(data, CRC_INIT)


def counts_to_rad(counts: Any) -> np.ndarray:
    """Raw 14-bit counts to the sensor's angle [rad] in [0, 2 pi)."""
    return np.asarray(counts, dtype=float) * RAD_PER_COUNT


# --- frames --------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class HubFrame:
    """One decoded frame: ``seq`` (u16), ``t_hub_us`` (u32, the hub's clock [us]), and per
    sensor its raw angle [counts, 0..16383] and status byte (:class:`SensorStatus` bits)."""

    seq: int
    t_hub_us: int
    raw_counts: tuple[int, ...]
    status: tuple[int, ...]

    @property
    def n(self) -> int:
        return len(self.raw_counts)

    def angles_rad(self) -> np.ndarray:
        """The sensors' raw angles [rad] in [0, 2 pi) (no offset, no direction applied)."""
        return counts_to_rad(self.raw_counts)


def encode_frame(seq: int, t_hub_us: int, raw_counts: Sequence[int],
                 status: Sequence[int] | None = None) -> bytes:
    """The frame's bytes, as the hub sends them. ``raw_counts`` [counts] 0..16383 per sensor,
    ``status`` bytes (default all 0), ``seq`` 0..65535, ``t_hub_us`` 0..2^32-1."""
    n = len(raw_counts)
    if not 1 <= n <= MAX_SENSORS:
        raise HubProtocolError(f"a frame carries 1-{MAX_SENSORS} sensors, got {n}")
    st = [0] * n if status is None else list(status)
    if len(st) != n:
        raise HubProtocolError(f"{n} angles but {len(st)} status bytes")
    if not 0 <= seq <= 0xFFFF:
        raise HubProtocolError(f"seq must be 0-65535 (wrap it with & 0xFFFF), got {seq}")
    if not 0 <= t_hub_us <= 0xFFFFFFFF:
        raise HubProtocolError(f"t_hub_us must be 0-2^32-1 (wrap it with & 0xFFFFFFFF), got {t_hub_us}")
    body = bytearray((VERSION, n))
    body += seq.to_bytes(2, "little") + t_hub_us.to_bytes(4, "little")
    for i, (c, s) in enumerate(zip(raw_counts, st, strict=True)):
        c, s = int(c), int(s)
        if not 0 <= c <= COUNT_MASK:
            raise HubProtocolError(f"sensor {i}: angle must be 0-16383 counts, got {c}")
        if s & ~WIRE_STATUS_MASK or s < 0:
            raise HubProtocolError(f"sensor {i}: status 0x{s:02x} uses reserved bits (0x1F allowed)")
        body += c.to_bytes(2, "little")
        body.append(s)
    return SYNC + bytes(body) + crc16_ccitt_false(body).to_bytes(2, "little")


class HubDecoder:
    """Frames out of a byte stream, fed in pieces of any size.

    ``feed(data)`` returns the complete frames in ``data`` (with what came before). It scans
    for the sync, reads version and n, waits for the whole frame, checks the CRC; anything that
    fails is skipped one byte at a time until the next sync, so a bad frame is never passed on
    and the decoder resynchronises after garbage. Counters:

    - ``frames``: frames passed on; ``crc_errors``: complete candidates whose CRC failed;
    - ``resyncs``: bytes skipped (garbage, and the bytes of bad frames);
    - ``bad_headers``: a sync followed by another version or an n outside 1..32;
    - ``wrong_n``: a sync and version 1 followed by an n other than ``n_sensors``: skipped at
      once, so a corrupted n never holds back the frames behind it (a hub configured for
      another count shows only these). With ``n_sensors=None`` any n is taken, and a corrupted
      n makes the decoder wait for the length it claims (at most 108 bytes) before its CRC
      fails;
    - ``bad_fields``: a frame with a good CRC but an angle above 16383 or reserved status bits
      (a firmware bug, e.g. the raw SPI word sent with its parity and EF bits); dropped;
    - ``gaps``: sequence jumps; ``missing``: frames lost in them (a hub restart counts as one);
    - ``duplicates``: a frame with the previous one's ``seq``; dropped.
    """

    def __init__(self, n_sensors: int | None = N_SENSORS) -> None:
        self.n_sensors = n_sensors
        self._buf = bytearray()
        self.last_seq: int | None = None
        self.frames = self.crc_errors = self.resyncs = self.bad_headers = 0
        self.bad_fields = self.wrong_n = self.gaps = self.missing = self.duplicates = 0

    @property
    def partial_bytes(self) -> int:
        return len(self._buf)

    def reset(self) -> None:
        """Forget the partial frame and the sequence (after a reopen: a new stream)."""
        self._buf.clear()
        self.last_seq = None

    def feed(self, data: bytes) -> list[HubFrame]:
        buf = self._buf
        buf += data
        out: list[HubFrame] = []
        pos = 0
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                # keep a trailing first sync byte: the sync may straddle two reads
                keep = 1 if buf[-1:] == SYNC[:1] and len(buf) > pos else 0
                self.resyncs += len(buf) - pos - keep
                pos = len(buf) - keep
                break
            self.resyncs += i - pos
            pos = i
            if len(buf) - pos < 4:
                break
            version, n = buf[pos + 2], buf[pos + 3]
            if version != VERSION or not 1 <= n <= MAX_SENSORS or (
                    self.n_sensors is not None and n != self.n_sensors):
                if version == VERSION and 1 <= n <= MAX_SENSORS:
                    self.wrong_n += 1
                else:
                    self.bad_headers += 1
                self.resyncs += 1
                pos += 1
                continue
            size = frame_bytes(n)
            if len(buf) - pos < size:
                break
            end = pos + size
            crc = buf[end - 2] | buf[end - 1] << 8
            if crc16_ccitt_false(bytes(buf[pos + 2:end - 2])) != crc:
                self.crc_errors += 1
                self.resyncs += 1
                pos += 1
                continue
            frame = self._parse(buf, pos, n)
            pos = end
            if frame is not None:
                out.append(frame)
        del buf[:pos]
        return out

    def _parse(self, buf: bytearray, pos: int, n: int) -> HubFrame | None:
        seq = buf[pos + 4] | buf[pos + 5] << 8
        t_us = int.from_bytes(buf[pos + 6:pos + 10], "little")
        raw = buf[pos + HEADER_BYTES:pos + HEADER_BYTES + SENSOR_BYTES * n]
        counts = tuple(raw[k] | raw[k + 1] << 8 for k in range(0, len(raw), 3))
        status = tuple(raw[2::3])
        if any(c > COUNT_MASK for c in counts) or any(s & ~WIRE_STATUS_MASK for s in status):
            self.bad_fields += 1
            return None
        if self.last_seq is not None:
            d = (seq - self.last_seq) & 0xFFFF
            if d == 0:
                self.duplicates += 1
                return None
            if d > 1:
                self.gaps += 1
                self.missing += d - 1
        self.last_seq = seq
        self.frames += 1
        return HubFrame(seq, t_us, counts, status)


# --- stuck sensors -------------------------------------------------------------------------------

class FrozenDetector:
    """Per sensor: the same raw value for at least ``frozen_after_s`` [s] and ``min_frames``
    readings means a stuck sensor or reader (the module docstring says why these bounds).

    ``update(raw_counts, t_s)`` takes one reading of every sensor at time ``t_s`` [s, any
    monotonic clock: the hub's, unwrapped, or the host's] and returns the frozen mask. A
    reading marked not ``valid`` (a status error) neither extends nor starts a run; the
    sensor is not reported frozen then (it is invalid for its own reason).
    """

    def __init__(self, n: int, frozen_after_s: float = 0.1, min_frames: int = 50) -> None:
        if frozen_after_s <= 0 or min_frames < 2:
            raise EncoderParamError(f"need frozen_after_s > 0 and min_frames >= 2, got "
                                    f"{frozen_after_s}, {min_frames}")
        self.n, self.frozen_after_s, self.min_frames = n, frozen_after_s, min_frames
        self.events = 0                      # transitions into frozen, all sensors
        self.reset()

    def reset(self) -> None:
        self._value = np.full(self.n, -1, dtype=np.int64)
        self._since = np.zeros(self.n)
        self._count = np.zeros(self.n, dtype=np.int64)
        self.frozen = np.zeros(self.n, dtype=bool)

    def update(self, raw_counts: Sequence[int] | np.ndarray, t_s: float,
               valid: Sequence[bool] | np.ndarray | None = None) -> np.ndarray:
        v = np.asarray(raw_counts, dtype=np.int64)
        ok = np.ones(self.n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        same = ok & (v == self._value)
        new = ok & ~same
        self._count[same] += 1
        self._count[new] = 1
        self._since[new] = t_s
        self._value[new] = v[new]
        self._value[~ok] = -1
        self._count[~ok] = 0
        frozen = same & (self._count >= self.min_frames) & (t_s - self._since >= self.frozen_after_s)
        self.events += int(np.count_nonzero(frozen & ~self.frozen))
        self.frozen = frozen
        return frozen.copy()


# --- the reader ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class HubReaderParams:
    """The encoder hub's serial link, as it will live in ``[nodes.estimator.params.hall_hub]``.

    ``port``: a device path (``/dev/ttyACM0``, ``/dev/serial/by-id/...``, the simulator's pty
    link), optionally written ``serial://<path>`` or ``pty://<path>``; required: the profile
    names it (``hall.hub.port``), never a default in code. Times [s].
    """

    port: str = field(metadata={"check": lambda v: None if v else "name the hub's serial device"})
    # Ignored by USB CDC-ACM; a USB-UART bridge needs >= 921600 for 1 kHz (module docstring).
    baud: int = field(default=921600, metadata={"check": positive})
    n_sensors: int = field(default=N_SENSORS, metadata={"check": positive})
    # A stuck sensor: an unchanged raw value for this long and this many frames (docstring).
    frozen_after_s: float = field(default=0.1, metadata={"check": positive})
    frozen_min_frames: int = field(default=50, metadata={"check": positive})
    # No valid frame for this long with the port open: state "connecting" (25 frames at 500 Hz).
    silence_timeout_s: float = field(default=0.05, metadata={"check": positive})
    # Reopen delays after an unplug or a failed open: doubling from min to max.
    reopen_min_s: float = field(default=0.05, metadata={"check": positive})
    reopen_max_s: float = field(default=2.0, metadata={"check": positive})
    # The reader thread's longest sleep: bounds the silence check and stop() (a hangup or
    # data wakes it at once).
    poll_period_s: float = field(default=0.02, metadata={"check": positive})
    # False: start() raises HubOpenError if the first open fails. True: keep retrying.
    wait_for_device: bool = False
    # Hand on only the newest frame of each read (the others checked and counted in dropped):
    # what a control loop wants when its thread fell behind. False: every frame.
    newest_only: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.n_sensors <= MAX_SENSORS:
            raise EncoderParamError(f"n_sensors must be 1-{MAX_SENSORS}, got {self.n_sensors}")
        if self.frozen_min_frames < 2:
            raise EncoderParamError(f"frozen_min_frames must be >= 2, got {self.frozen_min_frames}")
        if self.reopen_max_s < self.reopen_min_s:
            raise EncoderParamError(f"reopen_max_s ({self.reopen_max_s}) must be >= reopen_min_s "
                                    f"({self.reopen_min_s})")

    @property
    def device(self) -> str:
        """The device path, without a ``serial://`` or ``pty://`` prefix."""
        for scheme in ("serial://", "pty://"):
            if self.port.startswith(scheme):
                return self.port[len(scheme):]
        return self.port


@dataclass(frozen=True, slots=True)
class HubReading:
    """A frame as the host received it: ``t_rx_mono_ns`` (host monotonic clock when read off
    the port), per sensor ``frozen`` (stuck value, see :class:`FrozenDetector`) and ``valid``
    (status 0 and not frozen)."""

    frame: HubFrame
    t_rx_mono_ns: int
    valid: tuple[bool, ...]
    frozen: tuple[bool, ...]

    def angles_rad(self) -> np.ndarray:
        """Raw sensor angles [rad] in [0, 2 pi); NaN where not valid."""
        a = self.frame.angles_rad()
        a[~np.asarray(self.valid)] = np.nan
        return a


@dataclass(frozen=True)
class HubReaderStats:
    state: LinkState
    frames: int              # frames decoded and handed on
    crc_errors: int
    resyncs: int             # bytes skipped
    bad_headers: int
    bad_fields: int
    wrong_n: int
    gaps: int                # sequence jumps
    missing: int             # frames lost in them
    duplicates: int
    opens: int               # successful opens, the first included
    open_failures: int       # opens that failed (device missing, busy, ...), retried with backoff
    frozen_events: int       # sensors that went frozen
    dropped: int             # readings a newer one replaced before they were handed on: in the
    #                          latest-only slot before take(), or behind it in the same read
    callback_errors: int     # exceptions raised by on_reading
    last_error: str


def open_hint(port: str, e: BaseException) -> str:
    """What went wrong opening the hub's serial device, and the fix, in one line."""
    text = str(e)
    no = getattr(e, "errno", None)
    if no is None:       # pyserial wraps the OSError's text: "[Errno 2] could not open port ..."
        for code in (errno.ENOENT, errno.ENXIO, errno.EACCES, errno.EPERM, errno.EBUSY, errno.EAGAIN):
            if f"[Errno {code}]" in text:
                no = code
                break
    if no in (errno.ENOENT, errno.ENXIO):
        devices = sorted(_glob("/dev/ttyACM*") + _glob("/dev/ttyUSB*") + _glob("/dev/serial/by-id/*"))
        return (f"no such device {port}: is the encoder hub plugged in (USB)? Serial devices here: "
                f"{', '.join(devices) or 'none'}. With the simulator, start it first (`umarm up sim`) "
                "and use the hub pty it makes")
    if no in (errno.EACCES, errno.EPERM):
        return (f"permission denied on {port}: add the user to the group that owns it "
                "(`sudo usermod -aG dialout $USER`, then log in again)")
    if no in (errno.EBUSY, errno.EAGAIN) or "exclusively lock" in text:
        return (f"{port} is in use by another process (another estimator or a serial terminal; "
                f"find it with `fuser {port}`): one reader per hub")
    return f"{text}; check the device path, that the hub is plugged in, and that you may open it"


def _glob(pattern: str) -> list[str]:
    import glob

    return glob.glob(pattern)


class _Backoff:
    """Delays [s] doubling from ``min_s`` to ``max_s``; ``reset`` after a good link."""

    def __init__(self, min_s: float, max_s: float) -> None:
        self.min_s, self.max_s, self._next = min_s, max_s, min_s

    def next_delay(self) -> float:
        d, self._next = self._next, min(self._next * 2.0, self.max_s)
        return d

    def reset(self) -> None:
        self._next = self.min_s


class HubReader:
    """The hub's serial port and one reader thread: frames decoded, checked and handed on.

    Each :class:`HubReading` goes to ``on_reading`` (called on the reader thread: keep it short
    and hand the work to your own loop), or, without a callback, to a latest-only slot that
    :meth:`take` empties (a reading replaced before it was taken counts as ``dropped``).

    Link state (:attr:`state`): ``down`` -- no port open (unplugged, or it cannot be opened;
    reopened with backoff ``reopen_min_s`` doubling to ``reopen_max_s``); ``connecting`` -- the
    port is open but no valid frame came for ``silence_timeout_s`` (just opened, or the hub went
    quiet); ``up`` -- frames arrive. ``on_state(state, reason)`` hears every change.

    Unplugging is seen as a hangup (POLLHUP, or a read error) on the port, which wakes the
    thread's poll() at once: ``down`` is reported within a scheduling delay of the kernel's
    hangup (about a millisecond on an idle machine; the tests bound it at 0.25 s on a loaded
    one). A hub that stays enumerated but stops sending is ``connecting`` after
    ``silence_timeout_s`` (checked at least every ``poll_period_s``). On every open the decoder,
    the sequence and the frozen detector start afresh and input the kernel buffered while
    nobody read is flushed (those frames are stale). An exception from ``on_reading`` is
    counted (``callback_errors``) and logged once a second; the reader goes on.
    """

    def __init__(self, params: HubReaderParams | str, *,
                 on_reading: Callable[[HubReading], None] | None = None,
                 on_state: Callable[[LinkState, str], None] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.params = HubReaderParams(port=params) if isinstance(params, str) else params
        p = self.params
        self.on_reading = on_reading
        self.on_state = on_state
        self.clock_ns = clock_ns
        self.decoder = HubDecoder(p.n_sensors)
        self.frozen = FrozenDetector(p.n_sensors, p.frozen_after_s, p.frozen_min_frames)
        self._backoff = _Backoff(p.reopen_min_s, p.reopen_max_s)
        self._ser: Any = None
        self._fd: int | None = None
        self._poller: Any = None
        self._state: LinkState = "down"
        self._lock = threading.Lock()
        self._latest: HubReading | None = None
        self._dropped = 0
        self.callback_errors = 0
        self._t_callback_logged = -math.inf
        self._opens = 0
        self._open_failures = 0
        self.last_error = ""
        self._retry_at = 0.0
        self._last_frame_s = 0.0
        self._t_prev_us: int | None = None
        self._t_hub_s = 0.0
        self._thread: threading.Thread | None = None
        self._running = False
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self.error: BaseException | None = None      # a bug that stopped the thread

    # --- life cycle ---------------------------------------------------------------------------
    def start(self) -> HubReader:
        """Open the port and start the reader thread. If the first open fails this raises
        :class:`HubOpenError` with the fix (and the reader is closed), unless
        ``wait_for_device``: then it keeps retrying, state ``down``, the reason in
        :attr:`last_error`."""
        if self._thread is not None:
            return self
        try:
            self._open()
        except HubOpenError as e:
            if not self.params.wait_for_device:
                self.close()
                raise
            self._fail_open(e)
        self._running = True
        self._thread = threading.Thread(target=self._run, name="hall-hub-reader", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._running = False
        if self._thread is not None:
            try:
                os.write(self._wake_w, b"x")
            except BlockingIOError:
                pass   # a wake-up is already pending
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close_port()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass   # closed by an earlier close()
        self._wake_r = self._wake_w = -1

    def __enter__(self) -> HubReader:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- results ------------------------------------------------------------------------------
    @property
    def state(self) -> LinkState:
        return self._state

    def take(self) -> HubReading | None:
        """The newest reading not yet taken (latest-only), or None."""
        with self._lock:
            r, self._latest = self._latest, None
        return r

    def stats(self) -> HubReaderStats:
        d = self.decoder
        return HubReaderStats(self._state, d.frames, d.crc_errors, d.resyncs, d.bad_headers,
                              d.bad_fields, d.wrong_n, d.gaps, d.missing, d.duplicates, self._opens,
                              self._open_failures, self.frozen.events, self._dropped,
                              self.callback_errors, self.last_error)

    # --- the port -----------------------------------------------------------------------------
    def _open(self) -> None:
        try:
            import serial
        except ImportError as e:
            raise HubOpenError(f"the encoder hub needs the 'pyserial' package ({e}); install it "
                               "with: pip install pyserial") from e
        p = self.params
        ser = serial.Serial()
        ser.port = p.device
        ser.baudrate = p.baud
        ser.timeout = 0
        ser.write_timeout = 0
        ser.exclusive = True           # flock: a second reader would steal half the bytes
        try:
            ser.open()
            ser.reset_input_buffer()   # frames the kernel kept while nobody read: stale
        except (serial.SerialException, OSError, ValueError) as e:
            raise HubOpenError(f"encoder hub: cannot open {p.device}: {open_hint(p.device, e)}") from e
        self._ser = ser
        self._fd = ser.fileno()
        os.set_blocking(self._fd, False)
        self._poller = select.poll()
        self._poller.register(self._fd, select.POLLIN)
        self._poller.register(self._wake_r, select.POLLIN)
        self._opens += 1
        self.decoder.reset()
        self.frozen.reset()
        self._t_prev_us = None
        self._last_frame_s = time.monotonic()
        self._set_state("connecting", f"opened {p.device}")

    def _close_port(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except (OSError, ValueError) as e:   # SerialException is an OSError; a device that
                log.debug("encoder hub: closing %s: %s", self.params.device, e)   # vanished
        self._ser, self._fd, self._poller = None, None, None

    def _fail_open(self, e: HubOpenError) -> None:
        self._open_failures += 1
        self.last_error = str(e)
        self._retry_at = time.monotonic() + self._backoff.next_delay()
        self._set_state("down", str(e))

    def _hang_up(self, why: str) -> None:
        self._close_port()
        self.last_error = (f"encoder hub: {self.params.device}: {why}; the link is down, reopening "
                           "with backoff (is the hub still plugged in?)")
        self._retry_at = time.monotonic() + self._backoff.next_delay()
        self._set_state("down", self.last_error)

    def _set_state(self, state: LinkState, reason: str) -> None:
        if state == self._state:
            return
        worse = state == "down" or self._state == "up"
        self._state = state
        (log.warning if worse else log.info)("encoder hub: link %s (%s)", state, reason)
        if self.on_state is not None:
            self.on_state(state, reason)

    # --- the reader thread --------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while self._running:
                if self._fd is None:
                    self._wait_closed()
                else:
                    self._read_once(self._fd, self._poller)
        except Exception as e:    # a bug (ours or a callback's): keep it for the owner, say it once
            self.error = e
            log.exception("encoder hub: reader thread stopped")
            self._close_port()
            self._set_state("down", f"reader thread stopped: {e}")

    def _wait_closed(self) -> None:
        now = time.monotonic()
        if now < self._retry_at:
            select.select([self._wake_r], [], [], min(self._retry_at - now, self.params.poll_period_s))
            self._drain_wake()
            return
        try:
            self._open()
        except HubOpenError as e:
            self._fail_open(e)

    def _drain_wake(self) -> None:
        try:
            os.read(self._wake_r, 64)
        except BlockingIOError:
            pass   # nothing to drain

    def _read_once(self, fd: int, poller: Any) -> None:
        events = dict(poller.poll(self.params.poll_period_s * 1000.0))
        if self._wake_r in events:
            self._drain_wake()
        ev = events.get(fd, 0)
        if ev & select.POLLNVAL:
            self._hang_up("the device's file descriptor became invalid")
            return
        if ev & (select.POLLIN | select.POLLHUP | select.POLLERR):
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                data = None
            except OSError as e:
                self._hang_up(f"read failed: {e}")
                return
            if data == b"" or (not data and ev & (select.POLLHUP | select.POLLERR)):
                self._hang_up("the device hung up")
                return
            if data:
                self._handle(data, self.clock_ns())
        if self._state == "up" and time.monotonic() - self._last_frame_s > self.params.silence_timeout_s:
            self._set_state("connecting", f"no valid frame for {self.params.silence_timeout_s} s")

    def _handle(self, data: bytes, t_rx_ns: int) -> None:
        newest: HubReading | None = None
        for fr in self.decoder.feed(data):
            if self._t_prev_us is not None:
                dt_us = (fr.t_hub_us - self._t_prev_us) & 0xFFFFFFFF
                if dt_us >= 1 << 31:           # the hub's clock went back: it restarted
                    self.frozen.reset()
                    dt_us = 0
                self._t_hub_s += dt_us * 1e-6
            self._t_prev_us = fr.t_hub_us
            ok = np.array(fr.status) == 0
            frozen = self.frozen.update(fr.raw_counts, self._t_hub_s, ok)
            reading = HubReading(fr, t_rx_ns, tuple(bool(x) for x in ok & ~frozen),
                                 tuple(bool(x) for x in frozen))
            self._last_frame_s = time.monotonic()
            if self._state != "up":
                self._backoff.reset()
                self._set_state("up", "frames arriving")
            if self.on_reading is None:
                with self._lock:
                    if self._latest is not None:
                        self._dropped += 1
                    self._latest = reading
            elif not self.params.newest_only:
                self._hand_on(reading)
            else:
                if newest is not None:
                    self._dropped += 1
                newest = reading
        # Only the newest frame of a read goes on. A read brings several only when this thread
        # fell behind (one frame every 2 ms, and the estimate, the controller and the bridge
        # run on this thread in a composed loop): each older one, handed on, costs the same
        # work, the controller refuses it as measured too long ago, and a thread behind stays
        # behind -- on a loaded 2-core machine that silenced the commands for over a second
        # (the bridge vented). Each dropped frame still went through the checks above.
        if newest is not None:
            self._hand_on(newest)

    def _hand_on(self, reading: HubReading) -> None:
        assert self.on_reading is not None
        try:
            self.on_reading(reading)
        except Exception as e:   # the owner's bug: count it, say it once a second, go on
            self.callback_errors += 1
            now = time.monotonic()
            if now - self._t_callback_logged >= 1.0:
                self._t_callback_logged = now
                log.exception("encoder hub: on_reading raised (%d so far): %s",
                              self.callback_errors, e)
