"""DAgger relabelling: the student's runs in PyBullet, the teacher's labels at the states they visit, the pairs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from modules_hw.design import Design
from policy.bc import BCData, bc_pairs
from policy.dagger import (
    DaggerData,
    applied_labels,
    dagger_pairs,
    label_states,
    load_dagger,
    load_dagger_dir,
    save_dagger,
    student_runs,
    with_dagger_pairs,
)
from policy.goals import DEFAULT_LIMITS, velocity_to_displacement
from policy.mbrl_config import BCConfig
from policy.policy_net import PolicyLayout
from policy.trajdata import TrajData, save_trajdata

CAR = Design.from_name("wnwwnw")


def _drive(module_states: list[np.ndarray], goal: np.ndarray) -> np.ndarray:
    return np.full(CAR.num_joints, float(np.sign(goal[0])))  # every joint at full speed, the goal's way


@pytest.fixture(scope="module")
def car_runs() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    goals = np.array([[0.2, 0.0, 0.0], [-0.2, 0.0, 0.0]])
    return (*student_runs(CAR, _drive, goals, 8), goals)


def test_student_runs_record_the_states_reached_and_the_actions_applied(car_runs) -> None:  # type: ignore[no-untyped-def]
    states, actions, upright, goals = car_runs
    assert states.shape[:2] == (2, 9) and actions.shape == (2, 8, CAR.num_joints) and upright.all()
    np.testing.assert_array_equal(actions[0], 1.0)
    np.testing.assert_array_equal(actions[1], -1.0)
    np.testing.assert_allclose(states[1, 0], states[0, 0])  # both from the same settled rest pose
    assert np.isfinite(states).all() and np.abs(states[:, -1, 6:12]).max() > 1e-2  # it got going


def test_labels_are_the_first_planned_action_from_every_kth_upright_state(car_runs) -> None:  # type: ignore[no-untyped-def]
    states, actions, upright, goals = car_runs
    upright = upright.copy()
    upright[1, 4:] = False  # run 1 "flipped" in step 4: states 5.. are not labelled
    calls: list[dict[str, torch.Tensor]] = []
    a = CAR.num_joints

    def plan(x0, g, seeds, u_prev, iterations, t0):  # type: ignore[no-untyped-def]
        calls.append({"x0": x0, "g": g, "u_prev": u_prev, "t0": t0, "iterations": torch.tensor(iterations)})
        first = torch.tanh(x0[:, :a]) * 0.5  # a label that depends on the start state
        return torch.stack([first] + [seeds[k] for k in range(1, len(seeds))]), x0.new_zeros(len(x0))

    def seed_fn(x0, g):  # type: ignore[no-untyped-def]
        return torch.zeros(5, len(x0), a)

    labels, zero_wins = label_states(states, actions, upright, goals, plan, seed_fn, iterations=3, every=3,
                                     horizon=5, chunk=4)
    assert zero_wins == 0
    labelled = np.isfinite(labels).all(-1)
    expect = np.zeros_like(labelled)
    expect[0, [1, 4, 7]] = True
    expect[1, [1, 4]] = True  # state 7 of run 1 came after the flip
    np.testing.assert_array_equal(labelled, expect)
    np.testing.assert_allclose(labels[0, 4], 0.5 * np.tanh(states[0, 4, :a]), atol=1e-6)
    assert [len(c["x0"]) for c in calls] == [4, 1]  # five states in batches of at most four
    t0 = torch.cat([c["t0"] for c in calls]).numpy()
    np.testing.assert_allclose(t0, np.array([1, 4, 7, 1, 4]) * DEFAULT_LIMITS.dt, rtol=1e-6)
    u_prev = torch.cat([c["u_prev"] for c in calls]).numpy()
    np.testing.assert_allclose(u_prev, actions[[0, 0, 0, 1, 1], [0, 3, 6, 0, 3]])  # the student's last action
    g = torch.cat([c["g"] for c in calls]).numpy()
    np.testing.assert_allclose(g, velocity_to_displacement(goals, DEFAULT_LIMITS)[[0, 0, 0, 1, 1]], rtol=1e-6)
    assert all(int(c["iterations"]) == 3 for c in calls)


def test_zero_seeds_plan_every_state_twice_and_keep_the_cheaper_plan(car_runs) -> None:  # type: ignore[no-untyped-def]
    states, actions, upright, goals = car_runs
    a = CAR.num_joints
    seeds_seen: list[float] = []

    def plan(x0, g, seeds, u_prev, iterations, t0):  # type: ignore[no-untyped-def]
        seeds_seen.append(float(seeds.abs().max()))
        from_zeros = float(seeds.abs().max()) == 0.0
        # a zero-seeded plan is cheaper on states whose first entry is above the threshold, dearer elsewhere
        cost = torch.where(x0[:, 0] > threshold, 0.0, 1.0) if from_zeros else torch.full((len(x0),), 0.5)
        return seeds.clone(), cost

    def seed_fn(x0, g):  # type: ignore[no-untyped-def]
        return torch.full((5, len(x0), a), 0.7)

    picked = states[:, 1:8:2, 0]
    threshold = float(np.median(picked))
    labels, zero_wins = label_states(states, actions, upright, goals, plan, seed_fn, iterations=3, every=2,
                                     horizon=5, zero_seeds=True)
    assert seeds_seen == pytest.approx([0.7, 0.0])  # each batch planned from the student's seeds, then from zeros
    labelled = np.isfinite(labels).all(-1)
    first = states[:, :-1, 0]  # the state each label was planned from
    expect_zero = labelled & (first > threshold)
    np.testing.assert_allclose(labels[expect_zero], 0.0)
    np.testing.assert_allclose(labels[labelled & ~expect_zero], 0.7, rtol=1e-6)
    assert zero_wins == int(expect_zero.sum()) > 0 and zero_wins < int(labelled.sum())
    # for verify_labels, both plans kept per state, the student-seeded one first, whichever the model preferred
    both = np.full((*actions.shape[:2], 2, 3, a), np.nan)
    label_states(states, actions, upright, goals, plan, seed_fn, iterations=3, every=2, horizon=5,
                 zero_seeds=True, plans=both)
    np.testing.assert_allclose(both[labelled][:, 0], 0.7, rtol=1e-6)
    np.testing.assert_allclose(both[labelled][:, 1], 0.0)
    assert np.isnan(both[~labelled]).all()
    seeds_seen.clear()
    with pytest.raises(ValueError, match="zero_seeds"):
        label_states(states, actions, upright, goals, plan, seed_fn, iterations=3, every=2, horizon=5, plans=both)
    assert seeds_seen == []  # refused before any planning


def _data(car_runs, every: int = 2) -> DaggerData:  # type: ignore[no-untyped-def]
    states, actions, upright, goals = car_runs
    labels = np.full(actions.shape, np.nan)
    labels[:, ::every] = np.linspace(-0.9, 0.9, CAR.num_joints)
    return DaggerData(CAR, states, actions, labels, upright, goals)


def test_pairs_take_the_observation_one_step_before_the_label_and_no_torque(car_runs) -> None:  # type: ignore[no-untyped-def]
    data = _data(car_runs)
    cfg = BCConfig()
    pairs = dagger_pairs(data, cfg)
    assert len(pairs) == 2 * 3  # labels at t = 2, 4, 6 (t = 0 has no observation before it)
    layout = PolicyLayout.of(CAR)
    goal = velocity_to_displacement(data.goals, DEFAULT_LIMITS)
    expect = layout.inputs(data.states[0, 1], goal[0])
    np.testing.assert_allclose(pairs.inputs[0].numpy(), expect, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pairs.u[0].numpy(), data.labels[0, 2], rtol=1e-6)
    assert float(pairs.tau_mask.sum()) == 0.0  # velocity labels only
    # the same convention as the MPC pairs: a run whose "executed actions" are the labels gives the same pairs
    traj = TrajData(CAR, data.states, np.nan_to_num(data.labels), np.zeros_like(data.actions),
                    data.labelled & data.upright, data.goals)
    mpc = bc_pairs(traj, cfg)
    np.testing.assert_allclose(mpc.inputs.numpy(), pairs.inputs.numpy(), atol=1e-6)
    np.testing.assert_allclose(mpc.u.numpy(), pairs.u.numpy(), atol=1e-6)


def test_files_round_trip_and_other_files_are_refused_by_name(car_runs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    data = _data(car_runs)
    back = load_dagger(save_dagger(data, tmp_path / "wnwwnw.npz"))
    assert back.design.label() == "wnwwnw"
    np.testing.assert_allclose(back.labels, data.labels, atol=1e-6)
    np.testing.assert_array_equal(back.labelled, data.labelled)
    np.testing.assert_allclose(back.disagreement(), data.disagreement(), atol=1e-6)
    traj = TrajData(CAR, data.states, data.actions, data.actions, data.upright, data.goals)
    save_trajdata(traj, tmp_path / "mpc" / "wnwwnw.npz")
    with pytest.raises(ValueError, match="not a DAgger label file of format robotd-dagger"):
        load_dagger(tmp_path / "mpc" / "wnwwnw.npz")
    (tmp_path / "cut.npz").write_bytes((tmp_path / "wnwwnw.npz").read_bytes()[:200])  # a file cut short
    with pytest.raises(ValueError, match="cut.npz: not a readable DAgger label file"):
        load_dagger(tmp_path / "cut.npz")
    with pytest.raises(FileNotFoundError, match="no DAgger labels for lnllnl"):
        load_dagger_dir(tmp_path, ["wnwwnw", "lnllnl"])


def test_merged_pairs_append_each_design_s_labels_repeat_times(car_runs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    data = _data(car_runs)
    save_dagger(data, tmp_path / "wnwwnw.npz")
    cfg = BCConfig()
    mpc = BCData(CAR, torch.zeros(5, PolicyLayout.of(CAR).in_dim), torch.zeros(5, CAR.num_joints),
                 torch.ones(5, CAR.num_joints), torch.ones(5, CAR.num_joints), torch.ones(PolicyLayout.of(CAR).in_dim))
    merged = with_dagger_pairs([mpc], [tmp_path], cfg, repeat=3)[0]
    assert len(merged) == 5 + 3 * 6
    assert float(merged.tau_mask[:5].sum()) == 5 * CAR.num_joints and float(merged.tau_mask[5:].sum()) == 0
    np.testing.assert_allclose(merged.u[5:11].numpy(), merged.u[11:17].numpy())
    with pytest.raises(ValueError, match="repeat must be at least 1"):
        with_dagger_pairs([mpc], [tmp_path], cfg, repeat=0)
    # a directory holding another design's labels alone adds nothing to this one; one with none is refused
    other = BCData(Design.from_name("llllll"), torch.zeros(4, PolicyLayout.of(Design.from_name("llllll")).in_dim),
                   torch.zeros(4, 18), torch.ones(4, 18), torch.ones(4, 18),
                   torch.ones(PolicyLayout.of(Design.from_name("llllll")).in_dim))
    both = with_dagger_pairs([mpc, other], [tmp_path], cfg)
    assert [len(x) for x in both] == [5 + 6, 4]
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty: no DAgger labels for any of wnwwnw, llllll"):
        with_dagger_pairs([mpc, other], [tmp_path, tmp_path / "empty"], cfg)


def test_a_snapshot_restores_the_world_and_the_clock() -> None:
    from sim_backend.env import ModularEnv

    with ModularEnv(CAR) as env:
        env.reset(seed=0)
        for _ in range(3):
            env.step(np.full(CAR.num_joints, 0.5))
        before, snap = env.flat_state().copy(), env.snapshot()
        for _ in range(5):
            env.step(np.ones(CAR.num_joints))
        assert np.abs(env.flat_state() - before).max() > 1e-2 and env.time == pytest.approx(8 * env.dt)
        states = env.restore(snap)
        np.testing.assert_array_equal(np.concatenate(states), before)
        assert env.time == pytest.approx(3 * env.dt)
        env.forget(snap)


def test_verify_keeps_a_label_only_where_the_teachers_plan_does_better_in_pybullet() -> None:
    """The student stands still; at each labelled state the "teacher" plans every joint at full speed one way
    or the other, which turns the car on the spot. Turning the goal's way beats standing still, turning the
    other way loses and the student's own action stays."""
    from policy.dagger import verify_labels

    goals = np.array([[0.0, 0.0, 1.5], [0.0, 0.0, -1.5]])  # rad/s: about the turn rate of full speed
    states, actions, upright = student_runs(CAR, lambda s, g: np.zeros(CAR.num_joints), goals, 12)
    k, a = 4, CAR.num_joints
    labels = np.full(actions.shape, np.nan)
    plans = np.full((2, 12, k, a), np.nan)
    ts = [1, 5, 9, 11]  # the last label's plan runs one step only (the run ends)
    for b in range(2):
        for j, t in enumerate(ts):
            way = 1.0 if j % 2 == 0 else -1.0  # alternately full speed one way and the other
            plans[b, t] = way
            labels[b, t] = way
    # which way the car turns with every joint at +1, measured here rather than assumed
    with_plus = student_runs(CAR, lambda s, g: np.ones(a), goals[:1], 6)[0][0]
    forward = float(np.sign(with_plus[-1, 5] - with_plus[0, 5]))
    assert forward != 0
    out, won = verify_labels(CAR, actions, labels, plans, goals)
    for b in range(2):
        for j, t in enumerate(ts):
            toward = (1.0 if j % 2 == 0 else -1.0) * forward == np.sign(goals[b, 2])
            assert won[b, t] == toward, (b, t)
            np.testing.assert_array_equal(out[b, t], labels[b, t] if toward else actions[b, t])
    assert won.sum() == 4 and np.isnan(out[np.isnan(labels)]).all()  # nothing else labelled
    # two candidate plans per state (as with zero seeds): full speed one way and the other; the simulator
    # picks the one that turns toward the goal, whatever order they come in
    both = np.full((2, 12, 2, k, a), np.nan)
    for j, t in enumerate(ts):
        way = 1.0 if j % 2 == 0 else -1.0
        both[:, t, 0], both[:, t, 1] = way, -way
    out2, winner = verify_labels(CAR, actions, labels, both, goals)
    for b in range(2):
        for j, t in enumerate(ts):
            way = 1.0 if j % 2 == 0 else -1.0
            pick = 1 if way * forward == np.sign(goals[b, 2]) else 2
            assert winner[b, t] == pick, (b, t)
            np.testing.assert_array_equal(out2[b, t], both[b, t, pick - 1, 0])
    assert (winner > 0).sum() == 8 and np.isnan(out2[np.isnan(labels)]).all()


