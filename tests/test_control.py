"""The control loop and state machine, stepped deterministically on the fake backend."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from modules_hw.design import Design
from policy.goals import GoalLimits
from robotd.backends.fake import FakeBackend
from robotd.control import Controller, ControlSettings, State
from robotd.messages import Goal
from robotd.policy_source import CheckpointError, DesignPolicy


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class RecordingPolicy:
    """Outputs ``value`` for every joint output; records the inputs it was given."""

    def __init__(self, value: float = 0.5, refuse: str | None = None) -> None:
        self.value, self.refuse = value, refuse
        self.inputs: list[list[np.ndarray]] = []
        self.built: list[str] = []

    @property
    def dt(self) -> float:
        return 1.0 / 12.0

    @property
    def limits(self) -> GoalLimits:
        return GoalLimits()

    @property
    def description(self) -> str:
        return "test policy"

    def for_design(self, design: Design) -> DesignPolicy:
        if self.refuse and any(m.type == self.refuse for m in design.modules):
            raise CheckpointError(f"no networks for module type {self.refuse!r}")
        self.built.append(design.label())
        dims = [2 * design.catalog[m.type].num_joints for m in design.modules]

        def act(inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
            self.inputs.append([np.array(x) for x in inputs])
            return [np.full(d, self.value) for d in dims]

        return act


def make(design: str = "lnwwnl", **kw: float) -> tuple[Controller, FakeBackend, RecordingPolicy, Clock]:
    backend, policy, clock = FakeBackend(), RecordingPolicy(), Clock()
    ctl = Controller(backend, policy, ControlSettings(**kw), clock=clock)
    ctl.set_design(Design.from_name(design))
    return ctl, backend, policy, clock


def go(v: float = 0.1, enable: bool = True) -> Goal:
    return Goal(vx=v, enable=enable)


def activate(ctl: Controller) -> None:
    ctl.tick()  # no goal yet: arms the enable edge
    ctl.set_goal(go())
    ctl.tick()
    assert ctl.state == State.ACTIVE


def test_design_gives_ready_and_enable_edge_gives_active() -> None:
    ctl, backend, policy, _ = make()
    assert ctl.state == State.READY and policy.built == ["lnwwnl"]
    ctl.set_goal(go())
    ctl.tick()
    assert ctl.state == State.READY, "an enable held from before READY must not activate"
    ctl.set_goal(go(enable=False))
    ctl.tick()
    ctl.set_goal(go())
    record = ctl.tick()
    assert ctl.state == State.ACTIVE and backend.active
    assert record.command is not None and np.all(record.command.velocity != 0)


def test_stale_absent_and_disabled_goals_give_zero_commands() -> None:
    ctl, backend, _, clock = make(goal_timeout=0.5)
    activate(ctl)
    assert np.any(ctl.tick().command.velocity != 0)  # type: ignore[union-attr]
    clock.now += 0.6
    rec = ctl.tick()
    assert rec.command is not None and not rec.goal_valid
    np.testing.assert_array_equal(rec.command.velocity, 0.0)
    np.testing.assert_array_equal(rec.command.torque, 0.0)
    ctl.set_goal(go())
    assert np.any(ctl.tick().command.velocity != 0)  # type: ignore[union-attr]
    ctl.set_goal(go(enable=False))
    np.testing.assert_array_equal(ctl.tick().command.velocity, 0.0)  # type: ignore[union-attr]
    assert ctl.state == State.ACTIVE


def test_goal_beyond_limits_is_rejected_with_an_event() -> None:
    ctl, _, _, clock = make()
    activate(ctl)
    ctl.drain_events()
    ctl.set_goal(Goal(vx=5.0, enable=True))
    events = ctl.drain_events()
    assert [e.kind for e in events] == ["goal_rejected"] and "exceeds" in events[0].message
    for _ in range(20):  # a sender stuck over the limit is reported once a second, not per goal
        ctl.set_goal(Goal(wz=-9.0, enable=True))
    assert ctl.drain_events() == []
    clock.now += 1.0
    ctl.set_goal(Goal(wz=-9.0, enable=True))
    assert "22 so far" in ctl.drain_events()[0].message  # the vx=5 one, 20 silent, this one


def test_estop_latches_until_reset() -> None:
    ctl, backend, _, _ = make()
    activate(ctl)
    ctl.estop("test")
    assert ctl.state == State.SAFE_STOP and not backend.active
    np.testing.assert_array_equal(backend.last_command.velocity, 0.0)  # type: ignore[union-attr]
    writes = backend.writes
    for _ in range(5):
        ctl.set_goal(go())
        assert ctl.tick().command is None
    assert ctl.state == State.SAFE_STOP and backend.writes == writes
    ctl.reset()
    assert ctl.state == State.READY
    ctl.tick()
    assert ctl.state == State.READY, "enable held through the reset must be released first"
    ctl.set_goal(go(enable=False))
    ctl.tick()
    ctl.set_goal(go())
    ctl.tick()
    assert ctl.state == State.ACTIVE


@pytest.mark.parametrize("fault", ["read", "write", "nan"])
def test_backend_faults_zero_then_latch_safe_stop(fault: str) -> None:
    ctl, backend, _, _ = make()
    activate(ctl)
    ctl.drain_events()
    backend.inject(fault)  # type: ignore[arg-type]
    ctl.set_goal(go())
    ctl.tick()
    assert ctl.state == State.SAFE_STOP and not backend.active
    np.testing.assert_array_equal(backend.last_command.velocity, 0.0)  # type: ignore[union-attr]
    kinds = [e.kind for e in ctl.drain_events()]
    assert kinds[0] == "fault" and "state" in kinds


def test_non_finite_policy_output_is_never_sent() -> None:
    ctl, backend, policy, _ = make()
    activate(ctl)
    policy.value = float("nan")
    ctl.set_design(Design.from_name("llllll"))  # rebuild with the NaN policy
    ctl.set_goal(go(enable=False))
    ctl.tick()
    ctl.set_goal(go())
    ctl.tick()
    assert ctl.state == State.SAFE_STOP
    assert np.all(np.isfinite(backend.last_command.velocity))  # type: ignore[union-attr]


def test_commands_clamped_to_limits_and_scales() -> None:
    ctl, backend, policy, _ = make("wwwwww", velocity_scale=0.5)
    policy.value = 1.0
    ctl.set_design(Design.from_name("wnwwnw"))
    activate(ctl)
    rec = ctl.tick()
    assert rec.command is not None
    vmax = np.array([1.466, 3.14] * 4)
    np.testing.assert_allclose(np.abs(rec.command.velocity), 0.5 * vmax)


def test_policy_sees_the_previous_ticks_observation() -> None:
    ctl, backend, policy, _ = make("lnllnl")
    activate(ctl)
    seen = []
    for _ in range(4):
        before = backend.read()
        ctl.set_goal(go())
        ctl.tick()
        seen.append(before)
    # The input at tick t holds the joint angles read at tick t-1 (one step of latency).
    for t in range(1, 4):
        leg_in = policy.inputs[-4 + t][1]
        np.testing.assert_allclose(leg_in[:3], seen[t - 1].position[:3])
        assert not np.allclose(leg_in[:3], seen[t].position[:3])


def test_goal_reaches_the_policy_as_horizon_displacement() -> None:
    ctl, _, policy, _ = make()
    activate(ctl)
    ctl.set_goal(Goal(vx=0.2, vy=-0.1, wz=0.5, enable=True))
    ctl.tick()
    body = policy.inputs[-1][0]
    np.testing.assert_allclose(body[5:], np.array([0.2, -0.1, 0.5]) * 19 / 12)


def test_design_change_zeroes_at_once_and_rebuilds_with_same_weights() -> None:
    ctl, backend, policy, _ = make("llllll")
    activate(ctl)
    assert np.any(backend.last_command.velocity != 0)  # type: ignore[union-attr]
    ctl.set_design(Design.from_name("lnllll"))
    assert ctl.state == State.READY and not backend.active
    np.testing.assert_array_equal(backend.last_command.velocity, 0.0)  # type: ignore[union-attr]
    assert policy.built == ["llllll", "lnllll"]
    ctl.set_goal(go())
    ctl.tick()
    assert ctl.state == State.READY, "a design change waits for a new enable"


def test_checkpoint_refusing_a_module_type_keeps_discovering() -> None:
    backend, policy = FakeBackend(), RecordingPolicy(refuse="wheel")
    ctl = Controller(backend, policy, clock=Clock())
    ctl.set_design(Design.from_name("lnwwnl"))
    assert ctl.state == State.DISCOVERING
    assert any("wheel" in e.message for e in ctl.drain_events() if e.kind == "fault")


def test_losing_the_body_goes_back_to_discovering() -> None:
    ctl, backend, _, _ = make()
    activate(ctl)
    ctl.set_design(None)
    assert ctl.state == State.DISCOVERING and not backend.active
    assert ctl.tick().command is None


def test_timing_counts_deadline_misses() -> None:
    ctl, _, _, _ = make()
    ctl.tick(lateness=0.0)
    ctl.tick(lateness=0.2)
    summary = ctl.timing.summary()
    assert summary["ticks"] == 2 and summary["deadline_misses"] == 1
    assert summary["work_p99_ms"] > 0


def test_commands_follow_each_modules_outputs_in_a_mixed_design() -> None:
    """Per joint: the module's own output through ``split_policy_output``, clamped; none pushes past a limit."""
    from policy import layouts

    design = Design.from_name("lnwwnl")  # leg, wheel, wheel, leg: module types interleaved
    rng = np.random.default_rng(3)
    outputs = [rng.normal(scale=2.0, size=2 * design.catalog[m.type].num_joints).astype(np.float32)
               for m in design.modules]  # float32, as the policy gives them
    ctl, _, _, _ = make("lnwwnl", velocity_scale=0.6, torque_scale=0.3)
    lower, upper, vmax, effort = layouts.joint_limits(design)
    inside = np.clip(rng.normal(scale=0.5, size=design.num_joints), lower, upper)
    position = np.where(np.isfinite(upper) & (rng.random(design.num_joints) < 0.4), upper + 0.1, inside)
    command = ctl._to_command(outputs, position)
    assert command is not None
    start = 0
    for node, out in zip(design.modules, outputs, strict=True):
        mtype = design.catalog[node.type]
        v, t = layouts.split_policy_output(mtype, out)
        joints = slice(start, start + mtype.num_joints)
        start += mtype.num_joints
        v = np.clip(v, -0.6 * vmax[joints], 0.6 * vmax[joints])
        at_upper, at_lower = position[joints] >= upper[joints], position[joints] <= lower[joints]
        v = np.where((at_upper & (v > 0)) | (at_lower & (v < 0)), 0.0, v)
        np.testing.assert_array_equal(command.velocity[joints], v, err_msg=node.uid)
        np.testing.assert_array_equal(command.torque[joints], np.clip(t, -0.3 * effort[joints], 0.3 * effort[joints]))
    assert np.any(command.velocity == 0.0) and np.any(command.velocity != 0.0)
    assert command.velocity.dtype == command.torque.dtype == np.float64
    outputs[2][0] = np.inf
    assert ctl._to_command(outputs, position) is None


