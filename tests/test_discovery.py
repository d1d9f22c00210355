"""Discovery over real Zenoh on loopback: joins, leaves, restarts, hostile announcements, goals, E-stop."""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from modules_hw.agent import EmulatedModules, ModuleAgent, descriptors_for
from modules_hw.descriptor import Descriptor
from modules_hw.design import Design
from robotd.backends.fake import FakeBackend
from robotd.control import ControlSettings, State, TickRecord
from robotd.daemon import Daemon, DaemonSettings
from robotd.discovery import Discovery
from robotd.messages import EStop, Goal, Status, estop_key, goal_key, status_key
from robotd.policy_source import RunnerPolicySource
from robotd.zenoh_config import ZenohSettings, client_config

ROBOT = "r1"


@pytest.fixture(scope="module")
def policy() -> RunnerPolicySource:
    return RunnerPolicySource.fresh()


@pytest.fixture()
def endpoint() -> Iterator[str]:
    path = Path(f"/tmp/robotd-test-{uuid.uuid4().hex[:10]}.sock")
    yield f"unixsock-stream/{path}"
    path.unlink(missing_ok=True)


def make_daemon(endpoint: str, policy: RunnerPolicySource, **control: float) -> tuple[Daemon, list[TickRecord]]:
    settings = DaemonSettings(robot=ROBOT, zenoh=ZenohSettings(listen=(endpoint,)),
                              control=ControlSettings(**control))
    daemon = Daemon(settings, FakeBackend(), policy)
    records: list[TickRecord] = []
    daemon.controller.sink = records.append
    return daemon, records


def modules_for(name: str, endpoint: str, robot: str = ROBOT) -> EmulatedModules:
    return EmulatedModules(descriptors_for(Design.from_name(name), robot), lambda: client_config([endpoint], lease_ms=500))


def serve_until(daemon: Daemon, pred: Callable[[], bool], timeout: float, what: str) -> float:
    start = time.monotonic()
    while not pred():
        assert time.monotonic() - start < timeout, f"timed out after {timeout} s waiting for {what}; state {daemon.state}"
        daemon.service(time.monotonic() + 0.005)
    return time.monotonic() - start


def label(daemon: Daemon) -> str | None:
    d = daemon.controller.design
    return d.label() if d else None


def enable(daemon: Daemon, goal: Goal) -> None:
    daemon.step(Goal(enable=False))
    daemon.step(goal)
    assert daemon.state == State.ACTIVE


def test_modules_join_design_discovered_ready(endpoint: str, policy: RunnerPolicySource) -> None:
    daemon, _ = make_daemon(endpoint, policy)
    with daemon, modules_for("lnwwnl", endpoint):
        took = serve_until(daemon, lambda: daemon.state == State.READY, 5.0, "READY")
        assert label(daemon) == "lnwwnl"
        assert took < 2.0
        joined = sorted(e.data["uid"] for e in daemon.events if e.kind == "module_joined")
        assert joined == ["body", "leg-p1", "leg-p6", "wheel-p3", "wheel-p4"]
        transports = daemon.discovery.design()[1]  # type: ignore[union-attr]
        assert transports["wheel-p3"]["can"]["node_ids"] == [4, 5]


def test_daemon_restarted_after_the_modules_still_finds_them(endpoint: str, policy: RunnerPolicySource) -> None:
    first, _ = make_daemon(endpoint, policy)
    first.open()
    modules = modules_for("wnwwnw", endpoint).start()
    try:
        serve_until(first, lambda: label(first) == "wnwwnw", 5.0, "first daemon's design")
        first.close()  # the daemon goes; the modules stay and keep trying to reconnect
        assert len(modules.plugged) == 5
        second, _ = make_daemon(endpoint, policy)
        with second:
            serve_until(second, lambda: second.state == State.READY and label(second) == "wnwwnw", 10.0,
                        "the restarted daemon to find the modules")
    finally:
        modules.close()


def test_history_replays_tokens_that_were_there_first(endpoint: str, policy: RunnerPolicySource) -> None:
    daemon, _ = make_daemon(endpoint, policy)
    with daemon, modules_for("llllll", endpoint):
        serve_until(daemon, lambda: label(daemon) == "llllll", 5.0, "design")
        assert daemon.session is not None
        inbox: queue.SimpleQueue[object] = queue.SimpleQueue()
        late = Discovery(daemon.session, ROBOT, inbox)
        late.start()  # declared after every token exists: history must replay them
        end = time.monotonic() + 3.0
        while (late.design()[0] is None or late.design()[0].label() != "llllll") and time.monotonic() < end:  # type: ignore[union-attr]
            try:
                late.handle(inbox.get(timeout=0.05))
            except queue.Empty:
                pass
        late.close()
        assert late.design()[0] is not None and late.design()[0].label() == "llllll"  # type: ignore[union-attr]


