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

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from modules_hw.design import Design
from policy.goals import (
    AXIS_SCALE,
    DEFAULT_LIMITS,
    TEST_GOAL_NAMES,
    VALIDATION_GOALS,
    GoalLimits,
    goal_set,
    velocity_to_displacement,
)

if TYPE_CHECKING:
    from sim_backend.env import SimConfig

__all__ = [
    "METRIC_WEIGHTS",
    "WINDOW",
    "weighted_norm",
    "window_displacements",
    "window_scores",
    "window_matching",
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


def window_matching(
    base_states: np.ndarray, goal_velocity: np.ndarray, dt: float, window: int = WINDOW
) -> np.ndarray:
    """V per window ``[W]`` of one run: body states ``[N, >=6]`` under a constant goal velocity ``[3]``."""
    desired = np.asarray(goal_velocity, dtype=float) * window * dt
    return window_scores(window_displacements(base_states, window), desired)


def velocity_matching(
    base_states: np.ndarray, goal_velocity: np.ndarray, dt: float, window: int = WINDOW
) -> float:
    """Mean V of one run: body states ``[N, >=6]`` under a constant goal velocity ``[3]``."""
    return float(np.mean(window_matching(base_states, goal_velocity, dt, window)))


# -- the evaluation runner ------------------------------------------------------------


class Controller(Protocol):
    """What the runner drives a design with: per-module states + goal velocity -> actions.

    A controller with state (a heading hold) also has a ``reset()`` method, which
    :func:`evaluate_design` calls before each run.
    """

    def __call__(self, module_states: Sequence[np.ndarray], goal_velocity: np.ndarray) -> np.ndarray:
        """Normalised velocity set points u in [-1, 1], one per joint (``Design.joint_names()`` order)."""
        ...


ControllerFactory = Callable[[Design], Controller]
"""Builds a controller for one design; must be picklable when ``workers > 1``."""


@dataclass(frozen=True)
class DesignResult:
    """The metric of one design: per test goal and the mean."""

    design: str
    """The design's label (6-letter name)."""
    per_goal: tuple[float, ...]
    """V per goal, in ``goals`` order."""
    flipped: int
    """Number of test runs in which the robot flipped."""
    per_window: tuple[float, ...] = ()
    """V per 10-step window in time order, mean over the test goals: whether the metric holds up
    over a run (empty for results read back from an ``eval.csv``)."""
    goals: tuple[str, ...] = TEST_GOAL_NAMES
    """Names of the goals run (:func:`policy.goals.goal_set`): the six test goals unless
    ``EvalSettings.goals`` chose the validation goals."""

    def __post_init__(self) -> None:
        if len(self.per_goal) != len(self.goals):
            raise ValueError(f"{self.design}: {len(self.per_goal)} goal values for {len(self.goals)} goals")

    @property
    def mean(self) -> float:
        return float(np.mean(self.per_goal))


@dataclass(frozen=True)
class EvalSettings:
    """How designs are evaluated."""

    windows: int = 4
    """10-step metric windows per test goal."""
    limits: GoalLimits = DEFAULT_LIMITS
    """Goal limits (test goals at 75% of them)."""
    latency: bool = True
    """Apply each action one step late, as in training (the policy sees the previous observation)."""
    start_noise: bool = False
    """Start each test run from a perturbed rest pose (the collect stage's start noise: joint
    angles uniform within +-pi/8, velocities within +-10% of vmax). Off (the paper's test): every
    run starts from the same settled rest pose, the simulation is deterministic and ``seed`` changes nothing."""
    seed: int = 0
    """With ``start_noise`` or ``gain_jitter``: seed of the first test goal's draw (+1 per goal)."""
    gain_jitter: float = 0.0
    """Run each goal on actuators whose every joint is driven at a gain drawn uniformly from
    [1 - gain_jitter, 1 + gain_jitter] times its command (:meth:`gains`;
    :attr:`sim_backend.env.ModularEnv.velocity_gains`): how well does a policy cope with actuators that
    run fast or slow, one side against the other? 0 (the paper's test): the nominal robot."""
    goals: str = "test"
    """The goal set (:data:`policy.goals.GOAL_SETS`): ``"test"``, the paper's six test goals,
    ``"validation"``, held-out goals on the same scale for choosing among policies without
    touching the test figures, or ``"axis"``, the test goals' directions at ``goal_scale``."""
    goal_count: int = VALIDATION_GOALS
    """With ``goals = "validation"``: how many."""
    goal_seed: int = 0
    """With ``goals = "validation"``: the seed they are drawn from."""
    goal_scale: float = AXIS_SCALE
    """With ``goals = "axis"``: the fraction of the goal limits (not the test goals' 0.75)."""
    sim: SimConfig | None = None
    """The simulated world (None: ``SimConfig()``, rigid contacts); a training run evaluates in its
    ``[sim]`` world, ``robotd eval`` in the world the policy was trained in unless told otherwise, e.g.
    soft contacts (``SimConfig(contact_stiffness=3e4)``) to see how much a policy depends on the contact model."""

    def goal_set(self) -> tuple[tuple[str, ...], np.ndarray]:
        """(names, velocities ``[k, 3]``) of the goals each design runs."""
        return goal_set(self.goals, self.limits, self.goal_count, self.goal_seed, self.goal_scale)

    def gains(self, goal: int, joints: int) -> np.ndarray:
        """The actuator gains of goal ``goal``'s run on a design of ``joints`` joints (all ones without
        ``gain_jitter``); seeded by ``seed`` + ``goal``, apart from the start draw."""
        rng = np.random.default_rng([self.seed + goal, 3])
        return rng.uniform(1 - self.gain_jitter, 1 + self.gain_jitter, joints)

    def world(self) -> SimConfig:
        """The simulator settings the runs use."""
        from sim_backend.env import SimConfig

        return self.sim or SimConfig()


def evaluate_design(design: Design, controller: Controller, settings: EvalSettings) -> DesignResult:
    """Run the goals of ``settings`` (the six test goals by default) on ``design`` in PyBullet and score each."""
    from sim_backend.env import ModularEnv

    scores: list[float] = []
    windows: list[np.ndarray] = []
    flips = 0
    names, goals = settings.goal_set()
    reset = getattr(controller, "reset", None)
    with ModularEnv(design, start_noise=settings.start_noise, config=settings.sim) as env:
        for k, goal in enumerate(goals):
            if reset is not None:
                reset()
            env.velocity_gains = settings.gains(k, design.num_joints)
            states = env.reset(seed=settings.seed + k)
            observed = states
            base = [env.base_state()]
            flipped = False
            for _ in range(settings.windows * WINDOW):
                result = env.step(controller(observed, goal))
                # with latency the next action is computed from the state before this step
                observed = states if settings.latency else result.states
                states = result.states
                base.append(env.base_state())
                flipped = flipped or result.terminated
            flips += int(flipped)
            windows.append(window_matching(np.array(base), goal, env.dt))
            scores.append(float(np.mean(windows[-1])))
    return DesignResult(design.label(), tuple(scores), flips, tuple(float(v) for v in np.mean(windows, axis=0)),
                        names)


class RunnerController:
    """A :class:`Controller` from a bound :class:`policy.runtime.PolicyRunner` (velocity set points only).

    With the runner's heading hold (``heading_hold > 0``, :mod:`policy.heading`) the goal's yaw rate is
    corrected by the body's yaw rate before the policy sees it; :meth:`reset` starts a run afresh.
    """

    def __init__(self, runner: Any) -> None:
        self.runner = runner
        self.design: Design = runner.design
        self.limits = runner.limits
        self.joints = [self.design.catalog[m.type].num_joints for m in self.design.modules]
        self.root = next(i for i, m in enumerate(self.design.modules) if self.design.catalog[m.type].floating_base)
        hold = getattr(runner, "new_heading_hold", None)
        self.hold = hold() if hold is not None else None

    def reset(self) -> None:
        if self.hold is not None:
            self.hold.reset()

    def __call__(self, module_states: Sequence[np.ndarray], goal_velocity: np.ndarray) -> np.ndarray:
        from policy.layouts import policy_inputs

        if self.hold is not None:  # the yaw rate is the same in the world and the yaw-aligned frame
            goal_velocity = self.hold(goal_velocity, float(module_states[self.root][11]), self.limits.dt)
        goal = velocity_to_displacement(goal_velocity, self.limits)
        outs = self.runner.act(policy_inputs(self.design, module_states, goal))
        return np.clip(np.concatenate([o[:j] for o, j in zip(outs, self.joints, strict=True)]), -1.0, 1.0)


def runner_controller(runner: Any) -> RunnerController:
    """A :class:`RunnerController` for a bound runner."""
    return RunnerController(runner)


def _evaluate_one(name: str, factory: ControllerFactory, settings: EvalSettings) -> DesignResult:

    from policy.torch_setup import configure_torch

    configure_torch(1)
    design = Design.from_name(name)
    return evaluate_design(design, factory(design), settings)


def evaluate_designs(
    names: Sequence[str],
    factory: ControllerFactory,
    settings: EvalSettings = EvalSettings(),
    workers: int = 1,
    progress: bool = True,
) -> list[DesignResult]:
    """Evaluate every design (in order); ``workers > 1`` runs designs in spawned processes."""
    from tqdm import tqdm

    bar = tqdm(total=len(names), desc="eval", unit="design", disable=not progress)
    results: list[DesignResult] = []
    try:
        if workers <= 1:
            for n in names:
                results.append(_evaluate_one(n, factory, settings))
                bar.update()
            return results
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = [pool.submit(_evaluate_one, n, factory, settings) for n in names]
            for fut in futures:
                results.append(fut.result())
                bar.update()
        return results
    finally:
        bar.close()


def default_workers(requested: int) -> int:
    """``requested`` workers, or all cores for 0."""
    return requested if requested > 0 else max(1, os.cpu_count() or 1)
