"""``umarm up``: a host's router, then each of its nodes as its own OS process.

Logs of every child are prefixed with its name; the last ``tail_lines`` of each are kept for
error reports. A node that exits while the launcher is up is restarted with exponential
backoff (``restart_min_s`` doubling to ``restart_max_s``, reset after ``healthy_s`` of uptime).
A node that fails fast repeatedly -- ``fatal_after`` (5) exits in a row, each within
``fast_fail_s`` (5 s; a node's imports alone take 1-3 s on a loaded 2-core machine) of its
start: a configuration or import error, not a crash a restart cures --
is given up on (FATAL, as supervisord says), reported once with its last lines and not
restarted. ``umarm up`` then exits non-zero if another node of the host needs it (it consumes
a message the FATAL node's kind produces, :func:`nodes.profile.dependents`); a FATAL viewer
leaves the arm running.

The router is checked to be ours before any node starts: its port must be free, and the
router that then answers must reply with the nonce this launcher gave it (a node started
against someone else's router would command someone else's arm, or none).

Ctrl-C / SIGTERM stops the nodes first (SIGTERM, then SIGKILL after ``stop_timeout_s``), so
the bridge can send its stop sequence while the router still carries traffic, and the router
last. Children die with the launcher: each sets PR_SET_PDEATHSIG on itself at start
(``UMARM_PARENT_PID``, :func:`die_with_parent`) -- not in a ``preexec_fn``, which can deadlock
in a threaded parent.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from .errors import UmarmError
from .profile import Profile, dependents, load_profile
from .signals import on_stop_signals

_PR_SET_PDEATHSIG = 1
PARENT_ENV = "UMARM_PARENT_PID"
NONCE_ENV = "UMARM_ROUTER_NONCE"


def die_with_parent() -> None:
    """In a child of the launcher: get SIGTERM when the launcher dies; exit if it already has."""
    parent = os.environ.pop(PARENT_ENV, "")
    if not parent:
        return
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        return  # not Linux: children outlive a killed launcher, as with any process manager
    if os.getppid() != int(parent):     # the launcher died before prctl took effect
        raise SystemExit(1)


class RouterError(UmarmError):
    """This host's router could not be started, or the one that answers is not ours."""


@dataclass
class Child:
    name: str
    argv: list[str]
    restart: bool = True
    kind: str = ""
    members: tuple[str, ...] = ()      # the nodes it runs (several: a composed process)
    kinds: tuple[str, ...] = ()
    proc: subprocess.Popen | None = None
    starts: int = 0
    started_mono: float = 0.0
    backoff_s: float = 0.0
    next_start: float = 0.0
    exits: int = 0                     # how many times it exited while the launcher ran
    last_code: int | None = None
    fast_failures: int = 0             # consecutive exits within fast_fail_s of their start
    fatal: bool = False
    tail: deque = field(default_factory=lambda: deque(maxlen=40))

    def last_lines(self, n: int = 12) -> list[str]:
        return list(self.tail)[-n:]

    def error_lines(self, n: int = 8) -> list[str]:
        """The last lines that look like an error (a traceback's end, an ERROR log line)."""
        lines = list(self.tail)
        for i in range(len(lines) - 1, -1, -1):
            if lines[i].startswith("Traceback") or " ERROR " in lines[i] or " CRITICAL " in lines[i]:
                return lines[i:][-n:] if lines[i].startswith("Traceback") else lines[i:i + n]
        return lines[-n:]


def _router_port(endpoint: str) -> tuple[str, str, int] | None:
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return None
    return proto, host.strip("[]"), int(port)


def port_in_use(host: str, port: int) -> bool:
    """Whether a TCP listener already holds ``host:port`` (we try to bind it, then let go)."""
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as e:
            return e.errno == errno.EADDRINUSE
    return False