def test_module_leaving_while_active_zeroes_next_tick_and_rebuilds(endpoint: str, policy: RunnerPolicySource) -> None:
    daemon, records = make_daemon(endpoint, policy)
    backend = daemon.controller.backend
    assert isinstance(backend, FakeBackend)
    with daemon, modules_for("llllll", endpoint) as modules:
        serve_until(daemon, lambda: daemon.state == State.READY, 5.0, "READY")
        goal = Goal(vx=0.2, enable=True)
        enable(daemon, goal)
        for _ in range(3):
            daemon.step(goal)
        assert np.any(records[-1].command.velocity != 0)  # type: ignore[union-attr]
        old_policy = daemon.controller._policy
        modules.unplug(modules.uid_on_port(2))
        serve_until(daemon, lambda: label(daemon) == "lnllll", 2.0, "the smaller design")
        assert not backend.active, "actuators idled at once"
        np.testing.assert_array_equal(backend.last_command.velocity, 0.0)  # type: ignore[union-attr]
        record = daemon.step(goal)
        assert record.state == State.READY and record.design is not None and record.design.label() == "lnllll"
        assert record.command is not None and len(record.command.velocity) == 15
        np.testing.assert_array_equal(record.command.velocity, 0.0)
        assert daemon.controller._policy is not old_policy
        enable(daemon, goal)
        assert len(daemon.step(goal).command.velocity) == 15  # type: ignore[union-attr]
        kinds = [e.kind for e in daemon.events]
        assert "module_left" in kinds


def _hostile_agents(session: zenoh.Session) -> list[ModuleAgent]:
    def leg(uid: str, **kw: object) -> Descriptor:
        fields: dict[str, object] = {"uid": uid, "type": "leg", "robot": ROBOT, "parent": "body", "port": 2}
        fields.update(kw)
        return Descriptor(**fields)  # type: ignore[arg-type]

    bad = [
        (leg("bad-json"), b"{this is not json"),
        (leg("tentacle"), json.dumps({**leg("tentacle").to_json(), "type": "tentacle"}).encode()),
        (leg("stranger"), leg("stranger", robot="r2").encode()),  # announced under r1, claims r2
        (leg("squatter", port=1), None),  # port 1 of the body is taken by leg-p1
        (leg("huge"), json.dumps({**leg("huge").to_json(), "firmware": "x" * 5000}).encode()),
        (leg("liar"), leg("someone-else").encode()),
        (leg("bad-port", port=9), None),
    ]
    return [ModuleAgent(session, d, payload=p) for d, p in bad]


def test_malformed_and_hostile_announcements_are_rejected_and_reported(
    endpoint: str, policy: RunnerPolicySource
) -> None:
    daemon, _ = make_daemon(endpoint, policy)
    statuses: list[Status] = []
    with daemon, modules_for("lnllll", endpoint):
        serve_until(daemon, lambda: label(daemon) == "lnllll", 5.0, "design")
        with zenoh.open(client_config([endpoint])) as session:
            sub = session.declare_subscriber(status_key(ROBOT), lambda s: statuses.append(Status.decode(s.payload.to_bytes())))
            time.sleep(0.1)
            agents = _hostile_agents(session)
            silent = session.liveliness().declare_token(f"robotd/{ROBOT}/module/silent")  # no queryable
            serve_until(daemon, lambda: len([e for e in daemon.events if e.kind == "module_rejected"]) >= 8, 5.0,
                        "every hostile module to be rejected")
            time.sleep(0.1)
            for a in agents:
                a.stop()
            silent.undeclare()
            sub.undeclare()
        reasons = {e.data["uid"]: e.message for e in daemon.events if e.kind == "module_rejected"}
        assert "not valid JSON" in reasons["bad-json"]
        assert "tentacle" in reasons["tentacle"] and "'type'" in reasons["tentacle"]
        assert "robot 'r2'" in reasons["stranger"]
        assert "port 1" in reasons["squatter"] and "leg-p1" in reasons["squatter"]
        assert "exceeds" in reasons["huge"]
        assert "does not match" in reasons["liar"]
        assert "port 9" in reasons["bad-port"]
        assert "no descriptor" in reasons["silent"]
        assert label(daemon) == "lnllll" and daemon.state == State.READY
        reported = [s for s in statuses if s.extra.get("kind") == "module_rejected"]
        assert len(reported) >= 8 and all(s.state == "READY" for s in reported)


HUNG_AGENT = """
import sys, time, zenoh
from modules_hw.agent import ModuleAgent
from modules_hw.descriptor import Descriptor
from robotd.zenoh_config import client_config
session = zenoh.open(client_config([sys.argv[1]], lease_ms=500))
ModuleAgent(session, Descriptor("leg-p2", "leg", "r1", "body", 2))
print("up", flush=True)
time.sleep(60)
"""


