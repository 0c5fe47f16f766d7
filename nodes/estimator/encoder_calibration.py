"""Calibration of the joint angle sensors: raw magnet angle -> joint angle, per sensor.

Sensor i reads the magnet on joint i's shaft. Mounted, its raw angle ``m`` [rad, 0..2 pi) is

    m = direction * q + theta0 + e(m) + noise          (mod 2 pi)

with ``direction`` +1 or -1 (which way the chip faces), ``theta0`` where the magnet sits at q = 0
(a magnet is glued at any angle) and ``e`` the eccentricity error over the magnet's turn, first
and second harmonics (magnet off-centre, tilted). The calibration stores, per sensor, the
direction, a zero ``zero_rad`` (the reading at q = 0) and a correction

    h(m) = b0 + c1 cos m + s1 sin m + c2 cos 2m + s2 sin 2m            [rad]

so that ``q = direction * wrap(m - zero_rad - h(m))`` (:func:`joint_angles_rad`). Two ways to
get it (``umarm calibrate encoders``):

- ``zero`` (:func:`fit_zero`): the arm held at q = 0 (hanging straight, vented); the zero is the
  circular mean of each sensor's readings, the directions come from the arm description's
  ``[encoders] direction``, and h = 0. What is left is the harmonic error itself, up to the
  sensor's +-0.8 deg integral non-linearity (14 mrad) near the ends of the joint range.
- ``sweep`` (:func:`fit_sweep`): with a mocap volume, the arm visits poses across its range while
  both the sensors and the mocap estimator measure; per sensor the direction (sign of the
  correlation), then h by least squares against the mocap angles. Over a joint range of
  +-0.3 rad (a tenth of the magnet's turn) the five harmonic terms are nearly collinear, so the
  fit is ridge-regularised towards small harmonics (prior 10 mrad, readings 1 mrad): it recovers
  the error *curve* over the range the joint can reach, not each coefficient, which only a full
  turn identifies (a sensor on a rotary bench before mounting: the same function, full-turn data).
  The direction is the one (of +-1) that leaves the reading least spread about a constant.
  The sweep also checks the wiring: a sensor that follows some other joint than its own is
  refused, naming both.

The file (TOML) records the arm's name and :attr:`~nodes.arm.description.ArmDescription.digest`;
the estimator refuses a file made for another arm description (:func:`load_encoder_calibration`)::

    arm = "umarm"
    arm_digest = "fcd56e87187662ec"
    method = "sweep"
    created = "2026-12-16T12:00:00Z"
    samples = 24
    [[sensor]]
    joint = "s1_top_a"
    direction = 1
    zero_rad = 2.7183
    harmonics_rad = [0.0, 0.0, 0.0, 0.0, 0.0]   # b0, c1, s1, c2, s2
    residual_rms_rad = 0.0002                    # against the reference, for the record
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..arm.description import ArmDescription
from ..config import load_toml, parse
from ..errors import ConfigError, UmarmError

TWO_PI = 2.0 * math.pi
N_TERMS = 5                    # b0, c1, s1, c2, s2
RAD_PER_COUNT = TWO_PI / (1 << 14)


class EncoderCalibrationError(UmarmError):
    """The captured data cannot give a calibration; the message names the sensor and why."""


def _finite(v: float) -> str | None:
    return None if math.isfinite(v) else f"must be finite, got {v}"


@dataclass(frozen=True)
class SensorCalibration:
    """One sensor: how its raw angle maps to its joint's angle (module docstring)."""

    joint: str
    direction: int = field(metadata={"check": lambda d: None if d in (1, -1) else f"must be 1 or -1, got {d}"
                                     })
    zero_rad: float = field(metadata={"check": _finite})
    harmonics_rad: tuple[float, ...] = (0.0,) * N_TERMS
    residual_rms_rad: float = 0.0

    def __post_init__(self) -> None:
        if len(self.harmonics_rad) != N_TERMS or not all(map(math.isfinite, self.harmonics_rad)):
            raise ValueError(f"harmonics_rad needs {N_TERMS} finite values (b0, c1, s1, c2, s2), "
                             f"got {list(self.harmonics_rad)}")


@dataclass(frozen=True)
class EncoderCalibration:
    """All sensors of one arm, in joint order."""

    arm: str
    arm_digest: str
    sensor: tuple[SensorCalibration, ...]
    method: str = "zero"
    created: str = ""
    samples: int = 0

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(direction (n,), zero_rad (n,), harmonics (n, 5)) for :func:`joint_angles_rad`."""
        return (np.array([s.direction for s in self.sensor], dtype=float),
                np.array([s.zero_rad for s in self.sensor], dtype=float),
                np.array([s.harmonics_rad for s in self.sensor], dtype=float))


def wrap_rad(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return -np.mod(-np.asarray(a, dtype=float) + math.pi, TWO_PI) + math.pi


def basis(m_rad: np.ndarray) -> np.ndarray:
    """(..., 5) the correction's terms at raw angles ``m_rad``: 1, cos m, sin m, cos 2m, sin 2m."""
    m = np.asarray(m_rad, dtype=float)
    c, s = np.cos(m), np.sin(m)
    return np.stack([np.ones_like(m), c, s, c * c - s * s, 2.0 * s * c], axis=-1)


