"""URDF generation for any design, from the module catalog.

Every module type has a kinematic template: a table of links, each hung on
a joint of the catalog (or on the mount point), with primitive shapes
(boxes, cylinders, capsules, spheres) whose sizes come from the type's
``geometry``. Masses come from the catalog too: each joint's child link
carries a small cube of its actuator's mass at the joint, plus the
structural parts listed in the template. The design is then assembled by
walking the graph: a child module's first joint sits on its parent's port
pose.

Frames follow ``modules_hw.catalog``: body x forward, y left, z up; in a
module's frame +y points outward, +x is tangential, +z up. Leg: the base
yaw joint points the leg outward at base = pi/2; positive shoulder lifts
link 1 (axis -y); at elbow = pi/2 link 2 points straight down. Wheel: the
steer yaw joint sits on the port, the bracket carries the axle outward and
down, the drive axis points outward (module +y) at steer 0, so positive
drive moves the wheel along module +x.

A new module type needs a template entry in :data:`TEMPLATES` (its
geometry is new anyway); nothing else here branches on type names.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from modules_hw.catalog import ModuleType
from modules_hw.design import Design, ModuleNode

__all__ = [
    "Shape",
    "LinkSpec",
    "TEMPLATES",
    "ACTUATOR_CUBE",
    "UrdfError",
    "design_urdf",
    "design_urdf_path",
    "link_name",
    "LinkFriction",
    "link_frictions",
    "module_links",
    "mass_props",
]

ACTUATOR_CUBE = 0.05
"""Side of the cube that stands in for an actuator's mass [m]."""

Vec3 = tuple[float, float, float]


class UrdfError(ValueError):
    """A design that cannot be turned into a URDF (e.g. a module type without a template)."""


@dataclass(frozen=True)
class Shape:
    """A primitive solid of a link: collision, visual and mass in one."""

    kind: str
    """``box`` (size = x, y, z), ``cylinder`` / ``capsule`` (radius, length; axis along local z) or ``sphere`` (radius)."""
    size: tuple[float, ...]
    """Dimensions [m], see ``kind``."""
    xyz: Vec3 = (0.0, 0.0, 0.0)
    """Centre in the link frame [m]."""
    rpy: Vec3 = (0.0, 0.0, 0.0)
    """Orientation in the link frame [rad]."""
    mass: float = 0.0
    """Mass carried by this solid [kg] (uniform density)."""
    collide: bool = True
    """Part of the collision model (False: visual and mass only)."""


@dataclass(frozen=True)
class LinkSpec:
    """One link of a module template."""

    name: str
    """Link name, unique within the module."""
    joint: str | None
    """Catalog joint whose child this link is; None for the module's root link (the body)."""
    parent: str | None
    """Link of the same module it hangs on; None: the mount point (the parent module's port)."""
    origin: Vec3 = (0.0, 0.0, 0.0)
    """Joint origin in the parent link frame (or the port frame) [m]."""
    axis: Vec3 = (0.0, 0.0, 1.0)
    """Joint axis in this link's frame."""
    shapes: tuple[Shape, ...] = ()
    """Solids of the link."""
    friction: str | None = None
    """Key into the module type's ``friction`` table for this link's contacts."""
    inertia: Vec3 | None = None
    """Explicit principal inertia (diag) [kg m^2] overriding the one computed from the shapes."""
    com: Vec3 | None = None
    """Explicit centre of mass [m] overriding the one computed from the shapes."""
    rpy: Vec3 = (0.0, 0.0, 0.0)
    """Orientation of this link's frame at joint angle 0, in the parent link frame [rad]."""


def _body_template(g: Mapping[str, float], mass: float) -> tuple[LinkSpec, ...]:
    plate = Shape("cylinder", (g["radius"], g["thickness"]), mass=mass)
    return (
        LinkSpec(
            "chassis", None, None, shapes=(plate,), friction="chassis",
            inertia=(g["ixx"], g["iyy"], g["izz"]), com=(g["com_x"], 0.0, 0.0),
        ),
    )


