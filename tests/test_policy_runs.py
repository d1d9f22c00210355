"""A trained policy's own runs as model data (policy.policy_runs), in real PyBullet."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from modules_hw.design import Design
from policy.policy_runs import NOISE_LEVELS, collect_policy_runs, policy_runs
from policy.trajdata import load_trajdata
from sim_backend.env import SimConfig

SHIPPED = Path(__file__).resolve().parents[1] / "robotd" / "assets" / "policy"


def test_runs_record_the_noisy_actions_applied_and_cycle_the_noise() -> None:
    design = Design.from_name("wnwwnw")
    seen: list[np.ndarray] = []

    def controller(observed: list[np.ndarray], goal: np.ndarray) -> np.ndarray:
        seen.append(np.array(goal))
        return np.full(design.num_joints, 0.5)

    goals = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.3], [-0.1, 0.0, 0.0], [0.1, 0.1, 0.0]])
    data = policy_runs(design, controller, goals, 6, 0.3, np.random.default_rng(0))
    assert data.states.shape == (5, 7, 24) and data.actions.shape == (5, 6, 8) and data.torques.shape == (5, 6, 8)
    np.testing.assert_array_equal(data.goals, goals)
    assert len(seen) == 5 * 6 and all((g == goals[i // 6]).all() for i, g in enumerate(seen))  # its own goal
    np.testing.assert_array_equal(data.actions[0], 0.5)  # noise level 0: the controller's action itself
    np.testing.assert_array_equal(data.actions[4], 0.5)  # the cycle starts again
    spread = [float(np.std(data.actions[b] - 0.5)) for b in (1, 2, 3)]
    assert spread[0] < spread[1] < spread[2] and abs(spread[2] - 0.3) < 0.1  # 1/3, 2/3, 1 x 0.3 (clipped)
    assert np.abs(data.actions).max() <= 1.0 and data.valid.all() and np.abs(data.torques).sum() > 0
    assert NOISE_LEVELS == (0.0, 1 / 3, 2 / 3, 1.0)


def test_collect_drives_the_shipped_policy_and_keeps_complete_files(tmp_path: Path) -> None:
    world = SimConfig().with_contacts(30000.0, 300.0)
    files = collect_policy_runs(SHIPPED, ["wnwwnw"], 2, tmp_path, 12, 0.0, seed=3, sim=world, progress=False)
    data = load_trajdata(files[0])
    assert files == [tmp_path / "wnwwnw.npz"] and len(data) == 2 and data.valid.all()
    speed = np.linalg.norm(data.states[:, -1, :2] - data.states[:, 0, :2], axis=-1) / (12 * data.dt)
    assert (speed > 0.02).all()  # the shipped policy drives the car toward its goals
    stamp = files[0].stat().st_mtime_ns
    collect_policy_runs(SHIPPED, ["wnwwnw"], 2, tmp_path, 12, 0.0, seed=3, sim=world, progress=False)
    assert files[0].stat().st_mtime_ns == stamp  # complete: not collected again
    more = collect_policy_runs(SHIPPED, ["wnwwnw"], 3, tmp_path, 12, 0.0, seed=3, sim=world, progress=False)
    assert len(load_trajdata(more[0])) == 3  # more asked for: collected afresh
