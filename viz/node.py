"""The viewer node: every message of ``umarm/<robot>/**`` -> rerun (local viewer, gRPC, .rrd).

A raw subscription takes every sample; each is decoded with ``codec.decode_any`` (a sample
that does not decode is counted as invalid, throttle-logged and dropped, never raised) and
handed to :class:`viz.scene.Scene`, which says what to draw. :class:`Recorder` writes that to
the rerun recording: archetypes at once, at the message's ``t_meas_ns`` on the ``t_meas``
timeline and the viewer's arrival count on the ``sample`` timeline; scalar samples batched per
entity and sent as columns ``flush_hz`` times a second (one ``send_columns`` carries many rows:
~4 us a row against ~35 us for a ``log`` call each).

Sinks, any combination (``VizParams``; overridable by options, below):

- ``spawn``: a local native viewer, started by the SDK (``auto``: only where a display exists);
- ``serve``: a gRPC server that remote viewers connect to: ``rerun rerun+http://HOST:PORT/proxy``
  (``auto``: when neither of the others is on, so a headless robot is always watchable);
- ``save``: an .rrd file.

Memory stays bounded on long runs: the gRPC server keeps at most ``server_memory_limit`` of
history for late viewers (oldest dropped first), a spawned viewer at most
``viewer_memory_limit``; the scene decimates and its traces are bounded; the series buffers
are emptied every flush. An .rrd grows with the run (a footer index of ~100 B per chunk is kept
in memory unless ``save_footer = false``).

Options, as ``python -m viz.node --profile P [options]`` or, for a node started by the
launcher, in the environment variable ``UMARM_VIZ_ARGS`` (e.g. ``"--save run.rrd --headless"``):
``--save FILE``, ``--spawn/--no-spawn``, ``--headless``, ``--serve/--no-serve``, ``--grpc-port``,
``--grpc-bind``, ``--server-memory-limit``, ``--rate-hz``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import logging
import os
import shlex
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from nodes.config import port, positive
from nodes.errors import ConfigError
from nodes.live_params import LiveParams
from nodes.runtime import Node, NodeContext, Throttle, main_for
from schemas import SchemaError
from schemas.keys import all_keys, robot_prefix

from .blueprint import SEQUENCE, TIMELINE, default_blueprint
from .scene import Scene, SceneParams, Update

ENV_ARGS = "UMARM_VIZ_ARGS"


# What `umarm param set viz` may change while the viewer runs: the scene's rates.
LIVE_PARAMS = ("scene.rate_hz", "scene.trace_hz", "scene.compliance_hz")


@dataclass(frozen=True)
class VizParams:
    """The viewer node's sinks and rates (``[nodes.<viz>.params]``, scene in ``.scene``)."""

    spawn: Literal["auto", "yes", "no"] = "auto"     # local viewer; auto: where a display exists
    viewer_port: int = field(default=9877, metadata={"check": port})   # the spawned viewer's port;
    # not 9876, so a local viewer and this node's own gRPC server can both run
    viewer_memory_limit: str = "25%"                  # of RAM, for the spawned viewer
    serve: Literal["auto", "yes", "no"] = "auto"     # gRPC server; auto: when no other sink is on
    grpc_port: int = field(default=9876, metadata={"check": port})     # rerun's default port
    grpc_bind: str = "0.0.0.0"                        # remote viewers need a reachable interface
    server_memory_limit: str = "512MiB"               # history kept for late-joining viewers
    save: str = ""                                    # .rrd path; "{time}" -> start time; "": none
    save_footer: bool = True                          # index footer (random access); off: no RAM growth
    flush_hz: float = field(default=2.0, metadata={"check": positive})  # series sent in batches this often
    window_s: float = field(default=20.0, metadata={"check": positive})  # time-series history shown
    application_id: str = "umarm"
    scene: SceneParams = field(default_factory=SceneParams)


