"""MPC in PyBullet with box-DDP on a briefly learned model of the car (wnwwnw)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy.data import load_rollouts
from policy.evaluate import velocity_matching
from policy.gnn import GNNConfig
from policy.mbrl_config import TrajOptConfig
from policy.model import DynamicsModel
from policy.mpc import ddp_planner, resample_starts, run_mpc, shift_plan, student_starts
from policy.train_model import ModelTrainer, TrainConfig, build_core
from policy.trajdata import TrajData


def test_shift_plan_repeats_the_last_control() -> None:
    plan = torch.arange(5.0)[:, None, None].expand(5, 2, 1)
    np.testing.assert_allclose(shift_plan(plan, 2)[:, 0, 0].numpy(), [2, 3, 4, 4, 4])


def test_resampled_starts_sit_at_the_origin_with_noisy_joints_in_limits() -> None:
    d = Design.from_name("lnllnl")
    rng = np.random.default_rng(0)
    states = np.zeros((2, 4, 12 + 4 * 6))
    states[..., 0:2] = 3.0
    states[..., 5] = np.pi / 2
    states[..., 6] = 1.0  # world vx with yaw pi/2: yaw-frame -y... rotated back to the origin frame
    states[..., 12:15] = [np.pi / 2, 0.0, np.pi / 2]
    data = TrajData(d, states, np.zeros((2, 3, 12)), np.zeros((2, 3, 12)), np.ones((2, 3), bool), np.zeros((2, 3)))
    starts = resample_starts(rng, data, 50, joint_noise=0.3)
    np.testing.assert_allclose(starts[:, [0, 1, 5]], 0.0)
    np.testing.assert_allclose(starts[:, 6:8], np.tile([0.0, -1.0], (50, 1)), atol=1e-12)
    assert np.std(starts[:, 12]) > 0.1
    assert starts[:, 13].min() >= -np.pi / 4 and starts[:, 13].max() <= np.pi / 4


def test_student_starts_are_where_the_controller_drove_each_goal_for_a_drawn_number_of_steps() -> None:
    d = Design.from_name("wnwwnw")
    goals = np.array([[0.2, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 1.0], [-0.2, 0.0, 0.0]])
    seen: list[tuple[float, ...]] = []

    def drive(module_states: list[np.ndarray], goal: np.ndarray) -> np.ndarray:
        seen.append(tuple(goal))
        return np.ones(d.num_joints)  # every joint, wheels included, at full speed

    starts = student_starts(d, drive, goals, 12, np.random.default_rng(3), joint_noise=0.0)
    stops = np.random.default_rng(3).integers(1, 13, size=len(goals))  # the first draw: steps per goal
    assert [seen.count(tuple(g)) for g in goals] == list(stops)  # each goal's own run, 1..12 steps long
    assert starts.shape == (len(goals), sum(d.catalog[m.type].state_dim for m in d.modules))
    assert np.isfinite(starts).all()
    np.testing.assert_allclose(starts[:, [0, 1, 5]], 0.0, atol=1e-12)  # moved to the origin
    moving = stops >= 4
    assert moving.any() and (np.abs(starts[moving, 6:12]).max(axis=1) > 1e-2).all()  # it had got going


@pytest.fixture(scope="module")
def car_model(tmp_path_factory: pytest.TempPathFactory) -> DynamicsModel:
    """A GNN model of wnwwnw trained for about a minute on fresh random rollouts."""
    from sim_backend.rollouts import collect

    torch.set_num_threads(1)
    torch.manual_seed(0)
    out: Path = tmp_path_factory.mktemp("car")
    collect(["wnwwnw"], 16, out, workers=2, seed=0, show_progress=False)
    data = load_rollouts(out, ["wnwwnw"])["wnwwnw"]
    train, val = data.split(0.1)
    core = build_core("gnn", DEFAULT_CATALOG, ["wnwwnw"], GNNConfig(hidden=64, internal=48, message=16, lstm_hidden=24))
    model = DynamicsModel(DEFAULT_CATALOG, core)
    cfg = TrainConfig(steps=1500, lr=2e-3, batch_per_design=128, seq_every=500, seq_max=3, designs_start=1,
                      val_every=1500, val_horizon=3, val_windows=100)
    trainer = ModelTrainer(model, {"wnwwnw": train}, {"wnwwnw": val}, cfg)
    trainer.fit_normalisation()
    result = trainer.run(cfg.steps, progress=False)
    assert result["error"] < 0.6 * result["baseline"], result  # it learned something
    model.eval().requires_grad_(False)
    return model


@pytest.mark.slow
def test_plan_on_learned_car_model_moves_it_the_commanded_way(car_model: DynamicsModel) -> None:
    d = Design.from_name("wnwwnw")
    goals = np.array([[0, 0, 0.8], [0, 0, -0.8]])
    cfg = TrajOptConfig(replans=3, iters_first=12, iters_after=9)
    res = run_mpc(d, goals, ddp_planner(car_model, d), cfg, seed=1)
    s = res.data.states
    dyaw = s[:, -1, 5] - s[:, 0, 5]
    scores = [velocity_matching(s[b, :, :12], goals[b], res.data.dt) for b in range(len(goals))]
    print("dyaw", dyaw, "V", scores, "plan cost", res.plan_cost)
    assert res.data.valid.all()
    # turning the commanded way (the goal is 0.8 rad/s x 20 steps / 12 = 1.33 rad)
    assert dyaw[0] > 0.2 and dyaw[1] < -0.2
    assert scores[0] > 0.1 and scores[1] > 0.1
    # the executed controls are inside the box and the torques were recorded
    assert np.abs(res.data.actions).max() <= 1.0
    assert np.abs(res.data.torques).max() > 0.0
