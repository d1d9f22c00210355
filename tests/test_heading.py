"""Heading hold (policy.heading): the arithmetic, the checkpoint setting, the daemon's use, and PyBullet."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_control import RecordingPolicy

from modules_hw.design import Design
from policy.checkpoint import CheckpointError
from policy.heading import HeadingHold
from robotd.backends.fake import FakeBackend
from robotd.control import Controller, ControlSettings, State
from robotd.messages import Goal

DT = 1.0 / 12.0


@pytest.fixture
def policy_ckpt(tmp_path: Path) -> tuple[Any, dict[str, Any]]:
    """A tiny fresh policy checkpoint, loaded: (net, manifest)."""
    from policy.checkpoint import fresh_policy_checkpoint, load_checkpoint
    from policy.gnn import GNNConfig

    path = fresh_policy_checkpoint(tmp_path / "p", config=GNNConfig(internal=16, message=8, lstm_hidden=8, hidden=32))
    return load_checkpoint(path, kind="policy")


def test_the_error_integrates_the_yaw_rate_the_goal_asks_for_minus_the_measured_one() -> None:
    hold = HeadingHold(2.0, max_yaw_rate=1.1)
    goal = np.array([0.2, 0.0, 0.1])
    out = hold(goal, yaw_rate=0.4, dt=DT)  # turning left faster than asked
    assert hold.error == pytest.approx((0.1 - 0.4) * DT)
    np.testing.assert_allclose(out, [0.2, 0.0, 0.1 + 2.0 * (0.1 - 0.4) * DT])
    assert out[2] < goal[2], "a body that turned too far left is asked to turn right"
    np.testing.assert_array_equal(goal, [0.2, 0.0, 0.1])  # the caller's goal is left as it was
    hold(goal, yaw_rate=-0.2, dt=DT)
    assert hold.error == pytest.approx((0.1 - 0.4) * DT + (0.1 + 0.2) * DT)


def test_the_error_and_the_command_are_bounded_and_reset_clears_the_error() -> None:
    hold = HeadingHold(4.0, max_yaw_rate=1.1, max_error=0.5)
    for _ in range(200):
        out = hold(np.zeros(3), yaw_rate=1.0, dt=DT)
    assert hold.error == pytest.approx(-0.5)
    assert out[2] == pytest.approx(-1.1), "the corrected yaw rate stays within the policy's goal limit"
    hold.reset()
    assert hold.error == 0.0
    out = hold(np.zeros(3), yaw_rate=float("nan"), dt=DT)
    assert hold.error == 0.0 and out[2] == 0.0, "a non-finite reading does not enter the error"


def test_a_new_goal_starts_the_hold_afresh_and_a_trembling_one_does_not() -> None:
    """A turn the robot could not make is not made up for once the goal has moved on."""
    hold = HeadingHold(4.0, max_yaw_rate=1.1, max_speed=0.314, new_goal=0.1)
    turn = np.array([0.0, 0.0, 0.8])
    for _ in range(12):
        hold(turn, yaw_rate=0.4, dt=DT)  # turning slower than asked
    assert hold.error == pytest.approx(12 * 0.4 * DT)
    hold(turn + [0.02, 0.0, 0.05], yaw_rate=0.4, dt=DT)  # within 10 % of the limits: the same command
    assert hold.error == pytest.approx(12 * 0.4 * DT + (0.85 - 0.4) * DT)
    out = hold(np.array([-0.2, 0.0, 0.0]), yaw_rate=0.4, dt=DT)  # the operator now asks to back up
    assert hold.error == pytest.approx(-0.4 * DT), "counted afresh for the new goal"
    assert out[2] == pytest.approx(4.0 * -0.4 * DT)
    np.testing.assert_array_equal(hold.held, [-0.2, 0.0, 0.0])


def test_the_turn_cap_never_asks_for_a_faster_turn_than_the_cap_or_the_goal() -> None:
    capped = HeadingHold(4.0, max_yaw_rate=1.1, turn_cap=0.85)
    for _ in range(40):
        out = capped(np.array([0.0, 0.0, -0.825]), yaw_rate=-0.6, dt=DT)  # under-turning
    assert out[2] == pytest.approx(-0.85), "more turn, up to the cap"
    fast = HeadingHold(4.0, max_yaw_rate=1.1, turn_cap=0.85)
    for _ in range(40):
        out = fast(np.array([0.0, 0.0, 1.0]), yaw_rate=0.6, dt=DT)
    assert out[2] == pytest.approx(1.0), "a goal beyond the cap is never made faster"
    fast.reset()
    assert fast(np.array([0.0, 0.0, 1.0]), yaw_rate=1.5, dt=DT)[2] < 1.0, "but it may be slowed"
    free = HeadingHold(4.0, max_yaw_rate=1.1)
    for _ in range(40):
        out = free(np.array([0.0, 0.0, -0.825]), yaw_rate=-0.6, dt=DT)
    assert out[2] == pytest.approx(-1.1), "without a cap, up to the goal limit"
    with pytest.raises(ValueError, match="turn_cap"):
        HeadingHold(4.0, max_yaw_rate=1.1, turn_cap=-0.1)


def test_gain_zero_passes_goals_through_and_bad_settings_are_refused() -> None:
    hold = HeadingHold(0.0, max_yaw_rate=1.1)
    np.testing.assert_array_equal(hold(np.array([0.1, 0.2, 0.3]), yaw_rate=1.0, dt=DT), [0.1, 0.2, 0.3])
    for bad in ({"gain": -1.0}, {"gain": float("nan")}, {"max_error": float("inf")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            HeadingHold(**{"gain": 1.0, "max_yaw_rate": 1.1, **bad})


def test_a_checkpoint_sets_the_gain_an_override_replaces_it_and_a_bad_one_is_refused(
        policy_ckpt: tuple[Any, dict[str, Any]]) -> None:
    from policy.runtime import PolicyRunner

    net, manifest = policy_ckpt
    assert PolicyRunner(net, manifest).heading_hold == 0.0 and PolicyRunner(net, manifest).new_heading_hold() is None
    held = {**manifest, "inference": {"mirror_average": False, "heading_hold": 2}}
    runner = PolicyRunner(net, held)
    hold = runner.new_heading_hold()
    assert runner.heading_hold == 2.0 and hold is not None and hold.gain == 2.0
    assert hold.max_yaw_rate == runner.limits.max_yaw_rate
    assert PolicyRunner(net, held, heading_hold=0.0).new_heading_hold() is None
    assert runner.for_design(Design.from_name("wnwwnw")).heading_hold == 2.0, "a bound runner keeps the setting"
    for bad in (-1.0, "2", True, float("nan")):
        with pytest.raises(CheckpointError, match="heading_hold"):
            PolicyRunner(net, {**manifest, "inference": {"heading_hold": bad}})
    capped = PolicyRunner(net, {**manifest, "inference": {"heading_hold": 4.0, "heading_turn_cap": 0.85}})
    assert capped.heading_turn_cap == 0.85 and capped.new_heading_hold().turn_cap == 0.85  # type: ignore[union-attr]
    for bad in (-0.5, "0.8", float("inf")):
        with pytest.raises(CheckpointError, match="heading_turn_cap"):
            PolicyRunner(net, {**manifest, "inference": {"heading_hold": 4.0, "heading_turn_cap": bad}})


def test_a_turn_cap_limited_to_designs_with_enough_legs(policy_ckpt: tuple[Any, dict[str, Any]]) -> None:
    """inference.heading_turn_cap_min_legs: the cap holds on designs with that many legs or more, not on others;
    it needs a cap to limit, and a bad count is refused by name."""
    from policy.runtime import PolicyRunner

    net, manifest = policy_ckpt
    inference = {"heading_hold": 4.0, "heading_turn_cap": 0.85, "heading_turn_cap_min_legs": 4}
    runner = PolicyRunner(net, {**manifest, "inference": inference})
    caps = {name: runner.turn_cap_for(Design.from_name(name)) for name in ("llllll", "lnllnl", "lnwwnl", "wnwwnw")}
    assert caps == {"llllll": 0.85, "lnllnl": 0.85, "lnwwnl": None, "wnwwnw": None}
    for name, cap in caps.items():
        hold = runner.for_design(Design.from_name(name)).new_heading_hold()
        assert hold is not None and hold.turn_cap == cap, name
    assert runner.new_heading_hold().turn_cap is None, "unbound: no design to count legs on"  # type: ignore[union-attr]
    everywhere = PolicyRunner(net, {**manifest, "inference": {"heading_hold": 4.0, "heading_turn_cap": 0.85}})
    assert everywhere.heading_turn_cap_min_legs == 0 and everywhere.turn_cap_for(Design.from_name("wnwwnw")) == 0.85
    for bad in (-1, 2.5, "4", True):
        with pytest.raises(CheckpointError, match="heading_turn_cap_min_legs"):
            PolicyRunner(net, {**manifest, "inference": {**inference, "heading_turn_cap_min_legs": bad}})
    with pytest.raises(CheckpointError, match="no 'inference.heading_turn_cap'"):
        PolicyRunner(net, {**manifest, "inference": {"heading_hold": 4.0, "heading_turn_cap_min_legs": 4}})


def test_inference_overrides_set_and_remove_the_turn_cap(policy_ckpt: tuple[Any, dict[str, Any]]) -> None:
    from policy.runtime import PolicyRunner

    net, manifest = policy_ckpt
    capped = {**manifest, "inference": {"heading_hold": 4.0, "heading_turn_cap": 0.85, "heading_turn_cap_min_legs": 4}}
    hexapod, car = Design.from_name("llllll"), Design.from_name("wnwwnw")
    off = PolicyRunner(net, capped, inference={"heading_turn_cap": None, "heading_turn_cap_min_legs": None})
    assert off.turn_cap_for(hexapod) is None and "heading_turn_cap" not in off.manifest["inference"]
    everywhere = PolicyRunner(net, capped, inference={"heading_turn_cap_min_legs": None})
    assert everywhere.turn_cap_for(car) == 0.85
    tighter = PolicyRunner(net, capped, inference={"heading_turn_cap": 0.6})
    assert (tighter.turn_cap_for(hexapod), tighter.turn_cap_for(car)) == (0.6, None)
    assert tighter.for_design(hexapod).new_heading_hold().turn_cap == 0.6, "a bound runner keeps them"  # type: ignore[union-attr]
    with pytest.raises(CheckpointError, match="no 'inference.heading_turn_cap'"):
        PolicyRunner(net, capped, inference={"heading_turn_cap": None})


@pytest.mark.slow
def test_eval_turn_cap_options_hold_on_the_designs_they_say(tmp_path: Path) -> None:
    """robotd eval's turn-cap options reach the runs: a cap on designs with four or more legs leaves the car
    exactly as without a cap, and changes the hexapod; bad options are refused before any simulation."""
    import subprocess
    import sys

    from policy.checkpoint import fresh_policy_checkpoint
    from policy.evaluate import EvalSettings, evaluate_designs
    from policy.gnn import GNNConfig
    from policy.mbrl import CheckpointPolicy

    src = fresh_policy_checkpoint(tmp_path / "p", config=GNNConfig(internal=16, message=8, lstm_hidden=8, hidden=32))
    settings = EvalSettings(windows=2)

    def per_goal(name: str, **inference: Any) -> tuple[float, ...]:
        return evaluate_designs([name], CheckpointPolicy(src, heading_hold=4.0, inference=inference), settings, 1,
                                False)[0].per_goal

    legs4 = {"heading_turn_cap": 0.0, "heading_turn_cap_min_legs": 4}
    assert per_goal("wnwwnw", **legs4) == per_goal("wnwwnw"), "no cap on a design without legs"
    assert per_goal("llllll", **legs4) != per_goal("llllll"), "the cap on the hexapod"
    for extra, message in ((["--heading-turn-cap", "-1"], "--heading-turn-cap must be a yaw rate >= 0"),
                           (["--no-heading-turn-cap", "--heading-turn-cap-min-legs", "2"], "not with --no-heading"),
                           (["--heading-turn-cap-min-legs", "4"], "there is no 'inference.heading_turn_cap'")):
        proc = subprocess.run([sys.executable, "-m", "robotd.cli", "eval", "--policy", str(src), *extra],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and message in proc.stderr, (extra, proc.stderr)


def test_export_with_a_heading_hold_stores_both_evaluations(tmp_path: Path) -> None:
    """policy.export --heading-hold K: the manifest's evaluation is the policy with the hold (as it will run),
    and evaluation_policy_alone is the paper's figure, the policy alone."""
    from policy.checkpoint import fresh_policy_checkpoint, read_manifest
    from policy.evaluate import EvalSettings, evaluate_designs
    from policy.export import main
    from policy.gnn import GNNConfig
    from policy.mbrl import CheckpointPolicy

    src = fresh_policy_checkpoint(tmp_path / "p", config=GNNConfig(internal=16, message=8, lstm_hidden=8, hidden=32))
    out = tmp_path / "out"
    assert main(["--policy", str(src), "--out", str(out), "--heading-hold", "2", "--heading-turn-cap", "0.85",
                 "--designs", "lnwwnl", "--workers", "1", "--quiet"]) == 0
    manifest = read_manifest(out, kind="policy")
    assert manifest["inference"] == {"mirror_average": False, "heading_hold": 2.0, "heading_turn_cap": 0.85}
    held = evaluate_designs(["lnwwnl"], CheckpointPolicy(out), EvalSettings(), 1, False)[0]
    alone = evaluate_designs(["lnwwnl"], CheckpointPolicy(out, heading_hold=0.0), EvalSettings(), 1, False)[0]
    assert manifest["evaluation"]["designs"]["lnwwnl"]["mean"] == pytest.approx(held.mean, abs=1e-9)
    assert manifest["evaluation_policy_alone"]["means"]["train"] == pytest.approx(alone.mean, abs=1e-9)
    assert held.mean != pytest.approx(alone.mean, abs=1e-6)
    assert manifest["evaluation_policy_alone"]["command"].endswith("--heading-hold 0")
    legs = tmp_path / "legs"
    assert main(["--policy", str(out), "--out", str(legs), "--heading-hold", "2", "--heading-turn-cap", "0.85",
                 "--heading-turn-cap-min-legs", "4", "--designs", "lnwwnl", "--workers", "1", "--quiet"]) == 0
    assert read_manifest(legs, kind="policy")["inference"]["heading_turn_cap_min_legs"] == 4
    plain = tmp_path / "plain"
    assert main(["--policy", str(legs), "--out", str(plain), "--heading-hold", "2", "--designs", "lnwwnl",
                 "--workers", "1", "--quiet"]) == 0
    assert "heading_turn_cap_min_legs" not in read_manifest(plain, kind="policy")["inference"], \
        "an export without a cap drops the condition of the source's"