def test_observation_per_module_in_a_mixed_design() -> None:
    """Root: roll, pitch, yaw-frame rates, goal; limbs: angles of non-continuous joints, then velocities."""
    import dataclasses

    from modules_hw.backend import Feedback
    from policy import layouts
    from robotd.observation import ObservationBuilder

    rng = np.random.default_rng(4)
    for name in ("lnwwnl", "llllll", "wnwwnw", "nnnnnn"):
        design = Design.from_name(name)
        backend = FakeBackend()
        backend.configure(design)
        fb: Feedback = backend.read()
        n = design.num_joints
        imu = dataclasses.replace(fb.imu, rpy=rng.normal(scale=0.5, size=3), gyro=rng.normal(size=3))
        fb = dataclasses.replace(fb, position=rng.normal(size=n), velocity=rng.normal(size=n), imu=imu)
        goal = rng.normal(size=3)
        inputs = ObservationBuilder(design).build(fb, goal)
        assert len(inputs) == len(design.modules)
        start = 0
        for node, x in zip(design.modules, inputs, strict=True):
            mtype = design.catalog[node.type]
            if mtype.floating_base:
                rates = layouts.gyro_to_yaw_frame(fb.imu.rpy, fb.imu.gyro)
                np.testing.assert_allclose(x, layouts.root_policy_input(fb.imu.rpy, rates, goal), rtol=0, atol=1e-12)
                assert np.abs(rates - fb.imu.gyro).max() > 0.01  # the rotation is seen
            else:
                angles = [start + i for i, j in enumerate(mtype.joints) if not j.continuous]
                want = np.concatenate([fb.position[angles], fb.velocity[start:start + mtype.num_joints]])
                np.testing.assert_array_equal(x, want, err_msg=f"{name} {node.uid}")
            start += mtype.num_joints