def test_labels_alone_make_the_cloning_pairs_of_every_design(car_runs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from policy.dagger import labels_only_pairs

    data = _data(car_runs)
    for k in (1, 2):
        save_dagger(data, tmp_path / f"d{k}" / "wnwwnw.npz")
    alone = dagger_pairs(data, BCConfig())
    (pairs,) = labels_only_pairs([CAR], [tmp_path / "d1", tmp_path / "d2"], BCConfig())
    assert len(pairs.u) == 2 * len(alone.u) > 0 and float(pairs.tau_mask.sum()) == 0.0  # no torque labels
    torch.testing.assert_close(pairs.inputs, torch.cat([alone.inputs, alone.inputs]))
    torch.testing.assert_close(pairs.u, torch.cat([alone.u, alone.u]))
    # a directory may hold more labels of some designs alone; a design with none anywhere is refused by name
    (again,) = labels_only_pairs([CAR], [tmp_path / "d1", tmp_path / "d2", tmp_path / "d1" / "none"], BCConfig())
    assert len(again.u) == len(pairs.u)
    with pytest.raises(ValueError, match=r"no DAgger labels of lnllnl in .*d1"):
        labels_only_pairs([CAR, Design.from_name("lnllnl")], [tmp_path / "d1"], BCConfig())
    with pytest.raises(ValueError, match="no DAgger labels of wnwwnw in no directory"):
        labels_only_pairs([CAR], [], BCConfig())


def test_search_plans_hold_one_offset_per_candidate_over_the_window() -> None:
    from policy.dagger import search_plans

    n, steps, a, c, k = 3, 12, 4, 5, 4
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.5, 0.5, (n, steps, a))
    actions[0, :, 0] = 0.95  # near the limit: the offsets are clipped there
    upright = np.ones((n, steps), bool)
    upright[2, 4:] = False  # run 2 flipped at step 4: nothing labelled after it
    labels, plans = search_plans(actions, upright, 2, k, c, 0.2, np.random.default_rng(1))
    assert plans.shape == (n, steps, c, k, a)
    picked = np.isfinite(labels).all(-1)
    expect = np.zeros((n, steps), bool)
    expect[:, 1::2] = True
    expect[2, 5:] = False  # state t needs step t - 1 to have ended upright
    np.testing.assert_array_equal(picked, expect)
    np.testing.assert_array_equal(labels[picked], actions[picked])  # the student's own action until checked
    assert np.isnan(plans[~picked]).all()
    for b, t in zip(*np.nonzero(picked), strict=True):
        m = min(k, steps - t)
        assert np.isnan(plans[b, t, :, m:]).all() and np.isfinite(plans[b, t, :, :m]).all()  # ends with the run
        offset = plans[b, t, :, :m] - actions[b, None, t:t + m]
        free = np.abs(plans[b, t, :, :m]) < 1  # where not clipped the offset is the same at every step
        held = np.where(free, offset, np.nan)
        np.testing.assert_allclose(np.nanmax(held, 1), np.nanmin(held, 1), atol=1e-12)
    assert np.abs(plans[np.isfinite(plans)]).max() <= 1.0
    offsets = (plans[:, :, :, 0] - actions[:, :, None])[picked][..., 1:]  # joint 0 of run 0 is clipped
    assert 0.15 < offsets.std() < 0.25
    with pytest.raises(ValueError, match="std > 0"):
        search_plans(actions, upright, 2, k, c, 0.0, rng)


