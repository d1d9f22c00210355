"""E-stop on the can backend: zero command first, then the ODrive Estop frame; reset re-arms."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
import torch

from modules_hw import odrive as od
from modules_hw.design import Design
from modules_hw.odrive_emulator import EmulatorConfig, FirstOrderPlant
from policy.layouts import policy_in_dims
from robotd.backends.can import CanBackend
from robotd.can_hil import HilConfig, emulated_can_robot
from robotd.control import Controller, State
from robotd.messages import Goal
from robotd.policy_source import GnnPolicySource

DESIGN = Design.from_name("lnnnnw")
TICK = 1.0 / 12.0
# Not a watchdog test: on a loaded 2-core CI machine a tick was measured to stall 0.28-0.43 s, past the
# drives' 0.3 s watchdog; the watchdog has its own tests (test_can_backend, test_can_control).
HIL = HilConfig(emulator=EmulatorConfig(watchdog_timeout_s=2.0))


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Batch-1 forwards on one torch thread, as the daemon runs them (two threads on a loaded
    2-core machine were measured at 0.5 s per forward instead of 1 ms)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _drain(bus: can.BusABC) -> list[od.OdriveFrame]:
    frames = []
    while (m := bus.recv(timeout=0.0)) is not None:
        if (m.arbitration_id & 0x1F) in (od.Cmd.SET_INPUT_VEL, od.Cmd.SET_AXIS_STATE, od.Cmd.ESTOP):
            frames.append(od.decode(m))
    return frames


def _enable(ctl: Controller) -> None:
    ctl.set_goal(Goal(vx=0.1, enable=False))
    ctl.tick()  # arms
    ctl.set_goal(Goal(vx=0.1, enable=True))
    for _ in range(3):
        ctl.tick()
        time.sleep(TICK)
    assert ctl.state == State.ACTIVE, [e.message for e in ctl.drain_events()]


@pytest.mark.usefixtures("one_thread")
def test_estop_sends_zero_then_the_estop_frame_and_reset_rearms(tmp_path: Path) -> None:
    channel = f"estop-{uuid.uuid4().hex[:8]}"
    policy = GnnPolicySource.fresh(seed=0)
    dims = policy_in_dims(DESIGN.catalog)
    policy.for_design(DESIGN)([np.zeros(dims[m.type]) for m in DESIGN.modules])
    with emulated_can_robot(DESIGN, channel, plant=FirstOrderPlant(DESIGN.num_joints),
                            config=HIL, calibration_dir=tmp_path) as robot:
        backend = CanBackend(interface="virtual", calibration_dir=str(robot.calibration_dir),
                             feedback_timeout_s=1.0, heartbeat_timeout_s=1.0)
        ctl = Controller(backend, policy)
        ctl.set_design(DESIGN, robot.transports)
        _enable(ctl)
        sniff = can.Bus(interface="virtual", channel=channel)
        try:
            ctl.estop("test")
            time.sleep(0.05)
            frames = _drain(sniff)
        finally:
            sniff.shutdown()
        assert ctl.state == State.SAFE_STOP
        kinds = [type(f).__name__ for f in frames]
        first_estop = kinds.index("Estop")
        zeros = [i for i, f in enumerate(frames) if isinstance(f, od.InputVel) and f.vel == 0 and f.torque_ff == 0]
        assert len(zeros) >= DESIGN.num_joints and max(zeros) < first_estop, kinds
        assert kinds.count("Estop") == DESIGN.num_joints
        assert not any(isinstance(f, od.InputVel) and f.vel != 0 for f in frames), "nothing moves after E-stop"
        assert all(a.state == od.AxisState.IDLE and a.error & od.AxisError.ESTOP_REQUESTED
                   for a in robot.emulator.axes)
        ctl.reset()
        ctl.tick()
        assert ctl.state == State.READY, [e.message for e in ctl.drain_events()]
        _enable(ctl)
        assert all(a.closed_loop and a.error == od.AxisError.NONE for a in robot.emulator.axes)
        backend.close()
