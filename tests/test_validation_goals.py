"""Validation goals: held-out goals on the test goals' scale, for choosing among policies without the test goals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_evaluate import _drive_mask, _yaw_per_drive, _zero

from modules_hw.design import Design
from policy import eval_report
from policy.evaluate import DesignResult, EvalSettings, evaluate_design
from policy.goals import (
    DEFAULT_LIMITS,
    TEST_GOAL_NAMES,
    goal_set,
    test_goal_velocities,
    validation_goal_velocities,
)


def _normalised(goals: np.ndarray) -> np.ndarray:
    return goals / np.array([DEFAULT_LIMITS.max_speed, DEFAULT_LIMITS.max_speed, DEFAULT_LIMITS.max_yaw_rate])


def test_validation_goals_lie_on_the_test_goals_sphere_and_are_seeded() -> None:
    goals = validation_goal_velocities(n=50, seed=3)
    assert goals.shape == (50, 3)
    np.testing.assert_allclose(np.linalg.norm(_normalised(goals), axis=-1), 0.75)
    np.testing.assert_allclose(np.linalg.norm(_normalised(test_goal_velocities()), axis=-1), 0.75)  # the poles
    np.testing.assert_array_equal(goals, validation_goal_velocities(n=50, seed=3))
    assert not np.allclose(goals, validation_goal_velocities(n=50, seed=4))
    # no validation goal is a test goal, and they point every way: each axis takes both signs
    distance = np.linalg.norm(goals[:, None] - test_goal_velocities()[None], axis=-1)
    assert distance.min() > 1e-3
    assert np.all(goals.max(axis=0) > 0) and np.all(goals.min(axis=0) < 0)
    with pytest.raises(ValueError, match="at least one validation goal"):
        validation_goal_velocities(n=0)


def test_goal_set_names_each_goal_and_refuses_unknown_sets() -> None:
    names, velocities = goal_set("test")
    assert names == TEST_GOAL_NAMES and velocities.shape == (6, 3)
    names, velocities = goal_set("validation", n=4, seed=1)
    assert names == ("v1", "v2", "v3", "v4")
    np.testing.assert_array_equal(velocities, validation_goal_velocities(n=4, seed=1))
    names, velocities = goal_set("axis", scale=0.5)
    assert names == ("+x@0.5", "+y@0.5", "+yaw@0.5", "-x@0.5", "-y@0.5", "-yaw@0.5")
    np.testing.assert_allclose(velocities, test_goal_velocities() * 0.5 / 0.75)  # the test goals' directions
    for bad in (0.75, 0.0, 1.2):
        with pytest.raises(ValueError, match="other than the test goals' 0.75"):
            goal_set("axis", scale=bad)
    with pytest.raises(ValueError, match="unknown goal set 'train': expected one of test, validation, axis"):
        goal_set("train")


def test_a_turning_controller_scores_by_how_much_a_validation_goal_turns() -> None:
    d = Design.from_name("wnwwnw")
    settings = EvalSettings(windows=2, goals="validation", goal_count=8, goal_seed=5)
    still = evaluate_design(d, _zero(d), settings)
    assert still.goals == tuple(f"v{k + 1}" for k in range(8))
    assert np.all(np.abs(still.per_goal) < 0.02)  # every goal moves: standing still scores 0, never divides by 0
    sign, mask = _yaw_per_drive(d), _drive_mask(d)
    turner = evaluate_design(d, lambda s, g: sign * np.sign(g[2]) * 0.5 * mask, settings)
    share = np.abs(_normalised(settings.goal_set()[1])[:, 2]) / 0.75  # how much of each goal is turning
    assert np.corrcoef(share, turner.per_goal)[0, 1] > 0.8
    assert turner.per_goal[int(np.argmax(share))] > turner.per_goal[int(np.argmin(share))] + 0.2


def test_reports_carry_the_goal_names_and_refuse_mixed_goal_sets(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    goals = ("v1", "v2", "v3")
    val = [DesignResult("llllll", (0.5, 0.4, 0.3), 0, goals=goals), DesignResult("lllllw", (0.1, 0.2, 0.0), 1,
                                                                                 goals=goals)]
    csv_text = eval_report.to_csv(val)
    assert csv_text.splitlines()[0] == "design,set,mean,v1,v2,v3,flipped"
    back = eval_report.from_csv(csv_text)
    assert [r.goals for r in back] == [goals, goals] and [r.per_goal for r in back] == [r.per_goal for r in val]
    md = eval_report.to_markdown(val)
    assert "| design | set | mean | v1 | v2 | v3 | flipped |" in md and "none (not the test goals)" in md
    assert eval_report.to_json(val)["goals"] == list(goals)
    test = [DesignResult("llllll", (0.5,) * 6, 0)]
    assert "0.66-0.71" in eval_report.to_markdown(test)
    with pytest.raises(ValueError, match="different goal sets"):
        eval_report.to_csv([*val, *test])
    with pytest.raises(ValueError, match="3 goal values for 6 goals"):
        DesignResult("llllll", (0.1, 0.2, 0.3), 0)
    (tmp_path / "v.csv").write_text(csv_text)
    (tmp_path / "t.csv").write_text(eval_report.to_csv(test))
    with pytest.raises(SystemExit):
        eval_report.main([f"a={tmp_path / 'v.csv'}", f"b={tmp_path / 't.csv'}"])
    assert "different goal sets" in capsys.readouterr().err


def test_eval_command_runs_validation_goals_and_refuses_their_options_alone(tmp_path: Path) -> None:
    from policy.checkpoint import fresh_policy_checkpoint

    ckpt = fresh_policy_checkpoint(tmp_path / "policy")

    def run(*extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "robotd.cli", "eval", "--policy", str(ckpt), "--designs",
                               "wnwwnw", "--windows", "1", "--workers", "1", "--out", str(tmp_path / "eval"),
                               "--quiet", *extra], capture_output=True, text=True, timeout=120)

    proc = run("--goals", "validation", "--goal-count", "3", "--goal-seed", "7", "--json")
    assert proc.returncode == 0, proc.stderr
    js = json.loads(proc.stdout)
    assert js["goals"] == ["v1", "v2", "v3"] and len(js["designs"]["wnwwnw"]["per_goal"]) == 3
    np.testing.assert_allclose(js["goal_velocities"], validation_goal_velocities(n=3, seed=7), atol=1e-6)
    assert (tmp_path / "eval" / "eval.csv").read_text().startswith("design,set,mean,v1,v2,v3,flipped")
    proc = run("--goals", "axis", "--goal-scale", "0.4", "--json")
    assert proc.returncode == 0, proc.stderr
    js = json.loads(proc.stdout)
    assert js["goals"] == [f"{g}@0.4" for g in TEST_GOAL_NAMES]
    np.testing.assert_allclose(js["goal_velocities"], test_goal_velocities(fraction=0.4), atol=1e-6)
    for extra, message in [(("--goal-seed", "2"), "give them with --goals validation"),
                           (("--goal-count", "4"), "give them with --goals validation"),
                           (("--goals", "axis", "--goal-seed", "2"), "give them with --goals validation"),
                           (("--goal-scale", "0.5"), "give it with --goals axis"),
                           (("--goals", "axis", "--goal-scale", "0.75"), "not be the test goals' 0.75"),
                           (("--goals", "axis", "--goal-scale", "1.5"), "--goal-scale must lie in (0, 1]"),
                           (("--goals", "validation", "--goal-count", "0"), "--goal-count must be at least 1"),
                           (("--mirror-average", "--mirror-average-asymmetric"), "one of them")]:
        bad = run(*extra)
        assert bad.returncode == 2 and message in bad.stderr, (extra, bad.stderr)
