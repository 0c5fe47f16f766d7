"""Two hosts on one machine: network namespaces joined by a veth pair (the field tests and the
fault bench's link cuts).

``TwoHosts()`` makes namespaces ``<tag>-onboard`` (10.<n>.0.1) and ``<tag>-laptop``
(10.<n>.0.2), each with its own loopback, joined by a veth whose two ends can be cut and
restored (``ip link set ... down``). Processes start inside a namespace with ``ip netns exec``.
Everything it made is removed on exit, also on an error. It needs root (``ip netns add``);
without it :class:`NetnsError` says so.

``Observer`` runs ``python -m nodes.bench.observe`` inside a namespace: a client of that host's router that
writes every decoded message of the keys it is given to a JSON-lines file, read back with
:meth:`Observer.messages`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from .common import wait_for

_COUNTER = [0]
REPO = Path(__file__).resolve().parent.parent.parent     # where `python -m nodes...` imports from


class NetnsError(RuntimeError):
    """Namespaces could not be made (not root, no iproute2)."""


def need_root() -> None:
    if os.geteuid() != 0:
        raise NetnsError("two hosts on one machine need root (network namespaces: `ip netns add`)")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and r.returncode:
        raise NetnsError(f"`ip {' '.join(args)}` failed: {r.stderr.strip()} (network namespaces need root "
                         "and iproute2)")
    return r


class TwoHosts:
    def __init__(self, tag: str | None = None) -> None:
        _COUNTER[0] += 1
        n = 20 + (os.getpid() * 7 + _COUNTER[0]) % 200
        self.tag = tag or f"um{os.getpid() % 10000}x{_COUNTER[0]}"
        self.ns = {"onboard": f"{self.tag}-on", "laptop": f"{self.tag}-lt"}
        self.dev = {"onboard": f"{self.tag}a", "laptop": f"{self.tag}b"}
        self.ip = {"onboard": f"10.{n}.0.1", "laptop": f"10.{n}.0.2"}
        self.procs: list[subprocess.Popen] = []
        self.cuts: list[tuple[float, float | None]] = []

    def __enter__(self) -> TwoHosts:
        need_root()
        try:
            for h in ("onboard", "laptop"):
                _ip("netns", "add", self.ns[h])
            _ip("link", "add", self.dev["onboard"], "type", "veth", "peer", "name", self.dev["laptop"])
            for h in ("onboard", "laptop"):
                _ip("link", "set", self.dev[h], "netns", self.ns[h])
                _ip("-n", self.ns[h], "addr", "add", f"{self.ip[h]}/24", "dev", self.dev[h])
                _ip("-n", self.ns[h], "link", "set", "lo", "up")
                _ip("-n", self.ns[h], "link", "set", self.dev[h], "up")
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        # Every process is told at once, then waited for: one after another, each host's stop
        # sequence and node shutdowns added up to seconds per test.
        live = [p for p in reversed(self.procs) if p.poll() is None]
        for p in live:
            self._signal(p, signal.SIGINT)
        for p in live:
            self.stop(p, signalled=True)
        for h in ("onboard", "laptop"):
            _ip("netns", "del", self.ns[h], check=False)

    # --- processes ---------------------------------------------------------------------------
    def start(self, host: str, argv: list[str], *, log: Path, env: dict | None = None,
              cwd: Path | None = None) -> subprocess.Popen:
        """``argv`` inside ``host``'s namespace, its output to ``log``."""
        fh = log.open("w")
        p = subprocess.Popen(["ip", "netns", "exec", self.ns[host], *argv], stdout=fh,
                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=cwd or REPO,
                             env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                             start_new_session=True)
        fh.close()
        self.procs.append(p)
        return p

    def umarm(self, host: str, *args: str, log: Path, **kw) -> subprocess.Popen:
        return self.start(host, [sys.executable, "-m", "nodes.cli", *args], log=log, **kw)

    def run(self, host: str, argv: list[str], timeout: float = 30.0) -> subprocess.CompletedProcess:
        """``argv`` inside ``host``'s namespace, to completion."""
        return subprocess.run(["ip", "netns", "exec", self.ns[host], *argv], capture_output=True,
                              text=True, timeout=timeout, cwd=REPO)

    def cli(self, host: str, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
        return self.run(host, [sys.executable, "-m", "nodes.cli", *args], timeout=timeout)

    @staticmethod
    def _signal(p: subprocess.Popen, sig: int) -> None:
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            pass

    @staticmethod
    def stop(p: subprocess.Popen, timeout_s: float = 20.0, *, signalled: bool = False) -> None:
        """SIGINT (unless already ``signalled``), then SIGKILL after ``timeout_s``."""
        if p.poll() is not None:
            return
        try:
            if not signalled:
                os.killpg(p.pid, signal.SIGINT)
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)
        except ProcessLookupError:
            pass

    # --- the link ----------------------------------------------------------------------------
    def cut(self) -> float:
        """Take both ends of the link down; returns the wall time it happened."""
        for h in ("onboard", "laptop"):
            _ip("-n", self.ns[h], "link", "set", self.dev[h], "down")
        t = time.time()
        self.cuts.append((t, None))
        return t

    def restore(self) -> float:
        for h in ("onboard", "laptop"):
            _ip("-n", self.ns[h], "link", "set", self.dev[h], "up")
        t = time.time()
        self.cuts[-1] = (self.cuts[-1][0], t)
        return t

    def reachable(self, host: str, ip: str, port: int, timeout_s: float = 1.0) -> bool:
        """Whether a TCP connection from ``host``'s namespace to ``ip:port`` is accepted."""
        code = (f"import socket,sys\ntry:\n socket.create_connection(({ip!r},{port}),timeout={timeout_s})\n"
                " sys.exit(0)\nexcept OSError:\n sys.exit(1)")
        return self.run(host, [sys.executable, "-c", code]).returncode == 0


class Observer:
    """``nodes.bench.observe`` in a namespace, recording decoded messages to a JSON-lines file."""

    def __init__(self, hosts: TwoHosts, host: str, profile: Path, keys: list[str], out: Path,
                 *, extra: list[str] | None = None) -> None:
        self.out = out
        self.proc = hosts.start(host, [sys.executable, "-m", "nodes.bench.observe",
                                       "--profile", str(profile), "--host", host, "--out", str(out),
                                       *(extra or []), *keys],
                                log=out.with_suffix(".log"))

    def messages(self, name: str | None = None, key_part: str | None = None) -> list[dict]:
        out = []
        try:
            lines = self.out.read_text().splitlines()
        except FileNotFoundError:
            return []
        for ln in lines:
            try:
                d = json.loads(ln)
            except ValueError:
                continue          # a line being written
            if (name is None or d["_m"] == name) and (key_part is None or key_part in d["_key"]):
                out.append(d)
        return out


def wait_until(pred, timeout_s: float, what: str, period_s: float = 0.1):
    """:func:`wait_for` at a pace that suits reading files other processes write."""
    return wait_for(pred, timeout_s, what, period_s=period_s)
