"""``umarm bench valves``: the VEMAs' valve band and leak, fitted from a mocap capture of a hold.

The step's precision floor is set by two figures of the simulator that nobody has measured on
the real arm (docs/control.md, docs/simulator.md): each VEMA's on-off band
(``SimParams.deadband_kpa``, assumed 2 kPa) and its chamber leak (``leak_kg_s_pa``, fitted to the
paper's endurance). The bus has no pressure readback, so neither can be read off the arm; but
both shape how the tool trembles while the controller holds it still: the band sets the size of
each chamber's saw-tooth (leak down one band, refill), the leak how often it comes round. This
bench captures that trembling from Motive and finds the band and leak for which the simulator
(the in-process harness, ``nodes/bench/harness.py``: the same plant, bus model, estimator and
controller) trembles the same way.

- The capture: ``--seconds`` of Motive frames with this program's own NatNet client (as
  ``umarm calibrate mocap``) while the arm holds still, one of two ways (``--loop``): under its
  controller (``closed``), or hanging at its co-contraction with no controller, this program
  streaming the pressures to the bridge (``open``: :class:`PressureStream`). Refused, saying
  why, when a body is missing or untracked, when a pose is not finite, when the tip drifted
  (the arm was not holding), or (open loop) when a controller runs or the bridge did not take
  the pressures.
- What is compared: the power spectrum of the tip body's position (Welch, summed over the
  axes, so the Motive frame's orientation does not matter), as its log mean in the five bands of
  ``BINS_HZ`` from 0.3 to 4.2 Hz, each weighted by the spectral lines it averages. Motive's own
  noise comes from the base body, which does not move; the harness adds that much.
- The fit: the harness holds the same point (base frame) at the same co-contraction for each
  band of ``--bands`` and leak factor of ``--leak-factors`` (x ``SimParams().leak_kg_s_pa``),
  ``--seeds`` times; the best is the one whose mean log spectrum is nearest (weighted RMS over
  the bands). Open loop the tremble is the valves' alone and every band checked was read right;
  under the controller the tremble is mostly the controller's, and the check read 0.5 kPa as 1,
  so a closed-loop fit under 2 kPa says so and names the open loop (``RESOLVED_KPA``).

Two modes:

- ``--profile lab``: the lab's arm (docs/deployment.md, section 9b). Closed loop: hold the tool
  still under the controller first (``umarm up lab``; a ``umarm jog`` target, then leave it) at
  the co-contraction ``--p-antg`` (default the arm description's). Open loop: only the bridge
  and the estimator up. Prints the fit and the ``[nodes.sim.params.plant]`` lines that give the
  simulator those valves.
- no ``--profile``: the check of the method. For each ``--truth-bands`` band, a simulated system
  (real processes, the sim profile with that ``deadband_kpa``) holds home while the same
  capture runs over loopback; the fit should name the band it ran with.

JSON: ``{"mode", "loop", "grid": {"bands_kpa", "leak_factors", "seeds"}, "holds": [{"truth_band_kpa",
"seconds", "frames", "rate_hz", "motive_noise_m", "motive_noise_rad", "tip_rms_mm",
"hold_point_m", "p_antg_kpa", "loop", "spectrum": {"bins_hz", "lines", "measured"}, "fit": {"band_kpa",
"leak_factor", "leak_kg_s_pa", "distance", "resolved"}, "candidates": [{"band_kpa", "leak_factor",
"distance", "features"}]}]}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..arm.description import ArmDescription
from ..errors import UmarmError
from ..sim.params import SimParams
from .common import spread_mm
from .harness import Harness, HarnessParams

# Edges of the 5 spectrum bands compared. From 7 to 20 Hz the harness's spectrum sat 0.2-0.6 (log)
# below the simulated system's, from 4 to 7 Hz either way (likely the sim node's real-time
# stepping: the pose its Motive sends can be a chunk old; real Motive has no such jitter).
BINS_HZ = np.geomspace(0.3, 4.2, 6)
# The fits each way of holding can be taken at, from the checks on simulated systems
# (docs/simulator.md): open loop every band from 0.25 to 4 kPa read itself. Under the controller
# with the feedforward at the raw measurement 1, 2 and 4 kPa read themselves and 0.5 kPa read
# 1 kPa in three runs of four; at the filtered posture (6cc7dc8) but held for 25 ms in the node
# and not in the harness, 2 kPa read 3 and 0.5 read 0.25; with both every frame (the node's
# default since), 1, 2 and 4 kPa read themselves and 0.5 read 1 (docs/bench/valves-2026-12-24h.json).
# So a closed-loop 1 kPa may be less: from 2 kPa up a fit is taken as read.
RESOLVED_KPA = {"closed": (2.0, 4.0), "open": (0.25, 4.0)}
MOTIVE_HZ = 120.0                           # frames asked for per second of --seconds
MIN_SECONDS = 10.0                          # shorter, the lowest band has too few averages
MAX_DRIFT_M = 0.003                         # the tip's trend over a capture that is still a hold
SETTLE_S = 3.0                              # held before recording, in the harness and the stack
OPEN_SETTLE_S = 5.0                         # the open-loop pressures stand this long before recording
STREAM_HZ = 50.0                            # open loop: cmd/pressures rate (the bridge holds at 0.2 s)


class HoldError(UmarmError):
    """The capture cannot be fitted (names what is wrong with it)."""


@dataclasses.dataclass(frozen=True)
class Capture:
    """A hold as Motive saw it: the tip and base bodies in Motive's frame, and the tool (base frame)."""

    p_tip_m: np.ndarray         # (N, 3)
    p_base_m: np.ndarray        # (N, 3)
    quat_base_xyzw: np.ndarray  # (N, 4)
    tool_p_m: np.ndarray        # (N, 3) base frame, from the estimator's reconstruction
    rate_hz: float


