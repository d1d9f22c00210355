"""Where teleop's goals and E-stops go: Zenoh, or JSON lines for a dry run.

A sink is any callable taking a :class:`~robotd.messages.Goal` or
:class:`~robotd.messages.EStop`. :class:`ZenohSink` publishes them on
``robotd/<robot>/goal`` and ``robotd/<robot>/estop`` as a Zenoh client of
the daemon (the router); :class:`JsonLinesSink` prints them.
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict
from typing import Any, TextIO

from robotd.errors import RobotdError
from robotd.messages import EStop, Goal, estop_key, goal_key

__all__ = ["Sink", "ZenohSink", "JsonLinesSink", "TextSink", "message_json", "PublishError"]

log = logging.getLogger("robotd.teleop")

Sink = Callable[[Goal | EStop], None]
"""Receives each goal and E-stop teleop decides to publish."""


class PublishError(RobotdError):
    """Zenoh could not be opened or a message could not be published."""


def message_json(msg: Goal | EStop) -> dict[str, Any]:
    """A goal or E-stop as a JSON object with a ``kind`` field (``goal`` or ``estop``)."""
    return {"kind": "goal" if isinstance(msg, Goal) else "estop", **asdict(msg)}


class ZenohSink:
    """Publishes goals and E-stops over Zenoh; use as a context manager."""

    def __init__(self, robot: str, connect: Sequence[str]) -> None:
        self.robot = robot
        self.connect = tuple(connect)
        self._session: Any = None
        self._goal: Any = None
        self._estop: Any = None

    def __enter__(self) -> ZenohSink:
        import zenoh

        from robotd.zenoh_config import client_config

        try:
            self._session = zenoh.open(client_config(self.connect))
        except zenoh.ZError as exc:
            raise PublishError(
                f"cannot reach a Zenoh router at {', '.join(self.connect)} ({exc}): start the daemon "
                "(robotd run / robotd demo) or point --connect at it"
            ) from exc
        self._goal = self._session.declare_publisher(goal_key(self.robot), priority=zenoh.Priority.INTERACTIVE_HIGH)
        self._estop = self._session.declare_publisher(
            estop_key(self.robot), priority=zenoh.Priority.REAL_TIME, congestion_control=zenoh.CongestionControl.BLOCK
        )
        log.info("publishing on %s and %s via %s", goal_key(self.robot), estop_key(self.robot), ", ".join(self.connect))
        return self

    def __call__(self, msg: Goal | EStop) -> None:
        if self._session is None:
            raise PublishError("ZenohSink used outside its with block")
        (self._goal if isinstance(msg, Goal) else self._estop).put(msg.encode())

    def __exit__(self, *exc: object) -> None:
        for pub in (self._goal, self._estop):
            if pub is not None:
                pub.undeclare()
        if self._session is not None:
            self._session.close()
        self._session = self._goal = self._estop = None


class JsonLinesSink:
    """Prints one JSON object per goal or E-stop (``--dry-run --json``)."""

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stdout

    def __call__(self, msg: Goal | EStop) -> None:
        self.out.write(json.dumps(message_json(msg)) + "\n")
        self.out.flush()


class TextSink:
    """Prints a readable line per goal or E-stop (``--dry-run``)."""

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stdout

    def __call__(self, msg: Goal | EStop) -> None:
        if isinstance(msg, Goal):
            state = "on " if msg.enable else "off"
            line = f"goal #{msg.seq:<6} {state} vx {msg.vx:+.3f} m/s  vy {msg.vy:+.3f} m/s  wz {msg.wz:+.3f} rad/s"
        else:
            line = f"estop #{msg.seq} {'ENGAGE' if msg.engage else 'reset'}"
        self.out.write(line + "\n")
        self.out.flush()
