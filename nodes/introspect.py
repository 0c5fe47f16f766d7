"""``umarm topic``, ``umarm nodes``, ``umarm estop``: look at and poke a running system.

These tools open a Zenoh client session to the host's router (from the profile) and decode
every umarm message they see with the arm's dimensions.
"""

from __future__ import annotations

import argparse
import json
import queue
import re
import secrets
import shlex
import sys
import time
from collections import defaultdict, deque
from typing import Any

import numpy as np

from schemas import BusStatus, Codec, EStop, Health, SchemaError
from schemas.keys import all_keys, key, liveliness_all, robot_prefix
from schemas.messages import ALL_MESSAGES

from .arm.description import load_arm
from .profile import Profile, load_profile


class Tool:
    """A client session with the profile's robot prefix and codec."""

    def __init__(self, args: argparse.Namespace) -> None:
        import zenoh

        self.profile: Profile = load_profile(args.profile)
        self.host, self.host_spec = self.profile.host(args.host)
        self.robot = self.profile.robot
        self.codec = Codec(load_arm(self.profile.arm_path).dims)
        conf = self.profile.zenoh_config(self.host, role="client", router_override=args.router)
        try:
            self.session = zenoh.open(conf)
        except Exception as e:  # zenoh.ZError: no router to connect to
            router = args.router or self.host_spec.router
            why = str(e).split(" at /", 1)[0]      # no Rust source paths for a user
            raise SystemExit(f"umarm: cannot reach the router of host {self.host} at {router} "
                             f"({why}). Is `umarm up {self.profile.name}` running?") from e

    def full_key(self, k: str) -> str:
        return k if k.startswith("umarm/") else f"{robot_prefix(self.robot)}/{k}"

    def close(self) -> None:
        self.session.close()


def _fmt(v: Any) -> str:
    if isinstance(v, np.ndarray):
        if v.dtype.kind == "f":
            return "[" + " ".join(f"{x:.4g}" for x in v) + "]"
        return "[" + " ".join(str(x) for x in v.tolist()) + "]"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def format_message(k: str, msg: Any, t_rx_ns: int) -> str:
    from dataclasses import fields

    lat_ms = (t_rx_ns - msg.t_sent_ns) / 1e6 if msg.t_sent_ns else float("nan")
    lines = [f"--- {k}  {type(msg).__name__} seq={msg.seq} latency={lat_ms:.2f} ms"]
    for fl in fields(msg):
        if fl.name in ("seq", "t_sent_ns"):
            continue
        lines.append(f"  {fl.name}: {_fmt(getattr(msg, fl.name))}")
    return "\n".join(lines)


def _listen(tool: Tool, keyexpr: str) -> tuple[Any, queue.SimpleQueue]:
    q: queue.SimpleQueue = queue.SimpleQueue()
    sub = tool.session.declare_subscriber(
        keyexpr, lambda s: q.put((str(s.key_expr), s.payload.to_bytes(), time.time_ns())))
    return sub, q


def topic(args: argparse.Namespace) -> int:
    if args.topic_cmd == "pub":           # refuse a bad message before touching the network
        try:
            cls = message_for_key(args.key)
            fields = parse_fields(args.value)
        except ValueError as e:
            print(f"umarm topic pub: refused: {e}", file=sys.stderr)
            return 2
    tool = Tool(args)
    try:
        if args.topic_cmd == "list":
            return _topic_list(tool, args.duration)
        if args.topic_cmd == "echo":
            return _topic_echo(tool, tool.full_key(args.key), args.count, args.duration)
        if args.topic_cmd == "pub":
            return _topic_pub(tool, args.key, cls, fields, args.count, args.rate)
        if args.topic_cmd == "info":
            return _topic_info(tool, args.key, args.duration)
        return _topic_hz(tool, tool.full_key(args.key), args.duration)
    finally:
        tool.close()


# --- keys and their messages ----------------------------------------------------------------------