def tip_and_base(arm: ArmDescription) -> tuple[int, int]:
    """Indices in ``arm.mocap_bodies`` of the body farthest down the last piece and of the base body."""
    bodies = arm.mocap_bodies
    last = max(b.piece for b in bodies)
    tip = max((k for k, b in enumerate(bodies) if b.piece == last),
              key=lambda k: float(np.linalg.norm(bodies[k].pivot_m)))
    base = [k for k, b in enumerate(bodies) if b.piece == 0]
    if not base:
        raise HoldError("the arm description has no mocap body on the base (piece 0)")
    return tip, base[0]


def capture_from_frames(arm: ArmDescription, p_m: np.ndarray, quat_xyzw: np.ndarray,
                        tracked: np.ndarray, rate_hz: float, calibration: Any = None) -> Capture:
    """A :class:`Capture` from (N, B, 3) positions, (N, B, 4) quaternions and (N, B) tracking bits
    in ``arm.mocap_bodies`` order; refuses a capture the fit cannot use."""
    from ..estimator.joints import Geometry, reconstruct

    tip, base = tip_and_base(arm)
    n = p_m.shape[0]
    if n < 0.99 * MIN_SECONDS * rate_hz:                 # --seconds 10 at a measured 120.01 Hz is 10 s
        raise HoldError(f"{n} frames at {rate_hz:.0f} Hz is {n / rate_hz:.1f} s: need at least "
                        f"{MIN_SECONDS:.0f} s")
    ids = [b.id for b in arm.mocap_bodies]
    for k in (tip, base):
        bad = int(np.sum(~tracked[:, k] | ~np.all(np.isfinite(p_m[:, k]), axis=1)
                         | ~np.all(np.isfinite(quat_xyzw[:, k]), axis=1)))
        if bad:
            raise HoldError(f"body {ids[k]} is untracked or not finite in {bad} of {n} frames: the "
                            f"spectrum needs every frame (check its markers, nothing in the way)")
    rec = reconstruct(Geometry.from_arm(arm, calibration), p_m, quat_xyzw, tracked)
    if not np.all(rec.tool_valid):
        raise HoldError(f"the tool could not be reconstructed in {int(np.sum(~rec.tool_valid))} of "
                        f"{n} frames (a piece without a tracked body)")
    t = np.arange(n) / rate_hz
    slope = np.polyfit(t, p_m[:, tip], 1)[0]            # (3,) m/s
    drift = float(np.linalg.norm(slope) * t[-1])
    if drift > MAX_DRIFT_M:
        raise HoldError(f"the tip moved {drift * 1e3:.1f} mm over the capture: the arm must hold still "
                        f"(at most {MAX_DRIFT_M * 1e3:.0f} mm of drift)")
    return Capture(p_tip_m=p_m[:, tip].copy(), p_base_m=p_m[:, base].copy(),
                   quat_base_xyzw=quat_xyzw[:, base].copy(), tool_p_m=rec.tool_p_m.copy(),
                   rate_hz=float(rate_hz))


