"""The can backend against emulated ODrive axes on a python-can virtual bus."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from calib.record import JointCalibration, ModuleCalibration
from calib.store import CalibrationStore
from modules_hw import odrive as od
from modules_hw.backend import BackendFault, JointCommand
from modules_hw.design import Design
from modules_hw.odrive_emulator import EmulatorConfig, FirstOrderPlant
from robotd.backends.can import CanBackend
from robotd.can_hil import EmulatedRobot, HilConfig, emulated_can_robot

TICK = 1.0 / 12.0
DESIGN = Design.from_name("lnnnnw")  # 5 joints: fast, yet legs and wheels


@pytest.fixture
def channel() -> str:
    return f"test-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def robot(channel: str, tmp_path: Path) -> Iterator[EmulatedRobot]:
    plant = FirstOrderPlant(DESIGN.num_joints)
    with emulated_can_robot(DESIGN, channel, plant=plant, calibration_dir=tmp_path / "calib") as r:
        yield r


def make_backend(robot: EmulatedRobot, **options: Any) -> CanBackend:
    opts: dict[str, Any] = {"interface": "virtual", "calibration_dir": str(robot.calibration_dir)}
    opts.update(options)
    backend = CanBackend(**opts)
    backend.configure(DESIGN, robot.transports)
    return backend


class Sniffer:
    """A second bus on the channel that records what the backend sends."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)

    def frames(self) -> list[od.OdriveFrame]:
        out = []
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            try:
                out.append(od.decode(msg))
            except od.CanDecodeError:
                pass  # IMU frames
        return out


def test_lifecycle_tracks_velocity_in_joint_units(robot: EmulatedRobot) -> None:
    backend = make_backend(robot)
    fb = backend.read()
    assert fb.position.shape == (DESIGN.num_joints,) and np.all(np.isfinite(fb.position))
    # the emulated encoders have random zeros and directions: calibrated positions are the plant's
    assert fb.position == pytest.approx(robot.plant.joint_state()[0], abs=1e-3)
    backend.activate()
    target = np.linspace(-0.5, 0.5, DESIGN.num_joints)
    for _ in range(4):
        sent = backend.write(JointCommand(target, np.zeros(DESIGN.num_joints)))
        time.sleep(TICK)
        fb = backend.read()
    assert sent.velocity == pytest.approx(target)
    assert fb.velocity == pytest.approx(target, abs=0.02)
    assert fb.info["can_bits_per_tick"] > 0 and 0 < fb.info["can_bus_load"] < 1
    backend.deactivate()
    time.sleep(0.05)
    assert all(a.state == od.AxisState.IDLE for a in robot.emulator.axes)
    backend.close()
    backend.close()  # twice is fine


def test_write_clips_to_joint_limits(robot: EmulatedRobot) -> None:
    backend = make_backend(robot)
    backend.activate()
    vmax = np.array([j.vmax for m in DESIGN.modules for j in DESIGN.catalog[m.type].joints])
    sent = backend.write(JointCommand(np.full(DESIGN.num_joints, 100.0), np.full(DESIGN.num_joints, -1e3)))
    assert sent.velocity == pytest.approx(vmax)
    assert np.all(sent.torque < 0) and np.all(sent.torque > -40)
    with pytest.raises(BackendFault, match="non-finite"):
        backend.write(JointCommand(np.full(DESIGN.num_joints, np.nan), np.zeros(DESIGN.num_joints)))
    backend.close()


