"""The velocity-matching metric on synthetic trajectories with hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policy import goals
from policy.evaluate import velocity_matching, window_displacements, window_scores

DT = 0.1


def _line(v: tuple[float, float, float], n: int = 31, yaw0: float = 0.0) -> np.ndarray:
    """Body states moving with yaw-frame velocity v (vx, vy, wz) from yaw0, constant heading frame."""
    t = np.arange(n) * DT
    states = np.zeros((n, 12))
    yaw = yaw0 + v[2] * t
    # integrate the body-frame velocity exactly for a straight line when wz == 0
    states[:, 0] = (math.cos(yaw0) * v[0] - math.sin(yaw0) * v[1]) * t
    states[:, 1] = (math.sin(yaw0) * v[0] + math.cos(yaw0) * v[1]) * t
    states[:, 5] = (yaw + math.pi) % (2 * math.pi) - math.pi
    return states


def test_standing_still_scores_zero() -> None:
    assert velocity_matching(_line((0, 0, 0)), np.array([0.2, 0, 0]), DT) == pytest.approx(0.0)


@pytest.mark.parametrize("goal", [(0.2, 0, 0), (0, -0.2, 0), (0, 0, 0.8), (0.1, 0.1, 0)])
def test_perfect_tracking_scores_one(goal: tuple[float, float, float]) -> None:
    assert velocity_matching(_line(goal), np.array(goal), DT) == pytest.approx(1.0)


def test_wrong_way_is_negative() -> None:
    assert velocity_matching(_line((-0.2, 0, 0)), np.array([0.2, 0, 0]), DT) == pytest.approx(-1.0)
    assert velocity_matching(_line((0, 0, -0.5)), np.array([0, 0, 0.5]), DT) < 0


def test_hand_computed_partial_tracking() -> None:
    # goal +x 0.2 m/s -> desired (0.2, 0, 0) per 10-step window; achieved (0.1, 0.1, 0):
    # error^2 = 110/245 (0.01 + 0.01), baseline^2 = 110/245 0.04 -> V = 1 - sqrt(1/2)
    v = velocity_matching(_line((0.1, 0.1, 0)), np.array([0.2, 0, 0]), DT)
    assert v == pytest.approx(1 - math.sqrt(0.5))
    # yaw only: desired dyaw 0.5 per window, achieved 0.25 -> V = 0.5 (one weight cancels)
    assert velocity_matching(_line((0, 0, 0.025)), np.array([0, 0, 0.05]), DT) == pytest.approx(0.5)
    # mixed: desired (0.2, 0, 0.5), achieved (0.2, 0, 0):
    # e^2 = 25/245 0.25, b^2 = 110/245 0.04 + 25/245 0.25 -> V = 1 - sqrt(6.25 / 10.65)
    v = velocity_matching(_line((0.2, 0, 0)), np.array([0.2, 0, 0.5]), DT)
    assert v == pytest.approx(1 - math.sqrt(6.25 / 10.65))


def test_displacement_is_in_the_yaw_frame_at_window_start() -> None:
    # heading +90 deg, moving along world +y: that is +x in the yaw frame
    states = _line((0.2, 0, 0), yaw0=math.pi / 2)
    np.testing.assert_allclose(window_displacements(states), [[0.2, 0, 0]] * 3, atol=1e-12)
    assert velocity_matching(states, np.array([0.2, 0, 0]), DT) == pytest.approx(1.0)


def test_yaw_change_wraps_across_pi() -> None:
    states = np.zeros((11, 12))
    states[:, 5] = np.linspace(3.0, 3.0 + 0.5, 11)
    states[:, 5] = (states[:, 5] + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(window_displacements(states)[0], [0, 0, 0.5], atol=1e-12)


def test_windows_use_whole_windows_only_and_reject_short_runs() -> None:
    assert window_displacements(_line((0.1, 0, 0), n=25)).shape == (2, 3)
    with pytest.raises(ValueError, match="at least 11 states"):
        window_displacements(np.zeros((5, 12)))
    with pytest.raises(ValueError, match="non-zero desired"):
        window_scores(np.zeros((1, 3)), np.zeros(3))


def test_goal_displacement_convention() -> None:
    lim = goals.GoalLimits(dt=1 / 12, horizon=20)
    disp = goals.velocity_to_displacement(np.array([0.3, 0, 1.0]), lim)
    # a 10-step window covers 10/19 of the horizon displacement = v * 10 dt
    np.testing.assert_allclose(disp * 10 / 19, np.array([0.3, 0, 1.0]) * 10 / 12)
    np.testing.assert_allclose(goals.displacement_to_velocity(disp, lim), [0.3, 0, 1.0])
    tg = goals.test_goal_velocities(lim)
    assert tg.shape == (6, 3)
    np.testing.assert_allclose(tg[0], [0.75 * 0.314, 0, 0])
    np.testing.assert_allclose(tg[5], [0, 0, -0.75 * 1.1])


def test_training_goals_follow_the_distribution() -> None:
    rng = np.random.default_rng(0)
    g = goals.sample_goal_velocities(rng, 20000)
    speed = np.hypot(g[:, 0], g[:, 1])
    assert speed.max() <= 0.314 + 1e-12
    assert np.mean(speed > 0.157) > 0.7  # biased toward the maximum (sqrt(U): 0.75)
    heading = np.arctan2(g[:, 1], g[:, 0])
    counts = np.histogram(heading, bins=4, range=(-math.pi, math.pi))[0]
    assert counts.min() > 0.9 * counts.max()  # roughly uniform heading
    assert np.std(g[:, 2]) == pytest.approx(0.3 * 1.1, rel=0.05)
    assert np.abs(g[:, 2]).max() <= 1.1


def test_stratified_goals_put_one_heading_in_each_sector_and_keep_the_distribution() -> None:
    rng = np.random.default_rng(1)
    g = goals.sample_goal_velocities(rng, 24, stratified=True)
    heading = np.arctan2(g[:, 1], g[:, 0])
    assert np.histogram(heading, bins=24, range=(-math.pi, math.pi))[0].tolist() == [1] * 24
    assert not np.all(np.diff(heading) > 0)  # in random order, not swept round the circle
    # pooled over many draws, the heading is uniform, each goal's slot random, speed and turn as before
    many = np.concatenate([goals.sample_goal_velocities(rng, 24, stratified=True) for _ in range(800)])
    first = np.arctan2(many[::24, 1], many[::24, 0])  # the first goal of every draw
    assert np.histogram(first, bins=4, range=(-math.pi, math.pi))[0].min() > 0.7 * 200
    speed = np.hypot(many[:, 0], many[:, 1])
    assert speed.max() <= 0.314 + 1e-12 and np.mean(speed > 0.157) == pytest.approx(0.75, abs=0.02)
    assert np.std(many[:, 2]) == pytest.approx(0.3 * 1.1, rel=0.05)
    iid = goals.sample_goal_velocities(np.random.default_rng(1), 24)
    assert np.histogram(np.arctan2(iid[:, 1], iid[:, 0]), bins=24, range=(-math.pi, math.pi))[0].max() > 1