def _leg_template(g: Mapping[str, float], mass: float) -> tuple[LinkSpec, ...]:
    l1, l2, r = g["link1"], g["link2"], g["link_radius"]
    along_x = (0.0, math.pi / 2, 0.0)
    gap = 0.05  # keep link 1's collision clear of the chassis rim when it swings
    link1 = (
        Shape("capsule", (r, l1 - gap - 2 * r), (gap + (l1 - gap) / 2, 0.0, 0.0), along_x, collide=True),
        Shape("cylinder", (r, l1), (l1 / 2, 0.0, 0.0), along_x, mass=g["link_mass"], collide=False),
    )
    shin = l2 - 0.04 - g["foot_radius"]
    link2 = (
        Shape("capsule", (r * 0.9, shin - 2 * r), (0.04 + shin / 2, 0.0, 0.0), along_x, collide=True),
        Shape("cylinder", (r, l2), (l2 / 2, 0.0, 0.0), along_x, mass=g["link_mass"], collide=False),
        Shape("sphere", (g["foot_radius"],), (l2, 0.0, 0.0)),
    )
    return (
        LinkSpec("hip", "base", None, axis=(0.0, 0.0, 1.0)),
        LinkSpec("link1", "shoulder", "hip", axis=(0.0, -1.0, 0.0), shapes=link1),
        LinkSpec("link2", "elbow", "link1", (l1, 0.0, 0.0), (0.0, 1.0, 0.0), link2, friction="foot"),
    )


def _wheel_template(g: Mapping[str, float], mass: float) -> tuple[LinkSpec, ...]:
    out, down = g["arm_out"], g["arm_down"]
    bracket = (Shape("box", (0.03, out, down), (0.0, out / 2, -down / 2), mass=mass, collide=False),)
    # The wheel's own z axis is the axle (module +y, outward, at steer 0), so its
    # anisotropic friction reads (in-plane x, in-plane y, axial z) whatever the drive angle.
    wheel = (Shape("cylinder", (g["radius"], g["width"]), mass=g["wheel_mass"]),)
    return (
        LinkSpec("bracket", "steer", None, axis=(0.0, 0.0, 1.0), shapes=bracket),
        LinkSpec(
            "wheel", "drive", "bracket", (0.0, out, -down), (0.0, 0.0, 1.0), wheel,
            friction="lateral", rpy=(-math.pi / 2, 0.0, 0.0),
        ),
    )


TEMPLATES: dict[str, Callable[[Mapping[str, float], float], tuple[LinkSpec, ...]]] = {
    "body": _body_template,
    "leg": _leg_template,
    "wheel": _wheel_template,
}
"""Module type name -> template builder ``(geometry, structure mass) -> links``."""


def link_name(uid: str, link: str) -> str:
    """Globally unique URDF link name of a module's link."""
    return f"{uid}.{link}"


def module_links(mtype: ModuleType) -> tuple[LinkSpec, ...]:
    """The template links of a module type, with actuator cubes added at each joint."""
    if mtype.name not in TEMPLATES:
        raise UrdfError(
            f"module type {mtype.name!r} has no simulation template; add one to sim_backend.urdf.TEMPLATES"
        )
    links = TEMPLATES[mtype.name](mtype.geometry, mtype.mass)
    out = []
    for spec in links:
        if spec.joint is not None:
            act = mtype.joint(spec.joint).actuator
            cube = Shape("box", (ACTUATOR_CUBE,) * 3, mass=act.mass, collide=False)
            spec = LinkSpec(**{**spec.__dict__, "shapes": (cube, *spec.shapes)})
        out.append(spec)
    return tuple(out)


# -- mass properties --------------------------------------------------------------


