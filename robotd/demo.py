"""``robotd demo``: the whole system in one process.

Emulated module agents of a design announce themselves over real Zenoh to
the daemon (the router, on a Unix socket in a temporary directory); the
daemon discovers the design, builds the policy and drives the backend
through a goal sequence; ``hotplug`` unplugs a module mid-run and the
daemon carries on with the smaller design. The summary holds, per goal
segment, the commanded and achieved body velocity and the paper's
velocity-matching metric.

Two seams for later work:

- :func:`create_demo_rig` is the one place a backend is created from its
  name (``sim``, ``fake``; a ``can`` entry can be added to
  :data:`RIGS`);
- :func:`_goal_source` picks where goals come from: :class:`ScriptedGoals`
  (the default), or :class:`ExternalGoals` with ``gamepad``: teleop runs in
  a thread (a pad, or a recorded event file replayed), publishes over
  Zenoh, and the daemon uses the goals it receives on
  ``robotd/<robot>/goal``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from modules_hw.agent import EmulatedModules, descriptors_for
from modules_hw.backend import Backend
from modules_hw.design import Design
from policy.goals import test_goal_velocities
from robotd.backends import create_backend
from robotd.control import State
from robotd.daemon import Daemon, DaemonSettings
from robotd.demo_report import SegmentLog, summarise
from robotd.errors import ConfigError
from robotd.messages import Goal
from robotd.policy_source import PolicySource, load_policy_source, training_world
from robotd.telemetry import Telemetry, TelemetrySettings

if TYPE_CHECKING:
    from sim_backend.env import SimConfig
from robotd.zenoh_config import ZenohSettings, client_config

__all__ = [
    "DemoSettings", "DemoRig", "RIGS", "create_demo_rig", "GoalSource", "ScriptedGoals", "ExternalGoals", "run_demo",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoSettings:
    """What ``robotd demo`` runs."""

    design: str = "llllll"
    """Design name (6 letters) or JSON tree of the emulated robot."""
    backend: str = "sim"
    """Backend name (see :data:`RIGS`)."""
    segment_seconds: float = 4.0
    """Duration of each goal segment [s of robot time]."""
    fraction: float = 0.75
    """Goals at this fraction of the policy's goal limits."""
    hotplug: bool = False
    """Unplug a module at the middle of the run and carry on."""
    hotplug_port: int = 2
    """Body port whose module is unplugged."""
    realtime: bool = False
    """Pace the loop to the wall clock (default: lock-step, as fast as it goes)."""
    settle_seconds: float = 0.5
    """READY time before the first segment [s of robot time]."""
    policy: Path | None = None
    """Checkpoint; None: the shipped policy (or a fresh one, with a warning)."""
    telemetry: TelemetrySettings = field(default_factory=TelemetrySettings)
    robot: str = "demo"
    discovery_timeout: float = 10.0
    """Wall-clock seconds to wait for the design to be discovered."""
    gamepad: bool = False
    """Goals from a gamepad (``robotd teleop`` in a thread) over Zenoh instead of the script; paced."""
    gamepad_device: str | None = None
    """evdev device of the pad (None: the first gamepad found)."""
    gamepad_events: Path | None = None
    """Replay this recorded event file (``robotd teleop --record``) instead of a device."""
    gamepad_seconds: float = 30.0
    """How long a gamepad run lasts [s]."""
    can_log: Path | None = None
    """``can`` backend only: write every CAN frame sent and received to this candump log."""
    sim: SimConfig | None = None
    """The simulated world of the ``sim`` and ``can`` rigs; None: the world the policy was trained in
    (``robotd.policy_source.training_world``)."""

    def __post_init__(self) -> None:
        if self.can_log is not None and self.backend != "can":
            raise ConfigError(f"--can-log needs the can backend, not {self.backend!r}; add --backend can")


@dataclass
class DemoRig:
    """The backend of a demo plus what its modules announce."""

    backend: Backend
    transports: dict[str, dict[str, Any]] | None = None
    """Announced uid -> transport object its module announces (None: ``descriptors_for``'s numbering)."""
    close: Callable[[], None] = lambda: None