def spectrum_features(p_m: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Log of the mean power spectral density [m^2/Hz] of a (N, 3) trace, summed over the axes, in
    each band of ``BINS_HZ`` (linear trends removed per Welch segment of ~4.3 s), and the number of
    spectral lines each band averages (its log's variance goes as one over that)."""
    from scipy.signal import welch

    nperseg = int(2 ** round(np.log2(4.27 * rate_hz)))
    f, psd = welch(np.asarray(p_m, dtype=float), fs=rate_hz, nperseg=nperseg, detrend="linear", axis=0)
    total = psd.sum(axis=1)
    out, lines = [], []
    for lo, hi in zip(BINS_HZ[:-1], BINS_HZ[1:], strict=True):
        sel = (f >= lo) & (f < hi)
        if not sel.any():                                # the band falls between two lines
            sel = np.abs(f - np.sqrt(lo * hi)) == np.min(np.abs(f - np.sqrt(lo * hi)))
        out.append(np.log(max(float(total[sel].mean()), 1e-30)))
        lines.append(int(sel.sum()))
    return np.array(out), np.array(lines, dtype=float)


def motive_noise(p_m: np.ndarray, quat_xyzw: np.ndarray) -> tuple[float, float]:
    """Motive's noise from a body that does not move: position std per axis [m] and rotation std
    per axis of the body-frame rotation vector [rad], each the mean over the three axes."""
    from ..arm.rotations import matrix_from_quat_xyzw, quat_mean_xyzw

    pos = float(np.mean(np.std(p_m, axis=0)))
    r = matrix_from_quat_xyzw(np.asarray(quat_xyzw, dtype=float))
    r0 = matrix_from_quat_xyzw(quat_mean_xyzw(np.asarray(quat_xyzw, dtype=float)))
    d = np.einsum("ji,njk->nik", r0, r)                  # R0^T R: small rotations
    w = 0.5 * np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]], axis=1)
    return pos, float(np.mean(np.std(w, axis=0)))


def open_loop_pressures_kpa(arm: ArmDescription, p_antg_kpa: float) -> np.ndarray:
    """Every actuator's setpoint at zero controller output: the co-contraction (eq. 1), clamped."""
    from ..controller.mapping import actuator_pressures_kpa

    n = arm.n_joints
    return actuator_pressures_kpa(np.zeros(n), arm.pairs, arm.n_actuators, np.full(n, float(p_antg_kpa)),
                                  arm.spec.actuation.k_p_kpa, np.asarray(arm.p_min_kpa, dtype=float),
                                  np.asarray(arm.p_max_kpa, dtype=float))


def harness_hold(arm: ArmDescription, band_kpa: float, leak_factor: float, seed: int, *,
                 target_m: np.ndarray, noise_m: float, noise_rad: float, p_antg_kpa: float,
                 seconds: float, rate_hz: float, ctl: Any = None, loop: str = "closed") -> np.ndarray:
    """The tip body's (N, 3) positions, as Motive would give them, while the harness holds
    ``target_m`` (base frame) with VEMAs of band ``band_kpa`` and ``leak_factor`` x the leak;
    ``loop`` "open": every setpoint at the co-contraction instead, no controller (the arm hangs)."""
    base = SimParams()
    sim = dataclasses.replace(base, deadband_kpa=band_kpa, leak_kg_s_pa=base.leak_kg_s_pa * leak_factor)
    hp = HarnessParams(seed=seed, frame_hz=rate_hz, noise_position_m=noise_m, noise_orientation_rad=noise_rad)
    h = Harness(arm, sim=sim, hp=hp, p_antg_kpa=p_antg_kpa, ctl=ctl)
    tip, _ = tip_and_base(arm)
    out: list[np.ndarray] = []
    if loop == "open":
        h.hold_pressures(open_loop_pressures_kpa(arm, p_antg_kpa))
        h.run(3.0)                                      # the chain's first frames, the fills
        # A real arm's chambers saw-tooth out of step with one another; the harness's start
        # would leave them nearly in step (at 2 kPa that alone moves the tremble 1.1-1.6 mm RMS),
        # so each starts at a random point of its band (the seed's).
        pn = h.plant.pneumatics
        below = np.random.default_rng(1000 + seed).uniform(0.0, band_kpa, pn.p_pa.size)
        pn.fill_kpa(pn.pressures_kpa() - below)
        h.run(OPEN_SETTLE_S - 2.5)
        h.on_frame = lambda p, q, tr: out.append(np.array(p[tip], dtype=float))
        h.run(seconds)
        return np.array(out)
    target = np.asarray(target_m, dtype=float)
    h.run(0.5)
    h.hold_until_within(target, 0.003, 8.0)
    settle = h.run(SETTLE_S, target=lambda t: target)
    miss = float(np.linalg.norm(np.mean(settle.p_true, axis=0) - target))   # a 4 kPa arm trembles mm
    if miss > 0.005:
        raise HoldError(f"the simulated arm did not reach the hold point {np.round(target, 4).tolist()} m "
                        f"(still {miss * 1e3:.1f} mm off): hold a point nearer home")
    h.on_frame = lambda p, q, tr: out.append(np.array(p[tip], dtype=float))
    h.run(seconds, target=lambda t: target)
    return np.array(out)


