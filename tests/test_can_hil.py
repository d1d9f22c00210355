"""The whole CAN path as hardware in the loop: can backend -> virtual bus -> emulated ODrives -> PyBullet."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from modules_hw.backend import JointCommand
from modules_hw.design import Design
from robotd.backends.can import CanBackend
from robotd.can_hil import emulated_can_robot, sequential_transports

TICK = 1.0 / 12.0


def test_joint_motion_through_can_matches_the_physics(tmp_path: Path) -> None:
    design = Design.from_name("lnnnnl")
    channel = f"hil-{uuid.uuid4().hex[:8]}"
    with emulated_can_robot(design, channel, calibration_dir=tmp_path) as robot:
        backend = CanBackend(interface="virtual", calibration_dir=str(tmp_path), ground_truth=robot.ground_truth)
        backend.configure(design, robot.transports)
        start = backend.read()
        assert start.base_state is not None and start.base_state.shape == (12,)
        truth = robot.plant.joint_state()[0]
        assert start.position == pytest.approx(truth, abs=1e-3)  # random encoder zeros, calibrated away
        assert start.imu.rpy == pytest.approx(robot.plant.imu()[0], abs=2e-3)  # IMU frames carry the truth
        backend.activate()
        cmd = np.zeros(design.num_joints)
        cmd[0] = 0.6  # leg 1 base yaw: turn it in the air-free direction, away from the body
        t0 = robot.emulator.time
        for _ in range(6):
            backend.write(JointCommand(cmd, np.zeros(design.num_joints)))
            time.sleep(TICK)
            fb = backend.read()
        elapsed = robot.emulator.time - t0
        backend.close()
    moved = fb.position - start.position
    assert moved[0] == pytest.approx(0.6 * elapsed, rel=0.25)
    assert np.all(np.abs(moved[1:]) < 0.05)
    assert fb.velocity[0] == pytest.approx(0.6, abs=0.1)
    assert robot.error is None


def test_sequential_transports_shape() -> None:
    t = sequential_transports(Design.from_name("lnnnnw"), "can0")
    assert t == {
        "body": {"can": {"bus": "can0", "imu_node_id": 63}},
        "p1": {"can": {"bus": "can0", "node_ids": [1, 2, 3]}},
        "p6": {"can": {"bus": "can0", "node_ids": [4, 5]}},
    }


def test_announced_design_matches_the_agents_node_ids() -> None:
    from modules_hw.agent import descriptors_for
    from robotd.can_hil import announced_design

    design = Design.from_name("lwnnwl")
    announced = announced_design(design, "r1")
    agents = {d.uid: dict(d.transport) for d in descriptors_for(design, "r1")}
    assert sequential_transports(announced, "can0") == agents


def test_unplugged_module_leaves_the_physics_and_the_bus() -> None:
    from robotd.can_hil import HilCanBackend

    full = Design.from_name("llllll")
    smaller = Design.from_modules([m for m in full.modules if m.uid != "p2"])
    backend = HilCanBackend(full, channel=f"hil-{uuid.uuid4().hex[:8]}", pace_dt=TICK)
    try:
        backend.configure(full, None)
        before = backend.read().base_state
        p6_nodes = backend.robot.transports["p6"]["can"]["node_ids"]
        backend.configure(smaller, None)
        landed = backend.read().base_state
        assert before is not None and landed is not None
        assert landed[:2] == pytest.approx(before[:2], abs=0.02)  # dropped where it stood
        assert backend.robot.plant.num_joints == smaller.num_joints
        assert backend.robot.transports["p6"]["can"]["node_ids"] == p6_nodes  # ids belong to the modules
        assert [a.node_id for a in backend.robot.emulator.axes] == [n for addr in backend.robot.transports.values()
                                                                   for n in addr["can"].get("node_ids", [])]
        backend.activate()
        cmd = np.zeros(smaller.num_joints)
        cmd[-3] = 0.5  # p6 base
        for _ in range(4):
            backend.write(JointCommand(cmd, np.zeros(smaller.num_joints)))
        fb = backend.read()
        assert fb.velocity[-3] == pytest.approx(0.5, abs=0.1)
        with pytest.raises(Exception, match="not part of it"):
            backend.configure(Design.from_name("wwnnww"), None)
    finally:
        backend.close()
