"""ODrive CAN Simple: the frames our joints speak, encoded and decoded.

Reference: ODrive documentation, "CAN Protocol" (CAN Simple),
https://docs.odriverobotics.com/v/latest/manual/can-protocol.html, and the
``odrive-cansimple`` DBC file that page links (0.6.x message layouts).

Every frame has an 11-bit standard identifier ``node_id << 5 | cmd_id``
(node ids 0..63, command ids 0..31) and a little-endian payload:

======  =====================  ====  ======================================
cmd     name                   dlc   payload
======  =====================  ====  ======================================
0x001   Heartbeat              8     u32 axis_error, u8 axis_state,
                                     u8 procedure_result, u8 trajectory_done,
                                     u8 reserved
0x002   Estop                  0     (none)
0x007   Set_Axis_State         4     u32 requested state (1 IDLE, 8 CLOSED_LOOP)
0x009   Get_Encoder_Estimates  8     f32 pos [rev], f32 vel [rev/s]
0x00B   Set_Controller_Mode    8     u32 control mode (2 VELOCITY),
                                     u32 input mode (1 PASSTHROUGH)
0x00D   Set_Input_Vel          8     f32 vel [rev/s], f32 torque_ff [Nm]
0x018   Clear_Errors           0/1   optional u8 identify
0x01C   Get_Torques            8     f32 torque_target [Nm], f32 torque_estimate [Nm]
======  =====================  ====  ======================================

Example (node 1, Set_Input_Vel -2.5 rev/s, 0.25 Nm): id ``1 << 5 | 0x0D =
0x2D``, data ``00 00 20 c0 00 00 80 3e``.

Decoding never raises anything but :class:`CanDecodeError` subclasses
(wrong length, unknown command, non-finite value), so a receiver can count
and report a bad frame and carry on. The body's IMU frames are our own and
live in :mod:`modules_hw.imu_can`.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag

import can

__all__ = [
    "Cmd",
    "AxisState",
    "ControlMode",
    "InputMode",
    "AxisError",
    "CanDecodeError",
    "WrongLength",
    "UnknownCommand",
    "NonFiniteValue",
    "BadIdentifier",
    "Heartbeat",
    "EncoderEstimates",
    "Torques",
    "InputVel",
    "SetAxisState",
    "SetControllerMode",
    "Estop",
    "ClearErrors",
    "OdriveFrame",
    "arbitration_id",
    "split_id",
    "encode",
    "decode",
    "frame_bits",
    "MAX_NODE_ID",
]

MAX_NODE_ID = 63
"""Node ids are 6 bits wide (0..63); 63 is ODrive's 'unaddressed' id."""


class Cmd(IntEnum):
    """CAN Simple command ids (the low 5 bits of the arbitration id)."""

    HEARTBEAT = 0x001
    ESTOP = 0x002
    SET_AXIS_STATE = 0x007
    GET_ENCODER_ESTIMATES = 0x009
    SET_CONTROLLER_MODE = 0x00B
    SET_INPUT_VEL = 0x00D
    CLEAR_ERRORS = 0x018
    GET_TORQUES = 0x01C


class AxisState(IntEnum):
    """The axis states we use (ODrive ``AxisState``)."""

    UNDEFINED = 0
    IDLE = 1
    CLOSED_LOOP_CONTROL = 8


class ControlMode(IntEnum):
    """ODrive ``ControlMode`` values."""

    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    """ODrive ``InputMode`` values (the ones that make sense for velocity control)."""

    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2


class AxisError(IntFlag):
    """Bits of the heartbeat's axis_error (ODrive 0.6 ``ODriveError``), the ones we name."""

    NONE = 0
    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    CALIBRATION_ERROR = 0x40000000


# -- errors ------------------------------------------------------------------


class CanDecodeError(ValueError):
    """A frame that is not a valid CAN Simple frame; count it, report it, carry on."""


class WrongLength(CanDecodeError):
    """The payload length does not match the command's layout."""


class UnknownCommand(CanDecodeError):
    """A command id this codec does not know."""


class NonFiniteValue(CanDecodeError):
    """A float field that is NaN or infinite."""


class BadIdentifier(CanDecodeError):
    """An extended (29-bit) identifier, or a node or command id out of range."""


# -- messages ----------------------------------------------------------------


@dataclass(frozen=True)
class Heartbeat:
    """Axis -> host, cyclic (100 ms by default): error bits and state."""

    node_id: int
    axis_error: int
    axis_state: int
    procedure_result: int = 0
    trajectory_done: int = 0


@dataclass(frozen=True)
class EncoderEstimates:
    """Axis -> host: motor position [rev] and velocity [rev/s]."""

    node_id: int
    pos: float
    vel: float


@dataclass(frozen=True)
class Torques:
    """Axis -> host: torque target and estimate [Nm] at the motor."""

    node_id: int
    target: float
    estimate: float


@dataclass(frozen=True)
class InputVel:
    """Host -> axis: velocity set point [rev/s] and feed-forward torque [Nm]."""

    node_id: int
    vel: float
    torque_ff: float = 0.0


@dataclass(frozen=True)
class SetAxisState:
    """Host -> axis: requested state (``AxisState``)."""

    node_id: int
    state: int


@dataclass(frozen=True)
class SetControllerMode:
    """Host -> axis: control mode and input mode."""

    node_id: int
    control_mode: int
    input_mode: int


