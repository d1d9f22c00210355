"""Model-training data from a trained policy's own runs (``[collect] policy_runs_per_design``).

A run that starts from a trained policy (``init_policy`` in the config, e.g.
the shipped one) can give its first dynamics model the states that policy
drives the robot to: walking and driving gaits, which smooth random actions
rarely reach. Each run here is one goal drawn from the training distribution;
the policy drives the design from the settled (joint-noised) rest pose for
``steps`` control steps in PyBullet, each action computed from the state
before the step it is applied in (as in evaluation) plus exploration noise
``N(0, sigma)`` clipped to [-1, 1], so the model also sees what happens off
the policy's own actions. ``sigma`` cycles over 0, 1/3, 2/3 and 1 times
``noise`` run by run.

The runs are stored per design as trajectory data (:mod:`policy.trajdata`:
the rollout format, so the model fit reads them like the periodic and gait
rollouts) under ``RUN/data/policy/NAME.npz``, each with its goal. A design
whose file already holds the asked-for runs is not collected again.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from modules_hw.design import Design
from policy.goals import sample_goal_velocities
from policy.trajdata import TrajData, load_trajdata, save_trajdata
from sim_backend.env import SimConfig

__all__ = ["policy_runs", "collect_policy_runs", "NOISE_LEVELS"]

NOISE_LEVELS = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)
"""Exploration noise of run ``b``: ``noise x NOISE_LEVELS[b % 4]``."""


def policy_runs(design: Design, controller: object, goals: np.ndarray, steps: int, noise: float,
                rng: np.random.Generator, sim: SimConfig | None = None) -> TrajData:
    """The runs of ``controller`` (``(observed states, goal) -> u``) toward ``goals`` [N, 3] (see the module
    docstring); a run that flips keeps its last state and is invalid from then on."""
    from sim_backend.env import ModularEnv

    goals = np.asarray(goals, float)
    n = len(goals)
    with ModularEnv(design, start_noise=True, config=sim) as env:
        states = np.zeros((n, steps + 1, env.state_dim))
        actions = np.zeros((n, steps, env.num_joints))
        torques = np.zeros((n, steps, env.num_joints))
        valid = np.zeros((n, steps), bool)
        for b, goal in enumerate(goals):
            current = observed = env.reset(seed=int(rng.integers(2**31)))
            states[b, 0] = env.flat_state()
            sigma = noise * NOISE_LEVELS[b % len(NOISE_LEVELS)]
            for t in range(steps):
                u = np.asarray(controller(observed, goal), dtype=np.float64)  # type: ignore[operator]
                if sigma > 0:
                    u = np.clip(u + rng.normal(0.0, sigma, u.shape), -1.0, 1.0)
                result = env.step(u)
                observed, current = current, result.states
                actions[b, t] = u
                torques[b, t] = result.info["torque"]
                states[b, t + 1] = env.flat_state()
                if result.terminated:
                    states[b, t + 2:] = states[b, t + 1]
                    break
                valid[b, t] = True
    return TrajData(design, states, actions, torques, valid, goals, env.dt)


@dataclass(frozen=True)
class _Task:
    design: str
    policy: str
    runs: int
    steps: int
    noise: float
    seed: int
    out: Path
    sim: SimConfig


def _collect_one(task: _Task) -> Path:
    from policy.mbrl import CheckpointPolicy
    from policy.torch_setup import configure_torch

    configure_torch(1)
    design = Design.from_name(task.design)
    rng = np.random.default_rng([task.seed, 61803, *task.design.encode()])
    goals = sample_goal_velocities(rng, task.runs)
    data = policy_runs(design, CheckpointPolicy(task.policy, heading_hold=0.0)(design), goals, task.steps, task.noise, rng, task.sim)
    return save_trajdata(data, task.out, source="policy", sim=task.sim)


def _complete(path: Path, runs: int, steps: int) -> bool:
    if not path.is_file():
        return False
    try:
        data = load_trajdata(path)
    except (ValueError, OSError, KeyError):
        return False  # unreadable (e.g. cut short): collect it again
    return len(data) == runs and data.actions.shape[1] == steps


def collect_policy_runs(policy: Path, names: Sequence[str], runs: int, out_dir: Path, steps: int, noise: float,
                        seed: int, sim: SimConfig | None = None, workers: int = 1,
                        progress: bool = True) -> list[Path]:
    """Collect ``runs`` runs of ``policy`` per design in ``names`` into ``out_dir/NAME.npz``; return the files."""
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = [_Task(n, str(policy), runs, steps, noise, seed, out_dir / f"{n}.npz", sim or SimConfig())
             for n in names]
    todo = [t for t in tasks if not _complete(t.out, runs, steps)]
    if todo:
        for _ in _bar(_results(todo, workers), len(todo), progress):
            pass
    return [t.out for t in tasks]


def _results(tasks: list[_Task], workers: int) -> Iterator[Path]:
    if workers <= 1 or len(tasks) == 1:
        yield from map(_collect_one, tasks)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield from pool.map(_collect_one, tasks)


def _bar(items: Iterator[Path], total: int, progress: bool) -> Iterator[Path]:
    from tqdm import tqdm

    return iter(tqdm(items, desc="policy runs", unit="design", total=total, disable=not progress))