def test_search_labels_a_standing_student_with_actions_that_turn_it_the_goals_way() -> None:
    """The student stands still while the goal is to turn; the best of eight perturbations of standing still,
    each run in PyBullet, gives the label where it turns the car closer to the goal than standing does."""
    from policy.dagger import search_plans, verify_labels

    goals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    states, actions, upright = student_runs(CAR, lambda s, g: np.zeros(CAR.num_joints), goals, 10)
    labels, plans = search_plans(actions, upright, 3, 10, 8, 0.5, np.random.default_rng(0))
    out, winner = verify_labels(CAR, actions, labels, plans, goals)
    picked = np.isfinite(labels).all(-1)
    assert picked.sum() == 6 and (winner[picked] > 0).mean() > 0.5  # standing still is rarely the best of eight
    with_plus = student_runs(CAR, lambda s, g: np.ones(CAR.num_joints), goals[:1], 6)[0][0]
    turn = float(np.sign(with_plus[-1, 5] - with_plus[0, 5]))  # the way every joint at +1 turns it
    assert turn != 0
    for b in range(2):
        won = winner[b] > 0
        np.testing.assert_array_equal(out[b, won], plans[b, won, winner[b, won] - 1, 0])
        np.testing.assert_array_equal(out[b, ~won & picked[b]], 0.0)
        # the winning offsets lean toward the joints' turn of the goal's way
        assert np.sign(out[b, won].mean()) == turn * np.sign(goals[b, 2])


