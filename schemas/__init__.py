"""The umarm wire contract: message types, key expressions, the msgpack codec."""

from .codec import Codec
from .errors import SchemaError
from .keys import key, liveliness_key
from .messages import (
    ALL_MESSAGES,
    SCHEMA_VERSION,
    BaseState,
    BatteryState,
    BusStatus,
    ControllerStatus,
    DriveCommand,
    EStop,
    GripperCommand,
    Health,
    IkReply,
    IkRequest,
    JointCommand,
    JointState,
    LinkStatus,
    Message,
    MissionCommand,
    MissionStatus,
    MocapFrame,
    PressureCommand,
    SimTruth,
    StiffnessCommand,
    TankState,
    ToolCommand,
    ToolState,
    WandState,
    Wrench,
)

__all__ = [
    "ALL_MESSAGES", "SCHEMA_VERSION", "BaseState", "BatteryState", "BusStatus", "Codec", "ControllerStatus",
    "DriveCommand", "EStop",
    "GripperCommand", "Health", "IkReply", "IkRequest", "JointCommand", "JointState", "LinkStatus", "Message",
    "MissionCommand", "MissionStatus", "MocapFrame", "PressureCommand", "SchemaError",
    "SimTruth", "StiffnessCommand", "TankState", "ToolCommand", "ToolState", "WandState", "Wrench", "key",
    "liveliness_key",
]
