"""Per-module policy inputs from backend feedback, and the goal conversion.

The policy takes, per module (design order, see ``policy/layouts.py``):

- root (body): roll, pitch, angular rate in the yaw-aligned frame, and the
  goal as a displacement over the planning horizon;
- limbs: their joint angles (non-continuous joints) then joint velocities.

Goals arrive as body velocities (vx, vy, wz in the yaw-aligned frame);
:func:`goal_to_displacement` is the one place they become the policy's goal.
"""

from __future__ import annotations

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


class ObservationBuilder:
    """Builds the per-module policy inputs of one design from a Feedback.

    The limbs' inputs are gathered with one index into ``[position, velocity]``
    for the whole design (indices worked out once per design) and split per
    module, so a tick costs a few array operations whatever the design's size.
    """

    def __init__(self, design: Design) -> None:
        self.design = design
        start = 0
        gather: list[int] = []
        ends: list[int] = []
        roots: list[int] = []
        num_joints = sum(design.catalog[node.type].num_joints for node in design.modules)
        for i, node in enumerate(design.modules):
            mtype = design.catalog[node.type]
            n = mtype.num_joints
            if mtype.floating_base:
                roots.append(i)
            else:
                # angles of the non-continuous joints, then every joint's velocity
                gather += [start + k for k, j in enumerate(mtype.joints) if not j.continuous]
                gather += [num_joints + start + k for k in range(n)]
                ends.append(len(gather))
            start += n
        self.num_joints = num_joints
        self._gather = np.array(gather, dtype=int)
        self._ends = ends[:-1]
        self._limbs = len(ends)
        self._roots = roots

    def build(self, feedback: Feedback, goal_displacement: np.ndarray) -> list[np.ndarray]:
        """Policy inputs per module, in design order."""
        if feedback.position.shape != (self.num_joints,):
            raise ValueError(
                f"feedback has {feedback.position.shape} joints, design {self.design.label()} has {self.num_joints}"
            )
        rpy, gyro = np.asarray(feedback.imu.rpy, float), np.asarray(feedback.imu.gyro, float)
        limbs = np.concatenate([feedback.position, feedback.velocity])[self._gather]
        out: list[np.ndarray] = np.split(limbs, self._ends) if self._limbs else []
        if self._roots:
            root = layouts.root_policy_input(rpy, layouts.gyro_to_yaw_frame(rpy, gyro), goal_displacement)
            for i in self._roots:
                out.insert(i, root.copy() if len(self._roots) > 1 else root)
        return out

    def is_finite(self, inputs: list[np.ndarray]) -> bool:
        return all(bool(np.all(np.isfinite(x))) for x in inputs)