def _root_goal_yaw(policy: RecordingPolicy) -> list[float]:
    """The goal's dyaw the policy saw at each call (the body's input is the 8-long one)."""
    return [float(next(x for x in inputs if x.shape == (8,))[7]) for inputs in policy.inputs]


def _drive(settings: ControlSettings, ticks: int, source_gain: float | None = None) -> tuple[Controller, list[float]]:
    backend, policy = FakeBackend(body_rate=0.3), RecordingPolicy()  # the body turns left while active
    if source_gain is not None:
        policy.heading_hold = source_gain  # type: ignore[attr-defined]
    ctl = Controller(backend, policy, settings, clock=lambda: 0.0)
    ctl.set_design(Design.from_name("lnwwnl"))
    ctl.tick()
    for _ in range(ticks):
        ctl.set_goal(Goal(vx=0.1, enable=True))
        ctl.tick()
    assert ctl.state == State.ACTIVE
    return ctl, _root_goal_yaw(policy)


def test_the_daemon_turns_a_drifting_body_back_and_starts_afresh_after_a_pause() -> None:
    _, alone = _drive(ControlSettings(heading_hold=0.0), 30, source_gain=2.0)
    assert alone == [0.0] * len(alone), "gain 0 in the settings: the policy gets the goal as given"
    _, from_source = _drive(ControlSettings(), 30, source_gain=2.0)
    ctl, held = _drive(ControlSettings(heading_hold=2.0), 30)
    assert held == from_source, "without a setting the checkpoint's gain is used"
    assert all(b <= a for a, b in zip(held, held[1:], strict=False)) and held[-1] < -0.5, \
        "the yaw the policy is asked for goes ever further right while the body keeps turning left"
    assert ctl.heading_hold is not None and ctl.heading_hold.error == pytest.approx(-0.5)
    ctl.set_goal(Goal(vx=0.1, enable=False))
    ctl.tick()
    assert ctl.heading_hold.error == 0.0, "a tick without a valid goal forgets the error"
    ctl.set_goal(Goal(vx=0.1, enable=True))
    ctl.tick()
    assert ctl.state == State.ACTIVE and ctl.heading_hold.error == pytest.approx(-0.3 * DT), "driving again"