def fit(measured: np.ndarray, lines: np.ndarray, simulate: Callable[[float, float, int], np.ndarray],
        bands: Sequence[float], leak_factors: Sequence[float], seeds: int, rate_hz: float,
        say: Callable[[str], None] = lambda s: None) -> list[dict]:
    """Every (band, leak factor) with its distance to ``measured`` (spectrum features; RMS over
    the bands weighted by their ``lines``), nearest first. ``simulate(band, leak_factor, seed)``
    gives a candidate's tip trace."""
    w = lines / lines.sum()
    rows = []
    for b in bands:
        for lf in leak_factors:
            feats = [spectrum_features(simulate(b, lf, s), rate_hz)[0] for s in range(seeds)]
            d = float(np.sqrt(np.sum(w * (np.mean(feats, axis=0) - measured) ** 2)))
            rows.append({"band_kpa": float(b), "leak_factor": float(lf), "distance": d,
                         "features": [float(x) for x in np.mean(feats, axis=0)]})
            say(f"  band {b:g} kPa, leak x{lf:g}: distance {d:.3f}")
    return sorted(rows, key=lambda r: r["distance"])


def co_contraction_kpa(args: argparse.Namespace, arm: ArmDescription) -> float:
    """The co-contraction the hold is at: ``--p-antg``, else the arm description's (mean) [kPa]."""
    return float(np.mean(arm.p_antg_kpa)) if args.p_antg is None else float(args.p_antg)


def fit_capture(arm: ArmDescription, cap: Capture, args: argparse.Namespace, p_antg: float,
                ctl: Any = None, say: Callable[[str], None] = lambda s: None) -> dict:
    """The fit of one capture held at ``p_antg`` [kPa], as one ``"holds"`` row."""
    noise_m, noise_rad = motive_noise(cap.p_base_m, cap.quat_base_xyzw)
    target = cap.tool_p_m.mean(axis=0)
    seconds = cap.p_tip_m.shape[0] / cap.rate_hz
    tip_rms_mm = spread_mm(cap.p_tip_m)
    say(f"capture: {cap.p_tip_m.shape[0]} frames ({seconds:.1f} s at {cap.rate_hz:.0f} Hz); Motive noise "
        f"{noise_m * 1e3:.3f} mm / {noise_rad * 1e3:.2f} mrad (base body); tip "
        f"{tip_rms_mm:.2f} mm RMS; fitting at {p_antg:g} kPa")

    def simulate(b: float, lf: float, seed: int) -> np.ndarray:
        return harness_hold(arm, b, lf, seed, target_m=target, noise_m=noise_m, noise_rad=noise_rad,
                            p_antg_kpa=p_antg, seconds=seconds, rate_hz=cap.rate_hz, ctl=ctl, loop=args.loop)

    measured, lines = spectrum_features(cap.p_tip_m, cap.rate_hz)
    ranked = fit(measured, lines, simulate, args.bands, args.leak_factors, args.seeds, cap.rate_hz, say)
    best = {k: ranked[0][k] for k in ("band_kpa", "leak_factor", "distance")}
    best["leak_kg_s_pa"] = best["leak_factor"] * SimParams().leak_kg_s_pa
    lo, hi = RESOLVED_KPA[args.loop]
    best["resolved"] = lo <= best["band_kpa"] <= hi
    return {"spectrum": {"bins_hz": [float(x) for x in BINS_HZ], "lines": [int(x) for x in lines],
                         "measured": [float(x) for x in measured]},
            "seconds": seconds, "frames": int(cap.p_tip_m.shape[0]), "rate_hz": cap.rate_hz,
            "motive_noise_m": noise_m, "motive_noise_rad": noise_rad, "tip_rms_mm": tip_rms_mm,
            "hold_point_m": [float(x) for x in target], "p_antg_kpa": p_antg, "loop": args.loop, "fit": best,
            "candidates": ranked}


