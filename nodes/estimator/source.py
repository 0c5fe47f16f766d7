"""Joint-state sources behind one interface: mocap now, Hall encoders on the bus later.

A :class:`JointSource` runs on its own (threads, sockets) and hands out
:class:`~nodes.estimator.joints.JointEstimate` objects, each stamped with the time its
measurement was taken. The estimator node (``node.py``, later) only sees this interface: it
publishes ``state/joints`` and ``state/ee`` from the estimates and, for mocap, ``mocap/frame``
from :attr:`SourceSample.raw`, and it reports :meth:`JointSource.status` in its health.

:class:`MocapSource` = :class:`~nodes.estimator.client.NatNetClient` + the calibrated
:class:`~nodes.estimator.joints.JointEstimator`, reconstructing in the client's reader thread
the moment a frame arrives (so the arrival-to-estimate time is the reconstruction's time only)
and keeping the latest sample for the consumer (latest-only: a slow consumer never sees stale
frames queue up).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..arm.description import ArmDescription
from . import natnet as nn
from .calibration import MocapCalibration
from .client import ClientEvent, ClientStats, NatNetClient, NatNetClientParams, ReceivedFrame
from .joints import JointEstimate, JointEstimator, VelocityFilterParams


@dataclass(frozen=True, slots=True)
class SourceSample:
    """One estimate, its source-specific raw data (mocap: the :class:`ReceivedFrame`) and the
    host monotonic time [ns] at which the estimate was ready."""

    estimate: JointEstimate
    raw: object
    t_ready_mono_ns: int


@dataclass(frozen=True, slots=True)
class SourceStatus:
    """``state``: "starting", "ok", "degraded" (some joints invalid), "lost" (no data)."""

    source: str
    state: str
    samples: int
    errors: int
    detail: str


class JointSource(Protocol):
    """What the estimator node needs from a sensor source."""

    name: str                       # "mocap" | "hall" | "sim": JointState.source

    def start(self) -> None: ...
    def stop(self) -> None: ...

    def latest(self, timeout_s: float) -> SourceSample | None:
        """The newest sample not yet returned, waiting up to ``timeout_s``; None if none came."""

    def status(self) -> SourceStatus: ...


def frame_body_arrays(frame: nn.FrameOfData, body_ids: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p (B, 3), quat_xyzw (B, 4), tracked (B,)) for ``body_ids`` from a frame; a body missing
    from the frame is untracked, other bodies in the frame are ignored."""
    index = {int(i): k for k, i in enumerate(body_ids)}
    p = np.zeros((len(body_ids), 3))
    q = np.zeros((len(body_ids), 4))
    q[:, 3] = 1.0
    tracked = np.zeros(len(body_ids), dtype=bool)
    for rb in frame.rigid_bodies:
        k = index.get(rb.id)
        if k is not None:
            p[k] = rb.position
            q[k] = rb.orientation
            tracked[k] = rb.tracking_valid
    return p, q, tracked


class MocapSource:
    """Joint estimates from Motive (or the emulator) over NatNet."""

    name = "mocap"

    def __init__(self, arm: ArmDescription, client_params: NatNetClientParams | None = None,
                 calibration: MocapCalibration | None = None,
                 velocity: VelocityFilterParams | None = None, *,
                 on_sample: Callable[[SourceSample], None] | None = None,
                 on_event: Callable[[ClientEvent], None] | None = None) -> None:
        self.estimator = JointEstimator(arm, calibration, velocity or VelocityFilterParams())
        self._ids = self.estimator.body_ids
        self._index = {int(i): k for k, i in enumerate(self._ids)}
        self._on_sample = on_sample
        self._cond = threading.Condition()
        self._latest: SourceSample | None = None
        self._fresh = False
        self._samples = 0
        self._invalid_joints = 0
        self.client = NatNetClient(client_params or NatNetClientParams(), on_frame=self._frame,
                                   on_event=on_event)

    def start(self) -> None:
        self.client.start()

    def stop(self) -> None:
        self.client.stop()

    def __enter__(self) -> MocapSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _frame(self, rf: ReceivedFrame) -> None:
        n_b = len(self._ids)
        p = [[0.0, 0.0, 0.0]] * n_b
        q = [[0.0, 0.0, 0.0, 1.0]] * n_b
        tracked = [False] * n_b
        index = self._index
        for rb in rf.frame.rigid_bodies:
            k = index.get(rb.id)
            if k is not None:
                p[k] = rb.position
                q[k] = rb.orientation
                tracked[k] = bool(rb.params & 1)
        est = self.estimator.update(p, q, tracked, frame=rf.frame.frame_number,
                                    t_meas_mono_ns=rf.t_meas_mono_ns,
                                    t_meas_wall_ns=rf.t_meas_wall_ns)
        sample = SourceSample(est, rf, time.monotonic_ns())
        with self._cond:
            self._latest = sample
            self._fresh = True
            self._samples += 1
            self._invalid_joints = int((~est.valid).sum())
            self._cond.notify_all()
        if self._on_sample is not None:
            self._on_sample(sample)

    def latest(self, timeout_s: float) -> SourceSample | None:
        with self._cond:
            if not self._fresh:
                self._cond.wait_for(lambda: self._fresh, timeout_s)
            if not self._fresh:
                return None
            self._fresh = False
            return self._latest

    def client_stats(self) -> ClientStats:
        return self.client.stats()

    def status(self) -> SourceStatus:
        st = self.client.stats()
        with self._cond:
            samples, invalid = self._samples, self._invalid_joints
        if st.state in ("lost", "connecting", "stopped"):
            state = "lost" if st.state == "lost" else "starting"
        elif samples == 0:
            state = "starting"
        else:
            state = "degraded" if invalid else "ok"
        detail = (f"NatNet {st.state}, {st.frames} frames, {st.frames_missed} missed, "
                  f"{st.decode_errors} decode errors, {invalid} joints invalid, {st.passed_over} "
                  "passed over (this reader behind: a newer one queued)")
        if st.last_error:
            detail += f"; last error: {st.last_error}"
        if st.foreign_packets:
            detail += (f"; {st.foreign_packets} packets from foreign NatNet sources ignored "
                       f"(last: {st.last_foreign})")
        if st.state == "connecting" and st.frames == 0:
            p = self.client.params
            detail += (f"; no NatNet server answers at {p.server_address}:{p.command_port}: is Motive "
                       "running with streaming on (Edit > Settings > Streaming), on this network? "
                       "In simulation: is the sim node running (`umarm up sim`)?")
        return SourceStatus(self.name, state, samples, st.decode_errors + st.socket_errors, detail)
