"""Every message of the dataflow, as typed definitions with their key and schema version.

Field names are the stable wire contract: renaming one is a schema-version bump. Arrays are
numpy arrays after decoding; their lengths come from the arm description (``n_joints``,
``n_actuators``), never from constants here. Times are integers in nanoseconds of the host's
wall clock (``time.time_ns()``), so latency and staleness can be measured across processes and,
with NTP, across hosts. Pressures are kPa everywhere; psi exists only on the VEMA wire.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .fields import f

SCHEMA_VERSION = 2           # 2: ``host`` in the header; request ids and acks; LinkStatus


@dataclass(frozen=True, kw_only=True, slots=True)
class Message:
    """Base of every wire message. The header is filled in by the codec.

    ``seq`` counts messages per publisher; ``t_meas_ns`` is when the source measurement was taken
    (for a command, the measurement it was computed from); ``t_sent_ns`` is when it was encoded;
    ``host`` is the profile host of the sender ("" for a tool outside any profile), so a
    receiver can judge a command's age on the sender's clock.

    ``MAX_AGE_S``: a command from another host older than this on arrival (its ``t_sent_ns``
    against the sender's measured clock offset), or sent before the link to that host last came
    back, is dropped and counted, never acted on (None: state and status, never dropped).
    """

    KEY: ClassVar[str] = ""
    VERSION: ClassVar[int] = SCHEMA_VERSION
    RATE: ClassVar[str] = ""
    PRODUCER: ClassVar[str] = ""
    CONSUMERS: ClassVar[tuple[str, ...]] = ()
    MAX_AGE_S: ClassVar[float | None] = None
    # False: its consumers run without it (the launcher does not stop them when its producer
    # cannot run); they say that they are blind to it.
    REQUIRED: ClassVar[bool] = True

    seq: int = 0
    t_meas_ns: int = 0
    t_sent_ns: int = 0
    host: str = ""


# --- state -------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, slots=True)
class JointState(Message):
    """Measured joint angles of the 12 (generally 4 per segment) spine joints."""

    KEY = "state/joints"
    RATE = "120 Hz from mocap, 500 Hz from the Hall encoders (the sensor rate)"
    PRODUCER = "estimator"
    CONSUMERS = ("controller", "ik", "mission", "viz")

    q_rad: np.ndarray = f("floats", "rad", "joint angles, arm-description order", "n_joints")
    dq_rad_s: np.ndarray = f("floats", "rad/s", "filtered joint velocities", "n_joints")
    valid: np.ndarray = f("bools", "", "per joint: measured this frame (False: held)", "n_joints")
    source: str = f("str", "", "which sensor produced it", default="mocap",
                    choices=("mocap", "hall", "sim"))
    frame: int = f("int", "", "source frame number (mocap frame, encoder hub sequence)", default=0)


@dataclass(frozen=True, kw_only=True, slots=True)
class ToolState(Message):
    """Measured tool (end-effector) pose in the arm's base frame."""

    KEY = "state/ee"
    RATE = "120 Hz"
    PRODUCER = "estimator"
    CONSUMERS = ("mission", "viz")

    p_m: np.ndarray = f("floats", "m", "tool position, base frame", 3)
    quat_wxyz: np.ndarray = f("floats", "", "tool orientation, base frame", 4)
    valid: bool = f("bool", "", "all bodies needed for the tool were tracked", default=True)
    frame: int = f("int", "", "source frame number", default=0)


@dataclass(frozen=True, kw_only=True, slots=True)
class WandState(Message):
    """The hand-held wand (the arm description's ``mocap.wand_id``) in the arm's base frame, one per
    mocap frame that carries it (a frame without it publishes nothing)."""

    KEY = "state/wand"
    RATE = "120 Hz (the mocap rate), while Motive streams the wand"
    PRODUCER = "estimator"
    CONSUMERS = ("mission", "viz")
    REQUIRED = False

    p_m: np.ndarray = f("floats", "m", "wand position, base frame", 3)
    quat_wxyz: np.ndarray = f("floats", "", "wand orientation, base frame", 4)
    tracked: bool = f("bool", "", "Motive tracks the wand and the base body (else the pose is not valid)")
    frame: int = f("int", "", "Motive frame number", default=0)


@dataclass(frozen=True, kw_only=True, slots=True)
class MocapFrame(Message):
    """One motion-capture frame as received, rigid bodies only (base frame not applied)."""

    KEY = "mocap/frame"
    RATE = "120 Hz"
    PRODUCER = "estimator"
    CONSUMERS = ("viz", "calibrate")

    frame: int = f("int", "", "Motive frame number")
    t_motive_s: float = f("float", "s", "Motive timestamp of the frame")
    latency_ms: float = f("float", "ms", "camera exposure to packet, as Motive reports it",
                          default=0.0)
    body_ids: np.ndarray = f("ints", "", "streaming IDs of the rigid bodies", "*")
    p_m: np.ndarray = f("floats", "m", "positions, x y z per body, Motive frame", "=body_ids*3")
    quat_xyzw: np.ndarray = f("floats", "", "orientations, x y z w per body", "=body_ids*4")
    tracked: np.ndarray = f("bools", "", "tracking-valid bit per body", "=body_ids")
    err_m: np.ndarray = f("floats", "m", "mean marker error per body", "=body_ids")


@dataclass(frozen=True, kw_only=True, slots=True)
class TankState(Message):
    """Air supply: tank and regulated-line pressure, the air left and how long it lasts.

    ``source``: where the tank figure comes from: ``i2c`` (the onboard transducer through the
    ADS1115), ``bus`` (the VEMA firmware's tank extension, the bridge's ``bus/tank``) or
    ``none`` (no tank sensor: dead reckoning from the commanded fills, ``p_tank_kpa`` absent).
    Masses use the real-gas equation of state of air (``nodes/power/air.py``); ``usable_kg`` is
    the air above the regulator's dropout pressure. ``remaining_s`` is ``usable / rate`` at the
    present consumption. ``level`` against the profile's thresholds: the mission winds down on
    ``critical``.
    """

    KEY = "state/tank"
    RATE = "5 Hz (the power node's tank_hz); the bridge's bus/tank at 2 Hz"
    PRODUCER = "power"
    CONSUMERS = ("mission", "viz")
    REQUIRED = False

    p_tank_kpa: float | None = f("float", "kPa", "tank pressure (gauge), if sensed", optional=True,
                                 default=None)
    p_supply_kpa: float | None = f("float", "kPa", "regulated supply line (gauge), if sensed",
                                   optional=True, default=None)
    source: str = f("str", "", "where the tank figure comes from", choices=("i2c", "bus", "none"),
                    default="bus")
    health_tank: str = f("str", "", "tank sensor health", default="ok",
                         choices=("ok", "nak", "stale", "overflow", "out_of_range", "absent"))
    health_supply: str = f("str", "", "supply-line sensor health", default="absent",
                           choices=("ok", "nak", "stale", "overflow", "out_of_range", "absent"))
    mass_kg: float | None = f("float", "kg", "air in the tank (real gas)", optional=True, default=None)
    usable_kg: float | None = f("float", "kg", "air above the regulator's dropout", optional=True,
                                default=None)
    usable_sigma_kg: float | None = f("float", "kg", "standard uncertainty of usable_kg", optional=True,
                                      default=None)
    rate_g_s: float | None = f("float", "g/s", "consumption rate (windowed least squares)",
                               optional=True, default=None)
    rate_sigma_g_s: float | None = f("float", "g/s", "standard uncertainty of rate_g_s", optional=True,
                                     default=None)
    remaining_s: float | None = f("float", "s", "time left at the present rate", optional=True,
                                  default=None)
    remaining_sigma_s: float | None = f("float", "s", "standard uncertainty of remaining_s",
                                        optional=True, default=None)
    level: str = f("str", "", "against the profile's thresholds", default="unknown",
                   choices=("ok", "low", "critical", "unknown"))


@dataclass(frozen=True, kw_only=True, slots=True)
class BatteryState(Message):
    """The battery pack through the onboard INA219: voltage, current, charge left, time left."""

    KEY = "state/battery"
    RATE = "2 Hz (the power node's battery_hz)"
    PRODUCER = "power"
    CONSUMERS = ("mission", "viz")
    REQUIRED = False

    v_v: float | None = f("float", "V", "pack terminal voltage", optional=True, default=None)
    i_a: float | None = f("float", "A", "current out of the pack", optional=True, default=None)
    p_w: float | None = f("float", "W", "power drawn", optional=True, default=None)
    soc: float | None = f("float", "", "state of charge, 0..1 (coulomb counting, OCV-corrected)",
                          optional=True, default=None)
    remaining_s: float | None = f("float", "s", "time to the cut-off at the present current",
                                  optional=True, default=None)
    remaining_sigma_s: float | None = f("float", "s", "standard uncertainty of remaining_s",
                                        optional=True, default=None)
    health: str = f("str", "", "monitor health", default="ok",
                    choices=("ok", "nak", "stale", "overflow", "out_of_range", "absent"))
    level: str = f("str", "", "against the profile's thresholds", default="unknown",
                   choices=("ok", "low", "critical", "unknown"))


@dataclass(frozen=True, kw_only=True, slots=True)
class BaseState(Message):
    """The arm's base: from its IMU (the wearable rig: orientation, rate and specific force), or
    where motion capture sees the base and no IMU runs (the inchworm in the lab: orientation and
    position, from the estimator)."""

    KEY = "state/base"
    RATE = "100 Hz (the imu node's publish_hz); the mocap rate from the estimator"
    PRODUCER = "imu"
    CONSUMERS = ("controller", "mission", "viz")
    REQUIRED = False

    q_world_base_wxyz: np.ndarray | None = f("floats", "", "base -> world rotation (w, x, y, z); yaw is the "
                                             "filter's own (no magnetometer)", 4, optional=True, default=None)
    w_base_rad_s: np.ndarray | None = f("floats", "rad/s", "angular rate, base frame, bias removed", 3,
                                        optional=True, default=None)
    f_base_mps2: np.ndarray | None = f("floats", "m/s^2", "specific force (acceleration less gravity), base "
                                       "frame", 3, optional=True, default=None)
    gyro_bias_rad_s: np.ndarray | None = f("floats", "rad/s", "the filter's gyro bias estimate", 3,
                                           optional=True, default=None)
    yaw_sigma_rad: float | None = f("float", "rad", "bound on the yaw error accumulated since alignment",
                                    optional=True, default=None)
    health: str = f("str", "", "aligning: standing still for the start-up window", default="ok",
                    choices=("ok", "aligning", "nak", "stale", "reset", "absent"))
    source: str = f("str", "", "imu: the base IMU's filter; mocap: the base body in Motive's world (Z up)",
                    default="imu", choices=("imu", "mocap"))
    p_world_m: np.ndarray | None = f("floats", "m", "base origin, world frame (mocap only)", 3,
                                     optional=True, default=None)



@dataclass(frozen=True, kw_only=True, slots=True)
class Wrench(Message):
    """The force/torque sensor's reading (an ATI Net F/T box over RDT, or the simulator's).

    ``frame``: the frame the six numbers are in, the ft node's ``frame`` parameter (the sensor's
    own axes, or ``tool``: the simulator's sensor sits at the tool point with the tool's axes).
    The load is what the surroundings apply to the sensor's tool side. ``t_meas_ns`` is when the
    record arrived. Force and torque only when ``health`` is ``ok``; ``status`` is the box's
    status word as sent (0: healthy; non-zero: health ``status``, the numbers withheld).
    """

    KEY = "state/wrench"
    RATE = "100 Hz (the ft node's publish_hz; the box streams at up to 7 kHz)"
    PRODUCER = "ft"
    CONSUMERS = ()
    REQUIRED = False

    force_n: np.ndarray | None = f("floats", "N", "force on the sensor, Fx Fy Fz in frame", 3,
                                   optional=True, default=None)
    torque_nm: np.ndarray | None = f("floats", "N m", "torque on the sensor about its origin, Tx Ty Tz "
                                     "in frame", 3, optional=True, default=None)
    frame: str = f("str", "", "the frame force and torque are in", default="sensor")
    sequence: int = f("int", "", "the record's rdt_sequence (per stream; restarts with a new one)",
                      default=0)
    ft_sequence: int = f("int", "", "the box's internal sample counter", default=0)
    status: int = f("int", "", "the box's status word (0: healthy)", default=0)
    lost: int = f("int", "", "records lost since the node started (rdt_sequence gaps)", default=0)
    malformed: int = f("int", "", "datagrams of the wrong length since the node started", default=0)
    health: str = f("str", "", "starting: no record yet; silent: none within the timeout",
                    default="ok", choices=("ok", "starting", "silent", "status", "absent"))


# --- commands ----------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, slots=True)
class ToolCommand(Message):
    """Desired tool position, streamed by the mission runner to the IK node."""

    KEY = "cmd/ee"
    RATE = "state rate while tracing, else on change"
    PRODUCER = "mission"
    CONSUMERS = ("ik", "viz")
    MAX_AGE_S = 0.5

    p_m: np.ndarray = f("floats", "m", "target tool position, base frame", 3)


@dataclass(frozen=True, kw_only=True, slots=True)
class JointCommand(Message):
    """Joint references from IK (or a mission step) for the joint controller."""

    KEY = "cmd/joints"
    RATE = "state rate"
    PRODUCER = "ik"
    CONSUMERS = ("controller", "viz")
    MAX_AGE_S = 0.25

    q_rad: np.ndarray = f("floats", "rad", "joint references, within the joint limits",
                          "n_joints")
    p_target_m: np.ndarray = f("floats", "m", "tool target this solves for (FK of q if none)", 3)
    reachable: bool = f("bool", "", "False: target outside the workspace, nearest point used",
                        default=True)


@dataclass(frozen=True, kw_only=True, slots=True)
class PressureCommand(Message):
    """Actuator pressure setpoints from the controller to the bus bridge."""

    KEY = "cmd/pressures"
    RATE = "120 Hz"
    PRODUCER = "controller"
    CONSUMERS = ("bridge", "viz")
    MAX_AGE_S = 0.25          # the bridge holds after 0.2 s without one anyway

    p_kpa: np.ndarray = f("floats", "kPa", "setpoint per actuator, arm-description order",
                          "n_actuators")


@dataclass(frozen=True, kw_only=True, slots=True)
class DriveCommand(Message):
    """A mission step driving the controller directly: joint references in place of the IK's
    (``joints``), or open-loop setpoints it passes on clamped in place of its PID
    (``pressures``: the gaits). Streamed while the step runs; once none is fresh the controller
    goes back to ``cmd/joints`` from the measured posture."""

    KEY = "cmd/drive"
    RATE = "mission rate, during joints / pressures / gait / turn steps"
    PRODUCER = "mission"
    CONSUMERS = ("controller",)
    MAX_AGE_S = 0.25

    mode: str = f("str", "", "what drives the arm", choices=("joints", "pressures"))
    q_rad: np.ndarray = f("floats", "rad", "joint references (mode joints; else zeros)", "n_joints")
    p_kpa: np.ndarray = f("floats", "kPa", "setpoint per actuator (mode pressures; else zeros)",
                          "n_actuators")


@dataclass(frozen=True, kw_only=True, slots=True)
class StiffnessCommand(Message):
    """Antagonistic baseline pressure per joint: higher is stiffer."""

    KEY = "cmd/stiffness"
    RATE = "on change"
    PRODUCER = "mission"
    CONSUMERS = ("controller",)
    MAX_AGE_S = 2.0

    p_antg_kpa: np.ndarray = f("floats", "kPa", "p_antg per joint", "n_joints")


@dataclass(frozen=True, kw_only=True, slots=True)
class GripperCommand(Message):
    """Gripper servo angle, passed through to the bus (``gg<angle> <addr>``)."""

    KEY = "cmd/gripper"
    RATE = "on change"
    PRODUCER = "mission"
    CONSUMERS = ("bridge",)
    MAX_AGE_S = 2.0

    angle_deg: float = f("float", "deg", "servo angle (lab gripper: 70 open, 125 closed)")


@dataclass(frozen=True, kw_only=True, slots=True)
class EStop(Message):
    """Emergency stop. ``engage`` latches at the bridge; only ``reset`` clears it. A stale
    ``reset`` from another host is dropped like any command; an ``engage`` always acts, however
    old (stopping late is still stopping)."""

    KEY = "safety/estop"
    RATE = "on event"
    PRODUCER = "any (operator, mission, CLI)"
    CONSUMERS = ("bridge", "mission", "controller", "viz")
    MAX_AGE_S = 2.0

    action: str = f("str", "", "what to do", choices=("engage", "reset"))
    reason: str = f("str", "", "who and why, for the log", default="")
    request_id: int = f("int", "", "the sender's id for this request; the bridge echoes it in "
                        "bus/status (estop_ack_id) once it has acted (0: no ack wanted)", default=0)


# --- status ------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, slots=True)
class BusStatus(Message):
    """What the bridge has put on the wire and how fresh each actuator's setpoint is."""

    KEY = "bus/status"
    RATE = "10 Hz"
    PRODUCER = "bridge"
    CONSUMERS = ("viz", "mission", "controller")

    link: str = f("str", "", "transport link state", choices=("up", "down", "connecting"))
    mode: str = f("str", "", "safety state of the bridge",
                  choices=("idle", "run", "hold", "safe", "estop"))
    bytes_per_s: float = f("float", "B/s", "bytes written over the last second")
    utilisation: float = f("float", "", "bytes_per_s over the link's capacity")
    age_max_ms: float = f("float", "ms", "oldest actuator setpoint on the wire")
    age_p99_ms: float = f("float", "ms", "99th percentile of setpoint age over the last second")
    age_ms: np.ndarray = f("floats", "ms", "per actuator: since its last line was sent",
                           "n_actuators")
    p_sent_kpa: np.ndarray = f("floats", "kPa", "per actuator: last setpoint sent (clamped)",
                               "n_actuators")
    lines_sent: int = f("int", "", "lines written since start")
    lines_dropped: int = f("int", "", "commands superseded before they were sent")
    estop: bool = f("bool", "", "E-stop latched")
    estop_ack_id: int = f("int", "", "request_id of the last E-stop request acted on", default=0)
    rearm_needed: bool = f("bool", "", "vented and refusing commands until `umarm estop --reset`",
                           default=False)
    latch_error: str = f("str", "", "why the E-stop latch file could not be written or read "
                         "(\"\": fine, or not persisted); the bridge then starts latched", default="")
    lease_holder: str = f("str", "", "the one source whose commands the bridge takes: node@session "
                          "(the first 8 hex digits of its Zenoh id), \"anonymous\", or \"\" (free)",
                          default="")
    lease_refused: int = f("int", "", "commands refused since start because another source holds the "
                           "command lease (or the sender could not be watched)", default=0)


@dataclass(frozen=True, kw_only=True, slots=True)
class ControllerStatus(Message):
    """The joint controller's state, for viewers and benchmarks."""

    KEY = "control/status"
    RATE = "30 Hz"
    PRODUCER = "controller"
    CONSUMERS = ("viz", "mission")

    mode: str = f("str", "", "controller state", choices=("idle", "run", "hold"))
    q_ref_rad: np.ndarray = f("floats", "rad", "ramped joint references", "n_joints")
    u: np.ndarray = f("floats", "", "PID outputs in [-1, 1]", "n_joints")
    gain: float = f("float", "", "global gain scale")
    feedforward: bool = f("bool", "", "gravity feedforward on")


@dataclass(frozen=True, kw_only=True, slots=True)
class Health(Message):
    """Once a second from every node: is its loop keeping up, and what did it reject."""

    KEY = "health/{node}"
    RATE = "1 Hz"
    PRODUCER = "every node"
    CONSUMERS = ("umarm nodes", "viz")

    node: str = f("str", "", "node name")
    loop_hz: float = f("float", "Hz", "loop iterations over the last second")
    loop_p50_ms: float = f("float", "ms", "median loop step duration")
    loop_p99_ms: float = f("float", "ms", "99th percentile loop step duration")
    received: int = f("int", "", "samples received since start")
    dropped: int = f("int", "", "samples overwritten before the loop took them")
    invalid: int = f("int", "", "samples that failed to decode or validate")
    uptime_s: float = f("float", "s", "since the node started")
    pid: int = f("int", "", "OS process id")
    stale_dropped: int = f("int", "", "commands from another host dropped: older than their "
                           "limit, or sent before the link came back", default=0)


@dataclass(frozen=True, kw_only=True, slots=True)
class MissionStatus(Message):
    """Progress of the running mission."""

    KEY = "mission/status"
    RATE = "5 Hz"
    PRODUCER = "mission"
    CONSUMERS = ("viz", "umarm mission")

    mission: str = f("str", "", "mission name")
    state: str = f("str", "", "runner state",
                   choices=("idle", "running", "paused", "done", "aborted", "failed"))
    step: int = f("int", "", "current step, 1-based (0 before start)")
    n_steps: int = f("int", "", "steps in the mission")
    step_kind: str = f("str", "", "kind of the current step")
    elapsed_s: float = f("float", "s", "since start, pauses excluded")
    eta_s: float = f("float", "s", "estimated time to the end")
    message: str = f("str", "", "last event, human-readable", default="")
    ack_id: int = f("int", "", "request_id of the last command handled", default=0)
    ack_ok: bool = f("bool", "", "that command was carried out (False: refused, see message)",
                     default=True)
    air_remaining_s: float | None = f("float", "s", "air left at the present rate (state/tank)",
                                      optional=True, default=None)
    air_remaining_sigma_s: float | None = f("float", "s", "its standard uncertainty", optional=True,
                                            default=None)
    waypoints_left: float | None = f("float", "", "waypoints the air left lasts, in this mission's "
                                     "waypoint interval", optional=True, default=None)
    waypoints_left_sigma: float | None = f("float", "", "its standard uncertainty", optional=True,
                                           default=None)
    battery_remaining_s: float | None = f("float", "s", "battery time left (state/battery)",
                                          optional=True, default=None)
    supply_level: str = f("str", "", "the worse of the air and battery levels", default="unknown",
                          choices=("ok", "low", "critical", "unknown"))


@dataclass(frozen=True, kw_only=True, slots=True)
class MissionCommand(Message):
    """Operator command to the mission runner."""

    KEY = "mission/cmd"
    RATE = "on event"
    PRODUCER = "umarm mission"
    CONSUMERS = ("mission",)
    MAX_AGE_S = 2.0

    action: str = f("str", "", "what to do; next: the operator's trigger (a wait_for step goes on)",
                    choices=("start", "pause", "resume", "abort", "next"))
    mission: str = f("str", "", "mission file (for start)", default="")
    request_id: int = f("int", "", "echoed in mission/status (ack_id) once handled", default=0)


@dataclass(frozen=True, kw_only=True, slots=True)
class LinkStatus(Message):
    """One host's view of its links to the profile's other hosts: up or down, since when, and
    the other clock's offset from ours (NTP-style through Zenoh). Published by the host's
    router (``umarm router``); every node of the host uses it to drop stale commands."""

    KEY = "link/{host}"
    RATE = "2 Hz and on every change"
    PRODUCER = "router"
    CONSUMERS = ("every node", "umarm nodes", "umarm doctor", "mission")

    peers: tuple[str, ...] = f("strs", "", "the other hosts of the profile", "*")
    alive: np.ndarray = f("bools", "", "per peer: its router answers (liveliness)", "=peers")
    offset_ms: np.ndarray = f("floats", "ms", "per peer: its clock minus ours (0 until measured)",
                              "=peers")
    rtt_ms: np.ndarray = f("floats", "ms", "per peer: round trip of the best recent clock sample",
                           "=peers")
    synced: np.ndarray = f("bools", "", "per peer: the offset has been measured", "=peers")
    up_since_ns: np.ndarray = f("ints", "ns", "per peer: when the link last came up (ours; 0 never)",
                                "=peers")
    down_since_ns: np.ndarray = f("ints", "ns", "per peer: when the link last went down (0 never)",
                                  "=peers")
    losses: np.ndarray = f("ints", "", "per peer: link losses since start", "=peers")


# --- simulator ---------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, slots=True)
class SimTruth(Message):
    """Simulator ground truth, for tests and viewers only: no control node may read it."""

    KEY = "sim/truth"
    RATE = "60 Hz"
    PRODUCER = "sim"
    CONSUMERS = ("viz", "tests", "bench")

    t_sim_s: float = f("float", "s", "simulated time")
    q_rad: np.ndarray = f("floats", "rad", "true joint angles", "n_joints")
    dq_rad_s: np.ndarray = f("floats", "rad/s", "true joint velocities", "n_joints")
    p_tool_m: np.ndarray = f("floats", "m", "true tool position, base frame", 3)
    p_chamber_kpa: np.ndarray = f("floats", "kPa", "chamber pressure per actuator (gauge)",
                                  "n_actuators")
    p_set_kpa: np.ndarray = f("floats", "kPa", "setpoint each VEMA is regulating to",
                              "n_actuators")
    p_tank_kpa: float = f("float", "kPa", "tank pressure (gauge)")
    p_supply_kpa: float = f("float", "kPa", "supply line after the regulator (gauge)")
    air_used_g: float = f("float", "g", "air mass drawn from the tank since start")
    p_base_world_m: np.ndarray | None = f("floats", "m", "true base position, world frame (a moving base)",
                                          3, optional=True, default=None)
    q_base_world_wxyz: np.ndarray | None = f("floats", "", "true base orientation (w, x, y, z), world frame",
                                             4, optional=True, default=None)
    p_tool_world_m: np.ndarray | None = f("floats", "m", "true tool position, world frame", 3,
                                          optional=True, default=None)
    p_screw_world_m: np.ndarray | None = f("floats", "m", "the simulated screw's position, world frame",
                                           3, optional=True, default=None)
    switch_rad: float | None = f("float", "rad", "the inchworm's lightbox switch lever, from rest (it "
                                 "flips past the rig's flip_rad)", optional=True, default=None)


# --- IK queryable ------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, slots=True)
class IkRequest(Message):
    """Query payload for ``ik/solve``."""

    KEY = "ik/solve"
    RATE = "on request"
    PRODUCER = "any"
    CONSUMERS = ("ik",)

    p_m: np.ndarray = f("floats", "m", "target tool position, base frame", 3)
    q0_rad: np.ndarray = f("floats", "rad", "start configuration (empty: the node's current)",
                           "*")


@dataclass(frozen=True, kw_only=True, slots=True)
class IkReply(Message):
    """Reply to ``ik/solve``."""

    KEY = "ik/solve"
    RATE = "on request"
    PRODUCER = "ik"
    CONSUMERS = ("any",)

    q_rad: np.ndarray = f("floats", "rad", "solution, within the joint limits", "n_joints")
    p_m: np.ndarray = f("floats", "m", "tool position the solution reaches", 3)
    err_m: float = f("float", "m", "distance from the target")
    iters: int = f("int", "", "solver iterations")
    status: str = f("str", "", "ok: within tolerance; unreachable: nearest point returned",
                    choices=("ok", "unreachable", "max_iters"))


ALL_MESSAGES: tuple[type[Message], ...] = (
    JointState, ToolState, WandState, MocapFrame, TankState, BatteryState, BaseState, Wrench,
    ToolCommand, JointCommand, PressureCommand, DriveCommand, StiffnessCommand, GripperCommand, EStop,
    BusStatus, ControllerStatus, Health, MissionStatus, MissionCommand, LinkStatus,
    SimTruth, IkRequest, IkReply,
)