class Launcher:
    def __init__(self, profile: Profile, host: str | None = None, *, router_endpoint: str | None = None,
                 only: list[str] | None = None, out: IO[str] | None = None,
                 restart_min_s: float = 0.05, restart_max_s: float = 5.0, healthy_s: float = 10.0,
                 fatal_after: int = 5, fast_fail_s: float = 5.0,
                 stop_timeout_s: float = 5.0, with_router: bool = True,
                 extra_env: dict[str, str] | None = None) -> None:
        self.profile = profile
        self.host, self.host_spec = profile.host(host or None)
        self.router = router_endpoint or self.host_spec.router
        self.out = out or sys.stdout
        self.restart_min_s = restart_min_s
        self.restart_max_s = restart_max_s
        self.healthy_s = healthy_s
        self.fatal_after = fatal_after
        self.fast_fail_s = fast_fail_s
        self.stop_timeout_s = stop_timeout_s
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.nonce = secrets.token_hex(8)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid()),
                    **(extra_env or {})}
        base = [sys.executable, "-m", "nodes.cli"]
        common = ["--profile", str(profile.file), "--host", self.host, "--router", self.router]
        self.router_child = (Child("router", [*base, "router", *common], kind="router")
                             if with_router else None)
        names = list(profile.nodes_on(self.host))
        if only:
            unknown = sorted(set(only) - set(names))
            if unknown:
                raise ValueError(f"not nodes of host {self.host!r}: {unknown}; it has {names}")
            names = [n for n in names if n in only]
        self.children = []
        for proc, members in profile.processes_on(self.host).items():
            members = [n for n in members if n in names]
            if not members:
                continue
            specs = [profile.node(n) for n in members]
            kinds = tuple(s.kind for s in specs)
            if specs[0].process:          # a composed process (nodes/compose.py)
                argv = [*base, "compose", proc, *common,
                        *(["--only", *members] if only else [])]
            else:
                argv = [*base, "run", members[0], *common]
            self.children.append(Child(proc, argv, restart=specs[0].restart,
                                       kind="bridge" if "bridge" in kinds else kinds[0],
                                       members=tuple(members), kinds=kinds))
        self.fatal_reported: set[str] = set()

    # --- processes -------------------------------------------------------------------------
    def _spawn(self, c: Child) -> None:
        env = {**self.env, NONCE_ENV: self.nonce} if c is self.router_child else self.env
        c.proc = subprocess.Popen(
            c.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=env, start_new_session=True, text=True, bufsize=1)
        c.starts += 1
        c.started_mono = time.monotonic()
        threading.Thread(target=self._pump, args=(c, c.proc), daemon=True,
                         name=f"log-{c.name}").start()

    def _pump(self, c: Child, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        width = max([len(ch.name) for ch in self.children] + [6])
        for line in proc.stdout:
            line = line.rstrip()
            c.tail.append(line)
            self._print(f"[{c.name:<{width}}] {line}")

    def _print(self, line: str) -> None:
        with self._lock:
            print(line, file=self.out, flush=True)

    def say(self, msg: str) -> None:
        self._print(f"[launch] {msg}")

    # --- the router --------------------------------------------------------------------------
    def check_router_port(self) -> None:
        """Refuse to start when this host's router port is taken; say by whom if we can tell."""
        hp = _router_port(self.router)
        if hp is None or not port_in_use(hp[1], hp[2]):
            return
        owner = self.query_router(any_nonce=True)
        who = (f"an umarm router of robot {self.profile.robot!r} (pid {owner.get('pid')}) already "
               f"runs there: is another `umarm up {self.profile.name}` running?" if owner else
               f"another program listens there (find it with: ss -ltnp 'sport = :{hp[2]}')")
        raise RouterError(f"router port {hp[1]}:{hp[2]} of host {self.host} is taken: {who}. "
                          f"Stop it, or start on another port with --router {hp[0]}/{hp[1]}:PORT")

    def query_router(self, any_nonce: bool = False, timeout_s: float = 1.0) -> dict | None:
        """The reply of the router that answers on our endpoint to ``umarm/<robot>/router/<host>``:
        ``{"pid", "nonce", "host"}``; None if nothing (or nothing of ours) answers."""
        import zenoh

        from schemas.keys import router_key

        try:
            conf = self.profile.zenoh_config(self.host, role="client", router_override=self.router)
            with zenoh.open(conf) as s:
                for r in s.get(router_key(self.profile.robot, self.host), timeout=timeout_s):
                    if r.ok is None:
                        continue
                    try:
                        info = json.loads(r.ok.payload.to_bytes())
                    except ValueError:
                        continue
                    if any_nonce or info.get("nonce") == self.nonce:
                        return info
        except Exception:  # zenoh.ZError: nothing Zenoh listens there (or a foreign protocol)
            return None
        return None

    def _wait_router(self, timeout_s: float = 15.0) -> None:
        """Until the router we started answers with our nonce (it is ours, and it routes)."""
        deadline = time.monotonic() + timeout_s
        rc = self.router_child
        while time.monotonic() < deadline:
            if rc and rc.proc and rc.proc.poll() is not None:
                lines = "\n    ".join(rc.error_lines())
                raise RouterError(f"the router of host {self.host} exited with code "
                                  f"{rc.proc.returncode} at start:\n    {lines}")
            if self.query_router(timeout_s=0.5) is not None:
                return
            time.sleep(0.05)
        raise RouterError(f"the router of host {self.host} did not answer on {self.router} within "
                          f"{timeout_s:.0f} s (or something else answers there)")

    # --- main loop -------------------------------------------------------------------------
    def start(self) -> None:
        """The router (checked to be ours), then the nodes. Raises RouterError."""
        if self.router_child:
            self.check_router_port()
            self.say(f"host {self.host}: router on {self.router}")
            self._spawn(self.router_child)
            try:
                self._wait_router()
            except RouterError:
                self._terminate([self.router_child])
                raise
        for c in self.children:
            self.say(f"starting {c.name}")
            self._spawn(c)

    def supervise_once(self) -> None:
        now = time.monotonic()
        for c in ([self.router_child] if self.router_child else []) + self.children:
            if c.proc is None:
                if now >= c.next_start and not self._stop.is_set() and not c.fatal:
                    self.say(f"restarting {c.name} (start {c.starts + 1})")
                    self._spawn(c)
                continue
            code = c.proc.poll()
            if code is None:
                continue
            c.exits += 1
            c.last_code = code
            c.proc = None
            if self._stop.is_set():
                continue
            ran = now - c.started_mono
            c.fast_failures = c.fast_failures + 1 if ran < self.fast_fail_s else 0
            if not c.restart and c is not self.router_child:
                self.say(f"{c.name} exited with code {code}; not restarted (restart = false)")
                c.next_start = float("inf")
                continue
            if c.fast_failures >= self.fatal_after:
                c.fatal = True
                c.next_start = float("inf")
                self._report_fatal(c)
                continue
            c.backoff_s = (self.restart_min_s if ran >= self.healthy_s or not c.backoff_s
                           else min(self.restart_max_s, c.backoff_s * 2))
            c.next_start = now + c.backoff_s
            self.say(f"{c.name} exited with code {code} after {ran:.1f} s; "
                     f"restarting in {c.backoff_s:.2f} s")

    def _report_fatal(self, c: Child) -> None:
        if c.name in self.fatal_reported:
            return
        self.fatal_reported.add(c.name)
        lines = "\n".join(f"    | {ln}" for ln in c.error_lines(12))
        self.say(f"{c.name} is FATAL: it exited {c.fast_failures} times in a row within "
                 f"{self.fast_fail_s:.0f} s of starting (last exit code {c.last_code}); not "
                 f"restarting it. Its last lines:\n{lines}")

    def fatal(self) -> list[Child]:
        return [c for c in ([self.router_child] if self.router_child else []) + self.children if c.fatal]

    def blocking_fatal(self) -> list[tuple[Child, list[str]]]:
        """FATAL children that others of this host need: (child, names of the nodes needing it)."""
        out = []
        for c in self.fatal():
            if c is self.router_child:
                out.append((c, [ch.name for ch in self.children]))
                continue
            others = {n: k for ch in self.children if ch is not c
                      for n, k in zip(ch.members or (ch.name,), ch.kinds or (ch.kind,), strict=True)}
            need = sorted({n for k in (c.kinds or (c.kind,)) for n in dependents(k, others)})
            if need:
                out.append((c, need))
        return out

    def crash_looped(self) -> list[Child]:
        """Children that exited (and were restarted) at least once while the launcher ran."""
        return [c for c in ([self.router_child] if self.router_child else []) + self.children
                if c.exits and c.restart]

    def run(self) -> int:
        """Start, supervise until SIGINT/SIGTERM, stop. Returns the exit code: 0, or 1 when a
        node others need is FATAL, or 2 when the router cannot start."""
        on_stop_signals(lambda _sig: self._stop.set())   # not in the handler: nodes/signals.py
        code = 0
        try:
            try:
                self.start()
            except RouterError as e:
                self.say(f"cannot start: {e}")
                return 2
            while not self._stop.is_set():
                self.supervise_once()
                blocking = self.blocking_fatal()
                if blocking:
                    for c, need in blocking:
                        self.say(f"stopping: {c.name} is FATAL and {', '.join(need)} cannot run "
                                 "without it")
                    code = 1
                    break
                self._stop.wait(0.01)
        finally:
            self.stop()
        return code

    def request_stop(self) -> None:
        self._stop.set()

    def stop(self) -> None:
        self._stop.set()
        # The bridge first: its stop sequence must reach the bus (or the simulator's pty) while
        # everything else still runs; then the other nodes, then the router.
        bridges = [c for c in self.children if c.proc and c.kind == "bridge"]
        self._terminate(bridges)
        self._terminate([c for c in self.children if c.proc])
        if self.router_child and self.router_child.proc:
            self._terminate([self.router_child])
        self.say("all stopped")

    def _terminate(self, children: list[Child]) -> None:
        for c in children:
            if c.proc and c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.stop_timeout_s
        for c in children:
            if c.proc is None:
                continue
            try:
                c.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.say(f"{c.name} ignored SIGTERM for {self.stop_timeout_s} s: killing it")
                c.proc.kill()
                c.proc.wait()
            c.proc = None

    def pid_of(self, name: str) -> int | None:
        for c in self.children:
            if (c.name == name or name in c.members) and c.proc:
                return c.proc.pid
        return None


def up(profile: str | Path, host: str | None = None, router: str | None = None,
       only: list[str] | None = None) -> int:
    return Launcher(load_profile(profile), host, router_endpoint=router, only=only).run()
