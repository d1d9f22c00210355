"""ODrive CAN Simple codec and our IMU frames: known vectors and round trips."""

from __future__ import annotations

import math
import struct

import can
import pytest

from modules_hw import imu_can
from modules_hw import odrive as od


def test_known_vector_set_input_vel() -> None:
    # by hand: 1 << 5 | 0x0D = 0x2D; -2.5f = 0xC0200000, 0.25f = 0x3E800000, little-endian
    msg = od.encode(od.InputVel(1, -2.5, 0.25))
    assert msg.arbitration_id == 0x2D and not msg.is_extended_id
    assert bytes(msg.data) == bytes.fromhex("00 00 20 c0 00 00 80 3e")


def test_known_vectors_other_commands() -> None:
    # node 3 closed loop: 3 << 5 | 7 = 0x67, u32 8
    msg = od.encode(od.SetAxisState(3, od.AxisState.CLOSED_LOOP_CONTROL))
    assert (msg.arbitration_id, bytes(msg.data)) == (0x67, bytes.fromhex("08 00 00 00"))
    # node 2 velocity/passthrough: 2 << 5 | 0x0B = 0x4B, u32 2, u32 1
    msg = od.encode(od.SetControllerMode(2, od.ControlMode.VELOCITY_CONTROL, od.InputMode.PASSTHROUGH))
    assert (msg.arbitration_id, bytes(msg.data)) == (0x4B, bytes.fromhex("02 00 00 00 01 00 00 00"))
    # node 5 estop: 5 << 5 | 2 = 0xA2, no data
    msg = od.encode(od.Estop(5))
    assert (msg.arbitration_id, bytes(msg.data)) == (0xA2, b"")
    # node 63 clear errors: 63 << 5 | 0x18 = 0x7F8
    assert od.encode(od.ClearErrors(63)).arbitration_id == 0x7F8


def test_known_vector_heartbeat_decode() -> None:
    # node 4 heartbeat: watchdog bit 0x01000000, state IDLE, result 0, traj done 1
    msg = can.Message(arbitration_id=0x81, data=bytes.fromhex("00 00 00 01 01 00 01 00"), is_extended_id=False)
    hb = od.decode(msg)
    assert hb == od.Heartbeat(4, od.AxisError.WATCHDOG_TIMER_EXPIRED, od.AxisState.IDLE, 0, 1)


def test_known_vector_encoder_estimates_decode() -> None:
    # node 0: pos 1.0f = 0x3F800000, vel -0.5f = 0xBF000000
    msg = can.Message(arbitration_id=0x009, data=bytes.fromhex("00 00 80 3f 00 00 00 bf"), is_extended_id=False)
    assert od.decode(msg) == od.EncoderEstimates(0, 1.0, -0.5)


@pytest.mark.parametrize(
    "frame",
    [
        od.Heartbeat(7, 0x2000000 | 0x40, 8, 1, 0),
        od.EncoderEstimates(12, 123.25, -3.5),
        od.Torques(63, 0.125, -7.75),
        od.InputVel(0, 10.0, -1.5),
        od.SetAxisState(9, 1),
        od.SetControllerMode(9, 2, 1),
        od.Estop(1),
        od.ClearErrors(2),
        od.ClearErrors(2, identify=1),
    ],
)
def test_round_trip(frame: od.OdriveFrame) -> None:
    assert od.decode(od.encode(frame)) == frame


def test_decode_errors_are_typed() -> None:
    def msg(aid: int, data: bytes, ext: bool = False) -> can.Message:
        return can.Message(arbitration_id=aid, data=data, is_extended_id=ext)

    with pytest.raises(od.WrongLength):
        od.decode(msg(0x2D, b"\x00" * 7))
    with pytest.raises(od.UnknownCommand):
        od.decode(msg(1 << 5 | 0x1B, b""))
    nan = struct.pack("<ff", math.nan, 0.0)
    with pytest.raises(od.NonFiniteValue):
        od.decode(msg(0x29, nan))
    with pytest.raises(od.BadIdentifier):
        od.decode(msg(0x2D, b"\x00" * 8, ext=True))
    with pytest.raises(od.NonFiniteValue):
        od.encode(od.InputVel(1, math.inf, 0.0))
    with pytest.raises(ValueError):
        od.encode(od.InputVel(64, 0.0, 0.0))
    assert all(issubclass(e, od.CanDecodeError) for e in (od.WrongLength, od.UnknownCommand, od.NonFiniteValue))


def test_frame_bits_by_hand() -> None:
    # standard 8-byte frame: 47 + 64 = 111 bits, stuffing at most (34 + 64 - 1) // 4 = 24
    assert od.frame_bits(8, worst_case_stuffing=False) == 111
    assert od.frame_bits(8) == 135
    assert od.frame_bits(0) == 47 + 8
    assert od.frame_bits(8, extended=True, worst_case_stuffing=False) == 131


def test_imu_known_vector_and_round_trip() -> None:
    msg = imu_can.encode_imu(imu_can.ImuRate(63, (0.001, -0.002, 1.0), sequence=7))
    # 63 << 5 | 0x1F = 0x7FF; counts 1, -2, 1000 -> 01 00 fe ff e8 03, seq 07, status 00
    assert msg.arbitration_id == 0x7FF
    assert bytes(msg.data) == bytes.fromhex("01 00 fe ff e8 03 07 00")
    att = imu_can.ImuAttitude(63, (0.1, -0.2, math.pi), sequence=255)
    back = imu_can.decode_imu(imu_can.encode_imu(att))
    assert isinstance(back, imu_can.ImuAttitude) and back.sequence == 255
    assert back.rpy == pytest.approx(att.rpy, abs=1e-4)
    with pytest.raises(od.WrongLength):
        imu_can.decode_imu(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))
