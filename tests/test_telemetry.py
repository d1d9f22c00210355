"""Telemetry: a recording written by the daemon, read back with Rerun's own reader."""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader
from test_discovery import endpoint, label, make_daemon, modules_for, policy, serve_until  # noqa: F401

from modules_hw.design import Design
from robotd.control import Event, State, TickRecord
from robotd.messages import Goal
from robotd.policy_source import RunnerPolicySource
from robotd.telemetry import STATE_CODES, Telemetry, TelemetrySettings, sim_link_boxes


def read_rrd(path: Path) -> dict[str, dict[str, list[tuple[int | None, Any]]]]:
    """entity path -> component column -> [(tick, value)] for every chunk of the recording."""
    out: dict[str, dict[str, list[tuple[int | None, Any]]]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        ticks = batch.column("tick").to_pylist() if "tick" in names else [None] * batch.num_rows
        for name in names:
            if ":" not in name:
                continue
            for tick, value in zip(ticks, batch.column(name).to_pylist(), strict=True):
                out[chunk.entity_path][name].append((tick, value))
    return out


def scalars(rrd: dict[str, Any], entity: str) -> dict[int, float]:
    return {t: v[0] for t, v in rrd[entity]["Scalars:scalars"]}


def series(rrd: dict[str, Any], entity: str) -> dict[int, list[float]]:
    return {t: v for t, v in rrd[entity]["Scalars:scalars"]}


def test_daemon_recording_holds_the_expected_entities_and_values(
    tmp_path: Path, endpoint: str, policy: RunnerPolicySource  # noqa: F811
) -> None:
    path = tmp_path / "daemon.rrd"
    telemetry = Telemetry(TelemetrySettings(save=path))
    daemon, _ = make_daemon(endpoint, policy)
    daemon.telemetry = telemetry
    records: list[TickRecord] = []

    def sink(r: TickRecord) -> None:
        records.append(r)
        telemetry.submit(r)

    daemon.controller.sink = sink
    goal = Goal(vx=0.2, wz=-0.3, enable=True)
    with daemon, modules_for("lnwwnl", endpoint) as modules:
        serve_until(daemon, lambda: daemon.state == State.READY, 5.0, "READY")
        daemon.step(Goal(enable=False))
        for _ in range(12):
            daemon.step(goal)
        modules.unplug("leg-p6")
        serve_until(daemon, lambda: label(daemon) == "lnwwnn", 2.0, "smaller design")
        daemon.step(goal)
    telemetry.close()
    assert telemetry.drops == 0
    rrd = read_rrd(path)

    nodes = [v for _, v in rrd["/robot/design"]["GraphNodes:node_ids"]]
    assert nodes[0] == ["body", "leg-p1", "wheel-p3", "wheel-p4", "leg-p6"]
    assert nodes[-1] == ["body", "leg-p1", "wheel-p3", "wheel-p4"]
    edges = [v for _, v in rrd["/robot/design"]["GraphEdges:edges"]][0]
    assert len(edges) == 4

    active = [r for r in records if r.state == State.ACTIVE and r.command is not None]
    assert len(active) >= 10
    pos = series(rrd, "/robot/joints/leg-p1/position")
    cmd = series(rrd, "/robot/joints/wheel-p3/velocity_cmd")
    ff = series(rrd, "/robot/joints/leg-p1/torque_ff")
    goals = series(rrd, "/robot/velocity/goal")
    asked = series(rrd, "/robot/velocity/asked")
    names = active[0].design.joint_names()  # type: ignore[union-attr]
    leg, wheel = names.index("leg-p1.base"), names.index("wheel-p3.steer")
    for r in active:
        assert r.feedback is not None and r.command is not None
        np.testing.assert_allclose(pos[r.tick], r.feedback.position[leg:leg + 3])
        np.testing.assert_allclose(cmd[r.tick], r.command.velocity[wheel:wheel + 2])
        np.testing.assert_allclose(ff[r.tick], r.command.torque[leg:leg + 3])
        np.testing.assert_allclose(goals[r.tick], [0.2, 0.0, -0.3])
        np.testing.assert_allclose(asked[r.tick], [0.2, 0.0, -0.3])  # a fresh policy has no heading hold
    assert [v for _, v in rrd["/robot/joints/leg-p1/position"]["SeriesLines:names"]][-1] == ["base", "shoulder", "elbow"]
    states = scalars(rrd, "/robot/state")
    assert STATE_CODES[State.ACTIVE] in states.values() and STATE_CODES[State.READY] in states.values()
    assert all(v > 0 for v in scalars(rrd, "/robot/loop/work_ms").values())
    for entity in ("/robot/body/attitude", "/robot/body/rate", "/robot/velocity/achieved",
                   "/robot/loop/deadline_misses", "/robot/loop/telemetry_drops", "/robot/joints/leg-p1/torque"):
        assert scalars(rrd, entity), entity
    assert len(series(rrd, "/robot/body/attitude")[active[0].tick]) == 3
    texts = [v[0] for _, v in rrd["/robot/events"]["TextLog:text"]]
    assert any("module leg-p6 (leg) left" in t for t in texts)
    assert any("READY -> ACTIVE" in t for t in texts)
    assert any("design lnwwnn" in t for t in texts)


def test_the_recording_shows_what_the_heading_hold_asked_the_policy_for(tmp_path: Path) -> None:
    """A body that keeps turning left under a straight goal: the goal stays straight in the recording while
    the yaw rate the policy is asked for goes ever further right; none is logged for ticks it did not run."""
    from test_control import RecordingPolicy

    from robotd.backends.fake import FakeBackend
    from robotd.control import Controller, ControlSettings

    path = tmp_path / "hold.rrd"
    telemetry = Telemetry(TelemetrySettings(save=path))
    ctl = Controller(FakeBackend(body_rate=0.3), RecordingPolicy(), ControlSettings(heading_hold=2.0),
                     clock=lambda: 0.0, sink=telemetry.submit)
    ctl.set_design(Design.from_name("lnwwnl"))
    ctl.tick()
    for _ in range(20):
        ctl.set_goal(Goal(vx=0.1, enable=True))
        ctl.tick()
    telemetry.close()
    rrd = read_rrd(path)
    goals, asked = series(rrd, "/robot/velocity/goal"), series(rrd, "/robot/velocity/asked")
    assert 1 in goals and 1 not in asked, "the policy did not run on the first tick (no goal yet)"
    ticks = sorted(asked)
    assert len(ticks) >= 18 and all(goals[t] == [0.1, 0.0, 0.0] for t in ticks)
    yaw = [asked[t][2] for t in ticks]
    assert all(b < a for a, b in zip(yaw[1:], yaw[2:], strict=False)) and yaw[-1] < -0.3, yaw
    assert all(asked[t][:2] == [0.1, 0.0] for t in ticks), "the hold changes the yaw rate only"


def test_full_queue_drops_and_counts_never_blocks(tmp_path: Path) -> None:
    telemetry = Telemetry(TelemetrySettings(save=tmp_path / "drops.rrd", queue_size=2))
    start = time.perf_counter()
    accepted = sum(telemetry.submit(Event("test", f"event {i}")) for i in range(2000))
    elapsed = time.perf_counter() - start
    telemetry.close()
    assert telemetry.drops > 0 and accepted + telemetry.drops == 2000
    assert telemetry.logged == accepted
    assert elapsed < 1.0  # 2000 non-blocking submits
    texts = [v[0] for _, v in read_rrd(tmp_path / "drops.rrd")["/robot/events"]["TextLog:text"]]
    assert len(texts) == accepted


def test_sim_robot_in_3d(tmp_path: Path) -> None:
    from robotd.backends import create_backend

    backend = create_backend("sim", {})
    backend.configure(Design.from_name("wnwwnw"))
    boxes = sim_link_boxes(backend)
    assert sim_link_boxes(object()) is None
    assert boxes is not None
    telemetry = Telemetry(TelemetrySettings(save=tmp_path / "sim.rrd"))
    telemetry.submit(boxes)
    telemetry.close()
    backend.close()
    centers = [v for _, v in read_rrd(tmp_path / "sim.rrd")["/robot/world/links"]["Boxes3D:centers"]][0]
    assert len(centers) == len(boxes.centers) >= 9  # chassis + 4 wheel modules of 2 links each
    np.testing.assert_allclose(np.array(centers), boxes.centers, atol=1e-5)
    assert 0.1 < boxes.centers[0][2] < 0.5  # the chassis stands above the ground


def _wait_logged(telemetry: Telemetry, count: int, timeout: float = 5.0) -> float:
    start = time.monotonic()
    while telemetry.logged < count:
        assert time.monotonic() - start < timeout, f"logged {telemetry.logged} of {count}"
        time.sleep(0.005)
    return time.monotonic() - start


def test_worker_stands_back_while_a_tick_runs_or_is_due(tmp_path: Path) -> None:
    telemetry = Telemetry(TelemetrySettings(save=tmp_path / "gate.rrd"))
    telemetry.tick_started()
    for i in range(5):
        assert telemetry.submit(Event("test", f"event {i}"))
    time.sleep(0.3)
    assert telemetry.logged == 0  # nothing logged during the tick
    telemetry.tick_finished()
    _wait_logged(telemetry, 5)
    # a paced loop whose next tick is due now: the worker waits for that tick to be done
    telemetry.tick_started()
    telemetry.submit(Event("test", "event 5"))
    telemetry.tick_finished(next_tick=time.monotonic())
    time.sleep(0.3)
    assert telemetry.logged == 5
    telemetry.tick_started()
    telemetry.tick_finished(next_tick=time.monotonic() + 10.0)
    _wait_logged(telemetry, 6)
    telemetry.close()
    texts = [v[0] for _, v in read_rrd(tmp_path / "gate.rrd")["/robot/events"]["TextLog:text"]]
    assert texts == [f"event {i}" for i in range(6)]


def test_worker_far_behind_logs_during_a_tick_rather_than_drop(tmp_path: Path) -> None:
    telemetry = Telemetry(TelemetrySettings(save=tmp_path / "behind.rrd", queue_size=8))
    telemetry.tick_started()
    for i in range(4):
        telemetry.submit(Event("test", f"event {i}"))
    time.sleep(0.3)
    assert telemetry.logged == 0  # half the queue: still standing back
    telemetry.submit(Event("test", "event 4"))
    assert _wait_logged(telemetry, 1, timeout=0.5) < 0.5  # more than half: catches up at once
    telemetry.tick_finished()
    telemetry.close()
    assert telemetry.logged == 5 and telemetry.drops == 0


def test_lock_step_loop_waits_for_the_worker_between_ticks_and_loses_nothing(tmp_path: Path) -> None:
    telemetry = Telemetry(TelemetrySettings(save=tmp_path / "lockstep.rrd", queue_size=8))
    for tick in range(50):  # ticks of 4 items, back to back: more than the queue holds, twice over
        telemetry.tick_started()
        for i in range(4):
            assert telemetry.submit(Event("test", f"event {4 * tick + i}"))
        with pytest.raises(RuntimeError, match="not inside one"):
            telemetry.catch_up()
        telemetry.tick_finished()
        assert telemetry.catch_up(timeout=5.0)
        assert telemetry._queue.qsize() <= 2  # a quarter of the queue at most when it returns
    # a paced loop's next tick is due now: the worker stands back, and catch_up says it did not catch up
    telemetry.tick_started()
    for i in range(4):
        telemetry.submit(Event("test", f"paced {i}"))
    telemetry.tick_finished(next_tick=time.monotonic())
    assert not telemetry.catch_up(timeout=0.2)
    telemetry.close()
    assert telemetry.drops == 0
    texts = [v[0] for _, v in read_rrd(tmp_path / "lockstep.rrd")["/robot/events"]["TextLog:text"]]
    assert texts == [f"event {i}" for i in range(200)] + [f"paced {i}" for i in range(4)]


def test_daemon_step_keeps_telemetry_and_the_collector_out_of_the_tick(
    tmp_path: Path, policy: RunnerPolicySource  # noqa: F811
) -> None:
    import gc

    from robotd.backends.fake import FakeBackend
    from robotd.daemon import Daemon, DaemonSettings

    telemetry = Telemetry(TelemetrySettings(save=tmp_path / "step.rrd"))
    daemon = Daemon(DaemonSettings(robot="gate"), FakeBackend(), policy, telemetry)  # not opened: no Zenoh needed
    tick = daemon.controller.tick
    seen: list[tuple[int, bool]] = []

    def slow_tick(lateness: float = 0.0) -> TickRecord:
        before = telemetry.logged
        for i in range(3):
            telemetry.submit(Event("test", f"event {i}"))
        time.sleep(0.3)
        seen.append((telemetry.logged - before, gc.isenabled()))
        return tick(lateness)

    daemon.controller.tick = slow_tick  # type: ignore[method-assign]
    assert gc.isenabled()
    daemon.step()
    assert seen == [(0, False)]  # no log call and no collection during the tick
    assert gc.isenabled()
    _wait_logged(telemetry, 4)  # the three events and the tick
    # a loop that stops after a tick that left the next one due: the worker is not left waiting for it
    daemon.controller.tick = tick  # type: ignore[method-assign]
    daemon.run(__import__("threading").Event(), max_ticks=1, period=0.001)
    gc.unfreeze()
    logged = telemetry.logged
    telemetry.submit(Event("test", "after the loop"))
    assert _wait_logged(telemetry, logged + 1) < 0.5
    telemetry.close()
