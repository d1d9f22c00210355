"""Left/right mirror images of states, actions and policy data.

A design's mirror image puts each body port's module on port 7 - k
(``Design.mirror``); a bilaterally symmetric design (every training
design) is its own mirror image. Where the physics is mirror-symmetric,
every MPC run has a mirror run that is just as good: reflect the world
across its x-z plane and each module across its own y-z plane. Cloning both
teaches the policy to do the mirror of what it does for the mirrored goal
(PyBullet shows the mapping exact up to contact-solver round-off on lwwnnl
and wlnlww: ``tests/test_mirror.py``). PyBullet's rigid contacts are not
symmetric on every design that stands on four or more points, though: the
solver shares their indeterminate load out unevenly, so on the six-wheeler
and the car, for example, a mirrored run is not a run of the simulated
robot (``bench/mirror_symmetry.py``).

Everything is linear per entry, ``x' = x[index] * sign + offset``:
- floating base (world frame): y, roll, yaw, vy, wx, wz change sign;
- the base's policy input: roll, wx, wz and the goal's dy, dyaw change sign
  (the yaw-aligned frame of the mirror is the mirror of the yaw-aligned frame);
- a joint with ``mirror_sign`` -1 (axis in the module's y-z plane): angle
  -> lower + upper - angle, velocity, set point and torque negated; +1: unchanged;
- entries move with their module to its mirrored place in the design order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from modules_hw.catalog import ModuleType
from modules_hw.design import Design
from policy.layouts import ROOT_POLICY_FEATURES

__all__ = ["MirrorMap", "state_mirror", "joint_mirror", "policy_input_mirror", "goal_mirror",
           "BASE_MIRROR_SIGNS", "ROOT_INPUT_MIRROR_SIGNS"]

BASE_MIRROR_SIGNS: dict[str, float] = {
    "x": 1, "y": -1, "z": 1, "roll": -1, "pitch": 1, "yaw": -1,
    "vx": 1, "vy": -1, "vz": 1, "wx": -1, "wy": 1, "wz": -1,
}
"""Sign of each floating-base state entry in the mirror image (polar vectors lose y, axial ones keep it)."""

ROOT_INPUT_MIRROR_SIGNS: dict[str, float] = {
    "roll": -1, "pitch": 1, "wx": -1, "wy": 1, "wz": -1, "goal_dx": 1, "goal_dy": -1, "goal_dyaw": -1,
}
"""Sign of each entry of the base's policy input (``policy.layouts.ROOT_POLICY_FEATURES``)."""


@dataclass(frozen=True)
class MirrorMap:
    """``x' = x[..., index] * sign + offset`` along the last axis."""

    index: np.ndarray
    sign: np.ndarray
    offset: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., self.index] * self.sign + self.offset

    def torch(self, x: torch.Tensor) -> torch.Tensor:
        """The same map on a tensor (float32)."""
        sign = torch.as_tensor(self.sign, dtype=x.dtype)
        offset = torch.as_tensor(self.offset, dtype=x.dtype)
        return x[..., torch.as_tensor(self.index)] * sign + offset


def _order(design: Design) -> list[int]:
    """For each module of the mirror image (its order): the index of the same module in ``design``."""
    mirrored = design.mirror()
    where = {m.uid: i for i, m in enumerate(design.modules)}
    return [where[m.uid] for m in mirrored.modules]


def _limb_entries(mtype: ModuleType, field: str) -> tuple[float, float]:
    """(sign, offset) of one limb state entry."""
    name, kind = field.rsplit(".", 1)
    joint = mtype.joint(name)
    sign = float(joint.mirror_sign)
    if sign not in (1.0, -1.0):
        raise ValueError(f"{mtype.name}.{name}: mirror_sign must be +1 or -1, got {joint.mirror_sign}")
    offset = joint.lower + joint.upper if (kind == "q" and sign < 0) else 0.0
    return sign, offset


def _build(design: Design, entries: list[list[tuple[float, float]]]) -> MirrorMap:
    """Per module (design order): its (sign, offset) entries -> the map into the mirror image's order."""
    starts = np.cumsum([0] + [len(e) for e in entries])
    index, sign, offset = [], [], []
    for src in _order(design):
        for k, (s, o) in enumerate(entries[src]):
            index.append(starts[src] + k)
            sign.append(s)
            offset.append(o)
    return MirrorMap(np.array(index, dtype=np.int64), np.array(sign), np.array(offset))


def state_mirror(design: Design) -> MirrorMap:
    """Flat module states (catalog layout, design order) -> the mirror image's."""
    entries = []
    for m in design.modules:
        t = design.catalog[m.type]
        if t.floating_base:
            entries.append([(float(BASE_MIRROR_SIGNS[f]), 0.0) for f in t.state_fields])
        else:
            entries.append([_limb_entries(t, f) for f in t.state_fields])
    return _build(design, entries)


def joint_mirror(design: Design) -> MirrorMap:
    """Per-joint vectors (set points u, velocities, torques; joint order) -> the mirror image's."""
    entries = [[(float(j.mirror_sign), 0.0) for j in design.catalog[m.type].joints] for m in design.modules]
    return _build(design, entries)


def policy_input_mirror(design: Design) -> MirrorMap:
    """Flat policy inputs (``policy.policy_net.PolicyLayout``) -> the mirror image's."""
    entries = []
    for m in design.modules:
        t = design.catalog[m.type]
        if t.floating_base:
            entries.append([(float(ROOT_INPUT_MIRROR_SIGNS[f]), 0.0) for f in ROOT_POLICY_FEATURES])
        else:
            entries.append([_limb_entries(t, f) for f in t.state_fields])
    return _build(design, entries)


def goal_mirror(goal: np.ndarray) -> np.ndarray:
    """A goal (x, y, yaw; velocity or displacement) in the mirror image."""
    return np.asarray(goal) * np.array([1.0, -1.0, -1.0])
