"""The base's orientation from its IMU: a Mahony complementary filter, pure functions of the
samples (the node feeds it; the tests feed it the emulated chip).

``q`` (w, x, y, z) rotates the base frame into the world (z up). Each sample: the gyro rate
less the bias estimate, plus a correction ``kp e`` that turns the predicted "up" (the world z
axis seen in the base frame) towards the measured specific force's direction, integrated over
the sample interval; the bias estimate integrates ``-ki e``. The accelerometer is trusted only
when its magnitude is within ``accel_gate_g`` of 1 g (a wearer's steps and a bend add up to
~0.3 g; beyond the gate the filter runs on the gyro alone).

What drifts, honestly: roll and pitch are held to gravity (error bounded: the accelerometer's
offset -- up to ~2.9 deg uncalibrated, ``accel_offset_mps2`` removes it -- plus the gravity
direction's error under motion, about ``accel_gate_g`` rad at worst, averaged down by the
filter's ~1/kp s time constant). Yaw, the rotation about gravity, is not observable without a
magnetometer: it drifts at the residual gyro bias about the vertical. The bias is measured
while the base stands still at start (``still_s``; its residual is the noise averaged over the
window, ~0.015 dps/√Hz / √still_s, ~0.01 dps for 2 s), so the yaw error grows by at most
``yaw_rate_bound_rad_s`` x the time since: ~0.6 deg a minute at the defaults (the part's bias
instability adds a few deg/h). :attr:`AttitudeFilter.yaw_sigma_rad` reports that bound. Position
is not estimated at all (double integration of the accelerometer drifts quadratically): a
world-frame hold compensates the base's rotation about the mount, not the wearer's translation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..arm.rotations import (
    matrix_from_quat_wxyz,
    quat_integrate_wxyz,
    quat_wxyz_from_matrix,
    rotation_between,
)
from ..config import non_negative, positive

G_M_S2 = 9.80665


@dataclass(frozen=True)
class AttitudeParams:
    """``[nodes.imu.params.attitude]``: the filter's gains and its start-up."""

    kp: float = field(default=1.0, metadata={"check": non_negative})        # [1/s]: ~1 s to trust gravity
    ki: float = field(default=0.02, metadata={"check": non_negative})       # [1/s²]: bias, roll/pitch axes
    accel_gate_g: float = field(default=0.15, metadata={"check": positive})
    # Stand still this long at start: the gyro bias is the mean rate, "up" the mean force [s].
    still_s: float = field(default=2.0, metadata={"check": non_negative})
    # The start-up window is not "still" if the rate's spread exceeds this [rad/s] (someone moved).
    still_max_rate_std_rad_s: float = field(default=0.02, metadata={"check": positive})
    # > 0: "still" means instead that the orientation stayed within this [rad] of where it was
    # (the rate less its mean, integrated, on every axis). A body that trembles about a pose --
    # the inchworm on its legs, its valves switching -- has a large rate spread but goes nowhere,
    # and its mean rate is the bias all the same; someone moving the base turns it by far more.
    still_max_angle_rad: float = field(default=0.0, metadata={"check": non_negative})
    # The gyro's bias drift after the still window [rad/s], for the yaw bound (0.003 dps/s ~ the
    # part's typical instability, integrated over a few minutes, plus the window's residual).
    yaw_rate_bound_rad_s: float = field(default=math.radians(0.01), metadata={"check": non_negative})
    # The accelerometer's offsets [m/s²] from a calibration (six still poses), subtracted from
    # each sample. Uncalibrated, the part's zero-g offset (up to ±50 mg) tilts "up" by up to
    # ~2.9 deg: the floor of the roll/pitch error.
    accel_offset_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)


class AttitudeFilter:
    """Feed :meth:`update` every sample; :attr:`q_wxyz` is the base's orientation once
    :attr:`aligned` (after the still window)."""

    def __init__(self, params: AttitudeParams | None = None) -> None:
        self.p = params or AttitudeParams()
        self._offset = np.asarray(self.p.accel_offset_mps2, dtype=float)
        self.q_wxyz = np.array([1.0, 0.0, 0.0, 0.0])
        self.bias_rad_s = np.zeros(3)
        self.aligned = False
        self.still_restarts = 0          # start-up windows thrown away because the base moved
        self._acc: list[np.ndarray] = []
        self._gyr: list[np.ndarray] = []
        self._dt: list[float] = []
        self.still_excursion_rad = math.nan      # the last window's, with still_max_angle_rad
        self._t_window = 0.0
        self._t_aligned = 0.0
        self.t_s = 0.0
        self.accel_used = 0
        self.accel_gated = 0

    @property
    def yaw_sigma_rad(self) -> float:
        """Bound on the yaw error accumulated since alignment [rad] (module docstring)."""
        return self.p.yaw_rate_bound_rad_s * max(0.0, self.t_s - self._t_aligned) if self.aligned else math.pi

    def update(self, accel_mps2, gyro_rad_s, dt_s: float) -> np.ndarray:
        """One sample (specific force [m/s²] and rate [rad/s], base frame) ``dt_s`` after the
        last; returns ``q_wxyz``."""
        f = np.asarray(accel_mps2, dtype=float) - self._offset
        w = np.asarray(gyro_rad_s, dtype=float)
        self.t_s += dt_s
        if not self.aligned:
            self._align(f, w, dt_s)
            return self.q_wxyz
        e = np.zeros(3)
        nf = float(np.linalg.norm(f))
        if abs(nf / G_M_S2 - 1.0) <= self.p.accel_gate_g:
            up_meas = f / nf
            up_pred = matrix_from_quat_wxyz(self.q_wxyz).T @ np.array([0.0, 0.0, 1.0])
            e = np.cross(up_meas, up_pred)
            self.accel_used += 1
        else:
            self.accel_gated += 1
        self.bias_rad_s -= self.p.ki * e * dt_s
        omega = w - self.bias_rad_s + self.p.kp * e
        self.q_wxyz = quat_integrate_wxyz(self.q_wxyz, omega, dt_s)
        return self.q_wxyz

    def _align(self, f: np.ndarray, w: np.ndarray, dt_s: float) -> None:
        self._acc.append(f)
        self._gyr.append(w)
        self._dt.append(dt_s)
        self._t_window += dt_s
        if self._t_window < self.p.still_s:
            return
        gyr = np.array(self._gyr)
        if len(gyr) > 1 and not self._still(gyr, np.array(self._dt)):
            self.still_restarts += 1             # it moved: start the window again
            self._acc, self._gyr, self._dt, self._t_window = [], [], [], 0.0
            return
        self.bias_rad_s = gyr.mean(axis=0)
        up = np.mean(self._acc, axis=0)
        # the rotation taking the base's measured "up" onto the world's z, yaw 0 (unobservable)
        r_wb = rotation_between(up / np.linalg.norm(up), np.array([0.0, 0.0, 1.0]))
        self.q_wxyz = quat_wxyz_from_matrix(r_wb)
        self.aligned = True
        self._t_aligned = self.t_s
        self._acc, self._gyr, self._dt = [], [], []

    def _still(self, gyr: np.ndarray, dt: np.ndarray) -> bool:
        if self.p.still_max_angle_rad <= 0.0:
            return float(gyr.std(axis=0).max()) <= self.p.still_max_rate_std_rad_s
        excursion = np.cumsum((gyr - gyr.mean(axis=0)) * dt[:, None], axis=0)
        self.still_excursion_rad = float(np.abs(excursion).max())
        return self.still_excursion_rad <= self.p.still_max_angle_rad
