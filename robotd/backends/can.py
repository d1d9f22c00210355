"""The ``can`` backend: ODrive axes and the body's IMU over python-can (CAN Simple).

Addresses come from the modules' descriptors: ``configure(design,
transports)`` takes, per module uid, ``{"can": {"bus": "can0", "node_ids":
[3, 4, 5]}}`` (one node id per joint, in the module type's joint order) and
for the module that carries the IMU ``{"can": {"bus": "can0", "imu_node_id":
63}}``. One python-can bus (and one ``can.Notifier``) is opened per bus name.

Lifecycle on the wire:

- ``configure``: buses open, feedback cached; waits for every axis's first
  encoder estimate and heartbeat (``startup_timeout_s``).
- ``activate``: refuses an uncalibrated module unless ``allow_uncalibrated``;
  Clear_Errors, Set_Controller_Mode (velocity, passthrough), Set_Axis_State
  (closed loop).
- ``write``: one Set_Input_Vel per joint per tick, clipped to the joint's
  limits and converted with the calibration (joint rad/s, Nm -> motor rev/s,
  drive torque).
- ``read``: never blocks; raises :class:`BackendFault` on stale feedback
  (encoder older than ``feedback_timeout_s``, heartbeat older than
  ``heartbeat_timeout_s``), an axis error, an axis that left closed loop,
  a bus error or bus-off. Before raising it sends zero velocity and idle.
- ``deactivate``: zero velocity, then idle; ``estop`` sends the Estop frame.

Bus load (bits per tick from frame bit lengths with worst-case stuffing,
against the bitrate) is reported in ``Feedback.info``. ``can_log`` writes
every frame sent and received with python-can's own logger (candump .log).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from calib.record import CalibrationError, JointArrays, JointCalibration, ModuleCalibration
from calib.store import CalibrationStore
from modules_hw import odrive as od
from modules_hw.backend import Backend, BackendFault, Feedback, ImuReading, JointCommand
from modules_hw.design import Design
from robotd.backends.can_feedback import BitCounter, FeedbackCache, FrameLog
from robotd.backends.can_layout import can_layout
from robotd.errors import ConfigError

__all__ = ["CanBackendConfig", "CanBackend"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CanBackendConfig:
    """Options of the ``can`` backend (``[backend.options]`` in the daemon's config)."""

    interface: str = "socketcan"
    """python-can interface: ``socketcan`` on a robot, ``virtual`` in tests."""
    channel: str | None = None
    """Bus for modules whose descriptor names none (e.g. ``can0``)."""
    bitrate: int = 1_000_000
    """Bus bitrate [bit/s], for opening the bus and for the bus-load figure."""
    feedback_timeout_s: float = 0.1
    """An axis whose newest encoder estimate is older than this is stale -> fault."""
    heartbeat_timeout_s: float = 0.35
    """An axis whose newest heartbeat is older than this is stale -> fault (heartbeats come every 100 ms)."""
    startup_timeout_s: float = 1.0
    """How long ``configure`` waits for every axis's first feedback."""
    calibration_dir: str | None = None
    """Calibration directory (default: $ROBOTD_CALIB_DIR, then ~/.config/robotd/calib)."""
    allow_uncalibrated: bool = False
    """Activate modules without a calibration record (identity conversion). Never on a real robot."""
    can_log: str | None = None
    """Write every frame sent and received to this candump ``.log`` file."""

    def __post_init__(self) -> None:
        for name in ("feedback_timeout_s", "heartbeat_timeout_s", "startup_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"can backend option {name} must be positive, not {getattr(self, name)!r}")
        if not (isinstance(self.bitrate, int) and self.bitrate > 0):
            raise ConfigError(f"can backend option bitrate must be a positive integer [bit/s], not {self.bitrate!r}")


class CanBackend(Backend):
    """ODrive CAN Simple axes + the body's IMU frames on python-can buses."""

    name = "can"

    def __init__(self, *, ground_truth: Callable[[], np.ndarray] | None = None, **options: Any) -> None:
        """``options`` are :class:`CanBackendConfig` fields.

        ``ground_truth`` (emulation only, never from a config file): returns the
        true 12-vector body state for ``Feedback.base_state``, so a
        hardware-in-the-loop run can score itself like the sim backend.
        """
        self.config = CanBackendConfig(**options)
        self._ground_truth = ground_truth
        self._buses: dict[str, can.BusABC] = {}
        self._notifiers: list[can.Notifier] = []
        self._caches: dict[str, FeedbackCache] = {}
        self._log: FrameLog | None = None
        self._tx = BitCounter()
        self._rx = BitCounter()
        self._active = False
        self._activated_at = 0.0
        self._last_info = (time.monotonic(), 0, 0)
        self._design: Design | None = None

    # -- configure ------------------------------------------------------------------

    def configure(self, design: Design, transports: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        self._close_buses()
        self._design = design
        self._layout = layout = can_layout(design, transports, self.config.channel)
        try:
            self._load_calibration(design)
        except CalibrationError as exc:
            raise BackendFault(f"calibration: {exc}") from exc
        self._vmax, self._effort = _limits(design)
        if self.config.can_log and self._log is None:  # one log for the backend's life, across designs
            self._log = FrameLog(self.config.can_log)
        try:
            for name in sorted(set(layout.bus) | ({layout.imu[0]} if layout.imu else set())):
                self._open_bus(name)
        except (can.CanError, OSError, ValueError) as exc:
            self._close_buses()
            raise BackendFault(f"cannot open CAN bus ({self.config.interface}): {exc}") from exc
        self._wait_for_feedback()

    def _load_calibration(self, design: Design) -> None:
        store = CalibrationStore(self.config.calibration_dir)
        joints: list[JointCalibration] = []
        self.uncalibrated: list[str] = []
        self._gyro_bias = np.zeros(3)
        for m in design.modules:
            mtype = design.catalog[m.type]
            if not mtype.joints and not mtype.has_imu:
                continue
            record = store.load(m.uid)
            if record is None or (mtype.has_imu and record.imu is None):
                self.uncalibrated.append(m.uid)
                record = ModuleCalibration(m.uid, m.type, {j.name: JointCalibration() for j in mtype.joints})
            if record.module_type != m.type:
                raise CalibrationError(f"calibration of {m.uid!r} is for a {record.module_type}, not a {m.type}")
            joints += record.joint_list([j.name for j in mtype.joints])
            if mtype.has_imu and record.imu is not None:
                self._gyro_bias = np.array(record.imu.gyro_bias)
        self.calibration = JointArrays.of(joints)
        self._calib_dir = store.directory

    def _open_bus(self, name: str) -> None:
        bus = can.Bus(interface=self.config.interface, channel=name, bitrate=self.config.bitrate)
        self._buses[name] = bus
        lay = self._layout
        nodes = {n: i for i, (b, n) in enumerate(zip(lay.bus, lay.node, strict=True)) if b == name}
        imu_node = lay.imu[1] if lay.imu and lay.imu[0] == name else None
        cache = FeedbackCache(nodes, len(lay.node), imu_node, self._rx, self._log)
        self._caches[name] = cache
        self._notifiers.append(can.Notifier(bus, [cache], timeout=0.05))

    def _wait_for_feedback(self) -> None:
        deadline = time.monotonic() + self.config.startup_timeout_s
        while True:
            missing = self._silent_nodes()
            if not missing or time.monotonic() > deadline:
                break
            time.sleep(0.01)
        if missing:
            self._close_buses()
            raise BackendFault(
                f"no feedback within {self.config.startup_timeout_s} s from {', '.join(missing)}; "
                "check power, wiring, bitrate and the node ids the modules announce"
            )

    def _silent_nodes(self) -> list[str]:
        s = self._merged()
        lay = self._layout
        out = [f"{b}:node {n}" for i, (b, n) in enumerate(zip(lay.bus, lay.node, strict=True))
               if not (np.isfinite(s["t_enc"][i]) and np.isfinite(s["t_hb"][i]))]
        if lay.imu and not np.isfinite(self._caches[lay.imu[0]].snapshot().t_imu):
            out.append(f"{lay.imu[0]}:IMU node {lay.imu[1]}")
        return out

    # -- activate / deactivate ----------------------------------------------------------

    def activate(self) -> None:
        self._require_configured()
        if self.uncalibrated and not self.config.allow_uncalibrated:
            raise BackendFault(
                f"module(s) {', '.join(self.uncalibrated)} have no calibration in {self._calib_dir}; "
                "run `robotd calib zero --module UID` (and `robotd calib imu` for the body), "
                "or set allow_uncalibrated for a bench test"
            )
        for bus, node in self._axes():
            self._send(bus, od.ClearErrors(node))
        for cache in self._caches.values():
            cache.clear_errors()
        for bus, node in self._axes():
            self._send(bus, od.SetControllerMode(node, od.ControlMode.VELOCITY_CONTROL, od.InputMode.PASSTHROUGH))
            self._send(bus, od.InputVel(node, 0.0, 0.0))
            self._send(bus, od.SetAxisState(node, od.AxisState.CLOSED_LOOP_CONTROL))
        self._active, self._activated_at = True, time.monotonic()

    def deactivate(self) -> None:
        self._stop_axes(estop=False)

    def estop(self) -> None:
        """Send the Estop frame to every axis (they disarm with ESTOP_REQUESTED until Clear_Errors)."""
        self._stop_axes(estop=True)

    def clear_errors(self) -> None:
        """Clear_Errors to every axis: the operator's reset after an E-stop or a drive fault."""
        if self._design is None or not self._buses:
            return
        for bus, node in self._axes():
            self._send(bus, od.ClearErrors(node))
        for cache in self._caches.values():
            cache.clear_errors()

    def _stop_axes(self, estop: bool) -> None:
        self._active = False
        if self._design is None or not self._buses:
            return
        for bus, node in self._axes():
            try:
                if estop:
                    self._send(bus, od.Estop(node))
                else:
                    self._send(bus, od.InputVel(node, 0.0, 0.0))
                    self._send(bus, od.SetAxisState(node, od.AxisState.IDLE))
            except BackendFault as exc:  # keep stopping the other axes; the watchdog covers this one
                log.error("could not stop node %d on %s: %s", node, bus, exc)

    # -- read / write -----------------------------------------------------------------

    def read(self) -> Feedback:
        self._require_configured()
        try:
            self._check_bus()
            s = self._merged()
            self._check_axes(s)
        except BackendFault:
            self._stop_axes(estop=False)
            raise
        c = self.calibration
        rpy, gyro = self._imu()
        return Feedback(
            stamp=time.monotonic(),
            position=c.joint_pos(s["pos"]),
            velocity=c.joint_vel(s["vel"]),
            torque=c.joint_torque(s["torque"]),
            imu=ImuReading(rpy, gyro - self._gyro_bias),
            base_state=None if self._ground_truth is None else self._ground_truth(),
            info=self._bus_info(),
        )

    def write(self, command: JointCommand) -> JointCommand:
        self._require_configured()
        n = len(self._layout.node)
        vel, torque = np.asarray(command.velocity, float), np.asarray(command.torque, float)
        if vel.shape != (n,) or torque.shape != (n,):
            raise BackendFault(f"command for {vel.shape}/{torque.shape} joints; this design has {n}")
        if not (np.all(np.isfinite(vel)) and np.all(np.isfinite(torque))):
            self._stop_axes(estop=False)
            raise BackendFault("non-finite joint command refused; axes stopped")
        sent = JointCommand(vel, torque).clipped(self._vmax, self._effort)
        rev_s, drive_t = self.calibration.motor_vel(sent.velocity), self.calibration.drive_torque(sent.torque)
        for i, (bus, node) in enumerate(self._axes()):
            self._send(bus, od.InputVel(node, float(rev_s[i]), float(drive_t[i])))
        return sent

    # -- checks ---------------------------------------------------------------------------

    def _check_bus(self) -> None:
        for name, bus in self._buses.items():
            cache = self._caches[name]
            if cache.bus_exception is not None:
                raise BackendFault(f"CAN bus {name} failed: {cache.bus_exception}")
            if bus.state == can.BusState.ERROR:
                raise BackendFault(f"CAN bus {name} is bus-off; check termination, wiring and bitrate")
            if cache.error_frames:
                raise BackendFault(f"CAN bus {name}: {cache.error_frames} error frame(s) received")

    def _check_axes(self, s: dict[str, np.ndarray]) -> None:
        now, cfg, lay = time.monotonic(), self.config, self._layout
        enc_age, hb_age = now - s["t_enc"], now - s["t_hb"]
        left = (s["state"] != od.AxisState.CLOSED_LOOP_CONTROL) & (s["t_hb"] > self._activated_at + 0.05)
        checks = (
            (enc_age > cfg.feedback_timeout_s, lambda i: f"encoder feedback {enc_age[i]:.3f} s old (stale)"),
            (hb_age > cfg.heartbeat_timeout_s, lambda i: f"heartbeat {hb_age[i]:.3f} s old (stale)"),
            (s["err"] != 0, lambda i: f"axis error {od.AxisError(int(s['err'][i]))!r}"),
            (left & self._active, lambda i: f"axis left closed loop (state {int(s['state'][i])})"),
        )
        for bad, why in checks:
            if bad.any():
                i = int(np.argmax(bad))
                others = f" (and {int(bad.sum()) - 1} more)" if bad.sum() > 1 else ""
                raise BackendFault(f"{self._joint_names[i]} ({lay.bus[i]}:node {lay.node[i]}): {why(i)}{others}")
        if lay.imu and now - self._caches[lay.imu[0]].snapshot().t_imu > cfg.feedback_timeout_s:
            raise BackendFault(f"IMU ({lay.imu[0]}:node {lay.imu[1]}): no rate frame for {cfg.feedback_timeout_s} s")

    # -- helpers ------------------------------------------------------------------------

    def _merged(self) -> dict[str, np.ndarray]:
        """Per-joint feedback, each joint from the cache of its own bus."""
        snaps = {name: c.snapshot() for name, c in self._caches.items()}
        keys = {"pos": "pos_rev", "vel": "vel_rev_s", "torque": "torque", "t_enc": "t_encoder",
                "t_hb": "t_heartbeat", "err": "axis_error", "state": "axis_state"}
        if len(snaps) == 1:  # the usual case: every joint on one bus
            only = next(iter(snaps.values()))
            return {k: getattr(only, f) for k, f in keys.items()}
        bus = np.array(self._layout.bus)
        out = {}
        for k, f in keys.items():
            merged = np.array(getattr(next(iter(snaps.values())), f))
            for name, snap in snaps.items():
                merged = np.where(bus == name, getattr(snap, f), merged)
            out[k] = merged
        return out

    def _imu(self) -> tuple[np.ndarray, np.ndarray]:
        if self._layout.imu is None:
            return np.zeros(3), np.zeros(3)
        snap = self._caches[self._layout.imu[0]].snapshot()
        return snap.rpy, snap.gyro

    def _bus_info(self) -> dict[str, float]:
        now = time.monotonic()
        (tf, tb), (rf, rb) = self._tx.totals(), self._rx.totals()
        t0, bits0, frames0 = self._last_info
        self._last_info = (now, tb + rb, tf + rf)
        interval = max(now - t0, 1e-9)
        bits = tb + rb - bits0
        return {
            "can_bits_per_tick": float(bits),
            "can_bus_load": bits / (interval * self.config.bitrate * max(len(self._buses), 1)),
            "can_frames_per_tick": float(tf + rf - frames0),
            "can_decode_errors": float(sum(c.decode_errors for c in self._caches.values())),
        }

    def _axes(self) -> Sequence[tuple[str, int]]:
        return list(zip(self._layout.bus, self._layout.node, strict=True))

    @property
    def _joint_names(self) -> list[str]:
        assert self._design is not None
        return self._design.joint_names()  # only on the way to a fault

    def _send(self, bus: str, frame: od.OdriveFrame) -> None:
        msg = od.encode(frame)
        msg.channel = bus
        try:
            self._buses[bus].send(msg, timeout=0.01)
        except can.CanError as exc:
            raise BackendFault(f"CAN bus {bus}: send failed ({exc}); check the bus (bus-off, unplugged)") from exc
        self._tx.add(msg)
        if self._log is not None:
            msg.timestamp = time.time()
            self._log(msg)

    def _require_configured(self) -> None:
        if self._design is None or not self._buses:
            raise BackendFault("the can backend is not configured (call configure(design, transports) first)")

    def _close_buses(self) -> None:
        for notifier in self._notifiers:
            notifier.stop()
        for bus in self._buses.values():
            bus.shutdown()
        self._notifiers, self._buses, self._caches = [], {}, {}

    def close(self) -> None:
        self.deactivate()
        self._close_buses()
        if self._log is not None:
            self._log.stop()
            self._log = None
        self._design = None


def _limits(design: Design) -> tuple[np.ndarray, np.ndarray]:
    joints = [j for m in design.modules for j in design.catalog[m.type].joints]
    vmax = np.array([j.vmax for j in joints]) if joints else np.zeros(0)
    effort = np.array([j.effort for j in joints]) if joints else np.zeros(0)
    return vmax, effort

