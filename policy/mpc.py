"""MPC in simulation: box-DDP on the learned model, executed in PyBullet.

Per design, a batch of runs (one goal each) is planned together: every
solve optimises ``horizon`` controls for all runs at once on the model's
mean, the first ``execute`` of them run in each run's own PyBullet world,
then all runs replan from the states the simulator reached (``replans``
solves, so a run is ``replans x execute`` steps). Seeds of a run's first
solve are zeros (first iteration) or the policy rolled out on the model;
later solves start from the previous plan shifted by ``execute`` steps.
Recorded per step: state, executed action, applied torque (the torque
labels of behaviour cloning) and whether the robot is still upright.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from modules_hw.design import Design
from policy.evaluate import Controller
from policy.goals import DEFAULT_LIMITS, GoalLimits, velocity_to_displacement
from policy.mbrl_config import TrajOptConfig
from policy.trajdata import TrajData

if TYPE_CHECKING:
    from sim_backend.env import SimConfig

__all__ = ["SeedFn", "PlanFn", "MPCResult", "run_mpc", "resample_starts", "student_starts", "shift_plan"]

SeedFn = Callable[[Tensor, Tensor], Tensor]
"""``(x0 [B, S], goal displacements [B, 3]) -> seed controls [T, B, A]``."""

PlanFn = Callable[[Tensor, Tensor, Tensor, Tensor, int, Tensor], tuple[Tensor, Tensor]]
"""``(x0 [B, S], goals [B, 3], seeds [T, B, A], u_prev [B, A], iterations, t0 [B]) -> (controls [T, B, A], cost [B])``."""


@dataclass
class MPCResult:
    """The executed runs and what planning them cost."""

    data: TrajData
    """States, actions, torques, validity and goals of the executed runs."""
    plan_cost: list[float] = field(default_factory=list)
    """Mean planned cost of each solve."""
    seconds: dict[str, float] = field(default_factory=dict)
    """Wall time per phase: seed, plan, sim."""


def shift_plan(plan: Tensor, steps: int) -> Tensor:
    """The plan ``[T, B, A]`` advanced by ``steps``, padded by repeating its last control."""
    tail = plan[-1:].expand(steps, -1, -1)
    return torch.cat([plan[steps:], tail], 0)


def resample_starts(
    rng: np.random.Generator, earlier: TrajData, n: int, joint_noise: float
) -> np.ndarray:
    """``n`` start states ``[n, S]`` drawn from upright states of earlier runs, with joint-angle noise.

    The body is moved back to the origin (x, y, yaw = 0, velocities rotated
    along); limb joint angles get N(0, joint_noise) noise, clipped to limits.
    """
    ok = np.argwhere(earlier.valid)
    pick = ok[rng.integers(len(ok), size=n)]
    return _perturbed(earlier.design, earlier.states[pick[:, 0], pick[:, 1] + 1], rng, joint_noise)


def student_starts(
    design: Design, controller: Controller, goal_velocities: np.ndarray, steps: int,
    rng: np.random.Generator, joint_noise: float, sim: SimConfig | None = None,
) -> np.ndarray:
    """Start states ``[n, S]`` where the student drove the robot: one per goal, from the policy's own run.

    For each goal the policy (the action applied one step late, as in evaluation) drives ``design``
    in PyBullet from the settled rest pose for a uniformly drawn 1..``steps`` steps; the start is the
    state it reached, moved to the origin with joint noise as in :func:`resample_starts`. ``sim``: the
    simulated world (default ``SimConfig()``). So the MPC
    teacher labels the states its student reaches (as DAgger does), pursuing the same goal. A row is NaN
    (start from rest) when the robot had flipped by then.
    """
    from sim_backend.env import ModularEnv

    stop = rng.integers(1, steps + 1, size=len(goal_velocities))
    reached, upright = [], []
    with ModularEnv(design, config=sim) as env:
        for goal, k in zip(np.asarray(goal_velocities, float), stop, strict=True):
            states = observed = env.reset(seed=0)
            flipped = False
            for _ in range(int(k)):
                result = env.step(controller(observed, goal))
                observed, states = states, result.states
                flipped = flipped or result.terminated
            reached.append(env.flat_state())
            upright.append(not flipped)
    out = _perturbed(design, np.array(reached), rng, joint_noise)
    out[~np.array(upright)] = np.nan
    return out


def _perturbed(design: Design, states: np.ndarray, rng: np.random.Generator, joint_noise: float) -> np.ndarray:
    """Copies of flat ``states`` with the body moved to the origin and N(0, joint_noise) on limb joint angles."""
    states = states.astype(float).copy()
    n = len(states)
    offset = 0
    for m in design.modules:
        t = design.catalog[m.type]
        if t.floating_base:
            _to_origin(states[:, offset : offset + t.state_dim])
        else:
            angles = [j for j in t.joints if not j.continuous]
            for k, j in enumerate(angles):
                col = offset + k
                states[:, col] = np.clip(states[:, col] + rng.normal(0, joint_noise, n), j.lower, j.upper)
        offset += t.state_dim
    return states


def _to_origin(base: np.ndarray) -> None:
    yaw = base[:, 5].copy()
    c, s = np.cos(-yaw), np.sin(-yaw)
    for cols in ((6, 7), (9, 10)):
        vx, vy = base[:, cols[0]].copy(), base[:, cols[1]].copy()
        base[:, cols[0]], base[:, cols[1]] = c * vx - s * vy, s * vx + c * vy
    base[:, [0, 1, 5]] = 0.0


def run_mpc(
    design: Design,
    goal_velocities: np.ndarray,
    plan: PlanFn,
    cfg: TrajOptConfig,
    seed_fn: SeedFn | None = None,
    starts: np.ndarray | None = None,
    seed: int = 0,
    limits: GoalLimits = DEFAULT_LIMITS,
    sim: SimConfig | None = None,
) -> MPCResult:
    """Run ``len(goal_velocities)`` MPC runs of ``design`` in PyBullet (see the module docstring), in the
    world ``sim`` (default ``SimConfig()``)."""
    from sim_backend.env import ModularEnv

    n_runs = len(goal_velocities)
    envs = [ModularEnv(design, config=sim) for _ in range(n_runs)]
    try:
        return _run(design, envs, goal_velocities, plan, cfg, seed_fn, starts, seed, limits)
    finally:
        for env in envs:
            env.close()


def _run(
    design: Design, envs: list, goal_velocities: np.ndarray, plan: PlanFn, cfg: TrajOptConfig,  # type: ignore[type-arg]
    seed_fn: SeedFn | None, starts: np.ndarray | None, seed: int, limits: GoalLimits,
) -> MPCResult:
    n_runs, n_act = len(envs), design.num_joints
    steps = cfg.replans * cfg.execute
    slices = envs[0].state_slices
    for b, env in enumerate(envs):
        env.reset(seed=seed + b)
        if starts is not None and np.isfinite(starts[b]).all():  # NaN rows start from rest
            env.set_state([starts[b, s] for s in slices])
    states = np.zeros((n_runs, steps + 1, envs[0].state_dim))
    actions = np.zeros((n_runs, steps, n_act))
    torques = np.zeros((n_runs, steps, n_act))
    valid = np.zeros((n_runs, steps), bool)
    states[:, 0] = [env.flat_state() for env in envs]
    goals = torch.as_tensor(velocity_to_displacement(goal_velocities, limits), dtype=torch.float32)
    alive = np.ones(n_runs, bool)
    result = MPCResult(TrajData(design, states, actions, torques, valid, np.asarray(goal_velocities, float), limits.dt))
    clock = {"seed": 0.0, "plan": 0.0, "sim": 0.0}
    u_prev = torch.zeros(n_runs, n_act)
    controls: Tensor | None = None
    for r in range(cfg.replans):
        t0 = r * cfg.execute
        x0 = torch.as_tensor(states[:, t0], dtype=torch.float32)
        tic = time.perf_counter()
        if controls is not None:
            seeds = shift_plan(controls, cfg.execute)
        elif seed_fn is not None:
            seeds = seed_fn(x0, goals).clamp(-1, 1)
        else:
            seeds = torch.zeros(cfg.horizon, n_runs, n_act)
        clock["seed"] += time.perf_counter() - tic
        tic = time.perf_counter()
        iters = cfg.iters_first if r == 0 else cfg.iters_after
        controls, cost = plan(x0, goals, seeds, u_prev, iters, torch.full((n_runs,), t0 * limits.dt))
        clock["plan"] += time.perf_counter() - tic
        result.plan_cost.append(float(cost.mean()))
        tic = time.perf_counter()
        u = controls.detach().clamp(-1, 1).double().numpy()
        for k in range(cfg.execute):
            _step_all(envs, u[k], t0 + k, states, actions, torques, valid, alive)
        clock["sim"] += time.perf_counter() - tic
        u_prev = controls[cfg.execute - 1].detach()
    result.seconds = clock
    return result


def _step_all(envs: list, u: np.ndarray, t: int, states: np.ndarray, actions: np.ndarray,  # type: ignore[type-arg]
              torques: np.ndarray, valid: np.ndarray, alive: np.ndarray) -> None:
    for b, env in enumerate(envs):
        actions[b, t] = u[b]
        if not alive[b]:
            states[b, t + 1] = states[b, t]
            continue
        res = env.step(u[b])
        states[b, t + 1] = env.flat_state()
        torques[b, t] = res.info["torque"]
        alive[b] = not res.terminated
        valid[b, t] = alive[b]


def ddp_planner(model: torch.nn.Module, design: Design, horizon: int = 20, dt: float = 1.0 / 12.0,
                gait_amplitude: float = 0.0) -> PlanFn:
    """Box-DDP on the model's mean with the paper's cost (:func:`policy.cost.plan`) as a :data:`PlanFn`."""
    from policy.cost import CostConfig, PlanConfig
    from policy.cost import plan as solve_plan
    from policy.ddp import DDPConfig

    cost_cfg = CostConfig(dt=dt, gait_amplitude=gait_amplitude)
    configs: dict[int, PlanConfig] = {}
    timings: dict[str, float] = {}

    def plan(x0: Tensor, goals: Tensor, seeds: Tensor, u_prev: Tensor, iterations: int, t0: Tensor
             ) -> tuple[Tensor, Tensor]:
        cfg = configs.setdefault(iterations, PlanConfig(horizon=horizon, ddp=DDPConfig(iterations=iterations),
                                                        cost=cost_cfg))
        res = solve_plan(model, design, x0, goals, seeds, cfg, prev_actions=u_prev, t0=t0)  # type: ignore[arg-type]
        for k, v in res.timings.items():
            timings[k] = timings.get(k, 0.0) + v
        return res.actions, res.cost

    plan.timings = timings  # type: ignore[attr-defined]  # seconds per solver phase, summed over calls
    return plan


def policy_seeder(policy: torch.nn.Module, model: torch.nn.Module, design: Design, horizon: int) -> SeedFn:
    """Seeds from the policy rolled out on the model's mean (with the policy's one-step latency)."""
    from policy.linearize import ModelDynamics
    from policy.policy_net import PolicyLayout, policy_forward

    dyn = ModelDynamics(model, design)  # type: ignore[arg-type]
    layout = PolicyLayout.of(design)
    u_cols = torch.from_numpy(layout.u_cols)

    def seed(x0: Tensor, goals: Tensor) -> Tensor:
        g = goals.double().numpy()
        x, observed, out = x0, x0, []
        with torch.no_grad():
            for _ in range(horizon):
                inp = torch.as_tensor(layout.inputs(observed.double().numpy(), g), dtype=torch.float32)
                mean, _ = policy_forward(policy, [design], [inp])[0]  # type: ignore[arg-type]
                u = mean[:, u_cols].clamp(-1.0, 1.0)
                out.append(u)
                observed, x = x, dyn(x, u)
        return torch.stack(out)

    return seed
