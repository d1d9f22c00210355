"""Zenoh session configurations for the daemon (router) and its clients.

Since Zenoh 1.9 peers do not relay for each other, so the daemon is the
router and listens; module agents and teleop connect to it as clients.
Multicast scouting is off unless asked for. Module agents declare a short
link lease so the daemon notices a hung module within a second.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import zenoh

__all__ = ["ZenohSettings", "router_config", "client_config", "DEFAULT_MODULE_LEASE_MS"]

DEFAULT_MODULE_LEASE_MS = 500
"""Link lease declared by module agents [ms]: a hung module is dropped after about this long."""


@dataclass(frozen=True)
class ZenohSettings:
    """How the daemon's Zenoh session is set up."""

    mode: str = "router"
    """Zenoh mode of the daemon: ``router`` (normal) or ``client`` to join an existing router."""
    listen: tuple[str, ...] = ("tcp/0.0.0.0:7447",)
    """Endpoints the daemon listens on (router mode), e.g. ``tcp/0.0.0.0:7447``, ``unixsock-stream/PATH``."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to (client mode, or routers to federate with)."""
    multicast_scouting: bool = False
    """Enable multicast scouting (off by default: endpoints come from config)."""
    module_lease_ms: int = DEFAULT_MODULE_LEASE_MS
    """Link lease the emulated module agents declare [ms]."""


def _base(mode: str, multicast: bool) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    return config


def router_config(settings: ZenohSettings) -> zenoh.Config:
    """The daemon's session: router listening on ``settings.listen``."""
    config = _base(settings.mode, settings.multicast_scouting)
    if settings.listen:
        config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    if settings.connect:
        config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    return config


def client_config(
    connect: Sequence[str], *, lease_ms: int | None = None, multicast_scouting: bool = False
) -> zenoh.Config:
    """A client session connecting to the daemon; ``lease_ms`` sets the link lease (module agents)."""
    config = _base("client", multicast_scouting)
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if lease_ms is not None:
        config.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return config
