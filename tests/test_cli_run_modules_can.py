"""``robotd modules --backend can``: emulated ODrive axes + PyBullet on a bus, found and driven by the daemon.

The modules command runs in a thread of this process on the python-can ``virtual`` interface (a
vcan bus would need root); the daemon's can backend sits on the same channel, over real Zenoh.
"""

from __future__ import annotations

import os
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from test_discovery import endpoint, label, serve_until  # noqa: F401

from modules_hw import odrive as od
from robotd.backends.can import CanBackend
from robotd.cli import main
from robotd.control import State
from robotd.daemon import Daemon, DaemonSettings
from robotd.messages import Goal
from robotd.policy_source import RunnerPolicySource
from robotd.zenoh_config import ZenohSettings

ROBOT = "hil1"
TICK = 1.0 / 12.0


def heartbeat_nodes(channel: str, seconds: float = 0.35) -> set[int]:
    """Node ids whose heartbeats appear on ``channel`` (every 100 ms per axis)."""
    bus = can.Bus(interface="virtual", channel=channel)
    nodes, end = set(), time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            msg = bus.recv(timeout=0.05)
            if msg is not None and (msg.arbitration_id & 0x1F) == od.Cmd.HEARTBEAT:
                nodes.add(msg.arbitration_id >> 5)
    finally:
        bus.shutdown()
    return nodes


def drive(daemon: Daemon, ticks: int) -> list[np.ndarray]:
    """Enable and tick on the wall clock; the joint velocities read back."""
    daemon.step(Goal(vx=0.2, enable=False))
    velocities = []
    for _ in range(ticks):
        record = daemon.step(Goal(vx=0.2, enable=True))
        assert daemon.state == State.ACTIVE, [e.message for e in daemon.events[-3:]]
        assert record.feedback is not None
        velocities.append(record.feedback.velocity)
        daemon.service(time.monotonic() + TICK)
    return velocities


def test_modules_backend_can_is_found_and_driven_by_the_daemon(
    tmp_path: Path, endpoint: str, monkeypatch: pytest.MonkeyPatch  # noqa: F811
) -> None:
    channel, calib = f"mod-{uuid.uuid4().hex[:8]}", tmp_path / "calib"
    read_end, write_end = os.pipe()
    monkeypatch.setattr(sys, "stdin", os.fdopen(read_end))
    result: list[int] = []
    argv = ["modules", "--design", "lnnnnw", "--robot", ROBOT, "--connect", endpoint, "--backend", "can",
            "--can-interface", "virtual", "--can-channel", channel, "--calib-dir", str(calib), "--duration", "60",
            "--can-watchdog", "2"]  # not a watchdog test; stalls of 0.3-0.4 s were seen on a loaded machine
    settings = DaemonSettings(robot=ROBOT, zenoh=ZenohSettings(listen=(endpoint,)))
    # not a staleness test: a loaded CI machine can starve the emulator thread past the 0.1 s default
    backend = CanBackend(interface="virtual", calibration_dir=str(calib), feedback_timeout_s=1.0,
                         heartbeat_timeout_s=1.0)
    with Daemon(settings, backend, RunnerPolicySource.fresh()) as daemon:
        agents = threading.Thread(target=lambda: result.append(main(argv)), daemon=True)
        agents.start()
        try:
            serve_until(daemon, lambda: label(daemon) == "lnnnnw" and daemon.state == State.READY, 20.0,
                        "the whole design on the bus")
            velocities = drive(daemon, 12)
            assert np.abs(np.array(velocities[3:])).max() > 0.05, "the emulated joints move"
            os.write(write_end, b"unplug 6\n")
            serve_until(daemon, lambda: label(daemon) == "lnnnnn" and daemon.state == State.READY, 10.0,
                        "the smaller design")
            assert len(drive(daemon, 6)[-1]) == 3
            assert heartbeat_nodes(channel) == {1, 2, 3}, "the wheel's axes left the bus"
        finally:
            os.write(write_end, b"quit\n")
            agents.join(timeout=15)
            os.close(write_end)
    assert result == [0]
    assert not any(e.kind == "fault" for e in daemon.events), [e.message for e in daemon.events]
