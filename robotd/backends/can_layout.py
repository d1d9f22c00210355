"""Where a design's joints live on CAN: bus and node id per joint, from the descriptors.

Descriptors come from the network: every announced address is validated
and a bad one raises :class:`BackendFault` naming the module.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from modules_hw import odrive as od
from modules_hw.backend import BackendFault
from modules_hw.design import Design

__all__ = ["CanLayout", "can_layout"]


@dataclass(frozen=True)
class CanLayout:
    """Where each joint lives: bus name and node id; the IMU's bus and node."""

    bus: tuple[str, ...]
    node: tuple[int, ...]
    imu: tuple[str, int] | None


def can_layout(design: Design, transports: Mapping[str, Mapping[str, Any]] | None, channel: str | None) -> CanLayout:
    """Joint -> (bus, node id) from the descriptors' transport dicts; BackendFault when one is missing."""
    buses: list[str] = []
    nodes: list[int] = []
    imu: tuple[str, int] | None = None
    for m in design.modules:
        mtype = design.catalog[m.type]
        if not mtype.joints and not mtype.has_imu:
            continue
        addr = dict((transports or {}).get(m.uid, {}).get("can", {}))
        bus = addr.get("bus", channel)
        if not isinstance(bus, str) or not bus:
            raise BackendFault(f"module {m.uid!r} announced no CAN bus and the can backend has no default channel")
        if mtype.joints:
            ids = list(addr.get("node_ids", []))
            if len(ids) != mtype.num_joints:
                raise BackendFault(
                    f"module {m.uid!r} ({m.type}) announced node ids {ids}; it needs {mtype.num_joints}, "
                    "one per joint in joint order"
                )
            buses += [str(bus)] * len(ids)
            nodes += [_node_id(m.uid, n) for n in ids]
        if mtype.has_imu:
            if "imu_node_id" not in addr:
                raise BackendFault(f"module {m.uid!r} carries the IMU but announced no imu_node_id")
            imu = (str(bus), _node_id(m.uid, addr["imu_node_id"]))
    pairs = list(zip(buses, nodes, strict=True))
    if len(set(pairs)) != len(pairs):
        raise BackendFault(f"two joints share a CAN node id on one bus: {sorted(pairs)}")
    return CanLayout(tuple(buses), tuple(nodes), imu)


def _node_id(uid: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= od.MAX_NODE_ID:
        raise BackendFault(f"module {uid!r} announced node id {value!r}; node ids are integers 0..{od.MAX_NODE_ID}")
    return value
