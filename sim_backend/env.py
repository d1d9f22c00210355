"""The PyBullet world of one design, with a small Gymnasium-style API.

::

    with ModularEnv(Design.from_name("wnwwnw"), start_noise=True) as env:
        states = env.reset(seed=0)          # one array per module, design.modules order
        result = env.step(np.zeros(env.num_joints))
        result.states, result.terminated, result.info["torque"]

Simulation facts (``SimConfig``): physics at 1/240 s, 20 physics steps per
control step (dt = 1/12 s). An action u in [-1, 1] per joint (in
``Design.joint_names()`` order) is a velocity-control target u * vmax with
force limit 0.8 * effort. Reset drops the robot from 0.3 m and settles it
for 100 physics steps with the joints held at their start angles (nominal,
plus +-pi/8 uniform noise with ``start_noise``; then joint velocities get
+-0.1 vmax noise). An episode terminates when |roll| or |pitch| exceeds
pi/2 (the body's z axis points below the horizon). Links of the robot collide
with each other (not parent/child pairs), except two limb modules whose
types both set geometry ``collide_with_other_modules`` to 0 (neighbouring
wheels, see the catalog); the body and the ground collide with everything.

States follow the catalog's layout: the body has 12 world-frame entries
(x, y, z, roll, pitch, yaw of the chassis frame, world linear velocity of
the chassis origin, world angular velocity); a limb has its non-continuous
joint angles, then all its joint velocities.

Each env owns one PyBullet client (``p.DIRECT``), so many envs live in one
process. The same seed gives the same rollout.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from types import TracebackType
from typing import Any

import numpy as np
import pybullet as p

from modules_hw.design import Design
from sim_backend.urdf import design_urdf_path, link_frictions, link_name, module_links

__all__ = ["SimConfig", "StepResult", "Snapshot", "ModularEnv", "SimError", "state_slices"]

URDF_FLAGS = (
    p.URDF_USE_INERTIA_FROM_FILE
    | p.URDF_USE_SELF_COLLISION
    | p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
    | p.URDF_USE_IMPLICIT_CYLINDER
)
"""Inertia as written, self-collision without parent/child pairs, exact cylinders."""


class SimError(RuntimeError):
    """The simulation could not be built or was used wrongly."""


@dataclass(frozen=True)
class SimConfig:
    """Physics and reset parameters of the simulated world (PAPER_FACTS.md values)."""

    physics_dt: float = 1.0 / 240.0
    """Physics time step [s]."""
    substeps: int = 20
    """Physics steps per control step (dt = physics_dt * substeps)."""
    drop_height: float = 0.3
    """Height of the chassis origin the robot is dropped from at reset [m]."""
    settle_steps: int = 100
    """Physics steps to settle after the drop, joints held at their start angles."""
    joint_noise: float = math.pi / 8
    """Half-width of the uniform start noise on joint angles [rad] (with start_noise)."""
    velocity_noise: float = 0.1
    """Half-width of the uniform start noise on joint velocities, as a fraction of vmax."""
    force_scale: float = 0.8
    """Velocity-control force limit as a fraction of the actuator's effort."""
    flip_limit: float = math.pi / 2
    """Terminate when |roll| or |pitch| exceeds this [rad]."""
    gravity: float = 9.81
    """Gravitational acceleration [m/s^2]."""
    self_collision: bool = True
    """Links of the robot collide with each other (parent/child pairs never do, nor modules exempted by the catalog)."""
    visual_shapes: bool = False
    """Load the URDF's visual shapes (only a GUI or camera images need them; loading is 3x slower)."""
    contact_stiffness: float | None = None
    """Soft contacts: stiffness [N/m] of every contact link's (chassis, feet, wheels) contact with the ground.
    None: PyBullet's rigid contacts, with which the load on a design standing on four or more points is
    indeterminate and the solver shares it out unevenly and asymmetrically (wwwwww at rest: 52.6 N on the
    rear-left wheel, 2.2 N on the rear-right one; ``bench/mirror_symmetry.py``). Not the paper's;
    ``configs/cpu_soft.toml`` trains with 30000 N/m (a config's ``[sim]`` table), and so was the shipped
    policy trained."""
    contact_damping: float = 300.0
    """Damping [N s/m] of the soft contacts (only with ``contact_stiffness``)."""

    def __post_init__(self) -> None:
        if self.contact_stiffness is not None and not self.contact_stiffness > 0:
            raise SimError(f"contact_stiffness {self.contact_stiffness!r}: give a positive stiffness [N/m], or None")
        if not self.contact_damping >= 0:
            raise SimError(f"contact_damping {self.contact_damping!r}: give a damping >= 0 [N s/m]")

    def with_contacts(self, stiffness: float | None = None, damping: float | None = None) -> SimConfig:
        """A copy with other ground contacts: ``stiffness`` [N/m] (0: PyBullet's rigid ones, the convention of
        configs and command lines) and ``damping`` [N s/m]; None keeps this config's. Bad values raise SimError."""
        out = self
        if stiffness is not None:
            out = replace(out, contact_stiffness=float(stiffness) or None)
        if damping is not None:
            out = replace(out, contact_damping=float(damping))
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "sim settings") -> SimConfig:
        """The config of a stored ``dataclasses.asdict`` form (rollout files' ``meta["sim"]``).

        Keys it lacks take their defaults: fields added since (the contact settings) default to the world
        such files were made in. An unknown key raises SimError naming it.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise SimError(f"{where}: unknown simulator setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**data)

    def describe(self) -> str:
        """One line naming the contact model, for logs and reports."""
        if self.contact_stiffness is None:
            return "rigid contacts"
        return f"soft contacts ({self.contact_stiffness:g} N/m, {self.contact_damping:g} N s/m)"


@dataclass(frozen=True)
class StepResult:
    """What one control step returns."""

    states: list[np.ndarray]
    """Per-module states after the step, in ``design.modules`` order."""
    terminated: bool
    """The robot flipped (|roll| or |pitch| > flip_limit)."""
    truncated: bool
    """The time limit was reached."""
    info: dict[str, Any] = field(default_factory=dict)
    """``torque``: applied joint torques [Nm] in joint order (last physics step)."""


@dataclass(frozen=True)
class Snapshot:
    """A saved world of one :class:`ModularEnv` (:meth:`ModularEnv.snapshot`)."""

    state_id: int
    """PyBullet's id of the saved state (in that env's client)."""
    steps: int
    """Control steps since the reset when it was taken."""


@dataclass(frozen=True)
class _Joints:
    """Per-joint constants in ``Design.joint_names()`` order."""

    index: list[int]
    vmax: np.ndarray
    force: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    nominal: np.ndarray
    damping: np.ndarray
    continuous: np.ndarray

    @classmethod
    def of(cls, design: Design, index: list[int], force_scale: float) -> _Joints:
        js = [j for m in design.modules for j in design.catalog[m.type].joints]
        arr = lambda f: np.array([f(j) for j in js], dtype=float)  # noqa: E731
        return cls(
            index,
            arr(lambda j: j.vmax),
            arr(lambda j: force_scale * j.effort),
            arr(lambda j: j.lower),
            arr(lambda j: j.upper),
            arr(lambda j: j.nominal),
            arr(lambda j: j.actuator.damping),
            np.array([j.continuous for j in js], dtype=bool),
        )


def _state_layout(design: Design) -> tuple[np.ndarray, list[slice]]:
    """Gather indices into [base(12), q(n), dq(n)] giving the flat state, and per-module slices."""
    n = design.num_joints
    gather: list[int] = []
    slices: list[slice] = []
    j0 = 0
    for m in design.modules:
        mtype = design.catalog[m.type]
        start = len(gather)
        if mtype.floating_base:
            gather.extend(range(12))
        joints = range(j0, j0 + mtype.num_joints)
        gather.extend(12 + j for j, jt in zip(joints, mtype.joints, strict=True) if not jt.continuous)
        gather.extend(12 + n + j for j in joints)
        slices.append(slice(start, len(gather)))
        j0 += mtype.num_joints
    return np.array(gather, dtype=np.intp), slices


def state_slices(design: Design) -> list[slice]:
    """Per-module slices of the flat state (``ModularEnv.flat_state``), design.modules order."""
    return _state_layout(design)[1]


class ModularEnv:
    """One design in its own PyBullet world (see the module docstring)."""

    def __init__(
        self,
        design: Design,
        *,
        start_noise: bool = False,
        time_limit: int | None = None,
        config: SimConfig | None = None,
    ) -> None:
        self.design = design
        self.start_noise = start_noise
        self.time_limit = time_limit
        self.config = config or SimConfig()
        self.joint_names = design.joint_names()
        self.num_joints = len(self.joint_names)
        self._gather, self.state_slices = _state_layout(design)
        self.state_dim = len(self._gather)
        self._rng = np.random.default_rng()
        self._client = p.connect(p.DIRECT)
        if self._client < 0:
            raise SimError("could not start a PyBullet physics client")
        try:
            self._build()
        except Exception:
            p.disconnect(physicsClientId=self._client)
            raise
        self._steps = 0
        self._fresh = True
        self._gains = np.ones(self.num_joints)
        self._read()

    # -- construction -------------------------------------------------------------

    def _build(self) -> None:
        c, cfg = self._client, self.config
        p.setGravity(0, 0, -cfg.gravity, physicsClientId=c)
        p.setTimeStep(cfg.physics_dt, physicsClientId=c)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        self.ground_id = p.createMultiBody(0, plane, physicsClientId=c)
        p.changeDynamics(self.ground_id, -1, lateralFriction=self.design.catalog.ground_friction, physicsClientId=c)
        self.urdf_path = design_urdf_path(self.design)
        flags = URDF_FLAGS if cfg.visual_shapes else URDF_FLAGS | p.URDF_IGNORE_VISUAL_SHAPES
        if not cfg.self_collision:
            flags &= ~(p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT)
        self.body_id = p.loadURDF(str(self.urdf_path), [0, 0, cfg.drop_height], flags=flags, physicsClientId=c)
        by_name = {
            p.getJointInfo(self.body_id, i, physicsClientId=c)[1].decode(): i
            for i in range(p.getNumJoints(self.body_id, physicsClientId=c))
        }
        self._j = _Joints.of(self.design, [by_name[n] for n in self.joint_names], cfg.force_scale)
        links = {p.getJointInfo(self.body_id, i, physicsClientId=c)[12].decode(): i for i in by_name.values()}
        self._link_names = {i: name for name, i in links.items()}
        self._link_names[-1] = p.getBodyInfo(self.body_id, physicsClientId=c)[0].decode()
        self._apply_dynamics(links)
        if cfg.self_collision:
            self._exempt_module_pairs(links)
        self._com_local: tuple[float, float, float] = p.getDynamicsInfo(self.body_id, -1, physicsClientId=c)[3]

    def _apply_dynamics(self, links: dict[str, int]) -> None:
        """Friction per contact link and damping per joint, from the catalog."""
        c = self._client
        soft = self.config.contact_stiffness
        for fr in link_frictions(self.design):
            kw: dict[str, Any] = {"lateralFriction": fr.lateral}
            if fr.anisotropic is not None:
                kw["anisotropicFriction"] = fr.anisotropic
            if soft is not None:
                kw.update(contactStiffness=float(soft), contactDamping=float(self.config.contact_damping))
            p.changeDynamics(self.body_id, links.get(fr.link, -1), physicsClientId=c, **kw)
        for j, damping in zip(self._j.index, self._j.damping, strict=True):
            p.changeDynamics(self.body_id, j, jointDamping=float(damping), physicsClientId=c)

    def _exempt_module_pairs(self, links: dict[str, int]) -> None:
        """No collisions between links of two limb modules whose types both set
        ``collide_with_other_modules`` to 0 in their catalog geometry (wheels: a
        modelling simplification, see the catalog). Body and ground contacts stay."""
        c, b = self._client, self.body_id
        exempt = [
            [links[link_name(m.uid, spec.name)] for spec in module_links(self.design.catalog[m.type])]
            for m in self.design.modules
            if self.design.catalog[m.type].geometry.get("collide_with_other_modules", 1.0) == 0.0
            and not self.design.catalog[m.type].floating_base
        ]
        for k, own in enumerate(exempt):
            for other in exempt[k + 1 :]:
                for i in own:
                    for j in other:
                        p.setCollisionFilterPair(b, b, i, j, 0, physicsClientId=c)

    # -- Gymnasium-style API ---------------------------------------------------------

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return self.config.physics_dt * self.config.substeps

    @property
    def time(self) -> float:
        """Simulated time since the last reset [s]."""
        return self._steps * self.dt

    @property
    def vmax(self) -> np.ndarray:
        """Per-joint maximum speed [rad/s] (action 1 = this velocity target)."""
        return self._j.vmax.copy()

    @property
    def force_limit(self) -> np.ndarray:
        """Per-joint velocity-control force limit [Nm] (force_scale x effort)."""
        return self._j.force.copy()

    @property
    def joint_indices(self) -> list[int]:
        """PyBullet joint indices in ``Design.joint_names()`` order."""
        return list(self._j.index)

    @property
    def client(self) -> int:
        """The PyBullet client id of this env's world."""
        return self._client

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> list[np.ndarray]:
        """Drop and settle the robot; return the per-module states.

        ``options``: ``{"pose": (x, y, yaw)}`` places the drop there (default the origin).
        Every reset starts from a freshly built world (contact caches of earlier
        episodes would otherwise make episodes depend on their history).
        """
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        x, y, yaw = (options or {}).get("pose", (0.0, 0.0, 0.0))
        c, cfg, j = self._client, self.config, self._j
        if not self._fresh:
            p.resetSimulation(physicsClientId=c)
            self._build()
        self._fresh = False
        q0 = j.nominal.copy()
        if self.start_noise:
            q0 += self._rng.uniform(-cfg.joint_noise, cfg.joint_noise, self.num_joints)
            q0 = np.where(j.continuous, j.nominal, np.clip(q0, j.lower, j.upper))
        self._teleport(np.array([x, y, cfg.drop_height, 0, 0, yaw, 0, 0, 0, 0, 0, 0]), q0, np.zeros(self.num_joints))
        self._settle(q0)
        if self.start_noise:
            dq = self._rng.uniform(-1, 1, self.num_joints) * cfg.velocity_noise * j.vmax
            self._read()
            self._reset_joints(self._q, dq)
        self._command(np.zeros(self.num_joints))
        self._steps = 0
        self._read()
        return self.module_states()

    def _settle(self, q0: np.ndarray) -> None:
        c, j = self._client, self._j
        hold = ~j.continuous
        idx = [i for i, h in zip(j.index, hold, strict=True) if h]
        p.setJointMotorControlArray(
            self.body_id, idx, p.POSITION_CONTROL, targetPositions=list(q0[hold]),
            forces=list(j.force[hold]), physicsClientId=c,
        )
        spin = [i for i, h in zip(j.index, hold, strict=True) if not h]
        if spin:
            p.setJointMotorControlArray(
                self.body_id, spin, p.VELOCITY_CONTROL, targetVelocities=[0.0] * len(spin),
                forces=list(j.force[~hold]), physicsClientId=c,
            )
        for _ in range(self.config.settle_steps):
            p.stepSimulation(physicsClientId=c)

    def step(self, action: Sequence[float] | np.ndarray) -> StepResult:
        """Apply u in [-1, 1] per joint (clipped) for one control step."""
        u = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        if u.shape != (self.num_joints,):
            raise SimError(f"action must have {self.num_joints} entries (one per joint), got shape {u.shape}")
        self._command(u * self._j.vmax)
        return self.advance()

    @property
    def velocity_gains(self) -> np.ndarray:
        """Per-joint actuator gains: joint j is driven at ``gains[j]`` times the velocity it is commanded.

        All ones (the default) is the nominal robot. Other gains model actuators that run fast or slow, e.g.
        one side of a robot weaker than the other (``python -m policy.dagger --gain-jitter``). They belong
        to the actuators, so they persist across resets until set again.
        """
        return self._gains.copy()

    @velocity_gains.setter
    def velocity_gains(self, gains: Sequence[float] | np.ndarray) -> None:
        g = np.asarray(gains, dtype=float)
        if g.shape != (self.num_joints,):
            raise SimError(f"velocity_gains must have {self.num_joints} entries (one per joint), got shape {g.shape}")
        if not (np.isfinite(g).all() and (g > 0).all()):
            raise SimError(f"velocity_gains must be finite and positive, got {g.tolist()}")
        self._gains = g.copy()

    def _command(self, velocity: np.ndarray) -> None:
        p.setJointMotorControlArray(
            self.body_id, self._j.index, p.VELOCITY_CONTROL, targetVelocities=(velocity * self._gains).tolist(),
            forces=self._j.force.tolist(), physicsClientId=self._client,
        )

    def command_velocity(self, velocity: np.ndarray) -> None:
        """Set velocity-control targets [rad/s] directly (no clipping, no stepping)."""
        self._command(np.asarray(velocity, dtype=float))

    def advance(self) -> StepResult:
        """Run one control step with the current motor targets."""
        c = self._client
        for _ in range(self.config.substeps):
            p.stepSimulation(physicsClientId=c)
        self._steps += 1
        self._read()
        truncated = self.time_limit is not None and self._steps >= self.time_limit
        return StepResult(self.module_states(), self.flipped, truncated, {"torque": self._tau.copy()})

    # -- state ---------------------------------------------------------------------

    def _read(self) -> None:
        """Fetch joints and base in as few calls as possible; plain floats beat numpy on 3-vectors."""
        c, b, n = self._client, self.body_id, self.num_joints
        q, dq, _, tau = zip(*p.getJointStates(b, self._j.index, physicsClientId=c), strict=True)
        pos, orn = p.getBasePositionAndOrientation(b, physicsClientId=c)
        (vx, vy, vz), (wx, wy, wz) = p.getBaseVelocity(b, physicsClientId=c)
        m = p.getMatrixFromQuaternion(orn)
        cx, cy, cz = self._com_local
        ox, oy, oz = m[0] * cx + m[1] * cy + m[2] * cz, m[3] * cx + m[4] * cy + m[5] * cz, m[6] * cx + m[7] * cy + m[8] * cz
        base = (
            pos[0] - ox, pos[1] - oy, pos[2] - oz, *p.getEulerFromQuaternion(orn),
            vx - (wy * oz - wz * oy), vy - (wz * ox - wx * oz), vz - (wx * oy - wy * ox), wx, wy, wz,
        )
        self._full = np.array((*base, *q, *dq, *tau))  # [base 12 | q n | dq n | tau n]
        self._base, self._q = self._full[:12], self._full[12 : 12 + n]
        self._dq, self._tau = self._full[12 + n : 12 + 2 * n], self._full[12 + 2 * n :]
        self._rot = m

    def base_state(self) -> np.ndarray:
        """The body's 12-vector: chassis origin x, y, z, roll, pitch, yaw, world lin vel, world ang vel."""
        return self._base.copy()

    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint (angles [rad], velocities [rad/s], applied torques [Nm]); drive angles accumulate."""
        return self._q.copy(), self._dq.copy(), self._tau.copy()

    def body_gyro(self) -> np.ndarray:
        """Angular rate in the body frame [rad/s] (what the IMU measures)."""
        return np.asarray(np.reshape(self._rot, (3, 3)).T @ self._base[9:12])

    def ground_loads(self) -> dict[str, float]:
        """Normal force [N] of the ground on each robot link touching it now, summed over its contact points."""
        loads: dict[str, float] = {}
        for cp in p.getContactPoints(self.body_id, self.ground_id, physicsClientId=self._client):
            name = self._link_names[cp[3]]
            loads[name] = loads.get(name, 0.0) + float(cp[9])
        return loads

    def flat_state(self) -> np.ndarray:
        """All module states concatenated (``state_slices`` index it)."""
        return self._full[self._gather]

    def module_states(self) -> list[np.ndarray]:
        """Per-module states in ``design.modules`` order."""
        flat = self.flat_state()
        return [flat[s] for s in self.state_slices]

    @property
    def flipped(self) -> bool:
        """|roll| or |pitch| beyond the flip limit."""
        lim = self.config.flip_limit
        return bool(abs(self._base[3]) > lim or abs(self._base[4]) > lim)

    def set_state(self, module_states: Sequence[np.ndarray]) -> None:
        """Teleport the body pose and twist and the joints to the given per-module states.

        Continuous joints (wheel drives) keep their accumulated angle.
        """
        if len(module_states) != len(self.state_slices):
            raise SimError(f"set_state needs {len(self.state_slices)} module states, got {len(module_states)}")
        flat = np.concatenate([np.asarray(s, dtype=float).ravel() for s in module_states])
        if flat.shape != (self.state_dim,):
            raise SimError(f"module states hold {flat.size} values; this design's state has {self.state_dim}")
        full = self._full.copy()
        full[self._gather] = flat
        n = self.num_joints
        self._teleport(full[:12], full[12 : 12 + n], full[12 + n : 12 + 2 * n])
        self._read()

    def snapshot(self) -> Snapshot:
        """The world as it is now (PyBullet's in-memory ``saveState``: poses, velocities and contacts), to go
        back to with :meth:`restore`; free it with :meth:`forget`. A reset rebuilds the world and drops every
        snapshot taken before it."""
        return Snapshot(p.saveState(physicsClientId=self._client), self._steps)

    def restore(self, snap: Snapshot) -> list[np.ndarray]:
        """Go back to ``snap`` exactly (stepping on from it repeats what followed it); the per-module states."""
        p.restoreState(stateId=snap.state_id, physicsClientId=self._client)
        self._steps = snap.steps
        self._read()
        return self.module_states()

    def forget(self, snap: Snapshot) -> None:
        """Free a snapshot's memory in PyBullet."""
        p.removeState(snap.state_id, physicsClientId=self._client)

    def _teleport(self, base: np.ndarray, q: np.ndarray, dq: np.ndarray) -> None:
        c, b = self._client, self.body_id
        orn = p.getQuaternionFromEuler(base[3:6].tolist())
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        offset = rot @ np.array(self._com_local)
        w = base[9:12]
        p.resetBasePositionAndOrientation(b, (base[:3] + offset).tolist(), orn, physicsClientId=c)
        p.resetBaseVelocity(b, (base[6:9] + np.cross(w, offset)).tolist(), w.tolist(), physicsClientId=c)
        self._reset_joints(q, dq)

    def _reset_joints(self, q: np.ndarray, dq: np.ndarray) -> None:
        for i, j in enumerate(self._j.index):
            p.resetJointState(self.body_id, j, float(q[i]), float(dq[i]), physicsClientId=self._client)

    # -- lifetime ------------------------------------------------------------------

    def close(self) -> None:
        """Disconnect this env's PyBullet client. Safe to call more than once."""
        if self._client >= 0:
            p.disconnect(physicsClientId=self._client)
            self._client = -1

    def __enter__(self) -> ModularEnv:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
