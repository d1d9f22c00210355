"""`robotd demo --json` as a user runs it: a subprocess with a short schedule."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_telemetry import read_rrd

ROBOTD = [sys.executable, "-m", "robotd.cli"]


def test_demo_json_summary_with_hotplug(tmp_path: Path) -> None:
    rrd = tmp_path / "demo.rrd"
    out = subprocess.run(
        [*ROBOTD, "demo", "--json", "--segment-seconds", "1", "--settle-seconds", "0.3", "--hotplug",
         "--rerun-save", str(rrd)],
        capture_output=True, text=True, timeout=240, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads(out.stdout)
    assert summary["design"] == "llllll" and summary["backend"] == "sim"
    assert summary["designs"] == ["llllll", "lnllll"], "hot-plug: port 2's leg unplugged mid-run"
    segs = summary["segments"]
    assert [s["name"] for s in segs] == ["+x", "+y", "+yaw", "-x", "-y", "-yaw"]
    vx = segs[0]["goal"][0]
    assert abs(vx - 0.75 * 0.314) < 1e-3 and segs[3]["goal"][0] == -vx
    assert abs(segs[2]["goal"][2] - 0.75 * 1.1) < 1e-3
    for s in segs:
        assert s["active_ticks"] >= 11 and len(s["achieved"]) == 3
        assert np.isfinite(s["metric"]) and s["metric"] <= 1.0
    assert abs(summary["metric"] - np.mean([s["metric"] for s in segs])) < 1e-3
    kinds = [e["kind"] for e in summary["events"]]
    assert kinds.count("module_joined") == 7 and "module_left" in kinds
    assert any("READY -> ACTIVE" in e["message"] for e in summary["events"])
    assert summary["timing"]["ticks"] == summary["ticks"]
    assert summary["recording"] == str(rrd) and summary["telemetry_drops"] == 0
    entities = read_rrd(rrd)
    nodes = [v for _, v in entities["/robot/design"]["GraphNodes:node_ids"]]
    assert len(nodes[0]) == 7 and len(nodes[-1]) == 6
    assert "/robot/world/links" in entities and "/robot/velocity/achieved" in entities


def test_demo_table_on_the_fake_backend(tmp_path: Path) -> None:
    out = subprocess.run(
        [*ROBOTD, "demo", "--backend", "fake", "--design", "wnwwnw", "--segment-seconds", "1", "--no-rerun-save"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "UNTRAINED" in out.stdout or "policy" in out.stdout
    lines = out.stdout.splitlines()
    assert any(line.startswith("+yaw") for line in lines)
    assert "velocity-matching metric" in out.stdout
    assert not list(tmp_path.glob("*.rrd"))


def test_demo_refuses_an_unknown_backend(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from robotd.cli import main

    assert main(["demo", "--backend", "warp", "--no-rerun-save"]) == 2
    assert "no backend 'warp'" in capsys.readouterr().err


def test_gamepad_demo_replays_a_recorded_pad_through_teleop_and_zenoh(tmp_path: Path) -> None:
    from test_teleop_replay import drive_script, write_script

    from robotd.demo import DemoSettings, run_demo
    from robotd.telemetry import TelemetrySettings

    events = write_script(tmp_path / "pad.jsonl", drive_script())  # deadman + stick forward for 0.5 s, release
    summary = run_demo(DemoSettings(design="lnllnl", backend="fake", gamepad=True, gamepad_events=events,
                                    gamepad_seconds=1.5, telemetry=TelemetrySettings()))
    assert summary["goals"] == "gamepad" and summary["segments"] == []
    messages = [e["message"] for e in summary["events"]]
    assert any("READY -> ACTIVE" in m for m in messages), messages
    assert summary["timing"]["ticks"] == 18  # 1.5 s at 12 Hz, paced