def has_display() -> bool:
    """Whether a local native viewer can open a window here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


# --- options ---------------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    """The viewer's options (each overrides the profile's parameter of the same meaning)."""
    g = p.add_argument_group("viewer sinks")
    g.add_argument("--save", default=None, metavar="FILE.rrd", help="save the recording to this file")
    g.add_argument("--spawn", dest="spawn", action="store_const", const="yes", default=None,
                   help="start a local viewer")
    g.add_argument("--no-spawn", "--headless", dest="spawn", action="store_const", const="no",
                   help="no local viewer")
    g.add_argument("--serve", dest="serve", action="store_const", const="yes", default=None,
                   help="host a gRPC server for remote viewers")
    g.add_argument("--no-serve", dest="serve", action="store_const", const="no", help="no gRPC server")
    g.add_argument("--grpc-port", type=int, default=None, help="port of the gRPC server (default 9876)")
    g.add_argument("--grpc-bind", default=None, help="interface of the gRPC server (default 0.0.0.0)")
    g.add_argument("--server-memory-limit", default=None, help="e.g. 512MiB or 10%%")
    g.add_argument("--rate-hz", type=float, default=None, help="skeleton and series rate (default 30)")


def apply_options(params: VizParams, args: argparse.Namespace) -> VizParams:
    """``params`` with the options that were given replacing the profile's values."""
    over = {k: getattr(args, k) for k in ("save", "spawn", "serve", "grpc_port", "grpc_bind",
                                          "server_memory_limit") if getattr(args, k, None) is not None}
    if "grpc_port" in over and port(over["grpc_port"]):
        raise ConfigError("--grpc-port", None, port(over["grpc_port"]) or "")
    if getattr(args, "rate_hz", None) is not None:
        if not args.rate_hz > 0:
            raise ConfigError("--rate-hz", None, f"must be > 0, got {args.rate_hz}")
        over["scene"] = dataclasses.replace(params.scene, rate_hz=args.rate_hz)
    return dataclasses.replace(params, **over)


def options_from(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="viz", add_help=False)
    add_arguments(p)
    try:
        args, rest = p.parse_known_args(list(argv or []))
    except SystemExit as e:
        raise ConfigError(ENV_ARGS, None, f"bad viewer options {list(argv or [])}") from e
    if rest:
        raise ConfigError(ENV_ARGS, None, f"unknown viewer options {rest}")
    return args


# --- the recording ---------------------------------------------------------------------------

class SeriesBuffer:
    """Scalar samples per entity, sent as columns on :meth:`flush` (bounded by the flush rate)."""

    def __init__(self) -> None:
        self._cols: dict[str, tuple[list[int], list[int], list[float]]] = {}
        self.rows = 0

    def add(self, path: str, t_ns: int, sample: int, value: float) -> None:
        c = self._cols.get(path)
        if c is None:
            c = self._cols[path] = ([], [], [])
        c[0].append(t_ns)
        c[1].append(sample)
        c[2].append(value)
        self.rows += 1

    def flush(self, streams: Sequence[Any]) -> int:
        """Send every buffered column to each recording stream; returns the rows sent."""
        import rerun as rr

        n = 0
        cols, self._cols = self._cols, {}
        for path, (t, k, v) in cols.items():
            indexes = [rr.TimeColumn(TIMELINE, timestamp=np.array(t, dtype="datetime64[ns]")),
                       rr.TimeColumn(SEQUENCE, sequence=np.array(k, dtype=np.int64))]
            columns = rr.Scalars.columns(scalars=np.array(v, dtype=float))
            for rec in streams:
                rec.send_columns(path, indexes=indexes, columns=columns)
            n += len(v)
        return n


