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

import dataclasses
import logging
import math
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from calib.record import ImuCalibration, JointCalibration, ModuleCalibration
from calib.store import CalibrationStore
from modules_hw.agent import sequential_transports
from modules_hw.backend import BackendFault, JointCommand
from modules_hw.design import Design
from modules_hw.imu_can import DEFAULT_IMU_NODE_ID
from modules_hw.odrive_emulator import AxisMechanics, EmulatorConfig, OdriveEmulator, Plant
from robotd.backends.can import CanBackend

if TYPE_CHECKING:
    from sim_backend.env import SimConfig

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
    world: SimConfig | None = None
    """The simulated world behind the drives (its contact settings; None: ``SimConfig()``, rigid contacts);
    stepped at ``physics_dt``, one physics step per emulator step."""


class BulletPlant:
    """A :class:`Plant` on ``sim_backend.env.ModularEnv`` stepping one physics step at a time."""

    def __init__(self, design: Design, physics_dt: float = 1.0 / 240.0, seed: int = 0,
                 pose: tuple[float, float, float] | None = None, world: SimConfig | None = None) -> None:
        """``pose``: (x, y, yaw) to drop the robot at (default the origin); ``world``: the contact settings
        (default ``SimConfig()``'s), stepped at ``physics_dt``."""
        from sim_backend.env import ModularEnv, SimConfig

        config = dataclasses.replace(world or SimConfig(), physics_dt=physics_dt, substeps=1)
        self.env = ModularEnv(design, config=config)
        self.env.reset(seed=seed, options={"pose": pose} if pose is not None else None)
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


class EmulatedRobot:
    """Emulated ODrive axes + IMU of a design on one bus, the physics advancing in a thread.

    :meth:`set_design` rebuilds the physics for a design whose modules are a
    subset of the original one (modules unplugged, or plugged back): the
    remaining axes keep their node ids and mechanics, the robot lands where
    it stood, and the axes of removed modules leave the bus.
    """

    def __init__(self, design: Design, channel: str, *, plant: Plant | None = None,
                 config: HilConfig = HilConfig(), calibration_dir: str | Path | None = None) -> None:
        self.full_design, self.channel, self.config = design, channel, config
        self.mechanics = hardware_mechanics(design, config)
        """Per joint of the full design: the emulated hardware's truth."""
        self.full_transports = sequential_transports(design, channel, config.first_node_id, config.imu_node_id)
        nodes = [n for m in design.modules for n in self._nodes_of(m.uid)]
        self._mechanics_of = dict(zip(nodes, self.mechanics, strict=True))
        self.calibration_dir = Path(calibration_dir) if calibration_dir is not None else None
        if self.calibration_dir is not None:
            write_factory_calibration(design, self.mechanics, self.calibration_dir, config.emulator.gyro_bias)
        self.error: BaseException | None = None
        """Set when the physics thread died (the axes then fall silent: stale feedback)."""
        self._own_plant = plant is None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.bus = can.Bus(interface=config.interface, channel=channel)
        self._install(design, plant)

    def _nodes_of(self, uid: str) -> list[int]:
        return list(self.full_transports.get(uid, {}).get("can", {}).get("node_ids", []))

    def _install(self, design: Design, plant: Plant | None, pose: tuple[float, float, float] | None = None) -> None:
        cfg = self.config
        self.design = design
        self.plant: Plant = BulletPlant(design, cfg.physics_dt, cfg.seed, pose, cfg.world) if plant is None else plant
        axes = [(n, self._mechanics_of[n]) for m in design.modules for n in self._nodes_of(m.uid)]
        self.emulator = OdriveEmulator(self.bus, self.plant, axes, cfg.imu_node_id, cfg.emulator)

    @property
    def transports(self) -> dict[str, dict[str, Any]]:
        """Per module uid of the present design, the transport dict its descriptor announces."""
        return {m.uid: self.full_transports[m.uid] for m in self.design.modules if m.uid in self.full_transports}

    @property
    def ground_truth(self) -> Callable[[], np.ndarray] | None:
        """The physics' true body state (for scoring a run), where the plant has one."""
        return self._base_state if isinstance(self.plant, BulletPlant) else None

    def _base_state(self) -> np.ndarray:
        assert isinstance(self.plant, BulletPlant)
        return self.plant.base_state()

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="can-hil", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self.emulator.run(self._stop, self.config.physics_dt, realtime=self.config.realtime)
        except Exception as exc:  # reported through .error; the daemon sees the silence as stale feedback
            log.error("emulated CAN robot stopped: %s", exc)
            self.error = exc

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def set_design(self, design: Design) -> None:
        """Rebuild the physics for ``design`` (a subset of the original modules), keeping the pose."""
        if design == self.design:
            return
        known = set(self.full_design.modules)
        extra = [m.uid for m in design.modules if m not in known]
        if extra or not self._own_plant:
            why = f"modules {extra} are not part of it" if extra else "its plant was given from outside"
            raise ValueError(f"the emulated robot {self.full_design.label()} cannot become {design.label()}: {why}")
        assert isinstance(self.plant, BulletPlant)
        base = self.plant.base_state()
        running = self._thread is not None
        self.stop()
        self.plant.close()
        self._install(design, None, (float(base[0]), float(base[1]), float(base[5])))
        if running:
            self.start()

    def close(self) -> None:
        self.stop()
        self.bus.shutdown()
        if self._own_plant and isinstance(self.plant, BulletPlant):
            self.plant.close()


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
    robot = EmulatedRobot(design, channel, plant=plant, config=config, calibration_dir=calibration_dir)
    robot.start()
    try:
        yield robot
    finally:
        robot.close()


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

    def configure(self, design: Design, transports: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        """Rebuild the emulated physics for ``design`` (modules unplugged or plugged back), then configure.

        The bundle's own wiring is the truth: announced transports that differ are logged and not used.
        """
        try:
            self.robot.set_design(design)
        except ValueError as exc:
            raise BackendFault(str(exc)) from exc
        own = self.robot.transports
        if transports is not None and {k: dict(v) for k, v in transports.items()} != own:
            log.warning("announced transports differ from the emulated robot's wiring; using the wiring")
        super().configure(design, own)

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

    can_log = settings.can_log
    backend = HilCanBackend(announced_design(design, settings.robot), channel=DEMO_CHANNEL, pace_dt=DEMO_CONTROL_DT,
                            config=HilConfig(world=settings.sim), can_log=str(can_log) if can_log is not None else None)
    return DemoRig(backend, backend.robot.transports)


DEMO_CHANNEL = "can0"
"""The virtual bus the demo's emulated robot sits on (the channel its descriptors announce)."""
DEMO_CONTROL_DT = 1.0 / 12.0
"""Control period the demo's writes are paced to [s] (the paper's and the shipped policy's dt)."""
