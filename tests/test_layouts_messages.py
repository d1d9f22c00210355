"""Unit tests: policy/model layouts and the Zenoh message formats."""

from __future__ import annotations

import math

import numpy as np
import pytest

from modules_hw.catalog import DEFAULT_CATALOG as CAT
from modules_hw.design import Design
from policy import layouts
from robotd.messages import EStop, Goal, MessageError, Status


def test_dims_from_catalog() -> None:
    assert layouts.policy_in_dims(CAT) == {"body": 8, "leg": 6, "wheel": 3}
    assert layouts.policy_out_dims(CAT) == {"body": 0, "leg": 6, "wheel": 4}
    assert layouts.model_in_dims(CAT) == {"body": 9, "leg": 9, "wheel": 5}
    assert layouts.model_out_dims(CAT) == {"body": 12, "leg": 6, "wheel": 3}


def test_gyro_to_yaw_frame_matches_world_rotation() -> None:
    rng = np.random.default_rng(0)
    rpy = rng.uniform(-0.5, 0.5, 3)
    gyro = rng.normal(size=3)
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    world = rz @ ry @ rx @ gyro
    base = np.zeros(12)
    base[3:6] = rpy
    base[9:12] = world
    np.testing.assert_allclose(layouts.gyro_to_yaw_frame(rpy, gyro), layouts.yaw_frame_angular_velocity(base), atol=1e-12)


def test_policy_inputs_and_outputs() -> None:
    d = Design.from_name("lnwwnl")
    states = [np.zeros(CAT[m.type].state_dim) for m in d.modules]
    inputs = layouts.policy_inputs(d, states, np.array([0.1, 0.0, 0.2]))
    assert [x.shape[-1] for x in inputs] == [8, 6, 3, 3, 6]
    vel, tau = layouts.split_policy_output(CAT["wheel"], np.array([2.0, -0.5, 0.5, 0.0]))
    np.testing.assert_allclose(vel, [1.466, -1.57])
    np.testing.assert_allclose(tau, [6.5, 0.0])


def test_goal_round_trip_and_errors() -> None:
    g = Goal(0.1, -0.2, 0.3, enable=True, seq=7, stamp=12.5)
    assert Goal.decode(g.encode()) == g
    with pytest.raises(MessageError, match="not valid JSON"):
        Goal.decode(b"{nope")
    with pytest.raises(MessageError, match="'vx' must be a number"):
        Goal.decode(b'{"vx": "fast", "stamp": 1}')
    with pytest.raises(MessageError, match="not finite"):
        Goal.decode(b'{"vx": NaN, "stamp": 1}')
    with pytest.raises(MessageError, match="exceeds"):
        Goal.decode(b"[" + b" " * 5000 + b"]")
    with pytest.raises(MessageError, match="speed"):
        Goal(1.0, 0, 0, stamp=0).check_limits(0.314, 1.1)
    assert EStop.decode(EStop(False, "pad", 3, 1.0).encode()) == EStop(False, "pad", 3, 1.0)
    assert Status.decode(Status("READY", "llllll", stamp=2.0).encode()).design == "llllll"
