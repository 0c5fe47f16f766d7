"""The ``umarm`` command: run, watch and command the arm's nodes (``umarm --help`` lists them).

Every command is a subcommand; ``umarm <command> --help`` tells its options.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from . import __version__
from .config import DEPLOY_ENV
from .errors import ConfigError, UmarmError

BENCHES: dict[str, str] = {
    "transport": "nodes.bench.transport",
    "ik": "nodes.bench.ik",
    "sim": "nodes.bench.sim",
    "bus": "nodes.bench.bus",
    "estimator": "nodes.bench.estimator",
    "control": "nodes.bench.control",
    "endurance": "nodes.bench.endurance",
    "faults": "nodes.bench.faults",
    "wearable": "nodes.bench.wearable",
    "inchworm": "nodes.bench.inchworm",
    "compliance": "nodes.bench.compliance",
    "cpu": "nodes.bench.cpu",
    "wand": "nodes.bench.wand",
    "bag": "nodes.bench.bag",
    "floor": "nodes.bench.floor",
    "valves": "nodes.bench.valves",
}


def _profile_args(p: argparse.ArgumentParser, required: bool = False) -> None:
    p.add_argument("--profile", default=None if required else "sim", required=required,
                   help="profile name in deploy/profiles/ or a path to a .toml (default: sim)")
    p.add_argument("--host", default=None, help="host of the profile (default: this machine's)")
    p.add_argument("--router", default=None,
                   help="override the host's router endpoint, e.g. tcp/127.0.0.1:7450")


def _profiles_epilog() -> str:
    from .config import deploy_dir
    from .profile import load_profile, profile_names

    try:
        d = deploy_dir() / "profiles"
    except ConfigError as e:
        return f"profiles: {e}"
    rows = []
    for name in profile_names(d):
        try:
            desc = load_profile(name).spec.description
        except ConfigError as e:
            desc = f"(invalid: {e.reason})"
        rows.append(f"  {name:<12} {desc}")
    return f"profiles in {d}:\n" + ("\n".join(rows) if rows else "  (none)")


class _Parser(argparse.ArgumentParser):
    """Plain-text help: the description and epilog as written, one line a command."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        kw.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*a, **kw)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="umarm", description="umarm: run, watch and command UMArm, a pneumatic "
                 "rigid-soft arm, real or simulated.",
                 epilog="Start here: `umarm demo` (the simulated arm doing a mission); "
                        "`umarm up sim` then `umarm topic list` in a second terminal.")
    ap.add_argument("--version", action="version", version=f"umarm {__version__}")
    ap.add_argument("--log", default=None, help="log level (DEBUG, INFO, WARNING)")
    ap.add_argument("--deploy-dir", default=None, metavar="DIR",
                    help="the deploy folder (arms/, profiles/, zenoh/, missions/); default: "
                         "$UMARM_DEPLOY, else the one installed with umarm")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="<command>",
                            parser_class=_Parser, title="commands")

    p = sub.add_parser("up", help="start a host's router and nodes from a profile",
                       description="Start this host's Zenoh router and its nodes from a profile; "
                                   "restart crashed nodes; Ctrl-C stops everything.",
                       epilog=_profiles_epilog())
    p.add_argument("profile", help="profile name (deploy/profiles/<name>.toml) or path")
    p.add_argument("--host", default=None)
    p.add_argument("--router", default=None, help="override the router endpoint")
    p.add_argument("--only", nargs="*", default=None, help="start only these nodes")
    p.add_argument("--check", action="store_true",
                   help="check the profile (every host, node, parameter, file and certificate) and exit")

    p = sub.add_parser("run", help="run one node in the foreground")
    p.add_argument("node", help="node name in the profile")
    _profile_args(p)

    p = sub.add_parser("compose", help="run a shared process's nodes (profile `process = NAME`) in "
                                        "the foreground, one thread each")
    p.add_argument("process", help="process name in the profile")
    p.add_argument("--only", nargs="*", default=None, help="only these of its nodes")
    _profile_args(p)

    p = sub.add_parser("router", help="run this host's Zenoh router")
    _profile_args(p)

    p = sub.add_parser("topic", help="inspect traffic")
    tsub = p.add_subparsers(dest="topic_cmd", required=True)
    t = tsub.add_parser("list", help="keys seen, with message type and rate")
    t.add_argument("--duration", type=float, default=2.0, help="listen this long [s]")
    _profile_args(t)
    t = tsub.add_parser("echo", help="print decoded messages")
    t.add_argument("key", help="key relative to umarm/<robot>/ (e.g. state/joints) or full")
    t.add_argument("-n", "--count", type=int, default=0, help="stop after N messages")
    t.add_argument("--duration", type=float, default=0.0, help="stop after this long [s]")
    _profile_args(t)
    t = tsub.add_parser("pub", help="publish one message, validated by the codec (refused with its error)")
    t.add_argument("key", help="key relative to umarm/<robot>/ (e.g. cmd/stiffness)")
    t.add_argument("value", help='the fields: JSON (\'{"p_antg_kpa": [80, ...]}\') or name=value pairs')
    t.add_argument("-n", "--count", type=int, default=1, help="publish it N times")
    t.add_argument("--rate", type=float, default=10.0, help="... this often [Hz]")
    _profile_args(t)
    t = tsub.add_parser("info", help="a key's message, fields, publisher and subscribers")
    t.add_argument("key")
    t.add_argument("--duration", type=float, default=1.0, help="measure its rate this long [s]")
    _profile_args(t)
    t = tsub.add_parser("hz", help="message rate of a key")
    t.add_argument("key")
    t.add_argument("--duration", type=float, default=0.0, help="stop after this long [s]")
    _profile_args(t)

    p = sub.add_parser("nodes", help="running nodes (liveliness) and their health")
    p.add_argument("--wait", type=float, default=1.5, help="listen for health this long [s]")
    p.add_argument("--json", action="store_true")
    _profile_args(p)

    p = sub.add_parser("estop", help="engage (default) or reset the latched E-stop, confirmed by the bridge",
                       description="Engage (default) or reset the bridge's latched E-stop and wait for "
                                   "the bridge to confirm; exit 1, loudly, if it does not within --timeout.")
    p.add_argument("--reset", action="store_true")
    p.add_argument("--reason", default="operator (umarm estop)")
    p.add_argument("--timeout", type=float, default=0.5, help="wait this long for the bridge [s]")
    _profile_args(p)

    p = sub.add_parser("bench", help="benchmarks; print one JSON object")
    p.add_argument("name", choices=sorted(BENCHES))
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options of the benchmark")

    p = sub.add_parser("demo", help="the simulated arm doing a mission (the README's first command)")
    p.add_argument("--headless", action="store_true", help="no viewer")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this long [s] (0: mission end)")
    p.add_argument("--save", default=None, help="save the rerun recording to this .rrd")
    p.add_argument("--profile", default="sim")
    p.add_argument("--router", default=None)
    p.add_argument("--mission", default="demo", help="mission file or name (default: demo)")

    _extra_commands(sub)
    return ap


