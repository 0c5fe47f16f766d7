"""Deployment profiles: which node runs on which host, with which parameters.

A profile is ``deploy/profiles/<name>.toml``::

    robot = "umarm"                      # robot id: the key prefix umarm/<robot>/...
    arm = "../arms/umarm.toml"           # arm description, relative to this file
    extends = "wearable.toml"            # optional: a base profile this one overrides

    [hosts.onboard]
    router = "tcp/127.0.0.1:7447"        # loopback: this host's nodes and tools connect here
    router_config = "../zenoh/router-field.json5"
    listen = ["tls/0.0.0.0:7448"]        # endpoints facing other hosts: mutual TLS only
    connect = []                         # other hosts' routers (tls/onboard.local:7448)
    identity = "umarm-onboard"           # this host's certificate common name
    [hosts.onboard.tls]                  # relative to this file, or absolute
    ca = "/etc/umarm/tls/ca.pem"
    cert = "/etc/umarm/tls/umarm-onboard.pem"
    key = "/etc/umarm/tls/umarm-onboard-key.pem"
    [hosts.onboard.downsample]           # what leaves over TLS for watching, at most [Hz]
    "state/joints" = 20.0

    [access]                             # certificates of people, by common name
    operators = ["umarm-laptop"]         # may command (cmd/**, safety/**, mission/cmd, ik/solve)
    viewers = ["umarm-viewer"]           # may only watch

    [nodes.bridge]
    host = "onboard"
    [nodes.bridge.params]
    port = "serial:///dev/ttyUSB0?baud=115200"

Each node's ``params`` table is parsed by that node into its own frozen dataclass, so an
unknown or mistyped parameter names the profile file and the key.

Zenoh configs (:meth:`Profile.zenoh_config`): the profile's endpoints are *merged* into the
template's, never replace them. Nodes listen on loopback only, whatever their router does (a
profile that would expose a node is refused). A router with endpoints towards other hosts
gets mutual TLS from ``tls``, a wireless-grade lease (``link_lease_ms``: a lost link is seen
within it), access control (this host's loopback peers, the profile's other hosts and the
operators may do everything on ``umarm/<robot>/**``; viewers may only subscribe and receive;
anyone else nothing) and Zenoh's own downsampling of ``downsample`` keys on what leaves over
TLS (never a command or an E-stop: refused).

``extends``: the base is loaded first and this file's tables are merged over it (a table
merges key by key, anything else replaces). The base's own paths (``arm``, the hosts'
``router_config``, ``node_config`` and ``tls``) keep meaning what the base meant (they are
made absolute before the merge), and so do the base's node parameters written as relative
paths (a string that starts with ``./`` or ``../``, such as a calibration file); any other
relative path in a node parameter resolves against the profile being loaded.
"""

from __future__ import annotations

import ipaddress
import json
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import deploy_dir, in_range, load_toml, parse, resolve
from .errors import ConfigError

# Node kinds and the module whose ``main(ctx)`` runs them.
NODE_KINDS: dict[str, str] = {
    "sim": "nodes.sim.node",
    "bridge": "nodes.bridge.node",
    "estimator": "nodes.estimator.node",
    "controller": "nodes.controller.node",
    "ik": "nodes.ik.node",
    "mission": "nodes.mission.node",
    "power": "nodes.power.node",
    "imu": "nodes.imu.node",
    "ft": "nodes.ft.node",
    "viz": "viz.node",
    "probe": "nodes.probe",
}


@dataclass(frozen=True)
class TlsSpec:
    """``[hosts.<h>.tls]``: PEM files, relative to the profile or absolute (``umarm certs``)."""

    ca: str
    cert: str
    key: str


@dataclass(frozen=True)
class HostSpec:
    """``[hosts.<name>]``: where this host's router listens and whom it links to."""

    router: str = "tcp/127.0.0.1:7447"     # loopback: the host's own nodes and tools
    router_config: str = "../zenoh/router.json5"
    node_config: str = "../zenoh/node.json5"
    listen: tuple[str, ...] = ()            # further router endpoints, facing other hosts
    connect: tuple[str, ...] = ()           # other hosts' routers
    tls: TlsSpec | None = None
    identity: str = ""                      # certificate common name (default umarm-<host>)
    # A link to another host that carries nothing for this long is dead [ms]: 4 keep-alives a
    # lease, so a wireless hiccup under 3/4 of it passes and a cut is seen within it.
    link_lease_ms: int = field(default=800, metadata={"check": in_range(200, 60000)})
    downsample: dict[str, float] = field(default_factory=dict)   # key (relative) -> max Hz
    multicast_scouting: bool = False   # field profiles may turn it on; tests never do

    @property
    def cross_host(self) -> bool:
        return bool(self.listen or self.connect)


