"""The daemon: Zenoh router, discovery, goals and E-stop, the control loop, status, telemetry.

Everything runs on one loop thread. Zenoh callbacks only put items into
the daemon's inbox; the loop thread takes them out between ticks
(:meth:`Daemon.service`), so discovery, goals and E-stops are handled
promptly without ever blocking a tick on the network. Each tick
(:meth:`Daemon.step`) runs the controller and publishes its events as
:class:`~robotd.messages.Status` on ``robotd/<robot>/status``.

``Daemon.run`` paces ticks to the policy's dt on the monotonic clock;
tests and the lock-step simulation call ``step`` directly.

Keeping ticks short and steady: during ``step`` the telemetry worker
stands back (see :mod:`robotd.telemetry`) and Python's cyclic garbage
collector is off, so its collections run in the gap after the tick;
``run`` first freezes everything allocated during set-up (a full
collection over torch, PyBullet and Zenoh's objects takes tens of
milliseconds), and can run its thread at a real-time priority
(``realtime_priority``) so that other processes cannot preempt a tick.
"""

from __future__ import annotations

import gc
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import zenoh

from modules_hw.backend import Backend
from modules_hw.catalog import DEFAULT_CATALOG, Catalog
from robotd.control import Controller, ControlSettings, Event, State, TickRecord
from robotd.discovery import Discovery, InfoReply, QueryDone, TokenChange
from robotd.messages import EStop, Goal, MessageError, Status, estop_key, goal_key, status_key
from robotd.policy_source import PolicySource
from robotd.telemetry import Telemetry, sim_link_boxes
from robotd.zenoh_config import ZenohSettings, router_config

__all__ = ["DaemonSettings", "Daemon"]

log = logging.getLogger(__name__)
_LEVELS = {"INFO": logging.INFO, "WARN": logging.WARNING, "ERROR": logging.ERROR}


@dataclass(frozen=True)
class DaemonSettings:
    """Everything the daemon needs besides its backend and policy."""

    robot: str = "r1"
    """Robot name: the ``<robot>`` in ``robotd/<robot>/...``."""
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    """Zenoh session of the daemon (router by default)."""
    control: ControlSettings = field(default_factory=ControlSettings)
    """Control-loop limits and timeouts."""
    status_period: float = 1.0
    """Seconds between periodic status messages."""
    settle: float = 0.25
    """Longest wait [s] for info queries in flight before a changed design is applied anyway."""
    query_timeout: float = 0.5
    """How long a module has to answer its info query [s]."""
    poses_every: int = 3
    """Log link poses for the 3D view every this many ticks (sim only; 0: never)."""
    torch_threads: int = 1
    """Threads torch may use (set on open; 1 is fastest and steadiest at batch 1; 0: leave as is)."""
    realtime_priority: int = 0
    """SCHED_FIFO priority (1-99) of the loop thread while ``run`` ticks, so other processes cannot
    preempt a tick (Linux; needs root or CAP_SYS_NICE, else a warning; 0: leave the scheduler as is)."""

    def __post_init__(self) -> None:
        if not 0 <= self.realtime_priority <= 99:
            raise ValueError("realtime_priority must lie in 0-99 (0: off)")


@dataclass(frozen=True)
class _RawGoal:
    payload: bytes


@dataclass(frozen=True)
class _RawEStop:
    payload: bytes


