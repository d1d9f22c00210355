"""The daemon's control loop on the can backend: faults give SAFE_STOP and zero commands within one tick."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from modules_hw import odrive as od
from modules_hw.design import Design
from modules_hw.odrive_emulator import FirstOrderPlant
from policy.layouts import policy_in_dims
from robotd.backends.can import CanBackend
from robotd.can_hil import EmulatedRobot, emulated_can_robot
from robotd.control import Controller, State
from robotd.messages import Goal
from robotd.policy_source import GnnPolicySource

DESIGN = Design.from_name("lnnnnw")
TICK = 1.0 / 12.0


@pytest.fixture(scope="module")
def policy() -> GnnPolicySource:
    source = GnnPolicySource.fresh(seed=0)
    dims = policy_in_dims(DESIGN.catalog)
    source.for_design(DESIGN)([np.zeros(dims[m.type]) for m in DESIGN.modules])  # torch warm-up
    return source


@pytest.fixture
def channel() -> str:
    return f"ctl-{uuid.uuid4().hex[:8]}"


def active_controller(robot: EmulatedRobot, policy: GnnPolicySource, **options: Any) -> Controller:
    backend = CanBackend(interface="virtual", calibration_dir=str(robot.calibration_dir), **options)
    ctl = Controller(backend, policy)
    ctl.set_design(DESIGN, robot.transports)
    assert ctl.state == State.READY
    ctl.tick()  # no goal yet: arms
    ctl.set_goal(Goal(vx=0.1, enable=True))
    for _ in range(3):
        record = ctl.tick()
        time.sleep(TICK)
    assert ctl.state == State.ACTIVE and record.command is not None
    assert np.any(record.command.velocity != 0)  # the policy drives the axes
    return ctl


def stopped(frames: list[can.Message]) -> tuple[bool, bool]:
    decoded = [od.decode(m) for m in frames if (m.arbitration_id & 0x1F) in (od.Cmd.SET_INPUT_VEL, od.Cmd.SET_AXIS_STATE)]
    zero = any(isinstance(f, od.InputVel) and f.vel == 0.0 and f.torque_ff == 0.0 for f in decoded)
    idle = any(isinstance(f, od.SetAxisState) and f.state == od.AxisState.IDLE for f in decoded)
    return zero, idle


@pytest.fixture
def robot(channel: str, tmp_path: Path) -> Iterator[EmulatedRobot]:
    with emulated_can_robot(DESIGN, channel, plant=FirstOrderPlant(DESIGN.num_joints), calibration_dir=tmp_path) as r:
        yield r


def test_feedback_timeout_gives_safe_stop_at_the_next_tick(channel: str, tmp_path: Path,
                                                           policy: GnnPolicySource) -> None:
    with emulated_can_robot(DESIGN, channel, plant=FirstOrderPlant(DESIGN.num_joints),
                            calibration_dir=tmp_path) as robot:
        ctl = active_controller(robot, policy, feedback_timeout_s=0.05)
    sniff = can.Bus(interface="virtual", channel=channel)  # the axes fell silent
    time.sleep(TICK)
    record = ctl.tick()
    assert ctl.state == State.SAFE_STOP and record.command is None
    assert any("stale" in e.message for e in ctl.drain_events())
    frames = []
    while (m := sniff.recv(timeout=0.0)) is not None:
        frames.append(m)
    assert stopped(frames) == (True, True)
    ctl.tick()
    assert ctl.state == State.SAFE_STOP  # latched
    ctl.backend.close()
    sniff.shutdown()


def test_axis_error_gives_safe_stop_and_idle_axes(robot: EmulatedRobot, policy: GnnPolicySource) -> None:
    ctl = active_controller(robot, policy)
    robot.emulator.axes[1].fault(od.AxisError.CURRENT_LIMIT_VIOLATION)
    deadline = time.monotonic() + 0.5
    while ctl.state == State.ACTIVE and time.monotonic() < deadline:
        ctl.tick()
        time.sleep(TICK)
    assert ctl.state == State.SAFE_STOP
    assert any("CURRENT_LIMIT_VIOLATION" in e.message for e in ctl.drain_events())
    time.sleep(0.05)
    assert all(a.state == od.AxisState.IDLE and a.vel_setpoint == 0.0 for a in robot.emulator.axes)
    assert isinstance(robot.plant, FirstOrderPlant)
    assert robot.plant.velocity == pytest.approx(np.zeros(DESIGN.num_joints), abs=0.05)
    ctl.backend.close()


def test_error_heartbeat_to_safe_stop_within_one_tick(robot: EmulatedRobot, policy: GnnPolicySource) -> None:
    ctl = active_controller(robot, policy)
    backend = ctl.backend
    assert isinstance(backend, CanBackend)
    robot.emulator.axes[0].fault(od.AxisError.DRV_FAULT)
    deadline = time.monotonic() + 0.5
    while not any(c.snapshot().axis_error.any() for c in backend._caches.values()) and time.monotonic() < deadline:
        time.sleep(0.002)  # until the heartbeat carrying the error has arrived
    ctl.tick()
    assert ctl.state == State.SAFE_STOP
    backend.close()


def test_uncalibrated_robot_cannot_be_enabled(robot: EmulatedRobot, policy: GnnPolicySource, tmp_path: Path) -> None:
    backend = CanBackend(interface="virtual", calibration_dir=str(tmp_path / "none"))
    ctl = Controller(backend, policy)
    ctl.set_design(DESIGN, robot.transports)
    ctl.tick()
    ctl.set_goal(Goal(vx=0.1, enable=True))
    ctl.tick()
    assert ctl.state == State.SAFE_STOP
    assert any("calib" in e.message for e in ctl.drain_events())
    assert not any(a.closed_loop for a in robot.emulator.axes)
    backend.close()
