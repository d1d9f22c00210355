"""The module catalog: every module type as data.

A module type is described entirely here (ports, joints, limits, masses,
geometry, state and action layouts). Code elsewhere iterates over the
catalog instead of branching on type names, so a new module type needs a
catalog entry (and training), not edits across packages.

Frames. The body frame has x forward, y left, z up. Each port carries a
mounting pose; a module's own frame is the port frame: its +y axis points
outward from the body, +x is tangential (clockwise seen from above), +z up.
All numbers come from ../shared/PAPER_FACTS.md (HEBI X-series modules).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from modules_hw.errors import RobotdError

__all__ = [
    "Actuator",
    "Joint",
    "Port",
    "ModuleType",
    "Catalog",
    "ACTUATORS",
    "BODY",
    "LEG",
    "WHEEL",
    "DEFAULT_CATALOG",
    "UnknownModuleType",
    "BASE_STATE_FIELDS",
    "PORT_HEIGHT",
    "STANCE_HEIGHT",
    "stance_shoulder",
    "wheel_ride_height",
]


class UnknownModuleType(RobotdError, KeyError):
    """A module type name that the catalog does not define."""

    def __init__(self, name: str, known: tuple[str, ...]) -> None:
        super().__init__(name)
        self.name = name
        self.known = known

    def __str__(self) -> str:
        return f"unknown module type {self.name!r}; the catalog knows {', '.join(self.known)}"


@dataclass(frozen=True)
class Actuator:
    """An actuator model (HEBI X-series)."""

    name: str
    """Product name, e.g. ``X8-9``."""
    mass: float
    """Mass [kg]."""
    effort: float
    """Peak torque [Nm]."""
    vmax: float
    """Maximum speed [rad/s]."""
    damping: float
    """Viscous joint damping used in simulation [Nm s/rad]."""


ACTUATORS: Mapping[str, Actuator] = MappingProxyType(
    {
        "X5-9": Actuator("X5-9", mass=0.36, effort=13.0, vmax=1.466, damping=0.1),
        "X8-9": Actuator("X8-9", mass=0.48, effort=20.0, vmax=3.14, damping=0.5),
        "X8-16": Actuator("X8-16", mass=0.50, effort=38.0, vmax=1.571, damping=0.5),
    }
)


@dataclass(frozen=True)
class Joint:
    """One actuated joint of a module."""

    name: str
    """Joint name, unique within its module type (e.g. ``base``)."""
    actuator: Actuator
    """The actuator driving this joint."""
    lower: float
    """Lower position limit [rad] (ignored when ``continuous``)."""
    upper: float
    """Upper position limit [rad] (ignored when ``continuous``)."""
    nominal: float = 0.0
    """Nominal (standing / neutral) angle [rad], used by costs and resets."""
    continuous: bool = False
    """A continuous joint (a wheel's drive): its angle is not part of the state."""
    mirror_sign: int = 1
    """How the joint moves in the module's left/right mirror image (the module reflected across its
    own y-z plane, as the module on port k and the one on port 7 - k are mirror images): +1 for an
    axis along the module's tangential x (the same angle), -1 for an axis in the y-z plane (the angle
    reflected about the middle of its range, lower + upper - angle; velocity and torque negated).
    ``policy.mirror`` uses it; ``tests/test_mirror.py`` checks it against PyBullet."""

    @property
    def effort(self) -> float:
        """Peak torque [Nm]."""
        return self.actuator.effort

    @property
    def vmax(self) -> float:
        """Maximum speed [rad/s]."""
        return self.actuator.vmax

    @property
    def sim_force(self) -> float:
        """Force limit used by velocity control in simulation: 0.8 x effort."""
        return 0.8 * self.actuator.effort


@dataclass(frozen=True)
class Port:
    """A mounting point on a module, numbered from 1."""

    index: int
    """Port number (1-based, the order messages are concatenated in)."""
    xyz: tuple[float, float, float]
    """Position in the module frame [m]."""
    yaw: float
    """Yaw of the mounted child's frame relative to this module [rad]."""


BASE_STATE_FIELDS: tuple[str, ...] = (
    "x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "wx", "wy", "wz",
)
"""State of a floating base (the body): world pose, world linear and angular velocity."""


@dataclass(frozen=True)
class ModuleType:
    """A module type: everything about it that is not per-unit calibration."""

    name: str
    """Type name used in descriptors and checkpoints (``body``, ``leg``, ``wheel``)."""
    letter: str
    """One-letter code in the 6-letter design notation (``b`` for the body)."""
    mass: float
    """Mass of the module's structure excluding actuators [kg]."""
    ports: tuple[Port, ...] = ()
    """Ports that children mount on (a limb's port 1 is where it mounts)."""
    joints: tuple[Joint, ...] = ()
    """Actuated joints, in action order."""
    floating_base: bool = False
    """True for the root module whose pose and twist are part of the state."""
    has_imu: bool = False
    """Carries the IMU (attitude and angular rate)."""
    geometry: Mapping[str, float] = field(default_factory=dict)
    """Named geometric parameters used to build a simulation model [m, kg, ...]."""
    friction: Mapping[str, float] = field(default_factory=dict)
    """Friction coefficients of the module's contact parts."""

    @property
    def num_joints(self) -> int:
        return len(self.joints)

    @property
    def num_ports(self) -> int:
        return len(self.ports)

    @property
    def state_fields(self) -> tuple[str, ...]:
        """Names of the state vector entries, in order.

        A floating base has the 12 base fields; a limb has the angles of its
        non-continuous joints, then the velocities of all its joints.
        """
        if self.floating_base:
            return BASE_STATE_FIELDS
        angles = tuple(f"{j.name}.q" for j in self.joints if not j.continuous)
        vels = tuple(f"{j.name}.dq" for j in self.joints)
        return angles + vels

    @property
    def state_dim(self) -> int:
        return len(self.state_fields)

    @property
    def action_dim(self) -> int:
        """One normalised velocity command in [-1, 1] per joint."""
        return len(self.joints)

    @property
    def angle_mask(self) -> tuple[bool, ...]:
        """Per state entry: is it an angle (deltas wrapped to +-pi)?"""
        base_angles = {"roll", "pitch", "yaw"}
        return tuple(f in base_angles or f.endswith(".q") for f in self.state_fields)

    def joint(self, name: str) -> Joint:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(f"module type {self.name!r} has no joint {name!r}")


PORT_HEIGHT = 0.0095
"""Height of the body's ports above the chassis origin [m]."""


def _hexagon_ports(radius: float, height: float) -> tuple[Port, ...]:
    ports = []
    for k in range(1, 7):
        angle = math.radians(30.0 + 60.0 * (k - 1))
        xyz = (radius * math.cos(angle), radius * math.sin(angle), height)
        ports.append(Port(k, xyz, angle - math.pi / 2))
    return tuple(ports)


BODY = ModuleType(
    name="body",
    letter="b",
    mass=3.4,
    ports=_hexagon_ports(0.176, PORT_HEIGHT),
    floating_base=True,
    has_imu=True,
    geometry=MappingProxyType(
        {
            "radius": 0.176,
            "thickness": 0.04,
            "com_x": -0.02,
            "ixx": 0.02,
            "iyy": 0.02,
            "izz": 0.05,
        }
    ),
    friction=MappingProxyType({"chassis": 1.2}),
)

_WHEEL_GEOMETRY: Mapping[str, float] = MappingProxyType(
    {
        # The steer axis sits on the port; a bracket carries the drive
        # axle outward and down, so the body rides at arm_down + radius - port height.
        "arm_out": 0.06,
        "arm_down": 0.1345,
        "radius": 0.105,
        "width": 0.0254,
        "wheel_mass": 0.498,
        # Wheels of neighbouring modules are not collision-checked against each
        # other (0.0): adjacent ports are 0.176 m apart but a wheel is 0.21 m
        # across, so modelled wheels would clash once steered toward each other by
        # more than ~14 degrees, while the real modules' wheels clear each other.
        # A modelling simplification: they still collide with the body, the
        # ground and modules without this flag.
        "collide_with_other_modules": 0.0,
    }
)

_LEG_GEOMETRY: Mapping[str, float] = MappingProxyType(
    {"link1": 0.275, "link2": 0.275, "link_radius": 0.02, "link_mass": 0.15, "foot_radius": 0.02}
)

_LEG_ELBOW_NOMINAL = math.pi / 2


def wheel_ride_height(geometry: Mapping[str, float], port_height: float = PORT_HEIGHT) -> float:
    """Height of the chassis origin above flat ground when a wheel stands on it [m]."""
    return geometry["arm_down"] + geometry["radius"] - port_height


def stance_shoulder(
    geometry: Mapping[str, float], ride_height: float, elbow: float, port_height: float = PORT_HEIGHT
) -> float:
    """Shoulder angle [rad] at which a leg holds the chassis origin at ``ride_height``.

    Leg kinematics (``sim_backend.urdf``): link 1 leaves the port outward and
    positive shoulder s lifts it; link 2 hangs at ``elbow`` e below link 1, so
    its pitch below the horizontal is e - s. The foot sphere touches the ground when
    ``port_height + l1 sin(s) - l2 sin(e - s) - foot_radius = -ride_height``, i.e.
    ``A cos(s) - B sin(s) = ride_height + port_height - foot_radius`` with
    ``A = l2 sin(e)``, ``B = l2 cos(e) + l1``; so ``s = acos(rhs / R) - atan2(B, A)``,
    ``R = hypot(A, B)``. A larger s raises the foot, which lowers the body.
    """
    l1, l2, foot = geometry["link1"], geometry["link2"], geometry["foot_radius"]
    a, b = l2 * math.sin(elbow), l2 * math.cos(elbow) + l1
    rhs = ride_height + port_height - foot
    r = math.hypot(a, b)
    if not -r <= rhs <= r:
        raise ValueError(f"a leg cannot hold the body at {ride_height} m; its reach is {r:.3f} m")
    return math.acos(rhs / r) - math.atan2(b, a)


STANCE_HEIGHT = wheel_ride_height(_WHEEL_GEOMETRY)
"""Nominal height of the chassis origin [m] (0.23): wheels set it, legs stand to match."""

LEG = ModuleType(
    name="leg",
    letter="l",
    mass=0.3,
    ports=(Port(1, (0.0, 0.0, 0.0), 0.0),),
    joints=(
        Joint("base", ACTUATORS["X8-9"], math.pi / 6, 5 * math.pi / 6, nominal=math.pi / 2, mirror_sign=-1),
        # Nominal shoulder (about 0.186 rad): a leg at nominal stance holds the body
        # at the wheels' ride height, so legs and wheels of mixed designs all touch
        # the ground (at shoulder 0 legs would stand at 0.2855 m, wheels in the air).
        Joint(
            "shoulder", ACTUATORS["X8-16"], -math.pi / 4, math.pi / 4,
            nominal=stance_shoulder(_LEG_GEOMETRY, STANCE_HEIGHT, _LEG_ELBOW_NOMINAL),
        ),
        Joint("elbow", ACTUATORS["X5-9"], 0.785, 2.356, nominal=_LEG_ELBOW_NOMINAL),
    ),
    geometry=_LEG_GEOMETRY,
    friction=MappingProxyType({"foot": 1.2}),
)

WHEEL = ModuleType(
    name="wheel",
    letter="w",
    mass=0.2,
    ports=(Port(1, (0.0, 0.0, 0.0), 0.0),),
    joints=(
        Joint("steer", ACTUATORS["X5-9"], -math.pi / 3, math.pi / 3, nominal=0.0, mirror_sign=-1),
        Joint("drive", ACTUATORS["X8-9"], -math.inf, math.inf, nominal=0.0, continuous=True, mirror_sign=-1),
    ),
    geometry=_WHEEL_GEOMETRY,
    friction=MappingProxyType(
        {"lateral": 1.0, "anisotropic_x": 0.8, "anisotropic_y": 0.8, "anisotropic_z": 1.6}
    ),
)


@dataclass(frozen=True)
class Catalog:
    """A set of module types, looked up by name or by design letter."""

    types: tuple[ModuleType, ...]
    ground_friction: float = 0.8

    def __post_init__(self) -> None:
        names = [t.name for t in self.types]
        letters = [t.letter for t in self.types]
        if len(set(names)) != len(names) or len(set(letters)) != len(letters):
            raise ValueError("module type names and letters must be unique in a catalog")
        if sum(t.floating_base for t in self.types) != 1:
            raise ValueError("a catalog needs exactly one floating-base (root) module type")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.types)

    @property
    def root(self) -> ModuleType:
        return next(t for t in self.types if t.floating_base)

    def __getitem__(self, name: str) -> ModuleType:
        for t in self.types:
            if t.name == name:
                return t
        raise UnknownModuleType(name, self.names)

    def __contains__(self, name: object) -> bool:
        return any(t.name == name for t in self.types)

    def by_letter(self, letter: str) -> ModuleType:
        for t in self.types:
            if t.letter == letter:
                return t
        raise UnknownModuleType(letter, tuple(t.letter for t in self.types))

    def to_json(self) -> dict[str, object]:
        """A JSON-able summary (stored in checkpoint manifests)."""
        return {
            t.name: {
                "letter": t.letter,
                "ports": t.num_ports,
                "joints": [j.name for j in t.joints],
                "state_fields": list(t.state_fields),
                "action_dim": t.action_dim,
            }
            for t in self.types
        }


DEFAULT_CATALOG = Catalog((BODY, LEG, WHEEL))
"""The three module types of the paper."""
