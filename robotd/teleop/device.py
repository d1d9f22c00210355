"""The evdev device layer: find a gamepad, read its events, survive unplugging.

Thin on purpose: everything that decides what to publish is in
:mod:`robotd.teleop.core`. :class:`DeviceSource` turns a device into the
records of :mod:`robotd.teleop.events` (``device``, ``event``, ``lost``)
and re-reads the device state on request (after ``SYN_DROPPED``).
"""

from __future__ import annotations

import errno
import glob
import logging
import os
import re
import select
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol

import evdev
from evdev import InputEvent, ecodes

from robotd.errors import RobotdError
from robotd.teleop.events import DeviceRecord, EventRecord, LostRecord, Record, StateRecord, event_time
from robotd.teleop.mapping import AxisRange

__all__ = [
    "DeviceError",
    "DeviceLike",
    "DeviceSource",
    "looks_like_gamepad",
    "find_gamepad",
    "device_record",
    "describe_devices",
    "list_event_devices",
]

log = logging.getLogger("robotd.teleop")

_GAMEPAD_BUTTONS = range(ecodes.BTN_JOYSTICK, ecodes.BTN_THUMBR + 1)  # BTN_TRIGGER..BTN_THUMBR
"""Joystick (0x120-0x12f) and gamepad (0x130-0x13e) button codes."""


class DeviceError(RobotdError):
    """No usable gamepad, or a named device that is not one."""


class DeviceLike(Protocol):
    """What we use of ``evdev.InputDevice`` (a fake in tests has the same members)."""

    path: str
    name: str
    fd: int

    def capabilities(self, verbose: bool = False, absinfo: bool = True) -> dict[int, list[Any]]: ...
    def read(self) -> Iterator[InputEvent]: ...
    def absinfo(self, axis_num: int) -> evdev.AbsInfo: ...
    def active_keys(self, verbose: bool = False) -> list[int]: ...
    def close(self) -> None: ...


Opener = Callable[[str], DeviceLike]
Lister = Callable[[], list[str]]


def looks_like_gamepad(caps: dict[int, list[Any]]) -> bool:
    """Has ABS_X and ABS_Y and at least one joystick/gamepad button."""
    abs_codes = {a[0] if isinstance(a, tuple) else a for a in caps.get(ecodes.EV_ABS, [])}
    keys = set(caps.get(ecodes.EV_KEY, []))
    return {ecodes.ABS_X, ecodes.ABS_Y} <= abs_codes and any(k in _GAMEPAD_BUTTONS for k in keys)


def _natural(path: str) -> tuple[Any, ...]:
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", path))


def list_event_devices() -> list[str]:
    """Readable ``/dev/input/event*`` nodes in natural order (event2 before event10)."""
    return sorted(evdev.list_devices(writable=False), key=_natural)


def _open_evdev(path: str) -> DeviceLike:
    return evdev.InputDevice(path)  # type: ignore[return-value]


def unreadable_hint(input_dir: str = "/dev/input") -> str:
    """A hint when some input devices exist but this user cannot read them."""
    nodes = glob.glob(f"{input_dir}/event*")
    unreadable = [n for n in nodes if not os.access(n, os.R_OK)]
    if not unreadable:
        return ""
    return (
        f"; {len(unreadable)} of {len(nodes)} input devices are not readable by this user: "
        "join the 'input' group or install the udev rule from the README"
    )


def describe_devices(paths: Iterable[str], opener: Opener = _open_evdev) -> list[tuple[str, str, bool]]:
    """(path, name, looks like a gamepad) for each device that opens."""
    out = []
    for path in paths:
        try:
            dev = opener(path)
        except OSError as exc:
            out.append((path, f"<cannot open: {exc.strerror}>", False))
            continue
        out.append((path, dev.name, looks_like_gamepad(dev.capabilities(absinfo=True))))
        dev.close()
    return out


def find_gamepad(paths: Iterable[str], opener: Opener = _open_evdev) -> DeviceLike | None:
    """The first device among ``paths`` that looks like a gamepad, opened; None when there is none."""
    for path in paths:
        try:
            dev = opener(path)
        except OSError as exc:
            log.debug("cannot open %s: %s", path, exc)
            continue
        if looks_like_gamepad(dev.capabilities(absinfo=True)):
            return dev
        dev.close()
    return None


