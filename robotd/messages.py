"""Wire formats on Zenoh: goals, E-stop and daemon status (JSON, UTF-8).

Key expressions (``<robot>`` is the configured robot name)::

    robotd/<robot>/goal     Goal      teleop / scripts -> daemon
    robotd/<robot>/estop    EStop     anyone -> daemon (latched until reset)
    robotd/<robot>/status   Status    daemon -> anyone

Goals are body velocities in the body's yaw-aligned frame: ``vx`` forward
[m/s], ``vy`` left [m/s], ``wz`` yaw rate [rad/s]. Decoding validates every
field and raises :class:`MessageError` naming the problem.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

from modules_hw.errors import RobotdError

__all__ = [
    "MessageError",
    "Goal",
    "EStop",
    "Status",
    "goal_key",
    "estop_key",
    "status_key",
    "module_key",
    "MAX_MESSAGE_BYTES",
]

MAX_MESSAGE_BYTES = 4096
"""Payloads larger than this are rejected before parsing."""


class MessageError(RobotdError, ValueError):
    """A malformed or out-of-range message."""


def goal_key(robot: str) -> str:
    return f"robotd/{robot}/goal"


def estop_key(robot: str) -> str:
    return f"robotd/{robot}/estop"


def status_key(robot: str) -> str:
    return f"robotd/{robot}/status"


def module_key(robot: str, uid: str = "*") -> str:
    """Liveliness token of a module (``*`` for all modules of a robot)."""
    return f"robotd/{robot}/module/{uid}"


def _load(payload: bytes | str, what: str) -> dict[str, Any]:
    if len(payload) > MAX_MESSAGE_BYTES:
        raise MessageError(f"{what}: payload of {len(payload)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        data = json.loads(payload)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MessageError(f"{what}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise MessageError(f"{what}: expected a JSON object, got {type(data).__name__}")
    return data


def _number(data: dict[str, Any], key: str, what: str, default: float | None = None) -> float:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MessageError(f"{what}: field {key!r} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise MessageError(f"{what}: field {key!r} is not finite")
    return float(value)


@dataclass(frozen=True)
class Goal:
    """A velocity goal for the body."""

    vx: float = 0.0
    """Forward velocity [m/s] in the yaw-aligned body frame."""
    vy: float = 0.0
    """Leftward velocity [m/s]."""
    wz: float = 0.0
    """Yaw rate [rad/s], counter-clockwise positive."""
    enable: bool = False
    """Deadman: the robot moves only while a goal with enable=True is fresh."""
    seq: int = 0
    """Sequence number, increasing per sender."""
    stamp: float = field(default_factory=time.time)
    """Sender's wall-clock time [s since epoch]."""

    def encode(self) -> bytes:
        return json.dumps(asdict(self)).encode()

    @classmethod
    def decode(cls, payload: bytes | str) -> Goal:
        data = _load(payload, "goal")
        enable = data.get("enable", False)
        seq = data.get("seq", 0)
        if not isinstance(enable, bool):
            raise MessageError(f"goal: field 'enable' must be true or false, got {enable!r}")
        if isinstance(seq, bool) or not isinstance(seq, int):
            raise MessageError(f"goal: field 'seq' must be an integer, got {seq!r}")
        return cls(
            vx=_number(data, "vx", "goal", 0.0),
            vy=_number(data, "vy", "goal", 0.0),
            wz=_number(data, "wz", "goal", 0.0),
            enable=enable,
            seq=seq,
            stamp=_number(data, "stamp", "goal"),
        )

    def check_limits(self, max_speed: float, max_yaw_rate: float) -> None:
        """Raise MessageError when the goal exceeds the policy's goal limits."""
        speed = math.hypot(self.vx, self.vy)
        if speed > max_speed * (1 + 1e-6):
            raise MessageError(f"goal speed {speed:.3f} m/s exceeds the limit {max_speed:.3f} m/s")
        if abs(self.wz) > max_yaw_rate * (1 + 1e-6):
            raise MessageError(f"goal yaw rate {self.wz:.3f} rad/s exceeds the limit {max_yaw_rate:.3f} rad/s")


@dataclass(frozen=True)
class EStop:
    """E-stop: ``engage=True`` latches SAFE_STOP; ``engage=False`` asks for a reset."""

    engage: bool = True
    source: str = ""
    seq: int = 0
    stamp: float = field(default_factory=time.time)

    def encode(self) -> bytes:
        return json.dumps(asdict(self)).encode()

    @classmethod
    def decode(cls, payload: bytes | str) -> EStop:
        data = _load(payload, "estop")
        engage = data.get("engage", True)
        if not isinstance(engage, bool):
            raise MessageError(f"estop: field 'engage' must be true or false, got {engage!r}")
        return cls(
            engage=engage,
            source=str(data.get("source", "")),
            seq=int(data.get("seq", 0)),
            stamp=_number(data, "stamp", "estop", time.time()),
        )


@dataclass(frozen=True)
class Status:
    """What the daemon publishes on every state change and periodically."""

    state: str
    """DISCOVERING, READY, ACTIVE or SAFE_STOP."""
    design: str | None = None
    """Label of the current design (6-letter name or JSON), None while discovering."""
    event: str = ""
    """What just happened (module joined, fault, ...)."""
    fault: str | None = None
    stamp: float = field(default_factory=time.time)
    extra: dict[str, Any] = field(default_factory=dict)

    def encode(self) -> bytes:
        return json.dumps(asdict(self)).encode()

    @classmethod
    def decode(cls, payload: bytes | str) -> Status:
        data = _load(payload, "status")
        if not isinstance(data.get("state"), str):
            raise MessageError("status: field 'state' must be a string")
        return cls(
            state=data["state"],
            design=data.get("design"),
            event=str(data.get("event", "")),
            fault=data.get("fault"),
            stamp=_number(data, "stamp", "status", time.time()),
            extra=dict(data.get("extra") or {}),
        )
