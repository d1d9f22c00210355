"""A fake backend: a first-order joint plant with injectable faults, for tests and benchmarks.

Each joint's velocity follows its commanded velocity with time constant
``tau``; positions integrate and stop at the joint limits. The body does
not move (the IMU reads level and still) unless ``body_rate`` is set. Time
is simulated: every ``write`` advances the clock by ``dt`` (lock-step);
while not active a write sends zeros (idle actuators), as the sim does.

Faults for tests: :meth:`inject` makes the next ``read`` or ``write``
raise :class:`BackendFault`, or makes feedback non-finite.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Literal

import numpy as np

from modules_hw.backend import Backend, BackendFault, Feedback, ImuReading, JointCommand
from modules_hw.design import Design
from policy.layouts import joint_limits

__all__ = ["FakeBackend", "FaultKind"]

FaultKind = Literal["read", "write", "nan"]


class FakeBackend(Backend):
    """First-order joint plant; see the module docstring."""

    name: ClassVar[str] = "fake"

    def __init__(self, dt: float = 1.0 / 12.0, tau: float = 0.05, body_rate: float = 0.0) -> None:
        """``dt``: seconds per write; ``tau``: velocity time constant [s]; ``body_rate``: yaw rate [rad/s]."""
        if dt <= 0 or tau <= 0:
            raise ValueError("fake backend: dt and tau must be positive")
        self.dt, self.tau, self.body_rate = float(dt), float(tau), float(body_rate)
        self.design: Design | None = None
        self.active = False
        self.closed = False
        self.time = 0.0
        self.writes = 0
        self.last_command: JointCommand | None = None
        self._names: list[str] = []
        self._q = np.zeros(0)
        self._dq = np.zeros(0)
        self._tau_meas = np.zeros(0)
        self._yaw = 0.0
        self._faults: set[FaultKind] = set()

    # -- faults -------------------------------------------------------------------

    def inject(self, kind: FaultKind) -> None:
        """Arm a fault: the next read (``read``, ``nan``) or write (``write``) fails."""
        self._faults.add(kind)

    # -- lifecycle ----------------------------------------------------------------

    def configure(self, design: Design, transports: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        if self.closed:
            raise BackendFault("fake backend: configure after close; create a new backend")
        if self.active:
            raise BackendFault("fake backend: deactivate before configuring a new design")
        lower, upper, self._vmax, self._effort = joint_limits(design)
        self._lower, self._upper = lower, upper
        old = dict(zip(self._names, self._q, strict=True))
        self._names = design.joint_names()
        nominal = np.array([jt.nominal for m in design.modules for jt in design.catalog[m.type].joints])
        self._q = np.array([old.get(n, q0) for n, q0 in zip(self._names, nominal, strict=True)], dtype=float)
        self._dq = np.zeros(len(self._names))
        self._tau_meas = np.zeros(len(self._names))
        self.design = design

    def activate(self) -> None:
        if self.design is None:
            raise BackendFault("fake backend: activate before configure")
        self.active = True

    def read(self) -> Feedback:
        if self.design is None:
            raise BackendFault("fake backend: read before configure")
        if "read" in self._faults:
            self._faults.discard("read")
            raise BackendFault("fake backend: injected read fault (feedback stale)")
        q, dq = self._q.copy(), self._dq.copy()
        if "nan" in self._faults:
            self._faults.discard("nan")
            q[:] = np.nan
        rpy = np.array([0.0, 0.0, self._yaw])
        imu = ImuReading(rpy=rpy, gyro=np.array([0.0, 0.0, self.body_rate if self.active else 0.0]))
        base = np.zeros(12)
        base[2], base[5], base[11] = 0.23, self._yaw, imu.gyro[2]
        return Feedback(self.time, q, dq, self._tau_meas.copy(), imu, base, {"fake.writes": float(self.writes)})

    def write(self, command: JointCommand) -> JointCommand:
        if self.design is None:
            raise BackendFault("fake backend: write before configure")
        if "write" in self._faults:
            self._faults.discard("write")
            raise BackendFault("fake backend: injected write fault (bus error)")
        vel, tau = np.asarray(command.velocity, float), np.asarray(command.torque, float)
        if vel.shape != self._q.shape or tau.shape != self._q.shape:
            raise BackendFault(f"fake backend: command for {vel.shape} joints, design has {self._q.shape}")
        if not (np.isfinite(vel).all() and np.isfinite(tau).all()):
            raise BackendFault("fake backend: non-finite command")
        if self.active:
            sent = JointCommand(vel, tau).clipped(self._vmax, self._effort)
        else:
            sent = JointCommand.zeros(len(self._names))  # idle actuators: the plant still advances
        self._step(sent)
        self.last_command = sent
        return sent

    def _step(self, cmd: JointCommand) -> None:
        alpha = 1.0 - np.exp(-self.dt / self.tau)
        self._dq = self._dq + alpha * (cmd.velocity - self._dq)
        q = self._q + self._dq * self.dt
        finite = np.isfinite(self._lower)
        clipped = np.where(finite, np.clip(q, self._lower, self._upper), q)
        self._dq = np.where(clipped != q, 0.0, self._dq)
        self._q = clipped
        self._tau_meas = cmd.torque + 0.1 * self._dq
        self._yaw += self.body_rate * self.dt
        self.time += self.dt
        self.writes += 1

    def deactivate(self) -> None:
        self.active = False
        self._dq = np.zeros_like(self._dq)
        self.last_command = JointCommand.zeros(len(self._names))

    def close(self) -> None:
        self.deactivate()
        self.closed = True
