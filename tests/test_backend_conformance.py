"""One conformance suite for every backend: the same lifecycle and read/write checks.

Add a backend by adding a factory to BACKENDS (name -> function returning a
fresh, unconfigured backend and the transports its modules announce).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pytest

from modules_hw.agent import descriptors_for
from modules_hw.backend import Backend, BackendFault, JointCommand
from modules_hw.design import Design
from policy.layouts import joint_limits
from robotd.backends import create_backend

Transports = Mapping[str, Mapping[str, Any]]
Factory = Callable[[Design], tuple[Backend, Transports | None]]


def _fake(design: Design) -> tuple[Backend, Transports | None]:
    return create_backend("fake", {}), None


def _sim(design: Design) -> tuple[Backend, Transports | None]:
    return create_backend("sim", {}), None


def _can(design: Design) -> tuple[Backend, Transports | None]:
    from robotd.can_hil import HilCanBackend

    # emulated ODrives + PyBullet on the virtual bus "can0" (what descriptors_for announces), paced writes
    made = HilCanBackend(design, pace_dt=1 / 12)
    return made, made.robot.transports


BACKENDS: dict[str, Factory] = {"fake": _fake, "sim": _sim, "can": _can}
"""Backend name -> factory."""

DESIGN = Design.from_name("wnwwnw")
SMALLER = Design.from_name("wnwnnw")


def transports_for(design: Design) -> dict[str, dict[str, Any]]:
    """The transports emulated modules announce, keyed by the design's own uids."""
    descs = descriptors_for(design, "r1")
    return {m.uid: dict(d.transport) for m, d in zip(design.modules, descs, strict=True)}


@pytest.fixture(params=sorted(BACKENDS))
def backend(request: pytest.FixtureRequest) -> Any:
    made, transports = BACKENDS[request.param](DESIGN)
    made.configure(DESIGN, transports if transports is not None else transports_for(DESIGN))
    yield made
    made.close()


def _run(backend: Backend, command: JointCommand, ticks: int) -> JointCommand:
    sent = command
    for _ in range(ticks):
        sent = backend.write(command)
    return sent


def test_read_before_configure_is_a_fault() -> None:
    for name, factory in BACKENDS.items():
        fresh, _ = factory(DESIGN)
        with pytest.raises(BackendFault):
            fresh.read()
        fresh.close()
        fresh.close()  # idempotent
        assert name


def test_feedback_shapes_and_values(backend: Backend) -> None:
    fb = backend.read()
    n = DESIGN.num_joints
    for arr in (fb.position, fb.velocity, fb.torque):
        assert arr.shape == (n,) and np.all(np.isfinite(arr))
    assert fb.imu.rpy.shape == (3,) and fb.imu.gyro.shape == (3,)
    assert abs(fb.imu.rpy[0]) < 0.3 and abs(fb.imu.rpy[1]) < 0.3, "the robot stands upright after configure"


def test_idle_writes_do_not_move_the_joints(backend: Backend) -> None:
    _, _, vmax, _ = joint_limits(DESIGN)
    _run(backend, JointCommand(0.8 * vmax, np.zeros(len(vmax))), 6)
    fb = backend.read()
    assert np.max(np.abs(fb.velocity)) < 0.3 * float(np.min(vmax))


def test_active_writes_are_clipped_and_move_the_joints(backend: Backend) -> None:
    _, _, vmax, effort = joint_limits(DESIGN)
    before = backend.read()
    backend.activate()
    sent = backend.write(JointCommand(10 * vmax, -10 * effort))
    np.testing.assert_allclose(sent.velocity, vmax)
    np.testing.assert_allclose(sent.torque, -effort)
    drive = np.array([j.endswith("drive") for j in DESIGN.joint_names()])
    command = JointCommand(np.where(drive, 0.5 * vmax, 0.0), np.zeros(len(vmax)))
    _run(backend, command, 6)
    after = backend.read()
    assert after.stamp > before.stamp
    assert np.all(after.velocity[drive] > 0.2 * vmax[drive]), "drive joints follow a velocity set point"
    assert np.all(after.position[drive] > before.position[drive])


def test_bad_commands_are_faults(backend: Backend) -> None:
    backend.activate()
    n = DESIGN.num_joints
    with pytest.raises(BackendFault):
        backend.write(JointCommand(np.zeros(n + 1), np.zeros(n + 1)))
    bad = np.zeros(n)
    bad[0] = np.nan
    with pytest.raises(BackendFault):
        backend.write(JointCommand(bad, np.zeros(n)))


def test_deactivate_stops_and_design_change_reconfigures(backend: Backend) -> None:
    _, _, vmax, _ = joint_limits(DESIGN)
    backend.activate()
    _run(backend, JointCommand(0.5 * vmax, np.zeros(len(vmax))), 4)
    backend.deactivate()
    backend.deactivate()  # idempotent
    _run(backend, JointCommand(0.5 * vmax, np.zeros(len(vmax))), 8)
    drive = np.array([j.endswith("drive") for j in DESIGN.joint_names()])
    assert np.max(np.abs(backend.read().velocity[drive])) < 0.5 * float(np.min(vmax[drive]))
    backend.configure(SMALLER, transports_for(SMALLER))
    fb = backend.read()
    assert fb.position.shape == (SMALLER.num_joints,)
    backend.activate()
    assert backend.write(JointCommand.zeros(SMALLER.num_joints)).velocity.shape == (SMALLER.num_joints,)
