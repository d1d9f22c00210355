"""DAgger relabelling: the MPC teacher labels the states its student drives the robot to.

    python -m policy.dagger --run runs/soft --model-iteration 8 --policy runs/soft/policy \\
        --runs 24 --every 2 --out runs/soft/dagger_ship [--workers 2] [--zero-seeds] [--verify]
    python -m policy.dagger --run runs/soft --policy robotd/assets/policy --search 8 --search-std 0.15 \\
        --out runs/soft/search_1

The MPC runs the policy is cloned on follow the teacher's own trajectories;
a student that errs a little drifts to states those runs never visit, and
nothing there tells it how to recover (on the six test goals its metric
falls from window to window while the teacher's holds, docs/policy_report.md).
DAgger (Ross et al., 2011) closes that gap: drive the robot with the student,
then ask the teacher what it would have done at each state visited.

Per design: ``--runs`` goals drawn from the training distribution; the
student (the checkpoint ``--policy``, each action applied one step late as
in evaluation) drives the robot from the settled rest pose for ``steps``
control steps in PyBullet (the run's ``[sim]`` world). At every ``every``-th
upright state ``x_t`` the teacher solves one box-DDP plan on the learned
model (``--model-iteration``'s checkpoint, the run's cost, ``iters_first``
iterations, seeded by the student rolled out on the model, ``u_prev`` the
student's last action, the tripod clock at ``t``), all of a design's
states in one batch, and its first action is the label. The pair the
cloning sees is the one of :func:`policy.bc.bc_pairs`: the observation
``x_{t-1}`` (the policy's one-step latency) and the label at ``t``. The
teacher's actions are not executed, so there is no applied torque to
label: DAgger pairs carry velocity set points only (their torque mask is 0).

With ``--verify`` (``[dagger] verify``) each label is checked in PyBullet before it is kept: from the
student's state, the teacher's plan and the student's own actions each run for one metric window (10 steps;
fewer near the run's end or with a shorter horizon), and the label is the teacher's action only where its
plan moved the body closer to the goal; elsewhere it is the action the student took (:func:`verify_labels`).
A teacher on a learned model can then only pull the
student toward actions that did better in the simulator. With ``--zero-seeds`` as well, both plans run
there, and the better of the two (if it beats the student) gives the label, not the one of lower model cost.

With ``--search C`` (not the paper's) there is no model and no DDP: the candidates are C perturbations of the
student's own next 10 actions, one offset per joint held over the window (:func:`search_plans`), and the
check above picks the label. It is a local search in the simulator around the student, for a student whose
teacher on a learned model no longer plans better than it acts.

With ``--hold-teacher K`` (not the paper's) the teacher is the student inside a heading hold of gain K
(:mod:`policy.heading`; ``--hold-turn-cap``): that closed loop drives the runs, and every upright state from
step 1 on is labelled with the action it applied. Cloning those pairs distils the hold's correction, a
design- and goal-dependent bias on the yaw rate, into the policy alone, which has no memory to integrate
a heading error itself (docs/policy_report.md, "Checking the turn cap on fresh goals": on the validation
goals it lifts the policy alone, not the policy inside the hold).

Writes ``OUT/NAME.npz`` per design (format ``robotd-dagger`` 1: not MPC
data, so the model refit never reads it) and ``OUT/summary.json``;
``python -m policy.bc_rerun ... --dagger OUT`` clones on them beside the MPC runs.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
import zipfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modules_hw.design import Design
from policy.goals import DEFAULT_LIMITS, GoalLimits, sample_goal_velocities, velocity_to_displacement
from policy.heading import HeadingHold, is_rate
from policy.mbrl_config import BCConfig
from policy.rundir import atomic_path

__all__ = ["DaggerData", "DAGGER_FORMAT", "student_runs", "label_states", "search_plans", "verify_labels",
           "dagger_pairs", "save_dagger", "load_dagger", "load_dagger_dir", "with_dagger_pairs", "labels_only_pairs",
           "DaggerTask", "make_tasks", "label_designs", "summarise"]

DAGGER_FORMAT = ("robotd-dagger", 1)
"""(format, version) of the files."""


@dataclass(frozen=True)
class DaggerData:
    """The student's runs of one design and the teacher's labels along them."""

    design: Design
    states: np.ndarray
    """[N, T+1, S] flat module states the student reached (world frame)."""
    actions: np.ndarray
    """[N, T, A] the student's applied actions."""
    labels: np.ndarray
    """[N, T, A] the teacher's first action planned from ``states[:, t]``; NaN where not labelled."""
    upright: np.ndarray
    """[N, T] step t ended upright."""
    goals: np.ndarray
    """[N, 3] goal velocity per run (vx, vy [m/s], wz [rad/s], yaw frame)."""
    dt: float = DEFAULT_LIMITS.dt

    @property
    def labelled(self) -> np.ndarray:
        """[N, T] whether step t has a label."""
        return np.isfinite(self.labels).all(-1)

    def disagreement(self) -> np.ndarray:
        """[N, T] mean |student action - teacher label| over the joints (NaN where not labelled)."""
        return np.abs(self.actions - self.labels).mean(-1)


