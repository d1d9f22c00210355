"""Calibration records, their files, and the procedures over CAN against emulated axes."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import numpy as np
import pytest

from calib.record import CalibrationError, ImuCalibration, JointCalibration, ModuleCalibration
from calib.store import ENV_VAR, CalibrationStore, calibration_dir
from modules_hw.design import Design
from modules_hw.odrive_emulator import EmulatorConfig, FirstOrderPlant
from robotd.backends.can import CanBackend
from robotd.can_hil import HilConfig, emulated_can_robot
from robotd.cli import main

DESIGN = Design.from_name("lnnnnw")


def test_record_file_round_trip(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    rec = ModuleCalibration("p1", "leg").with_joints(
        {"base": JointCalibration(0.25, -1, 8.0, 0.9), "shoulder": JointCalibration(), "elbow": JointCalibration(-3.0)}
    ).with_imu(ImuCalibration((0.01, -0.02, 0.0)))
    path = store.save(rec)
    assert path == tmp_path / "p1.json" and json.loads(path.read_text())["joints"]["base"]["direction"] == -1
    assert store.load("p1") == rec
    assert store.load("nobody") is None
    assert store.uids() == ["p1"]
    assert [p.name for p in tmp_path.iterdir()] == ["p1.json"]  # no temporary file left behind


def test_bad_records_refused(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    (tmp_path / "p2.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="p2.json"):
        store.load("p2")
    (tmp_path / "p3.json").write_text(json.dumps({"format": 1, "uid": "p3", "type": "leg",
                                                  "joints": {"base": {"offset_rad": 0}}}))
    with pytest.raises(CalibrationError, match="malformed"):
        store.load("p3")
    with pytest.raises(CalibrationError, match="direction"):
        JointCalibration(direction=2)
    with pytest.raises(CalibrationError):
        store.path("../etc/passwd")


def test_directory_resolution(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "env"))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    assert calibration_dir(tmp_path / "explicit") == tmp_path / "explicit"
    assert calibration_dir() == tmp_path / "env"
    monkeypatch.delenv(ENV_VAR)
    assert calibration_dir() == tmp_path / "xdg" / "robotd" / "calib"


def test_procedures_over_can_find_the_emulated_hardware(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    channel = f"calib-{uuid.uuid4().hex[:8]}"
    nominal = np.array([j.nominal for m in DESIGN.modules for j in DESIGN.catalog[m.type].joints])
    bias = (0.012, -0.02, 0.004)
    plant = FirstOrderPlant(DESIGN.num_joints, position=nominal)  # held at the reference pose
    cfg = HilConfig(emulator=EmulatorConfig(gyro_bias=bias), hardware_seed=3, gear=8.0)
    calib_dir = tmp_path / "calib"
    common = ["--calib-dir", str(calib_dir), "--interface", "virtual", "--channel", channel,
              "--design", DESIGN.name, "--seconds", "0.15"]
    with emulated_can_robot(DESIGN, channel, plant=plant, config=cfg) as robot:
        assert main(["calib", "check", *common]) == 1  # nothing calibrated yet
        k = 0
        for uid in ("p1", "p6"):
            n = DESIGN.catalog[DESIGN.modules[DESIGN.index(uid)].type].num_joints
            dirs = ",".join(str(m.direction) for m in robot.mechanics[k:k + n])
            assert main(["calib", "zero", *common, "--module", uid, f"--direction={dirs}", "--gear", "8"]) == 0
            k += n
        assert main(["calib", "imu", *common]) == 0
        capsys.readouterr()
        assert main(["calib", "check", *common]) == 0
        assert "checks passed" in capsys.readouterr().out
        store = CalibrationStore(calib_dir)
        found = []
        for uid in ("p1", "p6"):
            rec = store.load(uid)
            assert rec is not None
            found += [rec.joints[j.name].offset for j in DESIGN.catalog[rec.module_type].joints]
        assert found == pytest.approx([m.offset for m in robot.mechanics], abs=1e-5)
        body = store.load("body")
        assert body is not None and body.imu is not None
        assert body.imu.gyro_bias == pytest.approx(bias, abs=2e-3)
        backend = CanBackend(interface="virtual", calibration_dir=str(calib_dir))
        backend.configure(DESIGN, robot.transports)
        fb = backend.read()
        assert fb.position == pytest.approx(nominal, abs=1e-4)
        assert fb.imu.gyro == pytest.approx(np.zeros(3), abs=2e-3)
        backend.activate()  # calibrated: allowed
        backend.close()
    assert main(["calib", "show", "--calib-dir", str(calib_dir)]) == 0
    out = capsys.readouterr().out
    assert "p1 (leg" in out and "gyro bias" in out