def test_the_daemon_takes_the_turn_cap_from_the_checkpoint_unless_the_config_sets_one() -> None:
    policy = RecordingPolicy()
    policy.heading_hold, policy.heading_turn_cap = 4.0, 0.85  # type: ignore[attr-defined]
    ctl = Controller(FakeBackend(), policy, ControlSettings(heading_hold=2.0), clock=lambda: 0.0)
    assert ctl.heading_hold is not None and (ctl.heading_hold.gain, ctl.heading_hold.turn_cap) == (2.0, 0.85)
    assert Controller(FakeBackend(), RecordingPolicy(), clock=lambda: 0.0).heading_hold is None, "no hold asked"
    mine = Controller(FakeBackend(), policy, ControlSettings(heading_turn_cap=0.5), clock=lambda: 0.0)
    assert mine.heading_hold is not None and (mine.heading_hold.gain, mine.heading_hold.turn_cap) == (4.0, 0.5)
    capped = Controller(FakeBackend(), RecordingPolicy(), ControlSettings(heading_hold=4.0, heading_turn_cap=0.85),
                        clock=lambda: 0.0)
    assert capped.heading_hold is not None and capped.heading_hold.turn_cap == 0.85, "a cap the checkpoint has not"


def test_the_daemon_sets_the_turn_cap_for_each_design_it_discovers(
        policy_ckpt: tuple[Any, dict[str, Any]]) -> None:
    """A checkpoint whose cap holds on designs with four or more legs: the daemon's hold has it on the hexapod,
    not on the car it is replugged into, and back on the hexapod; a cap in the config holds on every design."""
    from policy.runtime import PolicyRunner
    from robotd.policy_source import RunnerPolicySource

    net, manifest = policy_ckpt
    inference = {"heading_hold": 4.0, "heading_turn_cap": 0.85, "heading_turn_cap_min_legs": 4}
    source = RunnerPolicySource(PolicyRunner(net, {**manifest, "inference": inference}), "test policy")
    ctl = Controller(FakeBackend(), source, clock=lambda: 0.0)
    seen = []
    for name in ("llllll", "wnwwnw", "lnllnl"):
        ctl.set_design(Design.from_name(name))
        assert ctl.heading_hold is not None
        seen.append(ctl.heading_hold.turn_cap)
    assert seen == [0.85, None, 0.85]
    assert ControlSettings().heading_turn_cap_described(source) == ", turn cap 0.85 rad/s on designs with 4 or more legs"
    mine = Controller(FakeBackend(), source, ControlSettings(heading_turn_cap=0.6), clock=lambda: 0.0)
    mine.set_design(Design.from_name("wnwwnw"))
    assert mine.heading_hold is not None and mine.heading_hold.turn_cap == 0.6
    assert ControlSettings(heading_turn_cap=0.6).heading_turn_cap_described(source) == ", turn cap 0.6 rad/s"