@dataclass(frozen=True)
class AccessSpec:
    """``[access]``: people's certificates by common name (hosts of the profile are trusted)."""

    operators: tuple[str, ...] = ()        # may command
    viewers: tuple[str, ...] = ()          # may only watch


@dataclass(frozen=True)
class NodeSpec:
    host: str = ""
    kind: str = ""
    module: str = ""             # override of the kind's module (tests, plug-ins)
    restart: bool = True
    enabled: bool = True
    params: dict[str, Any] = field(default_factory=dict)
    # Nodes of one host with the same ``process`` run in one OS process, on one Zenoh session,
    # each on its own thread (nodes/compose.py; docs/architecture.md says when). "": its own.
    process: str = ""


@dataclass(frozen=True)
class ProfileFile:
    robot: str
    arm: str
    hosts: dict[str, HostSpec]
    nodes: dict[str, NodeSpec]
    description: str = ""
    access: AccessSpec = field(default_factory=AccessSpec)
    extends: str = ""


@dataclass(frozen=True)
class Profile:
    name: str
    file: Path
    spec: ProfileFile

    @property
    def robot(self) -> str:
        return self.spec.robot

    @property
    def arm_path(self) -> Path:
        return resolve(self.file, self.spec.arm)

    def host(self, name: str | None = None) -> tuple[str, HostSpec]:
        """The host to run: ``name``, else the machine's hostname if listed, else the only one."""
        hosts = self.spec.hosts
        if name is not None:
            if name not in hosts:
                raise ConfigError(self.file, f"hosts.{name}",
                                  f"no such host; the profile has {sorted(hosts)}")
            return name, hosts[name]
        me = socket.gethostname()
        if me in hosts:
            return me, hosts[me]
        if len(hosts) == 1:
            return next(iter(hosts.items()))
        raise ConfigError(self.file, "hosts", f"several hosts ({sorted(hosts)}); pick one with --host")

    def nodes_on(self, host: str) -> dict[str, NodeSpec]:
        return {n: s for n, s in self.spec.nodes.items() if s.enabled and s.host == host}

    def node(self, name: str) -> NodeSpec:
        if name not in self.spec.nodes:
            raise ConfigError(self.file, f"nodes.{name}",
                              f"no such node; the profile has {sorted(self.spec.nodes)}")
        return self.spec.nodes[name]

    def processes_on(self, host: str) -> dict[str, list[str]]:
        """The OS processes of ``host``'s nodes: process name -> its nodes, in profile order
        (a node without ``process`` is a process of its own, named like it)."""
        out: dict[str, list[str]] = {}
        for n, s in self.nodes_on(host).items():
            out.setdefault(s.process or n, []).append(n)
        return out

    def module_of(self, name: str) -> str:
        spec = self.node(name)
        return spec.module or NODE_KINDS[spec.kind]

    def identity(self, host: str) -> str:
        """The certificate common name of ``host``'s router."""
        return self.spec.hosts[host].identity or f"umarm-{host}"

    def tls_paths(self, host: str) -> dict[str, Path]:
        """``ca``, ``cert``, ``key`` of ``host`` as absolute paths (empty without TLS)."""
        t = self.spec.hosts[host].tls
        if t is None:
            return {}
        return {k: resolve(self.file, getattr(t, k)) for k in ("ca", "cert", "key")}

    def zenoh_config(self, host: str, *, role: str = "node", listen: bool = True,
                     router_override: str | None = None) -> Any:
        """A ``zenoh.Config`` for a node (peer), a tool (client) or the router of ``host``.

        Multicast scouting is forced off unless the host's profile entry turns it on. Nodes
        listen on an ephemeral loopback port and connect to their host's router, so data
        between nodes on one host flows peer to peer; tools are clients of the router. The
        router's endpoints and its cross-host settings are described in the module doc.
        """
        import zenoh

        name, h = self.host(host)
        path = resolve(self.file, h.router_config if role == "router" else h.node_config)
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as e:  # zenoh raises ZError for unreadable or invalid json5
            why = str(e).split(" at /", 1)[0]              # no Rust source paths for a user
            raise ConfigError(path, None, f"not a valid Zenoh config: {why}") from e
        router = router_override or h.router
        if not is_loopback(router):
            raise ConfigError(self.file, f"hosts.{name}.router",
                              f"{router!r} is not a loopback endpoint: the host's own nodes and "
                              "tools connect there; endpoints for other hosts go in `listen`")
        current = json.loads(str(conf))
        if role == "router":
            conf.insert_json5("mode", '"router"')
            # The template's loopback endpoints give way to the profile's `router`; anything
            # else it listens on (a TLS listener) stays.
            kept = [e for e in _endpoints(current, "listen", "router") if not is_loopback(e)]
            conf.insert_json5("listen/endpoints", json.dumps(_merged([router], kept, list(h.listen))))
            conf.insert_json5("connect/endpoints", json.dumps(
                _merged(_endpoints(current, "connect", "router"), list(h.connect))))
            if h.cross_host:
                self._cross_host(conf, name, h)
        elif role == "client":
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", json.dumps([router]))
            conf.insert_json5("listen/endpoints", "[]")
        else:
            exposed = [e for e in _endpoints(current, "listen", "peer") if not is_loopback(e)]
            if exposed:
                raise ConfigError(path, "listen.endpoints",
                                  f"{exposed} would make a node reachable from outside this host; "
                                  "nodes listen on loopback only (the router faces other hosts)")
            conf.insert_json5("mode", '"peer"')
            conf.insert_json5("connect/endpoints", json.dumps([router]))
            conf.insert_json5("listen/endpoints", json.dumps([_ephemeral(router)] if listen else []))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(h.multicast_scouting)))
        return conf

    def _cross_host(self, conf: Any, name: str, h: HostSpec) -> None:
        """Mutual TLS, the lease, access control and downsampling of a router facing others."""
        if h.tls is None:
            raise ConfigError(self.file, f"hosts.{name}.tls",
                              "a router with endpoints towards other hosts needs [hosts."
                              f"{name}.tls] (ca, cert, key): the link is mutual TLS only")
        for k in ("listen", "connect"):
            plain = [e for e in getattr(h, k) if not e.startswith("tls/")]
            if plain:
                raise ConfigError(self.file, f"hosts.{name}.{k}",
                                  f"{plain}: links between hosts are tls/ endpoints only")
        tls = self.tls_paths(name)
        conf.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": str(tls["ca"]),
            "listen_certificate": str(tls["cert"]), "listen_private_key": str(tls["key"]),
            "connect_certificate": str(tls["cert"]), "connect_private_key": str(tls["key"]),
            "enable_mtls": True, "verify_name_on_connect": True}))
        conf.insert_json5("transport/link/tx/lease", str(h.link_lease_ms))
        conf.insert_json5("transport/link/tx/keep_alive", "4")
        conf.insert_json5("access_control", json.dumps(self.access_control(name)))
        if h.downsample:
            rules = []
            for k, hz in sorted(h.downsample.items()):
                if k.startswith(("cmd/", "safety/")) or k in ("mission/cmd", "ik/solve"):
                    raise ConfigError(self.file, f"hosts.{name}.downsample.{k}",
                                      "commands and the E-stop are never downsampled")
                if not hz > 0:
                    raise ConfigError(self.file, f"hosts.{name}.downsample.{k}", f"must be > 0 Hz, got {hz}")
                rules.append({"key_expr": f"umarm/{self.robot}/{k}", "freq": float(hz)})
            conf.insert_json5("downsampling", json.dumps([{
                "id": "watch", "link_protocols": ["tls"], "flows": ["egress"], "messages": ["put"],
                "rules": rules}]))

    def access_control(self, host: str) -> dict[str, Any]:
        """Zenoh ``access_control`` of ``host``'s router (see the module doc)."""
        everything = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                      "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
        keys = [f"umarm/{self.robot}/**"]
        others = [self.identity(n) for n in self.spec.hosts if n != host]
        acc = self.spec.access
        subjects = [{"id": "local", "interfaces": ["lo"]}]
        trusted = ["local"]
        for sid, cns in (("hosts", others), ("operators", list(acc.operators))):
            if cns:
                subjects.append({"id": sid, "cert_common_names": cns})
                trusted.append(sid)
        policies = [{"rules": ["all"], "subjects": trusted}]
        if acc.viewers:
            subjects.append({"id": "viewers", "cert_common_names": list(acc.viewers)})
            policies.append({"rules": ["watch-in", "watch-out"], "subjects": ["viewers"]})
        return {
            "enabled": True, "default_permission": "deny",
            "rules": [
                {"id": "all", "messages": everything, "flows": ["ingress", "egress"],
                 "permission": "allow", "key_exprs": keys},
                {"id": "watch-in", "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                                                "liveliness_query"],
                 "flows": ["ingress"], "permission": "allow", "key_exprs": keys},
                {"id": "watch-out", "messages": ["put", "delete", "reply", "liveliness_token"],
                 "flows": ["egress"], "permission": "allow", "key_exprs": keys},
            ],
            "subjects": subjects, "policies": policies,
        }


