"""The scripted gaits (sim_backend.gaits) in real PyBullet, and the "gait" rollout family."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from modules_hw.design import Design
from sim_backend.env import ModularEnv
from sim_backend.gaits import GaitParams, gait_actions, has_legs, is_leg, random_gait_params
from sim_backend.rollouts import collect, load_rollouts

STEPS = 24


def _walk(env: ModularEnv, params: GaitParams) -> np.ndarray:
    """Body (dx, dy, dyaw) after STEPS steps of the gait from the env's rest pose."""
    env.reset(seed=0)
    s0 = np.asarray(env.flat_state(), float)
    for k in range(STEPS):
        env.step(gait_actions(env.design, np.asarray(env.flat_state(), float), env.vmax, (k + 1) * env.dt, params))
    s1 = np.asarray(env.flat_state(), float)
    yaw = (s1[5] - s0[5] + math.pi) % (2 * math.pi) - math.pi
    return np.array([s1[0] - s0[0], s1[1] - s0[1], yaw])


def test_the_hexapod_walks_where_the_heading_points_and_turns_with_the_turn_share() -> None:
    with ModularEnv(Design.from_name("llllll")) as env:
        ahead = _walk(env, GaitParams(heading=0.0))
        left = _walk(env, GaitParams(heading=math.pi / 2))
        diagonal = _walk(env, GaitParams(heading=-math.pi / 4))
        turn = _walk(env, GaitParams(speed=0.0, turn=1.0))
        back_turn = _walk(env, GaitParams(speed=0.0, turn=-1.0))
    assert ahead[0] > 0.4 and abs(ahead[1]) < 0.1 * ahead[0]
    assert left[1] > 0.4 and abs(left[0]) < 0.1 * left[1]
    assert diagonal[0] > 0.25 and diagonal[1] < -0.25
    assert turn[2] > 1.0 and np.hypot(*turn[:2]) < 0.1  # counter-clockwise, on the spot
    assert back_turn[2] < -1.0


def _joint_columns(d: Design, leg: bool) -> list[int]:
    joints = np.cumsum([0] + [len(d.catalog[m.type].joints) for m in d.modules])
    return [j for m, a, b in zip(d.modules, joints[:-1], joints[1:], strict=True) if is_leg(d, m) == leg
            for j in range(a, b)]


def test_legs_are_the_jointed_modules_without_wheels() -> None:
    d = Design.from_name("llwwll")
    assert [is_leg(d, m) for m in d.modules] == [False, True, True, False, False, True, True]
    assert has_legs(d) and not has_legs(Design.from_name("wnwwnw"))
    with ModularEnv(d) as env:
        u = gait_actions(d, np.asarray(env.flat_state(), float), env.vmax, 0.1)
    assert np.all(u[_joint_columns(d, leg=False)] == 0.0) and np.abs(u).max() <= 1.0
    assert np.abs(u[_joint_columns(d, leg=True)]).max() > 0.1


def test_random_gait_params_stay_in_their_ranges() -> None:
    rng = np.random.default_rng(0)
    ps = [random_gait_params(rng) for _ in range(500)]
    assert all(0.0 <= p.speed <= 1.0 and abs(p.turn) <= 1.0 - p.speed + 1e-12 for p in ps)
    assert all(0.2 <= p.amplitude <= 0.5 and 0.5 <= p.period <= 1.0 and abs(p.heading) <= math.pi for p in ps)
    assert np.std([p.heading for p in ps]) > 1.5  # spread around the circle


def test_gait_rollouts_walk_the_legs_and_leave_the_wheels_on_splines(tmp_path: Path) -> None:
    (path,) = collect(["llwwll"], 1, tmp_path / "gait", workers=1, seed=2, T=40, show_progress=False, actions="gait")
    (plain,) = collect(["llwwll"], 1, tmp_path / "spline", workers=1, seed=2, T=40, show_progress=False)
    gait, spline = load_rollouts(path), load_rollouts(plain)
    assert gait.meta["actions"] == "gait" and len(gait) == len(spline) == 16
    assert gait.meta["gait"] == {"segment": 25, "noise": 0.1, "gain": 6.0} and "gait" not in spline.meta
    wheels, legs = _joint_columns(gait.design, leg=False), _joint_columns(gait.design, leg=True)
    # the wheels get the splines of the same seed; the legs do not
    np.testing.assert_array_equal(gait.actions[:, :, wheels], spline.actions[:, :, wheels])
    assert not np.allclose(gait.actions[:, :, legs], spline.actions[:, :, legs])
    assert np.abs(gait.actions).max() <= 1.0
    with pytest.raises(ValueError, match="gait action family needs legs; wnwwnw has none"):
        collect(["wnwwnw"], 1, tmp_path / "bad", workers=1, T=10, show_progress=False, actions="gait")


def test_gait_rollouts_walk_the_hexapod_without_flipping_it(tmp_path: Path) -> None:
    far = {}
    for family in ("gait", "spline"):
        (path,) = collect(["llllll"], 1, tmp_path / family, workers=1, seed=4, T=40, show_progress=False,
                          actions=family)
        data = load_rollouts(path)
        upright = data.valid.all(axis=1)
        far[family] = (np.hypot(*(data.states[upright, -1, :2] - data.states[upright, 0, :2]).T).mean(),
                       upright.mean())
    assert far["gait"][1] >= 0.9 and far["gait"][1] > far["spline"][1]  # the splines flip it more often
    assert far["gait"][0] > 0.2  # metres in 40 steps (3.3 s), heading and turn changing every 25