# --- capturing ---------------------------------------------------------------------------------

def capture_profile(prof: Any, node: str, arm: ArmDescription, seconds: float, timeout_s: float,
                    say: Callable[[str], None]) -> Capture:
    """``seconds`` of frames from the profile's Motive, with the estimator node's NatNet
    parameters and calibration."""
    from ..config import parse
    from ..estimator.calibration import CalibrationError
    from ..estimator.cli import capture
    from ..estimator.node import EstimatorParams, client_params, mocap_calibration

    est = parse(EstimatorParams, prof.node(node).params, file=prof.file, key=f"nodes.{node}.params")
    natnet = client_params(prof.file, node, est)
    cal = mocap_calibration(prof.file, node, est, arm)
    frames = int(round(seconds * MOTIVE_HZ))
    say(f"capturing {frames} Motive frames ({seconds:g} s at {MOTIVE_HZ:.0f} Hz) from "
        f"{natnet.server_address}:{natnet.command_port}")
    times: list[int] = []
    try:
        p, q, tr = capture(arm, natnet, frames, timeout_s, times)
    except CalibrationError as e:
        raise HoldError(e.reason) from e
    span_s = (times[-1] - times[0]) * 1e-9
    if span_s <= 0:
        raise HoldError("the capture's frame times do not advance")
    return capture_from_frames(arm, p, q, tr, (frames - 1) / span_s, cal)


def stack_capture(band_kpa: float, p_antg: float, seconds: float, timeout_s: float, loop: str,
                  say: Callable[[str], None]) -> tuple[ArmDescription, Capture]:
    """A simulated system with VEMAs of ``band_kpa`` holding home (``loop`` "closed": its controller
    and IK; "open": no controller, this program streams the co-contraction), captured over
    loopback."""
    from schemas import StiffnessCommand, ToolCommand

    from .simstack import SimStack

    overrides = {"nodes": {"sim": {"params": {"plant": {"deadband_kpa": band_kpa}}}}}
    nodes = ["sim", "estimator", "bridge"] + (["controller", "ik"] if loop == "closed" else [])
    with SimStack(overrides, robot="valves", only=nodes) as s:
        s.wait_nodes(nodes, 40)
        if loop == "open":
            cap = open_loop_capture(s.session, s.codec, s.robot, s.arm, p_antg, lambda: capture_profile(
                s.profile, "estimator", s.arm, seconds, timeout_s, say), say)
            return s.arm, cap
        # the controller at the co-contraction the harness's candidates hold at
        s.publisher(StiffnessCommand)(StiffnessCommand(p_antg_kpa=np.full(s.arm.n_joints, p_antg),
                                                       t_meas_ns=time.time_ns()))
        put = s.publisher(ToolCommand)
        home = np.asarray(s.arm.tool_point_m, dtype=float)
        stop = threading.Event()

        def hold() -> None:
            while not stop.wait(0.05):
                put(ToolCommand(p_m=home, t_meas_ns=time.time_ns()))

        th = threading.Thread(target=hold, daemon=True)
        th.start()
        try:
            say(f"band {band_kpa:g} kPa: the simulated arm holds home ({8.0 + SETTLE_S:.0f} s)")
            time.sleep(8.0 + SETTLE_S)
            cap = capture_profile(s.profile, "estimator", s.arm, seconds, timeout_s, say)
        finally:
            stop.set()
            th.join(2)
        return s.arm, cap