def is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``tcp/127.0.0.1:7447``) is on this host's loopback."""
    _, _, addr = endpoint.partition("/")
    addr = addr.split("#", 1)[0]
    host = addr.rsplit(":", 1)[0].strip("[]") if ":" in addr else addr
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _endpoints(conf: dict, section: str, mode: str) -> list[str]:
    """A template's endpoints for ``mode``: a plain list, or the list for that mode."""
    e = (conf.get(section) or {}).get("endpoints") or []
    if isinstance(e, dict):
        e = e.get(mode) or []
    return [str(x) for x in e]


def _merged(*lists: list[str]) -> list[str]:
    out: list[str] = []
    for x in (y for lst in lists for y in lst):
        if x not in out:
            out.append(x)
    return out


def _ephemeral(router: str) -> str:
    """Listen on the router's interface with an OS-chosen port."""
    proto, _, addr = router.partition("/")
    host = addr.rsplit(":", 1)[0] if ":" in addr else addr
    return f"{proto}/{host}:0"


# Besides messages, the simulator stands in for the arm's devices: the bus pty and the Motive
# stream (and, later, the onboard sensors) that these kinds open.
_DEVICE_USERS = {"sim": ("bridge", "estimator", "power", "imu", "ft")}


def dependents(kind: str, others: dict[str, str]) -> list[str]:
    """Names among ``others`` (node name -> kind) that cannot do their job without a node of
    ``kind``: they consume a message whose producer is ``kind`` (``schemas`` declares producer
    and consumers of every message) and that they need (``REQUIRED``), or a device the simulator
    provides."""
    from schemas.messages import Message

    consumers: set[str] = set(_DEVICE_USERS.get(kind, ()))
    for cls in _all_messages(Message):
        if cls.PRODUCER == kind and cls.REQUIRED:
            consumers |= set(cls.CONSUMERS)
    return sorted(n for n, k in others.items() if k in consumers and k != kind)


