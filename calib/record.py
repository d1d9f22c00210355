"""Calibration records: what turns a module's raw motor units into joint SI units.

Per joint (ODrive axis)::

    motor_rev   = direction * gear * (q - offset) / (2 pi)
    motor_rev_s = direction * gear * dq / (2 pi)
    drive_torque = direction * tau / (gear * torque_constant)

with ``q`` the joint angle [rad], ``dq`` [rad/s], ``tau`` the joint torque
[Nm] and ``drive_torque`` the value the drive speaks (Nm at the motor when
the drive's own torque constant is set; amps when it is set to 1, in which
case ``torque_constant`` is the motor's Kt [Nm/A]). The body's record holds
the gyro bias measured at rest.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from modules_hw.errors import RobotdError

__all__ = ["CalibrationError", "JointCalibration", "ImuCalibration", "ModuleCalibration", "JointArrays"]

TWO_PI = 2.0 * math.pi
FORMAT_VERSION = 1


class CalibrationError(RobotdError, ValueError):
    """A calibration record that is missing, malformed or does not fit the module."""


@dataclass(frozen=True)
class JointCalibration:
    """One joint: where its zero is and how the motor turns it."""

    offset: float = 0.0
    """Joint angle [rad] at which the motor encoder reads 0 rev."""
    direction: int = 1
    """+1 or -1: sense of the motor relative to the joint."""
    gear: float = 1.0
    """Motor revolutions per joint revolution (> 0)."""
    torque_constant: float = 1.0
    """Motor torque [Nm] per unit of the drive's torque value (1 when the drive speaks Nm; Kt [Nm/A] for amps)."""

    def __post_init__(self) -> None:
        if self.direction not in (1, -1):
            raise CalibrationError(f"direction must be +1 or -1, not {self.direction}")
        if not (math.isfinite(self.gear) and self.gear > 0):
            raise CalibrationError(f"gear ratio must be a positive number, not {self.gear}")
        if not (math.isfinite(self.torque_constant) and self.torque_constant > 0):
            raise CalibrationError(f"torque constant must be a positive number, not {self.torque_constant}")
        if not math.isfinite(self.offset):
            raise CalibrationError(f"zero offset must be finite, not {self.offset}")

    def to_dict(self) -> dict[str, float | int]:
        return {
            "offset_rad": self.offset, "direction": self.direction,
            "gear_ratio": self.gear, "torque_constant": self.torque_constant,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> JointCalibration:
        return cls(
            float(d["offset_rad"]), int(d["direction"]), float(d["gear_ratio"]), float(d["torque_constant"])
        )


@dataclass(frozen=True)
class ImuCalibration:
    """The body's IMU."""

    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Rate the gyro reads at rest [rad/s]; subtracted from every reading."""


@dataclass(frozen=True)
class ModuleCalibration:
    """The record of one physical module (one file per uid)."""

    uid: str
    """The module's uid (from its descriptor)."""
    module_type: str
    """Its catalog type; a record for another type is refused."""
    joints: Mapping[str, JointCalibration] = field(default_factory=dict)
    """Per joint name of the module type."""
    imu: ImuCalibration | None = None
    """The IMU's calibration, for a module that carries it."""
    updated: str = ""
    """When the record was last written (ISO 8601, UTC)."""

    def with_joints(self, joints: Mapping[str, JointCalibration]) -> ModuleCalibration:
        return ModuleCalibration(self.uid, self.module_type, dict(joints), self.imu, _now())

    def with_imu(self, imu: ImuCalibration) -> ModuleCalibration:
        return ModuleCalibration(self.uid, self.module_type, dict(self.joints), imu, _now())

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "format": FORMAT_VERSION, "uid": self.uid, "type": self.module_type, "updated": self.updated,
            "joints": {name: j.to_dict() for name, j in self.joints.items()},
        }
        if self.imu is not None:
            out["imu"] = {"gyro_bias_rad_s": list(self.imu.gyro_bias)}
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModuleCalibration:
        try:
            if d.get("format") != FORMAT_VERSION:
                raise CalibrationError(f"unknown calibration format {d.get('format')!r} (expected {FORMAT_VERSION})")
            joints = {str(k): JointCalibration.from_dict(v) for k, v in dict(d.get("joints", {})).items()}
            imu = None
            if "imu" in d:
                bx, by, bz = (float(v) for v in d["imu"]["gyro_bias_rad_s"])
                imu = ImuCalibration((bx, by, bz))
            return cls(str(d["uid"]), str(d["type"]), joints, imu, str(d.get("updated", "")))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, CalibrationError):
                raise
            raise CalibrationError(f"malformed calibration record: {exc!r}") from exc

    def joint_list(self, names: Sequence[str]) -> list[JointCalibration]:
        """The joints' records in ``names`` order; raises CalibrationError naming a missing joint."""
        missing = [n for n in names if n not in self.joints]
        if missing:
            raise CalibrationError(
                f"calibration of module {self.uid!r} lacks joint(s) {', '.join(missing)}; "
                f"run `robotd calib zero --module {self.uid}`"
            )
        return [self.joints[n] for n in names]


@dataclass(frozen=True)
class JointArrays:
    """Many joints' calibration as arrays, for vectorised conversion in the control loop."""

    offset: np.ndarray
    direction: np.ndarray
    gear: np.ndarray
    torque_constant: np.ndarray

    @classmethod
    def of(cls, joints: Sequence[JointCalibration]) -> JointArrays:
        arr = lambda f: np.array([f(j) for j in joints], dtype=float)  # noqa: E731
        return cls(
            arr(lambda j: j.offset), arr(lambda j: j.direction), arr(lambda j: j.gear),
            arr(lambda j: j.torque_constant),
        )

    def motor_pos(self, q: np.ndarray) -> np.ndarray:
        return self.direction * self.gear * (q - self.offset) / TWO_PI

    def joint_pos(self, rev: np.ndarray) -> np.ndarray:
        return self.offset + self.direction * TWO_PI * rev / self.gear

    def motor_vel(self, dq: np.ndarray) -> np.ndarray:
        return self.direction * self.gear * dq / TWO_PI

    def joint_vel(self, rev_s: np.ndarray) -> np.ndarray:
        return self.direction * TWO_PI * rev_s / self.gear

    def drive_torque(self, tau: np.ndarray) -> np.ndarray:
        return self.direction * tau / (self.gear * self.torque_constant)

    def joint_torque(self, t: np.ndarray) -> np.ndarray:
        return self.direction * self.gear * self.torque_constant * t


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")
