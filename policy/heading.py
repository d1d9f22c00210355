"""Heading hold: the goal's yaw rate corrected by the gyro, around any policy.

The policy takes a goal velocity and nothing that remembers where the body
was meant to point. A design whose modules push unevenly (one side a wheel,
the other a leg or nothing) then turns a little at every step of a straight
run and never turns back: the policy alone keeps only the yaw *rate* it sees
this step, and on such designs it settles on the wrong one. Heading hold is
the outer loop a driver adds with the steering wheel: integrate the yaw
rate the goal asks for and the yaw rate the gyro measures, and ask the
policy for

    wz' = clip(wz + gain * e, -cap, cap),  cap = min(max_yaw_rate, max(|wz|, turn_cap))
    e   = clip(e + (wz - gyro_z) * dt, -max_error, max_error)

so a body that has turned too far left is told to turn right until its
heading is where the goal's yaw rate would have put it. Only the gyro is
needed (the IMU's yaw rate, which the policy already reads), no position
estimate. ``max_error`` bounds how much turning a blocked or lifted robot
can build up; ``gain`` [1/s] is how fast an error is taken back;
``turn_cap`` keeps the corrected command within the turning rates the
policy handles (a legged design asked to turn at the 1.1 rad/s limit
stalls), unless the goal itself asks for more.

The hold is state, and it holds the heading for one command: a goal
that differs from the one the error was counted for by more than
``new_goal`` (a fraction of the goal limits, in any component) starts it
afresh, as :meth:`HeadingHold.reset` does at every new run (``robotd
eval``: each goal; the daemon: every tick it is not driving the robot).
So a turn the robot could not make is not made up for after the goal
has moved on, while a stick held steady (or trembling within
``new_goal``) keeps the heading.
A checkpoint asks for it with ``inference.heading_hold`` (the gain; 0 or
absent: off) and ``inference.heading_turn_cap`` (rad/s; absent: none), see
:class:`policy.runtime.PolicyRunner`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["HeadingHold", "MAX_HEADING_ERROR", "NEW_GOAL", "is_rate"]

MAX_HEADING_ERROR = 0.5
"""Default bound on the integrated heading error [rad]."""

NEW_GOAL = 0.1
"""Default change of goal, as a fraction of the goal limits, that starts the hold afresh."""


def is_rate(value: object) -> bool:
    """Whether ``value`` is a usable gain or rate setting: a finite real number >= 0 (not a bool)."""
    return (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            and value >= 0)


@dataclass
class HeadingHold:
    """The heading-hold outer loop (see the module docstring)."""

    gain: float
    """How fast a heading error is taken back [1/s]; 0 passes goals through unchanged."""
    max_yaw_rate: float
    """The corrected yaw rate is clipped to +-this [rad/s] (the policy's goal limit)."""
    max_speed: float = 0.314
    """The policy's speed limit [m/s]: scales the speed components for ``new_goal``."""
    max_error: float = MAX_HEADING_ERROR
    """Bound on the integrated heading error [rad]."""
    new_goal: float = NEW_GOAL
    """A goal that differs from the held one by more than this fraction of the limits (vx, vy by
    ``max_speed``, wz by ``max_yaw_rate``) starts the hold afresh."""
    turn_cap: float | None = None
    """The corrected yaw rate stays within +-max(|goal wz|, turn_cap) [rad/s] (None: within the goal limit
    only): the hold may slow a turn or add one up to the cap, never ask for a faster turn than that unless
    the goal itself does. The policy's legs stall when asked for turns much beyond what they learned."""
    error: float = field(default=0.0, init=False)
    """Integrated heading error so far [rad]: positive when the body points right of where it should."""
    held: np.ndarray | None = field(default=None, init=False)
    """The goal velocity the error is counted for (None: none yet)."""

    def __post_init__(self) -> None:
        names = ("gain", "max_yaw_rate", "max_speed", "max_error", "new_goal")
        for name in (*names, "turn_cap") if self.turn_cap is not None else names:
            value = getattr(self, name)
            if not is_rate(value):
                raise ValueError(f"heading hold {name} must be a finite number >= 0, got {value!r}")

    def reset(self) -> None:
        """Forget the heading error and the held goal (a new run, a pause, a new design)."""
        self.error, self.held = 0.0, None

    def __call__(self, velocity: np.ndarray, yaw_rate: float, dt: float) -> np.ndarray:
        """The goal velocity (vx, vy, wz) to give the policy this step, given the measured ``yaw_rate``.

        ``yaw_rate`` is the body's yaw rate [rad/s] (the z rate in the yaw-aligned frame, as in the
        policy's body input) and ``dt`` the control period [s]. A non-finite ``yaw_rate`` leaves the
        error as it was (the policy's own input check reports the reading).
        """
        velocity = np.asarray(velocity, dtype=float)
        if self.gain == 0.0:
            return velocity
        if self.held is None or self._moved_on(velocity):
            self.error, self.held = 0.0, velocity.copy()
        wz = float(velocity[2])
        if math.isfinite(yaw_rate):
            self.error = min(max(self.error + (wz - float(yaw_rate)) * dt, -self.max_error), self.max_error)
        out = velocity.copy()
        cap = self.max_yaw_rate if self.turn_cap is None else min(self.max_yaw_rate, max(abs(wz), self.turn_cap))
        out[2] = min(max(wz + self.gain * self.error, -cap), cap)
        return out

    def _moved_on(self, velocity: np.ndarray) -> bool:
        assert self.held is not None
        d = np.abs(velocity - self.held)
        scale = (self.max_speed, self.max_speed, self.max_yaw_rate)
        return any(float(di) > self.new_goal * sc for di, sc in zip(d, scale, strict=True))
