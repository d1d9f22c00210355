"""`robotd demo --json` as a user runs it: a subprocess with a short schedule."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_telemetry import read_rrd

from modules_hw.design import Design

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
    from policy.mbrl_config import sim_of_manifest
    from robotd.policy_source import SHIPPED_POLICY

    shipped = json.loads((SHIPPED_POLICY / "manifest.json").read_text())
    assert summary["world"] == sim_of_manifest(shipped).describe(), "the shipped policy's training world"
    assert summary["heading_hold"] == shipped["inference"]["heading_hold"], "the daemon runs the checkpoint's hold"
    assert summary["heading_turn_cap"] == shipped["inference"].get("heading_turn_cap"), "and the checkpoint's cap"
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


def _soft_policy(path: Path) -> Path:
    """A fresh policy checkpoint whose manifest says it was trained with soft contacts of 3e4 N/m."""
    from policy.checkpoint import fresh_policy_checkpoint

    ckpt = fresh_policy_checkpoint(path)
    manifest = json.loads((ckpt / "manifest.json").read_text())
    manifest["train_config"] = {"sim": {"contact_stiffness": 30000.0, "contact_damping": 300.0}}
    (ckpt / "manifest.json").write_text(json.dumps(manifest))
    return ckpt


def test_the_demo_simulates_the_world_its_policy_was_trained_in(tmp_path: Path) -> None:
    from modules_hw.backend import JointCommand
    from robotd.demo import DemoSettings, create_demo_rig, run_demo
    from robotd.telemetry import TelemetrySettings
    from sim_backend.env import SimConfig

    soft = SimConfig(contact_stiffness=3e4)
    summary = run_demo(DemoSettings(design="wwwwww", policy=_soft_policy(tmp_path / "policy"), segment_seconds=0.5,
                                    settle_seconds=0.2, telemetry=TelemetrySettings()))
    assert summary["world"] == "soft contacts (30000 N/m, 300 N s/m)" and summary["ticks"] > 30
    # both simulated rigs build that world: the sim backend and the PyBullet behind the emulated ODrives
    d = Design.from_name("wwwwww")
    rig = create_demo_rig("sim", d, DemoSettings(sim=soft))
    try:
        rig.backend.configure(d)
        rig.backend.activate()
        for _ in range(12):
            rig.backend.write(JointCommand(np.zeros(d.num_joints), np.zeros(d.num_joints)))
        loads = rig.backend.env.ground_loads()  # type: ignore[attr-defined]
        assert max(loads.values()) < 2 * min(loads.values())  # soft: shared out evenly (rigid: 1.1 to 52.6 N)
    finally:
        rig.backend.close()
        rig.close()
    can = create_demo_rig("can", d, DemoSettings(backend="can", sim=soft))
    try:
        env = can.backend.robot.plant.env  # type: ignore[attr-defined]
        assert env.config == SimConfig(physics_dt=1 / 240, substeps=1, contact_stiffness=3e4)
    finally:
        can.backend.close()
        can.close()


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
