"""The teleop state machine: evdev events in, goals and E-stops out.

Pure logic, no device and no network: :class:`TeleopCore` takes
``evdev.InputEvent`` objects (from a device, a replayed file or a test) and
decides what to publish. Rules:

- The robot moves only while the enable (deadman) button is held. A press
  counts only after the button was seen released since start, since the
  device came back, or since an E-stop reset, so a button held while the
  pad reconnects cannot start the robot.
- While enabled, :meth:`TeleopCore.tick` gives a goal per tick. Releasing
  enable, an E-stop or a lost device gives exactly one zero goal
  (``enable=False``) at once; then nothing until enabled again.
- The E-stop button gives ``EStop(engage=True)`` at once and blocks motion
  until the reset combination gives ``EStop(engage=False)``.
- ``SYN_DROPPED``: events up to the next ``SYN_REPORT`` are discarded and
  :attr:`TeleopCore.needs_resync` asks the caller for the device state
  (:meth:`TeleopCore.resync`); differences are applied as presses and
  releases, so an E-stop pressed during the drop still engages.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from evdev import InputEvent, ecodes

from policy.goals import DEFAULT_LIMITS, GoalLimits
from robotd.errors import ConfigError
from robotd.messages import EStop, Goal
from robotd.teleop.mapping import AxisRange, Mapping, code_name

__all__ = ["GoalLimits", "DEFAULT_GOAL_LIMITS", "TeleopCore", "Output", "deadzone_1d", "deadzone_2d"]

Output = Goal | EStop
"""What the core asks to publish."""


DEFAULT_GOAL_LIMITS: GoalLimits = DEFAULT_LIMITS
"""The paper's first set of limits: 0.314 m/s, 1.1 rad/s (``policy.goals.DEFAULT_LIMITS``)."""


def deadzone_1d(x: float, dead: float) -> float:
    """Zero inside ``dead``, then rescaled linearly so the output starts at 0 at the edge and reaches 1."""
    mag = abs(x)
    if mag <= dead:
        return 0.0
    return math.copysign(min(1.0, (mag - dead) / (1.0 - dead)), x)


def deadzone_2d(x: float, y: float, dead: float) -> tuple[float, float]:
    """Radial deadzone with rescaling; the result lies in the unit disc."""
    mag = math.hypot(x, y)
    if mag <= dead:
        return 0.0, 0.0
    scaled = min(1.0, (mag - dead) / (1.0 - dead))
    return x / mag * scaled, y / mag * scaled


