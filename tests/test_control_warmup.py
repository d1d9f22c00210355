"""The policy is warmed up (one forward on zero inputs) when it is built for a design, before READY."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from test_control import RecordingPolicy

from modules_hw.design import Design
from modules_hw.errors import RobotdError
from policy.layouts import policy_in_dims
from robotd.backends.fake import FakeBackend
from robotd.control import Controller, State
from robotd.policy_source import DesignPolicy, RunnerPolicySource


def test_one_zero_forward_per_design_before_ready() -> None:
    policy = RecordingPolicy()
    ctl = Controller(FakeBackend(), policy)
    design = Design.from_name("lnwwnl")
    ctl.set_design(design)
    assert ctl.state == State.READY
    assert len(policy.inputs) == 1, "one warm-up forward, before any tick"
    dims = policy_in_dims(design.catalog)
    assert [x.shape for x in policy.inputs[0]] == [(dims[m.type],) for m in design.modules]
    assert all(not x.any() for x in policy.inputs[0])
    ctl.set_design(Design.from_name("lnwwnn"))  # a new design: a new instance, warmed again
    assert len(policy.inputs) == 2 and len(policy.inputs[1]) == 4  # body, leg, 2 wheels


class BrokenForward(RecordingPolicy):
    """Builds, but the forward fails (e.g. a checkpoint whose layers do not fit the inputs)."""

    def for_design(self, design: Design) -> DesignPolicy:
        def act(inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
            raise RobotdError("input 1 has 9 features, the network takes 12")

        return act


def test_a_failing_warmup_forward_refuses_the_design_before_ready() -> None:
    backend = FakeBackend()
    ctl = Controller(backend, BrokenForward())
    ctl.set_design(Design.from_name("lnwwnl"))
    assert ctl.state == State.DISCOVERING
    faults = [e.message for e in ctl.drain_events() if e.kind == "fault"]
    assert faults and "9 features" in faults[0]


def test_real_policy_warmup_time_is_recorded() -> None:
    ctl = Controller(FakeBackend(), RunnerPolicySource.fresh(seed=0))
    ctl.set_design(Design.from_name("llllll"))
    assert ctl.state == State.READY and ctl.warmup_s > 0