def test_hung_module_is_removed_within_a_second(endpoint: str, policy: RunnerPolicySource) -> None:
    daemon, _ = make_daemon(endpoint, policy)
    with daemon, modules_for("lnllll", endpoint):
        serve_until(daemon, lambda: label(daemon) == "lnllll", 5.0, "design")
        proc = subprocess.Popen([sys.executable, "-c", HUNG_AGENT, endpoint], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "up", proc.stderr.read()  # type: ignore[union-attr]
            serve_until(daemon, lambda: label(daemon) == "llllll", 15.0, "the extra leg to join")
            proc.send_signal(signal.SIGSTOP)  # hung: the socket stays open, nothing is sent
            took = serve_until(daemon, lambda: label(daemon) == "lnllll", 3.0, "the hung leg to go")
            assert took < 1.0, f"hung module removed after {took:.3f} s (lease 0.5 s)"
        finally:
            proc.kill()
            proc.wait()


def test_goals_over_zenoh_and_stale_goals_give_zero(endpoint: str, policy: RunnerPolicySource) -> None:
    daemon, records = make_daemon(endpoint, policy, goal_timeout=0.3)
    with daemon, modules_for("wnwwnw", endpoint), zenoh.open(client_config([endpoint])) as teleop:
        serve_until(daemon, lambda: daemon.state == State.READY, 5.0, "READY")
        pub = teleop.declare_publisher(goal_key(ROBOT))
        daemon.step()
        for seq in range(6):
            pub.put(Goal(vx=0.2, enable=True, seq=seq).encode())
            serve_until(daemon, lambda: daemon.controller._goal is not None and daemon.controller._goal.seq == seq,  # noqa: B023
                        2.0, "the goal")
            daemon.step()
        assert daemon.state == State.ACTIVE and records[-1].goal_valid
        assert np.any(records[-1].command.velocity != 0)  # type: ignore[union-attr]
        time.sleep(0.35)  # the sender went quiet
        record = daemon.step()
        assert not record.goal_valid and daemon.state == State.ACTIVE
        np.testing.assert_array_equal(record.command.velocity, 0.0)  # type: ignore[union-attr]
        np.testing.assert_array_equal(record.command.torque, 0.0)  # type: ignore[union-attr]


def test_estop_over_zenoh_latches_until_reset(endpoint: str, policy: RunnerPolicySource) -> None:
    daemon, records = make_daemon(endpoint, policy)
    with daemon, modules_for("lnllnl", endpoint), zenoh.open(client_config([endpoint])) as operator:
        serve_until(daemon, lambda: daemon.state == State.READY, 5.0, "READY")
        goal = Goal(vx=0.2, enable=True)
        enable(daemon, goal)
        operator.put(estop_key(ROBOT), EStop(engage=True, source="test").encode())
        serve_until(daemon, lambda: daemon.state == State.SAFE_STOP, 2.0, "SAFE_STOP")
        for _ in range(5):
            assert daemon.step(goal).command is None
        assert daemon.state == State.SAFE_STOP
        operator.put(estop_key(ROBOT), b"garbage")  # unreadable: treated as engage, still latched
        operator.put(estop_key(ROBOT), EStop(engage=False).encode())
        serve_until(daemon, lambda: daemon.state == State.READY, 2.0, "reset to READY")
        enable(daemon, goal)
        assert any("malformed E-stop" in e.message for e in daemon.events)


def test_limbs_wait_for_their_body(endpoint: str, policy: RunnerPolicySource) -> None:
    daemon, _ = make_daemon(endpoint, policy)
    with daemon, modules_for("lnwwnl", endpoint) as modules:
        serve_until(daemon, lambda: label(daemon) == "lnwwnl", 5.0, "design")
        modules.unplug("body")
        serve_until(daemon, lambda: daemon.state == State.DISCOVERING, 2.0, "DISCOVERING without a body")
        modules.plug("body")  # the limbs were there all along: they join as soon as the body does
        serve_until(daemon, lambda: daemon.state == State.READY and label(daemon) == "lnwwnl", 3.0, "design back")
        assert not [e for e in daemon.events if e.kind == "module_rejected"]


def test_module_swapped_onto_a_taken_port_joins_once_the_old_one_leaves(
    endpoint: str, policy: RunnerPolicySource
) -> None:
    daemon, _ = make_daemon(endpoint, policy)
    with daemon, modules_for("lnllll", endpoint) as modules:
        serve_until(daemon, lambda: label(daemon) == "lnllll", 5.0, "design")
        with zenoh.open(client_config([endpoint])) as session:
            # a wheel plugged into port 1 while the old leg still holds it (its lease has not run out)
            agent = ModuleAgent(session, Descriptor("wheel-new", "wheel", ROBOT, "body", 1))
            serve_until(daemon, lambda: any(e.kind == "module_rejected" for e in daemon.events), 3.0, "rejection")
            assert label(daemon) == "lnllll"
            modules.unplug("leg-p1")
            serve_until(daemon, lambda: label(daemon) == "wnllll", 3.0, "the waiting wheel to join")
            agent.stop()