def test_calibration_changes_raw_commands(robot: EmulatedRobot, channel: str, tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path / "other")
    leg = JointCalibration(offset=0.3, direction=-1, gear=8.0, torque_constant=2.0)
    wheel = JointCalibration()
    store.save(ModuleCalibration("p1", "leg").with_joints({"base": leg, "shoulder": leg, "elbow": leg}))
    store.save(ModuleCalibration("p6", "wheel").with_joints({"steer": wheel, "drive": wheel}))
    body = CalibrationStore(robot.calibration_dir).load("body")
    assert body is not None
    store.save(body)
    backend = make_backend(robot, calibration_dir=str(store.directory))
    sniff = Sniffer(channel)
    backend.activate()
    sniff.frames()
    backend.write(JointCommand(np.full(DESIGN.num_joints, 1.0), np.full(DESIGN.num_joints, 2.0)))
    time.sleep(0.02)
    vel = {f.node_id: f for f in sniff.frames() if isinstance(f, od.InputVel)}
    nodes = robot.transports["p1"]["can"]["node_ids"]
    # leg: rev/s = -1 * 8 * 1 / (2 pi); drive torque = -1 * 2 / (8 * 2)
    assert vel[nodes[0]].vel == pytest.approx(-8.0 / (2 * np.pi), rel=1e-6)
    assert vel[nodes[0]].torque_ff == pytest.approx(-0.125, rel=1e-6)
    # wheel (identity): rev/s = 1 / (2 pi), 2 Nm
    wheel_node = robot.transports["p6"]["can"]["node_ids"][0]
    assert vel[wheel_node].vel == pytest.approx(1.0 / (2 * np.pi), rel=1e-6)
    assert vel[wheel_node].torque_ff == pytest.approx(2.0, rel=1e-6)
    backend.close()
    sniff.bus.shutdown()


