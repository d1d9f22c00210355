"""Goals: body velocity commands and the displacement form the policy sees.

A goal is a body velocity (vx, vy in the yaw-aligned frame [m/s], wz
[rad/s]). The policy and the trajectory optimiser see it as the
displacement over the planning horizon: the targets move linearly from the
start pose over ``horizon`` states, i.e. ``horizon - 1`` control steps, so

    displacement = velocity * (horizon - 1) * dt

and a 10-step window of perfect tracking covers ``displacement * 10 / 19``
(PAPER_FACTS.md, evaluation).

Training goals (PAPER_FACTS.md): uniform heading, speed biased toward the
maximum, turning rate normal with a standard deviation of 0.3 of the
maximum. The six test goals are +x, +y, +yaw, -x, -y, -yaw at 75% of the
maximum.

Validation goals (not the paper's) are held-out goals on the same scale:
the six test goals are the six poles of the sphere of radius 0.75 in
normalised velocity (vx / max_speed, vy / max_speed, wz / max_yaw_rate);
validation goals are seeded random points of that sphere, most of them
moving and turning at once. Choosing among policies on these instead of the
test goals keeps the test figures unbiased by the choice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "GoalLimits",
    "DEFAULT_LIMITS",
    "TEST_GOAL_NAMES",
    "velocity_to_displacement",
    "displacement_to_velocity",
    "test_goal_velocities",
    "validation_goal_velocities",
    "goal_set",
    "GOAL_SETS",
    "VALIDATION_GOALS",
    "sample_goal_velocities",
]

TEST_GOAL_NAMES: tuple[str, ...] = ("+x", "+y", "+yaw", "-x", "-y", "-yaw")
"""Names of the six test goals, in the order :func:`test_goal_velocities` returns them."""


@dataclass(frozen=True)
class GoalLimits:
    """Goal limits and the time base that turns velocities into displacements."""

    max_speed: float = 0.314
    """Maximum body speed in the ground plane [m/s]."""
    max_yaw_rate: float = 1.1
    """Maximum turning rate [rad/s]."""
    dt: float = 1.0 / 12.0
    """Control period [s]."""
    horizon: int = 20
    """Planning horizon in states; the goal displacement spans ``horizon - 1`` steps."""

    def __post_init__(self) -> None:
        if self.max_speed <= 0 or self.max_yaw_rate <= 0 or self.dt <= 0 or self.horizon < 2:
            raise ValueError(f"goal limits must be positive and horizon >= 2: {self}")

    @property
    def span(self) -> float:
        """Time the goal displacement covers [s]."""
        return (self.horizon - 1) * self.dt

    def to_json(self) -> dict[str, float]:
        """The form stored in checkpoint manifests."""
        return {
            "max_speed": self.max_speed,
            "max_yaw_rate": self.max_yaw_rate,
            "dt": self.dt,
            "horizon": float(self.horizon),
        }


DEFAULT_LIMITS = GoalLimits()
"""The paper's limits at dt = 1/12 s and T = 20."""


def velocity_to_displacement(velocity: np.ndarray, limits: GoalLimits = DEFAULT_LIMITS) -> np.ndarray:
    """Body velocities ``[..., 3]`` -> goal displacements over the horizon ``[..., 3]``."""
    return np.asarray(velocity, dtype=float) * limits.span


def displacement_to_velocity(displacement: np.ndarray, limits: GoalLimits = DEFAULT_LIMITS) -> np.ndarray:
    """Inverse of :func:`velocity_to_displacement`."""
    return np.asarray(displacement, dtype=float) / limits.span


def test_goal_velocities(limits: GoalLimits = DEFAULT_LIMITS, fraction: float = 0.75) -> np.ndarray:
    """The six test goals ``[6, 3]`` (+x, +y, +yaw, -x, -y, -yaw) at ``fraction`` of the maximum."""
    v, w = fraction * limits.max_speed, fraction * limits.max_yaw_rate
    return np.array(
        [[v, 0, 0], [0, v, 0], [0, 0, w], [-v, 0, 0], [0, -v, 0], [0, 0, -w]], dtype=float
    )


