"""Telemetry of the can backend's bus figures (``Feedback.info``), read back from the .rrd file."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

from test_telemetry import read_rrd, scalars

from modules_hw.design import Design
from modules_hw.odrive_emulator import FirstOrderPlant
from robotd.backends.can import CanBackend
from robotd.can_hil import emulated_can_robot
from robotd.control import Controller, State, TickRecord
from robotd.policy_source import RunnerPolicySource
from robotd.telemetry import Telemetry, TelemetrySettings

DESIGN = Design.from_name("lnnnnw")


def test_can_bus_figures_are_logged_per_tick(tmp_path: Path) -> None:
    channel = f"tele-{uuid.uuid4().hex[:8]}"
    path = tmp_path / "can.rrd"
    telemetry = Telemetry(TelemetrySettings(save=path))
    records: list[TickRecord] = []

    def sink(r: TickRecord) -> None:
        records.append(r)
        telemetry.submit(r)

    with emulated_can_robot(DESIGN, channel, plant=FirstOrderPlant(DESIGN.num_joints),
                            calibration_dir=tmp_path / "calib") as robot:
        # not a staleness test: a loaded CI machine can starve the emulator thread past the 0.1 s default
        backend = CanBackend(interface="virtual", calibration_dir=str(robot.calibration_dir),
                             feedback_timeout_s=1.0, heartbeat_timeout_s=1.0)
        ctl = Controller(backend, RunnerPolicySource.fresh(seed=0), sink=sink)
        ctl.set_design(DESIGN, robot.transports)
        assert ctl.state == State.READY
        for _ in range(6):  # READY ticks read feedback (and its bus figures) too
            ctl.tick()
            time.sleep(0.02)
        backend.close()
    telemetry.close()
    rrd = read_rrd(path)
    logged = [r for r in records if r.feedback is not None]
    assert len(logged) == 6
    for name in ("can_bus_load", "can_bits_per_tick", "can_frames_per_tick", "can_decode_errors"):
        values = scalars(rrd, f"/robot/backend/{name}")
        assert values == {r.tick: r.feedback.info[name] for r in logged}, name  # type: ignore[union-attr]
    frames = scalars(rrd, "/robot/backend/can_frames_per_tick")
    # 5 axes: encoder every 10 ms + heartbeat every 100 ms, IMU every 10 ms: dozens of frames per 20 ms tick
    assert all(v > 0 for t, v in frames.items() if t > 1) and sum(v for t, v in frames.items() if t > 1) > 50
    assert all(0 < v < 1 for t, v in scalars(rrd, "/robot/backend/can_bus_load").items() if t > 1)
