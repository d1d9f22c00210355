"""Calibration procedures over CAN: zero offsets, gyro bias, and a check.

All of them only listen (and the zero procedure asks nothing of the axes
but their cyclic encoder estimates), so they are safe with the axes idle:

- :func:`zero_offsets`: with the module held at its reference pose (each
  joint at the catalog's ``nominal`` angle), the present motor positions
  become the zero offsets: ``offset = q_ref - direction * 2 pi * rev / gear``.
  Direction and gear come from the module's build (options, or the
  existing record).
- :func:`gyro_bias`: the mean gyro rate with the body at rest.
- :func:`check`: each module's record, its calibrated present angles
  against the joint limits, axis errors, and the bias-corrected gyro.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import can
import numpy as np

from calib.record import CalibrationError, ImuCalibration, JointArrays, JointCalibration, ModuleCalibration
from modules_hw import imu_can
from modules_hw import odrive as od
from modules_hw.catalog import ModuleType

__all__ = ["AxisSample", "listen", "zero_offsets", "gyro_bias", "CheckRow", "check_module", "check_imu"]


@dataclass(frozen=True)
class AxisSample:
    """What one listening window heard."""

    pos_rev: dict[int, float]
    """Mean encoder position per node id [rev]."""
    vel_rev_s: dict[int, float]
    """Mean encoder velocity per node id [rev/s]."""
    axis_error: dict[int, int]
    """Last heartbeat's error bits per node id."""
    gyro: np.ndarray | None
    """Mean IMU rate [rad/s] (None when no IMU frame came)."""
    gyro_std: np.ndarray | None
    """Standard deviation of the rate samples [rad/s]."""


def listen(bus: can.BusABC, node_ids: Sequence[int], seconds: float, imu_node_id: int | None = None) -> AxisSample:
    """Collect encoder estimates, heartbeats and IMU rates for ``seconds``."""
    pos: dict[int, list[float]] = {n: [] for n in node_ids}
    vel: dict[int, list[float]] = {n: [] for n in node_ids}
    err: dict[int, int] = {}
    rates: list[tuple[float, float, float]] = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is None or msg.is_error_frame or msg.is_extended_id:
            continue
        node = msg.arbitration_id >> 5
        try:
            if node == imu_node_id and imu_can.is_imu_frame(msg):
                frame = imu_can.decode_imu(msg)
                if isinstance(frame, imu_can.ImuRate):
                    rates.append(frame.gyro)
            elif node in pos:
                _collect(od.decode(msg), pos, vel, err)
        except od.CanDecodeError:
            continue  # a bad frame in a listening window is not worth failing for
    silent = [n for n in node_ids if not pos[n]]
    if silent:
        raise CalibrationError(
            f"no encoder estimates from node(s) {silent} in {seconds} s; check the bus, bitrate and node ids"
        )
    gyro = np.mean(rates, axis=0) if rates else None
    std = np.std(rates, axis=0) if rates else None
    return AxisSample({n: float(np.mean(v)) for n, v in pos.items()},
                      {n: float(np.mean(v)) for n, v in vel.items()}, err, gyro, std)


def _collect(frame: od.OdriveFrame, pos: dict[int, list[float]], vel: dict[int, list[float]],
             err: dict[int, int]) -> None:
    if isinstance(frame, od.EncoderEstimates):
        pos[frame.node_id].append(frame.pos)
        vel[frame.node_id].append(frame.vel)
    elif isinstance(frame, od.Heartbeat):
        err[frame.node_id] = frame.axis_error


