"""The body's IMU on the CAN bus: frames of our own, beside ODrive CAN Simple.

The IMU uses the same identifier scheme as the ODrive axes (11-bit id =
``node_id << 5 | cmd_id``, little-endian) on a node id of its own (63 by
default, announced in the body's descriptor as ``imu_node_id``), with two
command ids that CAN Simple leaves unused on an IMU node:

======  ===========  ===  ===================================================
cmd     name         dlc  payload
======  ===========  ===  ===================================================
0x01E   IMU_Attitude 8    i16 roll, i16 pitch, i16 yaw [1e-4 rad],
                          u8 sequence, u8 status (0 = ok)
0x01F   IMU_Rate     8    i16 wx, i16 wy, i16 wz [1e-3 rad/s] (body frame),
                          u8 sequence, u8 status (0 = ok)
======  ===========  ===  ===================================================

Scales: attitude spans +-3.2767 rad (all of +-pi) in steps of 0.1 mrad;
rate spans +-32.767 rad/s in steps of 1 mrad/s. Values outside the span
saturate when encoding. Both frames are sent every 10 ms; the sequence
number (mod 256) is the same in the two frames of one sample.

On node 63 the ids are 0x7FE and 0x7FF. The original CAN 2.0A text
reserved ids 0x7F0-0x7FF; controllers of the last two decades (and
Linux socketcan) accept them, but a bus with an old controller should
announce another ``imu_node_id`` (any id no axis uses; the lowest
priority ids suit the IMU, which is less urgent than the axes' frames).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import can

from modules_hw.odrive import (
    BadIdentifier,
    NonFiniteValue,
    UnknownCommand,
    WrongLength,
    arbitration_id,
    split_id,
)

__all__ = [
    "IMU_ATTITUDE",
    "IMU_RATE",
    "DEFAULT_IMU_NODE_ID",
    "ImuAttitude",
    "ImuRate",
    "encode_imu",
    "decode_imu",
    "is_imu_frame",
]

IMU_ATTITUDE = 0x01E
IMU_RATE = 0x01F
DEFAULT_IMU_NODE_ID = 63
ATTITUDE_SCALE = 1e-4
"""rad per count of the attitude fields."""
RATE_SCALE = 1e-3
"""rad/s per count of the rate fields."""
_LAYOUT = "<hhhBB"


@dataclass(frozen=True)
class ImuAttitude:
    """roll, pitch, yaw [rad] of the body."""

    node_id: int
    rpy: tuple[float, float, float]
    sequence: int = 0
    status: int = 0


@dataclass(frozen=True)
class ImuRate:
    """Angular rate [rad/s] about the body's x, y, z."""

    node_id: int
    gyro: tuple[float, float, float]
    sequence: int = 0
    status: int = 0


def _counts(values: tuple[float, float, float], scale: float) -> list[int]:
    out = []
    for v in values:
        if not math.isfinite(v):
            raise NonFiniteValue(f"IMU value {v} is not finite; refusing to send")
        out.append(max(-32768, min(32767, round(v / scale))))
    return out


def encode_imu(frame: ImuAttitude | ImuRate) -> can.Message:
    """The python-can message for one IMU frame."""
    if isinstance(frame, ImuAttitude):
        cmd, counts = IMU_ATTITUDE, _counts(frame.rpy, ATTITUDE_SCALE)
    else:
        cmd, counts = IMU_RATE, _counts(frame.gyro, RATE_SCALE)
    data = struct.pack(_LAYOUT, *counts, frame.sequence & 0xFF, frame.status & 0xFF)
    return can.Message(arbitration_id=arbitration_id(frame.node_id, cmd), data=data, is_extended_id=False)


def is_imu_frame(msg: can.Message) -> bool:
    """True for an 11-bit id whose command is one of the IMU's."""
    return not msg.is_extended_id and (msg.arbitration_id & 0x1F) in (IMU_ATTITUDE, IMU_RATE)


def decode_imu(msg: can.Message) -> ImuAttitude | ImuRate:
    """Decode an IMU frame; raises only :class:`modules_hw.odrive.CanDecodeError` subclasses."""
    if msg.is_extended_id:
        raise BadIdentifier(f"extended identifier {msg.arbitration_id:#x}: IMU frames use 11-bit ids")
    node_id, cmd = split_id(msg.arbitration_id)
    if cmd not in (IMU_ATTITUDE, IMU_RATE):
        raise UnknownCommand(f"node {node_id}: {cmd:#x} is not an IMU frame")
    if len(msg.data) != struct.calcsize(_LAYOUT):
        raise WrongLength(f"node {node_id}: IMU frame needs 8 data bytes, got {len(msg.data)}")
    a, b, c, seq, status = struct.unpack(_LAYOUT, bytes(msg.data))
    if cmd == IMU_ATTITUDE:
        s = ATTITUDE_SCALE
        return ImuAttitude(node_id, (a * s, b * s, c * s), seq, status)
    s = RATE_SCALE
    return ImuRate(node_id, (a * s, b * s, c * s), seq, status)