def device_record(dev: DeviceLike, t: float) -> DeviceRecord:
    """The device's name, axis ranges and current state."""
    ranges: dict[int, AxisRange] = {}
    values: dict[int, int] = {}
    for code, info in dev.capabilities(absinfo=True).get(ecodes.EV_ABS, []):
        if info.max > info.min:
            ranges[code] = AxisRange(info.min, info.max, info.flat)
            values[code] = info.value
    return DeviceRecord(t, dev.name, ranges, values, tuple(dev.active_keys()))


class DeviceSource:
    """Records from a live device; waits for it to come back after it is lost.

    ``path`` names one device (it must look like a gamepad); ``None`` picks
    the first gamepad found. ``clock`` (monotonic seconds) paces the polls;
    records carry wall-clock stamps like the kernel's events. ``lister`` and
    ``opener`` default to evdev's.
    """

    def __init__(
        self,
        path: str | None,
        clock: Callable[[], float],
        poll_s: float = 0.5,
        lister: Lister = list_event_devices,
        opener: Opener = _open_evdev,
    ) -> None:
        self.path = path
        self.now = clock
        self.poll_s = poll_s
        self._lister = lister
        self._opener = opener
        self.dev: DeviceLike | None = None
        self._next_look = 0.0
        self._warned = False

    def _look(self) -> DeviceLike | None:
        if self.path is None:
            dev = find_gamepad(self._lister(), self._opener)
        elif os.path.realpath(self.path) not in {os.path.realpath(p) for p in self._lister()}:
            dev = None
        else:
            dev = find_gamepad([self.path], self._opener)
            if dev is None:
                raise DeviceError(
                    f"{self.path} does not look like a gamepad (needs ABS_X, ABS_Y and gamepad buttons): "
                    "see robotd teleop --list-devices"
                )
        if dev is None and not self._warned:
            self._warned = True
            log.warning("no gamepad %s yet: waiting for one (plug it in or pair it)%s",
                        self.path or "found", unreadable_hint())
        if dev is not None:
            self._warned = False
        return dev

    def _wait_for_device(self, deadline: float) -> list[Record]:
        now = self.now()
        if now >= self._next_look:
            self._next_look = now + self.poll_s
            self.dev = self._look()
            if self.dev is not None:
                log.info("gamepad %s (%s)", self.dev.path, self.dev.name)
                return [device_record(self.dev, time.time())]
        wait = max(0.0, min(deadline, self._next_look) - self.now())
        select.select([], [], [], wait)
        return []

    def poll(self, deadline: float) -> list[Record]:
        """Records that arrive before ``deadline`` (clock time); returns early when some arrive."""
        if self.dev is None:
            return self._wait_for_device(deadline)
        try:
            ready, _, _ = select.select([self.dev.fd], [], [], max(0.0, deadline - self.now()))
            if not ready:
                return []
            return [EventRecord(event_time(e), e) for e in self.dev.read()]
        except BlockingIOError:
            return []
        except OSError as exc:
            return [self._lost(exc)]

    def _lost(self, exc: OSError) -> LostRecord:
        gone = "unplugged" if exc.errno in (errno.ENODEV, errno.EBADF) else f"read error: {exc}"
        log.warning("gamepad %s %s: zero goal sent, waiting for it to come back", self.path or "", gone)
        self.close()
        self._next_look = self.now() + self.poll_s
        return LostRecord(time.time())

    def read_state(self) -> StateRecord | LostRecord:
        """Current axis values and held buttons (after SYN_DROPPED)."""
        if self.dev is None:
            return LostRecord(time.time())
        try:
            codes = [c for c, _ in self.dev.capabilities(absinfo=True).get(ecodes.EV_ABS, [])]
            values = {c: self.dev.absinfo(c).value for c in codes}
            return StateRecord(time.time(), values, tuple(self.dev.active_keys()))
        except OSError as exc:
            return self._lost(exc)

    def close(self) -> None:
        """Close the device, if open."""
        if self.dev is not None:
            try:
                self.dev.close()
            except OSError as exc:
                log.debug("closing %s: %s", self.dev.path, exc)
            self.dev = None