@dataclass(frozen=True)
class Estop:
    """Host -> axis: emergency stop (the axis disarms with ESTOP_REQUESTED)."""

    node_id: int


@dataclass(frozen=True)
class ClearErrors:
    """Host -> axis: clear the error bits (``identify`` blinks the LED)."""

    node_id: int
    identify: int = 0


OdriveFrame = (
    Heartbeat | EncoderEstimates | Torques | InputVel | SetAxisState | SetControllerMode | Estop | ClearErrors
)
"""Any decoded CAN Simple frame."""

# (message class, command, struct layout, field names after node_id)
_LAYOUTS: dict[type, tuple[Cmd, str, tuple[str, ...]]] = {
    Heartbeat: (Cmd.HEARTBEAT, "<IBBBx", ("axis_error", "axis_state", "procedure_result", "trajectory_done")),
    EncoderEstimates: (Cmd.GET_ENCODER_ESTIMATES, "<ff", ("pos", "vel")),
    Torques: (Cmd.GET_TORQUES, "<ff", ("target", "estimate")),
    InputVel: (Cmd.SET_INPUT_VEL, "<ff", ("vel", "torque_ff")),
    SetAxisState: (Cmd.SET_AXIS_STATE, "<I", ("state",)),
    SetControllerMode: (Cmd.SET_CONTROLLER_MODE, "<II", ("control_mode", "input_mode")),
    Estop: (Cmd.ESTOP, "<", ()),
    ClearErrors: (Cmd.CLEAR_ERRORS, "<B", ("identify",)),
}
_BY_CMD: dict[int, type] = {cmd: cls for cls, (cmd, _, _) in _LAYOUTS.items()}
_FLOAT_FIELDS = {"pos", "vel", "target", "estimate", "torque_ff"}


def arbitration_id(node_id: int, cmd: int) -> int:
    """``node_id << 5 | cmd``; raises ValueError for ids out of range."""
    if not 0 <= node_id <= MAX_NODE_ID:
        raise ValueError(f"ODrive node id {node_id} out of range 0..{MAX_NODE_ID}")
    if not 0 <= cmd <= 0x1F:
        raise ValueError(f"CAN Simple command id {cmd:#x} out of range 0..0x1f")
    return node_id << 5 | cmd


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(node_id, cmd_id) of an 11-bit identifier."""
    if not 0 <= arbitration_id <= 0x7FF:
        raise BadIdentifier(f"identifier {arbitration_id:#x} is not an 11-bit CAN Simple id")
    return arbitration_id >> 5, arbitration_id & 0x1F


def encode(frame: OdriveFrame) -> can.Message:
    """The python-can message for ``frame`` (11-bit id, little-endian payload).

    Floats must be finite: a NaN set point never leaves this process.
    """
    cmd, layout, names = _LAYOUTS[type(frame)]
    values = [getattr(frame, n) for n in names]
    for name, value in zip(names, values, strict=True):
        if name in _FLOAT_FIELDS and not math.isfinite(value):
            raise NonFiniteValue(f"{type(frame).__name__}.{name} = {value} is not finite; refusing to send")
    data = struct.pack(layout, *values)
    if isinstance(frame, ClearErrors) and frame.identify == 0:
        data = b""
    return can.Message(arbitration_id=arbitration_id(frame.node_id, cmd), data=data, is_extended_id=False)


def decode(msg: can.Message) -> OdriveFrame:
    """Decode one received message; raises only :class:`CanDecodeError` subclasses."""
    if msg.is_extended_id:
        raise BadIdentifier(f"extended identifier {msg.arbitration_id:#x}: CAN Simple uses 11-bit ids")
    node_id, cmd = split_id(msg.arbitration_id)
    cls = _BY_CMD.get(cmd)
    if cls is None:
        raise UnknownCommand(f"node {node_id}: unknown CAN Simple command {cmd:#x}")
    _, layout, names = _LAYOUTS[cls]
    data = bytes(msg.data)
    if cls is ClearErrors and len(data) == 0:
        return ClearErrors(node_id)
    size = struct.calcsize(layout)
    if len(data) != size:
        raise WrongLength(f"node {node_id}: {cls.__name__} needs {size} data bytes, got {len(data)}")
    values = struct.unpack(layout, data)
    for name, value in zip(names, values, strict=True):
        if name in _FLOAT_FIELDS and not math.isfinite(value):
            raise NonFiniteValue(f"node {node_id}: {cls.__name__}.{name} = {value}")
    return cls(node_id, *values)  # type: ignore[no-any-return]


def frame_bits(dlc: int, extended: bool = False, worst_case_stuffing: bool = True) -> int:
    """Bits one classic CAN data frame occupies on the wire, inter-frame space included.

    A standard frame is 47 + 8 * dlc bits (SOF, 11-bit id, RTR, IDE, r0, DLC,
    data, 15-bit CRC, delimiters, ACK, 7-bit EOF, 3-bit IFS); an extended one
    67 + 8 * dlc. Bit stuffing inserts a bit after five equal bits in SOF..CRC
    (34 + 8 * dlc bits, 54 + 8 * dlc extended): at worst one per four bits
    after the first, which is what we budget with (a conservative load).
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, not {dlc}")
    fixed, stuffed_span = (67, 54) if extended else (47, 34)
    bits = fixed + 8 * dlc
    if worst_case_stuffing:
        bits += (stuffed_span + 8 * dlc - 1) // 4
    return bits
