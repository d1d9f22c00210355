"""Design graphs: which module sits on which port of which parent.

A design is a tree rooted at the body. Two notations:

- the 6-letter name of the standard body (``lnwwnl``): one letter per body
  port in port order 1..6, ``l`` leg, ``w`` wheel, ``n`` empty;
- a JSON tree: ``{"uid": "body", "type": "body", "children": {"1": {...}}}``.

Modules are ordered canonically (depth first, children by port), so the
same graph always gives the same module order whatever order its modules
were listed in.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Literal

from modules_hw.catalog import DEFAULT_CATALOG, Catalog, UnknownModuleType
from modules_hw.errors import RobotdError

__all__ = [
    "DesignError",
    "ModuleNode",
    "Design",
    "EMPTY_LETTER",
    "TRAINING_DESIGNS",
    "all_designs",
    "training_designs",
    "transfer_designs",
    "design_set",
]

EMPTY_LETTER = "n"


class DesignError(RobotdError, ValueError):
    """A design graph that is malformed or violates the catalog."""


@dataclass(frozen=True)
class ModuleNode:
    """One module in a design."""

    uid: str
    """Unique id of the physical module (from its descriptor)."""
    type: str
    """Module type name in the catalog."""
    parent: str | None = None
    """uid of the module it is mounted on; None for the root (body)."""
    port: int | None = None
    """Port number on the parent (1-based); None for the root."""


@dataclass(frozen=True)
class Design:
    """A validated, canonically ordered design graph."""

    modules: tuple[ModuleNode, ...]
    catalog: Catalog = DEFAULT_CATALOG

    # -- construction -------------------------------------------------------

    @classmethod
    def from_modules(cls, modules: Iterable[ModuleNode], catalog: Catalog = DEFAULT_CATALOG) -> Design:
        """Validate modules and connections; raise DesignError naming the problem."""
        mods = list(modules)
        by_uid: dict[str, ModuleNode] = {}
        for m in mods:
            if m.uid in by_uid:
                raise DesignError(f"two modules share uid {m.uid!r}")
            if m.type not in catalog:
                raise DesignError(str(UnknownModuleType(m.type, catalog.names)))
            by_uid[m.uid] = m
        roots = [m for m in mods if m.parent is None]
        if len(roots) != 1:
            raise DesignError(f"a design needs exactly one root module, found {len(roots)}")
        root = roots[0]
        if not catalog[root.type].floating_base:
            raise DesignError(f"root module {root.uid!r} is a {root.type}, not a {catalog.root.name}")
        children: dict[str, dict[int, ModuleNode]] = {uid: {} for uid in by_uid}
        for m in mods:
            if m.parent is None:
                continue
            _check_mount(m, by_uid, children, catalog)
            children[m.parent][m.port] = m  # type: ignore[index]
        ordered = _depth_first(root, children)
        if len(ordered) != len(mods):
            missing = sorted(set(by_uid) - {m.uid for m in ordered})
            raise DesignError(f"modules with no path to the body (or in a cycle): {', '.join(missing)}")
        return cls(tuple(ordered), catalog)

    @classmethod
    def from_name(cls, name: str, catalog: Catalog = DEFAULT_CATALOG) -> Design:
        """Parse the 6-letter notation of the standard body."""
        root = catalog.root
        if len(name) != root.num_ports:
            raise DesignError(
                f"design name {name!r} must have {root.num_ports} letters, one per body port"
            )
        mods = [ModuleNode(root.name, root.name)]
        for port, letter in enumerate(name, start=1):
            if letter == EMPTY_LETTER:
                continue
            try:
                mtype = catalog.by_letter(letter)
            except UnknownModuleType:
                raise DesignError(
                    f"design name {name!r}: unknown letter {letter!r} on port {port}"
                ) from None
            mods.append(ModuleNode(f"p{port}", mtype.name, root.name, port))
        return cls.from_modules(mods, catalog)

    @classmethod
    def from_json(cls, data: str | dict[str, Any], catalog: Catalog = DEFAULT_CATALOG) -> Design:
        """Parse the JSON tree form (a string or an already decoded dict)."""
        tree = json.loads(data) if isinstance(data, str) else data
        mods: list[ModuleNode] = []
        _flatten_tree(tree, None, None, mods)
        return cls.from_modules(mods, catalog)

    @classmethod
    def parse(cls, text: str, catalog: Catalog = DEFAULT_CATALOG) -> Design:
        """Either notation: JSON if it starts with ``{``, else a 6-letter name."""
        text = text.strip()
        return cls.from_json(text, catalog) if text.startswith("{") else cls.from_name(text, catalog)

    # -- views ----------------------------------------------------------------

    @property
    def root(self) -> ModuleNode:
        return self.modules[0]

    def index(self, uid: str) -> int:
        for i, m in enumerate(self.modules):
            if m.uid == uid:
                return i
        raise KeyError(uid)

    def children(self, uid: str) -> dict[int, ModuleNode]:
        return {m.port: m for m in self.modules if m.parent == uid}  # type: ignore[misc]

    @property
    def is_standard(self) -> bool:
        """True when every non-root module sits directly on the body."""
        return all(m.parent in (None, self.root.uid) for m in self.modules)

    @property
    def name(self) -> str:
        """The 6-letter name; only for designs on the standard body."""
        if not self.is_standard:
            raise DesignError("only designs with every module on the body have a 6-letter name")
        slots = [EMPTY_LETTER] * self.catalog[self.root.type].num_ports
        for port, m in self.children(self.root.uid).items():
            slots[port - 1] = self.catalog[m.type].letter
        return "".join(slots)

    def label(self) -> str:
        """The 6-letter name where there is one, else the JSON form."""
        return self.name if self.is_standard else self.to_json()

    def to_tree(self) -> dict[str, Any]:
        return _tree(self, self.root)

    def to_json(self) -> str:
        return json.dumps(self.to_tree(), sort_keys=True)

    @property
    def num_joints(self) -> int:
        return sum(self.catalog[m.type].num_joints for m in self.modules)

    def joint_names(self) -> list[str]:
        """Globally unique joint names ``<uid>.<joint>`` in action order."""
        return [f"{m.uid}.{j.name}" for m in self.modules for j in self.catalog[m.type].joints]

    def edges(self) -> list[tuple[int, int, int]]:
        """(parent index, child index, port on parent) for every connection."""
        idx = {m.uid: i for i, m in enumerate(self.modules)}
        return [(idx[m.parent], i, m.port) for i, m in enumerate(self.modules) if m.parent is not None]  # type: ignore[misc]

    def mirror(self) -> Design:
        """Left/right mirror image (standard body: port k <-> port 7 - k)."""
        n = self.catalog[self.root.type].num_ports
        mods = [
            m if m.parent is None or m.parent != self.root.uid
            else ModuleNode(m.uid, m.type, m.parent, n + 1 - m.port)  # type: ignore[operator]
            for m in self.modules
        ]
        return Design.from_modules(mods, self.catalog)

    def count(self, type_name: str) -> int:
        """How many modules of type ``type_name`` the design has (``count("leg")``: its legs)."""
        return sum(m.type == type_name for m in self.modules)

    def is_symmetric(self) -> bool:
        """Bilaterally symmetric: the same types on mirrored ports."""
        return _signature(self) == _signature(self.mirror())

    def __str__(self) -> str:
        return self.label()


def _check_mount(
    m: ModuleNode,
    by_uid: dict[str, ModuleNode],
    children: dict[str, dict[int, ModuleNode]],
    catalog: Catalog,
) -> None:
    if m.parent not in by_uid:
        raise DesignError(f"module {m.uid!r} is mounted on unknown module {m.parent!r}")
    parent_type = catalog[by_uid[m.parent].type]
    if catalog[m.type].floating_base:
        raise DesignError(f"module {m.uid!r} is a {m.type} and cannot be mounted on another module")
    valid = {p.index for p in parent_type.ports}
    if parent_type.floating_base is False:
        valid.discard(1)  # a limb's port 1 is where it mounts itself
    if not isinstance(m.port, int) or m.port not in valid:
        raise DesignError(
            f"module {m.uid!r}: port {m.port!r} out of range for a {parent_type.name} "
            f"(valid: {sorted(valid) or 'none'})"
        )
    if m.port in children[m.parent]:
        other = children[m.parent][m.port].uid
        raise DesignError(f"modules {other!r} and {m.uid!r} both claim port {m.port} of {m.parent!r}")


def _depth_first(root: ModuleNode, children: dict[str, dict[int, ModuleNode]]) -> list[ModuleNode]:
    out: list[ModuleNode] = []
    stack = [root]
    seen: set[str] = set()
    while stack:
        m = stack.pop()
        if m.uid in seen:
            continue
        seen.add(m.uid)
        out.append(m)
        stack.extend(children[m.uid][p] for p in sorted(children[m.uid], reverse=True))
    return out


def _flatten_tree(node: Any, parent: str | None, port: int | None, out: list[ModuleNode]) -> None:
    if not isinstance(node, dict) or "type" not in node:
        raise DesignError(f"design tree node must be an object with a 'type': {node!r}")
    uid = node.get("uid") or (f"p{port}" if parent is not None and port is not None else str(node["type"]))
    if not isinstance(uid, str) or not isinstance(node["type"], str):
        raise DesignError(f"design tree node uid and type must be strings: {node!r}")
    out.append(ModuleNode(uid, node["type"], parent, port))
    kids = node.get("children", {})
    if not isinstance(kids, dict):
        raise DesignError(f"'children' of {uid!r} must map port numbers to nodes")
    for key, child in kids.items():
        try:
            child_port = int(key)
        except (TypeError, ValueError):
            raise DesignError(f"module {uid!r}: port key {key!r} is not a number") from None
        _flatten_tree(child, uid, child_port, out)


def _tree(design: Design, node: ModuleNode) -> dict[str, Any]:
    out: dict[str, Any] = {"uid": node.uid, "type": node.type}
    kids = design.children(node.uid)
    if kids:
        out["children"] = {str(p): _tree(design, kids[p]) for p in sorted(kids)}
    return out


def _signature(design: Design) -> Any:
    def sig(node: ModuleNode) -> Any:
        kids = design.children(node.uid)
        return (node.type, tuple((p, sig(kids[p])) for p in sorted(kids)))

    return sig(design.root)


# -- the design space of the paper ---------------------------------------------

# Ports 1, 3, 4, 6 hold a leg or a wheel; ports 2 and 5 a leg, a wheel or nothing.
_PORT_CHOICES: tuple[str, ...] = ("lw", "lwn", "lw", "lw", "lwn", "lw")

TRAINING_DESIGNS: tuple[str, ...] = (
    "llllll", "lnwwnl", "llwwll", "lnllnl", "lwllwl", "lwwwwl",
    "wlwwlw", "wwllww", "wwwwww", "wnllnw", "wllllw", "wnwwnw",
)
"""The 12 bilaterally symmetric designs the policy is trained on (PAPER_FACTS.md order)."""


def all_designs() -> list[str]:
    """All 144 designs of the paper's design space, in a fixed order."""
    return ["".join(c) for c in itertools.product(*_PORT_CHOICES)]


def training_designs() -> list[str]:
    return list(TRAINING_DESIGNS)


def transfer_designs() -> list[str]:
    """The 132 designs never seen in training."""
    train = set(TRAINING_DESIGNS)
    return [d for d in all_designs() if d not in train]


DesignSet = Literal["train", "transfer", "all"]


def design_set(spec: str) -> list[str]:
    """Resolve ``train``, ``transfer``, ``all`` or a comma-separated list of names."""
    sets = {"train": training_designs, "transfer": transfer_designs, "all": all_designs}
    if spec in sets:
        return sets[spec]()
    names = [s.strip() for s in spec.split(",") if s.strip()]
    if not names:
        raise DesignError("no designs given")
    for n in names:
        Design.from_name(n)  # validates
    return names


def iter_designs(names: Iterable[str], catalog: Catalog = DEFAULT_CATALOG) -> Iterator[Design]:
    for n in names:
        yield Design.from_name(n, catalog)
