"""Hardware in the loop without hardware: emulated ODrive axes driven by PyBullet.

:func:`emulated_can_robot` puts a design's joints on a CAN bus as emulated
ODrive axes (``modules_hw.odrive_emulator``) and the body's IMU beside
them, and runs a thread that advances the physics in lock-step with the
emulator's clock, paced to the wall clock. What the daemon's ``can``
backend sees on the bus is what real drives would send. It yields an
:class:`EmulatedRobot` whose ``transports`` are the addresses the modules'
descriptors announce (``{uid: {"can": {"bus": ..., "node_ids": [...]}}}``).

The emulated hardware has its own encoder zeros, motor directions and gear
ratios (``HilConfig.hardware_seed``), so the path only walks with the right
calibration; ``calibration_dir`` writes the matching "factory" records.
PyBullet velocity control tracks the set points; the feed-forward torque
is not applied (PyBullet's velocity motors have no torque input), as in
the ``sim`` backend.
"""

from __future__ import annotations

import logging
import math
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from calib.record import ImuCalibration, JointCalibration, ModuleCalibration
from calib.store import CalibrationStore
from modules_hw.backend import JointCommand
from modules_hw.design import Design
from modules_hw.imu_can import DEFAULT_IMU_NODE_ID
from modules_hw.odrive_emulator import AxisMechanics, EmulatorConfig, OdriveEmulator, Plant
from robotd.backends.can import CanBackend

