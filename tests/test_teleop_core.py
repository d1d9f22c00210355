"""Teleop state machine: evdev InputEvent sequences through the mapping (no device needed)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from evdev import InputEvent, ecodes

from robotd.errors import ConfigError
from robotd.messages import EStop, Goal
from robotd.teleop import GoalLimits, TeleopCore, builtin_mapping_names, deadzone_1d, load_mapping
from robotd.teleop import mapping as mapping_module
from robotd.teleop.mapping import AxisRange, mapping_for_device

XBOX = load_mapping("xbox")
B = XBOX.buttons
RANGES = {c: AxisRange(-32768, 32767, 128) for c in (ecodes.ABS_X, ecodes.ABS_Y, ecodes.ABS_RX)}
LIMITS = GoalLimits(0.314, 1.1)


def ev(type_: int, code: int, value: int, t: float = 0.0) -> InputEvent:
    return InputEvent(int(t), int((t % 1) * 1e6), type_, code, value)


def key(code: int, down: bool) -> InputEvent:
    return ev(ecodes.EV_KEY, code, 1 if down else 0)


def axis(code: int, value: int) -> InputEvent:
    return ev(ecodes.EV_ABS, code, value)


SYN = ev(ecodes.EV_SYN, ecodes.SYN_REPORT, 0)


def make_core() -> TeleopCore:
    core = TeleopCore(XBOX, LIMITS, RANGES)
    core.start(RANGES, {}, [])
    return core


def feed(core: TeleopCore, *events: InputEvent, now: float = 0.0) -> list[Goal | EStop]:
    out: list[Goal | EStop] = []
    for e in events:
        out.extend(core.handle(e, now))
    return out


def raw_for(x: float) -> int:
    """Raw ABS value for a normalised deflection x in [-1, 1] on RANGES."""
    return round(-0.5 + x * 32767.5)


def test_deadzone_rescales_without_a_jump_at_its_edge() -> None:
    core = make_core()
    feed(core, key(B.enable, True))
    dead = XBOX.deadzone
    speeds = []
    for i in range(401):
        x = i / 400  # stick pushed up from centre to the end, in fine steps
        feed(core, axis(ecodes.ABS_Y, raw_for(-x)))
        speeds.append(core.velocities()[0])
    step_out = max(b - a for a, b in zip(speeds, speeds[1:], strict=False))
    full = LIMITS.max_speed * XBOX.normal_scale
    assert all(s == 0.0 for s, i in zip(speeds, range(401), strict=True) if i / 400 <= dead - 1e-3)
    # largest change between neighbouring inputs is one input step rescaled, never a jump
    assert step_out == pytest.approx(full / 400 / (1 - dead), rel=0.05)
    assert all(b >= a for a, b in zip(speeds, speeds[1:], strict=False))
    assert speeds[-1] == pytest.approx(full, rel=1e-4)
    assert deadzone_1d(dead + 1e-9, dead) == pytest.approx(0.0, abs=1e-8)


def test_scaling_signs_and_turbo() -> None:
    core = make_core()
    feed(core, key(B.enable, True), axis(ecodes.ABS_Y, -32768))  # stick up
    g = core.tick(1.0)
    assert g is not None and g.enable and g.vx == pytest.approx(0.157, rel=1e-4) and abs(g.vy) < 1e-4
    feed(core, key(B.turbo, True))
    g = core.tick(1.05)
    assert g is not None and g.vx == pytest.approx(0.314, rel=1e-4)
    feed(core, axis(ecodes.ABS_Y, 0), axis(ecodes.ABS_X, -32768))  # stick left -> +vy
    g = core.tick(1.1)
    assert g is not None and g.vy == pytest.approx(0.314, rel=1e-4) and abs(g.vx) < 1e-4
    feed(core, axis(ecodes.ABS_X, 0), axis(ecodes.ABS_RX, -32768))  # right stick left -> +wz (CCW)
    g = core.tick(1.15)
    assert g is not None and g.wz == pytest.approx(1.1, rel=1e-4)
    feed(core, key(B.turbo, False), axis(ecodes.ABS_RX, 32767))
    g = core.tick(1.2)
    assert g is not None and g.wz == pytest.approx(-0.55, rel=1e-4)


def test_diagonal_stays_within_the_speed_limit() -> None:
    core = make_core()
    feed(core, key(B.enable, True), key(B.turbo, True), axis(ecodes.ABS_X, 32767), axis(ecodes.ABS_Y, 32767))
    g = core.tick(0.0)
    assert g is not None
    g.check_limits(LIMITS.max_speed, LIMITS.max_yaw_rate)
    assert math.hypot(g.vx, g.vy) == pytest.approx(0.314, rel=1e-4)
    assert g.vx < 0 and g.vy < 0  # down-right: backwards and to the right


def test_deadman_and_release_gives_exactly_one_zero_goal() -> None:
    core = make_core()
    feed(core, axis(ecodes.ABS_Y, -32768))
    assert [core.tick(t) for t in (0.0, 0.05)] == [None, None]  # stick alone does not move
    feed(core, key(B.enable, True))
    goals = [core.tick(0.1 + 0.05 * i) for i in range(5)]
    assert all(g is not None and g.enable and g.vx > 0 for g in goals)
    out = feed(core, key(B.enable, False), now=0.4)
    assert len(out) == 1 and isinstance(out[0], Goal)
    zero = out[0]
    assert not zero.enable and (zero.vx, zero.vy, zero.wz) == (0.0, 0.0, 0.0) and zero.stamp == 0.4
    assert [core.tick(0.45 + 0.05 * i) for i in range(10)] == [None] * 10
    seqs = [g.seq for g in goals if g is not None] + [zero.seq]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_enable_held_at_start_must_be_released_first() -> None:
    core = TeleopCore(XBOX, LIMITS, RANGES)
    core.start(RANGES, {ecodes.ABS_Y: -32768}, [B.enable])
    assert core.tick(0.0) is None
    feed(core, key(B.enable, False), key(B.enable, True))
    g = core.tick(0.05)
    assert g is not None and g.enable and g.vx > 0


def test_estop_latches_until_reset_and_needs_a_fresh_enable() -> None:
    core = make_core()
    feed(core, key(B.enable, True), axis(ecodes.ABS_Y, -32768))
    assert core.tick(0.0) is not None
    out = feed(core, key(B.estop, True), now=0.02)
    assert isinstance(out[0], EStop) and out[0].engage
    assert [type(o) for o in out] == [EStop, Goal] and not out[1].enable  # type: ignore[union-attr]
    assert feed(core, key(B.estop, False)) == []
    assert core.tick(0.05) is None and core.estopped
    (reset,) = feed(core, key(ecodes.BTN_START, True), now=0.1)
    assert isinstance(reset, EStop) and not reset.engage and reset.seq == out[0].seq + 1
    assert core.tick(0.15) is None  # enable still held since before the reset
    feed(core, key(ecodes.BTN_START, False), key(B.enable, False), key(B.enable, True))
    assert core.tick(0.2) is not None


def test_syn_dropped_discards_until_report_then_resyncs() -> None:
    core = make_core()
    feed(core, key(B.enable, True), axis(ecodes.ABS_Y, -32768))
    assert core.tick(0.0) is not None
    drop = ev(ecodes.EV_SYN, ecodes.SYN_DROPPED, 0)
    assert feed(core, drop, axis(ecodes.ABS_Y, 32767), key(B.enable, False)) == []
    assert not core.needs_resync
    feed(core, SYN)
    assert core.needs_resync
    # the kernel state says: enable released during the drop, E-stop pressed
    out = core.resync({ecodes.ABS_Y: 0}, [B.estop], now=0.1)
    assert not core.needs_resync
    kinds = [(type(o).__name__, getattr(o, "engage", getattr(o, "enable", None))) for o in out]
    assert kinds == [("Goal", False), ("EStop", True)]
    assert core.tick(0.15) is None


def test_device_lost_sends_zero_and_needs_a_fresh_enable() -> None:
    core = make_core()
    feed(core, key(B.enable, True), axis(ecodes.ABS_Y, -32768))
    assert core.tick(0.0) is not None
    zero = core.device_lost(0.01)
    assert not zero.enable and zero.vx == 0.0
    assert core.tick(0.05) is None
    core.start(RANGES, {ecodes.ABS_Y: -32768}, [B.enable])  # back, enable still held
    assert core.tick(0.1) is None


def test_builtin_mappings_agree_on_signs() -> None:
    assert set(builtin_mapping_names()) >= {"xbox", "playstation", "f710"}
    for name in builtin_mapping_names():
        m = load_mapping(name)
        ranges = m.default_ranges()
        core = TeleopCore(m, LIMITS, ranges)
        core.start(ranges, {}, [])
        up, left = ranges[m.vx.code].min, ranges[m.vy.code].min
        feed(core, key(m.buttons.enable, True), axis(m.vx.code, up), axis(m.wz.code, ranges[m.wz.code].min))
        g = core.tick(0.0)
        assert g is not None and g.vx > 0.15 and g.wz > 0.5, name
        feed(core, axis(m.vx.code, (ranges[m.vx.code].min + ranges[m.vx.code].max) // 2), axis(m.vy.code, left))
        g = core.tick(0.05)
        assert g is not None and g.vy > 0.15 and abs(g.vx) < 0.01, name


def test_mapping_for_device_names() -> None:
    assert mapping_for_device("Xbox Wireless Controller").name == "xbox"
    assert mapping_for_device("Sony Interactive Entertainment Wireless Controller").name == "playstation"
    assert mapping_for_device("DualSense Wireless Controller").name == "playstation"
    assert mapping_for_device("Logitech Logitech Cordless RumblePad 2").name == "f710"
    assert mapping_for_device("Logitech Gamepad F710").name == "xbox"
    assert mapping_for_device("Some Generic Pad").name == "xbox"


def test_bad_mappings_are_refused_with_a_reason(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown mapping 'nes'"):
        load_mapping("nes")
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n')
    with pytest.raises(ConfigError, match="missing table"):
        load_mapping(str(bad))
    xbox_text = (Path(mapping_module.__file__).parent / "mappings" / "xbox.toml").read_text()
    bad.write_text(xbox_text.replace('"BTN_TL"', '"BTN_NOPE"'))
    with pytest.raises(ConfigError, match="BTN_NOPE"):
        load_mapping(str(bad))
    with pytest.raises(ConfigError, match="ABS_Y, ABS_RX"):
        TeleopCore(XBOX, LIMITS, {ecodes.ABS_X: RANGES[ecodes.ABS_X]})
