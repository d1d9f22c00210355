"""Scripted alternating gaits for designs with legs, and a random family of them.

A leg is a module on a body port with at least two joints and no continuous
one (a wheel has one). The gait: each leg's first joint (the base, turning
about the vertical) swings its foot around the nominal angle, and its second
(the shoulder) lifts the foot during the swing half of the cycle. Legs that
follow each other around the body are half a cycle apart: an alternating
tripod on a hexapod, a trot on four legs. A proportional velocity command
(``GAIT_GAIN``) holds each joint on its target, so the actions depend on the
state: the gait is closed-loop.

Direction: a foot on the port at yaw ``y`` sweeps tangentially, so for a body
heading ``h`` (0: +x, pi/2: +y) its swing amplitude is scaled by
``cos(y - h)`` (a leg pointing along the heading cannot push along it), and a
turn adds the same share to every leg. With ``heading = 0`` and no turn this
is the gait of ``policy.model_probe --gait``, which walks a hexapod about
0.3 m/s.

:func:`random_gait_actions` is the rollout family "gait" of
:mod:`sim_backend.rollouts` (not the paper's): every ``segment`` steps it
draws a new heading, turn, amplitude and period, and joints that are not legs
follow the paper's smooth random splines, so wheels still explore.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from modules_hw.design import Design, ModuleNode

__all__ = ["GAIT_GAIN", "GaitParams", "is_leg", "has_legs", "gait_actions", "random_gait_params"]

GAIT_GAIN = 6.0
"""Proportional gain [1/s] from joint-angle error to velocity command of the scripted gait."""


@dataclass(frozen=True)
class GaitParams:
    """One gait: where it walks and how."""

    heading: float = 0.0
    """Direction of travel in the body frame [rad] (0: +x, pi/2: +y)."""
    speed: float = 1.0
    """Share of the swing spent on translation, in [-1, 1] (negative: walk backwards)."""
    turn: float = 0.0
    """Share of the swing spent on turning, in [-1, 1] (positive: counter-clockwise seen from above)."""
    amplitude: float = 0.4
    """Base-joint swing [rad] at full share, and shoulder lift [rad]."""
    period: float = 0.75
    """Gait cycle [s]."""


def is_leg(design: Design, node: ModuleNode) -> bool:
    """A module on a body port with at least two joints and no continuous one (not a wheel)."""
    mtype = design.catalog[node.type]
    return len(mtype.joints) >= 2 and not any(j.continuous for j in mtype.joints) and node.port is not None


def has_legs(design: Design) -> bool:
    return any(is_leg(design, m) for m in design.modules)


def gait_actions(design: Design, state: np.ndarray, vmax: np.ndarray, t: float,
                 params: GaitParams = GaitParams()) -> np.ndarray:
    """The gait's actions in [-1, 1] at time ``t`` [s] from the flat ``state``; joints not on legs get 0."""
    from sim_backend.env import state_slices

    u = np.zeros(design.num_joints)
    ports = design.catalog[design.root.type].ports
    legs = sorted(int(m.port or 0) for m in design.modules if is_leg(design, m))  # ports go around the body
    joint = 0
    for node, sl in zip(design.modules, state_slices(design), strict=True):
        mtype = design.catalog[node.type]
        n = len(mtype.joints)
        if is_leg(design, node):
            assert node.port is not None
            phase = 2 * math.pi * t / params.period + math.pi * (legs.index(node.port) % 2)
            share = params.speed * math.cos(ports[node.port - 1].yaw - params.heading) - params.turn
            q = state[sl][:n]
            targets = [j.nominal for j in mtype.joints]
            targets[0] += params.amplitude * share * math.sin(phase)
            targets[1] += -params.amplitude * max(0.0, math.cos(phase))
            for i, target in enumerate(targets):
                u[joint + i] = GAIT_GAIN * (target - q[i]) / vmax[joint + i]
        joint += n
    return np.clip(u, -1.0, 1.0)


def random_gait_params(rng: np.random.Generator) -> GaitParams:
    """Heading uniform, speed share in [0, 1], turn share in +-(1 - speed), amplitude 0.2-0.5 rad, period 0.5-1 s."""
    speed = rng.uniform(0.0, 1.0)
    turn = rng.uniform(-1.0, 1.0) * (1.0 - speed)
    return GaitParams(heading=float(rng.uniform(-math.pi, math.pi)), speed=float(speed), turn=float(turn),
                      amplitude=float(rng.uniform(0.2, 0.5)), period=float(rng.uniform(0.5, 1.0)))