__all__ = [
    "HilConfig", "BulletPlant", "EmulatedRobot", "emulated_can_robot", "sequential_transports", "HilCanBackend",
    "demo_rig", "announced_design",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HilConfig:
    """How the emulated robot is put on the bus."""

    interface: str = "virtual"
    """python-can interface of the emulator's bus (``socketcan`` for a vcan or real bus)."""
    physics_dt: float = 1.0 / 240.0
    """Physics step = emulator step [s]."""
    realtime: bool = True
    """Pace the physics to the wall clock (the daemon runs on the wall clock)."""
    first_node_id: int = 1
    """Node id of the first joint; the others follow in joint order."""
    imu_node_id: int = DEFAULT_IMU_NODE_ID
    """Node id of the body's IMU frames."""
    hardware_seed: int | None = 0
    """Seed of the emulated encoder zeros and motor directions; None: identity mechanics."""
    gear: float = 8.0
    """Gear ratio of every emulated joint (motor rev per joint rev), when hardware_seed is set."""
    emulator: EmulatorConfig = field(default_factory=EmulatorConfig)
    """Timing of the emulated drives (feedback periods, watchdog)."""
    seed: int = 0
    """Seed of the physics reset."""


class BulletPlant:
    """A :class:`Plant` on ``sim_backend.env.ModularEnv`` stepping one physics step at a time."""

    def __init__(self, design: Design, physics_dt: float = 1.0 / 240.0, seed: int = 0) -> None:
        from sim_backend.env import ModularEnv, SimConfig

        self.env = ModularEnv(design, config=SimConfig(physics_dt=physics_dt, substeps=1))
        self.env.reset(seed=seed)
        self._dt = physics_dt

    @property
    def num_joints(self) -> int:
        return int(self.env.num_joints)

    def command(self, velocity: np.ndarray, torque_ff: np.ndarray, enabled: np.ndarray) -> None:
        # idle axes hold still: PyBullet's velocity motors cannot go limp without a force change
        self.env.command_velocity(np.where(enabled, velocity, 0.0))

    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.env.joint_state()

    def imu(self) -> tuple[np.ndarray, np.ndarray]:
        return self.env.base_state()[3:6], self.env.body_gyro()

    def advance(self, dt: float) -> None:
        for _ in range(max(1, round(dt / self._dt))):
            self.env.advance()

    def base_state(self) -> np.ndarray:
        """Ground-truth body state (for metrics; the daemon never sees it over CAN)."""
        return self.env.base_state()

    def close(self) -> None:
        self.env.close()


def sequential_transports(design: Design, bus: str, first_node_id: int = 1,
                          imu_node_id: int = DEFAULT_IMU_NODE_ID) -> dict[str, dict[str, Any]]:
    """Descriptor transport dicts with node ids numbered in joint order from ``first_node_id``."""
    out: dict[str, dict[str, Any]] = {}
    node = first_node_id
    for m in design.modules:
        mtype = design.catalog[m.type]
        addr: dict[str, Any] = {"bus": bus}
        if mtype.joints:
            addr["node_ids"] = list(range(node, node + mtype.num_joints))
            node += mtype.num_joints
        if mtype.has_imu:
            addr["imu_node_id"] = imu_node_id
        if mtype.joints or mtype.has_imu:
            out[m.uid] = {"can": addr}
    if node - 1 >= imu_node_id:
        raise ValueError(f"{node - first_node_id} joints do not fit below the IMU's node id {imu_node_id}")
    return out


def hardware_mechanics(design: Design, config: HilConfig) -> list[AxisMechanics]:
    """The emulated drives' truth per joint: random encoder zeros and directions, fixed gear."""
    n = design.num_joints
    if config.hardware_seed is None:
        return [AxisMechanics() for _ in range(n)]
    rng = np.random.default_rng(config.hardware_seed)
    offsets = rng.uniform(-math.pi, math.pi, n)
    signs = rng.choice([-1, 1], n)
    return [AxisMechanics(float(o), int(s), config.gear) for o, s in zip(offsets, signs, strict=True)]


def write_factory_calibration(design: Design, mechanics: list[AxisMechanics], directory: str | Path,
                              gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[Path]:
    """Records that match the emulated hardware exactly (what a perfect calibration finds)."""
    store, paths, k = CalibrationStore(directory), [], 0
    for m in design.modules:
        mtype = design.catalog[m.type]
        if not mtype.joints and not mtype.has_imu:
            continue
        joints = {}
        for j in mtype.joints:
            mech = mechanics[k]
            joints[j.name] = JointCalibration(mech.offset, mech.direction, mech.gear, mech.torque_constant)
            k += 1
        record = ModuleCalibration(m.uid, m.type).with_joints(joints)
        if mtype.has_imu:
            record = record.with_imu(ImuCalibration(gyro_bias))
        paths.append(store.save(record))
    return paths


@dataclass
class EmulatedRobot:
    """What :func:`emulated_can_robot` yields."""

    transports: dict[str, dict[str, Any]]
    """Per module uid, the transport dict its descriptor announces."""
    emulator: OdriveEmulator
    plant: Plant
    mechanics: list[AxisMechanics]
    calibration_dir: Path | None = None
    error: BaseException | None = None
    """Set when the physics thread died (the axes then fall silent: stale feedback)."""

    @property
    def ground_truth(self) -> Callable[[], np.ndarray] | None:
        """The physics' true body state (for scoring a run), where the plant has one."""
        return self.plant.base_state if isinstance(self.plant, BulletPlant) else None


@contextmanager
def emulated_can_robot(
    design: Design,
    channel: str,
    *,
    plant: Plant | None = None,
    config: HilConfig = HilConfig(),
    calibration_dir: str | Path | None = None,
) -> Iterator[EmulatedRobot]:
    """Emulated axes + IMU of ``design`` on bus ``channel``, physics running in a thread."""
    mechanics = hardware_mechanics(design, config)
    transports = sequential_transports(design, channel, config.first_node_id, config.imu_node_id)
    own_plant = plant is None
    the_plant: Plant = BulletPlant(design, config.physics_dt, config.seed) if plant is None else plant
    bus = can.Bus(interface=config.interface, channel=channel)
    nodes = list(range(config.first_node_id, config.first_node_id + design.num_joints))
    emulator = OdriveEmulator(bus, the_plant, list(zip(nodes, mechanics, strict=True)),
                              config.imu_node_id, config.emulator)
    robot = EmulatedRobot(transports, emulator, the_plant, mechanics)
    if calibration_dir is not None:
        write_factory_calibration(design, mechanics, calibration_dir, config.emulator.gyro_bias)
        robot.calibration_dir = Path(calibration_dir)
    stop = threading.Event()
    thread = threading.Thread(target=_run, args=(robot, stop, config), name="can-hil", daemon=True)
    thread.start()
    try:
        yield robot
    finally:
        stop.set()
        thread.join(timeout=5.0)
        bus.shutdown()
        if own_plant and isinstance(the_plant, BulletPlant):
            the_plant.close()


def _run(robot: EmulatedRobot, stop: threading.Event, config: HilConfig) -> None:
    try:
        robot.emulator.run(stop, config.physics_dt, realtime=config.realtime)
    except Exception as exc:  # reported through robot.error; the daemon sees the silence as stale feedback
        log.error("emulated CAN robot stopped: %s", exc)
        robot.error = exc



class HilCanBackend(CanBackend):
    """A can backend bundled with its own emulated robot (PyBullet behind emulated ODrives).

    ``close`` also stops the robot. With ``pace_dt`` each ``write`` returns
    at the next multiple of ``pace_dt`` of wall time (as the sim backend's
    ``realtime`` does), so a caller that writes in a tight loop still gets
    one control period of physics per write.
    """

    def __init__(self, design: Design, *, channel: str = "can0", pace_dt: float | None = None,
                 config: HilConfig = HilConfig(), plant: Plant | None = None, **options: Any) -> None:
        self._stack = ExitStack()
        calib_dir = self._stack.enter_context(tempfile.TemporaryDirectory(prefix="robotd-calib-"))
        self.robot = self._stack.enter_context(
            emulated_can_robot(design, channel, plant=plant, config=config, calibration_dir=calib_dir)
        )
        options = {"interface": config.interface, "calibration_dir": calib_dir, **options}
        super().__init__(ground_truth=self.robot.ground_truth, **options)
        self.pace_dt = pace_dt
        self._deadline = time.monotonic()

    def activate(self) -> None:
        super().activate()
        self._deadline = time.monotonic()

    def write(self, command: JointCommand) -> JointCommand:
        sent = super().write(command)
        if self.pace_dt is not None:
            self._deadline = max(self._deadline + self.pace_dt, time.monotonic())
            time.sleep(max(0.0, self._deadline - time.monotonic()))
        return sent

    def close(self) -> None:
        try:
            super().close()
        finally:
            self._stack.close()


def announced_design(design: Design, robot: str) -> Design:
    """``design`` under the uids its emulated module agents announce (``modules_hw.agent.descriptors_for``).

    Their node ids follow joint order from 1, as :func:`sequential_transports` numbers them, so
    ``emulated_can_robot(announced_design(d, robot), channel, ...)`` is the hardware behind those agents
    (``robotd modules`` on a vcan or real bus: ``HilConfig(interface="socketcan")``).
    """
    from modules_hw.agent import descriptors_for

    return Design.from_modules([d.node() for d in descriptors_for(design, robot)], design.catalog)


def demo_rig(design: Design, settings: Any) -> Any:
    """The ``robotd demo`` rig for the ``can`` backend: emulated ODrives + PyBullet on a virtual bus.

    The modules' announcements number node ids as this module does
    (``modules_hw.agent.descriptors_for`` on bus ``can0``), so the robot is
    put on the in-process virtual bus ``can0`` under the announced uids,
    with factory calibration records in a temporary directory. Writes are
    paced to the control period: the emulated physics runs on the wall clock.
    """
    from robotd.demo import DemoRig

    backend = HilCanBackend(announced_design(design, settings.robot), channel=DEMO_CHANNEL, pace_dt=DEMO_CONTROL_DT)
    return DemoRig(backend, backend.robot.transports)


DEMO_CHANNEL = "can0"
"""The virtual bus the demo's emulated robot sits on (the channel its descriptors announce)."""
DEMO_CONTROL_DT = 1.0 / 12.0
"""Control period the demo's writes are paced to [s] (the paper's and the shipped policy's dt)."""