def _extra_commands(sub: Any) -> None:
    """Commands whose modules arrive with later services (mission, calibration)."""
    for mod in ("nodes.mission.cli", "nodes.estimator.cli", "nodes.certs", "nodes.doctor", "nodes.bag.cli",
                "nodes.param_cli", "nodes.dataset", "nodes.jog"):
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod and not mod.startswith(str(e.name)):
                raise
            continue
        m.add_commands(sub)


def main(argv: list[str] | None = None) -> int:
    from .launch import die_with_parent

    die_with_parent()
    argv = sys.argv[1:] if argv is None else argv
    # --deploy-dir before parsing: `up --help` lists the profiles of that folder.
    for i, a in enumerate(argv):
        if a == "--deploy-dir" and i + 1 < len(argv):
            os.environ[DEPLOY_ENV] = str(Path(argv[i + 1]).expanduser().resolve())
        elif a.startswith("--deploy-dir="):
            os.environ[DEPLOY_ENV] = str(Path(a.split("=", 1)[1]).expanduser().resolve())
    args = build_parser().parse_args(argv)
    from .runtime import setup_logging

    setup_logging(args.log)
    try:
        return int(_dispatch(args) or 0)
    except ConfigError as e:
        print(f"umarm: {e}", file=sys.stderr)
        return 2
    except UmarmError as e:
        print(f"umarm: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


def _dispatch(args: argparse.Namespace) -> int:
    if args.cmd == "up":
        if args.check:
            return check_command(args.profile, args.host)
        from .launch import up

        return up(args.profile, args.host, args.router, args.only)
    if args.cmd == "run":
        return run_node(args.node, args.profile, args.host, args.router)
    if args.cmd == "compose":
        from .compose import run_process

        return run_process(args.profile, args.process, args.host, args.router, args.only)
    if args.cmd == "router":
        return run_router(args.profile, args.host, args.router)
    if args.cmd == "topic":
        from . import introspect

        return introspect.topic(args)
    if args.cmd == "nodes":
        from . import introspect

        return introspect.nodes(args)
    if args.cmd == "estop":
        from . import introspect

        return introspect.estop(args)
    if args.cmd == "bench":
        return run_bench(args.name, args.rest)
    if args.cmd == "demo":
        from . import demo

        return demo.main(args)
    if hasattr(args, "func"):
        return args.func(args)
    raise SystemExit(f"unknown command {args.cmd}")


def check_command(profile: str, host: str | None) -> int:
    from .check import check_profile
    from .profile import load_profile

    prof = load_profile(profile)
    findings = check_profile(prof, [host] if host else None)
    for f in findings:
        print(f.line())
    fails = sum(f.level == "fail" for f in findings)
    warns = sum(f.level == "warn" for f in findings)
    print(f"{prof.file}: {len(findings)} checks, {fails} failed, {warns} warnings"
          + (f" (files checked for host {host} only)" if host else ""))
    return 1 if fails else 0


def run_node(name: str, profile: str, host: str | None, router: str | None) -> int:
    from .runtime import NodeContext

    ctx = NodeContext.from_profile(profile, name, host, router)
    module = importlib.import_module(ctx.profile.module_of(name))
    return int(module.main(ctx) or 0)


def run_router(profile: str, host: str | None, router: str | None) -> int:
    """This host's router; answers ``umarm/<robot>/router/<host>`` with its pid and the
    launcher's nonce (from the launcher, in the environment) so the launcher knows it is ours."""
    import threading

    import zenoh

    from schemas.keys import router_key

    from .launch import NONCE_ENV
    from .profile import load_profile
    from .signals import on_stop_signals

    prof = load_profile(profile)
    host_name, spec = prof.host(host)
    endpoint = router or spec.router
    conf = prof.zenoh_config(host_name, role="router", router_override=router)
    stop = threading.Event()
    on_stop_signals(lambda _sig: stop.set())     # not in the handler: nodes/signals.py
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        why = str(e).split(" at /", 1)[0]          # no Rust source paths for a user
        hint = ("the port is taken (another `umarm up`, or another program: ss -ltnp); pick "
                "another with --router" if "in use" in why else "check the profile's router "
                "endpoint and the host's router_config")
        print(f"umarm router: cannot start on {endpoint}: {why}; {hint}", file=sys.stderr, flush=True)
        return 3
    me = json.dumps({"pid": os.getpid(), "nonce": os.environ.get(NONCE_ENV, ""), "host": host_name,
                     "zid": str(session.zid())}).encode()
    peers = [h for h in prof.spec.hosts if h != host_name]
    with session:
        q = session.declare_queryable(router_key(prof.robot, host_name))
        link = None
        if peers:
            from schemas import Codec

            from .arm.description import load_arm
            from .link import LinkMonitor

            link = LinkMonitor(session, prof.robot, host_name, peers, Codec(load_arm(prof.arm_path).dims))
        print(f"router {session.zid()} of host {host_name} on {endpoint}"
              + (f"; linked to {', '.join(peers)}" if peers else ""), flush=True)
        try:
            while not stop.is_set():
                while (query := q.try_recv()) is not None:
                    query.reply(query.key_expr, me)
                    query.drop()
                if link is not None:
                    link.poll()
                stop.wait(0.005 if link is not None else 0.02)
        finally:
            if link is not None:
                link.close()
    return 0


def run_bench(name: str, rest: list[str]) -> int:
    module = importlib.import_module(BENCHES[name])
    p = argparse.ArgumentParser(prog=f"umarm bench {name}")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    module.add_arguments(p)
    args = p.parse_args(rest)
    t0 = time.monotonic()
    result = module.run(args)
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
        print(f"({time.monotonic() - t0:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
