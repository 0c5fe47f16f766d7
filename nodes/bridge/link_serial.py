"""``serial://`` and ``pty://``: a serial device through pyserial (USB-RS485 adapters,
classic-Bluetooth SPP as /dev/rfcomm0) and the simulator's bus pty, opened the same way.

URL forms (unknown options are rejected with the expected form)::

    serial:///dev/ttyUSB0?baud=115200&framing=8N1&rs485=0&rts_level_for_tx=1&rts_level_for_rx=0
          &delay_before_tx_s=0&delay_before_rx_s=0&max_pending=4096&reopen_min_s=0.5&reopen_max_s=5
        ``rs485=1`` asks the kernel driver to drive the transceiver's direction with RTS
        (``TIOCSRS485`` via ``serial.rs485.RS485Settings``); adapters with automatic direction
        control (most FTDI/CH340 RS485 dongles) need ``rs485=0``.
    pty:///dev/pts/7?baud=115200&framing=8N1&max_pending=4096
        The simulator's bus emulator. ``baud`` sets only the budget: the emulator enforces the
        wire timing.

The device is locked while open (``flock``, pyserial's ``exclusive``): a second bridge on the
same adapter would interleave its lines with ours on the bus, so its open is refused, naming the
device and the process holding the lock (from ``/proc/locks``). The lock is advisory: it stops
every program that takes it (another bridge, pyserial's tools with ``exclusive``, picocom), not
one that opens the device without asking (``screen``, ``cat``); ``fuser DEVICE`` lists those.
"""

from __future__ import annotations

import errno
import os
import select
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from ..errors import TransportError
from .link import (
    STREAM_OPTIONS,
    Backoff,
    LinkState,
    Option,
    Transport,
    bool01,
    capacity_bytes_per_s,
    import_package,
    nonneg_float,
    parse_options,
    pos_float,
)

SERIAL_OPTIONS = {
    **STREAM_OPTIONS,
    "rs485": Option(bool01, False, "1: kernel RS485 direction control via RTS"),
    "rts_level_for_tx": Option(bool01, True, "RTS level while sending (rs485=1)"),
    "rts_level_for_rx": Option(bool01, False, "RTS level while receiving (rs485=1)"),
    "delay_before_tx_s": Option(nonneg_float, 0.0, "RTS set to first byte [s] (rs485=1)"),
    "delay_before_rx_s": Option(nonneg_float, 0.0, "last byte to RTS release [s] (rs485=1)"),
    "lead_lf": Option(bool01, True, "1: send an LF first on every open, ending a cut-off line"),
    "reopen_min_s": Option(pos_float, 0.5, "first reopen delay after a failure [s]"),
    "reopen_max_s": Option(pos_float, 5.0, "longest reopen delay [s]"),
}
PTY_OPTIONS = {k: SERIAL_OPTIONS[k] for k in ("baud", "framing", "max_pending", "lead_lf",
                                              "reopen_min_s", "reopen_max_s")}


