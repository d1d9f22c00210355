"""Telemetry to Rerun: a bounded queue drained by a worker thread.

The control loop calls :meth:`Telemetry.submit` (never blocks: when the
queue is full the item is dropped and counted). The worker logs to one
``rr.RecordingStream`` under ``robot/``:

===================================  =============================================
``robot/design``                     design graph (GraphNodes + GraphEdges)
``robot/joints/<uid>/<quantity>``    one series per joint of the module (named
                                     after the joint): ``position``,
                                     ``velocity``, ``velocity_cmd``,
                                     ``torque_ff``, ``torque``
``robot/body/attitude``              roll, pitch, yaw [rad]
``robot/body/rate``                  wx, wy, wz body rates [rad/s]
``robot/velocity/goal``              commanded vx, vy, wz (yaw frame)
``robot/velocity/asked``             vx, vy, wz the policy was asked for: the
                                     goal after the heading hold (ticks the
                                     policy ran)
``robot/velocity/achieved``          achieved vx, vy, wz (where known: sim)
``robot/loop/<m>``                   ``work_ms``, ``deadline_misses``,
                                     ``telemetry_drops``
``robot/backend/<name>``             the backend's ``Feedback.info`` figures, one
                                     scalar each (can: ``can_bus_load``,
                                     ``can_bits_per_tick``, ``can_frames_per_tick``,
                                     ``can_decode_errors``; sim: ``sim_time``)
``robot/state``                      state code (0 DISCOVERING .. 3 SAFE_STOP)
``robot/events``                     TextLog: joins, leaves, state changes, faults
``robot/world/links``                Boxes3D around the links (sim)
===================================  =============================================

A module's joints share one entity per quantity (one series per joint) so a
tick costs a few dozen log calls, not one per joint and quantity.

The worker stands back while the loop works: the loop calls
:meth:`Telemetry.tick_started` and :meth:`Telemetry.tick_finished` around
each tick (a paced loop also says when the next tick is due), and the
worker, which checks before each group of log calls, waits while a tick
runs or is due within ``quiet_before_tick``. Python's GIL lets one thread
run Python at a time and hands it over only every few milliseconds, so a
worker logging during a tick would stretch the tick by up to that much.
Only when the worker falls behind by more than half its queue (a
lock-step loop with no gaps between ticks) does it log during ticks, to
catch up rather than drop.

Timelines: ``tick`` (sequence) and ``time`` (the backend's clock).
Sinks: a file (``save``), a viewer (``connect``), or a gRPC server (``serve``).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from modules_hw.design import Design
from robotd.control import Event, State, TickRecord

__all__ = ["TelemetrySettings", "Telemetry", "default_blueprint", "STATE_CODES", "LinkBoxes"]

log = logging.getLogger(__name__)

STATE_CODES = {State.DISCOVERING: 0, State.READY: 1, State.ACTIVE: 2, State.SAFE_STOP: 3}
_JOINT_FIELDS = ("position", "velocity", "velocity_cmd", "torque_ff", "torque")


@dataclass(frozen=True)
class TelemetrySettings:
    """Where telemetry goes (any combination; none: telemetry off)."""

    save: Path | None = None
    """Write the recording to this .rrd file."""
    connect: str | None = None
    """Stream to a running viewer, e.g. ``rerun+http://127.0.0.1:9876/proxy``."""
    serve: bool = False
    """Serve the recording over gRPC (viewers connect to the printed URL)."""
    queue_size: int = 256
    """Items held for the worker before new ones are dropped."""
    quiet_before_tick: float = 0.002
    """The worker starts no log call this long [s] before a paced tick is due."""
    application_id: str = "robotd"

    def __post_init__(self) -> None:
        if self.quiet_before_tick < 0:
            raise ValueError("quiet_before_tick must not be negative")

    @property
    def enabled(self) -> bool:
        return self.save is not None or self.connect is not None or self.serve


@dataclass(frozen=True)
class LinkBoxes:
    """Link poses for the 3D view: centres [N, 3], xyzw quaternions [N, 4], half sizes [N, 3]."""

    centers: np.ndarray
    quaternions: np.ndarray
    half_sizes: np.ndarray


