"""Record and replay event files; the device layer with a fake evdev device (no /dev/uinput here)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from evdev import AbsInfo, InputEvent, ecodes

from robotd.messages import EStop, Goal
from robotd.teleop import TeleopConfig, run_teleop
from robotd.teleop.device import DeviceError, DeviceSource, looks_like_gamepad
from robotd.teleop.events import (
    DeviceRecord,
    EventRecord,
    LostRecord,
    Record,
    Recorder,
    StateRecord,
    read_records,
)
from robotd.teleop.mapping import AxisRange

AXES = (ecodes.ABS_X, ecodes.ABS_Y, ecodes.ABS_RX)
RANGES = {c: AxisRange(-32768, 32767, 128) for c in AXES}
T0 = 1000.0


def rec(t: float, type_: int, code: int, value: int) -> EventRecord:
    sec = int(t)
    return EventRecord(t, InputEvent(sec, round((t - sec) * 1e6), type_, code, value))


def drive_script() -> list[Record]:
    """Enable + stick up at +12.5 ms, turbo at +262.5 ms, release at +512.5 ms, end at +600 ms."""
    return [
        DeviceRecord(T0, "Xbox Wireless Controller", RANGES, {c: 0 for c in AXES}, ()),
        rec(T0 + 0.0125, ecodes.EV_KEY, ecodes.BTN_TL, 1),
        rec(T0 + 0.0125, ecodes.EV_ABS, ecodes.ABS_Y, -32768),
        rec(T0 + 0.0125, ecodes.EV_SYN, ecodes.SYN_REPORT, 0),
        rec(T0 + 0.2625, ecodes.EV_KEY, ecodes.BTN_TR, 1),
        rec(T0 + 0.2625, ecodes.EV_SYN, ecodes.SYN_REPORT, 0),
        rec(T0 + 0.5125, ecodes.EV_KEY, ecodes.BTN_TL, 0),
        rec(T0 + 0.5125, ecodes.EV_SYN, ecodes.SYN_REPORT, 0),
        rec(T0 + 0.6, ecodes.EV_SYN, ecodes.SYN_REPORT, 0),
    ]


def write_script(path: Path, records: list[Record]) -> Path:
    with Recorder(path) as r:
        for record in records:
            r.write(record)
    return path


def test_record_file_round_trips(tmp_path: Path) -> None:
    records = drive_script() + [StateRecord(T0 + 0.7, {1: 5}, (310,)), LostRecord(T0 + 0.8)]
    back = read_records(write_script(tmp_path / "ev.jsonl", records))
    assert [type(r) for r in back] == [type(r) for r in records]
    assert back[0] == records[0]
    assert [(r.event.code, r.event.value, r.t) for r in back if isinstance(r, EventRecord)] == [
        (r.event.code, r.event.value, r.t) for r in records if isinstance(r, EventRecord)
    ]
    assert back[-2] == records[-2]
    first = json.loads((tmp_path / "ev.jsonl").read_text().splitlines()[0])
    assert first["kind"] == "device" and first["absinfo"][0] == {"code": 0, "min": -32768, "max": 32767,
                                                                  "flat": 128, "value": 0}


def test_replay_dry_run_json_in_a_subprocess(tmp_path: Path) -> None:
    path = write_script(tmp_path / "drive.jsonl", drive_script())
    cmd = [sys.executable, "-m", "robotd.cli", "teleop", "--events", str(path), "--fast", "--dry-run", "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    msgs = [json.loads(line) for line in res.stdout.splitlines()]
    goals = [m for m in msgs if m["kind"] == "goal"]
    # 20 Hz ticks at +50 ms ... +500 ms while enabled: 5 normal, 5 turbo, then one zero on release
    assert [round(g["vx"], 4) for g in goals] == [0.157] * 5 + [0.314] * 5 + [0.0]
    assert [g["enable"] for g in goals] == [True] * 10 + [False]
    assert [g["seq"] for g in goals] == list(range(1, 12))
    assert [round(g["stamp"] - T0, 4) for g in goals] == [round(0.05 * k, 4) for k in range(1, 11)] + [0.5125]
    assert "mapping xbox" in res.stderr


def test_replay_with_a_lost_device_and_syn_dropped(tmp_path: Path) -> None:
    script = drive_script()[:4] + [
        rec(T0 + 0.1125, ecodes.EV_SYN, ecodes.SYN_DROPPED, 0),
        rec(T0 + 0.1125, ecodes.EV_ABS, ecodes.ABS_Y, 32767),  # discarded: before the next SYN_REPORT
        rec(T0 + 0.1130, ecodes.EV_SYN, ecodes.SYN_REPORT, 0),
        StateRecord(T0 + 0.1131, {ecodes.ABS_Y: 32767}, (ecodes.BTN_TL,)),  # stick now down, still enabled
        LostRecord(T0 + 0.2125),
        rec(T0 + 0.3, ecodes.EV_SYN, ecodes.SYN_REPORT, 0),
    ]
    out: list[Goal | EStop] = []
    stats = run_teleop(TeleopConfig(events=write_script(tmp_path / "f.jsonl", script), fast=True), sink=out.append)
    vx = [round(m.vx, 4) for m in out if isinstance(m, Goal)]
    assert vx == [0.157, 0.157, -0.157, -0.157, 0.0]
    assert [m.enable for m in out if isinstance(m, Goal)] == [True] * 4 + [False]
    assert stats.resyncs == 1 and stats.devices_lost == 1 and stats.zero_goals == 1


def test_replay_in_real_time_keeps_the_timing(tmp_path: Path) -> None:
    path = write_script(tmp_path / "drive.jsonl", drive_script())
    out: list[Goal | EStop] = []
    start = time.time()
    run_teleop(TeleopConfig(events=path), sink=out.append)
    took = time.time() - start
    goals = [m for m in out if isinstance(m, Goal)]
    assert 0.55 < took < 1.5
    assert 9 <= len(goals) <= 12 and not goals[-1].enable
    gaps = [b.stamp - a.stamp for a, b in zip(goals[:-1], goals[1:-1], strict=False)]
    assert all(0.03 < g < 0.08 for g in gaps), gaps


# ---------------------------------------------------------------- fake device


class FakePad:
    """Stands in for evdev.InputDevice: a pipe makes its fd readable when events are queued."""

    def __init__(self, path: str, name: str = "Xbox Wireless Controller") -> None:
        self.path, self.name = path, name
        self._r, self._w = os.pipe()
        self.fd = self._r
        self.queue: list[InputEvent] = []
        self.keys: list[int] = []
        self.values = {c: 0 for c in AXES}
        self.unplugged = False
        self.lock = threading.Lock()

    def capabilities(self, verbose: bool = False, absinfo: bool = True) -> dict[int, list[Any]]:
        return {
            ecodes.EV_ABS: [(c, AbsInfo(self.values[c], -32768, 32767, 16, 128, 0)) for c in AXES],
            ecodes.EV_KEY: [ecodes.BTN_SOUTH, ecodes.BTN_EAST, ecodes.BTN_TL, ecodes.BTN_TR, ecodes.BTN_START],
        }

    def push(self, *events: tuple[int, int, int]) -> None:
        now = time.time()
        with self.lock:
            for type_, code, value in events + ((ecodes.EV_SYN, ecodes.SYN_REPORT, 0),):
                self.queue.append(InputEvent(int(now), int((now % 1) * 1e6), type_, code, value))
        os.write(self._w, b"x")

    def unplug(self) -> None:
        self.unplugged = True
        os.write(self._w, b"x")

    def read(self) -> Iterator[InputEvent]:
        if self.unplugged:
            raise OSError(19, "No such device")
        os.read(self._r, 4096)
        with self.lock:
            events, self.queue = self.queue, []
        return iter(events)

    def absinfo(self, axis_num: int) -> AbsInfo:
        return AbsInfo(self.values[axis_num], -32768, 32767, 16, 128, 0)

    def active_keys(self, verbose: bool = False) -> list[int]:
        return list(self.keys)

    def close(self) -> None:
        for fd in (self._r, self._w):
            try:
                os.close(fd)
            except OSError:
                pass


class Bench:
    """A plugged / unplugged slot for fake pads and a thread running teleop on it."""

    def __init__(self, tmp_path: Path) -> None:
        self.pad: FakePad | None = None
        self.out: list[Goal | EStop] = []
        self.stop = threading.Event()
        self.record = tmp_path / "rec.jsonl"
        source = DeviceSource(None, time.monotonic, poll_s=0.05, lister=self.lister, opener=self.opener)
        config = TeleopConfig(record=self.record, rate=50.0)
        self.thread = threading.Thread(target=run_teleop, args=(config, self.stop, self.out.append, source))

    def lister(self) -> list[str]:
        return ["/dev/input/event7"] if self.pad is not None else []

    def opener(self, path: str) -> FakePad:
        if self.pad is None:
            raise OSError(2, "No such file")
        return self.pad

    def plug(self, pad: FakePad) -> FakePad:
        self.pad = pad
        return pad

    def wait_for(self, pred: Any, timeout: float = 3.0) -> None:
        end = time.time() + timeout
        while not pred():
            assert time.time() < end, f"timed out; got {self.out[-5:]}"
            time.sleep(0.01)

    def goals(self) -> list[Goal]:
        return [m for m in self.out if isinstance(m, Goal)]


def test_device_unplug_zero_at_once_then_comes_back(tmp_path: Path) -> None:
    bench = Bench(tmp_path)
    pad = bench.plug(FakePad("/dev/input/event7"))
    bench.thread.start()
    try:
        time.sleep(0.1)
        pad.push((ecodes.EV_KEY, ecodes.BTN_TL, 1), (ecodes.EV_ABS, ecodes.ABS_Y, -32768))
        bench.wait_for(lambda: len(bench.goals()) >= 5)
        bench.pad = None
        t_unplug = time.time()
        pad.unplug()
        bench.wait_for(lambda: not bench.goals()[-1].enable)
        zero = bench.goals()[-1]
        assert zero.stamp - t_unplug < 0.05  # at once, not at the next staleness timeout
        n = len(bench.out)
        time.sleep(0.2)
        assert len(bench.out) == n  # nothing while the pad is gone
        pad2 = FakePad("/dev/input/event7")
        pad2.keys, pad2.values[ecodes.ABS_Y] = [ecodes.BTN_TL], -32768  # comes back with enable held
        bench.plug(pad2)
        time.sleep(0.3)
        assert len(bench.out) == n  # held enable from before does not count
        pad2.push((ecodes.EV_KEY, ecodes.BTN_TL, 0))
        pad2.push((ecodes.EV_KEY, ecodes.BTN_TL, 1))
        bench.wait_for(lambda: bench.goals()[-1].enable and len(bench.goals()) > n + 2)
        assert bench.goals()[-1].vx == pytest.approx(0.157, rel=1e-3)
    finally:
        bench.stop.set()
        bench.thread.join(5)
    kinds = [json.loads(line)["kind"] for line in bench.record.read_text().splitlines()]
    assert kinds[0] == "device" and kinds.count("device") == 2 and kinds.count("lost") == 1


def test_device_syn_dropped_rereads_the_state(tmp_path: Path) -> None:
    bench = Bench(tmp_path)
    pad = bench.plug(FakePad("/dev/input/event7"))
    bench.thread.start()
    try:
        time.sleep(0.1)
        pad.push((ecodes.EV_KEY, ecodes.BTN_TL, 1), (ecodes.EV_ABS, ecodes.ABS_Y, -32768))
        bench.wait_for(lambda: len(bench.goals()) >= 3)
        pad.keys, pad.values[ecodes.ABS_Y] = [ecodes.BTN_TL, ecodes.BTN_EAST], 0  # E-stop pressed in the gap
        pad.push((ecodes.EV_SYN, ecodes.SYN_DROPPED, 0), (ecodes.EV_ABS, ecodes.ABS_Y, 12345))
        bench.wait_for(lambda: any(isinstance(m, EStop) for m in bench.out))
        time.sleep(0.1)
    finally:
        bench.stop.set()
        bench.thread.join(5)
    estops = [m for m in bench.out if isinstance(m, EStop)]
    assert len(estops) == 1 and estops[0].engage
    assert not bench.goals()[-1].enable and sum(not g.enable for g in bench.goals()) == 1
    state = [json.loads(line) for line in bench.record.read_text().splitlines() if '"state"' in line]
    assert state and state[0]["keys"] == [ecodes.BTN_TL, ecodes.BTN_EAST]


def test_looks_like_gamepad() -> None:
    pad = FakePad("x")
    try:
        assert looks_like_gamepad(pad.capabilities())
        keyboard = {ecodes.EV_KEY: [ecodes.KEY_A, ecodes.KEY_B]}
        touchpad = {ecodes.EV_ABS: [(0, None), (1, None)], ecodes.EV_KEY: [ecodes.BTN_TOUCH, ecodes.BTN_LEFT]}
        assert not looks_like_gamepad(keyboard) and not looks_like_gamepad(touchpad)
    finally:
        pad.close()


def _dry_run(path: Path, *extra: str) -> list[dict[str, Any]]:
    cmd = [sys.executable, "-m", "robotd.cli", "teleop", "--events", str(path), "--fast", "--dry-run", "--json", *extra]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return [json.loads(line) for line in res.stdout.splitlines()]


def test_goal_limits_from_a_checkpoint_manifest_and_flags(tmp_path: Path) -> None:
    path = write_script(tmp_path / "drive.jsonl", drive_script())
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    limits = {"max_speed": 0.75, "max_yaw_rate": 0.75, "dt": 1 / 12, "horizon": 20.0}
    (ckpt / "manifest.json").write_text(json.dumps({"goal_limits": limits}))
    vx = [round(m["vx"], 4) for m in _dry_run(path, "--policy", str(ckpt))]
    assert vx == [0.375] * 5 + [0.75] * 5 + [0.0]
    vx = [round(m["vx"], 4) for m in _dry_run(path, "--max-speed", "0.2", "--rate", "10")]
    assert vx == [0.1] * 2 + [0.2] * 3 + [0.0]  # 10 Hz ticks at +100 ... +500 ms
    (ckpt / "manifest.json").write_text("{}")
    res = subprocess.run([sys.executable, "-m", "robotd.cli", "teleop", "--events", str(path), "--dry-run",
                          "--policy", str(ckpt)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "no valid goal_limits" in res.stderr


def test_interrupt_sends_the_zero_goal(tmp_path: Path) -> None:
    script = drive_script()[:4] + [rec(T0 + 30.0, ecodes.EV_SYN, ecodes.SYN_REPORT, 0)]  # held for 30 s
    path = write_script(tmp_path / "long.jsonl", script)
    cmd = [sys.executable, "-m", "robotd.cli", "teleop", "--events", str(path), "--dry-run", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    first = json.loads(proc.stdout.readline())  # driving
    proc.send_signal(signal.SIGINT)
    rest, err = proc.communicate(timeout=10)
    msgs = [first] + [json.loads(line) for line in rest.splitlines()]
    assert proc.returncode == 0, err
    assert first["enable"] and not msgs[-1]["enable"] and sum(not m["enable"] for m in msgs) == 1


def test_a_named_device_that_is_not_a_gamepad_is_refused() -> None:
    class Keyboard(FakePad):
        def capabilities(self, verbose: bool = False, absinfo: bool = True) -> dict[int, list[Any]]:
            return {ecodes.EV_KEY: [ecodes.KEY_A, ecodes.KEY_B]}

    kbd = Keyboard("/dev/input/event3", "AT Translated Set 2 keyboard")
    source = DeviceSource("/dev/input/event3", time.monotonic, lister=lambda: [kbd.path], opener=lambda p: kbd)
    with pytest.raises(DeviceError, match="does not look like a gamepad"):
        run_teleop(TeleopConfig(device=kbd.path), sink=lambda m: None, device_source=source)


def test_bad_event_files_name_the_line() -> None:
    from robotd.teleop.events import EventFileError, parse_records

    good = '{"kind": "event", "t": 1.0, "type": 1, "code": 310, "value": 1}'
    cases = {
        '{"kind": "event", "t": 1.0}': "f:2: record lacks the field 'type'",
        "{nope": "f:2: not a valid record",
        "[1, 2]": "f:2: expected a JSON object",
        '{"kind": "wobble", "t": 1}': "unknown record kind 'wobble'",
        '{"kind": "device", "t": 1, "absinfo": [{"code": 0, "min": 5, "max": 5}]}': "f:2: axis range needs max > min",
    }
    for line, message in cases.items():
        with pytest.raises(EventFileError, match=message):
            parse_records([good, line], "f")