def spawn_viewer(port: int, memory_limit: str, timeout_s: float = 15.0) -> subprocess.Popen:
    """Start a local native viewer listening on 127.0.0.1:``port``; wait until it listens.

    Started by hand rather than with ``rr.spawn`` so that it binds the loopback only, and so
    that the node can see it exit (the user closed it). It outlives the node (own session).
    """
    proc = subprocess.Popen(
        [sys.executable, "-m", "rerun_cli", "--port", str(port), "--bind", "127.0.0.1",
         "--memory-limit", memory_limit, "--expect-data-soon"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the viewer exited with code {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc
        except OSError:
            time.sleep(0.05)
    proc.terminate()
    raise RuntimeError(f"the viewer did not listen on port {port} within {timeout_s} s")


class Recorder:
    """The rerun recording and its sinks; writes the scene's updates.

    The file and the gRPC server share one recording stream. A spawned viewer gets a stream of
    its own (same recording id): a gRPC client whose viewer has gone buffers without bound
    (rerun issue 11519), and sinks cannot be detached from a stream that also writes a file
    without breaking the file, so when the viewer exits its stream is dropped on its own.
    """

    def __init__(self, p: VizParams, blueprint: Any, *, name: str, properties: dict[str, str],
                 log: Any) -> None:
        import rerun as rr

        self.p = p
        self.log = log
        rid = uuid.uuid4()
        self.series = SeriesBuffer()
        self.sample = 0
        self.logged = 0
        self.urls: list[str] = []
        self.save_path: Path | None = None
        self.viewer: subprocess.Popen | None = None
        self.viewer_rec: Any = None
        self.streams: list[Any] = []
        if p.spawn == "yes" or (p.spawn == "auto" and has_display()):
            if not has_display():
                log.warning("spawn = yes but no display (DISPLAY/WAYLAND_DISPLAY unset): no local viewer")
            else:
                try:
                    self.viewer = spawn_viewer(p.viewer_port, p.viewer_memory_limit)
                except (OSError, RuntimeError) as e:   # no viewer must not stop the recording
                    log.error("could not start a local viewer: %s", e)
            if self.viewer is not None:
                self.viewer_rec = rr.RecordingStream(p.application_id, recording_id=rid)
                self.viewer_rec.set_sinks(rr.GrpcSink(f"rerun+http://127.0.0.1:{p.viewer_port}/proxy"),
                                          default_blueprint=blueprint)
                self.streams.append(self.viewer_rec)
                log.info("local viewer on 127.0.0.1:%d (pid %d)", p.viewer_port, self.viewer.pid)
        sinks: list[Any] = []
        if p.save:
            path = Path(p.save.replace("{time}", dt.datetime.now().strftime("%Y%m%d-%H%M%S"))).expanduser()
            path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(path), write_footer=p.save_footer))
            self.save_path = path
            log.info("saving to %s (open with: rerun %s)", path, path)
        if p.serve == "yes" or (p.serve == "auto" and not sinks and self.viewer is None):
            server = rr.GrpcServerSink(p.grpc_bind, p.grpc_port, server_memory_limit=p.server_memory_limit)
            sinks.append(server)
            self.urls.append(server.uri)
            host = "HOST" if p.grpc_bind in ("0.0.0.0", "::") else p.grpc_bind
            log.info("gRPC server on %s:%d (memory limit %s); watch with: rerun rerun+http://%s:%d/proxy",
                     p.grpc_bind, p.grpc_port, p.server_memory_limit, host, p.grpc_port)
        if sinks:
            self.rec = rr.RecordingStream(p.application_id, recording_id=rid)
            self.rec.set_sinks(*sinks, default_blueprint=blueprint)
            self.streams.append(self.rec)
        if not self.streams:
            raise ConfigError("viz params", "serve", "no sink: set spawn, serve or save")
        for r in self.streams:
            r.send_recording_name(name)
            r.send_property("umarm", rr.AnyValues(**properties))

    def static(self, items: list[tuple[str, Any]]) -> None:
        for r in self.streams:
            for path, arch in items:
                r.log(path, arch, static=True)

    def write(self, u: Update) -> None:
        self.sample += 1
        if u.static:
            self.static(u.static)
        if u.logs:
            t = np.datetime64(u.t_ns, "ns")
            for r in self.streams:
                r.set_time(TIMELINE, timestamp=t)
                r.set_time(SEQUENCE, sequence=self.sample)
                for path, arch in u.logs:
                    r.log(path, arch)
            self.logged += len(u.logs)
        for path, v in u.scalars:
            self.series.add(path, u.t_ns, self.sample, v)

    def flush_series(self) -> None:
        self.logged += self.series.flush(self.streams)

    def check_viewer(self) -> None:
        """Drop the local viewer's stream once the viewer has exited (closed by the user)."""
        if self.viewer is None or self.viewer.poll() is None:
            return
        self.log.warning("the local viewer exited (code %s); recording goes on to the other sinks%s",
                         self.viewer.returncode, "" if len(self.streams) > 1 else " (none left)")
        self.viewer = None
        rec, self.viewer_rec = self.viewer_rec, None
        self.streams = [r for r in self.streams if r is not rec]
        # disconnect waits for a last connection attempt (~5 s): not in the node's loop
        threading.Thread(target=rec.disconnect, daemon=True, name="viewer-disconnect").start()

    def close(self) -> None:
        self.flush_series()
        for r in self.streams:
            try:
                r.flush(timeout_sec=5.0)
            except RuntimeError as e:   # a sink that cannot deliver (viewer gone) must not stop the rest
                self.log.warning("flush: %s", e)
            finally:
                r.disconnect()          # finishes the file (footer) and stops the server


# --- the node --------------------------------------------------------------------------------

class VizNode:
    """The viewer on a Zenoh session: every sample of the robot decoded, drawn, recorded."""

    def __init__(self, ctx: NodeContext, options: argparse.Namespace | None = None) -> None:
        p = ctx.parse_params(VizParams)
        if options is None:
            options = options_from(shlex.split(os.environ.get(ENV_ARGS, "")))
        self.p = p = apply_options(p, options)
        arm = ctx.arm
        self.scene = Scene(arm, p.scene)
        start = dt.datetime.now().strftime("%Y-%m-%d %H:%M:%S")
        # The sinks first: a bad sink configuration exits before a Zenoh session is opened.
        self.rec = Recorder(p, default_blueprint(arm, window_s=p.window_s, mount=p.scene.mount,
                                                 truth_offset_m=p.scene.truth_offset_m),
                            name=f"{ctx.robot} {start}", log=logging.getLogger(f"umarm.{ctx.name}"),
                            properties={"robot": ctx.robot, "profile": str(ctx.profile.file),
                                        "arm": arm.name, "node": ctx.name})
        self.node = node = Node(ctx)
        self.log = node.log
        self.rec.static(self.scene.static())
        self.prefix = robot_prefix(ctx.robot) + "/"
        self.throttle = Throttle(1.0)
        self.taken = 0
        self.invalid = 0
        self.sub = node.subscribe_raw(all_keys(ctx.robot), self.on_sample)
        node.every(1.0 / p.flush_hz, self.rec.flush_series)
        node.every(10.0, self.report)
        node.every(1.0, self.rec.check_viewer)
        node.on_close(self.report)
        node.on_close(self.rec.close)
        LiveParams(node, VizParams, p, self.apply_params, live=LIVE_PARAMS)
        self.log.info("viewing %s at %.0f Hz (skeletons, series), traces %d points at %.0f Hz",
                      all_keys(ctx.robot), p.scene.rate_hz, p.scene.trace_points, p.scene.trace_hz)

    def apply_params(self, new: VizParams) -> None:
        """The scene's rates only (the sinks are fixed at start); command-line options kept."""
        sc = new.scene
        self.p = dataclasses.replace(self.p, scene=dataclasses.replace(
            self.p.scene, rate_hz=sc.rate_hz, trace_hz=sc.trace_hz, compliance_hz=sc.compliance_hz))
        self.scene.set_rates(self.p.scene)

    def on_sample(self, key: str, payload: bytes, t_rx_ns: int) -> None:
        self.taken += 1
        try:
            msg = self.node.codec.decode_any(payload)
        except SchemaError as e:
            self.invalid += 1
            self.sub.invalid += 1          # reported in this node's Health
            if self.throttle.ready(key):
                more = self.throttle.take_suppressed(key)
                self.log.warning("invalid sample on %s: %s%s", key, e,
                                 f" (+{more} more in the last second)" if more else "")
            return
        rel = key[len(self.prefix):] if key.startswith(self.prefix) else key
        u = self.scene.on_message(msg, rel, t_ns=msg.t_meas_ns or t_rx_ns)
        if u:
            self.rec.write(u)

    def report(self) -> None:
        rec = self.rec
        self.log.info("taken %d samples (%d invalid, %d not drawn), %d rows written%s",
                      self.taken, self.invalid, self.scene.ignored, rec.logged,
                      f", {rec.save_path.stat().st_size / 1e6:.1f} MB in {rec.save_path}"
                      if rec.save_path and rec.save_path.exists() else "")

    def run(self) -> int:
        self.node.run()
        return 0


def check(ctx: NodeContext) -> list[str]:
    """``umarm up --check``: the viewer's parameters (its sinks are opened only at start)."""
    ctx.parse_params(VizParams)
    return []


def run(ctx: NodeContext, options: argparse.Namespace | None = None) -> int:
    """Serve until SIGINT/SIGTERM; ``options`` default to those in ``$UMARM_VIZ_ARGS``."""
    return VizNode(ctx, options).run()


def main(ctx: NodeContext, options: argparse.Namespace | None = None) -> int:
    """The node kind ``viz`` (``nodes/profile.py``): a configuration error exits with code 2."""
    return main_for(lambda c: run(c, options))(ctx)


def _cli(argv: Sequence[str] | None = None) -> int:
    """``python -m viz.node --profile P [--node viz] [viewer options]``: watch from any machine."""
    from nodes.profile import NodeSpec, load_profile
    from nodes.runtime import setup_logging

    ap = argparse.ArgumentParser(prog="python -m viz.node", description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="sim", help="profile name or path (default: sim)")
    ap.add_argument("--host", default=None, help="host of the profile (default: this machine's)")
    ap.add_argument("--router", default=None, help="router endpoint, e.g. tcp/192.168.1.10:7447")
    ap.add_argument("--node", default="viz", help="the profile's viewer node, for its params")
    add_arguments(ap)
    args = ap.parse_args(argv)
    setup_logging()
    prof = load_profile(args.profile)
    if args.node in prof.spec.nodes:
        ctx = NodeContext.from_profile(prof, args.node, args.host, args.router)
    else:   # a profile without a viewer node: defaults
        from nodes.arm.description import load_arm

        host, _ = prof.host(args.host)
        ctx = NodeContext(name=args.node, profile=prof, host=host, arm=load_arm(prof.arm_path),
                          params=dict(NodeSpec().params), router=args.router)
    try:
        return int(main(ctx, args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(_cli())
