"""Heading hold: the goal's yaw rate corrected by the gyro, around any policy.

The policy takes a goal velocity and nothing that remembers where the body
was meant to point. A design whose modules push unevenly (one side a wheel,
the other a leg or nothing) then turns a little at every step of a straight
run and never turns back: the policy alone keeps only the yaw *rate* it sees
this step, and on such designs it settles on the wrong one. Heading hold is
the outer loop a driver adds with the steering wheel: integrate the yaw
rate the goal asks for and the yaw rate the gyro measures, and ask the
policy for

    wz' = clip(wz + gain * e, -max_yaw_rate, max_yaw_rate),
    e   = clip(e + (wz - gyro_z) * dt, -max_error, max_error)

so a body that has turned too far left is told to turn right until its
heading is where the goal's yaw rate would have put it. Only the gyro is
needed (the IMU's yaw rate, which the policy already reads), no position
estimate. ``max_error`` bounds how much turning a blocked or lifted robot
can build up; ``gain`` [1/s] is how fast an error is taken back.

The hold is state: :meth:`HeadingHold.reset` clears it at every new run
(``robotd eval``: each goal; the daemon: every tick it is not driving the robot).
A checkpoint asks for it with ``inference.heading_hold`` (the gain; 0 or
absent: off), see :class:`policy.runtime.PolicyRunner`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["HeadingHold", "MAX_HEADING_ERROR"]

MAX_HEADING_ERROR = 0.5
"""Default bound on the integrated heading error [rad]."""


@dataclass
class HeadingHold:
    """The heading-hold outer loop (see the module docstring)."""

    gain: float
    """How fast a heading error is taken back [1/s]; 0 passes goals through unchanged."""
    max_yaw_rate: float
    """The corrected yaw rate is clipped to +-this [rad/s] (the policy's goal limit)."""
    max_error: float = MAX_HEADING_ERROR
    """Bound on the integrated heading error [rad]."""
    error: float = field(default=0.0, init=False)
    """Integrated heading error so far [rad]: positive when the body points right of where it should."""

    def __post_init__(self) -> None:
        for name in ("gain", "max_yaw_rate", "max_error"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"heading hold {name} must be a finite number >= 0, got {value!r}")

    def reset(self) -> None:
        """Forget the heading error (a new run, a new enable, a new design)."""
        self.error = 0.0

    def __call__(self, velocity: np.ndarray, yaw_rate: float, dt: float) -> np.ndarray:
        """The goal velocity (vx, vy, wz) to give the policy this step, given the measured ``yaw_rate``.

        ``yaw_rate`` is the body's yaw rate [rad/s] (the z rate in the yaw-aligned frame, as in the
        policy's body input) and ``dt`` the control period [s]. A non-finite ``yaw_rate`` leaves the
        error as it was (the policy's own input check reports the reading).
        """
        velocity = np.asarray(velocity, dtype=float)
        if self.gain == 0.0:
            return velocity
        wz = float(velocity[2])
        if math.isfinite(yaw_rate):
            self.error = min(max(self.error + (wz - float(yaw_rate)) * dt, -self.max_error), self.max_error)
        out = velocity.copy()
        out[2] = min(max(wz + self.gain * self.error, -self.max_yaw_rate), self.max_yaw_rate)
        return out
