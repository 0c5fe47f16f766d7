"""The base's orientation from the IMU: the attitude filter fed by the ICM-20948 driver reading
the emulated chip (its noise and seeded bias), the chip fed by a wearer's motion file; the
filter's orientation against the motion's truth."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from nodes.arm.rotations import matrix_from_quat_wxyz, matrix_from_rpy
from nodes.imu import icm20948 as icm
from nodes.imu.attitude import G_M_S2, AttitudeFilter, AttitudeParams
from nodes.sim.base_motion import load_base_motion
from nodes.sim.imu import icm20948_bus

MOTIONS = Path(__file__).resolve().parent.parent / "deploy" / "motions"


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


def _angle(ra, rb) -> float:
    return math.acos(max(-1.0, min(1.0, (np.trace(ra.T @ rb) - 1.0) / 2.0)))


def _tilt(ra, rb) -> float:
    """Angle between the two frames' "up" (roll and pitch together; yaw left out)."""
    return math.acos(max(-1.0, min(1.0, float(ra[2] @ rb[2]))))       # R^T z: the world's up, seen


def test_a_tilted_base_is_found_and_a_known_bias_is_kept():
    f = AttitudeFilter(AttitudeParams(still_s=0.2))
    bias = np.array([0.001, -0.002, 0.003])
    r = matrix_from_rpy([math.radians(10.0), math.radians(-5.0), 0.0])
    for _ in range(40):
        f.update(r.T @ [0.0, 0.0, G_M_S2], bias, 0.01)
    assert f.aligned and np.allclose(f.bias_rad_s, bias)
    r0 = matrix_from_quat_wxyz(f.q_wxyz)
    assert _tilt(r0, r) < 1e-6                           # the yaw is its own choice
    for _ in range(1000):
        f.update(r.T @ [0.0, 0.0, G_M_S2], bias, 0.01)
    assert _angle(matrix_from_quat_wxyz(f.q_wxyz), r0) < 1e-6       # and stays


def test_a_start_while_moving_waits_for_a_still_window():
    f = AttitudeFilter(AttitudeParams(still_s=0.5))
    for k in range(100):                                    # 1 s of rocking: not still
        f.update([0.0, 0.0, G_M_S2], [0.3 * math.sin(k / 5), 0.0, 0.0], 0.01)
    assert not f.aligned and f.still_restarts >= 1 and f.yaw_sigma_rad == math.pi
    for _ in range(60):
        f.update([0.0, 0.0, G_M_S2], [0.0, 0.0, 0.0], 0.01)
    assert f.aligned


def test_a_trembling_body_aligns_on_the_angle_test_and_a_moved_one_does_not():
    """The inchworm's tremble: 0.04 rad/s rms at 6 Hz about a fixed pose, over a known bias. The
    rate-spread test never calls it still; the angle test does (it goes nowhere: 1 mrad), and
    the mean rate is the bias. A 20 deg turn in the window is refused by both. (A turn at one
    constant rate over the whole window would pass both: a gyro alone cannot tell it from bias.)"""
    bias = np.array([0.002, -0.001, 0.003])
    dt = 0.01

    def run(params, rate):
        f = AttitudeFilter(params)
        for k in range(600):
            f.update([0.0, 0.0, G_M_S2], bias + rate(k * dt), dt)
        return f

    def tremble(t):
        return 0.04 * math.sqrt(2.0) * np.array([math.sin(2 * math.pi * 6 * t), math.cos(2 * math.pi * 5 * t),
                                                   math.sin(2 * math.pi * 7 * t + 1.0)])

    rate_test = AttitudeParams(still_s=2.0, still_max_rate_std_rad_s=0.02)
    angle_test = AttitudeParams(still_s=2.0, still_max_angle_rad=0.01)
    assert not run(rate_test, tremble).aligned
    f = run(angle_test, tremble)
    assert f.aligned and f.still_excursion_rad < 0.003, f.still_excursion_rad
    assert np.allclose(f.bias_rad_s, bias, atol=5e-4), f.bias_rad_s

    def turned(t):                  # 20 deg about z in the first second, then nothing
        return np.array([0.0, 0.0, math.radians(20.0) if t < 1.0 else 0.0])
    f = run(angle_test, turned)
    assert f.still_restarts == 1 and f.aligned, f.still_restarts     # the next window was still
    assert np.allclose(f.bias_rad_s, bias, atol=1e-9)                 # and the turn is not in the bias
    assert run(rate_test, turned).still_restarts >= 1


@pytest.mark.parametrize("name,calibrated,tilt_deg", [("walk", True, 1.0), ("bend", True, 1.0),
                                                      ("walk", False, None)])
def test_the_filter_tracks_a_wearers_motion_through_the_emulated_chip(name, calibrated, tilt_deg):
    """3 s standing still, then the motion; the chip's seeded gyro bias (up to 5 dps), its
    accelerometer offset (up to 50 mg: calibrated away, or not) and noise. Roll and pitch stay
    within ``tilt_deg`` of the truth (uncalibrated: the tilt the offset gives, plus 2 deg); yaw
    within the filter's own bound."""
    motion = load_base_motion(MOTIONS / f"{name}.csv")
    clock = FakeClock()
    still = 3.0                   # the filter takes its first 2 s (still_s) of it

    def truth(t: float):
        u = min(max(t - still, 0.0), motion.duration_s)
        acc, w, r = motion.kinematics(u)
        if t < still:
            acc, w = np.zeros(3), np.zeros(3)
        return r.T @ (acc + [0.0, 0.0, G_M_S2]), (w if t >= still else np.zeros(3)), r

    bus, emu = icm20948_bus(clock, lambda t: truth(t)[:2])
    params = icm.Icm20948Params(gyro_smplrt_div=10, accel_smplrt_div=10)       # ~102 Hz
    drv = icm.Icm20948(bus, params, clock=clock, sleep=clock.sleep)
    offset = tuple(emu.accel_bias_g * G_M_S2) if calibrated else (0.0, 0.0, 0.0)
    if tilt_deg is None:
        tilt_deg = math.degrees(math.atan(float(np.linalg.norm(emu.accel_bias_g[:2])))) + 2.0
    f = AttitudeFilter(AttitudeParams(accel_offset_mps2=offset))
    t_last = None
    tilt, yaw_excess = [], []
    while clock.t < still + min(motion.duration_s, 20.0):
        r = drv.read()
        assert r.health in ("ok", "reset") or clock.t < 0.1, r.health
        if r.health != "ok":
            continue
        dt = 0.0 if t_last is None else r.t_s - t_last
        t_last = r.t_s
        q = f.update(r.accel_mps2, r.gyro_radps, dt)
        if f.aligned and clock.t > still + 0.5:
            r_true = truth(clock.t)[2]
            r_est = matrix_from_quat_wxyz(q)
            tilt.append(_tilt(r_est, r_true))
            yaw_excess.append(_angle(r_est, r_true) - tilt[-1] - f.yaw_sigma_rad)
    assert f.aligned and len(tilt) > 700
    assert math.degrees(max(tilt)) < tilt_deg, math.degrees(max(tilt))
    assert max(yaw_excess) < math.radians(0.5), math.degrees(max(yaw_excess))
