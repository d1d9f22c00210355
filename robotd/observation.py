"""Per-module policy inputs from backend feedback, and the goal conversion.

The policy takes, per module (design order, see ``policy/layouts.py``):

- root (body): roll, pitch, angular rate in the yaw-aligned frame, and the
  goal as a displacement over the planning horizon;
- limbs: their joint angles (non-continuous joints) then joint velocities.

Goals arrive as body velocities (vx, vy, wz in the yaw-aligned frame);
:func:`goal_to_displacement` is the one place they become the policy's goal.
"""

from __future__ import annotations

import math

import numpy as np

from modules_hw.backend import Feedback
from modules_hw.design import Design
from policy.goals import GoalLimits, velocity_to_displacement

__all__ = ["goal_to_displacement", "ObservationBuilder"]


def goal_to_displacement(velocity: np.ndarray, limits: GoalLimits) -> np.ndarray:
    """Goal velocity (vx [m/s], vy [m/s], wz [rad/s]) -> policy goal (dx [m], dy [m], dyaw [rad]).

    The policy was trained on goals given as the desired displacement of the
    body in the yaw-aligned frame over the planning horizon of ``T`` states
    (``limits.horizon``, 20), whose targets move linearly from the start pose:
    that spans ``T - 1`` control steps of the checkpoint's ``dt``, so the goal
    is ``(vx, vy, wz) * (T - 1) * dt`` (the same conversion as training,
    :func:`policy.goals.velocity_to_displacement`; a 10-step window of
    perfect tracking then covers ``goal * 10 / 19``, as the metric assumes).
    """
    return velocity_to_displacement(np.asarray(velocity, dtype=float), limits)


class ObservationBuilder:
    """Builds the per-module policy inputs of one design from a Feedback.

    Each limb's input is one index into ``[position, velocity]`` (worked out
    once per design), so a tick costs one array operation per module.
    """

    def __init__(self, design: Design) -> None:
        self.design = design
        self.num_joints = sum(design.catalog[node.type].num_joints for node in design.modules)
        self._index: list[np.ndarray | None] = []
        """Per module: its entries in ``[position, velocity]`` (None: the root, built from the IMU)."""
        start = 0
        for node in design.modules:
            mtype = design.catalog[node.type]
            n = mtype.num_joints
            if mtype.floating_base:
                self._index.append(None)
            else:  # angles of the non-continuous joints, then every joint's velocity
                angles = [start + k for k, j in enumerate(mtype.joints) if not j.continuous]
                self._index.append(np.array(angles + [self.num_joints + start + k for k in range(n)], dtype=int))
            start += n
        self._has_root = any(index is None for index in self._index)

    def build(self, feedback: Feedback, goal_displacement: np.ndarray) -> list[np.ndarray]:
        """Policy inputs per module, in design order."""
        if feedback.position.shape != (self.num_joints,):
            raise ValueError(
                f"feedback has {feedback.position.shape} joints, design {self.design.label()} has {self.num_joints}"
            )
        joints = np.concatenate((feedback.position, feedback.velocity))
        root = _root_input(feedback.imu.rpy, feedback.imu.gyro, goal_displacement) if self._has_root else None
        return [joints[index] if index is not None else root.copy() for index in self._index]  # type: ignore[union-attr]

    def yaw_rate(self, feedback: Feedback) -> float:
        """The body's yaw rate [rad/s] in the yaw-aligned frame (the z rate of its policy input)."""
        return _yaw_frame_rates(feedback.imu.rpy, feedback.imu.gyro)[2]

    def is_finite(self, inputs: list[np.ndarray]) -> bool:
        return all(bool(np.all(np.isfinite(x))) for x in inputs)


def _yaw_frame_rates(rpy: np.ndarray, gyro: np.ndarray) -> tuple[float, float, float]:
    """:func:`policy.layouts.gyro_to_yaw_frame` of one reading in scalar arithmetic: a dozen NumPy
    calls on 3-vectors cost more than the numbers (equal to float64 rounding, tests)."""
    roll, pitch = float(rpy[0]), float(rpy[1])
    wx, wy, wz = float(gyro[0]), float(gyro[1]), float(gyro[2])
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    y1 = cr * wy - sr * wz  # R_x(roll) w
    z1 = sr * wy + cr * wz
    return cp * wx + sp * z1, y1, -sp * wx + cp * z1  # R_y(pitch) (.)


def _root_input(rpy: np.ndarray, gyro: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """:func:`policy.layouts.root_policy_input` of one reading (rates through :func:`_yaw_frame_rates`)."""
    return np.array([float(rpy[0]), float(rpy[1]), *_yaw_frame_rates(rpy, gyro), *goal])