def _sim_rig(design: Design, settings: DemoSettings) -> DemoRig:
    # Lock-step: with --realtime the demo's loop paces the ticks, so the tick time stays the daemon's own.
    return DemoRig(create_backend("sim", {"realtime": False, "config": settings.sim}))


def _fake_rig(design: Design, settings: DemoSettings) -> DemoRig:
    return DemoRig(create_backend("fake", {}))


def _can_rig(design: Design, settings: DemoSettings) -> DemoRig:
    from robotd.can_hil import demo_rig  # emulated ODrives + PyBullet behind a virtual CAN bus

    rig: DemoRig = demo_rig(design, settings)
    return rig


RIGS: dict[str, Callable[[Design, DemoSettings], DemoRig]] = {"sim": _sim_rig, "fake": _fake_rig, "can": _can_rig}
"""Backend name -> function building the demo's backend (and any emulated hardware)."""


def create_demo_rig(name: str, design: Design, settings: DemoSettings) -> DemoRig:
    """The one place the demo creates its backend, by name."""
    if name not in RIGS:
        raise ConfigError(f"robotd demo has no backend {name!r}; choose one of {', '.join(sorted(RIGS))}")
    return RIGS[name](design, settings)


class GoalSource(Protocol):
    """Where the demo's goals come from."""

    def goal(self, tick: int, state: State) -> Goal | None:
        """The goal for this tick; None: take the goals arriving over Zenoh."""
        ...

    @property
    def finished(self) -> bool: ...


