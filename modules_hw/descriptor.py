"""The advertisement descriptor a module answers on ``robotd/<robot>/module/<uid>/info``.

JSON, UTF-8, at most :data:`MAX_DESCRIPTOR_BYTES`::

    {"uid": "leg-3f2a", "type": "leg", "robot": "r1",
     "parent": "body-01", "port": 1,
     "transport": {"can": {"bus": "can0", "node_ids": [3, 4, 5]}},
     "firmware": "0.1.0"}

The root module (the body) has ``parent`` and ``port`` null and its own
transport (e.g. ``{"can": {"bus": "can0", "imu_node_id": 63}}``).

Decoding is strict: unknown fields, wrong types, unknown module types and
out-of-range values raise :class:`DescriptorError`, whose ``field`` names
the offending field. Descriptors come from the network and are untrusted.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from modules_hw.catalog import DEFAULT_CATALOG, Catalog
from modules_hw.design import ModuleNode
from modules_hw.errors import RobotdError

__all__ = [
    "MAX_DESCRIPTOR_BYTES",
    "DescriptorError",
    "Descriptor",
    "UID_PATTERN",
]

MAX_DESCRIPTOR_BYTES = 2048
"""Payloads larger than this are rejected before parsing."""

UID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
"""Module uids and robot names: also Zenoh key chunks, so no ``/``, ``*``, ``$`` or ``?``."""

_FIELDS = ("uid", "type", "robot", "parent", "port", "transport", "firmware")
_MAX_TRANSPORT_DEPTH = 3


class DescriptorError(RobotdError, ValueError):
    """A descriptor that is malformed or violates the catalog; ``field`` names the culprit."""

    def __init__(self, field_name: str, message: str) -> None:
        super().__init__(f"descriptor field {field_name!r}: {message}")
        self.field = field_name


@dataclass(frozen=True)
class Descriptor:
    """What a module says about itself."""

    uid: str
    """Unique id of the physical module (also the last chunk of its liveliness key)."""
    type: str
    """Module type name in the catalog (``body``, ``leg``, ``wheel``)."""
    robot: str
    """Robot name the module belongs to (the ``<robot>`` in the key space)."""
    parent: str | None = None
    """uid of the module it is plugged into; None for the root module."""
    port: int | None = None
    """Port number on the parent (1-based); None for the root module."""
    transport: Mapping[str, Any] = field(default_factory=dict)
    """Transport addresses, e.g. ``{"can": {"bus": "can0", "node_ids": [3, 4, 5]}}``."""
    firmware: str = "0.0.0"
    """Firmware version string."""

    def node(self) -> ModuleNode:
        """The design-graph node of this module."""
        return ModuleNode(self.uid, self.type, self.parent, self.port)

    def to_json(self) -> dict[str, Any]:
        return {
            "uid": self.uid,
            "type": self.type,
            "robot": self.robot,
            "parent": self.parent,
            "port": self.port,
            "transport": _plain(self.transport),
            "firmware": self.firmware,
        }

    def encode(self) -> bytes:
        return json.dumps(self.to_json(), separators=(",", ":")).encode()

    @classmethod
    def decode(cls, payload: bytes | str, catalog: Catalog = DEFAULT_CATALOG) -> Descriptor:
        """Parse and validate; raise DescriptorError naming the field."""
        if len(payload) > MAX_DESCRIPTOR_BYTES:
            raise DescriptorError("<payload>", f"{len(payload)} bytes exceeds the limit of {MAX_DESCRIPTOR_BYTES}")
        try:
            data = json.loads(payload)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DescriptorError("<payload>", f"not valid JSON ({exc})") from None
        return cls.from_json(data, catalog)

    @classmethod
    def from_json(cls, data: Any, catalog: Catalog = DEFAULT_CATALOG) -> Descriptor:
        if not isinstance(data, dict):
            raise DescriptorError("<payload>", f"expected a JSON object, got {type(data).__name__}")
        unknown = sorted(set(data) - set(_FIELDS))
        if unknown:
            raise DescriptorError(unknown[0], f"unknown field (allowed: {', '.join(_FIELDS)})")
        uid = _name(data, "uid")
        robot = _name(data, "robot")
        mtype = _type(data, catalog)
        parent, port = _mount(data, catalog[mtype].floating_base)
        firmware = data.get("firmware", "0.0.0")
        if not isinstance(firmware, str) or not 0 < len(firmware) <= 32:
            raise DescriptorError("firmware", f"must be a version string of 1-32 characters, got {firmware!r}")
        transport = data.get("transport", {})
        _check_transport(transport, "transport", 0)
        return cls(uid, mtype, robot, parent, port, transport, firmware)


def _name(data: dict[str, Any], key: str) -> str:
    value = data.get(key)
    if not isinstance(value, str) or not UID_PATTERN.match(value):
        raise DescriptorError(key, f"must be 1-64 characters of letters, digits, '_', '.', '-', got {value!r}")
    return value


def _type(data: dict[str, Any], catalog: Catalog) -> str:
    value = data.get("type")
    if not isinstance(value, str) or value not in catalog:
        raise DescriptorError("type", f"unknown module type {value!r}; known: {', '.join(catalog.names)}")
    return value


def _mount(data: dict[str, Any], is_root: bool) -> tuple[str | None, int | None]:
    parent, port = data.get("parent"), data.get("port")
    if is_root:
        if parent is not None or port is not None:
            raise DescriptorError("parent", "a root module must have parent and port null")
        return None, None
    if not isinstance(parent, str) or not UID_PATTERN.match(parent):
        raise DescriptorError("parent", f"must be the uid of the module this one plugs into, got {parent!r}")
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 64:
        raise DescriptorError("port", f"must be an integer port number from 1, got {port!r}")
    return parent, port


def _check_transport(value: Any, path: str, depth: int) -> None:
    """Transport objects: nested objects of strings, finite numbers and lists of them."""
    if depth > _MAX_TRANSPORT_DEPTH:
        raise DescriptorError(path, "nested too deeply")
    if depth == 0 and not isinstance(value, dict):
        raise DescriptorError(path, f"must be an object, got {type(value).__name__}")
    if isinstance(value, dict):
        for k, v in value.items():
            _check_transport(v, f"{path}.{k}", depth + 1)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            if isinstance(v, dict | list):
                raise DescriptorError(f"{path}[{i}]", "lists may hold only strings and numbers")
            _check_transport(v, f"{path}[{i}]", depth + 1)
    elif isinstance(value, float) and not math.isfinite(value):
        raise DescriptorError(path, "must be finite")
    elif not isinstance(value, str | int | float | bool):
        raise DescriptorError(path, f"unsupported value {value!r}")


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value
