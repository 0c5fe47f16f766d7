"""``umarm bench bag``: does ``umarm bag record`` keep every message of a running demo?

The simulated stack runs the demo mission (sim, bridge, estimator, controller, IK, mission,
power: the onboard set and the plant on this machine's cores). ``umarm bag record`` runs as its
own process for ``--duration`` seconds beside a plain subscriber of this process; the subscriber's
window lies inside the recorder's. Every message carries its publisher's ``seq``: a message the
subscriber saw in its window and the file does not hold is a lost one. Then the figures a lab
plans a disk with: the rate, the bytes per minute.

JSON: ``{"duration_s", "messages", "keys", "rate_msg_s", "mb_per_min", "seen_in_window",
"missing", "missing_by_key": {KEY: n}, "decoded", "recorder_exit"}``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from pathlib import Path

from schemas import SchemaError

NODES = ["sim", "bridge", "estimator", "controller", "ik", "mission", "power"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=60.0, help="seconds the subscriber watches")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> dict:
    from ..bag import fmt
    from ..bag.cli import iter_recording
    from .simstack import SimStack

    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    over = {"nodes": {"mission": {"params": {"mission": "demo", "autostart": True, "start_timeout_s": 60.0,
                                             "exit_when_done": False}}}}
    stack = SimStack(over, robot="bagb", only=NODES)
    out = stack.tmp / "run.mcap"
    seen: set[tuple[str, int, int]] = set()       # (key, seq, t_meas_ns): seq restarts with a node
    lock = threading.Lock()
    prefix = f"umarm/{stack.robot}/"
    with stack:
        stack.wait_nodes(NODES, 60)
        codec = stack.codec

        def on_any(s) -> None:
            try:
                m = codec.decode_any(s.payload.to_bytes())
            except SchemaError:
                return
            with lock:
                seen.add((str(s.key_expr)[len(prefix):], m.seq, m.t_meas_ns))

        say(f"[bag] recording {args.duration:.0f} s of the demo beside a plain subscriber")
        rec = subprocess.Popen([sys.executable, "-m", "nodes.cli", "bag", "record", "-o", str(out),
                                "--profile", str(stack.profile_path), "--quiet"],
                               cwd=Path(__file__).resolve().parents[2], stderr=subprocess.PIPE, text=True)
        time.sleep(3.0)                    # the recorder's subscriber is declared
        sub = stack.session.declare_subscriber(f"{prefix}**", on_any)
        time.sleep(args.duration)
        sub.undeclare()
        with lock:
            want = set(seen)
        time.sleep(1.0)
        rec.send_signal(2)
        _, err = rec.communicate(timeout=60)
    got: set[tuple[str, int, int]] = set()
    decoded = 0
    t_first = t_last = None
    for topic, name, data, t_log in iter_recording(out):
        cls = fmt.message_class(name)
        m = codec.decode(cls, fmt.payload_from_json(data))
        decoded += 1
        got.add((topic, m.seq, m.t_meas_ns))
        t_first = t_log if t_first is None else t_first
        t_last = t_log
    missing = want - got
    by_key: dict[str, int] = {}
    for k, _, _ in missing:
        by_key[k] = by_key.get(k, 0) + 1
    size = sum(p.stat().st_size for p in out.parent.glob(out.stem + "*.mcap"))
    span_s = (t_last - t_first) / 1e9 if t_first is not None else 0.0
    res = {"duration_s": args.duration, "messages": decoded, "keys": len({k for k, _, _ in got}),
           "rate_msg_s": round(decoded / span_s, 1) if span_s else None,
           "mb_per_min": round(size / 1e6 / span_s * 60, 2) if span_s else None,
           "seen_in_window": len(want), "missing": len(missing), "missing_by_key": by_key,
           "decoded": decoded, "recorder_exit": rec.returncode,
           "recorder_said": err.strip().splitlines()[-1:] if err else []}
    say(f"[bag] {decoded} messages on {res['keys']} keys, {res['rate_msg_s']} msg/s, "
        f"{res['mb_per_min']} MB/min; {len(missing)} of {len(want)} seen by the subscriber missing "
        f"{by_key or ''}")
    return res
