"""``umarm calibrate mocap``: the zero-pose calibration of the mocap bodies, from the command line.

    umarm calibrate mocap --profile lab [--node estimator] [--frames 240] [--out FILE]

Connects to the profile's Motive with the estimator node's ``natnet`` parameters (its own NatNet
client: it works whether or not the estimator node runs, since Motive serves several clients),
checks that Motive streams every rigid body of the arm description, captures ``--frames``
frames with the arm held at q = 0, runs :func:`~nodes.estimator.calibration.calibrate_zero_pose`,
prints each body's residual and writes the file the node's ``calibration`` parameter names (or
``--out``). It refuses, naming the bodies, when a body is missing from Motive's models or
untracked in the capture, when the arm moved, and when a body is not where the arm description
puts it at q = 0 (the arm is not at zero, or a pivot is off its U-joint centre); nothing is
written then. Exit codes: 0 written, 1 refused or no Motive, 2 configuration error.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..arm.rotations import matrix_from_quat_xyzw
from ..config import parse
from ..errors import ConfigError
from .calibration import (
    CalibrationError,
    CalibrationParams,
    MocapCalibration,
    calibrate_zero_pose,
    save_calibration,
)


def add_commands(sub: Any) -> None:
    """Register ``calibrate mocap`` on the ``umarm`` subparsers."""
    p = sub.add_parser("calibrate", help="calibrate a sensor (mocap: zero-pose body offsets)")
    csub = p.add_subparsers(dest="calibrate_what", required=True)
    m = csub.add_parser("mocap", help="zero-pose calibration of the mocap bodies (arm at q = 0)",
                        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    m.add_argument("--profile", default="sim",
                   help="profile name in deploy/profiles/ or a path to a .toml (default: sim)")
    m.add_argument("--node", default="estimator", help="the estimator node of the profile")
    m.add_argument("--frames", type=int, default=240, help="frames to capture (default 240: 2 s)")
    m.add_argument("--out", default=None,
                   help="file to write (default: the node's `calibration` parameter)")
    m.add_argument("--timeout", type=float, default=10.0,
                   help="seconds to wait for Motive and for each frame (default 10)")
    defaults = CalibrationParams()
    m.add_argument("--max-residual-mm", type=float, default=defaults.max_residual_m * 1e3,
                   help="refuse a body farther than this from its nominal place [mm]")
    m.add_argument("--max-spread-mm", type=float, default=defaults.max_spread_m * 1e3,
                   help="refuse a body that moved more than this during the capture [mm]")
    m.add_argument("--base-x-axis", default=defaults.base_x_axis,
                   help="axis of the base body (1000) along the base frame's +x (x, -x, y, ...)")
    m.set_defaults(func=calibrate_mocap)
    from .encoder_cli import add_command

    add_command(csub)


def calibrate_mocap(args: argparse.Namespace) -> int:
    from ..arm.description import load_arm
    from ..profile import load_profile
    from .client import NatNetConnectError
    from .node import EstimatorParams, calibration_path, client_params

    prof = load_profile(args.profile)
    spec = prof.node(args.node)
    key = f"nodes.{args.node}.params"
    est = parse(EstimatorParams, spec.params, file=prof.file, key=key)
    natnet = client_params(prof.file, args.node, est)
    arm = load_arm(prof.arm_path)
    if args.out is not None:
        out = Path(args.out)
    else:
        out = calibration_path(prof.file, est)
        if out is None:
            raise ConfigError(prof.file, f"{key}.calibration",
                              "names no calibration file; set it (e.g. \"mocap_calibration.toml\") "
                              "or pass --out FILE")
    if args.frames < 1:
        raise ConfigError("command line", "--frames", f"must be >= 1, got {args.frames}")
    try:
        checks = CalibrationParams(max_residual_m=args.max_residual_mm / 1e3,
                                   max_spread_m=args.max_spread_mm / 1e3, base_x_axis=args.base_x_axis)
    except ValueError as e:
        raise ConfigError("command line", None, str(e)) from e
    where = (f"{natnet.server_address}:{natnet.command_port} ("
             + (f"multicast {natnet.multicast_group}:{natnet.data_port}" if natnet.multicast
                else "unicast") + f", local {natnet.local_address})")
    print(f"Motive at {where}; capturing {args.frames} frames: hold the arm at q = 0, still.")
    tracked = None
    try:
        p, q, tracked = capture(arm, natnet, args.frames, args.timeout)
        cal = calibrate_zero_pose(arm, p, q, tracked, checks)
    except NatNetConnectError as e:
        print(f"umarm calibrate mocap: {e}", file=sys.stderr)
        return 1
    except CalibrationError as e:
        if e.residuals_m:
            print(residual_table(arm, e.residuals_m, tracked, None))
        print(f"umarm calibrate mocap: refused, nothing written: {e.reason}", file=sys.stderr)
        return 1
    print(residual_table(arm, {b.id: b.residual_m for b in cal.body}, tracked, cal))
    out.parent.mkdir(parents=True, exist_ok=True)
    save_calibration(out, cal)
    worst = max(cal.body, key=lambda b: b.residual_m)
    print(f"wrote {out} ({cal.frames} frames; worst residual {worst.residual_m * 1e3:.2f} mm, "
          f"body {worst.id})")
    return 0


def capture(arm: Any, params: Any, frames: int, timeout_s: float, t_meas_ns: list[int] | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``frames`` consecutive frames from Motive as (N, B, 3) positions, (N, B, 4) quaternions and
    (N, B) tracking bits, bodies in ``arm.mocap_bodies`` order (``t_meas_ns``, if given, gets each
    frame's mid-exposure time, host monotonic clock). Raises
    :class:`CalibrationError` when Motive lacks some of the arm's bodies or the stream stops,
    :class:`NatNetConnectError` when no server answers."""
    from .client import NatNetClient, NatNetConnectError
    from .source import frame_body_arrays

    ids = np.array([b.id for b in arm.mocap_bodies], dtype=np.int64)
    client = NatNetClient(params)
    with client:
        client.wait_connected(timeout_s)
        models = client.wait_model_definitions(timeout_s)
        if models is not None:
            have = {d.id for d in models.rigid_bodies}
            missing = [int(i) for i in ids if int(i) not in have]
            if missing:
                listed = ", ".join(f"{d.id} {d.name!r}" for d in models.rigid_bodies) or "none"
                raise CalibrationError(
                    f"Motive has no rigid body with streaming ID {', '.join(map(str, missing))} "
                    f"(it streams: {listed}); create them as docs/mocap.md describes")
        if not client.wait_streaming(timeout_s):
            raise NatNetConnectError(f"Motive answered but streams no frames within {timeout_s} s "
                                     f"(is live streaming on, and is this the right interface?)")
        while client.get(0.0) is not None:      # frames queued before the capture began
            pass
        p = np.zeros((frames, len(ids), 3))
        q = np.zeros((frames, len(ids), 4))
        tr = np.zeros((frames, len(ids)), dtype=bool)
        for k in range(frames):
            rf = client.get(timeout_s)
            if rf is None:
                raise CalibrationError(f"the stream stopped after {k} of {frames} frames")
            p[k], q[k], tr[k] = frame_body_arrays(rf.frame, ids)
            if t_meas_ns is not None:
                t_meas_ns.append(rf.t_meas_mono_ns)
    lost = [(int(i), int(tr[:, b].sum())) for b, i in enumerate(ids) if tr[:, b].mean() < 1.0]
    need = CalibrationParams().min_tracked_fraction
    bad = [(i, n) for i, n in lost if n < need * frames]
    if bad:
        raise CalibrationError("bodies untracked in the capture: " + ", ".join(
            f"{i} (tracked in {n} of {frames} frames)" for i, n in bad)
            + ": check their markers and that nothing occludes them")
    return p, q, tr


def residual_table(arm: Any, residuals_m: dict[int, float], tracked: np.ndarray | None,
                   cal: MocapCalibration | None) -> str:
    """One line per body: piece, pivot, frames tracked, residual [mm] and (with ``cal``) how far
    the body's frame is turned from its piece's [deg]."""
    pivots = {b.id: b.pivot for b in arm.spec.mocap.body}
    turn = {}
    if cal is not None:
        for b in cal.body:
            r = matrix_from_quat_xyzw(np.array(b.quat_xyzw))
            turn[b.id] = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2))))
    lines = ["body  piece  pivot  tracked     residual [mm]  body frame turned [deg]"]
    for k, b in enumerate(arm.mocap_bodies):
        n = f"{int(tracked[:, k].sum())}/{tracked.shape[0]}" if tracked is not None else "-"
        res = residuals_m.get(b.id)
        lines.append(f"{b.id:<5} {b.piece:<6} {pivots.get(b.id, '?'):<6} {n:<11} "
                     f"{'-' if res is None else f'{res * 1e3:.3f}':<14} "
                     f"{f'{turn[b.id]:.2f}' if b.id in turn else '-'}")
    return "\n".join(lines)