def _all_messages(base: type) -> list[type]:
    out = []
    for c in base.__subclasses__():
        out.append(c)
        out += _all_messages(c)
    return out


def profile_names(folder: Path | None = None) -> list[str]:
    """The profiles in the deploy folder (``deploy/profiles/*.toml``), by name."""
    d = folder or deploy_dir() / "profiles"
    return sorted(p.stem for p in d.glob("*.toml"))


def profile_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p.resolve()
    return deploy_dir() / "profiles" / f"{name_or_path}.toml"


def _merge_tables(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge_tables(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _absolute_paths(table: dict, file: Path) -> dict:
    """``table`` (a base profile) with its own relative paths made absolute, so they keep
    pointing where the base meant once an overlay elsewhere merges over it."""
    out = dict(table)
    if isinstance(out.get("arm"), str):
        out["arm"] = str(resolve(file, out["arm"]))
    hosts = {}
    for h, t in (out.get("hosts") or {}).items():
        if isinstance(t, dict):
            t = dict(t)
            for k in ("router_config", "node_config"):
                v = t.get(k, getattr(HostSpec, k))        # the default is relative to the base too
                if isinstance(v, str):
                    t[k] = str(resolve(file, v))
            if isinstance(t.get("tls"), dict):
                t["tls"] = {k: str(resolve(file, v)) if isinstance(v, str) else v
                            for k, v in t["tls"].items()}
        hosts[h] = t
    if hosts:
        out["hosts"] = hosts
    nodes = out.get("nodes")
    if isinstance(nodes, dict):
        out["nodes"] = {n: ({**t, "params": _absolute_param_paths(t["params"], file)}
                            if isinstance(t, dict) and isinstance(t.get("params"), dict) else t)
                        for n, t in nodes.items()}
    return out


def _absolute_param_paths(v: Any, file: Path) -> Any:
    """Node parameters with their explicit relative paths (``./``, ``../``) made absolute."""
    if isinstance(v, dict):
        return {k: _absolute_param_paths(x, file) for k, x in v.items()}
    if isinstance(v, list):
        return [_absolute_param_paths(x, file) for x in v]
    if isinstance(v, str) and v.startswith(("./", "../")):
        return str(resolve(file, v))
    return v


def _raw_profile(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    """The profile table with its ``extends`` chain merged in."""
    if path in seen:
        raise ConfigError(path, "extends", f"circular: {' -> '.join(map(str, (*seen, path)))}")
    table = load_toml(path)
    ext = table.get("extends", "")
    if not ext:
        return table
    if not isinstance(ext, str):
        raise ConfigError(path, "extends", "expected the path of a base profile")
    base_path = resolve(path, ext)
    if not base_path.exists():
        raise ConfigError(path, "extends", f"base profile {base_path} not found")
    base = _absolute_paths(_raw_profile(base_path, (*seen, path)), base_path)
    merged = _merge_tables(base, {k: v for k, v in table.items() if k != "extends"})
    merged["extends"] = ext
    return merged


def _check_processes(path: Path, nodes: dict[str, NodeSpec]) -> None:
    """A shared process is one host's, restarts as one, and is not named like another node."""
    groups: dict[str, list[str]] = {}
    for name, n in nodes.items():
        if n.process and n.enabled:
            groups.setdefault(n.process, []).append(name)
    for proc, members in groups.items():
        first = nodes[members[0]]
        for m in members[1:]:
            if nodes[m].host != first.host:
                raise ConfigError(path, f"nodes.{m}.process",
                                  f"process {proc!r} is on host {first.host!r} ({members[0]}); "
                                  f"{m} is on {nodes[m].host!r}: one process runs on one host")
            if nodes[m].restart != first.restart:
                raise ConfigError(path, f"nodes.{m}.restart",
                                  f"the nodes of process {proc!r} restart together: {m} has restart = "
                                  f"{str(nodes[m].restart).lower()}, {members[0]} "
                                  f"{str(first.restart).lower()}")
        if proc in nodes and proc not in members:
            raise ConfigError(path, f"nodes.{members[0]}.process",
                              f"process name {proc!r} is another node's name")


def load_profile(name_or_path: str | Path) -> Profile:
    path = profile_path(name_or_path)
    if not path.exists():
        if Path(name_or_path).suffix == ".toml" or "/" in str(name_or_path):
            raise ConfigError(path, None, "no such profile file")
        names = profile_names(path.parent)
        raise ConfigError(path, None, f"no profile {str(name_or_path)!r}; the profiles in "
                          f"{path.parent} are: {', '.join(names) or '(none)'}")
    spec = parse(ProfileFile, _raw_profile(path), file=path)
    from schemas.keys import check_id

    try:
        check_id("robot id", spec.robot)
    except ValueError as e:
        raise ConfigError(path, "robot", str(e)) from e
    if not spec.hosts:
        raise ConfigError(path, "hosts", "at least one host is needed")
    fixed: dict[str, NodeSpec] = {}
    for name, n in spec.nodes.items():
        try:
            check_id("node name", name)
        except ValueError as e:
            raise ConfigError(path, f"nodes.{name}", str(e)) from e
        kind = n.kind or name
        if not n.module and kind not in NODE_KINDS:
            raise ConfigError(path, f"nodes.{name}.kind",
                              f"unknown node kind {kind!r}; known: {sorted(NODE_KINDS)}")
        host = n.host or (next(iter(spec.hosts)) if len(spec.hosts) == 1 else "")
        if host not in spec.hosts:
            raise ConfigError(path, f"nodes.{name}.host",
                              f"{n.host!r} is not one of the profile's hosts {sorted(spec.hosts)}")
        if n.process:
            try:
                check_id("process name", n.process)
            except ValueError as e:
                raise ConfigError(path, f"nodes.{name}.process", str(e)) from e
        fixed[name] = NodeSpec(host=host, kind=kind, module=n.module, restart=n.restart,
                               enabled=n.enabled, params=n.params, process=n.process)
    _check_processes(path, fixed)
    spec = ProfileFile(robot=spec.robot, arm=spec.arm, hosts=spec.hosts, nodes=fixed,
                       description=spec.description, access=spec.access, extends=spec.extends)
    arm = resolve(path, spec.arm)
    if not arm.exists():
        raise ConfigError(path, "arm", f"arm description {arm} not found")
    for name in spec.hosts:
        try:
            check_id("host name", name)
        except ValueError as e:
            raise ConfigError(path, f"hosts.{name}", str(e)) from e
    return Profile(name=path.stem, file=path, spec=spec)