class ScriptedGoals:
    """+x, +y, +yaw, -x, -y, -yaw at a fraction of the limits, ``ticks_per`` ticks each.

    After the robot drops to READY (a design change) it releases enable for
    one tick and presses it again, as an operator would.
    """

    def __init__(self, velocities: np.ndarray, ticks_per: int, settle_ticks: int) -> None:
        self.velocities, self.ticks_per, self.settle = velocities, ticks_per, settle_ticks
        self.total = settle_ticks + ticks_per * len(velocities)
        self._released = False
        self._tick = 0

    def segment(self, tick: int) -> int | None:
        """Index of the segment ``tick`` belongs to; None while settling."""
        k = tick - self.settle
        return None if k < 0 else min(k // self.ticks_per, len(self.velocities) - 1)

    def goal(self, tick: int, state: State) -> Goal | None:
        self._tick = tick
        seg = self.segment(tick)
        enable = seg is not None
        if state == State.READY and enable and not self._released:
            self._released = True  # one tick without enable, then press again
            enable = False
        elif state != State.READY:
            self._released = False
        v = self.velocities[seg] if seg is not None else np.zeros(3)
        return Goal(float(v[0]), float(v[1]), float(v[2]), enable=enable, seq=tick)

    @property
    def finished(self) -> bool:
        return self._tick + 1 >= self.total


class ExternalGoals:
    """No scripted goals: the daemon drives from what arrives on ``robotd/<robot>/goal`` (a gamepad)."""

    settle = 0

    def __init__(self, total: int) -> None:
        self.total = total
        self._tick = 0

    def segment(self, tick: int) -> int | None:
        return None

    def goal(self, tick: int, state: State) -> Goal | None:
        self._tick = tick
        return None

    @property
    def finished(self) -> bool:
        return self._tick + 1 >= self.total


def _goal_source(settings: DemoSettings, policy: PolicySource) -> tuple[ScriptedGoals | ExternalGoals, np.ndarray]:
    """Where this run's goals come from: the script, or Zenoh goals from a gamepad."""
    dt = policy.dt
    if settings.gamepad:
        return ExternalGoals(round(settings.gamepad_seconds / dt)), np.zeros((0, 3))
    velocities = test_goal_velocities(policy.limits, settings.fraction)
    ticks = max(11, round(settings.segment_seconds / dt))
    return ScriptedGoals(velocities, ticks, round(settings.settle_seconds / dt)), velocities


@contextlib.contextmanager
def _gamepad(settings: DemoSettings, endpoint: str, policy: PolicySource) -> Iterator[None]:
    """Run teleop beside the daemon for a gamepad demo (nothing otherwise)."""
    if not settings.gamepad:
        yield
        return
    from robotd.teleop import TeleopConfig, TeleopThread

    config = TeleopConfig(robot=settings.robot, connect=(endpoint,), device=settings.gamepad_device,
                          limits=policy.limits, events=settings.gamepad_events, source="demo-gamepad")
    with TeleopThread(config):
        yield


def run_demo(settings: DemoSettings, policy: PolicySource | None = None) -> dict[str, Any]:
    """Run the demo; return the summary (also what ``--json`` prints)."""
    design = Design.parse(settings.design)
    if settings.backend not in RIGS:
        raise ConfigError(f"robotd demo has no backend {settings.backend!r}; choose one of {', '.join(sorted(RIGS))}")
    policy = policy or load_policy_source(settings.policy)
    dt = policy.dt
    if settings.gamepad:
        settings = dataclasses.replace(settings, realtime=True)  # a person on a pad runs on the wall clock
    goals, velocities = _goal_source(settings, policy)
    world = settings.sim or training_world(policy)
    settings = dataclasses.replace(settings, sim=world)
    log.info("simulated world: %s", world.describe())
    rig = create_demo_rig(settings.backend, design, settings)
    telemetry = Telemetry(settings.telemetry) if settings.telemetry.enabled else None
    with tempfile.TemporaryDirectory(prefix="robotd-demo-") as tmp:
        endpoint = f"unixsock-stream/{tmp}/router.sock"
        zsettings = ZenohSettings(listen=(endpoint,))
        daemon = Daemon(DaemonSettings(robot=settings.robot, zenoh=zsettings), rig.backend, policy, telemetry)
        descs = [
            dataclasses.replace(d, transport=rig.transports[d.uid]) if rig.transports and d.uid in rig.transports else d
            for d in descriptors_for(design, settings.robot)
        ]
        modules = EmulatedModules(descs, lambda: client_config([endpoint], lease_ms=zsettings.module_lease_ms))
        try:
            with daemon:
                modules.start()
                _await(daemon, lambda: _label(daemon) == design.label(), settings.discovery_timeout)
                with _gamepad(settings, endpoint, policy):
                    log_ = _drive(daemon, modules, goals, settings)
        finally:
            modules.close()
            rig.close()
            if telemetry is not None:
                telemetry.close()
    return summarise(log_, goals, velocities, dt, daemon, policy, settings)


def _await(daemon: Daemon, done: Callable[[], bool], timeout: float) -> None:
    end = time.monotonic() + timeout
    while not done():
        if time.monotonic() > end:
            raise ConfigError(f"the daemon did not discover the design within {timeout:.0f} s; state {daemon.state}")
        daemon.service(time.monotonic() + 0.01)


def _drive(daemon: Daemon, modules: EmulatedModules, goals: ScriptedGoals | ExternalGoals,
           s: DemoSettings) -> SegmentLog:
    log_ = SegmentLog()
    unplug_at = goals.settle + goals.total // 2 if s.hotplug else -1
    period = daemon.controller.policy_source.dt
    deadline = time.monotonic()
    for tick in range(goals.total):
        if tick == unplug_at:
            _unplug(daemon, modules, s.hotplug_port)
        record = daemon.step(goals.goal(tick, daemon.state))
        log_.add(tick, goals.segment(tick), record)
        if s.realtime:
            deadline += period
            daemon.service(deadline)
        elif daemon.telemetry is not None:
            daemon.telemetry.catch_up()  # lock-step: the simulator waits, so the recording loses nothing
    return log_


def _unplug(daemon: Daemon, modules: EmulatedModules, port: int) -> None:
    uid = modules.uid_on_port(port)
    before = daemon.controller.design
    modules.unplug(uid)
    _await(daemon, lambda: daemon.controller.design != before, 5.0)


def _label(daemon: Daemon) -> str | None:
    design = daemon.controller.design
    return design.label() if design is not None else None
