"""The Backend interface: how the daemon talks to joints and the IMU.

The lifecycle follows ros2_control's hardware interfaces::

    configure(design) -> activate() -> read() / write(cmd) ... -> deactivate() -> close()

``configure`` may be called again after ``deactivate`` when the design
changes. Errors are raised as :class:`BackendFault` (never swallowed); the
caller zeroes the commands and reports. Units are SI everywhere: joint
angles [rad], velocities [rad/s], torques [Nm], rates [rad/s].

This interface lives in ``modules_hw`` (the lowest layer) so that both the
simulated backend (``sim_backend``) and the daemon's own backends
(``robotd.backends``) implement it; the name -> class registry is in
``robotd.backends``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, ClassVar

import numpy as np

from modules_hw.design import Design
from modules_hw.errors import RobotdError

__all__ = ["BackendFault", "JointCommand", "ImuReading", "Feedback", "Backend", "clip"]


class BackendFault(RobotdError, RuntimeError):
    """A fault of the hardware or simulation: stale feedback, axis error, bus off, ..."""


@dataclass(frozen=True)
class JointCommand:
    """One command per joint, in ``Design.joint_names()`` order."""

    velocity: np.ndarray
    """Velocity set points [rad/s]."""
    torque: np.ndarray
    """Feed-forward torques [Nm]."""

    @classmethod
    def zeros(cls, n: int) -> JointCommand:
        return cls(np.zeros(n), np.zeros(n))

    def clipped(self, vmax: np.ndarray, effort: np.ndarray) -> JointCommand:
        """A new command with velocities within +-vmax and torques within +-effort (finite values)."""
        return JointCommand(clip(np.array(self.velocity, dtype=float), -vmax, vmax),
                            clip(np.array(self.torque, dtype=float), -effort, effort))


def clip(x: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray) -> np.ndarray:
    """``np.clip(x, lo, hi, out=x)`` for finite ``x`` and ``lo <= hi``, returning ``x``.

    Two ufunc calls, without ``np.clip``'s Python layers: on a control tick's
    short vectors those cost about 15 us a call, more than the arithmetic.
    """
    np.maximum(x, lo, out=x)
    return np.minimum(x, hi, out=x)


@dataclass(frozen=True)
class ImuReading:
    """The body's IMU: attitude and angular rate in the body frame."""

    rpy: np.ndarray
    """roll, pitch, yaw [rad]."""
    gyro: np.ndarray
    """Angular rate about the body's x, y, z [rad/s]."""


@dataclass(frozen=True)
class Feedback:
    """What one ``read`` returns, in ``Design.joint_names()`` order."""

    stamp: float
    """Time of the reading [s] (backend clock: simulated or monotonic)."""
    position: np.ndarray
    """Joint angles [rad] (continuous joints: accumulated angle)."""
    velocity: np.ndarray
    """Joint velocities [rad/s]."""
    torque: np.ndarray
    """Measured joint torques [Nm]."""
    imu: ImuReading
    base_state: np.ndarray | None = None
    """Ground-truth 12-vector body state (x, y, z, rpy, world lin / ang vel) where known (sim)."""
    info: dict[str, float] = field(default_factory=dict)
    """Backend-specific figures for telemetry (bus load, ...)."""


class Backend(ABC):
    """Abstract backend. Subclasses implement the lifecycle below."""

    name: ClassVar[str] = "abstract"

    @abstractmethod
    def configure(self, design: Design, transports: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        """Prepare for ``design`` (build the sim, map joints to CAN nodes, ...). Actuators stay idle.

        ``transports`` maps a module uid to the ``transport`` object of its
        descriptor (e.g. ``{"can": {"bus": "can0", "node_ids": [3, 4, 5]}}``);
        backends that need no addresses (sim, fake) ignore it.
        """

    @abstractmethod
    def activate(self) -> None:
        """Enable the actuators (closed loop). Only after ``configure``."""

    @abstractmethod
    def read(self) -> Feedback:
        """Latest feedback; never blocks for long. Raises BackendFault on stale data or faults."""

    @abstractmethod
    def write(self, command: JointCommand) -> JointCommand:
        """Send one command; returns what was actually sent after clipping to the joints' limits."""

    @abstractmethod
    def deactivate(self) -> None:
        """Zero command, actuators idle. Safe to call in any state, more than once."""

    @abstractmethod
    def close(self) -> None:
        """Release everything (deactivates first). Safe to call more than once."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
