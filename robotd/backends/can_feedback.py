"""The CAN backend's receive side: latest feedback per axis, kept by a python-can listener.

A :class:`FeedbackCache` sits on one bus's ``can.Notifier`` thread and keeps
the newest encoder estimate, torque and heartbeat of every axis it knows,
with the monotonic time each arrived, plus the body's IMU. The control
loop takes a :meth:`FeedbackCache.snapshot` without blocking. Frames that
do not decode are counted (and the first few logged), never raised: a bad
frame must not stop the daemon.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np

from modules_hw import imu_can
from modules_hw import odrive as od

__all__ = ["AxisSnapshot", "FeedbackCache", "BitCounter", "FrameLog"]

log = logging.getLogger(__name__)
_LOGGED_DECODE_ERRORS = 5


class BitCounter:
    """Thread-safe running count of frames and bus bits (worst-case stuffing)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.frames = 0
        self.bits = 0

    def add(self, msg: can.Message) -> None:
        bits = od.frame_bits(min(len(msg.data), 8), msg.is_extended_id)
        with self._lock:
            self.frames += 1
            self.bits += bits

    def totals(self) -> tuple[int, int]:
        with self._lock:
            return self.frames, self.bits


@dataclass(frozen=True)
class AxisSnapshot:
    """Copies of the cached arrays (one entry per joint index of this cache)."""

    pos_rev: np.ndarray
    vel_rev_s: np.ndarray
    torque: np.ndarray
    t_encoder: np.ndarray
    t_heartbeat: np.ndarray
    axis_error: np.ndarray
    axis_state: np.ndarray
    rpy: np.ndarray
    gyro: np.ndarray
    t_imu: float


class FeedbackCache(can.Listener):
    """Latest feedback of the axes (and IMU) on one bus."""

    def __init__(
        self,
        node_to_index: dict[int, int],
        num_joints: int,
        imu_node_id: int | None,
        counter: BitCounter,
        log_frame: Callable[[can.Message], None] | None = None,
    ) -> None:
        self._node_to_index = dict(node_to_index)
        self._imu_node = imu_node_id
        self._counter = counter
        self._log_frame = log_frame
        self._lock = threading.Lock()
        n = num_joints
        self._pos, self._vel, self._torque = np.zeros(n), np.zeros(n), np.zeros(n)
        self._t_enc, self._t_hb = np.full(n, -np.inf), np.full(n, -np.inf)
        self._err, self._state = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        self._rpy, self._gyro, self._t_imu = np.zeros(3), np.zeros(3), -np.inf
        self.decode_errors = 0
        self.error_frames = 0
        self.bus_exception: BaseException | None = None

    # -- listener hooks (notifier thread) ---------------------------------------

    def on_message_received(self, msg: can.Message) -> None:
        self._counter.add(msg)
        if self._log_frame is not None:
            self._log_frame(msg)
        if msg.is_error_frame:
            self.error_frames += 1
            return
        node = msg.arbitration_id >> 5 if not msg.is_extended_id else -1
        try:
            if node == self._imu_node and imu_can.is_imu_frame(msg):
                self._store_imu(imu_can.decode_imu(msg))
            elif node in self._node_to_index:
                self._store(self._node_to_index[node], od.decode(msg))
        except od.CanDecodeError as exc:
            self.decode_errors += 1
            if self.decode_errors <= _LOGGED_DECODE_ERRORS:
                log.warning("bad CAN frame %s ignored: %s", msg, exc)

    def on_error(self, exc: Exception) -> None:
        log.error("CAN bus receive failed: %s", exc)
        self.bus_exception = exc

    def _store(self, i: int, frame: od.OdriveFrame) -> None:
        now = time.monotonic()
        with self._lock:
            if isinstance(frame, od.EncoderEstimates):
                self._pos[i], self._vel[i], self._t_enc[i] = frame.pos, frame.vel, now
            elif isinstance(frame, od.Torques):
                self._torque[i] = frame.estimate
            elif isinstance(frame, od.Heartbeat):
                self._err[i], self._state[i], self._t_hb[i] = frame.axis_error, frame.axis_state, now

    def _store_imu(self, frame: imu_can.ImuAttitude | imu_can.ImuRate) -> None:
        with self._lock:
            if isinstance(frame, imu_can.ImuAttitude):
                self._rpy = np.array(frame.rpy)
            else:
                self._gyro, self._t_imu = np.array(frame.gyro), time.monotonic()

    # -- control loop side ---------------------------------------------------------

    @property
    def frames_received(self) -> int:
        """Frames this cache has seen (all of them, also foreign and bad ones)."""
        return self._counter.totals()[0]

    def snapshot(self) -> AxisSnapshot:
        with self._lock:
            return AxisSnapshot(
                self._pos.copy(), self._vel.copy(), self._torque.copy(), self._t_enc.copy(),
                self._t_hb.copy(), self._err.copy(), self._state.copy(), self._rpy.copy(),
                self._gyro.copy(), self._t_imu,
            )

    def clear_errors(self) -> None:
        """Forget cached axis errors after Clear_Errors (the next heartbeat tells the truth)."""
        with self._lock:
            self._err[:] = 0


class FrameLog:
    """python-can's Logger behind a lock (frames come from the notifier threads and the loop)."""

    def __init__(self, path: str) -> None:
        self._writer = can.Logger(path)
        self._lock = threading.Lock()

    def __call__(self, msg: can.Message) -> None:
        with self._lock:
            self._writer.on_message_received(msg)

    def stop(self) -> None:
        with self._lock:
            self._writer.stop()
