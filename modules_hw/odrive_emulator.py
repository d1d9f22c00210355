"""Emulated ODrive axes (and the body's IMU) on a python-can bus.

Each :class:`EmulatedAxis` has the part of the ODrive state machine our
backend uses: IDLE / CLOSED_LOOP_CONTROL, velocity control with a velocity
set point and a feed-forward torque, Estop, Clear_Errors and a watchdog
(no command frame within ``watchdog_timeout_s`` while in closed loop ->
IDLE with ``WATCHDOG_TIMER_EXPIRED`` in the heartbeat). The
:class:`OdriveEmulator` answers the frames on its bus and publishes encoder
estimates and torques every 10 ms and heartbeats every 100 ms of its own
clock, which :meth:`OdriveEmulator.step` advances together with a
:class:`Plant`: the physics the axes drive. This module imports no
physics engine; ``robotd.can_hil`` supplies a PyBullet plant and
:class:`FirstOrderPlant` is a small one for tests.

The plant speaks joint units (rad, rad/s, Nm); the axes speak motor units
(rev, rev/s, Nm at the motor). :class:`AxisMechanics` is the emulated
hardware's truth between the two (encoder zero, direction, gear, torque
constant); calibration has to find it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import can
import numpy as np

from modules_hw import imu_can
from modules_hw import odrive as od

__all__ = ["Plant", "FirstOrderPlant", "AxisMechanics", "EmulatorConfig", "EmulatedAxis", "OdriveEmulator"]

log = logging.getLogger(__name__)
TWO_PI = 2.0 * math.pi


class Plant(Protocol):
    """Physics driven by the emulated axes; arrays in axis order, joint units."""

    @property
    def num_joints(self) -> int: ...

    def command(self, velocity: np.ndarray, torque_ff: np.ndarray, enabled: np.ndarray) -> None:
        """Velocity targets [rad/s] and feed-forward torques [Nm]; disabled joints go limp or hold."""

    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint positions [rad], velocities [rad/s] and applied torques [Nm]."""

    def imu(self) -> tuple[np.ndarray, np.ndarray]:
        """Body roll, pitch, yaw [rad] and angular rate in the body frame [rad/s]."""

    def advance(self, dt: float) -> None:
        """Advance the physics by ``dt`` seconds."""


@dataclass
class FirstOrderPlant:
    """Joints that follow their velocity targets with a first-order lag (for tests)."""

    num_joints: int
    tau_s: float = 0.02
    """Time constant of the velocity loop [s]."""
    position: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Initial joint positions [rad] (zeros when empty)."""
    gyro: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """True body angular rate [rad/s] (constant)."""

    def __post_init__(self) -> None:
        if self.position.size == 0:
            self.position = np.zeros(self.num_joints)
        self.position = np.array(self.position, dtype=float)
        self.velocity = np.zeros(self.num_joints)
        self.torque = np.zeros(self.num_joints)
        self._target = np.zeros(self.num_joints)
        self._ff = np.zeros(self.num_joints)

    def command(self, velocity: np.ndarray, torque_ff: np.ndarray, enabled: np.ndarray) -> None:
        self._target = np.where(enabled, velocity, 0.0)
        self._ff = np.where(enabled, torque_ff, 0.0)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.position.copy(), self.velocity.copy(), self.torque.copy()

    def imu(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(3), np.array(self.gyro, dtype=float)

    def advance(self, dt: float) -> None:
        alpha = min(1.0, dt / self.tau_s)
        dv = alpha * (self._target - self.velocity)
        self.torque = dv / dt * 0.01 + self._ff
        self.velocity = self.velocity + dv
        self.position = self.position + self.velocity * dt


@dataclass(frozen=True)
class AxisMechanics:
    """Emulated hardware between joint and motor: ``rev = direction * gear * (q - offset) / 2 pi``."""

    offset: float = 0.0
    """Joint angle [rad] at which the motor encoder reads zero."""
    direction: int = 1
    """+1 or -1: sense of the motor relative to the joint."""
    gear: float = 1.0
    """Motor revolutions per joint revolution."""
    torque_constant: float = 1.0
    """Motor torque [Nm] per unit of the drive's torque value (1 when the drive speaks Nm)."""

    def motor_pos(self, q: float) -> float:
        return self.direction * self.gear * (q - self.offset) / TWO_PI

    def motor_vel(self, dq: float) -> float:
        return self.direction * self.gear * dq / TWO_PI

    def joint_vel(self, rev_s: float) -> float:
        return self.direction * TWO_PI * rev_s / self.gear

    def motor_torque(self, tau: float) -> float:
        return self.direction * tau / (self.gear * self.torque_constant)

    def joint_torque(self, t: float) -> float:
        return self.direction * self.gear * self.torque_constant * t