def _key_pattern(k: str) -> re.Pattern:
    return re.compile("^" + re.sub(r"\\\{[a-z_]+\\\}", "[^/]+", re.escape(k)) + "$")


def message_for_key(rel_key: str) -> type:
    """The message class published on ``rel_key`` (relative to the robot), or ValueError."""
    rel = rel_key.split("/", 2)[2] if rel_key.startswith("umarm/") else rel_key
    found = [c for c in ALL_MESSAGES if c.KEY and _key_pattern(c.KEY).match(rel)]
    if not found:
        known = sorted({c.KEY for c in ALL_MESSAGES if c.KEY})
        raise ValueError(f"no umarm message is published on {rel!r}; the keys are: {', '.join(known)}")
    if len(found) > 1:
        raise ValueError(f"{rel!r} carries {', '.join(c.__name__ for c in found)} (a query, not a topic)")
    return found[0]


def parse_fields(text: str) -> dict[str, Any]:
    """A message's fields from JSON (``'{"p_antg_kpa": 80}'``) or ``name=value`` pairs whose
    values are JSON (``gain=0.5 source=\"sim\"``; a bare word is a string)."""
    text = text.strip()
    if text.startswith("{"):
        try:
            v = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"not valid JSON: {e}") from e
        if not isinstance(v, dict):
            raise ValueError("expected a JSON object of fields")
        return v
    out: dict[str, Any] = {}
    for part in shlex.split(text):
        name, eq, val = part.partition("=")
        if not eq or not name:
            raise ValueError(f"expected name=value or a JSON object, got {part!r}")
        try:
            out[name] = json.loads(val)
        except json.JSONDecodeError:
            out[name] = val
    return out


def build_message(cls: type, fields: dict[str, Any]):
    """``cls(**fields)`` stamped now, or ValueError naming the fields that are wrong."""
    from schemas.fields import specs

    names = set(specs(cls)) - {"seq", "t_meas_ns", "t_sent_ns", "host"}
    unknown = sorted(set(fields) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no field {', '.join(unknown)}; "
                         f"its fields: {', '.join(sorted(names))}")
    sp = specs(cls)

    def value(k: str, v: Any) -> Any:
        # a JSON list of numbers for a float array: numpy, as the codec's producers give it
        if sp[k].kind == "floats" and isinstance(v, list) and all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in v):
            return np.asarray(v, dtype=float)
        return v

    kw = {k: value(k, v) for k, v in fields.items()}
    try:
        return cls(**kw, t_meas_ns=time.time_ns())
    except TypeError as e:
        missing = sorted(n for n in names if n not in fields)
        raise ValueError(f"{cls.__name__} needs {', '.join(missing)} ({e})") from e


def _topic_pub(tool: Tool, rel_key: str, cls: type, fields: dict[str, Any], count: int, rate: float) -> int:
    try:
        msg = build_message(cls, fields)
        tool.codec.encode(msg, seq=1)                      # the codec's checks, before any put
    except (ValueError, SchemaError) as e:
        print(f"umarm topic pub: refused: {e}", file=sys.stderr)
        return 2
    k = tool.full_key(rel_key)
    pub = tool.session.declare_publisher(k)
    try:
        deadline = time.monotonic() + 1.0                 # let the subscribers' interest arrive
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        if not pub.matching_status.matching:
            print(f"umarm topic pub: nothing subscribes to {k} (sent anyway)", file=sys.stderr)
        for i in range(max(1, count)):
            pub.put(tool.codec.encode(msg, seq=i + 1))
            if i + 1 < count:
                time.sleep(1.0 / rate)
    finally:
        pub.undeclare()
    print(f"published {max(1, count)} {cls.__name__} on {k}")
    return 0


def alive_nodes(tool: Tool) -> set[str]:
    """The names of the robot's nodes with a liveliness token (asked, 2 s)."""
    prefix = f"{robot_prefix(tool.robot)}/alive/"
    return {str(r.ok.key_expr)[len(prefix):] for r in
            tool.session.liveliness().get(liveliness_all(tool.robot), timeout=2.0) if r.ok is not None}