def default_blueprint() -> rrb.Blueprint:
    """Design graph and 3D robot on the left, body / velocity / loop plots and events on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.GraphView(origin="/robot/design", name="design"),
                rrb.Spatial3DView(origin="/robot/world", name="robot"),
                rrb.TextLogView(origin="/robot/events", name="events"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/robot/velocity", name="goal vs achieved velocity"),
                rrb.TimeSeriesView(origin="/robot/body", name="body attitude and rate"),
                rrb.TimeSeriesView(origin="/robot/joints", name="joints"),
                rrb.TimeSeriesView(origin="/robot/loop", name="loop timing"),
                rrb.TimeSeriesView(origin="/robot/backend", name="backend (bus load)"),
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )


class Telemetry:
    """Non-blocking telemetry: ``submit`` from the loop, a worker logs to Rerun."""

    def __init__(self, settings: TelemetrySettings, recording: rr.RecordingStream | None = None) -> None:
        self.settings = settings
        self.rec = recording or rr.RecordingStream(settings.application_id)
        self.drops = 0
        self.logged = 0
        self.serve_url: str | None = None
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=settings.queue_size)
        self._thread = threading.Thread(target=self._work, name="telemetry", daemon=True)
        self._design_label: str | None = None
        self._slices: list[tuple[str, slice]] = []
        self._error: BaseException | None = None
        self._turn = threading.Condition()
        self._in_tick = False
        self._quiet_from = math.inf
        """Monotonic time from which the worker holds off for the next paced tick."""
        self._closing = False
        self.held_s = 0.0
        """Time the worker has spent standing back for ticks [s]."""
        self._open_sinks()
        self._log_static()
        self._thread.start()

    def _open_sinks(self) -> None:
        s, bp = self.settings, default_blueprint()
        if s.save is not None:
            self.rec.save(s.save, default_blueprint=bp)
        if s.connect is not None:
            self.rec.connect_grpc(s.connect, default_blueprint=bp)
        if s.serve:
            self.serve_url = self.rec.serve_grpc(default_blueprint=bp)
            log.warning("telemetry served at %s (open it with: rerun %s)", self.serve_url, self.serve_url)

    def _log_static(self) -> None:
        for path, names in (("robot/body/attitude", ["roll", "pitch", "yaw"]), ("robot/body/rate", ["wx", "wy", "wz"]),
                            ("robot/velocity/goal", ["vx", "vy", "wz"]),
                            ("robot/velocity/asked", ["vx", "vy", "wz"]),
                            ("robot/velocity/achieved", ["vx", "vy", "wz"])):
            self.rec.log(path, rr.SeriesLines(names=names), static=True)

    # -- producer side (the control loop) ---------------------------------------------

    def submit(self, item: TickRecord | Event | LinkBoxes) -> bool:
        """Queue an item; drop and count it when the queue is full. Never blocks."""
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.drops += 1
            return False
        if self._in_tick and self._queue.qsize() == self.settings.queue_size // 2:
            with self._turn:  # far behind: wake the worker standing back, to catch up
                self._turn.notify()
        return True

    def tick_started(self) -> None:
        """The loop starts a tick: the worker starts no log call until :meth:`tick_finished`. Never blocks."""
        self._in_tick = True

    def tick_finished(self, next_tick: float | None = None) -> None:
        """The tick is done; ``next_tick``: monotonic time the next one is due (paced loops), None: not known."""
        quiet_from = math.inf if next_tick is None else next_tick - self.settings.quiet_before_tick
        with self._turn:
            self._in_tick = False
            self._quiet_from = quiet_from
            self._turn.notify()

    def catch_up(self, timeout: float = 1.0) -> bool:
        """Between the ticks of a lock-step loop: wait until the worker holds at most a quarter of its queue.

        A lock-step loop (a simulation that waits for the daemon, as ``robotd demo`` runs without
        ``--realtime``) has no gaps between ticks for the worker to log in, so without this it falls
        behind and drops once the queue is full. Waiting here costs such a loop wall time only, never
        a deadline; a paced loop (a robot) must not call it. Returns whether it caught up within
        ``timeout`` [s] (False also when the worker has stopped).
        """
        if self._in_tick:
            raise RuntimeError("Telemetry.catch_up is for the gaps between ticks, not inside one")
        end = time.monotonic() + timeout
        backlog = self.settings.queue_size // 4
        while self._queue.qsize() > backlog:
            if time.monotonic() >= end or not self._thread.is_alive():
                return False
            time.sleep(0.0005)
        return True

    @property
    def in_tick(self) -> bool:
        """Whether the loop said a tick is running."""
        return self._in_tick

    # -- worker -----------------------------------------------------------------------

    MAX_HOLD = 1.0
    """Longest the worker stands back at one time [s] (a loop that stops without saying so cannot stall it)."""

    def _hold(self) -> bool:
        return (self._in_tick or time.monotonic() >= self._quiet_from) and not self._closing

    def _wait_turn(self) -> None:
        """Called before each group of log calls: wait while a tick runs or is about to, unless far behind."""
        if not self._hold():
            return
        start = time.monotonic()
        backlog = self.settings.queue_size // 2  # waiting besides the item in hand: more than half held
        with self._turn:
            while self._hold() and self._queue.qsize() < backlog:
                left = start + self.MAX_HOLD - time.monotonic()
                if left <= 0:
                    break
                self._turn.wait(left)
        self.held_s += time.monotonic() - start

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                self._wait_turn()
                self._log(item)
                self.logged += 1
            except Exception as exc:  # reported by close(); the loop must not die silently
                self._error = exc
                log.exception("telemetry worker failed; telemetry stops")
                return
            finally:
                self._queue.task_done()

    def _log(self, item: TickRecord | Event | LinkBoxes) -> None:
        if isinstance(item, TickRecord):
            self._tick(item)
        elif isinstance(item, Event):
            self.rec.log("robot/events", rr.TextLog(item.message, level=item.level))
        else:
            self.rec.log("robot/world/links", rr.Boxes3D(centers=item.centers, half_sizes=item.half_sizes,
                                                         quaternions=item.quaternions))

    def _tick(self, r: TickRecord) -> None:
        rec = self.rec
        rec.set_time("tick", sequence=r.tick)
        rec.set_time("time", duration=r.time)
        if r.design is not None and r.design.label() != self._design_label:
            self._log_design(r.design)
            self._wait_turn()
        rec.log("robot/state", rr.Scalars(STATE_CODES[r.state]))
        rec.log("robot/loop/work_ms", rr.Scalars(1e3 * r.work_s))
        rec.log("robot/loop/deadline_misses", rr.Scalars(r.deadline_misses))
        rec.log("robot/loop/telemetry_drops", rr.Scalars(self.drops))
        rec.log("robot/velocity/goal", rr.Scalars(r.goal))
        if r.asked is not None:
            rec.log("robot/velocity/asked", rr.Scalars(r.asked))
        fb = r.feedback
        if fb is None or r.design is None:
            return
        self._wait_turn()
        for name, value in fb.info.items():
            rec.log(f"robot/backend/{name}", rr.Scalars(float(value)))
        rec.log("robot/body/attitude", rr.Scalars(fb.imu.rpy))
        rec.log("robot/body/rate", rr.Scalars(fb.imu.gyro))
        if fb.base_state is not None:
            base = fb.base_state
            c, s = np.cos(base[5]), np.sin(base[5])
            rec.log("robot/velocity/achieved",
                    rr.Scalars([c * base[6] + s * base[7], -s * base[6] + c * base[7], base[11]]))
        self._log_joints(r)

    def _log_joints(self, r: TickRecord) -> None:
        assert r.feedback is not None and r.design is not None
        fb, cmd = r.feedback, r.command
        zeros = np.zeros_like(fb.position)
        columns = (fb.position, fb.velocity, cmd.velocity if cmd else zeros, cmd.torque if cmd else zeros, fb.torque)
        for uid, joints in self._slices:
            self._wait_turn()
            for field_name, values in zip(_JOINT_FIELDS, columns, strict=True):
                self.rec.log(f"robot/joints/{uid}/{field_name}", rr.Scalars(values[joints]))

    def _log_design(self, design: Design) -> None:
        self._design_label = design.label()
        self._slices = []
        start = 0
        for m in design.modules:
            joints = design.catalog[m.type].joints
            if joints:
                self._slices.append((m.uid, slice(start, start + len(joints))))
                names = [j.name for j in joints]
                for field_name in _JOINT_FIELDS:
                    self.rec.log(f"robot/joints/{m.uid}/{field_name}", rr.SeriesLines(names=names), static=True)
            start += len(joints)
        ids = [m.uid for m in design.modules]
        labels = [f"{m.uid} ({m.type})" for m in design.modules]
        self.rec.log("robot/design", rr.GraphNodes(ids, labels=labels))
        edges = [(ids[p], ids[c]) for p, c, _ in design.edges()]
        self.rec.log("robot/design", rr.GraphEdges(edges, graph_type="directed"))

    # -- shutdown ---------------------------------------------------------------------

    def close(self, timeout: float = 10.0) -> None:
        """Drain the queue, flush the sinks; raises if the worker failed."""
        with self._turn:
            self._closing = True  # drain without standing back for ticks
            self._turn.notify()
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout)
        self.rec.flush()
        if self.settings.save is not None:
            self.rec.disconnect()
        if self._error is not None:
            raise RuntimeError(f"telemetry failed: {self._error}") from self._error


def sim_link_boxes(backend: object) -> LinkBoxes | None:
    """World-aligned boxes around each link of a PyBullet-backed robot; None for other backends.

    Duck-typed on ``backend.env.body_id`` / ``backend.env.client`` so the
    daemon needs no knowledge of the sim backend. Call it on the loop thread
    (PyBullet is not thread-safe).
    """
    env = getattr(backend, "_env", None)
    body, client = getattr(env, "body_id", None), getattr(env, "client", None)
    if body is None or client is None:
        return None
    import pybullet as p

    links = range(-1, p.getNumJoints(body, physicsClientId=client))
    boxes = np.array([p.getAABB(body, i, physicsClientId=client) for i in links], dtype=float)
    lo, hi = boxes[:, 0, :], boxes[:, 1, :]
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (len(boxes), 1))
    return LinkBoxes((lo + hi) / 2, quats, (hi - lo) / 2)