@dataclass(frozen=True)
class EmulatorConfig:
    """Timing of the emulated drives."""

    encoder_period_s: float = 0.01
    """Period of Get_Encoder_Estimates and Get_Torques frames [s] (ODrive default 10 ms)."""
    heartbeat_period_s: float = 0.1
    """Period of heartbeats [s] (ODrive default 100 ms)."""
    watchdog_timeout_s: float = 0.3
    """No command frame for this long in closed loop -> IDLE + watchdog error; 0 disables."""
    imu_period_s: float = 0.01
    """Period of the IMU frames [s]."""
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant bias the emulated gyro adds [rad/s] (what ``robotd calib imu`` measures)."""


class EmulatedAxis:
    """One ODrive axis: state machine, set points, watchdog, error bits."""

    def __init__(self, node_id: int, mechanics: AxisMechanics, watchdog_timeout_s: float) -> None:
        self.node_id = node_id
        self.mechanics = mechanics
        self.watchdog_timeout_s = watchdog_timeout_s
        self.state = od.AxisState.IDLE
        self.error = od.AxisError.NONE
        self.control_mode = od.ControlMode.POSITION_CONTROL
        self.input_mode = od.InputMode.PASSTHROUGH
        self.vel_setpoint = 0.0
        self.torque_ff = 0.0
        self._last_feed = 0.0

    @property
    def closed_loop(self) -> bool:
        return self.state == od.AxisState.CLOSED_LOOP_CONTROL

    def handle(self, frame: od.OdriveFrame, now: float) -> None:
        """Apply one host frame addressed to this axis."""
        self._last_feed = now
        if isinstance(frame, od.InputVel):
            self.vel_setpoint, self.torque_ff = frame.vel, frame.torque_ff
        elif isinstance(frame, od.SetAxisState):
            self._request_state(frame.state)
        elif isinstance(frame, od.SetControllerMode):
            self.control_mode = od.ControlMode(frame.control_mode)
            self.input_mode = od.InputMode(frame.input_mode)
        elif isinstance(frame, od.Estop):
            self._disarm(od.AxisError.ESTOP_REQUESTED)
        elif isinstance(frame, od.ClearErrors):
            self.error = od.AxisError.NONE

    def _request_state(self, state: int) -> None:
        if state == od.AxisState.CLOSED_LOOP_CONTROL and self.error == od.AxisError.NONE:
            self.state = od.AxisState.CLOSED_LOOP_CONTROL
        elif state == od.AxisState.IDLE:
            self.state = od.AxisState.IDLE
        self.vel_setpoint = self.torque_ff = 0.0

    def fault(self, reason: od.AxisError) -> None:
        """Emulate a drive fault (e.g. DRV_FAULT): error bit set, axis disarmed to IDLE."""
        self._disarm(reason)

    def _disarm(self, reason: od.AxisError) -> None:
        self.error |= reason
        self.state = od.AxisState.IDLE
        self.vel_setpoint = self.torque_ff = 0.0

    def check_watchdog(self, now: float) -> None:
        expired = self.watchdog_timeout_s > 0 and now - self._last_feed > self.watchdog_timeout_s
        if self.closed_loop and expired:
            log.warning("node %d: watchdog expired after %.3f s without a command", self.node_id, now - self._last_feed)
            self._disarm(od.AxisError.WATCHDOG_TIMER_EXPIRED)

    def joint_command(self) -> tuple[float, float, bool]:
        """(velocity [rad/s], torque [Nm], enabled) at the joint."""
        active = self.closed_loop and self.control_mode == od.ControlMode.VELOCITY_CONTROL
        if not active:
            return 0.0, 0.0, self.closed_loop
        m = self.mechanics
        return m.joint_vel(self.vel_setpoint), m.joint_torque(self.torque_ff), True


class OdriveEmulator:
    """Emulated axes (and optionally the IMU) on one bus, advanced with a plant."""

    def __init__(
        self,
        bus: can.BusABC,
        plant: Plant,
        axes: Sequence[tuple[int, AxisMechanics]],
        imu_node_id: int | None = None,
        config: EmulatorConfig = EmulatorConfig(),
    ) -> None:
        if len(axes) != plant.num_joints:
            raise ValueError(f"{len(axes)} emulated axes for a plant with {plant.num_joints} joints")
        self.bus, self.plant, self.config = bus, plant, config
        self.axes = [EmulatedAxis(n, m, config.watchdog_timeout_s) for n, m in axes]
        self._by_node = {a.node_id: a for a in self.axes}
        if len(self._by_node) != len(self.axes):
            raise ValueError("emulated axes need distinct node ids")
        self.imu_node_id = imu_node_id
        self.time = 0.0
        self.decode_errors = 0
        self.frames_sent = 0
        self._next_encoder = self._next_heartbeat = self._next_imu = 0.0
        self._imu_seq = 0

    def axis(self, node_id: int) -> EmulatedAxis:
        return self._by_node[node_id]

    def step(self, dt: float) -> None:
        """Handle received frames, drive the plant for ``dt`` and publish what is due."""
        self._drain()
        for a in self.axes:
            a.check_watchdog(self.time)
        cmds = [a.joint_command() for a in self.axes]
        vel, torque, enabled = (np.array(c) for c in zip(*cmds, strict=True)) if cmds else (np.zeros(0),) * 3
        self.plant.command(vel.astype(float), torque.astype(float), enabled.astype(bool))
        self.plant.advance(dt)
        self.time += dt
        self._publish()

    def _drain(self) -> None:
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            node_id = msg.arbitration_id >> 5
            axis = self._by_node.get(node_id)
            if axis is None or msg.is_extended_id or msg.is_error_frame:
                continue  # another device's frame
            try:
                frame = od.decode(msg)
            except od.CanDecodeError as exc:
                self.decode_errors += 1
                log.warning("emulated node %d: bad frame: %s", node_id, exc)
                continue
            axis.handle(frame, self.time)

    def _publish(self) -> None:
        t, cfg = self.time, self.config
        if t >= self._next_encoder:
            self._next_encoder = _next(self._next_encoder, cfg.encoder_period_s, t)
            self._send_feedback()
        if t >= self._next_heartbeat:
            self._next_heartbeat = _next(self._next_heartbeat, cfg.heartbeat_period_s, t)
            for a in self.axes:
                self._send(od.encode(od.Heartbeat(a.node_id, int(a.error), int(a.state))))
        if self.imu_node_id is not None and t >= self._next_imu:
            self._next_imu = _next(self._next_imu, cfg.imu_period_s, t)
            self._send_imu(self.imu_node_id)

    def _send_feedback(self) -> None:
        pos, vel, torque = self.plant.joint_state()
        for i, a in enumerate(self.axes):
            m = a.mechanics
            self._send(od.encode(od.EncoderEstimates(a.node_id, m.motor_pos(pos[i]), m.motor_vel(vel[i]))))
            target = a.torque_ff if a.closed_loop else 0.0
            self._send(od.encode(od.Torques(a.node_id, target, m.motor_torque(torque[i]))))

    def _send_imu(self, node_id: int) -> None:
        rpy, gyro = self.plant.imu()
        biased = np.asarray(gyro, dtype=float) + np.asarray(self.config.gyro_bias)
        seq = self._imu_seq = (self._imu_seq + 1) & 0xFF
        r, p, y = (float(v) for v in rpy)
        wx, wy, wz = (float(v) for v in biased)
        self._send(imu_can.encode_imu(imu_can.ImuAttitude(node_id, (r, p, y), seq)))
        self._send(imu_can.encode_imu(imu_can.ImuRate(node_id, (wx, wy, wz), seq)))

    def _send(self, msg: can.Message) -> None:
        self.bus.send(msg)
        self.frames_sent += 1

    def run(self, stop: threading.Event, dt: float, realtime: bool = True) -> None:
        """Step until ``stop`` is set; paced to the wall clock when ``realtime``."""
        start = time.monotonic()
        sim_start = self.time
        while not stop.is_set():
            self.step(dt)
            if realtime:
                lag = (self.time - sim_start) - (time.monotonic() - start)
                if lag > 0:
                    stop.wait(lag)
                elif lag < -0.25:  # far behind (a slow machine): stop trying to catch up
                    start, sim_start = time.monotonic(), self.time


def _next(scheduled: float, period: float, now: float) -> float:
    """The next publication time: one period on, but never in the past."""
    nxt = scheduled + period
    return nxt if nxt > now else now + period