def test_control_settings_refuse_a_bad_gain() -> None:
    for bad in (-0.5, float("inf"), True):
        with pytest.raises(ValueError, match="heading_hold"):
            ControlSettings(heading_hold=bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="heading_turn_cap"):
            ControlSettings(heading_turn_cap=bad)  # type: ignore[arg-type]


@pytest.mark.slow
def test_in_pybullet_the_hold_keeps_a_lopsided_design_straight() -> None:
    """lwlwlw (legs and wheels alternating, never trained on) told to go forward: the shipped policy alone
    spins it round; with the hold it keeps its heading and gets further forward."""
    from policy.evaluate import runner_controller
    from policy.goals import test_goal_velocities
    from policy.runtime import PolicyRunner
    from robotd.policy_source import SHIPPED_POLICY, RunnerPolicySource, training_world
    from sim_backend.env import ModularEnv

    design = Design.from_name("lwlwlw")
    sim = training_world(RunnerPolicySource.load(SHIPPED_POLICY))
    goal = test_goal_velocities()[0]
    turned, forward = {}, {}
    for gain in (0.0, 2.0):
        control = runner_controller(PolicyRunner.from_checkpoint(SHIPPED_POLICY, design, heading_hold=gain))
        with ModularEnv(design, config=sim) as env:
            control.reset()
            states = observed = env.reset(seed=0)
            start = env.base_state()
            for _ in range(40):
                result = env.step(control(observed, goal))
                observed, states = states, result.states  # one step of latency, as in the evaluation
            end = env.base_state()
        turned[gain] = abs(float(np.angle(np.exp(1j * (end[5] - start[5])))))
        forward[gain] = float(end[0] - start[0])
    assert turned[2.0] < 0.25 * turned[0.0], turned
    assert forward[2.0] > forward[0.0] + 0.1, forward