def test_uncalibrated_module_refused_unless_allowed(robot: EmulatedRobot, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    backend = make_backend(robot, calibration_dir=str(empty))
    assert set(backend.uncalibrated) == {"body", "p1", "p6"}
    with pytest.raises(BackendFault, match="robotd calib zero"):
        backend.activate()
    backend.close()
    backend = make_backend(robot, calibration_dir=str(empty), allow_uncalibrated=True)
    backend.activate()
    backend.close()


def test_feedback_timeout_faults_within_one_tick_and_stops_axes(channel: str, tmp_path: Path) -> None:
    stopped_plant = FirstOrderPlant(DESIGN.num_joints)
    with emulated_can_robot(DESIGN, channel, plant=stopped_plant, calibration_dir=tmp_path) as robot:
        backend = make_backend(robot, feedback_timeout_s=0.05)
        backend.activate()
        backend.write(JointCommand(np.full(DESIGN.num_joints, 0.3), np.zeros(DESIGN.num_joints)))
        backend.read()
    sniff = Sniffer(channel)  # the emulator's bus is gone: nothing answers any more
    time.sleep(TICK)
    with pytest.raises(BackendFault, match="stale"):
        backend.read()
    sent = sniff.frames()
    assert any(isinstance(f, od.InputVel) and f.vel == 0.0 for f in sent)
    assert any(isinstance(f, od.SetAxisState) and f.state == od.AxisState.IDLE for f in sent)
    backend.close()
    sniff.bus.shutdown()


def test_axis_error_faults_at_the_next_tick(robot: EmulatedRobot) -> None:
    backend = make_backend(robot)
    backend.activate()
    backend.write(JointCommand(np.zeros(DESIGN.num_joints), np.zeros(DESIGN.num_joints)))
    time.sleep(0.05)  # activation frames handled
    backend.read()
    robot.emulator.axes[2].fault(od.AxisError.DRV_FAULT)
    time.sleep(robot.emulator.config.heartbeat_period_s + 0.02)  # the error's heartbeat has arrived
    with pytest.raises(BackendFault, match="DRV_FAULT"):
        backend.read()
    time.sleep(0.05)
    assert all(a.vel_setpoint == 0.0 for a in robot.emulator.axes)
    backend.close()


def test_bad_frames_are_counted_not_fatal_and_error_frames_fault(robot: EmulatedRobot, channel: str) -> None:
    backend = make_backend(robot)
    node = robot.transports["p1"]["can"]["node_ids"][0]
    intruder = can.Bus(interface="virtual", channel=channel)
    intruder.send(can.Message(arbitration_id=node << 5 | od.Cmd.GET_ENCODER_ESTIMATES, data=b"\x01",
                              is_extended_id=False))
    time.sleep(0.03)
    assert backend.read().info["can_decode_errors"] == 1.0
    intruder.send(can.Message(is_error_frame=True, is_extended_id=False))
    time.sleep(0.03)
    with pytest.raises(BackendFault, match="error frame"):
        backend.read()
    intruder.shutdown()
    backend.close()


def test_estop_disarms_axes(robot: EmulatedRobot) -> None:
    backend = make_backend(robot)
    backend.activate()
    backend.estop()
    time.sleep(0.05)
    assert all(a.state == od.AxisState.IDLE and a.error & od.AxisError.ESTOP_REQUESTED
               for a in robot.emulator.axes)
    backend.activate()  # clears the errors and re-arms
    time.sleep(0.05)
    assert all(a.closed_loop for a in robot.emulator.axes)
    backend.close()


def test_missing_addresses_refused(robot: EmulatedRobot) -> None:
    transports = dict(robot.transports)
    transports["p1"] = {"can": {"bus": "x", "node_ids": [1, 2]}}
    with pytest.raises(BackendFault, match="needs 3"):
        CanBackend(interface="virtual").configure(DESIGN, transports)


def test_silent_bus_refused_at_configure(channel: str) -> None:
    from robotd.can_hil import sequential_transports

    backend = CanBackend(interface="virtual", startup_timeout_s=0.1)
    with pytest.raises(BackendFault, match="no feedback"):
        backend.configure(DESIGN, sequential_transports(DESIGN, channel))


def test_can_log_holds_sent_and_received_frames(robot: EmulatedRobot, tmp_path: Path) -> None:
    path = tmp_path / "frames.log"
    backend = make_backend(robot, can_log=str(path))
    backend.activate()
    backend.write(JointCommand(np.zeros(DESIGN.num_joints), np.zeros(DESIGN.num_joints)))
    time.sleep(0.05)
    backend.close()
    cmds = set()
    for msg in can.LogReader(str(path)):
        cmds.add(msg.arbitration_id & 0x1F)
    assert {od.Cmd.SET_INPUT_VEL, od.Cmd.SET_AXIS_STATE, od.Cmd.GET_ENCODER_ESTIMATES, od.Cmd.HEARTBEAT} <= cmds


def test_watchdog_idles_axes_when_the_commanding_side_dies(channel: str) -> None:
    plant = FirstOrderPlant(2)
    cfg = HilConfig(emulator=EmulatorConfig(watchdog_timeout_s=0.1), hardware_seed=None)
    design = Design.from_name("nnnnnw")
    with emulated_can_robot(design, channel, plant=plant, config=cfg) as robot:
        daemon = can.Bus(interface="virtual", channel=channel)
        for node in (1, 2):
            daemon.send(od.encode(od.SetControllerMode(node, 2, 1)))
            daemon.send(od.encode(od.SetAxisState(node, 8)))
        for _ in range(5):
            for node in (1, 2):
                daemon.send(od.encode(od.InputVel(node, 0.5, 0.0)))
            time.sleep(0.03)
        assert all(a.closed_loop for a in robot.emulator.axes)
        assert plant.velocity == pytest.approx(np.full(2, 2 * np.pi * 0.5), rel=0.05)
        daemon.shutdown()  # the daemon is killed: its frames stop
        time.sleep(0.25)
        assert all(a.state == od.AxisState.IDLE for a in robot.emulator.axes)
        assert all(a.error & od.AxisError.WATCHDOG_TIMER_EXPIRED for a in robot.emulator.axes)
        assert plant.velocity == pytest.approx(np.zeros(2), abs=1e-3)


@pytest.mark.parametrize("bad", [[1, 2, "3"], [1, 2, 64], [1, 2, True], [1, 2, -1]])
def test_hostile_node_ids_refused(robot: EmulatedRobot, bad: list[object]) -> None:
    transports = dict(robot.transports)
    transports["p1"] = {"can": {"bus": "x", "node_ids": bad}}
    with pytest.raises(BackendFault, match="node id"):
        CanBackend(interface="virtual").configure(DESIGN, transports)


def test_registry_builds_it_from_config_options(robot: EmulatedRobot) -> None:
    from robotd.backends import create_backend
    from robotd.errors import ConfigError

    backend = create_backend("can", {"interface": "virtual", "calibration_dir": str(robot.calibration_dir),
                                     "feedback_timeout_s": 0.2})
    assert isinstance(backend, CanBackend) and backend.config.feedback_timeout_s == 0.2
    backend.configure(DESIGN, robot.transports)
    backend.close()
    with pytest.raises(ConfigError, match="feedback_timeout"):
        create_backend("can", {"feedback_timeout": 0.2})
    with pytest.raises(ConfigError, match="positive"):
        create_backend("can", {"feedback_timeout_s": 0})


def test_bad_calibration_file_is_a_fault_not_a_crash(robot: EmulatedRobot, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "p1.json").write_text("{broken")
    with pytest.raises(BackendFault, match="p1.json"):
        make_backend(robot, calibration_dir=str(bad))


def test_can_log_spans_a_design_change(robot: EmulatedRobot, tmp_path: Path) -> None:
    path = tmp_path / "frames.log"
    backend = make_backend(robot, can_log=str(path))
    backend.write(JointCommand(np.zeros(DESIGN.num_joints), np.zeros(DESIGN.num_joints)))
    smaller = Design.from_modules([m for m in DESIGN.modules if m.uid != "p6"])
    backend.configure(smaller, {uid: t for uid, t in robot.transports.items() if uid != "p6"})
    backend.write(JointCommand(np.zeros(smaller.num_joints), np.zeros(smaller.num_joints)))
    backend.close()
    sent = [m for m in can.LogReader(str(path)) if m.arbitration_id & 0x1F == od.Cmd.SET_INPUT_VEL]
    assert len(sent) >= DESIGN.num_joints + smaller.num_joints


def test_two_buses(tmp_path: Path) -> None:
    import threading

    from modules_hw.odrive_emulator import AxisMechanics, OdriveEmulator

    design = Design.from_name("lnnnnw")
    chans = [f"a-{uuid.uuid4().hex[:6]}", f"b-{uuid.uuid4().hex[:6]}"]
    buses = [can.Bus(interface="virtual", channel=c) for c in chans]
    plants = [FirstOrderPlant(3), FirstOrderPlant(2)]
    emus = [OdriveEmulator(buses[0], plants[0], [(n, AxisMechanics()) for n in (1, 2, 3)], imu_node_id=63),
            OdriveEmulator(buses[1], plants[1], [(n, AxisMechanics()) for n in (1, 2)])]  # same ids, other bus
    stop = threading.Event()
    threads = [threading.Thread(target=e.run, args=(stop, 1 / 240)) for e in emus]
    for t in threads:
        t.start()
    transports: dict[str, Any] = {"body": {"can": {"bus": chans[0], "imu_node_id": 63}},
                  "p1": {"can": {"bus": chans[0], "node_ids": [1, 2, 3]}},
                  "p6": {"can": {"bus": chans[1], "node_ids": [1, 2]}}}
    try:
        backend = CanBackend(interface="virtual", allow_uncalibrated=True)
        backend.configure(design, transports)
        backend.activate()
        target = np.array([0.1, 0.2, 0.3, -0.4, -0.5])
        for _ in range(3):
            backend.write(JointCommand(target, np.zeros(5)))
            time.sleep(TICK)
        fb = backend.read()
        assert fb.velocity == pytest.approx(target, abs=0.02)
        assert plants[1].velocity == pytest.approx(target[3:], abs=0.02)
        backend.close()
    finally:
        stop.set()
        for t in threads:
            t.join()
        for b in buses:
            b.shutdown()
