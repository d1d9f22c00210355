"""The teleop loop: a source of records, the state machine, a sink, a steady rate.

:func:`run_teleop` is what ``robotd teleop`` runs and what ``robotd demo
--gamepad`` can start in a thread: records come from a device
(:class:`~robotd.teleop.device.DeviceSource`) or a replayed file
(:class:`ReplaySource`), go through :class:`~robotd.teleop.core.TeleopCore`,
and the goals and E-stops it decides on go to a sink (Zenoh by default).
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from robotd.errors import ConfigError
from robotd.messages import EStop, Goal
from robotd.teleop.core import DEFAULT_GOAL_LIMITS, GoalLimits, Output, TeleopCore
from robotd.teleop.device import DeviceSource
from robotd.teleop.events import (
    DeviceRecord,
    EventRecord,
    LostRecord,
    Record,
    Recorder,
    StateRecord,
    read_records,
)
from robotd.teleop.mapping import AxisRange, Mapping, code_name, load_mapping, mapping_for_device
from robotd.teleop.publisher import Sink, ZenohSink
from robotd.teleop.replay import Clock, EndOfInput, RealClock, ReplaySource, VirtualClock

__all__ = ["TeleopConfig", "TeleopStats", "TeleopThread", "run_teleop", "ReplaySource", "limits_from_checkpoint", "DEFAULT_CONNECT"]

log = logging.getLogger("robotd.teleop")

DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)
"""Where the daemon listens by default."""

SUMMARY_EVERY_S = 10.0
"""Interval of the progress line in the log [s]."""


@dataclass(frozen=True)
class TeleopConfig:
    """Everything ``robotd teleop`` needs."""

    robot: str = "r1"
    """Robot name: goals go to ``robotd/<robot>/goal``."""
    connect: tuple[str, ...] = DEFAULT_CONNECT
    """Zenoh endpoints of the daemon (the router) to connect to as a client."""
    device: str | None = None
    """evdev device path; None picks the first device that looks like a gamepad."""
    mapping: str | None = None
    """Mapping name or TOML path; None picks one by device name (default ``xbox``)."""
    rate: float = 20.0
    """Goals per second while enabled [Hz]."""
    limits: GoalLimits = DEFAULT_GOAL_LIMITS
    """Goal limits the full stick deflection reaches (with turbo)."""
    record: Path | None = None
    """Write the raw events as JSON lines here."""
    events: Path | None = None
    """Replay this event file instead of reading a device."""
    fast: bool = False
    """Replay as fast as possible (ticks on the file's time line) instead of in real time."""
    device_poll_s: float = 0.5
    """How often to look for the device while it is gone [s]."""
    source: str = "teleop"
    """Sender name put in E-stop messages."""

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ConfigError(f"--rate must be positive, got {self.rate}")
        if not self.connect:
            raise ConfigError("give at least one Zenoh endpoint with --connect")


@dataclass
class TeleopStats:
    """What a teleop run published."""

    goals: int = 0
    """Goals published (enabled and zero)."""
    zero_goals: int = 0
    """Zero goals (enable=False) published."""
    estops: int = 0
    """E-stop engage messages."""
    resets: int = 0
    """E-stop reset messages."""
    devices_lost: int = 0
    """Times the device went away."""
    resyncs: int = 0
    """Device state re-reads after SYN_DROPPED."""
    extra: dict[str, float] = field(default_factory=dict)


def limits_from_checkpoint(ckpt_dir: Path) -> GoalLimits:
    """``goal_limits`` (max_speed, max_yaw_rate) from a checkpoint's ``manifest.json``."""
    path = ckpt_dir / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
        gl = manifest["goal_limits"]
        return GoalLimits(max_speed=float(gl["max_speed"]), max_yaw_rate=float(gl["max_yaw_rate"]))
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}; --policy takes a checkpoint directory") from exc
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ConfigError(
            f"{path} has no valid goal_limits ({exc}); give --max-speed and --max-yaw-rate instead"
        ) from exc