class PressureStream:
    """The open-loop hold's command source: ``p_kpa`` on ``cmd/pressures`` at ``STREAM_HZ`` from its
    own thread, as a source the bridge can watch (a liveliness token on the session, the source
    info on every sample: its command lease goes only to such), and the bridge's ``bus/status``
    to check that it took them. When the stream stops the bridge's watchdog takes over (it holds,
    then vents: docs/safety.md)."""

    def __init__(self, session: Any, codec: Any, robot: str, p_kpa: np.ndarray) -> None:
        import zenoh

        from schemas import BusStatus, PressureCommand
        from schemas.keys import key, session_key

        self.p_kpa = np.asarray(p_kpa, dtype=float)
        self._codec, self._cls, self._status_cls = codec, PressureCommand, BusStatus
        self._si = zenoh.SourceInfo
        self._pub = session.declare_publisher(key(robot, PressureCommand), express=True)
        self._token = session.liveliness().declare_token(session_key(robot, "valves", str(session.zid())))
        self._raw: bytes | None = None
        # the callback only keeps the bytes; they are decoded in the caller's thread
        self._sub = session.declare_subscriber(key(robot, BusStatus), self._on_status)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="valves-pressures", daemon=True)
        self.sent = 0

    def _on_status(self, sample: Any) -> None:
        self._raw = sample.payload.to_bytes()

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(1.0 / STREAM_HZ):
            seq += 1
            payload = self._codec.encode(self._cls(p_kpa=self.p_kpa), seq=seq)
            self._pub.put(payload, source_info=self._si(self._pub.id, seq & 0xFFFFFFFF))
            self.sent = seq

    def status(self) -> Any:
        from schemas import SchemaError

        raw = self._raw
        if raw is None:
            return None
        try:
            return self._codec.decode(self._status_cls, raw)
        except SchemaError:
            return None

    def taken(self) -> bool:
        st = self.status()
        return bool(st is not None and st.mode == "run"
                    and np.max(np.abs(np.asarray(st.p_sent_kpa) - self.p_kpa)) <= 0.5)

    def wait_taken(self, timeout_s: float) -> None:
        """Until the bridge runs and has sent every setpoint (within 0.5 kPa); else HoldError."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.taken():
                return
            time.sleep(0.05)
        st = self.status()
        why = ("no bus/status from the bridge (is it running?)" if st is None else
               f"bridge mode {st.mode}, lease held by {st.lease_holder or 'nobody'}, "
               f"{st.lease_refused} commands refused")
        raise HoldError(f"the bridge did not take the open-loop pressures within {timeout_s:g} s: {why}")

    def __enter__(self) -> PressureStream:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for d in (self._sub, self._pub, self._token):
            d.undeclare()


def open_loop_capture(session: Any, codec: Any, robot: str, arm: ArmDescription, p_antg_kpa: float,
                      capture_fn: Callable[[], Capture], say: Callable[[str], None]) -> Capture:
    """Stream the co-contraction to the bridge, check it took it, let it stand, capture, and
    check it still held at the end."""
    p = open_loop_pressures_kpa(arm, p_antg_kpa)
    with PressureStream(session, codec, robot, p) as stream:
        stream.wait_taken(5.0)
        say(f"open loop: the bridge sends every VEMA its co-contraction ({p_antg_kpa:g} kPa); "
            f"standing {OPEN_SETTLE_S:g} s")
        time.sleep(OPEN_SETTLE_S)
        cap = capture_fn()
        if not stream.taken():
            raise HoldError("the bridge stopped sending the open-loop pressures during the capture "
                            f"(status: {stream.status()})")
    say("open loop: stopped sending pressures")
    return cap


# --- the command -------------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default=None,
                   help="capture the arm of this profile (lab); without it, check the method on "
                        "simulated systems of --truth-bands")
    p.add_argument("--node", default="estimator", help="the profile's estimator node (NatNet, calibration)")
    p.add_argument("--seconds", type=float, default=20.0, help="capture length [s] (at least 10)")
    p.add_argument("--p-antg", type=float, default=None,
                   help="the co-contraction the arm holds at [kPa] (default: the arm description's)")
    p.add_argument("--bands", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0, 3.0, 4.0],
                   help="candidate VEMA bands [kPa]")
    p.add_argument("--leak-factors", type=float, nargs="+", default=[0.5, 1.0, 2.0],
                   help="candidate leaks, x SimParams().leak_kg_s_pa")
    p.add_argument("--seeds", type=int, default=2, help="harness runs per candidate")
    p.add_argument("--truth-bands", type=float, nargs="+", default=[1.0, 2.0],
                   help="without --profile: the simulated systems' bands [kPa]")
    p.add_argument("--loop", choices=["closed", "open"], default="closed",
                   help="closed: the arm holds under its controller; open: with the controller "
                        "stopped, this program streams every VEMA its co-contraction (the arm hangs)")
    p.add_argument("--host", default=None, help="with --profile --loop open: the host whose router to use")
    p.add_argument("--router", default=None, help="with --profile --loop open: the router endpoint")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for Motive and each frame")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args: argparse.Namespace) -> dict:
    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    if args.seconds < MIN_SECONDS:
        raise HoldError(f"--seconds {args.seconds:g}: need at least {MIN_SECONDS:.0f} s")
    if args.seeds < 1:
        raise HoldError(f"--seeds {args.seeds}: need at least 1")
    holds = []
    if args.profile is not None:
        from ..arm.description import load_arm
        from ..config import parse
        from ..controller.engine import ControllerParams
        from ..profile import load_profile

        prof = load_profile(args.profile)
        arm = load_arm(prof.arm_path)
        ctl = None
        if "controller" in prof.spec.nodes:
            ctl = parse(ControllerParams, prof.node("controller").params, file=prof.file,
                        key="nodes.controller.params")
        p_antg = co_contraction_kpa(args, arm)
        if args.loop == "open":
            cap = _lab_open_loop(args, prof, arm, p_antg, say)
        else:
            say(f"the arm must hold one point, still, under its controller, at the co-contraction "
                f"{p_antg:g} kPa")
            cap = capture_profile(prof, args.node, arm, args.seconds, args.timeout, say)
        holds.append(dict(truth_band_kpa=None, **fit_capture(arm, cap, args, p_antg, ctl, say)))
    else:
        from ..arm.description import load_arm

        p_antg = co_contraction_kpa(args, load_arm())      # the simulated systems' arm
        for band in args.truth_bands:
            arm, cap = stack_capture(band, p_antg, args.seconds, args.timeout, args.loop, say)
            holds.append(dict(truth_band_kpa=band, **fit_capture(arm, cap, args, p_antg, None, say)))
    for h in holds:
        f = h["fit"]
        said = "" if h["truth_band_kpa"] is None else f" (the system ran at {h['truth_band_kpa']:g} kPa)"
        nxt = ", ".join(f"{c['band_kpa']:g} kPa x{c['leak_factor']:g} {c['distance']:.3f}"
                        for c in h["candidates"][1:4])
        say(f"fit: band {f['band_kpa']:g} kPa, leak x{f['leak_factor']:g} = {f['leak_kg_s_pa']:.3g} "
            f"kg/(s Pa), distance {f['distance']:.3f}{said}; next: {nxt}")
        if not f["resolved"]:
            lo, hi = RESOLVED_KPA[h["loop"]]
            other = "open" if h["loop"] == "closed" else "closed"
            say(f"  --loop {h['loop']} read bands of {lo:g}-{hi:g} kPa right in the checks on simulated "
                f"systems, and this fit is outside that: measure again with --loop {other} "
                "(docs/simulator.md)")
        if h["truth_band_kpa"] is None:
            say("for the simulator: [nodes.sim.params.plant] deadband_kpa = "
                f"{f['band_kpa']:g}, leak_kg_s_pa = {f['leak_kg_s_pa']:.3g}")
    return {"mode": "profile" if args.profile is not None else "stack", "loop": args.loop,
            "grid": {"bands_kpa": list(args.bands), "leak_factors": list(args.leak_factors),
                     "seeds": args.seeds}, "holds": holds}


def _lab_open_loop(args: argparse.Namespace, prof: Any, arm: ArmDescription, p_antg: float,
                   say: Callable[[str], None]) -> Capture:
    """The lab's open-loop capture: refused while a controller runs (it would hold the command
    lease and fight the stream)."""
    from ..introspect import Tool, alive_nodes

    tool = Tool(args)
    try:
        kinds = {n: (spec.kind or n) for n, spec in prof.spec.nodes.items()}
        running = sorted(n for n in alive_nodes(tool) if kinds.get(n) == "controller")
        if running:
            raise HoldError(f"the controller node {', '.join(running)} is running: the open-loop capture "
                            "commands the bridge itself. Start the loop without it (umarm up "
                            f"{prof.name} --only ...; docs/deployment.md 9b) or use --loop closed")
        say("open loop: the arm will hang at its co-contraction with no controller; keep clear")
        return open_loop_capture(tool.session, tool.codec, tool.robot, arm, p_antg, lambda: capture_profile(
            prof, args.node, arm, args.seconds, args.timeout, say), say)
    finally:
        tool.close()