def lock_holder(path: str) -> str | None:
    """Who holds the ``flock`` on ``path``: ``"pid 1234 (python -m nodes.cli run bridge ...)"``,
    or None (not locked, or not Linux). Read from ``/proc/locks`` by the device's inode."""
    try:
        st = os.stat(path)
        with open("/proc/locks") as fh:
            lines = fh.read().splitlines()
    except OSError:
        return None
    want = (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)
    for line in lines:
        # "1: FLOCK  ADVISORY  WRITE 1234 00:1b:3 0 EOF"; a waiter's line has "->" after the id
        parts = [x for x in line.split() if x != "->"]
        if len(parts) < 6 or parts[1] != "FLOCK":
            continue
        try:
            maj, mnr, ino = parts[5].split(":")
            dev = (int(maj, 16), int(mnr, 16), int(ino))
            pid = int(parts[4])
        except ValueError:
            continue
        if dev != want:
            continue
        try:
            cmd = " ".join(Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0"))
            cmd = " ".join(cmd.split())
        except OSError:
            cmd = ""
        return f"pid {pid}" + (f" ({cmd[:120]})" if cmd else "")
    return None


def open_hint(port: str, e: BaseException, scheme: str = "serial", rs485: bool = False) -> str:
    """What went wrong opening a serial device, and the fix, in one line."""
    text = str(e)
    no = getattr(e, "errno", None)
    if no is None:      # pyserial wraps the OSError's text: "[Errno 13] could not open port ..."
        for code in (errno.ENOENT, errno.EACCES, errno.EBUSY, errno.EAGAIN, errno.ENXIO):
            if f"[Errno {code}]" in text:
                no = code
                break
    if scheme == "pty" and no in (errno.ENOENT, errno.ENXIO):
        return (f"the simulator is not running (its bus pty {port} does not exist): start it "
                "with `umarm up sim` (or `umarm run sim`), or point the bridge's port at it")
    if no in (errno.ENOENT, errno.ENXIO):
        return (f"no such device {port}: is the USB-RS485 adapter plugged in? The devices here: "
                f"{', '.join(_serial_devices()) or 'none'}; `umarm doctor` checks the profile")
    if no == errno.EACCES or no == errno.EPERM:
        return (f"permission denied on {port}: add the user to the group that owns it "
                "(`sudo usermod -aG dialout $USER`, then log in again) or run the bridge's systemd "
                "unit, which has it")
    if no in (errno.EBUSY, errno.EAGAIN) or "exclusively lock" in text:
        holder = lock_holder(port)
        who = f"locked by {holder}" if holder else "another bridge or a serial terminal"
        return (f"{port} is in use by another process ({who}; `fuser {port}` lists every process "
                "that has it open): one bridge per bus -- a second would interleave its lines "
                "with the first's")
    if rs485 and "RS485" in text:
        return (f"{text}; the driver refused RS485 mode (TIOCSRS485): adapters that switch "
                "direction in hardware need rs485=0")
    return f"{text}; check the device path, that the adapter is plugged in, and that you may open it"


def _serial_devices() -> list[str]:
    import glob

    return sorted(glob.glob("/dev/ttyUSB*") + glob.glob("/dev/ttyACM*") + glob.glob("/dev/rfcomm*")
                  + glob.glob("/dev/serial/by-id/*"))


class SerialTransport(Transport):
    """A serial device through pyserial, written with non-blocking ``os.write`` on its fd.

    pyserial's own ``write(timeout=0)`` spins forever on a full buffer, so it is not used; its
    port setup (baud, framing, RS485 settings) and ``out_waiting`` are.
    """

    def __init__(self, url: str, port: str, opts: dict[str, Any], *, scheme: str = "serial") -> None:
        super().__init__(max_pending=opts["max_pending"])
        self.url, self.port, self.opts, self.scheme = url, port, opts, scheme
        self.capacity_bytes_per_s = capacity_bytes_per_s(opts["baud"], opts["framing"])
        self._serial_mod = import_package("serial", scheme, "pyserial")
        self._ser: Any = None
        self._fd: int | None = None
        self._poll: Any = None
        self._state: LinkState = "down"
        self._backoff = Backoff(opts["reopen_min_s"], opts["reopen_max_s"])
        self._retry_at = 0.0
        self.reopens = 0
        self._opened_once = False

    def open(self) -> None:
        if self._ser is not None:
            return
        serial = self._serial_mod
        f = self.opts["framing"]
        ser = serial.Serial()
        ser.port = self.port
        ser.baudrate = self.opts["baud"]
        ser.bytesize = int(f[0])
        ser.parity = f[1].upper()
        ser.stopbits = int(f[2])
        ser.timeout = 0
        ser.write_timeout = 0
        # An exclusive lock (flock): a second bridge on the same adapter would interleave its
        # lines with ours on the bus.
        ser.exclusive = True
        try:
            if self.opts.get("rs485"):
                import serial.rs485 as rs485
                ser.rs485_mode = rs485.RS485Settings(
                    rts_level_for_tx=self.opts["rts_level_for_tx"],
                    rts_level_for_rx=self.opts["rts_level_for_rx"],
                    loopback=False,
                    delay_before_tx=self.opts["delay_before_tx_s"] or None,
                    delay_before_rx=self.opts["delay_before_rx_s"] or None)
            ser.open()
        except (serial.SerialException, OSError, ValueError) as e:
            hint = open_hint(self.port, e, self.scheme, bool(self.opts.get("rs485")))
            raise TransportError(f"{self.url}: cannot open {self.port}: {hint}") from e
        self._ser = ser
        self._fd = ser.fileno()
        os.set_blocking(self._fd, False)
        self._poll = select.poll()
        self._poll.register(self._fd, select.POLLIN)
        self._state = "up"
        self._backoff.reset()
        if self.opts["lead_lf"]:
            # A line cut in half (a previous process died mid-write, or the adapter dropped
            # out) would be completed by our next bytes into a wrong but valid line; an LF
            # first terminates it as an empty line, which every node ignores.
            self._pending[:0] = b"\n"
        self._opened_once = True
        Transport.service(self)

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except (OSError, self._serial_mod.SerialException):
                pass  # closing a device that vanished: nothing left to release
        self._ser, self._fd, self._poll = None, None, None
        self._state = "down"

    def link_state(self) -> LinkState:
        return self._state

    def fileno(self) -> int | None:
        return self._fd

    def _fail(self, what: str, e: Exception) -> TransportError:
        self.close()
        self.discard_pending()
        self._retry_at = time.monotonic() + self._backoff.next_delay()
        err = TransportError(f"{self.url}: {what} failed: {e}; the link is down, reopening with "
                             "backoff (is the adapter still plugged in?)")
        self.last_error = err
        return err

    def service(self) -> int:
        if self._state == "down" and self._opened_once and time.monotonic() >= self._retry_at:
            try:
                self.open()
                self.reopens += 1
            except TransportError as e:
                self.last_error = e
                self._retry_at = time.monotonic() + self._backoff.next_delay()
        return super().service()

    def _send_now(self, data: memoryview) -> int:
        try:
            return os.write(self._fd, data)  # type: ignore[arg-type]
        except BlockingIOError:
            return 0

    def _wait_writable(self, timeout_s: float) -> None:
        if self._fd is not None:
            select.select([], [self._fd], [], timeout_s)

    def out_waiting(self) -> int:
        if self._ser is None:
            return 0
        try:
            return int(self._ser.out_waiting)
        except (OSError, self._serial_mod.SerialException):
            return 0  # TIOCOUTQ unsupported by this driver: the scheduler's estimate covers it

    def read(self, max_bytes: int = 4096) -> bytes:
        """Received bytes; a device that hung up (unplugged adapter, closed pty) raises
        TransportError here even when nothing is being written."""
        if self._fd is None:
            return b""
        # One poll() first: nothing to read is the usual answer on the command path, and it
        # costs one system call instead of a read and a poll. With pyserial's VMIN = VTIME = 0
        # an empty read looks the same for "no data" and for "hung up"; only poll() tells them
        # apart (POLLHUP once the other side is gone).
        events = self._poll.poll(0) if self._poll is not None else [(self._fd, select.POLLIN)]
        if not events:
            return b""
        try:
            data = os.read(self._fd, max_bytes)
        except BlockingIOError:
            return b""
        except OSError as e:
            raise self._fail("read", e) from e
        if not data and any(ev & (select.POLLHUP | select.POLLERR) for _, ev in events):
            raise self._fail("read", OSError(errno.EIO, "the device hung up"))
        return data




def serial_transport(url: str) -> Transport:
    u = urlsplit(url)
    port = u.netloc + u.path
    if not port:
        raise TransportError(f"{url!r} names no device; expected serial:///dev/ttyUSB0?baud=115200")
    return SerialTransport(url, port, parse_options(url, u.query, SERIAL_OPTIONS))


def pty_transport(url: str) -> Transport:
    u = urlsplit(url)
    port = u.netloc + u.path
    if not port:
        raise TransportError(f"{url!r} names no pty; expected pty:///dev/pts/N (the emulator's path)")
    return SerialTransport(url, port, parse_options(url, u.query, PTY_OPTIONS), scheme="pty")