test_goal_velocities.__test__ = False  # type: ignore[attr-defined]  # not a pytest test


VALIDATION_GOALS = 12
"""How many validation goals an evaluation runs unless told (``robotd eval --goal-count``)."""


def validation_goal_velocities(
    limits: GoalLimits = DEFAULT_LIMITS, n: int = VALIDATION_GOALS, seed: int = 0, fraction: float = 0.75
) -> np.ndarray:
    """``n`` held-out goals ``[n, 3]``: uniform random points of the sphere on which the test goals are the
    poles (radius ``fraction`` in velocity normalised by the limits), drawn from ``seed``."""
    if n < 1:
        raise ValueError(f"need at least one validation goal, got {n}")
    direction = np.random.default_rng(seed).normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    scale = fraction * np.array([limits.max_speed, limits.max_speed, limits.max_yaw_rate])
    return direction * scale


AXIS_SCALE = 0.5
"""Default fraction of the goal limits of the ``axis`` goal set (the test goals are at 0.75)."""

GOAL_SETS: tuple[str, ...] = ("test", "validation", "axis")
"""The goal sets an evaluation can run: the paper's six test goals, :func:`validation_goal_velocities`, or
``axis``: the six test goals' directions at another fraction of the limits (``scale``). The validation goals
are oblique, so they hardly hold a pure turn or a straight run from a left/right symmetric rest, two cases
where the test goals told policies apart (docs/policy_report.md, "Checking the turn cap on fresh goals");
axis goals at another scale do, without touching the test goals."""


def goal_set(
    name: str, limits: GoalLimits = DEFAULT_LIMITS, n: int = VALIDATION_GOALS, seed: int = 0,
    scale: float = AXIS_SCALE,
) -> tuple[tuple[str, ...], np.ndarray]:
    """(names, velocities ``[k, 3]``) of the goal set ``name`` (``n`` and ``seed``: validation goals only;
    ``scale``: axis goals only, a fraction of the limits in (0, 1] other than the test goals' 0.75)."""
    if name == "test":
        return TEST_GOAL_NAMES, test_goal_velocities(limits)
    if name == "validation":
        return tuple(f"v{k + 1}" for k in range(n)), validation_goal_velocities(limits, n, seed)
    if name == "axis":
        if not (0.0 < scale <= 1.0) or abs(scale - 0.75) < 1e-9:
            raise ValueError(f"axis goals need a scale in (0, 1] other than the test goals' 0.75, got {scale!r}")
        return tuple(f"{g}@{scale:g}" for g in TEST_GOAL_NAMES), test_goal_velocities(limits, scale)
    raise ValueError(f"unknown goal set {name!r}: expected one of {', '.join(GOAL_SETS)}")


def sample_goal_velocities(
    rng: np.random.Generator,
    n: int,
    limits: GoalLimits = DEFAULT_LIMITS,
    turn_std: float = 0.3,
    stratified: bool = False,
) -> np.ndarray:
    """``n`` training goals ``[n, 3]``.

    Heading uniform on the circle; speed ``max * sqrt(U)`` (density rising
    linearly toward the maximum); turning rate ``N(0, turn_std * max)``
    clipped to the limit.

    ``stratified``: the headings are drawn one in each of ``n`` equal sectors
    of the circle, in random order. Each goal still has the same
    distribution, but a few goals cover every direction evenly: of 24
    i.i.d. headings a 60-degree sector gets Binomial(24, 1/6), one or none
    7 % of the time; stratified, always 4.
    """
    if stratified:
        heading = -np.pi + 2.0 * np.pi * (rng.permutation(n) + rng.uniform(0.0, 1.0, n)) / max(n, 1)
    else:
        heading = rng.uniform(-np.pi, np.pi, n)
    speed = limits.max_speed * np.sqrt(rng.uniform(0.0, 1.0, n))
    turn = np.clip(rng.normal(0.0, turn_std * limits.max_yaw_rate, n), -limits.max_yaw_rate, limits.max_yaw_rate)
    return np.stack([speed * np.cos(heading), speed * np.sin(heading), turn], axis=-1)