class TeleopCore:
    """Gamepad state and the decisions it implies (see the module docstring)."""

    def __init__(
        self,
        mapping: Mapping,
        limits: GoalLimits,
        ranges: dict[int, AxisRange],
        source: str = "teleop",
    ) -> None:
        self.mapping = mapping
        self._check_ranges(ranges)
        self.limits = limits
        self.ranges = dict(ranges)
        self.source = source
        self._raw: dict[int, int] = {}
        self._held: set[int] = set()
        self._armed = True
        self._estopped = False
        self._moving = False
        self._dropping = False
        self.needs_resync = False
        """True after SYN_DROPPED ... SYN_REPORT until :meth:`resync` is called."""
        self._seq = 0
        self._estop_seq = 0

    def _check_ranges(self, ranges: dict[int, AxisRange]) -> None:
        missing = [code_name(c) for c in self.mapping.axis_codes if c not in ranges]
        if missing:
            raise ConfigError(
                f"mapping {self.mapping.name!r} reads {', '.join(missing)}, which the device does not have: "
                "pick another mapping with --mapping"
            )

    # ------------------------------------------------------------ state
    @property
    def enabled(self) -> bool:
        """Deadman held (after a release), and no E-stop engaged."""
        return self.mapping.buttons.enable in self._held and self._armed and not self._estopped

    @property
    def estopped(self) -> bool:
        """An E-stop was pressed and not yet reset from this pad."""
        return self._estopped

    def axis(self, code: int) -> float:
        """Normalised value of an axis in [-1, 1] (centre before any event)."""
        rng = self.ranges[code]
        return rng.normalise(self._raw.get(code, round(0.5 * (rng.min + rng.max))))

    def _dead(self, *codes: int) -> float:
        return max([self.mapping.deadzone] + [self.ranges[c].flat_fraction for c in codes])

    def velocities(self) -> tuple[float, float, float]:
        """(vx, vy, wz) the sticks ask for now, ignoring enable."""
        m = self.mapping
        sx = -1.0 if m.vx.invert else 1.0
        sy = -1.0 if m.vy.invert else 1.0
        sw = -1.0 if m.wz.invert else 1.0
        ux, uy = deadzone_2d(sx * self.axis(m.vx.code), sy * self.axis(m.vy.code), self._dead(m.vx.code, m.vy.code))
        uw = deadzone_1d(sw * self.axis(m.wz.code), self._dead(m.wz.code))
        turbo = m.buttons.turbo is not None and m.buttons.turbo in self._held
        scale = 1.0 if turbo else m.normal_scale
        v, w = self.limits.max_speed * scale, self.limits.max_yaw_rate * scale
        return ux * v + 0.0, uy * v + 0.0, uw * w + 0.0

    # ------------------------------------------------------------ outputs
    def _goal(self, now: float, enable: bool) -> Goal:
        self._seq += 1
        if not enable:
            return Goal(0.0, 0.0, 0.0, enable=False, seq=self._seq, stamp=now)
        vx, vy, wz = self.velocities()
        return Goal(vx, vy, wz, enable=True, seq=self._seq, stamp=now)

    def _estop(self, now: float, engage: bool) -> EStop:
        self._estop_seq += 1
        return EStop(engage=engage, source=self.source, seq=self._estop_seq, stamp=now)

    def _stop_moving(self, now: float) -> list[Output]:
        if not self._moving:
            return []
        self._moving = False
        return [self._goal(now, enable=False)]

    def tick(self, now: float) -> Goal | None:
        """The goal to publish at a rate tick: a goal while enabled, else nothing."""
        if not self.enabled:
            return None
        self._moving = True
        return self._goal(now, enable=True)

    def stop(self, now: float) -> list[Output]:
        """Teleop is ending: the zero goal if the robot was being driven."""
        return self._stop_moving(now)

    # ------------------------------------------------------------ inputs
    def handle(self, event: InputEvent, now: float) -> list[Output]:
        """Apply one event; returns what must be published at once (E-stops, the zero goal)."""
        if event.type == ecodes.EV_SYN:
            return self._on_syn(event.code)
        if self._dropping:
            return []
        if event.type == ecodes.EV_ABS:
            self._raw[event.code] = event.value
        elif event.type == ecodes.EV_KEY and event.value in (0, 1):
            return self._on_key(event.code, event.value == 1, now)
        return []

    def _on_syn(self, code: int) -> list[Output]:
        if code == ecodes.SYN_DROPPED:
            self._dropping = True
        elif code == ecodes.SYN_REPORT and self._dropping:
            self._dropping = False
            self.needs_resync = True
        return []

    def _on_key(self, code: int, down: bool, now: float) -> list[Output]:
        b = self.mapping.buttons
        if down == (code in self._held):
            return []
        if down:
            self._held.add(code)
        else:
            self._held.discard(code)
        out: list[Output] = []
        if code == b.estop and down:
            self._estopped = True
            out.append(self._estop(now, engage=True))
        elif down and code in b.reset and all(r in self._held for r in b.reset):
            self._estopped = False
            self._armed = b.enable not in self._held
            out.append(self._estop(now, engage=False))
        elif code == b.enable and not down:
            self._armed = True
        if not self.enabled:
            out.extend(self._stop_moving(now))
        return out

    def resync(self, abs_values: dict[int, int], keys: Iterable[int], now: float) -> list[Output]:
        """Apply the device's full state after SYN_DROPPED; returns what must be published at once."""
        self.needs_resync = False
        self._dropping = False
        self._raw.update({c: v for c, v in abs_values.items() if c in self.ranges})
        new = set(keys)
        out: list[Output] = []
        for code in sorted(self._held - new):
            out.extend(self._on_key(code, False, now))
        for code in sorted(new - self._held):
            out.extend(self._on_key(code, True, now))
        return out

    def start(self, ranges: dict[int, AxisRange], abs_values: dict[int, int], keys: Iterable[int]) -> None:
        """A device (re)appeared: its ranges and state; enable must be released before it counts."""
        self._check_ranges(ranges)
        self.ranges = dict(ranges)
        self._dropping = False
        self.needs_resync = False
        self._raw = {c: v for c, v in abs_values.items() if c in self.ranges}
        self._held = set(keys)
        self._armed = self.mapping.buttons.enable not in self._held

    def device_lost(self, now: float) -> Goal:
        """The device is gone: a zero goal at once; state cleared until it comes back."""
        self._moving = False
        self._held.clear()
        self._raw.clear()
        self._dropping = False
        self.needs_resync = False
        self._armed = False
        return self._goal(now, enable=False)
