"""``umarm bag record [KEYS] -o FILE.mcap | play FILE | info FILE | to-rrd FILE``.

record: a client session on the host's router, one subscriber per key expression (default
every key of the robot, ``umarm/<robot>/**``), each sample waiting in Zenoh's own FIFO (no Python
callback) until this loop takes it, written as JSON (nodes/bag/fmt.py) to zstd
chunks, rotated and within a disk budget (nodes/bag/writer.py). Progress every 5 s; it stops on
Ctrl-C / SIGTERM or after ``--duration``, and says what is on disk only once the files are
closed and read back.

play: the messages in their recorded order and timing (``--rate R``: R times as fast), each
packed back into the msgpack the codec decodes, published on its key (``--robot`` to another
robot's); header times are moved to now (``--keep-times``: as recorded) so a node under test
judging a command's age sees it fresh. ``--loop`` again and again; ``--keys`` glob patterns on
the topics (``state/*``).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from schemas import Codec, SchemaError
from schemas.keys import all_keys, robot_prefix

from . import fmt
from .writer import BagWriter, DiskFull, recording_parts


def add_commands(sub) -> None:
    p = sub.add_parser("bag", help="record the Zenoh traffic to MCAP, play it back, inspect it")
    bsub = p.add_subparsers(dest="bag_cmd", required=True)
    r = bsub.add_parser("record", help="record every message (or KEYS) at full rate into MCAP")
    r.add_argument("keys", nargs="*", help="key expressions relative to umarm/<robot>/ (default: all)")
    r.add_argument("-o", "--output", required=True, help="FILE.mcap (rotated parts: FILE-0001.mcap ...)")
    r.add_argument("--duration", type=float, default=0.0, help="stop after this long [s] (0: Ctrl-C)")
    r.add_argument("--split-mb", type=float, default=256.0, help="start a new part at this size")
    r.add_argument("--budget-mb", type=float, default=2048.0,
                   help="keep the parts together under this; the oldest part goes first")
    r.add_argument("--min-free-mb", type=float, default=500.0,
                   help="stop recording when the disk has less free space than this")
    r.add_argument("--quiet", action="store_true")
    _common(r)
    r.set_defaults(func=record)
    p2 = bsub.add_parser("play", help="publish a recording back with its timing")
    p2.add_argument("file")
    p2.add_argument("--rate", type=float, default=1.0, help="speed factor (2: twice as fast)")
    p2.add_argument("--loop", action="store_true")
    p2.add_argument("--keys", nargs="*", default=[], help="only topics matching these globs")
    p2.add_argument("--robot", default=None, help="publish under this robot (default: the profile's)")
    p2.add_argument("--keep-times", action="store_true", help="the header times as recorded")
    p2.add_argument("--quiet", action="store_true")
    _common(p2)
    p2.set_defaults(func=play)
    i = bsub.add_parser("info", help="what a recording holds")
    i.add_argument("file")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=info)
    t = bsub.add_parser("to-rrd", help="a recording as a rerun .rrd with the viewer's blueprint")
    t.add_argument("file")
    t.add_argument("-o", "--output", default=None, help="FILE.rrd (default: next to the recording)")
    t.add_argument("--arm", default=None, help="arm description (default: the recording's)")
    t.set_defaults(func=to_rrd)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default="sim")
    p.add_argument("--host", default=None)
    p.add_argument("--router", default=None)


def _say(args) -> Any:
    if getattr(args, "quiet", False):
        return lambda s: None
    return lambda s: print(s, file=sys.stderr, flush=True)


def _metadata(tool) -> dict[str, str]:
    from ..mission.node import _git_commit

    prof = tool.profile
    arm_path = Path(prof.arm_path)
    return {"robot": tool.robot, "profile_file": str(prof.file),
            "profile_text": Path(prof.file).read_text(), "arm_file": str(arm_path),
            "arm_text": arm_path.read_text(), "git_commit": _git_commit(),
            "dims": json.dumps(tool.codec.dims), "recorded_on_host": tool.host,
            "started_ns": str(time.time_ns())}


# --- record ------------------------------------------------------------------------------------

FIFO_SAMPLES = 200_000        # ~4 min of the demo's traffic: room for a slow disk's stall

def record(args: argparse.Namespace) -> int:
    from ..introspect import Tool
    from ..signals import on_stop_signals

    say = _say(args)
    tool = Tool(args)
    prefix = robot_prefix(tool.robot) + "/"
    exprs = [tool.full_key(k) for k in args.keys] or [all_keys(tool.robot)]
    stop = threading.Event()
    on_stop_signals(lambda _s: stop.set())
    try:
        bag = BagWriter(args.output, dims=tool.codec.dims, metadata=_metadata(tool),
                        split_bytes=int(args.split_mb * 1e6), budget_bytes=int(args.budget_mb * 1e6),
                        min_free_bytes=int(args.min_free_mb * 1e6), log=say)
    except (ValueError, DiskFull, OSError) as e:
        tool.close()
        print(f"umarm bag: {e}", file=sys.stderr)
        return 2
    import zenoh

    # Samples wait in Zenoh's own FIFO (no Python callback): the receive thread never waits for
    # the GIL while this loop converts and compresses, so the router's link to the recorder does
    # not back up and drop express samples (it did with a callback: 41 of 43,764 under load).
    subs = [tool.session.declare_subscriber(e, zenoh.handlers.FifoChannel(FIFO_SAMPLES)) for e in exprs]
    say(f"recording {', '.join(exprs)} to {args.output} (Ctrl-C to stop)")
    skipped = 0
    t0 = time.monotonic()
    next_report = t0 + 5.0
    rc = 0
    try:
        while not stop.is_set():
            if args.duration and time.monotonic() - t0 >= args.duration:
                break
            taken = 0
            for sub in subs:
                while (sample := sub.try_recv()) is not None:
                    taken += 1
                    t_rx = time.time_ns()          # taken from the FIFO: within ~2 ms of arrival
                    k = str(sample.key_expr)
                    topic = k[len(prefix):] if k.startswith(prefix) else k
                    try:
                        name, data, t_sent = fmt.record_of(sample.payload.to_bytes())
                    except ValueError:
                        skipped += 1
                    else:
                        bag.write(topic, name, data, t_rx, t_sent)
            if not taken:
                stop.wait(0.002)
            now = time.monotonic()
            if now >= next_report:
                next_report = now + 5.0
                bag.check_disk()
                say(f"  {bag.messages} messages in {now - t0:.0f} s ({bag.messages / (now - t0):.0f}/s), "
                    f"part {bag.part} at {bag.file_bytes / 1e6:.1f} MB"
                    + (f", {skipped} not umarm messages skipped" if skipped else ""))
    except DiskFull as e:
        say(f"umarm bag: {e}")
        rc = 1
    finally:
        for s in subs:
            s.undeclare()
        tool.close()
        parts = bag.close()
    counts = read_counts(parts)
    total = sum(counts.values())
    size = sum(p.stat().st_size for p in parts)
    dur = time.monotonic() - t0
    say(f"recorded {total} messages on {len(counts)} keys in {dur:.1f} s into {len(parts)} file(s), "
        f"{size / 1e6:.2f} MB ({size / 1e6 / max(dur, 1e-9) * 60:.1f} MB/min)"
        + (f"; {len(bag.deleted)} old part(s) deleted for the budget" if bag.deleted else "")
        + (f"; {skipped} payloads that are not umarm messages skipped" if skipped else ""))
    if total != bag.messages:
        say(f"umarm bag: {bag.messages} messages written but {total} read back")
        return 1
    return rc


def read_counts(parts: list[Path]) -> dict[str, int]:
    """Messages per topic in the files, read back from their summaries."""
    out: dict[str, int] = {}
    for p in parts:
        with p.open("rb") as f:
            s = make_reader(f).get_summary()
        if s is None or s.statistics is None:
            continue
        for cid, n in s.statistics.channel_message_counts.items():
            t = s.channels[cid].topic
            out[t] = out.get(t, 0) + n
    return out


# --- reading ------------------------------------------------------------------------------------

def iter_recording(path: str | Path, topics: list[str] | None = None):
    """(topic, message name, JSON data, log_time_ns) of every message, in log-time order per part,
    the parts in order."""
    parts = recording_parts(path)
    if not parts:
        raise FileNotFoundError(f"{path}: no such recording")
    for p in parts:
        with p.open("rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
                if topics and not any(fnmatch.fnmatchcase(channel.topic, g) for g in topics):
                    continue
                name = channel.metadata.get("message") or (schema.name.split(".", 1)[-1] if schema else "")
                yield channel.topic, name, message.data, message.log_time


def recording_metadata(path: str | Path) -> dict[str, str]:
    parts = recording_parts(path)
    if not parts:
        raise FileNotFoundError(f"{path}: no such recording")
    with parts[0].open("rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "umarm":
                return dict(m.metadata)
    return {}


# --- play --------------------------------------------------------------------------------------

def play(args: argparse.Namespace) -> int:
    from ..introspect import Tool
    from ..signals import on_stop_signals

    say = _say(args)
    if not recording_parts(args.file):
        print(f"umarm bag: {args.file}: no such recording", file=sys.stderr)
        return 2
    if not args.rate > 0:
        print(f"umarm bag: --rate must be > 0, got {args.rate}", file=sys.stderr)
        return 2
    tool = Tool(args)
    prefix = robot_prefix(args.robot or tool.robot)
    stop = threading.Event()
    on_stop_signals(lambda _s: stop.set())
    pubs: dict[str, Any] = {}
    sent = 0
    try:
        while not stop.is_set():
            t_first = None
            wall0 = time.monotonic()
            for topic, _name, data, t_log in iter_recording(args.file, args.keys):
                if stop.is_set():
                    break
                if t_first is None:
                    t_first = t_log
                lag = (t_log - t_first) / 1e9 / args.rate - (time.monotonic() - wall0)
                if lag > 0:
                    stop.wait(lag)
                pub = pubs.get(topic)
                if pub is None:
                    pub = pubs[topic] = tool.session.declare_publisher(f"{prefix}/{topic}")
                # received at t_log then, sent now: its header times move by the difference
                payload = (fmt.payload_from_json(data) if args.keep_times
                           else fmt.retimed(data, time.time_ns() - t_log))
                pub.put(payload)
                sent += 1
            if not args.loop:
                break
            say(f"  {sent} messages played; again")
    finally:
        for p in pubs.values():
            p.undeclare()
        tool.close()
    say(f"played {sent} messages on {len(pubs)} keys")
    return 0


# --- info --------------------------------------------------------------------------------------

def info_dict(path: str | Path) -> dict[str, Any]:
    parts = recording_parts(path)
    if not parts:
        raise FileNotFoundError(f"{path}: no such recording")
    topics: dict[str, dict[str, Any]] = {}
    t0, t1 = None, None
    for p in parts:
        with p.open("rb") as f:
            s = make_reader(f).get_summary()
        if s is None or s.statistics is None:
            raise ValueError(f"{p}: no summary (a recording cut short: the recorder was killed?)")
        st = s.statistics
        if st.message_count:
            t0 = st.message_start_time if t0 is None else min(t0, st.message_start_time)
            t1 = st.message_end_time if t1 is None else max(t1, st.message_end_time)
        for cid, n in st.channel_message_counts.items():
            ch = s.channels[cid]
            e = topics.setdefault(ch.topic, {"message": ch.metadata.get("message", ""), "count": 0})
            e["count"] += n
    dur = (t1 - t0) / 1e9 if t0 is not None else 0.0
    for e in topics.values():
        e["rate_hz"] = round(e["count"] / dur, 1) if dur > 0 else None
    meta = recording_metadata(path)
    return {"files": [str(p) for p in parts], "bytes": sum(p.stat().st_size for p in parts),
            "duration_s": round(dur, 3), "messages": sum(e["count"] for e in topics.values()),
            "topics": dict(sorted(topics.items())),
            "metadata": {k: v for k, v in meta.items() if not k.endswith("_text")}}


def info(args: argparse.Namespace) -> int:
    try:
        d = info_dict(args.file)
    except (FileNotFoundError, ValueError) as e:
        print(f"umarm bag: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(d, indent=1))
        return 0
    m = d["metadata"]
    print(f"{', '.join(d['files'])}: {d['messages']} messages, {d['duration_s']:.1f} s, "
          f"{d['bytes'] / 1e6:.2f} MB; robot {m.get('robot', '?')}, git {m.get('git_commit', '?')[:12]}, "
          f"profile {m.get('profile_file', '?')}")
    w = max((len(t) for t in d["topics"]), default=5)
    for t, e in d["topics"].items():
        rate = f"{e['rate_hz']:8.1f} Hz" if e["rate_hz"] is not None else "        -"
        print(f"  {t:<{w}}  {e['message']:<18} {e['count']:8d} {rate}")
    return 0


# --- to-rrd ------------------------------------------------------------------------------------

def to_rrd(args: argparse.Namespace) -> int:
    import logging

    from viz.blueprint import default_blueprint
    from viz.node import Recorder, VizParams
    from viz.recording import check_recording
    from viz.scene import Scene

    from ..arm.description import load_arm

    try:
        meta = recording_metadata(args.file)
    except FileNotFoundError as e:
        print(f"umarm bag: {e}", file=sys.stderr)
        return 2
    arm_file = args.arm or (meta.get("arm_file") if Path(meta.get("arm_file", "")).is_file() else None)
    arm = load_arm(arm_file)
    if not args.arm and meta.get("arm_text") and Path(arm.file).read_text() != meta["arm_text"]:
        print(f"umarm bag: {arm.file} is not the arm file the recording was made with (its text is in "
              "the recording's metadata): the skeleton may be drawn wrong; --arm FILE", file=sys.stderr)
    out = Path(args.output) if args.output else Path(args.file).with_suffix(".rrd")
    codec = Codec(arm.dims)
    scene = Scene(arm)
    rec = Recorder(VizParams(save=str(out), spawn="no", serve="no"), default_blueprint(arm),
                   name=f"bag {Path(args.file).name}", properties={"bag": str(args.file)},
                   log=logging.getLogger("umarm.bag"))
    rec.static(scene.static())
    n = bad = 0
    for topic, name, data, _t in iter_recording(args.file):
        cls = fmt.message_class(name)
        try:
            if cls is None:
                raise SchemaError(name, "_m", "not a known umarm message")
            msg = codec.decode(cls, fmt.payload_from_json(data))
        except SchemaError:
            bad += 1
            continue
        rec.write(scene.on_message(msg, topic))
        n += 1
    rec.flush_series()
    rec.close()
    chk = check_recording(out)
    if not chk.exists or chk.error:
        print(f"umarm bag: {chk.summary()}", file=sys.stderr)
        return 1
    print(f"{n} messages drawn into {chk.summary()}" + (f"; {bad} did not decode" if bad else ""))
    return 0
