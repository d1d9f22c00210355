"""The control loop and its state machine.

States: DISCOVERING -> READY (design known, policy built, actuators idle)
-> ACTIVE (enabled) -> SAFE_STOP (fault or E-stop, latched) -> READY after
reset. Any design change zeroes the commands at once, leaves ACTIVE,
rebuilds the policy for the new design from the same weights and waits for
a new enable: a goal with ``enable`` set that follows one without it (or
no fresh goal at all) since the robot became READY.

One :meth:`Controller.tick`: read feedback -> policy inputs from the
*previous* tick's feedback (the policy was trained with one step of
latency) and the latest valid goal (its yaw rate corrected by the heading
hold, :mod:`policy.heading`, when the checkpoint or the settings ask for
one; reset whenever the robot is not driven) -> policy -> clamp to the joint limits,
reject non-finite -> write -> hand a :class:`TickRecord` to the telemetry
sink (which must not block). A goal that is stale, absent or not enabled
gives a zero command (zero velocity set points and torques). On any fault
the command is zeroed first, then the fault is reported.

The controller is not thread-safe: one thread (the daemon's loop, or a
test) calls every method. :mod:`robotd.daemon` runs it on a timer.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from modules_hw.backend import Backend, BackendFault, Feedback, JointCommand, clip
from modules_hw.design import Design
from modules_hw.errors import RobotdError
from policy import layouts
from policy.heading import HeadingHold, is_rate
from robotd.messages import Goal, MessageError
from robotd.observation import ObservationBuilder, goal_to_displacement
from robotd.policy_source import DesignPolicy, PolicySource
from robotd.timing import TimingStats

__all__ = ["State", "ControlSettings", "Event", "TickRecord", "Controller"]


class State(enum.StrEnum):
    DISCOVERING = "DISCOVERING"
    READY = "READY"
    ACTIVE = "ACTIVE"
    SAFE_STOP = "SAFE_STOP"


@dataclass(frozen=True)
class ControlSettings:
    """Limits and timeouts of the control loop."""

    goal_timeout: float = 0.5
    """A goal older than this [s] is stale: zero command."""
    velocity_scale: float = 1.0
    """Fraction of each joint's vmax the commanded velocity is clamped to (0-1]."""
    torque_scale: float = 1.0
    """Fraction of each joint's effort the feed-forward torque is clamped to (0-1]."""
    heading_hold: float | None = None
    """Gain [1/s] of the heading hold around the policy (:mod:`policy.heading`: the goal's yaw rate
    corrected by the integrated gyro error); 0: off; None: the checkpoint's ``inference.heading_hold``."""
    heading_turn_cap: float | None = None
    """The heading hold's turn cap [rad/s]: it never asks for a turn faster than max(|goal yaw rate|, this)
    (:attr:`policy.heading.HeadingHold.turn_cap`), on every design; None: the checkpoint's
    ``inference.heading_turn_cap`` on the designs it holds on (the shipped policy: 0.85 rad/s on designs with
    four or more legs, which stall when asked to turn near the yaw-rate limit; docs/policy_report.md, "The turn
    cap on designs with four or more legs")."""

    def __post_init__(self) -> None:
        if self.goal_timeout <= 0:
            raise ValueError("goal_timeout must be positive")
        if not (0 < self.velocity_scale <= 1 and 0 < self.torque_scale <= 1):
            raise ValueError("velocity_scale and torque_scale must lie in (0, 1]")
        if self.heading_hold is not None and not is_rate(self.heading_hold):
            raise ValueError(f"heading_hold must be a gain >= 0 [1/s] (0: off), got {self.heading_hold!r}")
        if self.heading_turn_cap is not None and not is_rate(self.heading_turn_cap):
            raise ValueError(f"heading_turn_cap must be a yaw rate >= 0 [rad/s], got {self.heading_turn_cap!r}")

    def heading_hold_gain(self, policy: PolicySource) -> float:
        """The heading-hold gain in force with ``policy``: this setting, else the checkpoint's (0: off)."""
        return float(self.heading_hold if self.heading_hold is not None else getattr(policy, "heading_hold", 0.0))

    def heading_turn_cap_in_force(self, policy: PolicySource, design: Design | None = None) -> float | None:
        """The heading hold's turn cap with ``policy`` on ``design``: this setting (on every design), else the
        checkpoint's on that design (``inference.heading_turn_cap``, on designs with at least
        ``inference.heading_turn_cap_min_legs`` legs); None: none. Without a design, the checkpoint's cap
        whatever design it applies to."""
        if self.heading_turn_cap is not None:
            return self.heading_turn_cap
        per_design = getattr(policy, "heading_turn_cap_for", None)
        if design is not None and per_design is not None:
            return per_design(design)
        return getattr(policy, "heading_turn_cap", None)

    def heading_turn_cap_described(self, policy: PolicySource) -> str:
        """The turn cap in force, in words, for the daemon's log ("" when none)."""
        cap = self.heading_turn_cap_in_force(policy)
        if cap is None:
            return ""
        legs = 0 if self.heading_turn_cap is not None else int(getattr(policy, "heading_turn_cap_min_legs", 0))
        return f", turn cap {cap:g} rad/s" + (f" on designs with {legs} or more legs" if legs else "")