def _search_and_check(actions: np.ndarray, upright: np.ndarray, goals: np.ndarray,
                      **check: Any) -> tuple[np.ndarray, np.ndarray]:
    """Two search candidates at every second state, checked on the car (``check``: verify_labels' keywords),
    which must label every one of them; the search's (labels, plans)."""
    from policy.dagger import search_plans, verify_labels

    labels, plans = search_plans(actions, upright, 2, 4, 2, 0.3, np.random.default_rng(0))
    out, _ = verify_labels(CAR, actions, labels, plans, goals, **check)
    assert np.isfinite(out[:, 1::2]).all()
    return labels, plans


def test_runs_from_perturbed_starts_are_replayed_from_the_same_start_when_checked() -> None:
    from policy.dagger import verify_labels

    goals = np.array([[0.2, 0.0, 0.0]] * 3)
    starts = np.array([-1, 1234, 1234])
    states, actions, upright = student_runs(CAR, _drive, goals, 6, starts=starts)
    np.testing.assert_array_equal(states[1], states[2])  # a seed gives one start
    assert np.abs(states[1, 0, 12:] - states[0, 0, 12:]).max() > 1e-3  # the joints start elsewhere
    labels, plans = _search_and_check(actions, upright, goals, starts=starts, states=states)
    with pytest.raises(ValueError, match="run 1: replaying the student's actions left its recorded states"):
        verify_labels(CAR, actions, labels, plans, goals, states=states)  # replayed from the settled pose
    with pytest.raises(ValueError, match="one seed per run"):
        student_runs(CAR, _drive, goals, 2, starts=np.array([1, 2]))