def _shape_inertia(s: Shape) -> np.ndarray:
    m = s.mass
    if s.kind == "box":
        x, y, z = s.size
        d = np.array([y * y + z * z, x * x + z * z, x * x + y * y]) * m / 12.0
    elif s.kind in ("cylinder", "capsule"):
        r, h = s.size
        side = m * (3 * r * r + h * h) / 12.0
        d = np.array([side, side, m * r * r / 2.0])
    else:
        d = np.full(3, 2.0 * m * s.size[0] ** 2 / 5.0)
    rot = _rpy_matrix(s.rpy)
    return np.asarray(rot @ np.diag(d) @ rot.T)


def _rpy_matrix(rpy: Vec3) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return np.asarray(rz @ ry @ rx)


@dataclass(frozen=True)
class MassProps:
    """Mass, centre of mass and diagonal inertia of a link."""

    mass: float
    com: Vec3
    inertia: Vec3


def mass_props(spec: LinkSpec) -> MassProps:
    """Combine the link's solids (parallel-axis theorem); off-diagonal terms are dropped (they are tiny here)."""
    solids = [s for s in spec.shapes if s.mass > 0]
    mass = sum(s.mass for s in solids)
    if mass <= 0:
        raise UrdfError(f"link {spec.name!r} has no mass; give one of its shapes a mass")
    com = sum((np.array(s.xyz) * s.mass for s in solids), np.zeros(3)) / mass
    inertia = np.zeros((3, 3))
    for s in solids:
        d = np.array(s.xyz) - com
        inertia += _shape_inertia(s) + s.mass * (d @ d * np.eye(3) - np.outer(d, d))
    diag = np.diag(inertia)
    if spec.com is not None:
        com = np.array(spec.com)
    if spec.inertia is not None:
        diag = _physical_inertia(np.array(spec.inertia))
    return MassProps(mass, (float(com[0]), float(com[1]), float(com[2])), (float(diag[0]), float(diag[1]), float(diag[2])))


def _physical_inertia(diag: np.ndarray) -> np.ndarray:
    """Nearest principal inertia that satisfies the triangle inequality (PyBullet zeroes others).

    The body's catalog inertia diag(0.02, 0.02, 0.05) violates Ixx + Iyy >= Izz
    (a flat plate has equality); the two smaller moments are raised evenly
    until the inequality holds, which gives the plate's diag(0.025, 0.025, 0.05).
    """
    out = diag.astype(float).copy()
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        excess = out[a] - out[b] - out[c]
        if excess > 0:
            out[b] += excess / 2
            out[c] += excess / 2
    return out


# -- URDF text --------------------------------------------------------------------