def _topic_info(tool: Tool, rel_key: str, duration: float) -> int:
    from schemas.fields import specs

    try:
        cls = message_for_key(rel_key)
    except ValueError as e:
        print(f"umarm topic info: {e}", file=sys.stderr)
        return 2
    alive = alive_nodes(tool)
    sub, q = _listen(tool, tool.full_key(rel_key))
    n = 0
    deadline = time.monotonic() + duration
    while (left := deadline - time.monotonic()) > 0:
        try:
            q.get(timeout=left)
            n += 1
        except queue.Empty:
            break
    sub.undeclare()
    doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
    print(f"{tool.full_key(rel_key)}: {cls.__name__} (schema v{cls.VERSION}) - {doc}")
    print(f"  declared rate: {cls.RATE or '-'}; seen: {n / duration:.1f} Hz over {duration:.1f} s")
    prod = cls.PRODUCER or "-"
    state = "" if prod == "-" else " (alive)" if prod in alive else " (not running)"
    print(f"  publisher:   {prod}{state}")
    cons = ", ".join(f"{c}{'' if c in alive else ' (not running)'}" for c in cls.CONSUMERS) or "-"
    print(f"  subscribers: {cons}")
    print("  fields:")
    for name, spec in specs(cls).items():
        ln = f"[{spec.describe_length()}]" if spec.length is not None else ""
        unit = f" [{spec.unit}]" if spec.unit else ""
        print(f"    {name:<18} {spec.kind}{ln}{unit}  {spec.doc}")
    return 0


def _topic_list(tool: Tool, duration: float) -> int:
    alive = alive_nodes(tool)
    sub, q = _listen(tool, all_keys(tool.robot))
    seen: dict[str, list] = defaultdict(lambda: [0, "?", 0])
    deadline = time.monotonic() + duration
    while (left := deadline - time.monotonic()) > 0:
        try:
            k, payload, _ = q.get(timeout=left)
        except queue.Empty:
            break
        e = seen[k]
        e[0] += 1
        e[1] = tool.codec.peek_name(payload) or "(not a umarm message)"
        e[2] += len(payload)
    sub.undeclare()
    prefix = robot_prefix(tool.robot) + "/"
    # the declared keys too (schemas/): silent ones with who should publish them, and whether
    # that node is running (liveliness); a key with a {name} shows as seen, or as its pattern
    rows: dict[str, tuple[str, str, str]] = {}
    for k, (n, name, nbytes) in seen.items():
        rows[k] = (name, f"{n / duration:8.1f} Hz  {nbytes / max(n, 1):6.0f} B", "")
    for cls in ALL_MESSAGES:
        if not cls.KEY or cls.KEY == "ik/solve":
            continue
        pat = _key_pattern(cls.KEY)
        if any(pat.match(k[len(prefix):]) for k in seen):
            continue
        prod = cls.PRODUCER or "-"
        state = "running" if prod in alive else "not running"
        rows[prefix + cls.KEY] = (cls.__name__, f"{'silent':>11}{'':9}", f"publisher {prod} ({state})")
    if not rows:
        print(f"no traffic under {all_keys(tool.robot)} in {duration:.1f} s")
        return 1
    width = max(len(k) for k in rows)
    for k in sorted(rows):
        name, rate, note = rows[k]
        print(f"{k:<{width}}  {name:<18} {rate}  {note}".rstrip())
    print(f"nodes alive: {', '.join(sorted(alive)) or 'none'}")
    return 0 if seen else 1


