"""``umarm bench cpu``: what the onboard set of processes costs while the arm runs its demo.

The simulated stack runs the demo mission; after a warm-up, every node process's CPU time
(``/proc/<pid>/stat``: utime + stime, ticks of ``SC_CLK_TCK``) and resident memory
(``/proc/<pid>/status``: VmRSS) are read at the start and the end of a window, and the CPU is
given in cores (cpu-seconds per second). The onboard set is what runs on the arm's computer in
the field profiles (bridge, estimator, controller, IK, mission, power: docs/deployment.md); the
simulator (the plant and its emulated devices: the real arm's physics and electronics) and the
router are measured and listed apart.

``--layout``: "separate" (one process per node); "composed" (nodes/compose.py): the loop's
nodes (estimator, controller, bridge) in one process ``loop``, as the inchworm and wearable
profiles run them, and the others (IK, mission, power) in one process ``aux``; "single": all
six in one process ``onboard``, where the 120 Hz state and IK streams between them never
leave the process.

JSON: ``{"cpu": {"onboard_cores", "layout", "per_process": {NAME: {"cores", "rss_mb"}}},
"others": {...}, "window_s", "host_cores", "speed_ref_us"}``; NAME is a node, or a composed
process. ``speed_ref_us``: a fixed piece of the loop's kind of work (small-array numpy and plain
float arithmetic, :func:`speed_ref_us`) timed before the stack starts. Cores are this host's at
the time: a shared virtual machine's speed drifts by tens of percent within an hour, and a
figure read at a ``speed_ref_us`` 40 % higher is 40 % higher for it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from .common import merge, speed_ref_us
from .control_latency import LOOP
from .simstack import process_overrides

ONBOARD = ("bridge", "estimator", "controller", "ik", "mission", "power")
LAYOUTS = {"separate": {},
           "composed": {"loop": LOOP, "aux": ("ik", "mission", "power")},
           "single": {"onboard": ONBOARD}}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--warmup", type=float, default=15.0,
                   help="seconds before the window (the mission starts)")
    p.add_argument("--window", type=float, default=30.0, help="seconds measured")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--layout", choices=list(LAYOUTS), default="separate")


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        rest = f.read().rsplit(")", 1)[1].split()
    return (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")     # utime + stime


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def run(args: argparse.Namespace) -> dict:
    from .simstack import SimStack

    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    over = {"nodes": {"mission": {"params": {"mission": "demo", "autostart": True, "start_timeout_s": 60.0,
                                             "exit_when_done": False}}}}
    layout = getattr(args, "layout", "separate")
    speed = speed_ref_us()
    over["nodes"] = merge(over["nodes"], process_overrides(LAYOUTS[layout]))
    onboard_names = tuple(LAYOUTS[layout]) or ONBOARD
    names = ["sim", *ONBOARD]
    stack = SimStack(over, robot="cpu", only=names)
    with stack:
        stack.wait_nodes(names, 60)
        say(f"[cpu] warm-up {args.warmup:.0f} s, then {args.window:.0f} s measured")
        time.sleep(args.warmup)
        procs = {c.name: c.proc.pid for c in stack.launcher.children if c.proc is not None}
        rc = stack.launcher.router_child
        if rc is not None and rc.proc is not None:
            procs["router"] = rc.proc.pid
        t0 = time.monotonic()
        c0 = {n: _cpu_s(p) for n, p in procs.items()}
        time.sleep(args.window)
        dt = time.monotonic() - t0
        rows = {n: {"cores": round((_cpu_s(p) - c0[n]) / dt, 3), "rss_mb": round(_rss_mb(p), 1)}
                for n, p in procs.items()}
    onboard = {n: rows[n] for n in onboard_names if n in rows}
    others = {n: r for n, r in rows.items() if n not in onboard}
    total = round(sum(r["cores"] for r in onboard.values()), 3)
    say(f"[cpu] onboard set {total} cores, {sum(r['rss_mb'] for r in onboard.values()):.0f} MB; "
        + ", ".join(f"{n} {r['cores']}" for n, r in rows.items()))
    return {"cpu": {"onboard_cores": total, "layout": layout, "per_process": onboard,
                    "onboard_rss_mb": round(sum(r["rss_mb"] for r in onboard.values()), 1)},
            "others": others, "window_s": round(dt, 2), "host_cores": os.cpu_count(),
            "speed_ref_us": speed}
