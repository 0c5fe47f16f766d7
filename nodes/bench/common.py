"""What the benchmarks share: free loopback ports, profiles written to a temp folder, waiting
for a condition, and one ``summarize(samples)`` for every percentile a bench reports."""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..config import deploy_dir

_HANDED_OUT: set[int] = set()


def _ephemeral_range() -> tuple[int, int]:
    try:
        lo, hi = (int(x) for x in open("/proc/sys/net/ipv4/ip_local_port_range").read().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999                       # Linux's default


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port free on 127.0.0.1 now (TCP by default, ``SOCK_DGRAM`` for UDP), chosen below the
    kernel's ephemeral range: a port the kernel hands out for ``bind(0)`` can be handed out
    again to any process's client socket before our server binds it (the simulator's NatNet
    command port taken by the estimator's own client socket: "Address already in use")."""
    lo, _ = _ephemeral_range()
    first = max(1024, min(20000, lo - 4096))
    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(first, lo)
        if port in _HANDED_OUT:
            continue
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _HANDED_OUT.add(port)
        return port
    raise RuntimeError(f"no free port on 127.0.0.1 in {first}..{lo - 1}")


def summarize(samples: Iterable[float] | np.ndarray, scale: float = 1.0) -> dict[str, float]:
    """``n``, ``mean``, ``min``, ``p50``, ``p90``, ``p99``, ``max`` of ``samples`` times
    ``scale`` (e.g. 1e-6 for ns -> ms); NaN for each when there are none (n = 0)."""
    a = np.asarray(list(samples) if not isinstance(samples, np.ndarray) else samples, dtype=float) * scale
    if a.size == 0:
        return {"n": 0, **{k: math.nan for k in ("mean", "min", "p50", "p90", "p99", "max")}}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"n": int(a.size), "mean": float(a.mean()), "min": float(a.min()), "p50": float(p50),
            "p90": float(p90), "p99": float(p99), "max": float(a.max())}


def wait_for(pred: Callable[[], Any], timeout_s: float = 5.0, what: str = "condition", *,
             period_s: float = 0.02) -> Any:
    """Poll ``pred`` until it returns something true, and return that; TimeoutError naming
    ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(period_s)


def wait_port(port: int, timeout_s: float = 10.0, host: str = "127.0.0.1") -> None:
    """Until something accepts TCP connections on ``host:port``."""
    def up() -> bool:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            return False
    wait_for(up, timeout_s, f"nothing listened on {host}:{port}")


# --- profiles ------------------------------------------------------------------------------------

def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(int(v))
    if isinstance(v, float):
        return repr(float(v))      # numpy floats print as np.float64(...) otherwise
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(d: dict, prefix: str = "") -> str:
    """A small TOML writer for nested tables of scalars and arrays (what profiles contain)."""
    lines = [f"{k} = {toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in d.items():
        if isinstance(v, dict):
            name = f"{prefix}.{k}" if prefix else k
            out += f"\n[{name}]\n" + to_toml(v, name)
    return out


def merge(base: dict, over: dict) -> dict:
    """``base`` with ``over`` merged in, tables recursively (neither is changed)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def local_profile(router_port: int, nodes: dict, *, robot: str = "bench") -> dict:
    """A one-host profile (host ``local``) on ``router_port`` with the shipped arm and Zenoh
    configs, as a dict for :func:`to_toml`."""
    d = deploy_dir()
    return {"robot": robot, "arm": str(d / "arms" / "umarm.toml"),
            "hosts": {"local": {"router": f"tcp/127.0.0.1:{router_port}",
                                "router_config": str(d / "zenoh" / "router.json5"),
                                "node_config": str(d / "zenoh" / "node.json5")}},
            "nodes": nodes}


def write_profile(path: Path, router_port: int, nodes: dict, *, robot: str = "bench") -> Path:
    """:func:`local_profile` written to ``path``; returns ``path``."""
    path.write_text(to_toml(local_profile(router_port, nodes, robot=robot)))
    return path


# --- child processes of a bench --------------------------------------------------------------

def spawn_logged(args: list[str], log: Path) -> subprocess.Popen:
    env = dict(os.environ, UMARM_LOG=os.environ.get("UMARM_LOG", "WARNING"))
    fh = log.open("a")
    return subprocess.Popen([sys.executable, *args], stdout=fh, stderr=subprocess.STDOUT,
                            env=env)


def stop_child(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def wait_logged(pred, timeout_s: float, what: str, log: Path | None = None) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            tail = log.read_text()[-2000:] if log is not None and log.exists() else ""
            raise RuntimeError(f"bench: {what} did not happen within {timeout_s} s\n{tail}")
        time.sleep(0.01)


def speed_ref_us(reps: int = 2000, batches: int = 5) -> float:
    """Median time [us] of one pass of a fixed kernel like the loop's per-frame work: a dozen
    numpy operations on 24 values and a 100-step plain-float loop."""
    import statistics

    a = np.linspace(0.0, 300.0, 24)
    lo, hi = np.full(24, 6.9), np.full(24, 275.8)
    times = []
    for _ in range(batches):
        t0 = time.perf_counter_ns()
        for _ in range(reps):
            c = np.minimum(np.maximum(np.rint(a / 6.894757 * 100.0), lo), hi)
            ok = np.isfinite(c).all() and int(np.count_nonzero(a < lo)) >= 0
            x = 0.0
            for k in range(100):
                x += math.sin(k * 0.01) * 1.0001
            _ = (ok, x, c.tolist())
        times.append((time.perf_counter_ns() - t0) / reps / 1e3)
    return round(statistics.median(times), 2)


def at_least_one(v: str) -> int:
    """An argparse ``type``: an int of at least 1 (a count of repeats, steps)."""
    n = int(v)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def spread_mm(p_m) -> float:
    """How far a (N, 3) trace of positions [m] strays from its mean: RMS distance [mm]."""
    import numpy as np

    p = np.asarray(p_m, dtype=float)
    return float(np.sqrt(np.sum(p.var(axis=0)))) * 1e3
