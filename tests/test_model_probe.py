"""The action-response probe: its figures, and a model that knows nothing scoring zero on real PyBullet."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy.data import Rollouts
from policy.gnn import GNNConfig
from policy.model import DynamicsModel
from policy.model_probe import (
    action_response,
    gait_response,
    goal_axis,
    mpc_score,
    mpc_windows,
    replay_by_goal_axis,
    response_figures,
    rollout_response,
)
from policy.train_model import build_core


def test_figures_of_known_displacements() -> None:
    sim = np.array([[0.1, -0.2, 0.5], [0.3, 0.1, -0.4], [-0.2, 0.05, 0.3]])
    r2, gain, rms = response_figures(sim, 0.5 * sim)
    np.testing.assert_allclose(gain, 0.5)
    np.testing.assert_allclose(r2, 0.75)
    np.testing.assert_allclose(rms, np.sqrt((sim**2).mean(0)))
    r2, gain, _ = response_figures(sim, np.zeros_like(sim))
    np.testing.assert_allclose(gain, 0.0)
    np.testing.assert_allclose(r2, 0.0)
    r2, gain, _ = response_figures(sim, -sim)
    np.testing.assert_allclose(gain, -1.0)
    np.testing.assert_allclose(r2, -3.0)


_TINY = GNNConfig(hidden=16, internal=8, message=4, lstm_hidden=4)


def _still_model(name: str) -> DynamicsModel:
    core = build_core("gnn", DEFAULT_CATALOG, [name], _TINY)
    with torch.no_grad():
        for pname, p in core.named_parameters():
            if ".out." in pname:
                p.zero_()  # every predicted delta is exactly 0: the model never moves
    return DynamicsModel(DEFAULT_CATALOG, core, normalise=False).eval()


def test_a_model_that_predicts_no_change_has_no_response() -> None:
    res = action_response(_still_model("wnwwnw"), Design.from_name("wnwwnw"), samples=6, steps=6)
    assert res.sim_rms[2] > 0.02  # constant random actions do turn the car in PyBullet
    assert res.gain == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert max(res.r2) <= 1e-9



def test_mpc_on_a_model_that_predicts_no_change_does_not_move_the_robot() -> None:
    """Planning on a model with no response finds no control worth its cost: the metric is about 0."""
    mean, per_goal = mpc_score(_still_model("wnwwnw"), Design.from_name("wnwwnw"), iters=(2, 1), replans=1)
    assert len(per_goal) == 6
    assert abs(mean) < 0.05 and max(abs(v) for v in per_goal) < 0.1, per_goal
    windows = mpc_windows(_still_model("wnwwnw"), Design.from_name("wnwwnw"), iters=(2, 1), replans=2)
    assert windows.shape == (6, 2)  # 6 goals, 2 solves x 10 steps = 2 windows
    assert np.abs(windows).max() < 0.15, windows


def test_probe_refuses_a_malformed_mpc_iterations_pair(capsys: pytest.CaptureFixture[str]) -> None:
    from policy.model_probe import main

    for bad in ("3", "12,x", "0,4"):
        with pytest.raises(SystemExit) as exc:
            main(["--model", "unused", "--design", "wnwwnw", "--mpc", "--mpc-iters", bad])
        assert exc.value.code == 2
        assert f"--mpc-iters {bad!r}: give two positive counts" in capsys.readouterr().err


def _drifting(design: Design, episodes: int = 5, steps: int = 20) -> Rollouts:
    """Rollouts in which the body moves at a constant world velocity and yaw rate (legs still)."""
    dt = 1.0 / 12.0
    rng = np.random.default_rng(0)
    width = sum(design.catalog[m.type].state_dim for m in design.modules)
    states = np.zeros((episodes, steps + 1, width), np.float32)
    t = np.arange(steps + 1)[None, :] * dt
    v = rng.uniform(-0.3, 0.3, size=(episodes, 1, 3))  # vx, vy, yaw rate
    states[..., 0], states[..., 1], states[..., 5] = v[..., 0] * t, v[..., 1] * t, v[..., 2] * t
    states[..., 2] = 0.2
    states[..., 6], states[..., 7], states[..., 11] = v[..., 0], v[..., 1], v[..., 2]
    actions = np.zeros((episodes, steps, design.num_joints), np.float32)
    return Rollouts(design, states, actions, np.ones((episodes, steps), bool), dt)


def test_replay_scores_a_still_model_zero_and_held_velocity_exact() -> None:
    """Constant-velocity data: holding the true velocity is exact, a model that predicts no change scores 0."""
    design = Design.from_name("wnwwnw")
    res = rollout_response(_still_model("wnwwnw"), _drifting(design), horizons=(1, 5, 40), starts=(0, 10))
    assert [r.horizon for r in res] == [1, 5]  # 40 steps do not fit in 20-step rollouts
    for r in res:
        assert r.windows == 10  # 5 episodes x 2 starts
        np.testing.assert_allclose(r.persistence_gain, 1.0, atol=1e-5)
        np.testing.assert_allclose(r.persistence_r2, 1.0, atol=1e-5)
        assert r.gain == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
        assert max(r.r2) <= 1e-6


def test_replay_uses_only_windows_that_stay_upright() -> None:
    design = Design.from_name("wnwwnw")
    data = _drifting(design)
    valid = data.valid.copy()
    valid[0, 12] = False  # episode 0 flips at step 12: its window from 10 is dropped, the one from 0 of 5 steps kept
    flipped = Rollouts(design, data.states, data.actions, valid, data.dt)
    res = {r.horizon: r.windows for r in rollout_response(_still_model("wnwwnw"), flipped, (5,), (0, 10))}
    assert res == {5: 9}


def test_replay_by_goal_axis_splits_mpc_runs_by_what_their_goal_mostly_asks_for() -> None:
    from policy.trajdata import TrajData

    # relative to the limits (0.314 m/s, 1.1 rad/s): x, y, yaw, yaw (0.5 rad/s beats 0.1 m/s), x
    goals = np.array([[0.3, 0.1, 0.2], [-0.05, -0.2, 0.1], [0.0, 0.0, -1.0], [0.1, 0.0, 0.5], [-0.2, 0.1, 0.0]])
    np.testing.assert_array_equal(goal_axis(goals), [0, 1, 2, 2, 0])
    design = Design.from_name("wnwwnw")
    drift = _drifting(design, episodes=5, steps=20)
    runs = TrajData(design, drift.states, drift.actions, np.zeros_like(drift.actions), drift.valid, goals, drift.dt)
    res = replay_by_goal_axis(_still_model("wnwwnw"), runs, horizons=(5,))
    assert list(res) == ["x", "y", "yaw"]
    assert [res[a][0].windows for a in res] == [2 * 2, 1 * 2, 2 * 2]  # runs per axis x starts 0 and 10
    for rs in res.values():  # the same drifting runs as the unsplit replay: held velocity exact, still model 0
        np.testing.assert_allclose(rs[0].persistence_gain, 1.0, atol=1e-5)
        assert rs[0].gain == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    k = [0, 4]  # only x-goal runs: the other axes are left out
    x_only = TrajData(design, runs.states[k], runs.actions[k], runs.torques[k], runs.valid[k], goals[k], runs.dt)
    assert list(replay_by_goal_axis(_still_model("wnwwnw"), x_only, (5,))) == ["x"]


def test_probe_by_goal_needs_the_mpc_runs(capsys: pytest.CaptureFixture[str]) -> None:
    from policy.model_probe import main

    with pytest.raises(SystemExit) as exc:
        main(["--model", "unused", "--design", "wnwwnw", "--by-goal"])
    assert exc.value.code == 2
    assert "--by-goal replays MPC runs: give them with --data DIR" in capsys.readouterr().err


def test_probe_refuses_malformed_horizons(capsys: pytest.CaptureFixture[str]) -> None:
    from policy.model_probe import main

    for bad in ("", "9,x", "0,9"):
        with pytest.raises(SystemExit) as exc:
            main(["--model", "unused", "--design", "wnwwnw", "--data", "unused", "--horizons", bad])
        assert exc.value.code == 2
        assert f"--horizons {bad!r}: give positive step counts" in capsys.readouterr().err


def test_the_scripted_gait_walks_the_hexapod_both_ways_and_a_still_model_does_not_follow() -> None:
    res = gait_response(_still_model("llllll"), Design.from_name("llllll"), steps=24)
    forward, backward = res.sim
    assert forward[0] > 0.3 and backward[0] < -0.3, res.sim  # about 0.3 m/s in PyBullet
    assert abs(forward[1]) < 0.5 * forward[0] and abs(backward[1]) < 0.5 * -backward[0]  # mostly along x
    np.testing.assert_allclose(res.model, 0.0, atol=1e-6)  # float32 round trips only
    assert res.gain_x == pytest.approx(0.0, abs=1e-6)


def test_the_gait_refuses_a_design_without_legs() -> None:
    with pytest.raises(ValueError, match="wnwwnw has no legs"):
        gait_response(_still_model("wnwwnw"), Design.from_name("wnwwnw"))


def test_probe_cli_reports_no_gait_for_a_design_without_legs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from policy.checkpoint import make_manifest, save_checkpoint
    from policy.model_probe import main

    model = _still_model("wnwwnw")
    save_checkpoint(tmp_path / "m", model, make_manifest("model", "gnn", DEFAULT_CATALOG, _TINY,
                                                         designs=["wnwwnw"]))
    assert main(["--model", str(tmp_path / "m"), "--design", "wnwwnw", "--gait", "--samples", "2", "--steps", "2"]) == 0
    assert "gait: none (no legs)" in capsys.readouterr().out
