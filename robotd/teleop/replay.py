"""Replaying an event file on its own time line, in real time or as fast as possible.

A :class:`Clock` paces the loop (``now``) and stamps the messages
(``stamp``): :class:`RealClock` for devices and real-time replay,
:class:`VirtualClock` for ``--fast``, where sleeping jumps ahead, so a
replay gives the same goals, stamps included, every time.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

from robotd.teleop.events import Record

__all__ = ["Clock", "RealClock", "VirtualClock", "EndOfInput", "ReplaySource"]


class Clock(Protocol):
    """Time for pacing (``now``) and for message stamps (``stamp``)."""

    def now(self) -> float: ...
    def stamp(self) -> float: ...
    def sleep_until(self, t: float) -> None: ...


class RealClock:
    """Monotonic pacing, wall-clock stamps; sleeping wakes early when ``stop`` is set."""

    def __init__(self, stop: threading.Event) -> None:
        self._stop = stop

    def now(self) -> float:
        return time.monotonic()

    def stamp(self) -> float:
        return time.time()

    def sleep_until(self, t: float) -> None:
        self._stop.wait(max(0.0, t - time.monotonic()))


class VirtualClock:
    """The replayed file's own time line: sleeping jumps ahead (``--fast``)."""

    def __init__(self, start: float) -> None:
        self.t = start

    def now(self) -> float:
        return self.t

    def stamp(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


class EndOfInput(Exception):
    """The replayed file has no more records."""


class ReplaySource:
    """Records of an event file, delivered on their original time line."""

    def __init__(self, records: list[Record], clock: Clock) -> None:
        self.records = records
        self.clock = clock
        self._i = 0
        self._t0 = records[0].t if records else 0.0
        self._start: float | None = None

    def _due(self, record: Record) -> float:
        assert self._start is not None
        return self._start + (record.t - self._t0)

    def poll(self, deadline: float) -> list[Record]:
        """Records due before ``deadline``; sleeps until the next one or the deadline."""
        if self._start is None:
            self._start = self.clock.now()
        if self._i >= len(self.records):
            raise EndOfInput
        self.clock.sleep_until(min(deadline, self._due(self.records[self._i])))
        out = []
        while self._i < len(self.records) and self._due(self.records[self._i]) <= self.clock.now():
            out.append(self.records[self._i])
            self._i += 1
        return out

    def read_state(self) -> None:
        """State after SYN_DROPPED comes from the file's ``state`` records."""
        return None

    def close(self) -> None:
        """Nothing to close."""