def _f(v: tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{x:.9g}" for x in v)


def _geometry_xml(s: Shape) -> str:
    if s.kind == "box":
        return f'<box size="{_f(s.size)}"/>'
    if s.kind == "sphere":
        return f'<sphere radius="{s.size[0]:.6g}"/>'
    return f'<{s.kind} radius="{s.size[0]:.6g}" length="{s.size[1]:.6g}"/>'


def _link_xml(name: str, spec: LinkSpec) -> str:
    mp = mass_props(spec)
    parts = [f'  <link name="{name}">']
    parts.append(
        f'    <inertial><origin xyz="{_f(mp.com)}"/><mass value="{mp.mass:.6g}"/>'
        f'<inertia ixx="{mp.inertia[0]:.6g}" iyy="{mp.inertia[1]:.6g}" izz="{mp.inertia[2]:.6g}" '
        'ixy="0" ixz="0" iyz="0"/></inertial>'
    )
    for s in spec.shapes:
        geom = f'<origin xyz="{_f(s.xyz)}" rpy="{_f(s.rpy)}"/><geometry>{_geometry_xml(s)}</geometry>'
        parts.append(f"    <visual>{geom}</visual>")
        if s.collide:
            parts.append(f"    <collision>{geom}</collision>")
    parts.append("  </link>")
    return "\n".join(parts)


@dataclass
class _Builder:
    design: Design
    lines: list[str] = field(default_factory=list)

    def module(self, node: ModuleNode, mount: str | None, port_xyz: Vec3, port_yaw: float) -> str:
        """Emit a module's links and joints; return the name of its root link."""
        mtype = self.design.catalog[node.type]
        root_link = ""
        for spec in module_links(mtype):
            name = link_name(node.uid, spec.name)
            self.lines.append(_link_xml(name, spec))
            if spec.parent is None and mount is None:
                root_link = name
                continue
            if spec.parent is None:
                r, pitch, y = spec.rpy  # Rz(port yaw) Rz(y) Ry(pitch) Rx(r): the yaws add
                parent, xyz, rpy = mount, _add(port_xyz, _rotz(spec.origin, port_yaw)), (r, pitch, y + port_yaw)
                root_link = root_link or name
            else:
                parent, xyz, rpy = link_name(node.uid, spec.parent), spec.origin, spec.rpy
            self.lines.append(_joint_xml(mtype, node.uid, spec, str(parent), name, xyz, rpy))
        return root_link

    def tree(self, node: ModuleNode, mount: str | None, port_xyz: Vec3, port_yaw: float) -> None:
        own = self.module(node, mount, port_xyz, port_yaw)
        mtype = self.design.catalog[node.type]
        ports = {p.index: p for p in mtype.ports}
        for port, child in sorted(self.design.children(node.uid).items()):
            p = ports[port]
            self.tree(child, own, p.xyz, p.yaw)


def _rotz(v: Vec3, yaw: float) -> Vec3:
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


def _add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _joint_xml(mtype: ModuleType, uid: str, spec: LinkSpec, parent: str, child: str, xyz: Vec3, rpy: Vec3) -> str:
    assert spec.joint is not None
    j = mtype.joint(spec.joint)
    kind = "continuous" if j.continuous else "revolute"
    limit = f'<limit effort="{j.effort:.6g}" velocity="{j.vmax:.6g}"'
    limit += "/>" if j.continuous else f' lower="{j.lower:.6g}" upper="{j.upper:.6g}"/>'
    return (
        f'  <joint name="{uid}.{j.name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{_f(xyz)}" rpy="{_f(rpy)}"/><axis xyz="{_f(spec.axis)}"/>{limit}'
        f'<dynamics damping="{j.actuator.damping:.6g}" friction="0"/></joint>'
    )


def design_urdf(design: Design) -> str:
    """The URDF text of a design (deterministic: same design, same text)."""
    b = _Builder(design)
    b.tree(design.root, None, (0.0, 0.0, 0.0), 0.0)
    robot = design.label() if design.is_standard else "design"
    return f'<?xml version="1.0"?>\n<robot name="{robot}">\n' + "\n".join(b.lines) + "\n</robot>\n"


def design_urdf_path(design: Design, cache_dir: Path | None = None) -> Path:
    """Write the design's URDF to a cache file named by its content hash; return the path.

    Safe with many processes: the file is written under a temporary name and
    renamed into place.
    """
    text = design_urdf(design)
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    folder = cache_dir or Path(tempfile.gettempdir()) / "robotd-urdf"
    folder.mkdir(parents=True, exist_ok=True)
    stem = design.name if design.is_standard else "design"
    path = folder / f"{stem}-{digest}.urdf"
    if not path.exists():
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    return path


@dataclass(frozen=True)
class LinkFriction:
    """Contact friction of one URDF link."""

    link: str
    """URDF link name."""
    lateral: float
    """Lateral (Coulomb) friction coefficient."""
    anisotropic: Vec3 | None = None
    """Per-axis friction scaling of the link's collision frame, where the module type defines one."""


def link_frictions(design: Design) -> list[LinkFriction]:
    """Friction of every link whose template names an entry of its type's ``friction`` table."""
    out = []
    for node in design.modules:
        mtype = design.catalog[node.type]
        fr = mtype.friction
        aniso = tuple(fr[f"anisotropic_{a}"] for a in "xyz") if "anisotropic_x" in fr else None
        for spec in module_links(mtype):
            if spec.friction is not None:
                out.append(LinkFriction(link_name(node.uid, spec.name), fr[spec.friction], aniso))  # type: ignore[arg-type]
    return out
