"""The sim backend through the Backend lifecycle, on real PyBullet."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from modules_hw.backend import BackendFault, JointCommand
from modules_hw.design import Design
from robotd.backends import create_backend
from sim_backend.backend import SimBackend


def _spin(design: Design, value: float) -> np.ndarray:
    return np.array([value if n.endswith(".drive") else 0.0 for n in design.joint_names()])


def test_lifecycle_clips_steps_in_lock_step_and_reports_the_body() -> None:
    car = Design.from_name("wnwwnw")
    backend = create_backend("sim", {"seed": 1})
    assert isinstance(backend, SimBackend)
    with backend:
        with pytest.raises(BackendFault, match="configure"):
            backend.read()
        backend.configure(car)
        before = backend.read()
        assert before.stamp == 0.0 and before.base_state is not None
        idle = backend.write(JointCommand(_spin(car, 2.0), np.zeros(car.num_joints)))
        np.testing.assert_array_equal(idle.velocity, 0.0)  # not active: idle actuators
        backend.activate()
        vmax = car.catalog["wheel"].joint("drive").vmax
        effort = car.catalog["wheel"].joint("drive").effort
        for _ in range(12):
            sent = backend.write(JointCommand(_spin(car, 100.0), _spin(car, 1e3)))
        np.testing.assert_allclose(sent.velocity, _spin(car, vmax))
        np.testing.assert_allclose(sent.torque, _spin(car, effort))
        fb = backend.read()
        assert fb.stamp == pytest.approx(13 / 12)
        assert fb.base_state is not None and fb.base_state[11] < -0.5  # positive drives turn clockwise
        assert fb.imu.gyro[2] == pytest.approx(fb.base_state[11], abs=1e-3)
        np.testing.assert_allclose(fb.imu.rpy, fb.base_state[3:6])
        assert np.all(fb.velocity[1::2] > 0.5 * vmax)
        backend.deactivate()
        backend.write(JointCommand(_spin(car, 1.0), np.zeros(car.num_joints)))
        backend.write(JointCommand(_spin(car, 1.0), np.zeros(car.num_joints)))
        assert np.all(np.abs(backend.read().velocity[1::2]) < 0.3 * vmax)
        with pytest.raises(BackendFault, match="8 velocities"):
            backend.write(JointCommand.zeros(3))
        with pytest.raises(BackendFault, match="non-finite"):
            backend.write(JointCommand(np.full(8, np.nan), np.zeros(8)))


def test_backend_options_give_soft_contacts_and_refuse_bad_ones() -> None:
    d = Design.from_name("wwwwww")
    backend = create_backend("sim", {"contact_stiffness": 30000, "contact_damping": 250})
    assert isinstance(backend, SimBackend)
    assert (backend.config.contact_stiffness, backend.config.contact_damping) == (30000.0, 250.0)
    assert create_backend("sim", {"contact_stiffness": 0}).config.contact_stiffness is None  # type: ignore[attr-defined]
    try:
        backend.configure(d)
        backend.activate()
        for _ in range(12):
            backend.write(JointCommand(np.zeros(d.num_joints), np.zeros(d.num_joints)))
        loads = backend.env.ground_loads()
        assert max(loads.values()) < 2 * min(loads.values())
    finally:
        backend.close()
    with pytest.raises(BackendFault, match="contact_stiffness -1.0: give a positive stiffness"):
        create_backend("sim", {"contact_stiffness": -1})


def test_a_new_design_lands_where_the_old_body_stood() -> None:
    car, hybrid = Design.from_name("wnwwnw"), Design.from_name("lwllwl")
    backend = SimBackend()
    with backend:
        backend.configure(car)
        backend.activate()
        for _ in range(12):
            backend.write(JointCommand(_spin(car, 1.0), np.zeros(car.num_joints)))
        old = backend.read().base_state
        assert old is not None and abs(old[5]) > 0.3
        backend.deactivate()
        backend.configure(hybrid)
        new = backend.read()
        assert new.position.shape == (hybrid.num_joints,)
        assert new.base_state is not None
        np.testing.assert_allclose(new.base_state[[0, 1]], old[[0, 1]], atol=0.03)
        assert math.remainder(new.base_state[5] - old[5], 2 * math.pi) == pytest.approx(0.0, abs=0.05)
        assert new.stamp == 0.0


def test_a_flipped_robot_faults_on_read_until_configured_again() -> None:
    car = Design.from_name("wnwwnw")
    backend = SimBackend()
    with backend:
        backend.configure(car)
        states = backend.env.module_states()
        base = states[0].copy()
        base[3] = math.pi
        backend.env.set_state([base, *states[1:]])
        with pytest.raises(BackendFault, match="flipped"):
            backend.read()
        backend.configure(car)
        assert not backend.env.flipped
        assert backend.read().base_state is not None


def test_realtime_paces_writes_to_the_control_period() -> None:
    car = Design.from_name("wnwwnw")
    backend = SimBackend(realtime=True)
    with backend:
        backend.configure(car)
        backend.activate()
        start = time.monotonic()
        for _ in range(4):
            backend.write(JointCommand.zeros(car.num_joints))
        assert time.monotonic() - start >= 4 * backend.env.dt * 0.9