def student_runs(design: Design, controller: Any, goal_velocities: np.ndarray, steps: int,
                 sim: Any = None, starts: np.ndarray | None = None,
                 gains: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(states [N, T+1, S], actions [N, T, A], upright [N, T])`` of the student's runs from rest.

    Each action is computed from the state before the step it is applied in, as in evaluation. A controller
    with a ``reset()`` (:class:`policy.evaluate.RunnerController`: its heading hold) is reset before each run.
    ``starts`` (``[N]`` ints): run b starts from the settled rest pose where ``starts[b]`` < 0 and from the
    perturbed one of that seed elsewhere (:func:`reset_start`); default: every run from the settled pose.
    ``gains`` (``[N, A]``): run b's actuators drive joint j at ``gains[b, j]`` times the commanded velocity
    (:attr:`sim_backend.env.ModularEnv.velocity_gains`); default: all ones, the nominal robot.
    """
    from sim_backend.env import ModularEnv

    goals = np.asarray(goal_velocities, float)
    n, a = len(goals), design.num_joints
    starts = _starts(starts, n)
    gains = _gains(gains, n, a)
    with ModularEnv(design, config=sim) as env:
        states = np.zeros((n, steps + 1, env.state_dim))
        actions = np.zeros((n, steps, a))
        upright = np.zeros((n, steps), bool)
        for b, goal in enumerate(goals):
            env.velocity_gains = gains[b]
            if callable(getattr(controller, "reset", None)):
                controller.reset()
            current = observed = reset_start(env, int(starts[b]))
            states[b, 0] = env.flat_state()
            alive = True
            for t in range(steps):
                u = np.asarray(controller(observed, goal), float)
                result = env.step(u)
                observed, current = current, result.states
                actions[b, t] = u
                states[b, t + 1] = env.flat_state()
                alive = alive and not result.terminated
                upright[b, t] = alive
    return states, actions, upright


def reset_start(env: Any, start: int) -> list[np.ndarray]:
    """Reset ``env`` (a :class:`sim_backend.env.ModularEnv`) to the settled rest pose (``start`` < 0) or to
    the perturbed rest pose of seed ``start`` (the start noise of ``robotd eval --start-noise``)."""
    env.start_noise = start >= 0
    states: list[np.ndarray] = env.reset(seed=max(start, 0))
    return states


def _starts(starts: np.ndarray | None, n: int) -> np.ndarray:
    """``starts`` checked against the number of runs, or ``n`` settled starts (-1)."""
    if starts is None:
        return np.full(n, -1)
    starts = np.asarray(starts, np.int64)
    if starts.shape != (n,):
        raise ValueError(f"starts must hold one seed per run ({n}), got shape {starts.shape}")
    return starts


def _gains(gains: np.ndarray | None, n: int, a: int) -> np.ndarray:
    """``gains`` checked against ``n`` runs of ``a`` joints, or all ones (the nominal actuators)."""
    if gains is None:
        return np.ones((n, a))
    gains = np.asarray(gains, float)
    if gains.shape != (n, a):
        raise ValueError(f"gains must hold one gain per run and joint ({n}, {a}), got shape {gains.shape}")
    return gains


def label_states(states: np.ndarray, actions: np.ndarray, upright: np.ndarray, goal_velocities: np.ndarray,
                 plan: Any, seed_fn: Any, iterations: int, every: int, horizon: int,
                 limits: GoalLimits = DEFAULT_LIMITS, chunk: int = 512, zero_seeds: bool = False,
                 plans: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """The teacher's labels ``[N, T, A]`` at every ``every``-th upright state from step 1 on (NaN elsewhere),
    and how many labels came from the zero-seeded plan.

    ``plan``/``seed_fn``: as :data:`policy.mpc.PlanFn`/:data:`policy.mpc.SeedFn`; the states are planned in
    batches of at most ``chunk``. With ``zero_seeds`` every state is planned from zero seeds as well and
    the plan of lower cost on the model gives the label. ``plans`` (``[N, T, K, A]``, K at most the horizon),
    when given, receives the first K actions of each label's plan (the label first; untouched elsewhere).
    ``plans`` may instead be ``[N, T, 2, K, A]`` with ``zero_seeds``: both plans, the student-seeded one first,
    so that :func:`verify_labels` can let the simulator choose between them rather than the model's cost.
    """
    if plans is not None and plans.ndim == 5 and not (zero_seeds and seed_fn is not None and plans.shape[2] == 2):
        raise ValueError("plans of shape [N, T, 2, K, A] need zero_seeds and a seeder (both plans)")
    n, steps, a = actions.shape
    labels = np.full((n, steps, a), np.nan)
    ts = np.arange(1, steps, every)
    pick = [(b, t) for b in range(n) for t in ts if upright[b, t - 1]]
    if not pick:
        return labels, 0
    k = plans.shape[-2] if plans is not None else horizon

    def first(c: torch.Tensor) -> np.ndarray:
        """A plan's first K actions, ``[B, K, A]``."""
        return c[:k].clamp(-1, 1).transpose(0, 1).double().numpy()

    zero_wins = 0
    goals = torch.as_tensor(velocity_to_displacement(np.asarray(goal_velocities, float), limits), dtype=torch.float32)
    for lo in range(0, len(pick), chunk):
        part = pick[lo:lo + chunk]
        bs = np.array([b for b, _ in part])
        tt = np.array([t for _, t in part])
        x0 = torch.as_tensor(states[bs, tt], dtype=torch.float32)
        g = goals[bs]
        seeds = seed_fn(x0, g).clamp(-1, 1) if seed_fn is not None else torch.zeros(horizon, len(part), a)
        u_prev = torch.as_tensor(actions[bs, tt - 1], dtype=torch.float32)
        t0 = torch.as_tensor(tt * limits.dt, dtype=torch.float32)
        controls, cost = plan(x0, g, seeds, u_prev, iterations, t0)
        controls = seeded = controls.detach()
        if zero_seeds and seed_fn is not None:  # without a seeder the first plan was from zeros already
            controls0, cost0 = plan(x0, g, torch.zeros_like(seeds), u_prev, iterations, t0)
            controls0 = controls0.detach()
            better = (cost0 < cost).detach()
            controls = torch.where(better[None, :, None], controls0, controls)
            zero_wins += int(better.sum())
        labels[bs, tt] = controls[0].clamp(-1, 1).double().numpy()
        if plans is not None:
            if plans.ndim == 5:
                plans[bs, tt, 0], plans[bs, tt, 1] = first(seeded), first(controls0)
            else:
                plans[bs, tt] = first(controls)
    return labels, zero_wins


def search_plans(actions: np.ndarray, upright: np.ndarray, every: int, window: int, candidates: int, std: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A teacher with no model: ``(labels, plans)`` for :func:`verify_labels`, ``candidates`` perturbations of
    the student's own next ``window`` actions at every ``every``-th upright state from step 1 on.

    Each candidate adds one offset, drawn per joint from N(0, ``std`` squared) and held over the window, to
    the actions the student applied from step t (clipped to [-1, 1]; fewer steps near the run's end, NaN
    after it). Held offsets, not fresh noise per step: the window's score then speaks for the first action,
    which is the label. ``labels`` holds the student's action at each picked state (NaN elsewhere), so the
    check keeps it where no candidate does better. ``plans``: ``[N, T, candidates, window, A]``.
    """
    if candidates < 1 or window < 1 or every < 1 or std <= 0:
        raise ValueError(f"search needs candidates, window and every of at least 1 and std > 0, got "
                         f"{candidates!r}, {window!r}, {every!r}, {std!r}")
    n, steps, a = actions.shape
    labels = np.full((n, steps, a), np.nan)
    plans = np.full((n, steps, candidates, window, a), np.nan)
    for t in range(1, steps, every):
        rows = np.flatnonzero(upright[:, t - 1])
        if not rows.size:
            continue
        k = min(window, steps - t)
        offsets = rng.normal(0.0, std, (rows.size, candidates, 1, a))
        plans[rows, t, :, :k] = np.clip(actions[rows, None, t:t + k] + offsets, -1, 1)
        labels[rows, t] = actions[rows, t]
    return labels, plans


def applied_labels(actions: np.ndarray, upright: np.ndarray) -> np.ndarray:
    """The labels of a teacher that drove the runs itself (``--hold-teacher``): the applied action at every
    state from step 1 on whose step before ended upright (as :func:`search_plans` picks them), NaN elsewhere."""
    labels = np.full(actions.shape, np.nan)
    alive = np.zeros(upright.shape, bool)
    alive[:, 1:] = upright[:, :-1]
    labels[alive] = actions[alive]
    return labels


def verify_labels(design: Design, actions: np.ndarray, labels: np.ndarray, plans: np.ndarray,
                  goal_velocities: np.ndarray, sim: Any = None, dt: float = DEFAULT_LIMITS.dt,
                  starts: np.ndarray | None = None, states: np.ndarray | None = None,
                  controller: Any = None, tail: int = 0,
                  gains: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Check each label in the simulator: ``(labels, winner)``, each label kept where the teacher's
    plan does better than the student there and replaced by the student's own action elsewhere.

    A teacher on a learned model may plan worse than the student it labels does; its label then pulls the
    student down (docs/policy_report.md). So from the state the student was in at step t, PyBullet runs the
    teacher's first K planned actions (``plans[b, t]``, K = ``plans.shape[-2]``, fewer near the run's end) and,
    from the same state, the K actions the student applied there; whichever moves the body closer to the
    goal's displacement over those steps (the metric's window score, :func:`policy.evaluate.window_scores`;
    a flip scores -inf) gives the label. ``plans`` may hold C candidate plans per state (``[N, T, C, K, A]``,
    e.g. the student-seeded and the zero-seeded one of :func:`label_states`): each runs, and the label is
    the first action of the best one where it beats the student. The student's run is replayed exactly from
    the same start (``starts``, as given to :func:`student_runs`; PyBullet is deterministic) in one world,
    checked against the run's ``states`` where given (a replay that leaves them is an error); a second world
    is set to its state at t (body pose and twist, joints) and every branch starts from a snapshot of that.
    ``winner``: ``[N, T]`` ints, c (1-based) where candidate c gave the label, 0 where the student's action
    did or nothing was labelled (with one candidate, 1 exactly where the teacher's plan won).

    With ``controller`` (the student, as for :func:`student_runs`) and ``tail`` > 0, every branch goes on for
    ``tail`` steps more with the student in the loop, and the score is that of the whole branch: an action
    that wins its window by leaving the robot where the student cannot go on does not win.

    ``gains`` (as given to :func:`student_runs`): both worlds run each run's actuators with its gains, so
    the branches are judged on the robot the student drove.
    """
    if tail and controller is None:
        raise ValueError("a tail needs the controller that drives it")
    from policy.evaluate import window_displacements, window_scores
    from sim_backend.env import ModularEnv

    labels = np.array(labels, float)
    candidates = plans if plans.ndim == 5 else plans[:, :, None]
    n, steps, _ = actions.shape
    winner = np.zeros((n, steps), np.int64)
    k_max = candidates.shape[3]
    goals = np.asarray(goal_velocities, float)
    starts = _starts(starts, n)
    gains = _gains(gains, n, actions.shape[2])

    def score(env: ModularEnv, start: np.ndarray, us: np.ndarray, goal: np.ndarray) -> float:
        seen = [env.module_states()] * 2  # the states before and after the last step
        for i in range(len(us) + tail):  # the given actions, then the student, one step late
            u = us[i] if i < len(us) else np.asarray(controller(seen[0], goal), float)
            result = env.step(u)
            if result.terminated:
                return -np.inf
            seen = [seen[1], result.states]
        moved = window_displacements(np.stack([start, env.base_state()]), window=1)
        return float(window_scores(moved, goal * (len(us) + tail) * dt)[0])

    with ModularEnv(design, config=sim) as run, ModularEnv(design, config=sim) as branch:
        branch.reset(seed=0)
        for b in range(n):
            todo = np.isfinite(labels[b]).all(-1)
            if not todo.any():
                continue
            run.velocity_gains = branch.velocity_gains = gains[b]
            reset_start(run, int(starts[b]))
            for t in range(steps):
                if todo[t]:
                    k = min(k_max, steps - t)
                    branch.set_state(run.module_states())
                    start, snap = branch.base_state(), branch.snapshot()
                    best = score(branch, start, actions[b, t:t + k], goals[b])  # the student's own
                    for c, plan in enumerate(candidates[b, t]):
                        if not np.isfinite(plan[:k]).all():
                            continue
                        branch.restore(snap)
                        teacher = score(branch, start, plan[:k], goals[b])
                        if teacher > best:
                            best, winner[b, t] = teacher, c + 1
                    branch.forget(snap)
                    labels[b, t] = actions[b, t] if winner[b, t] == 0 else candidates[b, t, winner[b, t] - 1, 0]
                run.step(actions[b, t])
                if states is not None and not np.allclose(run.flat_state(), states[b, t + 1], atol=1e-6):
                    raise ValueError(f"run {b}: replaying the student's actions left its recorded states at step "
                                     f"{t + 1} (another start, world or design?)")
    return labels, winner


def dagger_pairs(data: DaggerData, cfg: BCConfig, limits: GoalLimits = DEFAULT_LIMITS) -> Any:
    """The cloning pairs (:class:`policy.bc.BCData`): observation ``x_{t-1}``, the teacher's label at ``t``."""
    from policy.bc import BCData
    from policy.policy_net import PolicyLayout, noise_std

    layout = PolicyLayout.of(data.design)
    keep = data.labelled.copy()
    keep[:, 0] = False  # the label at t pairs with the observation at t - 1
    b, t = np.nonzero(keep)
    goal = velocity_to_displacement(data.goals, limits)[b]
    inputs = layout.inputs(data.states[b, t - 1], goal).reshape(-1, layout.in_dim)
    u = np.clip(data.labels[b, t], -1, 1)
    std = noise_std(data.design, cfg.noise_rpy, cfg.noise_ang_vel, cfg.noise_joint_angle, cfg.noise_joint_vel)
    f = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32)  # noqa: E731
    zeros = torch.zeros(len(b), data.design.num_joints)
    return BCData(data.design, f(inputs), f(u), zeros, zeros.clone(), f(std))


def with_dagger_pairs(data: list[Any], dirs: list[Path], cfg: BCConfig, repeat: int = 1) -> list[Any]:
    """``data`` (one :class:`policy.bc.BCData` per design) with the DAgger pairs of ``dirs`` appended per design,
    each ``repeat`` times (oversampled: every step samples a design's pairs uniformly). A directory may hold
    some of the designs only (e.g. more labels of one design, ``python -m policy.dagger --designs``); one that
    holds none of them is an error naming it."""
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, got {repeat}")
    names = [d.design.label() for d in data]
    for p in dirs:
        if not any((Path(p) / f"{n}.npz").exists() for n in names):
            raise FileNotFoundError(f"{p}: no DAgger labels for any of {', '.join(names)}")
    out = []
    for d, name in zip(data, names, strict=True):
        extra = [dagger_pairs(load_dagger(Path(p) / f"{name}.npz"), cfg) for p in dirs
                 if (Path(p) / f"{name}.npz").exists()] * repeat
        out.append(_concat_pairs([d, *extra]))
    return out


def _concat_pairs(parts: list[Any]) -> Any:
    """One design's :class:`policy.bc.BCData` parts as one (the first part's design and noise)."""
    from policy.bc import BCData

    def cat(field: str) -> torch.Tensor:
        return torch.cat([getattr(x, field) for x in parts])

    return BCData(parts[0].design, cat("inputs"), cat("u"), cat("tau"), cat("tau_mask"), parts[0].noise)


def labels_only_pairs(designs: list[Design], dirs: list[Path], cfg: BCConfig) -> list[Any]:
    """The DAgger pairs of ``dirs`` alone, one :class:`policy.bc.BCData` per design (``[bc] mpc_runs = false``).
    A directory may lack some designs (e.g. more labels of one design, ``python -m policy.dagger --designs``);
    a design with no labels in any of them is an error naming it."""
    out = []
    for design in designs:
        name = design.label()
        parts = [dagger_pairs(load_dagger(Path(p) / f"{name}.npz"), cfg) for p in dirs
                 if (Path(p) / f"{name}.npz").exists()]
        if not parts or not sum(len(x.u) for x in parts):
            raise ValueError(f"no DAgger labels of {name} in {', '.join(map(str, dirs)) or 'no directory'}: "
                             "cloning the labels alone needs some for every design")
        out.append(_concat_pairs(parts))
    return out


def save_dagger(data: DaggerData, path: Path) -> Path:
    """Write atomically (uncompressed npz, no pickle)."""
    meta = {"format": DAGGER_FORMAT[0], "version": DAGGER_FORMAT[1], "design": data.design.label(),
            "design_tree": data.design.to_tree(), "dt": data.dt}
    arrays = {"states": data.states.astype(np.float32), "actions": data.actions.astype(np.float32),
              "labels": data.labels.astype(np.float32), "upright": data.upright.astype(bool),
              "goals": data.goals.astype(np.float32), "meta": np.array(json.dumps(meta))}
    with atomic_path(Path(path)) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]
    return Path(path)