def joint_angles_rad(m_rad: np.ndarray, direction: np.ndarray, zero_rad: np.ndarray,
                     harmonics: np.ndarray) -> np.ndarray:
    """Joint angles [rad] from raw sensor angles ``m_rad`` (..., n) with one calibration's arrays
    (:meth:`EncoderCalibration.arrays`)."""
    m = np.asarray(m_rad, dtype=float)
    c, s = np.cos(m), np.sin(m)
    hc = harmonics.T                                   # the terms written out: 12 values a call
    h = hc[0] + hc[1] * c + hc[2] * s + hc[3] * (c * c - s * s) + hc[4] * (2.0 * s * c)
    x = m - zero_rad - h
    return direction * (x - TWO_PI * np.floor((x + math.pi) / TWO_PI))


def _circular_mean(a: np.ndarray) -> float:
    return float(np.mod(math.atan2(np.sin(a).mean(), np.cos(a).mean()), TWO_PI))


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def fit_zero(arm: ArmDescription, m_rad: np.ndarray, valid: np.ndarray | None = None, *,
             max_spread_rad: float = 0.01) -> EncoderCalibration:
    """The zero calibration from readings ``m_rad`` (N, n) [rad] taken with the arm at q = 0.

    Refuses (:class:`EncoderCalibrationError`, naming the sensor) a sensor with no valid
    reading, or whose readings spread more than ``max_spread_rad`` (RMS about their mean: the
    arm moved, or the magnet is loose)."""
    m = np.atleast_2d(np.asarray(m_rad, dtype=float))
    n = arm.n_joints
    if m.shape[1] != n:
        raise EncoderCalibrationError(f"{m.shape[1]} sensors read, the arm has {n} joints")
    ok = np.ones(m.shape, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    names = arm.joint_names()
    out = []
    for i in range(n):
        a = m[ok[:, i], i]
        if a.size == 0:
            raise EncoderCalibrationError(f"sensor {i} ({names[i]}) gave no valid reading: check "
                                          "its magnet and cable (`umarm doctor`)")
        z = _circular_mean(a)
        spread = float(np.sqrt(np.mean(wrap_rad(a - z) ** 2)))
        if spread > max_spread_rad:
            raise EncoderCalibrationError(
                f"sensor {i} ({names[i]}) spread {spread * 1e3:.1f} mrad RMS during the capture "
                f"(limit {max_spread_rad * 1e3:.1f} mrad): hold the arm still at q = 0")
        out.append(SensorCalibration(names[i], int(arm.encoder_directions[i]), z,
                                     (0.0,) * N_TERMS, spread))
    return EncoderCalibration(arm.name, arm.digest, tuple(out), "zero", _now(), int(m.shape[0]))


def fit_sweep(arm: ArmDescription, m_rad: np.ndarray, q_ref_rad: np.ndarray,
              valid: np.ndarray | None = None, *, reference_sigma_rad: float = 1e-3,
              prior_rad: float = 0.01, min_span_rad: float = 0.1,
              max_residual_rad: float = 0.005) -> EncoderCalibration:
    """The sweep calibration from raw readings ``m_rad`` (N, n) and reference joint angles
    ``q_ref_rad`` (N, n) taken at the same times (poses held still, each averaged).

    Per sensor: the direction (and the joint it follows) is the one that leaves its reading
    the least spread about a constant offset; the correction is a ridge least-squares fit
    (prior ``prior_rad`` on the harmonic terms against the reference's ``reference_sigma_rad``).
    Refuses a sensor whose joint spanned less than ``min_span_rad``, that follows another joint
    better than its own (swapped cables), or that fits worse than ``max_residual_rad`` RMS."""
    m = np.asarray(m_rad, dtype=float)
    q = np.asarray(q_ref_rad, dtype=float)
    n = arm.n_joints
    if m.ndim != 2 or m.shape != q.shape or m.shape[1] != n:
        raise EncoderCalibrationError(f"need (N, {n}) readings and references, got {m.shape} and "
                                      f"{q.shape}")
    ok = np.isfinite(q) & np.isfinite(m)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    names = arm.joint_names()
    out = []
    for i in range(n):
        k = ok[:, i]
        if k.sum() < 2 * N_TERMS:
            raise EncoderCalibrationError(f"sensor {i} ({names[i]}): {int(k.sum())} valid samples, "
                                          f"need at least {2 * N_TERMS}")
        mi, qi = m[k, i], q[k, i]
        span = float(qi.max() - qi.min())
        if span < min_span_rad:
            raise EncoderCalibrationError(
                f"joint {i} ({names[i]}) moved {span:.3f} rad in the sweep, need {min_span_rad} "
                "rad: give the sweep more poses or a wider range")
        # which joint and which way: the (joint, direction) that leaves the reading the least
        # spread about a constant offset (circular: works over a short arc and a whole turn)
        spread = np.array([[_spread(mi - d * q[k, j]) for d in (1, -1)] for j in range(n)])
        j_best, d_best = np.unravel_index(int(np.argmin(spread)), spread.shape)
        if j_best != i and spread[j_best, d_best] < 0.5 * spread[i].min():
            raise EncoderCalibrationError(
                f"sensor {i} follows joint {j_best} ({names[j_best]}, spread "
                f"{spread[j_best, d_best] * 1e3:.1f} mrad) better than its own joint {i} "
                f"({names[i]}, {spread[i].min() * 1e3:.1f} mrad): the sensors are wired out of "
                "joint order")
        d = 1 if spread[i, 0] <= spread[i, 1] else -1
        zero = _circular_mean(mi - d * qi)              # the reading at q = 0
        y = wrap_rad(mi - zero - d * qi)                # = h(m), what the correction must remove
        phi = basis(mi)
        lam = np.full(N_TERMS, (reference_sigma_rad / prior_rad) ** 2)
        lam[0] = 0.0
        b = np.linalg.solve(phi.T @ phi + np.diag(lam * k.sum()), phi.T @ y)
        res = y - phi @ b
        rms = float(np.sqrt(np.mean(res ** 2)))
        if rms > max_residual_rad:
            raise EncoderCalibrationError(
                f"sensor {i} ({names[i]}) fits its joint to {rms * 1e3:.1f} mrad RMS (limit "
                f"{max_residual_rad * 1e3:.1f}): the magnet slips, or the reference is bad")
        out.append(SensorCalibration(names[i], d, zero, tuple(float(x) for x in b), rms))
    return EncoderCalibration(arm.name, arm.digest, tuple(out), "sweep", _now(), int(m.shape[0]))


def _spread(a: np.ndarray) -> float:
    """RMS of angles about their circular mean [rad]."""
    return float(np.sqrt(np.mean(wrap_rad(a - _circular_mean(a)) ** 2)))


def directions_disagree(cal: EncoderCalibration, arm: ArmDescription) -> list[int]:
    """Sensors whose calibrated direction differs from the arm description's ``[encoders]``."""
    return [i for i, s in enumerate(cal.sensor) if s.direction != int(arm.encoder_directions[i])]


def save_encoder_calibration(path: str | Path, cal: EncoderCalibration) -> None:
    """Write ``cal`` as TOML, atomically (a reader never sees half a file)."""
    lines = [f"arm = {_q(cal.arm)}", f"arm_digest = {_q(cal.arm_digest)}", f"method = {_q(cal.method)}",
             f"created = {_q(cal.created)}", f"samples = {cal.samples}"]
    for s in cal.sensor:
        lines += ["", "[[sensor]]", f"joint = {_q(s.joint)}", f"direction = {s.direction}",
                  f"zero_rad = {s.zero_rad!r}",
                  "harmonics_rad = [" + ", ".join(repr(float(x)) for x in s.harmonics_rad) + "]",
                  f"residual_rms_rad = {s.residual_rms_rad!r}"]
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)


def _q(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def load_encoder_calibration(path: str | Path, arm: ArmDescription) -> EncoderCalibration:
    """Read and check a calibration file against ``arm``: refused (:class:`ConfigError` naming
    the file and key) when it belongs to another arm, another version of this arm's description,
    or has the wrong sensors."""
    path = Path(path)
    cal = parse(EncoderCalibration, load_toml(path), file=path)
    if cal.arm != arm.name:
        raise ConfigError(path, "arm", f"calibration of arm {cal.arm!r}, this arm is {arm.name!r}")
    if cal.arm_digest != arm.digest:
        raise ConfigError(path, "arm_digest",
                          f"made for another version of the arm description ({cal.arm_digest}; "
                          f"{arm.file} is now {arm.digest}): recalibrate with `umarm calibrate "
                          "encoders`")
    names = arm.joint_names()
    if [s.joint for s in cal.sensor] != names:
        raise ConfigError(path, "sensor", f"sensors {[s.joint for s in cal.sensor]} do not match "
                          f"the arm's joints {names}")
    return cal
