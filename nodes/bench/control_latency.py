"""Loop latency: NatNet packet (or encoder frame) arrival -> the first bus line carrying the
resulting command.

Our chain (real processes): Motive emulator (in the sim) -> estimator -> ``state/joints`` ->
controller -> ``cmd/pressures`` -> bridge -> the pty. Measured with stamps on one host's wall
clock: the packet's arrival at this bench's own socket on the same multicast group (a frame
number per packet), ``state/joints`` (frame -> measurement stamp), ``cmd/pressures`` (that
stamp -> the command's seq) and the bridge's line trace (seq -> when its first line was
written to the bus).

The baseline, in the same run on the same packets: three raw Zenoh relays with no codec and
no logic — one takes each datagram off the multicast group and puts its arrival time on Zenoh,
one republishes it from its callback, one writes a 10-byte line to a pty from its callback and
records the time. Both chains run at once, so they share the machine's load, and both are
counted over the same window: the span of the baseline's kept samples (the relays' first tenth,
their start-up, is left out of theirs, and so of ours).

``source = "hall"``: the loop on the simulator's encoder hub; the arrival is the estimator's
own read stamp (``JointState.t_meas_ns`` is the frame's arrival on the port, see
``nodes/estimator/hall.py``). The hub's pty has one reader, so the raw relays' first stage is
driven by a 500 Hz timer instead of the datagrams: the same Zenoh hops and pty write.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from schemas import JointState, PressureCommand

from ..estimator import natnet as nn
from .common import merge, speed_ref_us, summarize
from .simstack import SimStack, process_overrides

RAW_A, RAW_B = "bench/raw_a", "bench/raw_b"


def _multicast_socket(group: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if hasattr(socket, "SO_REUSEPORT"):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    s.bind((group, port))
    mreq = socket.inet_aton(group) + socket.inet_aton("127.0.0.1")
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
    s.settimeout(0.2)
    return s


LOOP = ("estimator", "controller", "bridge")      # the nodes the composed layout puts in one process


def measure(duration_s: float = 10.0, source: str = "mocap", layout: str = "separate") -> dict:
    """``layout``: "separate" (one process per node) or "composed" (the estimator, the
    controller and the bridge in one process, ``process = "loop"``: nodes/compose.py)."""
    if layout not in ("separate", "composed"):
        raise ValueError(f"layout must be 'separate' or 'composed', got {layout!r}")
    trace = Path(tempfile_dir()) / "bridge-trace.npz"
    over = json.loads(os.environ.get("UMARM_LAT_OVERRIDES", "{}"))
    nodes = merge(process_overrides({"loop": LOOP} if layout == "composed" else {}),
                  {"bridge": {"params": {"trace": str(trace), **over}}})
    # the host's speed at this run: the ratio to raw sets Python work against wake-ups, and the
    # two scale differently with it (docs/control.md)
    speed = speed_ref_us()
    stack = SimStack({"nodes": nodes}, robot="lat", only=["sim", *LOOP], source=source)
    hall = source == "hall"
    stack.start()
    arrivals: dict[int, int] = {}
    states: dict[int, int] = {}          # t_meas_ns -> frame
    cmds: dict[int, int] = {}            # seq -> t_meas_ns
    sent: dict[str, dict[int, int]] = {"state": {}, "cmd": {}}   # publication stamps, for the breakdown
    stop = threading.Event()
    group = "239.255.42.99"

    def sniff() -> None:
        s = _multicast_socket(group, stack.motive_data)
        while not stop.is_set():
            try:
                data = s.recv(65536)
            except TimeoutError:
                continue
            t = time.time_ns()
            try:
                f = nn.decode_frame(data, nn.V4_1, bodies_only=True)
            except nn.NatNetDecodeError:
                continue
            arrivals[f.frame_number] = t
        s.close()

    raw = []
    try:
        stack.wait_nodes(["sim", "bridge", "estimator", "controller"], 40)
        def on_state(m: JointState) -> None:
            frame = m.t_meas_ns if hall else m.frame     # the hub's u16 sequence wraps
            states[m.t_meas_ns] = frame
            sent["state"][frame] = m.t_sent_ns
            if hall:
                arrivals[frame] = m.t_meas_ns

        def on_cmd(m: PressureCommand) -> None:
            cmds[m.seq] = m.t_meas_ns
            sent["cmd"][m.seq] = m.t_sent_ns

        stack.subscribe(JointState, on_state)
        stack.subscribe(PressureCommand, on_cmd)
        if not hall:
            threading.Thread(target=sniff, daemon=True).start()
        base = [sys.executable, "-m", "nodes.bench.control_latency", str(stack.profile_path),
                str(0 if hall else stack.motive_data), str(duration_s)]
        raw = [subprocess.Popen([*base, role], stdout=subprocess.PIPE, text=True) for role in "cba"]
        time.sleep(duration_s + 3.0)
        out_c, _ = raw[0].communicate(timeout=30)
        for p in raw[1:]:
            p.terminate()
            p.wait(10)
    finally:
        stop.set()
        stack.stop()          # the bridge writes its trace at shutdown
    raw_out = json.loads(out_c.strip().splitlines()[-1])
    raw_lat = np.array(raw_out["latency_ns"], dtype=np.int64) / 1e6
    # ours over the window the baseline's kept samples span: the same load for both (the
    # relays' start-up, excluded from theirs, is a burst of CPU our chain would pay alone)
    t_from, t_to = (min(raw_out["t_arr_ns"]), max(raw_out["t_arr_ns"])) if raw_out["t_arr_ns"] else (0, 0)
    tr = np.load(trace)       # arrays: address, centipsi, seq, t_write_ns
    first_write: dict[int, int] = {}
    for seq, t_w in zip(tr["seq"].tolist(), tr["t_write_ns"].tolist(), strict=True):
        first_write.setdefault(int(seq), int(t_w))
    lat, parts = [], []
    for seq, t_w in first_write.items():
        t_meas = cmds.get(seq)
        frame = states.get(t_meas) if t_meas is not None else None
        t_arr = arrivals.get(frame) if frame is not None else None
        if t_arr is not None and t_w > t_arr and t_from <= t_arr <= t_to:
            lat.append((t_w - t_arr) / 1e6)
            t_state, t_cmd = sent["state"][frame], sent["cmd"][seq]
            parts.append(((t_state - t_arr) / 1e6, (t_cmd - t_state) / 1e6, (t_w - t_cmd) / 1e6))
    ours = np.array(lat)
    # frames of the window that got no line of their own: the estimator hands on only the
    # newest of a backlog (docs/safety.md), so a latency over the answered frames alone would
    # flatter a chain that falls behind
    in_window = sum(1 for t in arrivals.values() if t_from <= t <= t_to)
    pm = np.median(np.array(parts), axis=0) if parts else np.zeros(3)
    us, raw = summarize(ours), summarize(raw_lat)
    pids = {n: stack.health[n].pid for n in LOOP if n in stack.health}
    return {"layout": layout, "processes": len(set(pids.values())),
            "p50_ms": us["p50"], "p99_ms": us["p99"], "raw_p50_ms": raw["p50"], "raw_p99_ms": raw["p99"],
            "samples": int(ours.size), "raw_samples": int(raw_lat.size),
            "commands": len(cmds), "frames": len(arrivals), "frames_in_window": in_window,
            "answered_fraction": float(ours.size / in_window) if in_window else 0.0,
            "median_ms_arrival_to_state": float(pm[0]), "median_ms_state_to_command": float(pm[1]),
            "median_ms_command_to_line": float(pm[2]),
            "ratio_p50": us["p50"] / raw["p50"], "ratio_p99": us["p99"] / raw["p99"],
            "speed_ref_us": speed}


def tempfile_dir() -> str:
    import tempfile

    return tempfile.mkdtemp(prefix="umarm-lat-")


# --- the raw relays ------------------------------------------------------------------------------

def _relay(profile: str, data_port: int, duration_s: float, role: str) -> None:
    import zenoh

    from ..profile import load_profile

    prof = load_profile(profile)
    session = zenoh.open(prof.zenoh_config("local", role="peer"))
    robot = prof.robot
    if role == "a":
        pub = session.declare_publisher(f"umarm/{robot}/{RAW_A}", express=True)
        s = _multicast_socket("239.255.42.99", data_port) if data_port else None
        end = time.monotonic() + duration_s + 1.0
        t_next = time.monotonic()
        while time.monotonic() < end:
            if s is None:                   # the encoders' baseline: a 500 Hz timer
                t_next += 0.002
                time.sleep(max(0.0, t_next - time.monotonic()))
            else:
                try:
                    s.recv(65536)
                except TimeoutError:
                    continue
            pub.put(struct.pack("<q", time.time_ns()))
    elif role == "b":
        pub = session.declare_publisher(f"umarm/{robot}/{RAW_B}", express=True)
        session.declare_subscriber(f"umarm/{robot}/{RAW_A}", lambda smp: pub.put(smp.payload.to_bytes()))
        time.sleep(duration_s + 2.0)
    else:
        master, slave = os.openpty()
        os.set_blocking(slave, False)
        lat: list[int] = []
        arr: list[int] = []

        def cb(smp) -> None:
            t_arr = struct.unpack("<q", smp.payload.to_bytes())[0]
            try:
                os.write(slave, b"bb15.00 61\n")
            except BlockingIOError:
                pass
            lat.append(time.time_ns() - t_arr)
            arr.append(t_arr)
            try:
                os.read(master, 4096)
            except BlockingIOError:
                pass

        session.declare_subscriber(f"umarm/{robot}/{RAW_B}", cb)
        time.sleep(duration_s + 1.5)
        k = len(lat) // 10                   # the relays' own start-up is not their latency
        print(json.dumps({"latency_ns": lat[k:], "t_arr_ns": arr[k:]}), flush=True)
    session.close()


if __name__ == "__main__":
    _relay(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4])
