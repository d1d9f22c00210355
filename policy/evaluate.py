"""The velocity-matching metric of the paper, and the evaluation runner.

Metric (PAPER_FACTS.md). For each 10-step window of a run under a fixed
goal velocity ``v``:

- desired displacement ``d = v * 10 * dt`` (the goal's horizon
  displacement times 10/19);
- achieved displacement ``a`` = (dx, dy) of the body rotated into the yaw
  frame at the window's start, and the wrapped change of yaw;
- error ``e = |a - d|_W`` and baseline ``b = |d|_W`` (standing still), with
  the weighted Euclidean norm ``|z|_W = sqrt(sum_i w_i z_i^2)``,
  ``w = (110, 110, 25) / 245`` for (x, y, yaw);
- ``V = (b - e) / b``; averaged over windows and goals.

``V = 1`` is perfect tracking, ``0`` standing still, negative is the wrong
way (or moving more wrongly than standing still would be).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "METRIC_WEIGHTS",
    "WINDOW",
    "weighted_norm",
    "window_displacements",
    "window_scores",
    "velocity_matching",
]

METRIC_WEIGHTS = np.array([110.0, 110.0, 25.0]) / 245.0
"""Weights of (x, y, yaw) in the metric's norm."""

WINDOW = 10
"""Control steps per metric window."""


def weighted_norm(z: np.ndarray) -> np.ndarray:
    """``sqrt(sum_i w_i z_i^2)`` over the last axis (x, y, yaw)."""
    return np.sqrt(np.sum(METRIC_WEIGHTS * np.square(z), axis=-1))


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def window_displacements(base_states: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Achieved displacement per window ``[W, 3]`` from body states ``[N, >=6]``.

    ``base_states`` holds the body's state (x, y, z, roll, pitch, yaw, ...)
    at control steps 0..N-1; window k spans steps ``k*window`` to
    ``(k+1)*window``. (dx, dy) are expressed in the yaw frame at the
    window's start; dyaw is the wrapped change of yaw.
    """
    states = np.asarray(base_states, dtype=float)
    n_windows = (len(states) - 1) // window
    if n_windows < 1:
        raise ValueError(f"need at least {window + 1} states for one window, got {len(states)}")
    idx = np.arange(n_windows + 1) * window
    start, end = states[idx[:-1]], states[idx[1:]]
    dx, dy = end[:, 0] - start[:, 0], end[:, 1] - start[:, 1]
    c, s = np.cos(start[:, 5]), np.sin(start[:, 5])
    return np.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(end[:, 5] - start[:, 5])], axis=-1)


def window_scores(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """V per window: ``(|d| - |a - d|) / |d|`` with the weighted norm; ``[W]``."""
    achieved = np.asarray(achieved, dtype=float)
    desired = np.broadcast_to(np.asarray(desired, dtype=float), achieved.shape)
    baseline = weighted_norm(desired)
    if np.any(baseline <= 0):
        raise ValueError("the metric needs a non-zero desired displacement in every window")
    return (baseline - weighted_norm(achieved - desired)) / baseline


def velocity_matching(
    base_states: np.ndarray, goal_velocity: np.ndarray, dt: float, window: int = WINDOW
) -> float:
    """Mean V of one run: body states ``[N, >=6]`` under a constant goal velocity ``[3]``."""
    desired = np.asarray(goal_velocity, dtype=float) * window * dt
    return float(np.mean(window_scores(window_displacements(base_states, window), desired)))
