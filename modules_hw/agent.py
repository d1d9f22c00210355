"""Module agents: how a module announces itself over Zenoh.

Each module declares a liveliness token ``robotd/<robot>/module/<uid>``
and a queryable ``robotd/<robot>/module/<uid>/info`` that answers its
:class:`~modules_hw.descriptor.Descriptor`. Agents are Zenoh clients of the
daemon (the router); the link lease is short on the module side so that a
hung module disappears within a second.

Queries are answered on the agent's own thread (the queryable hands them
over through a channel), never inside a Zenoh callback.

:class:`EmulatedModules` runs one agent per module of a design, each with
its own Zenoh session, as separate physical modules would; ``unplug`` and
``plug`` close and reopen a module's session.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any

import zenoh

from modules_hw.catalog import Catalog
from modules_hw.descriptor import Descriptor
from modules_hw.design import Design
from modules_hw.imu_can import DEFAULT_IMU_NODE_ID

__all__ = ["info_key", "token_key", "ModuleAgent", "EmulatedModules", "descriptors_for"]

log = logging.getLogger(__name__)

BODY_IMU_NODE_ID = DEFAULT_IMU_NODE_ID
"""CAN node id of the body's IMU in emulated designs."""


def token_key(robot: str, uid: str) -> str:
    """Liveliness token of one module."""
    return f"robotd/{robot}/module/{uid}"


def info_key(robot: str, uid: str) -> str:
    """Queryable answering the module's descriptor."""
    return f"{token_key(robot, uid)}/info"


class ModuleAgent:
    """Announces one module on an open Zenoh session until ``stop``."""

    def __init__(self, session: zenoh.Session, descriptor: Descriptor, payload: bytes | None = None) -> None:
        """``payload`` overrides the encoded descriptor (tests of hostile announcements)."""
        self.descriptor = descriptor
        self._payload = descriptor.encode() if payload is None else payload
        self._key = info_key(descriptor.robot, descriptor.uid)
        self._queryable = session.declare_queryable(self._key, zenoh.handlers.FifoChannel(16))
        self._thread = threading.Thread(target=self._serve, name=f"agent-{descriptor.uid}", daemon=True)
        self._thread.start()
        self._token = session.liveliness().declare_token(token_key(descriptor.robot, descriptor.uid))

    def _serve(self) -> None:
        for query in self._queryable.handler:
            with query:
                query.reply(self._key, self._payload)

    def stop(self) -> None:
        """Withdraw the token and the queryable (the module leaves)."""
        self._token.undeclare()
        self._queryable.undeclare()
        self._thread.join(timeout=2.0)


def descriptors_for(design: Design, robot: str, bus: str = "can0") -> list[Descriptor]:
    """Descriptors of emulated modules for ``design``; CAN node ids numbered per joint from 1.

    uids are ``<type>`` for the root and ``<type>-p<port>`` for modules on it
    (``<parent>.<type>-p<port>`` deeper down), so they are stable across runs.
    """
    catalog: Catalog = design.catalog
    uids: dict[str, str] = {}
    out: list[Descriptor] = []
    transports = sequential_transports(design, bus, 1, BODY_IMU_NODE_ID)
    for m in design.modules:
        mtype = catalog[m.type]
        if m.parent is None:
            uid = mtype.name
            parent_uid = None
        else:
            parent_uid = uids[m.parent]
            prefix = "" if parent_uid == uids[design.root.uid] else f"{parent_uid}."
            uid = f"{prefix}{mtype.name}-p{m.port}"
        uids[m.uid] = uid
        transport = transports.get(m.uid, {"can": {"bus": bus}})
        out.append(Descriptor(uid, mtype.name, robot, parent_uid, m.port, transport, "0.1.0"))
    return out


class EmulatedModules:
    """One Zenoh client session and agent per module of a design.

    ``config_factory`` returns a fresh client config for each session (the
    caller decides endpoints, scouting and lease).
    """

    def __init__(
        self, descriptors: list[Descriptor], config_factory: Callable[[], zenoh.Config], wait: float = 0.0
    ) -> None:
        """``wait``: seconds to keep retrying while no daemon answers at the endpoints (modules booting first)."""
        self.descriptors = {d.uid: d for d in descriptors}
        self._config_factory = config_factory
        self.wait = wait
        self._live: dict[str, tuple[zenoh.Session, ModuleAgent]] = {}
        self._lock = threading.Lock()

    @property
    def plugged(self) -> list[str]:
        with self._lock:
            return list(self._live)

    def uid_on_port(self, port: int) -> str:
        """uid of the module on port ``port`` of the root module."""
        root = next(d.uid for d in self.descriptors.values() if d.parent is None)
        for d in self.descriptors.values():
            if d.parent == root and d.port == port:
                return d.uid
        raise KeyError(f"no module on port {port} of {root!r}")

    def plug(self, uid: str) -> None:
        """Connect module ``uid`` (no-op when already plugged)."""
        with self._lock:
            if uid in self._live:
                return
            session = self._open()
            self._live[uid] = (session, ModuleAgent(session, self.descriptors[uid]))
        log.info("module %s plugged", uid)

    def _open(self) -> zenoh.Session:
        """A client session; retried for up to ``wait`` seconds while the daemon is not there yet."""
        give_up = time.monotonic() + self.wait
        warned = False
        while True:
            try:
                return zenoh.open(self._config_factory())
            except zenoh.ZError:
                if time.monotonic() >= give_up:
                    raise
                if not warned:
                    log.warning("no daemon at the configured endpoints yet; retrying")
                    warned = True
                time.sleep(0.2)

    def unplug(self, uid: str) -> None:
        """Disconnect module ``uid``: its session closes and its token goes at once."""
        with self._lock:
            entry = self._live.pop(uid, None)
        if entry is None:
            return
        session, agent = entry
        agent.stop()
        session.close()
        log.info("module %s unplugged", uid)

    def start(self) -> EmulatedModules:
        for uid in self.descriptors:
            self.plug(uid)
        return self

    def close(self) -> None:
        for uid in self.plugged:
            self.unplug(uid)

    def __enter__(self) -> EmulatedModules:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def sequential_transports(design: Design, bus: str, first_node_id: int = 1,
                          imu_node_id: int = DEFAULT_IMU_NODE_ID) -> dict[str, dict[str, Any]]:
    """Descriptor transport dicts with node ids numbered in joint order from ``first_node_id``."""
    out: dict[str, dict[str, Any]] = {}
    node = first_node_id
    for m in design.modules:
        mtype = design.catalog[m.type]
        addr: dict[str, Any] = {"bus": bus}
        if mtype.joints:
            addr["node_ids"] = list(range(node, node + mtype.num_joints))
            node += mtype.num_joints
        if mtype.has_imu:
            addr["imu_node_id"] = imu_node_id
        if mtype.joints or mtype.has_imu:
            out[m.uid] = {"can": addr}
    if node - 1 >= imu_node_id:
        raise ValueError(f"{node - first_node_id} joints do not fit below the IMU's node id {imu_node_id}")
    return out
