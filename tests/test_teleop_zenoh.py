"""Teleop over real Zenoh on loopback: a router session stands in for the daemon."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from evdev import ecodes
from test_teleop_replay import T0, drive_script, rec

from robotd.messages import EStop, Goal, estop_key, goal_key
from robotd.teleop import TeleopConfig, TeleopThread, run_teleop
from robotd.teleop.events import Recorder
from robotd.teleop.publisher import PublishError


@pytest.fixture()
def router(tmp_path: Path) -> Iterator[tuple[str, zenoh.Session]]:
    endpoint = f"unixsock-stream/{tmp_path / 'z.sock'}"
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(config) as session:
        yield endpoint, session


def test_replayed_events_reach_a_subscriber_as_goals(router: tuple[str, zenoh.Session], tmp_path: Path) -> None:
    endpoint, session = router
    script = drive_script()
    script.insert(-1, rec(T0 + 0.55, ecodes.EV_KEY, ecodes.BTN_EAST, 1))  # E-stop after the release
    path = tmp_path / "drive.jsonl"
    with Recorder(path) as r:
        for record in script:
            r.write(record)
    goals = session.declare_subscriber(goal_key("rover"), zenoh.handlers.FifoChannel(256))
    estops = session.declare_subscriber(estop_key("rover"), zenoh.handlers.FifoChannel(16))
    cmd = [sys.executable, "-m", "robotd.cli", "teleop", "--events", str(path), "--robot", "rover",
           "--connect", endpoint]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    time.sleep(0.2)
    got = [Goal.decode(bytes(s.payload)) for s in _drain(goals)]
    stops = [EStop.decode(bytes(s.payload)) for s in _drain(estops)]
    assert 9 <= len(got) <= 12, got
    assert all(g.enable for g in got[:-1]) and not got[-1].enable and got[-1].vx == 0.0
    assert [g.seq for g in got] == sorted({g.seq for g in got})
    assert max(g.vx for g in got) == pytest.approx(0.314, rel=1e-4)
    assert abs(got[-1].stamp - time.time()) < 5  # wall-clock stamps in real-time replay
    assert len(stops) == 1 and stops[0].engage and stops[0].source == "teleop"


def test_teleop_thread_publishes_and_stops_with_a_zero(router: tuple[str, zenoh.Session], tmp_path: Path) -> None:
    endpoint, session = router
    script = drive_script()[:4] + [rec(T0 + 30.0, ecodes.EV_SYN, ecodes.SYN_REPORT, 0)]  # held for 30 s
    path = tmp_path / "long.jsonl"
    with Recorder(path) as r:
        for record in script:
            r.write(record)
    goals = session.declare_subscriber(goal_key("r1"), zenoh.handlers.FifoChannel(256))
    with TeleopThread(TeleopConfig(events=path, connect=(endpoint,))) as teleop:
        time.sleep(0.5)
        assert teleop.alive
    assert teleop.stats is not None and teleop.stats.zero_goals == 1
    time.sleep(0.1)
    got = [Goal.decode(bytes(s.payload)) for s in _drain(goals)]
    assert 6 <= len(got) <= 14 and all(g.enable for g in got[:-1]) and not got[-1].enable


def test_no_router_gives_a_clear_error(tmp_path: Path) -> None:
    config = TeleopConfig(events=tmp_path / "x.jsonl", connect=(f"unixsock-stream/{tmp_path / 'none.sock'}",))
    (tmp_path / "x.jsonl").write_text("")
    with pytest.raises(PublishError, match="start the daemon"):
        run_teleop(config)
    teleop = TeleopThread(config).start()
    time.sleep(0.2)
    assert not teleop.alive
    with pytest.raises(PublishError):
        teleop.stop()


def _drain(sub: zenoh.Subscriber) -> list[zenoh.Sample]:  # type: ignore[type-arg]
    out = []
    while (s := sub.try_recv()) is not None:
        out.append(s)
    return out
