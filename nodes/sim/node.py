"""The sim node: the MuJoCo plant in real time behind the emulated bus and the emulated Motive.

One process. Its loop steps the plant in 1 ms ticks to keep up with the wall clock (the
runtime's wait is the sleep), applies the lines the bus emulator has received (in this thread,
so the plant is never touched by two threads), snapshots the rigid-piece poses for the Motive
emulator's thread, and publishes ground truth on ``sim/truth`` (for tests and viewers only).

The bus emulator's pty is linked at ``bus_link`` so the bridge can be configured with a stable
``pty://<bus_link>`` URL; the Motive emulator serves NatNet on loopback at the profile's ports
(``motive_enabled = false``: no mocap, as outside the lab). The joint encoders, when asked
for: the encoder hub on a pty linked at ``hub_link`` (the estimator opens it as the hub's USB
serial port) and the AS5048A chain on the Unix socket ``spi_socket`` (the estimator's
``unix://`` SPI device), both fed the plant's true joint angles through the sensor model
``encoders`` (``nodes/sim/encoders.py``; its directions default to the arm description's).
The onboard power board, when asked for: the ADS1115 (tank and line transducers) and INA219
(battery) on an emulated I2C bus served on the Unix socket ``i2c_socket`` (the power node's
``unix://`` I2C device, ``nodes/sim/i2c_server.py``), fed the plant's tank and line pressures
and a battery model (``battery``, ``nodes/sim/i2c.py:BatteryModel``: the electronics' constant
power plus the open valves' current). The chips run on this host's monotonic clock, as the
drivers on the other side do; the inputs they sample are the plant's state as of the last
step (snapshotted by the stepping thread, so the server's thread never reads the plant).
The force/torque sensor, when asked for (``netft_port``): an emulated ATI Net F/T box on
loopback UDP (``nodes/sim/netft_server.py``, configured by ``netft``) at the tool point, reading
the force probe's push on the tool (``plant.probe_force_n()``) in the tool's frame; the probe
pushes at the tool point, so the torque about the sensor's origin is zero.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas import SimTruth

from ..arm.mjcf import GripperGeometry
from ..arm.rotations import matrix_from_quat_wxyz, pose_matrices_wxyz
from ..bridge.protocol import ExtensionParams
from ..config import deploy_dir, non_negative, parse, port_or_any, positive, resolve
from ..errors import ConfigError
from ..power.devices import PowerBoardParams
from ..runtime import Node, NodeContext, main_for
from .base_motion import load_base_motion
from .bus_emulator import BusEmulator, EmulatorParams
from .button import ButtonServer
from .clock import SimClock
from .encoders import As5048Chain, EncoderModel, EncoderModelParams, HubEmulator
from .i2c import BatteryModel, BatteryParams, power_board_bus
from .i2c_server import I2cSocketServer
from .imu import Icm20948SimParams, attach_icm20948
from .motive import MotiveEmulator, MotiveParams
from .netft_server import NetFtServer, NetFtServerParams
from .params import SimParams
from .plant import Plant
from .spi_server import SpiSocketServer
from .wand import WandParams, wand_pose_world


@dataclass(frozen=True)
class SimNodeParams:
    """``[nodes.sim.params]``: the plant, the two device emulators, pacing and outputs."""

    plant: dict = field(default_factory=dict)        # SimParams
    bus: dict = field(default_factory=dict)          # EmulatorParams
    extensions: dict = field(default_factory=dict)   # ExtensionParams: what the emulated firmware answers
    motive: dict = field(default_factory=dict)       # MotiveParams
    motive_enabled: bool = True
    # The hand-held wand (the arm's mocap.wand_id) streamed by Motive along a path: WandParams
    # (nodes/sim/wand.py); empty = no wand.
    wand: dict = field(default_factory=dict)
    encoders: dict = field(default_factory=dict)     # EncoderModelParams (the sensor model)
    hub_link: str = ""                               # the hub's pty link; "" = no hub
    hub_rate_hz: float = field(default=500.0, metadata={"check": positive})
    spi_socket: str = ""                             # the SPI chain's socket; "" = no chain
    i2c_socket: str = ""                             # the power board's I2C socket; "" = no board
    battery: dict = field(default_factory=dict)      # BatteryParams: the pack behind the INA219
    # PowerBoardParams: the board's parts and wiring, the same table as the power node's
    # ([nodes.power.params]); default: the shipped board.
    power_board: dict = field(default_factory=dict)
    # The wearer's motion replayed at the base (a name in deploy/motions/ or a CSV path, relative
    # to the profile; base_motion.py documents the format); "" = the base fixed at the mount.
    base_motion: str = ""
    # The base holds the motion's first pose this long after the sim starts [s]: the wearer
    # standing still while the IMU takes its start-up window.
    base_motion_start_s: float = field(default=0.0, metadata={"check": non_negative})
    # The base IMU (an ICM-20948) on the power board's I2C bus (needs i2c_socket), at this
    # address (0x68 or 0x69, pin AD0); imu: Icm20948SimParams (noise, bias, seed).
    imu_enabled: bool = False
    imu_address: int = 0x69
    imu: dict = field(default_factory=dict)
    # The lab's servo gripper with contact fingers (the bus's gg lines drive it), and a
    # screw-sized object this far from the tool point at start (world frame [m]; none if unset).
    gripper: bool = False
    # The inchworm (docs/inchworm.md): a rig file (deploy/arms/inchworm.toml, relative to the
    # profile) puts the arm on the floor on its legs; "" = the arm on its mount.
    rig: str = ""
    rig_trailer: bool = True
    rig_switch: bool = False                         # the lightbox's switch over the head
    screw_offset_m: tuple[float, float, float] | None = None
    # The screw stands in a holder on the rig, and a new one is fed into it once the last is
    # gone (neither in the holder nor in the fingers) for feed_after_s.
    screw_holder: bool = False
    feed_after_s: float = field(default=1.0, metadata={"check": positive})
    # The rig's push button (the operator's trigger) on this Unix socket; "" = no button.
    button_socket: str = ""
    # The force/torque sensor at the tool: an emulated ATI Net F/T box on 127.0.0.1 at this UDP
    # port (the ft node's netft.port); 0 = no sensor. netft: NetFtServerParams (rate, counts).
    netft_port: int = field(default=0, metadata={"check": port_or_any})
    netft: dict = field(default_factory=dict)
    # Where the bus emulator's pty appears (a symlink); the bridge opens pty://<bus_link>.
    bus_link: str = "/tmp/umarm-sim/bus"
    truth_hz: float = field(default=60.0, metadata={"check": positive})
    # Lag behind the wall clock beyond which the plant skips ahead instead of racing to catch
    # up [s] (a stalled machine must not make the arm move in fast-forward afterwards).
    max_lag_s: float = field(default=0.05, metadata={"check": positive})
    q0_rad: tuple[float, ...] | None = None          # initial posture (default: hanging, q = 0)
    p0_kpa: float = 0.0                              # initial chamber pressure (vented)
    # Tests and fault benches: every line the bus emulator receives, appended to this text file
    # as it comes ("<wall time s> <line bytes, escaped>"); "" = none.
    wire_log: str = ""


class SimRunner:
    """Plant + emulators, without Zenoh (the node wraps it; tests can drive it directly)."""

    def __init__(self, arm, p: SimNodeParams, *, file: Path, key: str) -> None:
        self.arm = arm
        self.p = p
        self.plant_params = parse(SimParams, p.plant, file=file, key=f"{key}.plant")
        bus_params = parse(EmulatorParams, {"apply_in_thread": False, **p.bus}, file=file, key=f"{key}.bus")
        ext = parse(ExtensionParams, p.extensions, file=file, key=f"{key}.extensions")
        motive_params = parse(MotiveParams, p.motive, file=file, key=f"{key}.motive")
        self.battery_params = parse(BatteryParams, p.battery, file=file, key=f"{key}.battery")
        self.board_params = parse(PowerBoardParams, p.power_board, file=file, key=f"{key}.power_board")
        self.clock = SimClock(rate=1.0)
        motion = None
        if p.base_motion:
            name = p.base_motion
            path = (deploy_dir() / "motions" / f"{name}.csv" if "/" not in name and not name.endswith(".csv")
                    else resolve(file, name))
            if not path.exists():
                shipped = ", ".join(sorted(x.stem for x in (deploy_dir() / "motions").glob("*.csv")))
                raise ConfigError(file, f"{key}.base_motion",
                                  f"no motion file {path} (the shipped ones: {shipped})")
            motion = load_base_motion(path)
        gripper, screw_at = None, None
        if p.gripper:
            gripper = GripperGeometry()
            if p.screw_offset_m is not None:
                # where the tool point is at the start pose, before the plant exists
                probe = Plant(arm, self.plant_params, SimClock(rate=math.inf))
                if p.q0_rad is not None:
                    probe.reset(q_rad=p.q0_rad)
                screw_at = probe.tool_pose_world()[0] + np.asarray(p.screw_offset_m, dtype=float)
        elif p.screw_offset_m is not None:
            raise ConfigError(file, f"{key}.screw_offset_m", "a screw needs the gripper (gripper = true)")
        rig = None
        if p.rig:
            if motion is not None or gripper is not None:
                raise ConfigError(file, f"{key}.rig", "the inchworm has no base motion and no gripper")
            from ..arm.inchworm import load_inchworm

            rig = load_inchworm(resolve(file, p.rig), arm)
        self.plant = Plant(arm, self.plant_params, self.clock, base_motion=motion,
                           base_motion_start_s=p.base_motion_start_s, gripper=gripper, screw_at_m=screw_at,
                           screw_holder=p.screw_holder and screw_at is not None, rig=rig,
                           trailer=p.rig_trailer if rig is not None else None,
                           switch=p.rig_switch if rig is not None else None)
        self._t_screw_gone: float | None = None
        self._t_feed_check = 0.0
        self.screws_fed = 0
        self._imu = self.plant.imu_truth()        # a fixed base: gravity, once
        if p.q0_rad is not None or p.p0_kpa:
            self.plant.reset(q_rad=p.q0_rad, p_kpa=p.p0_kpa)
        self.bus = BusEmulator.from_arm(self.plant, arm, bus_params, ext=ext, clock=time.monotonic)
        self._poses = self._snapshot()
        self._q = self.plant.q_rad().copy()
        self.wand = self._wand(arm, parse(WandParams, p.wand, file=file, key=f"{key}.wand"), file, key
                               ) if p.wand else None
        self.motive = (MotiveEmulator(arm, lambda: self._poses, motive_params, free_bodies=self.wand)
                       if p.motive_enabled else None)
        self.link = Path(p.bus_link)
        self.ticks_skipped = 0
        self._pending: list[tuple[float, object]] = []     # (monotonic due time, fn): fault ends
        enc = parse(EncoderModelParams, p.encoders, file=file, key=f"{key}.encoders")
        if enc.directions is None:
            enc = dataclasses.replace(enc, directions=tuple(int(d) for d in arm.encoder_directions))
        # one model per device: each keeps its own random stream (threads never share one)
        self.hub = (HubEmulator(lambda: self._q, EncoderModel(enc), rate_hz=p.hub_rate_hz,
                                link=p.hub_link) if p.hub_link else None)
        self.spi = (SpiSocketServer(p.spi_socket, As5048Chain(lambda: self._q, EncoderModel(enc)))
                    if p.spi_socket else None)
        self.battery: BatteryModel | None = None
        self.power_bus = None
        self.i2c: I2cSocketServer | None = None
        if p.i2c_socket:
            self.battery = BatteryModel(self.battery_params)
            self._power_inputs()
            self.power_bus = power_board_bus(
                time.monotonic, p_tank_kpa=lambda: self._power_in[0],
                p_supply_kpa=lambda: self._power_in[1], v_battery_v=lambda: self._power_in[2],
                i_battery_a=lambda: self._power_in[3], board=self.board_params)
            if p.imu_enabled:
                imu_params = parse(Icm20948SimParams, p.imu, file=file, key=f"{key}.imu")
                # the chip samples the plant's last tick (1 kHz, above any rate it can be set to)
                attach_icm20948(self.power_bus, lambda _t: self._imu, address=p.imu_address,
                                params=imu_params)
            self.i2c = I2cSocketServer(p.i2c_socket, self.power_bus)
        elif p.imu_enabled:
            raise ConfigError(file, f"{key}.imu_enabled", "the IMU sits on the power board's I2C bus: set "
                              "i2c_socket too")

        self.button = ButtonServer(p.button_socket) if p.button_socket else None
        self.netft: NetFtServer | None = None
        self._wrench = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        if p.netft_port:
            ft_params = parse(NetFtServerParams, p.netft, file=file, key=f"{key}.netft")
            self.netft = NetFtServer(ft_params, lambda: self._wrench, port=p.netft_port)
        elif p.netft:
            raise ConfigError(file, f"{key}.netft", "the emulated Net F/T box needs netft_port (its UDP port "
                              "on 127.0.0.1, the ft node's netft.port)")

    def _wand(self, arm, wp: WandParams, file: Path, key: str):
        """The wand as a free body of the emulated Motive (None if disabled)."""
        if not wp.enabled:
            return None
        if not arm.wand_id:
            raise ConfigError(file, f"{key}.wand", f"the arm ({arm.file.name}) names no wand: set its "
                              "mocap.wand_id")
        if not self.p.motive_enabled:
            raise ConfigError(file, f"{key}.wand", "the wand is a Motive body: motive_enabled = true")
        pw, qw = self.plant.base_pose_world()
        r_wb = matrix_from_quat_wxyz(qw)
        centre = r_wb.T @ (self.plant.tool_pose_world()[0] - pw) + np.asarray(wp.center_offset_m, dtype=float)
        self.wand_t0_ns = time.monotonic_ns()

        def pose(t_exposure_ns: int) -> np.ndarray:      # the Motive thread calls it
            return wand_pose_world(wp, (t_exposure_ns - self.wand_t0_ns) * 1e-9, self._poses[0], centre)
        return {arm.wand_id: pose}

    def _tool_wrench(self) -> tuple[np.ndarray, np.ndarray]:
        """The probe's push on the tool in the tool's frame [N], and the torque about the tool
        point [N m] (zero: the probe pushes at that point)."""
        _, q = self.plant.tool_pose_world()
        return matrix_from_quat_wxyz(q).T @ self.plant.probe_force_n(), np.zeros(3)

    def _power_inputs(self) -> None:
        """Snapshot of what the power board's chips sample: tank, line [kPa gauge], battery
        terminal voltage [V] and current [A]; one tuple swap (the server's thread reads it)."""
        b = self.battery
        self._power_in = (self.plant.tank_pressure_kpa(), self.plant.supply_pressure_kpa(),
                          b.v_terminal_v, b.i_a)

    def _snapshot(self) -> np.ndarray:
        pos, quat = self.plant.piece_poses_world()
        return pose_matrices_wxyz(pos, quat)

    def start(self) -> None:
        self.link.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.link.with_name(self.link.name + f".{os.getpid()}")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(self.bus.path)
        tmp.replace(self.link)          # atomic: a bridge never sees a missing link mid-swap
        self.bus.start()
        if self.motive is not None:
            self.wand_t0_ns = time.monotonic_ns()          # the wand's path starts with the stream
            self.motive.start()
        if self.hub is not None:
            self.hub.start()
        if self.spi is not None:
            self.spi.start()
        if self.i2c is not None:
            self.i2c.start()
        if self.button is not None:
            self.button.start()
        if self.netft is not None:
            self.netft.start()

    def advance_to_wall(self) -> int:
        """Step the plant until simulated time has caught up with the wall clock."""
        lag = self.clock.lag_s()
        if lag > self.p.max_lag_s:
            self.ticks_skipped += int(lag / self.plant_params.tick_s)
            self.clock.resync()
            lag = 0.0
        n = 0
        tick = self.plant_params.tick_s
        while self.clock.lag_s() >= 0.0:
            self.bus.apply_pending()
            self.plant.step(1)
            n += 1
            if n * tick > 2 * self.p.max_lag_s:
                break
        if n:
            self._poses = self._snapshot()      # one reference swap: the Motive thread reads it
            self._q = self.plant.q_rad().copy()  # and the encoders' threads this one
            if self.p.imu_enabled and self.plant.imu_sensed:
                self._imu = self.plant.imu_truth()  # and the IMU's (the I2C server's thread)
            if self.netft is not None:
                self._wrench = self._tool_wrench()  # and the F/T box's (its server's thread)
            if self.p.screw_holder and self.clock.now_s() >= self._t_feed_check:
                self._t_feed_check = self.clock.now_s() + 0.1     # a person's pace, not the tick's
                self._feeder()
            if self.battery is not None:
                # once per advance (usually 1 tick): the load at the valves open now
                self.battery.step(n * tick, int(np.count_nonzero(self.plant.pneumatics.valve)))
                self._power_inputs()
        return n

    def _feeder(self) -> None:
        if not self.plant.screw_free():
            self._t_screw_gone = None
            return
        now = self.clock.now_s()
        if self._t_screw_gone is None:
            self._t_screw_gone = now
        elif now - self._t_screw_gone >= self.p.feed_after_s:
            self.plant.push_screw(0.0)
            self.plant.feed_screw()
            self.screws_fed += 1
            self._t_screw_gone = None

    def seconds_to_next_tick(self) -> float:
        return max(0.0, -self.clock.lag_s())

    # --- faults (``umarm bench faults``) --------------------------------------------------------
    FAULTS = ("natnet_stop", "natnet_loss", "natnet_dup", "natnet_reorder", "natnet_corrupt",
              "bus_garbage_in", "bus_garbage_out", "bus_unplug", "button", "driver", "probe", "wand_lost")

    def fault(self, name: str, *, s: float = 1.0, p: float = 0.3, n: int = 64, seed: int = 0,
              d_m=None, hold_s: float = 3.0, k_n_m: float = 2000.0) -> str:
        """Break one of the simulated devices the way the field does, from the sim's loop:

        - ``natnet_stop``: Motive sends no frames for ``s`` [s] (a frozen or dead stream);
        - ``natnet_loss``: each frame lost with probability ``p`` for ``s``;
        - ``natnet_dup`` / ``natnet_reorder`` / ``natnet_corrupt``: for ``s``, every frame sent
          twice / each pair of frames sent in swapped order / a fraction ``p`` of the frames with
          ``n`` bytes flipped;
        - ``bus_garbage_in``: ``n`` random bytes and a truncated reply towards the host, as noise
          on the RS485 pair would deliver them;
        - ``bus_garbage_out``: ``n`` random bytes and truncated setpoint lines received by the
          VEMAs, as if the host had sent them;
        - ``bus_unplug``: the adapter pulled out for ``s``, then a new one at the same path;
        - ``button``: the rig's button pressed once (not a fault: the operator's trigger);
        - ``driver``: the wearer's screwdriver pushing ``p`` [N] along the held screw for ``s``;
        - ``probe``: the paper's Kinova: a probe takes the tool where it is (a ``k_n_m`` [N/m]
          spring, ``Plant.hold_tool``), moves it by ``d_m`` (3 numbers [m], the arm's base frame)
          over ``s``, holds it there ``hold_s`` and lets go (the Net F/T box reads its push);
        - ``wand_lost``: Motive loses the hand-held wand for ``s`` (sent untracked, as when its
          markers are hidden).

        Returns what was done (for the caller's log)."""
        rng = np.random.default_rng(seed)
        junk = bytes(rng.integers(0, 256, n, dtype=np.uint8))
        if name in ("natnet_stop", "natnet_loss"):
            if self.motive is None:
                raise ValueError("no Motive in this simulator (motive_enabled = false)")
            if name == "natnet_stop":
                self.motive.drop_next(int(round(s * self.motive.params.rate_hz)))
            else:
                base = self.motive.params
                self.motive.params = dataclasses.replace(base, drop_probability=p)
                self._after(s, lambda: setattr(self.motive, "params", base))
            return f"{name} for {s} s" + (f" at p = {p}" if name == "natnet_loss" else "")
        if name in ("natnet_dup", "natnet_reorder", "natnet_corrupt"):
            if self.motive is None:
                raise ValueError("no Motive in this simulator (motive_enabled = false)")
            held: list[bytes] = []
            lock = threading.Lock()

            def mangle(raw: bytes) -> list[bytes]:        # the Motive thread calls it
                if name == "natnet_dup":
                    return [raw, raw]
                if name == "natnet_reorder":
                    with lock:
                        if held:
                            return [raw, held.pop()]
                        held.append(raw)
                        return []
                with lock:
                    if rng.random() >= p:
                        return [raw]
                    b = bytearray(raw)
                    for k in rng.integers(0, len(b), max(1, min(n, 8))):
                        b[k] ^= 0xFF
                    return [bytes(b)]

            self.motive.mangle = mangle
            self._after(s, lambda: setattr(self.motive, "mangle", None))
            return f"{name} for {s} s"
        if name == "bus_garbage_in":
            self.bus.inject_to_host(junk + b"rp12.3")          # a reply cut short
            return f"{n} garbage bytes towards the host"
        if name == "bus_garbage_out":
            self.bus.inject_from_host(junk + b"\nbb12" + b"\nbb99999 1\n")
            return f"{n} garbage bytes and truncated lines into the VEMAs"
        if name == "bus_unplug":
            self.bus.close()
            self._after(s, self._replug)
            return f"bus adapter unplugged for {s} s"
        if name == "driver":
            if self.plant.screw_position_m() is None:
                raise ValueError("this sim has no screw (gripper, screw_offset_m)")
            self.plant.push_screw(p)
            self._after(s, lambda: self.plant.push_screw(0.0))
            return f"the screwdriver pushes {p} N along the screw for {s} s"
        if name == "probe":
            d = np.asarray(d_m if d_m is not None else (0.0, 0.0, 0.0), dtype=float)
            if d.shape != (3,) or not np.all(np.isfinite(d)) or not (0 < k_n_m <= 5000.0):
                raise ValueError("probe needs d_m = 3 finite numbers [m] and 0 < k_n_m <= 5000 N/m "
                                 "(stiffer springs are unstable on the light last piece)")
            pw, qw = self.plant.base_pose_world()
            R = matrix_from_quat_wxyz(qw)
            x0 = self.plant.tool_pose_world()[0]
            self.plant.hold_tool(x0, stiffness_n_m=k_n_m)
            steps = max(1, int(round(s / 0.05)))
            for i in range(1, steps + 1):
                self._after(s * i / steps, lambda f=i / steps: self.plant.hold_tool(
                    x0 + f * (R @ d), stiffness_n_m=k_n_m))
            self._after(s + hold_s, lambda: self.plant.hold_tool(None))
            return (f"the probe moves the tool by {np.round(d * 1e3, 1).tolist()} mm over {s} s, "
                    f"holds {hold_s} s ({k_n_m:g} N/m)")
        if name == "wand_lost":
            if self.motive is None or not self.wand:
                raise ValueError("this sim streams no wand (nodes.sim.params.wand)")
            wid = next(iter(self.wand))
            self.motive.set_lost(wid, "untracked")
            self._after(s, lambda: self.motive.set_lost(wid, None))
            return f"the wand (body {wid}) untracked for {s} s"
        if name == "button":
            if self.button is None:
                raise ValueError("this sim has no button (button_socket)")
            return f"button pressed ({self.button.press()} listening)"
        raise ValueError(f"unknown fault {name!r}; known: {', '.join(self.FAULTS)}")

    def _after(self, delay_s: float, fn) -> None:
        self._pending.append((time.monotonic() + delay_s, fn))

    def run_pending(self) -> None:
        now = time.monotonic()
        due = [x for x in self._pending if x[0] <= now]
        if due:
            self._pending = [x for x in self._pending if x[0] > now]
            for _, fn in due:
                fn()

    def _replug(self) -> None:
        old = self.bus
        self.bus = BusEmulator.from_arm(self.plant, self.arm, old.params, ext=old.core.ext,
                                        clock=time.monotonic)
        tmp = self.link.with_name(self.link.name + f".{os.getpid()}")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(self.bus.path)
        tmp.replace(self.link)
        self.bus.start()

    def truth(self) -> SimTruth:
        return self.plant.truth()

    def close(self) -> None:
        if self.motive is not None:
            self.motive.stop()
        if self.hub is not None:
            self.hub.close()
        if self.spi is not None:
            self.spi.close()
        if self.i2c is not None:
            self.i2c.close()
        if self.button is not None:
            self.button.close()
        if self.netft is not None:
            self.netft.close()
        self.bus.close()
        try:
            if self.link.is_symlink() and os.readlink(self.link) == self.bus.path:
                self.link.unlink()
        except OSError:
            pass


def check(ctx: NodeContext) -> list[str]:
    """``umarm up --check``: the simulator's parameter tables (plant, bus, extensions, Motive,
    encoders, battery, power board)."""
    p = ctx.parse_params(SimNodeParams)
    key, file = f"nodes.{ctx.name}.params", ctx.profile.file
    parse(SimParams, p.plant, file=file, key=f"{key}.plant")
    parse(EmulatorParams, p.bus, file=file, key=f"{key}.bus")
    parse(ExtensionParams, p.extensions, file=file, key=f"{key}.extensions")
    parse(MotiveParams, p.motive, file=file, key=f"{key}.motive")
    parse(EncoderModelParams, p.encoders, file=file, key=f"{key}.encoders")
    parse(BatteryParams, p.battery, file=file, key=f"{key}.battery")
    parse(PowerBoardParams, p.power_board, file=file, key=f"{key}.power_board")
    parse(NetFtServerParams, p.netft, file=file, key=f"{key}.netft")
    return []


def run(ctx: NodeContext) -> int:
    p = ctx.parse_params(SimNodeParams)
    sim = SimRunner(ctx.arm, p, file=ctx.profile.file, key=f"nodes.{ctx.name}.params")
    node = Node(ctx)
    truth_pub = node.publisher(SimTruth, express=False)

    def publish_truth() -> None:
        truth_pub.put(dataclasses.replace(sim.truth(), t_meas_ns=time.time_ns()))

    def report() -> None:
        st = sim.bus.stats()
        node.log.info("t_sim %.1f s, lag %.1f ms, skipped %d ticks; bus %d lines (%d malformed); "
                      "tank %.0f kPa", sim.clock.now_s(), sim.clock.lag_s() * 1e3, sim.ticks_skipped,
                      st.lines, sum(st.malformed.values()), sim.plant.tank_pressure_kpa())
        if sim.battery is not None:
            b = sim.battery
            node.log.info("battery %.2f V, %.2f A, SoC %.1f %%%s; I2C %d transfers (%d errors)",
                          b.v_terminal_v, b.i_a, 100.0 * b.soc, ", CUT OFF" if b.cut_off else "",
                          sim.i2c.transfers, sim.i2c.errors)
        if wire is None:
            sim.bus.drain_records()   # the node keeps no history: bounded memory on long runs

    wire = open(Path(p.wire_log).expanduser(), "a", buffering=1) if p.wire_log else None  # noqa: SIM115

    def log_wire() -> None:
        mono_to_wall = time.time() - time.monotonic()      # the emulator stamps on the monotonic clock
        wire.writelines(f"{r.t_rx_s + mono_to_wall:.6f} {r.raw.decode('ascii', 'backslashreplace')}\n"
                        for r in sim.bus.drain_records())

    def on_fault(payload: bytes) -> bytes:
        """``sim/fault`` (the fault bench): {"fault": NAME, "s": .., "p": .., "n": ..}."""
        try:
            req = json.loads(payload or b"{}")
            name = req.pop("fault")
            done = sim.fault(name, **req)
        except (ValueError, TypeError, KeyError, AttributeError) as e:
            return json.dumps({"ok": False, "error": f"{type(e).__name__}: {e}"}).encode()
        node.log.warning("sim: fault injected: %s", done)
        return json.dumps({"ok": True, "done": done}).encode()

    node.queryable("sim/fault", on_fault)
    node.every(0.05, sim.run_pending)
    node.every(1.0 / p.truth_hz, publish_truth)
    node.every(10.0, report, first_s=2.0)
    if wire is not None:
        node.every(0.2, log_wire)
        node.on_close(wire.close)
        node.on_close(log_wire)
    node.on_close(sim.close)
    sim.start()
    node.log.info("sim: bus on %s -> %s; %s", p.bus_link, sim.bus.path,
                  f"Motive {sim.motive.version} on 127.0.0.1:{sim.motive.command_port}"
                  if sim.motive is not None else "no Motive")
    if sim.hub is not None:
        node.log.info("sim: encoder hub on %s at %g Hz", sim.hub.port, p.hub_rate_hz)
    if sim.spi is not None:
        node.log.info("sim: AS5048A chain on unix://%s", p.spi_socket)
    if sim.i2c is not None:
        b, bp = sim.board_params, sim.battery_params
        node.log.info("sim: power board on unix://%s (ADS1115 0x%02x: tank AIN%d, line AIN%d; "
                      "INA219 0x%02x on a %dS %.1f Ah pack)", p.i2c_socket, b.adc.address,
                      b.tank_channel, b.supply_channel, b.battery.address, bp.cells_series,
                      bp.capacity_ah)
    if sim.netft is not None:
        fp = sim.netft.params
        node.log.info("sim: Net F/T at the tool on udp://127.0.0.1:%d (%g Hz, %g counts/N, %g counts/N m)",
                      sim.netft.port, fp.rate_hz, fp.counts_per_force, fp.counts_per_torque)
    node.install_signals()
    while not node.stopping:
        sim.advance_to_wall()
        node.spin_once(max_wait_s=min(0.001, max(sim.seconds_to_next_tick(), 0.0)))
    node.close()
    return 0


main = main_for(run)