@dataclass(frozen=True)
class Event:
    """Something the operator should know: a state change, a module joined or left, a fault."""

    kind: str
    """Short tag: ``state``, ``design``, ``fault``, ``goal_rejected``, ``module_joined``, ..."""
    message: str
    level: str = "INFO"
    """``INFO``, ``WARN`` or ``ERROR``."""
    data: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TickRecord:
    """Everything one tick did, for telemetry (arrays are copies)."""

    tick: int
    time: float
    state: State
    design: Design | None
    feedback: Feedback | None
    command: JointCommand | None
    goal: np.ndarray
    """The operator's goal (vx, vy, wz) the policy ran on this tick (zero when not valid)."""
    goal_valid: bool
    work_s: float
    """Time the tick took [s], including the backend's read and write."""
    backend_s: float
    """Part of ``work_s`` spent inside the backend's read and write [s] (the plant in sim)."""
    deadline_misses: int = 0
    """Deadline misses so far."""
    asked: np.ndarray | None = None
    """(vx, vy, wz) the policy was asked for: the goal after the heading hold (the goal itself without one;
    None when the policy did not run this tick)."""


class Controller:
    """The state machine plus one tick of the loop; see the module docstring."""

    def __init__(
        self,
        backend: Backend,
        policy: PolicySource,
        settings: ControlSettings = ControlSettings(),
        *,
        clock: Callable[[], float] = time.monotonic,
        sink: Callable[[TickRecord], object] | None = None,
    ) -> None:
        self.backend = backend
        self.policy_source = policy
        self._goal_limits = policy.limits
        """The checkpoint's goal limits (read once: a source builds them on each access)."""
        self.settings = settings
        self.clock = clock
        self.sink = sink
        self.state = State.DISCOVERING
        self.design: Design | None = None
        self.events: list[Event] = []
        """Events not yet collected by :meth:`drain_events`."""
        self.timing = TimingStats(policy.dt)
        self.ticks = 0
        self._policy: DesignPolicy | None = None
        self._obs: ObservationBuilder | None = None
        self._prev: Feedback | None = None
        self._goal: Goal | None = None
        self._goal_at = -math.inf
        self._armed = False
        self._configured = False
        self._active_backend = False
        self._transports: Mapping[str, Mapping[str, Any]] | None = None
        self._goal_rejections = 0
        self._last_rejection_event = -math.inf
        self._limits = (np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))
        self._out_map = _OutputMap.empty()
        self._num_joints = 0
        self.warmup_s = 0.0
        """How long the policy's warm-up forward for the latest design took [s]."""
        gain, lim = settings.heading_hold_gain(policy), self._goal_limits
        cap = settings.heading_turn_cap_in_force(policy)
        self.heading_hold = HeadingHold(gain, lim.max_yaw_rate, lim.max_speed, turn_cap=cap) if gain else None
        """The heading hold around the policy (None: off); reset at every tick that is not driving
        (no valid goal, not ACTIVE), so each drive starts from the heading the robot has then."""

    # -- events ---------------------------------------------------------------------

    def _emit(self, kind: str, message: str, level: str = "INFO", **data: Any) -> None:
        self.events.append(Event(kind, message, level, data))

    def drain_events(self) -> list[Event]:
        out, self.events = self.events, []
        return out

    def _set_state(self, state: State, why: str) -> None:
        if state != self.state:
            old, self.state = self.state, state
            self._emit("state", f"{old} -> {state}: {why}", state=str(state), previous=str(old))

    # -- operator inputs ------------------------------------------------------------

    def set_goal(self, goal: Goal) -> None:
        """A goal arrived (now, by ``clock``). Goals beyond the policy's limits are rejected."""
        lim = self._goal_limits
        try:
            goal.check_limits(lim.max_speed, lim.max_yaw_rate)
        except MessageError as exc:
            self._goal_rejections += 1
            now = self.clock()
            if now - self._last_rejection_event >= 1.0:  # a sender stuck over the limit: once a second
                self._last_rejection_event = now
                self._emit("goal_rejected", f"goal rejected: {exc} ({self._goal_rejections} so far)", "WARN",
                           seq=goal.seq)
            return
        self._goal, self._goal_at = goal, self.clock()

    def _valid_goal(self) -> Goal | None:
        goal = self._goal
        if goal is None or not goal.enable or self.clock() - self._goal_at > self.settings.goal_timeout:
            return None
        return goal

    def estop(self, source: str = "") -> None:
        """Latch SAFE_STOP with zero commands; only :meth:`reset` leaves it.

        Zero command and idle first; then, where the backend has an ``estop()``
        method (the can backend: the ODrive Estop frame), that as well.
        :meth:`reset` calls the backend's ``clear_errors()`` where it has one.
        """
        self._zero_and_idle()
        self._backend_call("estop", "backend E-stop")
        self._set_state(State.SAFE_STOP, f"E-stop{' from ' + source if source else ''}")

    def _backend_call(self, name: str, what: str) -> None:
        """Call the backend's optional method ``name`` (``estop``, ``clear_errors``) where it has one."""
        method = getattr(self.backend, name, None)
        if not self._configured or not callable(method):
            return
        try:
            method()
        except BackendFault as exc:
            self._emit("fault", f"{what} failed: {exc}", "ERROR")

    def reset(self) -> None:
        """Leave SAFE_STOP: READY again (re-configuring the backend) or DISCOVERING without a design."""
        if self.state != State.SAFE_STOP:
            return
        if self.design is None:
            self._set_state(State.DISCOVERING, "reset without a design")
            return
        self._backend_call("clear_errors", "clearing drive errors")
        if self._configure(self.design, self._transports):
            self._set_state(State.READY, "reset")

    # -- design changes -------------------------------------------------------------

    def set_design(self, design: Design | None, transports: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        """A new design graph (None: no body). Zero at once, rebuild, wait for a new enable."""
        if design == self.design and (design is None or transports == self._transports):
            return
        self._zero_and_idle()
        old = self.design.label() if self.design else None
        self.design, self._transports = design, transports
        self._policy = self._obs = None
        self._prev = None
        if design is None:
            self._emit("design", f"design lost (was {old})", "WARN", design=None)
            if self.state != State.SAFE_STOP:
                self._set_state(State.DISCOVERING, "no body present")
            return
        self._emit("design", f"design {design.label()} ({len(design.modules)} modules)", design=design.label())
        if self.heading_hold is not None:  # the turn cap may depend on the design (its number of legs)
            self.heading_hold.turn_cap = self.settings.heading_turn_cap_in_force(self.policy_source, design)
            self.heading_hold.reset()
        try:
            self._policy = self._warm(self.policy_source.for_design(design), design)
        except RobotdError as exc:  # CheckpointError, or a warm-up forward that fails
            self._emit("fault", f"policy refuses design {design.label()}: {exc}", "ERROR")
            self._set_state(State.DISCOVERING if self.state != State.SAFE_STOP else State.SAFE_STOP,
                            "no policy for this design")
            return
        self._obs = ObservationBuilder(design)
        lower, upper, vmax, effort = layouts.joint_limits(design)
        self._limits = (lower, upper, vmax * self.settings.velocity_scale, effort * self.settings.torque_scale)
        self._out_map = _OutputMap.for_design(design, vmax, effort)
        self._num_joints = design.num_joints
        if self.state == State.SAFE_STOP:
            return  # stays latched; reset configures the backend
        if self._configure(design, transports):
            self._set_state(State.READY, f"design {design.label()} ready")

    def _warm(self, policy: DesignPolicy, design: Design) -> DesignPolicy:
        """One forward on zero inputs, so the first ACTIVE tick is not a cold start.

        A fresh process's first forward takes several tenths of a second
        (lazy initialisation in torch), longer than an ODrive's watchdog.
        """
        dims = layouts.policy_in_dims(design.catalog)
        start = time.perf_counter()
        policy([np.zeros(dims[m.type]) for m in design.modules])
        self.warmup_s = time.perf_counter() - start
        return policy

    def _configure(self, design: Design, transports: Mapping[str, Mapping[str, Any]] | None) -> bool:
        self._armed = False
        try:
            self.backend.configure(design, transports)
        except BackendFault as exc:
            self._configured = False
            self._fault(f"backend cannot configure {design.label()}: {exc}")
            return False
        self._configured = True
        return True

    # -- faults ---------------------------------------------------------------------

    def _zero_and_idle(self) -> None:
        """Zero command and idle actuators; a fault here is reported, never hidden."""
        if not self._configured:
            return
        try:
            if self.design is not None and self._active_backend:
                self.backend.write(JointCommand.zeros(self.design.num_joints))
        except BackendFault as exc:
            self._emit("fault", f"zero command failed: {exc}", "ERROR")
        finally:
            self._active_backend = False
            try:
                self.backend.deactivate()
            except BackendFault as exc:
                self._emit("fault", f"deactivate failed: {exc}", "ERROR")

    def _fault(self, message: str) -> None:
        self._zero_and_idle()
        self._emit("fault", message, "ERROR")
        self._set_state(State.SAFE_STOP, message)

    # -- the tick -------------------------------------------------------------------

    def tick(self, lateness: float = 0.0) -> TickRecord:
        """One control step; ``lateness`` [s]: how late the runner started it (for the deadline count)."""
        start = time.perf_counter()
        self.ticks += 1
        goal = self._valid_goal()
        self._arming(goal)
        feedback, command, backend_s, used, asked = self._step(goal)
        work = time.perf_counter() - start
        self.timing.record(work, lateness)
        record = TickRecord(
            self.ticks, self.clock(), self.state, self.design, feedback, command,
            used, goal is not None and self.state == State.ACTIVE, work, backend_s, self.timing.misses, asked,
        )
        if self.sink is not None:
            self.sink(record)
        return record

    def _arming(self, goal: Goal | None) -> None:
        """READY -> ACTIVE on an enable edge; activation faults latch SAFE_STOP."""
        if self.state != State.READY:
            return
        if goal is None:
            self._armed = True
            return
        if not self._armed:
            return
        try:
            self.backend.activate()
        except BackendFault as exc:
            self._fault(f"backend cannot activate: {exc}")
            return
        self._active_backend = True
        self._set_state(State.ACTIVE, "enabled by the operator")

    def _step(self, goal: Goal | None) -> tuple[Feedback | None, JointCommand | None, float, np.ndarray,
                                                np.ndarray | None]:
        """(feedback, command sent, backend time [s], goal used, goal the policy was asked for)."""
        zero_goal = np.zeros(3)
        if self.state in (State.DISCOVERING, State.SAFE_STOP) or self.design is None or not self._configured:
            return None, None, 0.0, zero_goal, None
        t0 = time.perf_counter()
        try:
            feedback = self.backend.read()
        except BackendFault as exc:
            self._fault(f"feedback: {exc}")
            return None, None, time.perf_counter() - t0, zero_goal, None
        t_read = time.perf_counter() - t0
        if not _finite(feedback):
            self._fault("non-finite feedback (joint or IMU readings)")
            return feedback, None, t_read, zero_goal, None
        command, used, asked = self._command(feedback, goal)
        if command is None:
            return feedback, None, t_read, zero_goal, None
        t1 = time.perf_counter()
        try:
            sent = self.backend.write(command)
        except BackendFault as exc:
            self._fault(f"write: {exc}")
            return feedback, None, t_read + time.perf_counter() - t1, zero_goal, None
        return feedback, sent, t_read + time.perf_counter() - t1, used, asked

    def _command(self, feedback: Feedback, goal: Goal | None) -> tuple[JointCommand | None, np.ndarray,
                                                                       np.ndarray | None]:
        """The command for this tick (None after a fault), the goal velocity it used and the one the policy
        was asked for (after the heading hold; None when the policy did not run)."""
        assert self.design is not None and self._obs is not None and self._policy is not None
        previous, self._prev = self._prev if self._prev is not None else feedback, feedback
        if self.state != State.ACTIVE or goal is None:
            if self.heading_hold is not None:
                self.heading_hold.reset()  # driving again holds the heading the robot has then
            return JointCommand.zeros(self._num_joints), np.zeros(3), None
        velocity = np.array([goal.vx, goal.vy, goal.wz])
        asked = velocity
        if self.heading_hold is not None:  # from the yaw rate the policy sees (the previous tick's IMU)
            asked = self.heading_hold(velocity, self._obs.yaw_rate(previous), self._goal_limits.dt)
        inputs = self._obs.build(previous, goal_to_displacement(asked, self._goal_limits))
        try:
            outputs = self._policy(inputs)
        except RobotdError as exc:
            self._fault(f"policy: {exc}")
            return None, velocity, None
        command = self._to_command(outputs, feedback.position)
        if command is None:
            self._fault("the policy produced non-finite outputs")
            return None, velocity, None
        return command, velocity, asked

    def _to_command(self, outputs: list[np.ndarray], position: np.ndarray) -> JointCommand | None:
        """Policy outputs -> joint command clamped to vmax / effort; no push past a position limit.

        Per joint the same operations as :func:`policy.layouts.split_policy_output`
        on its module's output, then the clamps, done for all joints at once.
        """
        flat = np.concatenate(outputs, dtype=np.float64)
        if not np.isfinite(flat).all():
            return None
        m = self._out_map
        lower, upper, vmax, effort = self._limits
        vel = clip(flat[m.velocity_at], -1.0, 1.0)
        vel *= m.vmax
        clip(vel, -vmax, vmax)
        vel[((position >= upper) & (vel > 0)) | ((position <= lower) & (vel < 0))] = 0.0
        tau = clip(flat[m.torque_at], -1.0, 1.0)
        tau *= m.effort
        clip(tau, -effort, effort)
        return JointCommand(vel, tau)


class _OutputMap:
    """Where each joint's velocity and torque lie in the concatenated policy outputs (design order).

    A module's output is [u_1..u_J, tau_1..tau_J] (``policy.layouts``); joints
    are numbered module by module, so joint ``k`` of a module whose output
    starts at ``a`` has its velocity at ``a + k`` and its torque at ``a + J + k``.
    """

    def __init__(self, velocity_at: np.ndarray, torque_at: np.ndarray, vmax: np.ndarray, effort: np.ndarray) -> None:
        self.velocity_at, self.torque_at = velocity_at, torque_at
        self.vmax, self.effort = vmax, effort
        """Per joint: the limits the normalised outputs are scaled by (before the settings' scales)."""

    @classmethod
    def for_design(cls, design: Design, vmax: np.ndarray, effort: np.ndarray) -> _OutputMap:
        velocity_at: list[int] = []
        torque_at: list[int] = []
        at = 0
        for node in design.modules:
            j = design.catalog[node.type].num_joints
            velocity_at += range(at, at + j)
            torque_at += range(at + j, at + 2 * j)
            at += 2 * j
        return cls(np.array(velocity_at, dtype=np.intp), np.array(torque_at, dtype=np.intp), vmax, effort)

    @classmethod
    def empty(cls) -> _OutputMap:
        none = np.zeros(0, dtype=np.intp)
        return cls(none, none, np.zeros(0), np.zeros(0))


def _finite(fb: Feedback) -> bool:
    arrays = (fb.position, fb.velocity, fb.torque, fb.imu.rpy, fb.imu.gyro)
    return bool(np.isfinite(np.concatenate(arrays, axis=None)).all())
