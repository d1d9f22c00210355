"""Recording and replaying raw gamepad events as JSON lines.

One JSON object per line, each with ``kind`` and ``t`` (the event's own time
stamp [s]):

- ``device``: a device appeared: ``name``, ``absinfo`` (a list of
  ``{code, min, max, flat, value}``) and ``keys`` (buttons held). The first
  line of every file; again after the device came back.
- ``event``: one evdev event: ``type``, ``code``, ``value``.
- ``state``: the device state re-read after ``SYN_DROPPED``: ``abs``
  (``{code: value}``) and ``keys``.
- ``lost``: the device was unplugged or failed to read.

A file written by ``robotd teleop --record FILE`` replays with
``robotd teleop --events FILE``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from evdev import InputEvent

from robotd.errors import RobotdError
from robotd.teleop.mapping import AxisRange

__all__ = [
    "EventFileError",
    "DeviceRecord",
    "EventRecord",
    "StateRecord",
    "LostRecord",
    "Record",
    "Recorder",
    "read_records",
    "event_time",
]


class EventFileError(RobotdError):
    """An event file that cannot be replayed."""


@dataclass(frozen=True)
class DeviceRecord:
    """A device appeared, with its axis ranges and state."""

    t: float
    """Time stamp [s]."""
    name: str
    """Device name as the kernel reports it."""
    ranges: dict[int, AxisRange]
    """Axis ranges by ABS code."""
    abs_values: dict[int, int]
    """Current raw axis values by ABS code."""
    keys: tuple[int, ...]
    """Buttons held."""


@dataclass(frozen=True)
class EventRecord:
    """One raw evdev event."""

    t: float
    """Time stamp [s]."""
    event: InputEvent
    """The event."""


@dataclass(frozen=True)
class StateRecord:
    """Device state re-read after SYN_DROPPED."""

    t: float
    """Time stamp [s]."""
    abs_values: dict[int, int]
    """Raw axis values by ABS code."""
    keys: tuple[int, ...]
    """Buttons held."""


@dataclass(frozen=True)
class LostRecord:
    """The device went away."""

    t: float
    """Time stamp [s]."""


Record = DeviceRecord | EventRecord | StateRecord | LostRecord
"""One line of an event file."""


def event_time(event: InputEvent) -> float:
    """An event's own time stamp [s]."""
    return event.sec + event.usec * 1e-6


def _encode(record: Record) -> dict[str, Any]:
    if isinstance(record, EventRecord):
        e = record.event
        return {"kind": "event", "t": record.t, "type": e.type, "code": e.code, "value": e.value}
    if isinstance(record, DeviceRecord):
        absinfo = [
            {"code": c, "min": r.min, "max": r.max, "flat": r.flat, "value": record.abs_values.get(c)}
            for c, r in sorted(record.ranges.items())
        ]
        return {"kind": "device", "t": record.t, "name": record.name, "absinfo": absinfo, "keys": list(record.keys)}
    if isinstance(record, StateRecord):
        return {"kind": "state", "t": record.t, "abs": {str(c): v for c, v in record.abs_values.items()},
                "keys": list(record.keys)}
    return {"kind": "lost", "t": record.t}


class Recorder:
    """Writes records to a JSON-lines file, flushed per line so a crash keeps what came before."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: IO[str] = path.open("w")

    def write(self, record: Record) -> None:
        """Append one record."""
        self._file.write(json.dumps(_encode(record)) + "\n")
        self._file.flush()

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _int_map(data: Any, where: str) -> dict[int, int]:
    if not isinstance(data, dict):
        raise EventFileError(f"{where}: 'abs' must be an object of code: value")
    return {int(k): int(v) for k, v in data.items()}


def _keys(data: Any, where: str) -> tuple[int, ...]:
    if not isinstance(data, list):
        raise EventFileError(f"{where}: 'keys' must be a list of button codes")
    return tuple(int(k) for k in data)


def _device(d: dict[str, Any], t: float, where: str) -> DeviceRecord:
    ranges: dict[int, AxisRange] = {}
    values: dict[int, int] = {}
    for a in d.get("absinfo") or []:
        code = int(a["code"])
        ranges[code] = AxisRange(int(a["min"]), int(a["max"]), int(a.get("flat", 0)))
        if a.get("value") is not None:
            values[code] = int(a["value"])
    return DeviceRecord(t, str(d.get("name", "")), ranges, values, _keys(d.get("keys", []), where))


def _decode(d: dict[str, Any], where: str) -> Record:
    kind, t = d.get("kind", "event"), float(d["t"])
    if kind == "event":
        sec = int(t)
        event = InputEvent(sec, round((t - sec) * 1e6), int(d["type"]), int(d["code"]), int(d["value"]))
        return EventRecord(t, event)
    if kind == "device":
        return _device(d, t, where)
    if kind == "state":
        return StateRecord(t, _int_map(d.get("abs", {}), where), _keys(d.get("keys", []), where))
    if kind == "lost":
        return LostRecord(t)
    raise EventFileError(f"{where}: unknown record kind {kind!r} (device, event, state or lost)")


def parse_records(lines: Iterable[str], name: str) -> list[Record]:
    """Decode JSON lines; errors name the file and line."""
    out: list[Record] = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{name}:{n}"
        try:
            data = json.loads(line)
            if not isinstance(data, dict):
                raise EventFileError(f"{where}: expected a JSON object")
            out.append(_decode(data, where))
        except EventFileError:
            raise
        except RobotdError as exc:
            raise EventFileError(f"{where}: {exc}") from exc
        except KeyError as exc:
            raise EventFileError(f"{where}: record lacks the field {exc}; see robotd/teleop/events.py") from exc
        except (json.JSONDecodeError, TypeError, ValueError) as exc:
            raise EventFileError(f"{where}: not a valid record ({exc}); see robotd/teleop/events.py") from exc
    return out


def read_records(path: Path) -> list[Record]:
    """All records of an event file."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise EventFileError(f"cannot read the event file {path}: {exc.strerror}") from exc
    return parse_records(text.splitlines(), str(path))
