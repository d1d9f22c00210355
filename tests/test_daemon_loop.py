"""Daemon.run's loop thread: real-time priority while it ticks, set-up objects frozen for the collector."""

from __future__ import annotations

import gc
import os
import threading

import pytest
from test_discovery import policy  # noqa: F401

from robotd.backends.fake import FakeBackend
from robotd.control import TickRecord
from robotd.daemon import Daemon, DaemonSettings
from robotd.policy_source import RunnerPolicySource


def _fifo_allowed() -> bool:
    if not hasattr(os, "sched_setscheduler"):
        return False
    policy_, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, policy_, param)
    return True


def _ticks_seen(daemon: Daemon, probe: object) -> list[object]:
    seen: list[object] = []
    tick = daemon.controller.tick

    def probed(lateness: float = 0.0) -> TickRecord:
        seen.append(probe() if callable(probe) else probe)
        return tick(lateness)

    daemon.controller.tick = probed  # type: ignore[method-assign]
    return seen


@pytest.mark.skipif(not _fifo_allowed(), reason="SCHED_FIFO not permitted here")
def test_run_ticks_at_realtime_priority_and_restores_the_scheduler(policy: RunnerPolicySource) -> None:  # noqa: F811
    daemon = Daemon(DaemonSettings(robot="rt", realtime_priority=5), FakeBackend(), policy)
    seen = _ticks_seen(daemon, lambda: (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
    before = os.sched_getscheduler(0)
    daemon.run(threading.Event(), max_ticks=3, period=0.01)
    assert seen == [(os.SCHED_FIFO, 5)] * 3
    assert os.sched_getscheduler(0) == before


def test_run_without_realtime_priority_leaves_the_scheduler(policy: RunnerPolicySource) -> None:  # noqa: F811
    daemon = Daemon(DaemonSettings(robot="rt"), FakeBackend(), policy)
    before = os.sched_getscheduler(0)
    seen = _ticks_seen(daemon, lambda: os.sched_getscheduler(0))
    daemon.run(threading.Event(), max_ticks=2, period=0.01)
    gc.unfreeze()
    assert seen == [before] * 2


def test_run_freezes_the_set_up_objects(policy: RunnerPolicySource) -> None:  # noqa: F811
    gc.unfreeze()
    daemon = Daemon(DaemonSettings(robot="gc"), FakeBackend(), policy)
    seen = _ticks_seen(daemon, gc.get_freeze_count)
    daemon.run(threading.Event(), max_ticks=1, period=0.01)
    gc.unfreeze()
    assert isinstance(seen[0], int) and seen[0] > 1000  # torch's, numpy's, the policy's objects: out of the collector's way


def test_realtime_priority_out_of_range_is_refused() -> None:
    with pytest.raises(ValueError, match="realtime_priority"):
        DaemonSettings(realtime_priority=100)
