"""The simulated backend: the daemon's joints and IMU in a PyBullet world.

Lock-step: every ``write`` applies the command and advances the world one
control step (dt = 1/12 s); with ``realtime=True`` each ``write`` also waits
until wall-clock time catches up with simulated time. ``read`` returns the
state after the last step; its ``stamp`` is simulated time.

PyBullet's velocity control cannot add a feed-forward torque, so the
command's torque is clipped, recorded (``last_command``) and returned, but
not applied: the simulated actuator tracks the velocity set point with its
force limit (0.8 x effort), exactly as during training.

A changed design (``configure`` with another design) rebuilds the world and
drops the new robot where the old body stood (same x, y, yaw), settling it
in place. A flipped robot makes ``read`` raise :class:`BackendFault`;
``configure`` again to put it back on its feet.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from modules_hw.backend import Backend, BackendFault, Feedback, ImuReading, JointCommand
from modules_hw.design import Design
from sim_backend.env import ModularEnv, SimConfig, SimError
from sim_backend.urdf import UrdfError

__all__ = ["SimBackend"]


class SimBackend(Backend):
    """PyBullet behind the Backend lifecycle (see the module docstring)."""

    name: ClassVar[str] = "sim"

    def __init__(
        self, *, realtime: bool = False, seed: int = 0, start_noise: bool = False, config: SimConfig | None = None,
        contact_stiffness: float | None = None, contact_damping: float | None = None,
    ) -> None:
        """``contact_stiffness`` [N/m] / ``contact_damping`` [N s/m] (robot config ``[backend.options]``): soft
        ground contacts, replacing those of ``config`` (default ``SimConfig()``: rigid); a stiffness of 0 means
        rigid. Simulate the world the policy was trained in (its manifest's ``train_config.sim``)."""
        self.realtime = realtime
        self.seed = seed
        self.start_noise = start_noise
        try:
            self.config = (config or SimConfig()).with_contacts(contact_stiffness, contact_damping)
        except (SimError, TypeError, ValueError) as exc:
            raise BackendFault(f"sim backend options: {exc}") from exc
        self.last_command: JointCommand | None = None
        self._env: ModularEnv | None = None
        self._vmax, self._effort = np.zeros(0), np.zeros(0)
        """Per joint of the current design (set with the world)."""
        self._active = False
        self._resets = 0
        self._deadline = 0.0

    @property
    def env(self) -> ModularEnv:
        """The current world (only after ``configure``)."""
        if self._env is None:
            raise BackendFault("the sim backend has no design yet: call configure(design) first")
        return self._env

    def configure(self, design: Design, transports: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        """Build the world for ``design`` (transports are ignored); a new design lands where the old one stood."""
        old = self._env
        if old is not None and old.design == design and not old.flipped:
            self._active = False
            old.command_velocity(np.zeros(old.num_joints))
            return
        pose = None
        if old is not None:
            base = old.base_state()
            pose = (float(base[0]), float(base[1]), float(base[5]))
            old.close()
            self._env = None
        try:
            env = ModularEnv(design, start_noise=self.start_noise, config=self.config)
        except (UrdfError, SimError) as exc:
            raise BackendFault(f"cannot simulate design {design.label()}: {exc}") from exc
        env.reset(seed=self.seed + self._resets, options={"pose": pose} if pose else None)
        self._resets += 1
        self._env, self._active = env, False
        self._vmax, self._effort = self._limits(env)

    def activate(self) -> None:
        self.env  # noqa: B018 - raises when not configured
        self._active = True
        self._deadline = time.monotonic()

    def read(self) -> Feedback:
        env = self.env
        base = env.base_state()
        if env.flipped:
            raise BackendFault(
                f"the simulated robot flipped over (roll {base[3]:+.2f}, pitch {base[4]:+.2f} rad); "
                "deactivate and configure again to reset it"
            )
        q, dq, tau = env.joint_state()
        imu = ImuReading(rpy=base[3:6].copy(), gyro=env.body_gyro())
        return Feedback(env.time, q, dq, tau, imu, base_state=base, info={"sim_time": env.time})

    def write(self, command: JointCommand) -> JointCommand:
        """Clip to +-vmax / +-effort, apply the velocity, advance one control step; return what was sent."""
        env = self.env
        vmax, effort = self._vmax, self._effort
        velocity = np.asarray(command.velocity, dtype=float)
        torque = np.asarray(command.torque, dtype=float)
        if velocity.shape != vmax.shape or torque.shape != vmax.shape:
            raise BackendFault(
                f"command needs {vmax.size} velocities and torques (design {env.design.label()}), "
                f"got {velocity.shape} and {torque.shape}"
            )
        if not (np.isfinite(velocity).all() and np.isfinite(torque).all()):
            raise BackendFault("command holds non-finite values; refusing to send it")
        if self._active:
            sent = JointCommand(velocity, torque).clipped(vmax, effort)
        else:
            sent = JointCommand.zeros(vmax.size)
        env.command_velocity(sent.velocity)
        env.advance()
        self.last_command = sent
        if self.realtime:
            self._pace(env.dt)
        return sent

    @staticmethod
    def _limits(env: ModularEnv) -> tuple[np.ndarray, np.ndarray]:
        joints = [j for m in env.design.modules for j in env.design.catalog[m.type].joints]
        return np.array([j.vmax for j in joints]), np.array([j.effort for j in joints])

    def _pace(self, dt: float) -> None:
        self._deadline += dt
        delay = self._deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -dt:
            self._deadline = time.monotonic()  # fell behind: do not rush to catch up

    def deactivate(self) -> None:
        self._active = False
        if self._env is not None:
            self._env.command_velocity(np.zeros(self._env.num_joints))

    def close(self) -> None:
        self.deactivate()
        if self._env is not None:
            self._env.close()
            self._env = None