def test_a_tail_runs_the_student_on_in_every_branch_one_step_late() -> None:
    from policy.dagger import search_plans, verify_labels

    goals = np.array([[0.2, 0.0, 0.0]])
    states, actions, upright = student_runs(CAR, _drive, goals, 6)
    labels, plans = search_plans(actions, upright, 2, 3, 2, 0.3, np.random.default_rng(0))
    seen: list[np.ndarray] = []

    def student(module_states: list[np.ndarray], goal: np.ndarray) -> np.ndarray:
        seen.append(np.concatenate(module_states))
        return _drive(module_states, goal)

    out, _ = verify_labels(CAR, actions, labels, plans, goals, controller=student, tail=4)
    picked = int(np.isfinite(labels).all(-1).sum())
    assert picked == 3 and len(seen) == picked * 3 * 4  # every branch (the student's own and two candidates)
    # the student's own branch from step 1 replays its run: its tail's first action sees the state at step 3,
    # one step before the state it acts in (step 1 + 3 window steps = 4)
    np.testing.assert_allclose(seen[0], states[0, 3], atol=1e-9)
    with pytest.raises(ValueError, match="a tail needs the controller"):
        verify_labels(CAR, actions, labels, plans, goals, tail=2)


def test_runs_with_actuator_gains_drive_another_robot_and_are_checked_on_it() -> None:
    from policy.dagger import DaggerTask, verify_labels

    goals = np.array([[0.2, 0.0, 0.0]] * 2)
    gains = np.ones((2, CAR.num_joints))
    gains[1, 1::2] = [0.5, 0.5, 1.5, 1.5]  # run 1: two drives slow, two fast
    states, actions, upright = student_runs(CAR, _drive, goals, 6, gains=gains)
    np.testing.assert_array_equal(actions[0], actions[1])  # the same commands ...
    assert np.abs(states[1, -1, :6] - states[0, -1, :6]).max() > 1e-2  # ... drive the body elsewhere
    labels, plans = _search_and_check(actions, upright, goals, states=states, gains=gains)
    with pytest.raises(ValueError, match="run 1: replaying the student's actions left its recorded states"):
        verify_labels(CAR, actions, labels, plans, goals, states=states)  # replayed on the nominal robot
    with pytest.raises(ValueError, match="one gain per run and joint"):
        student_runs(CAR, _drive, goals, 2, gains=np.ones((2, 3)))

    def task(jitter: float, seed: int) -> DaggerTask:
        return DaggerTask("wnwwnw", np.zeros((50, 3)), Path("m"), Path("p"), Path("o"), 40, 2, 1, 20, 0.0, None,
                          1, seed=seed, gain_jitter=jitter)

    np.testing.assert_array_equal(task(0.0, 3).gains(8), np.ones((50, 8)))
    g = task(0.25, 3).gains(8)
    assert g.shape == (50, 8) and g.min() >= 0.75 and g.max() <= 1.25 and g.std() > 0.1
    np.testing.assert_array_equal(task(0.25, 3).gains(8), g)  # seeded
    assert not np.array_equal(task(0.25, 4).gains(8), g)


def test_a_teacher_that_drove_labels_its_own_actions_from_step_one_while_upright() -> None:
    actions = np.arange(2 * 5 * 2, dtype=float).reshape(2, 5, 2)
    upright = np.ones((2, 5), bool)
    upright[1, 2:] = False  # run 1 flipped in step 2: the states after it are not labelled
    labels = applied_labels(actions, upright)
    labelled = np.isfinite(labels).all(-1)
    np.testing.assert_array_equal(labelled, [[False, True, True, True, True], [False, True, True, False, False]])
    np.testing.assert_array_equal(labels[labelled], actions[labelled])
    assert np.isnan(labels[~labelled]).all()


def test_student_runs_reset_a_controller_that_has_state_before_each_run() -> None:
    calls: list[str] = []

    class Stateful:
        def reset(self) -> None:
            calls.append("reset")

        def __call__(self, module_states: list[np.ndarray], goal: np.ndarray) -> np.ndarray:
            calls.append("act")
            return np.zeros(CAR.num_joints)

    student_runs(CAR, Stateful(), np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]]), 2)
    assert calls == ["reset", "act", "act"] * 2
