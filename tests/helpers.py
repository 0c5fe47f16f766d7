"""What many tests share: the checkout's root, free loopback ports, waiting on a condition,
and one-host profiles on fresh ports. (Fakes of devices live in ``tests/fakes/``.)"""

from __future__ import annotations

from functools import partial
from pathlib import Path

from nodes.bench import common

REPO = Path(__file__).resolve().parent.parent
free_port = common.free_port
wait_for = partial(common.wait_for, period_s=0.001)   # tests poll fine-grained


def write_profile(tmp: Path, nodes_toml: str, *, robot: str = "t",
                  port: int | None = None) -> tuple[Path, str]:
    """A one-host profile on a fresh loopback port; returns (path, router endpoint)."""
    port = port or free_port()
    router = f"tcp/127.0.0.1:{port}"
    deploy = REPO / "deploy"
    text = f'''
robot = "{robot}"
arm = "{deploy / 'arms' / 'umarm.toml'}"
[hosts.local]
router = "{router}"
router_config = "{deploy / 'zenoh' / 'router.json5'}"
node_config = "{deploy / 'zenoh' / 'node.json5'}"
''' + nodes_toml
    path = tmp / f"profile_{port}.toml"
    path.write_text(text)
    return path, router


def loopback_peer(listen: str = "", connect: str = ""):
    """A Zenoh peer session on loopback endpoints only, multicast scouting off."""
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    conf.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    return zenoh.open(conf)