class Daemon:
    """See the module docstring. Use as a context manager or call ``open`` / ``close``."""

    def __init__(
        self,
        settings: DaemonSettings,
        backend: Backend,
        policy: PolicySource,
        telemetry: Telemetry | None = None,
        catalog: Catalog = DEFAULT_CATALOG,
    ) -> None:
        self.settings = settings
        self.telemetry = telemetry
        self.catalog = catalog
        self.controller = Controller(backend, policy, settings.control,
                                     sink=telemetry.submit if telemetry else None)
        self.inbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.session: zenoh.Session | None = None
        self.discovery: Discovery | None = None
        self.events: list[Event] = []
        """Every event so far (the demo summarises them)."""
        self.ready_at: float | None = None
        """Monotonic time the daemon last entered READY."""
        self.design_at: float | None = None
        """Monotonic time the controller last took a new design."""
        self._declared: list[Any] = []
        self._dirty_since: float | None = None
        self._last_status = 0.0
        self._bad_inputs = 0
        self._drops_reported = 0

    # -- lifecycle ------------------------------------------------------------------

    def open(self) -> Daemon:
        s = self.settings
        if s.torch_threads > 0:
            import torch

            torch.set_num_threads(s.torch_threads)
        self.session = zenoh.open(router_config(s.zenoh))
        inbox = self.inbox
        self._declared = [
            self.session.declare_subscriber(goal_key(s.robot), lambda x: inbox.put(_RawGoal(x.payload.to_bytes()))),
            self.session.declare_subscriber(estop_key(s.robot), lambda x: inbox.put(_RawEStop(x.payload.to_bytes()))),
        ]
        self.discovery = Discovery(self.session, s.robot, inbox, catalog=self.catalog, query_timeout=s.query_timeout)
        self.discovery.start()
        self._publish(Status(State.DISCOVERING.value, event="daemon started"))
        return self

    def close(self) -> None:
        """Zero and idle the actuators, close Zenoh and the backend (telemetry is the caller's)."""
        self.controller.set_design(None)
        self._flush_events()
        if self.discovery is not None:
            self.discovery.close()
        for entity in self._declared:
            entity.undeclare()
        self._declared = []
        if self.session is not None:
            self.session.close()
            self.session = None
        self.controller.backend.close()

    def __enter__(self) -> Daemon:
        return self.open()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def state(self) -> State:
        return self.controller.state

    # -- the inbox --------------------------------------------------------------------

    def service(self, until: float = 0.0) -> None:
        """Handle inbox items until monotonic time ``until`` (0: only what is there now)."""
        while True:
            timeout = until - time.monotonic()
            try:
                item = self.inbox.get(timeout=timeout) if timeout > 0 else self.inbox.get_nowait()
            except queue.Empty:
                self._apply_design()
                return
            self._handle(item)
            if self.inbox.empty():
                self._apply_design()
                self._flush_events()

    def _handle(self, item: object) -> None:
        if isinstance(item, TokenChange | InfoReply | QueryDone):
            assert self.discovery is not None
            self._record(self.discovery.handle(item))
            if self._dirty_since is None:
                self._dirty_since = time.monotonic()
        elif isinstance(item, _RawGoal):
            try:
                self.controller.set_goal(Goal.decode(item.payload))
            except MessageError as exc:
                self._bad_input(f"malformed goal ignored: {exc}")
        elif isinstance(item, _RawEStop):
            self._estop(item.payload)

    def _estop(self, payload: bytes) -> None:
        try:
            msg = EStop.decode(payload)
        except MessageError as exc:
            # An E-stop that cannot be read is still an E-stop.
            self.controller.estop("a malformed E-stop message")
            self._bad_input(f"malformed E-stop treated as engage: {exc}")
            return
        if msg.engage:
            self.controller.estop(msg.source)
        else:
            self.controller.reset()

    def _bad_input(self, message: str) -> None:
        self._bad_inputs += 1
        if self._bad_inputs <= 10 or self._bad_inputs % 100 == 0:
            self._record([Event("bad_input", f"{message} (#{self._bad_inputs})", "WARN")])

    def _apply_design(self) -> None:
        """Hand a changed design to the controller once no info query is in flight (or after ``settle``)."""
        if self._dirty_since is None or self.discovery is None:
            return
        if self.discovery.busy and time.monotonic() - self._dirty_since < self.settings.settle:
            return
        self._dirty_since = None
        design, transports = self.discovery.design()
        self.controller.set_design(design, transports)
        self._flush_events()

    # -- ticks ----------------------------------------------------------------------------

    def step(self, goal: Goal | None = None, lateness: float = 0.0, next_tick: float | None = None) -> TickRecord:
        """Service the inbox, optionally take an in-process goal, run one tick, publish its events.

        The telemetry worker stands back while this runs; ``next_tick`` (monotonic
        time the caller will start the next tick, paced loops) lets it stand back
        just before that too.
        """
        telemetry = self.telemetry
        if telemetry is not None:
            telemetry.tick_started()
        collecting = gc.isenabled()
        if collecting:
            gc.disable()  # collections wait for the gap after the tick
        try:
            self.service(0.0)
            if goal is not None:
                self.controller.set_goal(goal)
            record = self.controller.tick(lateness)
            every = self.settings.poses_every
            if telemetry is not None and every and record.tick % every == 0 and record.feedback is not None:
                boxes = sim_link_boxes(self.controller.backend)
                if boxes is not None:
                    telemetry.submit(boxes)
            self._flush_events()
            if time.monotonic() - self._last_status > self.settings.status_period:
                self._report_drops()
                self._publish(self._status("periodic"))
        finally:
            if collecting:
                gc.enable()
            if telemetry is not None:
                telemetry.tick_finished(next_tick)
        return record

    def run(self, stop: threading.Event, max_ticks: int | None = None, period: float | None = None) -> None:
        """Tick every ``period`` (default: the policy's dt) until ``stop`` is set, servicing the inbox in between."""
        period = period or self.controller.policy_source.dt
        gc.collect()
        gc.freeze()  # set-up's objects live on: later collections need not go through them
        restore = self._realtime()
        deadline = time.monotonic()
        ticks = 0
        try:
            while not stop.is_set() and (max_ticks is None or ticks < max_ticks):
                lateness = max(0.0, time.monotonic() - deadline)
                self.step(lateness=lateness, next_tick=deadline + period)
                ticks += 1
                deadline += period
                if time.monotonic() > deadline + period:
                    deadline = time.monotonic()  # far behind: skip rather than rush, and count it
                    self.controller.timing.misses += 1
                self.service(deadline)
        except BaseException as exc:
            # A bug or an interrupt: zero the actuators before the error goes on.
            self.controller.estop(f"daemon loop stopped by {type(exc).__name__}")
            self._flush_events()
            raise
        finally:
            restore()
            if self.telemetry is not None:
                self.telemetry.tick_finished()  # no tick due any more: the worker logs freely

    def _realtime(self) -> Any:
        """Put the calling thread on SCHED_FIFO at ``realtime_priority``; return what restores it."""
        priority = self.settings.realtime_priority
        if priority <= 0:
            return lambda: None
        try:
            policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (AttributeError, OSError) as exc:  # not Linux, or not allowed
            log.warning("cannot run the control loop at real-time priority %d: %s", priority, exc)
            return lambda: None
        return lambda: os.sched_setscheduler(0, policy, param)

    # -- events and status ------------------------------------------------------------

    def _report_drops(self) -> None:
        drops = self.telemetry.drops if self.telemetry is not None else 0
        if drops > self._drops_reported:
            self._record([Event("telemetry", f"telemetry dropped {drops - self._drops_reported} items "
                                             f"({drops} in all): the sink cannot keep up", "WARN")])
            self._drops_reported = drops
            self._flush_events()

    def _record(self, events: list[Event]) -> None:
        self.controller.events.extend(events)

    def _flush_events(self) -> None:
        for event in self.controller.drain_events():
            self.events.append(event)
            log.log(_LEVELS.get(event.level, logging.INFO), "%s", event.message)
            if event.kind == "state" and event.data.get("state") == State.READY.value:
                self.ready_at = time.monotonic()
            if event.kind == "design":
                self.design_at = time.monotonic()
            if self.telemetry is not None:
                self.telemetry.submit(event)
            self._publish(self._status(event.message, fault=event.message if event.level == "ERROR" else None,
                                       kind=event.kind))

    def _status(self, event: str, fault: str | None = None, kind: str = "periodic") -> Status:
        c = self.controller
        extra: dict[str, Any] = {"kind": kind, "timing": c.timing.summary()}
        if self.telemetry is not None:
            extra["telemetry_drops"] = self.telemetry.drops
        return Status(c.state.value, c.design.label() if c.design else None, event, fault, extra=extra)

    def _publish(self, status: Status) -> None:
        self._last_status = time.monotonic()
        if self.session is not None:
            self.session.put(status_key(self.settings.robot), status.encode())