class _Loop:
    """One run: applies records to the core and publishes what it decides."""

    def __init__(self, config: TeleopConfig, sink: Sink, clock: Clock, recorder: Recorder | None) -> None:
        self.config = config
        self.sink = sink
        self.clock = clock
        self.recorder = recorder
        self.core: TeleopCore | None = None
        self.fixed: Mapping | None = load_mapping(config.mapping) if config.mapping else None
        self.stats = TeleopStats()
        self._next_summary = clock.stamp() + SUMMARY_EVERY_S

    def publish(self, outputs: list[Output] | Goal | None) -> None:
        items = [outputs] if isinstance(outputs, Goal) else (outputs or [])
        for msg in items:
            self.sink(msg)
            if isinstance(msg, Goal):
                self.stats.goals += 1
                self.stats.zero_goals += not msg.enable
            elif isinstance(msg, EStop):
                self.stats.estops += msg.engage
                self.stats.resets += not msg.engage

    def _ensure_core(self, name: str, ranges: dict[int, AxisRange] | None = None) -> TeleopCore:
        if self.core is None:
            mapping = self.fixed or mapping_for_device(name)
            merged = {**mapping.default_ranges(), **(ranges or {})}
            self.core = TeleopCore(mapping, self.config.limits, merged, source=self.config.source)
            log.info("mapping %s: hold %s to drive", mapping.name, code_name(mapping.buttons.enable, "BTN"))
        return self.core

    def apply(self, record: Record, source: DeviceSource | ReplaySource) -> None:
        if self.recorder is not None:
            self.recorder.write(record)
        now = self.clock.stamp()
        if isinstance(record, DeviceRecord):
            core = self._ensure_core(record.name, record.ranges)
            core.start({**core.mapping.default_ranges(), **record.ranges}, record.abs_values, record.keys)
        elif isinstance(record, EventRecord):
            core = self._ensure_core("")
            self.publish(core.handle(record.event, now))
            if core.needs_resync:
                self._resync(source)
        elif isinstance(record, StateRecord):
            self.stats.resyncs += 1
            self.publish(self._ensure_core("").resync(record.abs_values, record.keys, now))
        elif isinstance(record, LostRecord):
            self.stats.devices_lost += 1
            if self.core is not None:
                self.publish(self.core.device_lost(now))

    def _resync(self, source: DeviceSource | ReplaySource) -> None:
        state = source.read_state()
        if state is not None:
            self.apply(state, source)

    def tick(self) -> None:
        if self.core is None:
            return
        now = self.clock.stamp()
        self.publish(self.core.tick(now))
        if now >= self._next_summary:
            self._next_summary = now + SUMMARY_EVERY_S
            state = "E-STOP" if self.core.estopped else ("driving" if self.core.enabled else "idle")
            s = self.stats
            log.info("%s: %d goals, %d E-stops, device lost %d times", state, s.goals, s.estops, s.devices_lost)

    def finish(self) -> None:
        if self.core is not None:
            self.publish(self.core.stop(self.clock.stamp()))


@contextlib.contextmanager
def _open(config: TeleopConfig, sink: Sink | None) -> Iterator[Sink]:
    if sink is not None:
        yield sink
        return
    with ZenohSink(config.robot, config.connect) as zs:
        yield zs


def _source(config: TeleopConfig, stop: threading.Event) -> tuple[DeviceSource | ReplaySource, Clock]:
    if config.events is not None:
        records = read_records(config.events)
        clock: Clock = VirtualClock(records[0].t if records else 0.0) if config.fast else RealClock(stop)
        return ReplaySource(records, clock), clock
    clock = RealClock(stop)
    return DeviceSource(config.device, clock.now, config.device_poll_s), clock


def run_teleop(
    config: TeleopConfig,
    stop: threading.Event | None = None,
    sink: Sink | None = None,
    device_source: DeviceSource | None = None,
) -> TeleopStats:
    """Run teleop until ``stop`` is set (or the replayed file ends); returns what was published.

    ``sink`` replaces the Zenoh publisher (e.g. a function feeding a daemon in
    the same process, or :class:`~robotd.teleop.publisher.JsonLinesSink`).
    ``device_source`` replaces the evdev device source (its clock must be
    ``time.monotonic``), e.g. one built with other ``lister``/``opener``.
    """
    stop = stop or threading.Event()
    if device_source is not None:
        source: DeviceSource | ReplaySource = device_source
        clock: Clock = RealClock(stop)
    else:
        source, clock = _source(config, stop)
    recorder = Recorder(config.record) if config.record else None
    period = 1.0 / config.rate
    try:
        with _open(config, sink) as out:
            loop = _Loop(config, out, clock, recorder)
            _run(loop, source, clock, stop, period)
            loop.finish()
    finally:
        source.close()
        if recorder is not None:
            recorder.close()
    return loop.stats


def _run(loop: _Loop, source: DeviceSource | ReplaySource, clock: Clock, stop: threading.Event, period: float) -> None:
    next_tick = clock.now()
    while not stop.is_set():
        try:
            records = source.poll(next_tick)
        except EndOfInput:
            return
        for record in records:
            loop.apply(record, source)
        now = clock.now()
        if now >= next_tick:
            loop.tick()
            next_tick += period
            if next_tick < now:  # fell behind: skip missed ticks rather than burst
                next_tick = now + period


class TeleopThread:
    """:func:`run_teleop` in a background thread (``robotd demo --gamepad``).

    Use as a context manager or call :meth:`start` / :meth:`stop`; an error in
    the thread is raised again by :meth:`stop` rather than lost.
    """

    def __init__(self, config: TeleopConfig, sink: Sink | None = None) -> None:
        self.config = config
        self.sink = sink
        self.stop_event = threading.Event()
        self.stats: TeleopStats | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="robotd-teleop", daemon=True)

    def _main(self) -> None:
        try:
            self.stats = run_teleop(self.config, self.stop_event, self.sink)
        except BaseException as exc:  # handed to the caller by stop()
            self.error = exc
            log.error("teleop stopped: %s", exc)

    def start(self) -> TeleopThread:
        """Start the thread."""
        self._thread.start()
        return self

    @property
    def alive(self) -> bool:
        """Whether teleop is still running."""
        return self._thread.is_alive()

    def stop(self, timeout: float = 5.0) -> TeleopStats | None:
        """Stop (the zero goal goes out if driving), wait, and raise what the thread raised."""
        self.stop_event.set()
        self._thread.join(timeout)
        if self.error is not None:
            raise self.error
        return self.stats

    def __enter__(self) -> TeleopThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
