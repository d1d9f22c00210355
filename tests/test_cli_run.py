"""`robotd run --config` and `robotd modules` as subprocesses, over real Zenoh on loopback."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from test_discovery import endpoint  # noqa: F401
from test_telemetry import read_rrd

from modules_hw.agent import EmulatedModules, descriptors_for
from modules_hw.design import Design
from robotd.config import load_config, parse_config
from robotd.errors import ConfigError
from robotd.messages import Goal, Status, goal_key, status_key
from robotd.zenoh_config import client_config

ROBOTD = [sys.executable, "-m", "robotd.cli"]
REPO = Path(__file__).resolve().parent.parent


def write_config(path: Path, listen: str, rrd: Path) -> Path:
    path.write_text(f"""
robot = "bench1"
[zenoh]
listen = ["{listen}"]
[backend]
name = "fake"
[backend.options]
tau = 0.05
[control]
goal_timeout = 0.4
[daemon]
status_period = 0.2
[telemetry]
save = "{rrd.name}"
""")
    return path


def test_example_config_parses() -> None:
    config = load_config(REPO / "configs" / "robot.example.toml")
    assert config.daemon.robot == "r1" and config.daemon.zenoh.mode == "router"
    assert config.backend.name == "can" and config.policy is None
    assert config.daemon.control.goal_timeout == 0.5


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"robto": "x"}, "unknown key 'robto'"),
        ({"zenoh": {"listen": "tcp/1.2.3.4:1"}}, "zenoh.listen must be a list of strings"),
        ({"control": {"goal_timeout": "fast"}}, "control.goal_timeout must be a float"),
        ({"control": {"goal_timeout": -1.0}}, "goal_timeout must be positive"),
        ({"control": {"heading_turn_cap": -0.5}}, "heading_turn_cap must be a yaw rate >= 0"),
        ({"daemon": {"robot": "x"}}, "unknown key 'daemon.robot'"),
        ({"robot": "a/b"}, "robot must be a name"),
        ({"telemetry": {"queue_size": 1.5}}, "telemetry.queue_size must be a int"),
    ],
)
def test_bad_configs_name_the_problem(data: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config(data)


def test_missing_config_file_is_a_clean_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from robotd.cli import main

    assert main(["run", "--config", str(tmp_path / "nope.toml")]) == 2
    assert "cannot read config" in capsys.readouterr().err


def test_robotd_run_discovers_accepts_goals_and_records(tmp_path: Path, endpoint: str) -> None:  # noqa: F811
    rrd = tmp_path / "run.rrd"
    config = write_config(tmp_path / "robot.toml", endpoint, rrd)
    proc = subprocess.Popen([*ROBOTD, "run", "--config", str(config), "--max-seconds", "30"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    statuses: queue.Queue[Status] = queue.Queue()
    try:
        time.sleep(0.5)
        deadline = time.monotonic() + 30
        session = None
        while session is None:
            try:
                session = zenoh.open(client_config([endpoint]))
            except zenoh.ZError:
                assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read()  # type: ignore[union-attr]
                time.sleep(0.2)
        with session, EmulatedModules(descriptors_for(Design.from_name("lnllnl"), "bench1"),
                                      lambda: client_config([endpoint], lease_ms=500)):
            session.declare_subscriber(status_key("bench1"), lambda s: statuses.put(Status.decode(s.payload.to_bytes())))
            _wait_status(statuses, lambda s: s.state == "READY" and s.design == "lnllnl", 15)
            pub = session.declare_publisher(goal_key("bench1"))
            pub.put(Goal(enable=False).encode())
            time.sleep(0.3)
            for seq in range(10):
                pub.put(Goal(vx=0.1, enable=True, seq=seq).encode())
                time.sleep(0.05)
            _wait_status(statuses, lambda s: s.state == "ACTIVE", 5)
        proc.terminate()
        proc.wait(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0, proc.stderr.read()  # type: ignore[union-attr]
    entities = read_rrd(tmp_path / rrd.name)
    assert "/robot/joints/leg-p3/velocity_cmd" in entities
    texts = [v[0] for _, v in entities["/robot/events"]["TextLog:text"]]
    assert any("READY -> ACTIVE" in t for t in texts)


def test_robotd_run_warns_when_the_sim_backend_is_not_the_policys_world(tmp_path: Path, endpoint: str) -> None:  # noqa: F811
    """The backend gets the other world than the shipped policy's: soft contacts for a rigid-trained one, else rigid."""
    from policy.mbrl_config import sim_of_manifest
    from robotd.policy_source import SHIPPED_POLICY
    from sim_backend.env import SimConfig

    trained = sim_of_manifest(json.loads((SHIPPED_POLICY / "manifest.json").read_text()))
    other = SimConfig(contact_stiffness=30000.0) if trained.contact_stiffness is None else SimConfig()
    option = "" if other.contact_stiffness is None else f"contact_stiffness = {other.contact_stiffness}"
    config = write_config(tmp_path / "robot.toml", endpoint, tmp_path / "run.rrd")
    config.write_text(config.read_text().replace('name = "fake"', 'name = "sim"').replace("tau = 0.05", option))
    proc = subprocess.run([*ROBOTD, "run", "--config", str(config), "--max-seconds", "1"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (f"the sim backend simulates {other.describe()} but the policy was trained with "
            f"{trained.describe()}") in proc.stderr


def _wait_status(statuses: queue.Queue[Status], pred: object, timeout: float) -> Status:
    end = time.monotonic() + timeout
    seen = []
    while time.monotonic() < end:
        try:
            status = statuses.get(timeout=0.1)
        except queue.Empty:
            continue
        seen.append((status.state, status.design, status.event))
        if pred(status):  # type: ignore[operator]
            return status
    raise AssertionError(f"no matching status within {timeout} s; saw {seen[-5:]}")


def test_robotd_modules_unplugs_on_schedule_and_plugs_on_command(endpoint: str) -> None:  # noqa: F811
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", f'["{endpoint}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    tokens: queue.Queue[tuple[str, bool]] = queue.Queue()
    with zenoh.open(config) as router:
        router.liveliness().declare_subscriber(
            "robotd/r7/module/*", lambda s: tokens.put((str(s.key_expr).rsplit("/", 1)[1], s.kind == zenoh.SampleKind.PUT)))
        proc = subprocess.Popen([*ROBOTD, "modules", "--design", "wnwwnw", "--robot", "r7", "--connect", endpoint,
                                 "--unplug", "3@1.5s", "--duration", "30"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            seen = [tokens.get(timeout=20) for _ in range(5)]
            assert sorted(uid for uid, joined in seen if joined) == ["body", "wheel-p1", "wheel-p3", "wheel-p4",
                                                                      "wheel-p6"]
            assert tokens.get(timeout=10) == ("wheel-p3", False)
            assert proc.stdin is not None
            proc.stdin.write("plug 3\n")
            proc.stdin.flush()
            assert tokens.get(timeout=10) == ("wheel-p3", True)
            proc.stdin.write("quit\n")
            proc.stdin.flush()
            proc.wait(timeout=10)
        finally:
            proc.kill()
        assert proc.returncode == 0
        assert "unplug wheel-p3 (port 3)" in proc.stdout.read()  # type: ignore[union-attr]


def test_daemon_started_after_robotd_modules_finds_them(endpoint: str) -> None:  # noqa: F811
    from test_discovery import label, make_daemon, serve_until

    from robotd.control import State
    from robotd.policy_source import RunnerPolicySource

    proc = subprocess.Popen([*ROBOTD, "modules", "--design", "lwllwl", "--robot", "r1", "--connect", endpoint,
                             "--duration", "60"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(2.0)  # the modules are up and waiting: no daemon yet
        assert proc.poll() is None, proc.stderr.read()  # type: ignore[union-attr]
        daemon, _ = make_daemon(endpoint, RunnerPolicySource.fresh())
        with daemon:
            # READY can come first with part of the design (the body alone); wait for the whole of it
            serve_until(daemon, lambda: daemon.state == State.READY and label(daemon) == "lwllwl", 20.0,
                        "the modules that were there first")
    finally:
        proc.kill()
        proc.wait()