def _topic_echo(tool: Tool, keyexpr: str, count: int, duration: float) -> int:
    sub, q = _listen(tool, keyexpr)
    n = 0
    deadline = time.monotonic() + duration if duration > 0 else float("inf")
    try:
        while time.monotonic() < deadline and (count == 0 or n < count):
            try:
                k, payload, t_rx = q.get(timeout=min(0.5, max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                continue
            try:
                msg = tool.codec.decode_any(payload)
            except SchemaError as e:
                print(f"--- {k}  INVALID: {e}")
            else:
                print(format_message(k, msg, t_rx))
            n += 1
            sys.stdout.flush()
    except KeyboardInterrupt:
        pass
    sub.undeclare()
    return 0


class RateWindow:
    """Arrival stamps [ns] of the last ``maxlen`` samples (``topic hz`` runs for hours: the
    window is bounded, the total counted) and their rate and spread."""

    def __init__(self, maxlen: int = 1000) -> None:
        self.maxlen = maxlen
        self.stamps_ns: deque[int] = deque(maxlen=maxlen)
        self.count = 0

    def add(self, t_ns: int) -> None:
        self.stamps_ns.append(t_ns)
        self.count += 1

    def summary(self) -> dict[str, float] | None:
        """rate [Hz], min/max/std of the intervals [ms], window size; None under two samples."""
        d = np.diff(np.fromiter(self.stamps_ns, dtype=np.int64)) / 1e9
        if not d.size:
            return None
        return {"rate_hz": float(1 / d.mean()), "min_ms": float(d.min() * 1e3),
                "max_ms": float(d.max() * 1e3), "std_ms": float(d.std() * 1e3), "window": d.size + 1}


def _topic_hz(tool: Tool, keyexpr: str, duration: float) -> int:
    sub, q = _listen(tool, keyexpr)
    window = RateWindow()
    t_end = time.monotonic() + duration if duration > 0 else float("inf")
    next_print = time.monotonic() + 1.0
    try:
        while time.monotonic() < t_end:
            try:
                _, _, t = q.get(timeout=0.1)
                window.add(t)
            except queue.Empty:
                pass
            if time.monotonic() >= next_print:
                next_print += 1.0
                s = window.summary()
                if s is not None:
                    print(f"rate {s['rate_hz']:8.2f} Hz  min {s['min_ms']:.2f} ms  "
                          f"max {s['max_ms']:.2f} ms  std {s['std_ms']:.2f} ms  window {s['window']}")
                else:
                    print(f"no messages on {keyexpr}")
                sys.stdout.flush()
    except KeyboardInterrupt:
        pass
    sub.undeclare()
    return 0


def nodes(args: argparse.Namespace) -> int:
    tool = Tool(args)
    try:
        alive = sorted(alive_nodes(tool))
        sub, q = _listen(tool, key(tool.robot, Health, node="*"))
        health: dict[str, Health] = {}
        deadline = time.monotonic() + args.wait
        while (left := deadline - time.monotonic()) > 0 and len(health) < len(alive):
            try:
                _, payload, _ = q.get(timeout=left)
                h = tool.codec.decode(Health, payload)
                health[h.node] = h
            except (queue.Empty, SchemaError):
                continue
        sub.undeclare()
    finally:
        tool.close()
    if args.json:
        print(json.dumps({n: ({k: getattr(health[n], k) for k in (
            "loop_hz", "loop_p99_ms", "received", "dropped", "invalid", "uptime_s", "pid")}
            if n in health else None) for n in alive}))
        return 0
    if not alive:
        print(f"no nodes alive for robot {tool.robot}")
        return 1
    print(f"{'node':<12} {'pid':>7} {'up s':>8} {'loop Hz':>8} {'p99 ms':>7} "
          f"{'rx':>8} {'drop':>6} {'bad':>6}")
    for n in alive:
        h = health.get(n)
        if h is None:
            print(f"{n:<12} {'(no health yet)':>40}")
        else:
            print(f"{n:<12} {h.pid:>7} {h.uptime_s:>8.1f} {h.loop_hz:>8.1f} {h.loop_p99_ms:>7.2f} "
                  f"{h.received:>8} {h.dropped:>6} {h.invalid:>6}")
    return 0


def confirmed_publish(tool: Tool, payload_for: Any, ack: Any, *, ack_cls: type, ack_key: str,
                      pub_key: str, timeout_s: float, retry_s: float = 0.1) -> tuple[Any, float]:
    """Publish a command reliably at the highest priority and wait for its acknowledgement.

    ``payload_for(attempt)`` gives the bytes to send; ``ack(msg)`` says whether a decoded
    ``ack_cls`` sample on ``ack_key`` acknowledges it. The command is repeated every
    ``retry_s`` (same request id: receivers act on it once) until acknowledged or
    ``timeout_s``. Returns (the acknowledging message or None, seconds waited).
    """
    import zenoh

    q: queue.SimpleQueue = queue.SimpleQueue()
    sub = tool.session.declare_subscriber(ack_key, lambda s: q.put(s.payload.to_bytes()))
    pub = tool.session.declare_publisher(pub_key, express=True, priority=zenoh.Priority.REAL_TIME,
                                         congestion_control=zenoh.CongestionControl.BLOCK,
                                         reliability=zenoh.Reliability.RELIABLE)
    t0 = time.monotonic()
    try:
        attempt = 0
        next_send = t0
        while (left := t0 + timeout_s - time.monotonic()) > 0:
            if time.monotonic() >= next_send:
                pub.put(payload_for(attempt))
                attempt += 1
                next_send += retry_s
            try:
                raw = q.get(timeout=max(0.0, min(left, next_send - time.monotonic())))
            except queue.Empty:
                continue
            try:
                m = tool.codec.decode(ack_cls, raw)
            except SchemaError:
                continue
            if ack(m):
                return m, time.monotonic() - t0
        return None, time.monotonic() - t0
    finally:
        pub.undeclare()
        sub.undeclare()


def estop(args: argparse.Namespace) -> int:
    """Engage (or reset) the latched E-stop and wait for the bridge's acknowledgement.

    Exit 0 only once a bridge has said it acted (``bus/status`` with our request id and the
    latch in the asked state); otherwise a loud message and exit 1 within ``--timeout``.
    """
    action = "reset" if args.reset else "engage"
    try:
        tool = Tool(args)
    except SystemExit as e:
        print(f"E-STOP NOT SENT: {e}\nUse the physical E-stop (cut the 12 V supply or the air).",
              file=sys.stderr)
        return 1
    rid = secrets.randbits(31) or 1
    try:
        def payload(_attempt: int) -> bytes:
            return tool.codec.encode(EStop(action=action, reason=args.reason, request_id=rid,
                                           t_meas_ns=time.time_ns()), seq=1, host=tool.host)

        def acked(m: BusStatus) -> bool:
            return m.estop_ack_id == rid and m.estop == (action == "engage")

        m, waited = confirmed_publish(tool, payload, acked, ack_cls=BusStatus,
                                      ack_key=key(tool.robot, BusStatus), pub_key=key(tool.robot, EStop),
                                      timeout_s=args.timeout)
    finally:
        tool.close()
    if m is None:
        what = "ENGAGED" if action == "engage" else "RESET"
        print(f"E-STOP NOT CONFIRMED: no bridge of robot {tool.robot} acknowledged the {action} "
              f"within {args.timeout:.1f} s (bridge down, router down or the link cut?). The arm "
              f"may NOT be {what.lower()}."
              + (" Use the physical E-stop: cut the 12 V supply or the air." if action == "engage" else ""),
              file=sys.stderr)
        return 1
    if action == "engage":
        print(f"E-stop engaged: confirmed by the bridge in {waited * 1e3:.0f} ms (mode {m.mode}); "
              "the stop sequence is going out on the bus. `umarm estop --reset` clears it.")
    else:
        print(f"E-stop reset: confirmed by the bridge in {waited * 1e3:.0f} ms (mode {m.mode}).")
    return 0