@pytest.mark.parametrize("field", ["position", "velocity", "torque", "rpy", "gyro"])
def test_non_finite_feedback_latches_safe_stop(field: str) -> None:
    import dataclasses

    ctl, backend, _, _ = make()
    activate(ctl)
    read = backend.read

    def bad_read():  # type: ignore[no-untyped-def]
        fb = read()
        if field in ("rpy", "gyro"):
            values = np.array(getattr(fb.imu, field), dtype=float)
            values[-1] = np.nan
            return dataclasses.replace(fb, imu=dataclasses.replace(fb.imu, **{field: values}))
        values = np.array(getattr(fb, field), dtype=float)
        values[0] = np.inf
        changes: dict[str, Any] = {field: values}
        return dataclasses.replace(fb, **changes)

    backend.read = bad_read  # type: ignore[method-assign]
    ctl.set_goal(go())
    rec = ctl.tick()
    assert ctl.state == State.SAFE_STOP and rec.command is None
    assert any("non-finite feedback" in e.message for e in ctl.drain_events())


def test_command_clipping_equals_np_clip_and_leaves_the_input_alone() -> None:
    from modules_hw.backend import JointCommand

    rng = np.random.default_rng(8)
    vel, tau = rng.normal(scale=3.0, size=18), rng.normal(scale=3.0, size=18)
    vmax, effort = rng.uniform(0.5, 2.0, 18), rng.uniform(0.5, 2.0, 18)
    command = JointCommand(vel.copy(), tau.copy())
    sent = command.clipped(vmax, effort)
    np.testing.assert_array_equal(sent.velocity, np.clip(vel, -vmax, vmax))
    np.testing.assert_array_equal(sent.torque, np.clip(tau, -effort, effort))
    np.testing.assert_array_equal(command.velocity, vel)  # a new command; the given one is unchanged
    assert np.any(np.abs(vel) > vmax) and np.any(np.abs(vel) < vmax)
