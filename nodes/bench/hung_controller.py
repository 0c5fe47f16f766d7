"""The real controller, which hangs in its own loop after a while: for the proof that a hung
node in a composed process does not silence the bridge's watchdog (tests/test_compose.py).

    [nodes.controller]
    module = "nodes.bench.hung_controller"
    params = { hang_after_s = 3.0, hang = "spin", ... the controller's own ... }

``hang_after_s`` counts from its first command.

``hang``: "sleep" blocks the loop in a handler that never returns (a deadlock, a blocking call:
the GIL is free); "spin" loops in Python bytecode for ever (a livelock: the thread wants the
GIL all the time); "state" blocks in the ``state/joints`` handler itself, which in a composed
process runs on the estimator's thread when the controller is idle (runtime.py,
``Subscription._deliver``): the hang is then on another node's thread, holding the
controller's lock. Either way the controller's loop never runs again.
"""

from __future__ import annotations

import dataclasses
import threading

from ..controller.node import ControllerNode
from ..runtime import NodeContext, main_for


def run(ctx: NodeContext) -> int:
    params = dict(ctx.params)
    hang_after_s = float(params.pop("hang_after_s", 3.0))
    how = str(params.pop("hang", "sleep"))
    if how not in ("sleep", "spin", "state"):
        raise ValueError(f"hang must be 'sleep', 'spin' or 'state', got {how!r}")
    node = ControllerNode(dataclasses.replace(ctx, params=params))
    due = threading.Event()
    on_state = node.state_sub.handler

    def on_state_then_hang(m) -> None:
        if due.is_set():
            node.log.warning("hanging now (state, on thread %s), as asked", threading.current_thread().name)
            threading.Event().wait()
        on_state(m)

    if how == "state":
        node.state_sub.handler = on_state_then_hang

    def hang() -> None:
        if how == "state":
            due.set()                # the next state's handler hangs
            return
        node.log.warning("hanging now (%s), as asked", how)
        if how == "sleep":
            threading.Event().wait()
        n = 0
        while True:
            n += 1

    def arm() -> None:              # the clock starts at the first command sent
        if node.pub.seq > 0:
            node.node.cancel(watch)
            node.node.after(hang_after_s, hang)

    watch = node.node.every(0.05, arm)
    return node.run()


main = main_for(run)