def load_dagger(path: Path) -> DaggerData:
    """Read one design's file; a file of another format or version, or a damaged one, is refused by name."""
    try:
        z = np.load(Path(path), allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable DAgger label file ({exc})") from None
    with z:
        try:
            meta = json.loads(str(z["meta"]))
        except (KeyError, ValueError):
            raise ValueError(f"{path}: not a DAgger label file (no readable meta)") from None
        if (meta.get("format"), meta.get("version")) != DAGGER_FORMAT:
            raise ValueError(f"{path}: not a DAgger label file of format {DAGGER_FORMAT[0]} version "
                             f"{DAGGER_FORMAT[1]} (found {meta.get('format')} {meta.get('version')})")
        return DaggerData(Design.from_json(meta["design_tree"]), z["states"].astype(np.float64),
                          z["actions"].astype(np.float64), z["labels"].astype(np.float64), z["upright"],
                          z["goals"].astype(np.float64), float(meta["dt"]))


def load_dagger_dir(path: Path, names: list[str]) -> dict[str, DaggerData]:
    """``path/NAME.npz`` of each design in ``names``; a missing one is an error naming it."""
    missing = [n for n in names if not (Path(path) / f"{n}.npz").exists()]
    if missing:
        raise FileNotFoundError(f"{path}: no DAgger labels for {', '.join(missing)}")
    return {n: load_dagger(Path(path) / f"{n}.npz") for n in names}


# -- the command ---------------------------------------------------------------------------


@dataclass(frozen=True)
class DaggerTask:
    """One design's relabelling (picklable for worker processes)."""

    design: str
    goals: np.ndarray
    model: Path
    policy: Path
    out: Path
    steps: int
    every: int
    iterations: int
    horizon: int
    gait_amplitude: float
    sim: Any
    threads: int | None
    zero_seeds: bool = False
    verify: bool = False
    search: int = 0
    """With ``search`` > 0 no model is used: the labels come from that many perturbations of the student's
    own actions, checked in PyBullet (:func:`search_plans`)."""
    search_std: float = 0.15
    search_tail: int = 0
    """The check's branches go on this many steps with the student in the loop (:func:`verify_labels`)."""
    seed: int = 0
    """Seed of the search's offsets and of the perturbed starts."""
    start_noise_share: float = 0.0
    """This share of the student's runs starts from a perturbed rest pose (:func:`reset_start`), the rest from
    the settled one."""
    hold_teacher: float = 0.0
    """With a gain > 0 (no model, no search): the student inside a heading hold of this gain [1/s] drives,
    and its applied actions are the labels (:func:`applied_labels`)."""
    hold_turn_cap: float | None = None
    """The hold teacher's turn cap [rad/s] (:attr:`policy.heading.HeadingHold.turn_cap`; None: none)."""
    gain_jitter: float = 0.0
    """Each run's actuators get gains drawn uniformly from [1 - gain_jitter, 1 + gain_jitter], one per joint
    (:meth:`gains`); 0: the nominal robot."""

    def starts(self) -> np.ndarray:
        """Each run's start for :func:`student_runs`: -1 (settled) or a seed of 1000 or more (perturbed)."""
        rng = np.random.default_rng([self.seed, 1])
        noisy = rng.random(len(self.goals)) < self.start_noise_share
        return np.where(noisy, rng.integers(1000, 2**31, len(self.goals)), -1)

    def gains(self, joints: int) -> np.ndarray:
        """``[runs, joints]`` actuator gains for :func:`student_runs` (all ones without ``gain_jitter``).

        Not the paper's. The training designs are all left/right symmetric, so a student cloned on them
        never sees one side push harder than the other, as it does on most transfer designs; with unequal
        actuators it does, and the labels show how to hold the goal. Such labels lift robots whose motors
        are not matched, not the transfer designs (docs/policy_report.md, "Unequal actuators in the labels").
        """
        rng = np.random.default_rng([self.seed, 2])
        return rng.uniform(1 - self.gain_jitter, 1 + self.gain_jitter, (len(self.goals), joints))


def make_tasks(cfg: Any, names: list[str], rng: np.random.Generator, runs: int, model: Path, policy: Path, out: Path,
               every: int, workers: int, steps: int | None = None, iterations: int | None = None,
               zero_seeds: bool = False, verify: bool = False, search: int = 0,
               search_std: float = 0.15, start_noise_share: float = 0.0, search_tail: int = 0,
               gain_jitter: float = 0.0, hold_teacher: float = 0.0,
               hold_turn_cap: float | None = None, turn_std: float = 0.3) -> list[DaggerTask]:
    """One task per design of ``names`` under the run config ``cfg`` (:class:`policy.mbrl_config.MBRLConfig`):
    ``runs`` goals each from ``rng``, labels to ``out/NAME.npz``; ``steps`` (default: the MPC run length),
    ``iterations`` (default: ``trajopt.iters_first``), ``zero_seeds`` (:func:`label_states`) and ``verify``
    (:func:`verify_labels`, over the metric's 10-step window; always with ``search``, whose candidates the
    check chooses between), ``search``/``search_std`` (:func:`search_plans`: no model; the offsets' seeds are
    drawn from ``rng`` too) and ``start_noise_share``
    (:attr:`DaggerTask.start_noise_share`), ``search_tail`` (:attr:`DaggerTask.search_tail`), ``gain_jitter``
    (:attr:`DaggerTask.gain_jitter`), ``hold_teacher``/``hold_turn_cap`` (:attr:`DaggerTask.hold_teacher`);
    ``turn_std``: the goals' turning-rate std as a fraction of the yaw-rate limit (the paper's 0.3;
    :func:`policy.goals.sample_goal_velocities`)."""
    t = cfg.trajopt
    return [DaggerTask(n, sample_goal_velocities(rng, runs, turn_std=turn_std, stratified=t.stratified_goals),
                       model, policy,
                       out / f"{n}.npz", steps or t.replans * t.execute, every, iterations or t.iters_first,
                       t.horizon, t.gait_amplitude, cfg.sim.world(), 1 if workers > 1 else cfg.threads, zero_seeds,
                       verify or bool(search), search=search, search_std=search_std, search_tail=search_tail,
                       seed=int(rng.integers(2**31)), start_noise_share=start_noise_share, gain_jitter=gain_jitter,
                       hold_teacher=hold_teacher, hold_turn_cap=hold_turn_cap)
            for n in names]


def label_designs(tasks: list[DaggerTask], workers: int, progress: bool = True) -> list[dict[str, Any]]:
    """Relabel every task's design (``workers`` processes), write ``task.out``; each design's figures."""
    from tqdm import tqdm

    if workers <= 1:
        return [_label_design(task) for task in tqdm(tasks, desc="dagger", unit="design", disable=not progress)]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        return list(tqdm(pool.map(_label_design, tasks), desc="dagger", unit="design", total=len(tasks),
                         disable=not progress))


def summarise(outs: list[dict[str, Any]]) -> dict[str, float]:
    """Set figures of :func:`label_designs`' results: labels (and how many came from zero seeds and, when
    verified, how many kept the teacher's action), the student's metric, |student - teacher| by quarter."""
    metrics = [o["student_metric"] for o in outs if o["student_metric"] is not None]
    quarters = [_mean_finite(col) for col in np.array([o["disagreement_by_quarter"] for o in outs], float).T]
    return {"dagger_labels": sum(o["labels"] for o in outs),
            "dagger_student_metric": float(np.mean(metrics)) if metrics else float("nan"),
            "dagger_flipped": sum(o["flipped"] for o in outs),
            "dagger_zero_seed_labels": sum(o.get("zero_seed_labels", 0) for o in outs),
            "dagger_teacher_labels": sum(o.get("teacher_labels", o["labels"]) for o in outs),
            **{f"dagger_disagreement_q{k + 1}": float(v) for k, v in enumerate(quarters)}}


def _mean_finite(values: np.ndarray) -> float:
    """The mean of the finite entries (NaN when there are none, e.g. a quarter of a run with no label)."""
    finite = np.asarray(values, float)[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def _label_design(task: DaggerTask) -> dict[str, Any]:
    from policy.checkpoint import load_checkpoint
    from policy.evaluate import WINDOW, velocity_matching
    from policy.mbrl import CheckpointPolicy
    from policy.mpc import ddp_planner, policy_seeder
    from policy.torch_setup import configure_torch

    configure_torch(task.threads)
    design = Design.from_name(task.design)
    tic = time.perf_counter()
    starts, gains = task.starts(), task.gains(design.num_joints)
    # the student alone (no heading hold): its states are labelled for the goal it is given ...
    student = CheckpointPolicy(task.policy, heading_hold=0.0)(design)
    if task.hold_teacher:  # ... unless the teacher drives: the student inside a heading hold
        limits = student.limits
        student.hold = HeadingHold(task.hold_teacher, limits.max_yaw_rate, limits.max_speed,
                                   turn_cap=task.hold_turn_cap)
    states, actions, upright = student_runs(design, student, task.goals, task.steps, task.sim, starts, gains)
    drive = time.perf_counter() - tic
    tic = time.perf_counter()
    plans: np.ndarray | None
    if task.hold_teacher:
        labels, plans, zero_wins = applied_labels(actions, upright), None, 0
    elif task.search:
        labels, plans = search_plans(actions, upright, task.every, WINDOW, task.search, task.search_std,
                                     np.random.default_rng(task.seed))
        zero_wins = 0
    else:
        model, _ = load_checkpoint(task.model, kind="model")
        model.requires_grad_(False)
        policy, _ = load_checkpoint(task.policy, kind="policy")
        both = (2,) if task.zero_seeds else ()  # with zero seeds the simulator chooses between the two plans
        plans = (np.full((*actions.shape[:2], *both, min(WINDOW, task.horizon), design.num_joints), np.nan)
                 if task.verify else None)
        labels, zero_wins = label_states(states, actions, upright, task.goals,
                                         ddp_planner(model, design, task.horizon, DEFAULT_LIMITS.dt,
                                                     task.gait_amplitude),
                                         policy_seeder(policy, model, design, task.horizon), task.iterations,
                                         task.every, task.horizon, zero_seeds=task.zero_seeds, plans=plans)
    label_seconds = time.perf_counter() - tic
    tic = time.perf_counter()
    teacher_labels = int(np.isfinite(labels).all(-1).sum())
    if plans is not None:
        labels, winner = verify_labels(design, actions, labels, plans, task.goals, task.sim, starts=starts,
                                       states=states, controller=student, tail=task.search_tail, gains=gains)
        teacher_labels = int((winner > 0).sum())
        if task.zero_seeds and not task.search:
            zero_wins = int((winner == 2).sum())  # the labels the zero-seeded plan gave
    data = DaggerData(design, states, actions, labels, upright, task.goals)
    save_dagger(data, task.out)
    gap = data.disagreement()
    quarter = np.array_split(np.arange(task.steps), 4)
    return {
        "design": task.design, "labels": int(data.labelled.sum()), "zero_seed_labels": zero_wins,
        "teacher_labels": teacher_labels, "seconds_drive": drive, "seconds_label": label_seconds,
        "seconds_verify": time.perf_counter() - tic if plans is not None else 0.0,
        "student_metric": (float(np.mean([velocity_matching(states[b, :, :12], task.goals[b], DEFAULT_LIMITS.dt)
                                          for b in range(len(task.goals))]))
                           if task.steps >= WINDOW else None),  # the metric needs one 10-step window
        "flipped": int((~upright[:, -1]).sum()),
        "disagreement_by_quarter": [_mean_finite(gap[:, q]) for q in quarter],
    }


def main(argv: list[str] | None = None) -> int:
    from policy.evaluate import default_workers
    from policy.mbrl_config import load_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="a run directory of robotd train (its config and model)")
    ap.add_argument("--model-iteration", type=int, default=None,
                    help="whose model the teacher plans on (required unless --search)")
    ap.add_argument("--policy", type=Path, required=True, help="the student: a policy checkpoint")
    ap.add_argument("--runs", type=int, default=24, help="student runs per design (goals from the training "
                                                        "distribution; default 24)")
    ap.add_argument("--steps", type=int, default=None, help="steps per run (default: the run's MPC run length)")
    ap.add_argument("--every", type=int, default=2, help="label every k-th state (default 2)")
    ap.add_argument("--iterations", type=int, default=None, help="DDP iterations per label (default: iters_first)")
    ap.add_argument("--zero-seeds", action="store_true",
                    help="also plan every label from zero seeds and keep the plan of lower cost on the model")
    ap.add_argument("--verify", action="store_true",
                    help="check each label in PyBullet against the student's own actions and keep the better one")
    ap.add_argument("--search", type=int, default=0, metavar="C",
                    help="no model: label with the best of C perturbations of the student's own actions, each run "
                         "in PyBullet (search_plans; not the paper's)")
    ap.add_argument("--search-std", type=float, default=0.15,
                    help="with --search: std of the offsets added to the student's actions (default 0.15)")
    ap.add_argument("--search-tail", type=int, default=0, metavar="N",
                    help="the check's branches go on N steps more with the student in the loop, scored as a "
                         "whole (default 0: the 10-step window alone)")
    ap.add_argument("--start-noise-share", type=float, default=0.0,
                    help="this share of the student's runs starts from a perturbed rest pose (as robotd eval "
                         "--start-noise; other seeds), the rest from the settled one (default 0)")
    ap.add_argument("--gain-jitter", type=float, default=0.0, metavar="G",
                    help="each run's actuators drive every joint at a gain drawn from [1 - G, 1 + G] times the "
                         "commanded velocity, so one side may push harder than the other (default 0: nominal)")
    ap.add_argument("--hold-teacher", type=float, default=0.0, metavar="K",
                    help="no model, no search: the student inside a heading hold of gain K [1/s] drives, and the "
                         "actions it applied are the labels (distils the hold into the policy; default 0: off)")
    ap.add_argument("--hold-turn-cap", type=float, default=None, metavar="RAD_S",
                    help="with --hold-teacher: the hold's turn cap (policy.heading; default: none)")
    ap.add_argument("--turn-std", type=float, default=0.3, metavar="F",
                    help="the goals' turning-rate std as a fraction of the yaw-rate limit, clipped at the limit "
                         "(default 0.3, the paper's training goals)")
    ap.add_argument("--designs", default=None, help="comma list (default: the run's training designs)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the goals")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: the run's trajopt workers)")
    ap.add_argument("--out", type=Path, required=True, help="directory to write NAME.npz and summary.json to")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.every < 1 or (args.steps is not None and args.steps < 2):
        ap.error("--runs and --every must be at least 1 and --steps at least 2")
    if not 0.0 <= args.start_noise_share <= 1.0:
        ap.error(f"--start-noise-share must lie in [0, 1], got {args.start_noise_share}")
    if not 0.0 <= args.gain_jitter < 1.0:
        ap.error(f"--gain-jitter must lie in [0, 1), got {args.gain_jitter}")
    if args.search_tail < 0:
        ap.error(f"--search-tail must be 0 or more, got {args.search_tail}")
    if args.search < 0 or (args.search and args.search_std <= 0):
        ap.error(f"--search must be 0 or more and --search-std above 0, got {args.search} and {args.search_std}")
    if args.search and (args.zero_seeds or args.model_iteration is not None):
        ap.error("--search plans with no model: leave out --model-iteration and --zero-seeds")
    if not is_rate(args.hold_teacher) or (args.hold_turn_cap is not None and not is_rate(args.hold_turn_cap)):
        ap.error(f"--hold-teacher and --hold-turn-cap must be finite and >= 0, got {args.hold_teacher} and "
                 f"{args.hold_turn_cap}")
    if not is_rate(args.turn_std):
        ap.error(f"--turn-std must be finite and >= 0, got {args.turn_std}")
    if args.hold_turn_cap is not None and not args.hold_teacher:
        ap.error("--hold-turn-cap needs --hold-teacher K")
    if args.hold_teacher and (args.search or args.model_iteration is not None or args.zero_seeds or args.verify):
        ap.error("--hold-teacher labels with the applied actions: leave out --search, --model-iteration, "
                 "--zero-seeds and --verify")
    if not args.search and not args.hold_teacher and args.model_iteration is None:
        ap.error("give --model-iteration (the teacher's model), --search C or --hold-teacher K")
    cfg = load_config(args.run / "config.toml")
    model = args.run / f"iter{args.model_iteration}" / "model"
    if not args.search and not args.hold_teacher and not (model / "manifest.json").exists():
        ap.error(f"{model}: no model checkpoint (has iteration {args.model_iteration} run its model stage?)")
    names = args.designs.split(",") if args.designs else list(cfg.designs)
    workers = default_workers(args.workers if args.workers is not None else cfg.trajopt.workers)
    tasks = make_tasks(cfg, names, np.random.default_rng([args.seed, 20111]), args.runs, model, args.policy,
                       args.out, args.every, workers, args.steps, args.iterations, args.zero_seeds, args.verify,
                       search=args.search, search_std=args.search_std, start_noise_share=args.start_noise_share,
                       search_tail=args.search_tail, gain_jitter=args.gain_jitter,
                       hold_teacher=args.hold_teacher, hold_turn_cap=args.hold_turn_cap, turn_std=args.turn_std)
    args.out.mkdir(parents=True, exist_ok=True)
    tic = time.perf_counter()
    outs = label_designs(tasks, workers)
    for o in outs:
        metric = "-" if o["student_metric"] is None else f"{o['student_metric']:.3f}"
        print(f"{o['design']}: {o['labels']} labels ({o['teacher_labels']} the teacher's), student {metric}, "
              f"flipped {o['flipped']}, "
              f"|student - teacher| by quarter {' '.join(f'{v:.3f}' for v in o['disagreement_by_quarter'])}, "
              f"label {o['seconds_label']:.0f} s, verify {o['seconds_verify']:.0f} s", file=sys.stderr)
    summary = {"run": str(args.run), "model_iteration": args.model_iteration, "policy": str(args.policy),
               "runs": args.runs, "steps": tasks[0].steps, "every": args.every, "iterations": tasks[0].iterations,
               "zero_seeds": args.zero_seeds, "verify": tasks[0].verify, "search": args.search,
               "search_std": args.search_std, "start_noise_share": args.start_noise_share,
               "search_tail": args.search_tail, "gain_jitter": args.gain_jitter,
               "hold_teacher": args.hold_teacher, "hold_turn_cap": args.hold_turn_cap, "turn_std": args.turn_std,
               "seed": args.seed, "seconds": time.perf_counter() - tic,
               "designs": outs,
               **summarise(outs)}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k.startswith("dagger_") or k == "seconds"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