def zero_offsets(
    uid: str,
    mtype: ModuleType,
    sample: AxisSample,
    node_ids: Sequence[int],
    previous: ModuleCalibration | None,
    directions: Sequence[int] | None = None,
    gears: Sequence[float] | None = None,
    max_speed_rev_s: float = 0.01,
) -> ModuleCalibration:
    """A record whose offsets make the present positions read as the reference pose."""
    if len(node_ids) != mtype.num_joints:
        raise CalibrationError(f"a {mtype.name} has {mtype.num_joints} joints; got node ids {list(node_ids)}")
    joints = {}
    for k, (joint, node) in enumerate(zip(mtype.joints, node_ids, strict=True)):
        if abs(sample.vel_rev_s[node]) > max_speed_rev_s:
            raise CalibrationError(f"joint {joint.name} (node {node}) is moving; hold the module still")
        old = previous.joints.get(joint.name, JointCalibration()) if previous else JointCalibration()
        direction = int(directions[k]) if directions else old.direction
        gear = float(gears[k]) if gears else old.gear
        rev = sample.pos_rev[node]
        offset = joint.nominal - direction * 2.0 * math.pi * rev / gear
        joints[joint.name] = JointCalibration(offset, direction, gear, old.torque_constant)
    base = previous if previous is not None else ModuleCalibration(uid, mtype.name)
    if base.module_type != mtype.name:
        raise CalibrationError(f"{uid!r} was calibrated as a {base.module_type}, not a {mtype.name}")
    return base.with_joints(joints)


def gyro_bias(uid: str, mtype_name: str, sample: AxisSample, previous: ModuleCalibration | None,
              max_std: float = 0.05) -> ModuleCalibration:
    """A record whose gyro bias is the mean rate heard at rest."""
    if sample.gyro is None or sample.gyro_std is None:
        raise CalibrationError("no IMU rate frames heard; check the IMU node id and the bus")
    if np.any(sample.gyro_std > max_std):
        raise CalibrationError(f"gyro rates vary by {sample.gyro_std} rad/s: keep the robot at rest")
    bx, by, bz = (float(v) for v in sample.gyro)
    base = previous if previous is not None else ModuleCalibration(uid, mtype_name)
    return base.with_imu(ImuCalibration((bx, by, bz)))


@dataclass(frozen=True)
class CheckRow:
    """One line of ``robotd calib check``."""

    uid: str
    item: str
    value: str
    ok: bool


def check_module(uid: str, mtype: ModuleType, record: ModuleCalibration | None, sample: AxisSample,
                 node_ids: Sequence[int], margin: float = 0.05) -> list[CheckRow]:
    """Record present and fitting; each joint's calibrated angle within its limits; no axis error."""
    if record is None:
        return [CheckRow(uid, "record", "missing: run robotd calib zero", False)]
    if record.module_type != mtype.name:
        return [CheckRow(uid, "record", f"for a {record.module_type}, not a {mtype.name}", False)]
    rows = []
    arrays = JointArrays.of(record.joint_list([j.name for j in mtype.joints]))
    q = arrays.joint_pos(np.array([sample.pos_rev[n] for n in node_ids]))
    for joint, node, angle in zip(mtype.joints, node_ids, q, strict=True):
        inside = joint.continuous or joint.lower - margin <= angle <= joint.upper + margin
        limits = "continuous" if joint.continuous else f"[{joint.lower:.3f}, {joint.upper:.3f}]"
        rows.append(CheckRow(uid, f"{joint.name} (node {node})", f"{angle:+.3f} rad in {limits}", inside))
        error = sample.axis_error.get(node, 0)
        if error:
            rows.append(CheckRow(uid, f"{joint.name} error", repr(od.AxisError(error)), False))
    return rows


def check_imu(uid: str, record: ModuleCalibration | None, sample: AxisSample, tolerance: float = 0.02) -> CheckRow:
    """The bias-corrected gyro reads about zero at rest."""
    if record is None or record.imu is None:
        return CheckRow(uid, "imu", "no gyro bias: run robotd calib imu", False)
    if sample.gyro is None:
        return CheckRow(uid, "imu", "no IMU frames heard", False)
    residual = sample.gyro - np.array(record.imu.gyro_bias)
    ok = bool(np.all(np.abs(residual) < tolerance))
    return CheckRow(uid, "imu rate at rest", np.array2string(residual, precision=4), ok)
