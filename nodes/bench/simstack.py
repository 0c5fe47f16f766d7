"""A complete simulated system on free loopback ports, for tests and benchmarks.

``SimStack(overrides)`` writes a profile like ``deploy/profiles/sim.toml`` into a temporary
folder (``source="hall"``: no Motive; the estimator reads the simulator's encoder hub with the
shipped sim calibration) — its own router port, Motive ports, bus pty link and robot id, so several can run at
once and none touches the shipped profile's ports — starts it through the launcher (real
processes), and opens a Zenoh client session for the caller to watch and command it.
"""

from __future__ import annotations

import itertools
import socket
import tempfile
import threading
from pathlib import Path
from typing import Any

from schemas import Codec, Health, SchemaError
from schemas.keys import key

from ..arm.description import load_arm
from ..config import deploy_dir, load_toml
from ..launch import Launcher
from ..profile import load_profile
from .common import free_port, merge, to_toml, wait_for


def process_overrides(groups: dict[str, tuple[str, ...]]) -> dict:
    """Profile overrides putting each group's nodes in one process (``process = NAME``:
    nodes/compose.py); ``{}`` leaves one process per node."""
    return {n: {"process": proc} for proc, members in groups.items() for n in members}


class SimStack:
    """The sim profile on fresh ports; ``with SimStack(...) as s:`` starts and stops it."""

    def __init__(self, overrides: dict | None = None, *, robot: str = "stack",
                 only: list[str] | None = None, drop: tuple[str, ...] = ("talker", "echo"),
                 log_path: Path | None = None, base_profile: Path | None = None,
                 source: str = "mocap", bus_url: str = "pty://{bus_link}?baud=115200") -> None:
        """``bus_url``: the bridge's port, ``{bus_link}`` the simulator's pty (e.g.
        ``blepty://{bus_link}?chunk=20&throughput_Bps=2000``: the BLE transport)."""
        self.tmp = Path(tempfile.mkdtemp(prefix="umarm-stack-"))
        base = load_toml(base_profile or deploy_dir() / "profiles" / "sim.toml")
        self.router_port = free_port()
        self.motive_cmd = free_port(socket.SOCK_DGRAM)
        self.motive_data = free_port(socket.SOCK_DGRAM)
        self.bus_link = str(self.tmp / "bus")
        prof = {
            "robot": robot,
            "arm": str(deploy_dir() / "arms" / "umarm.toml"),
            "hosts": {"local": {"router": f"tcp/127.0.0.1:{self.router_port}",
                                "router_config": str(deploy_dir() / "zenoh" / "router.json5"),
                                "node_config": str(deploy_dir() / "zenoh" / "node.json5")}},
            "nodes": {n: v for n, v in base["nodes"].items() if n not in drop},
        }
        ports = {
            "sim": {"params": {"bus_link": self.bus_link, "i2c_socket": str(self.tmp / "i2c"),
                               "motive": {"command_port": self.motive_cmd, "data_port": self.motive_data}}},
            "power": {"params": {"device": f"unix://{self.tmp / 'i2c'}"}},
            "estimator": {"params": {"natnet": {"command_port": self.motive_cmd,
                                                "data_port": self.motive_data}}},
            # the exhaust wait of the stop sequence (ex0 -> ss0) 0.3 s instead of the lab's 3 s:
            # a simulated arm has no air to let out, and every stack's exit waits for it
            "bridge": {"params": {"port": bus_url.format(bus_link=self.bus_link),
                                  "safety": {"stop_delays_s": [0.2, 0.3]}}},
            "mission": {"params": {"results_dir": str(self.tmp / "results")}},
        }
        if source == "hall":
            hub = str(self.tmp / "hub")
            ports["sim"]["params"].update({"motive_enabled": False, "hub_link": hub})
            ports["estimator"] = {"params": {"source": "hall", "hall": {
                "readout": "hub", "hub": {"port": hub},
                "calibration": str(deploy_dir() / "calibration" / "sim-encoders.toml")}}}
        elif source != "mocap":
            raise ValueError(f"source must be 'mocap' or 'hall', got {source!r}")
        self.source = source
        prof["nodes"] = merge(prof["nodes"], {k: v for k, v in ports.items() if k in prof["nodes"]})
        prof = merge(prof, {"nodes": (overrides or {}).get("nodes", {})})
        if "imu" in prof["nodes"]:            # the base IMU sits on the power board's bus
            imu = {"imu": {"params": {"device": f"unix://{self.tmp / 'i2c'}"}}}
            prof["nodes"] = merge(prof["nodes"], imu)
        self.profile_path = self.tmp / "profile.toml"
        self.profile_path.write_text(to_toml(prof))
        self.profile = load_profile(self.profile_path)
        self.robot = robot
        self.arm = load_arm(self.profile.arm_path)
        self.codec = Codec(self.arm.dims)
        self.log_path = log_path or self.tmp / "nodes.log"
        self._log = None
        self.only = only
        self.launcher: Launcher | None = None
        self.session: Any = None
        self.health: dict[str, Health] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> SimStack:
        import zenoh

        self._log = self.log_path.open("w")
        self.launcher = Launcher(self.profile, out=self._log, only=self.only)
        self.launcher.start()
        self._thread = threading.Thread(target=self._supervise, daemon=True)
        self._thread.start()
        self.session = zenoh.open(self.profile.zenoh_config("local", role="client"))
        self.subscribe(Health, self._on_health, node="*")
        return self

    def _supervise(self) -> None:
        while not self._stop.wait(0.02):
            self.launcher.supervise_once()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.launcher is not None:
            self.launcher.stop()
        if self._log is not None:
            self._log.close()

    def __enter__(self) -> SimStack:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- helpers -----------------------------------------------------------------------------
    def key(self, cls_or_rel, **names: str) -> str:
        return key(self.robot, cls_or_rel, **names)

    def subscribe(self, cls, fn, **names: str):
        def cb(sample) -> None:
            try:
                m = self.codec.decode(cls, sample.payload.to_bytes())
            except SchemaError:
                return
            fn(m)
        return self.session.declare_subscriber(self.key(cls, **names), cb)

    def publisher(self, cls):
        pub = self.session.declare_publisher(self.key(cls), express=True)
        seq = itertools.count(1)

        def put(msg) -> None:
            pub.put(self.codec.encode(msg, seq=next(seq)))
        return put

    def fault(self, **req) -> dict:
        """Ask the simulator for one of its faults (``sim/fault``: nodes/sim/node.py's
        ``Sim.fault``); returns its answer, raises RuntimeError when it refuses or is silent."""
        import json

        replies = list(self.session.get(self.key("sim/fault"), payload=json.dumps(req).encode(), timeout=5.0))
        if not replies or replies[0].ok is None:
            raise RuntimeError(f"sim/fault {req}: no answer (node log: {self.log_path})")
        ans = json.loads(replies[0].ok.payload.to_bytes())
        if not ans.get("ok"):
            raise RuntimeError(f"sim/fault {req}: {ans.get('error')}")
        return ans

    def _on_health(self, h: Health) -> None:
        self.health[h.node] = h

    def wait_for(self, pred, timeout_s: float, what: str) -> None:
        wait_for(pred, timeout_s, f"{what} (node log: {self.log_path})")

    def wait_nodes(self, names: list[str], timeout_s: float = 30.0) -> None:
        self.wait_for(lambda: all(n in self.health for n in names), timeout_s,
                      f"nodes {names} did not report health")

    def log_tail(self, n: int = 40) -> str:
        try:
            return "".join(self.log_path.read_text().splitlines(True)[-n:])
        except OSError:
            return ""
