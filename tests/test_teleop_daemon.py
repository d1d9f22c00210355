"""End to end: a replayed pad drives the real daemon over Zenoh; killing teleop zeroes the robot."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from evdev import ecodes
from test_teleop_replay import T0, drive_script, rec, write_script

from modules_hw.agent import EmulatedModules, descriptors_for
from modules_hw.design import Design
from robotd.backends.fake import FakeBackend
from robotd.control import ControlSettings, State, TickRecord
from robotd.daemon import Daemon, DaemonSettings
from robotd.policy_source import GnnPolicySource
from robotd.zenoh_config import ZenohSettings, client_config

GOAL_TIMEOUT = 0.5


def wait_for(pred: Callable[[], bool], timeout: float, what: str) -> float:
    start = time.monotonic()
    while not pred():
        assert time.monotonic() - start < timeout, f"timed out waiting for {what}"
        time.sleep(0.005)
    return time.monotonic()


@dataclass
class Running:
    """A daemon ticking in a thread with emulated modules of a design, READY."""

    endpoint: str
    daemon: Daemon
    records: list[TickRecord]


@pytest.fixture()
def running(tmp_path: Path) -> Iterator[Running]:
    endpoint = f"unixsock-stream/{tmp_path / 'd.sock'}"
    settings = DaemonSettings(
        robot="r1", zenoh=ZenohSettings(listen=(endpoint,)), control=ControlSettings(goal_timeout=GOAL_TIMEOUT)
    )
    records: list[TickRecord] = []
    stop = threading.Event()
    daemon = Daemon(settings, FakeBackend(), GnnPolicySource.fresh())
    daemon.controller.sink = records.append
    modules = EmulatedModules(descriptors_for(Design.from_name("wnwwnw"), "r1"), lambda: client_config([endpoint]))
    with daemon, modules:
        loop = threading.Thread(target=daemon.run, args=(stop,))
        loop.start()
        try:
            wait_for(lambda: daemon.state == State.READY, 10, "READY")
            yield Running(endpoint, daemon, records)
        finally:
            stop.set()
            loop.join(10)


def teleop_cmd(events: Path, endpoint: str) -> list[str]:
    return [sys.executable, "-m", "robotd.cli", "teleop", "--events", str(events), "--connect", endpoint]


@pytest.mark.slow
def test_teleop_drives_the_daemon_and_its_death_zeroes_the_robot(running: Running, tmp_path: Path) -> None:
    daemon, records = running.daemon, running.records
    # pad: deadman + stick forward for 30 s (killed long before)
    held = write_script(tmp_path / "held.jsonl", drive_script()[:4] + [rec(T0 + 30, ecodes.EV_SYN, ecodes.SYN_REPORT, 0)])
    teleop = subprocess.Popen(teleop_cmd(held, running.endpoint), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: daemon.state == State.ACTIVE and bool(records) and records[-1].goal_valid, 15, "ACTIVE")
        time.sleep(0.5)
        driven = records[-1]
        assert driven.goal[0] == pytest.approx(0.157, rel=1e-3) and driven.goal[1:].tolist() == [0.0, 0.0]
        assert driven.command is not None and np.abs(driven.command.velocity).max() > 0
        teleop.send_signal(signal.SIGKILL)  # gone without a word: no zero goal from teleop
        killed = time.monotonic()
        teleop.wait(5)
        n = len(records)
        wait_for(lambda: any(not r.goal_valid for r in records[n - 1:]), 3, "zero after kill")
        i = next(i for i in range(n - 1, len(records)) if not records[i].goal_valid)
        first_zero, last_driven = records[i], records[i - 1]
        assert first_zero.command is not None and not np.any(first_zero.command.velocity)
        assert not np.any(first_zero.command.torque)
        after = first_zero.time - killed  # on the daemon's own (monotonic) clock
        # stale GOAL_TIMEOUT after the daemon took in the last goal (sent up to 1/20 s before the kill),
        # zero at the next tick (1/12 s); the rest is slack for a loaded 2-core machine
        assert GOAL_TIMEOUT - 0.1 < after < GOAL_TIMEOUT + 0.4, after
        print(f"teleop killed -> zero command after {after:.3f} s (goal timeout {GOAL_TIMEOUT} s, "
              f"tick gap {first_zero.time - last_driven.time:.3f} s)")
    finally:
        if teleop.poll() is None:
            teleop.kill()
        teleop.wait(5)


@pytest.mark.slow
def test_pad_estop_latches_the_daemon_and_reset_releases_it(running: Running, tmp_path: Path) -> None:
    daemon = running.daemon
    script = drive_script()[:4] + [
        rec(T0 + 0.6, ecodes.EV_KEY, ecodes.BTN_EAST, 1),  # E-stop while driving
        rec(T0 + 0.65, ecodes.EV_KEY, ecodes.BTN_EAST, 0),
        rec(T0 + 0.9, ecodes.EV_KEY, ecodes.BTN_TL, 0),
        rec(T0 + 1.2, ecodes.EV_KEY, ecodes.BTN_START, 1),  # reset
        rec(T0 + 1.25, ecodes.EV_KEY, ecodes.BTN_START, 0),
        rec(T0 + 1.6, ecodes.EV_SYN, ecodes.SYN_REPORT, 0),
    ]
    res = subprocess.run(teleop_cmd(write_script(tmp_path / "e.jsonl", script), running.endpoint),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    wait_for(lambda: daemon.state == State.READY, 3, "READY after the reset")
    states = [e.data.get("state") for e in daemon.events if e.kind == "state"]
    assert states[-3:] == ["ACTIVE", "SAFE_STOP", "READY"], states
