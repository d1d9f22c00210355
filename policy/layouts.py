"""Per-module input and output layouts of the model and the policy.

Everything is derived from the catalog, so a new module type needs no
edits here. Shapes are batched over leading dimensions (``[..., dim]``).

States (``sim_backend`` and data sets) are per module in the catalog's
layout: the floating base has 12 world-frame entries (x, y, z, roll,
pitch, yaw, world linear velocity, world angular velocity); a limb has its
non-continuous joint angles, then all its joint velocities.

Policy inputs per module:
- floating base: roll, pitch, angular velocity in the yaw-aligned frame
  (3), and the goal (dx, dy in the yaw-aligned frame, dyaw) = 8;
- limb: its state (joint angles and velocities).

Policy outputs per module: for each joint, a normalised velocity set point
u in [-1, 1] (velocity = u * vmax) and a normalised feed-forward torque
(torque = tau * effort); laid out as [u_1..u_J, tau_1..tau_J].

Model inputs per module: the state in the yaw-aligned model frame (base:
x, y and yaw dropped, velocities rotated by -yaw) followed by the module's
actions; model outputs: the state delta in that frame (full state width).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from modules_hw.catalog import Catalog, ModuleType
from modules_hw.design import Design

__all__ = [
    "GOAL_DIM",
    "ROOT_POLICY_FEATURES",
    "policy_in_dims",
    "policy_out_dims",
    "model_in_dims",
    "model_out_dims",
    "yaw_frame_angular_velocity",
    "gyro_to_yaw_frame",
    "root_policy_input",
    "policy_inputs",
    "split_policy_output",
    "joint_limits",
]

GOAL_DIM = 3
ROOT_POLICY_FEATURES = ("roll", "pitch", "wx", "wy", "wz", "goal_dx", "goal_dy", "goal_dyaw")


def policy_in_dims(catalog: Catalog) -> dict[str, int]:
    return {t.name: (len(ROOT_POLICY_FEATURES) if t.floating_base else t.state_dim) for t in catalog.types}


def policy_out_dims(catalog: Catalog) -> dict[str, int]:
    return {t.name: 2 * t.num_joints for t in catalog.types}


def model_in_dims(catalog: Catalog) -> dict[str, int]:
    return {t.name: (t.state_dim - 3 if t.floating_base else t.state_dim) + t.action_dim for t in catalog.types}


def model_out_dims(catalog: Catalog) -> dict[str, int]:
    return {t.name: t.state_dim for t in catalog.types}


def _rot_z(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    x, y = v[..., 0], v[..., 1]
    return np.stack([c * x - s * y, s * x + c * y, v[..., 2]], axis=-1)


def yaw_frame_angular_velocity(base_state: np.ndarray) -> np.ndarray:
    """World angular velocity of a 12-vector base state, rotated by -yaw."""
    return _rot_z(base_state[..., 9:12], -base_state[..., 5])


def gyro_to_yaw_frame(rpy: np.ndarray, gyro: np.ndarray) -> np.ndarray:
    """Body-frame gyro rates -> the yaw-aligned frame (R_y(pitch) R_x(roll) w)."""
    roll, pitch = rpy[..., 0], rpy[..., 1]
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    wx, wy, wz = gyro[..., 0], gyro[..., 1], gyro[..., 2]
    # R_x(roll) w
    y1 = cr * wy - sr * wz
    z1 = sr * wy + cr * wz
    # R_y(pitch) (.)
    x2 = cp * wx + sp * z1
    z2 = -sp * wx + cp * z1
    return np.stack([x2, y1, z2], axis=-1)


def root_policy_input(rpy: np.ndarray, yaw_frame_rates: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The floating base's policy input: roll, pitch, rates (yaw frame), goal."""
    return np.concatenate([rpy[..., :2], yaw_frame_rates, goal], axis=-1)


def policy_inputs(design: Design, module_states: Sequence[np.ndarray], goal: np.ndarray) -> list[np.ndarray]:
    """Policy inputs per module (design order) from world-frame module states."""
    out = []
    for node, state in zip(design.modules, module_states, strict=True):
        mtype = design.catalog[node.type]
        if mtype.floating_base:
            out.append(root_policy_input(state[..., 3:6], yaw_frame_angular_velocity(state), goal))
        else:
            out.append(np.asarray(state))
    return out


def split_policy_output(mtype: ModuleType, output: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised policy output -> (velocity [rad/s], torque [Nm]) per joint, clipped to limits."""
    j = mtype.num_joints
    u = np.clip(output[..., :j], -1.0, 1.0)
    tau = np.clip(output[..., j : 2 * j], -1.0, 1.0)
    vmax = np.array([jt.vmax for jt in mtype.joints])
    effort = np.array([jt.effort for jt in mtype.joints])
    return u * vmax, tau * effort


def joint_limits(design: Design) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per joint of the design (action order): lower, upper [rad], vmax [rad/s], effort [Nm]."""
    joints = [jt for m in design.modules for jt in design.catalog[m.type].joints]
    return (
        np.array([jt.lower for jt in joints]),
        np.array([jt.upper for jt in joints]),
        np.array([jt.vmax for jt in joints]),
        np.array([jt.effort for jt in joints]),
    )
