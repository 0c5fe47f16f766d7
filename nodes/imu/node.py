"""The imu node: the base's orientation, rate and specific force on ``state/base``.

The ICM-20948 on the onboard computer's I2C bus (``device``: ``/dev/i2c-1``, or the simulator's
``unix:///...`` socket, where the chip is fed by the replayed base motion) is read sample by
sample in this node's loop (each read waits for the chip's data-ready flag, a few ms at most),
every sample goes through the attitude filter (``nodes/imu/attitude.py``: what drifts and how it
is bounded), and every ``1 / publish_hz`` the state is published. A node of its own, as the
power node is, so a stalled I2C transfer never delays the bridge's or the controller's loop.

Health on the message: ``aligning`` while the start-up still window runs (stand still),
``nak`` / ``stale`` / ``reset`` as the driver reports the chip, ``absent`` while the bus cannot
be opened; the orientation is published only when ``ok``. The chip's axes are the base's unless
``mount_rpy_rad`` says how the board is turned on the rig.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from schemas import BaseState

from ..arm.rotations import matrix_from_rpy
from ..config import parse, positive
from ..errors import ConfigError
from ..runtime import Node, NodeContext, main_for
from .attitude import AttitudeFilter, AttitudeParams
from .icm20948 import Icm20948, Icm20948Params, ImuBusError, ImuConfigError, ImuError

REOPEN_AFTER_NAKS = 50           # consecutive NAKs before the bus is closed and reopened


@dataclass(frozen=True)
class ImuNodeParams:
    """``[nodes.imu.params]``."""

    # The I2C bus: "/dev/i2c-1" (or "1") on the onboard computer, "unix:///path" for the sim's.
    device: str = ""
    chip: dict = field(default_factory=dict)            # Icm20948Params
    attitude: dict = field(default_factory=dict)        # AttitudeParams
    publish_hz: float = field(default=100.0, metadata={"check": positive})
    # How the chip's axes sit in the base frame (roll, pitch, yaw about fixed x, y, z) [rad].
    mount_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)


class ImuNode:
    def __init__(self, ctx: NodeContext, *, bus=None) -> None:
        self.ctx = ctx
        self.p = p = ctx.parse_params(ImuNodeParams)
        key, file = f"nodes.{ctx.name}.params", ctx.profile.file
        if not p.device and bus is None:
            raise ConfigError(file, f"{key}.device", "the I2C bus the IMU is on, e.g. \"/dev/i2c-1\"")
        try:
            # data-ready polled every 2 ms, not the driver's 0.5 ms: each poll is a bus transfer
            # (on the simulator's socket, a round trip through the sim's process)
            self.chip_params = parse(Icm20948Params, {"poll_s": 0.002, **p.chip}, file=file,
                                     key=f"{key}.chip")
        except ImuConfigError as e:
            raise ConfigError(file, f"{key}.chip", str(e)) from e
        self.filter = AttitudeFilter(parse(AttitudeParams, p.attitude, file=file, key=f"{key}.attitude"))
        self.r_base_chip = matrix_from_rpy(p.mount_rpy_rad)
        self.node = node = Node(ctx)
        self.log = node.log
        self.pub = node.publisher(BaseState, express=True)
        self.bus = bus
        self.chip: Icm20948 | None = Icm20948(bus, self.chip_params) if bus is not None else None
        self.bus_error = ""
        self.naks = 0
        self.health = "absent"
        self.t_last: float | None = None
        self.last = None
        self.samples = 0
        node.every(1.0 / self.chip_params.gyro_odr_hz, self.read)     # each read waits for its sample
        node.every(1.0 / p.publish_hz, self.publish)
        node.on_close(self._close)

    def _open(self) -> Icm20948 | None:
        if self.chip is None:
            from ..power.i2c_link import open_i2c
            try:
                self.bus = open_i2c(self.p.device)
            except OSError as e:
                msg = f"cannot open the I2C bus {self.p.device!r}: {e}"
                if msg != self.bus_error:
                    self.log.error("%s (retrying)", msg)
                    self.bus_error = msg
                return None
            self.bus_error = ""
            self.chip = Icm20948(self.bus, self.chip_params)
            self.log.info("IMU on %s at 0x%02x", self.p.device, self.chip_params.address)
        return self.chip

    def read(self) -> None:
        chip = self._open()
        if chip is None:
            self.health = "absent"
            return
        try:
            r = chip.read()
        except ImuBusError as e:               # the adapter went away: reopen it
            self.log.error("IMU: %s: reopening the bus", e)
            self._close()
            self.health = "absent"
            return
        except ImuError as e:                  # not an ICM-20948, or a register that did not take
            if str(e) != self.bus_error:
                self.log.error("IMU: %s", e)
                self.bus_error = str(e)
            self.health = "absent"
            return
        self.naks = self.naks + 1 if r.health == "nak" else 0
        if self.naks >= REOPEN_AFTER_NAKS:
            self.log.warning("the IMU NAKed %d reads in a row: reopening %s", self.naks, self.p.device)
            self._close()
            self.naks = 0
        if r.health != "ok":
            if r.health != self.health:
                self.log.warning("IMU %s", r.health)
            self.health = r.health
            if r.health == "reset":
                self.t_last = None               # the chip restarted: no interval across it
            return
        f = self.r_base_chip @ np.asarray(r.accel_mps2)
        w = self.r_base_chip @ np.asarray(r.gyro_radps)
        dt = 0.0 if self.t_last is None else min(r.t_s - self.t_last, 0.1)
        self.t_last = r.t_s
        was, restarts = self.filter.aligned, self.filter.still_restarts
        q = self.filter.update(f, w, dt)
        self.samples += 1
        if self.filter.still_restarts > restarts:
            # why it is not aligning yet, for whoever watches the log (once per window)
            self.log.info("IMU still window %d refused: the base moved (%s)", self.filter.still_restarts,
                          f"turned {self.filter.still_excursion_rad:.4f} rad"
                          if self.filter.p.still_max_angle_rad > 0 else "rate spread above the limit")
        if self.filter.aligned and not was:
            self.log.info("IMU aligned: gravity %.2f m/s², gyro bias %s dps", float(np.linalg.norm(f)),
                          np.round(np.degrees(self.filter.bias_rad_s), 3).tolist())
        self.health = "ok" if self.filter.aligned else "aligning"
        self.last = (q.copy(), w - self.filter.bias_rad_s, f)

    def publish(self) -> None:
        if self.health != "ok" or self.last is None:
            self.pub.put(BaseState(health=self.health, t_meas_ns=time.time_ns()))
            return
        q, w, f = self.last
        self.pub.put(BaseState(q_world_base_wxyz=q, w_base_rad_s=w, f_base_mps2=f,
                               gyro_bias_rad_s=self.filter.bias_rad_s.copy(),
                               yaw_sigma_rad=float(min(self.filter.yaw_sigma_rad, math.pi)),
                               health="ok", t_meas_ns=time.time_ns()))

    def _close(self) -> None:
        close = getattr(self.bus, "close", None)
        if close is not None:
            try:
                close()
            except OSError as e:
                self.log.warning("closing the I2C bus: %s", e)
        if self.p.device:
            self.chip, self.bus = None, None

    def run(self) -> int:
        self.node.run()
        return 0


def check(ctx: NodeContext) -> list[str]:
    """``umarm up --check``: the parameter tables; the I2C device exists (on this host)."""
    from ..power.i2c_link import check_i2c_device
    return check_i2c_device(ctx.name, ctx.parse_params(ImuNodeParams).device)


def run(ctx: NodeContext) -> int:
    return ImuNode(ctx).run()


main = main_for(run)
