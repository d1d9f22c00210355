"""Per-module policy inputs from backend feedback, and the goal conversion.

The policy takes, per module (design order, see ``policy/layouts.py``):

- root (body): roll, pitch, angular rate in the yaw-aligned frame, and the
  goal as a displacement over the planning horizon;
- limbs: their joint angles (non-continuous joints) then joint velocities.

Goals arrive as body velocities (vx, vy, wz in the yaw-aligned frame);
:func:`goal_to_displacement` is the one place they become the policy's goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modules_hw.backend import Feedback
from modules_hw.design import Design
from policy import layouts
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


@dataclass(frozen=True)
class _Slot:
    """Where one module's entries sit in the design's joint arrays."""

    joints: slice
    angles: np.ndarray
    """Indices (into the design's joint arrays) of the module's non-continuous joints."""
    is_root: bool


class ObservationBuilder:
    """Builds the per-module policy inputs of one design from a Feedback."""

    def __init__(self, design: Design) -> None:
        self.design = design
        self._slots: list[_Slot] = []
        start = 0
        for node in design.modules:
            mtype = design.catalog[node.type]
            n = mtype.num_joints
            angles = np.array([start + i for i, j in enumerate(mtype.joints) if not j.continuous], dtype=int)
            self._slots.append(_Slot(slice(start, start + n), angles, mtype.floating_base))
            start += n
        self.num_joints = start

    def build(self, feedback: Feedback, goal_displacement: np.ndarray) -> list[np.ndarray]:
        """Policy inputs per module, in design order."""
        if feedback.position.shape != (self.num_joints,):
            raise ValueError(
                f"feedback has {feedback.position.shape} joints, design {self.design.label()} has {self.num_joints}"
            )
        rpy, gyro = np.asarray(feedback.imu.rpy, float), np.asarray(feedback.imu.gyro, float)
        rates = layouts.gyro_to_yaw_frame(rpy, gyro)
        out: list[np.ndarray] = []
        for slot in self._slots:
            if slot.is_root:
                out.append(layouts.root_policy_input(rpy, rates, goal_displacement))
            else:
                out.append(np.concatenate([feedback.position[slot.angles], feedback.velocity[slot.joints]]))
        return out

    def is_finite(self, inputs: list[np.ndarray]) -> bool:
        return all(bool(np.all(np.isfinite(x))) for x in inputs)
